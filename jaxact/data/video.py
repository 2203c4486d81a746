"""PyAV decoding of LeRobot video and image features, frame for frame as LeRobot's pyav backend picks them.

LeRobot (``video_utils.decode_video_frames_pyav``) looks a frame up by time: it seeks to the keyframe at or
before the first queried time (``container.seek(round(t / time_base) - 1, backward=True, any_frame=False)``),
decodes forward until a frame's ``pts * time_base`` reaches the last queried time, keeps for each query the decoded
frame with the nearest timestamp, requires that distance to be within ``tolerance_s`` and converts it with
``frame.to_ndarray(format="rgb24")``. The functions here make the same choice:

- :func:`iter_frames` serves a whole episode with ONE seek at the episode's first timestamp and one forward
  decode; its container is private to the iteration, so iterations may interleave.
- :func:`decode_frames_into` does the same into a caller's (T, h, w, 3) array (the loader's fast path: each frame
  is converted by swscale and copied once, straight into its row; no per-frame array is kept).
- :func:`decode_frames_at` serves random access (``ds.get``) from a per-thread LRU of open containers.

Frames are uint8 (H, W, 3) RGB, or (h, w, 3) when ``size=(h, w)`` is given (resized by swscale while converting,
PyAV's default bilinear filter); ``size`` must be two positive ints, else ValueError.

Encoding (the writer's side, and any other mp4 jaxact makes): :class:`VideoEncoding` holds LeRobot's encoder
settings, :class:`VideoEncoder` turns frames into one mp4, :func:`append_video` concatenates two mp4s by packet copy
and :func:`probe_video_info` fills a video feature's ``info`` block as LeRobot does.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np

from jaxact.data.errors import DatasetError, FrameTimestampError

TOLERANCE_S = 1e-4
"""LeRobot's default ``tolerance_s`` (``LeRobotDataset(tolerance_s=1e-4)``, lerobot 0.3.x to 0.6.x)."""

_AV_ERRORS = (av.error.FFmpegError, OSError)

# libsvtav1 prints its configuration banner to stderr for every encoder it opens; keep errors only unless the
# user asked for more.
os.environ.setdefault("SVT_LOG", "1")


def check_size(size) -> tuple[int, int] | None:
    """``size`` as (height, width) ints, or None; ValueError naming it unless it is two positive ints."""
    if size is None:
        return None
    try:
        height, width = size
    except (TypeError, ValueError):
        height = width = None
    if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0 for v in (height, width)):
        raise ValueError(f"size {size!r}: expected (height, width) as two positive ints, or None for the native size")
    return int(height), int(width)


@dataclass(frozen=True)
class VideoStreamInfo:
    """What an mp4's first video stream says about itself."""

    path: Path
    width: int
    height: int
    codec: str
    time_base: Fraction
    duration_s: float | None  # stream duration (pts units * time_base); None when the container has none
    fps: float | None  # average frame rate


def _open(path: Path, threads: int | None = None):
    """Open ``path`` and return (container, its first video stream); DatasetError naming the file otherwise.

    ``threads``: the decoder's thread count (None: FFmpeg's default, as LeRobot opens streams). Threading changes
    no decoded pixel; a caller that already runs one decoder per core passes 1 to avoid oversubscription.
    """
    if not path.is_file():
        raise DatasetError(f"{path}: video file does not exist")
    try:
        container = av.open(str(path), mode="r")
    except _AV_ERRORS as error:
        raise DatasetError(f"{path}: cannot be opened as a video container ({error}); expected an mp4") from error
    if not container.streams.video:
        container.close()
        raise DatasetError(f"{path}: has no video stream (is it truncated?); expected one video stream")
    # FFmpeg's default threading (slice threads; libdav1d picks its own) measured faster than frame threading
    # here for both the one-frame random access and the sequential decode.
    stream = container.streams.video[0]
    if threads is not None:
        stream.thread_count = int(threads)
    return container, stream


class ContainerCache:
    """LRU of open PyAV input containers, one LRU per thread (a container carries a decode position)."""

    def __init__(self, max_open: int = 16):
        if max_open < 1:
            raise ValueError(f"max_open must be >= 1, got {max_open}")
        self.max_open = max_open
        self._local = threading.local()
        self._lock = threading.Lock()
        self._all_lrus: list[OrderedDict] = []

    def _lru(self) -> OrderedDict:
        lru = getattr(self._local, "lru", None)
        if lru is None:
            lru = OrderedDict()
            self._local.lru = lru
            with self._lock:
                self._all_lrus.append(lru)
        return lru

    def get(self, path: Path):
        """(container, stream) for ``path``, opened on first use and kept until evicted."""
        key = str(path)
        lru = self._lru()
        entry = lru.get(key)
        if entry is not None:
            lru.move_to_end(key)
            return entry
        entry = _open(Path(path))
        lru[key] = entry
        while len(lru) > self.max_open:
            _, (old_container, _) = lru.popitem(last=False)
            old_container.close()
        return entry

    def close(self) -> None:
        """Close every container opened through this cache, in all threads."""
        with self._lock:
            for lru in self._all_lrus:
                while lru:
                    _, (container, _) = lru.popitem()
                    container.close()


