"""LeRobot ACT checkpoints: parity with golden outputs of the real lerobot 0.6.1 / 0.3.3, and writing them back.

Fixtures (tests/fixtures/act, made by tests/fixtures/make_act_fixtures.py in the lerobot venvs): a tiny ACT
(dim 64, chunk 10, two cameras 48x64 and 32x48, real ResNet-18) as lerobot-train 0.6.1 wrote it (processor files)
and as 0.3.3 wrote it (normalisation buffers inside model.safetensors), golden.npz of raw inputs -> outputs.
"""

import dataclasses
import json
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxact.models import act, lerobot_io, registry
from jaxact.models.policy import Execution, Policy
from jaxact.models.tensor_files import read_safetensors, write_safetensors

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "act"
TINY06 = FIXTURES / "lerobot06_tiny"
TINY03 = FIXTURES / "lerobot03_tiny"
RTOL = 1e-4


def rel_error(got, want):
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    return float(np.abs(got - want).max() / np.abs(want).max())


def raw_observation(golden):
    """The golden raw inputs as jaxact observations: raw state, uint8 (B, H, W, 3) images."""
    return {
        "observation.state": golden["inputs.observation.state"],
        "observation.images.top": golden["inputs.observation.images.top.uint8_hwc"],
        "observation.images.wrist": golden["inputs.observation.images.wrist.uint8_hwc"],
    }


@pytest.fixture(scope="module")
def golden06():
    return dict(np.load(TINY06 / "golden.npz"))


@pytest.fixture(scope="module")
def golden03():
    return dict(np.load(TINY03 / "golden.npz"))


@pytest.fixture(scope="module")
def loaded06():
    return lerobot_io.read_lerobot(TINY06 / "pretrained_model")


@pytest.fixture(scope="module")
def policy06():
    return lerobot_io.load_lerobot(TINY06 / "pretrained_model")


def test_golden_uint8_images_are_lerobots_float_inputs(golden06):
    # LeRobot was fed x/255 in CHW; our observations are the same frames as uint8 HWC.
    top = golden06["inputs.observation.images.top.uint8_hwc"].astype(np.float32) / 255.0
    np.testing.assert_allclose(top.transpose(0, 3, 1, 2), golden06["inputs.observation.images.top"], atol=1e-7)


def test_config_and_stats_from_lerobot06(loaded06):
    config, variables, stats = loaded06
    params, constants = variables["params"], variables["constants"]
    assert config.dim_model == 64 and config.n_heads == 4 and config.chunk_size == 10
    assert config.image_keys == ("observation.images.top", "observation.images.wrist")
    assert config.image_shapes == ((48, 64), (32, 48))
    assert config.pretrained_backbone_weights is None
    # ImageNet statistics for the cameras (use_imagenet_stats), dataset statistics for state and action.
    np.testing.assert_allclose(stats["observation.images.top"]["std"].reshape(3), [0.229, 0.224, 0.225])
    assert stats["observation.state"]["mean"].shape == (6,)
    assert params["encoder"]["layers_0"]["self_attn"]["query"]["kernel"].shape == (64, 4, 16)
    # The VAE table in the checkpoint is the one jaxact computes.
    np.testing.assert_allclose(constants["vae_encoder_pos_enc"], act.sine_table_1d(12, 64), atol=1e-7)


def test_predict_chunk_matches_lerobot06(policy06, golden06):
    assert isinstance(policy06, Policy) and policy06.execution == Execution(n_action_steps=10)
    with jax.default_matmul_precision("highest"):
        chunk = policy06.predict_chunk(raw_observation(golden06))
    assert chunk.shape == (2, 10, 6)
    assert rel_error(chunk, golden06["eval.action_chunk"]) <= RTOL
    obs = raw_observation(golden06)
    with jax.default_matmul_precision("highest"):
        policy06.reset()
        first = policy06.select_action(obs)
    assert rel_error(first, golden06["eval.select_action_first"]) <= RTOL


def _loss_fn(config, train=True, l1_reduction=None):
    """act.loss jitted for one config (config and mode static; the rest are explicit pytrees)."""
    return jax.jit(lambda variables, batch, noise: act.loss(
        variables, batch, jax.random.key(0), train, config=config, l1_reduction=l1_reduction, latent_noise=noise))


