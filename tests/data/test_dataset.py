"""Reading LeRobotDataset folders: metadata, items, action chunks, the episode fast path, v3.0 / v2.1 / images.

The tiny datasets are described in conftest.py: each camera frame's colour encodes its (episode, frame), so a
frame taken from the wrong place in a concatenated mp4 is caught.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

import jaxact.data
import jaxact.data.video as video
from conftest import (
    FPS, HEIGHT, LENGTHS, TASKS, EPISODE_TASK, TOP, WIDTH, WRIST,
    action_values, frame_image, nearest_code, reward_values, state_values,
)
from jaxact.data import open_dataset


def _expected_rows():
    """(episode_index, frame_index) of every global row."""
    return [(e, f) for e, n in enumerate(LENGTHS) for f in range(n)]


def _global_stats(values_fn):
    values = np.concatenate([values_fn(e, n) for e, n in enumerate(LENGTHS)]).astype(np.float64)
    return values.mean(0), values.std(0), values.min(0), values.max(0)


@pytest.fixture(params=["v3", "v21"])
def video_dataset(request, tiny_v3, tiny_v21):
    root = tiny_v3 if request.param == "v3" else tiny_v21
    with open_dataset(root) as ds:
        yield ds


def test_metadata(video_dataset):
    ds = video_dataset
    assert ds.version in ("v3.0", "v2.1")
    assert ds.fps == FPS
    assert ds.robot_type == "so101_follower"
    assert ds.camera_keys == (TOP, WRIST)
    assert ds.features["observation.state"]["shape"] == [6]
    assert ds.num_frames == sum(LENGTHS) == len(ds)
    assert ds.num_episodes == len(LENGTHS)
    np.testing.assert_array_equal(ds.episode_indices, [0, 1, 2])
    np.testing.assert_array_equal(ds.episode_lengths, LENGTHS)
    assert [ds.episode_length(e) for e in range(3)] == list(LENGTHS)
    assert [ds.episode_task(e) for e in range(3)] == [TASKS[t] for t in EPISODE_TASK]
    assert ds.tasks == dict(enumerate(TASKS))


def test_stats(video_dataset):
    """v3.0 reads meta/stats.json; v2.1 aggregates episodes_stats.jsonl; both equal the pooled numbers."""
    for key, values_fn in (("observation.state", state_values), ("action", action_values)):
        mean, std, low, high = _global_stats(values_fn)
        stats = video_dataset.stats[key]
        np.testing.assert_allclose(stats["mean"], mean, rtol=1e-6)
        np.testing.assert_allclose(stats["std"], std, rtol=1e-6)
        np.testing.assert_allclose(stats["min"], low)
        np.testing.assert_allclose(stats["max"], high)
        np.testing.assert_array_equal(stats["count"], [sum(LENGTHS)])


def test_get_returns_lerobot_item_at_every_row(video_dataset):
    ds = video_dataset
    horizon = 4
    for index, (episode, frame) in enumerate(_expected_rows()):
        item = ds.get(index, action_horizon=horizon)
        length = LENGTHS[episode]
        assert int(item["index"]) == index
        assert int(item["episode_index"]) == episode and int(item["frame_index"]) == frame
        assert item["timestamp"] == np.float32(frame / FPS)
        assert item["task"] == TASKS[EPISODE_TASK[episode]]
        assert item["observation.state"].dtype == np.float32 and item["observation.state"].shape == (6,)
        np.testing.assert_array_equal(item["observation.state"], state_values(episode, length)[frame])
        steps = frame + np.arange(horizon)
        np.testing.assert_array_equal(item["action"], action_values(episode, length)[np.minimum(steps, length - 1)])
        assert item["action"].shape == (horizon, 6)
        np.testing.assert_array_equal(item["action_is_pad"], steps >= length)
        assert item["next.reward"] == reward_values(episode, length)[frame]
        for key in (TOP, WRIST):
            image = item[key]
            assert image.dtype == np.uint8 and image.shape == (HEIGHT, WIDTH, 3)
            assert nearest_code(image) == (episode, frame), (key, index)
            assert np.abs(image.astype(int) - frame_image(episode, frame, key)).mean() < 4


def test_get_without_horizon_and_index_errors(video_dataset):
    ds = video_dataset
    item = ds.get(7)
    assert item["action"].shape == (6,) and "action_is_pad" not in item
    np.testing.assert_array_equal(ds[7]["observation.state"], item["observation.state"])
    np.testing.assert_array_equal(ds.get(-1)["observation.state"], state_values(2, 4)[3])
    with pytest.raises(IndexError, match="index 15 is out of range .* 15 frames"):
        ds.get(15)
    with pytest.raises(KeyError, match="episode_index 7 is not in"):
        ds.episode_length(7)
    with pytest.raises(KeyError, match="'observation.images.side' is not a camera"):
        next(ds.iter_episode_frames(0, "observation.images.side"))


def test_iter_episode_frames_equals_random_access(video_dataset):
    ds = video_dataset
    for episode, key in itertools.product(range(3), (TOP, WRIST)):
        frames = list(ds.iter_episode_frames(episode, key))
        assert len(frames) == LENGTHS[episode]
        start = sum(LENGTHS[:episode])
        for frame_index, frame in enumerate(frames):
            np.testing.assert_array_equal(frame, ds.get(start + frame_index)[key])
            assert nearest_code(frame) == (episode, frame_index)


def test_iter_episode_frames_resizes_while_decoding(video_dataset):
    frames = list(video_dataset.iter_episode_frames(1, TOP, size=(12, 16)))
    assert [f.shape for f in frames] == [(12, 16, 3)] * LENGTHS[1]
    assert [nearest_code(f) for f in frames] == [(1, f) for f in range(LENGTHS[1])]


def test_iterations_over_one_file_may_interleave(tiny_v3):
    """Two episodes of the same concatenated mp4 iterated in lockstep, with random access in between."""
    with open_dataset(tiny_v3) as ds:
        first, second = ds.iter_episode_frames(1, WRIST), ds.iter_episode_frames(2, WRIST)
        for frame_index, (a, b) in enumerate(zip(first, second)):
            assert nearest_code(ds.get(frame_index)[WRIST]) == (0, frame_index)
            assert nearest_code(a) == (1, frame_index) and nearest_code(b) == (2, frame_index)


def test_iter_episode_frames_seeks_once(tiny_v3, monkeypatch):
    """The fast path seeks once per episode and decodes forward; it never seeks per frame."""
    seeks = []
    real_open = video._open

    class CountingContainer:
        def __init__(self, container):
            self._container = container

        def seek(self, *args, **kwargs):
            seeks.append(args)
            return self._container.seek(*args, **kwargs)

        def __getattr__(self, name):
            return getattr(self._container, name)

    def counting_open(path, threads=None):
        container, stream = real_open(path, threads)
        return CountingContainer(container), stream

    monkeypatch.setattr(video, "_open", counting_open)
    ds = open_dataset(tiny_v3)
    seeks.clear()
    frames = list(ds.iter_episode_frames(1, TOP))
    assert len(frames) == LENGTHS[1] and len(seeks) == 1
    # The loader's path (straight into the cache) too.
    assert ds.decode_episode_frames(1, TOP, np.zeros((LENGTHS[1], HEIGHT, WIDTH, 3), np.uint8), threads=1) == LENGTHS[1]
    assert len(seeks) == 2 and seeks[1] == seeks[0]
    # The seek targets the episode's first frame inside the file: from_timestamp 0.6 s, minus one tick.
    container, stream = real_open(ds._video_file[TOP][1])
    assert seeks[0][0] == round(0.6 / stream.time_base) - 1
    container.close()


def test_episode_columns(video_dataset):
    columns = video_dataset.episode_columns(1)
    assert set(columns) == {"observation.state", "action", "next.reward", "timestamp", "frame_index",
                            "episode_index", "index", "task_index"}
    np.testing.assert_array_equal(columns["observation.state"], state_values(1, 5))
    np.testing.assert_array_equal(columns["action"], action_values(1, 5))
    np.testing.assert_array_equal(columns["index"], np.arange(6, 11))
    np.testing.assert_array_equal(columns["frame_index"], np.arange(5))
    assert columns["timestamp"].dtype == np.float32 and columns["action"].shape == (5, 6)
    with pytest.raises(ValueError, match="read-only"):
        columns["action"][0, 0] = 1.0


def test_v3_video_spans_follow_each_camera_own_files(tiny_v3):
    """Each camera's chunk/file and from_timestamp come from its own metadata columns, not the data's."""
    ds = open_dataset(tiny_v3)
    assert [p.name for p in ds._video_file[WRIST]] == ["file-000.mp4", "file-001.mp4", "file-001.mp4"]
    assert [p.name for p in ds._video_file[TOP]] == ["file-000.mp4"] * 3
    assert [p.name for p in ds._episode_data_file] == ["file-000.parquet", "file-000.parquet", "file-001.parquet"]
    np.testing.assert_allclose(ds._from_timestamp[TOP], [0.0, 0.6, 1.1])
    np.testing.assert_allclose(ds._from_timestamp[WRIST], [0.0, 0.0, 0.5])


def test_v3_stats_rebuilt_from_episode_metadata_when_stats_json_is_absent(v3_copy):
    (v3_copy / "meta" / "stats.json").unlink()
    ds = open_dataset(v3_copy)
    mean, std, low, high = _global_stats(state_values)
    np.testing.assert_allclose(ds.stats["observation.state"]["mean"], mean, rtol=1e-6)
    np.testing.assert_allclose(ds.stats["observation.state"]["std"], std, rtol=1e-6)
    np.testing.assert_array_equal(ds.stats["observation.state"]["count"], [sum(LENGTHS)])


def test_v21_stats_fall_back_to_stats_json(v21_copy):
    (v21_copy / "meta" / "episodes_stats.jsonl").unlink()
    (v21_copy / "meta" / "stats.json").write_text('{"action": {"mean": [1.0], "std": [2.0], "count": [3]}}')
    ds = open_dataset(v21_copy)
    assert set(ds.stats) == {"action"}
    np.testing.assert_array_equal(ds.stats["action"]["std"], [2.0])


def test_image_features(tiny_v3_images):
    """Image features: PNG bytes in the parquet, decoded losslessly; same API as video cameras."""
    ds = open_dataset(tiny_v3_images)
    assert ds.camera_keys == (TOP,) and ds.image_keys == (TOP,) and ds.video_keys == ()
    for index, (episode, frame) in enumerate(_expected_rows()):
        item = ds.get(index, action_horizon=2)
        np.testing.assert_array_equal(item[TOP], frame_image(episode, frame, TOP))
    for episode in range(3):
        frames = list(ds.iter_episode_frames(episode, TOP))
        np.testing.assert_array_equal(np.stack(frames), [frame_image(episode, f, TOP) for f in range(LENGTHS[episode])])
        small = list(ds.iter_episode_frames(episode, TOP, size=(12, 16)))
        assert small[0].shape == (12, 16, 3)
        np.testing.assert_allclose(small[0].reshape(-1, 3).mean(0), frame_image(episode, 0, TOP)[0, 0], atol=1)


@pytest.mark.parametrize("version", ["v3", "v21"])
def test_info_json_path_templates_are_followed(version, request):
    """Files live wherever info.json's data_path / video_path templates put them, not only at the defaults."""
    root = request.getfixturevalue("v3_copy" if version == "v3" else "v21_copy")
    info_path = root / "meta/info.json"
    info = json.loads(info_path.read_text())
    with open_dataset(root) as ds:
        before = [ds.get(i, action_horizon=3) for i in range(ds.num_frames)]
        moves = {}  # old file -> new file, per the new templates
        if version == "v3":
            templates = {"data_path": "tables/c{chunk_index}/part{file_index}.parquet",
                         "video_path": "media/{video_key}/c{chunk_index}_f{file_index}.mp4"}
            for old in (root / "data").rglob("*.parquet"):
                chunk, file = int(old.parent.name.split("-")[1]), int(old.stem.split("-")[1])
                moves[old] = root / templates["data_path"].format(chunk_index=chunk, file_index=file)
            for old in (root / "videos").rglob("*.mp4"):
                chunk, file = int(old.parent.name.split("-")[1]), int(old.stem.split("-")[1])
                moves[old] = root / templates["video_path"].format(
                    video_key=old.parent.parent.name, chunk_index=chunk, file_index=file)
        else:
            templates = {"data_path": "tables/{episode_chunk}/ep{episode_index}.parquet",
                         "video_path": "media/{video_key}/{episode_chunk}/ep{episode_index}.mp4"}
            for old in (root / "data").rglob("*.parquet"):
                episode = int(old.stem.split("_")[1])
                moves[old] = root / templates["data_path"].format(episode_chunk=0, episode_index=episode)
            for old in (root / "videos").rglob("*.mp4"):
                episode = int(old.stem.split("_")[1])
                moves[old] = root / templates["video_path"].format(
                    video_key=old.parent.name, episode_chunk=0, episode_index=episode)
    assert len(moves) >= 4
    for old, new in moves.items():
        new.parent.mkdir(parents=True, exist_ok=True)
        old.rename(new)
    info.update(templates)
    info_path.write_text(json.dumps(info, indent=4))
    with open_dataset(root) as ds:
        for index, expected in enumerate(before):
            item = ds.get(index, action_horizon=3)
            for key, value in expected.items():
                np.testing.assert_array_equal(item[key], value, err_msg=f"{version} {key} {index}")