def probe_video(path: Path, cache: ContainerCache | None = None) -> VideoStreamInfo:
    """Read the first video stream's size, codec, time base, duration and rate (no decoding)."""
    path = Path(path)
    if cache is not None:
        container, stream = cache.get(path)
    else:
        container, stream = _open(path)
    try:
        duration_s = float(stream.duration * stream.time_base) if stream.duration is not None else None
        if duration_s is None and container.duration is not None:
            duration_s = container.duration / av.time_base
        rate = stream.average_rate
        return VideoStreamInfo(
            path=path,
            width=stream.codec_context.width,
            height=stream.codec_context.height,
            codec=stream.codec_context.name,
            time_base=stream.time_base,
            duration_s=duration_s,
            fps=float(rate) if rate else None,
        )
    finally:
        if cache is None:
            container.close()


def _rgb_view(frame: av.VideoFrame, size: tuple[int, int] | None, threads: int | None = None,
              path: Path | None = None) -> np.ndarray:
    """The frame as uint8 (H, W, 3) RGB (or ``size``), a view of swscale's output (rows may be padded)."""
    options = {} if threads is None else {"threads": int(threads)}
    if size is None or tuple(size) == (frame.height, frame.width):
        return frame.to_ndarray(format="rgb24", **options)
    height, width = size
    try:
        return frame.to_ndarray(format="rgb24", width=width, height=height, **options)
    except _AV_ERRORS as error:
        raise DatasetError(
            f"{path}: swscale cannot convert a {frame.height}x{frame.width} frame to {height}x{width} (height x "
            f"width) ({error})"
        ) from error


def _to_rgb(frame: av.VideoFrame, size: tuple[int, int] | None, path: Path | None = None) -> np.ndarray:
    return np.ascontiguousarray(_rgb_view(frame, size, path=path))


def _where(episode_index: int | None, frame_index: int | None) -> str:
    parts = []
    if episode_index is not None:
        parts.append(f"episode {episode_index}")
    if frame_index is not None:
        parts.append(f"frame {frame_index}")
    return ", ".join(parts) if parts else "query"


def _nearest_frames(
    container,
    stream,
    path: Path,
    query_s: np.ndarray,
    tolerance_s: float,
    episode_index: int | None,
    frame_indices: Sequence[int] | None,
) -> Iterator[tuple[int, av.VideoFrame]]:
    """For ascending ``query_s`` yield (query position, nearest decoded frame): one seek, then decode forward.

    Decoded frames arrive in presentation order, so the nearest frame to a query is the last frame before it or
    the first frame at or after it (an exact tie goes to the earlier frame, as LeRobot's argmin does).
    """
    # pts * num / den: exact integer product, one correctly rounded division (= float(pts * time_base), without
    # a Fraction per frame).
    tb_num, tb_den = stream.time_base.numerator, stream.time_base.denominator

    def frame_at(position: int) -> int | None:
        return None if frame_indices is None else int(frame_indices[position])

    first_s = float(query_s[0])
    try:
        container.seek(round(first_s / stream.time_base) - 1, backward=True, any_frame=False, stream=stream)
    except _AV_ERRORS as error:
        raise DatasetError(
            f"{path}: seeking to t={first_s:.6f} s failed for {_where(episode_index, frame_at(0))} ({error})"
        ) from error

    decoded = container.decode(stream)
    position = 0

    def next_frame():
        while True:
            try:
                frame = next(decoded)
            except StopIteration:
                return None
            except _AV_ERRORS as error:
                raise DatasetError(
                    f"{path}: decoding failed while reading {_where(episode_index, frame_at(position))} "
                    f"(t={float(query_s[position]):.6f} s): {error}; the file may be truncated or damaged"
                ) from error
            if frame.pts is not None:
                return frame.pts * tb_num / tb_den, frame

    previous = None
    current = next_frame()
    for position in range(len(query_s)):
        query = float(query_s[position])
        while current is not None and current[0] < query:
            previous, current = current, next_frame()
        if previous is None and current is None:
            raise FrameTimestampError(
                f"{path}: no frame could be decoded at or after t={query:.6f} s for "
                f"{_where(episode_index, frame_at(position))}; the file may be truncated or damaged"
            )
        if current is None or (previous is not None and query - previous[0] <= current[0] - query):
            best = previous
        else:
            best = current
        if abs(best[0] - query) > tolerance_s:
            ending = " (the video ends there: is the file truncated?)" if current is None else ""
            raise FrameTimestampError(
                f"{path}: {_where(episode_index, frame_at(position))} queries t={query:.6f} s but the nearest "
                f"decoded frame is at t={best[0]:.6f} s{ending}: off by {abs(best[0] - query):.6f} s, more than "
                f"the tolerance {tolerance_s:g} s"
            )
        yield position, best[1]


