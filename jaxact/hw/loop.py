"""The real-time control loop: ``run_policy(robot, cameras, policy, hz=30, duration_s=...)``.

Each tick, on a fixed grid ``t0 + k / hz``: read the arm's joint positions, take each camera's newest frame
(never waiting for one), hand the observation to chunk inference when a chunk is due, execute one action the
policy's way (its queue, temporal ensembling or EMA: the exported execution functions of
:mod:`jaxact.hw.export`, which are ``jaxact.models.policy``'s own), send it to the arm, log the tick, sleep to the
next slot. Deadline accounting: a tick's latency is the time from its slot to the action sent; it misses its
deadline when that exceeds the period; a slot whose time passed entirely before the loop got to it is skipped
(its action is consumed from the queue unsent, so the actions stay on their ticks).

Chunk inference never blocks a tick (``RunConfig.inference="async"``, the default). A child process loads the
bundle and computes chunks at a lower CPU priority (:class:`ProcessChunkWorker`; an XLA computation in the
loop's own process shares its XLA CPU thread pool, and the loop's small execution step waits behind it); while it
does, the loop keeps
executing the previous chunk, as LeRobot's asynchronous inference (``async_inference/robot_client.py``) keeps
executing its action queue. A chunk computed from the observation of tick ``s`` holds at index ``i`` the action
for tick ``s + i``; taken at tick ``t`` it is executed from index ``t - s``: the actions whose time has passed
are skipped, as LeRobot drops the actions whose timestep is not after the latest executed one, and its last
action is held past its end. In queue mode the queue refills every ``n_action_steps`` ticks, or as soon as its
chunk runs out of actions (a chunk taken ``L`` ticks after its observation has ``T - L`` left) when a newer chunk
is there; a chunk is asked for ``lead`` ticks before it is needed, ``lead`` = the longest of the last inference
times in ticks plus ``RunConfig.lead_margin_ticks``, and one that arrives after the tick it was asked for
replaces the queue at once (a restart of the policy's queue, leaving its EMA alone). With temporal ensembling or
one action per chunk (a chunk every tick) the worker runs back to back and each tick adds the newest chunk,
aligned, to the ensemble. ``inference="sync"`` computes each chunk inside the tick that needs it: exactly the
policy's ``select_action`` (ticks that predict then take the inference time).

Safety comes from the arm: ``robot.send_action`` clamps and caps every goal, the arm switches torque off on a bus
fault, and the loop always leaves through ``robot.disconnect()`` (torque off), on a normal end, an error, a
camera failure, SIGINT or SIGTERM. The robot is anything with ``read_positions() -> (S,)``, ``send_action(a) ->
sent (A,)`` and ``disconnect()``, such as :class:`jaxact.hw.so101.SO101Follower`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from jaxact.features import IMAGE_PREFIX, OBS_STATE
from jaxact.files import atomic_write
from jaxact.hw.camera import Camera

__all__ = [
    "FixedRate",
    "LoopError",
    "ProcessChunkWorker",
    "ThreadChunkWorker",
    "Robot",
    "RunConfig",
    "RunResult",
    "TickLog",
    "align_chunk",
    "as_exported_policy",
    "run_policy",
    "safe_stop",
]

logger = logging.getLogger(__name__)


class LoopError(RuntimeError):
    """The loop could not start (a camera missing or of the wrong size) or chunk inference failed."""


class Robot(Protocol):
    """What the loop drives: an SO-101 follower or anything with the same three methods."""

    def read_positions(self) -> np.ndarray: ...

    def send_action(self, action) -> np.ndarray: ...

    def disconnect(self) -> None: ...


def safe_stop(*robots) -> None:
    """Leave through each arm's own stop (``disconnect()``: torque off); every arm is stopped even if one fails,
    and the first failure is raised after."""
    failure = None
    for robot in robots:
        if robot is None:
            continue
        try:
            robot.disconnect()
        except BaseException as err:  # still stop the others
            logger.error("safe stop of %s failed: %s", robot, err)
            failure = failure or err
    if failure is not None:
        raise failure


# ------------------------------------------------------------------------------------------ the clock
class FixedRate:
    """A fixed tick grid ``t0 + k * period`` on ``time.perf_counter()``.

    ``start()`` makes now tick 0; ``next()`` sleeps until the next tick's slot and returns ``(tick, slot_s,
    skipped)``; when the loop is so late that a whole slot has passed, those ticks are skipped (returned in
    ``skipped``) and the tick whose period holds now starts at once.
    """

    def __init__(self, hz: float):
        if not (isinstance(hz, (int, float)) and math.isfinite(hz) and hz > 0):
            raise ValueError(f"rate must be a positive number of Hz, got {hz!r}")
        self.hz = float(hz)
        self.period_s = 1.0 / self.hz
        self.t0 = 0.0
        self.tick = -1

    def start(self) -> tuple[int, float]:
        self.t0, self.tick = time.perf_counter(), 0
        return 0, self.t0

    def slot(self, tick: int) -> float:
        return self.t0 + tick * self.period_s

    def next(self) -> tuple[int, float, int]:
        now = time.perf_counter()
        tick = max(self.tick + 1, int((now - self.t0) / self.period_s))
        skipped = tick - (self.tick + 1)
        slot = self.slot(tick)
        if slot > now:
            time.sleep(slot - now)
        self.tick = tick
        return tick, slot, skipped


# -------------------------------------------------------------------------------------------- the log
class TickLog:
    """One row (a dict of JSON-able values) per tick, and the timing summary.

    Row fields every loop writes: ``tick``, ``slot_s`` (the tick's slot, seconds from tick 0), ``start_s``
    (when its work began), ``sent_s`` (when the action went out), ``latency_s`` (sent - slot), ``missed``
    (latency > period), ``skipped`` (slots skipped just before it), ``state``, ``action``, ``sent`` and
    ``camera_age_s`` / ``camera_index`` per camera; :func:`run_policy` adds the phase durations ``observe_s``,
    ``execute_s``, ``send_s`` and the chunk bookkeeping.
    """

    def __init__(self, hz: float):
        self.hz = float(hz)
        self.rows: list[dict[str, Any]] = []
        self.stop_reason = "running"

    def add(self, row: Mapping[str, Any]) -> None:
        self.rows.append(dict(row))

    def summary(self) -> dict[str, Any]:
        """Ticks, achieved rate, tick latency p50/p99/max (ms), missed deadlines, skipped ticks."""
        period = 1.0 / self.hz
        out: dict[str, Any] = {"hz": self.hz, "ticks": len(self.rows), "stop_reason": self.stop_reason}
        if not self.rows:
            return out
        latency = np.array([r["latency_s"] for r in self.rows]) * 1e3
        work = np.array([r["sent_s"] - r["start_s"] for r in self.rows]) * 1e3
        skipped = int(sum(r["skipped"] for r in self.rows))
        span = self.rows[-1]["slot_s"] - self.rows[0]["slot_s"]
        out.update(
            duration_s=round(self.rows[-1]["sent_s"] - self.rows[0]["slot_s"], 6),
            achieved_hz=round((len(self.rows) - 1) / span, 3) if span > 0 else None,
            latency_ms_p50=round(float(np.percentile(latency, 50)), 3),
            latency_ms_p99=round(float(np.percentile(latency, 99)), 3),
            latency_ms_max=round(float(latency.max()), 3),
            work_ms_p50=round(float(np.percentile(work, 50)), 3),
            work_ms_p99=round(float(np.percentile(work, 99)), 3),
            missed_deadlines=int(sum(r["missed"] for r in self.rows)) + skipped,
            **{f"{phase}_ms_p{q}": round(1e3 * float(np.percentile([r[f"{phase}_s"] for r in self.rows], q)), 3)
               for phase in ("observe", "execute", "send") if f"{phase}_s" in self.rows[0] for q in (50, 99)},
            skipped_ticks=skipped,
            period_ms=round(period * 1e3, 3),
        )
        return out

    def write(self, path: str | os.PathLike) -> Path:
        """The rows as JSON lines, then a last line ``{"summary": ...}``; written to a temporary name, renamed."""
        def write_lines(tmp: Path) -> None:
            with open(tmp, "w") as handle:
                for row in self.rows:
                    handle.write(json.dumps(row, default=_json_value) + "\n")
                handle.write(json.dumps({"summary": self.summary()}, default=_json_value) + "\n")

        return atomic_write(path, write_lines)


def _json_value(value):
    if isinstance(value, np.ndarray):
        return [round(float(v), 6) for v in value.ravel()]
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _vector(values) -> list[float]:
    return [round(float(v), 6) for v in np.asarray(values).ravel()]


# --------------------------------------------------------------------------------- policy and cameras
def as_exported_policy(policy, cameras: Mapping[str, Camera] | None = None):
    """An :class:`~jaxact.hw.export.ExportedPolicy` as is, or a ``Policy`` exported in memory (same programs);
    the sizes of cameras its config does not give are the cameras' (their newest frame's)."""
    from jaxact.hw.export import ExportedPolicy, exported_from_policy

    if isinstance(policy, ExportedPolicy):
        return policy
    fallback = {}
    if cameras is not None and hasattr(policy, "spec"):
        keyed = match_cameras(cameras, policy.spec.image_keys)
        fallback = {key: camera.latest().image.shape[:2] for key, camera in keyed.items()}
    return exported_from_policy(policy, fallback_image_sizes=fallback)


def match_cameras(cameras: Mapping[str, Camera], image_keys: Sequence[str]) -> dict[str, Camera]:
    """``{image_key: camera}`` for the keys a policy reads; cameras may be named ``top`` or
    ``observation.images.top``. A missing camera is a LoopError naming what is there."""
    by_key = {(name if name.startswith(IMAGE_PREFIX) else IMAGE_PREFIX + name): cam for name, cam in cameras.items()}
    missing = [key for key in image_keys if key not in by_key]
    if missing:
        raise LoopError(f"the policy reads cameras {[k.removeprefix(IMAGE_PREFIX) for k in missing]} that were not "
                        f"given; cameras: {sorted(cameras)}")
    return {key: by_key[key] for key in image_keys}


def read_frames(cameras: Mapping[str, Camera], now_s: float):
    """``({key: image}, {key: age_s}, {key: index})`` from each camera's newest frame (CameraError if stale)."""
    images, ages, indices = {}, {}, {}
    for key, camera in cameras.items():
        frame = camera.latest()
        images[key], ages[key], indices[key] = frame.image, now_s - frame.timestamp_s, frame.index
    return images, ages, indices


