"""Cameras through PyAV: a V4L2 device, a stream URL or a video file, read by a background thread.

::

    with Camera(CameraConfig("/dev/video0", size_hw=(480, 640), fps=30), name="top") as camera:
        frame = camera.latest()          # CameraFrame: image uint8 (H, W, 3) RGB, timestamp_s, pts_s, index

The reader thread decodes continuously and keeps only the newest frame, converted once by swscale to RGB at
``size_hw`` (the size the policy or the dataset expects), with the ``time.monotonic()`` at which it was ready.
A control tick never waits for a camera: ``latest()`` returns at once, and raises :class:`CameraError` naming the
camera and its source when the reader failed, the stream ended or the newest frame is older than
``max_frame_age_s`` (a stalled camera).

Sources: ``/dev/video*`` (or a bare index ``"0"``) opens FFmpeg's ``v4l2`` input with ``video_size``,
``framerate`` and ``input_format`` when given; a ``scheme://`` URL opens FFmpeg's network input (RTSP over TCP);
anything else is a video file, played at its own frame timestamps (``realtime=True``, as a live camera would
deliver them; ``fps`` overrides the file's rate) and looped at its end (``loop=True``).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path

import av
import numpy as np

__all__ = ["Camera", "CameraConfig", "CameraError", "CameraFrame", "open_cameras", "source_kind"]

_AV_ERRORS = (av.error.FFmpegError, OSError, ValueError)
V4L2_PREFIX = "/dev/video"


class CameraError(RuntimeError):
    """A camera that cannot be opened, failed while reading, ended, or stalled; the message names its source."""


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """One camera.

    source: ``/dev/videoN`` or ``"N"`` (V4L2), a URL (``rtsp://``, ``http://``, ...) or a video file path.
    size_hw: (height, width) of the delivered frames in pixels; None keeps the source's size.
    fps: V4L2: the frame rate asked of the device; file: the playback rate (None: the file's timestamps).
    capture_size_hw: V4L2 ``video_size`` asked of the device (default: ``size_hw``).
    input_format: V4L2 pixel format asked of the device, e.g. ``"mjpeg"`` (None: the driver's default).
    loop: file: start again at the end (else the camera ends, and ``latest()`` raises).
    realtime: file: deliver each frame at its timestamp (else as fast as it decodes).
    max_frame_age_s: ``latest()`` raises when the newest frame is older than this (seconds).
    open_timeout_s: how long ``start()`` waits for the first frame (seconds).
    options: extra FFmpeg input options, ``(("name", "value"), ...)``.
    """

    source: str
    size_hw: tuple[int, int] | None = None
    fps: float | None = None
    capture_size_hw: tuple[int, int] | None = None
    input_format: str | None = None
    loop: bool = True
    realtime: bool = True
    max_frame_age_s: float = 0.5
    open_timeout_s: float = 10.0
    options: tuple[tuple[str, str], ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "source", str(self.source))
        for name in ("size_hw", "capture_size_hw"):
            value = getattr(self, name)
            if value is not None:
                value = tuple(int(v) for v in value)
                if len(value) != 2 or min(value) < 1:
                    raise CameraError(f"CameraConfig.{name} must be (height, width) >= 1, got {value!r}")
                object.__setattr__(self, name, value)
        if self.fps is not None and not float(self.fps) > 0:
            raise CameraError(f"CameraConfig.fps must be a positive number of frames per second, got {self.fps!r}")
        if not float(self.max_frame_age_s) > 0 or not float(self.open_timeout_s) > 0:
            raise CameraError("CameraConfig.max_frame_age_s and open_timeout_s must be positive seconds, got "
                              f"{self.max_frame_age_s!r} and {self.open_timeout_s!r}")
        object.__setattr__(self, "options", tuple((str(k), str(v)) for k, v in self.options))


@dataclasses.dataclass(frozen=True)
class CameraFrame:
    """One frame: ``image`` uint8 (H, W, 3) RGB; ``timestamp_s`` the ``time.monotonic()`` at which it was ready;
    ``pts_s`` the stream's presentation time (None if the stream has none); ``index`` counts frames from 0."""

    image: np.ndarray
    timestamp_s: float
    pts_s: float | None
    index: int


def source_kind(source: str) -> str:
    """``"v4l2"``, ``"url"`` or ``"file"``."""
    if source.startswith(V4L2_PREFIX) or source.isdigit():
        return "v4l2"
    if "://" in source:
        return "url"
    return "file"


class Camera:
    """A camera read by a background thread; see the module docstring. ``name`` appears in every error."""

    def __init__(self, config: CameraConfig | str, name: str | None = None):
        self.config = config if isinstance(config, CameraConfig) else CameraConfig(str(config))
        self.name = name or self.config.source
        self.kind = source_kind(self.config.source)
        self._lock = threading.Condition()
        self._latest: CameraFrame | None = None
        self._error: CameraError | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._container = None

    # ---- opening ----
    @property
    def source(self) -> str:
        """The FFmpeg input: ``/dev/videoN`` for a bare index, else the configured source."""
        source = self.config.source
        return f"{V4L2_PREFIX}{source}" if source.isdigit() else source

    def _describe(self) -> str:
        return f"camera {self.name!r} ({self.source})"

    def _open_container(self):
        config, source = self.config, self.source
        options = {}
        kwargs = {}
        if self.kind == "v4l2":
            kwargs["format"] = "v4l2"
            size = config.capture_size_hw or config.size_hw
            if size is not None:
                options["video_size"] = f"{size[1]}x{size[0]}"
            if config.fps is not None:
                options["framerate"] = f"{config.fps:g}"
            if config.input_format is not None:
                options["input_format"] = config.input_format
        elif self.kind == "url":
            if source.startswith("rtsp://"):
                options["rtsp_transport"] = "tcp"
            kwargs["timeout"] = (config.open_timeout_s, max(config.max_frame_age_s, 1.0))
        elif not Path(source).is_file():
            raise CameraError(f"{self._describe()}: no such video file (a camera source is /dev/videoN, a URL "
                              "or a video file)")
        options.update(dict(config.options))
        try:
            container = av.open(source, mode="r", options=options, **kwargs)
        except _AV_ERRORS as err:
            raise CameraError(f"{self._describe()}: cannot open ({err})") from err
        if not container.streams.video:
            container.close()
            raise CameraError(f"{self._describe()}: holds no video stream")
        return container

    def start(self) -> "Camera":
        """Open the source and start the reader; returns once the first frame is there (``open_timeout_s``)."""
        if self._thread is not None:
            return self
        self._container = self._open_container()
        self._thread = threading.Thread(target=self._read, name=f"camera-{self.name}", daemon=True)
        self._thread.start()
        try:
            self.wait_frame(timeout_s=self.config.open_timeout_s)
        except BaseException:
            self.close()
            raise
        return self

    # ---- the reader thread ----
    def _convert(self, frame) -> np.ndarray:
        size = self.config.size_hw
        if size is None:
            return frame.to_ndarray(format="rgb24")
        return frame.to_ndarray(format="rgb24", width=size[1], height=size[0])

    def _frames(self, container):
        """(frame, stream time in s or None) in decode order; a looped file's clock runs on across passes."""
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        offset_s = 0.0
        while not self._stop.is_set():
            first_s = last_s = step_s = None
            for frame in container.decode(stream):
                pts_s = None if frame.pts is None or frame.time_base is None else float(frame.pts * frame.time_base)
                if pts_s is not None:
                    if last_s is not None and pts_s > last_s:
                        step_s = pts_s - last_s
                    first_s = pts_s if first_s is None else first_s
                    last_s = pts_s
                    pts_s += offset_s
                yield frame, pts_s
                if self._stop.is_set():
                    return
            if self.kind != "file" or not self.config.loop or last_s is None:
                return
            container.seek(0)
            offset_s += last_s + (step_s or 0.0) - first_s  # the next pass starts one frame after this one

    def _read(self) -> None:
        container, config = self._container, self.config
        pace = self.kind == "file" and config.realtime
        rate = float(config.fps or container.streams.video[0].average_rate or 30)
        start_s = first_pts_s = None
        index = 0
        try:
            for frame, pts_s in self._frames(container):
                if pace:
                    if config.fps is None and pts_s is not None:
                        first_pts_s = pts_s if first_pts_s is None else first_pts_s
                        stream_s = pts_s - first_pts_s
                    else:
                        stream_s = index / rate
                    if start_s is None:
                        start_s = time.monotonic() - stream_s
                    delay = start_s + stream_s - time.monotonic()
                    if delay > 0 and self._stop.wait(delay):
                        return
                image = self._convert(frame)
                latest = CameraFrame(image=image, timestamp_s=time.monotonic(), pts_s=pts_s, index=index)
                with self._lock:
                    self._latest = latest
                    self._lock.notify_all()
                index += 1
            if not self._stop.is_set():
                self._fail(CameraError(f"{self._describe()}: the stream ended after {index} frames"))
        except _AV_ERRORS as err:
            self._fail(CameraError(f"{self._describe()}: reading failed after {index} frames ({err})"))
        except Exception as err:  # anything else still reaches the caller, named
            self._fail(CameraError(f"{self._describe()}: reader failed after {index} frames "
                                   f"({type(err).__name__}: {err})"))
        finally:
            try:
                container.close()
            except _AV_ERRORS:
                pass

    def _fail(self, error: CameraError) -> None:
        with self._lock:
            self._error = error
            self._lock.notify_all()

    # ---- reading ----
    def latest(self) -> CameraFrame:
        """The newest frame, at once; CameraError if the reader failed, the stream ended or the frame is stale."""
        with self._lock:
            frame, error = self._latest, self._error
        if self._thread is None:
            raise CameraError(f"{self._describe()}: not started (call start() or use it in a with block)")
        if error is not None:
            raise error
        if frame is None:
            raise CameraError(f"{self._describe()}: no frame yet")
        age = time.monotonic() - frame.timestamp_s
        if age > self.config.max_frame_age_s:
            raise CameraError(f"{self._describe()}: the newest frame is {age:.3f} s old (limit "
                              f"{self.config.max_frame_age_s} s); the camera stalled")
        return frame

    def wait_frame(self, after_index: int = -1, timeout_s: float | None = None) -> CameraFrame:
        """Block until a frame with ``index > after_index`` is there and return it (even if the reader has ended
        since); CameraError if the reader fails or ends first, or after ``timeout_s``."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._lock:
            while self._latest is None or self._latest.index <= after_index:
                if self._error is not None:
                    raise self._error
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    raise CameraError(f"{self._describe()}: no new frame within {timeout_s} s")
                self._lock.wait(remaining)
            return self._latest

    # ---- closing ----
    def close(self) -> None:
        """Stop the reader (it closes the container). Idempotent."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=5.0)
        elif self._container is not None:
            try:
                self._container.close()
            except _AV_ERRORS:
                pass
        self._container = None

    def __enter__(self) -> "Camera":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Camera({self.name!r}, {self.source!r}, size_hw={self.config.size_hw})"


def open_cameras(configs: dict[str, CameraConfig]) -> dict[str, Camera]:
    """Start one :class:`Camera` per name; if one fails, the ones already started are closed and it raises."""
    cameras: dict[str, Camera] = {}
    try:
        for name, config in configs.items():
            cameras[name] = Camera(config, name=name).start()
    except BaseException:
        for camera in cameras.values():
            camera.close()
        raise
    return cameras