def _check_ascending(path: Path, query_s: np.ndarray, episode_index, frame_indices) -> None:
    steps = np.diff(query_s)
    if np.any(steps < 0):
        bad = int(np.argmax(steps < 0)) + 1
        frame = None if frame_indices is None else int(frame_indices[bad])
        raise DatasetError(
            f"{path}: timestamps must not decrease within an episode, but {_where(episode_index, frame)} has "
            f"t={query_s[bad]:.6f} s after t={query_s[bad - 1]:.6f} s"
        )


def iter_frames(
    path: Path,
    timestamps_s: Sequence[float] | np.ndarray,
    *,
    size: tuple[int, int] | None = None,
    tolerance_s: float = TOLERANCE_S,
    episode_index: int | None = None,
    frame_indices: Sequence[int] | None = None,
) -> Iterator[np.ndarray]:
    """Yield one uint8 (H, W, 3) frame per timestamp (non-decreasing, seconds inside the file).

    One seek to the keyframe at or before the first timestamp, then one forward decode. ``episode_index`` and
    ``frame_indices`` only name the frame in error messages. The container is opened for this iteration alone
    and closed when it ends.
    """
    path = Path(path)
    size = check_size(size)
    query_s = np.asarray(timestamps_s, dtype=np.float64)
    if query_s.size == 0:
        return
    _check_ascending(path, query_s, episode_index, frame_indices)
    container, stream = _open(path)
    try:
        for _, frame in _nearest_frames(container, stream, path, query_s, tolerance_s, episode_index, frame_indices):
            yield _to_rgb(frame, size, path)
    finally:
        container.close()


def decode_frames_into(
    path: Path,
    timestamps_s: Sequence[float] | np.ndarray,
    out: np.ndarray,
    *,
    size: tuple[int, int] | None = None,
    tolerance_s: float = TOLERANCE_S,
    episode_index: int | None = None,
    frame_indices: Sequence[int] | None = None,
    threads: int | None = None,
    stop: Callable[[], bool] | None = None,
) -> int:
    """Decode the frame of each timestamp into ``out[i]``, ``out`` uint8 (T, h, w, 3); returns frames written.

    The frames :func:`iter_frames` yields, chosen and checked the same way (one seek, one forward decode), each
    converted once, straight into its row. ``threads``: decoder and swscale threads (None: FFmpeg's defaults).
    ``stop()`` is asked before each frame; when it returns True the decode ends early and the count so far is
    returned. A frame of another size raises DatasetError naming the file, episode and frame.
    """
    path = Path(path)
    size = check_size(size)
    query_s = np.asarray(timestamps_s, dtype=np.float64)
    if out.dtype != np.uint8 or out.ndim != 4 or out.shape[0] != query_s.size or out.shape[3] != 3:
        raise ValueError(
            f"decode_frames_into: out must be uint8 ({query_s.size}, h, w, 3), got {out.dtype} {out.shape}"
        )
    if query_s.size == 0:
        return 0
    _check_ascending(path, query_s, episode_index, frame_indices)
    container, stream = _open(path, threads)
    count = 0
    try:
        for position, frame in _nearest_frames(
            container, stream, path, query_s, tolerance_s, episode_index, frame_indices
        ):
            if stop is not None and stop():
                break
            rgb = _rgb_view(frame, size, threads, path)
            if rgb.shape != out.shape[1:]:
                where = _where(episode_index, None if frame_indices is None else int(frame_indices[position]))
                raise DatasetError(
                    f"{path}: {where} decodes to {rgb.shape[0]}x{rgb.shape[1]} (height x width), expected "
                    f"{out.shape[1]}x{out.shape[2]}"
                )
            out[position] = rgb
            del rgb  # frees swscale's buffer before the next frame is converted, so the allocator reuses it
            count += 1
    finally:
        container.close()
    return count


