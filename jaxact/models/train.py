"""Training: a pure, once-compiled, data-parallel ``train_step``, an ``eval_step`` and the ``fit`` loop.

```python
config = TrainConfig.bc_study()                       # or TrainConfig.act_study(), .replace(steps=...)
norm_stats = bc.dataset_norm_stats(loader.norm_stats, bc_config)
variables = with_norm_stats(bc.init(jax.random.key(0), bc_config), norm_stats)
loss_fn = functools.partial(bc.loss, config=bc_config)   # (variables, batch, rng, train) -> (loss, metrics)
result = fit(config, loss_fn, variables, train_loader, val_data=val_loader, run_dir="runs/bc",
             norm_stats=norm_stats, model_type="bc", model_config=bc_config)
result.best_variables()                               # restored from the best checkpoint (by val MAE)
```

- ``TrainState`` holds ``params`` (trained, float32 master copy), ``constants`` (frozen variable collections such
  as FrozenBatchNorm buffers and the normalisation statistics: never updated, never decayed), ``opt_state``,
  ``step`` and ``rng``.
- ``make_optimizer``: LeRobot's preset: ``clip_by_global_norm`` (torch's rule, ``min(1, c / (norm + 1e-6))``)
  then AdamW (decoupled weight decay, applied to every parameter as torch's AdamW does) with a separate learning
  rate for parameters under a module whose name starts with ``backbone``; ``optimizer="adam"`` gives
  torch's Adam (L2 weight decay added to the gradient) for the study's BC.
- ``make_train_step``: ``jax.jit`` once with ``donate_argnums=0``, the state replicated and the batch split on the
  ``"data"`` axis of a ``Mesh`` over all devices (``NamedSharding``; docs/multi_gpu.md for several hosts). ``compute_dtype="bfloat16"`` casts
  params and constants (not the normalisation statistics) to bfloat16 for the forward/backward pass (models
  compute in their params' dtype); gradients and the optimizer update stay float32.
- ``fit``: early stopping on ``val_mae`` with patience, orbax checkpoints (``jaxact.models.checkpoint``) with
  exact resume, ``metrics.jsonl``, optional Weights & Biases / TensorBoard, a tqdm bar with ETA and
  ``loss.png``.

A loss function is ``loss_fn(variables, batch, rng, train) -> (loss, metrics)``: ``variables`` is
``{"params": ..., **constants}``, ``batch`` a dict of arrays in raw units (uint8 images), ``metrics`` a dict of
scalars that should include ``mae`` (raw units) for early stopping.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import warnings
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxact.features import ACTION, ACTION_IS_PAD, OBS_STATE
from jaxact.models.normalize import NORM_STATS

__all__ = [
    "TrainConfig",
    "TrainConfigError",
    "TrainState",
    "BatchSpec",
    "FakeLoader",
    "create_train_state",
    "make_optimizer",
    "backbone_labels",
    "clip_by_global_norm_torch",
    "global_norm",
    "make_mesh",
    "make_train_step",
    "make_eval_step",
    "evaluate",
    "fit",
    "FitResult",
    "plot_metrics",
    "read_metrics",
    "dataset_loaders",
    "add_train_arguments",
    "train_config_from_args",
    "split_from_args",
]

METRICS_FILE = "metrics.jsonl"
PLOT_FILE = "loss.png"
CHECKPOINT_DIR = "checkpoints"
DATA_AXIS = "data"
REPORTERS = ("wandb", "tensorboard")


_NORM_LEAVES_PER_REDUCTION = 32


def global_norm(tree) -> jax.Array:
    """The L2 norm over all leaves of ``tree`` (float32 scalar), as ``optax.global_norm``, in a few reductions.

    optax reduces every leaf on its own: on a GPU that is one small kernel per leaf (ACT has 193 parameter leaves,
    about 0.6 ms of a bf16 train step on an H200, measured). Here the leaves are raveled and concatenated in
    groups of 32, so XLA emits one fused reduction per group. (Reducing the large leaves alone instead, without
    copying them, was 0.16 ms slower a step on an H100: docs/benchmarks.md, run 11.)
    """
    leaves = [jnp.ravel(leaf).astype(jnp.float32) for leaf in jax.tree_util.tree_leaves(tree)]
    if not leaves:
        return jnp.zeros((), jnp.float32)
    groups = [leaves[i:i + _NORM_LEAVES_PER_REDUCTION] for i in range(0, len(leaves), _NORM_LEAVES_PER_REDUCTION)]
    return jnp.sqrt(sum(jnp.sum(jnp.square(jnp.concatenate(group))) for group in groups))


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
        for name in ("lr", "backbone_lr", "weight_decay", "adam_eps"):
            if not float(getattr(self, name)) >= 0:
                raise TrainConfigError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)!r}")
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

    def replace(self, **changes) -> "TrainConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@flax.struct.dataclass
class TrainState:
    """Everything a training step reads and writes (a pytree; checkpointed whole)."""

    params: Any
    constants: Any
    opt_state: Any
    step: jax.Array  # int32 scalar: updates done
    rng: jax.Array  # uint32 (2,) raw PRNG key (split once per step)

    def variables(self) -> dict:
        """``{"params": ..., **constants}``, what ``model.apply`` and a Policy take."""
        return {"params": self.params, **self.constants}


# --------------------------------------------------------------------------------------------------- optimizer
def backbone_labels(params) -> Any:
    """'backbone' for leaves under a module whose name starts with 'backbone', else 'default' (same tree)."""

    def label(path, _):
        names = [getattr(entry, "key", getattr(entry, "name", "")) for entry in path]
        return "backbone" if any(str(n).startswith("backbone") for n in names) else "default"

    return jax.tree_util.tree_map_with_path(label, params)


def clip_by_global_norm_torch(max_norm: float, *, first_in_chain: bool = False) -> optax.GradientTransformationExtraArgs:
    """torch's ``clip_grad_norm_``: g * min(1, max_norm / (||g||_2 + 1e-6)) over all leaves.

    ``first_in_chain=True`` says this clip sees the raw gradients (it is the optimizer's first transformation, as
    in :func:`make_optimizer`): it then takes ||g||_2 from the ``global_grad_norm`` extra argument when given
    (the train step computes that norm once, for its ``grad_norm`` metric too). Otherwise, or without the
    argument, it computes the norm of the updates it receives.
    """

    def update_fn(updates, state, params=None, *, global_grad_norm=None, **extra_args):
        del params, extra_args
        given = first_in_chain and global_grad_norm is not None
        norm = global_grad_norm if given else global_norm(updates)
        scale = jnp.minimum(1.0, max_norm / (norm + 1e-6))
        return jax.tree_util.tree_map(lambda g: (g * scale).astype(g.dtype), updates), state

    return optax.GradientTransformationExtraArgs(lambda params: optax.EmptyState(), update_fn)


def _adam_like(config: TrainConfig, lr: float) -> optax.GradientTransformation:
    b1, b2 = config.betas
    if config.optimizer == "adamw":
        return optax.adamw(lr, b1=b1, b2=b2, eps=config.adam_eps, weight_decay=config.weight_decay)
    parts = [optax.add_decayed_weights(config.weight_decay)] if config.weight_decay else []
    return optax.chain(*parts, optax.adam(lr, b1=b1, b2=b2, eps=config.adam_eps))


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """Global-norm clip, then (Adam|AdamW) with ``lr`` for most params and ``backbone_lr`` for the backbone."""
    parts = [clip_by_global_norm_torch(config.grad_clip_norm, first_in_chain=True)] if config.grad_clip_norm is not None else []
    if config.backbone_lr == config.lr:
        parts.append(_adam_like(config, config.lr))
    else:
        parts.append(
            optax.multi_transform(
                {"default": _adam_like(config, config.lr), "backbone": _adam_like(config, config.backbone_lr)},
                backbone_labels,
            )
        )
    return optax.chain(*parts)


def create_train_state(variables: Mapping[str, Any], optimizer: optax.GradientTransformation, seed: int) -> TrainState:
    """A fresh TrainState: ``variables["params"]`` are trained (kept float32), other collections are constants."""
    if "params" not in variables:
        raise TrainConfigError(f"variables must hold a 'params' collection; got {sorted(variables)}")
    # Copies: the train step donates its state, and the caller's arrays must survive that.
    def master_copy(x):
        x = jnp.asarray(x)
        return jnp.array(x, jnp.float32 if jnp.issubdtype(x.dtype, jnp.floating) else x.dtype, copy=True)

    params = jax.tree_util.tree_map(master_copy, variables["params"])
    constants = {k: jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), v)
                 for k, v in variables.items() if k != "params"}
    return TrainState(
        params=params,
        constants=constants,
        opt_state=optimizer.init(params),
        step=jnp.zeros((), jnp.int32),
        rng=jax.random.key_data(jax.random.key(seed)),
    )


# ---------------------------------------------------------------------------------------------------- steps
def make_mesh(data_parallel: bool = True) -> Mesh:
    """A 1-D ``("data",)`` mesh over every device of every process (one host: all local devices), or just the
    first local device (``data_parallel=False``, single-process only). docs/multi_gpu.md: multi-host start."""
    if data_parallel:
        return Mesh(np.asarray(jax.devices()), (DATA_AXIS,))
    if jax.process_count() > 1:
        raise TrainConfigError(f"data_parallel=False runs on one device, but this job has {jax.process_count()} "
                               "processes (jax.distributed.initialize): keep data_parallel=True")
    return Mesh(np.asarray(jax.local_devices()[:1]), (DATA_AXIS,))


def _cast_floating(tree, dtype):
    return jax.tree_util.tree_map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def _array_batch(batch: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Drop non-numeric entries (task strings ...) so jit sees arrays only."""
    out = {}
    for key, value in batch.items():
        array = np.asarray(value) if not isinstance(value, jax.Array) else value
        if array.dtype.kind in "biuf":
            out[key] = array
    return out


