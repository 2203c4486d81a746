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
``tasks.parquet``, ``stats.json`` and ``info.json`` under temporary names beside their targets. Only when all of
them are complete are they renamed into place, ``info.json`` last. A failure before that leaves the dataset as
it was (the episode stays buffered for a retry); a crash at any point leaves the episodes saved before it
readable, since no saved file is ever opened for writing in place. :meth:`DatasetWriter.resume` adds episodes to
a finished dataset in new files after the last ones, as lerobot's ``resume`` does.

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
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from copy import deepcopy
import dataclasses
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from jaxact.data import stats as stats_lib
from jaxact.data.errors import DatasetError
from jaxact.features import ACTION, DEFAULT_FEATURE_KEYS, IMAGE_PREFIX, OBS_STATE, SO101_MOTOR_FEATURE_NAMES

# libsvtav1 prints its configuration banner to stderr for every encoder it opens; keep errors only unless the
# user asked for more.
os.environ.setdefault("SVT_LOG", "1")

CODEBASE_VERSION = "v3.0"
DEFAULT_CHUNK_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
STAGING_DIR = ".staging"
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
PNG_COMPRESSION_LEVEL = 6  # lerobot's compress_level for image features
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
# Video encoding
# --------------------------------------------------------------------------------------------------------

_CODEC_ALIASES = {
    "libsvtav1": "libsvtav1",
    "av1": "libsvtav1",
    "h264": "h264",
    "libx264": "h264",
}
_PYAV_ENCODERS = {"libsvtav1": "libsvtav1", "h264": "libx264"}
# Not offered: hevc. PyAV 18's libx265 -> mp4 path fails about every other time on streams of 1-2 frames
# ("Not yet implemented in FFmpeg, patches welcome" from the muxer), and the study needs AV1 or H.264 only.
LIBSVTAV1_DEFAULT_PRESET = 12


@dataclass(frozen=True)
class VideoEncoding:
    """Encoder settings, LeRobot's ``VideoEncoderConfig`` fields (``vcodec`` is LeRobot's codec name)."""

    vcodec: str = "libsvtav1"
    pix_fmt: str = "yuv420p"
    g: int | None = 2
    crf: int | None = 30
    preset: int | str | None = None
    fast_decode: int = 0

    @classmethod
    def from_name(cls, video_codec: str, crf: int | None = 30, g: int | None = 2) -> VideoEncoding:
        vcodec = _CODEC_ALIASES.get(str(video_codec).lower())
        if vcodec is None:
            raise DatasetError(f"video_codec {video_codec!r} is not one of {sorted(_CODEC_ALIASES)}")
        try:
            av.codec.Codec(_PYAV_ENCODERS[vcodec], "w")
        except Exception as err:  # PyAV raises UnknownCodecError (a ValueError) or FFmpegError
            raise DatasetError(
                f"video_codec {video_codec!r}: this PyAV build has no {_PYAV_ENCODERS[vcodec]} encoder"
            ) from err
        preset = LIBSVTAV1_DEFAULT_PRESET if vcodec == "libsvtav1" else None
        return cls(vcodec=vcodec, g=g, crf=crf, preset=preset)

    @property
    def encoder_name(self) -> str:
        return _PYAV_ENCODERS[self.vcodec]

    def codec_options(self) -> dict[str, str]:
        """FFmpeg options as LeRobot's ``get_codec_options(as_strings=True)`` builds them."""
        options: dict[str, str] = {}
        if self.g is not None:
            options["g"] = str(self.g)
        if self.crf is not None:
            options["crf"] = str(self.crf)
        if self.preset is not None:
            options["preset"] = str(self.preset)
        if self.vcodec == "libsvtav1":
            options["svtav1-params"] = f"fast-decode={max(0, min(2, self.fast_decode))}"
        elif self.fast_decode:
            options["tune"] = "fastdecode"
        return options

    def info_fields(self) -> dict[str, Any]:
        """The encoder part of a video feature's ``info`` block (0.6.x keys)."""
        return {
            "video.g": self.g,
            "video.crf": self.crf,
            "video.preset": self.preset,
            "video.fast_decode": self.fast_decode,
            "video.video_backend": "pyav",
            "video.extra_options": {},
        }


