"""Checkpoints: exact resume after a real kill, keep latest + best, refusals that leave the user's files alone, and
corrupt steps (a fault injected into every file of a real checkpoint) named and skipped, never deleted."""

import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxact.models.checkpoint import FILES_MANIFEST, Checkpointer, CheckpointError, CorruptCheckpointError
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


# ------------------------------------------------------------------------------------ corrupt checkpoints
FAULTS = ("delete", "truncate", "garbage")


def small_state():
    """A TrainState with an array past OCDBT's 1024-byte inline limit, so that it has a data file of its own."""
    config = setup_namespace()["CONFIG"]
    variables = {"params": {"w": jnp.arange(1024.0).reshape(32, 32) / 7.0, "b": jnp.ones(3)},
                 "constants": {"bias": jnp.full((2,), 0.5)}}
    return create_train_state(variables, make_optimizer(config), 0)


def save_two_steps(directory):
    state = small_state()
    checkpointer = Checkpointer(directory, keep=2)
    for step in (1, 2):
        checkpointer.save(step, state.replace(step=jnp.int32(step)), loader_state={"position": step},
                          metrics={"val_mae": 1.0 + step}, meta={"model_type": "test"})
    checkpointer.close()
    return state


@pytest.fixture(scope="module")
def two_step_checkpoints(tmp_path_factory):
    """{"sealed": folder with jaxact_files.json in each step, "unsealed": the same without (a run cut off right
    after orbax finished a step, or one written before the file lists)}, and the saved state."""
    sealed = tmp_path_factory.mktemp("sealed") / "checkpoints"
    state = save_two_steps(sealed)
    unsealed = sealed.parent.parent / "unsealed_checkpoints"
    shutil.copytree(sealed, unsealed)
    for manifest in unsealed.glob(f"*/{FILES_MANIFEST}"):
        manifest.unlink()
    return {"sealed": sealed, "unsealed": unsealed}, state


def step_files(directory, step=2):
    return sorted(p.relative_to(directory / str(step)).as_posix() for p in (directory / str(step)).rglob("*")
                  if p.is_file())


