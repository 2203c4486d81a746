"""Where the MJX env step's device time goes: a trace of the expert-driven env, split by MJX stage.

    python3 benchmarks/sim_profile.py --worlds 4096 --dump-dir out/sim_profile     # on the GPU machine
    python benchmarks/sim_profile.py --worlds 2 --height 16 --width 16              # CPU smoke check

The env runs ``--warm-steps`` control steps of the scripted expert (to reach the grasp phase), then times
``--timed-calls`` calls of a jitted chunk of ``--chunk`` control steps (20 physics steps each) and traces one
more. MJX's stages get named scopes for the trace (kinematics, collision, make_constraint, solve, ...; the
wrappers only name, they change no computation), and so do the renderer and the expert. Each generated kernel
is mapped to its HLO fusion's ``op_name`` and charged to the innermost stage named there. Prints one JSON line:
env-steps/s of the chunk, device ms per env step by stage, and the device-busy fraction (kernel time over wall
time; well below 1 means the GPU waits on launches or while-loop predicates rather than computes).
"""

from __future__ import annotations

import argparse
import functools
import gzip
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from act_profile import _trace_summary  # noqa: E402
from attribute_kernels import hlo_op_names  # noqa: E402

# (module path under mujoco.mjx._src, function name) that get a named scope; the scope is the function name.
MJX_STAGES = (("smooth", "kinematics"), ("smooth", "com_pos"), ("smooth", "camlight"), ("smooth", "crb"),
              ("smooth", "factor_m"), ("smooth", "com_vel"), ("smooth", "rne"), ("smooth", "transmission"),
              ("smooth", "solve_m"), ("passive", "passive"), ("collision_driver", "collision"),
              ("constraint", "make_constraint"), ("solver", "solve"), ("forward", "fwd_actuation"),
              ("forward", "fwd_acceleration"), ("forward", "implicit"), ("forward", "_advance"))
STAGE_NAMES = tuple(name for _, name in MJX_STAGES) + ("render_images", "expert_step")


def _scoped(fn, name):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with jax.named_scope(name):
            return fn(*args, **kwargs)

    return wrapper


def name_mjx_stages() -> list[str]:
    """Wrap MJX's stage functions in named scopes (looked up at call time by ``forward``); returns those found."""
    import importlib

    found = []
    for module_name, fn_name in MJX_STAGES:
        module = importlib.import_module(f"mujoco.mjx._src.{module_name}")
        fn = getattr(module, fn_name, None)
        if fn is None:
            continue
        scoped = _scoped(fn, fn_name)
        for holder in ("forward", "smooth", "constraint", "solver", "collision_driver", "passive"):
            other = importlib.import_module(f"mujoco.mjx._src.{holder}")
            if getattr(other, fn_name, None) is fn:
                setattr(other, fn_name, scoped)
        found.append(fn_name)
    return found


