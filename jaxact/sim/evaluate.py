"""Batched evaluation of any jaxact policy in the SO-101 sim: one jitted ``lax.scan`` over time, ``vmap`` over worlds,
the worlds of each batch sharded over all local devices.

    result = evaluate(policy, condition="in_distribution", num_episodes=100, seed=0, batch_size=50)
    result["full"]["rate"], result["full"]["ci95"]          # success rate and Wilson 95% interval
    result["episodes"]                                     # per-episode table (list of dicts)
    result["summary"]                                      # JSON-able summary

A policy is a ``jaxact.models.policy.PolicyProtocol``: ``jaxact.models.policy.Policy`` (ACT, BC, any registered
model), ``ScriptedExpert``, ``RandomPolicy``. Its pure ``program.initial_state(batch_size)`` / ``program.step(
params, state, obs) -> (action, state)`` run inside the same jitted loop as the physics and the renderer (ACT's
queue or temporal ensembling, BC's EMA are part of its state); the compiled rollout is cached on the policy's
``program`` and the env config (what changes the compiled code), and ``params`` are its argument, so the cache
holds no parameters and a new policy of the same model and sizes compiles nothing. Policies see the dataset's
keys only; the simulator's ``privileged.*`` truth goes only to a policy with ``uses_privileged_obs = True``.

Episode ``i`` of a seed always starts from ``fold_in(PRNGKey(seed), i)``, whatever the batch size, so results
are reproducible and batches can be resized. Subtasks: ``pick`` (the cube was lifted), ``place`` (it was in the
bowl after a pick), ``full`` (placed and the arm returned home with the cube still in the bowl) — the latched
flags of ``jaxact.sim.env``.

Devices: each batch's worlds are split over a 1-D ``("worlds",)`` mesh of the local devices (``devices=``; default
all), the policy's params replicated. A batch whose size is not a multiple of the device count is padded with
dummy worlds (copies of its first episode's reset key) that are simulated and dropped from every result, so the
episodes, their batches and their results are the same on 1 or N devices.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxact.features import CAMERA_TOP, CAMERA_WRIST, OBS_STATE
from jaxact.files import atomic_write, atomic_write_text
from jaxact.models.policy import PolicyBase, PolicyProtocol
from jaxact.sim import so101
from jaxact.sim.env import BOWL_POS, CUBE_POS, EnvConfig, PickPlaceEnv, policy_observation
from jaxact.sim.mujoco_physics import resolve_physics

SUBTASKS = ("pick", "place", "full")
WORLD_AXIS = "worlds"
WILSON_Z95 = 1.959963984540054


def wilson_interval(successes: int, trials: int, z: float = WILSON_Z95) -> tuple[float, float]:
    """Wilson score interval (lo, hi) of a binomial proportion; (0, 1) for zero trials."""
    if trials < 0 or not 0 <= successes <= trials:
        raise ValueError(f"wilson_interval: expected 0 <= successes <= trials, got {successes}/{trials}")
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


# ------------------------------------------------------------------------------------------ baseline policies
@dataclasses.dataclass(frozen=True)
class RandomPolicy(PolicyBase):
    """Goals = the first observed pose + ``amplitude`` x uniform noise over each joint's range, redrawn every step.

    ``params = {"amplitude": a}`` (a runtime value): a = 1 flails over the whole range, a = 0 holds still
    (``HOLD_PARAMS``). Both are 0% baselines; one compiled rollout serves every amplitude. A
    ``PolicyProtocol`` whose ``program`` is itself (a frozen dataclass holding no parameters).
    """

    seed: int = 0
    uses_privileged_obs = False
    uses_images = False

    @property
    def params(self):
        return {"amplitude": np.float32(1.0)}

    def initial_state(self, batch_size: int):
        return {"key": jax.random.split(jax.random.PRNGKey(self.seed), batch_size),
                "start": jnp.zeros((batch_size, so101.NUM_JOINTS), jnp.float32), "started": jnp.zeros((), bool)}

    def step(self, params, state, obs):
        start = jnp.where(state["started"], state["start"], obs[OBS_STATE].astype(jnp.float32))
        keys = jax.vmap(jax.random.split)(state["key"])
        noise = jax.vmap(lambda k: jax.random.uniform(k, (so101.NUM_JOINTS,), minval=-1.0, maxval=1.0))(keys[:, 1])
        span = jnp.asarray(so101.JOINT_UPPER_LEROBOT - so101.JOINT_LOWER_LEROBOT)
        action = jnp.clip(start + params["amplitude"] * noise * span, so101.JOINT_LOWER_LEROBOT,
                          so101.JOINT_UPPER_LEROBOT)
        return action, {"key": keys[:, 0], "start": start, "started": jnp.ones((), bool)}


HOLD_PARAMS = {"amplitude": np.float32(0.0)}


# ------------------------------------------------------------------------------------------------- result
@dataclasses.dataclass
class EvalResult:
    """Rates with Wilson 95% intervals per subtask, the per-episode table, the summary and written files."""

    pick: dict[str, Any]
    place: dict[str, Any]
    full: dict[str, Any]
    episodes: list[dict[str, Any]]
    summary: dict[str, Any]
    video_paths: list[str] = dataclasses.field(default_factory=list)
    files: dict[str, str] = dataclasses.field(default_factory=dict)
    frames: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # key -> (V, T+1, H, W, 3) uint8

    def __getitem__(self, key: str):
        if key not in ("pick", "place", "full", "episodes", "summary", "video_paths", "files"):
            raise KeyError(f"EvalResult has no {key!r}; use 'pick', 'place', 'full', 'episodes' or 'summary'")
        return getattr(self, key)

    def table(self) -> str:
        """The per-episode table as aligned text (one row per episode)."""
        columns = ("episode_index", "pick", "place", "full", "pick_step", "place_step", "home_step",
                   "cube_x_m", "cube_y_m", "bowl_x_m", "bowl_y_m", "nonfinite_actions", "clipped_actions")
        lines = [" ".join(f"{c:>13}" for c in columns)]
        for row in self.episodes:
            lines.append(" ".join(f"{_fmt(row[c]):>13}" for c in columns))
        return "\n".join(lines)


def _fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4f}"
    return "-" if value is None else str(value)


# --------------------------------------------------------------------------------------------- evaluation
def world_mesh(devices=None) -> Mesh:
    """A 1-D ``("worlds",)`` mesh: ``devices`` None = all local devices, an int n = the first n, or a sequence."""
    local = jax.local_devices()
    if devices is None:
        chosen = local
    elif isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        if not 1 <= int(devices) <= len(local):
            raise ValueError(f"evaluate: devices={devices} but {len(local)} local device(s) exist; expected 1.."
                             f"{len(local)}")
        chosen = local[:int(devices)]
    else:
        chosen = list(devices)
        if not chosen or any(not isinstance(d, jax.Device) for d in chosen):
            raise ValueError(f"evaluate: devices must be None, an int or a non-empty sequence of jax devices, "
                             f"got {devices!r}")
    return Mesh(np.asarray(chosen), (WORLD_AXIS,))


def padded_batch_size(batch_size: int, num_devices: int) -> int:
    """``batch_size`` rounded up to a multiple of ``num_devices`` (the extra worlds are dummies, dropped)."""
    return -(-batch_size // num_devices) * num_devices


class ActionShapeError(ValueError):
    """A policy's step returned actions of another shape than the env's (B, 6)."""


def action_faults(actions: np.ndarray) -> dict[str, np.ndarray]:
    """Per episode, the control steps whose action the env could not take as given: ``actions`` (T, B, 6) in
    LeRobot units -> ``nonfinite_actions`` (B,) steps with a NaN / inf joint (the env holds that joint's previous
    goal) and ``clipped_actions`` (B,) steps with a finite joint outside its range (the env clips it)."""
    actions = np.asarray(actions, np.float32)
    finite = np.isfinite(actions)
    goal_rad = so101.lerobot_to_radians(np.where(finite, actions, np.float32(0)))  # as env.step converts
    outside = finite & ((goal_rad < so101.JOINT_LOWER_RAD) | (goal_rad > so101.JOINT_UPPER_RAD))
    return {"nonfinite_actions": (~finite).any(-1).sum(0), "clipped_actions": outside.any(-1).sum(0)}


def _policy_name(policy) -> str:
    model_type = getattr(policy, "model_type", None)
    return type(policy).__name__ + (f" ({model_type})" if model_type else "")


@functools.lru_cache(maxsize=8)
def batched_env(config: EnvConfig):
    """``(reset, step)`` of ``PickPlaceEnv(config)`` over a batch of worlds, each ``jit(vmap(...))``, one pair per config.

    ``reset(keys (B, 2)) -> EnvState``, ``step(state, action (B, 6)) -> EnvState``. Every rollout program built for
    the same env config calls these same functions, so JAX traces the env (the slow part of tracing a rollout)
    once per config and reuses it for every policy; XLA inlines them into each rollout program.
    """
    env = PickPlaceEnv(config)
    return jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


@functools.lru_cache(maxsize=8)
def batched_render(config: EnvConfig):
    """``render(data, model_fields) -> {camera key: (V, H, W, 3) uint8}`` of ``PickPlaceEnv(config)`` over a batch of
    worlds, ``jit(vmap(env.render_images))``: the frames a rendering env would observe, for worlds stepped
    without rendering (a rollout of a policy that reads no images renders only its video worlds)."""
    env = PickPlaceEnv(config)
    return jax.jit(jax.vmap(env.render_images))


def compiled_rollout(config: EnvConfig, program, batch_size: int, num_steps: int, num_video_worlds: int = 0,
                     mesh: Mesh | None = None):
    """The jitted rollout of one batch, cached per (config, policy program, sizes, mesh) so repeated calls compile
    once. ``program``: a policy's ``program`` (hashable, no parameters: ``initial_state``, ``step``,
    ``uses_privileged_obs``); the parameters are the rollout's argument, never held by the cache.

    ``(params, episode_keys (B, 2)) -> trace`` with (numpy after ``device_get``): ``picked``/``placed``/
    ``returned_home`` (T, B) bool per step (latched); ``cube_start``/``bowl_pos`` (B, 3); ``state`` (T+1, B, 6)
    and ``action`` (T, B, 6) in LeRobot units (state[t] is the observation action[t] answered); and, for the
    first ``num_video_worlds`` worlds, ``frames`` {camera key: (T+1, V, H, W, 3) uint8}. With ``mesh``
    (``world_mesh(devices)``; default: the first local device only) the B worlds are split on its ``"worlds"``
    axis (B must be a multiple of its size) and ``params`` are replicated. Pass keys placed with
    ``NamedSharding(mesh, PartitionSpec("worlds"))`` (as ``evaluate`` does): jit compiles once per input placement.
    """
    # One cache entry per program: the default mesh and an equal mesh built elsewhere (collect's and evaluate's)
    # are the same key, so the expert's evaluation reuses the collection's compiled rollout.
    return _compiled_rollout(config, program, int(batch_size), int(num_steps), int(num_video_worlds),
                             world_mesh(1) if mesh is None else mesh)


@functools.lru_cache(maxsize=8)
def _compiled_rollout(config: EnvConfig, program, batch_size: int, num_steps: int, num_video_worlds: int,
                      mesh: Mesh):
    if batch_size % mesh.devices.size:
        raise ValueError(f"compiled_rollout: batch_size={batch_size} is not a multiple of the mesh's "
                         f"{mesh.devices.size} devices (evaluate pads batches with padded_batch_size)")
    per_world = NamedSharding(mesh, PartitionSpec(WORLD_AXIS))
    replicated = NamedSharding(mesh, PartitionSpec())
    privileged = bool(getattr(program, "uses_privileged_obs", False))
    camera_keys = [k for k in (CAMERA_TOP, CAMERA_WRIST) if config.render] if num_video_worlds else []
    # A policy that reads no images steps a physics-only env; only its video worlds are rendered (in record).
    render_videos_only = config.render and not bool(getattr(program, "uses_images", True))
    batched_reset, batched_step = batched_env(dataclasses.replace(config, render=False) if render_videos_only
                                              else config)
    render_worlds = batched_render(config) if render_videos_only and camera_keys else None

    def on_worlds(tree):
        # Leaves indexed by world (leading axis B) stay split over the devices; scalars etc. are left alone.
        return jax.tree_util.tree_map(
            lambda x: jax.lax.with_sharding_constraint(x, per_world)
            if getattr(x, "ndim", 0) >= 1 and x.shape[0] == batch_size else x, tree)

    def visible(obs):
        return obs if privileged else policy_observation(obs)

    def record(state):
        if render_worlds is not None:
            first = lambda x: x[:num_video_worlds]  # noqa: E731
            frames = render_worlds(jax.tree_util.tree_map(first, state.data),
                                   jax.tree_util.tree_map(first, state.model_fields))
        else:
            frames = {k: state.obs[k][:num_video_worlds] for k in camera_keys}
        return {"state": state.obs[OBS_STATE], **frames}

    def rollout(params, keys):
        state = on_worlds(batched_reset(keys))
        policy_state = on_worlds(program.initial_state(batch_size))
        cube_start, bowl = state.obs[CUBE_POS], state.obs[BOWL_POS]

        def body(carry, _):
            state, policy_state = carry
            action, policy_state = program.step(params, policy_state, visible(state.obs))
            expected = (batch_size, so101.NUM_JOINTS)
            if tuple(jnp.shape(action)) != expected:  # static: raised while tracing, before the env sees it
                raise ActionShapeError(f"its step returned actions of shape {tuple(jnp.shape(action))}; the "
                                       f"SO-101 env takes {expected} (batch, {so101.NUM_JOINTS} joints in LeRobot "
                                       "units)")
            seen = record(state)
            state = on_worlds(batched_step(state, on_worlds(action)))
            out = {"picked": state.picked, "placed": state.placed, "returned_home": state.returned_home,
                   "action": action, "seen": seen}
            return (state, on_worlds(policy_state)), out

        (state, _), trace = jax.lax.scan(body, (state, policy_state), None, length=num_steps)
        last = record(state)
        seen = {k: jnp.concatenate([trace["seen"][k], last[k][None]]) for k in last}
        return {"picked": trace["picked"], "placed": trace["placed"], "returned_home": trace["returned_home"],
                "action": trace["action"], "state": seen.pop("state"), "frames": seen,
                "cube_start": cube_start, "bowl_pos": bowl}

    return jax.jit(rollout, in_shardings=(replicated, per_world))


def episode_keys(seed: int, episode_indices: np.ndarray) -> jax.Array:
    """Reset keys (N, 2) of the given episodes: ``fold_in(PRNGKey(seed), episode_index)``."""
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(episode_indices, jnp.uint32))


def _first_step(flags: np.ndarray) -> int | None:
    hits = np.flatnonzero(flags)
    return int(hits[0]) + 1 if hits.size else None  # control steps taken when the flag first fired


def evaluate(policy, condition: str = "in_distribution", num_episodes: int = 50, seed: int = 0,
             batch_size: int | None = None, *, params: Any = None, env_config: EnvConfig | None = None,
             num_steps: int | None = None, out_dir: str | os.PathLike | None = None, num_videos: int = 2,
             devices=None, allow_control_hz_mismatch: bool = False, verbose: bool = False) -> EvalResult:
    """Roll ``policy`` (a ``PolicyProtocol``) out for ``num_episodes`` episodes of ``condition``; return rates, CIs
    and the table.

    params: the policy's variables (default ``policy.params``). env_config: camera sizes, rendering, control
    rate (its condition is replaced by ``condition``); learned policies need ``render=True`` and the image size
    they were trained on. num_steps: control steps per episode (default ``env_config.episode_steps``).
    num_videos: episodes (the first ones) whose camera frames are kept in ``result.frames`` and, with
    ``out_dir``, written as mp4s (top and wrist side by side, PyAV/libx264). out_dir: if given, also writes
    ``summary.json`` and ``episodes.csv``. devices: where each batch's worlds run, split evenly (None: all
    local devices; an int n: the first n; or a sequence of devices); a batch is padded with dropped dummy worlds
    to a multiple of the device count. allow_control_hz_mismatch: run a policy whose ``control_hz`` (the rate it
    was trained at) differs from the env's (default: a ValueError; its actions are spaced for its own rate).
    Each episode row counts ``nonfinite_actions`` and ``clipped_actions`` (control steps the env held or clipped;
    ``action_faults``), and the summary their totals.
    """
    if not isinstance(num_episodes, int) or num_episodes < 1:
        raise ValueError(f"evaluate: num_episodes must be an int >= 1, got {num_episodes!r}")
    if not isinstance(policy, PolicyProtocol):
        missing = [name for name in ("initial_state", "step", "program", "params", "uses_privileged_obs",
                                     "control_hz") if not hasattr(policy, name)]
        raise TypeError(f"evaluate: policy {type(policy).__name__} is not a jaxact PolicyProtocol (it lacks "
                        f"{missing}); expected initial_state(batch_size), step(params, state, obs), program, "
                        "params, uses_privileged_obs and control_hz (jaxact.models.policy.PolicyBase gives them)")
    config = dataclasses.replace(env_config or EnvConfig(), condition=condition)
    batch_size = min(num_episodes, 64) if batch_size is None else int(batch_size)
    if batch_size < 1:
        raise ValueError(f"evaluate: batch_size must be >= 1, got {batch_size}")
    num_steps = config.episode_steps if num_steps is None else int(num_steps)
    if num_steps < 1:
        raise ValueError(f"evaluate: num_steps must be >= 1, got {num_steps}")
    params = policy.params if params is None else params
    policy_hz = policy.control_hz
    if policy_hz is not None and not math.isclose(float(policy_hz), float(config.control_hz)):
        message = (f"evaluate: policy {_policy_name(policy)} was trained at control_hz={policy_hz:g} but the env "
                   f"runs at control_hz={config.control_hz:g}")
        if not allow_control_hz_mismatch:
            raise ValueError(f"{message}; evaluate at its rate, or pass allow_control_hz_mismatch=True "
                             "(the CLI's --allow-control-hz-mismatch) to run it anyway")
        warnings.warn(f"{message}: its actions are spaced for {policy_hz:g} Hz", stacklevel=2)
    num_videos = max(0, min(int(num_videos), num_episodes, batch_size)) if config.render else 0

    mesh = world_mesh(devices)
    num_devices = int(mesh.devices.size)
    worlds = padded_batch_size(batch_size, num_devices)  # batch_size episodes + dummy worlds, dropped
    rollout = compiled_rollout(config, policy.program, worlds, num_steps, num_videos, mesh)
    num_batches = -(-num_episodes // batch_size)
    indices = np.arange(num_batches * batch_size)  # the last batch is padded with extra episodes, discarded
    keys = episode_keys(seed, indices)
    per_world = NamedSharding(mesh, PartitionSpec(WORLD_AXIS))

    rows: list[dict[str, Any]] = []
    frames = None
    batch_times_s = []
    for b in range(num_batches):
        start = time.perf_counter()
        batch_keys = keys[b * batch_size:(b + 1) * batch_size]
        if worlds > batch_size:
            batch_keys = jnp.concatenate([batch_keys, jnp.repeat(batch_keys[:1], worlds - batch_size, axis=0)])
        try:
            trace = jax.device_get(rollout(params, jax.device_put(batch_keys, per_world)))
        except ActionShapeError as err:
            raise ActionShapeError(f"evaluate: policy {_policy_name(policy)}: {err}") from None
        faults = action_faults(trace["action"])
        batch_times_s.append(time.perf_counter() - start)
        if b == 0 and num_videos:
            frames = trace["frames"]
        for j in range(batch_size):
            episode_index = b * batch_size + j
            if episode_index >= num_episodes:
                break
            picked, placed, home = (trace[k][:, j] for k in ("picked", "placed", "returned_home"))
            rows.append({
                "episode_index": episode_index, "condition": condition, "seed": seed,
                "pick": bool(picked[-1]), "place": bool(placed[-1]), "full": bool(home[-1]),
                "pick_step": _first_step(picked), "place_step": _first_step(placed), "home_step": _first_step(home),
                "cube_x_m": float(trace["cube_start"][j, 0]), "cube_y_m": float(trace["cube_start"][j, 1]),
                "bowl_x_m": float(trace["bowl_pos"][j, 0]), "bowl_y_m": float(trace["bowl_pos"][j, 1]),
                **{name: int(counts[j]) for name, counts in faults.items()},
            })
        if verbose:
            done = rows[-1]["episode_index"] + 1
            print(f"evaluate[{condition}]: {done}/{num_episodes} episodes, batch {batch_times_s[-1]:.1f} s, "
                  f"full so far {sum(r['full'] for r in rows)}/{len(rows)}", flush=True)

    rates = {}
    for subtask in SUBTASKS:
        successes = sum(r[subtask] for r in rows)
        lo, hi = wilson_interval(successes, len(rows))
        rates[subtask] = {"rate": successes / len(rows), "ci95": (lo, hi), "successes": successes,
                          "episodes": len(rows)}
    steady = batch_times_s[1:] or batch_times_s
    env_steps_per_s = batch_size * num_steps / (sum(steady) / len(steady))  # real episodes only
    summary = {
        "policy": type(policy).__name__, "condition": condition, "seed": seed, "num_episodes": num_episodes,
        "batch_size": batch_size, "num_devices": num_devices, "worlds_per_batch": worlds, "num_steps": num_steps, "control_hz": config.control_hz,
        "substeps": config.substeps, "physics": resolve_physics(config.physics), "render": config.render, "image_sizes": config.image_sizes,
        **{s: {"rate": rates[s]["rate"], "ci95": list(rates[s]["ci95"]), "successes": rates[s]["successes"]}
           for s in SUBTASKS},
        **{name: sum(r[name] for r in rows) for name in ("nonfinite_actions", "clipped_actions")},
        "episodes_with_nonfinite_actions": sum(r["nonfinite_actions"] > 0 for r in rows),
        "wall_s": sum(batch_times_s), "first_batch_s": batch_times_s[0],
        "env_steps_per_s": env_steps_per_s, "device": str(mesh.devices.flat[0]),
    }
    result = EvalResult(pick=rates["pick"], place=rates["place"], full=rates["full"], episodes=rows,
                        summary=summary,
                        frames={k: np.moveaxis(v, 1, 0) for k, v in (frames or {}).items()})
    if out_dir is not None:
        _write_outputs(result, Path(out_dir), frames, config)
    return result


def _write_outputs(result: EvalResult, out_dir: Path, frames, config: EnvConfig) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    summary_path = out_dir / "summary.json"
    atomic_write_text(summary_path, json.dumps(result.summary, indent=2) + "\n")
    table_path = out_dir / "episodes.csv"
    with open(table_path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(result.episodes[0]))
        writer.writeheader()
        writer.writerows(result.episodes)
    result.files.update({"summary": str(summary_path), "episodes": str(table_path)})
    if frames:
        keys = [k for k in (CAMERA_TOP, CAMERA_WRIST) if k in frames]
        for v in range(next(iter(frames.values())).shape[1]):
            row = result.episodes[v]
            outcome = "full" if row["full"] else "place" if row["place"] else "pick" if row["pick"] else "fail"
            path = out_dir / f"episode_{v:03d}_{outcome}.mp4"
            write_side_by_side_mp4(path, [frames[k][:, v] for k in keys], fps=int(round(config.control_hz)))
            result.video_paths.append(str(path))


def write_side_by_side_mp4(path: str | os.PathLike, videos: list[np.ndarray], fps: int) -> None:
    """Write cameras side by side as one H.264 mp4 with PyAV. ``videos``: list of (T, H_i, W_i, 3) uint8.

    Frames of different heights are padded (black) to the tallest; the canvas is padded to even sizes
    (yuv420p).
    """
    from jaxact.data.video import VideoEncoder, VideoEncoding

    if not videos:
        raise ValueError("write_side_by_side_mp4: no camera frames given")
    length = videos[0].shape[0]
    if any(v.shape[0] != length or v.ndim != 4 or v.shape[-1] != 3 for v in videos):
        raise ValueError(f"write_side_by_side_mp4: expected (T, H, W, 3) arrays of equal T, got "
                         f"{[v.shape for v in videos]}")
    height = max(v.shape[1] for v in videos)
    padded = [np.pad(v, ((0, 0), (0, height - v.shape[1]), (0, 0), (0, 0))) for v in videos]
    canvas = np.concatenate(padded, axis=2)
    canvas = np.pad(canvas, ((0, 0), (0, canvas.shape[1] % 2), (0, canvas.shape[2] % 2), (0, 0)))
    encoding = VideoEncoding(vcodec="h264", g=None, crf=23, preset="veryfast")

    def encode(tmp: Path) -> None:
        with VideoEncoder(tmp, fps, (int(canvas.shape[1]), int(canvas.shape[2])), encoding,
                          faststart=False) as encoder:
            encoder.write_frames(canvas.astype(np.uint8, copy=False))

    atomic_write(path, encode)
