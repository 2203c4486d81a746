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
PyAV's default bilinear filter).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from jaxact.data.errors import DatasetError, FrameTimestampError

TOLERANCE_S = 1e-4
"""LeRobot's default ``tolerance_s`` (``LeRobotDataset(tolerance_s=1e-4)``, lerobot 0.3.x to 0.6.x)."""

_AV_ERRORS = (av.error.FFmpegError, OSError)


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


def _rgb_view(frame: av.VideoFrame, size: tuple[int, int] | None, threads: int | None = None) -> np.ndarray:
    """The frame as uint8 (H, W, 3) RGB (or ``size``), a view of swscale's output (rows may be padded)."""
    options = {} if threads is None else {"threads": int(threads)}
    if size is None or tuple(size) == (frame.height, frame.width):
        return frame.to_ndarray(format="rgb24", **options)
    height, width = size
    return frame.to_ndarray(format="rgb24", width=width, height=height, **options)


def _to_rgb(frame: av.VideoFrame, size: tuple[int, int] | None) -> np.ndarray:
    return np.ascontiguousarray(_rgb_view(frame, size))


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
    query_s = np.asarray(timestamps_s, dtype=np.float64)
    if query_s.size == 0:
        return
    _check_ascending(path, query_s, episode_index, frame_indices)
    container, stream = _open(path)
    try:
        for _, frame in _nearest_frames(container, stream, path, query_s, tolerance_s, episode_index, frame_indices):
            yield _to_rgb(frame, size)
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
            rgb = _rgb_view(frame, size, threads)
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
    query_s = np.asarray(timestamps_s, dtype=np.float64)
    order = np.argsort(query_s, kind="stable")
    sorted_frames = None if frame_indices is None else [frame_indices[i] for i in order]
    container, stream = cache.get(path)
    out: list[np.ndarray | None] = [None] * len(query_s)
    for position, frame in _nearest_frames(
        container, stream, path, query_s[order], tolerance_s, episode_index, sorted_frames
    ):
        out[int(order[position])] = _to_rgb(frame, size)
    return out[0][np.newaxis] if len(out) == 1 else np.stack(out)


def decode_image_bytes(
    data: bytes, *, path: Path, what: str, size: tuple[int, int] | None = None
) -> np.ndarray:
    """Decode one encoded image (PNG as LeRobot stores image features) to uint8 (H, W, 3) RGB.

    ``path`` and ``what`` ("column 'x', episode e, frame f") name the image in error messages.
    """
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
    return _to_rgb(frames[0], size)
