"""The study's BC: architecture, ResNet-18 encoders with torchvision weights, loss, chunked variant, saved policies."""

import functools

import jax
import numpy as np
import pytest
from safetensors.numpy import save_file

from jaxact.features import ACTION, ACTION_IS_PAD, CAMERA_TOP, CAMERA_WRIST, OBS_STATE
from jaxact.models import bc, registry
from jaxact.models.bc import BCConfig
from jaxact.models.normalize import with_norm_stats
from jaxact.models.policy import Execution, Policy, PolicyError
from jaxact.models.resnet import init_resnet18
from jaxact.models.torchvision_io import flax_to_torchvision
from jaxact.testing import BatchSpec

NORM_STATS = {
    OBS_STATE: {"mean": np.linspace(-10, 10, 6).astype(np.float32), "std": np.full(6, 20.0, np.float32)},
    ACTION: {"mean": np.linspace(0, 5, 6).astype(np.float32), "std": np.full(6, 4.0, np.float32)},
}


def variables_for(config, seed=0, backbone=None, norm_stats=NORM_STATS):
    """Fresh BC variables with the statistics attached."""
    return with_norm_stats(bc.init(jax.random.key(seed), config, backbone=backbone),
                           bc.dataset_norm_stats(norm_stats, config))


def raw_batch(batch_size=3, horizon=1, image_sizes=((48, 64), (32, 48)), seed=0):
    rng = np.random.default_rng(seed)
    batch = {
        OBS_STATE: rng.normal(0, 20, (batch_size, 6)).astype(np.float32),
        ACTION: rng.normal(0, 5, (batch_size, horizon, 6)).astype(np.float32),
        ACTION_IS_PAD: np.zeros((batch_size, horizon), bool),
    }
    for key, size in zip((CAMERA_TOP, CAMERA_WRIST), image_sizes):
        batch[key] = rng.integers(0, 256, (batch_size, *size, 3), dtype=np.uint8)
    return batch


def test_study_architecture_and_parameter_count():
    config = BCConfig.study()
    assert (config.image_size, config.hidden_dims, config.dropout, config.ema_alpha) == ((224, 224), (512, 256),
                                                                                       0.1, 0.5)
    shapes = jax.eval_shape(lambda key: bc.init(key, config), jax.random.key(0))
    params = shapes["params"]
    head = params["head"]
    assert head["dense_0"]["kernel"].shape == (512 + 512 + 6, 512)
    assert head["dense_1"]["kernel"].shape == (512, 256)
    assert head["action"]["kernel"].shape == (256, 6)
    assert set(params) == {"backbone_top", "backbone_wrist", "head"}  # two encoders, not shared
    trainable = sum(int(np.prod(leaf.shape)) for leaf in jax.tree_util.tree_leaves(params))
    # 2 x ResNet-18 convs (11,166,912 each; BN affine frozen) + head 527,872 + 131,328 + 1,542
    assert trainable == 2 * 11_166_912 + 660_742
    assert config.execution() == Execution(n_action_steps=1, ema_alpha=0.5)


def test_resnet18_encoders_load_torchvision_weights_and_predict(tmp_path):
    rng = np.random.default_rng(3)  # random "torchvision" weights, drawn in numpy (fast)
    shapes = jax.eval_shape(init_resnet18, jax.random.key(0))
    weights = flax_to_torchvision(jax.tree_util.tree_map(
        lambda s: rng.uniform(0.5, 1.5, s.shape).astype(np.float32) if len(s.shape) == 1
        else rng.normal(0, 0.05, s.shape).astype(np.float32), shapes))
    path = tmp_path / "resnet18.safetensors"
    save_file(weights, str(path))
    config = BCConfig(image_size=(32, 32), pretrained_backbone=str(path))
    variables = registry.init_variables("bc", config, seed=0)  # reads config.pretrained_backbone
    for encoder in ("backbone_top", "backbone_wrist"):
        loaded = flax_to_torchvision({"params": variables["params"][encoder],
                                      "constants": variables["constants"][encoder]})
        for key, value in weights.items():
            np.testing.assert_array_equal(loaded[key], value, err_msg=f"{encoder} {key}")
    policy = registry.build_policy("bc", config, variables, NORM_STATS)
    batch = raw_batch()  # 48x64 and 32x48 cameras: resized to 32x32 inside
    chunk = policy.predict_chunk(batch)
    assert chunk.shape == (3, 1, 6) and np.all(np.isfinite(chunk))
    assert len({tuple(row) for row in chunk[:, 0].round(4)}) == 3  # the encoders see each sample's images


