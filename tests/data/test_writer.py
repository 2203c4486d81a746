"""jaxact.data.DatasetWriter: v3.0 folders laid out as lerobot 0.6.1 writes them, read back by open_dataset."""

import json
import shutil
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxact.data import DatasetError, DatasetWriter, open_dataset, so101_features
from jaxact import files
from jaxact.data import writer as writer_module
from jaxact.features import SO101_MOTOR_FEATURE_NAMES

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "datasets"
CAMERAS = ("observation.images.top", "observation.images.wrist")
SOURCE = np.load(FIXTURES / "source_frames.npz")
SOURCE_META = json.loads((FIXTURES / "source_tasks.json").read_text())
EPISODES_FILE = "meta/episodes/chunk-000/file-000.parquet"
DATA_FILE = "data/chunk-000/file-000.parquet"


def write_fixture_source(root, camera_dtype="video", **create_kwargs) -> Path:
    """Record B's fixture content (3 episodes, 12/17/9 frames, 2 cameras) with jaxact's writer."""
    features = so101_features({"top": (48, 64), "wrist": (32, 48)})
    for key in CAMERAS:
        features[key]["dtype"] = camera_dtype
    episode_index = SOURCE["episode_index"]
    with DatasetWriter.create(root, fps=SOURCE_META["fps"], features=features,
                              robot_type=SOURCE_META["robot_type"], **create_kwargs) as writer:
        for i in range(len(episode_index)):
            frame = {key: SOURCE[key][i] for key in ("observation.state", "action", *CAMERAS)}
            writer.add_frame(frame, task=SOURCE_META["episode_tasks"][episode_index[i]])
            if i + 1 == len(episode_index) or episode_index[i + 1] != episode_index[i]:
                writer.save_episode()
    return Path(root)


def tiny_features():
    return {
        "observation.state": {"dtype": "float32", "shape": [2], "names": ["a", "b"]},
        "next.reward": {"dtype": "float32", "shape": [1], "names": None},
        "observation.images.cam": {"dtype": "video", "shape": [16, 16, 3], "names": ["height", "width", "channels"]},
    }


def tiny_frame(value=0.0):
    return {
        "observation.state": np.array([value, -value], np.float32),
        "next.reward": np.float32(value),
        "observation.images.cam": np.full((16, 16, 3), int(value * 10) % 256, np.uint8),
    }


def record(writer, lengths, task="reach"):
    for length in lengths:
        for t in range(length):
            writer.add_frame(tiny_frame(t), task=task)
        writer.save_episode()


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """B's fixture content written by jaxact, once per codec."""
    base = tmp_path_factory.mktemp("written")
    return {
        "lerobot06_v30_av1": write_fixture_source(base / "av1"),
        "lerobot06_v30_h264": write_fixture_source(base / "h264", video_codec="h264"),
        "lerobot06_v30_images": write_fixture_source(base / "images", camera_dtype="image"),
    }


@pytest.mark.parametrize("fixture", ["lerobot06_v30_av1", "lerobot06_v30_h264"])
def test_metadata_files_equal_lerobots_for_the_same_frames(written, fixture):
    ours, theirs = written[fixture], FIXTURES / fixture
    for name in ("meta/info.json", "meta/stats.json"):
        assert json.loads((ours / name).read_text()) == json.loads((theirs / name).read_text()), name
    # Every episode-metadata cell, video offsets and per-episode stats included.
    assert pq.read_table(ours / EPISODES_FILE).to_pylist() == pq.read_table(theirs / EPISODES_FILE).to_pylist()
    assert pq.read_table(ours / "meta/tasks.parquet").to_pylist() == pq.read_table(theirs / "meta/tasks.parquet").to_pylist()
    assert pq.read_table(ours / DATA_FILE).to_pylist() == pq.read_table(theirs / DATA_FILE).to_pylist()
    ours_files = sorted(p.relative_to(ours).as_posix() for p in ours.rglob("*") if p.is_file())
    theirs_files = sorted(p.relative_to(theirs).as_posix() for p in theirs.rglob("*") if p.is_file()
                          and not p.name.startswith("golden_"))
    assert ours_files == theirs_files
    assert (ours / "meta/info.json").read_text().startswith('{\n    "codebase_version": "v3.0",\n    "fps": 10,')


