"""Checkpoints: exact resume after a real kill, keep latest + best, and refusals that leave the user's files alone."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxact.models.checkpoint import Checkpointer, CheckpointError
from jaxact.models.train import TrainConfigError, create_train_state, make_optimizer, read_metrics

REPO_ROOT = Path(__file__).resolve().parents[2]

# The same run is built in this process and in the killed subprocess.
SETUP = '''
import jax, jax.numpy as jnp
from jaxact.features import CAMERA_TOP
from jaxact.models.train import BatchSpec, FakeLoader, TrainConfig, fit

SPEC = BatchSpec((CAMERA_TOP,), image_size=(8, 8))
CONFIG = TrainConfig.act_study(batch_size=4, steps=8, save_every=2, eval_every=4, log_every=1,
                               keep_checkpoints=2, lr=1e-2, backbone_lr=1e-3)
MODEL_CONFIG = {"hidden": 5}


def loss_fn(variables, batch, rng, train):
    x = batch["observation.state"] / 50.0
    if train:  # dropout: the resumed run must continue the RNG stream exactly
        x = x * jax.random.bernoulli(rng, 0.8, x.shape) / 0.8
    hidden = jnp.tanh(x @ variables["params"]["backbone"]["w"])
    predicted = hidden @ variables["params"]["head"]["w"] + variables["constants"]["bias"]
    error = predicted - batch["action"][:, 0] / 50.0
    return jnp.mean(error ** 2), {"mae": jnp.mean(jnp.abs(error)) * 50.0}


def make_variables(hidden=5):
    k1, k2 = jax.random.split(jax.random.key(7))
    return {"params": {"backbone": {"w": jax.random.normal(k1, (6, hidden))},
                       "head": {"w": jax.random.normal(k2, (hidden, 6)) * 0.1}},
            "constants": {"bias": jnp.full((6,), 0.2)}}


def run(run_dir, resume=False, on_step=None, hidden=5, model_config=MODEL_CONFIG):
    return fit(CONFIG, loss_fn, make_variables(hidden), FakeLoader(SPEC, 4, seed=3), run_dir=run_dir,
               val_data=FakeLoader(SPEC, 4, seed=4, num_batches=2), model_type="test", model_config=model_config,
               resume=resume, progress=False, on_step=on_step)
'''

KILLED_RUN = SETUP + '''
import os, signal, sys
run(sys.argv[1], on_step=lambda step, state: os.kill(os.getpid(), signal.SIGKILL) if step == 5 else None)
'''


def setup_namespace():
    namespace = {}
    exec(SETUP, namespace)
    return namespace


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory):
    namespace = setup_namespace()
    run_dir = tmp_path_factory.mktemp("straight")
    return namespace, run_dir, namespace["run"](run_dir)


def test_resume_after_a_kill_is_bit_exact(straight_run, tmp_path):
    namespace, _, straight = straight_run
    killed = subprocess.run([sys.executable, "-c", KILLED_RUN, str(tmp_path)], cwd=REPO_ROOT, env=os.environ.copy(),
                            capture_output=True, text=True, timeout=300)
    assert killed.returncode == -9, killed.stderr[-2000:]
    saved_steps = Checkpointer(tmp_path / "checkpoints").all_steps()
    assert saved_steps and max(saved_steps) in (2, 4)  # the kill came at step 5, before the step-6 save

    resumed = namespace["run"](tmp_path, resume=True)
    assert resumed.step == straight.step == 8
    for name in ("params", "constants", "opt_state", "step", "rng"):
        jax.tree_util.tree_map(np.testing.assert_array_equal, jax.device_get(getattr(straight.state, name)),
                               jax.device_get(getattr(resumed.state, name)))
    train_steps = [r["step"] for r in read_metrics(tmp_path / "metrics.jsonl") if r["split"] == "train"]
    assert train_steps == list(range(1, 9))  # entries logged after the last checkpoint were dropped, not doubled
    straight_losses = [r["loss"] for r in read_metrics(straight.run_dir / "metrics.jsonl") if r["split"] == "train"]
    resumed_losses = [r["loss"] for r in read_metrics(tmp_path / "metrics.jsonl") if r["split"] == "train"]
    assert straight_losses == resumed_losses  # same batches in the same order


def test_keeps_the_latest_k_and_the_best(tmp_path):
    state = create_train_state({"params": {"w": jnp.ones(2)}}, make_optimizer(setup_namespace()["CONFIG"]), 0)
    checkpointer = Checkpointer(tmp_path, keep=2)
    for step, val_mae in zip(range(1, 6), [3.0, 1.0, 2.0, 1.0, 5.0]):
        checkpointer.save(step, state.replace(step=jnp.int32(step)), metrics={"val_mae": val_mae},
                          loader_state={"position": step})
    checkpointer.wait()
    assert checkpointer.all_steps() == [2, 4, 5]  # 4 and 5 are the latest, 2 the best (earliest of the ties)
    assert checkpointer.best_step() == 2
    restored, loader_state, _ = checkpointer.restore(state, step=2)
    assert int(restored.step) == 2 and loader_state == {"position": 2}


def test_refuses_to_overwrite_an_existing_run(straight_run):
    namespace, run_dir, _ = straight_run
    before = sorted(p.relative_to(run_dir) for p in run_dir.rglob("*"))
    metrics_before = (run_dir / "metrics.jsonl").read_text()
    with pytest.raises(TrainConfigError, match="already holds checkpoints .*resume=True"):
        namespace["run"](run_dir)
    assert sorted(p.relative_to(run_dir) for p in run_dir.rglob("*")) == before
    assert (run_dir / "metrics.jsonl").read_text() == metrics_before


def test_a_checkpoint_of_another_model_is_a_clear_error(straight_run):
    namespace, run_dir, straight = straight_run
    steps = Checkpointer(run_dir / "checkpoints").all_steps()
    with pytest.raises(CheckpointError, match=r"checkpoints/8: .*params/backbone/w saved \(6, 5\) expected \(6, 3\)"):
        namespace["run"](run_dir, resume=True, hidden=3, model_config={"hidden": 5})
    with pytest.raises(CheckpointError, match=r"saved model_config \{'hidden': 5\} differs"):
        namespace["run"](run_dir, resume=True, model_config={"hidden": 4})
    assert Checkpointer(run_dir / "checkpoints").all_steps() == steps


def test_a_corrupt_checkpoint_is_a_clear_error_and_is_kept(tmp_path):
    state = create_train_state({"params": {"w": jnp.ones(2)}}, make_optimizer(setup_namespace()["CONFIG"]), 0)
    checkpointer = Checkpointer(tmp_path, keep=2)
    checkpointer.save(1, state)
    checkpointer.wait()
    files = [p for p in (tmp_path / "1" / "state").rglob("*") if p.is_file()]
    assert files
    for path in files:
        path.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=r"/1: "):
        Checkpointer(tmp_path).restore(state)
    assert all(path.exists() for path in files)


def test_a_folder_that_is_not_a_checkpoint_folder_is_refused(tmp_path):
    (tmp_path / "100").mkdir()
    (tmp_path / "100" / "my_notes.txt").write_text("keep me")
    with pytest.raises(CheckpointError, match="not a jaxact checkpoint folder"):
        Checkpointer(tmp_path)
    assert (tmp_path / "100" / "my_notes.txt").read_text() == "keep me"
    (tmp_path / "file").write_text("x")
    with pytest.raises(CheckpointError, match="is not a folder"):
        Checkpointer(tmp_path / "file")


def test_run_folder_holds_config_and_norm_stats_json(tmp_path):
    namespace = setup_namespace()
    from jaxact.data.stats import load_norm_stats
    from jaxact.models.train import FakeLoader, fit

    loader = FakeLoader(namespace["SPEC"], 4)
    config = namespace["CONFIG"].replace(steps=2)
    fit(config, namespace["loss_fn"], namespace["make_variables"](), loader, run_dir=tmp_path,
        norm_stats=loader.norm_stats, model_type="test", model_config={"hidden": 5}, progress=False)
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["model_type"] == "test" and saved["train_config"]["steps"] == 2
    stats = load_norm_stats(tmp_path / "norm_stats.json")
    np.testing.assert_array_equal(stats["action"]["std"], loader.norm_stats["action"]["std"])
