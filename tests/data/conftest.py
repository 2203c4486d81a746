"""Tiny LeRobotDataset folders built with pyarrow + PyAV alone, laid out exactly as LeRobot writes them.

v3.0 (lerobot 0.6.1 layout, ``tiny_v3``): 3 episodes of 6, 5 and 4 frames at 10 fps, tasks "pick the cube" /
"place the cube" / "pick the cube", features ``observation.state`` and ``action`` (float32, 6), ``next.reward``
(float32 scalar) and two cameras:

- ``observation.images.top`` (AV1 via libsvtav1, 24x32): all three episodes concatenated in
  ``videos/observation.images.top/chunk-000/file-000.mp4`` (from_timestamp 0.0, 0.6, 1.1);
- ``observation.images.wrist`` (H.264 via libx264, 24x32, B-frames so DTS starts negative): episode 0 in
  ``file-000.mp4``, episodes 1 and 2 in ``file-001.mp4`` (from_timestamp 0.0, 0.0, 0.5);
- data: episodes 0 and 1 in ``data/chunk-000/file-000.parquet``, episode 2 in ``file-001.parquet`` (one row
  group per episode, vectors as ``fixed_size_list<float>[6]``).

So each camera's file indices and offsets differ from the data file indices and from each other.

Every camera frame is one flat colour that encodes where it belongs: red ``20 + 30 * frame_index``,
green ``40 + 70 * episode_index``, blue 60 (top) or 200 (wrist); :func:`frame_colour` gives it and
:func:`nearest_code` reads (episode, frame) back from a decoded frame.

v2.1 (lerobot 0.3.3 layout, ``tiny_v21``): the same content, one parquet (``list<float>`` vectors) and one mp4
per episode per camera, ``meta/episodes.jsonl``, ``episodes_stats.jsonl``, ``tasks.jsonl``, no ``stats.json``.

``tiny_v3_images``: the v3.0 layout with ``observation.images.top`` as an image feature (PNG bytes in a
``struct<bytes, path>`` column), no videos, ``video_path: null``.

Tests that damage a dataset take a fresh copy (``v3_copy`` / ``v21_copy`` / ``v3_images_copy``).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

FPS = 10
LENGTHS = (6, 5, 4)
TASKS = ("pick the cube", "place the cube")
EPISODE_TASK = (0, 1, 0)  # task_index of each episode
HEIGHT, WIDTH = 24, 32
TOP = "observation.images.top"
WRIST = "observation.images.wrist"
CAMERA_BLUE = {TOP: 60, WRIST: 200}
CAMERA_CODEC = {TOP: "libsvtav1", WRIST: "libx264"}
# Which mp4 (chunk, file) of each camera holds each episode.
CAMERA_FILES = {TOP: ((0, 0), (0, 0), (0, 0)), WRIST: ((0, 0), (0, 1), (0, 1))}
DATA_FILES = ((0, 0), (0, 0), (0, 1))
JOINTS = ("shoulder_pan.pos", "shoulder_lift.pos", "elbow_flex.pos", "wrist_flex.pos", "wrist_roll.pos", "gripper.pos")


def frame_colour(episode_index: int, frame_index: int, camera_key: str) -> tuple[int, int, int]:
    return 20 + 30 * frame_index, 40 + 70 * episode_index, CAMERA_BLUE[camera_key]


def frame_image(episode_index: int, frame_index: int, camera_key: str) -> np.ndarray:
    return np.broadcast_to(
        np.array(frame_colour(episode_index, frame_index, camera_key), np.uint8), (HEIGHT, WIDTH, 3)
    ).copy()


def nearest_code(frame: np.ndarray) -> tuple[int, int]:
    """(episode_index, frame_index) whose colour is nearest to the frame's mean colour."""
    red, green, _ = frame.reshape(-1, 3).mean(axis=0)
    return int(round((green - 40) / 70)), int(round((red - 20) / 30))


def state_values(episode_index: int, length: int) -> np.ndarray:
    """(T, 6) float32: 100 * episode + frame + joint / 10."""
    frames = np.arange(length, dtype=np.float32)[:, None]
    return (100.0 * episode_index + frames + np.arange(6, dtype=np.float32)[None, :] / 10).astype(np.float32)


