"""Where training metrics go: ``metrics.jsonl`` (always), Weights & Biases / TensorBoard (on request), and the
``loss.png`` plot of a run."""

from __future__ import annotations

import json
import os
from pathlib import Path

from jaxact.files import atomic_write_text
from jaxact.models.train.config import TrainConfig, TrainConfigError

__all__ = ["METRICS_FILE", "PLOT_FILE", "MetricsSink", "NullSink", "read_metrics", "plot_metrics"]

METRICS_FILE = "metrics.jsonl"
PLOT_FILE = "loss.png"


class MetricsSink:
    """metrics.jsonl (always) plus the requested optional sinks."""

    def __init__(self, run_dir: Path, config: TrainConfig, resume_step: int | None, run_config: dict):
        self.path = run_dir / METRICS_FILE
        if resume_step is not None and self.path.exists():
            kept = [line for line in self.path.read_text().splitlines()
                    if line.strip() and json.loads(line).get("step", 0) <= resume_step]
            # drop entries the killed run logged after its last checkpoint
            atomic_write_text(self.path, "".join(line + "\n" for line in kept))
        self.file = open(self.path, "a", encoding="utf-8")
        self.wandb_run = None
        self.tensorboard = None
        if "wandb" in config.report_to:
            try:
                import wandb
            except ImportError as err:
                raise TrainConfigError("TrainConfig.report_to has 'wandb' but wandb is not installed "
                                       "(pip install wandb)") from err
            run_id_file = run_dir / "wandb_id.txt"
            run_id = run_id_file.read_text().strip() if run_id_file.exists() else wandb.util.generate_id()
            run_id_file.write_text(run_id)
            self.wandb_run = wandb.init(id=run_id, resume="allow", dir=str(run_dir), config=run_config)
        if "tensorboard" in config.report_to:
            try:
                from tensorboardX import SummaryWriter
            except ImportError as err:
                raise TrainConfigError("TrainConfig.report_to has 'tensorboard' but tensorboardX is not installed "
                                       "(pip install tensorboardX)") from err
            self.tensorboard = SummaryWriter(str(run_dir / "tensorboard"))

    def write(self, record: dict) -> None:
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        step = record["step"]
        scalars = {k: v for k, v in record.items() if k not in ("step", "split") and isinstance(v, (int, float))}
        if self.wandb_run is not None:
            self.wandb_run.log(scalars, step=step)
        if self.tensorboard is not None:
            for key, value in scalars.items():
                self.tensorboard.add_scalar(key, value, step)

    def close(self) -> None:
        self.file.close()
        if self.wandb_run is not None:
            self.wandb_run.finish()
        if self.tensorboard is not None:
            self.tensorboard.close()


class NullSink:
    """The metrics sink of processes other than 0 (only process 0 writes run files)."""

    def write(self, record: dict) -> None:
        """Drop the record: only process 0 writes metrics."""

    def close(self) -> None:
        """Nothing to close."""


def read_metrics(path: str | os.PathLike) -> list[dict]:
    """The records of a ``metrics.jsonl`` file."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def plot_metrics(metrics_path: str | os.PathLike, png_path: str | os.PathLike) -> Path:
    """Train loss and validation loss / MAE against the step, to a PNG (matplotlib, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_metrics(metrics_path)
    train = [r for r in records if r.get("split") == "train"]
    val = [r for r in records if r.get("split") == "val"]
    figure, (loss_axis, mae_axis) = plt.subplots(1, 2, figsize=(10, 4))
    if train:
        loss_axis.plot([r["step"] for r in train], [r["loss"] for r in train], label="train loss")
    if val and "val_loss" in val[0]:
        loss_axis.plot([r["step"] for r in val], [r["val_loss"] for r in val], "o-", label="val loss")
    loss_axis.set_xlabel("step")
    loss_axis.set_yscale("log" if train and min(r["loss"] for r in train) > 0 else "linear")
    if train and "mae" in train[0]:
        mae_axis.plot([r["step"] for r in train], [r["mae"] for r in train], label="train MAE")
    if val and "val_mae" in val[0]:
        mae_axis.plot([r["step"] for r in val], [r["val_mae"] for r in val], "o-", label="val MAE")
    mae_axis.set_xlabel("step")
    mae_axis.set_ylabel("MAE (raw units)")
    for axis in (loss_axis, mae_axis):
        if axis.get_legend_handles_labels()[0]:
            axis.legend()
    figure.tight_layout()
    png_path = Path(png_path)
    figure.savefig(png_path, dpi=100)
    plt.close(figure)
    return png_path
