"""The one policy interface for ACT, BC, the simulator and the robot.

``PolicyProtocol`` is what ``jaxact.sim.evaluate`` and the hardware loop take; learned policies (``Policy``), the
scripted expert and the random baseline implement it, and ``PolicyBase`` gives any of them the object API.
A ``Policy`` wraps a model's pure chunk function and its variables: ``policy.program`` (``PolicyProgram``: chunk
function, spec, execution; hashable, no parameters) is what compiled code depends on, ``policy.params`` what it
is called with. Everything that matters for speed is a pure function over pytrees, batch-first, safe to ``jit``
and ``vmap``::

    state = policy.initial_state(batch_size)            # execution state (queue / ensembler / EMA), a dict pytree
    action, state = policy.step(params, state, obs)      # (B, A) raw units
    chunk = policy.chunk_fn(params, obs)                 # (B, T, A) raw units
    state = policy.reset_where(state, done)              # per-world reset, done: (B,) bool

and the object API keeps the variables and the state for you (each jitted once)::

    policy.reset()
    action = policy.select_action(obs)                   # (B, A) numpy
    chunk = policy.predict_chunk(obs)                    # (B, T, A) numpy

``obs`` is a dict with ``observation.state`` (B, S) in raw units (degrees, gripper 0-100) and one
``observation.images.<cam>`` (B, H, W, 3) per camera, uint8 or float in [0, 1]. Other keys are ignored.
Normalisation happens inside the model's chunk function, with the training split's statistics.

Execution modes (``Execution``), as LeRobot's ``ACTPolicy.select_action``:

- queue (default): predict a chunk, execute its first ``n_action_steps`` actions, refill when empty;
- temporal ensembling (``temporal_ensemble_coeff`` set, ``n_action_steps == 1``): LeRobot's
  ``ACTTemporalEnsembler``: weights w_i = exp(-coeff * i), i = 0 the oldest prediction, online weighted average;
- EMA smoothing (``ema_alpha`` set, composes with either): a_t = alpha * a_new + (1 - alpha) * a_{t-1},
  the first action of an episode passes through unchanged (the study's BC uses alpha = 0.5).

To build a policy from a model, give the pure chunk function that takes *prepared* observations (state float32,
images float32 in [0, 1]) and returns raw-unit actions::

    policy = Policy(chunk_fn=lambda variables, obs: ..., params=variables,
                    spec=PolicySpec(image_keys=("observation.images.top",), state_dim=6, action_dim=6,
                                    chunk_size=100),
                    execution=Execution(n_action_steps=100))

``Policy.save(dir)`` / ``Policy.load(dir)`` need ``model_type``, ``model_config`` (a frozen dataclass) and
``norm_stats``: a policy of a registered model (``jaxact.models.registry.build_policy``) has them.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable, Hashable, Mapping
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np

from jaxact.features import IMAGE_PREFIX, OBS_STATE
from jaxact.files import atomic_write_bytes
from jaxact.models.normalize import unit_float_image

__all__ = [
    "Execution",
    "PolicySpec",
    "PolicyProtocol",
    "PolicyBase",
    "PolicyProgram",
    "Policy",
    "PolicyError",
    "prepare_observation",
    "dataclass_from_dict",
    "ensemble_weights",
]

POLICY_CONFIG_FILE = "policy.json"
PARAMS_FILE = "params.msgpack"
NORM_STATS_FILE = "norm_stats.json"

ChunkFn = Callable[[Any, Mapping[str, jax.Array]], jax.Array]


class PolicyError(ValueError):
    """Bad policy input: wrong observation keys or shapes, a bad policy folder, an invalid execution config."""


# --------------------------------------------------------------------------------------------------- configs
@dataclasses.dataclass(frozen=True)
class Execution:
    """How a chunk policy turns chunks into one action per control tick.

    n_action_steps: actions executed from each predicted chunk before predicting again (queue mode).
    temporal_ensemble_coeff: if set, LeRobot/ACT temporal ensembling (predict every step; needs n_action_steps=1).
    ema_alpha: if set, exponential smoothing of the executed actions, in (0, 1]; 1 means no smoothing.
    """

    n_action_steps: int = 1
    temporal_ensemble_coeff: float | None = None
    ema_alpha: float | None = None

    def __post_init__(self):
        if not isinstance(self.n_action_steps, int) or self.n_action_steps < 1:
            raise PolicyError(f"Execution.n_action_steps must be an int >= 1, got {self.n_action_steps!r}")
        if self.temporal_ensemble_coeff is not None and self.n_action_steps != 1:
            raise PolicyError(
                "Execution: temporal ensembling predicts every step, so n_action_steps must be 1, got "
                f"n_action_steps={self.n_action_steps} with temporal_ensemble_coeff={self.temporal_ensemble_coeff}"
            )
        if self.ema_alpha is not None and not (0.0 < float(self.ema_alpha) <= 1.0):
            raise PolicyError(f"Execution.ema_alpha must be in (0, 1], got {self.ema_alpha!r}")

    @property
    def mode(self) -> str:
        return "ensemble" if self.temporal_ensemble_coeff is not None else "queue"


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """What a policy reads and writes: the camera keys, the state and action widths, the chunk length T."""

    image_keys: tuple[str, ...]
    state_dim: int
    action_dim: int
    chunk_size: int

    def __post_init__(self):
        object.__setattr__(self, "image_keys", tuple(self.image_keys))
        for key in self.image_keys:
            if not key.startswith(IMAGE_PREFIX):
                raise PolicyError(f"PolicySpec.image_keys: {key!r} does not start with {IMAGE_PREFIX!r}")
        for name in ("state_dim", "action_dim", "chunk_size"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise PolicyError(f"PolicySpec.{name} must be an int >= 1, got {value!r}")


def dataclass_from_dict(cls, data: Mapping[str, Any], *, source: str = "config"):
    """Rebuild a (frozen) dataclass from its JSON dict; lists become tuples where the field default is a tuple, and
    dicts become dataclasses where the field default is one (a config's ``kernels``).

    Unknown keys raise ``PolicyError`` naming the key and ``source`` (e.g. the file); missing keys take defaults.
    """
    if not isinstance(data, Mapping):
        raise PolicyError(f"{source}: expected a JSON object for {cls.__name__}, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise PolicyError(f"{source}: unknown {cls.__name__} field(s) {unknown}; expected some of {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        field = fields[name]
        default = field.default if field.default is not dataclasses.MISSING else None
        if field.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            default = field.default_factory()  # type: ignore[misc]
        if isinstance(value, list) and (isinstance(default, tuple) or "tuple" in str(field.type)):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        elif isinstance(value, Mapping) and dataclasses.is_dataclass(default) and not isinstance(default, type):
            value = dataclass_from_dict(type(default), value, source=f"{source} {name}")
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except TypeError as err:
        raise PolicyError(f"{source}: cannot build {cls.__name__}: {err}") from err


def prepare_observation(obs: Mapping[str, Any], spec: PolicySpec) -> dict[str, jax.Array]:
    """Pick the keys a policy reads and convert them: state -> float32 (B, S); images -> float32 in [0, 1].

    uint8 images are divided by 255; float images are taken as already in [0, 1]. Shapes are checked (at trace
    time under ``jit``) and a ``PolicyError`` names the key, the shape found and the shape expected.
    """
    if not isinstance(obs, Mapping):
        raise PolicyError(f"observation must be a dict of arrays, got {type(obs).__name__}")
    missing = [k for k in (OBS_STATE, *spec.image_keys) if k not in obs]
    if missing:
        raise PolicyError(f"observation is missing {missing}; it has {sorted(obs)}")
    state = jnp.asarray(obs[OBS_STATE])
    if state.ndim != 2 or state.shape[-1] != spec.state_dim:
        raise PolicyError(
            f"observation[{OBS_STATE!r}] has shape {tuple(state.shape)}; expected (B, {spec.state_dim}) (batch-first)"
        )
    prepared = {OBS_STATE: state.astype(jnp.float32)}
    batch = state.shape[0]
    for key in spec.image_keys:
        image = jnp.asarray(obs[key])
        if image.ndim != 4 or image.shape[-1] != 3 or image.shape[0] != batch:
            raise PolicyError(
                f"observation[{key!r}] has shape {tuple(image.shape)}; expected ({batch}, H, W, 3) (batch-first, RGB)"
            )
        if image.dtype != jnp.uint8 and not jnp.issubdtype(image.dtype, jnp.floating):
            raise PolicyError(f"observation[{key!r}] has dtype {image.dtype}; expected uint8 or float in [0, 1]")
        prepared[key] = unit_float_image(image)
    return prepared


# --------------------------------------------------------------------------------------- execution state
def ensemble_weights(coeff: float, chunk_size: int) -> tuple[jax.Array, jax.Array]:
    """ACT's weights w_i = exp(-coeff * i) (i = 0 oldest) and their cumulative sums, float32 (T,)."""
    weights = jnp.exp(-jnp.float32(coeff) * jnp.arange(chunk_size, dtype=jnp.float32))
    return weights, jnp.cumsum(weights)


def _queue_step(chunk_fn, n_action_steps, params, state, obs):
    """Pop one action per world; predict (only when some world's queue is empty) and refill those queues."""
    queue, position = state["queue"], state["queue_position"]
    needs_refill = position >= n_action_steps  # (B,)

    def refill(_):
        return chunk_fn(params, obs)[:, :n_action_steps].astype(queue.dtype)

    fresh = jax.lax.cond(jnp.any(needs_refill), refill, lambda _: jnp.zeros_like(queue), None)
    queue = jnp.where(needs_refill[:, None, None], fresh, queue)
    position = jnp.where(needs_refill, 0, position)
    action = jnp.take_along_axis(queue, position[:, None, None], axis=1)[:, 0]
    return action, {"queue": queue, "queue_position": position + 1}


def _ensemble_step(chunk_fn, coeff, params, state, obs):
    """LeRobot's ACTTemporalEnsembler.update, on a fixed-size buffer (jit-able).

    ``ensemble`` (B, T, A) holds the running averages for steps t .. t+T-1, ``count`` (B, T) how many predictions
    each includes (0 = none yet). New averages: (avg * C[n-1] + new * w[n]) / C[n], n <- min(n + 1, T); entries
    with n = 0 take the new prediction with n = 1. The first entry is returned and the buffer shifts by one.
    """
    chunk = chunk_fn(params, obs).astype(jnp.float32)  # (B, T, A)
    ensemble, count = state["ensemble"], state["ensemble_count"]
    horizon = chunk.shape[1]
    weights, cum_weights = ensemble_weights(coeff, horizon)
    previous = jnp.maximum(count - 1, 0)
    safe = jnp.minimum(count, horizon - 1)
    averaged = (ensemble * cum_weights[previous][..., None] + chunk * weights[safe][..., None]) / cum_weights[safe][
        ..., None
    ]
    has_any = (count > 0)[..., None]
    ensemble = jnp.where(has_any, averaged, chunk)
    count = jnp.where(count > 0, jnp.minimum(count + 1, horizon), 1)
    action = ensemble[:, 0]
    ensemble = jnp.concatenate([ensemble[:, 1:], jnp.zeros_like(ensemble[:, :1])], axis=1)
    count = jnp.concatenate([count[:, 1:], jnp.zeros_like(count[:, :1])], axis=1)
    return action, {"ensemble": ensemble, "ensemble_count": count}


def _ema(alpha, action, state):
    """a_t = alpha * a_new + (1 - alpha) * a_{t-1}; the first action of an episode passes through."""
    smoothed = jnp.where(state["ema_started"][:, None], alpha * action + (1.0 - alpha) * state["ema_action"], action)
    return smoothed, {"ema_action": smoothed, "ema_started": jnp.ones_like(state["ema_started"])}


# ------------------------------------------------------------------------------------------------ policy
@runtime_checkable
class PolicyProtocol(Protocol):
    """What ``jaxact.sim.evaluate`` and the hardware loop take: learned policies (:class:`Policy`), the scripted
    expert and the random baseline all implement it.

    The pure half: ``program`` (hashable, holds no parameters: what a compiled rollout depends on, so rollouts are
    cached on it and the parameters are passed in) with ``initial_state(batch_size)`` and ``step(params, state,
    obs) -> (action (B, A), state)``, the same two on the policy itself, and ``params`` (what to pass as
    ``params``). ``uses_privileged_obs``: the policy reads the simulator's ``privileged.*`` truth. An optional
    ``uses_images = False`` (default True) says it never reads the camera keys, so a rollout renders only the worlds
    it records video of. ``control_hz``: the rate it runs at (None: any). The object API (``reset`` / ``select_action``, and
    ``predict_chunk`` for chunk policies) keeps the state for you: :class:`PolicyBase` gives it to any policy.
    """

    uses_privileged_obs: bool
    control_hz: float | None

    @property
    def params(self) -> Any: ...

    @property
    def program(self) -> Hashable: ...

    def initial_state(self, batch_size: int) -> Any: ...

    def step(self, params: Any, state: Any, obs: Mapping[str, Any]) -> tuple[jax.Array, Any]: ...


class PolicyBase:
    """A policy's object API over its pure ``initial_state`` / ``step``: ``reset()`` at every episode start, then
    ``select_action(obs) -> (B, A)`` numpy per tick (``step`` jitted once per policy). Subclasses define
    ``initial_state`` and ``step``; ``program`` defaults to the policy itself (right for a frozen dataclass that
    holds no parameters), ``params`` to None."""

    uses_privileged_obs = False
    uses_images = True
    control_hz: float | None = None

    @property
    def params(self) -> Any:
        return None

    @property
    def program(self) -> Hashable:
        return self

    def initial_state(self, batch_size: int) -> Any:
        """The policy's state for ``batch_size`` worlds (a pytree); each subclass defines it."""
        raise NotImplementedError(f"{type(self).__name__} must define initial_state(batch_size)")

    def step(self, params, state, obs):
        """``(action (B, A), new_state)`` for one control step; each subclass defines it."""
        raise NotImplementedError(f"{type(self).__name__} must define step(params, state, obs)")

    def _inputs(self, obs) -> dict[str, Any]:
        """The arrays ``step`` reads (strings such as 'task' dropped, so jit sees arrays only)."""
        if not isinstance(obs, Mapping):
            raise PolicyError(f"observation must be a dict of arrays, got {type(obs).__name__}")
        return {k: v for k, v in obs.items() if not isinstance(v, (str, bytes))}

    def _object_state(self) -> dict[str, Any]:
        # Frozen dataclasses subclass this too: the object API's state lives beside their fields.
        if "_object_api" not in self.__dict__:
            object.__setattr__(self, "_object_api", {"jit_step": jax.jit(self.program.step), "state": None,
                                                     "batch_size": 0})
        return self.__dict__["_object_api"]

    def reset(self) -> None:
        """Start a new episode: the next ``select_action`` starts from ``initial_state`` (call at every start)."""
        self._object_state()["state"] = None

    def select_action(self, obs) -> np.ndarray:
        """(B, A) numpy action for this tick, through the policy's state (queue, ensembler, EMA, plan)."""
        inputs = self._inputs(obs)
        if OBS_STATE not in inputs:
            raise PolicyError(f"observation is missing {[OBS_STATE]}; it has {sorted(inputs)}")
        batch = int(np.shape(inputs[OBS_STATE])[0]) if np.ndim(inputs[OBS_STATE]) else 0
        api = self._object_state()
        if api["state"] is None:
            api["state"], api["batch_size"] = self.program.initial_state(batch), batch
        elif batch != api["batch_size"]:
            raise PolicyError(f"select_action: batch size changed from {api['batch_size']} to {batch} within an "
                              "episode; call reset() first")
        action, api["state"] = api["jit_step"](self.params, api["state"], inputs)
        return np.asarray(action)


@dataclasses.dataclass(frozen=True)
class PolicyProgram:
    """The pure, parameter-free half of a :class:`Policy`: its chunk function, spec and execution mode. Hashable
    (by value for a registered model's ``ModelChunk``, by identity for a plain function): equal programs share
    compiled rollouts, whose parameters are arguments."""

    chunk_fn: ChunkFn
    spec: PolicySpec
    execution: Execution

    uses_privileged_obs = False

    def chunk(self, params, obs) -> jax.Array:
        """(B, T, A) raw-unit action chunk for a batch of raw observations (images uint8 or [0, 1] float)."""
        chunk = self.chunk_fn(params, prepare_observation(obs, self.spec))
        expected = (self.spec.chunk_size, self.spec.action_dim)
        if chunk.ndim != 3 or tuple(chunk.shape[1:]) != expected:
            raise PolicyError(f"the model's chunk_fn returned shape {tuple(chunk.shape)}; expected (B, *{expected})")
        return chunk

    def initial_state(self, batch_size: int) -> dict[str, jax.Array]:
        """The execution state at an episode start, a dict pytree of (B, ...) arrays."""
        b, a = int(batch_size), self.spec.action_dim
        if self.execution.mode == "ensemble":
            state = {
                "ensemble": jnp.zeros((b, self.spec.chunk_size, a), jnp.float32),
                "ensemble_count": jnp.zeros((b, self.spec.chunk_size), jnp.int32),
            }
        else:
            n = self.execution.n_action_steps
            state = {
                "queue": jnp.zeros((b, n, a), jnp.float32),
                "queue_position": jnp.full((b,), n, jnp.int32),  # empty: predict on the first step
            }
        if self.execution.ema_alpha is not None:
            state["ema_action"] = jnp.zeros((b, a), jnp.float32)
            state["ema_started"] = jnp.zeros((b,), jnp.bool_)
        return state

    def reset_where(self, state, done: jax.Array):
        """Reset the worlds where ``done`` (B,) is true to the episode-start state; the others keep theirs."""
        fresh = self.initial_state(done.shape[0])
        return jax.tree_util.tree_map(
            lambda new, old: jnp.where(done.reshape((-1,) + (1,) * (old.ndim - 1)), new, old), fresh, state
        )

    def step(self, params, state, obs) -> tuple[jax.Array, dict[str, jax.Array]]:
        """One control tick: (action (B, A) raw units, next state). Pure; jit/vmap-able."""
        if self.execution.mode == "ensemble":
            action, new_state = _ensemble_step(self.chunk, self.execution.temporal_ensemble_coeff, params, state,
                                               obs)
        else:
            action, new_state = _queue_step(self.chunk, self.execution.n_action_steps, params, state, obs)
        if self.execution.ema_alpha is not None:
            action, ema_state = _ema(jnp.float32(self.execution.ema_alpha), action, state)
            new_state.update(ema_state)
        return action, new_state


class Policy(PolicyBase):
    """A chunk model plus its execution mode. See the module docstring for the pure and the object API.

    chunk_fn: ``(params, prepared_obs) -> (B, T, A)`` raw-unit action chunk; ``prepared_obs`` comes from
        ``prepare_observation`` (state float32, images float32 in [0, 1]). Must be pure (jit-able) and hashable
        (a function, or ``registry.ModelChunk``).
    params: the model's variables pytree handed to ``chunk_fn`` (e.g. ``{"params": ..., "norm_stats": ...}``).
    spec: the observation keys and widths and the chunk length T.
    execution: queue / temporal ensembling / EMA (see ``Execution``).
    model_type, model_config, norm_stats: what ``save`` writes and ``load`` rebuilds from (optional otherwise).
    control_hz: the rate the policy was trained at, in Hz (a dataset's fps; None: unknown, any rate). Saved
        with the policy; ``jaxact.sim.evaluate`` refuses another rate unless told otherwise.
    ``policy.program`` (:class:`PolicyProgram`) is everything but the parameters.
    """

    def __init__(
        self,
        chunk_fn: ChunkFn,
        params: Any,
        spec: PolicySpec,
        execution: Execution = Execution(),
        *,
        model_type: str | None = None,
        model_config: Any = None,
        norm_stats: Mapping[str, Mapping[str, Any]] | None = None,
        control_hz: float | None = None,
    ):
        if not isinstance(spec, PolicySpec):
            raise PolicyError(f"Policy: spec must be a PolicySpec, got {type(spec).__name__}")
        if not isinstance(execution, Execution):
            raise PolicyError(f"Policy: execution must be an Execution, got {type(execution).__name__}")
        if execution.mode == "queue" and execution.n_action_steps > spec.chunk_size:
            raise PolicyError(
                f"Policy: n_action_steps={execution.n_action_steps} exceeds the chunk size {spec.chunk_size}"
            )
        self._program = PolicyProgram(chunk_fn, spec, execution)
        self._params = params
        self.model_type = model_type
        self.model_config = model_config
        self.norm_stats = norm_stats
        if control_hz is not None and not (isinstance(control_hz, (int, float)) and np.isfinite(control_hz)
                                           and control_hz > 0):
            raise PolicyError(f"Policy: control_hz must be a positive number of Hz or None, got {control_hz!r}")
        self.control_hz = None if control_hz is None else float(control_hz)
        self._jit_chunk = jax.jit(self._program.chunk)

    @property
    def program(self) -> PolicyProgram:
        return self._program

    @property
    def params(self) -> Any:
        return self._params

    @property
    def spec(self) -> PolicySpec:
        return self._program.spec

    @property
    def execution(self) -> Execution:
        return self._program.execution

    @property
    def model_chunk_fn(self) -> ChunkFn:
        return self._program.chunk_fn

    # ---- pure functions ----
    def chunk_fn(self, params, obs) -> jax.Array:
        """(B, T, A) raw-unit action chunk for a batch of raw observations (images uint8 or [0, 1] float)."""
        return self._program.chunk(params, obs)

    def initial_state(self, batch_size: int) -> dict[str, jax.Array]:
        """The execution state at an episode start, a dict pytree of (B, ...) arrays."""
        return self._program.initial_state(batch_size)

    def reset_where(self, state, done: jax.Array):
        """Reset the worlds where ``done`` (B,) is true to the episode-start state; the others keep theirs."""
        return self._program.reset_where(state, done)

    def step(self, params, state, obs) -> tuple[jax.Array, dict[str, jax.Array]]:
        """One control tick: (action (B, A) raw units, next state). Pure; jit/vmap-able."""
        return self._program.step(params, state, obs)

    # ---- object API ----
    def _inputs(self, obs) -> dict[str, Any]:
        """Only the arrays the model reads (drops 'task' strings, indices, ...), so jit sees arrays only."""
        if not isinstance(obs, Mapping):
            raise PolicyError(f"observation must be a dict of arrays, got {type(obs).__name__}")
        missing = [k for k in (OBS_STATE, *self.spec.image_keys) if k not in obs]
        if missing:
            raise PolicyError(f"observation is missing {missing}; it has {sorted(obs)}")
        return {k: obs[k] for k in (OBS_STATE, *self.spec.image_keys)}

    def predict_chunk(self, obs) -> np.ndarray:
        """(B, T, A) raw-unit chunk; does not touch the execution state."""
        return np.asarray(self._jit_chunk(self.params, self._inputs(obs)))

    def with_execution(self, execution: Execution) -> "Policy":
        """The same model and variables with another execution mode (e.g. queue vs ensembling)."""
        return Policy(
            self.model_chunk_fn,
            self.params,
            self.spec,
            execution,
            model_type=self.model_type,
            model_config=self.model_config,
            norm_stats=self.norm_stats,
            control_hz=self.control_hz,
        )

    # ---- files ----
    def save(self, directory: str | os.PathLike) -> Path:
        """Write ``policy.json`` (model type, config, spec, execution), ``params.msgpack`` and ``norm_stats.json``.

        Refuses to overwrite an existing policy folder (nothing the user had is lost).
        """
        from flax import serialization

        from jaxact.data.stats import save_norm_stats

        if self.model_type is None or self.model_config is None or self.norm_stats is None:
            raise PolicyError("Policy.save needs model_type, model_config and norm_stats; this policy has none")
        directory = Path(directory)
        if (directory / POLICY_CONFIG_FILE).exists():
            raise PolicyError(f"{directory / POLICY_CONFIG_FILE} already exists; refusing to overwrite a saved policy")
        directory.mkdir(parents=True, exist_ok=True)
        config = self.model_config
        config_dict = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)
        meta = {
            "model_type": self.model_type,
            "model_config": config_dict,
            "spec": dataclasses.asdict(self.spec),
            "execution": dataclasses.asdict(self.execution),
            "control_hz": self.control_hz,
        }
        host_params = jax.tree_util.tree_map(np.asarray, self.params)
        atomic_write_bytes(directory / PARAMS_FILE,
                           serialization.msgpack_serialize(serialization.to_state_dict(host_params)))
        save_norm_stats(directory / NORM_STATS_FILE, self.norm_stats)
        (directory / POLICY_CONFIG_FILE).write_text(json.dumps(meta, indent=2) + "\n")
        return directory

    @classmethod
    def load(cls, directory: str | os.PathLike, execution: Execution | None = None) -> "Policy":
        """Rebuild a saved policy (optionally with another execution mode)."""
        from flax import serialization

        from jaxact.data.stats import load_norm_stats

        directory = Path(directory)
        config_path = directory / POLICY_CONFIG_FILE
        for path in (config_path, directory / PARAMS_FILE, directory / NORM_STATS_FILE):
            if not path.is_file():
                raise PolicyError(f"{path}: missing; a saved policy folder holds {POLICY_CONFIG_FILE}, "
                                  f"{PARAMS_FILE} and {NORM_STATS_FILE}")
        try:
            meta = json.loads(config_path.read_text())
        except json.JSONDecodeError as err:
            raise PolicyError(f"{config_path}: not valid JSON ({err})") from err
        for key in ("model_type", "model_config", "spec", "execution"):
            if key not in meta:
                raise PolicyError(f"{config_path}: missing field {key!r}")
        from jaxact.models import registry  # the models sit above this module

        model_type = meta["model_type"]
        config = registry.config_from_dict(model_type, meta["model_config"], source=f"{config_path} model_config")
        try:
            params = serialization.msgpack_restore((directory / PARAMS_FILE).read_bytes())
        except Exception as err:  # msgpack raises several unrelated types on corrupt input
            raise PolicyError(f"{directory / PARAMS_FILE}: cannot read parameters ({type(err).__name__}: {err})") from err
        norm_stats = load_norm_stats(directory / NORM_STATS_FILE)
        if execution is None:
            execution = dataclass_from_dict(Execution, meta["execution"], source=str(config_path))
        control_hz = meta.get("control_hz")  # absent from policies saved before the rate was recorded
        if control_hz is not None and not (isinstance(control_hz, (int, float)) and control_hz > 0):
            raise PolicyError(f"{config_path}: control_hz must be a positive number of Hz or null, got {control_hz!r}")
        policy = registry.build_policy(model_type, config, params, norm_stats, execution, control_hz=control_hz)
        saved_spec = dataclass_from_dict(PolicySpec, meta["spec"], source=str(config_path))
        if policy.spec != saved_spec:
            raise PolicyError(f"{config_path}: spec {saved_spec} does not match the rebuilt model's {policy.spec}")
        return policy
