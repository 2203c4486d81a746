"""Training checkpoints: an orbax ``CheckpointManager`` holding the whole ``TrainState`` and the loader position.

Layout under ``directory`` (one orbax step folder per saved step)::

    <step>/state/              params, constants (FrozenBN buffers), opt_state, step, rng   (orbax StandardSave)
    <step>/loader/             the loader's state_dict(), JSON                              (orbax JsonSave)
    <step>/meta/               train config, model type and config, early-stopping state    (orbax JsonSave)
    <step>/metrics/            the step's validation metrics (orbax's, for the best step)
    <step>/jaxact_files.json   the size and SHA-256 of every other file of the step, written once orbax has
                               finished the step (at the next save, ``wait`` or ``close``)

Kept: the latest ``keep`` steps plus, with ``keep_best``, the step with the best ``val_mae`` (lowest). A step is
written to a temporary folder and renamed when complete, so a run killed mid-save leaves the previous steps intact.

Corrupt steps. Before a step is read, its files are checked against ``jaxact_files.json`` (a step without one, e.g.
cut off right after orbax finished it, is checked by what orbax and the JSON files say); a deleted, truncated or
damaged file, a step whose tree metadata is gone, or a state holding NaN values raises ``CorruptCheckpointError``
naming the step folder, the file and the fault (never a TensorStore dump). ``restore`` reads one step and never
changes anything. ``resume`` (what ``fit(..., resume=...)`` calls) restores the newest intact step, warning about
each newer corrupt one it skips, or exactly the step asked for; steps newer than the one resumed from are moved
aside, never deleted (``<step>.corrupt``, or ``<step>.superseded`` for intact ones newer than an asked-for step),
so the continuing run writes its own steps and orbax's retention never counts, overwrites or removes them. A
step whose ``metrics`` file is unreadable (orbax could not even list the folder) is moved to ``<step>.corrupt``
when the folder is opened. A model that differs from the saved one raises ``CheckpointError`` naming the step
folder and the mismatching entries (no fallback: every step would differ). The run's ``config.json`` and
``norm_stats.json`` (plain JSON) sit beside this folder (``fit`` writes them).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers

from jaxact.files import atomic_write_text

__all__ = ["Checkpointer", "CheckpointError", "CorruptCheckpointError", "FILES_MANIFEST"]

ITEMS = ("state", "loader", "meta")
FILES_MANIFEST = "jaxact_files.json"
CORRUPT_SUFFIX = ".corrupt"
SUPERSEDED_SUFFIX = ".superseded"
_STATE_FIELDS = ("params", "constants", "opt_state", "step", "rng")
# Training settings that change the numbers of a resumed run (steps, periods and loggers may change freely).
_NUMERIC_TRAIN_FIELDS = ("batch_size", "seed", "optimizer", "lr", "backbone_lr", "weight_decay", "betas", "adam_eps",
                         "grad_clip_norm", "compute_dtype", "data_parallel")
# JSON files orbax reads to restore a step (its checkpoint format): checked first, so a bad one is named.
_JSON_FILES = ("loader/metadata", "meta/metadata", "state/_METADATA", "state/_sharding")
_JSON_GLOBS = ("state/array_metadatas/*",)
_METRICS_FILE = "metrics/metrics"
# TensorStore status codes, as what they say about the file they name.
_STATUS_FAULTS = {"NOT_FOUND": "missing", "OUT_OF_RANGE": "truncated", "DATA_LOSS": "damaged (does not decode)",
                  "FAILED_PRECONDITION": "unreadable", "INVALID_ARGUMENT": "unreadable"}


class CheckpointError(ValueError):
    """A checkpoint folder that cannot be used: corrupt, from another model, or not a checkpoint folder."""


class CorruptCheckpointError(CheckpointError):
    """A step folder whose files are missing, truncated or damaged; ``step``, ``step_dir`` and ``fault`` say which."""

    def __init__(self, step_dir: Path, fault: str):
        self.step_dir = Path(step_dir)
        self.step = int(self.step_dir.name)
        self.fault = fault
        super().__init__(f"{self.step_dir}: checkpoint step {self.step} is corrupt: {fault}")


def _state_to_tree(state) -> dict:
    return {name: getattr(state, name) for name in _STATE_FIELDS}


def _tree_to_state(template, tree):
    return template.replace(**{name: tree[name] for name in _STATE_FIELDS})


def _path_str(path) -> str:
    return "/".join(str(getattr(p, "key", getattr(p, "name", getattr(p, "idx", p)))) for p in path)


def _leaf_shapes(tree) -> dict[str, tuple]:
    leaves = jax.tree_util.tree_leaves_with_path(tree)
    return {_path_str(path): tuple(np.shape(leaf)) for path, leaf in leaves}


def _sha256(path: Path) -> str:
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


def _step_files(step_dir: Path) -> dict[str, dict[str, Any]]:
    """{relative path: {"bytes", "sha256"}} of every file of a step folder but jaxact's own list."""
    files = {}
    for path in sorted(p for p in step_dir.rglob("*") if p.is_file()):
        relative = path.relative_to(step_dir).as_posix()
        if not relative.startswith(FILES_MANIFEST):
            files[relative] = {"bytes": path.stat().st_size, "sha256": _sha256(path)}
    return files