def decode_frames_at(
    path: Path,
    timestamps_s: Sequence[float] | np.ndarray,
    *,
    cache: ContainerCache,
    size: tuple[int, int] | None = None,
    tolerance_s: float = TOLERANCE_S,
    episode_index: int | None = None,
    frame_indices: Sequence[int] | None = None,
) -> np.ndarray:
    """Frames nearest to ``timestamps_s`` (any order) as uint8 (T, H, W, 3), through ``cache``'s open container."""
    path = Path(path)
    size = check_size(size)
    query_s = np.asarray(timestamps_s, dtype=np.float64)
    order = np.argsort(query_s, kind="stable")
    sorted_frames = None if frame_indices is None else [frame_indices[i] for i in order]
    container, stream = cache.get(path)
    out: list[np.ndarray | None] = [None] * len(query_s)
    for position, frame in _nearest_frames(
        container, stream, path, query_s[order], tolerance_s, episode_index, sorted_frames
    ):
        out[int(order[position])] = _to_rgb(frame, size, path)
    return out[0][np.newaxis] if len(out) == 1 else np.stack(out)


def decode_image_bytes(
    data: bytes, *, path: Path, what: str, size: tuple[int, int] | None = None
) -> np.ndarray:
    """Decode one encoded image (PNG as LeRobot stores image features) to uint8 (H, W, 3) RGB.

    ``path`` and ``what`` ("column 'x', episode e, frame f") name the image in error messages.
    """
    size = check_size(size)
    codec_name = "png" if data[:8] == b"\x89PNG\r\n\x1a\n" else ("mjpeg" if data[:2] == b"\xff\xd8" else None)
    if codec_name is None:
        raise DatasetError(f"{path}: {what} is not a PNG or JPEG image (starts with {bytes(data[:8])!r})")
    try:
        decoder = av.CodecContext.create(codec_name, "r")
        frames = decoder.decode(av.Packet(data))
        frames += decoder.decode(None)
    except _AV_ERRORS as error:
        raise DatasetError(f"{path}: {what} could not be decoded as {codec_name} ({error})") from error
    if not frames:
        raise DatasetError(f"{path}: {what} could not be decoded as {codec_name} (no picture in the bytes)")
    return _to_rgb(frames[0], size, path)


# ------------------------------------------------------------------------------------------------------------
# Encoding
# ------------------------------------------------------------------------------------------------------------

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


def canonical_codec(video_codec: str) -> str | None:
    """LeRobot's codec name (``"libsvtav1"`` or ``"h264"``) of a name or alias, None if not offered."""
    return _CODEC_ALIASES.get(str(video_codec).lower())


@dataclass(frozen=True)
class VideoEncoding:
    """Encoder settings, LeRobot's ``VideoEncoderConfig`` fields (``vcodec`` is LeRobot's codec name).

    ``VideoEncoding.from_name("libsvtav1")`` is LeRobot's default (g=2, crf=30, preset 12); ``preset`` may also be
    an x264 preset name such as ``"veryfast"``.
    """

    vcodec: str = "libsvtav1"
    pix_fmt: str = "yuv420p"
    g: int | None = 2
    crf: int | None = 30
    preset: int | str | None = None
    fast_decode: int = 0

    @classmethod
    def from_name(cls, video_codec: str, crf: int | None = 30, g: int | None = 2,
                  preset: int | str | None = None) -> VideoEncoding:
        """Settings for ``video_codec`` (a name or alias), checked against this PyAV build's encoders."""
        vcodec = canonical_codec(video_codec)
        if vcodec is None:
            raise DatasetError(f"video_codec {video_codec!r} is not one of {sorted(_CODEC_ALIASES)}")
        try:
            av.codec.Codec(_PYAV_ENCODERS[vcodec], "w")
        except Exception as err:  # PyAV raises UnknownCodecError (a ValueError) or FFmpegError
            raise DatasetError(
                f"video_codec {video_codec!r}: this PyAV build has no {_PYAV_ENCODERS[vcodec]} encoder"
            ) from err
        if preset is None and vcodec == "libsvtav1":
            preset = LIBSVTAV1_DEFAULT_PRESET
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


