"""The real-time loop over an in-test arm and a video-file camera: the policy's own execution, chunks computed
while the previous one runs (late actions skipped), deadline accounting, and a safe stop on every failure."""

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

from jaxact.hw.camera import Camera, CameraConfig, CameraError
from jaxact.hw.export import exported_from_policy
from jaxact.hw.loop import FixedRate, LoopError, RunConfig, TickLog, align_chunk, run_policy
from jaxact.models.policy import Execution
from hw_helpers import GENEROUS_MARGIN_S
from loop_cases import FakeArm, counting_policy, printed_json, write_video

TOP = "observation.images.top"
SIZE = (12, 16)
CHUNK = 6


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    return write_video(tmp_path_factory.mktemp("loop") / "clip.mp4", num_frames=20, fps=50)


@pytest.fixture
def camera(video):
    with Camera(CameraConfig(str(video), size_hw=SIZE, max_frame_age_s=5.0), name="top") as camera:
        yield camera


THREAD = RunConfig(worker="thread")  # chunks on a thread: the test doubles below sleep, they use no XLA device


def exported(execution, hz=100.0, inference_s=None):
    """The counting policy exported in memory; ``inference_s``: each chunk takes at least that long."""
    policy = exported_from_policy(counting_policy(execution, CHUNK), image_sizes={TOP: SIZE}, control_hz=hz)
    if inference_s is not None:
        fast = policy.predict_chunk

        def slow(obs):
            time.sleep(inference_s)
            return fast(obs)

        policy.predict_chunk = slow
    return policy


def expected_action(row, reads):
    """What the counting policy's chunk holds for this row's chunk bookkeeping (joint 0)."""
    return 1000.0 * reads[row["chunk_tick"]] + min(row["chunk_index"], CHUNK - 1)


def test_sync_inference_executes_exactly_as_select_action(camera):
    policy = counting_policy(Execution(n_action_steps=4), CHUNK)
    arm = FakeArm()
    result = run_policy(arm, {"top": camera}, policy, hz=50, duration_s=0.4, config=RunConfig(inference="sync"))
    assert not arm.connected  # left through the arm's stop
    assert result.summary["skipped_ticks"] == 0  # (a skipped slot would consume an action unsent)
    states = [np.array(row["state"], np.float32)[None] for row in result.rows]
    policy.reset()
    image = np.zeros((1, *SIZE, 3), np.uint8)
    expected = np.concatenate([policy.select_action({"observation.state": s, TOP: image}) for s in states])
    np.testing.assert_allclose(np.stack(arm.sent), expected, rtol=0, atol=1e-3)
    np.testing.assert_allclose([row["action"] for row in result.rows], expected, rtol=0, atol=1e-3)
    assert result.summary["ticks"] == len(arm.sent) == 20 and result.summary["chunks"] == 5


def test_async_keeps_executing_the_previous_chunk_and_skips_the_actions_whose_time_passed(camera):
    policy = exported(Execution(n_action_steps=4), hz=100, inference_s=0.035)  # 3.5 ticks of 10 ms
    arm = FakeArm()
    result = run_policy(arm, {"top": camera}, policy, duration_s=0.4, config=THREAD)
    rows = result.rows
    reads = {row["tick"]: row["state"][0] for row in rows}
    for row in rows:
        assert row["action"][0] == pytest.approx(expected_action(row, reads), abs=1e-3)
    refills = [row for row in rows if row["refilled"] and row["tick"] > 0]
    assert len(refills) >= 6 and len([row for row in rows if row["inference_s"] is not None]) >= 6
    for row in refills:  # a chunk is executed from the action for this tick, never from one whose time passed
        assert row["chunk_index"] == row["tick"] - row["chunk_tick"] >= 3
    # no tick waited for inference: ticks run at 100 Hz while chunks take 35 ms
    assert result.summary["work_ms_p50"] < 10 and result.summary["ticks"] == 40
    assert result.summary["inference_ms_p50"] >= 35


