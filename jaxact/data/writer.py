"""LeRobotDataset v3.0 writer (pyarrow + PyAV, no torch), laid out as lerobot 0.6.1 writes it.

```
root/meta/info.json                                   codebase_version v3.0, features, totals, templates
root/meta/stats.json                                  running aggregate of the per-episode stats
root/meta/tasks.parquet                               task_index int64 + pandas index ``task``
root/meta/episodes/chunk-000/file-000.parquet         one row per episode (offsets, per-episode stats)
root/data/chunk-000/file-000.parquet                  one row group per episode, no video columns
root/videos/<video_key>/chunk-000/file-000.mp4        episodes concatenated (stream copy), per camera
```

Camera features are ``dtype: "video"`` (an mp4 per camera, the default of :func:`so101_features`) or
``dtype: "image"`` (each frame a PNG inside the data parquet, ``struct<bytes, path>`` as ``datasets.Image``).

Frames are buffered per episode: numeric values in memory, camera frames in a staging file under
``root/.staging`` (raw RGB for video features, so ``add_frame`` stays cheap; PNG for image features), plus
each frame strided for the image statistics.
``save_episode`` encodes each camera's frames into a temporary mp4 (libsvtav1 ``g=2 crf=30 preset=12
svtav1-params=fast-decode=0``, or libx264 with ``g=2 crf=30``; ``yuv420p``, ``rate=fps``), appends it to
a copy of the camera's current mp4 by a packet copy whose offset is the exact tick count of the file so far
(or starts the next file past ``video_files_size_in_mb``), and writes the new data parquet, episodes parquet,
``tasks.parquet``, ``stats.json`` and ``info.json`` under temporary names beside their targets (the paths come
from :mod:`jaxact.data.layout`, the encoder from :mod:`jaxact.data.video`).

Only when all of them are complete does a :class:`jaxact.files.FileTransaction` commit them: it hard-links
every file it replaces into ``root/.staging/save/``, writes its journal there, then renames the new files into
place, ``info.json`` last, and drops the journal. The rename of ``info.json`` is the commit point, for readers too:
:func:`jaxact.data.open_dataset` (like LeRobot, which takes ``total_episodes`` / ``total_frames`` from it) reads the
episodes ``info.json`` counts and leaves out the rows, metadata and frames a save cut off before it appended past
them. So a process death at any point leaves every episode saved before readable as it was, and
:meth:`DatasetWriter.resume` (or :func:`repair_dataset`) rolls the cut-off save back from its journal, each file
byte for byte, or keeps it if ``info.json`` was already in place. A failure raised before the commit leaves the
dataset as it was (the episode stays buffered for a retry). No saved file is ever opened for writing in place.
:meth:`DatasetWriter.resume` adds episodes to a finished dataset in new files after the last ones, as lerobot's
``resume`` does.

Cost of rewriting whole files (measured on a shared 2-core CPU, study layout: 2 cameras 480x640 AV1, 337
frames per episode, ~3.2 MB of mp4 per camera per episode): ``save_episode`` takes ~4.5 s wall / 6.7 CPU-s, almost
all of it encoding; the part that grows is the packet copy of each camera's current mp4, 0.012 s onto a 3 MB file
(episode 2) and 0.25 s onto 158 MB (episode 50), so episode 50 saves ~0.5 s (~11%) slower than episode 1 and a
50-episode recording spends ~13 s of ~225 s re-copying. ``video_files_size_in_mb`` (200 MB) bounds it: past the
cap a new file starts, so no save copies more than ~200 MB per camera. The data and episodes parquet rewrites
hold numbers only (~0.01 s). Appending in place (LeRobot keeps its writers open) was not adopted: it would give up
the guarantee that every saved episode stays readable after a crash.

Differences from lerobot 0.6.1's own writer, all invisible to its reader: files are rewritten whole at each
``save_episode`` instead of kept open (``ParquetWriter`` left open means an unreadable file after a crash);
tasks new in an episode get indices in order of first appearance (lerobot: ``list(set(tasks))`` order); the
``tasks`` column lists an episode's tasks in that order too; ``stats.json`` lists features in feature order
(lerobot: set order after the first episode); every per-episode statistic except ``count`` is stored as
double (lerobot stores integer min/max of a one-frame episode as int64); episodes are appended to an mp4 by
jaxact's own packet copy with exact tick offsets (lerobot: FFmpeg's concat demuxer, the same pts here), and
every mp4 is written with ``movflags=faststart``.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from copy import deepcopy
import dataclasses
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from jaxact import files
from jaxact.data import layout
from jaxact.data import stats as stats_lib
from jaxact.data.errors import DatasetError
from jaxact.data.layout import (
    CODEBASE_VERSION,
    DATA_PATH,
    DEFAULT_CHUNK_SIZE,
    DEFAULT_DATA_FILE_SIZE_IN_MB,
    DEFAULT_VIDEO_FILE_SIZE_IN_MB,
    INFO_PATH,
    STAGING_DIR,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_PATH,
)
from jaxact.data.video import (
    VideoEncoding,
    append_video,
    canonical_codec,
    encode_png,
    encode_video,
    probe_video_info,
    stream_span,
)
from jaxact.features import ACTION, DEFAULT_FEATURE_KEYS, IMAGE_PREFIX, OBS_STATE, SO101_MOTOR_FEATURE_NAMES

SAVE_JOURNAL_DIR = f"{STAGING_DIR}/save"  # the journal and backups of a save_episode in progress
METADATA_BUFFER_SIZE = 10  # lerobot's metadata_buffer_size: episodes rows written per flush

# The five columns LeRobot appends to every dataset's features, in its order.
DEFAULT_FEATURES: dict[str, dict] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
assert tuple(DEFAULT_FEATURES) == DEFAULT_FEATURE_KEYS

CAMERA_NAMES = ["height", "width", "channels"]
CAMERA_DTYPES = ("video", "image")  # mp4 per camera / PNG bytes in the data parquet
_MIB = 1024**2


# --------------------------------------------------------------------------------------------------------
# Feature declarations
# --------------------------------------------------------------------------------------------------------


def so101_features(
    camera_shapes: Mapping[str, tuple[int, int]],
    motor_names: Sequence[str] = SO101_MOTOR_FEATURE_NAMES,
) -> dict[str, dict]:
    """Feature dict of the study's SO-101 layout.

    ``observation.state`` and ``action``: float32 (len(motor_names),) named ``shoulder_pan.pos`` ...
    ``gripper.pos``; one ``observation.images.<cam>`` video feature (h, w, 3) per ``camera_shapes`` entry
    (``{"top": (480, 640)}``; a full ``observation.images.top`` key works too).
    """
    names = [str(name) for name in motor_names]
    if not names:
        raise ValueError("so101_features: motor_names is empty; expected the joint feature names")
    features: dict[str, dict] = {
        OBS_STATE: {"dtype": "float32", "shape": [len(names)], "names": list(names)},
        ACTION: {"dtype": "float32", "shape": [len(names)], "names": list(names)},
    }
    for camera, shape in camera_shapes.items():
        if len(tuple(shape)) != 2:
            raise ValueError(f"so101_features: camera {camera!r} shape {shape!r} must be (height, width)")
        height, width = (int(v) for v in shape)
        key = camera if camera.startswith(IMAGE_PREFIX) else IMAGE_PREFIX + camera
        features[key] = {"dtype": "video", "shape": [height, width, 3], "names": list(CAMERA_NAMES)}
    return features


def _normalize_features(features: Mapping[str, Mapping]) -> dict[str, dict]:
    """Validate user features and return info.json's features (user features, then the five defaults)."""
    if not isinstance(features, Mapping) or not features:
        raise DatasetError(f"features must be a non-empty dict of feature specs, got {features!r:.100}")
    out: dict[str, dict] = {}
    for key, spec in features.items():
        if not isinstance(key, str) or not key:
            raise DatasetError(f"feature name {key!r} must be a non-empty string")
        if "/" in key:
            raise DatasetError(f"feature {key!r}: names must not contain '/' (the stats column separator)")
        if key in DEFAULT_FEATURES:
            raise DatasetError(f"feature {key!r} is added by the writer itself; remove it from features")
        if not isinstance(spec, Mapping) or "dtype" not in spec or "shape" not in spec:
            raise DatasetError(f"feature {key!r}: expected a dict with 'dtype', 'shape' and 'names', got {spec!r}")
        spec = deepcopy(dict(spec))
        try:
            shape = [int(v) for v in spec["shape"]]
        except (TypeError, ValueError) as err:
            raise DatasetError(f"feature {key!r}: shape {spec['shape']!r} must be a list of ints") from err
        if not shape or any(v <= 0 for v in shape):
            raise DatasetError(f"feature {key!r}: shape {shape} must be non-empty with positive sizes")
        spec["shape"] = shape
        spec.setdefault("names", None)
        dtype = spec["dtype"]
        if dtype in CAMERA_DTYPES:
            if len(shape) != 3 or shape[2] != 3:
                raise DatasetError(f"feature {key!r}: {dtype} shape {shape} must be [height, width, 3]")
            if dtype == "video" and (shape[0] % 2 or shape[1] % 2):
                raise DatasetError(f"feature {key!r}: video shape {shape} needs even height and width for yuv420p")
            names = spec["names"]
            if not isinstance(names, (list, tuple)) or len(names) != 3 or names[2] not in ("channel", "channels"):
                raise DatasetError(
                    f"feature {key!r}: {dtype} names {names!r} must be {CAMERA_NAMES} (LeRobot reads the channel "
                    "axis from names[2])"
                )
            spec["names"] = list(names)
        else:
            try:
                np_dtype = np.dtype(dtype)
            except TypeError as err:
                raise DatasetError(
                    f"feature {key!r}: dtype {dtype!r} is not a numpy dtype nor 'video' / 'image'"
                ) from err
            if np_dtype.kind not in "biuf" or str(np_dtype) != dtype:
                raise DatasetError(
                    f"feature {key!r}: dtype {dtype!r} must be a numeric numpy dtype name such as 'float32'"
                )
            if len(shape) != 1:
                raise DatasetError(f"feature {key!r}: numeric shape {shape} must be 1-D, e.g. [6]")
            names = spec["names"]
            if isinstance(names, (list, tuple)) and len(names) != shape[0]:
                raise DatasetError(f"feature {key!r}: {len(names)} names for shape {shape}")
            if isinstance(names, tuple):
                spec["names"] = list(names)
        out[key] = spec
    for key, spec in DEFAULT_FEATURES.items():
        out[key] = deepcopy(spec)
    return out