@pytest.mark.parametrize("relative", [DATA_FILE, EPISODES_FILE, "meta/tasks.parquet"])
def test_parquet_schemas_equal_lerobots_field_by_field(written, relative):
    ours = pq.ParquetFile(written["lerobot06_v30_av1"] / relative)
    theirs = pq.ParquetFile(FIXTURES / "lerobot06_v30_av1" / relative)
    assert ours.schema_arrow.names == theirs.schema_arrow.names
    assert [str(t) for t in ours.schema_arrow.types] == [str(t) for t in theirs.schema_arrow.types]
    assert ours.metadata.num_row_groups == theirs.metadata.num_row_groups
    assert [ours.metadata.row_group(i).num_rows for i in range(ours.metadata.num_row_groups)] == [
        theirs.metadata.row_group(i).num_rows for i in range(theirs.metadata.num_row_groups)]
    ours_meta, theirs_meta = ours.schema_arrow.metadata or {}, theirs.schema_arrow.metadata or {}
    assert set(ours_meta) == set(theirs_meta)
    for key in theirs_meta:
        ours_json, theirs_json = json.loads(ours_meta[key]), json.loads(theirs_meta[key])
        assert set(ours_json) == set(theirs_json)
        if key == b"huggingface":
            assert ours_json["info"] == theirs_json["info"]
            assert len(ours_json["fingerprint"]) == len(theirs_json["fingerprint"]) == 16
        if key == b"pandas":  # what pandas reads the index back from
            for field in ("index_columns", "column_indexes", "columns", "attributes", "pandas_version"):
                assert ours_json[field] == theirs_json[field], field


@pytest.mark.parametrize("fixture", ["lerobot06_v30_av1", "lerobot06_v30_h264"])
def test_open_dataset_reads_back_what_was_written(written, fixture):
    ds = open_dataset(written[fixture])
    golden = np.load(FIXTURES / fixture / "golden_items.npz")
    golden_meta = json.loads((FIXTURES / fixture / "golden_meta.json").read_text())
    assert (ds.version, ds.fps, ds.num_frames, ds.num_episodes) == ("v3.0", 10, 38, 3)
    assert ds.episode_lengths.tolist() == [12, 17, 9]
    for i in range(ds.num_frames):
        item = ds.get(i, action_horizon=5)
        for key in ("observation.state", "action", "action_is_pad", "timestamp", "frame_index", "episode_index", "index"):
            np.testing.assert_array_equal(np.asarray(item[key]), golden[key][i], err_msg=f"{key} at {i}")
        assert item["task"] == golden_meta["item_tasks"][i]
        for camera in CAMERAS:
            error = np.abs(item[camera].astype(np.int16) - SOURCE[camera][i].astype(np.int16)).mean()
            assert error < 6.0, (camera, i, error)  # lossy codec: mean error about 2 (AV1) to 4 (h264)


def test_frames_sit_at_from_timestamp_plus_timestamp_in_the_concatenated_mp4(written):
    root = written["lerobot06_v30_av1"]
    episodes = pq.read_table(root / EPISODES_FILE).to_pylist()
    for camera in CAMERAS:
        with av.open(str(root / f"videos/{camera}/chunk-000/file-000.mp4")) as container:
            stream = container.streams.video[0]
            pts_s = [float(frame.pts * stream.time_base) for frame in container.decode(stream)]
        expected = [row[f"videos/{camera}/from_timestamp"] + t / 10 for row in episodes for t in range(row["length"])]
        np.testing.assert_allclose(pts_s, expected, atol=1e-9)
        assert episodes[-1][f"videos/{camera}/to_timestamp"] == pytest.approx(3.8, abs=1e-12)


def test_rollover_puts_episodes_in_new_files_and_restarts_from_timestamp(tmp_path, monkeypatch):
    # Sizes measured in KiB instead of MiB so that tiny files cross the caps.
    monkeypatch.setattr(writer_module, "_MIB", 1024)
    root = tmp_path / "rollover"
    with DatasetWriter.create(root, fps=5, features=tiny_features(), video_codec="h264", chunks_size=2,
                              data_files_size_in_mb=0.001, video_files_size_in_mb=1000) as writer:
        record(writer, [4, 6, 3])
    rows = pq.read_table(root / EPISODES_FILE).to_pylist()
    assert [(r["data/chunk_index"], r["data/file_index"]) for r in rows] == [(0, 0), (0, 1), (1, 0)]
    for r in rows:
        assert pq.read_table(root / writer_module.DATA_PATH.format(
            chunk_index=r["data/chunk_index"], file_index=r["data/file_index"])).column("episode_index").to_pylist() == [
            r["episode_index"]] * r["length"]
    # 1000 KiB holds every mp4: one video file, episodes back to back.
    key = "videos/observation.images.cam"
    assert [(r[f"{key}/file_index"], r[f"{key}/from_timestamp"]) for r in rows] == [(0, 0.0), (0, 0.8), (0, 2.0)]

    root_small = tmp_path / "rollover_video"
    with DatasetWriter.create(root_small, fps=5, features=tiny_features(), video_codec="h264", chunks_size=2,
                              video_files_size_in_mb=0.5) as writer:
        record(writer, [4, 6, 3])
    rows = pq.read_table(root_small / EPISODES_FILE).to_pylist()
    assert [(r[f"{key}/chunk_index"], r[f"{key}/file_index"], r[f"{key}/from_timestamp"]) for r in rows] == [
        (0, 0, 0.0), (0, 1, 0.0), (1, 0, 0.0)]
    assert json.loads((root_small / "meta/info.json").read_text())["video_files_size_in_mb"] == 0.5
    ds = open_dataset(root_small)
    assert ds.num_frames == 13
    np.testing.assert_array_equal(ds.get(10)["observation.state"], [0.0, -0.0])
    assert ds.get(12)["observation.images.cam"].mean() == pytest.approx(20, abs=3)


