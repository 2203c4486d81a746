"""SO101Follower / SO101Leader over the emulated bus: connect, units, safety stops, calibration."""

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from hw_helpers import GENEROUS_MARGIN_S, IDS

from jaxact import so101
from jaxact.hw import feetech as ft
from jaxact.hw.emulator import FeetechEmulator
from jaxact.hw.so101 import ArmConfig, ArmFaultError, ArmStoppedError, SO101Follower, SO101Leader
from jaxact.so101 import CalibrationError

LEROBOT_CALIBRATION = Path(__file__).parent / "fixtures" / "lerobot_so101_leader_calibration.json"


@pytest.fixture
def cal_dir(tmp_path):
    shutil.copy(LEROBOT_CALIBRATION, tmp_path / "arm.json")  # a file exactly as LeRobot wrote it
    return tmp_path


def config(emu, cal_dir, **overrides):
    fields = dict(port=emu.port, arm_id="arm", calibration_dir=str(cal_dir), latency_margin_s=GENEROUS_MARGIN_S)
    fields.update(overrides)
    return ArmConfig(**fields)


def wait_until(condition, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


def goal_steps(emu, arm=None):
    """Goal_Position of every servo; with ``arm``, after a round trip on its bus (a SYNC_WRITE has no reply: the
    emulator handles requests in order, so once a later one is answered the write has landed)."""
    if arm is not None:
        arm.bus.ping(1)
    return {i: emu.register(i, "Goal_Position") for i in IDS}


# -------------------------------------------------------------------------------------------------- connect
def test_connect_holds_the_pose_before_torque_goes_on(emu, cal_dir):
    for servo_id in IDS:  # stale goals from an earlier session, far from where the joints are
        emu.set_register(servo_id, "Goal_Position", 3500)
    with SO101Follower(config(emu, cal_dir)) as arm:
        assert all(emu.torque_enabled(i) for i in IDS)
        start = {i: emu.position(i) for i in IDS}
        time.sleep(0.1)  # 2 simulated seconds: a stale goal would have moved the arm by now
        assert {i: emu.position(i) for i in IDS} == start
        assert goal_steps(emu) == start
        log = emu.instructions()
        goal_write = max(k for k, e in enumerate(log) if e.name == "SYNC_WRITE" and e.params[0] == 42)
        torque_on = [k for k, e in enumerate(log) if e.name == "WRITE" and e.params == bytes((40, 1))]
        assert len(torque_on) == 6 and goal_write < min(torque_on)
        state = arm.read_positions()
        assert state.shape == (6,) and state.dtype == np.float32
    assert emu.all_torque_off()


def test_connect_writes_the_files_calibration_where_the_servos_differ(emu, cal_dir):
    expected = so101.load_calibration(cal_dir / "arm.json")
    with SO101Follower(config(emu, cal_dir)) as arm:
        assert arm.read_calibration() == expected
    emu.power_cycle()  # written with the EEPROM unlocked: kept
    assert [emu.register(i, "Homing_Offset") for i in IDS] == [c.homing_offset for c in expected.values()]
    assert [emu.register(i, "Max_Position_Limit") for i in IDS] == [c.range_max for c in expected.values()]


def test_a_second_connect_writes_no_eeprom(emu, cal_dir):
    with SO101Follower(config(emu, cal_dir)):
        pass
    assert emu.register(6, "Max_Torque_Limit") == 500 and emu.register(1, "P_Coefficient") == 16
    assert emu.register(1, "Return_Delay_Time") == 0
    before = len(emu.log)
    with SO101Follower(config(emu, cal_dir)):
        pass
    written = {e.params[0] for e in emu.log[before:] if e.name == "WRITE"}
    assert written <= {40, 55}  # Torque_Enable and Lock only


def test_connect_clears_phase_bit_4(emu, cal_dir):
    emu.set_register(3, "Phase", 0x1C)
    with SO101Follower(config(emu, cal_dir)):
        assert emu.register(3, "Phase") == 0x0C


def test_connect_without_a_calibration_file(emu, tmp_path):
    with pytest.raises(CalibrationError, match=r"nobody\.json: no calibration file"):
        SO101Follower(config(emu, tmp_path, arm_id="nobody")).connect()
    assert emu.all_torque_off()
    with ft.FeetechBus(emu.port):  # the port was released
        pass


def test_connect_refuses_a_bad_calibration_file(emu, tmp_path):
    (tmp_path / "arm.json").write_text('{"shoulder_pan": {"id": 1}}')
    with pytest.raises(CalibrationError, match=r"arm\.json: joint 'shoulder_pan': .*missing \['drive_mode'"):
        SO101Follower(config(emu, tmp_path)).connect()
    assert emu.all_torque_off()
    assert (tmp_path / "arm.json").read_text() == '{"shoulder_pan": {"id": 1}}'  # left as it was


def test_connect_fails_cleanly_on_a_missing_servo(tmp_path):
    shutil.copy(LEROBOT_CALIBRATION, tmp_path / "arm.json")
    with FeetechEmulator(ids=[1, 2, 3, 4, 6]) as emu:
        arm = SO101Follower(config(emu, tmp_path, latency_margin_s=0.05))
        with pytest.raises(ft.FeetechHandshakeError, match=r"servo 5 \(wrist_roll\)"):
            arm.connect()
        assert not arm.is_connected and emu.all_torque_off()


def test_arm_config_validates_max_relative_target():
    with pytest.raises(ValueError, match="keys .* must be the joints"):
        ArmConfig(port="x", max_relative_target={"gripper": 5.0})
    with pytest.raises(ValueError, match="positive numbers"):
        ArmConfig(port="x", max_relative_target=-1.0)
    caps = ArmConfig(port="x", max_relative_target=dict.fromkeys(so101.JOINT_NAMES, 2.0)).relative_caps()
    assert caps.tolist() == [2.0] * 6


# ---------------------------------------------------------------------------------------- units and goals
def test_positions_are_lerobots_units(emu, cal_dir):
    cal = so101.load_calibration(cal_dir / "arm.json")
    with SO101Leader(config(emu, cal_dir)) as arm:
        raw = {1: 900, 2: 3100, 3: 2100, 4: 1900, 5: 4000, 6: 2150}
        for servo_id, steps in raw.items():
            emu.set_position(servo_id, steps)
        expected = [so101.steps_to_units(raw[i + 1], cal[n], so101.NORM_MODES[n]) for i, n in enumerate(so101.JOINT_NAMES)]
        np.testing.assert_array_equal(arm.read_positions(), np.float32(expected))
        obs = arm.get_action()
        assert list(obs) == list(so101.MOTOR_FEATURE_NAMES) and obs["gripper.pos"] == pytest.approx(50.0)
        assert obs["shoulder_pan.pos"] == pytest.approx((900 - 2100) * 360 / 4095)


def test_goals_are_clamped_to_the_calibrated_range(emu, cal_dir):
    cal = so101.load_calibration(cal_dir / "arm.json")
    with SO101Follower(config(emu, cal_dir)) as arm:
        sent = arm.send_action(np.array([500.0, -500.0, 0.0, 0.0, 999.0, 150.0]))
        goals = goal_steps(emu, arm)
        assert goals[1] == cal["shoulder_pan"].range_max and goals[2] == cal["shoulder_lift"].range_min
        assert goals[5] == 4095 and goals[6] == cal["gripper"].range_max
        assert sent[0] == pytest.approx((3300 - 2100) * 360 / 4095) and sent[5] == 100.0


def test_max_relative_target_caps_every_tick(emu, cal_dir):
    with SO101Follower(config(emu, cal_dir, max_relative_target=5.0)) as arm:
        present = arm.read_positions()
        reads = len(emu.instructions("SYNC_READ"))
        sent = arm.send_action(present + 20.0)
        np.testing.assert_allclose(sent, present + 5.0, atol=1e-5)
        assert len(emu.instructions("SYNC_READ")) == reads  # this tick's reading was used
        sent = arm.send_action({k: v - 20.0 for k, v in zip(so101.MOTOR_FEATURE_NAMES, present)})
        assert len(emu.instructions("SYNC_READ")) > reads  # no fresh reading: one extra sync read
        assert np.all(sent < present + 5.0 + 1e-5) and np.all(sent >= present - 5.0 - 0.1)
    caps = dict(zip(so101.JOINT_NAMES, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]))
    with SO101Follower(config(emu, cal_dir, max_relative_target=caps)) as arm:
        time.sleep(0.05)
        present = arm.read_positions()
        np.testing.assert_allclose(arm.send_action(present + 50.0) - present, [1, 2, 3, 4, 5, 6], atol=1e-4)


