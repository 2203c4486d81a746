"""The study's demonstrations in the sim: how big the cube is in the top camera and what a frame costs at each
resolution, and the pace and success of the teleoperation-paced expert. One JSON line per part.

    python benchmarks/demos.py cameras [--sizes 96x128 120x160 240x320 480x640] [--scenes 8] [--png-dir DIR]
    python benchmarks/demos.py demos [--episodes 48] [--batch 16] [--seed 0] [--backend mjx|mujoco]

``cameras``: at each (height, width) both cameras render the reset scenes of ``--scenes`` in-distribution
episodes (the scene's fixed light). The cube's footprint is the count of its red pixels in the top image (the
arm is at home, clear of it) and the side it spans, projected; the cost is the wall time of one jitted render
of one world (top camera alone, and both cameras = one env step's images), the best of ``--repeats``, on
whatever device JAX uses, with the process's CPU time beside it (on a shared CPU the wall time counts other
jobs too). ``--png-dir`` also writes the top image of the first scenes of ``EnvConfig.study()``
(its lighting varies) at ``--png-size`` as PNG files.

``demos``: ``--episodes`` in-distribution episodes of ``ScriptedExpert(config=ExpertConfig.teleop())`` in
``EnvConfig.study()`` (physics only, MJX, batched like ``jaxact.sim.collect``): pick / place / full success,
the demonstration lengths that ``collect(..., idle_tail_s=1.0)`` writes (median, spread) and the steps at which
each flag first fired. ``--backend mujoco`` replays the same actions in C MuJoCo instead (minutes, not
hours, on a CPU; MJX is the reference).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxact.features import CAMERA_TOP
from jaxact.sim import so101
from jaxact.sim.collect import demo_lengths
from jaxact.sim.env import EnvConfig, PickPlaceEnv
from jaxact.sim.evaluate import compiled_rollout, episode_keys
from jaxact.sim.expert import ExpertConfig, ScriptedExpert


def _size(text: str) -> tuple[int, int]:
    height, width = (int(v) for v in text.lower().split("x"))
    return height, width


def _red_pixels(image: np.ndarray) -> np.ndarray:
    """The cube's pixels under the scene's fixed light (its colour is 0.85, 0.1, 0.1)."""
    image = image.astype(np.int32)
    return (image[..., 0] > 120) & (image[..., 1] < 70) & (image[..., 2] < 70)


def _render_fn(env: PickPlaceEnv, cameras: tuple[str, ...]):
    from jaxact.sim import render

    def images(data, fields):
        light = render.Light.from_model(env.mj_model, light_dir=fields["light_dir"],
                                        light_diffuse=fields["light_diffuse"], light_ambient=fields["light_ambient"])
        out = []
        for cam in cameras:
            cid = env.camera_ids[cam]
            height, width = env.config.top_size_hw if cam == "top" else env.config.wrist_size_hw
            out.append(render.render_camera(env._render_scene, data.geom_xpos, data.geom_xmat, data.cam_xpos[cid],
                                            data.cam_xmat[cid], fovy_deg=float(env.mj_model.cam_fovy[cid]),
                                            height=height, width=width, light=light,
                                            geom_rgba=fields["geom_rgba"], shadows=env.config.shadows))
        return out

    return images


def _load() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def _best_time(fn, args, repeats: int) -> tuple[float, float]:
    """(wall s, CPU s of this process) of the fastest of ``repeats`` calls; the CPU time holds on a shared
    machine, where the wall time also counts other jobs' use of the cores."""
    best = (math.inf, math.inf)
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(*args))
        best = min(best, (time.perf_counter() - start, time.process_time() - start_cpu))
    return best


def cameras(args) -> dict:
    physics = PickPlaceEnv(EnvConfig(render=False))
    keys = episode_keys(args.seed, np.arange(args.scenes))
    states = jax.jit(jax.vmap(physics.reset))(keys)
    one = jax.tree_util.tree_map(lambda x: x[0], (states.data, states.model_fields))
    m = physics.mj_model
    top = m.cam("top").id
    depth_m = float(m.cam_pos[top][2]) - 2 * so101.CUBE_HALF_SIZE_M  # the camera looks straight down
    results = []
    for height, width in args.sizes:
        env = PickPlaceEnv(EnvConfig(top_size_hw=(height, width), wrist_size_hw=(height, width)))
        top_only = jax.jit(_render_fn(env, ("top",)))
        both = jax.jit(_render_fn(env, ("top", "wrist")))
        start = time.perf_counter()
        jax.block_until_ready(top_only(*one))
        compile_s = time.perf_counter() - start
        jax.block_until_ready(both(*one))
        (top_s, top_cpu_s), (both_s, both_cpu_s) = (_best_time(f, one, args.repeats) for f in (top_only, both))
        images = np.asarray(jax.jit(jax.vmap(lambda d, f: top_only(d, f)[0]))(states.data, states.model_fields))
        counts = np.array([_red_pixels(image).sum() for image in images])
        focal_px = (height / 2) / math.tan(math.radians(float(m.cam_fovy[top])) / 2)
        results.append({
            "height": height, "width": width,
            "cube_side_px": round(2 * so101.CUBE_HALF_SIZE_M / depth_m * focal_px, 2),
            "cube_pixels_mean": float(counts.mean()), "cube_pixels_min": int(counts.min()),
            "table_mm_per_px": round(1000 * float(m.cam_pos[top][2]) / focal_px, 2),
            "top_render_s": round(top_s, 4), "top_render_cpu_s": round(top_cpu_s, 4),
            "both_cameras_render_s": round(both_s, 4), "both_cameras_render_cpu_s": round(both_cpu_s, 4),
            "compile_s": round(compile_s, 1)})
        print(json.dumps({"benchmark": "demos_cameras_size", **results[-1]}), flush=True)
    record = {"benchmark": "demos_cameras", "device": str(jax.devices()[0]), "scenes": args.scenes,
              "shadows": True, "load_average_1min": _load(), "results": results}
    if args.png_dir:
        record["png"] = write_pngs(Path(args.png_dir), args.png_size, args.seed, min(args.scenes, 4))
    return record