class VideoEncoder:
    """Frames -> one mp4 with PyAV, as LeRobot encodes (``rate=fps``, PyAV numbers the frames, ``yuv420p``).

    ```python
    with VideoEncoder(path, fps=30, size_hw=(480, 640), encoding=VideoEncoding.from_name("h264")) as encoder:
        for rgb in frames:            # uint8 (480, 640, 3)
            encoder.write(rgb)
    ```

    ``faststart``: the index (``moov``) before the frames (``movflags=faststart``). ``container_format``: FFmpeg's
    muxer name, so the file name may end in anything (a temporary ``.tmp`` file). Leaving the ``with`` flushes the
    encoder; an exception inside it closes the file unflushed.
    """

    def __init__(self, path: str | os.PathLike, fps: int, size_hw: tuple[int, int],
                 encoding: VideoEncoding = VideoEncoding(), *, faststart: bool = True, container_format: str = "mp4"):
        height, width = check_size(size_hw)
        if encoding.pix_fmt == "yuv420p" and (height % 2 or width % 2):
            raise ValueError(f"VideoEncoder: yuv420p needs an even height and width, got {height}x{width}")
        self.path = Path(path)
        self.size_hw = (height, width)
        self.num_frames = 0
        options = {"movflags": "faststart"} if faststart else {}
        self._container = av.open(str(self.path), mode="w", format=container_format, options=options)
        try:
            self._stream = self._container.add_stream(encoding.encoder_name, rate=fps,
                                                      options=encoding.codec_options())
            self._stream.pix_fmt = encoding.pix_fmt
            self._stream.height, self._stream.width = height, width
        except BaseException:
            self._container.close()
            raise

    def write(self, rgb: np.ndarray) -> None:
        """Encode one uint8 (H, W, 3) RGB frame."""
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.shape != (*self.size_hw, 3):
            raise ValueError(f"VideoEncoder {self.path}: frame {self.num_frames} is {rgb.dtype} {rgb.shape}, expected "
                             f"uint8 {(*self.size_hw, 3)}")
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.num_frames += 1

    def write_frames(self, frames) -> None:
        """Encode each frame of a (T, H, W, 3) uint8 array (or any iterable of frames)."""
        for rgb in frames:
            self.write(rgb)

    def close(self) -> None:
        """Flush the encoder and finish the file."""
        if self._container is None:
            return
        try:
            for packet in self._stream.encode():
                self._container.mux(packet)
        finally:
            self._container.close()
            self._container = None

    def __enter__(self) -> VideoEncoder:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        elif self._container is not None:
            self._container.close()
            self._container = None


def encode_video(frames: np.ndarray, path: Path, fps: int, encoding: VideoEncoding) -> None:
    """Encode (T, H, W, 3) uint8 RGB frames to the mp4 ``path`` (see :class:`VideoEncoder`)."""
    with VideoEncoder(path, fps, (int(frames.shape[1]), int(frames.shape[2])), encoding) as encoder:
        encoder.write_frames(frames)


def encode_png(rgb: np.ndarray, compression_level: int = 6) -> bytes:
    """uint8 (H, W, 3) RGB -> the bytes of a PNG file (FFmpeg's png encoder; 6 is LeRobot's level for images)."""
    codec = av.CodecContext.create("png", "w")
    codec.width, codec.height, codec.pix_fmt = int(rgb.shape[1]), int(rgb.shape[0]), "rgb24"
    codec.options = {"compression_level": str(compression_level)}
    packets = codec.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")) + codec.encode(None)
    return b"".join(bytes(packet) for packet in packets)


@dataclass(frozen=True)
class StreamSpan:
    """Where an mp4's first video stream starts and ends, in ticks of its time base."""

    time_base: Fraction
    start_ticks: int  # smallest pts
    end_ticks: int  # largest pts + duration
    duration_ticks: int  # stream duration as the muxer recorded it


def stream_span(path: Path) -> StreamSpan:
    """Read every packet's pts of the first video stream (no decoding)."""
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
        return StreamSpan(Fraction(stream.time_base), int(start), int(end), int(duration))


def append_video(existing: Path, episode_mp4: Path, out_path: Path) -> Fraction:
    """Write ``existing`` followed by ``episode_mp4`` (packet copy, no re-encode) to ``out_path`` (an mp4).

    The episode's packets are shifted by the exact tick count where ``existing`` ends. Returns that start
    time in seconds (a Fraction): the episode's ``from_timestamp`` inside the new file.

    Encoders that reorder frames (libx264) start a stream with negative decode timestamps, except for
    a one-frame stream (dts = pts). Shifted, such a start can reach back to the last dts of ``existing``; the
    few leading decode timestamps are then raised to stay strictly increasing (FFmpeg's concat demuxer fails
    there with "non monotonically increasing dts"). Presentation timestamps are never changed.
    """
    head = stream_span(existing)
    tail = stream_span(episode_mp4)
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
