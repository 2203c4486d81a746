"""Teleoperation, recording and replay on the SO-101: ``teleop``, ``record``, ``replay``.

``record(leader, follower, cameras, root, RecordConfig(...))`` drives the follower from the leader at ``fps``
and writes LeRobotDataset v3.0 episodes through :class:`jaxact.data.DatasetWriter`, laid out as LeRobot's
``lerobot-record`` does: each frame holds the follower's ``observation.state`` and the cameras read *before* the
tick's action, and ``action`` = the leader's positions (what the teleoperator commanded; the follower's
``send_action`` may clamp it). Each episode (``episode_time_s``) is followed by an unrecorded reset phase
(``reset_time_s``, not after the last one), then saved. :class:`RecordEvents` ends an episode early, re-records
it (its frames are discarded, the reset phase runs, the same episode is recorded again) or stops the recording
(the episode in progress is saved). ``RecordConfig(resume=True)`` adds episodes to an existing dataset
(``DatasetWriter.resume``), never touching the saved ones.

Any failure (a bus fault, a camera that stalls, SIGINT) ends in the arms' safe stop (``disconnect()``: torque
off) and keeps the recording: saved episodes are never rewritten, and the episode in progress is saved with the
frames recorded so far (``keep_partial_episode``, default True; its index and length are in the error's notes).

``replay(follower, root, episode_index)`` sends a recorded episode's actions back at the dataset's rate, reading
the follower's positions each tick, and reports how far the replayed states are from the recorded ones (the
study's check of its data). ``teleop(leader, follower, fps)`` is the loop without a dataset.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import queue
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from jaxact.features import ACTION, IMAGE_PREFIX, OBS_STATE
from jaxact.hw.camera import Camera
from jaxact.hw.loop import FixedRate, TickLog, read_frames, safe_stop

__all__ = ["RecordConfig", "RecordEvents", "RecordResult", "ReplayResult", "record", "replay", "teleop",
           "timed_loop"]

logger = logging.getLogger(__name__)

ROBOT_TYPE = "so101_follower"


# ----------------------------------------------------------------------------------------- the tick loop
def timed_loop(hz: float, duration_s: float | None, tick_fn: Callable[[int], dict[str, Any]], log: TickLog,
               should_stop: Callable[[], bool] | None = None) -> None:
    """Call ``tick_fn(tick)`` on a fixed grid at ``hz`` for ``duration_s`` seconds (None: until ``should_stop``).

    ``tick_fn`` does the tick's work and returns its row; the loop adds the timing fields of
    :class:`~jaxact.hw.loop.TickLog` (``sent_s`` is when ``tick_fn`` returned). Slots whose time passed entirely
    are skipped (counted in the next row's ``skipped``). ``should_stop()`` is asked after every tick.
    """
    clock = FixedRate(hz)
    num_ticks = None if duration_s is None else max(1, int(round(duration_s * hz)))
    tick, slot = clock.start()
    skipped = 0
    while True:
        started = time.perf_counter()
        row = tick_fn(tick)
        done = time.perf_counter()
        log.add({"tick": tick, "slot_s": slot - clock.t0, "start_s": started - clock.t0, "sent_s": done - clock.t0,
                 "latency_s": done - slot, "missed": done - slot > clock.period_s, "skipped": skipped, **row})
        if should_stop is not None and should_stop():
            log.stop_reason = "stopped"
            return
        if num_ticks is not None and tick + 1 >= num_ticks:
            log.stop_reason = "duration"
            return
        tick, slot, skipped = clock.next()
        if num_ticks is not None and tick >= num_ticks:
            log.stop_reason = "duration"
            return


def _vector(values) -> list[float]:
    return [round(float(v), 6) for v in np.asarray(values).ravel()]


def _teleop_step(leader, follower) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(follower state before the action, leader action, goal sent)."""
    state = np.asarray(follower.read_positions(), np.float32)
    action = np.asarray(leader.read_positions(), np.float32)
    sent = np.asarray(follower.send_action(action), np.float32)
    return state, action, sent


def teleop(leader, follower, fps: float = 30.0, duration_s: float | None = None, *,
           should_stop: Callable[[], bool] | None = None) -> dict[str, Any]:
    """The follower follows the leader at ``fps`` for ``duration_s`` (None: until ``should_stop`` or Ctrl-C).
    Leaves through both arms' safe stop; returns the timing summary."""
    log = TickLog(fps)
    try:
        def tick(_):
            state, action, sent = _teleop_step(leader, follower)
            return {"state": _vector(state), "action": _vector(action), "sent": _vector(sent)}

        timed_loop(fps, duration_s, tick, log, should_stop)
    except BaseException as error:
        _stop_and_note(error, leader, follower, "teleop")
        raise
    safe_stop(follower, leader)
    return log.summary()


def _stop_and_note(error: BaseException, leader, follower, what: str) -> None:
    try:
        safe_stop(follower, leader)
        note = f"{what}: stopped through the arms' safe stop (torque off)"
    except BaseException as stop_error:
        note = f"{what}: the arms' safe stop failed too: {stop_error}"
    if hasattr(error, "add_note"):
        error.add_note(note)


# ------------------------------------------------------------------------------------------- recording
@dataclasses.dataclass(frozen=True)
class RecordConfig:
    """A recording session (LeRobot's ``lerobot-record`` options, same defaults where it has them).

    task: the task string stored with every frame (required). fps: frames per second (Hz) of the loop and the
    dataset. episodes: episodes to record (added to the saved ones when resuming). episode_time_s /
    reset_time_s: seconds per episode / unrecorded reset phase between episodes. video_codec: ``"libsvtav1"``
    (LeRobot's) or ``"h264"``. resume: add to the dataset at ``root`` (``DatasetWriter.resume``).
    keep_partial_episode: on a failure, save the episode in progress with the frames recorded so far.
    """

    task: str
    fps: int = 30
    episodes: int = 50
    episode_time_s: float = 60.0
    reset_time_s: float = 60.0
    video_codec: str = "libsvtav1"
    resume: bool = False
    keep_partial_episode: bool = True
    robot_type: str = ROBOT_TYPE

    def __post_init__(self):
        if not isinstance(self.task, str) or not self.task.strip():
            raise ValueError(f"RecordConfig.task must be a non-empty string, got {self.task!r}")
        if isinstance(self.fps, bool) or not isinstance(self.fps, int) or self.fps < 1:
            raise ValueError(f"RecordConfig.fps must be an int >= 1 (LeRobot stores an int), got {self.fps!r}")
        if not isinstance(self.episodes, int) or self.episodes < 1:
            raise ValueError(f"RecordConfig.episodes must be an int >= 1, got {self.episodes!r}")
        if not self.episode_time_s > 0 or not self.reset_time_s >= 0:
            raise ValueError(f"RecordConfig: episode_time_s > 0 and reset_time_s >= 0 seconds, got "
                             f"{self.episode_time_s!r}, {self.reset_time_s!r}")


class RecordEvents:
    """What the operator asks for during a recording (set from a keyboard thread, a UI or a test).

    ``end_episode``: end the episode (or the reset phase) now. ``rerecord_episode``: discard the episode and
    record it again after a reset phase. ``stop_recording``: save the episode in progress and stop.
    """

    def __init__(self):
        self.end_episode = threading.Event()
        self.rerecord_episode = threading.Event()
        self.stop_recording = threading.Event()

    def phase_over(self) -> bool:
        return self.end_episode.is_set() or self.rerecord_episode.is_set() or self.stop_recording.is_set()


@dataclasses.dataclass
class RecordResult:
    """``episode_indices`` saved in this session, the dataset ``root``, ``discarded`` (re-recorded episodes),
    ``episode_summaries`` (each recorded episode's timing summary)."""

    root: Path
    episode_indices: list[int]
    discarded: int
    episode_summaries: list[dict[str, Any]]


class _FrameSink:
    """Hands frames to ``writer.add_frame`` on a thread of its own, so that disk writes do not delay a tick."""

    def __init__(self, writer, task: str):
        self._writer, self._task = writer, task
        self._queue: queue.Queue = queue.Queue(maxsize=256)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="record-frames", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            frame = self._queue.get()
            try:
                if frame is None:
                    return
                if self._error is None:
                    self._writer.add_frame(frame, task=self._task)
            except BaseException as err:  # raised in the loop at the next put / flush
                self._error = err
            finally:
                self._queue.task_done()

    def _raise(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def put(self, frame: dict[str, Any]) -> None:
        self._raise()
        self._queue.put(frame)

    def flush(self) -> None:
        """Wait until every frame put so far is in the writer (re-raises a writer error)."""
        self._queue.join()
        self._raise()

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=10.0)


def _camera_shapes(cameras: Mapping[str, Camera]) -> dict[str, tuple[int, int]]:
    shapes = {}
    for name, camera in cameras.items():
        key = name if name.startswith(IMAGE_PREFIX) else IMAGE_PREFIX + name
        shapes[key] = tuple(camera.latest().image.shape[:2])
    return shapes


def _open_writer(root: Path, config: RecordConfig, cameras: Mapping[str, Camera], motor_names):
    from jaxact.data import DatasetError, DatasetWriter, so101_features

    shapes = _camera_shapes(cameras)
    features = so101_features(shapes, motor_names=motor_names)
    if not config.resume:
        return DatasetWriter.create(root, fps=config.fps, features=features, robot_type=config.robot_type,
                                    video_codec=config.video_codec)
    writer = DatasetWriter.resume(root)
    if writer.fps != config.fps:
        raise DatasetError(f"cannot resume {root} at {config.fps} fps: the dataset is recorded at {writer.fps} fps")
    for key, spec in features.items():
        found = writer.features.get(key)
        if found is None or list(found["shape"]) != list(spec["shape"]) or found["dtype"] != spec["dtype"]:
            raise DatasetError(f"cannot resume {root}: feature {key!r} is {found and (found['dtype'], found['shape'])}"
                               f" in the dataset, the session records {(spec['dtype'], spec['shape'])}")
    extra = sorted(k for k in writer.features if k not in features and k not in
                   ("timestamp", "frame_index", "episode_index", "index", "task_index"))
    if extra:
        raise DatasetError(f"cannot resume {root}: the dataset also has features {extra} this session does not record")
    return writer


def record(leader, follower, cameras: Mapping[str, Camera], root: str | os.PathLike, config: RecordConfig, *,
           events: RecordEvents | None = None, on_phase: Callable[[str, int], None] | None = None,
           motor_names=None) -> RecordResult:
    """Record ``config.episodes`` teleoperated episodes into the LeRobotDataset v3.0 at ``root``.

    ``leader`` / ``follower``: connected arms (:class:`~jaxact.hw.so101.SO101Leader` / ``SO101Follower``).
    ``cameras``: started cameras by name (``top`` or ``observation.images.top``), at the size to record.
    ``events``: see :class:`RecordEvents`. ``on_phase(phase, episode_index)`` is called as each phase starts
    (``"record"``, ``"reset"``, ``"saving"``, ``"saved"``, ``"discarded"``), e.g. to tell the operator.
    ``motor_names``: the state/action names (default the SO-101's ``shoulder_pan.pos`` ...).
    Leaves through both arms' safe stop; see the module docstring for failures.
    """
    from jaxact.features import SO101_MOTOR_FEATURE_NAMES

    events = events or RecordEvents()
    root = Path(root)
    notify = on_phase or (lambda phase, index: logger.info("%s episode %d", phase, index))
    writer = sink = None
    saved: list[int] = []
    summaries: list[dict[str, Any]] = []
    discarded = 0
    episode_complete = False
    keyed = {(n if n.startswith(IMAGE_PREFIX) else IMAGE_PREFIX + n): c for n, c in cameras.items()}
    try:
        writer = _open_writer(root, config, cameras, motor_names or SO101_MOTOR_FEATURE_NAMES)
        shapes = _camera_shapes(cameras)
        while len(saved) < config.episodes and not events.stop_recording.is_set():
            episode_index = writer.num_episodes
            sink = _FrameSink(writer, config.task)
            episode_complete = False
            log = TickLog(config.fps)

            def record_tick(_tick, sink=sink):
                state = np.asarray(follower.read_positions(), np.float32)
                images, ages, indices = read_frames(keyed, time.monotonic())
                action = np.asarray(leader.read_positions(), np.float32)
                sent = follower.send_action(action)
                for key, image in images.items():
                    if image.shape[:2] != shapes[key]:
                        raise ValueError(f"{keyed[key]!r} changed its frame size to {image.shape[:2]} mid-recording "
                                         f"(recording {shapes[key]})")
                sink.put({OBS_STATE: state, ACTION: action, **images})
                return {"state": _vector(state), "action": _vector(action), "sent": _vector(sent),
                        "camera_age_s": {k.removeprefix(IMAGE_PREFIX): round(v, 6) for k, v in ages.items()},
                        "camera_index": {k.removeprefix(IMAGE_PREFIX): v for k, v in indices.items()}}

            notify("record", episode_index)
            timed_loop(config.fps, config.episode_time_s, record_tick, log, events.phase_over)
            events.end_episode.clear()
            sink.flush()
            episode_complete = True
            summaries.append({"episode_index": episode_index, **log.summary()})
            last = len(saved) + 1 >= config.episodes
            if not events.stop_recording.is_set() and (not last or events.rerecord_episode.is_set()):
                notify("reset", episode_index)
                teleop_log = TickLog(config.fps)

                def reset_tick(_tick):
                    state, action, sent = _teleop_step(leader, follower)
                    return {"state": _vector(state), "action": _vector(action), "sent": _vector(sent)}

                if config.reset_time_s > 0:
                    timed_loop(config.fps, config.reset_time_s, reset_tick, teleop_log, events.phase_over)
                events.end_episode.clear()
            if events.rerecord_episode.is_set():
                events.rerecord_episode.clear()
                writer.discard_episode()
                discarded += 1
                episode_complete = False
                notify("discarded", episode_index)
                sink.close()
                sink = None
                continue
            notify("saving", episode_index)
            saved.append(writer.save_episode())
            episode_complete = False
            notify("saved", episode_index)
            sink.close()
            sink = None
        writer.finalize()
    except BaseException as error:
        _stop_and_note(error, leader, follower, "record")
        if writer is not None:
            _keep_recording(error, writer, sink, episode_complete, config.keep_partial_episode, saved)
        raise
    safe_stop(follower, leader)
    return RecordResult(root=root, episode_indices=saved, discarded=discarded, episode_summaries=summaries)


def _keep_recording(error: BaseException, writer, sink, episode_complete: bool, keep_partial: bool,
                    saved: list[int]) -> None:
    """After a failure: save the episode in progress (complete, or partial when asked), close the writer."""
    note = None
    try:
        if sink is not None:
            try:
                sink.flush()
            except BaseException as sink_error:  # the frames that reached the writer are still there
                logger.error("record: frames after the failure were not written: %s", sink_error)
            sink.close()
        frames = writer.episode_num_frames
        if frames and (episode_complete or keep_partial):
            index = writer.save_episode()
            saved.append(index)
            kind = "complete" if episode_complete else "partial"
            note = f"record: the episode in progress was saved as episode {index} ({frames} frames, {kind})"
        elif frames:
            writer.discard_episode()
            note = f"record: the episode in progress ({frames} frames) was discarded (keep_partial_episode=False)"
        writer.finalize()
    except BaseException as save_error:
        note = f"record: saving the episode in progress failed ({save_error}); saved episodes are untouched"
        try:
            writer.discard_episode()
            writer.finalize()
        except BaseException:
            pass
    if hasattr(error, "add_note"):
        error.add_note(note or "record: no frames were in progress; saved episodes are untouched")
        error.add_note(f"record: the dataset {writer.root} holds {writer.num_episodes} episodes "
                       f"({', '.join(map(str, saved)) or 'none'} from this session)")


# ---------------------------------------------------------------------------------------------- replay
@dataclasses.dataclass
class ReplayResult:
    """``summary`` (timing, plus ``state_error_mean`` / ``state_error_max``: |replayed - recorded| state per
    joint, LeRobot units), ``rows`` (the per-tick log)."""

    summary: dict[str, Any]
    rows: list[dict[str, Any]]


def replay(follower, root: str | os.PathLike, episode_index: int, *, fps: float | None = None,
           should_stop: Callable[[], bool] | None = None) -> ReplayResult:
    """Send episode ``episode_index``'s recorded actions to ``follower`` at the dataset's rate (or ``fps``).

    Each tick reads the follower's positions, then sends the recorded action; the summary compares the replayed
    states with the recorded ``observation.state``. Leaves through the follower's safe stop.
    """
    from jaxact.data import open_dataset

    try:
        dataset = open_dataset(root)
        if episode_index not in set(int(i) for i in dataset.episode_indices):
            raise ValueError(f"{dataset.root} has no episode {episode_index}; it holds episodes "
                             f"{[int(i) for i in dataset.episode_indices]}")
        columns = dataset.episode_columns(episode_index)
        actions = np.asarray(columns[ACTION], np.float32)
        recorded = np.asarray(columns[OBS_STATE], np.float32) if OBS_STATE in columns else None
        rate = float(fps or dataset.fps)
        log = TickLog(rate)
        replayed: dict[int, np.ndarray] = {}

        def tick(t):
            state = np.asarray(follower.read_positions(), np.float32)
            sent = follower.send_action(actions[t])
            replayed[t] = state
            return {"frame_index": t, "state": _vector(state), "action": _vector(actions[t]), "sent": _vector(sent)}

        timed_loop(rate, len(actions) / rate, tick, log, should_stop)
    except BaseException as error:
        _stop_and_note(error, None, follower, "replay")
        raise
    safe_stop(follower)
    summary = {**log.summary(), "episode_index": episode_index, "frames": len(actions)}
    if recorded is not None and replayed:
        ticks = sorted(replayed)
        error = np.abs(np.stack([replayed[t] for t in ticks]) - recorded[ticks])
        summary["state_error_mean"] = _vector(error.mean(axis=0))
        summary["state_error_max"] = _vector(error.max(axis=0))
    return ReplayResult(summary=summary, rows=log.rows)
