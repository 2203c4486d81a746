"""Read LeRobotDataset folders (v3.0, and the legacy v2.1 / v2.0 layout) with pyarrow and PyAV, no torch.

```python
ds = open_dataset("~/datasets/so101_pick_place")
ds.fps, ds.camera_keys, ds.num_frames, ds.num_episodes, ds.stats
item = ds.get(120, action_horizon=100)     # LeRobot-shaped item, images uint8 (H, W, 3)
columns = ds.episode_columns(3)            # every non-visual column of episode 3, (T, ...)
for frame in ds.iter_episode_frames(3, "observation.images.top", size=(224, 224)): ...
```

What is read, and from where (LeRobot 0.6.1 for v3.0, 0.3.3 for v2.1):

- ``meta/info.json``: ``codebase_version``, ``fps``, ``features``, the ``data_path`` / ``video_path`` templates and
  ``chunks_size``; unknown keys are ignored.
- Episodes: v3.0 ``meta/episodes/*/*.parquet`` (the data file of each episode from ``data/chunk_index`` and
  ``data/file_index``; each camera's own file from ``videos/<key>/chunk_index`` / ``file_index`` and its start
  inside that file from ``videos/<key>/from_timestamp``), v2.1 ``meta/episodes.jsonl`` (one data file and one mp4
  per episode, ``episode_chunk = episode_index // chunks_size``, video time = the row's ``timestamp``).
- Tasks: v3.0 ``meta/tasks.parquet`` (the task string is the pandas index column ``task``), v2.1
  ``meta/tasks.jsonl``.
- Stats: v3.0 ``meta/stats.json`` (else aggregated from the episodes' ``stats/*`` columns); v2.1 aggregated from
  ``meta/episodes_stats.jsonl`` (else ``meta/stats.json``).
- Data parquet: every non-visual column is read once (memory-mapped) into one read-only numpy array per column,
  in global row order; vectors may be ``fixed_size_list`` or ``list`` columns, 2-D features nested lists. Image
  features (``struct<bytes, path>`` PNG) are read per row group on demand.

``info.json`` is the commit point of every save (written last by LeRobot and by jaxact's writer): the dataset is
its first ``total_episodes`` episodes, which must hold ``total_frames`` frames. Episodes listed past that count,
and rows past them at the end of the last data file, are what a save cut off before writing info.json left; they
are left out with a :class:`~jaxact.data.errors.DatasetWarning` (``DatasetWriter.resume`` or
``jaxact.data.repair_dataset`` removes them). Paths follow :mod:`jaxact.data.layout`.

At open the reader checks that every referenced file exists and opens, that each episode's rows are where the
metadata says, that info.json's ``total_episodes`` / ``total_frames`` match them, that consecutive timestamps are
``1/fps`` apart (within ``tolerance_s``), that column shapes match ``features``, that float columns and the
statistics hold no NaN, that ``stats.json`` counts the dataset's frames (else it is rebuilt from the episodes'
``stats/*`` columns, with a warning), and that each camera's frames have the feature's size and its episodes fit in
the video's duration. Frame lookup and its tolerance are documented in :mod:`jaxact.data.video`.
"""

from __future__ import annotations

import json
import threading
import warnings
from collections import OrderedDict
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from jaxact import files
from jaxact.data import layout
from jaxact.data.errors import DatasetError, DatasetWarning
from jaxact.data.layout import DEFAULT_DATA_PATH, DEFAULT_VIDEO_PATH, SUPPORTED_VERSIONS
from jaxact.data.stats import StatsError, aggregate_stats, check_finite_stats, stats_from_json
from jaxact.data.video import (
    TOLERANCE_S,
    ContainerCache,
    check_size,
    decode_frames_at,
    decode_frames_into,
    decode_image_bytes,
    iter_frames,
    probe_video,
)
from jaxact.features import ACTION, ACTION_IS_PAD

VISUAL_DTYPES = ("video", "image")
SKIPPED_DTYPES = ("language",)  # 0.6.x annotation columns (struct schemas), not part of an item here
REQUIRED_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
DEFAULT_CHUNKS_SIZE = layout.DEFAULT_CHUNK_SIZE
SAVE_JOURNAL_DIR = f"{layout.STAGING_DIR}/save"  # where jaxact's writer journals a save in progress


def open_dataset(root, *, tolerance_s: float = TOLERANCE_S, max_open_videos: int = 16) -> "LeRobotDataset":
    """Open the LeRobotDataset folder ``root`` (v3.0, v2.1 or v2.0).

    ``tolerance_s``: how far (seconds) a row's timestamp may be from the decoded frame chosen for it (LeRobot's
    default 1e-4). ``max_open_videos``: size of the per-thread LRU of open mp4 containers used by ``get``.
    Raises :class:`DatasetError` naming the file and field for anything missing or malformed.
    """
    return LeRobotDataset(root, tolerance_s=tolerance_s, max_open_videos=max_open_videos)


# ------------------------------------------------------------------------------------------------------------
# Small readers that turn every failure into a DatasetError naming the file.
# ------------------------------------------------------------------------------------------------------------


