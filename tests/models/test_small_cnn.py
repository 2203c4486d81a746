"""The small CNN policy: shapes, spatial softmax, random shift, a loss that falls, and a trained, saved policy."""

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jaxact.features import ACTION, ACTION_IS_PAD, CAMERA_TOP, CAMERA_WRIST, OBS_STATE
from jaxact.models import pipeline, registry, small_cnn
from jaxact.models.normalize import with_norm_stats
from jaxact.models.policy import Execution, Policy, PolicyError
from jaxact.models.small_cnn import SmallCNNConfig, SpatialSoftmax, random_shift
from jaxact.models.train import TrainConfig

DATASET = Path(__file__).parents[1] / "fixtures" / "datasets" / "lerobot06_v30_av1"  # 3 episodes, 38 frames
NORM_STATS = {
    OBS_STATE: {"mean": np.linspace(-10, 10, 6).astype(np.float32), "std": np.full(6, 20.0, np.float32)},
    ACTION: {"mean": np.linspace(0, 5, 6).astype(np.float32), "std": np.full(6, 4.0, np.float32)},
}


def variables_for(config, seed=0):
    return with_norm_stats(small_cnn.init(jax.random.key(seed), config),
                           small_cnn.dataset_norm_stats(NORM_STATS, config))


def raw_batch(config, batch_size=4, horizon=None, seed=0):
    rng = np.random.default_rng(seed)
    horizon = horizon or config.chunk_size
    batch = {OBS_STATE: rng.normal(0, 20, (batch_size, 6)).astype(np.float32),
             ACTION: rng.normal(0, 5, (batch_size, horizon, 6)).astype(np.float32),
             ACTION_IS_PAD: np.zeros((batch_size, horizon), bool)}
    for key in config.image_keys:
        batch[key] = rng.integers(0, 256, (batch_size, *config.image_size, 3), dtype=np.uint8)
    return batch


def test_architecture_and_chunk_shapes():
    config = SmallCNNConfig()
    params = jax.eval_shape(lambda key: small_cnn.init(key, config), jax.random.key(0))["params"]
    assert set(params) == {"backbone_top", "backbone_wrist", "dense_0", "dense_1", "action"}
    assert params["backbone_top"]["keypoint_maps"]["kernel"].shape == (1, 1, 64, 32)
    assert params["dense_0"]["kernel"].shape == (2 * 2 * 32 + 6, 256)  # two cameras' (x, y) keypoints + state
    assert params["action"]["kernel"].shape == (256, 10 * 6)
    assert config.execution() == Execution(n_action_steps=5)
    tiny = SmallCNNConfig.tiny()
    chunk = small_cnn.chunk(variables_for(tiny), raw_batch(tiny, batch_size=3), config=tiny)
    assert chunk.shape == (3, tiny.chunk_size, 6) and chunk.dtype == jnp.float32


def test_other_camera_sizes_are_resized_inside():
    config = SmallCNNConfig.tiny()
    batch = raw_batch(config, batch_size=2)
    batch[CAMERA_TOP] = np.zeros((2, 48, 64, 3), np.uint8)
    assert small_cnn.chunk(variables_for(config), batch, config=config).shape == (2, 4, 6)


def test_spatial_softmax_finds_the_bright_pixel():
    maps = np.zeros((1, 5, 9, 2), np.float32)
    maps[0, 0, 8, 0] = 100.0  # top right
    maps[0, 4, 0, 1] = 100.0  # bottom left
    variables = SpatialSoftmax().init(jax.random.key(0), maps)
    np.testing.assert_allclose(SpatialSoftmax().apply(variables, maps), [[1, -1, -1, 1]], atol=1e-4)


def test_random_shift_moves_whole_images_within_the_padding():
    images = jnp.arange(2 * 6 * 7 * 1, dtype=jnp.float32).reshape(2, 6, 7, 1)
    shifted = random_shift(images, jax.random.key(3), 2)
    assert shifted.shape == images.shape
    padded = np.pad(np.asarray(images), ((0, 0), (2, 2), (2, 2), (0, 0)), mode="edge")
    for index in range(2):
        crops = [padded[index, dy:dy + 6, dx:dx + 7] for dy in range(5) for dx in range(5)]
        assert any(np.array_equal(np.asarray(shifted[index]), crop) for crop in crops)
    np.testing.assert_array_equal(random_shift(images, jax.random.key(3), 0), images)