def check_camera_sizes(images: Mapping[str, np.ndarray], sizes: Mapping[str, tuple[int, int]],
                       cameras: Mapping[str, Camera]) -> None:
    for key, image in images.items():
        want = (*sizes[key], 3)
        if image.shape != want:
            raise LoopError(f"{cameras[key]!r} delivers {image.shape[1]}x{image.shape[0]} frames; the policy expects "
                            f"{key} at {want[1]}x{want[0]} (open the camera with size_hw={tuple(sizes[key])})")


def align_chunk(chunk: np.ndarray, offset: int) -> np.ndarray:
    """(1, T, A) -> (1, T, A): ``chunk[:, offset:]`` (the actions whose time has passed skipped), its last action
    repeated past its end."""
    if offset <= 0:
        return chunk
    horizon = chunk.shape[1]
    return chunk[:, np.minimum(np.arange(offset, offset + horizon), horizon - 1)]


# ------------------------------------------------------------------------------------- chunk inference
@dataclasses.dataclass(frozen=True)
class ChunkResult:
    chunk: np.ndarray  # (1, T, A)
    obs_tick: int  # the tick whose observation it was computed from
    for_tick: int  # the tick it was asked for (the queue's refill)
    inference_s: float


class ThreadChunkWorker:
    """Chunks computed by ``predict_chunk`` on a thread of this process, one request at a time.

    For chunk functions that do not run on this process's XLA devices (a remote policy server, a test double): an
    XLA computation here shares the loop's XLA CPU thread pool, and the loop's small execution step waits behind
    it. The default is :class:`ProcessChunkWorker`.
    """

    def __init__(self, predict_chunk: Callable[[Mapping[str, np.ndarray]], np.ndarray]):
        self._predict = predict_chunk
        self._cv = threading.Condition()
        self._request: tuple[dict, int, int] | None = None
        self._result: ChunkResult | None = None
        self._error: BaseException | None = None
        self._busy = False
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="chunk-inference", daemon=True)
        self._thread.start()

    @property
    def busy(self) -> bool:
        return self._busy

    def submit(self, obs: Mapping[str, np.ndarray], obs_tick: int, for_tick: int) -> bool:
        with self._cv:
            if self._busy or self._closed:
                return False
            self._busy = True
            self._request = ({k: np.array(v, copy=True) for k, v in obs.items()}, obs_tick, for_tick)
            self._cv.notify_all()
        return True

    def poll(self) -> ChunkResult | None:
        """The finished chunk, once; re-raises an inference failure (as LoopError)."""
        with self._cv:
            if self._error is not None:
                error, self._error = self._error, None
                raise LoopError(f"chunk inference failed: {type(error).__name__}: {error}") from error
            result, self._result = self._result, None
            return result

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._request is None and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                obs, obs_tick, for_tick = self._request
                self._request = None
            start = time.perf_counter()
            try:
                chunk = np.asarray(self._predict(obs), np.float32)
                result, error = ChunkResult(chunk, obs_tick, for_tick, time.perf_counter() - start), None
            except BaseException as err:  # reported to the loop at its next poll
                result, error = None, err
            with self._cv:
                self._result, self._error, self._busy = result, error, False

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()
        self._thread.join(timeout=30.0)  # a call in flight finishes first