class _Sharded:
    """Placement helpers: state replicated, batch split on the data axis of ``mesh``."""

    def __init__(self, mesh: Mesh):
        self.mesh = mesh
        self.replicated = NamedSharding(mesh, PartitionSpec())
        self.data = NamedSharding(mesh, PartitionSpec(DATA_AXIS))
        self.num_devices = mesh.devices.size

    def put_batch(self, batch: Mapping[str, Any], *, allow_ragged: bool = False):
        """``(global arrays split on the data axis, batch size)`` from the global host batch.

        Every process passes the same global batch (same loader, same seed); each copies only the rows of its
        own devices (``jax.make_array_from_callback``), so one process or many run the same code. A batch size
        not divisible by the device count is an error, except with ``allow_ragged`` (a last, smaller validation
        batch) in a single process, where the batch is replicated instead.
        """
        arrays = _array_batch(batch)
        sizes = {np.shape(v)[0] for v in arrays.values()}
        if len(sizes) != 1:
            raise TrainConfigError(f"batch entries disagree on the batch size: { {k: np.shape(v) for k, v in arrays.items()} }")
        size = sizes.pop()
        if size % self.num_devices:
            if not (allow_ragged and jax.process_count() == 1):
                raise TrainConfigError(
                    f"a batch of {size} samples cannot be split evenly over the {self.num_devices} devices of the "
                    f"'{DATA_AXIS}' mesh; use a batch size that is a multiple of {self.num_devices} "
                    "(or TrainConfig.data_parallel=False for one device)")
            return jax.device_put(arrays, self.replicated), size
        return {key: self._global_array(value) for key, value in arrays.items()}, size

    def _global_array(self, value):
        if isinstance(value, jax.Array) and value.sharding == self.data:
            return value
        host = np.asarray(value)
        return jax.make_array_from_callback(host.shape, self.data, lambda index: host[index])

    def put_state(self, state):
        """The state replicated on every device of the mesh, built from this process's host copy (every process
        holds the same initial or restored state), so one process and many run the same code."""
        def replicate(leaf):
            host = np.asarray(jax.device_get(leaf))
            return jax.make_array_from_callback(host.shape, self.replicated, lambda index: host[index])

        return jax.tree_util.tree_map(replicate, state)


