"""Recording and replay over in-test arms and video-file cameras: LeRobotDataset v3.0 episodes that read back
through open_dataset, resume, re-record, and a failure at any point keeps the recording and stops the arms."""

import dataclasses
import json
import threading
import time

import numpy as np
import pytest

from jaxact.data import open_dataset
from jaxact.hw.camera import Camera, CameraConfig, CameraError
from jaxact.hw.record import RecordConfig, RecordEvents, record, replay, teleop
from hw_helpers import GENEROUS_MARGIN_S
from loop_cases import FakeArm, printed_json, read_level, write_video


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    return write_video(tmp_path_factory.mktemp("record") / "clip.mp4", num_frames=11, fps=20)


@pytest.fixture
def cameras(video):
    top = Camera(CameraConfig(str(video), size_hw=(24, 32), max_frame_age_s=5.0), name="top").start()
    wrist = Camera(CameraConfig(str(video), size_hw=(16, 24), max_frame_age_s=5.0), name="wrist").start()
    yield {"top": top, "wrist": wrist}
    top.close()
    wrist.close()


def config(**changes):
    base = dict(task="pick the cube", fps=20, episodes=2, episode_time_s=0.2, reset_time_s=0.05, video_codec="h264")
    return RecordConfig(**{**base, **changes})


def test_recorded_episodes_read_back_through_open_dataset(cameras, tmp_path):
    leader, follower = FakeArm(), FakeArm()
    phases = []
    result = record(leader, follower, cameras, tmp_path / "ds", config(),
                    on_phase=lambda phase, index: phases.append((phase, index)))
    assert not leader.connected and not follower.connected
    assert result.episode_indices == [0, 1] and result.discarded == 0
    assert phases == [("record", 0), ("reset", 0), ("saving", 0), ("saved", 0), ("record", 1), ("saving", 1),
                      ("saved", 1)]  # no reset phase after the last episode
    ds = open_dataset(tmp_path / "ds")
    assert ds.version == "v3.0" and ds.fps == 20 and ds.robot_type == "so101_follower"
    lengths = [summary["ticks"] for summary in result.episode_summaries]  # 4 each, unless a slot was skipped
    assert ds.num_episodes == 2 and list(ds.episode_lengths) == lengths and all(2 <= n <= 4 for n in lengths)
    assert ds.features["observation.images.top"]["shape"] == [24, 32, 3]
    assert ds.features["observation.images.wrist"]["shape"] == [16, 24, 3]
    assert ds.features["action"]["names"][0] == "shoulder_pan.pos"
    first = ds.episode_columns(0)
    # frame t: the follower's read t, the leader's read t (each arm counts its reads in joint 0)
    np.testing.assert_array_equal(first["observation.state"][:, 0], np.arange(lengths[0]))
    np.testing.assert_array_equal(first["action"][:, 0], np.arange(lengths[0]))
    np.testing.assert_array_equal(follower.sent[0], first["action"][0])  # the follower was sent the leader's action
    second = ds.episode_columns(1)
    assert second["observation.state"][0, 0] == lengths[0] + 1  # the recorded reads, then the one reset tick
    frames = list(ds.iter_episode_frames(1, "observation.images.wrist"))
    assert len(frames) == lengths[1] and frames[0].shape == (16, 24, 3)
    assert all(0 <= read_level(f) < 11 for f in frames)
    assert ds.tasks == {0: "pick the cube"}


def test_resume_adds_episodes_and_rerecord_discards_one(cameras, tmp_path):
    record(FakeArm(), FakeArm(), cameras, tmp_path / "ds", config(episodes=1))
    before = open_dataset(tmp_path / "ds").episode_columns(0)["observation.state"].copy()
    events = RecordEvents()
    attempts = []

    def on_phase(phase, index):
        if phase == "record":
            attempts.append(index)
            if len(attempts) == 1:  # the first try of episode 1 is re-recorded
                threading.Timer(0.05, events.rerecord_episode.set).start()

    result = record(FakeArm(), FakeArm(), cameras, tmp_path / "ds", config(episodes=1, resume=True),
                    events=events, on_phase=on_phase)
    assert attempts == [1, 1] and result.discarded == 1 and result.episode_indices == [1]
    ds = open_dataset(tmp_path / "ds")
    assert ds.num_episodes == 2 and all(2 <= n <= 4 for n in ds.episode_lengths)
    np.testing.assert_array_equal(ds.episode_columns(0)["observation.state"], before)  # saved episode untouched
    with pytest.raises(Exception, match="20 fps"):
        record(FakeArm(), FakeArm(), cameras, tmp_path / "ds", config(fps=30, resume=True))