def stage_of(op_name: str) -> str:
    """The innermost known stage in an op_name path, else 'other'."""
    parts = [p for p in op_name.replace("(", "/").replace(")", "/").split("/") if p]
    for part in reversed(parts):
        if part in STAGE_NAMES:
            return part
    return "other"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=int, default=4096)
    parser.add_argument("--chunk", type=int, default=4, help="control steps per jitted call")
    parser.add_argument("--warm-steps", type=int, default=40, help="control steps before timing (grasp phase)")
    parser.add_argument("--timed-calls", type=int, default=3)
    parser.add_argument("--height", type=int, default=96)
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--no-render", action="store_true")
    parser.add_argument("--dump-dir", default=None, help="write the optimised HLO and the kernel table here")
    args = parser.parse_args(argv)

    found = name_mjx_stages()
    from jaxact.sim import EnvConfig, PickPlaceEnv, ScriptedExpert

    render = not args.no_render
    env = PickPlaceEnv(EnvConfig(render=render, physics="mjx", top_size_hw=(args.height, args.width),
                                 wrist_size_hw=(args.height, args.width)))
    env.render_images = _scoped(env.render_images, "render_images")
    expert = ScriptedExpert()
    expert_step = _scoped(expert.step, "expert_step")

    def advance(state, policy_state):
        def body(carry, _):
            state, policy_state = carry
            action, policy_state = expert_step(None, policy_state, state.obs)
            return (jax.vmap(env.step)(state, action), policy_state), None

        (state, policy_state), _ = jax.lax.scan(body, (state, policy_state), None, length=args.chunk)
        return state, policy_state

    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), args.worlds))
    policy_state = expert.initial_state(args.worlds)
    start = time.perf_counter()
    compiled = jax.jit(advance).lower(state, policy_state).compile()
    compile_s = time.perf_counter() - start
    for _ in range(max(args.warm_steps // args.chunk, 0)):
        state, policy_state = compiled(state, policy_state)
    jax.block_until_ready(state)
    start = time.perf_counter()
    for _ in range(args.timed_calls):
        state, policy_state = compiled(state, policy_state)
    jax.block_until_ready(state)
    wall_s = (time.perf_counter() - start) / args.timed_calls
    env_steps_per_s = args.worlds * args.chunk / wall_s

    holder = {"carry": (state, policy_state)}

    def run_once():
        holder["carry"] = jax.block_until_ready(compiled(*holder["carry"]))

    hlo_text = compiled.as_text()
    record = {"benchmark": "sim_profile", "worlds": args.worlds, "render": render, "chunk": args.chunk,
              "warm_steps": args.warm_steps, "env_steps_per_s": env_steps_per_s, "compile_s": compile_s,
              "device": str(jax.devices()[0]), "jax": jax.__version__, "named_stages": found,
              "placed_fraction": float(jnp.mean(holder["carry"][0].placed))}
    try:
        summary = _trace_summary(run_once, 1, "/tmp/sim_profile_trace", args.dump_dir,
                                 table_name="sim_step_kernels.json", return_table=True)
    except Exception as err:  # the timing above stands; say why the trace is missing
        record["trace_error"] = f"{type(err).__name__}: {err}"[:500]
        print(json.dumps(record))
        return 0
    per_env_step = 1.0 / args.chunk  # the trace covers one call of `chunk` control steps
    names = hlo_op_names(hlo_text)
    by_stage: dict[str, float] = {}
    for name, ms, _count in summary.pop("kernel_table"):
        key = name.replace(".", "_").replace("-", "_")
        stage = stage_of(names[key]) if key in names else "library/unmatched"
        by_stage[stage] = by_stage.get(stage, 0.0) + ms * per_env_step
    wall_ms_per_env_step = 1e3 * wall_s / args.chunk  # the timed calls, all worlds together
    record.update(wall_ms_per_env_step=round(wall_ms_per_env_step, 4),
                  # kernel time / wall time: well below 1 means the GPU waits (launches, while-loop predicates)
                  device_busy_fraction=round(summary["device_ms_per_step_total"] * per_env_step
                                             / wall_ms_per_env_step, 4),
                  device_ms_per_env_step=round(summary["device_ms_per_step_total"] * per_env_step, 4),
                  device_ms_per_env_step_by_stage=dict(sorted(((k, round(v, 4)) for k, v in by_stage.items()),
                                                              key=lambda kv: -kv[1])),
                  device_ms_per_env_step_by_class={k: round(v * per_env_step, 4) for k, v in
                                                   summary["device_ms_per_step_by_class"].items()},
                  top_kernels_ms_per_call=summary["top_kernels_ms_per_step"][:12])
    if args.dump_dir:
        with gzip.open(Path(args.dump_dir) / "sim_step.hlo.txt.gz", "wt") as f:
            f.write(hlo_text)
    print(json.dumps(record))
    return 0


if __name__ == "__main__":
    sys.exit(main())