def _inference_process(bundle_path: str, conn, inputs: dict, chunk_spec: tuple, nice: int,
                       xla_flags: str | None) -> None:
    """The child of :class:`ProcessChunkWorker`: load the bundle, then serve predict requests over ``conn``."""
    from multiprocessing import shared_memory

    try:
        if nice:
            os.nice(nice)
        if xla_flags:
            os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + xla_flags).strip()
        from jaxact.hw.export import load_policy

        policy = load_policy(bundle_path)
        blocks = {key: shared_memory.SharedMemory(name=name) for key, (name, _, _) in inputs.items()}
        views = {key: np.ndarray(shape, np.dtype(dtype), buffer=blocks[key].buf)
                 for key, (_, shape, dtype) in inputs.items()}
        chunk_block = shared_memory.SharedMemory(name=chunk_spec[0])
        chunk_view = np.ndarray(chunk_spec[1], np.float32, buffer=chunk_block.buf)
        conn.send(("ready", policy.warm_up()))
        while True:
            message = conn.recv()
            if message == "stop":
                break
            start = time.perf_counter()
            try:
                chunk_view[...] = policy.predict_chunk({key: view.copy() for key, view in views.items()})
                conn.send(("done", time.perf_counter() - start))
            except Exception as err:  # reported to the loop, which stops the arm
                conn.send(("error", f"{type(err).__name__}: {err}"))
        for block in (*blocks.values(), chunk_block):
            block.close()
    except (EOFError, KeyboardInterrupt, BrokenPipeError):
        return
    except BaseException as err:
        try:
            conn.send(("error", f"{type(err).__name__}: {err}"))
        except (OSError, BrokenPipeError):
            pass