def make_train_step(
    loss_fn: Callable,
    optimizer: optax.GradientTransformation,
    *,
    mesh: Mesh | None = None,
    compute_dtype: str = "float32",
    donate: bool = True,
) -> "TrainStep":
    """``train_step(state, batch) -> (state, metrics)``, jitted once (state replicated, batch on the data axis).

    metrics: the loss function's, plus ``grad_norm`` (before clipping; computed once and passed to the optimizer
    as ``global_grad_norm``, which a first-in-chain :func:`clip_by_global_norm_torch` uses). ``TrainStep.param_norm(state)`` gives
    the params' norm on demand (``fit`` logs it), so a step does not pay for it.
    """
    dtype = jnp.dtype(compute_dtype)
    mesh = mesh if mesh is not None else make_mesh()
    sharded = _Sharded(mesh)
    optimizer = optax.with_extra_args_support(optimizer)  # a plain transformation ignores global_grad_norm

    def train_step(state: TrainState, batch):
        rng, step_rng = jax.random.split(jax.random.wrap_key_data(state.rng))

        def objective(params):
            variables = {"params": params, **state.constants}
            if dtype != jnp.float32:  # the normalisation statistics stay float32
                variables = {name: value if name == NORM_STATS else _cast_floating(value, dtype)
                             for name, value in variables.items()}
            loss, metrics = loss_fn(variables, batch, step_rng, True)
            return jnp.asarray(loss, jnp.float32), metrics

        (loss, metrics), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
        grad_norm = global_norm(grads)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params, global_grad_norm=grad_norm)
        params = optax.apply_updates(state.params, updates)
        metrics = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}
        metrics.update(loss=loss, grad_norm=grad_norm)
        new_state = state.replace(params=params, opt_state=opt_state, step=state.step + 1,
                                  rng=jax.random.key_data(rng))
        return new_state, metrics

    jitted = jax.jit(
        train_step,
        in_shardings=(sharded.replicated, sharded.data),
        out_shardings=(sharded.replicated, sharded.replicated),
        donate_argnums=(0,) if donate else (),
    )
    param_norm = jax.jit(lambda state: global_norm(state.params), in_shardings=(sharded.replicated,),
                         out_shardings=sharded.replicated)
    return TrainStep(jitted, sharded, param_norm)