def test_scalar_features_multi_task_episodes_and_tasks_parquet(tmp_path):
    root = tmp_path / "tasks"
    with DatasetWriter.create(root, fps=5, features=tiny_features(), video_codec="h264") as writer:
        for t, task in enumerate(["reach", "grasp", "reach"]):
            writer.add_frame(tiny_frame(t), task=task)
        writer.save_episode()
        writer.add_frame(tiny_frame(1), task="lift")
        writer.add_frame(tiny_frame(2), task="grasp")
        writer.save_episode()
        assert writer.tasks == {"reach": 0, "grasp": 1, "lift": 2}
    assert pq.read_table(root / "meta/tasks.parquet").to_pylist() == [
        {"task_index": 0, "task": "reach"}, {"task_index": 1, "task": "grasp"}, {"task_index": 2, "task": "lift"}]
    assert [r["tasks"] for r in pq.read_table(root / EPISODES_FILE).to_pylist()] == [["reach", "grasp"], ["lift", "grasp"]]
    data = pq.read_table(root / DATA_FILE)
    assert str(data.schema.field("next.reward").type) == "float"
    assert data.column("task_index").to_pylist() == [0, 1, 0, 2, 1]
    assert data.column("timestamp").to_pylist() == [np.float32(t / 5) for t in (0, 1, 2, 0, 1)]
    ds = open_dataset(root)
    assert [ds.get(i)["task"] for i in range(5)] == ["reach", "grasp", "reach", "lift", "grasp"]
    assert json.loads((root / "meta/info.json").read_text())["total_tasks"] == 3


def test_so101_features_layout():
    features = so101_features({"top": (480, 640), "observation.images.wrist": (240, 320)})
    assert list(features) == ["observation.state", "action", "observation.images.top", "observation.images.wrist"]
    for key in ("observation.state", "action"):
        assert features[key] == {"dtype": "float32", "shape": [6], "names": list(SO101_MOTOR_FEATURE_NAMES)}
    assert features["observation.images.top"] == {
        "dtype": "video", "shape": [480, 640, 3], "names": ["height", "width", "channels"]}
    with pytest.raises(ValueError, match="'top'.*\\(height, width\\)"):
        so101_features({"top": (480, 640, 3)})


@pytest.mark.parametrize("key, value, message", [
    ("observation.state", np.zeros(3, np.float32), r"'observation.state'.*float32 of shape \(2,\).*shape \(3,\)"),
    ("observation.state", np.array(["a", "b"]), r"'observation.state'.*dtype float32.*got dtype <U1"),
    ("observation.state", np.array([np.nan, 0], np.float32), r"'observation.state'.*non-finite"),
    ("observation.images.cam", np.zeros((16, 16, 3), np.float32), r"'observation.images.cam'.*uint8.*\(16, 16, 3\).*float32"),
    ("observation.images.cam", np.zeros((3, 16, 16), np.uint8), r"'observation.images.cam'.*got uint8 of shape \(3, 16, 16\)"),
])
def test_add_frame_names_the_feature_shape_and_dtype_of_a_bad_value(tmp_path, key, value, message):
    with DatasetWriter.create(tmp_path / "bad", fps=5, features=tiny_features(), video_codec="h264") as writer:
        frame = tiny_frame(1)
        frame[key] = value
        with pytest.raises(DatasetError, match=message):
            writer.add_frame(frame, task="reach")
        assert writer.episode_num_frames == 0  # the bad frame left nothing behind
        writer.add_frame(tiny_frame(1), task="reach")
        writer.save_episode()


