"""Bad dataset input: each case raises DatasetError whose message names the file and the field or value.

Every test damages a fresh copy of a tiny dataset from conftest.py (``v3_copy``, ``v21_copy``,
``v3_images_copy``) in one way.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conftest import TOP, WRIST
from jaxact.data import Loader, LoaderConfig, DatasetError, FrameTimestampError, open_dataset

LENGTHS_0 = 6  # frames of episode 0
DATA_0 = Path("data/chunk-000/file-000.parquet")  # episodes 0 (rows 0-5) and 1 (rows 6-10)
DATA_1 = Path("data/chunk-000/file-001.parquet")  # episode 2 (rows 0-3)
WRIST_1 = Path(f"videos/{WRIST}/chunk-000/file-001.mp4")  # wrist camera of episodes 1 and 2


def _edit_info(root: Path, edit) -> Path:
    path = root / "meta" / "info.json"
    info = json.loads(path.read_text())
    edit(info)
    path.write_text(json.dumps(info, indent=4))
    return path


def _edit_column(path: Path, name: str, edit) -> None:
    """Rewrite one column of a parquet file (same type) with ``edit(numpy values)``."""
    table = pq.read_table(path)
    column = table.column(name)
    if pa.types.is_fixed_size_list(column.type) or pa.types.is_list(column.type):
        values = np.array(column.to_pylist(), dtype=np.float32)
        values = edit(values)
        new = pa.array(values.tolist(), type=column.type)
    else:
        new = pa.array(edit(column.to_numpy().copy()), type=column.type)
    table = table.set_column(table.schema.get_field_index(name), name, new)
    pq.write_table(table, path)


def _names(path: Path, *fragments: str) -> str:
    """A regex matching a message that starts with ``path`` and contains each fragment in order."""
    return re.escape(str(path)) + "".join(".*" + re.escape(f) for f in fragments)


# --- info.json ---------------------------------------------------------------------------------------------


def test_missing_info_json(v3_copy):
    path = v3_copy / "meta" / "info.json"
    path.unlink()
    with pytest.raises(DatasetError, match=_names(path, "missing", "meta/info.json")):
        open_dataset(v3_copy)


def test_missing_dataset_folder(tmp_path):
    with pytest.raises(DatasetError, match=_names(tmp_path / "nowhere", "dataset folder does not exist")):
        open_dataset(tmp_path / "nowhere")


def test_info_json_not_json(v3_copy):
    path = v3_copy / "meta" / "info.json"
    path.write_text('{"codebase_version": "v3.0", "fps": 10,\n  "features": {')
    with pytest.raises(DatasetError, match=_names(path, "not valid JSON (line 2")):
        open_dataset(v3_copy)


def test_info_json_without_fps(v3_copy):
    path = _edit_info(v3_copy, lambda info: info.pop("fps"))
    with pytest.raises(DatasetError, match=_names(path, "field 'fps' is None", "positive number")):
        open_dataset(v3_copy)


def test_info_json_feature_without_shape(v3_copy):
    path = _edit_info(v3_copy, lambda info: info["features"]["action"].update(shape="six"))
    with pytest.raises(DatasetError, match=_names(path, "field 'features.action'.shape is 'six'")):
        open_dataset(v3_copy)


def test_unknown_codebase_version(v3_copy):
    path = _edit_info(v3_copy, lambda info: info.update(codebase_version="v4.2"))
    with pytest.raises(DatasetError, match=_names(path, "field 'codebase_version' is 'v4.2'", "v3.0", "v2.1")):
        open_dataset(v3_copy)


def test_bad_path_template(v3_copy):
    path = _edit_info(v3_copy, lambda info: info.update(data_path="data/{chunk}/{file_index}.parquet"))
    with pytest.raises(DatasetError, match=_names(path, "field 'data_path'", "{chunk}")):
        open_dataset(v3_copy)


# --- missing or truncated files ------------------------------------------------------------------------------


def test_missing_data_parquet(v3_copy):
    (v3_copy / DATA_1).unlink()
    with pytest.raises(DatasetError, match=_names(v3_copy / DATA_1, "missing", "episode 2")):
        open_dataset(v3_copy)


def test_missing_mp4(v3_copy):
    (v3_copy / WRIST_1).unlink()
    with pytest.raises(DatasetError, match=_names(v3_copy / WRIST_1, "missing", WRIST, "episode 1")):
        open_dataset(v3_copy)


def test_missing_v21_episode_mp4(v21_copy):
    path = v21_copy / f"videos/chunk-000/{TOP}/episode_000002.mp4"
    path.unlink()
    with pytest.raises(DatasetError, match=_names(path, "missing", TOP, "episode 2")):
        open_dataset(v21_copy)


def test_missing_episode_metadata(v3_copy):
    (v3_copy / "meta/episodes/chunk-000/file-000.parquet").unlink()
    with pytest.raises(DatasetError, match=_names(v3_copy / "meta/episodes", "no episode metadata files")):
        open_dataset(v3_copy)


def test_missing_v21_episodes_jsonl(v21_copy):
    path = v21_copy / "meta" / "episodes.jsonl"
    path.unlink()
    with pytest.raises(DatasetError, match=_names(path, "missing", "meta/episodes.jsonl")):
        open_dataset(v21_copy)


def test_malformed_v21_episodes_jsonl_line(v21_copy):
    path = v21_copy / "meta" / "episodes.jsonl"
    lines = path.read_text().splitlines()
    lines[1] = '{"episode_index": 1, "tasks": ["place the cube"], "length": '
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=_names(path, "line 2 is not valid JSON")):
        open_dataset(v21_copy)


def test_missing_tasks(v3_copy):
    path = v3_copy / "meta" / "tasks.parquet"
    path.unlink()
    with pytest.raises(DatasetError, match=_names(path, "missing", "tasks")):
        open_dataset(v3_copy)


def test_episode_metadata_without_a_camera_column(v3_copy):
    path = v3_copy / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    pq.write_table(table.drop_columns([f"videos/{WRIST}/from_timestamp"]), path)
    with pytest.raises(DatasetError, match=_names(path, f"column 'videos/{WRIST}/from_timestamp' is missing")):
        open_dataset(v3_copy)


def test_truncated_parquet(v3_copy):
    path = v3_copy / DATA_0
    path.write_bytes(path.read_bytes()[:300])
    with pytest.raises(DatasetError, match=_names(path, "not a readable parquet file", "truncated")):
        open_dataset(v3_copy)


def test_mp4_cut_to_its_first_bytes(v3_copy):
    path = v3_copy / WRIST_1
    data = path.read_bytes()
    path.write_bytes(data[:40])  # the ftyp box only
    with pytest.raises(DatasetError, match=_names(path, "has no video stream (is it truncated?)")):
        open_dataset(v3_copy)
    path.write_bytes(data[:10])
    with pytest.raises(DatasetError, match=_names(path, "cannot be opened as a video container")):
        open_dataset(v3_copy)


def test_mp4_missing_its_frame_data(v3_copy):
    """moov intact (faststart), media data cut: the error names the episode and frame that cannot be found."""
    path = v3_copy / WRIST_1
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    ds = open_dataset(v3_copy)
    with pytest.raises(DatasetError, match=_names(path, "episode 1, frame 0", "truncated")):
        list(ds.iter_episode_frames(1, WRIST))


# --- values that do not match info.json ----------------------------------------------------------------------


def test_feature_shape_mismatch_fixed_size_list(v3_copy):
    _edit_info(v3_copy, lambda info: info["features"]["observation.state"].update(shape=[7]))
    with pytest.raises(DatasetError, match=_names(
        v3_copy / DATA_0, "column 'observation.state'", "length 6", "[7]", "feature shape mismatch"
    )):
        open_dataset(v3_copy)


def test_feature_shape_mismatch_plain_list_row(v21_copy):
    path = v21_copy / "data/chunk-000/episode_000001.parquet"
    table = pq.read_table(path)
    rows = table.column("action").to_pylist()
    rows[3] = rows[3][:5]
    table = table.set_column(table.schema.get_field_index("action"), "action", pa.array(rows, table.schema.field("action").type))
    pq.write_table(table, path)
    with pytest.raises(DatasetError, match=_names(path, "column 'action' row 3 has 5 values", "[6]", "feature shape mismatch")):
        open_dataset(v21_copy)


def test_video_frame_size_mismatch(v3_copy):
    _edit_info(v3_copy, lambda info: info["features"][TOP].update(shape=[48, 64, 3]))
    path = v3_copy / f"videos/{TOP}/chunk-000/file-000.mp4"
    with pytest.raises(DatasetError, match=_names(path, "frames are 24x32", f"'features.{TOP}.shape' is [48, 64, 3]")):
        open_dataset(v3_copy)


def test_image_size_mismatch(v3_images_copy):
    _edit_info(v3_images_copy, lambda info: info["features"][TOP].update(shape=[20, 32, 3]))
    ds = open_dataset(v3_images_copy)
    with pytest.raises(DatasetError, match=_names(
        v3_images_copy / DATA_0, f"column '{TOP}' at episode 0 frame 0 is 24x32", "[20, 32, 3]"
    )):
        ds.get(0)


def test_undecodable_png(v3_images_copy):
    path = v3_images_copy / DATA_1
    table = pq.read_table(path)
    images = table.column(TOP).to_pylist()
    images[2]["bytes"] = images[2]["bytes"][:40]
    table = table.set_column(table.schema.get_field_index(TOP), TOP, pa.array(images, table.schema.field(TOP).type))
    pq.write_table(table, path)
    ds = open_dataset(v3_images_copy)
    with pytest.raises(DatasetError, match=_names(path, f"column '{TOP}' at episode 2 frame 2", "could not be decoded")):
        list(ds.iter_episode_frames(2, TOP))


def test_declared_column_missing_from_data(v3_copy):
    _edit_info(v3_copy, lambda info: info["features"].update({"observation.effort": {"dtype": "float32", "shape": [6]}}))
    with pytest.raises(DatasetError, match=_names(v3_copy / DATA_0, "column 'observation.effort' is missing")):
        open_dataset(v3_copy)


def test_episode_length_disagrees_with_data(v3_copy):
    path = v3_copy / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    table = table.set_column(table.schema.get_field_index("length"), "length", pa.array([6, 7, 4], pa.int64()))
    pq.write_table(table, path)
    with pytest.raises(DatasetError, match=_names(v3_copy / DATA_0, "episode 1 has 5 rows", "'length' says 7")):
        open_dataset(v3_copy)


def test_unknown_task_index(v3_copy):
    _edit_column(v3_copy / DATA_1, "task_index", lambda values: values + 5)
    with pytest.raises(DatasetError, match=_names(v3_copy / DATA_1, "column 'task_index' is 5", "tasks.parquet")):
        open_dataset(v3_copy)


# --- timestamps that miss the video --------------------------------------------------------------------------


def test_timestamp_off_the_video_frames(v3_copy):
    """Episode 1's timestamps run 0.04 s late (still 1/fps apart): 0.04 s from every frame of its spans."""
    def shift(values):
        values[6:11] += np.float32(0.04)
        return values

    _edit_column(v3_copy / DATA_0, "timestamp", shift)
    ds = open_dataset(v3_copy)
    message = _names(v3_copy / WRIST_1, "episode 1, frame 0", "t=0.040000 s",
                     "nearest decoded frame is at t=0.000000 s", "tolerance 0.0001")
    with pytest.raises(FrameTimestampError, match=message):
        list(ds.iter_episode_frames(1, WRIST))
    # The loader's cache fill (decode straight into the cache, on its decode threads) raises the same error.
    with pytest.raises(FrameTimestampError, match=message):
        ds.decode_episode_frames(1, WRIST, np.zeros((5, 24, 32, 3), np.uint8), threads=1)
    with Loader(ds, LoaderConfig(batch_size=2, action_horizon=2, num_decode_workers=2)) as loader:
        with pytest.raises(FrameTimestampError,  # whichever camera's worker gets there first
                           match=r"\.mp4: episode 1, frame 0 queries t=0\.(04|64)0000 s .* tolerance 0\.0001 s"):
            loader.wait_until_cached()
    # Random access decodes the top camera first: all episodes in its file-000, episode 1 from 0.6 s.
    with pytest.raises(FrameTimestampError, match=_names(v3_copy / f"videos/{TOP}/chunk-000/file-000.mp4",
                                                         "episode 1, frame 3", "t=0.940000 s", "at t=0.900000 s")):
        ds.get(6 + 3)
    assert ds.get(5)["frame_index"] == 5  # the other episodes still read
    # A looser tolerance accepts the nearest frame, as LeRobot does with a larger tolerance_s.
    loose = open_dataset(v3_copy, tolerance_s=0.06)
    assert len(list(loose.iter_episode_frames(1, WRIST))) == 5