def test_stop_saves_the_episode_in_progress(cameras, tmp_path):
    events = RecordEvents()
    threading.Timer(0.1, events.stop_recording.set).start()
    result = record(FakeArm(), FakeArm(), cameras, tmp_path / "ds", config(episodes=3, episode_time_s=5.0),
                    events=events)
    assert result.episode_indices == [0]
    assert 1 <= open_dataset(tmp_path / "ds").episode_lengths[0] < 100


@pytest.mark.parametrize("fault", ["follower_read", "leader_read", "follower_send"])
def test_an_arm_fault_keeps_the_recording_and_stops_both_arms(cameras, tmp_path, fault):
    arm, call = fault.rsplit("_", 1)
    error = TimeoutError(f"{arm} servo 2 did not answer")
    faults = {(call, 6): error}  # episode 0 has 4 ticks + 1 reset tick: the fault is in episode 1
    leader = FakeArm(faults if arm == "leader" else None)
    follower = FakeArm(faults if arm == "follower" else None)
    with pytest.raises(TimeoutError, match="servo 2") as info:
        record(leader, follower, cameras, tmp_path / "ds", config(episodes=3))
    assert not leader.connected and not follower.connected
    notes = "\n".join(info.value.__notes__)
    assert "safe stop (torque off)" in notes and "saved as episode 1" in notes and "partial" in notes
    ds = open_dataset(tmp_path / "ds")
    assert ds.num_episodes == 2 and 2 <= ds.episode_lengths[0] <= 4 and 0 < ds.episode_lengths[1] < 4


def test_a_camera_failure_keeps_the_partial_episode_or_discards_it(video, tmp_path):
    for keep in (True, False):
        top = Camera(CameraConfig(str(video), size_hw=(24, 32), loop=False), name="top").start()  # 0.55 s
        try:
            with pytest.raises(CameraError, match="camera 'top'") as info:
                record(FakeArm(), FakeArm(), {"top": top}, tmp_path / f"ds_{keep}",
                       config(episodes=1, episode_time_s=5.0, keep_partial_episode=keep))
        finally:
            top.close()
        notes = "\n".join(info.value.__notes__)
        if keep:
            assert "saved as episode 0" in notes and "partial" in notes
            ds = open_dataset(tmp_path / f"ds_{keep}")
            assert ds.num_episodes == 1 and 1 <= ds.episode_lengths[0] <= 12
        else:
            assert "discarded (keep_partial_episode=False)" in notes
            info_json = json.loads((tmp_path / f"ds_{keep}" / "meta" / "info.json").read_text())
            assert info_json["total_episodes"] == 0


def test_replay_sends_the_recorded_actions_at_the_dataset_rate(cameras, tmp_path):
    record(FakeArm(), FakeArm(), cameras, tmp_path / "ds", config(episodes=1, episode_time_s=0.3))
    follower = FakeArm()
    result = replay(follower, tmp_path / "ds", 0)
    recorded = open_dataset(tmp_path / "ds").episode_columns(0)
    sent_frames = [row["frame_index"] for row in result.rows]  # every frame, unless a slot was skipped
    np.testing.assert_array_equal(np.stack(follower.sent), recorded["action"][sent_frames])
    assert not follower.connected and result.summary["frames"] == len(recorded["action"])
    assert result.summary["hz"] == 20 and len(sent_frames) >= len(recorded["action"]) - 1
    assert result.summary["state_error_max"][0] == 0  # FakeArm's reads count like the recorded ones
    with pytest.raises(ValueError, match="has no episode 3"):
        replay(FakeArm(), tmp_path / "ds", 3)


def test_teleop_follows_the_leader_until_stopped():
    leader, follower = FakeArm(), FakeArm()
    summary = teleop(leader, follower, fps=100, duration_s=0.1)
    assert summary["ticks"] == 10 and not leader.connected and not follower.connected
    np.testing.assert_array_equal(np.stack(follower.sent)[:, 0], np.arange(10))


