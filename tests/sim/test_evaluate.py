"""Batched evaluation: Wilson intervals, reproducible rollouts, a jaxact Policy inside the jitted loop scoring 0%
when it holds still or flails, and the written summary / table / side-by-side videos."""

import csv
import dataclasses
import gc
import json
import weakref
from pathlib import Path

import av
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxact.features import OBS_STATE
from jaxact.models.policy import Execution, Policy, PolicyBase, PolicyProgram, PolicyProtocol, PolicySpec
from jaxact.sim import HOLD_PARAMS, RandomPolicy, ScriptedExpert, evaluate, so101, wilson_interval
from jaxact.sim.evaluate import _compiled_rollout, episode_keys
from sim_cases import EXPERT_EPISODES, PHYSICS, RENDERED, expert_physics_run, expert_rendered_run


def test_wilson_interval_matches_known_values():
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson_interval(95, 100) == pytest.approx((0.8882, 0.9785), abs=1e-4)
    with pytest.raises(ValueError, match="successes <= trials"):
        wilson_interval(3, 2)


def test_same_seed_gives_the_same_rollout_whatever_the_batch():
    first = expert_physics_run(0)  # both episodes in one batch
    again = expert_physics_run(0, batch_size=1)  # one episode per batch (the same compiled rollout, run twice)
    assert again.summary["batch_size"] == 1 and first.summary["batch_size"] == EXPERT_EPISODES
    assert again.episodes == first.episodes  # every flag, first-success step and start pose
    assert first["full"]["rate"] == 1.0
    assert first["full"]["ci95"] == pytest.approx(wilson_interval(EXPERT_EPISODES, EXPERT_EPISODES))
    assert first.summary["condition"] == "in_distribution" and first.summary["num_episodes"] == EXPERT_EPISODES
    # episode i starts from fold_in(PRNGKey(seed), i): independent of the batch it runs in, different per seed
    keys = np.asarray(episode_keys(0, np.arange(6)))
    np.testing.assert_array_equal(np.asarray(episode_keys(0, np.arange(4, 6))), keys[4:])
    assert not np.array_equal(np.asarray(episode_keys(1, np.arange(6))), keys)
    assert len({tuple(k) for k in keys}) == 6


_CHUNK = 8
_SPAN = jnp.asarray(so101.JOINT_UPPER_LEROBOT - so101.JOINT_LOWER_LEROBOT)


def _jittery_chunk_fn(params, obs):
    """A stand-in model: the observed pose plus amplitude x pseudo-random offsets (hashed from the state)."""
    state = obs[OBS_STATE]
    bits = jax.lax.bitcast_convert_type(state, jnp.uint32).sum(axis=1)
    noise = jax.vmap(lambda b: jax.random.uniform(jax.random.fold_in(jax.random.PRNGKey(0), b), (_CHUNK, 6),
                                                  minval=-1.0, maxval=1.0))(bits)
    chunk = state[:, None] + params["amplitude"] * noise * _SPAN
    return jnp.clip(chunk, so101.JOINT_LOWER_LEROBOT, so101.JOINT_UPPER_LEROBOT)


@dataclasses.dataclass(frozen=True)
class _KeyRecordingProgram:
    """A policy program that records which observation keys the rollout hands it (the record is not part of its
    identity, so equal inner programs share a compiled rollout)."""

    inner: PolicyProgram
    seen_keys: set = dataclasses.field(default_factory=set, compare=False)
    uses_privileged_obs = False

    def initial_state(self, batch_size):
        return self.inner.initial_state(batch_size)

    def step(self, params, state, obs):
        self.seen_keys.update(obs)
        return self.inner.step(params, state, obs)


class _KeyRecordingPolicy(PolicyBase):
    """A jaxact Policy behind a recording program: any object with the PolicyProtocol's members is a policy."""

    def __init__(self, policy, seen_keys):
        self.policy, self._program = policy, _KeyRecordingProgram(policy.program, seen_keys)

    @property
    def params(self):
        return self.policy.params

    @property
    def program(self):
        return self._program

    def initial_state(self, batch_size):
        return self._program.initial_state(batch_size)

    def step(self, params, state, obs):
        return self._program.step(params, state, obs)


def _jaxact_policy(amplitude, seen_keys):
    spec = PolicySpec(image_keys=(), state_dim=6, action_dim=6, chunk_size=_CHUNK)
    policy = Policy(_jittery_chunk_fn, {"amplitude": jnp.float32(amplitude)}, spec, Execution(n_action_steps=4))
    return _KeyRecordingPolicy(policy, seen_keys)


def test_a_jaxact_policy_that_holds_still_or_flails_scores_zero():
    # The policy's inference (chunk + action queue) runs inside the jitted, vmapped rollout. The rollout is cached
    # on the policy's program (no parameters), so a second policy of the same model compiles nothing, and the
    # cache keeps no policy (and no parameters) alive.
    seen_keys = set()
    hold_policy = _jaxact_policy(0.0, seen_keys)
    assert isinstance(hold_policy, PolicyProtocol)
    hold = evaluate(hold_policy, num_episodes=2, batch_size=2, env_config=PHYSICS, num_steps=40)
    assert seen_keys == {OBS_STATE}  # the simulator's privileged truth stays hidden
    assert hold["pick"]["rate"] == 0.0 and hold["place"]["rate"] == 0.0 and hold["full"]["rate"] == 0.0
    assert hold["full"]["ci95"][0] == 0.0 and hold["full"]["ci95"][1] > 0.5  # two episodes say little
    before = _compiled_rollout.cache_info()  # the cache behind compiled_rollout
    flail_policy = _jaxact_policy(1.0, set())
    assert flail_policy.program == hold_policy.program
    flail = evaluate(flail_policy, num_episodes=2, batch_size=2, env_config=PHYSICS, num_steps=40)
    after = _compiled_rollout.cache_info()
    assert (after.hits, after.misses) == (before.hits + 1, before.misses)
    assert flail["full"]["rate"] == 0.0 and flail["place"]["rate"] == 0.0
    assert hold.summary["num_steps"] == 40
    # params= overrides the policy's own (the same compiled rollout again)
    again = evaluate(hold_policy, params=flail_policy.params, num_episodes=2, batch_size=2, env_config=PHYSICS,
                     num_steps=40)
    assert again.episodes == flail.episodes
    held = weakref.ref(flail_policy.policy)
    del flail_policy
    gc.collect()
    assert held() is None


