"""One function per figure; each checks its input, draws with matplotlib's Agg backend and returns the PNG path.

```python
act_loss_figure(read_metrics("runs/act/metrics.jsonl"), "act_losses.png")        # total, L1, KL over steps
bc_curves_figure(read_metrics("runs/bc/metrics.jsonl"), "bc_curves.png")         # train / val MSE and MAE
trajectory_figure({episode: (predicted (T, 6), demonstrated (T, 6))}, "traj.png", fps=10)
joint_error_figure({episode: (predicted, demonstrated)}, "joint_error.png", fps=10)
success_figure({policy: {condition: {"pick": rate, "place": rate, "full": rate}}}, "success.png")
data_efficiency_figure({policy: {num_demos: rate}}, "data_efficiency.png")
```

A ``rate`` is what ``jaxact.sim.evaluate`` reports per subtask: ``{"rate": p, "ci95": (lo, hi), ...}`` with
``0 <= lo <= p <= hi <= 1``. Joint values are LeRobot units: degrees for the five arm joints, 0-100 for the
gripper. Metrics records are ``metrics.jsonl`` lines as ``jaxact.models.train.fit`` writes them: ``{"step",
"split": "train" | "val", ...}`` with ACT's ``loss`` / ``l1_loss`` / ``kld_loss`` and BC's ``mse`` / ``mae``
(validation keys prefixed ``val_``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxact.files import atomic_write
from jaxact.so101 import JOINT_NAMES

__all__ = ["ReportError", "act_loss_figure", "bc_curves_figure", "trajectory_figure", "joint_error_figure",
           "success_figure", "data_efficiency_figure", "SUBTASKS"]

SUBTASKS = ("pick", "place", "full")
_DPI = 100


class ReportError(ValueError):
    """Input a figure or table cannot be drawn from; the message names the field and what was expected."""


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(figure, png_path: str | os.PathLike, rect: tuple[float, float, float, float] = (0, 0, 1, 1)) -> Path:
    plt = _pyplot()
    png_path = Path(png_path)
    if png_path.suffix.lower() != ".png":
        plt.close(figure)
        raise ReportError(f"{png_path}: figures are written as PNG; give a path ending in .png")
    try:
        figure.tight_layout(rect=rect)
        atomic_write(png_path, lambda tmp: figure.savefig(tmp, dpi=_DPI, format="png"))
    finally:
        plt.close(figure)
    return png_path


def _unit(joint: str) -> str:
    return "0-100" if joint == "gripper" else "deg"


# ---------------------------------------------------------------------------------------------- training curves
def _split_records(records: Sequence[Mapping[str, Any]], what: str) -> tuple[list[dict], list[dict]]:
    if isinstance(records, (str, bytes, os.PathLike)) or not isinstance(records, Sequence):
        raise ReportError(f"{what}: expected a list of metrics records (jaxact.models.train.read_metrics), got "
                          f"{type(records).__name__}")
    train, val = [], []
    for i, record in enumerate(records):
        if not isinstance(record, Mapping) or "step" not in record or record.get("split") not in ("train", "val"):
            raise ReportError(f"{what}: record {i} is {record!r}; expected a dict with 'step' and 'split' "
                              f"('train' or 'val')")
        (train if record["split"] == "train" else val).append(dict(record))
    if not train:
        raise ReportError(f"{what}: no training records (split 'train'); nothing to plot")
    return train, val


def _series(records: list[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    rows = [(r["step"], r[key]) for r in records if r.get(key) is not None]
    if not rows:
        return np.zeros(0), np.zeros(0)
    steps, values = (np.asarray(v, float) for v in zip(*rows))
    return steps, values


def _require(records: list[dict], keys: Sequence[str], what: str) -> None:
    for key in keys:
        if not any(r.get(key) is not None for r in records):
            found = sorted({k for r in records for k in r} - {"step", "split"})
            raise ReportError(f"{what}: the training records have no {key!r}; they have {found}")


def _log_or_linear(axis, values: np.ndarray) -> None:
    axis.set_yscale("log" if values.size and np.all(values > 0) else "linear")


def act_loss_figure(records: Sequence[Mapping[str, Any]], png_path: str | os.PathLike, *,
                    title: str = "ACT training") -> Path:
    """Total loss, L1 and KL (the CVAE's) against the step, train and validation, three panels.

    records: ``metrics.jsonl`` records of an ACT run (train records need ``loss`` and ``l1_loss``; ``kld_loss``
    is drawn when the VAE was on). Validation L1 / loss are drawn where logged (validation runs without the VAE,
    so it has no KL).
    """
    train, val = _split_records(records, "act_loss_figure")
    _require(train, ("loss", "l1_loss"), "act_loss_figure")
    plt = _pyplot()
    figure, axes = plt.subplots(1, 3, figsize=(14, 4))
    for axis, key, label in zip(axes, ("loss", "l1_loss", "kld_loss"), ("total loss", "L1 (normalised)", "KL")):
        steps, values = _series(train, key)
        if steps.size:
            axis.plot(steps, values, label=f"train {label}")
            _log_or_linear(axis, values)
        val_steps, val_values = _series(val, f"val_{key}")
        if val_steps.size:  # validation runs without the VAE: its loss is the L1 alone
            axis.plot(val_steps, val_values, "o-", label="val loss (L1, no KL)" if key == "loss" else f"val {label}")
        if not steps.size and not val_steps.size:
            axis.text(0.5, 0.5, "not logged (VAE off)", ha="center", va="center", transform=axis.transAxes)
        axis.set_title(label)
        axis.set_xlabel("step")
        if axis.get_legend_handles_labels()[0]:
            axis.legend()
    figure.suptitle(title)
    return _save(figure, png_path)


def bc_curves_figure(records: Sequence[Mapping[str, Any]], png_path: str | os.PathLike, *,
                     title: str = "BC training") -> Path:
    """MSE (normalised actions, the loss) and MAE (degrees / gripper units), train and validation, two panels.

    records: ``metrics.jsonl`` records of a BC run (train records need ``mse`` and ``mae``). The best
    validation MAE is marked.
    """
    train, val = _split_records(records, "bc_curves_figure")
    _require(train, ("mse", "mae"), "bc_curves_figure")
    plt = _pyplot()
    figure, (mse_axis, mae_axis) = plt.subplots(1, 2, figsize=(11, 4))
    for axis, key, label in ((mse_axis, "mse", "MSE (normalised)"), (mae_axis, "mae", "MAE (deg / 0-100)")):
        steps, values = _series(train, key)
        axis.plot(steps, values, label=f"train {key.upper()}")
        val_steps, val_values = _series(val, f"val_{key}")
        if val_steps.size:
            axis.plot(val_steps, val_values, "o-", label=f"val {key.upper()}")
        axis.set_title(label)
        axis.set_xlabel("step")
        _log_or_linear(axis, np.concatenate([values, val_values]))
    val_steps, val_mae = _series(val, "val_mae")
    if val_steps.size:
        best = int(np.argmin(val_mae))
        mae_axis.axvline(val_steps[best], color="grey", linestyle=":",
                         label=f"best val MAE {val_mae[best]:.2f} at step {int(val_steps[best])}")
    for axis in (mse_axis, mae_axis):
        axis.legend()
    figure.suptitle(title)
    return _save(figure, png_path)


# -------------------------------------------------------------------------------------------- joint trajectories
def _check_trajectories(episodes: Mapping[Any, tuple[np.ndarray, np.ndarray]], joint_names: Sequence[str],
                        what: str) -> dict[Any, tuple[np.ndarray, np.ndarray]]:
    if not isinstance(episodes, Mapping) or not episodes:
        got = "an empty dict" if isinstance(episodes, Mapping) else type(episodes).__name__
        raise ReportError(f"{what}: expected a non-empty dict {{episode_index: (predicted, demonstrated)}}, got "
                          f"{got}")
    checked = {}
    for episode, pair in episodes.items():
        if not isinstance(pair, (tuple, list)) or len(pair) != 2:
            raise ReportError(f"{what}: episode {episode}: expected a pair (predicted, demonstrated), got "
                              f"{type(pair).__name__}")
        predicted, demonstrated = (np.asarray(a, float) for a in pair)
        expected = (len(joint_names),)
        if (predicted.ndim != 2 or predicted.shape != demonstrated.shape or predicted.shape[1:] != expected
                or predicted.shape[0] < 1):
            raise ReportError(f"{what}: episode {episode}: predicted {predicted.shape} and demonstrated "
                              f"{demonstrated.shape} must both be (T, {len(joint_names)}) with T >= 1")
        if not (np.all(np.isfinite(predicted)) and np.all(np.isfinite(demonstrated))):
            raise ReportError(f"{what}: episode {episode}: predicted or demonstrated holds NaN or inf")
        checked[episode] = (predicted, demonstrated)
    return checked


def _check_fps(fps: float, what: str) -> float:
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise ReportError(f"{what}: fps must be a positive number, got {fps!r}")
    return float(fps)


def trajectory_figure(episodes: Mapping[Any, tuple[np.ndarray, np.ndarray]], png_path: str | os.PathLike, *,
                      fps: float, joint_names: Sequence[str] = JOINT_NAMES,
                      title: str = "predicted vs demonstrated actions") -> Path:
    """One subplot per joint: the policy's action (dashed) against the demonstration's (solid) over time, one
    colour per episode.

    episodes: ``{episode_index: (predicted (T, J), demonstrated (T, J))}`` in LeRobot units (J = len(joint_names)).
    fps: frames per second of the episodes (the x axis is in seconds).
    """
    episodes = _check_trajectories(episodes, joint_names, "trajectory_figure")
    fps = _check_fps(fps, "trajectory_figure")
    plt = _pyplot()
    columns = 3
    rows = math.ceil(len(joint_names) / columns)
    figure, axes = plt.subplots(rows, columns, figsize=(15, 3.6 * rows), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, joint in enumerate(joint_names):
        axis = axes[j // columns][j % columns]
        for k, (episode, (predicted, demonstrated)) in enumerate(episodes.items()):
            colour = colours[k % len(colours)]
            seconds = np.arange(predicted.shape[0]) / fps
            axis.plot(seconds, demonstrated[:, j], color=colour, label=f"episode {episode} demo")
            axis.plot(seconds, predicted[:, j], color=colour, linestyle="--", label=f"episode {episode} policy")
        axis.set_title(joint)
        axis.set_xlabel("time (s)")
        axis.set_ylabel(_unit(joint))
    for j in range(len(joint_names), rows * columns):
        axes[j // columns][j % columns].axis("off")
    handles, labels = axes[0][0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="lower center", ncol=min(6, len(labels)), fontsize="small",
                  bbox_to_anchor=(0.5, 0.0))
    figure.suptitle(title)
    return _save(figure, png_path, rect=(0, 0.05, 1, 1))


def joint_error_figure(episodes: Mapping[Any, tuple[np.ndarray, np.ndarray]], png_path: str | os.PathLike, *,
                       fps: float, joint_names: Sequence[str] = JOINT_NAMES,
                       title: str = "per-joint absolute error") -> Path:
    """Left: each joint's absolute error |predicted - demonstrated| over time, averaged over the episodes that
    last that long; right: its distribution over every frame of every episode (box per joint).

    episodes: as ``trajectory_figure``. Units: degrees for the arm joints, 0-100 for the gripper.
    """
    episodes = _check_trajectories(episodes, joint_names, "joint_error_figure")
    fps = _check_fps(fps, "joint_error_figure")
    errors = [np.abs(p - d) for p, d in episodes.values()]
    longest = max(e.shape[0] for e in errors)
    padded = np.full((len(errors), longest, len(joint_names)), np.nan)
    for i, error in enumerate(errors):
        padded[i, :error.shape[0]] = error
    mean_over_time = np.nanmean(padded, axis=0)  # (T, J)
    plt = _pyplot()
    figure, (time_axis, box_axis) = plt.subplots(1, 2, figsize=(15, 4.5), gridspec_kw={"width_ratios": [3, 2]})
    seconds = np.arange(longest) / fps
    for j, joint in enumerate(joint_names):
        time_axis.plot(seconds, mean_over_time[:, j], label=f"{joint} ({_unit(joint)})")
    time_axis.set_xlabel("time (s)")
    time_axis.set_ylabel("|error| (deg; gripper 0-100)")
    time_axis.set_title(f"mean over {len(errors)} episode(s)")
    time_axis.legend(fontsize="small")
    all_errors = np.concatenate(errors)  # (sum T, J)
    box_axis.boxplot([all_errors[:, j] for j in range(len(joint_names))], showfliers=False)
    box_axis.set_xticks(range(1, len(joint_names) + 1), [f"{n}\n({_unit(n)})" for n in joint_names],
                        fontsize="small")
    box_axis.set_ylabel("|error| per frame")
    box_axis.set_title("distribution (whiskers 1.5 IQR, outliers hidden)")
    figure.suptitle(title)
    return _save(figure, png_path)


# ------------------------------------------------------------------------------------------------ success rates
def _check_rate(rate: Any, where: str) -> tuple[float, float, float]:
    if not isinstance(rate, Mapping) or "rate" not in rate or "ci95" not in rate:
        raise ReportError(f"{where}: expected {{'rate': p, 'ci95': (lo, hi), ...}}, got {rate!r}")
    try:
        p = float(rate["rate"])
        lo, hi = (float(v) for v in rate["ci95"])
    except (TypeError, ValueError):
        raise ReportError(f"{where}: rate and ci95 must be numbers, got {rate['rate']!r}, {rate['ci95']!r}") from None
    slack = 1e-9  # Wilson bounds carry float rounding (a lower bound of 2e-18 at 0 successes)
    if not (-slack <= lo <= p + slack and p - slack <= hi <= 1.0 + slack and 0.0 <= p <= 1.0):
        raise ReportError(f"{where}: expected 0 <= lo <= rate <= hi <= 1, got rate {p} and ci95 ({lo}, {hi})")
    return p, min(max(lo, 0.0), p), max(min(hi, 1.0), p)


def _bars(axis, groups: Sequence[str], series: Mapping[str, Sequence[tuple[float, float, float]]]) -> None:
    width = 0.8 / max(1, len(series))
    x = np.arange(len(groups))
    for k, (name, values) in enumerate(series.items()):
        p = np.array([v[0] for v in values])
        errors = np.array([[v[0] - v[1] for v in values], [v[2] - v[0] for v in values]])
        offset = (k - (len(series) - 1) / 2) * width
        axis.bar(x + offset, 100 * p, width, yerr=100 * errors, capsize=3, label=name)
    axis.set_xticks(x, groups, rotation=20, ha="right")
    axis.set_ylim(0, 105)
    axis.set_ylabel("success (%)")


def success_figure(rates: Mapping[str, Mapping[str, Mapping[str, Any]]], png_path: str | os.PathLike, *,
                   subtasks: Sequence[str] = SUBTASKS, title: str = "success by condition (95% Wilson intervals)"
                   ) -> Path:
    """One panel per subtask (pick, place, full): bars per condition, one bar per policy, with CI error bars.

    rates: ``{policy: {condition: {subtask: rate}}}``; every policy must have the same conditions.
    """
    if not isinstance(rates, Mapping) or not rates:
        raise ReportError("success_figure: expected a non-empty dict {policy: {condition: {subtask: rate}}}")
    conditions = None
    table: dict[str, dict[str, list[tuple[float, float, float]]]] = {s: {} for s in subtasks}
    for policy, by_condition in rates.items():
        if not isinstance(by_condition, Mapping) or not by_condition:
            raise ReportError(f"success_figure: policy {policy!r}: expected a non-empty dict of conditions")
        if conditions is None:
            conditions = list(by_condition)
        elif list(by_condition) != conditions:
            raise ReportError(f"success_figure: policy {policy!r} has conditions {list(by_condition)}; the first "
                              f"policy has {conditions} (every policy needs the same, in the same order)")
        for subtask in subtasks:
            table[subtask][policy] = []
            for condition in conditions:
                entry = by_condition[condition]
                if not isinstance(entry, Mapping) or subtask not in entry:
                    raise ReportError(f"success_figure: {policy}/{condition}: no {subtask!r} rate")
                table[subtask][policy].append(_check_rate(entry[subtask], f"success_figure: {policy}/{condition}/"
                                                                         f"{subtask}"))
    plt = _pyplot()
    figure, axes = plt.subplots(1, len(subtasks), figsize=(5 * len(subtasks) + 1, 4.5), squeeze=False)
    for axis, subtask in zip(axes[0], subtasks):
        _bars(axis, conditions, table[subtask])
        axis.set_title(subtask)
    axes[0][0].legend(fontsize="small")
    figure.suptitle(title)
    return _save(figure, png_path)


def data_efficiency_figure(points: Mapping[str, Mapping[int, Mapping[str, Any]]], png_path: str | os.PathLike, *,
                           title: str = "full success against demonstrations (95% Wilson intervals)") -> Path:
    """Success rate against the number of demonstrations, one line per policy, with its interval as a band.

    points: ``{policy: {num_demos: rate}}`` (num_demos >= 1). The x axis is logarithmic, ticked at the counts.
    """
    if not isinstance(points, Mapping) or not points:
        raise ReportError("data_efficiency_figure: expected a non-empty dict {policy: {num_demos: rate}}")
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(7, 4.5))
    counts: set[int] = set()
    for policy, by_count in points.items():
        if not isinstance(by_count, Mapping) or not by_count:
            raise ReportError(f"data_efficiency_figure: policy {policy!r}: expected a non-empty dict "
                              f"{{num_demos: rate}}")
        rows = []
        for count, rate in by_count.items():
            if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
                raise ReportError(f"data_efficiency_figure: policy {policy!r}: num_demos must be an int >= 1, "
                                  f"got {count!r}")
            rows.append((int(count), *_check_rate(rate, f"data_efficiency_figure: {policy}/{count}")))
        rows.sort()
        n, p, lo, hi = (np.array(v) for v in zip(*rows))
        counts.update(n.tolist())
        line, = axis.plot(n, 100 * p, "o-", label=policy)
        axis.fill_between(n, 100 * lo, 100 * hi, color=line.get_color(), alpha=0.2)
    axis.set_xscale("log")
    ticks = sorted(counts)
    axis.set_xticks(ticks, [str(c) for c in ticks])
    axis.minorticks_off()
    axis.set_ylim(0, 105)
    axis.set_xlabel("demonstrations")
    axis.set_ylabel("success (%)")
    axis.legend()
    axis.set_title(title)
    return _save(figure, png_path)
