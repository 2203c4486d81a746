"""Does a cheaper MJX solver setting keep the task's physics? The scripted expert under several (iterations,
line-search iterations) settings against a reference setting, physics only, one JSON line per setting.

    python benchmarks/sim_fidelity.py                                    # 10/20 reference vs 10/8, 6/8, 5/8, 4/8
    python benchmarks/sim_fidelity.py --settings 10/20 6/6 --episodes 8 --conditions in_distribution

Per setting and condition: the expert's picked / placed / returned-home fractions, the largest and the mean
distance (mm) between the cube's path and the reference setting's path over the same episodes (same seeds, so
the same scenes and, while the physics agrees, the same closed-loop actions), and env-steps/s on this machine
(the speed figure that matters is the GPU one: benchmarks/sim.py --solver-iterations / --solver-ls-iterations).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np


def rollout(settings: tuple[int, int], condition: str, episodes: int, seed: int):
    """(cube xyz (T, N, 3), picked (N,), placed (N,), returned_home (N,), env-steps/s) of the expert."""
    from jaxact.sim import EnvConfig, PickPlaceEnv, ScriptedExpert, so101

    so101.SOLVER_ITERATIONS, so101.SOLVER_LS_ITERATIONS = settings
    env = PickPlaceEnv(EnvConfig(render=False, condition=condition, physics="mjx"))
    assert (int(env.mj_model.opt.iterations), int(env.mj_model.opt.ls_iterations)) == settings
    expert = ScriptedExpert()

    @jax.jit
    def run(keys):
        state = jax.vmap(env.reset)(keys)
        policy_state = expert.initial_state(episodes)

        def body(carry, _):
            state, policy_state = carry
            action, policy_state = expert.step(None, policy_state, state.obs)
            state = jax.vmap(env.step)(state, action)
            return (state, policy_state), state.data.xpos[:, env.cube_body]

        (state, _), cube_path = jax.lax.scan(body, (state, policy_state), None, length=env.config.episode_steps)
        return cube_path, state.picked, state.placed, state.returned_home

    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    jax.block_until_ready(run(keys))  # compile
    start = time.perf_counter()
    out = jax.block_until_ready(run(keys))
    steps_per_s = episodes * env.config.episode_steps / (time.perf_counter() - start)
    return (*(np.asarray(x) for x in out), steps_per_s)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--settings", nargs="+", default=["10/20", "10/8", "6/8", "5/8", "4/8"],
                        help="ITERATIONS/LS_ITERATIONS; the first is the reference")
    parser.add_argument("--conditions", nargs="+", default=["in_distribution", "position_shift"])
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    settings = [tuple(int(x) for x in s.split("/")) for s in args.settings]
    for condition in args.conditions:
        reference = None
        for setting in settings:
            cube_path, picked, placed, home, steps_per_s = rollout(setting, condition, args.episodes, args.seed)
            reference = cube_path if reference is None else reference
            distance_mm = 1e3 * np.linalg.norm(cube_path - reference, axis=-1)
            print(json.dumps({
                "benchmark": "sim_fidelity", "condition": condition, "episodes": args.episodes,
                "solver_iterations": setting[0], "solver_ls_iterations": setting[1],
                "reference": list(settings[0]), "picked": float(picked.mean()), "placed": float(placed.mean()),
                "returned_home": float(home.mean()), "cube_path_max_mm": float(distance_mm.max()),
                "cube_path_mean_mm": float(distance_mm.mean()),
                "worst_episode_max_mm": float(distance_mm.max(axis=0).max()),
                "episodes_over_10mm": int((distance_mm.max(axis=0) > 10).sum()),
                "env_steps_per_s": steps_per_s, "device": str(jax.devices()[0])}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