def test_a_chunk_that_arrives_after_its_refill_restarts_the_queue_at_once(camera):
    policy = exported(Execution(n_action_steps=3), hz=100, inference_s=0.06)  # 6 ticks > 3 + margin
    result = run_policy(FakeArm(), {"top": camera}, policy, duration_s=1.0,
                        config=RunConfig(worker="thread", lead_margin_ticks=0, latency_window=1))
    restarts = [row for row in result.rows if row["restart"]]
    assert restarts and result.summary["late_chunks"] == len(restarts)
    for row in restarts:  # the late chunk is taken on arrival, from the action for this tick
        assert row["inference_s"] is not None and row["chunk_tick"] == row["newest_chunk_tick"]
        assert row["chunk_index"] == row["tick"] - row["chunk_tick"] >= 6


@pytest.mark.parametrize("execution", [Execution(n_action_steps=1, temporal_ensemble_coeff=0.01),
                                       Execution(n_action_steps=1, ema_alpha=0.5)])
def test_ensembling_and_ema_run_with_a_chunk_in_flight_all_the_time(camera, execution):
    policy = exported(execution, hz=100, inference_s=0.02)
    result = run_policy(FakeArm(), {"top": camera}, policy, duration_s=0.6, config=THREAD)
    requested = [row["tick"] for row in result.rows if row["requested"]]
    adopted = [row["tick"] for row in result.rows if row["inference_s"] is not None]
    assert len(requested) >= 4 and result.summary["late_chunks"] == 0
    # back to back: a new request goes out on the tick its predecessor arrived
    assert set(adopted[:-1]) <= set(requested)
    assert all(np.isfinite(row["action"]).all() for row in result.rows)


def test_timing_statistics_count_missed_deadlines_and_skipped_ticks(camera, tmp_path):
    policy = exported_from_policy(counting_policy(Execution(n_action_steps=4), chunk_size=12),
                                  image_sizes={TOP: SIZE}, control_hz=100)  # long chunks: none runs out
    arm = FakeArm(send_delay_s={9: 0.035})  # tick 9 overruns by 2.5 periods
    result = run_policy(arm, {"top": camera}, policy, duration_s=0.3, log_path=tmp_path / "ticks.jsonl",
                        config=RunConfig(inference="sync"))  # no chunk can come late: refills stay on the grid
    summary, rows = result.summary, result.rows
    assert rows[9]["missed"] and rows[9]["latency_s"] > 0.035
    skipped = rows[10]["skipped"]
    assert rows[10]["tick"] == 10 + skipped and skipped >= 2  # the slots after tick 9 had passed entirely
    assert summary["skipped_ticks"] == sum(row["skipped"] for row in rows) >= skipped
    assert summary["missed_deadlines"] >= 1 + summary["skipped_ticks"] and summary["latency_ms_max"] > 35
    assert summary["ticks"] == len(rows) == 30 - summary["skipped_ticks"]
    span = rows[-1]["slot_s"] - rows[0]["slot_s"]  # the achieved rate counts the actions sent
    assert summary["achieved_hz"] == pytest.approx((len(rows) - 1) / span, rel=1e-3)
    assert 75 < summary["achieved_hz"] < 100
    # the queue went on through the skipped slots: it still refills every 4 ticks of the grid
    assert not any(row["restart"] for row in rows)
    assert all(row["tick"] % 4 == 0 for row in rows if row["refilled"]) and rows[0]["refilled"]
    lines = (tmp_path / "ticks.jsonl").read_text().splitlines()
    assert len(lines) == len(rows) + 1
    assert json.loads(lines[-1])["summary"]["skipped_ticks"] == summary["skipped_ticks"]
    assert {"tick", "slot_s", "latency_s", "state", "action", "sent", "camera_age_s", "chunk_tick",
            "chunk_index", "refilled"} <= set(json.loads(lines[0]))


