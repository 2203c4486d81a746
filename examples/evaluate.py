"""Evaluate a trained policy (or the scripted expert) in the MJX SO-101 pick-and-place sim.

    python examples/evaluate.py runs/act --episodes 100 --batch-size 50 --out-dir runs/act/eval
    python examples/evaluate.py runs/act/policy --condition lighting --temporal-ensemble-coeff 0.01
    python examples/evaluate.py --expert --episodes 50 --all-conditions --out-dir runs/expert_eval

POLICY is anything ``jaxact.models.pipeline.load_policy`` reads: a saved policy folder (``policy.json``), a
training run folder (its exported ``policy/`` or best checkpoint) or a LeRobot ACT ``pretrained_model/``. The
cameras are rendered at the size the policy was trained on (its config's image shapes) unless --top-size /
--wrist-size say otherwise. Prints one JSON summary line per condition (pick / place / full rates with Wilson
95% intervals) and, with --out-dir, writes per condition ``summary.json``, ``episodes.csv`` and sample videos.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from jaxact.features import CAMERA_TOP, CAMERA_WRIST
from jaxact.sim import CONDITIONS, EnvConfig, ScriptedExpert, evaluate


def camera_sizes(policy, default=(96, 128)) -> dict[str, tuple[int, int]]:
    """{"top": (H, W), "wrist": (H, W)} from the policy's model config, else ``default``."""
    config = getattr(policy, "model_config", None)
    sizes = {"top": tuple(default), "wrist": tuple(default)}
    keys, shapes = getattr(config, "image_keys", ()), getattr(config, "image_shapes", ())
    for key, shape in zip(keys, shapes):
        if key in (CAMERA_TOP, CAMERA_WRIST):
            sizes[key.rsplit(".", 1)[-1]] = tuple(int(v) for v in shape)
    if hasattr(config, "image_size") and not keys:  # BC: one size for every camera
        sizes = {name: tuple(int(v) for v in config.image_size) for name in sizes}
    return sizes


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policy", nargs="?", help="saved policy / training run / LeRobot pretrained_model folder")
    parser.add_argument("--expert", action="store_true", help="evaluate the scripted expert instead")
    parser.add_argument("--condition", default="in_distribution", choices=CONDITIONS)
    parser.add_argument("--all-conditions", action="store_true")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=None, help="control steps per episode (default 80 = 8 s)")
    parser.add_argument("--n-action-steps", type=int, default=None, help="queue length (chunk policies)")
    parser.add_argument("--temporal-ensemble-coeff", type=float, default=None)
    parser.add_argument("--ema-alpha", type=float, default=None)
    parser.add_argument("--top-size", type=int, nargs=2, default=None, metavar=("H", "W"))
    parser.add_argument("--wrist-size", type=int, nargs=2, default=None, metavar=("H", "W"))
    parser.add_argument("--videos", type=int, default=2, help="sample videos per condition")
    parser.add_argument("--out-dir", default=None)
    args = parser.parse_args(argv)
    if args.expert == (args.policy is not None):
        parser.error("give a POLICY folder or --expert (not both)")

    if args.expert:
        policy = ScriptedExpert()
    else:
        from jaxact.models.pipeline import load_policy
        from jaxact.models.policy import Execution

        policy = load_policy(args.policy)
        if args.n_action_steps or args.temporal_ensemble_coeff is not None or args.ema_alpha is not None:
            saved = policy.execution  # override only what was asked for
            ensemble = args.temporal_ensemble_coeff
            policy = policy.with_execution(Execution(
                n_action_steps=1 if ensemble is not None else (args.n_action_steps or saved.n_action_steps),
                temporal_ensemble_coeff=ensemble,
                ema_alpha=args.ema_alpha if args.ema_alpha is not None else saved.ema_alpha))
    sizes = camera_sizes(policy)
    env_config = EnvConfig(top_size_hw=tuple(args.top_size or sizes["top"]),
                           wrist_size_hw=tuple(args.wrist_size or sizes["wrist"]))
    for condition in (CONDITIONS if args.all_conditions else (args.condition,)):
        out_dir = Path(args.out_dir) / condition if args.out_dir else None
        result = evaluate(policy, condition=condition, num_episodes=args.episodes, seed=args.seed,
                          batch_size=args.batch_size, env_config=env_config, num_steps=args.steps,
                          out_dir=out_dir, num_videos=args.videos, verbose=True)
        print(json.dumps(result.summary), flush=True)


if __name__ == "__main__":
    main()