def test_package_exports():
    assert jaxact.data.open_dataset is open_dataset
    assert issubclass(jaxact.data.DatasetError, ValueError)
    assert issubclass(jaxact.data.FrameTimestampError, jaxact.data.DatasetError)


# ------------------------------------------------------------------------------------------------------------
# Golden fixtures: datasets written by the real lerobot (0.6.1 v3.0, 0.3.3 v2.1) and every item lerobot
# returned for them (tests/fixtures/README.md). Frames must equal lerobot's decoding exactly, as uint8.
# ------------------------------------------------------------------------------------------------------------

GOLDEN_ROOT = Path(__file__).resolve().parents[1] / "fixtures" / "datasets"
GOLDEN = ("lerobot06_v30_av1", "lerobot06_v30_h264", "lerobot06_v30_images", "lerobot06_v30_rollover", "lerobot03_v21")


def _golden(name):
    root = GOLDEN_ROOT / name
    return root, np.load(root / "golden_items.npz"), json.loads((root / "golden_meta.json").read_text())


@pytest.mark.parametrize("name", GOLDEN)
def test_golden_items_equal_lerobot(name):
    root, golden, meta = _golden(name)
    horizon = len(meta["delta_timestamps"]["action"])
    with open_dataset(root) as ds:
        assert ds.version == meta["codebase_version"] and ds.fps == meta["fps"]
        assert ds.num_frames == meta["num_frames"] and ds.num_episodes == meta["num_episodes"]
        for index in range(ds.num_frames):
            item = ds.get(index, action_horizon=horizon)
            assert item["task"] == meta["item_tasks"][index]
            for key in golden.files:
                expected = golden[key][index]
                assert np.asarray(item[key]).dtype == expected.dtype, (key, index)
                np.testing.assert_array_equal(item[key], expected, err_msg=f"{name} {key} index {index}")


