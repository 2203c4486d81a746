"""Training checkpoints: an orbax ``CheckpointManager`` holding the whole ``TrainState`` and the loader position.

Layout under ``directory`` (one orbax step folder per saved step)::

    <step>/state/     params, constants (FrozenBN buffers), opt_state, step, rng   (orbax StandardSave)
    <step>/loader/    the loader's state_dict(), JSON                              (orbax JsonSave)
    <step>/meta/      train config, model type and config, early-stopping state    (orbax JsonSave)

Kept: the latest ``keep`` steps plus, with ``keep_best``, the step with the best ``val_mae`` (lowest). A step is
written to a temporary folder and renamed when complete, so a run killed mid-save leaves the previous steps intact
and ``restore`` picks the latest complete one. Restoring checks the saved tree against the expected one first and
raises ``CheckpointError`` naming the step folder and the mismatching entries; nothing is deleted on a failed
restore. The run's ``config.json`` and ``norm_stats.json`` (plain JSON) sit beside this folder (``fit`` writes
them).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers

__all__ = ["Checkpointer", "CheckpointError"]

ITEMS = ("state", "loader", "meta")
_STATE_FIELDS = ("params", "constants", "opt_state", "step", "rng")
# Training settings that change the numbers of a resumed run (steps, periods and loggers may change freely).
_NUMERIC_TRAIN_FIELDS = ("batch_size", "seed", "optimizer", "lr", "backbone_lr", "weight_decay", "betas", "adam_eps",
                         "grad_clip_norm", "compute_dtype", "data_parallel")


class CheckpointError(ValueError):
    """A checkpoint folder that cannot be used: corrupt, from another model, or not a checkpoint folder."""


def _state_to_tree(state) -> dict:
    return {name: getattr(state, name) for name in _STATE_FIELDS}


def _tree_to_state(template, tree):
    return template.replace(**{name: tree[name] for name in _STATE_FIELDS})


def _path_str(path) -> str:
    return "/".join(str(getattr(p, "key", getattr(p, "name", getattr(p, "idx", p)))) for p in path)


def _leaf_shapes(tree) -> dict[str, tuple]:
    leaves = jax.tree_util.tree_leaves_with_path(tree)
    return {_path_str(path): tuple(np.shape(leaf)) for path, leaf in leaves}


class _KeepLowest:
    """Preserve the checkpoint with the lowest ``metric`` (earliest on ties, as early stopping counts)."""

    def __init__(self, metric: str):
        self.metric = metric

    def should_preserve(self, checkpoints, *, context) -> list[bool]:
        del context
        scored = [(float(info.metrics[self.metric]), info.step) for info in checkpoints
                  if info.metrics and self.metric in info.metrics]
        best = min(scored)[1] if scored else None
        return [info.step == best for info in checkpoints]


class Checkpointer:
    """Save / restore ``TrainState`` + loader position + metadata with orbax (see the module docstring)."""

    def __init__(self, directory: str | Path, *, keep: int = 2, keep_best: bool = True, best_metric: str = "val_mae"):
        directory = Path(directory).absolute()
        if directory.exists() and not directory.is_dir():
            raise CheckpointError(f"{directory} exists and is not a folder; cannot hold checkpoints there")
        for entry in directory.iterdir() if directory.is_dir() else ():
            if entry.is_dir() and entry.name.isdigit() and not (entry / "_CHECKPOINT_METADATA").exists() \
                    and not (entry / "state").exists():
                raise CheckpointError(
                    f"{entry} looks like a step folder but holds no orbax checkpoint; {directory} is not a jaxact "
                    "checkpoint folder (choose another run_dir; nothing was changed)"
                )
        self.directory = directory
        self.best_metric = best_metric
        policies = [checkpoint_managers.LatestN(n=keep)]
        if keep_best:
            policies.append(_KeepLowest(best_metric))
        options = ocp.CheckpointManagerOptions(
            preservation_policy=checkpoint_managers.AnyPreservationPolicy(policies),
            # best_fn makes orbax write each step's metrics (BestN and best_step read them).
            best_fn=lambda metrics: float(metrics.get(best_metric, math.inf)),
            best_mode="min",
            create=True,
        )
        handlers = {"state": ocp.StandardCheckpointHandler(), "loader": ocp.JsonCheckpointHandler(),
                    "meta": ocp.JsonCheckpointHandler()}
        self._manager = ocp.CheckpointManager(directory, options=options, item_handlers=handlers)

    # ---- queries ----
    def all_steps(self) -> list[int]:
        return sorted(self._manager.all_steps())

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def best_step(self) -> int | None:
        """The kept step with the lowest ``best_metric`` (None when no saved step has it)."""
        scored = []
        for step in self.all_steps():
            metrics = self._manager.metrics(step)
            if metrics and self.best_metric in metrics:
                scored.append((float(metrics[self.best_metric]), step))
        return min(scored)[1] if scored else None  # earliest on ties, like _KeepLowest

    # ---- save / restore ----
    def save(self, step: int, state, *, loader_state: Mapping[str, Any] | None = None,
             metrics: Mapping[str, float] | None = None, meta: Mapping[str, Any] | None = None) -> bool:
        """Write step ``step`` (asynchronously; ``wait()`` blocks until it is on disk)."""
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(_state_to_tree(state)),
            loader=ocp.args.JsonSave(dict(loader_state) if loader_state is not None else {}),
            meta=ocp.args.JsonSave(dict(meta) if meta is not None else {}),
        )
        return self._manager.save(int(step), args=args, metrics=dict(metrics) if metrics else {})

    def restore(self, template, step: int | None = None, *, run_config: Mapping[str, Any] | None = None):
        """(state, loader_state or None, meta) of ``step`` (default: the latest), shaped like ``template``.

        ``template`` is a TrainState with the expected structure (e.g. a freshly created one). ``run_config``
        (``{"model_type", "model_config", "train_config"}``) is checked against the saved one: a different model
        raises ``CheckpointError``; different training settings only warn.
        """
        self.wait()
        steps = self.all_steps()
        if not steps:
            raise CheckpointError(f"{self.directory} holds no checkpoint")
        step = steps[-1] if step is None else int(step)
        if step not in steps:
            raise CheckpointError(f"{self.directory} has no step {step}; it has steps {steps}")
        step_dir = self.directory / str(step)
        try:
            meta_and_loader = self._manager.restore(
                step, args=ocp.args.Composite(loader=ocp.args.JsonRestore(), meta=ocp.args.JsonRestore())
            )
            saved_tree = self._manager.item_metadata(step)["state"]
        except Exception as err:  # orbax raises many types for unreadable folders
            raise CheckpointError(f"{step_dir}: cannot read the checkpoint ({type(err).__name__}: {err})") from err
        meta = dict(meta_and_loader["meta"] or {})
        if run_config is not None:
            self._check_run_config(step_dir, meta, run_config)
        expected_tree = _state_to_tree(template)
        self._check_structure(step_dir, saved_tree, expected_tree)
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, expected_tree)
        try:
            restored = self._manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
        except Exception as err:
            raise CheckpointError(f"{step_dir}: the state cannot be restored ({type(err).__name__}: {err})") from err
        loader_state = meta_and_loader["loader"] or None
        return _tree_to_state(template, restored["state"]), loader_state, meta

    @staticmethod
    def _check_structure(step_dir: Path, saved_tree, expected_tree) -> None:
        saved = _leaf_shapes(saved_tree)
        expected = _leaf_shapes(expected_tree)
        def params_first(key):  # the model's own entries say most; the optimizer's mirror them
            return (not key.startswith("params"), key)

        missing = sorted(set(expected) - set(saved), key=params_first)
        extra = sorted(set(saved) - set(expected), key=params_first)
        reshaped = sorted((k for k in set(saved) & set(expected) if saved[k] != expected[k]), key=params_first)
        if missing or extra or reshaped:
            details = []
            if missing:
                details.append(f"missing {missing[:4]}{' ...' if len(missing) > 4 else ''}")
            if extra:
                details.append(f"unexpected {extra[:4]}{' ...' if len(extra) > 4 else ''}")
            if reshaped:
                details.append("shape of " + ", ".join(f"{k} saved {saved[k]} expected {expected[k]}"
                                                       for k in reshaped[:4]))
            raise CheckpointError(f"{step_dir}: the checkpoint does not match this model/optimizer: "
                                  + "; ".join(details))

    @staticmethod
    def _check_run_config(step_dir: Path, meta: Mapping[str, Any], run_config: Mapping[str, Any]) -> None:
        for key in ("model_type", "model_config"):
            if key in meta and meta[key] != _jsonable(run_config.get(key)):
                raise CheckpointError(
                    f"{step_dir}: saved {key} {meta[key]!r} differs from this run's {_jsonable(run_config.get(key))!r}"
                )
        saved_train = meta.get("train_config", {})
        current = _jsonable(run_config.get("train_config", {}))
        changed = sorted(k for k in _NUMERIC_TRAIN_FIELDS if saved_train.get(k) != current.get(k))
        if changed:
            warnings.warn(f"resuming {step_dir} with changed training settings {changed}", stacklevel=3)

    def wait(self) -> None:
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.close()


def _jsonable(value):
    """What a value looks like after a JSON round trip (tuples -> lists)."""
    import json

    return json.loads(json.dumps(value, default=str))