def test_add_frame_rejects_missing_extra_and_reserved_keys_and_empty_tasks(tmp_path):
    with DatasetWriter.create(tmp_path / "keys", fps=5, features=tiny_features(), video_codec="h264") as writer:
        frame = tiny_frame()
        del frame["next.reward"]
        with pytest.raises(DatasetError, match=r"missing \['next.reward'\]"):
            writer.add_frame(frame, task="reach")
        with pytest.raises(DatasetError, match=r"unexpected \['timestamp'\].*set by the writer"):
            writer.add_frame({**tiny_frame(), "timestamp": 0.0}, task="reach")
        with pytest.raises(DatasetError, match="task must be a non-empty string"):
            writer.add_frame(tiny_frame(), task="")
        with pytest.raises(DatasetError, match="no frames were added"):
            writer.save_episode()
        # float64 and int values of the same kind are cast to the declared float32.
        writer.add_frame({**tiny_frame(), "observation.state": np.array([1.5, 2.0]), "next.reward": 1}, task="reach")
        writer.save_episode()
    data = pq.read_table(tmp_path / "keys" / DATA_FILE)
    assert data.column("observation.state").to_pylist() == [[1.5, 2.0]] and data.column("next.reward").to_pylist() == [1.0]


@pytest.mark.parametrize("features, message", [
    ({"a/b": {"dtype": "float32", "shape": [1]}}, "must not contain '/'"),
    ({"timestamp": {"dtype": "float32", "shape": [1]}}, "added by the writer"),
    ({"cam": {"dtype": "video", "shape": [15, 16, 3], "names": ["height", "width", "channels"]}}, "even height and width"),
    ({"cam": {"dtype": "video", "shape": [16, 16, 3], "names": None}}, r"names None must be \['height', 'width', 'channels'\]"),
    ({"cam": {"dtype": "image", "shape": [16, 16], "names": ["height", "width"]}}, r"image shape \[16, 16\] must be"),
    ({"x": {"dtype": "float32", "shape": [2, 3]}}, "must be 1-D"),
    ({"x": {"dtype": "string", "shape": [1]}}, "not a numpy dtype nor 'video'"),
    ({"x": {"dtype": "float32", "shape": [3], "names": ["a"]}}, r"1 names for shape \[3\]"),
])
def test_create_rejects_bad_feature_declarations(tmp_path, features, message):
    with pytest.raises(DatasetError, match=message):
        DatasetWriter.create(tmp_path / "f", fps=5, features=features)
    assert not (tmp_path / "f").exists()


def test_create_rejects_bad_settings(tmp_path):
    with pytest.raises(DatasetError, match="fps must be a positive int"):
        DatasetWriter.create(tmp_path / "a", fps=7.5, features=tiny_features())
    for codec in ("mjpeg", "hevc"):
        with pytest.raises(DatasetError, match=f"video_codec '{codec}' is not one of"):
            DatasetWriter.create(tmp_path / "a", fps=5, features=tiny_features(), video_codec=codec)
    with pytest.raises(DatasetError, match="chunks_size must be a positive int"):
        DatasetWriter.create(tmp_path / "a", fps=5, features=tiny_features(), chunks_size=0)


def test_create_never_writes_over_existing_files(tmp_path):
    user_folder = tmp_path / "mine"
    user_folder.mkdir()
    (user_folder / "notes.txt").write_text("keep me")
    with pytest.raises(DatasetError, match="exists and is not empty"):
        DatasetWriter.create(user_folder, fps=5, features=tiny_features())
    with pytest.raises(DatasetError, match="holds no meta/info.json.*left untouched"):
        DatasetWriter.create(user_folder, fps=5, features=tiny_features(), overwrite=True)
    assert (user_folder / "notes.txt").read_text() == "keep me"

    dataset = tmp_path / "ds"
    with DatasetWriter.create(dataset, fps=5, features=tiny_features(), video_codec="h264") as writer:
        record(writer, [3])
    with pytest.raises(DatasetError, match="refusing to write over it"):
        DatasetWriter.create(dataset, fps=5, features=tiny_features())
    assert open_dataset(dataset).num_frames == 3
    with DatasetWriter.create(dataset, fps=5, features=tiny_features(), video_codec="h264", overwrite=True) as writer:
        record(writer, [2])
    assert open_dataset(dataset).num_frames == 2

    empty = tmp_path / "empty"
    empty.mkdir()
    DatasetWriter.create(empty, fps=5, features=tiny_features()).finalize()
    assert json.loads((empty / "meta/info.json").read_text())["total_episodes"] == 0


