"""Scripted demonstrations written through DatasetWriter read back with open_dataset in the study's layout."""

import numpy as np
import pytest

from jaxact.data import DatasetError, open_dataset
from jaxact.features import ACTION, CAMERA_TOP, CAMERA_WRIST, OBS_STATE, SO101_MOTOR_FEATURE_NAMES
from jaxact.sim import collect, so101
from jaxact.sim.collect import DEFAULT_TASK, demo_lengths
from sim_cases import RENDERED, expert_rendered_run


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("collect") / "sim_pick_place"
    summary = collect(2, root, condition="in_distribution", seed=0, batch_size=2, env_config=RENDERED,
                      video_codec="h264")
    assert summary["episodes"] == 2 and summary["attempts"] == 2 and summary["expert_successes"] == 2
    assert summary["episode_lengths"] == [RENDERED.episode_steps] * 2  # no idle_tail_s: every step written
    assert summary["frames"] == 2 * RENDERED.episode_steps
    return root


def test_collected_dataset_reads_back_in_the_study_layout(dataset_root):
    ds = open_dataset(dataset_root)
    assert ds.version == "v3.0" and ds.fps == 10 and ds.robot_type == "so101_follower"
    assert ds.num_episodes == 2 and list(ds.episode_lengths) == [RENDERED.episode_steps] * 2
    assert set(ds.camera_keys) == {CAMERA_TOP, CAMERA_WRIST}
    assert ds.features[OBS_STATE]["names"] == list(SO101_MOTOR_FEATURE_NAMES)
    assert ds.features[ACTION]["shape"] == [6]
    assert ds.features[CAMERA_TOP]["shape"] == [*RENDERED.top_size_hw, 3]
    assert ds.features[CAMERA_WRIST]["shape"] == [*RENDERED.wrist_size_hw, 3]
    assert ds.episode_task(0) == DEFAULT_TASK
    item = ds.get(0, action_horizon=5)
    assert item["task"] == DEFAULT_TASK and item[ACTION].shape == (5, 6) and item[CAMERA_TOP].dtype == np.uint8
    np.testing.assert_allclose(item[OBS_STATE], so101.HOME_LEROBOT, atol=1e-3)  # episodes start at home
    frames = list(ds.iter_episode_frames(1, CAMERA_WRIST))
    assert len(frames) == RENDERED.episode_steps and frames[0].shape == (*RENDERED.wrist_size_hw, 3)


def test_collected_states_and_actions_are_the_expert_rollout(dataset_root):
    ds = open_dataset(dataset_root)
    columns = ds.episode_columns(0)
    state, action = columns[OBS_STATE], columns[ACTION]
    assert state.shape == action.shape == (RENDERED.episode_steps, 6)
    assert (action >= so101.JOINT_LOWER_LEROBOT - 1e-3).all() and (action <= so101.JOINT_UPPER_LEROBOT + 1e-3).all()
    # the servos follow the goals: each state is close to the previous step's action (degrees / percent)
    assert np.abs(state[1:, :5] - action[:-1, :5]).max() < 6.0
    # same seed, same episodes as the evaluation run of the same case
    rendered = expert_rendered_run()
    start = ds.get(0)[OBS_STATE]
    np.testing.assert_allclose(start, so101.HOME_LEROBOT, atol=1e-3)
    top0 = next(iter(ds.iter_episode_frames(0, CAMERA_TOP))).astype(float)
    assert np.abs(top0 - rendered.frames[CAMERA_TOP][0, 0].astype(float)).mean() < 12
    gripper = action[:, 5]
    assert gripper.max() > 40 and gripper.min() < 5  # opened to grasp, squeezed to hold


def test_the_experts_evaluation_reuses_the_collections_compiled_rollout(dataset_root):
    from jaxact.sim.evaluate import _compiled_rollout

    misses = _compiled_rollout.cache_info().misses
    expert_rendered_run()  # the same env config, expert, batch size and devices as the collection: no new compile
    assert _compiled_rollout.cache_info().misses == misses


def test_demo_lengths_end_an_idle_tail_after_the_last_new_goal():
    hz = 10.0
    actions = np.zeros((50, 3, 6), np.float32)
    actions[:, 0, 1] = np.minimum(np.arange(50), 19) * 1.5  # episode 0 moves until step 19, then holds
    actions[:, 1, 2] = np.linspace(0.0, 10.0, 50)  # episode 1 moves to the end
    actions[5, 2, 5] = 40.0  # episode 2 moves at step 5 and back at step 6
    np.testing.assert_array_equal(demo_lengths(actions, hz, idle_tail_s=1.0), [30, 50, 17])
    np.testing.assert_array_equal(demo_lengths(actions, hz, idle_tail_s=0.0), [20, 50, 7])
    np.testing.assert_array_equal(demo_lengths(np.zeros((8, 2, 6)), hz, idle_tail_s=0.5), [6, 6])  # never moves
    with pytest.raises(ValueError, match="demo_lengths"):
        demo_lengths(np.zeros((8, 6)), hz, idle_tail_s=1.0)


def test_collect_refuses_bad_arguments_and_keeps_an_existing_dataset(dataset_root):
    with pytest.raises(ValueError, match="num_episodes"):
        collect(0, dataset_root.parent / "empty")
    with pytest.raises(ValueError, match="task"):
        collect(1, dataset_root.parent / "empty", task="  ")
    with pytest.raises(ValueError, match="idle_tail_s"):
        collect(1, dataset_root.parent / "empty", idle_tail_s=-1.0)
    before = sorted(p.relative_to(dataset_root) for p in dataset_root.rglob("*"))
    with pytest.raises(DatasetError):
        collect(2, dataset_root, batch_size=2, env_config=RENDERED, video_codec="h264")
    assert sorted(p.relative_to(dataset_root) for p in dataset_root.rglob("*")) == before
    assert open_dataset(dataset_root).num_episodes == 2