def test_fixed_rate_and_the_summary():
    clock = FixedRate(50.0)
    clock.start()
    ticks, previous = [], 0
    for _ in range(5):
        tick, slot, skipped = clock.next()
        assert time.perf_counter() >= slot  # next() returns at its slot, not before
        # the next slot, or a jump over the slots whose time passed
        assert tick == previous + 1 + skipped and slot == pytest.approx(clock.t0 + tick / 50)
        ticks.append((tick, slot, skipped))
        previous = tick
    assert sum(s for _, _, s in ticks) <= 1  # (at most one late wake-up on a busy machine)
    log = TickLog(10.0)
    for tick, latency in enumerate([0.01, 0.02, 0.15, 0.01]):
        log.add({"tick": tick, "slot_s": tick / 10, "start_s": tick / 10, "sent_s": tick / 10 + latency,
                 "latency_s": latency, "missed": latency > 0.1, "skipped": 0})
    summary = log.summary()
    assert summary["missed_deadlines"] == 1 and summary["latency_ms_max"] == 150.0
    assert summary["latency_ms_p50"] == 15.0 and summary["achieved_hz"] == 10.0
    np.testing.assert_array_equal(align_chunk(np.arange(4.0).reshape(1, 4, 1), 2)[0, :, 0], [2, 3, 3, 3])
    with pytest.raises(ValueError, match="positive number of Hz"):
        FixedRate(0)


@pytest.mark.parametrize("where", ["read", "send"])
def test_an_arm_fault_ends_in_a_safe_stop_with_the_error_and_the_log(camera, tmp_path, where):
    arm = FakeArm(faults={(where, 8): TimeoutError("servo 3 did not answer")})
    with pytest.raises(TimeoutError, match="servo 3") as info:
        run_policy(arm, {"top": camera}, exported(Execution(n_action_steps=4)), duration_s=1.0,
                   log_path=tmp_path / "ticks.jsonl", config=THREAD)
    assert not arm.connected
    notes = "\n".join(getattr(info.value, "__notes__", []))
    assert "safe stop (torque off)" in notes and "ticks.jsonl" in notes
    lines = (tmp_path / "ticks.jsonl").read_text().splitlines()
    assert json.loads(lines[-1])["summary"]["stop_reason"].startswith("TimeoutError")
    assert len(lines) - 1 == (8 if where == "read" else 8)  # ticks sent before the fault (tick 0 reuses read 0)


def test_inference_and_camera_failures_end_in_a_safe_stop(video, camera):
    policy = exported(Execution(n_action_steps=2))
    calls = {"n": 0}
    fast = policy.predict_chunk

    def failing(obs):
        calls["n"] += 1
        if calls["n"] > 4:
            raise FloatingPointError("nan in the chunk")
        return fast(obs)

    policy.predict_chunk = failing
    arm = FakeArm()
    with pytest.raises(LoopError, match="chunk inference failed: FloatingPointError: nan in the chunk"):
        run_policy(arm, {"top": camera}, policy, duration_s=1.0, config=THREAD)
    assert not arm.connected

    arm = FakeArm()
    short = Camera(CameraConfig(str(video), size_hw=SIZE, loop=False), name="top").start()  # 0.4 s of frames
    try:
        with pytest.raises(CameraError, match=r"camera 'top' .* (ended|stalled)"):
            run_policy(arm, {"top": short}, exported(Execution(n_action_steps=2)), duration_s=5.0, config=THREAD)
    finally:
        short.close()
    assert not arm.connected


def test_cameras_are_checked_before_the_arm_moves(camera, video):
    arm = FakeArm()
    with pytest.raises(LoopError, match=r"reads cameras \['top'\] that were not given; cameras: \['wrist'\]"):
        run_policy(arm, {"wrist": camera}, exported(Execution()), duration_s=0.1, config=THREAD)
    assert not arm.connected and not arm.sent
    arm = FakeArm()
    with Camera(CameraConfig(str(video), size_hw=(24, 32), max_frame_age_s=5.0), name="top") as big:
        with pytest.raises(LoopError, match=r"delivers 32x24 frames; the policy expects .* at 16x12"):
            run_policy(arm, {"top": big}, exported(Execution()), duration_s=0.1, config=THREAD)
    assert not arm.connected and not arm.sent