def test_random_policy_draws_goals_in_range_and_holds_with_zero_amplitude():
    policy = RandomPolicy(seed=3)
    obs = {OBS_STATE: jnp.tile(jnp.asarray(so101.HOME_LEROBOT), (4, 1))}
    state = policy.initial_state(4)
    step = jax.jit(policy.step)
    first, state = step(policy.params, state, obs)
    second, _ = step(policy.params, state, {OBS_STATE: obs[OBS_STATE] + 5.0})
    for action in (first, second):
        assert (action >= so101.JOINT_LOWER_LEROBOT - 1e-4).all() and (action <= so101.JOINT_UPPER_LEROBOT + 1e-4).all()
    assert not np.allclose(first, second) and np.asarray(first).std(axis=0).min() > 1.0
    held, state = step(HOLD_PARAMS, policy.initial_state(4), obs)
    held_again, _ = step(HOLD_PARAMS, state, {OBS_STATE: obs[OBS_STATE] + 5.0})
    np.testing.assert_allclose(held, obs[OBS_STATE])
    np.testing.assert_allclose(held_again, obs[OBS_STATE])  # the first observed pose, not the latest
    # The same policy through the object API of every jaxact policy (PolicyProtocol + PolicyBase).
    assert isinstance(policy, PolicyProtocol) and policy.program is policy
    policy.reset()
    np.testing.assert_allclose(policy.select_action(obs), first)
    np.testing.assert_allclose(policy.select_action({OBS_STATE: obs[OBS_STATE] + 5.0, "task": "pick"}), second)
    assert isinstance(ScriptedExpert(), PolicyProtocol) and ScriptedExpert().program == ScriptedExpert()


def test_result_files_summary_table_and_side_by_side_videos():
    result = expert_rendered_run()
    summary = json.loads(Path(result.files["summary"]).read_text())
    assert summary["full"]["rate"] == result["full"]["rate"] and summary["num_episodes"] == 2
    assert summary["image_sizes"] == {"top": list(RENDERED.top_size_hw), "wrist": list(RENDERED.wrist_size_hw)}
    with open(result.files["episodes"]) as f:
        rows = list(csv.DictReader(f))
    assert [int(r["episode_index"]) for r in rows] == [0, 1]
    assert [r["full"] for r in rows] == [str(e["full"]) for e in result.episodes]
    assert "cube_x_m" in result.table().splitlines()[0] and len(result.table().splitlines()) == 3
    assert len(result.video_paths) == 2
    height = RENDERED.top_size_hw[0]
    width = RENDERED.top_size_hw[1] + RENDERED.wrist_size_hw[1]
    with av.open(result.video_paths[0]) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == RENDERED.episode_steps + 1  # the first observation and one per step
    assert frames[0].shape == (height, width, 3)
    top = result.frames["observation.images.top"][0, 0].astype(float)
    assert np.abs(frames[0][:, :RENDERED.top_size_hw[1]].astype(float) - top).mean() < 12  # lossy, same picture


def test_bad_arguments_are_refused_before_any_rollout():
    with pytest.raises(ValueError, match="num_episodes"):
        evaluate(ScriptedExpert(), num_episodes=0)
    with pytest.raises(TypeError, match="not a jaxact PolicyProtocol.*initial_state"):
        evaluate(object(), num_episodes=1)
    with pytest.raises(ValueError, match="control_hz"):
        evaluate(ScriptedExpert(control_hz=20.0), num_episodes=1, env_config=PHYSICS)
    with pytest.raises(ValueError, match="condition"):
        evaluate(ScriptedExpert(), condition="foggy", num_episodes=1)


def _load_example():
    import importlib.util

    path = Path(__file__).resolve().parents[2] / "examples" / "evaluate.py"
    spec = importlib.util.spec_from_file_location("example_evaluate", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_example_script_evaluates_the_expert_and_reads_camera_sizes_from_a_policy(tmp_path, capsys):
    example = _load_example()
    example.main(["--expert", "--episodes", "2", "--batch-size", "2", "--top-size", *map(str, RENDERED.top_size_hw),
                  "--wrist-size", *map(str, RENDERED.wrist_size_hw), "--out-dir", str(tmp_path)])
    summary = json.loads([line for line in capsys.readouterr().out.splitlines() if line.startswith("{")][-1])
    assert summary["policy"] == "ScriptedExpert" and summary["full"]["successes"] == 2
    assert (tmp_path / "in_distribution" / "summary.json").is_file()
    assert len(list((tmp_path / "in_distribution").glob("*.mp4"))) == 2

    class _Config:
        image_keys = ("observation.images.wrist", "observation.images.top")
        image_shapes = ((48, 64), (120, 160))

    class _Policy:
        model_config = _Config()

    assert example.camera_sizes(_Policy()) == {"top": (120, 160), "wrist": (48, 64)}
    with pytest.raises(SystemExit):
        example.main(["--episodes", "1"])  # neither a policy folder nor --expert
