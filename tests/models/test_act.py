"""ACT in Flax: config, parameter counts, positional tables, loss masking and gradients, mixed precision, policy.

Model-running tests use the tiny LeRobot fixture's weights (dim 64, chunk 10, 48x64 and 32x48 cameras); parity
with lerobot itself is in test_lerobot_io.py. The default config is only shape-evaluated (jax.eval_shape).
"""

import dataclasses
import math
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxact.features import IMAGENET_MEAN, IMAGENET_STD
from jaxact.models import act, lerobot_io, registry, resnet, torchvision_io
from jaxact.models.kernels import attention
from jaxact.models.normalize import NormStatsError, with_norm_stats
from jaxact.models.policy import Execution, Policy
from jaxact.models.tensor_files import write_safetensors

TINY06 = Path(__file__).resolve().parents[1] / "fixtures" / "act" / "lerobot06_tiny"


@pytest.fixture(scope="module")
def tiny():
    config, variables, stats = lerobot_io.read_lerobot(TINY06 / "pretrained_model")
    golden = dict(np.load(TINY06 / "golden.npz"))
    batch = {
        "observation.state": golden["inputs.observation.state"],
        "observation.images.top": golden["inputs.observation.images.top.uint8_hwc"],
        "observation.images.wrist": golden["inputs.observation.images.wrist.uint8_hwc"],
        "action": golden["inputs.action"],
        "action_is_pad": golden["inputs.action_is_pad"],
    }
    return dataclasses.replace(config, dropout=0.0), variables, stats, batch, golden


def test_parameter_counts_match_lerobot():
    assert act.count_params(act.ACTConfig()) == 51_597_190
    assert act.count_params(act.ACTConfig(use_vae=False)) == 34_223_942
    assert act.count_params(act.ACTConfig(n_decoder_layers=7)) == 83_906_182
    aloha = act.ACTConfig(state_dim=14, action_dim=14, image_keys=("observation.images.top",),
                          image_shapes=((480, 640),))
    assert act.count_params(aloha) == 51_613_582
    constants = jax.eval_shape(lambda key: act.init(key, act.ACTConfig()), jax.random.key(0))["constants"]
    assert constants["vae_encoder_pos_enc"].shape == (102, 512)
    assert sum(math.prod(x.shape) for x in jax.tree.leaves(constants)) == 71_424  # LeRobot's buffers


def test_default_config_values():
    c = act.ACTConfig()
    assert (c.dim_model, c.n_heads, c.dim_feedforward) == (512, 8, 3200)
    assert (c.n_encoder_layers, c.n_decoder_layers, c.n_vae_encoder_layers) == (4, 1, 4)
    assert (c.latent_dim, c.chunk_size, c.n_action_steps, c.dropout, c.kl_weight) == (32, 100, 100, 0.1, 10.0)
    assert c.norm_mode("VISUAL") == c.norm_mode("STATE") == c.norm_mode("ACTION") == "MEAN_STD"
    assert c.norm_mode("ENV") == "IDENTITY" and c.l1_reduction == "valid"


@pytest.mark.parametrize("changes, field", [
    ({"n_action_steps": 101}, "n_action_steps"),
    ({"temporal_ensemble_coeff": 0.01}, "n_action_steps"),
    ({"normalization_mapping": (("STATE", "MIN_MAX"),)}, "normalization_mapping"),
    ({"replace_final_stride_with_dilation": True}, "replace_final_stride_with_dilation"),
    ({"vision_backbone": "resnet34"}, "vision_backbone"),
    ({"n_heads": 7}, "n_heads"),
    ({"n_obs_steps": 2}, "n_obs_steps"),
    ({"image_keys": (), "image_shapes": ()}, "image_keys"),
    ({"l1_reduction": "sum"}, "l1_reduction"),
    ({"feedforward_activation": "glu"}, "feedforward_activation"),
    ({"compute_dtype": "float16"}, "compute_dtype"),
])
def test_config_rejects_bad_values(changes, field):
    with pytest.raises(act.ACTConfigError, match=rf"ACTConfig\.{field}="):
        act.ACTConfig(**changes)


