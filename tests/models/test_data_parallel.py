"""Data-parallel training through ``fit``: ACT and BC on all local devices (2 forced host CPU devices,
tests/conftest.py) give the single-device run's losses and parameters; batches are split, never silently
replicated; the host batch becomes a global array through the same code a multi-process job runs."""

import functools

import jax
import numpy as np
import pytest

from jaxact.features import CAMERA_TOP, CAMERA_WRIST
from jaxact.models import act, bc
from jaxact.models.bc import BCConfig
from jaxact.models.normalize import with_norm_stats
from jaxact.models.train import (
    DATA_AXIS,
    TrainConfig,
    TrainConfigError,
    fit,
    make_mesh,
    make_optimizer,
    make_train_step,
    read_metrics,
)
from jaxact.testing import BatchSpec, FakeLoader

BC_TINY = BCConfig.tiny()
BC_SPEC = BatchSpec((CAMERA_TOP, CAMERA_WRIST), image_size=(32, 32), action_horizon=1)
ACT_TINY = act.ACTConfig(state_dim=6, action_dim=6, image_keys=(CAMERA_TOP,), image_shapes=((32, 32),),
                         dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=1, n_decoder_layers=1,
                         n_vae_encoder_layers=1, latent_dim=8, chunk_size=4, n_action_steps=4)
ACT_SPEC = BatchSpec((CAMERA_TOP,), image_size=(32, 32), action_horizon=ACT_TINY.chunk_size)


def _fit_twice(tmp_path, loss_fn, variables, spec, config):
    """fit on the first device only and on both; returns [(final params, train losses)] in that order."""
    runs = []
    for data_parallel in (False, True):
        run_config = config.replace(data_parallel=data_parallel)
        result = fit(run_config, loss_fn, variables, FakeLoader(spec, config.batch_size, seed=0),
                     run_dir=tmp_path / f"dp_{data_parallel}", progress=False)
        leaf = jax.tree_util.tree_leaves(result.state.params)[0]
        assert leaf.sharding.num_devices == (2 if data_parallel else 1)
        losses = [r["loss"] for r in read_metrics(tmp_path / f"dp_{data_parallel}" / "metrics.jsonl")]
        runs.append((jax.device_get(result.state.params), losses))
    return runs


def _zero_gradient(path) -> bool:
    """Attention key biases: softmax ignores a score shift shared by all keys, so their true gradient is 0 and
    what they get is rounding noise (~1e-9), which Adam scales up to steps of ~0.1 x lr: not comparable."""
    names = [str(getattr(entry, "key", entry)) for entry in path]
    return names[-2:] == ["key", "bias"]


def _assert_same_run(runs, rtol, atol):
    """Same losses and params up to float rounding (the gradient sum is split in two partial sums; Adam divides
    small gradients by their own size, so a rounding difference can show at ~1 % of one step, lr = 1e-3)."""
    (single, single_losses), (parallel, parallel_losses) = runs
    assert len(single_losses) == 3
    np.testing.assert_allclose(parallel_losses, single_losses, rtol=rtol)
    compared = 0
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(single)[0], jax.tree_util.tree_leaves(parallel)):
        if not _zero_gradient(path):
            np.testing.assert_allclose(b, a, rtol=rtol, atol=atol, err_msg=jax.tree_util.keystr(path))
            compared += 1
    assert compared >= 0.8 * len(jax.tree_util.tree_leaves(single))


def test_bc_fit_on_two_devices_equals_one_device(tmp_path):
    assert jax.local_device_count() == 2, "tests/conftest.py forces 2 host devices"
    config = TrainConfig.bc_study(batch_size=4, steps=3, log_every=1, save_every=100, lr=1e-3, backbone_lr=1e-3,
                                  early_stopping_patience=None)
    variables = with_norm_stats(bc.init(jax.random.key(0), BC_TINY), bc.dataset_norm_stats(BC_SPEC.norm_stats(), BC_TINY))
    loss_fn = functools.partial(bc.loss, config=BC_TINY)
    _assert_same_run(_fit_twice(tmp_path, loss_fn, variables, BC_SPEC, config), 1e-4, 1e-6)


def test_act_fit_on_two_devices_equals_one_device(tmp_path):
    # ACT trains with dropout and VAE noise: both devices draw them for the global batch as one device does.
    # adam_eps 1e-4: Adam's first steps move every parameter by ~lr * sign(g) however small g is, so elements whose
    # gradient nearly cancels would turn the ~1e-6 relative rounding difference of two partial sums into a full
    # step; a larger eps keeps such updates proportional to g and the comparison tight.
    config = TrainConfig.act_study(batch_size=4, steps=3, log_every=1, save_every=100, lr=1e-3, backbone_lr=1e-3,
                                   adam_eps=1e-4)
    variables = with_norm_stats(act.init(jax.random.key(0), ACT_TINY),
                                act.dataset_norm_stats(ACT_SPEC.norm_stats(), ACT_TINY))
    loss_fn = functools.partial(act.loss, config=ACT_TINY)
    _assert_same_run(_fit_twice(tmp_path, loss_fn, variables, ACT_SPEC, config), 2e-4, 5e-5)


def _linear_loss(variables, batch, rng, train):
    predicted = batch["observation.state"] @ variables["params"]["w"]
    return jax.numpy.mean((predicted - batch["action"][:, 0]) ** 2), {}


def test_a_batch_that_does_not_split_over_the_devices_is_an_error(tmp_path):
    config = TrainConfig(lr=1e-3, batch_size=3, steps=1)
    with pytest.raises(TrainConfigError, match="batch_size=3 is not divisible by the 2 devices"):
        fit(config, _linear_loss, {"params": {"w": np.zeros((6, 6), np.float32)}}, FakeLoader(BC_SPEC, 3),
            run_dir=tmp_path, progress=False)
    step = make_train_step(_linear_loss, make_optimizer(config))
    with pytest.raises(TrainConfigError, match="3 samples cannot be split evenly over the 2 devices"):
        step.place_batch(BC_SPEC.fake_batch(np.random.default_rng(0), 3))
    # one device takes any size
    single = make_train_step(_linear_loss, make_optimizer(config), mesh=make_mesh(False))
    assert single.place_batch(BC_SPEC.fake_batch(np.random.default_rng(0), 3))["action"].shape[0] == 3


def test_place_batch_builds_one_global_array_from_each_process_rows():
    # The multi-host code path on one process: every process hands the same global batch, each device gets
    # only its rows (jax.make_array_from_callback over the ("data",) mesh of jax.devices()).
    mesh = make_mesh()
    assert mesh.axis_names == (DATA_AXIS,) and list(mesh.devices.flat) == jax.devices()
    step = make_train_step(_linear_loss, make_optimizer(TrainConfig()))
    host = BC_SPEC.fake_batch(np.random.default_rng(0), 6)
    placed = step.place_batch(host)
    assert set(placed) == {k for k in host}  # numeric entries only; all of BatchSpec's are
    state = placed["observation.state"]
    assert state.shape == (6, 6) and state.sharding.spec == jax.sharding.PartitionSpec(DATA_AXIS)
    rows = sorted((shard.index[0].start, shard.device.id, np.asarray(shard.data)) for shard in state.addressable_shards)
    assert [(start, data.shape[0]) for start, _, data in rows] == [(0, 3), (3, 3)]
    for start, _, data in rows:
        np.testing.assert_array_equal(data, host["observation.state"][start:start + 3])
    assert {device for _, device, _ in rows} == {d.id for d in jax.devices()}
    assert step.place_batch(placed)["action"] is placed["action"]  # already global: passed through