def inject(path: Path, fault: str) -> None:
    raw = path.read_bytes()
    if fault == "delete":
        path.unlink()
    elif fault == "truncate":
        path.write_bytes(raw[: len(raw) // 2])
    else:
        path.write_bytes(bytes(np.random.default_rng(len(raw)).integers(0, 256, len(raw), np.uint8)))


def assert_same_state(got, want):
    for name in ("params", "constants", "opt_state", "step", "rng"):
        jax.tree_util.tree_map(np.testing.assert_array_equal, jax.device_get(getattr(want, name)),
                               jax.device_get(getattr(got, name)))


def resume_and_record(directory, state):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        checkpointer = Checkpointer(directory, keep=2)
        restored, loader_state, _ = checkpointer.resume(state)
    checkpointer.close()
    return restored, loader_state, [str(w.message) for w in caught if "corrupt" in str(w.message)]


def sealed_fault(relative: str, fault: str) -> str | None:
    """What resume must say about step 2 of a sealed folder after ``fault`` hit ``relative``."""
    if relative == FILES_MANIFEST:
        return None if fault == "delete" else "jaxact_files.json (the sizes and SHA-256 of the step's files) is unreadable"
    if relative == "metrics/metrics" and fault != "delete":
        return "metrics/metrics is not valid JSON"  # orbax reads it to list the folder: set aside on opening
    return f"{relative} is " + {"delete": "missing", "truncate": "truncated", "garbage": "damaged"}[fault]


@pytest.mark.parametrize("fault", FAULTS)
def test_a_fault_in_any_file_of_the_newest_step_is_named_and_resume_takes_the_previous(two_step_checkpoints,
                                                                                        tmp_path, fault):
    folders, state = two_step_checkpoints
    files = step_files(folders["sealed"])
    assert FILES_MANIFEST in files and any(f.startswith("state/ocdbt.process_0/d/") for f in files)
    for relative in files:
        directory = tmp_path / relative.replace("/", "_") / "checkpoints"
        shutil.copytree(folders["sealed"], directory)
        inject(directory / "2" / relative, fault)
        before = {p.relative_to(directory / "2"): p.read_bytes() for p in (directory / "2").rglob("*") if p.is_file()}
        restored, loader_state, messages = resume_and_record(directory, state)
        expected = sealed_fault(relative, fault)
        if expected is None:  # no file list to check against: orbax's own checks pass, and the state is exact
            assert int(restored.step) == 2 and not messages, relative
            continue
        assert int(restored.step) == 1 and loader_state == {"position": 1}, relative
        assert_same_state(restored, state.replace(step=jnp.int32(1)))
        assert len(messages) == 1 and f"checkpoints/2: checkpoint step 2 is corrupt: {expected}" in messages[0], \
            (relative, messages)
        # Nothing lost: step 2 is set aside as it was found; step 1 is untouched.
        aside = directory / "2.corrupt"
        assert {p.relative_to(aside): p.read_bytes() for p in aside.rglob("*") if p.is_file()} == before, relative
        assert sorted(p.name for p in directory.iterdir()) == ["1", "2.corrupt"], relative


@pytest.mark.parametrize("fault", FAULTS)
def test_without_file_lists_a_fault_is_named_or_harmless(two_step_checkpoints, tmp_path, fault):
    folders, state = two_step_checkpoints
    for relative in step_files(folders["unsealed"]):
        directory = tmp_path / relative.replace("/", "_") / "checkpoints"
        shutil.copytree(folders["unsealed"], directory)
        inject(directory / "2" / relative, fault)
        restored, loader_state, messages = resume_and_record(directory, state)
        if int(restored.step) == 2:  # a file orbax does not read to restore: the state is still exact
            assert not messages and loader_state == {"position": 2}, relative
            assert_same_state(restored, state.replace(step=jnp.int32(2)))
            continue
        assert int(restored.step) == 1, relative
        assert_same_state(restored, state.replace(step=jnp.int32(1)))
        assert len(messages) == 1 and "checkpoints/2: checkpoint step 2 is corrupt: " in messages[0], relative
        message = messages[0]
        assert "\n" not in message and len(message) < 800 and "tensorstore_spec" not in message \
            and "TensorStore(" not in message, (relative, message)
        assert re.search(r"(missing|truncated|damaged|unreadable|not valid JSON)", message), (relative, message)
        assert (directory / "2.corrupt").is_dir()


@pytest.mark.parametrize("sealed", [True, False], ids=["sealed", "unsealed"])
def test_restore_names_the_step_and_the_fault(two_step_checkpoints, tmp_path, sealed):
    folders, state = two_step_checkpoints
    source = folders["sealed" if sealed else "unsealed"]
    array_file = max((p for p in (source / "2" / "state" / "ocdbt.process_0" / "d").iterdir()),
                     key=lambda p: p.stat().st_size).relative_to(source / "2").as_posix()
    cases = {
        "state/_METADATA": ("delete", r"state/_METADATA is missing"),  # not "does not match this model"
        array_file: ("truncate", rf"{array_file} is truncated \(\d+ of \d+ bytes\)" if sealed
                     else r"state \(array params\.w\) is truncated \(OUT_OF_RANGE: "),
        "loader/metadata": ("garbage", r"loader/metadata is (damaged|truncated or damaged: not valid JSON)"),
    }
    for relative, (fault, message) in cases.items():
        directory = tmp_path / relative.replace("/", "_")
        shutil.copytree(source, directory)
        inject(directory / "2" / relative, fault)
        checkpointer = Checkpointer(directory)
        with pytest.raises(CorruptCheckpointError, match=r"/2: checkpoint step 2 is corrupt: " + message) as info:
            checkpointer.restore(state)
        assert info.value.step == 2 and len(str(info.value)) < 800
        assert checkpointer.all_steps() == [1, 2]  # restore changes nothing
        restored, _, _ = checkpointer.restore(state, step=1)
        assert int(restored.step) == 1


def test_nan_weights_are_reported_and_skipped(tmp_path):
    state = small_state()
    checkpointer = Checkpointer(tmp_path, keep=3)
    checkpointer.save(1, state.replace(step=jnp.int32(1)))
    bad = state.params["w"].at[0, :3].set(jnp.nan)
    checkpointer.save(2, state.replace(step=jnp.int32(2), params={**state.params, "w": bad}))
    checkpointer.wait()
    with pytest.raises(CorruptCheckpointError, match=r"step 2 is corrupt: the saved state holds NaN values in "
                                                     r"params/w \(3 of 1024 values\)"):
        checkpointer.restore(state, step=2)
    with pytest.warns(UserWarning, match=r"step 2 is corrupt: the saved state holds NaN.*resuming from step 1"):
        restored, _, _ = checkpointer.resume(state)
    assert int(restored.step) == 1 and (tmp_path / "2.corrupt").is_dir()


def test_no_intact_step_is_an_error_listing_each_and_moves_nothing(two_step_checkpoints, tmp_path):
    folders, state = two_step_checkpoints
    directory = tmp_path / "checkpoints"
    shutil.copytree(folders["sealed"], directory)
    inject(directory / "1" / "state" / "_METADATA", "delete")
    inject(directory / "2" / "loader" / "metadata", "truncate")
    with pytest.raises(CheckpointError, match=r"no intact checkpoint to resume from: .*step 2 is corrupt: "
                                              r"loader/metadata is truncated.*step 1 is corrupt: state/_METADATA"):
        Checkpointer(directory).resume(state)
    assert sorted(p.name for p in directory.iterdir() if p.is_dir()) == ["1", "2"]


def test_every_kept_step_carries_a_file_list_that_verifies(tmp_path):
    state = small_state()
    checkpointer = Checkpointer(tmp_path, keep=2)
    for step in range(1, 6):
        checkpointer.save(step, state.replace(step=jnp.int32(step)), metrics={"val_mae": 10.0 - step})
    checkpointer.close()
    reopened = Checkpointer(tmp_path, keep=2)
    assert reopened.all_steps() == [4, 5]
    for step in reopened.all_steps():
        listed = json.loads((tmp_path / str(step) / FILES_MANIFEST).read_text())["files"]
        assert sorted(listed) == [f for f in step_files(tmp_path, step) if f != FILES_MANIFEST]
        assert reopened.verify(step) is True


def _copy_run(run_dir, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    return copy


def test_fit_resumes_past_a_corrupt_newest_step_and_ends_where_the_straight_run_did(straight_run, tmp_path):
    namespace, run_dir, straight = straight_run
    run = _copy_run(run_dir, tmp_path)
    steps = Checkpointer(run / "checkpoints").all_steps()
    assert steps[-2:] == [6, 8]
    array_file = max((run / "checkpoints" / "8" / "state").rglob("ocdbt.process_0/d/*"), key=lambda p: p.stat().st_size)
    inject(array_file, "truncate")
    with pytest.warns(UserWarning, match=r"checkpoints/8: checkpoint step 8 is corrupt: state/ocdbt\.process_0/d/\w+ is "
                                         r"truncated .*resuming from step 6, the newest intact checkpoint"):
        resumed = namespace["run"](run, resume=True)
    assert resumed.step == 8
    assert_same_state(resumed.state, straight.state)  # steps 7 and 8 trained again, exactly
    assert (run / "checkpoints" / "8.corrupt" / array_file.relative_to(run / "checkpoints" / "8")).exists()
    assert 8 in Checkpointer(run / "checkpoints").all_steps()  # the new step 8, saved beside the old one set aside


def test_resume_step_n_restores_that_step_and_sets_newer_ones_aside(two_step_checkpoints, tmp_path):
    folders, state = two_step_checkpoints
    directory = tmp_path / "checkpoints"
    shutil.copytree(folders["sealed"], directory)
    checkpointer = Checkpointer(directory, keep=2)
    with pytest.warns(UserWarning, match=r"resuming .*checkpoints/1 as asked: the newer steps \[2\] were moved to "
                                         r".*2\.superseded"):
        restored, loader_state, _ = checkpointer.resume(state, step=1)
    assert int(restored.step) == 1 and loader_state == {"position": 1}
    assert checkpointer.all_steps() == [1] and checkpointer.verify(1)
    aside, original = directory / "2.superseded", folders["sealed"] / "2"  # set aside whole, byte for byte
    assert {p.relative_to(aside): p.read_bytes() for p in aside.rglob("*") if p.is_file()} == \
        {p.relative_to(original): p.read_bytes() for p in original.rglob("*") if p.is_file()}
    checkpointer.save(2, state.replace(step=jnp.int32(2)))  # the resumed run writes its own step 2
    checkpointer.close()
    assert Checkpointer(directory).all_steps() == [1, 2]


def test_fit_takes_resume_step_n(straight_run, tmp_path):
    namespace, run_dir, straight = straight_run
    run = _copy_run(run_dir, tmp_path)
    resumed = namespace["run"](run, resume=8)  # the last step: nothing left to train
    assert resumed.step == 8
    assert_same_state(resumed.state, straight.state)
    with pytest.raises(CheckpointError, match=r"has no step 5; it has steps \[.*6, 8\]"):
        namespace["run"](run, resume=5)
    with pytest.raises(TrainConfigError, match=r"resume=3: .* holds no checkpoint"):
        namespace["run"](tmp_path / "empty", resume=3)


def test_resume_step_flags_reach_fit():
    from jaxact.cli import build_parser
    from jaxact.models.train import resume_from_args

    args = build_parser().parse_args(["train", "data", "run", "--resume-step", "40"])
    assert args.resume_step == 40
    for name in ("train_act", "train_bc"):
        spec = importlib.util.spec_from_file_location(name, REPO_ROOT / "examples" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        assert resume_from_args(module.parse_args(["data", "--run-dir", "r", "--resume-step", "40"])) == 40
        assert resume_from_args(module.parse_args(["data", "--run-dir", "r", "--resume"])) is True