def test_config_dict_round_trip_through_json():
    import json

    config = act.ACTConfig(temporal_ensemble_coeff=0.01, n_action_steps=1, image_shapes=((96, 128), (64, 64)))
    assert act.ACTConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    with pytest.raises(ValueError, match="unknown ACTConfig field"):
        act.ACTConfig.from_dict({"dim_modle": 3})


def test_sine_tables():
    table = act.sine_table_1d(12, 8)
    p, j = 5, 3  # odd channel: cos(p / 10000^(2*(3//2)/8))
    assert table[p, j] == pytest.approx(math.cos(p / 10000 ** (2 / 8)), abs=1e-7)
    assert table[p, 2] == pytest.approx(math.sin(p / 10000 ** (2 / 8)), abs=1e-7)
    h, w, d = 3, 4, 16
    emb = act.sine_embedding_2d(h, w, d)
    assert emb.shape == (h * w, d) and emb.dtype == np.float32
    half = d // 2
    for row in range(h):
        for col in range(w):
            token = emb[row * w + col]  # row-major (h, w) tokens
            y = (row + 1) / (h + 1e-6) * 2 * math.pi
            x = (col + 1) / (w + 1e-6) * 2 * math.pi
            for c in range(half):
                f = 10000 ** (2 * (c // 2) / half)
                trig = math.sin if c % 2 == 0 else math.cos
                assert token[c] == pytest.approx(trig(y / f), abs=1e-5)  # y half first
                assert token[half + c] == pytest.approx(trig(x / f), abs=1e-5)


def test_norm_stats_use_imagenet_for_cameras_and_name_missing_stats():
    config = act.ACTConfig(image_keys=("observation.images.top",), image_shapes=((48, 64),))
    dataset = {"observation.state": {"mean": np.ones(6), "std": np.full(6, 2.0), "min": np.zeros(6)},
               "action": {"mean": np.zeros(6), "std": np.ones(6)},
               "observation.images.top": {"mean": np.full((3, 1, 1), 0.5), "std": np.full((3, 1, 1), 0.1)}}
    stats = act.dataset_norm_stats(dataset, config)
    np.testing.assert_allclose(stats["observation.images.top"]["mean"].reshape(3), IMAGENET_MEAN)
    np.testing.assert_allclose(stats["observation.images.top"]["std"].reshape(3), IMAGENET_STD)
    assert "min" in stats["observation.state"]  # other statistics are kept, as LeRobot's processor files do
    own = act.dataset_norm_stats(dataset, config, use_imagenet_stats=False)
    np.testing.assert_allclose(own["observation.images.top"]["mean"].reshape(3), 0.5)
    state, images, _ = act.normalize_inputs(with_norm_stats({}, stats), {
        "observation.state": np.full((1, 6), 5.0, np.float32),
        "observation.images.top": np.full((1, 2, 2, 3), 255, np.uint8)}, config=config)
    np.testing.assert_allclose(state, (5.0 - 1.0) / (2.0 + 1e-8))
    np.testing.assert_allclose(images[0][0, 0, 0], (1.0 - np.array(IMAGENET_MEAN)) / (np.array(IMAGENET_STD) + 1e-8),
                               rtol=1e-6)
    with pytest.raises(act.ACTConfigError, match=r"'action'.*mean"):
        act.dataset_norm_stats({"observation.state": dataset["observation.state"]}, config)
    with pytest.raises(act.ACTConfigError, match="expected 6"):
        act.dataset_norm_stats(dict(dataset, action={"mean": np.zeros(5), "std": np.ones(5)}), config)
    # The statistics travel in the variables; variables without them are a clear error, not unnormalised inputs.
    obs = {"observation.state": np.zeros((1, 6), np.float32), "observation.images.top": np.zeros((1, 2, 2, 3))}
    with pytest.raises(NormStatsError, match="with_norm_stats"):
        act.normalize_inputs({}, obs, config=config)
    with pytest.raises(NormStatsError, match="'observation.state'.*'mean' and 'std'"):
        act.normalize_inputs(with_norm_stats({}, {"action": stats["action"]}), obs, config=config)


def test_padded_actions_are_masked_and_gradients_reach_every_trainable_part(tiny):
    config, variables, stats, batch, golden = tiny
    params = variables["params"]
    noise = golden["train.epsilon"]

    @jax.jit
    def loss_and_grad(params, batch):
        def loss(params):
            return act.loss({**variables, "params": params}, batch, jax.random.key(0), config=config,
                            latent_noise=noise)

        return jax.value_and_grad(loss, has_aux=True)(params)

    with jax.default_matmul_precision("highest"):
        (loss, metrics), grads = loss_and_grad(params, batch)
        pad = batch["action_is_pad"]
        changed_pad = dict(batch, action=np.where(pad[..., None], batch["action"] + 50.0, batch["action"]))
        (loss_pad, metrics_pad), _ = loss_and_grad(params, changed_pad)
        changed_valid = dict(batch, action=np.where(pad[..., None], batch["action"], batch["action"] + 1.0))
        (loss_valid, _), _ = loss_and_grad(params, changed_valid)
    # Padded targets enter neither the L1 nor the VAE encoder (its keys are masked by action_is_pad).
    # (exact on CPU; 1e-5 leaves room for a GPU's non-deterministic reduction order)
    np.testing.assert_allclose(loss_pad, loss, rtol=1e-5)
    np.testing.assert_allclose(metrics_pad["kld_loss"], metrics["kld_loss"], rtol=1e-5)
    assert abs(float(loss_valid) - float(loss)) > 1e-3
    assert jax.tree.structure(grads) == jax.tree.structure(params)  # constants get no gradient
    for path in (("backbone", "conv1", "kernel"), ("vae_encoder", "layers_0", "self_attn", "query", "kernel"),
                 ("encoder", "layers_1", "ffn", "linear2", "kernel"), ("decoder_pos_embed", "embedding"),
                 ("action_head", "kernel")):
        g = grads
        for key in path:
            g = g[key]
        assert np.all(np.isfinite(g)) and np.abs(g).max() > 0, path


def test_eval_mode_is_deterministic_and_skips_the_vae(tiny):
    config, variables, stats, batch, _ = tiny
    eval_loss = jax.jit(lambda v, b, r: act.loss(v, b, r, False, config=config))
    a = eval_loss(variables, batch, jax.random.key(1))
    b = eval_loss(variables, batch, jax.random.key(2))
    assert set(a[1]) == {"l1_loss", "loss", "mae"}
    np.testing.assert_allclose(a[0], b[0], rtol=1e-6)  # the rng plays no part in eval mode
    # mae: the raw-unit error of what chunk() predicts, over the valid steps.
    chunk = np.asarray(act.chunk(variables, batch, config=config))
    valid = ~batch["action_is_pad"][..., None]
    want = np.sum(np.abs(chunk - batch["action"]) * valid) / (valid.sum() * config.action_dim)
    np.testing.assert_allclose(a[1]["mae"], want, rtol=1e-5)
    with pytest.raises(ValueError, match="needs an rng"):
        act.act_apply(variables["params"], variables["constants"], config, jnp.zeros((1, 6)), (), train=True)


def test_hashed_dropout_falls_back_to_flax_dropout_past_the_mask_index_limit(monkeypatch):
    # Past 2**32 - 1 elements the hashed mask's uint32 index would wrap: such inputs get flax's nn.Dropout (the same
    # "dropout" rng stream), shown here with the limit lowered to 100 elements.
    layer = act._HashedDropout(0.5)
    x = jnp.ones((4, 64))
    rngs = {"dropout": jax.random.key(3)}
    hashed = layer.apply({}, x, False, rngs=rngs)
    monkeypatch.setattr(attention, "MAX_MASK_ELEMENTS", 100)
    fallback = layer.apply({}, x, False, rngs=rngs)

    class FlaxDropout(nn.Module):  # the same module path as the fallback's, so the same rng draw
        @nn.compact
        def __call__(self, x):
            return nn.Dropout(0.5, name="wide")(x, deterministic=False)

    np.testing.assert_array_equal(fallback, FlaxDropout().apply({}, x, rngs=rngs))
    assert set(np.unique(np.asarray(hashed))) <= {0.0, 2.0} and not np.array_equal(fallback, hashed)


def test_bfloat16_compute_is_close_to_float32(tiny):
    config, variables, stats, batch, golden = tiny
    obs = {k: v for k, v in batch.items() if k.startswith("observation.")}
    half = dataclasses.replace(config, compute_dtype="bfloat16")
    chunk = jax.jit(lambda v, o: act.chunk(v, o, config=half))(variables, obs)
    assert chunk.dtype == jnp.float32  # outputs (and params) stay float32
    want = golden["eval.action_chunk"]
    assert np.abs(np.asarray(chunk) - want).max() / np.abs(want).max() < 0.05


def test_init_act_loads_a_local_backbone_file_and_uses_lerobots_init(tmp_path):
    rng = np.random.default_rng(0)
    shapes = jax.eval_shape(resnet.init_resnet18, jax.random.key(0))
    backbone = jax.tree.map(lambda s: rng.uniform(0.5, 1.5, s.shape).astype(np.float32), shapes)
    path = tmp_path / "resnet18-generated.safetensors"
    write_safetensors(path, torchvision_io.flax_to_torchvision(backbone))
    config = act.ACTConfig(dim_model=64, n_heads=4, dim_feedforward=96, n_encoder_layers=1,
                           n_vae_encoder_layers=1, latent_dim=8, chunk_size=5, n_action_steps=5,
                           image_keys=("observation.images.top",), image_shapes=((32, 32),))
    variables = registry.init_variables("act", config, seed=0, backbone_weights=path)
    params, constants = variables["params"], variables["constants"]
    np.testing.assert_array_equal(params["backbone"]["layer2_0"]["downsample_conv"]["kernel"],
                                  backbone["params"]["layer2_0"]["downsample_conv"]["kernel"])
    np.testing.assert_array_equal(constants["backbone"]["bn1"]["running_var"], backbone["constants"]["bn1"]["running_var"])
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(params))
    d = config.dim_model
    # Main encoder: xavier_uniform over the packed (3D, D) in_proj and the (D, D) out_proj; biases 0.
    q = params["encoder"]["layers_0"]["self_attn"]["query"]["kernel"]
    assert np.abs(q).max() <= math.sqrt(6 / (4 * d)) and np.abs(q).max() > 0.8 * math.sqrt(6 / (4 * d))
    assert not np.any(params["encoder"]["layers_0"]["self_attn"]["query"]["bias"])
    # The VAE encoder's out_proj keeps torch's Linear default U(+-1/sqrt(D)); the main encoder's is xavier,
    # U(+-sqrt(6 / 2D)).
    vae_out = np.abs(params["vae_encoder"]["layers_0"]["self_attn"]["out"]["kernel"]).max()
    main_out = np.abs(params["encoder"]["layers_0"]["self_attn"]["out"]["kernel"]).max()
    assert 0.9 / math.sqrt(d) < vae_out <= 1 / math.sqrt(d) < main_out <= math.sqrt(6 / (2 * d))
    assert np.std(params["decoder_pos_embed"]["embedding"]) == pytest.approx(1.0, rel=0.1)  # N(0, 1)
    with pytest.raises(act.ACTConfigError, match="no cameras"):
        act.init(jax.random.key(0), dataclasses.replace(config, image_keys=(), image_shapes=(), env_state_dim=2),
                 backbone=torchvision_io.load_torchvision_resnet18(path))


def test_policy_from_config_and_its_save_load(tiny, tmp_path):
    config, variables, stats, _, _ = tiny
    policy = registry.build_policy("act", config, variables, stats)
    assert isinstance(policy, Policy) and policy.execution == Execution(n_action_steps=config.n_action_steps)
    ensembling = dataclasses.replace(config, temporal_ensemble_coeff=0.01, n_action_steps=1)
    assert registry.build_policy("act", ensembling, variables, stats).execution.mode == "ensemble"
    policy.save(tmp_path / "policy")
    loaded = Policy.load(tmp_path / "policy")
    assert loaded.model_config == policy.model_config and loaded.spec == policy.spec
    assert policy.model_config == dataclasses.replace(config, kernels=policy.model_config.kernels)
    assert policy.model_config.kernels.resolved  # "auto" resolved for this device when the policy was built
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(loaded.params), jax.device_get(policy.params))
