"""jaxact.data.stats: LeRobot 0.6.1's per-episode statistics, their aggregation and the norm-stats JSON file."""

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from jaxact.data import stats
from jaxact.data.errors import DatasetError

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "datasets"
CAMERAS = ("observation.images.top", "observation.images.wrist")


def test_vector_stats_are_exact_moments_and_histogram_quantiles():
    rng = np.random.default_rng(0)
    values = rng.normal(3.0, 2.0, size=(400, 4)).astype(np.float32)
    out = stats.numeric_stats(values)

    assert set(out) == set(stats.STAT_KEYS)
    np.testing.assert_array_equal(out["min"], values.min(axis=0))
    np.testing.assert_array_equal(out["max"], values.max(axis=0))
    np.testing.assert_allclose(out["mean"], values.astype(np.float64).mean(axis=0), rtol=1e-6)
    np.testing.assert_allclose(out["std"], values.astype(np.float64).std(axis=0), rtol=1e-4)
    assert out["count"].tolist() == [400]
    bin_width = (values.max(axis=0) - values.min(axis=0)) / stats.NUM_QUANTILE_BINS
    for key, q in zip(stats.QUANTILE_KEYS, stats.QUANTILES):
        # The histogram quantile sits within one bin (plus the sample spacing) of the empirical one.
        lower = np.quantile(values, q, axis=0, method="lower")
        higher = np.quantile(values, q, axis=0, method="higher")
        assert np.all(out[key] >= lower - bin_width) and np.all(out[key] <= higher + bin_width), key
        assert out[key].shape == (4,)


def test_scalar_feature_gives_shape_one_stats_and_integer_data_uses_float64():
    frame_index = np.arange(10, dtype=np.int64)
    out = stats.numeric_stats(frame_index)
    assert {k: v.shape for k, v in out.items()} == {k: (1,) for k in stats.STAT_KEYS}
    assert out["mean"].dtype == np.float64 and out["mean"].tolist() == [4.5]
    assert out["std"].tolist() == pytest.approx([np.std(frame_index)])
    # Histogram quantile of the discrete values 0..9: the 5th sample (value 4) sits in the bin just above 4.
    assert 4.0 < out["q50"][0] < 4.01


def test_single_frame_episode_sets_every_quantile_to_the_mean():
    out = stats.numeric_stats(np.array([[1.0, -2.0, 5.0]], dtype=np.float32))
    assert out["std"].tolist() == [0.0, 0.0, 0.0] and out["count"].tolist() == [1]
    for key in stats.QUANTILE_KEYS:
        assert out[key].tolist() == [1.0, -2.0, 5.0]


def test_image_stats_are_per_channel_in_unit_range_with_sampled_frame_count():
    frames = np.zeros((12, 8, 10, 3), dtype=np.uint8)
    frames[..., 0] = 255
    frames[..., 1] = np.arange(12, dtype=np.uint8)[:, None, None] * 10
    out = stats.image_stats(frames)
    assert {k: v.shape for k, v in out.items() if k != "count"} == {k: (3, 1, 1) for k in stats.STAT_KEYS if k != "count"}
    assert out["count"].tolist() == [12]
    assert out["mean"][:, 0, 0].tolist() == pytest.approx([1.0, 55 / 255, 0.0], abs=1e-6)
    assert out["max"][:, 0, 0].tolist() == pytest.approx([1.0, 110 / 255, 0.0])
    assert out["min"][:, 0, 0].tolist() == pytest.approx([1.0, 0.0, 0.0])


@pytest.mark.parametrize("num_frames, expected", [(1, 1), (50, 50), (99, 99), (250, 100), (1000, 177),
                                                  (5000, 594), (20000, 1681), (10**6, 10000)])
def test_number_of_sampled_camera_frames_follows_lerobot(num_frames, expected):
    assert stats.num_image_samples(num_frames) == expected
    indices = stats.image_sample_indices(num_frames)
    assert len(indices) == expected and indices[0] == 0 and indices[-1] == num_frames - 1


def test_large_frames_are_strided_before_the_statistics():
    assert stats.downsample_for_stats(np.zeros((480, 640, 3), np.uint8)).shape == (3, 120, 160)
    assert stats.downsample_for_stats(np.zeros((299, 200, 3), np.uint8)).shape == (3, 299, 200)
    assert stats.downsample_for_stats(np.zeros((300, 100, 3), np.uint8)).shape == (3, 150, 50)


def _sampled_pixels_f64(frames):
    """LeRobot's image-stats pixels (sampled frames, strided when a side is >= 300 px) as float64 (N, 3)."""
    picked = np.stack([stats.downsample_for_stats(frames[i]) for i in stats.image_sample_indices(len(frames))])
    return picked.transpose(0, 2, 3, 1).reshape(-1, frames.shape[-1]).astype(np.float64)


