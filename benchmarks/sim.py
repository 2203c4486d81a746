"""SO-101 pick-and-place sim throughput: MJX (vmapped worlds) vs CPU MuJoCo, physics only and with both cameras.

One JSON line per measurement, then a summary line:

    {"benchmark": "sim", "backend": "mjx", "worlds": 1024, "render": true, "env_steps_per_s": ..., ...}
    {"benchmark": "sim", "backend": "mujoco_cpu", "render": true, "env_steps_per_s": ..., ...}
    {"benchmark": "sim_summary", "speedup_render": ..., "speedup_physics": ..., ...}

An env step is one 10 Hz control step (20 physics steps of 5 ms) of the scripted expert, so contacts happen as
they do in evaluation. The CPU baseline replays the same expert actions in C MuJoCo (``mj_step``, one thread)
and renders both cameras with ``mujoco.Renderer`` (set ``MUJOCO_GL=egl`` or ``osmesa``) in the same run.
``--act-episodes N`` also times ``jaxact.sim.evaluate`` of an ACT policy (LeRobot's default config, random
weights: speed only) over N rendered episodes (``--act-only``: just that). ``--devices N`` splits the worlds of every MJX run (and the ACT
evaluation, through ``evaluate(devices=N)``) over the first N local devices (``jaxact.sim.evaluate.world_mesh``);
a world count that is not a multiple of N is reported as an error line.

    python benchmarks/sim.py                                   # the default sweep
    python benchmarks/sim.py --devices 8 --worlds 1024 4096    # worlds split over 8 GPUs of one host
    python benchmarks/sim.py --worlds 12 --steps 20 --height 72 --width 96 --cpu-steps 200 \
        --env-physics mjx mujoco                               # a CPU: MJX vs the C MuJoCo host physics
    python benchmarks/sim.py --worlds 2 --steps 4 --cpu-steps 20 --height 32 --width 32 --act-episodes 2 \
        --act-batch 2 --act-tiny                                # a CPU smoke run
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from jaxact.sim import EnvConfig, PickPlaceEnv, ScriptedExpert, so101
from jaxact.sim.evaluate import WORLD_AXIS, world_mesh


def _line(record: dict) -> None:
    print(json.dumps(record), flush=True)


def mjx_throughput(worlds: int, render: bool, steps: int, height: int, width: int, shadows: bool,
                   devices: int = 1, physics: str = "mjx"):
    """env-steps/s of ``worlds`` vmapped worlds driven by the expert for ``steps`` control steps, the worlds
    split over the first ``devices`` local devices; ``physics`` "mjx", or "mujoco" (the env's C MuJoCo host
    physics inside the same jitted rollout: backend ``mujoco_host``)."""
    config = EnvConfig(render=render, top_size_hw=(height, width), wrist_size_hw=(height, width), shadows=shadows,
                       physics=physics)
    env = PickPlaceEnv(config)
    expert = ScriptedExpert()
    mesh = world_mesh(devices)
    if worlds % devices:
        raise ValueError(f"--worlds {worlds} is not a multiple of --devices {devices}")
    per_world = NamedSharding(mesh, PartitionSpec(WORLD_AXIS))

    def on_worlds(tree):
        return jax.tree_util.tree_map(lambda x: jax.lax.with_sharding_constraint(x, per_world)
                                      if x.ndim >= 1 and x.shape[0] == worlds else x, tree)

    @jax.jit
    def run(keys):
        state = on_worlds(jax.vmap(env.reset)(keys))
        start_qpos = state.data.qpos[0]
        policy_state = on_worlds(expert.initial_state(worlds))

        def body(carry, _):
            state, policy_state = carry
            action, policy_state = expert.step(None, policy_state, state.obs)
            return (on_worlds(jax.vmap(env.step)(state, action)), on_worlds(policy_state)), action

        (state, _), actions = jax.lax.scan(body, (state, policy_state), None, length=steps)
        checksum = state.obs["observation.state"].sum()
        if render:
            checksum = checksum + state.obs["observation.images.top"].astype(jnp.float32).mean()
        return checksum, actions, start_qpos

    keys = jax.device_put(jax.random.split(jax.random.PRNGKey(0), worlds), per_world)
    start = time.perf_counter()
    jax.block_until_ready(run(keys))
    compile_s = time.perf_counter() - start
    keys = jax.device_put(jax.random.split(jax.random.PRNGKey(1), worlds), per_world)
    start = time.perf_counter()
    checksum, actions, start_qpos = jax.block_until_ready(run(keys))
    wall_s = time.perf_counter() - start
    env_steps_per_s = worlds * steps / wall_s
    record = {"benchmark": "sim", "backend": "mjx" if physics == "mjx" else "mujoco_host", "worlds": worlds, "render": render, "steps": steps,
              "substeps": config.substeps, "image_hw": [height, width] if render else None, "shadows": shadows,
              "env_steps_per_s": env_steps_per_s, "physics_steps_per_s": env_steps_per_s * config.substeps,
              "wall_s": wall_s, "compile_and_first_run_s": compile_s, "finite": bool(np.isfinite(checksum)),
              "device": str(jax.devices()[0]), "devices": devices,
              "env_steps_per_s_per_device": env_steps_per_s / devices,
              "solver_iterations": [int(env.mj_model.opt.iterations), int(env.mj_model.opt.ls_iterations)]}
    return record, (np.asarray(actions[:, 0]), np.asarray(start_qpos))


def cpu_throughput(replay, render: bool, height: int, width: int, min_steps: int):
    """env-steps/s of C MuJoCo replaying one MJX world (actions (T, 6) from its start qpos), optionally
    rendering both cameras."""
    actions_lerobot, start_qpos = replay
    model = so101.load_model()
    data = mujoco.MjData(model)
    substeps = EnvConfig().substeps
    renderer = None
    if render:
        try:
            renderer = mujoco.Renderer(model, height=height, width=width)
        except Exception as err:  # no OpenGL context on this machine
            return {"benchmark": "sim", "backend": "mujoco_cpu", "render": True,
                    "error": f"{type(err).__name__}: {err}"}
    controls = so101.lerobot_to_radians(actions_lerobot.astype(np.float64))
    steps = 0
    start = time.perf_counter()
    while steps < min_steps:
        mujoco.mj_resetData(model, data)
        data.qpos[:] = start_qpos
        data.ctrl[:] = start_qpos[:6]
        for ctrl in controls:
            data.ctrl[:] = ctrl
            for _ in range(substeps):
                mujoco.mj_step(model, data)
            if renderer is not None:
                for camera in so101.CAMERA_NAMES:
                    renderer.update_scene(data, camera=camera)
                    renderer.render()
            steps += 1
    wall_s = time.perf_counter() - start
    if renderer is not None:
        renderer.close()
    return {"benchmark": "sim", "backend": "mujoco_cpu", "render": render, "steps": steps,
            "image_hw": [height, width] if render else None, "env_steps_per_s": steps / wall_s,
            "physics_steps_per_s": steps * substeps / wall_s, "wall_s": wall_s,
            "solver_iterations": [int(model.opt.iterations), int(model.opt.ls_iterations)]}


def act_eval(episodes: int, batch_size: int, height: int, width: int, tiny: bool = False, devices: int = 1):
    """Wall time of ``evaluate`` for an ACT policy (LeRobot defaults, random init) over rendered episodes."""
    from jaxact.models import act, registry
    from jaxact.models.act import ACTConfig
    from jaxact.sim import evaluate

    small = dict(dim_model=64, n_heads=4, dim_feedforward=128, n_encoder_layers=1, n_vae_encoder_layers=1,
                 chunk_size=10, n_action_steps=10) if tiny else {}
    config = ACTConfig(image_keys=("observation.images.top", "observation.images.wrist"),
                       image_shapes=((height, width), (height, width)), state_dim=6, action_dim=6, **small)
    variables = act.init(jax.random.PRNGKey(0), config)
    stats = {k: {"mean": np.zeros(s, np.float32), "std": np.ones(s, np.float32)}
             for k, s in (("observation.state", 6), ("action", 6))}
    for key in config.image_keys:
        stats[key] = {"mean": np.full((3, 1, 1), 0.45, np.float32), "std": np.full((3, 1, 1), 0.225, np.float32)}
    policy = registry.build_policy("act", config, variables, stats)
    env_config = EnvConfig(top_size_hw=(height, width), wrist_size_hw=(height, width), physics="mjx")
    start = time.perf_counter()
    result = evaluate(policy, num_episodes=episodes, batch_size=batch_size, env_config=env_config, devices=devices)
    wall_s = time.perf_counter() - start
    return {"benchmark": "sim_act_eval", "episodes": episodes, "batch_size": batch_size, "wall_s": wall_s,
            "first_batch_s": result.summary["first_batch_s"], "env_steps_per_s": result.summary["env_steps_per_s"],
            "n_action_steps": policy.execution.n_action_steps, "image_hw": [height, width],
            "device": str(jax.devices()[0]), "devices": result.summary["num_devices"],
            "worlds_per_batch": result.summary["worlds_per_batch"]}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--steps", type=int, default=80, help="timed control steps per world (80 = an episode)")
    parser.add_argument("--height", type=int, default=96)
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--no-shadows", action="store_true")
    parser.add_argument("--physics-only", action="store_true")
    parser.add_argument("--render-only", action="store_true",
                        help="MJX with both cameras only (the headline figure); the CPU baseline still runs both")
    parser.add_argument("--cpu-steps", type=int, default=200, help="env steps of the CPU baseline")
    parser.add_argument("--act-episodes", type=int, default=0)
    parser.add_argument("--act-batch", type=int, default=500)
    parser.add_argument("--act-tiny", action="store_true", help="a small ACT (CPU smoke runs)")
    parser.add_argument("--act-only", action="store_true", help="only the ACT evaluation (needs --act-episodes)")
    parser.add_argument("--solver-iterations", type=int, default=None,
                        help="override so101.SOLVER_ITERATIONS (a same-run A/B; check physics with sim_fidelity.py)")
    parser.add_argument("--solver-ls-iterations", type=int, default=None,
                        help="override so101.SOLVER_LS_ITERATIONS for MJX and the CPU baseline alike (A/B runs)")
    parser.add_argument("--env-physics", nargs="+", choices=("mjx", "mujoco"), default=["mjx"],
                        help="the env's physics for the jitted rollouts: mjx, and/or mujoco (C MuJoCo on the host "
                             "through jax.pure_callback, backend mujoco_host)")
    parser.add_argument("--devices", type=int, default=1,
                        help="split the worlds over the first N local devices (worlds must be multiples of N)")
    args = parser.parse_args(argv)
    if args.physics_only and args.render_only:
        parser.error("--physics-only and --render-only exclude each other")
    if not 1 <= args.devices <= jax.local_device_count():
        parser.error(f"--devices {args.devices}: this process sees {jax.local_device_count()} local device(s)")

    if args.solver_ls_iterations is not None:
        so101.SOLVER_LS_ITERATIONS = args.solver_ls_iterations
    if args.solver_iterations is not None:
        so101.SOLVER_ITERATIONS = args.solver_iterations
    if args.act_only:
        if not args.act_episodes:
            parser.error("--act-only needs --act-episodes N")
        _line(act_eval(args.act_episodes, args.act_batch, args.height, args.width, args.act_tiny, args.devices))
        return
    best = {False: 0.0, True: 0.0}
    best_host = {}
    replay = None
    mjx_modes = [False] if args.physics_only else [True] if args.render_only else [True, False]
    for physics in args.env_physics:
        for render in mjx_modes:  # rendered first: the headline figure
            for worlds in args.worlds:
                backend = "mjx" if physics == "mjx" else "mujoco_host"
                try:
                    record, world0 = mjx_throughput(worlds, render, args.steps, args.height, args.width,
                                                    not args.no_shadows, args.devices, physics)
                except Exception as err:  # e.g. out of device memory at the largest sizes: report and go on
                    _line({"benchmark": "sim", "backend": backend, "worlds": worlds, "render": render,
                           "error": f"{type(err).__name__}: {str(err)[:300]}"})
                    continue
                _line(record)
                if physics == "mjx":
                    best[render] = max(best[render], record["env_steps_per_s"])
                else:
                    best_host[render] = max(best_host.get(render, 0.0), record["env_steps_per_s"])
                replay = world0 if replay is None else replay
    if replay is None:
        raise SystemExit("benchmarks/sim.py: every rollout configuration failed; see the error lines above")
    cpu = {}
    for render in ([False] if args.physics_only else [False, True]):
        cpu[render] = cpu_throughput(replay, render, args.height, args.width, args.cpu_steps)
        _line(cpu[render])
    summary = {"benchmark": "sim_summary", "cpu_physics": cpu[False]["env_steps_per_s"],
               **{f"best_mujoco_host_{'render' if r else 'physics'}": v for r, v in best_host.items()}}
    if False in mjx_modes and "mjx" in args.env_physics:
        summary["best_mjx_physics"] = best[False]
        summary["speedup_physics"] = best[False] / cpu[False]["env_steps_per_s"]
    if not args.physics_only and "mjx" in args.env_physics:
        summary["best_mjx_render"] = best[True]
        if "env_steps_per_s" in cpu[True]:
            summary["cpu_render"] = cpu[True]["env_steps_per_s"]
            summary["speedup_render"] = best[True] / cpu[True]["env_steps_per_s"]
    _line(summary)
    if args.act_episodes:
        try:
            _line(act_eval(args.act_episodes, args.act_batch, args.height, args.width, args.act_tiny, args.devices))
        except Exception as err:  # the throughput lines above stand
            _line({"benchmark": "sim_act_eval", "episodes": args.act_episodes,
                   "error": f"{type(err).__name__}: {str(err)[:400]}"})


if __name__ == "__main__":
    main()
