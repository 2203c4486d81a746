"""Kernels chosen by config: ``"auto"`` resolved once outside jit from the backend, the mesh and the dtype; the
resolved choice saved with a run and its policy; traced code reading only the choice and static shape rules."""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxact.models import act, bc, pipeline, registry
from jaxact.models.kernels import KernelConfig, KernelConfigError, attention_kernel, dropout_attention_kernel, resolve
from jaxact.models.kernels.config import cudnn_attention_runs, pallas_attention_matches
from jaxact.models.train import TrainConfig

DATASET = Path(__file__).parents[1] / "fixtures" / "datasets" / "lerobot06_v30_av1"
TINY = dict(dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1, n_vae_encoder_layers=1, latent_dim=8,
            chunk_size=4)


def test_auto_resolves_from_the_backend_the_mesh_and_the_dtype():
    auto = KernelConfig()
    on_one_gpu, reasons = resolve(auto, compute_dtype="bfloat16", platform="gpu", probe=False)
    assert (on_one_gpu.attention, on_one_gpu.dropout_attention) == ("cudnn", "pallas") and on_one_gpu.resolved
    assert set(reasons) == {"attention", "dropout_attention"}
    # A step sharded over several devices: XLA cannot split the Pallas custom calls.
    two = jax.local_devices()[:2]
    on_two_gpus, reasons = resolve(auto, compute_dtype="bfloat16", devices=two, platform="gpu", probe=False)
    assert (on_two_gpus.attention, on_two_gpus.dropout_attention) == ("cudnn", "xla")
    assert "2 devices" in reasons["dropout_attention"]
    # float32 (LeRobot's parity mode) and CPUs run the XLA formulations.
    for dtype, platform in (("float32", "gpu"), ("bfloat16", "cpu")):
        kernels, _ = resolve(auto, compute_dtype=dtype, platform=platform, probe=False)
        assert (kernels.attention, kernels.dropout_attention) == ("xla", "xla")
    # The other choices have no "auto" and pass through.
    chosen = KernelConfig(dropout="flax", stem_conv="direct", stem_pool="separate")
    assert dataclasses.replace(resolve(chosen, compute_dtype="float32")[0], attention="auto",
                               dropout_attention="auto") == chosen


def test_an_explicit_choice_this_machine_cannot_run_is_refused_or_falls_back_when_loading():
    with pytest.raises(KernelConfigError, match="attention='cudnn' cannot run here: the backend is cpu"):
        resolve(KernelConfig(attention="cudnn"), compute_dtype="bfloat16")
    with pytest.raises(KernelConfigError, match="over 2 devices"):
        resolve(KernelConfig(dropout_attention="pallas"), compute_dtype="bfloat16", devices=jax.local_devices()[:2],
                platform="gpu", probe=False)
    with pytest.warns(UserWarning, match="running 'xla' instead"):
        kernels, reasons = resolve(KernelConfig(attention="cudnn", dropout_attention="pallas"),
                                   compute_dtype="bfloat16", strict=False)
    assert (kernels.attention, kernels.dropout_attention) == ("xla", "xla") and "saved 'cudnn'" in reasons["attention"]


def test_bad_choices_name_the_field():
    with pytest.raises(KernelConfigError, match=r"KernelConfig.attention='flash': expected one of"):
        KernelConfig(attention="flash")
    with pytest.raises(KernelConfigError, match="cudnn_min_batch"):
        KernelConfig(cudnn_min_batch=0)
    with pytest.raises(KernelConfigError, match=r"ACTConfig.kernels: unknown field\(s\) \['stem'\]"):
        act.ACTConfig(kernels={"stem": "direct"})
    assert act.ACTConfig(kernels={"stem_conv": "direct"}).kernels == KernelConfig(stem_conv="direct")


def test_traced_code_reads_the_resolved_choice_and_static_shape_rules_only():
    encoder = jnp.zeros((2, 256, 2, 16), jnp.bfloat16)
    decoder = jnp.zeros((2, 100, 2, 16), jnp.bfloat16)
    fused = KernelConfig(attention="cudnn", dropout_attention="pallas")
    assert dropout_attention_kernel(fused, encoder, encoder) == "pallas"
    # Shorter query sequences (the decoder's, the VAE encoder's ~100) keep the XLA path, measured faster there.
    assert dropout_attention_kernel(fused, decoder, encoder) == "xla"
    assert dropout_attention_kernel(dataclasses.replace(fused, pallas_min_queries=64), decoder, encoder) == "pallas"
    # cuDNN from batch 2 (a robot's batch-1 predict_chunk keeps the XLA path), 16-bit only.
    one, many = jnp.zeros((1, 12, 2, 8), jnp.bfloat16), jnp.zeros((2, 12, 2, 8), jnp.bfloat16)
    assert attention_kernel(fused, one, one) == "xla" and attention_kernel(fused, many, many) == "cudnn"
    assert attention_kernel(dataclasses.replace(fused, cudnn_min_batch=1), one, one) == "cudnn"
    assert attention_kernel(fused, many.astype(jnp.float32), many) == "xla"
    # An "auto" that reaches traced code unresolved runs the XLA formulation.
    assert attention_kernel(KernelConfig(), many, many) == dropout_attention_kernel(KernelConfig(), encoder,
                                                                                   encoder) == "xla"