@pytest.mark.parametrize("shape", [(337, 224, 224, 3), (120, 480, 640, 3), (7, 6, 8, 3), (1, 4, 5, 3)])
def test_fast_image_moments_are_exact_and_agree_with_the_lerobot_path(shape):
    rng = np.random.default_rng(sum(shape))
    frames = rng.integers(0, 256, shape, dtype=np.uint8)
    frames[..., 1] = 100 + frames[..., 1] // 16  # a channel of small spread (where float32 cancellation shows)
    frames[..., 2] = np.minimum(frames[..., 2], 200)
    fast = stats.image_moments(frames)
    pixels = _sampled_pixels_f64(frames) / 255.0
    assert sorted(fast) == ["count", "max", "mean", "min", "std"]
    assert {k: v.shape for k, v in fast.items()} == {"count": (1,), **{k: (3, 1, 1) for k in ("max", "mean", "min", "std")}}
    # Exact: the float64 moments of the very pixels LeRobot's path reads (to the reference's own rounding).
    np.testing.assert_allclose(fast["mean"].ravel(), pixels.mean(0), rtol=1e-9)
    np.testing.assert_allclose(fast["std"].ravel(), pixels.std(0), rtol=1e-9)
    lerobot_path = stats.image_stats(frames)
    assert fast["count"].tolist() == lerobot_path["count"].tolist() == [stats.num_image_samples(shape[0])]
    for key in ("min", "max"):
        np.testing.assert_allclose(fast[key], lerobot_path[key], rtol=0, atol=1e-7)  # float32 k/255 vs float64
    # The LeRobot path accumulates row by row in float32, as lerobot 0.6.1's stats (its stats.json values) do:
    # equal to 1e-6 for few pixels, but off by up to ~1e-2 at 5 M pixels per channel (337 frames of 224x224), within
    # the float32 bound of a naive sum (N * 2**-24 relative). The fast path is the exact value there.
    num_pixels = pixels.shape[0]
    tolerance = 1e-6 if num_pixels < 10_000 else num_pixels * 2.0**-24
    np.testing.assert_allclose(lerobot_path["mean"], fast["mean"], rtol=0, atol=tolerance)
    np.testing.assert_allclose(lerobot_path["std"], fast["std"], rtol=0, atol=tolerance)


def test_fast_path_of_compute_episode_stats_drops_only_the_quantiles():
    rng = np.random.default_rng(3)
    features = {"observation.state": {"dtype": "float32", "shape": [2]},
                "cam": {"dtype": "video", "shape": [16, 20, 3]}, "task": {"dtype": "string", "shape": [1]}}
    episode = {"observation.state": rng.normal(size=(30, 2)).astype(np.float32),
               "cam": rng.integers(0, 256, (30, 16, 20, 3), dtype=np.uint8), "task": ["x"] * 30}
    full = stats.compute_episode_stats(episode, features)
    fast = stats.compute_episode_stats(episode, features, quantiles=False)
    assert list(fast) == ["observation.state", "cam"]
    for key in fast:
        assert sorted(fast[key]) == ["count", "max", "mean", "min", "std"]
        for name in fast[key]:
            # cam std: the full path's float32 mean of squares over 9600 pixels is ~2e-5 off (the fast one is exact).
            np.testing.assert_allclose(fast[key][name], full[key][name], rtol=1e-4, atol=1e-7, err_msg=(key, name))
    for name in ("mean", "std", "min", "max"):  # numeric features: the very same computation
        np.testing.assert_array_equal(fast["observation.state"][name], full["observation.state"][name])
    with pytest.raises(stats.StatsError, match="expected \\(T, H, W, C\\) uint8"):
        stats.image_moments(np.zeros((3, 4, 4, 3), np.float32))


