"""How the ``jaxact`` command parses negative numbers and reports library errors (no simulation; the one training
run is a few steps of a tiny BC that diverges)."""

from __future__ import annotations

from pathlib import Path

import pytest

from jaxact.cli import build_parser, main
from jaxact.data import DatasetError


@pytest.mark.parametrize("text, value", [("-1e-3", -1e-3), ("-2.5E+2", -250.0), ("-.5", -0.5), ("-3", -3.0)])
def test_negative_numbers_parse_as_option_values(text, value):
    args = build_parser().parse_args(["train", "ds", "run", "--lr", text, "--backbone-lr", text])
    assert (args.lr, args.backbone_lr) == (value, value)


def test_a_library_error_prints_its_message_without_a_traceback(tmp_path, capsys):
    missing = tmp_path / "no_dataset"
    assert main(["train", str(missing), str(tmp_path / "run"), "--steps", "1"]) == 1
    err = capsys.readouterr().err
    assert f"jaxact train: error: {missing}" in err and "does not exist" in err
    assert "Traceback" not in err and "--debug" in err


@pytest.mark.parametrize("where", ["before", "after"])
def test_debug_raises_the_error_with_its_traceback(tmp_path, where):
    argv = ["train", str(tmp_path / "no_dataset"), str(tmp_path / "run")]
    argv = ["--debug", *argv] if where == "before" else [*argv, "--debug"]
    with pytest.raises(DatasetError, match="does not exist"):
        main(argv)


DATASET = str(Path(__file__).parent / "fixtures" / "datasets" / "lerobot06_v30_av1")  # 3 episodes, 38 frames
TINY_BC = ["--model", "bc", "--model-set", "backbone=tiny", "--model-set", "hidden_dims=[16]", "--image-size", "32x32",
           "--split", "3,0,0", "--batch-size", "2", "--train-set", "early_stopping_patience=null", "--quiet"]


def test_a_diverging_run_is_an_error_that_keeps_the_finite_checkpoint_and_exports_no_policy(tmp_path, capsys):
    run_dir = tmp_path / "run"
    # BC's loss is NaN from step 2 at this rate; step 1 is checkpointed.
    status = main(["train", DATASET, str(run_dir), *TINY_BC, "--lr", "1e8", "--steps", "4", "--save-every", "1",
                   "--log-every", "4", "--eval-every", "100"])
    captured = capsys.readouterr()
    assert status == 1 and captured.out == ""  # no summary of a run that did not finish
    lines = captured.err.strip().splitlines()
    assert lines[0].startswith("jaxact train: error: TrainingDivergedError: step 2: the loss or the gradients are "
                               "not finite") and "lower TrainConfig.lr" in lines[0]
    assert "Traceback" not in captured.err and "--debug" in lines[1]
    assert not (run_dir / "policy").exists()
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit()) == ["1"]


@pytest.mark.parametrize("flag", ["--lr", "--backbone-lr"])
def test_a_zero_learning_rate_is_refused_before_anything_is_written(tmp_path, capsys, flag):
    run_dir = tmp_path / "run"
    assert main(["train", DATASET, str(run_dir), *TINY_BC, flag, "0", "--steps", "1"]) == 1
    err = capsys.readouterr().err
    field = flag.removeprefix("--").replace("-", "_")
    assert f"jaxact train: error: TrainConfig.{field} must be a finite number > 0, got 0.0" in err
    assert "Traceback" not in err and not run_dir.exists()