def _summarise(faults: list[str]) -> str:
    return "; ".join(faults[:4]) + (f"; and {len(faults) - 4} more" if len(faults) > 4 else "")


def _describe_read_error(step_dir: Path, err: BaseException) -> str:
    """One line saying which file is bad and how, from orbax's / TensorStore's exception chain."""
    chain, seen = [], set()
    while err is not None and id(err) not in seen and len(chain) < 16:
        seen.add(id(err))
        chain.append(err)
        err = err.__cause__ or err.__context__
    messages = [str(e) for e in chain]
    status = next((m for m in messages if re.match(r"^[A-Z_]+: ", m)), None)
    text = status if status is not None else f"{type(chain[-1]).__name__}: {messages[-1]}"
    for marker in (" [tensorstore_spec", " See full TensorStore details", "\n"):
        text = text.split(marker)[0]
    prefix = str(step_dir) + os.sep
    named = re.findall(r'(?:local file "|File )' + re.escape(prefix) + r'([^"\s]*?)(?:"|\.? not found|$)', text)
    array = re.search(r'Error reading "([^"/]+)[^"]*" in OCDBT database', text)
    text = text.replace(prefix, "")
    if len(text) > 300:
        text = text[:300] + " ..."
    code = text.split(":")[0] if status is not None else None
    if isinstance(chain[-1], FileNotFoundError) or code in _STATUS_FAULTS:
        files = [name for name in named if not name.endswith("/")]
        if files:
            what = files[-1]
        elif named:
            what = named[-1].rstrip("/") + (f" (array {array.group(1)})" if array else "")
        else:
            what = "a file"
        return f"{what} is {_STATUS_FAULTS.get(code, 'missing')} ({text})"
    return text