def test_overwrite_replaces_only_the_datasets_own_files_once_the_first_episode_is_saved(tmp_path):
    root = tmp_path / "ds"
    with DatasetWriter.create(root, fps=5, features=tiny_features(), video_codec="h264",
                              data_files_size_in_mb=0.001, chunks_size=2) as writer:
        record(writer, [3, 2, 4])  # data in chunk-000/file-000, file-001 and chunk-001/file-000
    (root / "README.md").write_text("my notes")
    (root / "data" / "keep.csv").write_text("1,2")
    old = _snapshot(root)

    writer = DatasetWriter.create(root, fps=5, features=tiny_features(), video_codec="h264", overwrite=True)
    for t in range(2):
        writer.add_frame(tiny_frame(t), task="grasp")
    assert _snapshot(root) == old  # nothing is deleted before the first episode is saved
    assert open_dataset(root).episode_lengths.tolist() == [3, 2, 4]
    writer.save_episode()
    writer.finalize()
    ds = open_dataset(root)
    assert (ds.episode_lengths.tolist(), ds.episode_task(0)) == ([2], "grasp")
    left = {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}
    assert left == {"README.md", "data/keep.csv", "meta/info.json", "meta/stats.json", "meta/tasks.parquet",
                    EPISODES_FILE, DATA_FILE, "videos/observation.images.cam/chunk-000/file-000.mp4"}
    assert not (root / "data" / "chunk-001").exists()

    # A writer that saves nothing leaves the old dataset as it was.
    before = _snapshot(root)
    abandoned = DatasetWriter.create(root, fps=5, features=tiny_features(), video_codec="h264", overwrite=True)
    abandoned.add_frame(tiny_frame(1), task="reach")
    abandoned.discard_episode()
    abandoned.finalize()
    assert _snapshot(root) == before


def test_an_error_mid_episode_keeps_the_saved_episodes_readable(tmp_path):
    root = tmp_path / "crash"
    with pytest.raises(RuntimeError, match="robot unplugged"):
        with DatasetWriter.create(root, fps=5, features=tiny_features(), video_codec="h264") as writer:
            record(writer, [4, 3])
            writer.add_frame(tiny_frame(7), task="reach")
            raise RuntimeError("robot unplugged")
    ds = open_dataset(root)
    assert (ds.num_episodes, ds.num_frames) == (2, 7)
    assert ds.get(6)["observation.images.cam"].mean() == pytest.approx(20, abs=3)
    assert not (root / writer_module.STAGING_DIR).exists()
    with pytest.raises(DatasetError, match="finalized"):
        writer.add_frame(tiny_frame(), task="reach")


def test_a_writer_abandoned_mid_episode_leaves_a_readable_dataset(tmp_path):
    root = tmp_path / "abandoned"
    writer = DatasetWriter.create(root, fps=5, features=tiny_features(), video_codec="h264")
    record(writer, [5])
    for t in range(3):  # never saved, as if the process died here
        writer.add_frame(tiny_frame(t), task="reach")
    ds = open_dataset(root)
    assert (ds.num_episodes, ds.num_frames) == (1, 5)
    assert not [p for p in root.rglob("*.tmp")]
    with pytest.raises(DatasetError, match="3 frames were added after the last save_episode"):
        writer.finalize()
    writer.discard_episode()
    writer.finalize()
    assert not (root / writer_module.STAGING_DIR).exists()
    assert open_dataset(root).num_frames == 5


def _snapshot(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*")
            if p.is_file() and writer_module.STAGING_DIR not in p.parts}


@pytest.mark.parametrize("broken", ["encode_video", "_tasks_table"])
def test_a_failing_save_changes_nothing_and_keeps_the_episode_for_a_retry(tmp_path, monkeypatch, broken):
    root = tmp_path / "retry"
    writer = DatasetWriter.create(root, fps=5, features=tiny_features(), video_codec="h264")
    record(writer, [4])
    for t in range(3):
        writer.add_frame(tiny_frame(t), task="a new task")
    before = _snapshot(root)
    original = getattr(writer_module, broken)

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(writer_module, broken, fail)
    with pytest.raises(DatasetError, match="episode 1.*disk full.*still buffered"):
        writer.save_episode()
    assert _snapshot(root) == before
    assert writer.episode_num_frames == 3 and writer.num_episodes == 1
    monkeypatch.setattr(writer_module, broken, original)
    assert writer.save_episode() == 1
    writer.finalize()
    ds = open_dataset(root)
    assert ds.episode_lengths.tolist() == [4, 3] and ds.episode_task(1) == "a new task"
    assert not [p for p in root.rglob("*.tmp")]