def action_values(episode_index: int, length: int) -> np.ndarray:
    return state_values(episode_index, length) + np.float32(0.5)


def reward_values(episode_index: int, length: int) -> np.ndarray:
    return (np.arange(length) == length - 1).astype(np.float32)


def _features(image_dtype: str, cameras) -> dict:
    features = {
        "observation.state": {"dtype": "float32", "shape": [6], "names": list(JOINTS)},
        "action": {"dtype": "float32", "shape": [6], "names": list(JOINTS)},
    }
    for key in cameras:
        features[key] = {"dtype": image_dtype, "shape": [HEIGHT, WIDTH, 3], "names": ["height", "width", "channels"]}
        if image_dtype == "video":
            features[key]["info"] = {
                "video.height": HEIGHT, "video.width": WIDTH,
                "video.codec": "av1" if CAMERA_CODEC[key] == "libsvtav1" else "h264",
                "video.pix_fmt": "yuv420p", "video.fps": FPS, "video.channels": 3, "has_audio": False,
                "video.g": 2, "video.crf": 30, "video.preset": 12, "video.fast_decode": 0,
                "video.video_backend": "pyav", "video.extra_options": {}, "is_depth_map": False,
            }
    features["next.reward"] = {"dtype": "float32", "shape": [1], "names": None}
    features["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for key in ("frame_index", "episode_index", "index", "task_index"):
        features[key] = {"dtype": "int64", "shape": [1], "names": None}
    return features


def encode_mp4(path: Path, frames: list[np.ndarray], codec: str) -> None:
    """Encode RGB frames as LeRobot does (g=2, crf=30, yuv420p; pts numbered by PyAV, mp4 time base)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    options = {"g": "2", "crf": "30"}
    if codec == "libsvtav1":
        options.update({"preset": "12", "svtav1-params": "fast-decode=0"})
    with av.open(str(path), "w", options={"movflags": "faststart"}) as container:
        stream = container.add_stream(codec, rate=FPS, options=options)
        stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def encode_png(image: np.ndarray) -> bytes:
    encoder = av.CodecContext.create("png", "w")
    encoder.width, encoder.height, encoder.pix_fmt = image.shape[1], image.shape[0], "rgb24"
    packets = encoder.encode(av.VideoFrame.from_ndarray(image, format="rgb24")) + encoder.encode(None)
    return b"".join(bytes(p) for p in packets)


def _numeric_stats(values: np.ndarray) -> dict:
    values = values.reshape(len(values), -1).astype(np.float64)
    return {
        "min": values.min(0).tolist(), "max": values.max(0).tolist(), "mean": values.mean(0).tolist(),
        "std": values.std(0).tolist(), "count": [len(values)],
    }


def _episode_table(episode_index: int, start: int, image_key: str | None, vectors_as_lists: bool) -> pa.Table:
    length = LENGTHS[episode_index]
    vector = pa.list_(pa.float32()) if vectors_as_lists else pa.list_(pa.float32(), 6)
    columns = {
        "observation.state": pa.array(state_values(episode_index, length).tolist(), type=vector),
        "action": pa.array(action_values(episode_index, length).tolist(), type=vector),
    }
    if image_key is not None:
        columns[image_key] = pa.array(
            [{"bytes": encode_png(frame_image(episode_index, f, image_key)), "path": f"frame-{f:06d}.png"}
             for f in range(length)],
            type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]),
        )
    columns["next.reward"] = pa.array(reward_values(episode_index, length), type=pa.float32())
    columns["timestamp"] = pa.array((np.arange(length) / FPS).astype(np.float32), type=pa.float32())
    columns["frame_index"] = pa.array(np.arange(length), type=pa.int64())
    columns["episode_index"] = pa.array(np.full(length, episode_index), type=pa.int64())
    columns["index"] = pa.array(start + np.arange(length), type=pa.int64())
    columns["task_index"] = pa.array(np.full(length, EPISODE_TASK[episode_index]), type=pa.int64())
    return pa.table(columns)


def _write_json(path: Path, payload) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=4, ensure_ascii=False), encoding="utf-8")


def _write_tasks_parquet(path: Path) -> None:
    """meta/tasks.parquet as pandas writes a DataFrame indexed by the task string."""
    table = pa.table({"task_index": pa.array(range(len(TASKS)), pa.int64()), "task": pa.array(TASKS, pa.string())})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.3.3",
    }
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def write_tiny_v3(root: Path, *, images: bool = False) -> Path:
    """Write the v3.0 tiny dataset (video cameras, or ``images=True``: TOP as an image feature)."""
    cameras = (TOP,) if images else (TOP, WRIST)
    video_keys = () if images else cameras
    features = _features("image" if images else "video", cameras)
    starts = np.r_[0, np.cumsum(LENGTHS)[:-1]]
    # Data: one parquet writer per data file, one row group per episode.
    writers: dict[tuple[int, int], pq.ParquetWriter] = {}
    for episode_index, (chunk, file) in enumerate(DATA_FILES):
        table = _episode_table(episode_index, int(starts[episode_index]), TOP if images else None, False)
        if (chunk, file) not in writers:
            path = root / f"data/chunk-{chunk:03d}/file-{file:03d}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            writers[(chunk, file)] = pq.ParquetWriter(path, table.schema, compression="snappy", use_dictionary=True)
        writers[(chunk, file)].write_table(table)
    for writer in writers.values():
        writer.close()
    # Videos: each camera's files, episodes concatenated in order; from_timestamp = frames before / fps.
    video_columns: dict[str, list] = {}
    for key in video_keys:
        by_file: dict[tuple[int, int], list[int]] = {}
        for episode_index, location in enumerate(CAMERA_FILES[key]):
            by_file.setdefault(location, []).append(episode_index)
        chunk_col, file_col, from_col, to_col = [], [], [], []
        for (chunk, file), episode_list in by_file.items():
            frames = [frame_image(e, f, key) for e in episode_list for f in range(LENGTHS[e])]
            encode_mp4(root / f"videos/{key}/chunk-{chunk:03d}/file-{file:03d}.mp4", frames, CAMERA_CODEC[key])
            offset = 0
            for e in episode_list:
                chunk_col.append(chunk)
                file_col.append(file)
                from_col.append(offset / FPS)
                offset += LENGTHS[e]
                to_col.append(offset / FPS)
        video_columns[f"videos/{key}/chunk_index"] = pa.array(chunk_col, pa.int64())
        video_columns[f"videos/{key}/file_index"] = pa.array(file_col, pa.int64())
        video_columns[f"videos/{key}/from_timestamp"] = pa.array(from_col, pa.float64())
        video_columns[f"videos/{key}/to_timestamp"] = pa.array(to_col, pa.float64())
    # Episode metadata, 0.6.1 column order, with per-episode stats columns.
    episodes = {
        "episode_index": pa.array(range(len(LENGTHS)), pa.int64()),
        "tasks": pa.array([[TASKS[EPISODE_TASK[e]]] for e in range(len(LENGTHS))], pa.list_(pa.string())),
        "length": pa.array(LENGTHS, pa.int64()),
        "data/chunk_index": pa.array([c for c, _ in DATA_FILES], pa.int64()),
        "data/file_index": pa.array([f for _, f in DATA_FILES], pa.int64()),
        "dataset_from_index": pa.array(starts, pa.int64()),
        "dataset_to_index": pa.array(starts + np.array(LENGTHS), pa.int64()),
        **video_columns,
    }
    per_episode = [
        {"observation.state": _numeric_stats(state_values(e, n)), "action": _numeric_stats(action_values(e, n))}
        for e, n in enumerate(LENGTHS)
    ]
    for feature in ("observation.state", "action"):
        for stat in ("min", "max", "mean", "std", "count"):
            values = [s[feature][stat] for s in per_episode]
            kind = pa.int64() if stat == "count" else pa.float64()
            episodes[f"stats/{feature}/{stat}"] = pa.array(values, pa.list_(kind))
    episodes["meta/episodes/chunk_index"] = pa.array([0] * len(LENGTHS), pa.int64())
    episodes["meta/episodes/file_index"] = pa.array([0] * len(LENGTHS), pa.int64())
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(episodes), path, compression="snappy", use_dictionary=True)
    _write_tasks_parquet(root / "meta/tasks.parquet")
    all_state = np.concatenate([state_values(e, n) for e, n in enumerate(LENGTHS)])
    all_action = np.concatenate([action_values(e, n) for e, n in enumerate(LENGTHS)])
    _write_json(root / "meta/stats.json", {"observation.state": _numeric_stats(all_state),
                                           "action": _numeric_stats(all_action)})
    _write_json(root / "meta/info.json", {
        "codebase_version": "v3.0",
        "fps": FPS,
        "features": features,
        "total_episodes": len(LENGTHS),
        "total_frames": int(sum(LENGTHS)),
        "total_tasks": len(TASKS),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None if images else "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "robot_type": "so101_follower",
        "splits": {"train": f"0:{len(LENGTHS)}"},
    })
    return root


def write_tiny_v21(root: Path) -> Path:
    """Write the v2.1 tiny dataset: one parquet and one mp4 per episode per camera, jsonl metadata."""
    cameras = (TOP, WRIST)
    features = _features("video", cameras)
    for key in cameras:
        features[key]["info"] = {
            "video.height": HEIGHT, "video.width": WIDTH, "video.codec": features[key]["info"]["video.codec"],
            "video.pix_fmt": "yuv420p", "video.is_depth_map": False, "video.fps": FPS, "video.channels": 3,
            "has_audio": False,
        }
    starts = np.r_[0, np.cumsum(LENGTHS)[:-1]]
    episodes_lines, stats_lines = [], []
    for episode_index, length in enumerate(LENGTHS):
        table = _episode_table(episode_index, int(starts[episode_index]), None, True)
        path = root / f"data/chunk-000/episode_{episode_index:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        for key in cameras:
            frames = [frame_image(episode_index, f, key) for f in range(length)]
            encode_mp4(root / f"videos/chunk-000/{key}/episode_{episode_index:06d}.mp4", frames, CAMERA_CODEC[key])
        episodes_lines.append({"episode_index": episode_index, "tasks": [TASKS[EPISODE_TASK[episode_index]]],
                               "length": length})
        stats_lines.append({"episode_index": episode_index, "stats": {
            "observation.state": _numeric_stats(state_values(episode_index, length)),
            "action": _numeric_stats(action_values(episode_index, length)),
        }})
    (root / "meta").mkdir(parents=True, exist_ok=True)
    for name, lines in (("episodes.jsonl", episodes_lines), ("episodes_stats.jsonl", stats_lines),
                        ("tasks.jsonl", [{"task_index": i, "task": t} for i, t in enumerate(TASKS)])):
        (root / "meta" / name).write_text("".join(json.dumps(line) + "\n" for line in lines), encoding="utf-8")
    _write_json(root / "meta/info.json", {
        "codebase_version": "v2.1",
        "robot_type": "so101_follower",
        "total_episodes": len(LENGTHS),
        "total_frames": int(sum(LENGTHS)),
        "total_tasks": len(TASKS),
        "total_videos": len(LENGTHS) * len(cameras),
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": FPS,
        "splits": {"train": f"0:{len(LENGTHS)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": features,
    })
    return root


@pytest.fixture(scope="session")
def tiny_v3(tmp_path_factory) -> Path:
    return write_tiny_v3(tmp_path_factory.mktemp("tiny_v3"))


@pytest.fixture(scope="session")
def tiny_v21(tmp_path_factory) -> Path:
    return write_tiny_v21(tmp_path_factory.mktemp("tiny_v21"))


@pytest.fixture(scope="session")
def tiny_v3_images(tmp_path_factory) -> Path:
    return write_tiny_v3(tmp_path_factory.mktemp("tiny_v3_images"), images=True)


def _copy(source: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(source, tmp_path / "dataset"))


@pytest.fixture
def v3_copy(tiny_v3, tmp_path) -> Path:
    return _copy(tiny_v3, tmp_path)


@pytest.fixture
def v21_copy(tiny_v21, tmp_path) -> Path:
    return _copy(tiny_v21, tmp_path)


@pytest.fixture
def v3_images_copy(tiny_v3_images, tmp_path) -> Path:
    return _copy(tiny_v3_images, tmp_path)
