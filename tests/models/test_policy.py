"""The policy interface: queue, temporal ensembling and EMA against hand-computed numbers; purity under jit/vmap."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxact.features import CAMERA_TOP, OBS_STATE
from jaxact.models.policy import (
    Execution,
    Policy,
    PolicyError,
    PolicySpec,
    ensemble_weights,
    prepare_observation,
)

CHUNK = 4
ACTION_DIM = 2
SPEC = PolicySpec(image_keys=(CAMERA_TOP,), state_dim=2, action_dim=ACTION_DIM, chunk_size=CHUNK)


def clock_chunk_fn(params, obs):
    """Chunk predicted at tick t (carried in state[:, 0]): action j = 100 * t + j (+ image mean * 0, checked)."""
    tick = obs[OBS_STATE][:, 0]
    offsets = jnp.arange(CHUNK, dtype=jnp.float32)
    chunk = params["scale"] * (100.0 * tick[:, None] + offsets[None, :])  # (B, T)
    brightness = obs[CAMERA_TOP].mean(axis=(1, 2, 3))[:, None, None]  # images arrive in [0, 1]
    return jnp.stack([chunk, chunk + 0.5], axis=-1) + 0.0 * brightness


def observation(tick, batch=1, image_dtype=np.uint8, task=True):
    image = np.full((batch, 8, 8, 3), 255 if image_dtype == np.uint8 else 1.0, dtype=image_dtype)
    state = np.stack([np.full(batch, tick, np.float32), np.arange(batch, dtype=np.float32)], axis=-1)
    obs = {OBS_STATE: state, CAMERA_TOP: image}
    return {**obs, "task": "pick"} if task else obs  # the object API ignores extra keys; jit needs arrays only


def make_policy(execution, chunk_fn=clock_chunk_fn):
    return Policy(chunk_fn, {"scale": jnp.float32(1.0)}, SPEC, execution)


def test_queue_executes_n_action_steps_then_predicts_again():
    policy = make_policy(Execution(n_action_steps=3))
    policy.reset()
    actions = [policy.select_action(observation(t))[0, 0] for t in range(7)]
    # predicted at t=0 -> 0, 1, 2; at t=3 -> 300, 301, 302; at t=6 -> 600
    assert actions == [0.0, 1.0, 2.0, 300.0, 301.0, 302.0, 600.0]
    policy.reset()
    assert policy.select_action(observation(9))[0, 0] == 900.0  # reset empties the queue


def test_queue_refills_only_worlds_that_were_reset():
    policy = make_policy(Execution(n_action_steps=4))
    state = policy.initial_state(2)
    step = jax.jit(policy.step)
    params = policy.params
    for t in range(2):
        action, state = step(params, state, observation(t, batch=2, task=False))
    state = policy.reset_where(state, jnp.array([False, True]))
    action, state = step(params, state, observation(2, batch=2, task=False))
    np.testing.assert_array_equal(np.asarray(action[:, 0]), [2.0, 200.0])


def offline_ensemble(predictions, t, coeff):
    """ACT paper, Algorithm 2 offline: sum_i w_i a_t^(i) / sum_i w_i over chunks covering t, i=0 the oldest."""
    covering = [(start, chunk) for start, chunk in enumerate(predictions) if start <= t < start + CHUNK]
    weights = np.exp(-coeff * np.arange(len(covering)))
    values = np.array([chunk[t - start] for start, chunk in covering])
    return (weights[:, None] * values).sum(0) / weights.sum()


@pytest.mark.parametrize("coeff", [0.01, 0.5, -0.3])
def test_temporal_ensembling_matches_the_offline_average(coeff):
    policy = make_policy(Execution(n_action_steps=1, temporal_ensemble_coeff=coeff))
    policy.reset()
    predictions, executed = [], []
    for t in range(9):  # past the chunk length, so counts saturate at T
        obs = observation(t)
        predictions.append(np.asarray(policy.predict_chunk(obs))[0])
        executed.append(policy.select_action(obs)[0])
    for t in range(9):
        np.testing.assert_allclose(executed[t], offline_ensemble(predictions, t, coeff), rtol=1e-6)


def test_temporal_ensembling_by_hand():
    # T=4, coeff=ln 2: w = 1, 1/2, 1/4, 1/8 (oldest first). Tick 1 mixes the chunk from tick 0 (action 1) with the
    # chunk from tick 1 (action 100): (1 * 1 + 0.5 * 100) / 1.5 = 34.
    policy = make_policy(Execution(temporal_ensemble_coeff=float(np.log(2.0))))
    policy.reset()
    assert policy.select_action(observation(0))[0, 0] == pytest.approx(0.0)
    assert policy.select_action(observation(1))[0, 0] == pytest.approx(34.0, rel=1e-6)
    # tick 2: chunks from ticks 0, 1, 2 give 2, 101, 200 -> (2 + 50.5 + 50) / 1.75
    assert policy.select_action(observation(2))[0, 0] == pytest.approx(102.5 / 1.75, rel=1e-6)
    weights, cumulative = ensemble_weights(float(np.log(2.0)), 4)
    np.testing.assert_allclose(np.asarray(weights), [1, 0.5, 0.25, 0.125], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(cumulative), [1, 1.5, 1.75, 1.875], rtol=1e-6)


def test_ema_smoothing_by_hand():
    policy = make_policy(Execution(n_action_steps=1, ema_alpha=0.5))
    policy.reset()
    got = [policy.select_action(observation(t))[0, 0] for t in range(4)]  # raw predictions 0, 100, 200, 300
    assert got == pytest.approx([0.0, 50.0, 125.0, 212.5])
    policy.reset()
    assert policy.select_action(observation(5))[0, 0] == pytest.approx(500.0)  # first action passes through


def test_ema_composes_with_the_queue():
    policy = make_policy(Execution(n_action_steps=2, ema_alpha=0.5))
    policy.reset()
    got = [policy.select_action(observation(t))[0, 0] for t in range(3)]  # queue gives 0, 1, 200
    assert got == pytest.approx([0.0, 0.5, 100.25])


def test_step_is_pure_and_vmappable_over_worlds():
    policy = make_policy(Execution(n_action_steps=2))

    def rollout(params, obs_sequence):
        def body(state, obs):
            action, state = policy.step(params, state, obs)
            return state, action

        _, actions = jax.lax.scan(body, policy.initial_state(1), obs_sequence)
        return actions[:, 0, 0]

    ticks = jnp.arange(4, dtype=jnp.float32)
    obs_sequence = {
        OBS_STATE: jnp.stack([ticks, jnp.zeros(4)], -1)[:, None, :],
        CAMERA_TOP: jnp.ones((4, 1, 8, 8, 3), jnp.float32),
    }
    worlds = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), obs_sequence)  # 2 worlds
    actions = jax.jit(jax.vmap(rollout, in_axes=(None, 0)))(policy.params, worlds)
    np.testing.assert_array_equal(np.asarray(actions), [[0, 1, 200, 201]] * 2)


def test_uint8_and_float_images_give_the_same_chunk():
    seen = {}

    def chunk_fn(params, obs):
        seen["dtype"], seen["max"] = obs[CAMERA_TOP].dtype, obs[CAMERA_TOP].max()
        return clock_chunk_fn(params, obs) + obs[CAMERA_TOP].mean()

    policy = make_policy(Execution(n_action_steps=1), chunk_fn)
    from_uint8 = policy.predict_chunk(observation(1, image_dtype=np.uint8))
    from_float = policy.predict_chunk(observation(1, image_dtype=np.float32))
    np.testing.assert_allclose(from_uint8, from_float)
    assert seen["dtype"] == jnp.float32


def test_select_action_compiles_once_per_episode_loop():
    traces = []

    def chunk_fn(params, obs):
        traces.append(1)
        return clock_chunk_fn(params, obs)

    policy = make_policy(Execution(n_action_steps=2), chunk_fn)
    for _ in range(2):
        policy.reset()
        for t in range(5):
            policy.select_action(observation(t))
    assert len(traces) == 1


def test_bad_observations_name_the_key_and_the_shape():
    policy = make_policy(Execution(n_action_steps=1))
    with pytest.raises(PolicyError, match=r"missing \['observation.images.top'\]"):
        policy.select_action({OBS_STATE: np.zeros((1, 2), np.float32)})
    with pytest.raises(PolicyError, match=r"expected \(B, 2\)"):
        prepare_observation({OBS_STATE: np.zeros((2,)), CAMERA_TOP: np.zeros((1, 8, 8, 3))}, SPEC)
    with pytest.raises(PolicyError, match="RGB"):
        prepare_observation({OBS_STATE: np.zeros((1, 2)), CAMERA_TOP: np.zeros((1, 3, 8, 8))}, SPEC)
    with pytest.raises(PolicyError, match="dtype int32"):
        prepare_observation({OBS_STATE: np.zeros((1, 2)), CAMERA_TOP: np.zeros((1, 8, 8, 3), np.int32)}, SPEC)
    policy.reset()
    policy.select_action(observation(0, batch=1))
    with pytest.raises(PolicyError, match="batch size changed from 1 to 2"):
        policy.select_action(observation(1, batch=2))


def test_invalid_execution_configs_are_rejected():
    with pytest.raises(PolicyError, match="n_action_steps must be 1"):
        Execution(n_action_steps=5, temporal_ensemble_coeff=0.01)
    with pytest.raises(PolicyError, match="ema_alpha"):
        Execution(ema_alpha=0.0)
    with pytest.raises(PolicyError, match="exceeds the chunk size 4"):
        make_policy(Execution(n_action_steps=5))


def test_temporal_ensembling_matches_lerobot_golden():
    # tests/fixtures/act/lerobot06_temporal_ensembler: ACTTemporalEnsembler(coeff, 10).update(chunk) over 15 calls.
    golden = np.load(Path(__file__).parents[1] / "fixtures/act/lerobot06_temporal_ensembler/golden.npz")
    chunks = jnp.asarray(golden["chunks"])  # (15, B=2, S=10, A=3)
    spec = PolicySpec(image_keys=(), state_dim=1, action_dim=3, chunk_size=10)

    def replay(params, obs):
        return chunks[obs[OBS_STATE][0, 0].astype(jnp.int32)]

    for name in ("coeff_0p01", "coeff_neg0p1"):
        coeff = float(golden[f"{name}.coeff"])
        policy = Policy(replay, {}, spec, Execution(temporal_ensemble_coeff=coeff))
        policy.reset()
        actions = [policy.select_action({OBS_STATE: np.full((2, 1), t, np.float32)}) for t in range(15)]
        np.testing.assert_allclose(np.stack(actions), golden[f"{name}.actions"], rtol=1e-6, atol=1e-6)
