"""Normalisation statistics with LeRobot 0.6.1's semantics (``datasets/compute_stats.py``).

Per-episode statistics (:func:`compute_episode_stats`) are taken over the frame axis:

* numeric features of shape ``(D,)`` (or scalars stored as ``(T,)``) give arrays of shape ``(D,)`` / ``(1,)``;
  min, max and mean are exact, ``std`` is the population std from the mean of squares (computed in the
  feature's float precision, float32 for float32 data, float64 for integers), and the quantiles
  ``q01 q10 q50 q90 q99`` come from a 5000-bin histogram with linear interpolation inside the bin;
* image and video features (uint8 frames) are subsampled in time (every frame below 100 frames, otherwise
  ``max(100, min(T**0.75, 10000))`` evenly spaced frames), spatially strided by ``int(max_side / 150)`` when
  the larger side is at least 300 px, reduced per channel and divided by 255: every statistic has shape
  ``(3, 1, 1)`` in ``[0, 1]`` and ``count`` is the number of sampled frames.

:func:`aggregate_stats` combines per-episode statistics: element-wise min / max, count-weighted mean, pooled
variance ``sum_i n_i (var_i + (mean_i - mean)^2) / n``, count-weighted average of each quantile, summed count.

:func:`save_norm_stats` / :func:`load_norm_stats` write and read the plain JSON file kept beside checkpoints
(``{feature: {stat: nested list}}``), the same layout as a LeRobot ``meta/stats.json``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from jaxact.data.errors import DatasetError
from jaxact.files import atomic_write_json

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)
STAT_KEYS = ("min", "max", "mean", "std", "count", *QUANTILE_KEYS)
NUM_QUANTILE_BINS = 5000
VISUAL_DTYPES = ("image", "video")
NON_NUMERIC_DTYPES = ("string", "language")

# Temporal subsampling of camera frames (LeRobot's estimate_num_samples defaults).
_MIN_IMAGE_SAMPLES = 100
_MAX_IMAGE_SAMPLES = 10_000
_IMAGE_SAMPLE_POWER = 0.75
# Spatial striding of camera frames (LeRobot's auto_downsample_height_width defaults).
_DOWNSAMPLE_TARGET_PX = 150
_DOWNSAMPLE_THRESHOLD_PX = 300


class StatsError(DatasetError):
    """Statistics input or file that does not have the expected structure."""


# --------------------------------------------------------------------------------------------------------
# Camera frame sampling
# --------------------------------------------------------------------------------------------------------


def num_image_samples(num_frames: int) -> int:
    """How many frames of an episode of ``num_frames`` frames enter the image statistics."""
    floor = min(_MIN_IMAGE_SAMPLES, num_frames)
    return max(floor, min(int(num_frames**_IMAGE_SAMPLE_POWER), _MAX_IMAGE_SAMPLES))


def image_sample_indices(num_frames: int) -> np.ndarray:
    """(S,) int64 frame indices used for the image statistics of an episode of ``num_frames`` frames."""
    count = num_image_samples(num_frames)
    return np.round(np.linspace(0, num_frames - 1, count)).astype(np.int64)


def downsample_for_stats(frame_hwc: np.ndarray) -> np.ndarray:
    """uint8 (H, W, C) frame -> (C, h, w), strided when the larger side is >= 300 px."""
    chw = np.moveaxis(np.asarray(frame_hwc), -1, 0)
    _, height, width = chw.shape
    if max(height, width) < _DOWNSAMPLE_THRESHOLD_PX:
        return chw
    factor = int((width if width > height else height) / _DOWNSAMPLE_TARGET_PX)
    return chw[:, ::factor, ::factor]


# --------------------------------------------------------------------------------------------------------
# Core reductions
# --------------------------------------------------------------------------------------------------------


def _histogram_quantile(hist: np.ndarray, edges: np.ndarray, target_count: float):
    """Value below which ``target_count`` samples of a histogram lie (linear inside the bin)."""
    cumulative = np.cumsum(hist)
    idx = int(np.searchsorted(cumulative, target_count))
    if idx == 0:
        return edges[0]
    if idx >= len(cumulative):
        return edges[-1]
    below = cumulative[idx - 1]
    in_bin = cumulative[idx] - below
    if in_bin == 0:
        return edges[idx]
    return edges[idx] + (target_count - below) / in_bin * (edges[idx + 1] - edges[idx])


def _column_stats(rows: np.ndarray, quantiles: bool = True) -> dict[str, np.ndarray]:
    """Statistics of an (N, D) array over its rows, each (D,); ``count`` is (1,) = N (no q-keys unless quantiles)."""
    num_rows, num_columns = rows.shape
    if num_rows < 2:
        # Too few samples for a histogram: exact moments, every quantile set to the mean.
        mean = np.mean(rows, axis=0)
        out = {
            "min": np.min(rows, axis=0),
            "max": np.max(rows, axis=0),
            "mean": mean,
            "std": np.std(rows, axis=0),
            "count": np.array([num_rows]),
        }
        for key in QUANTILE_KEYS if quantiles else ():
            out[key] = mean.copy()
        return out

    rows = rows.astype(np.result_type(rows.dtype, np.float32), copy=False)
    mean = np.mean(rows, axis=0)
    mean_of_squares = np.mean(rows**2, axis=0)
    col_min = np.min(rows, axis=0)
    col_max = np.max(rows, axis=0)
    std = np.sqrt(np.maximum(0, mean_of_squares - mean**2))
    if not quantiles:
        return {"min": col_min, "max": col_max, "mean": mean, "std": std, "count": np.array([num_rows])}

    quantiles: list[list] = [[] for _ in QUANTILES]
    for column in range(num_columns):
        edges = np.linspace(col_min[column] - 1e-10, col_max[column] + 1e-10, NUM_QUANTILE_BINS + 1)
        hist = np.zeros(NUM_QUANTILE_BINS) + np.histogram(rows[:, column], bins=edges)[0]
        for qi, q in enumerate(QUANTILES):
            quantiles[qi].append(_histogram_quantile(hist, edges, q * num_rows))

    out = {"min": col_min, "max": col_max, "mean": mean, "std": std, "count": np.array([num_rows])}
    for key, values in zip(QUANTILE_KEYS, quantiles, strict=True):
        out[key] = np.array(values)
    return out


def numeric_stats(values: np.ndarray, quantiles: bool = True) -> dict[str, np.ndarray]:
    """Statistics of one numeric feature over an episode's frames.

    ``values``: (T,) for a scalar feature (stats of shape (1,)) or (T, ..., D) (stats over the last axis, (D,)).
    ``quantiles=False`` leaves out q01 ... q99 (the histogram pass); the other statistics are the same numbers.
    """
    values = np.asarray(values)
    if values.ndim == 0 or values.shape[0] == 0:
        raise StatsError(f"numeric feature values must have a non-empty frame axis, got shape {values.shape}")
    if values.dtype.kind == "f" and not np.all(np.isfinite(values)):
        raise StatsError(f"numeric feature values hold non-finite entries (NaN or inf), shape {values.shape}")
    if values.ndim == 1:
        out = _column_stats(values.reshape(-1, 1), quantiles)
        return {key: value if key == "count" else value.reshape(1) for key, value in out.items()}
    num_frames = values.shape[0]
    if num_frames < 2:
        # LeRobot reduces a single frame over axis 0 only, keeping the trailing shape.
        out = {name: reduce(values, axis=0) for name, reduce in (("min", np.min), ("max", np.max))}
        out.update(mean=np.mean(values, axis=0), std=np.std(values, axis=0), count=np.array([num_frames]))
        for key in QUANTILE_KEYS if quantiles else ():
            out[key] = out["mean"].copy()
        return out
    out = _column_stats(values.reshape(-1, values.shape[-1]), quantiles)
    out["count"] = np.array([num_frames])
    return out


def image_stats_from_samples(samples_chw: np.ndarray, is_depth_map: bool = False) -> dict[str, np.ndarray]:
    """Per-channel statistics of already sampled and strided frames.

    ``samples_chw``: (S, C, h, w) uint8. Returns stats of shape (C, 1, 1) in [0, 1] (raw units for depth) and
    ``count`` = [S].
    """
    samples_chw = np.asarray(samples_chw)
    if samples_chw.ndim != 4:
        raise StatsError(f"sampled frames must be (S, C, H, W), got shape {samples_chw.shape}")
    num_samples, channels = samples_chw.shape[:2]
    pixels = samples_chw.transpose(0, 2, 3, 1).reshape(-1, channels)
    raw = _column_stats(pixels)
    scale = 1.0 if is_depth_map else 255.0
    out = {}
    for key, value in raw.items():
        if key == "count":
            out[key] = np.array([num_samples])
        else:
            out[key] = value.reshape(-1, 1, 1) / scale
    return out


def image_stats(frames_hwc: np.ndarray | Sequence[np.ndarray], is_depth_map: bool = False) -> dict[str, np.ndarray]:
    """Statistics of one camera over an episode: ``frames_hwc`` (T, H, W, C) uint8 (or a list of (H, W, C))."""
    num_frames = len(frames_hwc)
    if num_frames == 0:
        raise StatsError("camera feature has no frames")
    picked = []
    for i in image_sample_indices(num_frames):
        frame = np.asarray(frames_hwc[int(i)])
        if frame.ndim != 3 or (frame.dtype != np.uint8 and not is_depth_map):
            raise StatsError(f"camera frame {int(i)}: expected (H, W, C) uint8, got {frame.dtype} of shape {frame.shape}")
        picked.append(downsample_for_stats(frame))
    return image_stats_from_samples(np.stack(picked), is_depth_map=is_depth_map)


def _sampled_frames(frames_hwc, is_depth_map: bool) -> np.ndarray:
    """The frames (and pixels) LeRobot's image statistics read: (S, h, w, C), sampled in time, strided in space."""
    num_frames = len(frames_hwc)
    if num_frames == 0:
        raise StatsError("camera feature has no frames")
    indices = image_sample_indices(num_frames)
    if isinstance(frames_hwc, np.ndarray):
        if frames_hwc.ndim != 4 or (frames_hwc.dtype != np.uint8 and not is_depth_map):
            raise StatsError(f"camera frames: expected (T, H, W, C) uint8, got {frames_hwc.dtype} {frames_hwc.shape}")
        picked = frames_hwc[indices]
    else:
        picked = []
        for i in indices:
            frame = np.asarray(frames_hwc[int(i)])
            if frame.ndim != 3 or (frame.dtype != np.uint8 and not is_depth_map):
                raise StatsError(
                    f"camera frame {int(i)}: expected (H, W, C) uint8, got {frame.dtype} of shape {frame.shape}"
                )
            picked.append(frame)
        picked = np.stack(picked)
    height, width = picked.shape[1:3]
    if max(height, width) >= _DOWNSAMPLE_THRESHOLD_PX:
        factor = int((width if width > height else height) / _DOWNSAMPLE_TARGET_PX)
        picked = picked[:, ::factor, ::factor]
    return picked