class ProcessChunkWorker:
    """Chunks computed in a child process that loads the bundle from disk and runs at a lower CPU priority
    (``nice``), so that the control loop keeps its core and its XLA device to itself. Observations and chunks
    pass through shared memory; one request at a time."""

    def __init__(self, bundle_path: str | os.PathLike, obs_shapes: Mapping[str, tuple[tuple[int, ...], str]],
                 chunk_shape: tuple[int, ...], *, nice: int = 10, xla_flags: str | None = None,
                 start_timeout_s: float = 900.0):
        import multiprocessing
        from multiprocessing import shared_memory

        self._blocks = {}
        self._views = {}
        self._busy = False
        self._request: tuple[int, int, float] | None = None
        try:
            for key, (shape, dtype) in obs_shapes.items():
                size = int(np.prod(shape)) * np.dtype(dtype).itemsize
                self._blocks[key] = shared_memory.SharedMemory(create=True, size=max(size, 1))
                self._views[key] = np.ndarray(shape, np.dtype(dtype), buffer=self._blocks[key].buf)
            self._chunk_block = shared_memory.SharedMemory(create=True, size=int(np.prod(chunk_shape)) * 4)
            self._chunk = np.ndarray(chunk_shape, np.float32, buffer=self._chunk_block.buf)
            inputs = {key: (self._blocks[key].name, tuple(shape), str(np.dtype(dtype)))
                      for key, (shape, dtype) in obs_shapes.items()}
            context = multiprocessing.get_context("spawn")
            self._conn, child = context.Pipe()
            self._process = context.Process(
                target=_inference_process, name="chunk-inference", daemon=True,
                args=(str(bundle_path), child, inputs, (self._chunk_block.name, tuple(chunk_shape)), nice,
                      xla_flags))
            self._process.start()
            child.close()
            if not self._conn.poll(start_timeout_s):
                raise LoopError(f"the inference process did not load {bundle_path} within {start_timeout_s} s")
            status, value = self._receive()
            if status != "ready":
                raise LoopError(f"the inference process could not load {bundle_path}: {value}")
            self.warm_up_s = float(value)
        except BaseException:
            self.close()
            raise

    @property
    def busy(self) -> bool:
        return self._busy

    def _receive(self):
        try:
            return self._conn.recv()
        except (EOFError, OSError):
            code = self._process.exitcode if hasattr(self, "_process") else None
            raise LoopError(f"the inference process died (exit code {code})") from None

    def submit(self, obs: Mapping[str, np.ndarray], obs_tick: int, for_tick: int) -> bool:
        if self._busy:
            return False
        for key, view in self._views.items():
            np.copyto(view, obs[key], casting="same_kind")
        try:
            self._conn.send("predict")
        except OSError:  # BrokenPipeError: the child is gone
            self._process.join(timeout=1.0)
            raise LoopError(f"the inference process died (exit code {self._process.exitcode})") from None
        self._busy, self._request = True, (obs_tick, for_tick, time.perf_counter())
        return True

    def poll(self) -> ChunkResult | None:
        """The finished chunk, once; LoopError if inference failed or the process died."""
        if not self._busy:
            return None
        if not self._conn.poll():
            if not self._process.is_alive():
                raise LoopError(f"the inference process died (exit code {self._process.exitcode})")
            return None
        status, value = self._receive()
        self._busy = False
        if status != "done":
            raise LoopError(f"chunk inference failed: {value}")
        obs_tick, for_tick, _ = self._request
        return ChunkResult(self._chunk.copy(), obs_tick, for_tick, float(value))

    def close(self) -> None:
        """Stop the child (at once if it is computing) and free the shared memory. Idempotent."""
        process = getattr(self, "_process", None)
        if process is not None and process.is_alive():
            try:
                self._conn.send("stop")
            except (OSError, BrokenPipeError):
                pass
            process.join(timeout=0.5 if not self._busy else 0.0)
            if process.is_alive():
                process.terminate()
                process.join(timeout=5.0)
        for block in [*self._blocks.values(), getattr(self, "_chunk_block", None)]:
            if block is not None:
                block.close()
                try:
                    block.unlink()
                except FileNotFoundError:
                    pass
        self._blocks = {}
        self._chunk_block = None