def test_sigint_stops_the_loop_through_the_safe_stop(camera):
    arm = FakeArm()
    policy = exported(Execution(n_action_steps=4))

    def interrupt_after_five_ticks():
        deadline = time.monotonic() + 30
        while len(arm.sent) < 5 and time.monotonic() < deadline:
            time.sleep(0.005)
        os.kill(os.getpid(), signal.SIGINT)

    # Ctrl-C in a user's process raises KeyboardInterrupt (Python's default handler). A pytest-xdist worker may
    # hold a handler left by an earlier test or library (one run of the whole suite swallowed this SIGINT), so
    # this test runs with the default handler and puts the previous one back.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        threading.Thread(target=interrupt_after_five_ticks, daemon=True).start()
        with pytest.raises(KeyboardInterrupt) as info:
            run_policy(arm, {"top": camera}, policy, duration_s=30.0, config=THREAD)
    finally:
        signal.signal(signal.SIGINT, previous)
    assert not arm.connected and 5 <= len(arm.sent) < 100
    assert "safe stop (torque off)" in "\n".join(info.value.__notes__)


# ------------------------------------------------------------------------------- over the servo emulator
REPLY_FAULTS = ["silent", "bad_checksum", "late", "truncated"]
FAULT_MARGIN_S = 0.1
SERVO_FAULTS = ["overload", "overheat", "undervoltage"]


@pytest.fixture(scope="module")
def holding(tmp_path_factory):
    from loop_cases import holding_policy

    return exported_from_policy(holding_policy(Execution(n_action_steps=4), CHUNK), image_sizes={TOP: SIZE},
                                control_hz=50)


@pytest.fixture(scope="module")
def calibration_dir(tmp_path_factory):
    from loop_cases import write_calibration

    directory = tmp_path_factory.mktemp("calibration")
    write_calibration(directory, "follower", leader=False)
    return directory


def follower_on(emulator, calibration_dir, latency_margin_s=GENEROUS_MARGIN_S):
    """A connected follower on the emulator; a generous reply margin (a loaded CI machine), a small one in the fault
    tests (a silent servo waits it out on every attempt)."""
    from jaxact.hw.so101 import ArmConfig, SO101Follower

    config = ArmConfig(port=emulator.port, arm_id="follower", calibration_dir=str(calibration_dir),
                       max_relative_target=5.0, health_period_s=0.0, latency_margin_s=latency_margin_s)
    return SO101Follower(config).connect()


def test_a_policy_runs_on_the_emulated_arm_and_ends_with_torque_off(camera, holding, calibration_dir, tmp_path):
    from jaxact.hw.emulator import FeetechEmulator

    with FeetechEmulator(ids=range(1, 7)) as emulator:
        arm = follower_on(emulator, calibration_dir)
        assert not emulator.all_torque_off()
        result = run_policy(arm, {"top": camera}, holding, duration_s=0.4, log_path=tmp_path / "ticks.jsonl",
                            config=THREAD)
        assert emulator.all_torque_off() and not arm.is_connected
        assert result.summary["ticks"] == 20 and result.summary["skipped_ticks"] <= 2
        first, last = np.array(result.rows[0]["state"]), np.array(result.rows[-1]["state"])
        assert last[0] > first[0]  # the shoulder pan followed the policy's ramp
        assert len(emulator.instructions("SYNC_WRITE")) >= 20