# ------------------------------------------------------------------------------- over the servo emulator
@pytest.fixture(scope="module")
def calibration_dir(tmp_path_factory):
    from loop_cases import write_calibration

    directory = tmp_path_factory.mktemp("calibration")
    write_calibration(directory, "follower", leader=False)
    write_calibration(directory, "leader", leader=True)
    return directory


def emulated_arms(leader_emulator, follower_emulator, calibration_dir, latency_margin_s=GENEROUS_MARGIN_S):
    """Connected arms on the emulators (the reply margin as in test_loop.follower_on)."""
    from jaxact.hw.so101 import ArmConfig, SO101Follower, SO101Leader

    leader = SO101Leader(ArmConfig(port=leader_emulator.port, arm_id="leader", latency_margin_s=latency_margin_s,
                                   calibration_dir=str(calibration_dir))).connect()
    follower = SO101Follower(ArmConfig(port=follower_emulator.port, arm_id="follower", health_period_s=0.0,
                                       latency_margin_s=latency_margin_s,
                                       calibration_dir=str(calibration_dir))).connect()
    return leader, follower


def test_teleoperated_episodes_on_emulated_arms_read_back(cameras, calibration_dir, tmp_path):
    from jaxact.hw.emulator import FeetechEmulator

    with FeetechEmulator() as leader_emulator, FeetechEmulator() as follower_emulator:
        leader, follower = emulated_arms(leader_emulator, follower_emulator, calibration_dir)
        leader_emulator.set_position(1, 2300)  # the operator moves the shoulder pan
        result = record(leader, follower, cameras, tmp_path / "ds", config(episodes=1, episode_time_s=0.3))
        assert follower_emulator.all_torque_off() and not follower.is_connected and not leader.is_connected
    ds = open_dataset(tmp_path / "ds")
    columns = ds.episode_columns(0)
    assert result.episode_indices == [0]
    assert ds.episode_lengths[0] == result.episode_summaries[0]["ticks"] >= 4  # 6 unless slots were skipped
    np.testing.assert_allclose(columns["action"][:, 0], (2300 - 2000) * 360 / 4095, atol=0.1)  # degrees from mid-range
    assert columns["observation.state"][-1, 0] > columns["observation.state"][0, 0]  # the follower followed


@pytest.mark.parametrize("arm, fault", [("follower", f) for f in
                                        ("silent", "bad_checksum", "late", "truncated", "overload", "overheat",
                                         "undervoltage")] + [("leader", "silent"), ("leader", "bad_checksum")])
def test_every_injected_fault_during_a_recording_stops_the_arms_and_keeps_the_recording(
        cameras, calibration_dir, tmp_path, arm, fault):
    from jaxact.hw.emulator import FeetechEmulator
    from jaxact.hw.feetech import FeetechError
    from loop_cases import apply_fault, inject_after_goals

    with FeetechEmulator() as leader_emulator, FeetechEmulator() as follower_emulator:
        leader, follower = emulated_arms(leader_emulator, follower_emulator, calibration_dir, latency_margin_s=0.1)
        faulty = leader_emulator if arm == "leader" else follower_emulator
        inject_after_goals(follower_emulator, 6, lambda: apply_fault(faulty, fault))  # inside episode 1
        with pytest.raises(FeetechError) as info:
            record(leader, follower, cameras, tmp_path / "ds", config(episodes=3))
        assert follower_emulator.all_torque_off() and leader_emulator.all_torque_off()
        assert not follower.is_connected and not leader.is_connected
    notes = "\n".join(info.value.__notes__)
    assert "elbow_flex" in str(info.value) and "record: stopped through the arms' safe stop (torque off)" in notes
    ds = open_dataset(tmp_path / "ds")
    assert ds.num_episodes == 2 and 2 <= ds.episode_lengths[0] <= 4 and 1 <= ds.episode_lengths[1] <= 4
    assert "saved as episode 1" in notes


