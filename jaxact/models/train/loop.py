"""``fit``: the training loop (steps, validation, early stopping, checkpoints with exact resume, metrics, progress)."""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
from collections.abc import Callable, Iterable, Mapping
import os
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxact.models.train.config import TrainConfig, TrainConfigError
from jaxact.models.train.metrics import PLOT_FILE, MetricsSink, NullSink, plot_metrics, read_metrics
from jaxact.models.train.optimizer import make_optimizer
from jaxact.models.train.step import (FINITE, TrainState, _Sharded, create_train_state, evaluate, make_eval_step,
                                      make_mesh, make_train_step)

__all__ = ["CHECKPOINT_DIR", "FitResult", "TrainingDivergedError", "fit"]

CHECKPOINT_DIR = "checkpoints"


class TrainingDivergedError(RuntimeError):
    """The loss or the gradients of a training step were not finite (NaN or inf): the run stopped there."""


class _DivergenceCheck:
    """The steps' ``finite`` flags since the last check, read back only where ``fit`` syncs anyway (logging,
    validation, checkpoints): no host round trip per step."""

    def __init__(self):
        self.pending: list[tuple[int, dict[str, jax.Array]]] = []

    def add(self, step: int, metrics: dict[str, jax.Array]) -> None:
        self.pending.append((step, {k: metrics[k] for k in (FINITE, "loss", "grad_norm")}))

    def check(self, config: TrainConfig, checkpointer) -> None:
        """Raise ``TrainingDivergedError`` naming the first non-finite step since the last check."""
        pending, self.pending = jax.device_get(self.pending), []
        for step, flags in pending:
            if not bool(flags[FINITE]):
                checkpointer.wait()
                last = checkpointer.latest_step()
                kept = (f"the last checkpoint, step {last}, holds the finite state before it" if last is not None
                        else "no checkpoint was written before it")
                raise TrainingDivergedError(
                    f"step {step}: the loss or the gradients are not finite (loss {float(flags['loss'])}, grad norm "
                    f"{float(flags['grad_norm'])}); training stopped and saved nothing of it: {kept}. The run "
                    f"diverged: lower TrainConfig.lr (now {config.lr:g}, backbone {config.backbone_lr:g}) or check "
                    "the data for NaN / inf values")


@dataclasses.dataclass
class FitResult:
    """What ``fit`` did: the final state, the step it stopped at, the best validation MAE and its step."""

    state: TrainState
    step: int
    stopped_early: bool
    best_step: int | None
    best_val_mae: float | None
    run_dir: Path
    checkpointer: Any

    def best_variables(self) -> dict:
        """Variables of the best checkpoint by val MAE (the final state's when there was no validation)."""
        if self.best_step is None:
            return jax.device_get(self.state.variables())
        state, _, _ = self.checkpointer.restore(self.state, step=self.best_step)
        return jax.device_get(state.variables())


