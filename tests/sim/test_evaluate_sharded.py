"""``jaxact.sim.evaluate`` splits each batch's worlds over the local devices (2 forced host CPU devices in the test
session, tests/conftest.py): the same episodes and results as one device, a batch that does not divide by the
device count padded with dropped dummy worlds."""

import jax
import numpy as np
import pytest
from jax.sharding import NamedSharding, PartitionSpec

from jaxact.sim import ScriptedExpert, evaluate
from jaxact.sim.evaluate import WORLD_AXIS, compiled_rollout, episode_keys, padded_batch_size, world_mesh
from sim_cases import EXPERT_EPISODES, PHYSICS, expert_physics_run


def test_sharded_evaluation_equals_the_single_device_run():
    assert len(jax.local_devices()) == 2
    sharded = expert_physics_run(0)  # default: the 2 worlds split 1 + 1 over both devices
    assert sharded.summary["num_devices"] == 2 and sharded.summary["worlds_per_batch"] == EXPERT_EPISODES
    single = evaluate(ScriptedExpert(), num_episodes=EXPERT_EPISODES, seed=0, batch_size=EXPERT_EPISODES,
                      env_config=PHYSICS, devices=1)
    assert single.summary["num_devices"] == 1
    assert single.episodes == sharded.episodes  # flags, first-success steps, start poses
    assert sharded["full"]["successes"] == EXPERT_EPISODES  # the expert really solves them (a meaningful trace)

    # The whole trace, not only the flags: both compiles are cached by now (keys placed as evaluate places them;
    # an uncommitted array would make jit compile again).
    keys = episode_keys(0, np.arange(EXPERT_EPISODES))
    traces = []
    for devices in (1, 2):
        mesh = world_mesh(devices)
        rollout = compiled_rollout(PHYSICS, ScriptedExpert(), EXPERT_EPISODES, PHYSICS.episode_steps, 0, mesh)
        out = rollout(None, jax.device_put(keys, NamedSharding(mesh, PartitionSpec(WORLD_AXIS))))
        assert out["state"].sharding.num_devices == devices
        traces.append(jax.device_get(out))
    single_trace, sharded_trace = traces
    np.testing.assert_array_equal(sharded_trace["returned_home"], single_trace["returned_home"])
    np.testing.assert_array_equal(sharded_trace["cube_start"], single_trace["cube_start"])
    # Float rounding only (XLA emits different loops for 2 worlds and 1): the expert's actions (degrees, 0-100
    # gripper) agree to ~1e-4 at every step; the joint states differ by up to ~2 degrees while the arm is moving
    # fast through contacts and settle back to ~1e-5 at rest.
    np.testing.assert_allclose(sharded_trace["action"], single_trace["action"], rtol=0, atol=1e-2)
    np.testing.assert_allclose(sharded_trace["state"][-1], single_trace["state"][-1], rtol=0, atol=1e-2)
    np.testing.assert_allclose(sharded_trace["state"], single_trace["state"], rtol=0, atol=5.0)


def test_a_batch_not_divisible_by_the_device_count_is_padded_with_dropped_worlds():
    assert padded_batch_size(1, 2) == 2 and padded_batch_size(3, 2) == 4 and padded_batch_size(4, 2) == 4
    assert padded_batch_size(5, 4) == 8
    # batch 1 on 2 devices runs 2 worlds per batch, one a dummy (the 2-world rollout of expert_physics_run is reused)
    padded = expert_physics_run(0, batch_size=1)
    assert padded.summary["batch_size"] == 1 and padded.summary["worlds_per_batch"] == 2
    assert [row["episode_index"] for row in padded.episodes] == list(range(EXPERT_EPISODES))  # no dummy leaks
    assert padded.episodes == expert_physics_run(0).episodes
    assert padded["full"]["episodes"] == EXPERT_EPISODES


def test_bad_device_choices_are_refused():
    with pytest.raises(ValueError, match="devices=3 but 2 local"):
        evaluate(ScriptedExpert(), num_episodes=1, env_config=PHYSICS, devices=3)
    with pytest.raises(ValueError, match="sequence of jax devices"):
        evaluate(ScriptedExpert(), num_episodes=1, env_config=PHYSICS, devices=["cpu:0"])
    with pytest.raises(ValueError, match="not a multiple"):
        compiled_rollout(PHYSICS, ScriptedExpert(), 3, 5, 0, world_mesh(2))