def test_probes_compile_outside_jit_and_report_a_refusal():
    assert cudnn_attention_runs("float32", (2, 5, 2, 8), (2, 7, 2, 8), True, "xla") == (True, "runs")
    ok, detail = cudnn_attention_runs("float32", (2, 5, 2, 8), (2, 7, 2, 8), True, "no-such-implementation")
    assert not ok and detail
    # The Pallas probe (interpreted here) compiles both paths on random inputs and compares them.
    assert pallas_attention_matches("bfloat16", (2, 24, 2, 16), (2, 20, 2, 16), True, 0.1, interpret=True) == (
        True, "matches")
    ok, detail = pallas_attention_matches("bfloat16", (2, 24, 2, 12), (2, 20, 2, 16), False, 0.1, interpret=True)
    assert not ok and detail != "matches"  # q and k of different head dims: refused, never an exception


def test_dropout_choice_changes_only_the_training_draws():
    config = act.ACTConfig(state_dim=6, action_dim=6, image_keys=(), image_shapes=(), env_state_dim=2,
                           **TINY, n_action_steps=4)
    rng = np.random.default_rng(0)
    stats = {"observation.state": {"mean": np.zeros(6), "std": np.ones(6)},
             "action": {"mean": np.zeros(6), "std": np.ones(6)}}
    from jaxact.models.normalize import with_norm_stats

    variables = with_norm_stats(act.init(jax.random.key(0), config), stats)
    batch = {"observation.state": rng.normal(size=(2, 6)).astype(np.float32),
             "observation.environment_state": rng.normal(size=(2, 2)).astype(np.float32),
             "action": rng.normal(size=(2, 4, 6)).astype(np.float32)}
    losses = {}
    for dropout in ("hashed", "flax"):
        cfg = dataclasses.replace(config, kernels=KernelConfig(dropout=dropout))
        train = jax.jit(lambda r, cfg=cfg: act.loss(variables, batch, r, config=cfg)[0])
        losses[dropout] = [float(train(jax.random.key(i))) for i in (0, 0, 1)]
        losses[dropout + "_eval"] = float(act.loss(variables, batch, jax.random.key(0), False, config=cfg)[0])
    for dropout in ("hashed", "flax"):
        a, a2, b = losses[dropout]
        assert a == a2 and a != b  # seedable, and the seed matters
    assert losses["hashed"][0] != losses["flax"][0]  # another draw than flax's
    np.testing.assert_allclose(losses["hashed_eval"], losses["flax_eval"], rtol=1e-6)


def test_a_run_saves_its_resolved_kernels_and_reloads_with_them(tmp_path):
    overrides = dict(TINY, kernels={"stem_conv": "direct"})
    train_config = TrainConfig.act_study(steps=1, batch_size=2, log_every=1, save_every=1)
    trained = pipeline.train_policy(DATASET, tmp_path, model_type="act", model_overrides=overrides,
                                    train_config=train_config, split=(3, 0, 0), image_size=(32, 32), progress=False)
    saved = json.loads((tmp_path / "config.json").read_text())["model_config"]["kernels"]
    assert saved["attention"] == saved["dropout_attention"] == "xla"  # resolved on this CPU, then saved
    assert saved["stem_conv"] == "direct" and trained.summary()["kernels"] == saved
    policy_json = json.loads((tmp_path / "policy" / "policy.json").read_text())
    assert policy_json["model_config"]["kernels"] == saved
    assert pipeline.load_policy(tmp_path).model_config.kernels == KernelConfig(**saved)
    # A policy folder written before configs had kernels loads with the defaults, resolved here.
    legacy = tmp_path / "legacy"
    import shutil

    shutil.copytree(tmp_path / "policy", legacy)
    meta = json.loads((legacy / "policy.json").read_text())
    del meta["model_config"]["kernels"]
    (legacy / "policy.json").write_text(json.dumps(meta))
    assert pipeline.load_policy(legacy).model_config.kernels == KernelConfig(attention="xla",
                                                                             dropout_attention="xla")


def _stem_kernel_shapes(config) -> set:
    """The conv kernel shapes with 64 output channels and a 3- or 16-channel input in BC's traced chunk: the stem."""
    from jaxact.models.normalize import with_norm_stats

    stats = {"observation.state": {"mean": np.zeros(6), "std": np.ones(6)},
             "action": {"mean": np.zeros(6), "std": np.ones(6)}}
    variables = with_norm_stats(jax.eval_shape(lambda key: bc.init(key, config), jax.random.key(0)), stats)
    obs = {"observation.state": jnp.zeros((1, 6)), **{k: jnp.zeros((1, 32, 32, 3)) for k in config.image_keys}}
    jaxpr = jax.make_jaxpr(lambda v, o: bc.chunk(v, o, config=config))(variables, obs)
    return {tuple(e.invars[1].aval.shape) for e in jaxpr.jaxpr.eqns if e.primitive.name == "conv_general_dilated"
            and e.invars[1].aval.shape[-1] == 64 and e.invars[1].aval.shape[-2] in (3, 16)}


def test_model_configs_hand_their_kernels_to_the_resnet_stem():
    config = bc.BCConfig.tiny(backbone="resnet18")
    assert _stem_kernel_shapes(config) == {(4, 4, 16, 64)}  # the space-to-depth stem (default)
    direct = dataclasses.replace(config, kernels=KernelConfig(stem_conv="direct"))
    assert _stem_kernel_shapes(direct) == {(7, 7, 3, 64)}
    assert bc.resolve_kernels(direct) is direct  # BC's kernels have no "auto" choice