def test_episode_past_the_end_of_its_video(v3_copy):
    path = v3_copy / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    column = f"videos/{WRIST}/from_timestamp"
    table = table.set_column(table.schema.get_field_index(column), column, pa.array([0.0, 0.0, 3.0], pa.float64()))
    pq.write_table(table, path)
    ds = open_dataset(v3_copy)
    with pytest.raises(FrameTimestampError, match=_names(v3_copy / WRIST_1, "episode 2, frame 0", "t=3.000000 s",
                                                         "the video ends there")):
        list(ds.iter_episode_frames(2, WRIST))


def test_to_timestamp_past_the_end_of_its_video(v3_copy):
    path = v3_copy / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    column = f"videos/{WRIST}/to_timestamp"
    table = table.set_column(table.schema.get_field_index(column), column, pa.array([0.6, 0.5, 2.5], pa.float64()))
    pq.write_table(table, path)
    with pytest.raises(DatasetError, match=_names(v3_copy / WRIST_1, "lasts 0.900000 s", "episode 2", "ends at 2.500000 s")):
        open_dataset(v3_copy)


# --- NaN -----------------------------------------------------------------------------------------------------


def test_nan_in_action(v3_copy):
    def poison(values):
        values[1, 4] = np.nan  # episode 2 (the only one in file-001), frame 1
        return values

    _edit_column(v3_copy / DATA_1, "action", poison)
    with pytest.raises(DatasetError, match=_names(v3_copy / DATA_1, "column 'action' is not finite at episode 2 frame 1")):
        open_dataset(v3_copy)