def image_moments(frames_hwc: np.ndarray | Sequence[np.ndarray], is_depth_map: bool = False) -> dict[str, np.ndarray]:
    """``min``, ``max``, ``mean``, ``std`` (each (C, 1, 1), in [0, 1]) and ``count`` of one camera over an episode.

    The same frames and pixels as :func:`image_stats` (LeRobot's sampling), without its quantiles: uint8 frames are
    reduced through a 256-bin count per channel, so every moment is exact (integer sums, one rounding), where
    :func:`image_stats` rounds in float32 (they agree to about 1e-7). Depth maps: float64 reductions, raw units.
    """
    picked = _sampled_frames(frames_hwc, is_depth_map)
    channels = picked.shape[-1]
    out: dict[str, list] = {"min": [], "max": [], "mean": [], "std": []}
    if picked.dtype == np.uint8:
        levels = np.arange(256, dtype=np.int64)
        for channel in range(channels):
            counts = np.bincount(picked[..., channel].ravel(), minlength=256).astype(np.int64)
            present = np.flatnonzero(counts)
            total, first, second = int(counts.sum()), int(counts @ levels), int(counts @ (levels * levels))
            out["min"].append(present[0] / 255.0)
            out["max"].append(present[-1] / 255.0)
            out["mean"].append(first / total / 255.0)
            # Population variance from exact integer sums: (N * sum v^2 - (sum v)^2) / N^2.
            out["std"].append(np.sqrt((total * second - first * first) / (total * total)) / 255.0)
    else:
        scale = 1.0 if is_depth_map else 255.0
        pixels = picked.reshape(-1, channels).astype(np.float64)
        out["min"] = list(pixels.min(axis=0) / scale)
        out["max"] = list(pixels.max(axis=0) / scale)
        out["mean"] = list(pixels.mean(axis=0) / scale)
        out["std"] = list(pixels.std(axis=0) / scale)
    result = {key: np.asarray(values, dtype=np.float64).reshape(channels, 1, 1) for key, values in out.items()}
    result["count"] = np.array([picked.shape[0]])
    return result


