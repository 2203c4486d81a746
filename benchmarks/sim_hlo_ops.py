"""How many XLA ops the vmapped env step runs per loop level: a launch-count estimate for the GPU (no GPU needed).

    python benchmarks/sim_hlo_ops.py                 # this backend (CPU here), 64 worlds, physics only
    python benchmarks/sim_hlo_ops.py --render        # with both cameras

Compiles ``jax.vmap(env.step)`` and walks the optimised HLO's while loops (the 20-substep scan, MJX's solver
loop inside it, its line-search scan inside that), printing one JSON line: top-level instructions, the kernel-like ones among them (not tuple plumbing, constants
or bitcasts), fusions and dots per level. On a GPU each kernel-like instruction of a loop body is about one
kernel launch per iteration, so the kernels per env step are about ``entry + substeps * (substep + solver_iterations * (solver + ls_iterations *
line_search))``; at a few microseconds per launch, that bounds the step time whatever the world count. XLA:GPU
fuses differently from XLA:CPU, so this is an estimate, not a count of GPU kernels; it is not a timing.
"""

from __future__ import annotations

import argparse
import json
import re


OPCODE = re.compile(r" = (?:\([^=]*?\)|\S+) ([a-z][\w\-]*)\(")
# Instructions that launch nothing: tuple plumbing, constants, parameters, layout-free reshapes.
PLUMBING = {"get-tuple-element", "tuple", "constant", "parameter", "bitcast", "while"}


def computations(hlo_text: str) -> tuple[dict[str, list[str]], str]:
    """The optimised HLO text as ({computation name: its instruction lines}, the entry computation's name)."""
    bodies, entry = {}, None
    for block in re.split(r"\n(?=\S.*\{\n)", hlo_text):
        head, _, rest = block.partition("\n")
        parts = head.split()
        if not parts:
            continue
        name = parts[1] if parts[0] == "ENTRY" else parts[0]
        bodies[name] = rest.split("\n")
        entry = name if parts[0] == "ENTRY" else entry
    return bodies, entry


def loop_levels(hlo_text: str) -> list[dict]:
    """[{computation, instructions, kernel_like, fusions, dots}] from the entry computation down the first while loop of each level."""
    bodies, entry = computations(hlo_text)
    levels, name = [], entry
    while name is not None:
        lines = bodies[name]
        opcodes = [m.group(1) for line in lines for m in [OPCODE.search(line)] if m]
        levels.append({"computation": name[:60], "instructions": len(opcodes),
                       "kernel_like": sum(op not in PLUMBING for op in opcodes),
                       "fusions": opcodes.count("fusion"), "dots": opcodes.count("dot")})
        loops = [m.group(1) for line in lines if " while(" in line for m in [re.search(r"body=(%[\w.\-]+)", line)]
                 if m]
        name = loops[0] if loops else None
    return levels


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=int, default=64)
    parser.add_argument("--render", action="store_true")
    args = parser.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from jaxact.sim import EnvConfig, PickPlaceEnv

    env = PickPlaceEnv(EnvConfig(render=args.render, physics="mjx"))
    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), args.worlds))
    compiled = jax.jit(jax.vmap(env.step)).lower(state, jnp.zeros((args.worlds, 6))).compile()
    levels = loop_levels(compiled.as_text())
    names = ["entry", "substep", "solver_iteration", "line_search_iteration"]
    per_level = {names[i] if i < len(names) else f"level{i}": level for i, level in enumerate(levels)}
    opt = env.mj_model.opt
    counts = [level["kernel_like"] for level in levels] + [0] * (4 - len(levels))

    def per_env_step(solver_iterations):
        return counts[0] + env.config.substeps * (counts[1] + solver_iterations * (counts[2] + opt.ls_iterations
                                                                                   * counts[3]))

    print(json.dumps({"benchmark": "sim_hlo_ops", "backend": jax.default_backend(), "worlds": args.worlds,
                      "render": args.render, "substeps": env.config.substeps,
                      "solver_iterations_max": int(opt.iterations), "ls_iterations": int(opt.ls_iterations),
                      "levels": per_level,
                      "kernel_like_ops_per_env_step_at_solver_iterations": {
                          k: per_env_step(k) for k in (1, 3, int(opt.iterations))}, "jax": jax.__version__}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