def test_aggregate_gives_pooled_moments_of_the_concatenated_data():
    rng = np.random.default_rng(1)
    episodes = [rng.normal(i, 1 + i, size=(n, 3)) for i, n in enumerate([5, 40, 17])]
    per_episode = [{"x": stats.numeric_stats(e)} for e in episodes]
    out = stats.aggregate_stats(per_episode)["x"]
    pooled = np.concatenate(episodes)
    np.testing.assert_allclose(out["mean"], pooled.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(out["std"], pooled.std(axis=0), rtol=1e-12)
    np.testing.assert_array_equal(out["min"], pooled.min(axis=0))
    np.testing.assert_array_equal(out["max"], pooled.max(axis=0))
    assert out["count"].tolist() == [62]
    weights = np.array([5, 40, 17])[:, None] / 62
    expected_q10 = (np.stack([s["x"]["q10"] for s in per_episode]) * weights).sum(axis=0)
    np.testing.assert_allclose(out["q10"], expected_q10, rtol=1e-12)


def test_aggregate_keeps_image_shapes_and_features_missing_from_some_inputs():
    a = {"cam": stats.image_stats(np.full((3, 4, 4, 3), 51, np.uint8)), "x": stats.numeric_stats(np.ones((2, 2)))}
    b = {"cam": stats.image_stats(np.full((5, 4, 4, 3), 102, np.uint8))}
    out = stats.aggregate_stats([a, b])
    assert list(out) == ["cam", "x"]
    assert out["cam"]["mean"].shape == (3, 1, 1)
    np.testing.assert_allclose(out["cam"]["mean"][:, 0, 0], (3 * 0.2 + 5 * 0.4) / 8)
    assert out["cam"]["count"].tolist() == [8] and out["x"]["count"].tolist() == [2]


def test_aggregate_rejects_malformed_input():
    with pytest.raises(DatasetError, match="at least one"):
        stats.aggregate_stats([])
    bad = {"x": {"min": np.zeros(2), "max": np.zeros(2), "mean": np.zeros(2), "std": np.zeros(2), "count": np.array([1, 2])}}
    with pytest.raises(DatasetError, match=r"'x'.*'count'.*shape \(1,\)"):
        stats.aggregate_stats([bad])


def _fixture_episodes(name):
    """Source values of B's fixture per episode, with the default columns as lerobot's writer builds them."""
    source = np.load(FIXTURES / "source_frames.npz")
    tasks = json.loads((FIXTURES / "source_tasks.json").read_text())
    fps = tasks["fps"]
    table = pq.read_table(FIXTURES / name / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    task_index = {"pick up the red cube": 0, "place the cube in the bin": 1}
    start = 0
    for row in table:
        length = row["length"]
        rows = slice(start, start + length)
        episode = {
            "observation.state": source["observation.state"][rows],
            "action": source["action"][rows],
            **{key: source[key][rows] for key in CAMERAS},
            "timestamp": np.arange(length) / fps,
            "frame_index": np.arange(length),
            "episode_index": np.full(length, row["episode_index"]),
            "index": np.arange(start, start + length),
            "task_index": np.full(length, task_index[tasks["episode_tasks"][row["episode_index"]]]),
        }
        yield row, episode
        start += length


def test_episode_stats_equal_the_ones_lerobot_wrote_for_the_same_frames():
    info = json.loads((FIXTURES / "lerobot06_v30_av1" / "meta" / "info.json").read_text())
    running = None
    for row, episode in _fixture_episodes("lerobot06_v30_av1"):
        computed = stats.compute_episode_stats(episode, info["features"])
        assert list(computed) == list(episode)
        for feature, feature_stats in computed.items():
            for name, value in feature_stats.items():
                assert np.asarray(value).tolist() == row[f"stats/{feature}/{name}"], (row["episode_index"], feature, name)
        # lerobot folds each saved episode into the running stats.json.
        running = computed if running is None else stats.aggregate_stats([running, computed])
    lerobot_stats = json.loads((FIXTURES / "lerobot06_v30_av1" / "meta" / "stats.json").read_text())
    assert stats.stats_to_json(running) == lerobot_stats


def test_compute_episode_stats_rejects_undeclared_features_and_bad_frames():
    features = {"x": {"dtype": "float32", "shape": [2]}, "cam": {"dtype": "video", "shape": [4, 4, 3]}}
    with pytest.raises(DatasetError, match="'y' is not declared"):
        stats.compute_episode_stats({"y": np.zeros((3, 2))}, features)
    with pytest.raises(DatasetError, match=r"'cam'.*\(T, H, W, C\) uint8"):
        stats.compute_episode_stats({"cam": np.zeros((3, 4, 4, 3), np.float32)}, features)
    with pytest.raises(DatasetError, match=r"'cam'.*frame 1: expected \(H, W, C\) uint8, got int64"):
        stats.compute_episode_stats({"cam": [np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4, 3), np.int64)]}, features)
    with pytest.raises(DatasetError, match=r"'x'.*non-finite"):
        stats.compute_episode_stats({"x": np.array([[0.0, 1.0], [np.inf, 2.0]])}, features)


def test_norm_stats_file_round_trips_and_is_plain_json(tmp_path):
    original = stats.compute_episode_stats(
        {"action": np.linspace(0, 1, 30, dtype=np.float32).reshape(10, 3), "cam": np.full((4, 2, 2, 3), 9, np.uint8)},
        {"action": {"dtype": "float32", "shape": [3]}, "cam": {"dtype": "video", "shape": [2, 2, 3]}},
    )
    path = stats.save_norm_stats(tmp_path / "norm_stats.json", original)
    raw = json.loads(path.read_text())
    assert raw["action"]["mean"] == np.asarray(original["action"]["mean"]).tolist()
    loaded = stats.load_norm_stats(path)
    for feature in original:
        for name, value in original[feature].items():
            np.testing.assert_array_equal(loaded[feature][name], value)
            assert loaded[feature][name].shape == np.asarray(value).shape
    assert loaded["cam"]["count"].dtype == np.int64


def test_norm_stats_errors_name_the_file_and_field(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        stats.load_norm_stats(tmp_path / "missing.json")
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    with pytest.raises(DatasetError, match="broken.json.*not valid JSON"):
        stats.load_norm_stats(broken)
    no_std = tmp_path / "no_std.json"
    no_std.write_text(json.dumps({"action": {"mean": [0.0]}}))
    with pytest.raises(DatasetError, match="no_std.json.*'action'.*'std'"):
        stats.load_norm_stats(no_std)
    with pytest.raises(DatasetError, match="non-finite"):
        stats.save_norm_stats(tmp_path / "nan.json", {"a": {"mean": np.array([np.nan]), "std": np.ones(1)}})
    assert not (tmp_path / "nan.json").exists()