@pytest.mark.parametrize("name", GOLDEN)
def test_golden_episode_frames_equal_lerobot(name):
    """The sequential fast path gives the frames lerobot gives item by item."""
    root, golden, meta = _golden(name)
    with open_dataset(root) as ds:
        assert list(ds.camera_keys) == meta["camera_keys"]
        for key in ds.camera_keys:
            frames = [frame for e in ds.episode_indices for frame in ds.iter_episode_frames(e, key)]
            np.testing.assert_array_equal(np.stack(frames), golden[key], err_msg=f"{name} {key}")
        for episode in ds.episode_indices:
            columns = ds.episode_columns(episode)
            rows = golden["episode_index"] == episode
            np.testing.assert_array_equal(columns["observation.state"], golden["observation.state"][rows])
            np.testing.assert_array_equal(columns["action"], golden["action"][rows][:, 0])


@pytest.mark.parametrize("name", GOLDEN)
def test_golden_frames_decoded_into_an_array_equal_lerobot(name):
    """The loader's cache fill (one decoder thread, each frame converted straight into its row) gives lerobot's
    frames too, for video and image features."""
    root, golden, _ = _golden(name)
    with open_dataset(root) as ds:
        for key in ds.camera_keys:
            height, width = golden[key].shape[1:3]
            out = np.full((ds.num_frames, height, width, 3), 7, np.uint8)
            for episode, start, length in zip(ds.episode_indices, np.cumsum([0, *ds.episode_lengths[:-1]]),
                                              ds.episode_lengths):
                rows = out[start:start + length]
                assert ds.decode_episode_frames(episode, key, rows, threads=1) == length
            np.testing.assert_array_equal(out, golden[key], err_msg=f"{name} {key}")