def wait_for_chunk(worker, timeout_s: float) -> ChunkResult:
    """Block (before the clock starts) until the worker's chunk is there."""
    deadline = time.monotonic() + timeout_s
    while True:
        result = worker.poll()
        if result is not None:
            return result
        if time.monotonic() > deadline:
            raise LoopError(f"no chunk within {timeout_s} s")
        time.sleep(0.001)


# ----------------------------------------------------------------------------------------- the loop
@dataclasses.dataclass(frozen=True)
class RunConfig:
    """How :func:`run_policy` schedules inference.

    inference: ``"async"`` (chunks computed in the background; ticks never wait for one) or ``"sync"`` (inside
        the tick that needs the chunk: the policy's ``select_action`` exactly).
    worker: async only: ``"process"`` (a child process loads the bundle and runs at ``worker_nice``; needs a
        bundle on disk, a ``Policy`` is exported to a temporary folder first) or ``"thread"`` (see
        :class:`ThreadChunkWorker`).
    worker_nice: the inference process's nice increment (a lower CPU priority than the loop's).
    worker_xla_flags: extra ``XLA_FLAGS`` for the inference process.
    lead_margin_ticks: ask for a chunk this many ticks earlier than the inference time alone says.
    latency_window: how many of the last inference times the lead is taken from (their maximum).
    """

    inference: str = "async"
    worker: str = "process"
    worker_nice: int = 10
    worker_xla_flags: str | None = None
    lead_margin_ticks: int = 1
    latency_window: int = 8

    def __post_init__(self):
        if self.inference not in ("async", "sync"):
            raise ValueError(f"RunConfig.inference must be 'async' or 'sync', got {self.inference!r}")
        if self.worker not in ("process", "thread"):
            raise ValueError(f"RunConfig.worker must be 'process' or 'thread', got {self.worker!r}")
        if self.lead_margin_ticks < 0 or self.latency_window < 1:
            raise ValueError(f"RunConfig: lead_margin_ticks >= 0 and latency_window >= 1, got "
                             f"{self.lead_margin_ticks}, {self.latency_window}")