# --------------------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------------------


def _plain_number(value) -> int | float:
    """int stays int (LeRobot's defaults), other numbers become float (as ``update_chunk_settings`` stores)."""
    return int(value) if float(value).is_integer() and not isinstance(value, (float, np.floating)) else float(value)


def _size_mb(path: Path) -> float:
    return path.stat().st_size / _MIB


def _remove_if_empty(folder: Path) -> None:
    try:
        folder.rmdir()
    except OSError:  # not empty, or gone
        pass


def _hf_feature(spec: Mapping) -> dict:
    """The ``datasets`` Features JSON of one non-video feature (``Value``, fixed-length ``List`` or ``Image``)."""
    if spec["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": spec["dtype"], "_type": "Value"}
    if list(spec["shape"]) == [1]:
        return value
    return {"feature": value, "length": int(spec["shape"][0]), "_type": "List"}


def _arrow_type(spec: Mapping) -> pa.DataType:
    if spec["dtype"] == "image":
        return pa.struct([pa.field("bytes", pa.binary()), pa.field("path", pa.string())])
    scalar = pa.from_numpy_dtype(np.dtype(spec["dtype"]))
    if list(spec["shape"]) == [1]:
        return scalar
    return pa.list_(pa.field("element", scalar), int(spec["shape"][0]))


def _tasks_table(tasks: Sequence[str]) -> pa.Table:
    """``tasks.parquet`` as ``DataFrame({"task_index": ...}, index=Index(tasks, name="task")).to_parquet()``."""
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [
            {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
             "metadata": {"encoding": "UTF-8"}}
        ],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "attributes": {},
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.3.3",
    }
    schema = pa.schema(
        [pa.field("task_index", pa.int64()), pa.field("task", pa.string())],
        metadata={"pandas": json.dumps(pandas_meta)},
    )
    return pa.table(
        {"task_index": pa.array(np.arange(len(tasks), dtype=np.int64)), "task": pa.array(list(tasks), pa.string())},
        schema=schema,
    )


def _stat_arrow_type(name: str, value: np.ndarray) -> pa.DataType:
    inner: pa.DataType = pa.int64() if name == "count" else pa.float64()
    for _ in range(np.asarray(value).ndim):
        inner = pa.list_(inner)
    return inner


def _stat_to_python(name: str, value: np.ndarray):
    array = np.asarray(value)
    return array.astype(np.int64 if name == "count" else np.float64).tolist()


# --------------------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------------------


@dataclass
class _CameraBuffer:
    """One camera's frames of the episode being recorded."""

    staging_path: Path
    handle: Any  # open binary file: raw (H, W, 3) uint8 frames (video) or concatenated PNG files (image)
    stats_frames: list  # each frame strided for statistics, (3, h, w) uint8
    num_frames: int = 0
    num_bytes: int = 0  # bytes in the staging file
    png_sizes: list = dataclasses.field(default_factory=list)  # image features: bytes of each frame's PNG


def _resume_columns(video_keys: Sequence[str]) -> list[str]:
    """Episodes-file columns that resuming needs."""
    columns = ["episode_index", "data/chunk_index", "data/file_index", "dataset_to_index",
               "meta/episodes/chunk_index", "meta/episodes/file_index"]
    for key in video_keys:
        columns += [f"videos/{key}/chunk_index", f"videos/{key}/file_index"]
    return columns