def test_training_and_validation_loss_match_lerobot06(loaded06, golden06):
    config, variables, stats = loaded06
    batch = dict(raw_observation(golden06), action=golden06["inputs.action"],
                 action_is_pad=golden06["inputs.action_is_pad"])
    assert batch["action_is_pad"].any(), "the golden batch must contain padding to test the L1 reduction"
    no_dropout = dataclasses.replace(config, dropout=0.0)  # the golden's train pass ran with dropout disabled
    with jax.default_matmul_precision("highest"):
        loss, metrics = _loss_fn(no_dropout)(variables, batch, golden06["train.epsilon"])
        eval_loss, eval_metrics = _loss_fn(config, train=False)(variables, batch, None)
    assert rel_error(metrics["l1_loss"], golden06["train.l1_loss"]) <= RTOL
    assert rel_error(metrics["kld_loss"], golden06["train.kld_loss"]) <= RTOL
    assert rel_error(loss, golden06["train.loss"]) <= RTOL
    assert rel_error(eval_loss, golden06["eval_loss.loss"]) <= RTOL
    assert set(eval_metrics) == {"l1_loss", "loss", "mae"}  # eval: z = 0, no KL term


def test_legacy_lerobot03_layout(golden03, golden06):
    config, variables, stats = lerobot_io.read_lerobot(TINY03 / "pretrained_model")
    assert not (TINY03 / "pretrained_model" / lerobot_io.PREPROCESSOR_FILE).exists()
    np.testing.assert_allclose(stats["observation.images.wrist"]["mean"].reshape(3), [0.485, 0.456, 0.406],
                               rtol=1e-6)
    policy = registry.build_policy("act", config, variables, stats)
    with jax.default_matmul_precision("highest"):
        chunk = policy.predict_chunk(raw_observation(golden03))
        batch = dict(raw_observation(golden03), action=golden03["inputs.action"],
                     action_is_pad=golden03["inputs.action_is_pad"])
        # lerobot 0.3.3 averages L1 over all elements, padded ones included.
        loss, metrics = _loss_fn(dataclasses.replace(config, dropout=0.0), l1_reduction="mean")(
            variables, batch, golden03["train.epsilon"])
    assert rel_error(chunk, golden03["eval.action_chunk"]) <= RTOL
    assert rel_error(metrics["l1_loss"], golden03["train.l1_loss"]) <= RTOL
    assert rel_error(loss, golden03["train.loss"]) <= RTOL
    # The two reductions differ exactly by the valid fraction.
    valid_fraction = 1.0 - golden03["inputs.action_is_pad"].mean()
    np.testing.assert_allclose(golden03["train.l1_loss"], golden06["train.l1_loss"] * valid_fraction, rtol=1e-5)


def test_save_lerobot_round_trip_is_exact(policy06, tmp_path):
    out = lerobot_io.save_lerobot(policy06, tmp_path / "pretrained_model")
    original = read_safetensors(TINY06 / "pretrained_model" / "model.safetensors")
    written = read_safetensors(out / "model.safetensors")
    assert sorted(written) == sorted(k for k in original if not k.endswith("num_batches_tracked"))
    for key, value in original.items():
        np.testing.assert_array_equal(written[key], value, err_msg=key)
    want_config = json.loads((TINY06 / "pretrained_model" / "config.json").read_text())
    assert json.loads((out / "config.json").read_text()) == want_config
    for name in (lerobot_io.NORMALIZER_STATE_FILE, lerobot_io.UNNORMALIZER_STATE_FILE):
        want = read_safetensors(TINY06 / "pretrained_model" / lerobot_io.NORMALIZER_STATE_FILE)
        got = read_safetensors(out / name)
        for key in ("observation.state.mean", "observation.images.top.std", "action.std", "action.q99"):
            np.testing.assert_array_equal(got[key], want[key], err_msg=f"{name}: {key}")
    for name in (lerobot_io.PREPROCESSOR_FILE, lerobot_io.POSTPROCESSOR_FILE):
        assert json.loads((out / name).read_text()) == json.loads((TINY06 / "pretrained_model" / name).read_text())
    # What was written loads back to the same variables.
    config, variables, stats = lerobot_io.read_lerobot(out)
    # LeRobot's config.json has no jaxact kernel choices; the policy resolved its "auto" ones for this device.
    assert dataclasses.replace(config, kernels=policy06.model_config.kernels) == policy06.model_config
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(variables), jax.device_get(policy06.params))
    with pytest.raises(lerobot_io.LeRobotCheckpointError, match="refusing to overwrite"):
        lerobot_io.save_lerobot(policy06, out)


def test_default_config_json_round_trips():
    data = json.loads((FIXTURES / "lerobot06_default_config" / "config.json").read_text())
    config = lerobot_io.config_from_lerobot(FIXTURES / "lerobot06_default_config")
    assert config == act.ACTConfig()
    written = lerobot_io.config_to_lerobot(config)
    assert list(written) == list(data)
    assert {k: v for k, v in written.items() if k != "push_to_hub"} == {k: v for k, v in data.items()
                                                                        if k != "push_to_hub"}
    assert written["push_to_hub"] is False  # jaxact never asks LeRobot to push


def _copy_checkpoint(tmp_path) -> Path:
    folder = tmp_path / "ckpt"
    shutil.copytree(TINY06 / "pretrained_model", folder)
    return folder