def _sync_processes(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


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
    """Save / restore / resume ``TrainState`` + loader position + metadata with orbax (see the module docstring)."""

    def __init__(self, directory: str | Path, *, keep: int = 2, keep_best: bool = True, best_metric: str = "val_mae"):
        directory = Path(directory).absolute()
        if directory.exists() and not directory.is_dir():
            raise CheckpointError(f"{directory} exists and is not a folder; cannot hold checkpoints there")
        for entry in sorted(directory.iterdir()) if directory.is_dir() else ():
            ours = ("_CHECKPOINT_METADATA", FILES_MANIFEST, *ITEMS)  # any of them: a step, maybe a damaged one
            if entry.is_dir() and entry.name.isdigit() and not any((entry / name).exists() for name in ours):
                raise CheckpointError(
                    f"{entry} looks like a step folder but holds no orbax checkpoint; {directory} is not a jaxact "
                    "checkpoint folder (choose another run_dir; nothing was changed)"
                )
        self.directory = directory
        self.best_metric = best_metric
        self._unsealed: list[int] = []  # steps saved here whose file list is not written yet
        self._set_aside_unreadable_metrics()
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

    def step_dir(self, step: int) -> Path:
        """The folder of step ``step``."""
        return self.directory / str(int(step))

    # ---- save ----
    def save(self, step: int, state, *, loader_state: Mapping[str, Any] | None = None,
             metrics: Mapping[str, float] | None = None, meta: Mapping[str, Any] | None = None) -> bool:
        """Write step ``step`` (asynchronously; ``wait()`` blocks until it is on disk)."""
        self.wait()  # orbax waits for the previous save here anyway; then its file list is written
        args = ocp.args.Composite(
            state=ocp.args.StandardSave(_state_to_tree(state)),
            loader=ocp.args.JsonSave(dict(loader_state) if loader_state is not None else {}),
            meta=ocp.args.JsonSave(dict(meta) if meta is not None else {}),
        )
        saved = self._manager.save(int(step), args=args, metrics=dict(metrics) if metrics else {})
        if saved:
            self._unsealed.append(int(step))
        return saved

    def _seal(self) -> None:
        """Write ``jaxact_files.json`` into each finished step saved by this Checkpointer (process 0 only)."""
        steps, self._unsealed = self._unsealed, []
        if jax.process_index() != 0:
            return
        for step in steps:
            step_dir = self.step_dir(step)
            if not step_dir.is_dir() or (step_dir / FILES_MANIFEST).exists():
                continue  # removed by the retention policy already
            atomic_write_text(step_dir / FILES_MANIFEST,
                                    json.dumps({"format": 1, "files": _step_files(step_dir)}, indent=1) + "\n")

    # ---- integrity ----
    def verify(self, step: int) -> bool:
        """Check step ``step``'s files against its ``jaxact_files.json``; True if they are as written, False if the
        step has no such list (nothing to compare with). A missing, truncated or changed file raises
        ``CorruptCheckpointError`` naming it."""
        step_dir = self.step_dir(step)
        manifest = step_dir / FILES_MANIFEST
        if not manifest.exists():
            return False
        try:
            files = json.loads(manifest.read_text())["files"]
            entries = [(str(rel), int(entry["bytes"]), str(entry["sha256"])) for rel, entry in files.items()]
        except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError, AttributeError) as err:
            raise CorruptCheckpointError(step_dir, f"{FILES_MANIFEST} (the sizes and SHA-256 of the step's files) "
                                                   f"is unreadable ({type(err).__name__}: {err})") from None
        faults = []
        for relative, size, digest in entries:
            path = step_dir / relative
            if not path.is_file():
                faults.append(f"{relative} is missing")
                continue
            found = path.stat().st_size
            if found < size:
                faults.append(f"{relative} is truncated ({found} of {size} bytes)")
            elif found > size:
                faults.append(f"{relative} has {found} bytes, {size} were written")
            elif _sha256(path) != digest:
                faults.append(f"{relative} is damaged (its bytes differ from those written: SHA-256 mismatch)")
        if faults:
            raise CorruptCheckpointError(step_dir, _summarise(faults))
        return True

    @staticmethod
    def _check_json_files(step_dir: Path) -> None:
        """The JSON files orbax reads, parsed first so that a bad one is named (not a JSONDecodeError)."""
        paths = [step_dir / name for name in _JSON_FILES]
        paths += [path for pattern in _JSON_GLOBS for path in sorted(step_dir.glob(pattern))]
        faults = []
        for path in paths:
            if not path.is_file():
                continue  # orbax says whether it needs it
            try:
                json.loads(path.read_bytes().decode("utf-8"))
            except (UnicodeDecodeError, ValueError) as err:
                kind = "truncated or damaged" if isinstance(err, ValueError) else "damaged (not UTF-8 text)"
                faults.append(f"{path.relative_to(step_dir).as_posix()} is {kind}: not valid JSON ({err})")
        if faults:
            raise CorruptCheckpointError(step_dir, _summarise(faults))

    def _set_aside_unreadable_metrics(self) -> None:
        """orbax reads every step's metrics when it opens the folder and fails on a bad one: move such steps aside."""
        if not self.directory.is_dir():
            return
        for entry in sorted(self.directory.iterdir()):
            metrics = entry / _METRICS_FILE
            if not (entry.is_dir() and entry.name.isdigit() and metrics.is_file()):
                continue
            try:
                if not isinstance(json.loads(metrics.read_bytes().decode("utf-8")), dict):
                    raise ValueError("not a JSON object")
            except (UnicodeDecodeError, ValueError) as err:
                fault = CorruptCheckpointError(entry, f"{_METRICS_FILE} is not valid JSON ({err})")
                aside = self._move_aside([int(entry.name)], CORRUPT_SUFFIX)
                warnings.warn(f"{fault}; moved to {aside[0]} (nothing deleted)", stacklevel=3)

    def _move_aside(self, steps: list[int], suffix: str) -> list[Path]:
        """Rename step folders to ``<step><suffix>`` (``.2``, ``.3`` ... if taken); orbax no longer lists them.

        Several processes (each has decided the same from the same files) meet before process 0 renames and after.
        """
        targets = []
        for step in steps:
            source = self.step_dir(step)
            target, index = source.with_name(f"{step}{suffix}"), 1
            while target.exists():
                index += 1
                target = source.with_name(f"{step}{suffix}.{index}")
            targets.append(target)
        _sync_processes(f"jaxact_checkpoint_decided_{suffix}_{'_'.join(map(str, steps))}")
        if jax.process_index() == 0:
            for step, target in zip(steps, targets):
                os.rename(self.step_dir(step), target)
        _sync_processes(f"jaxact_checkpoint_moved_{suffix}_{'_'.join(map(str, steps))}")
        if hasattr(self, "_manager"):
            self._manager.reload()
        return targets

    # ---- restore / resume ----
    def restore(self, template, step: int | None = None, *, run_config: Mapping[str, Any] | None = None):
        """(state, loader_state or None, meta) of ``step`` (default: the latest), shaped like ``template``.

        ``template`` is a TrainState with the expected structure (e.g. a freshly created one). ``run_config``
        (``{"model_type", "model_config", "train_config"}``) is checked against the saved one: a different model
        raises ``CheckpointError``; different training settings only warn. A corrupt step raises
        ``CorruptCheckpointError`` (``resume`` falls back to the newest intact step instead). Changes nothing.
        """
        self.wait()
        steps = self.all_steps()
        if not steps:
            raise CheckpointError(f"{self.directory} holds no checkpoint")
        step = steps[-1] if step is None else int(step)
        if step not in steps:
            raise CheckpointError(f"{self.directory} has no step {step}; it has steps {steps}")
        return self._restore_step(template, step, run_config)

    def resume(self, template, step: int | None = None, *, run_config: Mapping[str, Any] | None = None):
        """``restore`` for continuing a run: the newest intact step (or exactly ``step``).

        Each newer corrupt step is skipped with a warning naming it and its fault, and moved to
        ``<step>.corrupt``; with ``step`` given, newer steps are moved to ``<step>.superseded``. Nothing is deleted.
        Raises ``CheckpointError`` when no step is intact (listing each one's fault) or the model differs.
        """
        self.wait()
        steps = self.all_steps()
        if not steps:
            raise CheckpointError(f"{self.directory} holds no checkpoint")
        if step is not None:
            step = int(step)
            if step not in steps:
                raise CheckpointError(f"{self.directory} has no step {step}; it has steps {steps}")
            restored = self._restore_step(template, step, run_config)
            newer = [s for s in steps if s > step]
            if newer:
                aside = self._move_aside(newer, SUPERSEDED_SUFFIX)
                warnings.warn(f"resuming {self.step_dir(step)} as asked: the newer steps {newer} were moved to "
                              f"{[str(p) for p in aside]} (nothing deleted)", stacklevel=2)
            return restored
        skipped: list[CorruptCheckpointError] = []
        for candidate in reversed(steps):
            try:
                restored = self._restore_step(template, candidate, run_config)
            except CorruptCheckpointError as err:
                skipped.append(err)
                continue
            if skipped:
                aside = self._move_aside([err.step for err in skipped], CORRUPT_SUFFIX)
                for err, target in zip(skipped, aside):
                    warnings.warn(f"{err}; resuming from step {candidate}, the newest intact checkpoint, instead "
                                  f"(step {err.step} was moved to {target}; nothing deleted)", stacklevel=2)
            return restored
        raise CheckpointError(f"{self.directory}: no intact checkpoint to resume from: "
                              + "; ".join(str(err) for err in skipped))

    def _restore_step(self, template, step: int, run_config: Mapping[str, Any] | None):
        step_dir = self.step_dir(step)
        verified = self.verify(step)
        self._check_json_files(step_dir)
        try:
            meta_and_loader = self._manager.restore(
                step, args=ocp.args.Composite(loader=ocp.args.JsonRestore(), meta=ocp.args.JsonRestore())
            )
            saved_tree = self._manager.item_metadata(step)["state"]
        except Exception as err:  # orbax raises many types for unreadable folders
            raise self._read_error(step_dir, err, verified) from err
        if saved_tree is None:
            raise CorruptCheckpointError(step_dir, "state/_METADATA is missing (orbax's record of the saved arrays)")
        meta, loader_state = meta_and_loader["meta"], meta_and_loader["loader"]
        for name, value in (("meta", meta), ("loader", loader_state)):
            if value is not None and not isinstance(value, dict):
                raise CorruptCheckpointError(step_dir, f"{name}/metadata holds {type(value).__name__} "
                                                       f"{value!r:.60}, not a JSON object")
        meta = dict(meta or {})
        if run_config is not None:
            self._check_run_config(step_dir, meta, run_config)
        expected_tree = _state_to_tree(template)
        self._check_structure(step_dir, saved_tree, expected_tree)
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, expected_tree)
        try:
            restored = self._manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
        except Exception as err:
            raise self._read_error(step_dir, err, verified) from err
        self._check_finite(step_dir, restored["state"])
        return _tree_to_state(template, restored["state"]), loader_state or None, meta

    @staticmethod
    def _read_error(step_dir: Path, err: BaseException, verified: bool) -> CheckpointError:
        fault = _describe_read_error(step_dir, err)
        if verified:  # the files are as written: a reader problem, not a corrupt step (no fallback)
            return CheckpointError(f"{step_dir}: cannot read the checkpoint although its files are as written ({fault})")
        if isinstance(err, OSError) and not isinstance(err, FileNotFoundError):
            return CheckpointError(f"{step_dir}: cannot read the checkpoint ({type(err).__name__}: {err})")
        return CorruptCheckpointError(step_dir, fault)

    @staticmethod
    def _check_finite(step_dir: Path, tree) -> None:
        faults = []
        for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
            if jax.numpy.issubdtype(getattr(leaf, "dtype", np.int32), jax.numpy.floating):
                leaf = np.asarray(jax.device_get(leaf))
                count = int(np.count_nonzero(np.isnan(leaf)))
                if count:
                    faults.append(f"{_path_str(path)} ({count} of {leaf.size} values)")
        if faults:
            raise CorruptCheckpointError(step_dir, "the saved state holds NaN values in " + _summarise(faults)
                                         + " (NaN weights are reported, not served)")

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
            warnings.warn(f"resuming {step_dir} with changed training settings {changed}", stacklevel=4)

    def wait(self) -> None:
        """Block until every save is on disk (and its file list written)."""
        self._manager.wait_until_finished()
        self._seal()

    def close(self) -> None:
        self.wait()
        self._manager.close()


def _jsonable(value):
    """What a value looks like after a JSON round trip (tuples -> lists)."""
    import json

    return json.loads(json.dumps(value, default=str))