def test_nan_in_state_v21(v21_copy):
    path = v21_copy / "data/chunk-000/episode_000001.parquet"

    def poison(values):
        values[4, 0] = np.nan
        return values

    _edit_column(path, "observation.state", poison)
    with pytest.raises(DatasetError, match=_names(path, "column 'observation.state' is not finite at episode 1 frame 4")):
        open_dataset(v21_copy)


def test_depth_map_video_is_refused(v3_copy):
    path = _edit_info(v3_copy, lambda info: info["features"][WRIST]["info"].update(is_depth_map=True))
    with pytest.raises(DatasetError, match=_names(path, f"field 'features.{WRIST}.info' marks a depth-map video")):
        open_dataset(v3_copy)


# --- info.json totals and fps against the data ----------------------------------------------------------------


@pytest.mark.parametrize("copy", ["v3_copy", "v21_copy"])
def test_info_fps_disagreeing_with_the_timestamps(copy, request):
    root = request.getfixturevalue(copy)
    path = _edit_info(root, lambda info: info.update(fps=30))
    with pytest.raises(DatasetError, match=_names(path, "field 'fps' is 30", "episode 0", "0.100000 s apart",
                                                  "1/fps = 0.033333 s")):
        open_dataset(root)


@pytest.mark.parametrize("copy", ["v3_copy", "v21_copy"])
@pytest.mark.parametrize("field, value, message", [
    ("total_episodes", 5, "field 'total_episodes' is 5, but"),
    ("total_frames", 99, "field 'total_frames' is 99, but the 3 episodes hold 15 frames"),
    ("total_frames", 14, "field 'total_frames' is 14, but the 3 episodes hold 15 frames"),
    ("total_frames", None, "field 'total_frames' is None; expected"),
])
def test_info_totals_disagreeing_with_the_episodes(copy, field, value, message, request):
    root = request.getfixturevalue(copy)
    path = _edit_info(root, lambda info: info.update({field: value}))
    with pytest.raises(DatasetError, match=_names(path, message)):
        open_dataset(root)