def test_the_arm_follows_its_goals(emu, cal_dir):
    with SO101Follower(config(emu, cal_dir)) as arm:
        target = arm.read_positions() + np.array([10.0, -10.0, 5.0, -5.0, 20.0, 10.0], np.float32)
        arm.send_action(target)
        assert wait_until(lambda: np.allclose(arm.read_positions(), target, atol=0.2))


def test_bad_actions_send_nothing(emu, cal_dir):
    with SO101Follower(config(emu, cal_dir)) as arm:
        writes = len(emu.instructions("SYNC_WRITE"))
        with pytest.raises(ValueError, match="non-finite values for elbow_flex"):
            arm.send_action([0, 0, np.nan, 0, 0, 0])
        with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 6\)"):
            arm.send_action([0, 0, 0])
        with pytest.raises(ValueError, match="missing"):
            arm.send_action({"gripper.pos": 3.0})
        assert len(emu.instructions("SYNC_WRITE")) == writes and all(emu.torque_enabled(i) for i in IDS)
        arm.read_positions()  # not stopped


# ------------------------------------------------------------------------------------- faults: safe stop
FAULTS = {
    "silent servo": (lambda emu: emu.inject(3, "silent"), ft.FeetechTimeoutError, 3, "Present_Position", "no reply"),
    "bad checksum": (lambda emu: emu.inject(2, "bad_checksum"), ft.FeetechChecksumError, 2, "Present_Position",
                     "bad checksum"),
    "late replies": (lambda emu: emu.inject(4, "late", delay_s=0.3), ft.FeetechTimeoutError, 4, "Present_Position",
                     ("no reply", "late reply")),
    # a cut reply runs into the next servo's (a bad checksum) or ends the stream (an incomplete packet)
    "truncated replies": (lambda emu: emu.inject(5, "truncated"), (ft.FeetechTimeoutError, ft.FeetechChecksumError),
                          5, "Present_Position", ("incomplete reply", "bad checksum", "no reply")),
    "overload": (lambda emu: emu.inject_error(6, ft.ERROR_OVERLOAD), ft.FeetechServoError, 6, "Present_Position",
                 "overload error"),
    "angle sensor": (lambda emu: emu.inject_error(1, ft.ERROR_ANGLE_SENSOR), ft.FeetechServoError, 1,
                     "Present_Position", "angle sensor error"),
    "low voltage": (lambda emu: emu.set_voltage(1, 30), ft.FeetechServoError, 1, "Present_Position",
                    "input voltage error"),
    "hot servo": (lambda emu: emu.set_temperature(2, 66), ArmFaultError, 2, "Present_Temperature",
                  "temperature 66 C >= the 65 C limit"),
}