# --------------------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------------------


def compute_episode_stats(
    episode: Mapping[str, np.ndarray], features: Mapping[str, Mapping], quantiles: bool = True
) -> dict:
    """Per-feature statistics of one episode, as LeRobot stores them in ``stats/<feature>/<stat>``.

    Args:
      episode: ``{feature: values}``; numeric features (T,) or (T, D); image / video features (T, H, W, C) uint8
        frames (a list of (H, W, C) frames works too). String features are skipped.
      features: the dataset's feature dict (``info.json["features"]``); every episode key must be declared.
      quantiles: False is the fast path (what normalisation needs): no q01 ... q99, and cameras reduced by
        :func:`image_moments` (exact 256-bin counts, same frames and pixels) instead of LeRobot's histograms;
        min/max/mean/std/count agree with the default path to about 1e-7. The writer keeps the default.

    Returns:
      ``{feature: {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}}`` of numpy arrays,
      in the order of ``episode``.
    """
    out: dict[str, dict[str, np.ndarray]] = {}
    for key, values in episode.items():
        if key not in features:
            raise StatsError(f"episode feature {key!r} is not declared in features {sorted(features)}")
        dtype = features[key]["dtype"]
        if dtype in NON_NUMERIC_DTYPES:
            continue
        if dtype in VISUAL_DTYPES:
            frames = values if isinstance(values, np.ndarray) else list(values)
            if isinstance(frames, np.ndarray) and (frames.ndim != 4 or frames.dtype != np.uint8):
                raise StatsError(
                    f"camera feature {key!r}: expected (T, H, W, C) uint8 frames, got {frames.shape} {frames.dtype}"
                )
            is_depth = bool((features[key].get("info") or {}).get("is_depth_map", False))
            try:
                out[key] = (image_stats if quantiles else image_moments)(frames, is_depth_map=is_depth)
            except StatsError as error:
                raise StatsError(f"camera feature {key!r}: {error}") from error
        else:
            array = np.asarray(values)
            if not (np.issubdtype(array.dtype, np.number) or array.dtype == np.bool_):
                raise StatsError(f"feature {key!r}: expected numeric values, got dtype {array.dtype}")
            try:
                out[key] = numeric_stats(array, quantiles)
            except StatsError as error:
                raise StatsError(f"feature {key!r}: {error}") from error
    return out


