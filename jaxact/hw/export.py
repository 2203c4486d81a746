"""Self-contained policy bundles: ``export_policy(policy, path)`` and ``load_policy(path)``.

A bundle is a folder that runs a policy with nothing but JAX, numpy and safetensors: no training code, no
flax, optax or orbax::

    path/bundle.json            format, model type and config, control rate, chunk size, cameras and their
                                (H, W), state/action widths, execution mode, batch size, platforms, file hashes
    path/params.safetensors     the policy's variables, flattened to "a/b/c" names (numpy arrays)
    path/norm_stats.json        the normalisation statistics the model was trained with ({feature: {stat: list}})
    path/chunk.jaxexport        jax.export of chunk(params, obs) -> (1, T, A) raw-unit actions
    path/exec_init.jaxexport    jax.export of the execution state at an episode start
    path/exec_step.jaxexport    jax.export of exec_step(state, chunk, restart) -> ((1, A) action, state)

The chunk function is the policy's own pure ``chunk_fn``; the execution functions are the policy's own queue /
temporal ensembling / EMA (``jaxact.models.policy``), fed a given chunk instead of calling the model, so a
control loop can compute chunks elsewhere (another thread, late) and still execute them the policy's way.
Shapes are fixed at batch 1 (one robot): ``observation.state`` (1, S) float32 in raw units and one
``observation.images.<cam>`` (1, H, W, 3) uint8 per camera at the exported size.

``load_policy(path)`` returns an :class:`ExportedPolicy` with the object API of a ``Policy`` at batch 1
(``reset()``, ``select_action(obs)``, ``predict_chunk(obs)``) plus the pure pieces the real-time loop uses
(``initial_state()``, ``execute(state, chunk, restart)``). Its outputs are those of the source policy.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from safetensors.numpy import load_file, save_file

from jaxact.features import IMAGE_PREFIX, OBS_STATE

__all__ = [
    "BUNDLE_FORMAT",
    "BUNDLE_VERSION",
    "DEFAULT_CONTROL_HZ",
    "ExportedPolicy",
    "PolicyBundleError",
    "export_policy",
    "load_policy",
]

BUNDLE_FORMAT = "jaxact.policy_bundle"
BUNDLE_VERSION = 1
# The rate a policy runs at when neither the caller nor the policy says: LeRobot's recording default (fps 30).
DEFAULT_CONTROL_HZ = 30.0
BATCH_SIZE = 1

BUNDLE_FILE = "bundle.json"
PARAMS_FILE = "params.safetensors"
NORM_STATS_FILE = "norm_stats.json"
CHUNK_FILE = "chunk.jaxexport"
EXEC_INIT_FILE = "exec_init.jaxexport"
EXEC_STEP_FILE = "exec_step.jaxexport"
_DATA_FILES = (PARAMS_FILE, NORM_STATS_FILE, CHUNK_FILE, EXEC_INIT_FILE, EXEC_STEP_FILE)


class PolicyBundleError(ValueError):
    """A bad bundle folder or file, a policy that cannot be exported, or an observation of the wrong shape."""


# ------------------------------------------------------------------------------------------ the adapter
@dataclasses.dataclass(frozen=True)
class PolicyParts:
    """What export and the control loop need from a policy, read in one place (:func:`policy_parts`).

    chunk_fn: pure ``(params, obs) -> (B, T, A)`` raw-unit chunk; ``obs`` raw (uint8 images, raw-unit state).
    execution: ``(n_action_steps, temporal_ensemble_coeff, ema_alpha)``.
    image_sizes: ``{image_key: (H, W)}`` the policy expects, in ``image_keys`` order.
    """

    chunk_fn: Any
    params: Any
    image_keys: tuple[str, ...]
    image_sizes: dict[str, tuple[int, int]]
    state_dim: int
    action_dim: int
    chunk_size: int
    execution: tuple[int, float | None, float | None]
    control_hz: float
    model_type: str | None
    model_config: dict | None
    norm_stats: dict | None


def policy_parts(policy, image_sizes: Mapping[str, tuple[int, int]] | None = None,
                 control_hz: float | None = None,
                 fallback_image_sizes: Mapping[str, tuple[int, int]] | None = None) -> PolicyParts:
    """Read a ``jaxact.models.policy.Policy`` (its public attributes and its pure ``chunk_fn`` only).

    ``image_sizes`` ({key: (H, W)}) overrides the sizes read from the model config (ACT's ``image_shapes``,
    BC's ``image_size``). ``control_hz``: the rate the policy was trained at; default the policy's
    ``control_hz`` attribute if it has one, else ``DEFAULT_CONTROL_HZ``. ``fallback_image_sizes``: sizes for
    the cameras that neither ``image_sizes`` nor the config gives (e.g. the cameras' own).
    """
    for name in ("spec", "execution", "params", "chunk_fn"):
        if not hasattr(policy, name):
            raise PolicyBundleError(f"cannot read the policy: {type(policy).__name__} has no {name!r} attribute "
                                    "(expected a jaxact.models.policy.Policy)")
    spec, execution = policy.spec, policy.execution
    image_keys = tuple(spec.image_keys)
    config = getattr(policy, "model_config", None)
    sizes: dict[str, tuple[int, int]] = {key: tuple(int(v) for v in shape)
                                         for key, shape in (fallback_image_sizes or {}).items() if key in image_keys}
    if config is not None and hasattr(config, "image_shapes"):  # ACT: one (H, W) per camera
        sizes.update({key: tuple(int(v) for v in shape) for key, shape in zip(config.image_keys,
                                                                                config.image_shapes)})
    elif config is not None and hasattr(config, "image_size"):  # BC: one size for every camera
        sizes.update({key: tuple(int(v) for v in config.image_size) for key in image_keys})
    if image_sizes is not None:
        sizes.update({key: tuple(int(v) for v in shape) for key, shape in image_sizes.items()})
    for key in image_keys:
        size = sizes.get(key)
        if size is None or len(size) != 2 or min(size) < 1:
            raise PolicyBundleError(f"no image size for camera {key!r} (got {size!r}); pass image_sizes="
                                    f"{{{key!r}: (height, width)}}")
    unknown = sorted(set(image_sizes or {}) - set(image_keys))
    if unknown:
        raise PolicyBundleError(f"image_sizes names cameras {unknown} the policy does not read; it reads "
                                f"{list(image_keys)}")
    if control_hz is None:
        control_hz = getattr(policy, "control_hz", None) or DEFAULT_CONTROL_HZ
    control_hz = float(control_hz)
    if not math.isfinite(control_hz) or control_hz <= 0:
        raise PolicyBundleError(f"control_hz must be a positive number of Hz, got {control_hz!r}")
    config_dict = None
    if config is not None:
        config_dict = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)
    norm_stats = getattr(policy, "norm_stats", None)
    return PolicyParts(
        chunk_fn=policy.chunk_fn,
        params=policy.params,
        image_keys=image_keys,
        image_sizes={key: sizes[key] for key in image_keys},
        state_dim=int(spec.state_dim),
        action_dim=int(spec.action_dim),
        chunk_size=int(spec.chunk_size),
        execution=(int(execution.n_action_steps), execution.temporal_ensemble_coeff, execution.ema_alpha),
        control_hz=control_hz,
        model_type=getattr(policy, "model_type", None),
        model_config=config_dict,
        norm_stats=None if norm_stats is None else {
            k: {n: np.asarray(v) for n, v in s.items()} for k, s in norm_stats.items()},
    )


def execution_functions(execution: tuple[int, float | None, float | None], chunk_size: int, action_dim: int):
    """``(init() -> state, step(state, chunk (1, T, A), restart () bool) -> ((1, A) action, state))``, pure.

    They are the policy's own queue / temporal ensembler / EMA from ``jaxact.models.policy``, built as policies
    whose "model" returns the chunk it is given: ``step`` executes ``chunk`` (the newest chunk, aligned so that
    its index 0 is this tick) the policy's way. In queue mode the chunk is read only when the queue refills
    (every ``n_action_steps`` steps); ``restart`` empties the queue first, so a chunk that arrived late is taken
    at once. EMA smoothing runs after, as in ``Policy.step``, and a restart leaves it alone.
    """
    from jaxact.models.policy import Execution, Policy, PolicySpec

    n_action_steps, coeff, ema_alpha = execution

    def given_chunk(chunk, _prepared_obs):
        return chunk

    chunks = Policy(given_chunk, None, PolicySpec((), 1, action_dim, chunk_size),
                    Execution(n_action_steps=n_action_steps, temporal_ensemble_coeff=coeff))
    ema = None
    if ema_alpha is not None:  # a one-action queue refilled every step, then the policy's EMA
        ema = Policy(given_chunk, None, PolicySpec((), 1, action_dim, 1), Execution(n_action_steps=1,
                                                                                   ema_alpha=ema_alpha))
    no_obs = {OBS_STATE: jnp.zeros((BATCH_SIZE, 1), jnp.float32)}

    def init():
        state = {"chunks": chunks.initial_state(BATCH_SIZE)}
        if ema is not None:
            state["ema"] = ema.initial_state(BATCH_SIZE)
        return state

    def step(state, chunk, restart):
        chunk_state = chunks.reset_where(state["chunks"], jnp.reshape(restart, (1,)))
        action, chunk_state = chunks.step(chunk.astype(jnp.float32), chunk_state, no_obs)
        new_state = {"chunks": chunk_state}
        if ema is not None:
            action, new_state["ema"] = ema.step(action[:, None, :], state["ema"], no_obs)
        return action, new_state

    return init, step


# --------------------------------------------------------------------------------------------- params
def _key_name(entry) -> str:
    for attr in ("key", "idx", "name"):
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return str(entry)


def flatten_params(params) -> tuple[dict[str, np.ndarray], Any, list[str]]:
    """``(flat {"a/b/c": array}, treedef, names in leaf order)``; names must be unique."""
    leaves_with_paths, treedef = jax.tree_util.tree_flatten_with_path(params)
    names = ["/".join(_key_name(e) for e in path) or "value" for path, _ in leaves_with_paths]
    if len(set(names)) != len(names):
        duplicates = sorted({n for n in names if names.count(n) > 1})
        raise PolicyBundleError(f"the policy's variables flatten to duplicate names {duplicates[:5]}")
    flat = {name: np.ascontiguousarray(np.asarray(leaf)) for name, (_, leaf) in zip(names, leaves_with_paths)}
    return flat, treedef, names


# --------------------------------------------------------------------------------------------- export
def _obs_shapes(parts: PolicyParts) -> dict[str, jax.ShapeDtypeStruct]:
    shapes = {OBS_STATE: jax.ShapeDtypeStruct((BATCH_SIZE, parts.state_dim), jnp.float32)}
    for key in parts.image_keys:
        height, width = parts.image_sizes[key]
        shapes[key] = jax.ShapeDtypeStruct((BATCH_SIZE, height, width, 3), jnp.uint8)
    return shapes


def _export_programs(parts: PolicyParts, platforms: tuple[str, ...] | None):
    """(flat params, {file: jax.export.Exported}) for the chunk and execution functions."""
    from jax import export

    flat, treedef, names = flatten_params(parts.params)
    chunk_fn = parts.chunk_fn

    def chunk(flat_params, obs):
        params = jax.tree_util.tree_unflatten(treedef, [flat_params[name] for name in names])
        return chunk_fn(params, obs).astype(jnp.float32)

    init, step = execution_functions(parts.execution, parts.chunk_size, parts.action_dim)
    kwargs = {} if platforms is None else {"platforms": tuple(platforms)}
    param_shapes = {name: jax.ShapeDtypeStruct(value.shape, value.dtype) for name, value in flat.items()}
    chunk_shape = jax.ShapeDtypeStruct((BATCH_SIZE, parts.chunk_size, parts.action_dim), jnp.float32)
    state_shapes = jax.eval_shape(init)
    programs = {
        CHUNK_FILE: export.export(jax.jit(chunk), **kwargs)(param_shapes, _obs_shapes(parts)),
        EXEC_INIT_FILE: export.export(jax.jit(init), **kwargs)(),
        EXEC_STEP_FILE: export.export(jax.jit(step), **kwargs)(
            state_shapes, chunk_shape, jax.ShapeDtypeStruct((), jnp.bool_)),
    }
    return flat, programs


def _metadata(parts: PolicyParts, platforms) -> dict[str, Any]:
    n_action_steps, coeff, ema_alpha = parts.execution
    return {
        "format": BUNDLE_FORMAT,
        "version": BUNDLE_VERSION,
        "model_type": parts.model_type,
        "model_config": parts.model_config,
        "control_hz": parts.control_hz,
        "chunk_size": parts.chunk_size,
        "state_dim": parts.state_dim,
        "action_dim": parts.action_dim,
        "image_keys": list(parts.image_keys),
        "image_sizes": {key: list(parts.image_sizes[key]) for key in parts.image_keys},
        "execution": {"n_action_steps": n_action_steps, "temporal_ensemble_coeff": coeff, "ema_alpha": ema_alpha},
        "batch_size": BATCH_SIZE,
        "platforms": list(platforms),
        "jax_version": jax.__version__,
    }


def _sha256(path: Path) -> str:
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def export_policy(policy, path: str | os.PathLike, *, control_hz: float | None = None,
                  image_sizes: Mapping[str, tuple[int, int]] | None = None,
                  platforms: tuple[str, ...] | None = None, overwrite: bool = False) -> Path:
    """Write ``policy`` as a self-contained bundle folder at ``path`` (see the module docstring); returns it.

    control_hz: the rate the policy was trained at (default: the policy's ``control_hz``, else 30 Hz).
    image_sizes: ``{image_key: (H, W)}``, default the model config's (ACT ``image_shapes``, BC ``image_size``).
    platforms: ``jax.export`` platforms, e.g. ``("cpu", "cuda")``; default the current backend.
    overwrite: replace an existing bundle at ``path``; any other existing folder is refused.
    The folder is written under a temporary name beside ``path`` and renamed into place when complete.
    """
    path = Path(path)
    if path.exists():
        if not overwrite:
            raise PolicyBundleError(f"{path} already exists; refusing to overwrite it (pass overwrite=True to "
                                    "replace a bundle)")
        if not (path / BUNDLE_FILE).is_file():
            raise PolicyBundleError(f"{path} exists and holds no {BUNDLE_FILE}; overwrite=True only replaces a "
                                    "policy bundle, this folder is left untouched")
    parts = policy_parts(policy, image_sizes=image_sizes, control_hz=control_hz)
    flat, programs = _export_programs(parts, platforms)
    meta = _metadata(parts, programs[CHUNK_FILE].platforms)
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        save_file(flat, str(staging / PARAMS_FILE), metadata={"format": BUNDLE_FORMAT})
        norm_stats = {k: {n: np.asarray(v).tolist() for n, v in s.items()} for k, s in (parts.norm_stats or {}).items()}
        (staging / NORM_STATS_FILE).write_text(json.dumps(norm_stats, indent=2) + "\n")
        for name, exported in programs.items():
            (staging / name).write_bytes(bytes(exported.serialize()))
        meta["files"] = {name: _sha256(staging / name) for name in _DATA_FILES}
        (staging / BUNDLE_FILE).write_text(json.dumps(meta, indent=2, default=_json_default) + "\n")
        os.chmod(staging, 0o755)  # mkdtemp makes a private folder
        for name in (*_DATA_FILES, BUNDLE_FILE):
            os.chmod(staging / name, 0o644)
        if path.exists():
            shutil.rmtree(path)
        os.replace(staging, path)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return path


# ----------------------------------------------------------------------------------------------- load
class ExportedPolicy:
    """A policy run from its exported functions, batch 1. Make one with :func:`load_policy`.

    Attributes: ``path``, ``model_type``, ``model_config`` (dict), ``control_hz``, ``chunk_size``,
    ``state_dim``, ``action_dim``, ``image_keys``, ``image_sizes`` ({key: (H, W)}), ``execution``
    ({"n_action_steps", "temporal_ensemble_coeff", "ema_alpha"}), ``norm_stats`` ({feature: {stat: array}}),
    ``platforms``.

    Pure pieces (what :func:`jaxact.hw.run_policy` uses)::

        chunk = policy.predict_chunk(obs)                       # (1, T, A) numpy, raw units
        state = policy.initial_state()
        action, state = policy.execute(state, chunk, restart)   # (1, A) jax array; chunk[:, 0] is this tick
        policy.refills_every                                    # ticks between chunk reads (1 when ensembling)

    Object API, as ``Policy`` at batch 1: ``reset()``, ``select_action(obs) -> (1, A)`` numpy.
    """

    def __init__(self, meta: Mapping[str, Any], params: Mapping[str, np.ndarray], programs: Mapping[str, Any],
                 norm_stats: Mapping[str, Mapping[str, np.ndarray]], path: Path | None = None):
        self.path = path
        self.meta = dict(meta)
        self.model_type = meta.get("model_type")
        self.model_config = meta.get("model_config")
        self.control_hz = float(meta["control_hz"])
        self.chunk_size = int(meta["chunk_size"])
        self.state_dim = int(meta["state_dim"])
        self.action_dim = int(meta["action_dim"])
        self.image_keys = tuple(meta["image_keys"])
        self.image_sizes = {key: tuple(int(v) for v in meta["image_sizes"][key]) for key in self.image_keys}
        self.execution = dict(meta["execution"])
        self.platforms = tuple(meta.get("platforms", ()))
        self.norm_stats = {k: {n: np.asarray(v) for n, v in s.items()} for k, s in norm_stats.items()}
        self.params = dict(params)  # numpy; placed on the device once, at the first chunk
        self._device_params = None
        self._chunk = jax.jit(programs[CHUNK_FILE].call)
        self._init = jax.jit(programs[EXEC_INIT_FILE].call)
        self._step = jax.jit(programs[EXEC_STEP_FILE].call)
        self._state = None
        self._ticks_since_chunk = 0
        self._last_chunk = None

    @property
    def refills_every(self) -> int:
        """Steps between the reads of a chunk: ``n_action_steps`` in queue mode, 1 with temporal ensembling."""
        if self.execution.get("temporal_ensemble_coeff") is not None:
            return 1
        return int(self.execution["n_action_steps"])

    def check_observation(self, obs: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """The arrays the exported chunk function reads, checked: state (1, S) float32, images (1, H, W, 3) uint8."""
        if not isinstance(obs, Mapping):
            raise PolicyBundleError(f"observation must be a dict of arrays, got {type(obs).__name__}")
        missing = [k for k in (OBS_STATE, *self.image_keys) if k not in obs]
        if missing:
            raise PolicyBundleError(f"observation is missing {missing}; it has {sorted(obs)}")
        state = np.asarray(obs[OBS_STATE], dtype=np.float32)
        if state.shape != (BATCH_SIZE, self.state_dim):
            raise PolicyBundleError(f"observation[{OBS_STATE!r}] has shape {state.shape}; the bundle expects "
                                    f"({BATCH_SIZE}, {self.state_dim})")
        out = {OBS_STATE: state}
        for key in self.image_keys:
            image = np.asarray(obs[key])
            expected = (BATCH_SIZE, *self.image_sizes[key], 3)
            if image.shape != expected or image.dtype != np.uint8:
                raise PolicyBundleError(f"observation[{key!r}] is {image.dtype} {image.shape}; the bundle expects "
                                        f"uint8 {expected} (resize the camera to {self.image_sizes[key]})")
            out[key] = image
        return out

    def predict_chunk(self, obs: Mapping[str, Any]) -> np.ndarray:
        """(1, T, A) float32 raw-unit chunk for one observation; does not touch the execution state."""
        if self._device_params is None:
            self._device_params = jax.device_put(self.params)
        return np.asarray(self._chunk(self._device_params, self.check_observation(obs)))

    def initial_state(self):
        """The execution state at an episode start (a dict pytree of jax arrays)."""
        return self._init()

    def execute(self, state, chunk, restart: bool = False):
        """One tick of the policy's queue / ensembler / EMA over the given chunk: ``((1, A) action, state)``.

        ``chunk`` (1, T, A): the newest chunk with index 0 at this tick. ``restart``: take ``chunk`` now even
        if the queue still holds actions (a chunk that arrived late).
        """
        # numpy arguments take jit's fast path (jnp.asarray would cost more than the step itself)
        return self._step(state, np.asarray(chunk, np.float32), np.bool_(restart))

    def reset(self) -> None:
        """Start a new episode (the next select_action predicts afresh)."""
        self._state = None

    def select_action(self, obs: Mapping[str, Any]) -> np.ndarray:
        """(1, A) raw-unit action for this tick, predicting a chunk exactly when the source policy would."""
        if self._state is None:
            self._state, self._ticks_since_chunk = self.initial_state(), self.refills_every
        if self._ticks_since_chunk >= self.refills_every:
            self._last_chunk, self._ticks_since_chunk = self.predict_chunk(obs), 0
        action, self._state = self.execute(self._state, self._last_chunk)
        self._ticks_since_chunk += 1
        return np.asarray(action)

    def zero_observation(self) -> dict[str, np.ndarray]:
        """An observation of zeros at the bundle's shapes (for warming up)."""
        obs = {OBS_STATE: np.zeros((BATCH_SIZE, self.state_dim), np.float32)}
        for key in self.image_keys:
            obs[key] = np.zeros((BATCH_SIZE, *self.image_sizes[key], 3), np.uint8)
        return obs

    def warm_up(self, chunk: bool = True) -> float | None:
        """Compile the execution functions and (``chunk``) the chunk function on zeros; returns the seconds of
        one compiled chunk call (None without ``chunk``)."""
        import time

        zeros = np.zeros((BATCH_SIZE, self.chunk_size, self.action_dim), np.float32)
        jax.block_until_ready(self.execute(self.initial_state(), zeros, True))
        if not chunk:
            return None
        obs = self.zero_observation()
        self.predict_chunk(obs)
        start = time.perf_counter()
        self.predict_chunk(obs)
        return time.perf_counter() - start

    def __repr__(self) -> str:
        cameras = ", ".join(f"{k.removeprefix(IMAGE_PREFIX)} {h}x{w}" for k, (h, w) in self.image_sizes.items())
        return (f"ExportedPolicy({self.model_type}, {self.control_hz:g} Hz, chunk {self.chunk_size}, "
                f"state {self.state_dim}, action {self.action_dim}, cameras [{cameras}], "
                f"execution {self.execution})")


def exported_from_policy(policy, image_sizes=None, control_hz=None, platforms=None,
                         fallback_image_sizes=None) -> ExportedPolicy:
    """An :class:`ExportedPolicy` straight from a ``Policy`` in memory (the same programs a bundle holds)."""
    parts = policy_parts(policy, image_sizes=image_sizes, control_hz=control_hz,
                         fallback_image_sizes=fallback_image_sizes)
    flat, programs = _export_programs(parts, platforms)
    return ExportedPolicy(_metadata(parts, programs[CHUNK_FILE].platforms), flat, programs,
                          parts.norm_stats or {})


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PolicyBundleError(f"{path}: missing; a policy bundle holds {BUNDLE_FILE} and {list(_DATA_FILES)}") \
            from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise PolicyBundleError(f"{path}: not valid JSON ({err})") from err


def load_policy(path: str | os.PathLike, *, verify: bool = True) -> ExportedPolicy:
    """Load a bundle written by :func:`export_policy`. Imports only JAX, numpy and safetensors.

    verify: check every file against the SHA-256 recorded in ``bundle.json`` (a bundle copied incompletely or
    edited fails with the file named).
    """
    from jax import export

    path = Path(path)
    meta_path = path / BUNDLE_FILE
    if not path.is_dir():
        raise PolicyBundleError(f"{path}: not a folder; expected a policy bundle written by export_policy")
    meta = _read_json(meta_path)
    if not isinstance(meta, dict) or meta.get("format") != BUNDLE_FORMAT:
        raise PolicyBundleError(f"{meta_path}: format is {meta.get('format') if isinstance(meta, dict) else meta!r}"
                                f", expected {BUNDLE_FORMAT!r}")
    if meta.get("version") != BUNDLE_VERSION:
        raise PolicyBundleError(f"{meta_path}: version {meta.get('version')!r}; this jaxact reads version "
                                f"{BUNDLE_VERSION}")
    for field in ("control_hz", "chunk_size", "state_dim", "action_dim", "image_keys", "image_sizes", "execution",
                  "files"):
        if field not in meta:
            raise PolicyBundleError(f"{meta_path}: missing field {field!r}")
    for name in _DATA_FILES:
        file = path / name
        if not file.is_file():
            raise PolicyBundleError(f"{file}: missing; a policy bundle holds {list(_DATA_FILES)}")
        if verify and _sha256(file) != meta["files"].get(name):
            raise PolicyBundleError(f"{file}: SHA-256 differs from the one in {meta_path}; the bundle is "
                                    "incomplete or was modified (export it again)")
    try:
        params = load_file(str(path / PARAMS_FILE))
    except Exception as err:  # safetensors raises its own error types on corrupt input
        raise PolicyBundleError(f"{path / PARAMS_FILE}: cannot read the parameters ({type(err).__name__}: {err})") \
            from err
    norm_stats = _read_json(path / NORM_STATS_FILE)
    programs = {}
    for name in (CHUNK_FILE, EXEC_INIT_FILE, EXEC_STEP_FILE):
        try:
            programs[name] = export.deserialize(bytearray((path / name).read_bytes()))
        except Exception as err:  # flatbuffers / StableHLO errors on corrupt input
            raise PolicyBundleError(f"{path / name}: cannot deserialise the exported function "
                                    f"({type(err).__name__}: {err})") from err
    backend = jax.default_backend()
    runnable = {"gpu": ("cuda", "rocm")}.get(backend, (backend,))
    if not set(runnable) & set(programs[CHUNK_FILE].platforms):
        raise PolicyBundleError(f"{path}: exported for {list(programs[CHUNK_FILE].platforms)}, this process runs "
                                f"on {backend!r} (export with platforms=(..., {runnable[0]!r}))")
    return ExportedPolicy(meta, params, programs, norm_stats, path=path)