def test_a_failure_while_renaming_stops_the_writer_and_keeps_saved_episodes(tmp_path, monkeypatch):
    root = tmp_path / "rename"
    writer = DatasetWriter.create(root, fps=5, features=tiny_features(), video_codec="h264")
    record(writer, [4, 2])
    writer.add_frame(tiny_frame(1), task="reach")
    before = _snapshot(root)
    real_replace = files.replace
    calls = []

    def fail_third(src, dst, **kwargs):
        calls.append(dst)
        if len(calls) == 3:  # the journal and the video file are in place, the data file is not
            raise OSError("device vanished")
        real_replace(src, dst, **kwargs)

    monkeypatch.setattr(files, "replace", fail_third)
    with pytest.raises(DatasetError, match="renaming.*device vanished.*rolled back to its 2 saved episodes.*"
                                           "accepts nothing more"):
        writer.save_episode()
    assert _snapshot(root) == before

    # When the rollback fails too, the journal stays for resume(), which rolls the save back.
    writer = DatasetWriter.resume(root)
    writer.add_frame(tiny_frame(1), task="reach")
    calls.clear()

    def fail_from_third(src, dst, **kwargs):
        calls.append(dst)
        if len(calls) >= 3:
            raise OSError("device vanished")
        real_replace(src, dst, **kwargs)

    monkeypatch.setattr(files, "replace", fail_from_third)
    with pytest.raises(DatasetError, match="rolling back failed too.*DatasetWriter.resume"):
        writer.save_episode()
    monkeypatch.setattr(files, "replace", real_replace)
    with pytest.raises(DatasetError, match="accepts nothing more"):
        writer.add_frame(tiny_frame(), task="reach")
    with pytest.warns(UserWarning, match="an interrupted save_episode"):
        assert open_dataset(root).episode_lengths.tolist() == [4, 2]
    assert DatasetWriter.resume(root).num_episodes == 2
    assert _snapshot(root) == before
    ds = open_dataset(root)
    assert ds.episode_lengths.tolist() == [4, 2]
    assert ds.get(5)["observation.images.cam"].mean() == pytest.approx(10, abs=3)


def test_a_failing_camera_write_leaves_every_camera_with_the_same_frames(tmp_path):
    features = {**tiny_features(), "observation.images.other": {
        "dtype": "video", "shape": [8, 8, 3], "names": ["height", "width", "channels"]}}
    writer = DatasetWriter.create(tmp_path / "io", fps=5, features=features, video_codec="h264")
    frame = {**tiny_frame(1), "observation.images.other": np.full((8, 8, 3), 200, np.uint8)}
    writer.add_frame(frame, task="reach")

    class FullDisk:
        def __init__(self, handle):
            self.handle = handle

        def write(self, data):
            raise OSError("No space left on device")

        def __getattr__(self, name):
            return getattr(self.handle, name)

    other = writer._cameras["observation.images.other"]
    other.handle = FullDisk(other.handle)
    with pytest.raises(DatasetError, match="staging camera frames.*No space left.*not added"):
        writer.add_frame(frame, task="reach")
    other.handle = other.handle.handle
    assert writer.episode_num_frames == 1
    writer.add_frame(frame, task="reach")
    writer.save_episode()
    writer.finalize()
    ds = open_dataset(tmp_path / "io")
    assert ds.num_frames == 2
    assert ds.get(1)["observation.images.other"].mean() == pytest.approx(200, abs=3)
    assert ds.get(1)["observation.images.cam"].mean() == pytest.approx(10, abs=3)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(episodes=st.lists(st.lists(st.sampled_from(["reach", "grasp", "lift"]), min_size=1, max_size=6),
                         min_size=1, max_size=4))
def test_any_sequence_of_episodes_reads_back_in_order(tmp_path_factory, episodes):
    """Random episode lengths (1 frame included) and per-frame tasks: every frame comes back where it was put."""
    root = tmp_path_factory.mktemp("property") / "ds"
    with DatasetWriter.create(root, fps=5, features=tiny_features(), video_codec="h264") as writer:
        for episode, tasks in enumerate(episodes):
            for t, task in enumerate(tasks):
                writer.add_frame(tiny_frame(10 * episode + t), task=task)
            writer.save_episode()
    ds = open_dataset(root)
    assert ds.episode_lengths.tolist() == [len(tasks) for tasks in episodes]
    flat = [(e, t, task) for e, tasks in enumerate(episodes) for t, task in enumerate(tasks)]
    for index, (episode, t, task) in enumerate(flat):
        item = ds.get(index)
        assert (item["episode_index"], item["frame_index"], item["index"], item["task"]) == (episode, t, index, task)
        assert item["timestamp"] == np.float32(t / 5)
        np.testing.assert_array_equal(item["observation.state"], [10 * episode + t, -(10 * episode + t)])
        assert abs(float(item["observation.images.cam"].mean()) - (10 * (10 * episode + t)) % 256) < 4
    assert ds.stats["index"]["count"].tolist() == [len(flat)]
    assert ds.stats["observation.state"]["max"][0] == max(10 * e + t for e, t, _ in flat)