def test_bad_checkpoints_raise_clear_errors(tmp_path):
    folder = _copy_checkpoint(tmp_path)
    tensors = read_safetensors(folder / "model.safetensors")
    del tensors["model.decoder.layers.0.multihead_attn.in_proj_bias"]
    write_safetensors(folder / "model.safetensors", tensors)
    with pytest.raises(lerobot_io.LeRobotCheckpointError, match=r"missing.*multihead_attn\.in_proj_bias"):
        lerobot_io.read_lerobot(folder)

    folder = _copy_checkpoint(tmp_path / "b")
    tensors = read_safetensors(folder / "model.safetensors")
    tensors["model.action_head.weight"] = np.zeros((7, 64), np.float32)
    write_safetensors(folder / "model.safetensors", tensors)
    with pytest.raises(lerobot_io.LeRobotCheckpointError, match=r"action_head.*shape"):
        lerobot_io.read_lerobot(folder)

    folder = _copy_checkpoint(tmp_path / "c")
    config = json.loads((folder / "config.json").read_text())
    config["type"] = "diffusion"
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(act.ACTConfigError, match=r"config\.json: field 'type' is 'diffusion'"):
        lerobot_io.read_lerobot(folder)

    config.update(type="act", dim_modle=64)
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(act.ACTConfigError, match="dim_modle"):
        lerobot_io.read_lerobot(folder)

    folder = _copy_checkpoint(tmp_path / "d")
    for name in (lerobot_io.PREPROCESSOR_FILE, lerobot_io.POSTPROCESSOR_FILE):
        (folder / name).unlink()
    with pytest.raises(lerobot_io.LeRobotCheckpointError, match="cannot tell how the policy normalises"):
        lerobot_io.read_lerobot(folder)

    with pytest.raises(lerobot_io.LeRobotCheckpointError, match="not a folder"):
        lerobot_io.load_lerobot(tmp_path / "nowhere")


def test_legacy_buffers_left_at_inf_are_refused(tmp_path):
    folder = tmp_path / "legacy"
    shutil.copytree(TINY03 / "pretrained_model", folder)
    tensors = read_safetensors(folder / "model.safetensors")
    key = "normalize_inputs.buffer_observation_state.std"
    assert key in tensors
    tensors[key] = np.full_like(tensors[key], np.inf)
    write_safetensors(folder / "model.safetensors", tensors)
    with pytest.raises(lerobot_io.LeRobotCheckpointError, match="buffer_observation_state.*infinite"):
        lerobot_io.read_lerobot(folder)


def _random_variables(config, seed=0):
    """Random arrays with the shapes of act.init(config) (no model run)."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(lambda key: act.init(key, config), jax.random.key(0))
    return jax.tree.map(lambda s: rng.standard_normal(s.shape).astype(np.float32), shapes)


@pytest.mark.parametrize("config", [
    act.ACTConfig(),
    act.ACTConfig(pre_norm=True, env_state_dim=3, n_decoder_layers=2, image_keys=("observation.images.top",),
                  image_shapes=((96, 96),)),
    act.ACTConfig(use_vae=False, dim_model=64, n_heads=4),
], ids=["default", "pre_norm_env_state", "no_vae"])
def test_state_dict_mapping_is_a_bijection(config):
    variables = _random_variables(config)
    params, constants = variables["params"], variables["constants"]
    tensors = lerobot_io.flax_to_torch_state_dict(variables, config)
    if config == act.ACTConfig():
        assert len(tensors) == 234  # LeRobot's state_dict for the default config
        assert tensors["model.vae_encoder_pos_enc"].shape == (1, 102, 512)
        assert tensors["model.encoder.layers.3.self_attn.in_proj_weight"].shape == (1536, 512)
        assert tensors["model.encoder_img_feat_input_proj.weight"].shape == (512, 512, 1, 1)
        assert sum(1 for k in tensors if k.startswith("model.backbone.")) == 100
    if config.pre_norm:
        assert "model.encoder.norm.weight" in tensors and "model.vae_encoder.norm.bias" in tensors
        assert "model.encoder_env_state_input_proj.weight" in tensors
    if not config.use_vae:
        assert not any(k.startswith("model.vae_encoder") for k in tensors)
    back = lerobot_io.torch_state_dict_to_flax(tensors, config)
    jax.tree.map(np.testing.assert_array_equal, back, variables)
    # q/k/v are the row blocks of in_proj_weight, in that order, transposed and split into heads.
    attn = params["encoder"]["layers_0"]["self_attn"]
    packed = tensors["model.encoder.layers.0.self_attn.in_proj_weight"]
    d, heads = config.dim_model, config.n_heads
    np.testing.assert_array_equal(packed[d:2 * d].T.reshape(d, heads, d // heads), attn["key"]["kernel"])