@dataclasses.dataclass
class RunResult:
    """``summary`` (timing and chunk statistics), ``rows`` (the per-tick log), ``log_path`` (if written)."""

    summary: dict[str, Any]
    rows: list[dict[str, Any]]
    log_path: Path | None = None


class _Schedule:
    """When the policy's execution reads a chunk (every ``refills_every`` steps) and where it came from."""

    def __init__(self, refills_every: int, restarts: bool, chunk_size: int):
        self.refills_every = refills_every
        self.chunk_size = chunk_size
        self.restarts = restarts  # queue mode with n_action_steps > 1: a late chunk restarts the queue
        self.since_refill = refills_every  # empty: the first step reads a chunk
        self.source: tuple[int, int] = (0, 0)  # (obs tick, offset at the refill) of the executing actions

    def refills_now(self) -> bool:
        """Whether the next step reads a chunk."""
        return self.since_refill >= self.refills_every

    def steps_to_refill(self) -> int:
        """Steps from the next one to the one that reads a chunk (0: the next)."""
        return max(0, self.refills_every - self.since_refill)

    def steps_to_exhaustion(self) -> int:
        """Steps from the next one to the first that would run past its chunk's last action (0: the next)."""
        return max(0, self.chunk_size - (self.source[1] + self.since_refill))

    def step(self, obs_tick: int, offset: int, restart: bool) -> tuple[int, bool]:
        """Account one execution step: (the executed action's index in its chunk, whether it read a chunk)."""
        refilled = restart or self.refills_now()
        if refilled:
            self.source, self.since_refill = (obs_tick, offset), 0
        index = self.source[1] + self.since_refill
        self.since_refill += 1
        return index, refilled


def _start_worker(runtime, config: RunConfig, bundle_dir: Path | None):
    """The async worker for ``runtime``; (worker, its warm-up chunk seconds or None)."""
    if config.worker == "thread":
        return ThreadChunkWorker(runtime.predict_chunk), runtime.warm_up()
    path = runtime.path or bundle_dir
    if path is None:
        raise LoopError("RunConfig(worker='process') needs the policy as a bundle on disk (load_policy(path)) or "
                        "a Policy to export; this ExportedPolicy has no path (use worker='thread')")
    shapes = {OBS_STATE: ((1, runtime.state_dim), "float32")}
    shapes.update({key: ((1, *runtime.image_sizes[key], 3), "uint8") for key in runtime.image_keys})
    runtime.warm_up(chunk=False)
    worker = ProcessChunkWorker(path, shapes, (1, runtime.chunk_size, runtime.action_dim), nice=config.worker_nice,
                                xla_flags=config.worker_xla_flags)
    return worker, worker.warm_up_s