def fit(
    config: TrainConfig,
    loss_fn: Callable,
    variables: Mapping[str, Any],
    train_data: Iterable[Mapping[str, Any]],
    *,
    run_dir: str | os.PathLike,
    val_data: Iterable[Mapping[str, Any]] | None = None,
    norm_stats: Mapping[str, Mapping[str, Any]] | None = None,
    model_type: str | None = None,
    model_config: Any = None,
    resume: bool | int = False,
    control_hz: float | None = None,
    progress: bool = True,
    on_step: Callable[[int, TrainState], None] | None = None,
    should_stop: Callable[[int], bool] | None = None,
) -> FitResult:
    """Train ``config.steps`` updates (or until early stopping) and checkpoint under ``run_dir``.

    train_data: an iterable of batches; iterated again when it ends (epochs). If it has ``state_dict`` /
        ``load_state_dict`` (``jaxact.data.Loader``), its position is checkpointed and restored.
    val_data: re-iterated for every evaluation (one finite pass each, capped by ``val_max_batches``).
    resume: True continues from the newest intact checkpoint in ``run_dir`` (exactly: step, optimizer, RNG, data
        order), skipping newer corrupt ones with a warning (``Checkpointer.resume``); an int N continues from step
        N. Without it, a ``run_dir`` that already holds checkpoints is refused (nothing is overwritten).
    on_step: called as ``on_step(step, state)`` after every step (and its checkpoint, if any).
    control_hz: the training data's rate (its fps), written to ``config.json`` for the policies made from the run.
    should_stop: asked ``should_stop(step)`` after every step; True checkpoints that step and returns (a time
        budget; ``resume=True`` continues from there).
    A step whose loss or gradients are not finite stops the run with ``TrainingDivergedError`` at the next
    logging, validation or checkpoint step (no checkpoint of it is written; the earlier ones stay).
    """
    from jaxact.models.checkpoint import Checkpointer

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    run_config = {
        "train_config": config.to_dict(),
        "model_type": model_type,
        "model_config": dataclasses.asdict(model_config) if dataclasses.is_dataclass(model_config) else model_config,
        "control_hz": None if control_hz is None else float(control_hz),
    }
    checkpointer = Checkpointer(run_dir / CHECKPOINT_DIR, keep=config.keep_checkpoints, keep_best=config.keep_best)
    optimizer = make_optimizer(config)
    mesh = make_mesh(config.data_parallel)
    if config.batch_size % mesh.devices.size:
        raise TrainConfigError(
            f"TrainConfig.batch_size={config.batch_size} is not divisible by the {mesh.devices.size} devices; "
            "choose a multiple or set data_parallel=False"
        )
    sharded = _Sharded(mesh)
    state = create_train_state(variables, optimizer, config.seed)
    existing = checkpointer.latest_step()
    early = {"best_val_mae": None, "best_step": None, "evals_without_improvement": 0}
    resume_step_asked = None if isinstance(resume, bool) or resume is None else int(resume)
    if existing is not None and (resume is False or resume is None):
        checkpointer.close()
        raise TrainConfigError(
            f"{checkpointer.directory} already holds checkpoints (latest step {existing}); pass resume=True to "
            "continue that run, or choose another run_dir"
        )
    if existing is None and resume_step_asked is not None:
        checkpointer.close()
        raise TrainConfigError(f"resume={resume_step_asked}: {checkpointer.directory} holds no checkpoint")
    resume_step = None
    if existing is not None:
        state, loader_state, meta = checkpointer.resume(state, step=resume_step_asked, run_config=run_config)
        resume_step = int(state.step)
        early.update(meta.get("early_stopping", {}))
        if loader_state is not None:
            if not hasattr(train_data, "load_state_dict"):
                raise TrainConfigError("the checkpoint holds a loader position but train_data has no load_state_dict")
            train_data.load_state_dict(loader_state)
    primary = jax.process_index() == 0  # multi-process: run files are written once (orbax coordinates its own)
    if norm_stats is not None and primary:
        from jaxact.data.stats import save_norm_stats

        save_norm_stats(run_dir / "norm_stats.json", norm_stats)
    if primary:
        (run_dir / "config.json").write_text(json.dumps(run_config, indent=2, default=str) + "\n")

    if val_data is None and config.early_stopping_patience is not None:
        warnings.warn("TrainConfig.early_stopping_patience is set but there is no val_data: training runs all "
                      f"{config.steps} steps (give a validation split to stop early)", stacklevel=2)
    train_step = make_train_step(loss_fn, optimizer, mesh=mesh, compute_dtype=config.compute_dtype)
    eval_step = make_eval_step(loss_fn) if val_data is not None else None
    sink = MetricsSink(run_dir, config, resume_step, run_config) if primary else NullSink()
    state = sharded.put_state(state)
    step = int(state.step)
    stopped_early = False
    bar = None
    if progress and primary:
        from tqdm.auto import tqdm

        bar = tqdm(total=config.steps, initial=step, desc="train", unit="step", dynamic_ncols=True)
    window: list[dict[str, jax.Array]] = []
    window_start = time.perf_counter()
    divergence = _DivergenceCheck()
    try:
        batches = iter(train_data)
        while step < config.steps:
            try:
                batch = next(batches)
            except StopIteration:
                batches = iter(train_data)
                batch = next(batches)
            device_batch, size = sharded.put_batch(batch)
            if size != config.batch_size:
                raise TrainConfigError(f"train batch has {size} samples; TrainConfig.batch_size is "
                                       f"{config.batch_size} (use drop_last=True on the loader)")
            state, metrics = train_step(state, device_batch)
            step += 1
            divergence.add(step, metrics)
            window.append(metrics)  # device scalars: read back only when logging (no sync per step)
            if step % config.log_every == 0 or step == config.steps:
                host = jax.device_get(window)
                means = {key: float(np.mean([m[key] for m in host])) for key in host[0] if key != FINITE}
                means["param_norm"] = float(train_step.param_norm(state))  # at this step, not a window mean
                elapsed = time.perf_counter() - window_start
                sink.write({"step": step, "split": "train", **means,
                            "steps_per_s": len(host) / max(elapsed, 1e-9)})
                if bar is not None:
                    bar.set_postfix(loss=f"{means['loss']:.4g}", refresh=False)
                window, window_start = [], time.perf_counter()
                divergence.check(config, checkpointer)
            val_metrics = None
            if eval_step is not None and (step % config.eval_every == 0 or step == config.steps):
                divergence.check(config, checkpointer)
                val_metrics = evaluate(eval_step, state, val_data, mesh=mesh, max_batches=config.val_max_batches)
                improved = "val_mae" in val_metrics and (
                    early["best_val_mae"] is None
                    or val_metrics["val_mae"] < early["best_val_mae"] - config.early_stopping_min_delta
                )
                if improved:
                    early.update(best_val_mae=val_metrics["val_mae"], best_step=step, evals_without_improvement=0)
                else:
                    early["evals_without_improvement"] += 1
                sink.write({"step": step, "split": "val", **val_metrics, "best_val_mae": early["best_val_mae"]})
                if "val_mae" not in val_metrics and config.early_stopping_patience is not None:
                    raise TrainConfigError("early stopping needs a 'mae' metric from the loss function; it returned "
                                           f"{sorted(k[4:] for k in val_metrics)}")
                if (config.early_stopping_patience is not None
                        and early["evals_without_improvement"] >= config.early_stopping_patience):
                    stopped_early = True
            stop_requested = should_stop is not None and bool(should_stop(step))
            if (step % config.save_every == 0 or val_metrics is not None or step == config.steps or stopped_early
                    or stop_requested):
                divergence.check(config, checkpointer)  # no checkpoint of a diverged state
                checkpointer.save(
                    step,
                    state,
                    loader_state=train_data.state_dict() if hasattr(train_data, "state_dict") else None,
                    metrics=val_metrics,
                    meta={**run_config, "early_stopping": early},
                )
            if bar is not None:
                bar.update(1)
            if on_step is not None:
                on_step(step, state)
            if stopped_early or stop_requested:
                break
    finally:
        if bar is not None:
            bar.close()
        checkpointer.wait()
        sink.close()
    if primary and any(True for _ in read_metrics(sink.path)):
        plot_metrics(sink.path, run_dir / PLOT_FILE)
    return FitResult(state=state, step=step, stopped_early=stopped_early, best_step=early["best_step"],
                     best_val_mae=early["best_val_mae"], run_dir=run_dir, checkpointer=checkpointer)