@pytest.mark.parametrize("when", ["read_positions", "send_action"])
@pytest.mark.parametrize("fault", list(FAULTS))
def test_every_fault_ends_in_a_safe_stop(emu, cal_dir, fault, when):
    inject, error_type, servo_id, register, description = FAULTS[fault]
    # read_positions: the fault shows in the Present_Position reply; send_action (no max_relative_target, so no
    # position read): in the health poll of the tick
    health_every_tick = when == "send_action" or error_type is ArmFaultError
    if health_every_tick and error_type is not ArmFaultError:
        register = "Present_Load..Status"
    arm = SO101Follower(config(emu, cal_dir, latency_margin_s=0.1, read_retries=1,
                               health_period_s=0.0 if health_every_tick else 600.0))
    with arm:
        state = arm.read_positions()
        assert all(emu.torque_enabled(i) for i in IDS)
        inject(emu)
        with pytest.raises(error_type) as info:
            arm.read_positions() if when == "read_positions" else arm.send_action(state)
        error = info.value
        assert (error.servo_id, error.register) == (servo_id, register)
        assert error.fault in description if isinstance(description, tuple) else error.fault == description
        name = so101.JOINT_NAMES[servo_id - 1]
        assert f"servo {servo_id} ({name})" in str(error)
        unconfirmed = f"safe stop: torque off NOT confirmed on {name} (broadcast off sent)"
        confirmed = "safe stop: torque switched off on every servo"
        if fault == "silent servo":  # no acknowledgement ever: the broadcast reached it
            assert unconfirmed in error.__notes__[-1]
        elif fault in ("late replies", "truncated replies"):  # acknowledged or not, depending on the timing
            assert unconfirmed in error.__notes__[-1] or confirmed in error.__notes__[-1]
        else:
            assert confirmed in error.__notes__[-1]
        assert emu.all_torque_off()
        with pytest.raises(ArmStoppedError, match="stopped .* after"):
            arm.send_action(state)
    assert emu.all_torque_off()