def encode_video(frames: np.ndarray, path: Path, fps: int, encoding: VideoEncoding) -> None:
    """Encode (T, H, W, 3) uint8 RGB frames to an mp4 at ``path`` (PyAV numbers the frames; rate = fps)."""
    with av.open(str(path), mode="w", format="mp4", options={"movflags": "faststart"}) as container:
        stream = container.add_stream(encoding.encoder_name, rate=fps, options=encoding.codec_options())
        stream.pix_fmt = encoding.pix_fmt
        stream.height = int(frames.shape[1])
        stream.width = int(frames.shape[2])
        for rgb in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def encode_png(rgb: np.ndarray, compression_level: int = PNG_COMPRESSION_LEVEL) -> bytes:
    """uint8 (H, W, 3) RGB -> the bytes of a PNG file (FFmpeg's png encoder)."""
    codec = av.CodecContext.create("png", "w")
    codec.width, codec.height, codec.pix_fmt = int(rgb.shape[1]), int(rgb.shape[0]), "rgb24"
    codec.options = {"compression_level": str(compression_level)}
    packets = codec.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")) + codec.encode(None)
    return b"".join(bytes(packet) for packet in packets)


@dataclass(frozen=True)
class _StreamSpan:
    time_base: Fraction
    start_ticks: int  # smallest pts
    end_ticks: int  # largest pts + duration
    duration_ticks: int  # stream duration as the muxer recorded it


def _stream_span(path: Path) -> _StreamSpan:
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        start, end = None, None
        for packet in container.demux(stream):
            if packet.pts is None:
                continue
            start = packet.pts if start is None else min(start, packet.pts)
            stop = packet.pts + (packet.duration or 0)
            end = stop if end is None else max(end, stop)
        if start is None:
            raise DatasetError(f"{path}: video has no packets")
        duration = stream.duration if stream.duration is not None else end - start
        return _StreamSpan(Fraction(stream.time_base), int(start), int(end), int(duration))


def append_video(existing: Path, episode_mp4: Path, out_path: Path) -> Fraction:
    """Write ``existing`` followed by ``episode_mp4`` (packet copy, no re-encode) to ``out_path``.

    The episode's packets are shifted by the exact tick count where ``existing`` ends. Returns that start
    time in seconds (a Fraction): the episode's ``from_timestamp`` inside the new file.

    Encoders that reorder frames (libx264) start a stream with negative decode timestamps, except for
    a one-frame stream (dts = pts). Shifted, such a start can reach back to the last dts of ``existing``; the
    few leading decode timestamps are then raised to stay strictly increasing (FFmpeg's concat demuxer fails
    there with "non monotonically increasing dts"). Presentation timestamps are never changed.
    """
    head = _stream_span(existing)
    tail = _stream_span(episode_mp4)
    if head.time_base != tail.time_base:
        raise DatasetError(
            f"{episode_mp4}: time base {tail.time_base} differs from {existing}'s {head.time_base}; cannot append"
        )
    offset = head.end_ticks - tail.start_ticks
    with (
        av.open(str(existing)) as first,
        av.open(str(episode_mp4)) as second,
        av.open(str(out_path), mode="w", format="mp4", options={"movflags": "faststart"}) as output,
    ):
        in_stream = first.streams.video[0]
        out_stream = output.add_stream_from_template(template=in_stream, opaque=True)
        out_stream.time_base = in_stream.time_base
        last_dts = None
        for container, shift in ((first, 0), (second, offset)):
            for packet in container.demux(container.streams.video[0]):
                if packet.dts is None:
                    continue
                packet.pts += shift
                dts = packet.dts + shift
                if last_dts is not None and dts <= last_dts:
                    dts = last_dts + 1
                    if dts > packet.pts:
                        raise DatasetError(
                            f"{episode_mp4}: cannot append after {existing}: its decode timestamps reach back "
                            f"past the previous frames (dts {packet.dts + shift} <= {last_dts}, pts {packet.pts})"
                        )
                packet.dts = last_dts = dts
                packet.stream = out_stream
                output.mux(packet)
    return head.end_ticks * head.time_base