@pytest.mark.parametrize("fault", REPLY_FAULTS + SERVO_FAULTS)
def test_every_injected_fault_during_a_run_ends_in_a_safe_stop(camera, holding, calibration_dir, tmp_path, fault):
    from jaxact.hw.emulator import FeetechEmulator
    from jaxact.hw.feetech import FeetechError
    from loop_cases import apply_fault, inject_after_goals

    with FeetechEmulator(ids=range(1, 7)) as emulator:
        arm = follower_on(emulator, calibration_dir, latency_margin_s=FAULT_MARGIN_S)
        inject_after_goals(emulator, 5, lambda: apply_fault(emulator, fault))
        with pytest.raises(FeetechError) as info:
            run_policy(arm, {"top": camera}, holding, duration_s=10.0, log_path=tmp_path / "ticks.jsonl",
                       config=THREAD)
        assert emulator.all_torque_off() and not arm.is_connected
    error = info.value
    assert "elbow_flex" in str(error)  # the error names the servo (a late reply stalls the servos after it too)
    notes = "\n".join(error.__notes__)
    assert "safe stop" in notes and "run_policy: stopped through the arm's safe stop (torque off)" in notes
    lines = (tmp_path / "ticks.jsonl").read_text().splitlines()
    assert len(lines) >= 6 and json.loads(lines[-1])["summary"]["stop_reason"].startswith(type(error).__name__)


def test_garbage_before_replies_is_resynchronised_and_the_run_completes(camera, holding, calibration_dir):
    from jaxact.hw.emulator import FeetechEmulator
    from loop_cases import apply_fault, inject_after_goals

    with FeetechEmulator(ids=range(1, 7)) as emulator:
        arm = follower_on(emulator, calibration_dir)
        inject_after_goals(emulator, 3, lambda: apply_fault(emulator, "garbage"))
        result = run_policy(arm, {"top": camera}, holding, duration_s=0.3, config=THREAD)
        assert emulator.all_torque_off() and result.summary["stop_reason"] == "duration"


def test_jaxact_run_loads_a_bundle_and_runs_it_on_the_emulated_arm(video, calibration_dir, tmp_path, capsys):
    from jaxact.cli import main
    from jaxact.hw import export_policy
    from jaxact.hw.emulator import FeetechEmulator
    from loop_cases import holding_policy

    bundle = export_policy(holding_policy(Execution(n_action_steps=4), CHUNK), tmp_path / "bundle",
                           image_sizes={TOP: SIZE}, control_hz=50)
    with FeetechEmulator() as emulator:
        status = main(["run", str(bundle), "--port", emulator.port,
                       "--calibration", str(calibration_dir / "follower.json"), "--camera", f"top={video}",
                       "--duration", "0.3", "--log", str(tmp_path / "ticks.jsonl"), "--max-relative-target", "5",
                       "--latency-margin", str(GENEROUS_MARGIN_S)])
        assert status == 0 and emulator.all_torque_off()
    summary = printed_json(capsys.readouterr().out)
    assert summary["ticks"] == 15 and summary["hz"] == 50.0 and "latency_ms_p99" in summary
    assert len((tmp_path / "ticks.jsonl").read_text().splitlines()) == 16


def test_the_default_worker_computes_chunks_in_a_lower_priority_process(camera, tmp_path):
    import multiprocessing

    from jaxact.hw import export_policy, load_policy

    bundle = export_policy(counting_policy(Execution(n_action_steps=4), CHUNK), tmp_path / "bundle",
                           image_sizes={TOP: SIZE}, control_hz=50)
    policy = load_policy(bundle)
    result = run_policy(FakeArm(), {"top": camera}, policy, duration_s=0.5)
    rows = result.rows
    reads = {row["tick"]: row["state"][0] for row in rows}
    assert result.summary["worker"] == "process" and result.summary["chunks"] >= 5
    for row in rows:
        assert row["action"][0] == pytest.approx(expected_action(row, reads), abs=1e-3)
    assert policy._device_params is None  # this process never ran the chunk function
    assert not multiprocessing.active_children()  # the inference process is gone

    arm = FakeArm()

    def kill_the_inference_process():
        while len(arm.sent) < 5:
            time.sleep(0.005)
        for child in multiprocessing.active_children():
            child.kill()

    threading.Thread(target=kill_the_inference_process, daemon=True).start()
    with pytest.raises(LoopError, match="the inference process died"):
        run_policy(arm, {"top": camera}, policy, duration_s=30.0)
    assert not arm.connected and len(arm.sent) < 1000