def test_loss_is_masked_mse_in_normalised_units_and_mae_in_raw_units():
    config = BCConfig.tiny(chunk_size=4, n_action_steps=4)
    variables = variables_for(config, seed=1)
    loss_fn = jax.jit(functools.partial(bc.loss, config=config), static_argnums=3)
    batch = raw_batch(horizon=6)  # the loader may give more steps than the model predicts
    batch[ACTION_IS_PAD][:, 3:] = True
    loss, metrics = loss_fn(variables, batch, jax.random.key(0), False)
    chunk_fn = jax.jit(lambda v, b: bc.chunk(v, b, config=config))
    predicted = np.asarray(chunk_fn(variables, {k: batch[k] for k in (OBS_STATE, CAMERA_TOP, CAMERA_WRIST)}))
    target = batch[ACTION][:, :4]
    valid = ~batch[ACTION_IS_PAD][:, :4, None]
    normalised_error = (predicted - target) / (NORM_STATS[ACTION]["std"] + 1e-8)
    expected_mse = np.sum(normalised_error**2 * valid) / (valid.sum() * 6)
    expected_mae = np.sum(np.abs(predicted - target) * valid) / (valid.sum() * 6)
    np.testing.assert_allclose(float(loss), expected_mse, rtol=1e-5)
    np.testing.assert_allclose(float(metrics["mae"]), expected_mae, rtol=1e-5)
    batch[ACTION][:, 3:] = 1e6  # padded targets do not count
    np.testing.assert_allclose(float(loss_fn(variables, batch, jax.random.key(0), False)[0]), float(loss), rtol=1e-6)
    train_losses = {float(loss_fn(variables, batch, jax.random.key(s), True)[0]) for s in range(3)}
    assert len(train_losses) == 3  # dropout is on in training and follows the rng


def test_chunked_variant_executes_its_chunk_as_a_queue():
    config = BCConfig.chunked(chunk_size=4, backbone="tiny", image_size=(32, 32), hidden_dims=(16,))
    assert config.execution() == Execution(n_action_steps=4)
    policy = registry.build_policy("bc", config, bc.init(jax.random.key(2), config), NORM_STATS)
    observations = [raw_batch(seed=t, image_sizes=((32, 32), (32, 32))) for t in range(5)]
    first_chunk = policy.predict_chunk(observations[0])
    policy.reset()
    executed = [policy.select_action(obs) for obs in observations]
    np.testing.assert_allclose(np.stack(executed[:4], axis=1), first_chunk, rtol=1e-6)
    np.testing.assert_allclose(executed[4], policy.predict_chunk(observations[4])[:, 0], rtol=1e-6)


def test_saved_policy_round_trip(tmp_path):
    config = BCConfig.tiny()
    policy = registry.build_policy("bc", config, bc.init(jax.random.key(4), config), NORM_STATS)
    policy.save(tmp_path / "policy")
    assert sorted(p.name for p in (tmp_path / "policy").iterdir()) == ["norm_stats.json", "params.msgpack",
                                                                       "policy.json"]
    loaded = Policy.load(tmp_path / "policy")
    assert loaded.execution == Execution(n_action_steps=1, ema_alpha=0.5) and loaded.model_config == config
    batch = raw_batch(image_sizes=((32, 32), (32, 32)))
    np.testing.assert_array_equal(loaded.predict_chunk(batch), policy.predict_chunk(batch))
    policy.reset(), loaded.reset()
    for _ in range(3):
        np.testing.assert_array_equal(loaded.select_action(batch), policy.select_action(batch))
    queue = Policy.load(tmp_path / "policy", execution=Execution(n_action_steps=1))
    assert queue.execution.ema_alpha is None

    with pytest.raises(PolicyError, match="already exists; refusing to overwrite"):
        policy.save(tmp_path / "policy")
    (tmp_path / "policy" / "params.msgpack").write_bytes(b"\x00garbage")
    with pytest.raises(PolicyError, match="params.msgpack: cannot read parameters"):
        Policy.load(tmp_path / "policy")
    with pytest.raises(PolicyError, match="policy.json: missing"):
        Policy.load(tmp_path / "nowhere")


def test_bad_inputs_are_clear_errors():
    with pytest.raises(PolicyError, match="backbone must be one of"):
        BCConfig(backbone="vit")
    with pytest.raises(PolicyError, match="n_action_steps <= chunk_size"):
        BCConfig(chunk_size=2, n_action_steps=3)
    wrong = {OBS_STATE: NORM_STATS[OBS_STATE], ACTION: {"mean": np.zeros(3), "std": np.ones(3)}}
    with pytest.raises(PolicyError, match=r"norm stats for 'action' have shape \(3,\)"):
        bc.dataset_norm_stats(wrong, BCConfig.tiny())
    config = BCConfig.tiny(chunk_size=4, n_action_steps=4)
    with pytest.raises(ValueError, match=r"norm stats for 'action' have shape \(3,\)"):  # checked when traced too
        bc.loss(with_norm_stats(bc.init(jax.random.key(0), config), wrong), raw_batch(horizon=4), jax.random.key(0),
                False, config=config)
    with pytest.raises(PolicyError, match="action_horizon >= chunk_size"):
        bc.loss(variables_for(config), raw_batch(horizon=2), jax.random.key(0), False, config=config)


def test_fake_batches_fit_the_model_spec():
    spec = BatchSpec((CAMERA_TOP, CAMERA_WRIST), image_size=(32, 32), action_horizon=4)
    batch = spec.fake_batch(np.random.default_rng(0), 5)
    assert batch[ACTION].shape == (5, 4, 6) and batch[CAMERA_TOP].dtype == np.uint8
    config = BCConfig.tiny(chunk_size=4, n_action_steps=4)
    loss, _ = bc.loss(variables_for(config, norm_stats=spec.norm_stats()), batch, jax.random.key(0), False,
                      config=config)
    assert np.isfinite(float(loss))