class TrainStep:
    """The jitted ``train_step(state, batch) -> (state, metrics)`` and its placement helpers.

    Call ``place_state`` once on a fresh (or restored) state: the step's outputs are then already where its
    inputs must be, so it compiles once and never re-traces. ``place_batch`` shards a host batch on the data axis.
    """

    def __init__(self, jitted, sharded: "_Sharded", param_norm: Callable[[TrainState], jax.Array]):
        self.jitted = jitted
        self.mesh = sharded.mesh
        self._sharded = sharded
        self.param_norm = param_norm  # (state) -> float32 scalar: the L2 norm of state.params

    def __call__(self, state: TrainState, batch):
        return self.jitted(state, batch)

    def place_state(self, state: TrainState) -> TrainState:
        return self._sharded.put_state(state)

    def place_batch(self, batch: Mapping[str, Any]):
        return self._sharded.put_batch(batch)[0]


def make_eval_step(loss_fn: Callable) -> Callable[[TrainState, Mapping[str, jax.Array]], dict[str, jax.Array]]:
    """``eval_step(state, batch) -> metrics``: the loss function in eval mode (no dropout), float32 params."""

    def eval_step(state: TrainState, batch):
        _, metrics = loss_fn(state.variables(), batch, jax.random.key(0), False)
        return {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}

    return jax.jit(eval_step)


def evaluate(eval_step, state: TrainState, batches: Iterable[Mapping[str, Any]], *, mesh: Mesh | None = None,
             max_batches: int | None = None) -> dict[str, float]:
    """Sample-weighted mean of ``eval_step`` metrics over ``batches`` (one pass), prefixed ``val_``."""
    sharded = _Sharded(mesh if mesh is not None else make_mesh())
    totals: dict[str, jax.Array] = {}
    count = 0
    # A resumable loader is put back where it was, so every evaluation sees the same batches.
    position = batches.state_dict() if hasattr(batches, "state_dict") else None
    iterator = iter(batches)
    try:
        for index, batch in enumerate(iterator):
            if max_batches is not None and index >= max_batches:
                break
            device_batch, size = sharded.put_batch(batch, allow_ragged=True)
            metrics = eval_step(state, device_batch)
            for key, value in metrics.items():
                totals[key] = totals.get(key, 0.0) + value * size
            count += size
    finally:
        if hasattr(iterator, "close"):
            iterator.close()
    if position is not None and hasattr(batches, "load_state_dict"):
        batches.load_state_dict(position)
    if count == 0:
        raise TrainConfigError("evaluate: the validation data yielded no batch (is the val split empty?)")
    return {f"val_{k}": float(v) / count for k, v in jax.device_get(totals).items()}