class DatasetWriter:
    """Records episodes into a new LeRobotDataset v3.0 folder. Make one with :meth:`create`.

    ```
    with DatasetWriter.create(root, fps=30, features=so101_features({"top": (480, 640)})) as writer:
        for _ in range(num_episodes):
            for t in range(T):
                writer.add_frame({"observation.state": s, "action": a, "observation.images.top": rgb}, task="...")
            writer.save_episode()
    ```
    """

    def __init__(self, *_args, **_kwargs):
        raise TypeError("use DatasetWriter.create(root, fps, features, ...) to make a DatasetWriter")

    # ---- construction ------------------------------------------------------------------------------------

    @classmethod
    def create(
        cls,
        root: str | os.PathLike,
        fps: int,
        features: Mapping[str, Mapping],
        robot_type: str | None = None,
        video_codec: str = "libsvtav1",
        *,
        overwrite: bool = False,
        video_crf: int | None = 30,
        video_gop: int | None = 2,
        chunks_size: int = DEFAULT_CHUNK_SIZE,
        data_files_size_in_mb: float = DEFAULT_DATA_FILE_SIZE_IN_MB,
        video_files_size_in_mb: float = DEFAULT_VIDEO_FILE_SIZE_IN_MB,
    ) -> DatasetWriter:
        """Start a new dataset at ``root``.

        ``root`` must not exist or be an empty folder. With ``overwrite=True`` an existing LeRobot dataset
        there (a folder with ``meta/info.json``) is replaced: its own files (``meta/``, ``data/``, ``videos/`` in
        the v3.0 or v2.1 layout) are deleted in the same commit as the first saved episode, and stay as they are
        if none is saved; other files in the folder are kept. Any other non-empty folder is refused.
        ``video_codec``: ``"libsvtav1"`` (LeRobot's default, alias ``"av1"``) or ``"h264"`` (libx264).
        """
        if isinstance(fps, bool) or not isinstance(fps, (int, np.integer)) or fps <= 0:
            raise DatasetError(f"fps must be a positive int (LeRobot stores an int), got {fps!r}")
        if isinstance(chunks_size, bool) or not isinstance(chunks_size, (int, np.integer)) or chunks_size <= 0:
            raise DatasetError(f"chunks_size must be a positive int, got {chunks_size!r}")
        for name, value in (
            ("data_files_size_in_mb", data_files_size_in_mb),
            ("video_files_size_in_mb", video_files_size_in_mb),
        ):
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not value > 0:
                raise DatasetError(f"{name} must be a positive number of MiB, got {value!r}")
        for name, value, lowest in (("video_crf", video_crf, 0), ("video_gop", video_gop, 1)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lowest):
                raise DatasetError(f"{name} must be None or an int >= {lowest}, got {value!r}")
        if robot_type is not None and not isinstance(robot_type, str):
            raise DatasetError(f"robot_type must be a string or None, got {robot_type!r}")
        all_features = _normalize_features(features)
        has_video = any(spec["dtype"] == "video" for spec in all_features.values())
        encoding = VideoEncoding.from_name(video_codec, crf=video_crf, g=video_gop) if has_video else None

        root = Path(root)
        replaced: list[Path] = []
        if root.exists():
            if not root.is_dir():
                raise DatasetError(f"dataset root {root} exists and is not a folder")
            if any(root.iterdir()):
                if not overwrite:
                    raise DatasetError(
                        f"dataset root {root} exists and is not empty; refusing to write over it "
                        "(choose a new folder, or pass overwrite=True to replace a LeRobot dataset there)"
                    )
                if files.pending_journal(root / SAVE_JOURNAL_DIR) is not None:
                    repair_dataset(root)  # finish or undo an interrupted save first: the old dataset is whole again
                if not (root / INFO_PATH).is_file():
                    raise DatasetError(
                        f"dataset root {root} is not empty and holds no {INFO_PATH}; overwrite=True only "
                        "replaces a LeRobot dataset, this folder is left untouched"
                    )
                replaced = [p for p in layout.own_files(root) if STAGING_DIR not in p.relative_to(root).parts]
        root.mkdir(parents=True, exist_ok=True)

        self = object.__new__(cls)
        self._init_state(root, int(fps), all_features, robot_type, encoding, int(chunks_size),
                         _plain_number(data_files_size_in_mb), _plain_number(video_files_size_in_mb))
        if replaced:
            # The old dataset's files go with the first episode's commit, not before.
            self._replaced_files = replaced
            files.remove_tree(root / STAGING_DIR)
        else:
            files.atomic_write_json(root / INFO_PATH, self._info)
        return self

    @classmethod
    def resume(cls, root: str | os.PathLike) -> DatasetWriter:
        """Reopen a v3.0 dataset (written by this writer or lerobot 0.4+) to record more episodes.

        As lerobot's ``resume``: new episodes go to new data, video and episodes files after the last ones;
        no file that holds saved episodes is ever written again, so they stay as they are whatever happens.
        Codec, GOP and CRF come from the cameras' ``info`` blocks. First :func:`repair_dataset` runs: a
        ``save_episode`` cut off by a crash is rolled back (or finished, if its ``info.json`` was in place), and
        what a writer that died mid-episode left (``.staging/``, ``.*.tmp``) is removed.
        """
        root = Path(root)
        info_path = root / INFO_PATH
        if info_path.is_file() or files.pending_journal(root / SAVE_JOURNAL_DIR) is not None:
            repair_dataset(root)
        try:
            info = json.loads(info_path.read_text(encoding="utf-8"))
        except FileNotFoundError as err:
            raise DatasetError(f"cannot resume {root}: {INFO_PATH} does not exist") from err
        except json.JSONDecodeError as err:
            raise DatasetError(f"cannot resume {root}: {info_path} is not valid JSON ({err})") from err
        if info.get("codebase_version") != CODEBASE_VERSION:
            raise DatasetError(f"cannot resume {root}: codebase_version {info.get('codebase_version')!r}, the "
                               f"writer appends to {CODEBASE_VERSION} datasets only")
        features = info.get("features") or {}
        has_video = any(spec.get("dtype") == "video" for spec in features.values())
        for key, allowed in (("data_path", (DATA_PATH,)), ("video_path", (VIDEO_PATH,) if has_video else (VIDEO_PATH, None))):
            if info.get(key) not in allowed:
                raise DatasetError(f"cannot resume {root}: {key} is {info.get(key)!r}, expected {allowed[0]!r}")
        for key, spec in DEFAULT_FEATURES.items():
            found = features.get(key)
            if not found or found.get("dtype") != spec["dtype"] or list(found.get("shape", ())) != spec["shape"]:
                raise DatasetError(f"cannot resume {root}: feature {key!r} is {found!r}, expected {spec}")
        user = {k: v for k, v in features.items() if k not in DEFAULT_FEATURES}
        all_features = _normalize_features(user)
        for key in DEFAULT_FEATURES:  # keep the stored entries (converted datasets add "fps" to them)
            all_features[key] = deepcopy(features[key])

        encoding = None
        video_keys = [k for k, spec in all_features.items() if spec["dtype"] == "video"]
        if video_keys:
            camera_info = all_features[video_keys[0]].get("info") or {}
            codec = camera_info.get("video.codec", "libsvtav1")
            encoding = VideoEncoding.from_name(codec, crf=camera_info.get("video.crf", 30),
                                               g=camera_info.get("video.g", 2))
            for key in video_keys[1:]:
                other = (all_features[key].get("info") or {}).get("video.codec", codec)
                if canonical_codec(other) != encoding.vcodec:
                    raise DatasetError(f"cannot resume {root}: cameras use different codecs ({codec!r}, {other!r})")

        self = object.__new__(cls)
        self._init_state(root, int(info["fps"]), all_features, info.get("robot_type"), encoding,
                         int(info.get("chunks_size", DEFAULT_CHUNK_SIZE)),
                         info.get("data_files_size_in_mb", DEFAULT_DATA_FILE_SIZE_IN_MB),
                         info.get("video_files_size_in_mb", DEFAULT_VIDEO_FILE_SIZE_IN_MB))
        self._info.update({k: v for k, v in info.items() if k not in self._info})  # e.g. lerobot's "tools"

        episode_files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
        rows = []
        for path in episode_files:
            try:
                rows.extend(pq.read_table(path, columns=_resume_columns(video_keys)).to_pylist())
            except (pa.ArrowInvalid, KeyError, OSError) as err:
                raise DatasetError(f"cannot resume {root}: {path} is not a readable episodes file ({err})") from err
        total_episodes, total_frames = int(info.get("total_episodes", 0)), int(info.get("total_frames", 0))
        if [r["episode_index"] for r in rows] != list(range(total_episodes)) or (
            rows and rows[-1]["dataset_to_index"] != total_frames
        ):
            raise DatasetError(f"cannot resume {root}: the episodes files hold episodes "
                               f"{[r['episode_index'] for r in rows]} up to frame "
                               f"{rows[-1]['dataset_to_index'] if rows else 0}; info.json says {total_episodes} "
                               f"episodes, {total_frames} frames")
        if rows:
            last = rows[-1]
            self._num_episodes, self._total_frames = total_episodes, total_frames
            self._data_file, self._data_tables = (last["data/chunk_index"], last["data/file_index"]), None
            self._meta_file, self._meta_rows = (last["meta/episodes/chunk_index"],
                                                last["meta/episodes/file_index"]), None
            self._meta_schema = pq.read_schema(episode_files[-1]).remove_metadata()
            for key in video_keys:
                self._video_file[key] = (last[f"videos/{key}/chunk_index"], last[f"videos/{key}/file_index"])
            self._closed_video_files = set(video_keys)
            tasks_path = root / TASKS_PATH
            try:
                tasks = pq.read_table(tasks_path, columns=["task_index", "task"]).to_pylist()
            except (FileNotFoundError, pa.ArrowInvalid, KeyError) as err:
                raise DatasetError(f"cannot resume {root}: {tasks_path} is missing or unreadable ({err})") from err
            self._tasks = {t["task"]: int(t["task_index"]) for t in sorted(tasks, key=lambda t: t["task_index"])}
            if sorted(self._tasks.values()) != list(range(len(self._tasks))):
                raise DatasetError(f"cannot resume {root}: {tasks_path} task_index values are not 0..N-1")
            self._stats = stats_lib.load_norm_stats(root / STATS_PATH)
            self._info.update(total_episodes=total_episodes, total_frames=total_frames, total_tasks=len(self._tasks),
                              splits={"train": f"0:{total_episodes}"})
        return self

    def _init_state(self, root, fps, features, robot_type, encoding, chunks_size, data_mb, video_mb) -> None:
        self._root = root
        self._fps = fps
        self._features = features
        self._encoding = encoding
        self._info: dict[str, Any] = {
            "codebase_version": CODEBASE_VERSION,
            "fps": fps,
            "features": features,
            "total_episodes": 0,
            "total_frames": 0,
            "total_tasks": 0,
            "chunks_size": chunks_size,
            "data_files_size_in_mb": data_mb,
            "video_files_size_in_mb": video_mb,
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if encoding is not None else None,
            "robot_type": robot_type,
            "splits": {},
        }
        self._video_keys = [k for k, spec in features.items() if spec["dtype"] == "video"]
        self._image_keys = [k for k, spec in features.items() if spec["dtype"] == "image"]
        self._camera_keys = [k for k, spec in features.items() if spec["dtype"] in CAMERA_DTYPES]
        self._user_keys = [k for k in features if k not in DEFAULT_FEATURES]
        self._numeric_user_keys = [k for k in self._user_keys if features[k]["dtype"] not in CAMERA_DTYPES]
        self._data_keys = [k for k, spec in features.items() if spec["dtype"] != "video"]
        hf_features = {"info": {"features": {k: _hf_feature(features[k]) for k in self._data_keys}}}
        # `datasets` adds a 16-hex fingerprint of the table's history; here: one of the features JSON.
        hf_features["fingerprint"] = hashlib.sha256(json.dumps(hf_features).encode()).hexdigest()[:16]
        self._data_schema = pa.schema(
            [pa.field(k, _arrow_type(features[k])) for k in self._data_keys],
            metadata={"huggingface": json.dumps(hf_features)},
        )
        self._tasks: dict[str, int] = {}
        self._stats: dict[str, dict[str, np.ndarray]] | None = None
        self._total_frames = 0
        self._num_episodes = 0
        # Current data parquet: its (chunk, file), the episode tables it holds and their number of frames.
        self._data_file: tuple[int, int] | None = None
        self._data_tables: list[pa.Table] = []
        self._data_file_frames = 0
        # Current episodes parquet and its rows.
        self._meta_file: tuple[int, int] | None = None
        self._meta_rows: list[dict] = []
        self._meta_schema: pa.Schema | None = None
        # Per camera: the (chunk, file) of its current mp4; cameras whose current file must not grow (resume).
        self._video_file: dict[str, tuple[int, int]] = {}
        self._closed_video_files: set[str] = set()
        self._finalized = False
        self._failure: str | None = None  # why a save_episode failed half-way, if one did
        self._replaced_files: list[Path] = []  # overwrite=True: the old dataset's files, deleted by the first save
        self._reset_episode_buffer()

    # ---- properties --------------------------------------------------------------------------------------

    @property
    def root(self) -> Path:
        return self._root

    @property
    def fps(self) -> int:
        return self._fps

    @property
    def features(self) -> dict[str, dict]:
        """info.json's features (user features, then the five defaults); a copy."""
        return deepcopy(self._features)

    @property
    def num_episodes(self) -> int:
        """Episodes saved so far."""
        return self._num_episodes

    @property
    def num_frames(self) -> int:
        """Frames saved so far (the episode being recorded not included)."""
        return self._total_frames

    @property
    def episode_num_frames(self) -> int:
        """Frames added to the episode being recorded."""
        return len(self._frame_tasks)

    @property
    def tasks(self) -> dict[str, int]:
        """``{task: task_index}`` of the saved episodes."""
        return dict(self._tasks)

    # ---- recording ---------------------------------------------------------------------------------------

    def _reset_episode_buffer(self, delete_staging: bool = False) -> None:
        for camera in getattr(self, "_cameras", {}).values():
            camera.handle.close()
            if delete_staging:
                camera.staging_path.unlink(missing_ok=True)
        self._frame_values: dict[str, list[np.ndarray]] = {k: [] for k in self._numeric_user_keys}
        self._frame_tasks: list[str] = []
        self._cameras: dict[str, _CameraBuffer] = {}

    def _check_open(self) -> None:
        if self._failure is not None:
            raise DatasetError(self._failure)
        if self._finalized:
            raise DatasetError(f"the writer of {self._root} is finalized; create a new one to record more")

    def _validate_numeric(self, key: str, value: Any) -> np.ndarray:
        spec = self._features[key]
        dtype = np.dtype(spec["dtype"])
        shape = tuple(spec["shape"])
        array = np.asarray(value)
        if array.shape == () and shape == (1,):
            array = array.reshape(1)
        if array.shape != shape:
            raise DatasetError(
                f"frame[{key!r}]: expected {spec['dtype']} of shape {shape}, got shape {array.shape} ({array.dtype})"
            )
        if array.dtype != dtype:
            if not (np.issubdtype(array.dtype, np.number) or array.dtype == np.bool_) or not np.can_cast(
                array.dtype, dtype, casting="same_kind"
            ):
                raise DatasetError(
                    f"frame[{key!r}]: expected dtype {spec['dtype']} of shape {shape}, got dtype {array.dtype} "
                    "which does not cast to it without changing kind"
                )
            array = array.astype(dtype)
        if dtype.kind == "f" and not np.all(np.isfinite(array)):
            raise DatasetError(f"frame[{key!r}]: holds non-finite values {array.tolist()}")
        return np.array(array, copy=True)

    def _validate_camera(self, key: str, value: Any) -> np.ndarray:
        spec = self._features[key]
        shape = tuple(spec["shape"])
        array = np.asarray(value)
        if array.dtype != np.uint8 or array.shape != shape:
            raise DatasetError(
                f"frame[{key!r}]: expected a uint8 RGB image of shape {shape} (height, width, channels), "
                f"got {array.dtype} of shape {array.shape}"
            )
        return array

    def add_frame(self, frame: Mapping[str, Any], task: str) -> None:
        """Append one frame to the episode being recorded.

        ``frame`` holds every declared feature except the five defaults (``timestamp`` is ``frame_index /
        fps``, the indices are assigned by the writer): numeric values with the declared shape and a dtype of
        the same kind (cast to the declared one), camera images uint8 (H, W, 3). ``task``: the frame's task.
        """
        self._check_open()
        if not isinstance(frame, Mapping):
            raise DatasetError(f"frame must be a dict of feature values, got {type(frame).__name__}")
        if not isinstance(task, str) or not task:
            raise DatasetError(f"task must be a non-empty string, got {task!r}")
        missing = [k for k in self._user_keys if k not in frame]
        extra = [k for k in frame if k not in self._user_keys]
        if missing or extra:
            reserved = [k for k in extra if k in DEFAULT_FEATURES]
            raise DatasetError(
                f"frame keys do not match the features: missing {missing}, unexpected {extra}"
                + (f" ({reserved} are set by the writer)" if reserved else "")
            )
        numeric = {k: self._validate_numeric(k, frame[k]) for k in self._numeric_user_keys}
        images = {k: self._validate_camera(k, frame[k]) for k in self._camera_keys}
        encoded = {k: encode_png(images[k]) if k in self._image_keys else np.ascontiguousarray(images[k]).tobytes()
                   for k in self._camera_keys}

        touched: list[_CameraBuffer] = []
        try:
            for key, data in encoded.items():
                camera = self._cameras.get(key)
                if camera is None:
                    staging = self._root / STAGING_DIR
                    staging.mkdir(parents=True, exist_ok=True)
                    suffix = "png" if key in self._image_keys else "rgb"
                    path = staging / f"episode-{self._num_episodes:06d}.{key}.{suffix}"
                    camera = _CameraBuffer(staging_path=path, handle=open(path, "wb"), stats_frames=[])
                    self._cameras[key] = camera
                touched.append(camera)
                camera.handle.write(data)
        except OSError as error:
            # Undo this frame's bytes in every camera touched so that each camera keeps exactly its T frames.
            for camera in touched:
                camera.handle.seek(camera.num_bytes)
                camera.handle.truncate()
            raise DatasetError(
                f"add_frame: staging camera frames under {self._root / STAGING_DIR} failed ({error}); the frame "
                "was not added"
            ) from error
        for key, image in images.items():
            camera = self._cameras[key]
            camera.stats_frames.append(np.array(stats_lib.downsample_for_stats(image), copy=True))
            camera.num_frames += 1
            camera.num_bytes += len(encoded[key])
            if key in self._image_keys:
                camera.png_sizes.append(len(encoded[key]))
        for key, value in numeric.items():
            self._frame_values[key].append(value)
        self._frame_tasks.append(task)

    def discard_episode(self) -> None:
        """Drop the frames added since the last :meth:`save_episode`."""
        self._reset_episode_buffer(delete_staging=True)

    def save_episode(self) -> int:
        """Write the episode being recorded; returns its ``episode_index``.

        Every new or changed file is first written under a temporary name; only when all of them are complete
        are they renamed into place (videos, data, tasks, episodes, stats.json, info.json last: the commit point;
        see the module docstring). If anything fails before that, nothing in the dataset has changed and the
        episode stays buffered: call ``save_episode()`` again or ``discard_episode()``. A failure while renaming
        rolls the save back and stops the writer; if even that fails, :meth:`resume` rolls it back. Time: the
        episode's encoding plus a packet copy of each camera's current mp4 (at most ``video_files_size_in_mb``;
        measured in the module docstring: ~0.25 s per camera at episode 50 of the study layout, beside ~4.5 s of
        encoding).
        """
        self._check_open()
        length = len(self._frame_tasks)
        if length == 0:
            raise DatasetError("save_episode: no frames were added since the last save; call add_frame first")
        episode_index = self._num_episodes
        from_index = self._total_frames

        # New tasks get the next indices, in order of first appearance.
        episode_tasks = list(dict.fromkeys(self._frame_tasks))
        tasks = dict(self._tasks)
        for task in episode_tasks:
            tasks.setdefault(task, len(tasks))

        columns: dict[str, np.ndarray] = {k: np.stack(v) for k, v in self._frame_values.items()}
        columns["timestamp"] = np.arange(length) / self._fps  # float64, as LeRobot's frame_index / fps
        columns["frame_index"] = np.arange(length, dtype=np.int64)
        columns["episode_index"] = np.full(length, episode_index, dtype=np.int64)
        columns["index"] = np.arange(from_index, from_index + length, dtype=np.int64)
        columns["task_index"] = np.array([tasks[t] for t in self._frame_tasks], dtype=np.int64)
        for key in self._image_keys:
            camera = self._cameras[key]
            camera.handle.flush()
            blob = camera.staging_path.read_bytes()
            ends = np.cumsum(camera.png_sizes)
            columns[key] = [blob[end - size:end] for end, size in zip(ends, camera.png_sizes)]

        # Per-episode statistics, in feature order (cameras from the strided staged frames).
        episode_stats: dict[str, dict[str, np.ndarray]] = {}
        for key, spec in self._features.items():
            if spec["dtype"] in CAMERA_DTYPES:
                camera = self._cameras[key]
                picked = [camera.stats_frames[i] for i in stats_lib.image_sample_indices(camera.num_frames)]
                episode_stats[key] = stats_lib.image_stats_from_samples(np.stack(picked))
            else:
                values = columns[key]
                if list(spec["shape"]) == [1]:
                    values = values.reshape(length)  # shape-(1,) features are scalar columns
                episode_stats[key] = stats_lib.numeric_stats(values)

        transaction = files.FileTransaction(self._root, self._root / SAVE_JOURNAL_DIR)
        state: dict[str, Any] = {}  # writer state to adopt once the staged files are in place
        encoded: dict[str, Path] = {}
        try:
            encoded = self._encode_episode_videos(episode_index)
            self._stage_episode_videos(transaction, episode_index, encoded, state)
            data_columns = self._stage_episode_data(transaction, columns, length, from_index, state)
            row: dict[str, Any] = {"episode_index": episode_index, "tasks": episode_tasks, "length": length,
                                   **data_columns, **state["video_columns"]}
            for feature, feature_stats in episode_stats.items():
                for name, value in feature_stats.items():
                    row[f"stats/{feature}/{name}"] = value
            if len(tasks) != len(self._tasks):
                table = _tasks_table(list(tasks))
                transaction.stage(self._root / TASKS_PATH, lambda tmp: pq.write_table(table, tmp))
            self._stage_episode_metadata(transaction, row, state)
            new_stats = episode_stats if self._stats is None else stats_lib.aggregate_stats([self._stats, episode_stats])
            transaction.stage(self._root / STATS_PATH,
                              lambda tmp: files.dump_json(tmp, stats_lib.stats_to_json(new_stats)))
            info = deepcopy(self._info)
            info["features"] = state.get("features", info["features"])
            info["total_episodes"] = episode_index + 1
            info["total_frames"] = from_index + length
            info["total_tasks"] = len(tasks)
            info["splits"] = {"train": f"0:{episode_index + 1}"}
            transaction.stage(self._root / INFO_PATH, lambda tmp: files.dump_json(tmp, info))  # the commit point
            if self._replaced_files:
                # overwrite=True: the old dataset goes in this commit. Its info.json first (until the new one is
                # in place the folder is no dataset, never a mix of two), then its files no new one replaces.
                staged = {path for _, path in transaction.staged}
                transaction.delete(self._root / INFO_PATH)
                for path in self._replaced_files:
                    if path not in staged:
                        transaction.delete(path)
        except BaseException as error:
            transaction.abort()
            for path in encoded.values():
                path.unlink(missing_ok=True)
            if isinstance(error, DatasetError) or not isinstance(error, Exception):
                raise  # DatasetErrors say what happened already; KeyboardInterrupt & co. pass through
            raise DatasetError(
                f"save_episode of episode {episode_index} failed before anything in {self._root} changed ({error!r});"
                " the episode is still buffered: call save_episode() again or discard_episode()"
            ) from error

        try:
            transaction.commit()
        except BaseException as error:
            journal = files.pending_journal(self._root / SAVE_JOURNAL_DIR)
            if journal is None:  # failed while backing up or journaling: no file was renamed
                for path in encoded.values():
                    path.unlink(missing_ok=True)
                if not isinstance(error, Exception):
                    raise
                raise DatasetError(
                    f"save_episode of episode {episode_index} failed before anything in {self._root} changed "
                    f"({error!r}); the episode is still buffered: call save_episode() again or discard_episode()"
                ) from error
            try:
                outcome = files.recover(self._root, self._root / SAVE_JOURNAL_DIR)
                done = (f"the dataset was {outcome} to its {self._num_episodes} saved episodes" if outcome
                        == "rolled back" else f"episode {episode_index} was saved")
            except Exception as recover_error:  # the file system is failing: leave the journal for resume()
                done = (f"rolling back failed too ({recover_error!r}); DatasetWriter.resume({str(self._root)!r}) or "
                        f"repair_dataset() rolls it back from {journal}")
            self._failure = (
                f"save_episode of episode {episode_index} failed while renaming its files into {self._root} "
                f"({error!r}); {done}; this writer accepts nothing more"
            )
            raise DatasetError(self._failure) from error
        for path in encoded.values():
            path.unlink(missing_ok=True)
        if self._replaced_files:
            self._replaced_files = []
            for folder in layout.own_folders(self._root):
                _remove_if_empty(folder)

        # Everything is on disk: adopt the new state.
        self._info = info
        self._features = info["features"]
        self._tasks = tasks
        self._stats = new_stats
        self._num_episodes = episode_index + 1
        self._total_frames = from_index + length
        self._data_file, self._data_tables, self._data_file_frames = state["data"]
        self._meta_file, self._meta_rows, self._meta_schema = state["meta"]
        self._video_file.update(state["video_files"])
        self._closed_video_files.clear()
        self._reset_episode_buffer(delete_staging=True)
        return episode_index

    # ---- episode parts (each stages files and returns the state to adopt once they are renamed) ------------

    def _encode_episode_videos(self, episode_index: int) -> dict[str, Path]:
        """Encode each camera's staged frames into a temporary mp4 under the staging folder."""
        if not self._video_keys:
            return {}
        staging = self._root / STAGING_DIR
        encoded: dict[str, Path] = {}

        def encode(key: str) -> None:
            camera = self._cameras[key]
            camera.handle.flush()
            height, width, _ = self._features[key]["shape"]
            frames = np.memmap(camera.staging_path, dtype=np.uint8, mode="r",
                               shape=(camera.num_frames, height, width, 3))
            try:
                encoded[key] = files.write_new(staging / f"episode-{episode_index:06d}.{key}.mp4",
                                               lambda tmp: encode_video(frames, tmp, self._fps, self._encoding),
                                               sync=False)  # synced below if it is moved into place
            finally:
                del frames

        try:
            with ThreadPoolExecutor(max_workers=len(self._video_keys)) as pool:
                for future in [pool.submit(encode, key) for key in self._video_keys]:
                    future.result()
        except Exception as error:
            for path in encoded.values():
                path.unlink(missing_ok=True)
            raise DatasetError(
                f"encoding episode {episode_index} with {self._encoding.encoder_name} failed ({error}); nothing in "
                f"{self._root} changed and the episode is still buffered: call save_episode() again or "
                "discard_episode()"
            ) from error
        return {key: encoded[key] for key in self._video_keys}

    def _stage_episode_videos(self, transaction: files.FileTransaction, episode_index: int,
                              encoded: dict[str, Path], state: dict) -> None:
        """Per camera: the episode mp4 becomes a new file, or is appended to a copy of the current one.

        Puts the episode's ``videos/*`` columns in ``state["video_columns"]``, the new current files in
        ``state["video_files"]`` and, for episode 0, the features with each camera's probed ``info`` in
        ``state["features"]``.
        """
        state["video_columns"], state["video_files"] = {}, {}
        features = deepcopy(self._features)
        chunks_size = self._info["chunks_size"]
        for key in self._video_keys:
            episode_mp4 = encoded[key]
            span = stream_span(episode_mp4)
            duration_s = span.duration_ticks * span.time_base
            current = self._video_file.get(key)
            if current is None:
                target = (0, 0)
            elif key in self._closed_video_files:  # resumed: the last file is never appended to
                target = layout.next_chunk_file(*current, chunks_size)
            else:
                current_path = self._root / layout.video_path(key, *current)
                too_big = _size_mb(current_path) + _size_mb(episode_mp4) >= self._info["video_files_size_in_mb"]
                target = layout.next_chunk_file(*current, chunks_size) if too_big else current
            path = self._root / layout.video_path(key, *target)
            if target == current:
                appended: dict[str, Fraction] = {}

                def write(tmp: Path, existing: Path = path, episode: Path = episode_mp4) -> None:
                    appended["start_s"] = append_video(existing, episode, tmp)

                staged = transaction.stage(path, write)
                start_s = appended["start_s"]
            else:
                files.fsync_file(episode_mp4)
                transaction.stage_file(episode_mp4, path)
                staged = episode_mp4
                start_s = Fraction(0)
            if episode_index == 0:
                info = probe_video_info(staged, self._encoding)
                features[key]["info"] = {**(features[key].get("info") or {}), **info}
            state["video_files"][key] = target
            state["video_columns"].update({
                f"videos/{key}/chunk_index": target[0],
                f"videos/{key}/file_index": target[1],
                f"videos/{key}/from_timestamp": float(start_s),
                f"videos/{key}/to_timestamp": float(start_s + duration_s),
            })
        if episode_index == 0:
            state["features"] = features

    def _stage_episode_data(self, transaction: files.FileTransaction, columns: dict[str, np.ndarray], length: int,
                            from_index: int, state: dict) -> dict[str, int]:
        """The data parquet with the episode as one more row group (or a new file past the size cap)."""
        arrays = []
        for key in self._data_keys:
            spec = self._features[key]
            if spec["dtype"] == "image":  # datasets' Image(): struct of the PNG bytes and the frame's file name
                paths = [f"frame-{t:06d}.png" for t in range(length)]
                arrays.append(pa.StructArray.from_arrays(
                    [pa.array(columns[key], pa.binary()), pa.array(paths, pa.string())],
                    fields=list(self._data_schema.field(key).type)))
                continue
            values = columns[key].astype(np.dtype(spec["dtype"]))
            if list(spec["shape"]) == [1]:
                arrays.append(pa.array(values.reshape(length)))
            else:
                arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)),
                                                                type=self._data_schema.field(key).type))
        table = pa.Table.from_arrays(arrays, schema=self._data_schema)

        data_file, tables, file_frames = self._data_file, self._data_tables, self._data_file_frames
        chunks_size = self._info["chunks_size"]
        if data_file is None:
            data_file = (0, 0)
        elif tables is None:  # resumed: the last file is never appended to
            data_file, tables, file_frames = layout.next_chunk_file(*data_file, chunks_size), [], 0
        else:
            size_mb = _size_mb(self._root / layout.data_path(*data_file))
            per_frame_mb = size_mb / file_frames if file_frames else 0.0
            if size_mb + per_frame_mb * length >= self._info["data_files_size_in_mb"]:
                data_file, tables, file_frames = layout.next_chunk_file(*data_file, chunks_size), [], 0
        tables = [*tables, table]

        def write(tmp: Path) -> None:
            with pq.ParquetWriter(tmp, self._data_schema, compression="snappy", use_dictionary=True) as writer:
                for episode_table in tables:  # one row group per episode
                    writer.write_table(episode_table)

        transaction.stage(self._root / layout.data_path(*data_file), write)
        state["data"] = (data_file, tables, file_frames + length)
        return {
            "data/chunk_index": data_file[0],
            "data/file_index": data_file[1],
            "dataset_from_index": from_index,
            "dataset_to_index": from_index + length,
        }

    def _stage_episode_metadata(self, transaction: files.FileTransaction, row: dict[str, Any], state: dict) -> None:
        """The episodes parquet with one more row (or a new file, see METADATA_BUFFER_SIZE)."""
        meta_file, rows, schema = self._meta_file, self._meta_rows, self._meta_schema
        chunks_size = self._info["chunks_size"]
        if meta_file is None:
            meta_file = (0, 0)
        elif rows is None:  # resumed: the last file is never appended to
            meta_file, rows = layout.next_chunk_file(*meta_file, chunks_size), []
        else:
            size_mb = _size_mb(self._root / layout.episodes_path(*meta_file))
            # lerobot buffers 10 rows before its first write, so no episodes file holds fewer than 10 rows.
            if len(rows) >= METADATA_BUFFER_SIZE and size_mb + size_mb / len(rows) >= self._info["data_files_size_in_mb"]:
                meta_file, rows = layout.next_chunk_file(*meta_file, chunks_size), []
        row["meta/episodes/chunk_index"] = meta_file[0]
        row["meta/episodes/file_index"] = meta_file[1]

        if schema is None:
            fields = []
            for name, value in row.items():
                if name == "tasks":
                    fields.append(pa.field(name, pa.list_(pa.string())))
                elif name.startswith("stats/"):
                    fields.append(pa.field(name, _stat_arrow_type(name.rsplit("/", 1)[1], value)))
                elif name.endswith("_timestamp"):
                    fields.append(pa.field(name, pa.float64()))
                else:
                    fields.append(pa.field(name, pa.int64()))
            schema = pa.schema(fields)
        if sorted(row) != sorted(schema.names):
            raise DatasetError(f"episode {row['episode_index']}: metadata columns changed; expected "
                               f"{schema.names}, got {list(row)}")
        rows = [*rows, row]
        pydict = {}
        for name in schema.names:
            stat = name.rsplit("/", 1)[1] if name.startswith("stats/") else None
            pydict[name] = [_stat_to_python(stat, r[name]) if stat else r[name] for r in rows]
        table = pa.Table.from_pydict(pydict, schema=schema)
        state["meta"] = (meta_file, rows, schema)
        transaction.stage(self._root / layout.episodes_path(*meta_file),
                          lambda tmp: pq.write_table(table, tmp, compression="snappy", use_dictionary=True))

    # ---- closing -----------------------------------------------------------------------------------------

    def finalize(self) -> None:
        """Close the writer; the folder is complete after every :meth:`save_episode` already. Idempotent.

        Raises DatasetError (and stays open) while frames added since the last save are neither saved nor
        discarded.
        """
        if self._finalized:
            return
        if self._failure is not None:
            self.discard_episode()
            self._cleanup_staging()
            self._finalized = True
            raise DatasetError(self._failure)
        if self._frame_tasks:
            raise DatasetError(
                f"{len(self._frame_tasks)} frames were added after the last save_episode(); call save_episode() "
                "or discard_episode() before finalize()"
            )
        self._cleanup_staging()
        self._finalized = True

    def _cleanup_staging(self) -> None:
        if files.pending_journal(self._root / SAVE_JOURNAL_DIR) is None:  # else resume() needs the journal
            files.remove_tree(self._root / STAGING_DIR)

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            # The episode interrupted by the error is dropped; saved episodes stay as they are.
            self.discard_episode()
            self._cleanup_staging()
            self._finalized = True
            return
        self.finalize()

    def __del__(self):
        cameras = getattr(self, "_cameras", None) or {}
        for camera in cameras.values():
            try:
                camera.handle.close()
            except Exception:  # interpreter shutdown
                pass

    def __repr__(self) -> str:
        return (f"DatasetWriter(root={str(self._root)!r}, fps={self._fps}, episodes={self._num_episodes}, "
                f"frames={self._total_frames})")


