"""The env's two physics engines: C MuJoCo on the host (``physics="mujoco"``, what ``"auto"`` runs on a CPU) and MJX
(``"mjx"``, what it runs on a GPU). Same scene, same draws, same flags; trajectories agree closely."""

import dataclasses

import jax
import numpy as np
import pytest

from jaxact.sim import EnvConfig, PickPlaceEnv, ScriptedExpert, evaluate
from jaxact.sim.evaluate import batched_env, compiled_rollout, episode_keys, world_mesh
from jaxact.sim.mujoco_physics import MujocoData, resolve_physics
from sim_cases import EXPERT_EPISODES, MJX_PHYSICS, PHYSICS, RENDERED, expert_physics_run, expert_rendered_run


def test_auto_physics_is_c_mujoco_on_a_cpu_and_mjx_on_an_accelerator():
    assert resolve_physics("auto", "cpu") == "mujoco"
    assert resolve_physics("auto", "gpu") == "mjx" and resolve_physics("auto", "tpu") == "mjx"
    assert resolve_physics("mjx", "cpu") == "mjx" and resolve_physics("mujoco", "gpu") == "mujoco"
    assert PickPlaceEnv(PHYSICS).physics == "mujoco"  # this suite runs on the CPU backend
    assert PickPlaceEnv(MJX_PHYSICS).physics == "mjx"
    with pytest.raises(ValueError, match=r"EnvConfig.physics: expected one of .*'mujoco'.*got 'bullet'"):
        EnvConfig(physics="bullet")


def test_host_physics_on_an_accelerator_backend_warns_of_the_round_trips(monkeypatch):
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert PickPlaceEnv(PHYSICS).physics == "mjx"  # auto keeps the state on the device
    with pytest.warns(UserWarning, match=r"physics='mujoco'\) on the gpu backend steps C MuJoCo on the host"):
        assert PickPlaceEnv(dataclasses.replace(PHYSICS, physics="mujoco")).physics == "mujoco"


def _rollout(config, keys):
    rollout = compiled_rollout(config, ScriptedExpert(), len(keys), config.episode_steps, 0, world_mesh(1))
    return jax.device_get(rollout(None, keys))


def test_a_c_mujoco_rollout_is_pure_and_is_its_actions_replayed_in_c_mujoco():
    keys = episode_keys(5, np.arange(2))
    trace = _rollout(PHYSICS, keys)
    again = _rollout(PHYSICS, keys)
    for name in ("state", "action", "picked", "returned_home"):
        np.testing.assert_array_equal(trace[name], again[name])
    assert trace["returned_home"][-1].all()  # the expert completes both episodes in C MuJoCo too
    reset, _ = batched_env(PHYSICS)
    start = reset(keys)
    assert isinstance(start.data, MujocoData)
    env = PickPlaceEnv(PHYSICS)
    replay = env.replay_in_mujoco(trace["action"], np.asarray(start.data.qpos),
                                  np.asarray(start.model_fields["body_pos"]))
    # The same engine; the rollout only rounds its state to float32 between control steps.
    for name in ("picked", "placed", "returned_home"):
        np.testing.assert_array_equal(replay[name], trace[name])
    # the cube ends in the bowl, as the flags say
    bowl_xy = np.asarray(start.model_fields["body_pos"])[:, env.bowl_body, :2]
    assert (np.linalg.norm(replay["cube_pos"][-1, :, :2] - bowl_xy, axis=-1) < 0.045).all()


def test_mjx_and_c_mujoco_agree_on_the_experts_episodes_split_over_two_devices():
    # MJX as it runs on accelerators: the worlds of a batch split over the 2 host devices of the test session.
    mjx_run = evaluate(ScriptedExpert(), num_episodes=EXPERT_EPISODES, seed=0, env_config=MJX_PHYSICS)
    c_run = expert_physics_run(0)
    assert mjx_run.summary["physics"] == "mjx" and c_run.summary["physics"] == "mujoco"
    assert mjx_run.summary["num_devices"] == 2
    for a, b in zip(mjx_run.episodes, c_run.episodes):
        assert a["full"] and b["full"]
        # the same draws: the scene is identical, only the engine differs
        assert (a["cube_x_m"], a["cube_y_m"], a["bowl_x_m"]) == (b["cube_x_m"], b["cube_y_m"], b["bowl_x_m"])
        # the same expert reaches each phase within a few control steps in either engine
        for step in ("pick_step", "place_step", "home_step"):
            assert abs(a[step] - b[step]) <= 3, (step, a, b)


@dataclasses.dataclass(frozen=True)
class _LookingExpert(ScriptedExpert):
    uses_images = True  # the same policy, declared to read the cameras: every world is rendered in each step


def test_a_policy_that_reads_no_images_renders_only_its_video_worlds():
    # The expert reads no images (uses_images = False), so its rollout steps a physics-only env and renders
    # only the worlds it keeps video of; the frames are the ones a rendering env observes.
    lean = expert_rendered_run()
    full = evaluate(_LookingExpert(), num_episodes=2, seed=0, batch_size=2, env_config=RENDERED, num_videos=2)
    assert lean.episodes == full.episodes
    assert set(lean.frames) == set(full.frames) == {"observation.images.top", "observation.images.wrist"}
    for key, frames in full.frames.items():
        assert lean.frames[key].shape == frames.shape == (2, RENDERED.episode_steps + 1, *frames.shape[2:])
        different = np.abs(lean.frames[key].astype(int) - frames.astype(int)) > 1
        assert different.mean() <= 0.002, key  # as the renderer's golden test bounds jit-to-jit differences
