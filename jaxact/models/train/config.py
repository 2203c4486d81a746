"""Training settings: ``TrainConfig`` (frozen, saved as JSON beside checkpoints) and its presets."""

from __future__ import annotations

import dataclasses
import math

__all__ = ["TrainConfig", "TrainConfigError", "REPORTERS"]

REPORTERS = ("wandb", "tensorboard")


class TrainConfigError(ValueError):
    """A bad training setting (names the field and the value expected) or a requested logger not installed."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Training settings (saved as JSON beside checkpoints).

    steps: optimizer updates. batch_size: global batch (split over devices). seed: params init, dropout, VAE noise.
    optimizer: "adamw" (decoupled decay, LeRobot ACT) or "adam" (torch Adam; L2 decay in the gradient).
    lr / backbone_lr: learning rates (backbone: parameters under modules named ``backbone*``); constant schedule.
    weight_decay, betas, adam_eps: optimizer constants. grad_clip_norm: global-norm clip (None: off).
    compute_dtype: "float32" or "bfloat16" (fp32 master params either way).
    data_parallel: shard batches over all devices (one host: all local ones; else the first device only).
    log_every: train metrics to JSONL every N steps. eval_every / save_every: validation / checkpoint period.
    keep_checkpoints: the latest K checkpoints kept (plus the best by ``val_mae`` when ``keep_best``).
    early_stopping_patience: evaluations without a ``val_mae`` improvement > ``early_stopping_min_delta``
        before stopping (None: never stop early). val_max_batches: cap on batches per evaluation (None: all).
    report_to: extra metric sinks, any of "wandb", "tensorboard" (must be installed).
    """

    steps: int = 100_000
    batch_size: int = 8
    seed: int = 1000
    optimizer: str = "adamw"
    lr: float = 1e-5
    backbone_lr: float = 1e-5
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    adam_eps: float = 1e-8
    grad_clip_norm: float | None = 10.0
    compute_dtype: str = "float32"
    data_parallel: bool = True
    log_every: int = 200
    eval_every: int = 5_000
    save_every: int = 20_000
    keep_checkpoints: int = 2
    keep_best: bool = True
    early_stopping_patience: int | None = None
    early_stopping_min_delta: float = 0.0
    val_max_batches: int | None = None
    report_to: tuple[str, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        object.__setattr__(self, "report_to", tuple(self.report_to))
        for name in ("steps", "batch_size", "log_every", "eval_every", "save_every", "keep_checkpoints"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise TrainConfigError(f"TrainConfig.{name} must be an int >= 1, got {value!r}")
        if self.optimizer not in ("adamw", "adam"):
            raise TrainConfigError(f"TrainConfig.optimizer must be 'adamw' or 'adam', got {self.optimizer!r}")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise TrainConfigError(
                f"TrainConfig.compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}"
            )
        for name in ("lr", "backbone_lr"):  # 0 would train nothing; nan / inf diverge at once
            if not 0 < float(getattr(self, name)) < math.inf:
                raise TrainConfigError(f"TrainConfig.{name} must be a finite number > 0, got {getattr(self, name)!r}")
        for name in ("weight_decay", "adam_eps"):
            if not 0 <= float(getattr(self, name)) < math.inf:
                raise TrainConfigError(f"TrainConfig.{name} must be a finite number >= 0, got {getattr(self, name)!r}")
        if self.grad_clip_norm is not None and not self.grad_clip_norm > 0:
            raise TrainConfigError(f"TrainConfig.grad_clip_norm must be > 0 or None, got {self.grad_clip_norm!r}")
        if self.early_stopping_patience is not None and self.early_stopping_patience < 1:
            raise TrainConfigError(
                f"TrainConfig.early_stopping_patience must be >= 1 or None, got {self.early_stopping_patience!r}"
            )
        unknown = [r for r in self.report_to if r not in REPORTERS]
        if unknown:
            raise TrainConfigError(f"TrainConfig.report_to: unknown {unknown}; expected any of {REPORTERS}")

    @classmethod
    def act_study(cls, **overrides) -> "TrainConfig":
        """LeRobot's ACT preset: AdamW lr 1e-5 (backbone 1e-5), wd 1e-4, clip 10, batch 8, 100k steps, seed 1000."""
        return dataclasses.replace(cls(), **overrides)

    @classmethod
    def bc_study(cls, **overrides) -> "TrainConfig":
        """The study's BC: Adam lr 1e-5, batch 32, clip 10, early stopping on val MAE.

        The study gives no step budget, evaluation period or patience: 50k steps at most, validation every 500
        steps and a patience of 10 evaluations are this library's choices.
        """
        base = dict(optimizer="adam", lr=1e-5, backbone_lr=1e-5, weight_decay=0.0, batch_size=32, steps=50_000,
                    eval_every=500, save_every=500, early_stopping_patience=10, log_every=100)
        base.update(overrides)
        return cls(**base)

    @classmethod
    def small_cnn_cpu(cls, **overrides) -> "TrainConfig":
        """The small CNN's CPU preset: AdamW lr 5e-4 (encoders too), wd 1e-4, clip 10, batch 32, 5k steps."""
        base = dict(lr=5e-4, backbone_lr=5e-4, batch_size=32, steps=5_000, eval_every=1_000, save_every=5_000,
                    log_every=100)
        base.update(overrides)
        return cls(**base)

    def replace(self, **changes) -> "TrainConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