# --------------------------------------------------------------------------------------------------------
# Repair
# --------------------------------------------------------------------------------------------------------


def repair_dataset(root: str | os.PathLike) -> dict[str, Any]:
    """Bring the dataset folder ``root`` back to its last complete save after a crash; returns what was done.

    - A ``save_episode`` cut off part way (its journal and backups in ``.staging/save/``) is rolled back: every
      file it replaced gets its old bytes back and every file it added is removed. If its ``info.json`` (the commit
      point) was already in place, the save is kept and only the journal is removed.
    - ``.staging/`` (the frames of an episode never saved) and the layout's hidden ``.*.tmp`` files are removed.

    - What a v3.0 save without a journal (lerobot's, or one cut off in a way the journal cannot undo) left past
      ``info.json``'s totals is trimmed, in one transaction: episode-metadata rows past ``total_episodes``, rows
      past ``total_frames`` at the end of the last data file, data and video files no counted episode uses,
      tasks past ``total_tasks``, and a ``stats.json`` that counts other frames (rebuilt from the episodes').

    Returns ``{"save": "rolled back" | "completed" | None, "removed": [...], "trimmed": [...]}`` (relative paths).
    :meth:`DatasetWriter.resume` runs this first; :func:`jaxact.data.open_dataset` needs no repair (it reads what
    ``info.json`` counts). Do not call it while a writer has the folder open.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"cannot repair {root}: it is not a folder")
    try:
        outcome = files.recover(root, root / SAVE_JOURNAL_DIR)
    except ValueError as error:
        raise DatasetError(f"cannot repair {root}: {error}") from error
    removed = []
    for path in layout.temporary_files(root):
        files.remove(path)
        removed.append(path.relative_to(root).as_posix())
    if (root / STAGING_DIR).exists():
        files.remove_tree(root / STAGING_DIR)
        removed.append(STAGING_DIR)
    return {"save": outcome, "removed": removed, "trimmed": _trim_past_info(root)}


def _trim_past_info(root: Path) -> list[str]:
    """Remove what a v3.0 folder holds past its info.json totals (see :func:`repair_dataset`)."""
    try:
        info = json.loads((root / INFO_PATH).read_text(encoding="utf-8"))
        total_episodes, total_frames = info["total_episodes"], info["total_frames"]
        features = info["features"]
    except (OSError, ValueError, KeyError, TypeError):
        return []  # not a dataset this can reason about; resume() and open_dataset() say what is wrong
    if info.get("codebase_version") != CODEBASE_VERSION or not all(
            isinstance(v, int) and not isinstance(v, bool) for v in (total_episodes, total_frames)):
        return []
    video_keys = [k for k, spec in features.items() if isinstance(spec, dict) and spec.get("dtype") == "video"]
    transaction = files.FileTransaction(root, root / SAVE_JOURNAL_DIR)
    trimmed: list[Path] = []

    def keep_rows(path: Path, table: pa.Table, keep: np.ndarray) -> None:
        trimmed.append(path)
        if not keep.any():
            transaction.delete(path)
        else:
            kept = table.filter(pa.array(keep))
            transaction.stage(path, lambda tmp: pq.write_table(kept, tmp, compression="snappy", use_dictionary=True))

    # Episode metadata rows past total_episodes, and the files the counted episodes use.
    data_files: set[tuple[int, int]] = set()
    video_files: dict[str, set[tuple[int, int]]] = {key: set() for key in video_keys}
    counted_rows: list[dict] = []
    for path in layout.episode_metadata_files(root):
        try:
            table = pq.ParquetFile(path).read()
            episodes = table.column("episode_index").to_numpy()
        except (pa.ArrowException, OSError, KeyError):
            return []
        keep = episodes < total_episodes
        if not keep.all():
            keep_rows(path, table, keep)
        for row in table.filter(pa.array(keep)).to_pylist():
            counted_rows.append(row)
            data_files.add((row.get("data/chunk_index"), row.get("data/file_index")))
            for key in video_keys:
                video_files[key].add((row.get(f"videos/{key}/chunk_index"), row.get(f"videos/{key}/file_index")))
    if len(counted_rows) != total_episodes or not counted_rows:
        return []  # fewer episodes than info.json counts: nothing here to trim, resume() refuses it
    last_data = max(data_files)
    # Data: rows past total_frames at the end of the last data file; files past it that no counted episode uses.
    for path in sorted(root.glob("data/chunk-*/file-*.parquet")):
        location = _chunk_file_of(path)
        if location is None or location in data_files and location != last_data:
            continue
        if location > last_data:
            trimmed.append(path)
            transaction.delete(path)
            continue
        if location == last_data:
            try:
                parquet = pq.ParquetFile(path)
                index = parquet.read(columns=["index"]).column("index").to_numpy()
            except (pa.ArrowException, OSError, KeyError):
                return []
            keep = index < total_frames
            if not keep.all() and keep[:int(keep.sum())].all():
                schema = parquet.schema_arrow
                groups = [group.filter(pa.array(group.column("index").to_numpy() < total_frames))
                          for group in (parquet.read_row_group(i) for i in range(parquet.num_row_groups))]

                def write(tmp: Path, groups=groups, schema=schema) -> None:
                    with pq.ParquetWriter(tmp, schema, compression="snappy", use_dictionary=True) as writer:
                        for group in groups:  # one row group per episode, as they were
                            if group.num_rows:
                                writer.write_table(group)

                trimmed.append(path)
                transaction.stage(path, write)
    # Videos past the last counted one of each camera.
    for key in video_keys:
        last_video = max(video_files[key])
        for path in sorted(root.glob(f"videos/{key}/chunk-*/file-*.mp4")):
            location = _chunk_file_of(path)
            if location is not None and location > last_video:
                trimmed.append(path)
                transaction.delete(path)
    # Tasks past total_tasks, and a stats.json that counts other frames.
    total_tasks = info.get("total_tasks")
    tasks_path = root / TASKS_PATH
    if isinstance(total_tasks, int) and tasks_path.is_file():
        try:
            table = pq.ParquetFile(tasks_path).read()
            task_index = table.column("task_index").to_numpy()
        except (pa.ArrowException, OSError, KeyError):
            return []
        keep = task_index < total_tasks
        if not keep.all():
            keep_rows(tasks_path, table, keep)
    stats_path = root / STATS_PATH
    if stats_path.is_file():
        try:
            stats = stats_lib.load_norm_stats(stats_path)
        except stats_lib.StatsError:
            stats = None
        numeric = [k for k, spec in features.items() if isinstance(spec, dict)
                   and spec.get("dtype") not in (*CAMERA_DTYPES, "string", "language")]
        stale = stats is None or any(
            k in stats and "count" in stats[k] and int(stats[k]["count"].ravel()[0]) != total_frames for k in numeric)
        per_episode = []
        for row in counted_rows:
            episode_stats: dict[str, dict[str, np.ndarray]] = {}
            for name, value in row.items():
                if name.startswith("stats/") and value is not None:
                    _, feature, stat = name.split("/", 2)
                    episode_stats.setdefault(feature, {})[stat] = np.asarray(value)
            per_episode.append(episode_stats)
        if stale and all(per_episode):
            rebuilt = stats_lib.stats_to_json(stats_lib.aggregate_stats(per_episode))
            trimmed.append(stats_path)
            transaction.stage(stats_path, lambda tmp: files.dump_json(tmp, rebuilt))
    if not trimmed:
        return []
    transaction.commit()
    return [path.relative_to(root).as_posix() for path in trimmed]


def _chunk_file_of(path: Path) -> tuple[int, int] | None:
    """(chunk_index, file_index) of a ``chunk-XXX/file-YYY.ext`` path, None for another name."""
    try:
        chunk, file = path.parent.name, path.stem
        if chunk.startswith("chunk-") and file.startswith("file-"):
            return int(chunk[6:]), int(file[5:])
    except ValueError:
        pass
    return None