def test_decode_episode_frames_resizes_stops_and_checks_the_array(video_dataset):
    ds = video_dataset
    out = np.zeros((LENGTHS[1], 12, 16, 3), np.uint8)
    assert ds.decode_episode_frames(1, TOP, out, size=(12, 16)) == LENGTHS[1]
    np.testing.assert_array_equal(out, np.stack(list(ds.iter_episode_frames(1, TOP, size=(12, 16)))))
    asked = []
    def stop_after_two():
        asked.append(1)
        return len(asked) > 2
    out[:] = 0
    assert ds.decode_episode_frames(1, TOP, out, size=(12, 16), stop=stop_after_two) == 2
    assert out[2:].max() == 0 and [nearest_code(f) for f in out[:2]] == [(1, 0), (1, 1)]
    with pytest.raises(jaxact.data.DatasetError, match="episode 1, frame 0 decodes to 12x16 .* expected 10x16"):
        ds.decode_episode_frames(1, TOP, np.zeros((LENGTHS[1], 10, 16, 3), np.uint8), size=(12, 16))
    with pytest.raises(ValueError, match=f"out must be uint8 \\({LENGTHS[1]}, h, w, 3\\)"):
        ds.decode_episode_frames(1, TOP, np.zeros((LENGTHS[1] + 1, HEIGHT, WIDTH, 3), np.uint8))


