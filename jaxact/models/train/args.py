"""The command-line flags the training examples share, and turning them into a ``TrainConfig``."""

from __future__ import annotations

from jaxact.models.train.config import TrainConfig

__all__ = ["add_train_arguments", "train_config_from_args", "resume_from_args", "split_from_args"]


def add_train_arguments(parser, preset: TrainConfig) -> None:
    """The command-line flags shared by ``examples/train_*.py``; defaults are ``preset``'s."""
    parser.add_argument("dataset", help="a LeRobotDataset folder (v3.0 or v2.1)")
    parser.add_argument("--run-dir", required=True, help="checkpoints, metrics.jsonl, loss.png, policy/")
    parser.add_argument("--steps", type=int, default=preset.steps)
    parser.add_argument("--batch-size", type=int, default=preset.batch_size)
    parser.add_argument("--lr", type=float, default=preset.lr)
    parser.add_argument("--backbone-lr", type=float, default=None, help="default: --lr")
    parser.add_argument("--eval-every", type=int, default=preset.eval_every)
    parser.add_argument("--save-every", type=int, default=preset.save_every)
    parser.add_argument("--log-every", type=int, default=preset.log_every)
    parser.add_argument("--keep", type=int, default=preset.keep_checkpoints, help="latest checkpoints kept")
    parser.add_argument("--patience", type=int, default=preset.early_stopping_patience,
                        help="evaluations without a val MAE improvement before stopping")
    parser.add_argument("--split", type=float, nargs=3, default=(0.8, 0.1, 0.1), metavar=("TRAIN", "VAL", "TEST"),
                        help="episode split: fractions summing to 1, or whole-number episode counts")
    parser.add_argument("--seed", type=int, default=preset.seed)
    parser.add_argument("--bf16", action="store_true", help="bfloat16 compute, float32 master params")
    parser.add_argument("--single-device", action="store_true", help="do not shard batches over local devices")
    parser.add_argument("--wandb", action="store_true", help="also log to Weights & Biases (must be installed)")
    parser.add_argument("--tensorboard", action="store_true", help="also log to TensorBoard (tensorboardX)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --run-dir from its newest intact checkpoint")
    parser.add_argument("--resume-step", type=int, default=None, metavar="N",
                        help="continue the run in --run-dir from its checkpoint of step N (newer steps are moved "
                             "aside, not deleted)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--cache-dir", default=None, help="memory-map the decoded frames here instead of RAM")


def train_config_from_args(preset: TrainConfig, args) -> TrainConfig:
    """``preset`` with the flags of ``add_train_arguments`` applied."""
    return preset.replace(
        steps=args.steps, batch_size=args.batch_size, lr=args.lr,
        backbone_lr=args.lr if args.backbone_lr is None else args.backbone_lr,
        eval_every=args.eval_every, save_every=args.save_every, log_every=args.log_every,
        keep_checkpoints=args.keep, early_stopping_patience=args.patience, seed=args.seed,
        compute_dtype="bfloat16" if args.bf16 else "float32", data_parallel=not args.single_device,
        report_to=tuple(name for name, on in (("wandb", args.wandb), ("tensorboard", args.tensorboard)) if on),
    )


def resume_from_args(args) -> bool | int:
    """``fit``'s ``resume`` from ``--resume`` / ``--resume-step N``."""
    return args.resume_step if args.resume_step is not None else args.resume


def split_from_args(values) -> tuple:
    """--split 0.8 0.1 0.1 (fractions) or --split 40 5 5 (counts)."""
    if all(float(v).is_integer() for v in values) and sum(values) > 1.5:
        return tuple(int(v) for v in values)
    return tuple(float(v) for v in values)
