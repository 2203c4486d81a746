"""Each results figure from small fake inputs: a real PNG of a sensible size, and a clear refusal of bad input."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from jaxact.report import (
    ReportError,
    act_loss_figure,
    bc_curves_figure,
    data_efficiency_figure,
    joint_error_figure,
    success_figure,
    trajectory_figure,
)
from jaxact.sim.evaluate import wilson_interval


def png_size(path) -> tuple[int, int]:
    """(width, height) from the PNG signature and IHDR chunk; fails on anything that is not a PNG."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR", f"{path} is not a PNG"
    return struct.unpack(">II", data[16:24])


def assert_sensible_png(path, min_width=500, max_width=2000):
    width, height = png_size(path)
    assert min_width <= width <= max_width and 250 <= height <= 1500, (width, height)
    assert path.stat().st_size > 10_000  # something was drawn
    assert not list(path.parent.glob("*.tmp.png"))


def act_records(steps=5, vae=True):
    records = []
    for step in range(1, steps + 1):
        record = {"step": step * 10, "split": "train", "loss": 2.0 / step, "l1_loss": 1.5 / step,
                  "grad_norm": 1.0, "steps_per_s": 3.0}
        if vae:
            record["kld_loss"] = 0.05 / step
        records.append(record)
        if step % 2 == 0:
            records.append({"step": step * 10, "split": "val", "val_loss": 1.8 / step, "val_l1_loss": 1.6 / step,
                            "val_mae": 9.0 / step, "best_val_mae": 9.0 / step})
    return records


def bc_records():
    records = [{"step": s, "split": "train", "loss": 1 / s, "mse": 1 / s, "mae": 20 / s} for s in range(1, 9)]
    records += [{"step": s, "split": "val", "val_loss": 1.2 / s, "val_mse": 1.2 / s, "val_mae": 25 / s}
                for s in (2, 4, 6, 8)]
    return records


def trajectories(lengths=(30, 22)):
    rng = np.random.default_rng(0)
    out = {}
    for episode, length in zip((3, 7), lengths):
        demonstrated = np.cumsum(rng.normal(0, 2, (length, 6)), axis=0)
        demonstrated[:, 5] = np.clip(50 + demonstrated[:, 5], 0, 100)
        out[episode] = (demonstrated + rng.normal(0, 1, (length, 6)), demonstrated)
    return out


def rate(successes, episodes=200):
    lo, hi = wilson_interval(successes, episodes)
    return {"rate": successes / episodes, "ci95": [lo, hi], "successes": successes, "episodes": episodes}


def rates_by_condition():
    return {policy: {condition: {"pick": rate(base + 20), "place": rate(base + 10), "full": rate(base)}
                     for condition, base in (("in_distribution", 120 - shift), ("lighting", 60 - shift))}
            for policy, shift in (("ACT", 0), ("BC", 60))}


def test_act_losses_figure(tmp_path):
    path = act_loss_figure(act_records(), tmp_path / "act_losses.png")
    assert path == tmp_path / "act_losses.png"
    assert_sensible_png(path)
    # Without the VAE there is no KL; the figure still draws (and says so in the panel).
    assert_sensible_png(act_loss_figure(act_records(vae=False), tmp_path / "act_no_vae.png"))


def test_bc_curves_figure(tmp_path):
    assert_sensible_png(bc_curves_figure(bc_records(), tmp_path / "figures" / "bc_curves.png"))


def test_trajectory_and_joint_error_figures(tmp_path):
    assert_sensible_png(trajectory_figure(trajectories(), tmp_path / "trajectories.png", fps=10))
    assert_sensible_png(joint_error_figure(trajectories(), tmp_path / "joint_error.png", fps=10))


def test_success_and_data_efficiency_figures(tmp_path):
    assert_sensible_png(success_figure(rates_by_condition(), tmp_path / "success.png"))
    points = {"ACT": {10: rate(40), 25: rate(90), 50: rate(130), 100: rate(160)},
              "BC": {10: rate(0), 50: rate(3)}}
    assert_sensible_png(data_efficiency_figure(points, tmp_path / "data_efficiency.png"))