@pytest.mark.parametrize("codec, canonical, preset", [("av1", "av1", 12), ("libx264", "h264", None)])
def test_codec_names_and_their_info_block(tmp_path, codec, canonical, preset):
    root = tmp_path / codec
    with DatasetWriter.create(root, fps=5, features=tiny_features(), video_codec=codec) as writer:
        record(writer, [3, 2])
    info = json.loads((root / "meta/info.json").read_text())["features"]["observation.images.cam"]["info"]
    assert (info["video.codec"], info["video.preset"], info["video.g"], info["video.crf"]) == (canonical, preset, 2, 30)
    assert (info["video.height"], info["video.width"], info["video.fps"], info["video.pix_fmt"]) == (16, 16, 5, "yuv420p")
    ds = open_dataset(root)
    assert [round(float(ds.get(i)["observation.images.cam"].mean()) / 10) for i in range(5)] == [0, 1, 2, 0, 1]


def test_h264_episode_appended_after_a_one_frame_episode(tmp_path):
    """A one-frame h264 stream has dts = pts; the next episode's negative leading dts must not collide with it."""
    root = tmp_path / "h264_short"
    with DatasetWriter.create(root, fps=5, features=tiny_features(), video_codec="h264") as writer:
        record(writer, [5, 1, 1, 4])
    with av.open(str(root / "videos/observation.images.cam/chunk-000/file-000.mp4")) as container:
        stream = container.streams.video[0]
        packets = [(p.pts, p.dts) for p in container.demux(stream) if p.dts is not None]
        ticks = int(1 / (5 * stream.time_base))
    dts = [d for _, d in packets]
    assert all(b > a for a, b in zip(dts, dts[1:])) and all(d <= p for p, d in packets)
    assert sorted(p for p, _ in packets) == [k * ticks for k in range(11)]  # presentation times untouched
    ds = open_dataset(root)
    assert [round(float(ds.get(i)["observation.images.cam"].mean()) / 10) for i in range(11)] == [
        0, 1, 2, 3, 4, 0, 0, 0, 1, 2, 3]


def test_h264_file_whose_decode_times_lag_after_one_frame_episodes_opens(tmp_path):
    """Found by the property test: after two one-frame h264 episodes the file's decode times run one frame behind
    its presentation times, so its stream duration (1.4 s) ends where the last frame (t=1.4 s) starts; the
    reader must not call that file truncated, and every frame reads back."""
    root = tmp_path / "h264_lag"
    with DatasetWriter.create(root, fps=5, features=tiny_features(), video_codec="h264") as writer:
        record(writer, [1, 1, 6])
    with av.open(str(root / "videos/observation.images.cam/chunk-000/file-000.mp4")) as container:
        stream = container.streams.video[0]
        assert float(stream.duration * stream.time_base) == pytest.approx(1.4)
    ds = open_dataset(root)
    assert [round(float(ds.get(i)["observation.images.cam"].mean()) / 10) for i in range(8)] == [
        0, 0, 0, 1, 2, 3, 4, 5]


def test_image_features_match_lerobots_png_in_parquet_layout(written):
    ours, theirs = written["lerobot06_v30_images"], FIXTURES / "lerobot06_v30_images"
    for name in ("meta/info.json", "meta/stats.json"):
        assert json.loads((ours / name).read_text()) == json.loads((theirs / name).read_text()), name
    assert json.loads((ours / "meta/info.json").read_text())["video_path"] is None
    assert pq.read_table(ours / EPISODES_FILE).to_pylist() == pq.read_table(theirs / EPISODES_FILE).to_pylist()
    ours_data, theirs_data = pq.ParquetFile(ours / DATA_FILE), pq.ParquetFile(theirs / DATA_FILE)
    assert ours_data.schema_arrow.names == theirs_data.schema_arrow.names
    assert [str(t) for t in ours_data.schema_arrow.types] == [str(t) for t in theirs_data.schema_arrow.types]
    assert (json.loads(ours_data.schema_arrow.metadata[b"huggingface"])["info"]
            == json.loads(theirs_data.schema_arrow.metadata[b"huggingface"])["info"])
    ours_rows, theirs_rows = ours_data.read().to_pylist(), theirs_data.read().to_pylist()
    for ours_row, theirs_row in zip(ours_rows, theirs_rows, strict=True):
        for key in ours_row:
            if key in CAMERAS:  # PNG bytes differ (zlib settings), the file names do not
                assert ours_row[key]["path"] == theirs_row[key]["path"]
                assert ours_row[key]["bytes"].startswith(b"\x89PNG\r\n\x1a\n")
            else:
                assert ours_row[key] == theirs_row[key], key
    assert sorted(p.relative_to(ours).as_posix() for p in ours.rglob("*") if p.is_file()) == sorted(
        p.relative_to(theirs).as_posix() for p in theirs.rglob("*") if p.is_file() and not p.name.startswith("golden_"))
    # PNG is lossless: the frames read back are the source frames, as lerobot's golden items are.
    ds = open_dataset(ours)
    golden = np.load(theirs / "golden_items.npz")
    for i in range(ds.num_frames):
        item = ds.get(i, action_horizon=5)
        for camera in CAMERAS:
            np.testing.assert_array_equal(item[camera], SOURCE[camera][i])
            np.testing.assert_array_equal(item[camera], golden[camera][i])
        np.testing.assert_array_equal(item["action"], golden["action"][i])


