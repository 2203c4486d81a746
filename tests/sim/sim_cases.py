"""Shared sim test cases. ``jaxact.sim.evaluate`` caches compiled rollouts per (config, policy, sizes), so test
modules that evaluate the same case compile it once per session. The cases run C MuJoCo physics (``"auto"`` on a
CPU); ``MJX_PHYSICS`` is for the tests of MJX itself (MJX compiles a rollout in a minute or more on a CPU)."""

import functools
import tempfile

from jaxact.sim import EnvConfig, ScriptedExpert, evaluate

PHYSICS = EnvConfig(render=False)  # physics "auto": C MuJoCo on this suite's CPU backend
MJX_PHYSICS = EnvConfig(render=False, physics="mjx")  # MJX, as on accelerators
RENDERED = EnvConfig(top_size_hw=(60, 80), wrist_size_hw=(24, 32))
EXPERT_EPISODES = 2  # one world per device of the test session's 2 host devices (tests/conftest.py)


@functools.lru_cache(maxsize=None)
def expert_physics_run(seed: int = 0, batch_size: int = EXPERT_EPISODES):
    """The scripted expert, 2 in-distribution episodes, physics only; in one batch by default. ``batch_size=1``
    runs them one per batch, each padded with a dummy world to the 2 devices: the same compiled 2-world rollout."""
    return evaluate(ScriptedExpert(), num_episodes=EXPERT_EPISODES, seed=seed, batch_size=batch_size,
                    env_config=PHYSICS)


@functools.lru_cache(maxsize=None)
def expert_rendered_run():
    """The scripted expert, 2 episodes with both cameras rendered, videos + summary written to a temp folder."""
    out_dir = tempfile.mkdtemp(prefix="jaxact_sim_eval_")
    return evaluate(ScriptedExpert(), num_episodes=2, seed=0, batch_size=2, env_config=RENDERED, out_dir=out_dir,
                    num_videos=2)