@pytest.mark.parametrize("name", GOLDEN)
def test_golden_metadata_and_stats_equal_lerobot(name):
    root, _, meta = _golden(name)
    with open_dataset(root) as ds:
        assert ds.robot_type == meta["robot_type"]
        assert ds.episode_lengths.tolist() == meta["episode_lengths"]
        assert [ds.episode_task(e) for e in ds.episode_indices] == meta["episode_tasks"]
        assert {str(k): v for k, v in ds.tasks.items()} == meta["tasks"]
        assert set(ds.stats) == set(meta["stats"])
        for feature, stats in meta["stats"].items():
            assert set(ds.stats[feature]) == set(stats), feature
            for stat, value in stats.items():
                np.testing.assert_allclose(ds.stats[feature][stat], value, rtol=1e-9, atol=0, err_msg=f"{feature}/{stat}")
        if ds.version == "v3.0":
            for position, row in enumerate(meta["episodes"]):
                for key in ds.video_keys:
                    assert ds._from_timestamp[key][position] == row[f"videos/{key}/from_timestamp"]
                    path = ds._video_file[key][position]
                    assert path.parent.name == f"chunk-{row[f'videos/{key}/chunk_index']:03d}"
                    assert path.name == f"file-{row[f'videos/{key}/file_index']:03d}.mp4"


def test_two_dimensional_feature_from_nested_lists(v3_copy):
    """A (2, 3) feature stored as list<list<float>> (the storage of datasets' Array2D) reads as (T, 2, 3)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    info_path = v3_copy / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["features"]["observation.effort"] = {"dtype": "float32", "shape": [2, 3], "names": None}
    info_path.write_text(json.dumps(info))
    for path in sorted((v3_copy / "data").glob("*/*.parquet")):
        table = pq.read_table(path)
        index = table.column("index").to_numpy()
        effort = [np.full((2, 3), i, np.float32) + np.arange(3) for i in index]
        table = table.append_column("observation.effort", pa.array([e.tolist() for e in effort],
                                                                   pa.list_(pa.list_(pa.float32()))))
        pq.write_table(table, path)
    ds = open_dataset(v3_copy)
    assert ds.get(7)["observation.effort"].shape == (2, 3)
    np.testing.assert_array_equal(ds.get(7)["observation.effort"], np.full((2, 3), 7.0) + np.arange(3))
    assert ds.episode_columns(2)["observation.effort"].shape == (4, 2, 3)


def test_resize_to_native_size_is_the_native_frame(tiny_v3):
    ds = open_dataset(tiny_v3)
    native = list(ds.iter_episode_frames(0, TOP))
    same = list(ds.iter_episode_frames(0, TOP, size=(HEIGHT, WIDTH)))
    np.testing.assert_array_equal(np.stack(native), np.stack(same))


def test_v20_layout_reads_stats_json(v21_copy):
    """v2.0: the v2.1 layout without episodes_stats.jsonl; its stats come from meta/stats.json."""
    info_path = v21_copy / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info["codebase_version"] = "v2.0"
    info_path.write_text(json.dumps(info))
    (v21_copy / "meta" / "episodes_stats.jsonl").unlink()
    (v21_copy / "meta" / "stats.json").write_text(json.dumps({"action": {"mean": [0.5] * 6, "std": [1.0] * 6}}))
    ds = open_dataset(v21_copy)
    assert ds.version == "v2.0" and ds.num_frames == sum(LENGTHS)
    np.testing.assert_array_equal(ds.stats["action"]["mean"], [0.5] * 6)
    assert nearest_code(ds.get(8)[WRIST]) == (1, 2)


def test_get_from_several_threads(tiny_v3):
    """Each thread decodes through its own open containers, so concurrent random access gives the same items."""
    from concurrent.futures import ThreadPoolExecutor

    ds = open_dataset(tiny_v3)
    expected = [ds.get(i)[WRIST] for i in range(ds.num_frames)]
    order = list(range(ds.num_frames)) * 4
    with ThreadPoolExecutor(4) as pool:
        frames = list(pool.map(lambda i: ds.get(i)[WRIST], order))
    for index, frame in zip(order, frames):
        np.testing.assert_array_equal(frame, expected[index])
    ds.close()