def test_resume_appends_episodes_in_new_files_and_leaves_saved_files_untouched(tmp_path):
    root = tmp_path / "session"
    with DatasetWriter.create(root, fps=5, features=tiny_features(), video_codec="h264") as writer:
        record(writer, [4, 3], task="reach")
    before = _snapshot(root)
    (root / writer_module.STAGING_DIR).mkdir()
    (root / writer_module.STAGING_DIR / "episode-000002.observation.images.cam.rgb").write_bytes(b"\0" * 10)
    with DatasetWriter.resume(root) as writer:
        assert (writer.num_episodes, writer.num_frames, writer.tasks) == (2, 7, {"reach": 0})
        for t in range(5):
            writer.add_frame(tiny_frame(t), task="grasp")
        assert writer.save_episode() == 2
        record(writer, [2], task="reach")
    after = _snapshot(root)
    for name in ("data/chunk-000/file-000.parquet", EPISODES_FILE,
                 "videos/observation.images.cam/chunk-000/file-000.mp4"):
        assert after[name] == before[name], name
    rows = [r for p in sorted((root / "meta/episodes").glob("*/*.parquet")) for r in pq.read_table(p).to_pylist()]
    assert [(r["data/file_index"], r["videos/observation.images.cam/file_index"],
             r["videos/observation.images.cam/from_timestamp"], r["meta/episodes/file_index"]) for r in rows] == [
        (0, 0, 0.0, 0), (0, 0, 0.8, 0), (1, 1, 0.0, 1), (1, 1, 1.0, 1)]
    info = json.loads((root / "meta/info.json").read_text())
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"], info["splits"]) == (4, 14, 2, {"train": "0:4"})
    ds = open_dataset(root)
    assert ds.episode_lengths.tolist() == [4, 3, 5, 2]
    assert [ds.episode_task(e) for e in range(4)] == ["reach", "reach", "grasp", "reach"]
    assert [round(float(ds.get(i)["observation.images.cam"].mean()) / 10) for i in range(14)] == [
        0, 1, 2, 3, 0, 1, 2, 0, 1, 2, 3, 4, 0, 1]
    assert ds.stats["index"]["count"].tolist() == [14] and ds.stats["index"]["max"].tolist() == [13.0]
    assert not (root / writer_module.STAGING_DIR).exists()


def test_resume_continues_a_dataset_written_by_lerobot(tmp_path):
    root = tmp_path / "lerobot_made"
    shutil.copytree(FIXTURES / "lerobot06_v30_av1", root)
    with DatasetWriter.resume(root) as writer:
        for i in range(12):  # episode 0's frames once more
            frame = {key: SOURCE[key][i] for key in ("observation.state", "action", *CAMERAS)}
            writer.add_frame(frame, task="pick up the red cube")
        writer.save_episode()
    ds = open_dataset(root)
    golden = np.load(FIXTURES / "lerobot06_v30_av1" / "golden_items.npz")
    assert ds.episode_lengths.tolist() == [12, 17, 9, 12] and ds.episode_task(3) == "pick up the red cube"
    for i in (0, 20, 37):  # lerobot's own episodes read as before
        np.testing.assert_array_equal(ds.get(i)["observation.images.top"], golden["observation.images.top"][i])
    np.testing.assert_array_equal(ds.get(40)["observation.state"], SOURCE["observation.state"][2])
    assert json.loads((root / "meta/info.json").read_text())["total_tasks"] == 2


def test_resume_refuses_what_it_cannot_continue(tmp_path):
    with pytest.raises(DatasetError, match="meta/info.json does not exist"):
        DatasetWriter.resume(tmp_path / "nothing")
    legacy = tmp_path / "v21"
    shutil.copytree(FIXTURES / "lerobot03_v21", legacy)
    with pytest.raises(DatasetError, match="codebase_version 'v2.1'"):
        DatasetWriter.resume(legacy)
    broken = tmp_path / "broken"
    with DatasetWriter.create(broken, fps=5, features=tiny_features(), video_codec="h264") as writer:
        record(writer, [2])
    info = json.loads((broken / "meta/info.json").read_text())
    info["total_episodes"] = 3
    (broken / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"episodes \[0\].*info.json says 3 episodes"):
        DatasetWriter.resume(broken)