def _aggregate_feature(per_episode: list[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    means = np.stack([np.asarray(s["mean"]) for s in per_episode])
    variances = np.stack([np.asarray(s["std"]) ** 2 for s in per_episode])
    counts = np.stack([np.asarray(s["count"]) for s in per_episode])
    total_count = counts.sum(axis=0)
    while counts.ndim < means.ndim:
        counts = np.expand_dims(counts, axis=-1)
    total_mean = (means * counts).sum(axis=0) / total_count
    total_variance = ((variances + (means - total_mean) ** 2) * counts).sum(axis=0) / total_count
    out = {
        "min": np.min(np.stack([np.asarray(s["min"]) for s in per_episode]), axis=0),
        "max": np.max(np.stack([np.asarray(s["max"]) for s in per_episode]), axis=0),
        "mean": total_mean,
        "std": np.sqrt(total_variance),
        "count": total_count,
    }
    quantile_keys = [k for k in per_episode[0] if k.startswith("q") and k[1:].isdigit()]
    for key in quantile_keys:
        if all(key in s for s in per_episode):
            out[key] = (np.stack([np.asarray(s[key]) for s in per_episode]) * counts).sum(axis=0) / total_count
    return out


def _check_stats_shapes(stats_list: Sequence[Mapping[str, Mapping]]) -> None:
    for position, stats in enumerate(stats_list):
        for feature, feature_stats in stats.items():
            for name in ("min", "max", "mean", "std", "count"):
                if name not in feature_stats:
                    raise StatsError(f"stats[{position}][{feature!r}] lacks {name!r}")
            for name, value in feature_stats.items():
                array = np.asarray(value)
                if array.ndim == 0:
                    raise StatsError(f"stats[{position}][{feature!r}][{name!r}] must be at least 1-D")
                if name == "count" and array.shape != (1,):
                    raise StatsError(f"stats[{position}][{feature!r}]['count'] must have shape (1,), got {array.shape}")


def aggregate_stats(stats_list: Sequence[Mapping[str, Mapping]]) -> dict[str, dict[str, np.ndarray]]:
    """Combine statistics of several episodes (or datasets) into one, per feature present in any of them.

    Keys come out in first-seen order. Quantiles present in every input are count-weighted averages (LeRobot's
    approximation, not the quantiles of the pooled data).
    """
    if len(stats_list) == 0:
        raise StatsError("aggregate_stats needs at least one stats dict")
    _check_stats_shapes(stats_list)
    keys: dict[str, None] = {}
    for stats in stats_list:
        keys.update(dict.fromkeys(stats))
    return {key: _aggregate_feature([s[key] for s in stats_list if key in s]) for key in keys}


def stats_to_json(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict:
    """``{feature: {stat: array}}`` -> ``{feature: {stat: nested list}}`` (JSON-serialisable)."""
    return {
        feature: {name: np.asarray(value).tolist() for name, value in feature_stats.items()}
        for feature, feature_stats in stats.items()
    }


def stats_from_json(data: Mapping, source: str = "stats") -> dict[str, dict[str, np.ndarray]]:
    """Inverse of :func:`stats_to_json`: nested lists -> numpy arrays (int64 ``count``, float64 otherwise)."""
    if not isinstance(data, Mapping):
        raise StatsError(f"{source}: expected a JSON object {{feature: {{stat: list}}}}, got {type(data).__name__}")
    out: dict[str, dict[str, np.ndarray]] = {}
    for feature, feature_stats in data.items():
        if not isinstance(feature_stats, Mapping):
            raise StatsError(f"{source}: feature {feature!r} must map stat names to lists, got {feature_stats!r:.80}")
        converted = {}
        for name, value in feature_stats.items():
            try:
                array = np.asarray(value, dtype=np.int64 if name == "count" else np.float64)
            except (TypeError, ValueError) as err:
                raise StatsError(f"{source}: {feature!r}/{name!r} is not a (nested) list of numbers: {err}") from err
            converted[name] = np.atleast_1d(array)
        for name in ("mean", "std"):
            if name not in converted:
                raise StatsError(f"{source}: feature {feature!r} lacks the {name!r} statistic")
        if converted["mean"].shape != converted["std"].shape:
            raise StatsError(
                f"{source}: feature {feature!r} has mean of shape {converted['mean'].shape} "
                f"but std of shape {converted['std'].shape}"
            )
        out[feature] = converted
    return check_finite_stats(out, source)


def check_finite_stats(stats: Mapping[str, Mapping[str, np.ndarray]], source: str = "stats") -> dict:
    """``stats`` itself, or StatsError naming the first feature/statistic that holds NaN or inf."""
    for feature, feature_stats in stats.items():
        for name, value in feature_stats.items():
            array = np.asarray(value)
            if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
                raise StatsError(f"{source}: {feature!r}/{name!r} is not finite ({array.tolist()}); expected finite "
                                 "numbers")
    return dict(stats)


def save_norm_stats(path: str | os.PathLike, stats: Mapping[str, Mapping[str, np.ndarray]]) -> Path:
    """Write ``stats`` as plain JSON (``{feature: {stat: nested list}}``, indent 4), atomically."""
    path = Path(path)
    payload = stats_to_json(stats)
    for feature, feature_stats in payload.items():
        for name, value in feature_stats.items():
            flat = np.asarray(value, dtype=np.float64).ravel()
            if not np.all(np.isfinite(flat)):
                raise StatsError(f"cannot save {path}: {feature!r}/{name!r} holds non-finite values {value}")
    atomic_write_json(path, payload)
    return path


def load_norm_stats(path: str | os.PathLike) -> dict[str, dict[str, np.ndarray]]:
    """Read a file written by :func:`save_norm_stats` (or a LeRobot ``meta/stats.json``)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise StatsError(f"norm stats file {path} does not exist") from err
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise StatsError(f"norm stats file {path} is not valid JSON: {err}") from err
    return stats_from_json(data, source=str(path))


__all__ = [
    "QUANTILES",
    "QUANTILE_KEYS",
    "STAT_KEYS",
    "StatsError",
    "aggregate_stats",
    "check_finite_stats",
    "compute_episode_stats",
    "downsample_for_stats",
    "image_sample_indices",
    "image_stats",
    "image_moments",
    "image_stats_from_samples",
    "load_norm_stats",
    "num_image_samples",
    "numeric_stats",
    "save_norm_stats",
    "stats_from_json",
    "stats_to_json",
]