def test_pushing_an_obstacle_trips_overload_and_stops(emu, cal_dir):
    with SO101Follower(config(emu, cal_dir, health_period_s=0.0)) as arm:
        state = arm.read_positions()
        emu.obstruct(6, emu.position(6) + 100, overload_after_s=0.3)  # the gripper closes on an object
        target = state.copy()
        target[5] = 100.0
        arm.send_action(target)
        with pytest.raises(ft.FeetechServoError, match=r"servo 6 \(gripper\).*overload"):
            for _ in range(200):
                arm.read_positions()
                time.sleep(0.005)
        assert emu.all_torque_off()


def test_garbage_on_the_line_is_survived(emu, cal_dir):
    with SO101Follower(config(emu, cal_dir, health_period_s=0.0)) as arm:
        emu.inject(2, "garbage")
        for _ in range(5):
            arm.send_action(arm.read_positions())
        assert all(emu.torque_enabled(i) for i in IDS)


def test_health_poll_reports_voltage_thresholds(emu, cal_dir):
    with SO101Follower(config(emu, cal_dir, min_voltage_dv=70)) as arm:
        health = arm.check_health()
        assert health.voltage_dv == (74,) * 6 and health.status == (0,) * 6
        emu.set_voltage(4, 65)  # within the servo's own limits (4.0..8.0 V), below the arm's 7.0 V
        with pytest.raises(ArmFaultError, match=r"servo 4 \(wrist_flex\).*Present_Voltage: voltage 6.5 V < 7.0 V"):
            arm.check_health()
        assert emu.all_torque_off()


# ---------------------------------------------------------------------------------------- exit paths
def test_torque_off_on_exception_and_exit(emu, cal_dir):
    with pytest.raises(RuntimeError, match="policy crashed"):
        with SO101Follower(config(emu, cal_dir)):
            assert all(emu.torque_enabled(i) for i in IDS)
            raise RuntimeError("policy crashed")
    assert emu.all_torque_off()
    arm = SO101Follower(config(emu, cal_dir, disable_torque_on_exit=False)).connect()
    arm.disconnect()
    arm.disconnect()
    assert all(emu.torque_enabled(i) for i in IDS)  # asked to keep holding


def test_sigint_in_the_loop_switches_torque_off(emu, cal_dir):
    previous = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        with SO101Follower(config(emu, cal_dir)) as arm:
            assert signal.getsignal(signal.SIGINT) == arm._on_signal
            for tick in range(1000):
                arm.send_action(arm.read_positions())
                if tick == 3:
                    os.kill(os.getpid(), signal.SIGINT)
    assert emu.all_torque_off()
    assert signal.getsignal(signal.SIGINT) == previous


def test_a_signal_during_the_torque_off_does_not_cut_it_short(emu, cal_dir):
    with SO101Follower(config(emu, cal_dir)) as arm:
        with pytest.raises(KeyboardInterrupt):
            arm._on_signal(signal.SIGINT, None)
        arm._stopping = True  # as inside torque_off()
        arm._on_signal(signal.SIGINT, None)  # logged, deferred: no exception
        arm._on_signal(signal.SIGTERM, None)
        arm._stopping = False
    assert emu.all_torque_off()


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_killed_control_process_leaves_torque_off(emu, cal_dir, signum):
    script = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {os.getcwd()!r})
        from jaxact.hw.so101 import ArmConfig, SO101Follower
        arm = SO101Follower(ArmConfig(port={emu.port!r}, arm_id="arm", calibration_dir={str(cal_dir)!r},
                                      latency_margin_s={GENEROUS_MARGIN_S}))
        arm.connect()  # no `with`: the signal path and atexit must still switch torque off
        print("running", flush=True)
        while True:
            arm.send_action(arm.read_positions())
            time.sleep(0.002)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "running", proc.stderr.read()
        assert all(emu.torque_enabled(i) for i in IDS)
        proc.send_signal(signum)
        proc.wait(timeout=20)
    finally:
        proc.kill()
    assert emu.all_torque_off()
    assert proc.returncode != 0