def _read_json(path: Path, what: str):
    if not path.is_file():
        raise DatasetError(f"{path}: missing; a LeRobotDataset folder needs {what}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as error:
        raise DatasetError(f"{path}: not UTF-8 text ({error})") from error
    except json.JSONDecodeError as error:
        raise DatasetError(
            f"{path}: not valid JSON (line {error.lineno}, column {error.colno}: {error.msg})"
        ) from error


def _read_jsonl(path: Path, what: str) -> list[dict]:
    if not path.is_file():
        raise DatasetError(f"{path}: missing; a v2.1 LeRobotDataset folder needs {what}")
    rows = []
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as error:
        raise DatasetError(f"{path}: not UTF-8 text ({error})") from error
    for line_number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as error:
            raise DatasetError(f"{path}: line {line_number} is not valid JSON ({error.msg})") from error
        if not isinstance(row, dict):
            raise DatasetError(f"{path}: line {line_number} must be a JSON object, got {type(row).__name__}")
        rows.append(row)
    return rows


def _parquet_file(path: Path, what: str) -> pq.ParquetFile:
    if not path.is_file():
        raise DatasetError(f"{path}: missing ({what})")
    try:
        return pq.ParquetFile(path, memory_map=True)
    except (pa.ArrowException, OSError) as error:
        raise DatasetError(f"{path}: not a readable parquet file ({error}); it may be truncated") from error


def _read_parquet(parquet: pq.ParquetFile, path: Path, columns: list[str]) -> pa.Table:
    try:
        return parquet.read(columns=columns)
    except (pa.ArrowException, OSError) as error:
        raise DatasetError(f"{path}: reading columns {columns} failed ({error}); the file may be truncated") from error


def _format_path(info_path: Path, field: str, template: str, **values) -> str:
    try:
        return template.format(**values)
    except (KeyError, IndexError, ValueError) as error:
        raise DatasetError(
            f"{info_path}: field {field!r} = {template!r} cannot be filled with {sorted(values)} ({error!r})"
        ) from error


def _int_column(table: pa.Table, name: str, path: Path) -> np.ndarray:
    column = table.column(name)
    if column.null_count:
        raise DatasetError(f"{path}: column {name!r} has {column.null_count} null values; expected integers")
    if not pa.types.is_integer(column.type):
        raise DatasetError(f"{path}: column {name!r} has type {column.type}; expected int64")
    return column.to_numpy().astype(np.int64)


def _float_column(table: pa.Table, name: str, path: Path) -> np.ndarray:
    column = table.column(name)
    if column.null_count or not (pa.types.is_floating(column.type) or pa.types.is_integer(column.type)):
        raise DatasetError(f"{path}: column {name!r} has type {column.type} with {column.null_count} nulls; "
                           "expected non-null float64 seconds")
    return column.to_numpy().astype(np.float64)


# ------------------------------------------------------------------------------------------------------------
# info.json and features
# ------------------------------------------------------------------------------------------------------------


def _check_info(info, path: Path) -> tuple[str, dict]:
    if not isinstance(info, dict):
        raise DatasetError(f"{path}: expected a JSON object, got {type(info).__name__}")
    if "codebase_version" not in info:
        raise DatasetError(f"{path}: field 'codebase_version' is missing; expected one of {SUPPORTED_VERSIONS}")
    version = info["codebase_version"]
    if version not in SUPPORTED_VERSIONS:
        raise DatasetError(
            f"{path}: field 'codebase_version' is {version!r}; this reader supports {SUPPORTED_VERSIONS}"
        )
    fps = info.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
        raise DatasetError(f"{path}: field 'fps' is {fps!r}; expected a positive number of frames per second")
    features = info.get("features")
    if not isinstance(features, dict) or not features:
        raise DatasetError(f"{path}: field 'features' is {features!r:.80}; expected a non-empty object")
    for key, feature in features.items():
        where = f"{path}: field 'features.{key}'"
        if not isinstance(feature, dict):
            raise DatasetError(f"{where} must be an object with 'dtype' and 'shape', got {feature!r:.80}")
        if not isinstance(feature.get("dtype"), str):
            raise DatasetError(f"{where}.dtype is {feature.get('dtype')!r}; expected a string such as 'float32'")
        shape = feature.get("shape")
        if (
            not isinstance(shape, (list, tuple))
            or not shape
            or not all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in shape)
        ):
            raise DatasetError(f"{where}.shape is {shape!r}; expected a list of positive integers")
        if feature["dtype"] not in VISUAL_DTYPES + SKIPPED_DTYPES + ("string",):
            try:
                np.dtype(feature["dtype"])
            except TypeError as error:
                raise DatasetError(f"{where}.dtype is {feature['dtype']!r}, not a known dtype") from error
    for key in REQUIRED_COLUMNS:
        if key not in features:
            raise DatasetError(f"{path}: field 'features' lacks {key!r}; LeRobot adds {REQUIRED_COLUMNS} to every dataset")
    return version, features


def _info_count(info: dict, name: str, path: Path) -> int:
    value = info.get(name)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        what = "episodes" if name == "total_episodes" else "frames"
        raise DatasetError(f"{path}: field {name!r} is {value!r}; expected the dataset's number of {what}, an int >= 0")
    return value


def _image_hw(feature: Mapping, key: str, info_path: Path) -> tuple[int, int]:
    """(height, width) of a visual feature, from its shape and names (HWC, or CHW when names say so)."""
    shape = list(feature["shape"])
    names = feature.get("names")
    if len(shape) != 3:
        raise DatasetError(f"{info_path}: field 'features.{key}.shape' is {shape}; expected [height, width, 3]")
    if isinstance(names, list) and len(names) == 3 and names[0] in ("channel", "channels"):
        return shape[1], shape[2]
    return shape[0], shape[1]


# ------------------------------------------------------------------------------------------------------------
# Column conversion
# ------------------------------------------------------------------------------------------------------------


def _column_to_numpy(column: pa.ChunkedArray, key: str, feature: Mapping, path: Path) -> np.ndarray:
    """A data column as numpy: scalar columns (N,), vectors (N, D), nested lists (N, D1, D2, ...).

    Checks the stored shape against ``feature['shape']`` and rejects nulls, naming the file and the column.
    """
    array = column.combine_chunks() if column.num_chunks != 1 else column.chunk(0)
    if isinstance(array, pa.ExtensionArray):
        array = array.storage
    if array.null_count:
        row = int(np.flatnonzero(array.is_null().to_numpy(zero_copy_only=False))[0])
        raise DatasetError(f"{path}: column {key!r} is null at row {row}; expected values of shape {feature['shape']}")
    expected = tuple(feature["shape"])
    num_rows = len(array)
    dims = []
    while pa.types.is_list(array.type) or pa.types.is_large_list(array.type) or pa.types.is_fixed_size_list(array.type):
        level = len(dims)
        if level >= len(expected):
            raise DatasetError(
                f"{path}: column {key!r} has more nested list levels than features shape {list(expected)}"
            )
        if pa.types.is_fixed_size_list(array.type):
            size = array.type.list_size
            if size != expected[level]:
                raise DatasetError(
                    f"{path}: column {key!r} holds vectors of length {size} (type {column.type}), but "
                    f"info.json features shape is {list(expected)}; feature shape mismatch"
                )
            if array.offset or len(array.values) != len(array) * size or array.values.null_count:
                array = array.flatten()  # a slice, or nulls: only this array's own values
            else:
                array = array.values
        else:
            lengths = array.value_lengths().to_numpy(zero_copy_only=False)
            bad = np.flatnonzero(lengths != expected[level])
            if bad.size:
                raise DatasetError(
                    f"{path}: column {key!r} row {int(bad[0])} has {int(lengths[bad[0]])} values at nesting level "
                    f"{level}, but info.json features shape is {list(expected)}; feature shape mismatch"
                )
            array = array.flatten()
        if array.null_count:
            raise DatasetError(f"{path}: column {key!r} holds null elements; expected numbers")
        dims.append(expected[level])
    if dims and tuple(dims) != expected:
        raise DatasetError(
            f"{path}: column {key!r} stores shape {dims} per row, but info.json features shape is "
            f"{list(expected)}; feature shape mismatch"
        )
    if not dims and expected != (1,):
        raise DatasetError(
            f"{path}: column {key!r} stores one scalar per row, but info.json features shape is {list(expected)}; "
            "feature shape mismatch"
        )
    dtype = feature["dtype"]
    if dtype == "string":
        values = np.asarray(array.to_pylist(), dtype=object)
    else:
        values = array.to_numpy(zero_copy_only=False).astype(np.dtype(dtype), copy=False)
    return values.reshape((num_rows, *dims))


