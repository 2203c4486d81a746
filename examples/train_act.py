"""Train ACT on a LeRobotDataset folder with LeRobot 0.6.1's preset.

Defaults: LeRobot's ACTConfig (ResNet-18 shared across cameras, D=512, 4 encoder layers, 1 decoder layer, CVAE,
chunk 100 executed as a 100-action queue) and training preset (AdamW lr 1e-5, backbone lr 1e-5, weight decay
1e-4, gradient clip 10, batch 8, 100k steps), images at native resolution with ImageNet normalisation. The best
checkpoint by validation MAE (raw units; the final one without a validation split) is exported as a Policy to
``<run-dir>/policy``.

    python examples/train_act.py DATASET --run-dir runs/act --backbone-weights resnet18-f37072fd.pth
    python examples/train_act.py DATASET --run-dir runs/act --resume
    python examples/train_act.py DATASET --run-dir runs/act --resume-step 40000    # from that checkpoint
    python examples/train_act.py DATASET --run-dir /tmp/smoke --steps 3 --tiny     # a CPU smoke run

The ImageNet weights are not downloaded: pass torchvision's file with --backbone-weights (LeRobot starts from
them; without it the backbone starts from torchvision's random init).
"""

from __future__ import annotations

import argparse
import json

from jaxact.models.pipeline import train_policy
from jaxact.models.train import (TrainConfig, add_train_arguments, resume_from_args, split_from_args,
                                 train_config_from_args)

TINY = dict(dim_model=64, n_heads=4, dim_feedforward=128, n_encoder_layers=2, n_vae_encoder_layers=2)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_train_arguments(parser, TrainConfig.act_study())
    parser.add_argument("--chunk-size", type=int, default=None, help="default 100 (10 with --tiny)")
    parser.add_argument("--n-action-steps", type=int, default=None, help="default: the chunk size")
    parser.add_argument("--temporal-ensemble-coeff", type=float, default=None,
                        help="ACT's temporal ensembling at inference (sets n_action_steps=1); the paper used 0.01")
    parser.add_argument("--no-vae", action="store_true", help="use_vae=False")
    parser.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                        help="resize frames (default: native resolution, as LeRobot)")
    parser.add_argument("--backbone-weights", default=None, help="torchvision ResNet-18 .pth or .safetensors")
    parser.add_argument("--tiny", action="store_true", help="a small transformer (CPU smoke tests)")
    return parser.parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    train_config = train_config_from_args(TrainConfig.act_study(), args)
    chunk_size = args.chunk_size or (10 if args.tiny else 100)
    overrides = dict(chunk_size=chunk_size, use_vae=not args.no_vae, compute_dtype=train_config.compute_dtype,
                     optimizer_lr=train_config.lr, optimizer_lr_backbone=train_config.backbone_lr,
                     optimizer_weight_decay=train_config.weight_decay, **(TINY if args.tiny else {}))
    if args.temporal_ensemble_coeff is not None:
        overrides.update(temporal_ensemble_coeff=args.temporal_ensemble_coeff, n_action_steps=1)
    else:
        overrides["n_action_steps"] = args.n_action_steps or chunk_size
    trained = train_policy(args.dataset, args.run_dir, model_type="act", model_overrides=overrides,
                           train_config=train_config, split=split_from_args(args.split), split_seed=args.seed,
                           image_size=tuple(args.image_size) if args.image_size else None,
                           backbone_weights=args.backbone_weights, cache_dir=args.cache_dir,
                           resume=resume_from_args(args), progress=not args.no_progress)
    summary = trained.summary()
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