# -------------------------------------------------------------------------------------------- the leader
def test_leader_stays_limp_and_follows_the_hand(emu, cal_dir):
    with SO101Leader(config(emu, cal_dir)) as leader:
        assert emu.all_torque_off()
        before = leader.read_positions()
        emu.set_position(1, emu.position(1) + 409)  # ~36 degrees by hand
        after = leader.read_positions()
        assert after[0] - before[0] == pytest.approx(409 * 360 / 4095, abs=1e-4)
        assert not hasattr(leader, "send_action")


# --------------------------------------------------------------------------------------------- calibration
MIDDLE = {1: 2100, 2: 1900, 3: 2000, 4: 2050, 5: 1200, 6: 1500}
SWEEP = {1: (900, 3300), 2: (700, 3100), 3: (1000, 3200), 4: (800, 3000), 6: (1400, 2900)}


def answers(emu, sweep=SWEEP, middle=MIDDLE):
    """input() as a person at the arm would answer it: pose the middle, then sweep each joint and press Enter."""
    prompts = []

    def answer(prompt):
        prompts.append(prompt)
        if len(prompts) == 1:
            for servo_id, steps in middle.items():
                emu.set_position(servo_id, steps)
            return ""
        for phase in (0, 1):  # each extreme held until the arm has polled it twice
            for servo_id, extremes in sweep.items():
                emu.set_position(servo_id, extremes[phase])
            emu.wait_for_instructions(len(emu.instructions("SYNC_READ")) + 2, "SYNC_READ")
        return ""

    return answer, prompts


def test_interactive_calibration_of_a_leader(emu, tmp_path):
    answer, prompts = answers(emu)
    printed = []
    leader = SO101Leader(config(emu, tmp_path, arm_id="new"))
    with leader.connect(calibrate=True, input_fn=answer, print_fn=printed.append):
        cal = leader.calibration
        assert "middle of its range" in prompts[0] and len(prompts) == 2
        assert "Move all joints except 'wrist_roll'" in printed[0]
        offsets = {i: MIDDLE[i] - 2047 for i in IDS}
        assert [c.homing_offset for c in cal.values()] == [offsets[i] for i in IDS]
        for servo_id, (lo, hi) in SWEEP.items():  # the sweep was made (and recorded) in the homed frame
            name = so101.JOINT_NAMES[servo_id - 1]
            assert (cal[name].range_min, cal[name].range_max) == (lo, hi)
        assert (cal["wrist_roll"].range_min, cal["wrist_roll"].range_max) == (0, 4095)
        assert so101.load_calibration(tmp_path / "new.json") == cal  # LeRobot's file
        assert leader.read_calibration() == cal  # and the servos'
        emu.servo(1).actual = 2100.0  # the shaft back at the middle pose (2100 before homing) reads 2047
        assert emu.position(1) == 2047
    assert emu.all_torque_off()


def test_calibration_refuses_a_joint_at_the_encoder_wrap(emu, tmp_path):
    answer, _ = answers(emu, middle={**MIDDLE, 4: 4095})
    with pytest.raises(CalibrationError, match=r"wrist_flex \(servo 4\) reads 4095.*does not fit Homing_Offset"):
        SO101Leader(config(emu, tmp_path, arm_id="new")).connect(calibrate=True, input_fn=answer, print_fn=print)
    assert not (tmp_path / "new.json").exists() and emu.all_torque_off()


def test_calibration_refuses_joints_that_did_not_move(emu, tmp_path):
    answer, _ = answers(emu, sweep={k: v for k, v in SWEEP.items() if k != 3})
    with pytest.raises(CalibrationError, match=r"no motion recorded on \['elbow_flex'\]"):
        SO101Follower(config(emu, tmp_path, arm_id="new")).connect(calibrate=True, input_fn=answer, print_fn=print)
    assert not (tmp_path / "new.json").exists() and emu.all_torque_off()


def test_a_calibrated_follower_goes_stiff(emu, tmp_path):
    answer, _ = answers(emu)
    with SO101Follower(config(emu, tmp_path, arm_id="new")).connect(calibrate=True, input_fn=answer, print_fn=print):
        assert all(emu.torque_enabled(i) for i in IDS)
    assert emu.all_torque_off()
