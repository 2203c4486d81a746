"""Train the study's BC baseline on a LeRobotDataset folder.

Defaults are the study's: two ResNet-18 encoders (one per camera), 224x224 inputs, [f_top; f_wrist; state] ->
512 -> 256 -> 6, dropout 0.1, MSE, Adam lr 1e-5, batch 32, gradient clip 10, early stopping on validation MAE,
EMA alpha 0.5 at inference. The best checkpoint (by val MAE) is exported as a Policy to ``<run-dir>/policy``.

    python examples/train_bc.py DATASET --run-dir runs/bc [--backbone-weights resnet18-f37072fd.pth]
    python examples/train_bc.py DATASET --run-dir runs/bc --chunk-size 20        # the chunked variant
    python examples/train_bc.py DATASET --run-dir runs/bc --resume              # after an interruption
    python examples/train_bc.py DATASET --run-dir runs/bc --resume-step 5000    # from that checkpoint
    python examples/train_bc.py DATASET --run-dir /tmp/smoke --steps 3 --tiny    # a CPU smoke run

The ImageNet weights are not downloaded: pass torchvision's file with --backbone-weights (without it the
encoders start from torchvision's random init).
"""

from __future__ import annotations

import argparse
import json

from jaxact.models.pipeline import train_policy
from jaxact.models.train import (TrainConfig, add_train_arguments, resume_from_args, split_from_args,
                                 train_config_from_args)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_train_arguments(parser, TrainConfig.bc_study())
    parser.add_argument("--image-size", type=int, nargs=2, default=(224, 224), metavar=("H", "W"))
    parser.add_argument("--chunk-size", type=int, default=1, help="K future actions (1: the study's BC)")
    parser.add_argument("--n-action-steps", type=int, default=None, help="actions executed per chunk (default K)")
    parser.add_argument("--ema-alpha", type=float, default=None,
                        help="EMA smoothing at inference (default 0.5 for K=1, off for the chunked variant)")
    parser.add_argument("--backbone-weights", default=None, help="torchvision ResNet-18 .pth or .safetensors")
    parser.add_argument("--tiny", action="store_true", help="tiny encoders and head (CPU smoke tests)")
    return parser.parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    image_size = tuple(args.image_size)
    overrides = {"image_size": image_size}
    if args.tiny:
        overrides.update(backbone="tiny", hidden_dims=(32, 16))
    if args.chunk_size > 1:
        overrides.update(chunk_size=args.chunk_size, n_action_steps=args.n_action_steps or args.chunk_size,
                         ema_alpha=args.ema_alpha)
    elif args.ema_alpha is not None:
        overrides["ema_alpha"] = args.ema_alpha
    trained = train_policy(args.dataset, args.run_dir, model_type="bc", model_overrides=overrides,
                           train_config=train_config_from_args(TrainConfig.bc_study(), args),
                           split=split_from_args(args.split), split_seed=args.seed, image_size=image_size,
                           backbone_weights=args.backbone_weights, cache_dir=args.cache_dir,
                           resume=resume_from_args(args), progress=not args.no_progress)
    summary = trained.summary()
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