def _index_summary(indices: np.ndarray) -> str:
    values = [int(v) for v in indices]
    if not values:
        return "none"
    if values == list(range(values[0], values[-1] + 1)) and len(values) > 3:
        return f"{values[0]}..{values[-1]}"
    return ", ".join(map(str, values[:8])) + (", ..." if len(values) > 8 else "")


def _take_episodes(episodes: dict, count: int) -> dict:
    """The first ``count`` episodes of an episode table (arrays, lists, and per-camera dicts of them)."""
    def take(value):
        if isinstance(value, dict):
            return {key: take(inner) for key, inner in value.items()}
        return None if value is None else value[:count]

    return {name: take(value) for name, value in episodes.items()}


# ------------------------------------------------------------------------------------------------------------
# The dataset
# ------------------------------------------------------------------------------------------------------------


class LeRobotDataset:
    """A LeRobotDataset folder opened for reading; see :func:`open_dataset` and the module docstring."""

    def __init__(self, root, *, tolerance_s: float = TOLERANCE_S, max_open_videos: int = 16):
        self.root = Path(root).expanduser()
        if self.root.is_file():
            folder = next((p for p in self.root.parents if (p / layout.INFO_PATH).is_file()), None)
            hint = f"; the dataset folder is {folder}" if folder is not None else ""
            raise DatasetError(f"{self.root}: is a file, not a dataset folder (one holding meta/info.json){hint}")
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: dataset folder does not exist")
        if not tolerance_s > 0:
            raise ValueError(f"tolerance_s must be positive, got {tolerance_s}")
        self.tolerance_s = float(tolerance_s)
        self._info_path = self.root / layout.INFO_PATH
        journal = files.pending_journal(self.root / SAVE_JOURNAL_DIR)
        if journal is not None:
            if not self._info_path.is_file():
                raise DatasetError(
                    f"{self._info_path}: missing, and {journal} says a save_episode was interrupted while it was "
                    f"replacing the dataset's files; DatasetWriter.resume({str(self.root)!r}) or "
                    "jaxact.data.repair_dataset() puts the last complete save back"
                )
            warnings.warn(
                f"{self.root}: an interrupted save_episode left {journal}; reading the episodes meta/info.json "
                "lists (DatasetWriter.resume() or jaxact.data.repair_dataset() finishes or rolls back that save)",
                DatasetWarning, stacklevel=3)
        self.info = _read_json(self._info_path, "meta/info.json")
        self.version, self.features = _check_info(self.info, self._info_path)
        self._total_episodes = _info_count(self.info, "total_episodes", self._info_path)
        self._total_frames = _info_count(self.info, "total_frames", self._info_path)
        fps = self.info["fps"]
        self.fps = int(fps) if float(fps).is_integer() else float(fps)
        self.robot_type = self.info.get("robot_type")
        self.video_keys = tuple(k for k, f in self.features.items() if f["dtype"] == "video")
        self.image_keys = tuple(k for k, f in self.features.items() if f["dtype"] == "image")
        self.camera_keys = tuple(k for k, f in self.features.items() if f["dtype"] in VISUAL_DTYPES)
        self._camera_hw = {k: _image_hw(self.features[k], k, self._info_path) for k in self.camera_keys}
        for key in self.video_keys:
            video_info = self.features[key].get("info") or {}
            if video_info.get("is_depth_map") or video_info.get("video.is_depth_map"):
                raise DatasetError(
                    f"{self._info_path}: field 'features.{key}.info' marks a depth-map video (12-bit gray, "
                    "dequantised by LeRobot); this reader decodes RGB cameras only"
                )
        self._column_keys = tuple(
            k for k, f in self.features.items() if f["dtype"] not in VISUAL_DTYPES + SKIPPED_DTYPES
        )
        self._containers = ContainerCache(max_open_videos)
        self._row_group_lock = threading.Lock()
        self._row_group_cache: OrderedDict = OrderedDict()
        self._image_parquet_files: dict[Path, pq.ParquetFile] = {}

        version = "v3.0" if self.version == "v3.0" else "v2.1"
        self._data_template = self.info.get("data_path") or DEFAULT_DATA_PATH[version]
        self._video_template = self.info.get("video_path")
        if self.video_keys and not self._video_template:
            raise DatasetError(
                f"{self._info_path}: field 'video_path' is {self._video_template!r} but features "
                f"{list(self.video_keys)} are videos; expected a template like {DEFAULT_VIDEO_PATH[version]!r}"
            )
        if version == "v3.0":
            episodes = self._read_episodes_v3()
        else:
            episodes = self._read_episodes_v21()
        episodes = self._committed_episodes(episodes)
        self._tasks = self._read_tasks_v3() if version == "v3.0" else self._read_tasks_v21()
        self._load_data(episodes)
        self._check_total_frames()
        self._check_fps()
        self._check_videos()
        self._check_task_indices()
        self.stats = self._read_stats_v3(episodes) if version == "v3.0" else self._read_stats_v21(episodes)

    # --------------------------------------------------------------------------------------------------------
    # Metadata
    # --------------------------------------------------------------------------------------------------------

    def _read_episodes_v3(self) -> dict:
        """Episode table from meta/episodes/*/*.parquet: arrays by column, rows sorted by episode_index."""
        folder = self.root / layout.EPISODES_DIR
        episode_files = layout.episode_metadata_files(self.root)
        if not episode_files:
            raise DatasetError(f"{folder}: no episode metadata files; expected meta/episodes/chunk-XXX/file-XXX.parquet")
        required = ["episode_index", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                    "dataset_to_index"]
        for key in self.video_keys:
            required += [f"videos/{key}/{name}" for name in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
        parts: dict[str, list] = {name: [] for name in required}
        parts["tasks"] = []
        parts["_file"] = []
        self._episode_stats_rows: list[tuple[Path, pq.ParquetFile]] = []
        for path in episode_files:
            parquet = _parquet_file(path, "episode metadata")
            names = parquet.schema_arrow.names
            for name in required:
                if name not in names:
                    raise DatasetError(f"{path}: column {name!r} is missing; LeRobot v3.0 episode metadata has it")
            wanted = required + (["tasks"] if "tasks" in names else [])
            table = _read_parquet(parquet, path, wanted)
            for name in required:
                if name.endswith("_timestamp"):
                    parts[name].append(_float_column(table, name, path))
                else:
                    parts[name].append(_int_column(table, name, path))
            parts["tasks"] += table.column("tasks").to_pylist() if "tasks" in names else [None] * table.num_rows
            parts["_file"] += [path] * table.num_rows
            stats_columns = [n for n in names if n.startswith("stats/")]
            if stats_columns:
                self._episode_stats_rows.append((path, parquet))
        episodes = {name: np.concatenate(parts[name]) for name in required}
        episodes["tasks"] = parts["tasks"]
        episodes["_file"] = parts["_file"]
        order = np.argsort(episodes["episode_index"], kind="stable")
        episodes = {k: (v[order] if isinstance(v, np.ndarray) else [v[i] for i in order]) for k, v in episodes.items()}
        self._check_unique_episodes(episodes["episode_index"], episodes["_file"])
        info_path = self._info_path
        episodes["data_file"] = [
            self.root / _format_path(info_path, "data_path", self._data_template, chunk_index=int(c), file_index=int(f))
            for c, f in zip(episodes["data/chunk_index"], episodes["data/file_index"])
        ]
        episodes["video_file"] = {}
        episodes["from_timestamp"] = {}
        episodes["to_timestamp"] = {}
        for key in self.video_keys:
            episodes["video_file"][key] = [
                self.root / _format_path(info_path, "video_path", self._video_template, video_key=key,
                                         chunk_index=int(c), file_index=int(f))
                for c, f in zip(episodes[f"videos/{key}/chunk_index"], episodes[f"videos/{key}/file_index"])
            ]
            episodes["from_timestamp"][key] = episodes[f"videos/{key}/from_timestamp"]
            episodes["to_timestamp"][key] = episodes[f"videos/{key}/to_timestamp"]
        return episodes

    def _read_episodes_v21(self) -> dict:
        path = self.root / layout.V21_EPISODES_PATH
        rows = _read_jsonl(path, layout.V21_EPISODES_PATH)
        if not rows:
            raise DatasetError(f"{path}: holds no episodes")
        for line, row in enumerate(rows, start=1):
            for name in ("episode_index", "length"):
                value = row.get(name)
                if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                    raise DatasetError(f"{path}: entry {line} field {name!r} is {value!r}; expected an integer >= 0")
        rows.sort(key=lambda r: r["episode_index"])
        episode_index = np.array([r["episode_index"] for r in rows], dtype=np.int64)
        self._check_unique_episodes(episode_index, [path] * len(rows))
        chunks_size = self.info.get("chunks_size", DEFAULT_CHUNKS_SIZE)
        if isinstance(chunks_size, bool) or not isinstance(chunks_size, int) or chunks_size <= 0:
            raise DatasetError(f"{self._info_path}: field 'chunks_size' is {chunks_size!r}; expected a positive integer")
        episodes = {
            "episode_index": episode_index,
            "length": np.array([r["length"] for r in rows], dtype=np.int64),
            "tasks": [r.get("tasks") for r in rows],
            "_file": [path] * len(rows),
        }
        episodes["data_file"] = [
            self.root / _format_path(self._info_path, "data_path", self._data_template,
                                     episode_chunk=layout.v21_episode_chunk(e, chunks_size), episode_index=int(e))
            for e in episode_index
        ]
        episodes["video_file"] = {
            key: [
                self.root / _format_path(self._info_path, "video_path", self._video_template, video_key=key,
                                         episode_chunk=layout.v21_episode_chunk(e, chunks_size),
                                         episode_index=int(e))
                for e in episode_index
            ]
            for key in self.video_keys
        }
        episodes["from_timestamp"] = {key: np.zeros(len(rows)) for key in self.video_keys}
        episodes["to_timestamp"] = {key: None for key in self.video_keys}
        return episodes

    def _committed_episodes(self, episodes: dict) -> dict:
        """The episodes info.json counts: its ``total_episodes`` first ones (their frames must number its
        ``total_frames``, checked by :meth:`_check_total_frames` once the data is read).

        info.json is written last by every save (LeRobot's and jaxact's), so episodes listed past its count are
        the trace of a save cut off before its commit: they are left out, with a DatasetWarning (LeRobot reads
        ``total_episodes`` / ``total_frames`` from info.json too). Fewer episodes, or another frame count, is an
        error naming both numbers.
        """
        listed = len(episodes["episode_index"])
        total_episodes = self._total_episodes
        meta = self._episodes_source()
        if listed < total_episodes:
            raise DatasetError(
                f"{self._info_path}: field 'total_episodes' is {total_episodes}, but {meta} lists {listed} episodes"
                f" (episode_index {_index_summary(episodes['episode_index'])})"
            )
        if listed > total_episodes:
            extra = episodes["episode_index"][total_episodes:]
            warnings.warn(
                f"{meta}: lists {listed} episodes, {listed - total_episodes} more than {self._info_path} field "
                f"'total_episodes' ({total_episodes}); leaving out episode_index {_index_summary(extra)}, the trace "
                "of a save cut off before info.json was written (DatasetWriter.resume() or "
                "jaxact.data.repair_dataset() removes it)",
                DatasetWarning, stacklevel=4)
            episodes = _take_episodes(episodes, total_episodes)
        self._committed_frames = int(episodes["length"].sum())
        return episodes

    def _episodes_source(self) -> Path:
        """Where the episode list comes from: v3.0 meta/episodes/, v2.1 meta/episodes.jsonl."""
        return self.root / (layout.EPISODES_DIR if self.version == "v3.0" else layout.V21_EPISODES_PATH)

    def _check_total_frames(self) -> None:
        if self.num_frames != self._total_frames:
            meta = self._episodes_source()
            raise DatasetError(
                f"{self._info_path}: field 'total_frames' is {self._total_frames}, but the {self.num_episodes} "
                f"episodes hold {self.num_frames} frames (their 'length' in {meta}, and the data)"
            )

    @staticmethod
    def _check_unique_episodes(episode_index: np.ndarray, files: list) -> None:
        duplicate = np.flatnonzero(np.diff(episode_index) == 0)
        if duplicate.size:
            position = int(duplicate[0]) + 1
            raise DatasetError(
                f"{files[position]}: episode_index {int(episode_index[position])} is listed twice; expected "
                "one metadata row per episode"
            )

    def _read_tasks_v3(self) -> dict[int, str]:
        path = self.root / layout.TASKS_PATH
        parquet = _parquet_file(path, "tasks; LeRobot v3.0 writes meta/tasks.parquet")
        names = parquet.schema_arrow.names
        task_column = "task"
        if task_column not in names:
            pandas_meta = parquet.schema_arrow.pandas_metadata or {}
            index_columns = [c for c in pandas_meta.get("index_columns", []) if isinstance(c, str)]
            if not index_columns:
                raise DatasetError(f"{path}: no 'task' column or pandas index; expected the task strings")
            task_column = index_columns[0]
        if "task_index" not in names:
            raise DatasetError(f"{path}: column 'task_index' is missing")
        table = _read_parquet(parquet, path, ["task_index", task_column])
        indices = _int_column(table, "task_index", path)
        tasks = table.column(task_column).to_pylist()
        return self._task_map(indices, tasks, path)

    def _read_tasks_v21(self) -> dict[int, str]:
        path = self.root / layout.V21_TASKS_PATH
        rows = _read_jsonl(path, layout.V21_TASKS_PATH)
        for line, row in enumerate(rows, start=1):
            if not isinstance(row.get("task_index"), int) or not isinstance(row.get("task"), str):
                raise DatasetError(f"{path}: entry {line} is {row!r:.80}; expected {{'task_index': int, 'task': str}}")
        return self._task_map(np.array([r["task_index"] for r in rows]), [r["task"] for r in rows], path)

    @staticmethod
    def _task_map(indices: np.ndarray, tasks: list, path: Path) -> dict[int, str]:
        out: dict[int, str] = {}
        for task_index, task in zip(indices.tolist(), tasks):
            if not isinstance(task, str):
                raise DatasetError(f"{path}: task_index {task_index} has task {task!r}; expected a string")
            if task_index in out:
                raise DatasetError(f"{path}: task_index {task_index} appears twice")
            out[task_index] = task
        return out

    # --------------------------------------------------------------------------------------------------------
    # Data
    # --------------------------------------------------------------------------------------------------------

    def _load_data(self, episodes: dict) -> None:
        """Read the data files, check each episode's rows against its metadata, keep read-only numpy columns."""
        files: list[Path] = []
        for path in episodes["data_file"]:
            if not files or files[-1] != path:
                if path in files:
                    position = episodes["data_file"].index(path)
                    raise DatasetError(
                        f"{path}: episodes of this data file are not contiguous in episode_index order "
                        f"(episode {int(episodes['episode_index'][position])} and later ones); expected LeRobot's layout"
                    )
                files.append(path)
        columns: dict[str, list[np.ndarray]] = {key: [] for key in self._column_keys}
        file_rows = [0]
        self._image_row_groups: dict[Path, np.ndarray] = {}
        for path in files:
            first_episode = int(episodes["episode_index"][episodes["data_file"].index(path)])
            parquet = _parquet_file(path, f"data of episode {first_episode}")
            schema = parquet.schema_arrow
            for key in self._column_keys + self.image_keys:
                if key not in schema.names:
                    raise DatasetError(
                        f"{path}: column {key!r} is missing; info.json features declare it "
                        f"(dtype {self.features[key]['dtype']})"
                    )
            for key in self.image_keys:
                field_type = schema.field(key).type
                if not (pa.types.is_struct(field_type) and field_type.get_field_index("bytes") >= 0):
                    raise DatasetError(
                        f"{path}: image column {key!r} has type {field_type}; expected struct<bytes: binary, path: string>"
                    )
            if self.image_keys:
                metadata = parquet.metadata
                self._image_row_groups[path] = np.cumsum(
                    [0] + [metadata.row_group(g).num_rows for g in range(metadata.num_row_groups)]
                )
            table = _read_parquet(parquet, path, list(self._column_keys))
            if self.version == "v3.0" and path == files[-1]:
                table = self._without_uncommitted_rows(table, path)
            for key in self._column_keys:
                columns[key].append(_column_to_numpy(table.column(key), key, self.features[key], path))
            file_rows.append(file_rows[-1] + table.num_rows)
        self._data_files = files
        self._file_row_start = np.asarray(file_rows, dtype=np.int64)
        self._columns = {}
        for key, parts in columns.items():
            array = np.concatenate(parts) if len(parts) > 1 else parts[0]
            array.setflags(write=False)
            self._columns[key] = array
        self.num_frames = int(self._file_row_start[-1])
        self._locate_episodes(episodes)
        self._check_finite()

    def _without_uncommitted_rows(self, table: pa.Table, path: Path) -> pa.Table:
        """The last data file without the rows past the committed episodes at its end (a save cut off between
        writing the data and writing info.json leaves them), with a DatasetWarning."""
        column = table.column("index")
        if column.null_count or not pa.types.is_integer(column.type):
            return table  # _column_to_numpy names the problem
        index = column.to_numpy()
        past = index >= self._committed_frames
        if not past.any():
            return table
        first = int(np.argmax(past))
        if not past[first:].all():
            return table  # not a tail: the row checks report it
        warnings.warn(
            f"{path}: rows {first}..{len(index) - 1} (index {int(index[first])} and on) lie past the "
            f"{self._total_episodes} episodes {self._info_path} counts ({self._committed_frames} frames); leaving them "
            "out, the trace of a save cut off before info.json was written (DatasetWriter.resume() or "
            "jaxact.data.repair_dataset() removes them)",
            DatasetWarning, stacklevel=5)
        return table.slice(0, first)

    def _file_of_row(self, row: int) -> Path:
        return self._data_files[int(np.searchsorted(self._file_row_start, row, side="right")) - 1]

    def _locate_episodes(self, episodes: dict) -> None:
        """Row range of every episode, from the data's episode_index runs, checked against the metadata."""
        episode_column = self._columns["episode_index"]
        if episode_column.ndim != 1:
            raise DatasetError(f"{self._data_files[0]}: column 'episode_index' must hold one integer per row")
        starts = np.flatnonzero(np.r_[True, episode_column[1:] != episode_column[:-1]]) if self.num_frames else np.zeros(0, np.int64)
        ends = np.r_[starts[1:], self.num_frames].astype(np.int64)
        run_episodes = episode_column[starts]
        order = np.argsort(run_episodes, kind="stable")
        sorted_runs = run_episodes[order]
        repeated = np.flatnonzero(np.diff(sorted_runs) == 0)
        if repeated.size:
            episode = int(sorted_runs[repeated[0]])
            row = int(starts[order[repeated[0] + 1]])
            raise DatasetError(
                f"{self._file_of_row(row)}: rows of episode {episode} are not contiguous (again at row {row}); "
                "expected each episode's frames in one block"
            )
        wanted = episodes["episode_index"]
        found = np.searchsorted(sorted_runs, wanted)
        found = np.minimum(found, max(len(sorted_runs) - 1, 0))
        self.episode_indices = wanted.copy()
        self.episode_lengths = episodes["length"].copy()
        self._row_from = np.zeros(len(wanted), np.int64)
        self._row_to = np.zeros(len(wanted), np.int64)
        known = set(wanted.tolist())
        for run_episode, start in zip(run_episodes.tolist(), starts.tolist()):
            if run_episode not in known:
                raise DatasetError(
                    f"{self._file_of_row(start)}: rows of episode {run_episode} (from row {start}) have no entry in "
                    f"the episode metadata ({episodes['_file'][0]})"
                )
        index_column = self._columns["index"]
        frame_column = self._columns["frame_index"]
        for position, episode in enumerate(wanted.tolist()):
            data_file = episodes["data_file"][position]
            if len(sorted_runs) == 0 or sorted_runs[found[position]] != episode:
                raise DatasetError(
                    f"{data_file}: holds no rows of episode {episode}, which {episodes['_file'][position]} lists there"
                )
            run = order[found[position]]
            start, end = int(starts[run]), int(ends[run])
            if self._file_of_row(start) != data_file:
                raise DatasetError(
                    f"{episodes['_file'][position]}: episode {episode} is said to be in {data_file} but its rows are in "
                    f"{self._file_of_row(start)}"
                )
            length = int(episodes["length"][position])
            if end - start != length:
                raise DatasetError(
                    f"{data_file}: episode {episode} has {end - start} rows but {episodes['_file'][position]} field "
                    f"'length' says {length}"
                )
            if "dataset_from_index" in episodes:
                expected_from = int(episodes["dataset_from_index"][position])
                expected_to = int(episodes["dataset_to_index"][position])
                if int(index_column[start]) != expected_from or expected_to - expected_from != length:
                    raise DatasetError(
                        f"{data_file}: episode {episode} starts at index {int(index_column[start])} with {length} rows, "
                        f"but {episodes['_file'][position]} fields 'dataset_from_index', 'dataset_to_index' say "
                        f"[{expected_from}, {expected_to})"
                    )
            frames = frame_column[start:end]
            if frames.ndim != 1 or not np.array_equal(frames, np.arange(length)):
                bad = int(np.flatnonzero(frames.reshape(length, -1)[:, 0] != np.arange(length))[0])
                raise DatasetError(
                    f"{data_file}: episode {episode} row {start + bad} has frame_index {frames[bad]}; expected "
                    f"{bad} (frame_index runs 0..length-1 within an episode)"
                )
            self._row_from[position] = start
            self._row_to[position] = end
        self.num_episodes = len(wanted)
        self._position_of_episode = {int(e): p for p, e in enumerate(wanted.tolist())}
        self._episode_of_row = np.zeros(self.num_frames, np.int32)
        for position in range(self.num_episodes):
            self._episode_of_row[self._row_from[position]:self._row_to[position]] = position
        self._episode_data_file = episodes["data_file"]
        self._episode_meta_file = episodes["_file"]
        self._episode_tasks = episodes["tasks"]
        self._video_file = episodes["video_file"]
        self._from_timestamp = episodes["from_timestamp"]
        self._to_timestamp = episodes["to_timestamp"]
        self.episode_indices.setflags(write=False)
        self.episode_lengths.setflags(write=False)

    def _check_finite(self) -> None:
        """NaN / inf in any float column is an error naming file, column, episode and frame."""
        for key in self._column_keys:
            values = self._columns[key]
            if values.dtype.kind != "f":
                continue
            finite = np.isfinite(values).reshape(len(values), -1).all(axis=1)
            if finite.all():
                continue
            row = int(np.flatnonzero(~finite)[0])
            position = int(self._episode_of_row[row])
            bad_values = values[row]
            raise DatasetError(
                f"{self._file_of_row(row)}: column {key!r} is not finite at episode "
                f"{int(self.episode_indices[position])} frame {int(self._columns['frame_index'][row])} "
                f"(row {row}, index {int(self._columns['index'][row])}): {np.array2string(np.asarray(bad_values))}; "
                "expected finite values"
            )

    def _check_fps(self) -> None:
        """Consecutive timestamps of an episode are 1/fps apart within ``tolerance_s`` (LeRobot 0.3.3's
        ``check_timestamps_sync``), so info.json's ``fps`` is the rate the frames were recorded at."""
        timestamps = self._columns["timestamp"].reshape(self.num_frames).astype(np.float64)
        if self.num_frames < 2:
            return
        steps = np.diff(timestamps)
        inside = np.ones(steps.size, dtype=bool)
        boundaries = self._row_to[self._row_to < self.num_frames] - 1
        inside[boundaries] = False
        bad = np.flatnonzero(inside & (np.abs(steps - 1.0 / self.fps) > self.tolerance_s))
        if not bad.size:
            return
        row = int(bad[0])
        position = int(self._episode_of_row[row])
        frame = int(self._columns["frame_index"][row])
        raise DatasetError(
            f"{self._info_path}: field 'fps' is {self.fps}, but episode {int(self.episode_indices[position])} "
            f"frames {frame} and {frame + 1} are {steps[row]:.6f} s apart in {self._file_of_row(row)} (1/fps = "
            f"{1.0 / self.fps:.6f} s, tolerance {self.tolerance_s:g} s): fps or the timestamps are wrong"
        )

    def _check_task_indices(self) -> None:
        task_index = self._columns["task_index"]
        unknown = np.setdiff1d(np.unique(task_index), np.fromiter(self._tasks, dtype=np.int64, count=len(self._tasks)))
        if unknown.size:
            row = int(np.flatnonzero(task_index == unknown[0])[0])
            tasks_file = layout.TASKS_PATH if self.version == "v3.0" else layout.V21_TASKS_PATH
            raise DatasetError(
                f"{self._file_of_row(row)}: column 'task_index' is {int(unknown[0])} at row {row}, which "
                f"{self.root / tasks_file} does not list (task_index values {sorted(self._tasks)})"
            )

    def _check_videos(self) -> None:
        """Every referenced mp4 exists and opens, has the feature's frame size, and holds its episodes' spans."""
        if not self.video_keys:
            return
        # v2.1 has no to_timestamp: an episode's own file must last until its last frame's timestamp + 1/fps.
        last_rows = self._row_to - 1
        v21_ends = self._columns["timestamp"][last_rows].astype(np.float64) + 1.0 / self.fps
        for key in self.video_keys:
            height, width = self._camera_hw[key]
            ends = self._to_timestamp[key] if self._to_timestamp[key] is not None else v21_ends
            by_file: dict[Path, list[int]] = {}
            for position, path in enumerate(self._video_file[key]):
                by_file.setdefault(path, []).append(position)
            for path, positions in by_file.items():
                if not path.is_file():
                    episode = int(self.episode_indices[positions[0]])
                    raise DatasetError(f"{path}: missing; it holds {key!r} of episode {episode}")
                info = probe_video(path, self._containers)
                if (info.height, info.width) != (height, width):
                    raise DatasetError(
                        f"{path}: frames are {info.height}x{info.width} (height x width), but info.json field "
                        f"'features.{key}.shape' is {list(self.features[key]['shape'])}; feature shape mismatch"
                    )
                if info.duration_s is None:
                    continue
                # An episode's last frame starts at its end - 1/fps and must start inside the stream. (An h264
                # file appended after one-frame episodes has decode times one frame behind its presentation
                # times, and its stream duration, counted in decode time, ends at the last frame's start.)
                latest = positions[int(np.argmax(ends[positions]))]
                if ends[latest] > info.duration_s + 1.0 / self.fps + self.tolerance_s:
                    raise DatasetError(
                        f"{path}: lasts {info.duration_s:.6f} s, but episode {int(self.episode_indices[latest])} "
                        f"of {key!r} ends at {float(ends[latest]):.6f} s in it; the file may be truncated"
                    )

    # --------------------------------------------------------------------------------------------------------
    # Stats
    # --------------------------------------------------------------------------------------------------------

    def _stats_json(self, path: Path) -> dict:
        try:
            return stats_from_json(_read_json(path, layout.STATS_PATH), source=str(path))
        except StatsError as error:
            raise DatasetError(str(error)) from error

    def _read_stats_v3(self, episodes: dict) -> dict:
        """meta/stats.json, checked against the data; else the episodes' ``stats/*`` columns aggregated.

        A stats.json whose ``count`` of a numeric feature is not the dataset's frame count describes other data
        (a save cut off between writing it and writing info.json, or episodes removed by hand): the statistics
        are then rebuilt from the episodes' own, with a DatasetWarning.
        """
        path = self.root / layout.STATS_PATH
        if path.is_file():
            stats = self._stats_json(path)
            stale = next(((key, int(value["count"].ravel()[0])) for key, value in stats.items()
                          if key in self._column_keys and self.features[key]["dtype"] != "string"
                          and "count" in value and value["count"].size
                          and int(value["count"].ravel()[0]) != self.num_frames), None)
            if stale is None:
                return stats
            if not self._episode_stats_rows:
                raise DatasetError(
                    f"{path}: counts {stale[1]} frames of {stale[0]!r}, but the dataset holds {self.num_frames} "
                    f"({self._info_path} field 'total_frames'), and the episode metadata has no 'stats/*' columns "
                    "to rebuild the statistics from"
                )
            warnings.warn(
                f"{path}: counts {stale[1]} frames of {stale[0]!r}, but the dataset holds {self.num_frames} "
                f"({self._info_path} field 'total_frames'); serving statistics rebuilt from the {self.num_episodes} "
                "episodes' stats/* columns instead",
                DatasetWarning, stacklevel=4)
        committed = set(self.episode_indices.tolist())
        per_episode = []
        for file_path, parquet in self._episode_stats_rows:
            names = [n for n in parquet.schema_arrow.names if n.startswith("stats/")]
            table = _read_parquet(parquet, file_path, ["episode_index", *names])
            for row in table.to_pylist():
                if row.pop("episode_index") not in committed:
                    continue
                stats: dict[str, dict[str, np.ndarray]] = {}
                for name, value in row.items():
                    _, feature, stat = name.split("/", 2) if name.count("/") >= 2 else (None, name, "")
                    if value is not None:
                        stats.setdefault(feature, {})[stat] = np.asarray(value)
                per_episode.append(stats)
        source = self.root / layout.EPISODES_DIR
        if not per_episode:
            raise DatasetError(f"{path}: missing, and the episode metadata has no 'stats/*' columns to rebuild it from")
        try:
            return check_finite_stats(aggregate_stats(per_episode), f"{source}: per-episode 'stats/*' columns")
        except StatsError as error:
            raise DatasetError(f"{source}: per-episode 'stats/*' columns: {error}") from error

    def _read_stats_v21(self, episodes: dict) -> dict:
        """Aggregated from meta/episodes_stats.jsonl (the episodes info.json counts), else meta/stats.json."""
        path = self.root / layout.V21_EPISODES_STATS_PATH
        if not path.is_file():
            return self._stats_json(self.root / layout.STATS_PATH)
        committed = set(self.episode_indices.tolist())
        per_episode = []
        for line, row in enumerate(_read_jsonl(path, layout.V21_EPISODES_STATS_PATH), start=1):
            if isinstance(row.get("episode_index"), int) and row["episode_index"] not in committed:
                continue
            try:
                per_episode.append(stats_from_json(row.get("stats"), source=f"{path} entry {line} field 'stats'"))
            except StatsError as error:
                raise DatasetError(str(error)) from error
        if not per_episode:
            return self._stats_json(self.root / layout.STATS_PATH)
        try:
            return aggregate_stats(per_episode)
        except StatsError as error:
            raise DatasetError(f"{path}: {error}") from error

    # --------------------------------------------------------------------------------------------------------
    # Public accessors
    # --------------------------------------------------------------------------------------------------------

    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:
        return (
            f"LeRobotDataset({str(self.root)!r}, version={self.version}, fps={self.fps}, "
            f"episodes={self.num_episodes}, frames={self.num_frames}, cameras={list(self.camera_keys)})"
        )

    def _position(self, episode_index: int) -> int:
        try:
            return self._position_of_episode[int(episode_index)]
        except KeyError:
            raise KeyError(
                f"episode_index {episode_index} is not in {self.root} (it has {self.num_episodes} episodes, "
                f"episode_index {int(self.episode_indices[0])}..{int(self.episode_indices[-1])})"
            ) from None

    def episode_length(self, episode_index: int) -> int:
        """Number of frames of episode ``episode_index``."""
        return int(self.episode_lengths[self._position(episode_index)])

    def episode_task(self, episode_index: int) -> str:
        """The task string of the episode's first frame."""
        row = int(self._row_from[self._position(episode_index)])
        return self._tasks[int(self._columns["task_index"][row])]

    @property
    def tasks(self) -> dict[int, str]:
        """task_index -> task string."""
        return dict(self._tasks)

    def episode_columns(self, episode_index: int) -> dict[str, np.ndarray]:
        """Every non-visual column of one episode as read-only arrays (T, ...) (views, no copy)."""
        position = self._position(episode_index)
        start, end = int(self._row_from[position]), int(self._row_to[position])
        return {key: values[start:end] for key, values in self._columns.items()}

    def _video_times(self, key: str, position: int, rows: np.ndarray) -> np.ndarray:
        """Seconds inside the camera's mp4 of ``rows``: from_timestamp + the row's float32 timestamp (LeRobot)."""
        timestamps = self._columns["timestamp"][rows].astype(np.float64)
        return float(self._from_timestamp[key][position]) + timestamps

    def _check_camera(self, camera_key: str) -> None:
        if camera_key not in self.camera_keys:
            raise KeyError(f"{camera_key!r} is not a camera of {self.root}; cameras: {list(self.camera_keys)}")

    def iter_episode_frames(
        self, episode_index: int, camera_key: str, size: tuple[int, int] | None = None
    ) -> Iterator[np.ndarray]:
        """Yield the episode's T frames of ``camera_key`` in order, uint8 (H, W, 3) or ``size`` = (h, w).

        Video: one seek to the episode's first frame and one forward decode, every frame checked against its
        timestamp within ``tolerance_s``. Image features: the PNGs of the episode's rows, decoded in order.
        """
        self._check_camera(camera_key)
        size = check_size(size)
        position = self._position(episode_index)
        rows = np.arange(self._row_from[position], self._row_to[position])
        if camera_key in self.image_keys:
            return self._iter_images(camera_key, position, rows, size)
        return iter_frames(
            self._video_file[camera_key][position],
            self._video_times(camera_key, position, rows),
            size=size,
            tolerance_s=self.tolerance_s,
            episode_index=int(episode_index),
            frame_indices=self._columns["frame_index"][rows],
        )

    def decode_episode_frames(
        self,
        episode_index: int,
        camera_key: str,
        out: np.ndarray,
        *,
        size: tuple[int, int] | None = None,
        threads: int | None = None,
        stop=None,
    ) -> int:
        """Decode the episode's T frames of ``camera_key`` into ``out``, uint8 (T, h, w, 3); returns frames written.

        The frames :meth:`iter_episode_frames` yields, each converted once straight into its row (the loader's
        cache fill). ``threads``: FFmpeg decoder and swscale threads (None: FFmpeg's defaults). ``stop()``, asked
        before each frame, ends the decode early when it returns True.
        """
        self._check_camera(camera_key)
        size = check_size(size)
        position = self._position(episode_index)
        rows = np.arange(self._row_from[position], self._row_to[position])
        if camera_key in self.image_keys:
            if out.dtype != np.uint8 or out.ndim != 4 or out.shape[0] != rows.size:
                raise ValueError(
                    f"decode_episode_frames: out must be uint8 ({rows.size}, h, w, 3), got {out.dtype} {out.shape}"
                )
            count = 0
            for frame in self._iter_images(camera_key, position, rows, size):
                if stop is not None and stop():
                    break
                if frame.shape != out.shape[1:]:
                    raise DatasetError(
                        f"{self.root}: column {camera_key!r} episode {int(episode_index)} frame "
                        f"{int(self._columns['frame_index'][rows[count]])} is {frame.shape}, expected {out.shape[1:]}"
                    )
                out[count] = frame
                count += 1
            return count
        return decode_frames_into(
            self._video_file[camera_key][position],
            self._video_times(camera_key, position, rows),
            out,
            size=size,
            tolerance_s=self.tolerance_s,
            episode_index=int(episode_index),
            frame_indices=self._columns["frame_index"][rows],
            threads=threads,
            stop=stop,
        )

    def _iter_images(self, key: str, position: int, rows: np.ndarray, size) -> Iterator[np.ndarray]:
        for row in rows.tolist():
            yield self._image_at(key, position, row, size)

    def _image_bytes(self, key: str, row: int):
        """(file, bytes) of the image stored in ``key`` at global row ``row`` (row group LRU, thread-safe)."""
        file_number = int(np.searchsorted(self._file_row_start, row, side="right")) - 1
        path = self._data_files[file_number]
        local_row = row - int(self._file_row_start[file_number])
        group_starts = self._image_row_groups[path]
        group = int(np.searchsorted(group_starts, local_row, side="right")) - 1
        cache_key = (path, group, key)
        with self._row_group_lock:
            column = self._row_group_cache.get(cache_key)
            if column is None:
                try:
                    parquet = self._image_parquet_files.get(path)
                    if parquet is None:
                        parquet = self._image_parquet_files[path] = pq.ParquetFile(path, memory_map=True)
                    table = parquet.read_row_group(group, columns=[key])
                except (pa.ArrowException, OSError) as error:
                    raise DatasetError(f"{path}: reading image column {key!r} row group {group} failed ({error})") from error
                column = table.column(key).combine_chunks().field("bytes")
                self._row_group_cache[cache_key] = column
                while len(self._row_group_cache) > 4:
                    self._row_group_cache.popitem(last=False)
            else:
                self._row_group_cache.move_to_end(cache_key)
        value = column[local_row - int(group_starts[group])]
        return path, (value.as_py() if value.is_valid else None)

    def _image_at(self, key: str, position: int, row: int, size) -> np.ndarray:
        path, data = self._image_bytes(key, row)
        what = (f"column {key!r} at episode {int(self.episode_indices[position])} frame "
                f"{int(self._columns['frame_index'][row])}")
        if data is None:
            raise DatasetError(f"{path}: {what} has no image bytes; expected an embedded PNG")
        image = decode_image_bytes(data, path=path, what=what)
        height, width = self._camera_hw[key]
        if image.shape != (height, width, 3):
            raise DatasetError(
                f"{path}: {what} is {image.shape[0]}x{image.shape[1]} (height x width), but info.json field "
                f"'features.{key}.shape' is {list(self.features[key]['shape'])}; feature shape mismatch"
            )
        if size is not None and tuple(size) != (height, width):
            image = decode_image_bytes(data, path=path, what=what, size=tuple(size))
        return image

    def get(self, index: int, action_horizon: int | None = None) -> dict:
        """The item at global row ``index``, as LeRobot's ``dataset[index]`` but numpy, images uint8 (H, W, 3).

        Holds every non-visual column's value at that row (``observation.state`` (A,), ``episode_index``,
        ``frame_index``, ``index``, ``timestamp``, ...), ``task`` (str) and each camera's frame. With
        ``action_horizon=K``: ``action`` (K, A) holds the actions of rows index..index+K-1, steps past the
        episode's end repeat its last action and ``action_is_pad`` (K,) bool flags them.
        """
        if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"index must be an integer, got {type(index).__name__}")
        row = int(index)
        if row < 0:
            row += self.num_frames
        if not 0 <= row < self.num_frames:
            raise IndexError(f"index {index} is out of range for {self.root} with {self.num_frames} frames")
        position = int(self._episode_of_row[row])
        item = {key: (values[row].copy() if values.ndim > 1 else values[row]) for key, values in self._columns.items()}
        item["task"] = self._tasks[int(item["task_index"])]
        if action_horizon is not None:
            if ACTION not in self._columns:
                raise KeyError(f"{self.root} has no {ACTION!r} feature to build an action chunk from")
            if int(action_horizon) < 1:
                raise ValueError(f"action_horizon must be >= 1, got {action_horizon}")
            steps = row + np.arange(int(action_horizon))
            end = int(self._row_to[position])
            item[ACTION] = self._columns[ACTION][np.minimum(steps, end - 1)]
            item[ACTION_IS_PAD] = steps >= end
        episode = int(self.episode_indices[position])
        for key in self.camera_keys:
            if key in self.image_keys:
                item[key] = self._image_at(key, position, row, None)
            else:
                item[key] = decode_frames_at(
                    self._video_file[key][position],
                    self._video_times(key, position, np.array([row])),
                    cache=self._containers,
                    tolerance_s=self.tolerance_s,
                    episode_index=episode,
                    frame_indices=[int(self._columns["frame_index"][row])],
                )[0]
        return item

    def __getitem__(self, index: int) -> dict:
        return self.get(index)

    def close(self) -> None:
        """Close the open video containers (they reopen on the next access)."""
        self._containers.close()

    def __enter__(self) -> "LeRobotDataset":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