# --- stats.json -------------------------------------------------------------------------------------------------


def test_nan_in_stats_json(v3_copy):
    path = v3_copy / "meta" / "stats.json"
    stats = json.loads(path.read_text())
    stats["action"]["std"][2] = float("nan")
    path.write_text(json.dumps(stats))  # json writes NaN, which json.loads reads back
    with pytest.raises(DatasetError, match=_names(path, "'action'/'std'", "not finite")):
        open_dataset(v3_copy)


def test_stats_json_counting_other_frames_is_rebuilt_from_the_episodes(v3_copy):
    path = v3_copy / "meta" / "stats.json"
    stats = json.loads(path.read_text())
    stats["action"]["count"] = [21]
    stats["action"]["mean"] = [0.0] * 6
    path.write_text(json.dumps(stats))
    with pytest.warns(UserWarning, match=_names(path, "counts 21 frames of 'action'", "holds 15")):
        ds = open_dataset(v3_copy)
    np.testing.assert_array_equal(ds.stats["action"]["count"], [15])
    assert ds.stats["action"]["mean"][0] > 0


# --- the folder itself and decode sizes --------------------------------------------------------------------------


def test_open_dataset_on_a_file(v3_copy):
    path = v3_copy / "meta" / "info.json"
    with pytest.raises(DatasetError, match=_names(path, "is a file, not a dataset folder", str(v3_copy))):
        open_dataset(path)


@pytest.mark.parametrize("size", [(0, 8), (-2, 4), (8, 0), (3.5, 4), (8,), "8x8"])
def test_bad_decode_sizes_name_the_size(tiny_v3, tiny_v3_images, size):
    out = np.zeros((LENGTHS_0, 8, 8, 3), np.uint8)
    for root, camera in ((tiny_v3, TOP), (tiny_v3_images, TOP)):
        ds = open_dataset(root)
        with pytest.raises(ValueError, match=re.escape(f"size {size!r}") + ".*positive ints"):
            next(ds.iter_episode_frames(0, camera, size=size))
        with pytest.raises(ValueError, match=re.escape(f"size {size!r}") + ".*positive ints"):
            ds.decode_episode_frames(0, camera, out, size=size)


def test_a_decode_size_swscale_refuses_is_a_dataset_error(tiny_v3):
    ds = open_dataset(tiny_v3)
    with pytest.raises(DatasetError, match=_names(tiny_v3 / f"videos/{TOP}/chunk-000/file-000.mp4",
                                                  "cannot convert", "to 100000x100000")):
        next(ds.iter_episode_frames(0, TOP, size=(100000, 100000)))