def run_policy(robot: Robot, cameras: Mapping[str, Camera], policy, hz: float | None = None,
               duration_s: float = 10.0, *, config: RunConfig = RunConfig(),
               log_path: str | os.PathLike | None = None,
               should_stop: Callable[[], bool] | None = None) -> RunResult:
    """Run ``policy`` on ``robot`` at ``hz`` (default the policy's control rate) for ``duration_s`` seconds.

    ``policy``: an :class:`~jaxact.hw.export.ExportedPolicy` (``load_policy``) or a ``Policy`` (exported first,
    to a temporary bundle). ``cameras``: started :class:`~jaxact.hw.camera.Camera` objects by name (``top`` or
    ``observation.images.top``), opened at the policy's image sizes. ``log_path``: the per-tick log as JSON lines
    (also written when the loop stops on an error). ``should_stop``: asked every tick; True ends the run.
    Always ends with ``robot.disconnect()`` (torque off) before anything else; errors are re-raised after it,
    with notes. Returns a :class:`RunResult`.
    """
    import tempfile

    if not (isinstance(duration_s, (int, float)) and duration_s > 0):
        raise ValueError(f"duration_s must be a positive number of seconds, got {duration_s!r}")
    log: TickLog | None = None
    worker = None
    with tempfile.TemporaryDirectory(prefix="jaxact_run_") as tmp:
        try:
            runtime, bundle_dir = _runtime(policy, cameras, config, Path(tmp))
            hz = float(runtime.control_hz if hz is None else hz)
            if not math.isclose(hz, runtime.control_hz):
                logger.warning("running at %.3g Hz a policy trained at %.3g Hz: its actions are spaced for %.3g Hz",
                               hz, runtime.control_hz, runtime.control_hz)
            clock, log = FixedRate(hz), TickLog(hz)
            keyed = match_cameras(cameras, runtime.image_keys)
            num_ticks = max(1, int(round(duration_s * hz)))
            warm_up_s = None
            if config.inference == "async":
                worker, warm_up_s = _start_worker(runtime, config, bundle_dir)
            else:
                warm_up_s = runtime.warm_up()
            chunk_stats = _run_ticks(robot, keyed, runtime, worker, warm_up_s, clock, log, num_ticks, config,
                                     should_stop)
            if log.stop_reason == "running":
                log.stop_reason = "duration"
        except BaseException as error:
            if log is not None:
                log.stop_reason = f"{type(error).__name__}: {error}"
            try:
                safe_stop(robot)
                note = "run_policy: stopped through the arm's safe stop (torque off)"
            except BaseException as stop_error:
                note = f"run_policy: the arm's safe stop failed too: {stop_error}"
            if worker is not None:
                worker.close()
            if hasattr(error, "add_note"):
                error.add_note(note)
            if log is not None and log_path is not None:
                written = log.write(log_path)
                if hasattr(error, "add_note"):
                    error.add_note(f"run_policy: the tick log is in {written}")
            raise
        try:
            safe_stop(robot)
        finally:
            if worker is not None:
                worker.close()
    summary = {**log.summary(), **chunk_stats}
    written = log.write(log_path) if log_path is not None else None
    return RunResult(summary=summary, rows=log.rows, log_path=written)


def _runtime(policy, cameras, config: RunConfig, tmp: Path):
    """(ExportedPolicy, bundle folder for the process worker or None)."""
    from jaxact.hw.export import ExportedPolicy, export_policy, load_policy

    if isinstance(policy, ExportedPolicy):
        return policy, None
    if config.inference == "async" and config.worker == "process":
        fallback = {}
        if hasattr(policy, "spec"):
            keyed = match_cameras(cameras, policy.spec.image_keys)
            fallback = {key: camera.latest().image.shape[:2] for key, camera in keyed.items()}
        from jaxact.hw.export import policy_parts

        sizes = policy_parts(policy, fallback_image_sizes=fallback).image_sizes
        bundle = export_policy(policy, tmp / "bundle", image_sizes=sizes)
        return load_policy(bundle), bundle
    return as_exported_policy(policy, cameras), None


