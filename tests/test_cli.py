"""The main job and the ``jaxact`` command, end to end on micro sizes.

One module fixture runs the quickstart's pipeline (collect -> train ACT -> evaluate ACT and the expert); the CLI
tests then collect and evaluate the expert with the same sizes, so ``jaxact.sim.evaluate``'s in-process cache of
compiled rollouts serves them (MJX compiles slowly on CPU); ``eval`` of the saved ACT run is checked for what it
hands to ``evaluate``.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import shutil
import sys
from pathlib import Path

import av
import numpy as np
import pytest

import jaxact.data as jd
from jaxact.cli import build_parser, main, parse_assignments, parse_size
from jaxact.features import ACTION, CAMERA_TOP, CAMERA_WRIST, OBS_STATE
from jaxact.models.pipeline import load_policy
from jaxact.models.policy import PolicyError

ROOT = Path(__file__).resolve().parents[1]
MICRO_SIZE = (24, 32)
MICRO = dict(episodes=2, image_size=MICRO_SIZE, collect_batch_size=2, val_episodes=1, steps=3, batch_size=2,
             lr=1e-4, chunk_size=5, n_action_steps=5, dim_model=32, n_heads=2, dim_feedforward=64,
             n_encoder_layers=1, n_vae_encoder_layers=1, latent_dim=4, log_every=1, eval_episodes=2,
             eval_batch_size=2, num_videos=2, seed=0, eval_seed=1)


@functools.lru_cache(maxsize=None)
def _load_quickstart():
    """examples/quickstart.py as a module (registered, so its dataclasses resolve their module)."""
    spec = importlib.util.spec_from_file_location("jaxact_examples_quickstart", ROOT / "examples" / "quickstart.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def quickstart_run(tmp_path_factory):
    quickstart = _load_quickstart()
    out_dir = tmp_path_factory.mktemp("quickstart")
    config = quickstart.QuickstartConfig(**MICRO)
    report = quickstart.run_quickstart(config, out_dir, progress=False)
    return quickstart, out_dir, report


# ------------------------------------------------------------------------------------------- the main job
def test_quickstart_pipeline_writes_dataset_training_run_evaluations_and_video(quickstart_run, capsys):
    quickstart, out_dir, report = quickstart_run
    ds = jd.open_dataset(out_dir / "dataset")
    assert ds.version == "v3.0" and ds.num_episodes == 2 and ds.fps == 10
    assert set(ds.camera_keys) == {CAMERA_TOP, CAMERA_WRIST}
    assert tuple(ds.features[CAMERA_TOP]["shape"][:2]) == MICRO_SIZE
    assert ds.episode_lengths.tolist() == [80, 80]

    train = report["train"]
    assert train["steps"] == 3 and len(train["split"]["train"]) == 1 and len(train["split"]["val"]) == 1
    records = [json.loads(line) for line in (out_dir / "train" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if r["split"] == "train"] == [1, 2, 3]
    assert any(r["split"] == "val" and np.isfinite(r["val_mae"]) for r in records)
    assert (out_dir / "train" / "loss.png").stat().st_size > 0
    assert (out_dir / "train" / "policy" / "policy.json").is_file()

    expert, act = report["rates"]["scripted expert"], report["rates"]["ACT (quickstart)"]
    assert expert["full"]["rate"] == 1.0 and expert["full"]["episodes"] == 2  # the expert completes the task
    for rates in (expert, act):
        assert rates["pick"]["rate"] >= rates["place"]["rate"] >= rates["full"]["rate"]  # subtasks nest
        for entry in rates.values():
            lo, hi = entry["ci95"]
            assert 0.0 <= lo <= entry["rate"] <= hi <= 1.0
    act_summary = json.loads(Path(report["files"]["act_summary"]).read_text())
    assert act_summary["num_episodes"] == 2 and act_summary["seed"] == 1
    assert act_summary["full"]["rate"] == act["full"]["rate"]

    assert len(report["files"]["act_videos"]) == 2
    with av.open(report["files"]["act_videos"][0]) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == 81 and frames[0].shape == (MICRO_SIZE[0], 2 * MICRO_SIZE[1], 3)  # top | wrist

    saved = json.loads((out_dir / "quickstart.json").read_text())
    assert saved["rates"] == json.loads(json.dumps(report["rates"]))
    quickstart.print_report(report)
    printed = capsys.readouterr().out
    assert "scripted expert" in printed and "ACT (quickstart)" in printed and "(95% CI)" in printed
    assert report["physics"] == saved["physics"] == "mujoco" and "mujoco physics" in printed  # auto, on a CPU
    assert report["files"]["act_videos"][0] in printed


def test_quickstart_refuses_a_non_empty_folder_it_did_not_write_and_bad_sizes(tmp_path, capsys):
    quickstart = _load_quickstart()
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(SystemExit, match="not empty"):
        quickstart.main(["--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="refusing to delete"):
        quickstart.main(["--out", str(tmp_path), "--overwrite"])
    assert (tmp_path / "notes.txt").read_text() == "mine"
    with pytest.raises(ValueError, match="val_episodes"):
        quickstart.QuickstartConfig(episodes=2, val_episodes=2)
    with pytest.raises(SystemExit):
        quickstart.main(["--out", str(tmp_path / "new"), "--steps", "0"])
    assert "steps must be >= 1, got 0" in capsys.readouterr().err and not (tmp_path / "new").exists()


# ------------------------------------------------------------------------------------------------- the CLI
def test_help_of_every_subcommand_documents_units_and_defaults(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    top = capsys.readouterr().out
    assert all(name in top for name in ("collect", "train", "eval")) and "degrees" in top
    expected = {
        "collect": ["HEIGHTxWIDTH", "(default: 96x128)", "(default: 50)", "Hz (default: 10.0)", "gripper 0-100"],
        "train": ["preset: ACT 100000", "(default: act)", "(default: 0.8,0.2,0)", "FIELD=VALUE", "degrees"],
        "eval": ["'expert'", "(default: in_distribution)", "(default: 50)", "95%", "HEIGHTxWIDTH"],
    }
    for command, phrases in expected.items():
        with pytest.raises(SystemExit):
            main([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        for phrase in phrases:
            assert phrase in text, (command, phrase)


def test_argument_errors_name_the_flag_and_the_value(capsys):
    assert parse_size("72x96") == (72, 96)
    for bad in ("72", "ax96", "0x5"):
        with pytest.raises(argparse.ArgumentTypeError, match="HEIGHTxWIDTH"):
            parse_size(bad)
    assert parse_assignments(["dim_model=128", "pre_norm=true", "backbone=tiny", "image_shapes=[[8,8]]"], "x") == {
        "dim_model": 128, "pre_norm": True, "backbone": "tiny", "image_shapes": ((8, 8),)}
    with pytest.raises(SystemExit, match="FIELD=VALUE"):
        parse_assignments(["dim_model"], "--model-set")
    with pytest.raises(SystemExit) as exit_info:
        main(["collect", "somewhere", "--image-size", "big"])
    assert exit_info.value.code == 2 and "--image-size" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "expert", "--condition", "moonlight"])
    assert "moonlight" in capsys.readouterr().err
    parsed = build_parser().parse_args(["train", "ds", "run", "--split", "40,5,5"])
    assert parsed.split == (40, 5, 5) and parsed.model == "act"


def test_collect_subcommand_writes_the_same_demonstrations_as_the_library(quickstart_run, tmp_path, capsys):
    _, out_dir, _ = quickstart_run
    root = tmp_path / "demos"
    assert main(["collect", str(root), "--episodes", "2", "--batch-size", "2", "--image-size", "24x32",
                 "--seed", "0", "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 2 and summary["expert_successes"] >= 2
    mine, reference = jd.open_dataset(root), jd.open_dataset(out_dir / "dataset")
    for episode in (0, 1):
        a, b = mine.episode_columns(episode), reference.episode_columns(episode)
        np.testing.assert_array_equal(a[OBS_STATE], b[OBS_STATE])
        np.testing.assert_array_equal(a[ACTION], b[ACTION])
    capsys.readouterr()
    # Never writes over a dataset: the library's error is printed (no traceback) and the status is 1.
    assert main(["collect", str(root), "--episodes", "2", "--batch-size", "2", "--image-size", "24x32",
                 "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "jaxact collect: error:" in err and "exist" in err and "Traceback" not in err


def test_train_subcommand_trains_bc_and_exports_a_loadable_policy(quickstart_run, tmp_path, capsys):
    _, out_dir, _ = quickstart_run
    run_dir = tmp_path / "bc"
    assert main(["train", str(out_dir / "dataset"), str(run_dir), "--model", "bc", "--steps", "2", "--batch-size",
                 "2", "--split", "1,1,0", "--eval-every", "2", "--model-set", "backbone=tiny",
                 "--model-set", "image_size=[16,16]", "--model-set", "hidden_dims=[8,8]",
                 "--train-set", "data_parallel=false", "--quiet"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["steps"] == 2 and report["best_step"] == 2 and np.isfinite(report["best_val_mae"])
    policy = load_policy(run_dir)
    assert policy.model_type == "bc" and policy.model_config.backbone == "tiny"
    obs = {OBS_STATE: np.zeros((1, 6), np.float32),
           CAMERA_TOP: np.zeros((1, *MICRO_SIZE, 3), np.uint8), CAMERA_WRIST: np.zeros((1, *MICRO_SIZE, 3), np.uint8)}
    chunk = policy.predict_chunk(obs)
    shutil.rmtree(run_dir / "policy")  # without the export, the best checkpoint is restored
    np.testing.assert_array_equal(load_policy(run_dir).predict_chunk(obs), chunk)
    with pytest.raises(PolicyError, match="nonsense"):  # --debug raises the library's error itself
        main(["train", str(out_dir / "dataset"), str(tmp_path / "bad"), "--model-set", "nonsense=1", "--quiet",
              "--debug"])
    with pytest.raises(PolicyError, match="holds no"):
        load_policy(tmp_path)


def test_a_run_without_its_exported_policy_loads_from_the_best_checkpoint(quickstart_run, tmp_path):
    _, out_dir, _ = quickstart_run
    run_copy = tmp_path / "run"
    shutil.copytree(out_dir / "train", run_copy, ignore=shutil.ignore_patterns("policy"))
    obs = {OBS_STATE: np.full((1, 6), 5.0, np.float32),
           CAMERA_TOP: np.full((1, *MICRO_SIZE, 3), 90, np.uint8), CAMERA_WRIST: np.zeros((1, *MICRO_SIZE, 3), np.uint8)}
    restored, exported = load_policy(run_copy), load_policy(out_dir / "train" / "policy")
    assert restored.model_config == exported.model_config and restored.execution == exported.execution
    np.testing.assert_array_equal(restored.predict_chunk(obs), exported.predict_chunk(obs))


def test_eval_subcommand_loads_the_saved_run_and_renders_at_its_training_size(quickstart_run, tmp_path, capsys,
                                                                              monkeypatch):
    import jaxact.sim
    from jaxact.sim import EvalResult

    _, out_dir, report = quickstart_run
    calls = []

    def recording_evaluate(policy, **kwargs):  # the rollout itself is jaxact.sim.evaluate's (tested there)
        calls.append((policy, kwargs))
        rates = report["rates"]["ACT (quickstart)"]
        return EvalResult(pick=rates["pick"], place=rates["place"], full=rates["full"], episodes=[], summary={},
                          files={"summary": str(tmp_path / "summary.json")})

    monkeypatch.setattr(jaxact.sim, "evaluate", recording_evaluate)
    assert main(["eval", str(out_dir / "train"), "--condition", "lighting", "--episodes", "3", "--batch-size", "3",
                 "--seed", "7", "--out", str(tmp_path), "--temporal-ensemble-coeff", "0.01", "--quiet"]) == 0
    (policy, kwargs), = calls
    saved = load_policy(out_dir / "train" / "policy")
    assert policy.model_type == "act" and policy.model_config == saved.model_config
    assert policy.execution.temporal_ensemble_coeff == 0.01 and policy.execution.n_action_steps == 1
    assert kwargs["env_config"].top_size_hw == MICRO_SIZE and kwargs["env_config"].wrist_size_hw == MICRO_SIZE
    assert kwargs["env_config"].render
    assert (kwargs["condition"], kwargs["num_episodes"], kwargs["batch_size"], kwargs["seed"]) == ("lighting", 3, 3, 7)
    assert kwargs["out_dir"] == tmp_path
    # at the rate the policy was trained at, the dataset's fps (no --control-hz given)
    assert policy.control_hz == 10.0 and kwargs["env_config"].control_hz == 10.0
    assert kwargs["allow_control_hz_mismatch"] is False
    printed = capsys.readouterr().out
    assert "(95% CI)" in printed and f"wrote {tmp_path / 'summary.json'}" in printed


def test_eval_subcommand_scores_the_scripted_expert_as_the_quickstart_did(quickstart_run, tmp_path, capsys):
    _, _, report = quickstart_run
    # the quickstart's sizes, so the expert's compiled rollout is reused
    assert main(["eval", "expert", "--episodes", "2", "--batch-size", "2", "--seed", "1", "--image-size", "24x32",
                 "--out", str(tmp_path), "--videos", "2", "--quiet"]) == 0
    row = capsys.readouterr().out.splitlines()[2].split()
    assert row[:2] == ["expert", "2"] and row.count("100.0%") == 3  # pick, place and full: 2/2
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["policy"] == "ScriptedExpert"
    assert {s: summary[s]["rate"] for s in ("pick", "place", "full")} == {
        s: report["rates"]["scripted expert"][s]["rate"] for s in ("pick", "place", "full")}
