"""The pure, once-compiled, data-parallel train step, the eval step and evaluation over a validation stream.

``TrainState`` is everything a step reads and writes; ``make_train_step`` jits one step over a ``("data",)`` mesh
(state replicated, batch split), ``make_eval_step`` the loss function in eval mode, ``evaluate`` the
sample-weighted mean of its metrics over one pass.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxact.models.normalize import NORM_STATS
from jaxact.models.train.config import TrainConfigError
from jaxact.models.train.optimizer import global_norm

__all__ = ["DATA_AXIS", "FINITE", "TrainState", "create_train_state", "make_mesh", "make_train_step", "TrainStep",
           "make_eval_step", "evaluate"]

DATA_AXIS = "data"
# The train step's metric that says its loss and gradients were finite (a bool; not logged).
FINITE = "finite"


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
    as ``global_grad_norm``, which a first-in-chain :func:`clip_by_global_norm_torch` uses) and ``finite`` (bool:
    the loss and the gradients' norm are finite). ``TrainStep.param_norm(state)`` gives the params' norm on demand
    (``fit`` logs it), so a step does not pay for it.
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
        # Read back by fit where it syncs anyway (logging, validation, checkpoints), never once per step.
        metrics[FINITE] = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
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