def test_training_figures_refuse_records_they_cannot_draw(tmp_path):
    with pytest.raises(ReportError, match="no training records"):
        act_loss_figure([r for r in act_records() if r["split"] == "val"], tmp_path / "a.png")
    with pytest.raises(ReportError, match="no 'l1_loss'.*they have"):
        act_loss_figure(bc_records(), tmp_path / "a.png")
    with pytest.raises(ReportError, match="no 'mse'"):
        bc_curves_figure(act_records(), tmp_path / "b.png")
    with pytest.raises(ReportError, match="record 0.*'split'"):
        bc_curves_figure([{"step": 1, "loss": 1.0}], tmp_path / "b.png")
    with pytest.raises(ReportError, match="list of metrics records"):
        act_loss_figure(str(tmp_path / "metrics.jsonl"), tmp_path / "a.png")
    with pytest.raises(ReportError, match="PNG"):
        act_loss_figure(act_records(), tmp_path / "a.jpg")
    assert not list(tmp_path.iterdir())  # nothing written by a refused call


def test_trajectory_figures_refuse_mismatched_or_bad_arrays(tmp_path):
    good = trajectories()
    bad_shape = {1: (np.zeros((10, 6)), np.zeros((9, 6)))}
    with pytest.raises(ReportError, match=r"episode 1: predicted \(10, 6\) and demonstrated \(9, 6\)"):
        trajectory_figure(bad_shape, tmp_path / "t.png", fps=10)
    with pytest.raises(ReportError, match=r"\(T, 6\)"):
        joint_error_figure({1: (np.zeros((10, 5)), np.zeros((10, 5)))}, tmp_path / "e.png", fps=10)
    nan = {1: (np.full((4, 6), np.nan), np.zeros((4, 6)))}
    with pytest.raises(ReportError, match="NaN"):
        joint_error_figure(nan, tmp_path / "e.png", fps=10)
    with pytest.raises(ReportError, match="non-empty dict"):
        trajectory_figure({}, tmp_path / "t.png", fps=10)
    with pytest.raises(ReportError, match="fps"):
        trajectory_figure(good, tmp_path / "t.png", fps=0)
    with pytest.raises(ReportError, match="pair"):
        trajectory_figure({1: np.zeros((3, 6))}, tmp_path / "t.png", fps=10)
    assert not list(tmp_path.iterdir())


def test_rate_figures_refuse_bad_rates_and_mismatched_conditions(tmp_path):
    rates = rates_by_condition()
    rates["BC"] = {"lighting": rates["BC"]["lighting"], "in_distribution": rates["BC"]["in_distribution"]}
    with pytest.raises(ReportError, match="policy 'BC' has conditions"):
        success_figure(rates, tmp_path / "s.png")
    broken = rates_by_condition()
    broken["ACT"]["lighting"]["full"] = {"rate": 0.5, "ci95": [0.6, 0.7]}
    with pytest.raises(ReportError, match="ACT/lighting/full: expected 0 <= lo <= rate <= hi <= 1"):
        success_figure(broken, tmp_path / "s.png")
    missing = rates_by_condition()
    del missing["BC"]["lighting"]["place"]
    with pytest.raises(ReportError, match="BC/lighting: no 'place' rate"):
        success_figure(missing, tmp_path / "s.png")
    with pytest.raises(ReportError, match="num_demos must be an int >= 1"):
        data_efficiency_figure({"ACT": {0: rate(1)}}, tmp_path / "d.png")
    with pytest.raises(ReportError, match="ACT/10: expected"):
        data_efficiency_figure({"ACT": {10: 0.5}}, tmp_path / "d.png")
    with pytest.raises(ReportError, match="non-empty"):
        data_efficiency_figure({}, tmp_path / "d.png")
    assert not list(tmp_path.iterdir())