def probe_video_info(path: Path, encoding: VideoEncoding) -> dict[str, Any]:
    """A video feature's ``info`` block as lerobot 0.6.1's ``get_video_info`` fills it."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        info: dict[str, Any] = {
            "video.height": stream.height,
            "video.width": stream.width,
            "video.codec": stream.codec.canonical_name,
            "video.pix_fmt": stream.pix_fmt,
            "video.fps": int(stream.base_rate),
            "video.channels": len(av.VideoFormat(stream.pix_fmt).components),
        }
        has_audio = len(container.streams.audio) > 0
    if has_audio:
        raise DatasetError(f"{path}: has an audio stream; the writer only writes video")
    info["has_audio"] = False
    info.update(encoding.info_fields())
    info["is_depth_map"] = False
    return info


# --------------------------------------------------------------------------------------------------------
# File helpers
# --------------------------------------------------------------------------------------------------------


def _stage(path: Path, write: Callable[[Path], None]) -> tuple[Path, Path]:
    """Call ``write(tmp)`` on a new temporary file beside ``path`` (named ``.<name>.*.tmp``, so that no
    ``*.parquet`` / ``*.mp4`` glob sees it); returns ``(tmp, path)`` for the caller to rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return tmp, path


def _write_atomically(path: Path, write: Callable[[Path], None]) -> None:
    """Write ``path`` through a temporary file renamed over it."""
    tmp, final = _stage(path, write)
    os.replace(tmp, final)


def _dump_json(path: Path, payload) -> None:
    """lerobot's ``write_json``: ``json.dump(indent=4, ensure_ascii=False)``, UTF-8."""
    with open(path, "w", encoding="utf-8") as handle:
        json.dump(payload, handle, indent=4, ensure_ascii=False)


def _next_chunk_file(chunk_index: int, file_index: int, chunks_size: int) -> tuple[int, int]:
    """LeRobot's ``update_chunk_file_indices``: next file, or the next chunk's first file."""
    if file_index == chunks_size - 1:
        return chunk_index + 1, 0
    return chunk_index, file_index + 1


def _plain_number(value) -> int | float:
    """int stays int (LeRobot's defaults), other numbers become float (as ``update_chunk_settings`` stores)."""
    return int(value) if float(value).is_integer() and not isinstance(value, (float, np.floating)) else float(value)