def test_loss_is_l1_with_raw_mae_and_masks_padding():
    config = SmallCNNConfig.tiny()
    variables = variables_for(config)
    batch = raw_batch(config, horizon=6)
    loss, metrics = small_cnn.loss(variables, batch, jax.random.key(0), False, config=config)
    predicted = np.asarray(small_cnn.chunk(variables, batch, config=config))
    target = batch[ACTION][:, :4]
    np.testing.assert_allclose(metrics["mae"], np.abs(predicted - target).mean(), rtol=1e-5)
    np.testing.assert_allclose(loss, np.abs((predicted - target) / 4.0).mean(), rtol=1e-5)
    padded = dict(batch, **{ACTION_IS_PAD: np.tile([False, False, True, True, True, True], (4, 1))})
    padded[ACTION] = batch[ACTION].copy()
    padded[ACTION][:, 2:] = 1e6  # padded targets do not count
    _, masked = small_cnn.loss(variables, padded, jax.random.key(0), False, config=config)
    np.testing.assert_allclose(masked["mae"], np.abs(predicted - target)[:, :2].mean(), rtol=1e-5)
    with pytest.raises(PolicyError, match="action_horizon >= chunk_size"):
        small_cnn.loss(variables, raw_batch(config, horizon=2), jax.random.key(0), False, config=config)


def test_loss_falls_on_a_fixed_batch_in_one_compiled_step():
    config = SmallCNNConfig.tiny()
    variables = variables_for(config)
    batch = raw_batch(config, batch_size=8)
    optimizer = optax.adam(3e-3)
    loss_fn = functools.partial(small_cnn.loss, config=config)
    traces = []

    @jax.jit
    def step(params, opt_state, rng):
        traces.append(1)
        (value, _), grads = jax.value_and_grad(
            lambda p: loss_fn({**variables, "params": p}, batch, rng, True), has_aux=True)(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, value

    params, opt_state = variables["params"], optimizer.init(variables["params"])
    losses = []
    for index in range(60):
        params, opt_state, value = step(params, opt_state, jax.random.key(index))
        losses.append(float(value))
    assert len(traces) == 1  # compiled once
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5])


def test_trains_saves_and_reloads_through_the_registry(tmp_path):
    trained = pipeline.train_policy(
        DATASET, tmp_path / "run", model_type="small_cnn",
        model_overrides=dict(image_size=(24, 32), channels=(8, 8), groups=4, keypoints=4, hidden_dims=(16,),
                             chunk_size=3, n_action_steps=3),
        train_config=TrainConfig.small_cnn_cpu(steps=3, batch_size=2, log_every=1, eval_every=3),
        split=(2, 1, 0), progress=False)
    assert registry.model_module("small_cnn") is small_cnn and registry.train_preset("small_cnn") == \
        TrainConfig.small_cnn_cpu
    assert trained.fit.step == 3 and np.isfinite(trained.fit.best_val_mae)
    loaded = pipeline.load_policy(tmp_path / "run")
    assert isinstance(loaded, Policy) and loaded.model_type == "small_cnn"
    assert loaded.model_config == trained.model_config and loaded.model_config.image_size == (24, 32)
    obs = raw_batch(trained.model_config, batch_size=2)
    obs = {key: obs[key] for key in (OBS_STATE, CAMERA_TOP, CAMERA_WRIST)}
    np.testing.assert_array_equal(loaded.predict_chunk(obs), trained.policy.predict_chunk(obs))
    assert loaded.predict_chunk(obs).shape == (2, 3, 6)


def test_bad_configs_say_what_is_expected():
    with pytest.raises(PolicyError, match="divisible by groups"):
        SmallCNNConfig(channels=(12,), groups=8)
    with pytest.raises(PolicyError, match="n_action_steps must be 1"):
        SmallCNNConfig(temporal_ensemble_coeff=0.01)
    with pytest.raises(PolicyError, match="no pretrained backbone"):
        small_cnn.init(jax.random.key(0), SmallCNNConfig.tiny(), backbone={})
    assert SmallCNNConfig(temporal_ensemble_coeff=0.01, n_action_steps=1).execution().mode == "ensemble"