def test_replay_on_the_emulated_follower_tracks_the_recording_and_stops_on_a_fault(cameras, calibration_dir,
                                                                                   tmp_path):
    from jaxact.hw.emulator import FeetechEmulator
    from jaxact.hw.feetech import FeetechError
    from jaxact.hw.so101 import ArmConfig, SO101Follower
    from loop_cases import apply_fault, inject_after_goals

    with FeetechEmulator() as leader_emulator, FeetechEmulator() as follower_emulator:
        leader, follower = emulated_arms(leader_emulator, follower_emulator, calibration_dir)
        leader_emulator.set_position(1, 2100)
        record(leader, follower, cameras, tmp_path / "ds", config(episodes=1, episode_time_s=0.5))
    config_ = ArmConfig(port="", arm_id="follower", calibration_dir=str(calibration_dir),
                        latency_margin_s=GENEROUS_MARGIN_S)
    with FeetechEmulator() as emulator:
        follower = SO101Follower(dataclasses.replace(config_, port=emulator.port)).connect()
        result = replay(follower, tmp_path / "ds", 0)
        length = open_dataset(tmp_path / "ds").episode_lengths[0]
        assert emulator.all_torque_off() and result.summary["frames"] == length >= 7
        assert emulator.position(1) == pytest.approx(2100, abs=30)  # the recorded pose, replayed
    with FeetechEmulator() as emulator:
        follower = SO101Follower(dataclasses.replace(config_, port=emulator.port, latency_margin_s=0.1)).connect()
        inject_after_goals(emulator, 3, lambda: apply_fault(emulator, "silent"))
        with pytest.raises(FeetechError, match="elbow_flex") as info:
            replay(follower, tmp_path / "ds", 0)
        assert emulator.all_torque_off() and "replay: stopped through the arms' safe stop" in info.value.__notes__[-1]


def test_jaxact_record_replay_and_calibrate_commands(video, calibration_dir, tmp_path, capsys, monkeypatch):
    import io
    import os

    from jaxact.cli import main
    from jaxact.hw.emulator import FeetechEmulator

    arms = ["--port", None, "--calibration", str(calibration_dir / "follower.json"),
            "--latency-margin", str(GENEROUS_MARGIN_S)]
    with FeetechEmulator() as leader_emulator, FeetechEmulator() as follower_emulator:
        arms[1] = follower_emulator.port
        leader = ["--leader-port", leader_emulator.port, "--leader-calibration",
                  str(calibration_dir / "leader.json")]
        monkeypatch.setattr("sys.stdin", io.StringIO(""))  # not a terminal: no key thread
        assert main(["record", str(tmp_path / "ds"), *arms, *leader, "--camera", f"top={video}",
                     "--camera-size", "24x32", "--task", "pick", "--fps", "20", "--episodes", "2",
                     "--episode-time", "0.2", "--reset-time", "0", "--codec", "h264"]) == 0
        assert follower_emulator.all_torque_off()
        recorded = printed_json(capsys.readouterr().out)
        assert recorded["episodes_saved"] == [0, 1]
        assert main(["replay", str(tmp_path / "ds"), "--episode", "1", *arms]) == 0
        replayed = printed_json(capsys.readouterr().out)
        assert replayed["frames"] == open_dataset(tmp_path / "ds").episode_lengths[1]
        assert follower_emulator.all_torque_off()
        assert main(["teleop", *arms, *leader, "--fps", "50", "--duration", "0.1"]) == 0
        assert printed_json(capsys.readouterr().out)["ticks"] == 5
    ds = open_dataset(tmp_path / "ds")
    assert ds.num_episodes == 2 and ds.fps == 20 and ds.features["observation.images.top"]["shape"] == [24, 32, 3]

    with FeetechEmulator() as emulator:  # LeRobot's calibration: middle pose, Enter, move the joints, Enter
        read, write = os.pipe()
        monkeypatch.setattr("sys.stdin", os.fdopen(read))

        def operator():
            os.write(write, b"\n")
            emulator.wait_for_instructions(1, "SYNC_READ", timeout_s=10)  # homing read done: range recording
            time.sleep(0.1)
            for present in (2047 - 600, 2047 + 700):  # each pose held over several 20 ms polls
                for servo_id in (1, 2, 3, 4, 6):  # the wrist roll (5) gets the full turn
                    emulator.set_position(servo_id, present)
                time.sleep(0.15)
            os.write(write, b"\n")

        threading.Thread(target=operator, daemon=True).start()
        assert main(["calibrate", "--port", emulator.port, "--calibration", str(tmp_path / "arm.json"),
                     "--latency-margin", str(GENEROUS_MARGIN_S)]) == 0
    calibration = json.loads((tmp_path / "arm.json").read_text())
    assert calibration["shoulder_pan"]["range_min"] < 2047 - 500 and calibration["gripper"]["range_max"] > 2600