def _size_mb(path: Path) -> float:
    return path.stat().st_size / _MIB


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
        there (a folder with ``meta/info.json``) is deleted first; any other non-empty folder is refused.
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
        if root.exists():
            if not root.is_dir():
                raise DatasetError(f"dataset root {root} exists and is not a folder")
            if any(root.iterdir()):
                if not overwrite:
                    raise DatasetError(
                        f"dataset root {root} exists and is not empty; refusing to write over it "
                        "(choose a new folder, or pass overwrite=True to replace a LeRobot dataset there)"
                    )
                if not (root / INFO_PATH).is_file():
                    raise DatasetError(
                        f"dataset root {root} is not empty and holds no {INFO_PATH}; overwrite=True only "
                        "replaces a LeRobot dataset, this folder is left untouched"
                    )
                shutil.rmtree(root)
        root.mkdir(parents=True, exist_ok=True)

        self = object.__new__(cls)
        self._init_state(root, int(fps), all_features, robot_type, encoding, int(chunks_size),
                         _plain_number(data_files_size_in_mb), _plain_number(video_files_size_in_mb))
        self._write_info()
        return self

    @classmethod
    def resume(cls, root: str | os.PathLike) -> DatasetWriter:
        """Reopen a v3.0 dataset (written by this writer or lerobot 0.4+) to record more episodes.

        As lerobot's ``resume``: new episodes go to new data, video and episodes files after the last ones;
        no file that holds saved episodes is ever written again, so they stay as they are whatever happens.
        Codec, GOP and CRF come from the cameras' ``info`` blocks. Staging files left by a writer that died
        mid-episode (``.staging/``, ``.*.tmp``) are removed.
        """
        root = Path(root)
        info_path = root / INFO_PATH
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
                if _CODEC_ALIASES.get(other) != encoding.vcodec:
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
        shutil.rmtree(root / STAGING_DIR, ignore_errors=True)
        for leftover in root.rglob(".*.tmp"):
            leftover.unlink(missing_ok=True)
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
        are they renamed into place (videos, data, tasks, episodes, stats.json, info.json last). If anything
        fails before that, nothing in the dataset has changed and the episode stays buffered: call
        ``save_episode()`` again or ``discard_episode()``. Time: the episode's encoding plus a packet copy of
        each camera's current mp4 (at most ``video_files_size_in_mb``; measured in the module docstring: ~0.25 s
        per camera at episode 50 of the study layout, beside ~4.5 s of encoding).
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

        staged: list[tuple[Path, Path]] = []  # (temporary file, final path), in rename order
        state: dict[str, Any] = {}  # writer state to adopt once the staged files are in place
        encoded: dict[str, Path] = {}
        try:
            encoded = self._encode_episode_videos(episode_index)
            for staged_video in self._stage_episode_videos(episode_index, encoded, state):
                staged.append(staged_video)
            data_columns, data_stage = self._stage_episode_data(columns, length, from_index, state)
            staged.append(data_stage)
            row: dict[str, Any] = {"episode_index": episode_index, "tasks": episode_tasks, "length": length,
                                   **data_columns, **state["video_columns"]}
            for feature, feature_stats in episode_stats.items():
                for name, value in feature_stats.items():
                    row[f"stats/{feature}/{name}"] = value
            if len(tasks) != len(self._tasks):
                table = _tasks_table(list(tasks))
                staged.append(_stage(self._root / TASKS_PATH, lambda tmp: pq.write_table(table, tmp)))
            staged.append(self._stage_episode_metadata(row, state))
            new_stats = episode_stats if self._stats is None else stats_lib.aggregate_stats([self._stats, episode_stats])
            staged.append(_stage(self._root / STATS_PATH,
                                 lambda tmp: _dump_json(tmp, stats_lib.stats_to_json(new_stats))))
            info = deepcopy(self._info)
            info["features"] = state.get("features", info["features"])
            info["total_episodes"] = episode_index + 1
            info["total_frames"] = from_index + length
            info["total_tasks"] = len(tasks)
            info["splits"] = {"train": f"0:{episode_index + 1}"}
            staged.append(_stage(self._root / INFO_PATH, lambda tmp: _dump_json(tmp, info)))
        except BaseException as error:
            for tmp, _ in staged:
                tmp.unlink(missing_ok=True)
            for path in encoded.values():
                path.unlink(missing_ok=True)
            if isinstance(error, DatasetError) or not isinstance(error, Exception):
                raise  # DatasetErrors say what happened already; KeyboardInterrupt & co. pass through
            raise DatasetError(
                f"save_episode of episode {episode_index} failed before anything in {self._root} changed ({error!r});"
                " the episode is still buffered: call save_episode() again or discard_episode()"
            ) from error

        try:
            for tmp, final in staged:
                final.parent.mkdir(parents=True, exist_ok=True)
                os.replace(tmp, final)
        except BaseException as error:
            self._failure = (
                f"save_episode of episode {episode_index} failed while renaming its files into {self._root} "
                f"({error!r}); this writer accepts nothing more"
            )
            raise DatasetError(self._failure) from error
        for path in encoded.values():
            path.unlink(missing_ok=True)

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
        encoded = {key: staging / f"episode-{episode_index:06d}.{key}.mp4" for key in self._video_keys}

        def encode(key: str) -> None:
            camera = self._cameras[key]
            camera.handle.flush()
            height, width, _ = self._features[key]["shape"]
            frames = np.memmap(camera.staging_path, dtype=np.uint8, mode="r",
                               shape=(camera.num_frames, height, width, 3))
            try:
                encode_video(frames, encoded[key], self._fps, self._encoding)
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
        return encoded

    def _stage_episode_videos(self, episode_index: int, encoded: dict[str, Path], state: dict):
        """Per camera: the episode mp4 becomes a new file, or is appended to a copy of the current one.

        Yields (temporary file, final path); puts the episode's ``videos/*`` columns in ``state["video_columns"]``, the
        new current files in ``state["video_files"]`` and, for episode 0, the features with each camera's
        probed ``info`` in ``state["features"]``.
        """
        state["video_columns"], state["video_files"] = {}, {}
        features = deepcopy(self._features)
        for key in self._video_keys:
            episode_mp4 = encoded[key]
            span = _stream_span(episode_mp4)
            duration_s = span.duration_ticks * span.time_base
            current = self._video_file.get(key)
            if current is None:
                target = (0, 0)
            elif key in self._closed_video_files:  # resumed: the last file is never appended to
                target = _next_chunk_file(*current, self._info["chunks_size"])
            else:
                current_path = self._root / VIDEO_PATH.format(video_key=key, chunk_index=current[0],
                                                              file_index=current[1])
                too_big = _size_mb(current_path) + _size_mb(episode_mp4) >= self._info["video_files_size_in_mb"]
                target = _next_chunk_file(*current, self._info["chunks_size"]) if too_big else current
            path = self._root / VIDEO_PATH.format(video_key=key, chunk_index=target[0], file_index=target[1])
            if target == current:
                appended: dict[str, Fraction] = {}

                def write(tmp: Path, existing: Path = path, episode: Path = episode_mp4) -> None:
                    appended["start_s"] = append_video(existing, episode, tmp)

                staged = _stage(path, write)
                start_s = appended["start_s"]
            else:
                os.chmod(episode_mp4, 0o644)
                staged = (episode_mp4, path)
                start_s = Fraction(0)
            if episode_index == 0:
                info = probe_video_info(staged[0], self._encoding)
                features[key]["info"] = {**(features[key].get("info") or {}), **info}
            state["video_files"][key] = target
            state["video_columns"].update({
                f"videos/{key}/chunk_index": target[0],
                f"videos/{key}/file_index": target[1],
                f"videos/{key}/from_timestamp": float(start_s),
                f"videos/{key}/to_timestamp": float(start_s + duration_s),
            })
            yield staged
        if episode_index == 0:
            state["features"] = features

    def _stage_episode_data(self, columns: dict[str, np.ndarray], length: int, from_index: int, state: dict):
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
        if data_file is None:
            data_file = (0, 0)
        elif tables is None:  # resumed: the last file is never appended to
            data_file, tables, file_frames = _next_chunk_file(*data_file, self._info["chunks_size"]), [], 0
        else:
            path = self._root / DATA_PATH.format(chunk_index=data_file[0], file_index=data_file[1])
            size_mb = _size_mb(path)
            per_frame_mb = size_mb / file_frames if file_frames else 0.0
            if size_mb + per_frame_mb * length >= self._info["data_files_size_in_mb"]:
                data_file, tables, file_frames = _next_chunk_file(*data_file, self._info["chunks_size"]), [], 0
        tables = [*tables, table]

        def write(tmp: Path) -> None:
            with pq.ParquetWriter(tmp, self._data_schema, compression="snappy", use_dictionary=True) as writer:
                for episode_table in tables:  # one row group per episode
                    writer.write_table(episode_table)

        staged = _stage(self._root / DATA_PATH.format(chunk_index=data_file[0], file_index=data_file[1]), write)
        state["data"] = (data_file, tables, file_frames + length)
        row = {
            "data/chunk_index": data_file[0],
            "data/file_index": data_file[1],
            "dataset_from_index": from_index,
            "dataset_to_index": from_index + length,
        }
        return row, staged

    def _stage_episode_metadata(self, row: dict[str, Any], state: dict) -> tuple[Path, Path]:
        """The episodes parquet with one more row (or a new file, see METADATA_BUFFER_SIZE)."""
        meta_file, rows, schema = self._meta_file, self._meta_rows, self._meta_schema
        if meta_file is None:
            meta_file = (0, 0)
        elif rows is None:  # resumed: the last file is never appended to
            meta_file, rows = _next_chunk_file(*meta_file, self._info["chunks_size"]), []
        else:
            path = self._root / EPISODES_PATH.format(chunk_index=meta_file[0], file_index=meta_file[1])
            size_mb = _size_mb(path)
            # lerobot buffers 10 rows before its first write, so no episodes file holds fewer than 10 rows.
            if len(rows) >= METADATA_BUFFER_SIZE and size_mb + size_mb / len(rows) >= self._info["data_files_size_in_mb"]:
                meta_file, rows = _next_chunk_file(*meta_file, self._info["chunks_size"]), []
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
        path = self._root / EPISODES_PATH.format(chunk_index=meta_file[0], file_index=meta_file[1])
        return _stage(path, lambda tmp: pq.write_table(table, tmp, compression="snappy", use_dictionary=True))

    def _write_info(self) -> None:
        _write_atomically(self._root / INFO_PATH, lambda tmp: _dump_json(tmp, self._info))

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
        staging = self._root / STAGING_DIR
        if staging.is_dir():
            shutil.rmtree(staging, ignore_errors=True)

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