def write_pngs(out_dir: Path, size: tuple[int, int], seed: int, count: int) -> list[str]:
    """The top image of the first ``count`` reset scenes of ``EnvConfig.study()`` at ``size``, as PNG files."""
    import matplotlib.image

    config = dataclasses.replace(EnvConfig.study(), top_size_hw=size, wrist_size_hw=size)
    env = PickPlaceEnv(config)
    states = jax.jit(jax.vmap(env.reset))(episode_keys(seed, np.arange(count)))
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, image in enumerate(np.asarray(states.obs[CAMERA_TOP])):
        path = out_dir / f"top_{size[0]}x{size[1]}_episode{i}.png"
        matplotlib.image.imsave(path, image)
        paths.append(str(path))
    return paths


def _mujoco_rollout(env: PickPlaceEnv, expert: ScriptedExpert, batch: int):
    """(None, keys) -> trace like ``compiled_rollout``'s: the expert's open-loop actions from MJX resets (JAX),
    the physics replayed in C MuJoCo (``PickPlaceEnv.replay_in_mujoco``)."""

    @jax.jit
    def plan(keys):
        state = jax.vmap(env.reset)(keys)

        def body(policy_state, _):
            action, policy_state = expert.step(None, policy_state, state.obs)  # reads only the first obs
            return policy_state, action

        return state, jax.lax.scan(body, expert.initial_state(batch), None, length=env.config.episode_steps)[1]

    def rollout(_, keys):
        state, actions = jax.device_get(plan(keys))
        return {"action": actions, **env.replay_in_mujoco(actions, state.data.qpos, state.model_fields["body_pos"])}

    return rollout


def demos(args) -> dict:
    config = dataclasses.replace(EnvConfig.study(), render=False)
    expert = ScriptedExpert(control_hz=config.control_hz, config=ExpertConfig.teleop())
    if args.backend == "mjx":
        rollout = compiled_rollout(config, expert, args.batch, config.episode_steps)
    else:
        rollout = _mujoco_rollout(PickPlaceEnv(config), expert, args.batch)
    rows, wall = [], []
    for first in range(0, args.episodes, args.batch):
        start = time.perf_counter()
        trace = jax.device_get(rollout(None, episode_keys(args.seed, np.arange(first, first + args.batch))))
        wall.append(time.perf_counter() - start)
        lengths = demo_lengths(trace["action"], config.control_hz, args.idle_tail_s)
        for j in range(min(args.batch, args.episodes - first)):
            flags = {k: trace[k][:, j] for k in ("picked", "placed", "returned_home")}
            first_step = {k: int(np.argmax(v)) + 1 if v.any() else None for k, v in flags.items()}
            rows.append({"episode": first + j, "length": int(lengths[j]),
                         "pick": bool(flags["picked"][-1]), "place": bool(flags["placed"][-1]),
                         "full": bool(flags["returned_home"][lengths[j] - 1]),
                         "pick_step": first_step["picked"], "place_step": first_step["placed"],
                         "home_step": first_step["returned_home"]})
        print(json.dumps({"benchmark": "demos_batch", "episodes": len(rows), "batch_s": round(wall[-1], 1),
                          "full_so_far": sum(r["full"] for r in rows)}), flush=True)
    lengths = np.array([r["length"] for r in rows])
    full = [r for r in rows if r["full"]]
    return {"benchmark": "demos", "backend": args.backend, "device": str(jax.devices()[0]), "episodes": len(rows),
            "seed": args.seed,
            "episode_steps": config.episode_steps, "idle_tail_s": args.idle_tail_s,
            **{k: sum(r[k] for r in rows) for k in ("pick", "place", "full")},
            "length_median": float(np.median(lengths)), "length_mean": float(lengths.mean()),
            "length_p5_p95": [float(v) for v in np.percentile(lengths, [5, 95])],
            "length_min_max": [int(lengths.min()), int(lengths.max())],
            "frames_of_50_completed": int(sum(r["length"] for r in full[:50])),
            "max_motion_steps": int(math.ceil(expert.config.max_duration_s * config.control_hz)),
            "first_batch_s": round(wall[0], 1), "wall_s": round(sum(wall), 1), "failures": [r for r in rows
                                                                                           if not r["full"]]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("part", choices=("cameras", "demos"))
    parser.add_argument("--sizes", type=_size, nargs="+", default=[(96, 128), (120, 160), (240, 320), (480, 640)])
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--png-dir", default=None)
    parser.add_argument("--png-size", type=_size, default=EnvConfig.study().top_size_hw)
    parser.add_argument("--episodes", type=int, default=48)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--idle-tail-s", type=float, default=1.0)
    parser.add_argument("--backend", choices=("mjx", "mujoco"), default="mjx",
                        help="physics of the demos part: MJX (as collect) or a C MuJoCo replay (fast on CPU)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    record = cameras(args) if args.part == "cameras" else demos(args)
    print(json.dumps(record), flush=True)


if __name__ == "__main__":
    main()