# ------------------------------------------------------------------------------------------------ fake data
@dataclasses.dataclass(frozen=True)
class BatchSpec:
    """Shapes of a loader batch, to make fake batches for tests and smoke runs (raw units, uint8 images)."""

    image_keys: tuple[str, ...]
    image_size: tuple[int, int] = (32, 32)
    state_dim: int = 6
    action_dim: int = 6
    action_horizon: int = 1

    def fake_batch(self, rng: np.random.Generator, batch_size: int) -> dict[str, np.ndarray]:
        """A batch whose actions depend on the state and the images (so a model can fit it)."""
        state = rng.uniform(-90, 90, (batch_size, self.state_dim)).astype(np.float32)
        batch = {OBS_STATE: state}
        brightness = np.zeros((batch_size, 1), np.float32)
        for key in self.image_keys:
            image = rng.integers(0, 256, (batch_size, *self.image_size, 3), dtype=np.uint8)
            batch[key] = image
            brightness += image.mean(axis=(1, 2, 3))[:, None] / 255.0
        steps = np.arange(self.action_horizon, dtype=np.float32)[None, :, None]
        base = np.resize(state, (batch_size, self.action_dim))[:, None, :]
        batch[ACTION] = (0.5 * base + 10.0 * brightness[:, :, None] + steps).astype(np.float32)
        batch[ACTION_IS_PAD] = np.zeros((batch_size, self.action_horizon), bool)
        batch[ACTION_IS_PAD][:, self.action_horizon // 2 + 1:] = rng.random() < 0.5
        batch["episode_index"] = rng.integers(0, 5, batch_size)
        batch["frame_index"] = rng.integers(0, 100, batch_size)
        return batch

    def norm_stats(self) -> dict[str, dict[str, np.ndarray]]:
        """Stats of the fake distribution (state ~ U(-90, 90), actions ~ 0.5 * state + ...)."""
        return {
            OBS_STATE: {"mean": np.zeros(self.state_dim, np.float32), "std": np.full(self.state_dim, 52.0, np.float32)},
            ACTION: {"mean": np.full(self.action_dim, 10.0, np.float32), "std": np.full(self.action_dim, 26.0, np.float32)},
        }


class FakeLoader:
    """An endless, resumable stream of ``BatchSpec.fake_batch`` batches (batch ``i`` depends on (seed, i) only)."""

    def __init__(self, spec: BatchSpec, batch_size: int, seed: int = 0, num_batches: int | None = None):
        self.spec, self.batch_size, self.seed, self.num_batches = spec, batch_size, seed, num_batches
        self.position = 0
        self.norm_stats = spec.norm_stats()

    def batch(self, index: int) -> dict[str, np.ndarray]:
        return self.spec.fake_batch(np.random.default_rng((self.seed, index)), self.batch_size)

    def __iter__(self):
        while self.num_batches is None or self.position < self.num_batches:
            batch = self.batch(self.position)
            self.position += 1
            yield batch
        if self.num_batches is not None:
            self.position = 0  # a finite loader restarts on the next pass (one pass per iteration)

    def state_dict(self) -> dict[str, int]:
        return {"position": self.position, "seed": self.seed}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if int(state.get("seed", -1)) != self.seed:
            raise ValueError(f"FakeLoader.load_state_dict: saved seed {state.get('seed')!r} != {self.seed}")
        self.position = int(state["position"])


# ---------------------------------------------------------------------------------------------- metrics sinks
class _MetricsSink:
    """metrics.jsonl (always) plus the requested optional sinks."""

    def __init__(self, run_dir: Path, config: TrainConfig, resume_step: int | None, run_config: dict):
        self.path = run_dir / METRICS_FILE
        if resume_step is not None and self.path.exists():
            kept = [line for line in self.path.read_text().splitlines()
                    if line.strip() and json.loads(line).get("step", 0) <= resume_step]
            tmp = self.path.with_suffix(".jsonl.tmp")
            tmp.write_text("".join(line + "\n" for line in kept))
            os.replace(tmp, self.path)  # drop entries the killed run logged after its last checkpoint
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


class _NullSink:
    """The metrics sink of processes other than 0 (only process 0 writes run files)."""

    def write(self, record: dict) -> None:
        pass

    def close(self) -> None:
        pass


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


# --------------------------------------------------------------------------------------------------------- fit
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
    resume: bool = False,
    progress: bool = True,
    on_step: Callable[[int, TrainState], None] | None = None,
) -> FitResult:
    """Train ``config.steps`` updates (or until early stopping) and checkpoint under ``run_dir``.

    train_data: an iterable of batches; iterated again when it ends (epochs). If it has ``state_dict`` /
        ``load_state_dict`` (``jaxact.data.Loader``), its position is checkpointed and restored.
    val_data: re-iterated for every evaluation (one finite pass each, capped by ``val_max_batches``).
    resume: continue from the latest checkpoint in ``run_dir`` (exactly: step, optimizer, RNG, data order).
        Without it, a ``run_dir`` that already holds checkpoints is refused (nothing is overwritten).
    on_step: called as ``on_step(step, state)`` after every step (and its checkpoint, if any).
    """
    from jaxact.models.checkpoint import Checkpointer

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    run_config = {
        "train_config": config.to_dict(),
        "model_type": model_type,
        "model_config": dataclasses.asdict(model_config) if dataclasses.is_dataclass(model_config) else model_config,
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
    if existing is not None and not resume:
        checkpointer.close()
        raise TrainConfigError(
            f"{checkpointer.directory} already holds checkpoints (latest step {existing}); pass resume=True to "
            "continue that run, or choose another run_dir"
        )
    resume_step = None
    if existing is not None:
        state, loader_state, meta = checkpointer.restore(state, run_config=run_config)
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
    sink = _MetricsSink(run_dir, config, resume_step, run_config) if primary else _NullSink()
    state = sharded.put_state(state)
    step = int(state.step)
    stopped_early = False
    bar = None
    if progress and primary:
        from tqdm.auto import tqdm

        bar = tqdm(total=config.steps, initial=step, desc="train", unit="step", dynamic_ncols=True)
    window: list[dict[str, jax.Array]] = []
    window_start = time.perf_counter()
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
            window.append(metrics)  # device scalars: read back only when logging (no sync per step)
            if step % config.log_every == 0 or step == config.steps:
                host = jax.device_get(window)
                means = {key: float(np.mean([m[key] for m in host])) for key in host[0]}
                means["param_norm"] = float(train_step.param_norm(state))  # at this step, not a window mean
                elapsed = time.perf_counter() - window_start
                sink.write({"step": step, "split": "train", **means,
                            "steps_per_s": len(host) / max(elapsed, 1e-9)})
                if bar is not None:
                    bar.set_postfix(loss=f"{means['loss']:.4g}", refresh=False)
                window, window_start = [], time.perf_counter()
            val_metrics = None
            if eval_step is not None and (step % config.eval_every == 0 or step == config.steps):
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
            if step % config.save_every == 0 or val_metrics is not None or step == config.steps or stopped_early:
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
            if stopped_early:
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


# ------------------------------------------------------------------------------------------- dataset helpers
def dataset_loaders(
    root: str | os.PathLike,
    *,
    batch_size: int,
    action_horizon: int,
    image_size: tuple[int, int] | None,
    split: tuple[float, float, float] = (0.8, 0.1, 0.1),
    seed: int = 0,
    cache_dir: str | None = None,
    cache_budget_mb: float = 8192.0,
):
    """(dataset, {"train","val","test"} episode arrays, train Loader, val Loader or None) for a LeRobotDataset.

    The train loader repeats forever (step-based training, ``drop_last``, shuffled, seeded); the val loader
    makes one ordered pass over the validation episodes per iteration. Norm stats: ``train_loader.norm_stats``
    (training episodes only). Close both loaders when done.
    """
    import jaxact.data as jd

    ds = jd.open_dataset(root)
    episodes = jd.split_episodes(ds.episode_indices, split, seed=seed)
    common = dict(action_horizon=action_horizon, image_size=image_size, cache_dir=cache_dir,
                  cache_budget_mb=cache_budget_mb)
    train = jd.Loader(ds, jd.LoaderConfig(batch_size=batch_size, seed=seed, shuffle=True, drop_last=True,
                                          repeat=True, **common), episodes=episodes["train"])
    val = None
    if episodes["val"].size:
        val = jd.Loader(ds, jd.LoaderConfig(batch_size=batch_size, seed=seed, shuffle=False, drop_last=False,
                                            repeat=False, **common), episodes=episodes["val"])
    return ds, episodes, train, val


# ------------------------------------------------------------------------------------------------------ CLI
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
    parser.add_argument("--resume", action="store_true", help="continue the run in --run-dir from its checkpoint")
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


def split_from_args(values) -> tuple:
    """--split 0.8 0.1 0.1 (fractions) or --split 40 5 5 (counts)."""
    if all(float(v).is_integer() for v in values) and sum(values) > 1.5:
        return tuple(int(v) for v in values)
    return tuple(float(v) for v in values)
