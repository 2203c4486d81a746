"""Scripted demonstrations in the SO-101 sim, written as a LeRobotDataset v3.0 through ``jaxact.data.DatasetWriter``.

    summary = collect(50, "datasets/sim_pick_place", condition="in_distribution", seed=0)

The study's layout: cameras ``observation.images.top`` and ``observation.images.wrist`` (uint8 video), 6-D
``observation.state`` and ``action`` in the SO-101's LeRobot units (degrees, gripper 0-100), ``fps`` = the
control rate (10), robot type ``so101_follower``, one task string. Frame ``t`` holds the observation before
action ``t`` and that action (as LeRobot's record loop stores them). Rollouts run batched in one jitted scan;
by default only episodes the expert completed (``full`` success) are written, in attempt order, until
``num_episodes`` are saved.

The study's demonstrations (teleoperation-paced, ~337 frames each, episodes ended by the operator once the arm
is back at rest)::

    collect(50, "datasets/sim_study", env_config=EnvConfig.study(),
            expert=ScriptedExpert(config=ExpertConfig.teleop()), idle_tail_s=1.0)
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from jaxact.features import ACTION, CAMERA_TOP, CAMERA_WRIST, OBS_STATE
from jaxact.sim.env import EnvConfig
from jaxact.sim.evaluate import WORLD_AXIS, compiled_rollout, episode_keys, padded_batch_size, world_mesh
from jaxact.sim.expert import ScriptedExpert
from jaxact.sim.mujoco_physics import resolve_physics

DEFAULT_TASK = "Put the red cube in the bowl"
ROBOT_TYPE = "so101_follower"


def collect(num_episodes: int, out_dir: str | os.PathLike, condition: str = "in_distribution", seed: int = 0, *,
            batch_size: int | None = None, env_config: EnvConfig | None = None,
            expert: ScriptedExpert | None = None, task: str = DEFAULT_TASK, video_codec: str = "libsvtav1",
            keep_failed: bool = False, max_attempts: int | None = None, idle_tail_s: float | None = None,
            devices=None,
            verbose: bool = False) -> dict[str, Any]:
    """Write ``num_episodes`` expert demonstrations to a new LeRobotDataset v3.0 at ``out_dir``.

    env_config: image sizes, control rate, episode length (its condition is replaced by ``condition``).
    keep_failed: also write episodes the expert did not complete. max_attempts: episodes to try at most
    (default 2 * num_episodes + batch_size); raises RuntimeError when too few succeed, keeping the episodes
    already saved. idle_tail_s: None writes all ``episode_steps`` frames of every episode; a number ends each
    episode that long after the expert's last new goal (``demo_lengths``), as an operator stops recording once
    the arm is back at rest; an episode counts as completed when it is by its last written frame. devices: where
    each batch's worlds run, as in ``evaluate`` (None: all local devices), so the expert's evaluation with the
    same env config and batch size reuses this compiled rollout. Returns a summary (root, episodes written, their
    lengths and total frames, attempts, success counts, wall time).
    """
    from jaxact.data import DatasetWriter, so101_features

    if not isinstance(num_episodes, int) or num_episodes < 1:
        raise ValueError(f"collect: num_episodes must be an int >= 1, got {num_episodes!r}")
    if not isinstance(task, str) or not task.strip():
        raise ValueError(f"collect: task must be a non-empty string, got {task!r}")
    config = dataclasses.replace(env_config or EnvConfig(), condition=condition, render=True)
    expert = expert or ScriptedExpert(control_hz=config.control_hz)
    if getattr(expert, "control_hz", config.control_hz) != config.control_hz:
        raise ValueError(f"collect: expert.control_hz={expert.control_hz} differs from the env's "
                         f"control_hz={config.control_hz}")
    fps = config.control_hz
    if abs(fps - round(fps)) > 1e-9:
        raise ValueError(f"collect: LeRobot datasets need an integer fps; control_hz={config.control_hz}")
    batch_size = min(num_episodes, 16) if batch_size is None else int(batch_size)
    if batch_size < 1:
        raise ValueError(f"collect: batch_size must be >= 1, got {batch_size}")
    max_attempts = 2 * num_episodes + batch_size if max_attempts is None else int(max_attempts)
    if idle_tail_s is not None and not idle_tail_s >= 0:
        raise ValueError(f"collect: idle_tail_s must be None or >= 0 seconds, got {idle_tail_s!r}")

    mesh = world_mesh(devices)
    worlds = padded_batch_size(batch_size, int(mesh.devices.size))  # batch_size episodes + dropped dummy worlds
    per_world = NamedSharding(mesh, PartitionSpec(WORLD_AXIS))
    rollout = compiled_rollout(config, expert, worlds, config.episode_steps, batch_size, mesh)
    steps = config.episode_steps
    features = so101_features({"top": config.top_size_hw, "wrist": config.wrist_size_hw})
    start = time.perf_counter()
    attempts = successes = written = 0
    lengths: list[int] = []
    with DatasetWriter.create(Path(out_dir), fps=int(round(fps)), features=features, robot_type=ROBOT_TYPE,
                              video_codec=video_codec) as writer:
        while written < num_episodes:
            if attempts >= max_attempts:
                raise RuntimeError(f"collect: only {written}/{num_episodes} episodes written after {attempts} "
                                   f"attempts ({successes} expert successes) in {out_dir}; the saved episodes "
                                   f"stay readable")
            keys = episode_keys(seed, np.arange(attempts, attempts + worlds))  # the dummies' results are unused
            trace = jax.device_get(rollout(expert.params, jax.device_put(keys, per_world)))
            batch_lengths = (np.full(worlds, steps) if idle_tail_s is None
                             else demo_lengths(trace["action"], fps, idle_tail_s))
            for j in range(batch_size):
                if written >= num_episodes or attempts >= max_attempts:
                    break
                attempts += 1
                length = int(batch_lengths[j])
                success = bool(trace["returned_home"][length - 1, j])
                successes += success
                if not (success or keep_failed):
                    continue
                lengths.append(length)
                for t in range(length):
                    writer.add_frame({OBS_STATE: trace["state"][t, j], ACTION: trace["action"][t, j],
                                      **{key: trace["frames"][key][t, j] for key in (CAMERA_TOP, CAMERA_WRIST)}},
                                     task=task)
                writer.save_episode()
                written += 1
            if verbose:
                print(f"collect[{condition}]: {written}/{num_episodes} written, {successes}/{attempts} expert "
                      f"successes", flush=True)
    return {"root": str(Path(out_dir)), "episodes": written, "attempts": attempts, "expert_successes": successes,
            "condition": condition, "seed": seed, "fps": int(round(fps)), "episode_steps": config.episode_steps,
            "physics": resolve_physics(config.physics),
            "episode_lengths": lengths, "frames": int(sum(lengths)), "wall_s": time.perf_counter() - start}


def demo_lengths(actions: np.ndarray, control_hz: float, idle_tail_s: float) -> np.ndarray:
    """Frames to keep of each episode: through its last new goal, then ``idle_tail_s`` of holding still.

    actions: (T, B, 6), one rollout's goals. The last new goal is the last step whose action differs from the
    one before (step 0 if none does); the count is capped at T. Returns (B,) int64 in 1..T.
    """
    actions = np.asarray(actions)
    if actions.ndim != 3 or actions.shape[0] < 1:
        raise ValueError(f"demo_lengths: expected actions (T, B, A) with T >= 1, got shape {actions.shape}")
    steps = actions.shape[0]
    changed = np.any(actions[1:] != actions[:-1], axis=-1)  # (T - 1, B): step t + 1 set a new goal
    last_new = np.where(changed.any(axis=0), steps - 1 - np.argmax(changed[::-1], axis=0), 0)
    tail = int(round(idle_tail_s * control_hz))
    return np.minimum(last_new + 1 + tail, steps).astype(np.int64)