def _run_ticks(robot, cameras, runtime, worker, warm_up_s, clock: FixedRate, log: TickLog, num_ticks: int,
               config: RunConfig, should_stop) -> dict[str, Any]:
    """The tick loop of :func:`run_policy` (the caller owns the safe stop and the worker)."""
    refills_every = runtime.refills_every
    ensembling = runtime.execution.get("temporal_ensemble_coeff") is not None
    schedule = _Schedule(refills_every, restarts=not ensembling and refills_every > 1,
                         chunk_size=runtime.chunk_size)
    latencies: deque[float] = deque(maxlen=config.latency_window)
    if warm_up_s is not None:
        latencies.append(warm_up_s)
    sync = worker is None
    period = clock.period_s

    def observe():
        state = np.asarray(robot.read_positions(), np.float32).reshape(1, -1)
        images, ages, indices = read_frames(cameras, time.monotonic())
        return {OBS_STATE: state, **{k: v[None] for k, v in images.items()}}, ages, indices

    def predict(obs):
        start = time.perf_counter()
        chunk = runtime.predict_chunk(obs)
        return chunk, time.perf_counter() - start

    # Before the clock starts: check the cameras; async: the first chunk from the first observation, which is then
    # tick 0's (the clock starts when that chunk is there).
    first = obs, _, _ = observe()
    check_camera_sizes({k: v[0] for k, v in obs.items() if k != OBS_STATE}, runtime.image_sizes, cameras)
    chunk, chunk_tick = None, 0
    inference_ms: list[float] = []
    if not sync:
        worker.submit(obs, 0, 0)
        result = wait_for_chunk(worker, timeout_s=600.0)
        chunk = result.chunk
        latencies.append(result.inference_s)
        inference_ms.append(result.inference_s * 1e3)
    exec_state = runtime.initial_state()
    pending = False
    stats = {"chunks": len(inference_ms), "late_chunks": 0, "early_refills": 0, "held_ticks": 0}

    def execute(tick, restart):
        nonlocal exec_state
        offset = tick - chunk_tick
        index, refilled = schedule.step(chunk_tick, offset, restart)
        action, exec_state = runtime.execute(exec_state, align_chunk(chunk, offset), restart)
        return np.asarray(action)[0], index, refilled

    tick, slot = clock.start()
    skipped = 0
    while True:
        started = time.perf_counter()
        restart, requested, inference_s = False, False, None
        for passed_tick in range(tick - skipped, tick):  # slots whose time passed: consume, do not send
            execute(passed_tick, False)
        if tick == 0 and not sync:  # the observation the first chunk was computed from is tick 0's
            obs, ages, indices = first
        else:
            obs, ages, indices = observe()
        observed = time.perf_counter()
        if sync:
            if schedule.refills_now():
                (chunk, inference_s), chunk_tick = predict(obs), tick
        else:
            result = worker.poll()
            if result is not None:
                chunk, chunk_tick, inference_s = result.chunk, result.obs_tick, result.inference_s
                latencies.append(inference_s)
                pending = False
                if schedule.restarts and tick > result.for_tick:
                    restart = True
                    stats["late_chunks"] += 1
            if (schedule.restarts and not restart and not schedule.refills_now()
                    and schedule.steps_to_exhaustion() == 0 and chunk_tick > schedule.source[0]):
                restart = True  # the queue's chunk ran out of actions (it came late): go on with the newer one
                stats["early_refills"] += 1
        action, index, refilled = execute(tick, restart)
        executed = time.perf_counter()
        sent = robot.send_action(action)
        sent_at = time.perf_counter()
        if not sync and not pending and tick > 0:
            # The chunk asked for now is read at the refill `due` ticks ahead: ask when inference needs that long.
            due = min(schedule.steps_to_refill(), schedule.steps_to_exhaustion() if schedule.restarts else
                      schedule.steps_to_refill()) + 1
            lead = math.ceil(max(latencies) / period) + config.lead_margin_ticks
            if due <= lead:
                pending = requested = worker.submit(obs, tick, tick + due)
        held = index >= runtime.chunk_size
        stats["held_ticks"] += int(held)
        if inference_s is not None:
            stats["chunks"] += 1
            inference_ms.append(inference_s * 1e3)
        log.add({
            "tick": tick, "slot_s": slot - clock.t0, "start_s": started - clock.t0, "sent_s": sent_at - clock.t0,
            "latency_s": sent_at - slot, "missed": sent_at - slot > period, "skipped": skipped,
            "observe_s": observed - started, "execute_s": executed - observed, "send_s": sent_at - executed,
            "state": _vector(obs[OBS_STATE]), "action": _vector(action), "sent": _vector(sent),
            "camera_age_s": {k.removeprefix(IMAGE_PREFIX): round(v, 6) for k, v in ages.items()},
            "camera_index": {k.removeprefix(IMAGE_PREFIX): v for k, v in indices.items()},
            "chunk_tick": schedule.source[0], "chunk_index": index, "newest_chunk_tick": chunk_tick,
            "refilled": refilled, "held": held, "restart": restart, "requested": requested, "inference_s": inference_s,
        })
        if tick + 1 >= num_ticks:
            break
        if should_stop is not None and should_stop():
            log.stop_reason = "stopped"
            break
        tick, slot, skipped = clock.next()
        if tick >= num_ticks:
            break
    inference = np.array(inference_ms) if inference_ms else np.zeros(1)
    return {**stats, "inference_ms_p50": round(float(np.percentile(inference, 50)), 3),
            "inference_ms_max": round(float(inference.max()), 3), "execution": dict(runtime.execution),
            "inference": config.inference, "worker": None if sync else config.worker}
