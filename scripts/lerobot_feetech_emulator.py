"""LeRobot's own Feetech stack driving jaxact's STS3215 emulator: the emulator's compatibility check.

Run it with a Python that has ``lerobot[feetech]`` 0.6.x (LeRobot needs Python >= 3.12 and torch; its motor code
needs only the feetech extra's packages besides what ``lerobot.utils`` imports: torch, draccus, huggingface-hub)::

    python scripts/lerobot_feetech_emulator.py                     # prints what LeRobot sees, checks it
    python scripts/lerobot_feetech_emulator.py --write-fixtures tests/hw/fixtures

It starts :class:`jaxact.hw.emulator.FeetechEmulator` in a process of its own (standard library only, so jaxact
itself needs not be installed there: the repository root goes on ``sys.path``) and drives it with LeRobot's ``FeetechMotorsBus``
(the real ``scservo_sdk`` and pyserial underneath): connect with the handshake, ping, broadcast ping, read,
write, calibration registers, torque, moving the servos with sync writes and following them with sync reads; then
LeRobot's ``SO101Leader.calibrate()`` (its interactive routine, answered by this script while it moves the
emulated joints) and ``SO101Follower`` (connect, observe, act, disconnect with torque off). It ends with LeRobot's
known gap: its sync read does not report a servo's error byte (jaxact's bus does).

``--write-fixtures DIR`` also saves what LeRobot produced, for jaxact's tests: the calibration JSON LeRobot wrote
(``lerobot_so101_leader_calibration.json``) and LeRobot's normalisation of a grid of raw positions under a few
calibrations (``lerobot_normalization.json``).
"""

from __future__ import annotations

import argparse
import builtins
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from multiprocessing.managers import BaseManager  # noqa: E402

from jaxact.hw.emulator import FeetechEmulator  # noqa: E402


class ServedEmulator(FeetechEmulator):
    """The emulator with accessors for what a proxy cannot reach (attributes)."""

    def start(self) -> None:  # the proxy cannot send the emulator itself back
        super().start()

    def get_port(self) -> str:
        return self.port

    def counters(self) -> tuple[int, int, int]:
        return len(self.log), self.garbage_received, self.bad_packets


class EmulatorProcess(BaseManager):
    """Runs the emulator in a process of its own: the SDK polls the port in a busy loop, which would otherwise
    share one GIL with the emulator's thread (and, on a loaded machine, outlast the SDK's 50 ms timeout)."""


EmulatorProcess.register("Emulator", ServedEmulator)

JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")


def check(condition: bool, what: str) -> None:
    print(("  ok    " if condition else "  FAIL  ") + what)
    if not condition:
        raise SystemExit(f"check failed: {what}")


def motors():
    from lerobot.motors import Motor, MotorNormMode

    return {name: Motor(i + 1, "sts3215", MotorNormMode.RANGE_0_100 if name == "gripper" else MotorNormMode.DEGREES)
            for i, name in enumerate(JOINTS)}


def bus_tour(emu) -> None:
    from lerobot.motors import MotorCalibration
    from lerobot.motors.feetech import FeetechMotorsBus

    print("\n== LeRobot FeetechMotorsBus on", emu.port)
    calibration = {name: MotorCalibration(id=i + 1, drive_mode=0, homing_offset=0, range_min=500, range_max=3500)
                   for i, name in enumerate(JOINTS)}
    bus = FeetechMotorsBus(port=emu.port, motors=motors(), calibration=calibration)
    t0 = time.perf_counter()
    bus.connect()  # opens the port at 1 Mbps, pings every id, checks model numbers and firmware
    print(f"connect (handshake) took {(time.perf_counter() - t0) * 1e3:.1f} ms")
    check(bus.is_connected, "connected with the handshake")
    models = {name: bus.ping(name) for name in JOINTS}
    print("ping ->", models)
    check(all(m == 777 for m in models.values()), "every servo answers PING with model number 777")
    found = bus.broadcast_ping()
    print("broadcast_ping ->", found)
    check(found == {i: 777 for i in range(1, 7)}, "broadcast ping finds ids 1..6")
    print("firmware ->", bus._read_firmware_version(bus.ids))
    print("raw Present_Position ->", bus.sync_read("Present_Position", normalize=False))

    bus.write_calibration(calibration)  # Homing_Offset, Min/Max_Position_Limit on every servo
    read_back = bus.read_calibration()
    print("read_calibration ->", read_back["shoulder_pan"])
    check(bus.is_calibrated, "calibration written and read back (is_calibrated)")

    bus.configure_motors()  # Return_Delay_Time 0, Maximum_Acceleration / Acceleration 254, Phase bit 4
    check(emu.register(1, "Return_Delay_Time") == 0 and emu.register(1, "Acceleration") == 254,
          "configure_motors wrote Return_Delay_Time = 0 and Acceleration = 254")
    bus.write("Goal_Position", "shoulder_pan", bus.read("Present_Position", "shoulder_pan"))
    bus.enable_torque()
    check(all(emu.torque_enabled(i) for i in range(1, 7)), "enable_torque switched torque on (emulator view)")

    goals = {"shoulder_pan": 20.0, "shoulder_lift": -15.0, "elbow_flex": 10.0, "wrist_flex": -5.0,
             "wrist_roll": 30.0, "gripper": 60.0}
    bus.sync_write("Goal_Position", goals)
    print("sync_write Goal_Position ->", goals)
    for _ in range(50):
        time.sleep(0.02)
        if not any(bus.sync_read("Moving", normalize=False).values()):
            break
    present = bus.sync_read("Present_Position")
    print("sync_read Present_Position ->", {k: round(v, 3) for k, v in present.items()})
    check(all(abs(present[k] - goals[k]) < 0.2 for k in goals), "every servo moved to its goal (within a step)")
    single = bus.read("Present_Position", "gripper")
    print("read gripper Present_Position ->", round(single, 3))
    bus.disconnect()  # torque off (Torque_Enable 0, Lock 0) then close
    check(emu.all_torque_off(), "disconnect left torque off on every servo")


def leader_calibration(emu, calibration_dir: Path) -> Path:
    import lerobot.motors.motors_bus as motors_bus
    from lerobot.teleoperators.so_leader import SO101Leader, SO101LeaderConfig

    print("\n== LeRobot SO101Leader.calibrate() on the emulator (prompts answered by this script)")
    emu.power_cycle()
    leader = SO101Leader(SO101LeaderConfig(port=emu.port, id="emulated_leader", calibration_dir=calibration_dir))
    middle = {1: 2100, 2: 1900, 3: 2000, 4: 2050, 5: 2047, 6: 1500}
    sweep = {1: (900, 3300), 2: (700, 3100), 3: (1000, 3200), 4: (800, 3000), 6: (1400, 2900)}
    steps = iter(["lows", "highs", "done"])

    def fake_input(prompt: str = "") -> str:
        print(f"  [prompt] {prompt.strip()}")
        for servo_id, present in middle.items():  # the user holds the arm at the middle of its range
            emu.set_position(servo_id, present)
        return ""

    def fake_enter_pressed() -> bool:  # each poll of record_ranges_of_motion: the user moves the joints
        step = next(steps, "done")
        for servo_id, (lo, hi) in sweep.items():
            if step == "lows":
                emu.set_position(servo_id, lo)
            elif step == "highs":
                emu.set_position(servo_id, hi)
        return step == "done"

    original_input, original_enter = builtins.input, motors_bus.enter_pressed
    builtins.input, motors_bus.enter_pressed = fake_input, fake_enter_pressed
    try:
        leader.connect(calibrate=True)
    finally:
        builtins.input, motors_bus.enter_pressed = original_input, original_enter
    print("calibration ->", {k: (v.homing_offset, v.range_min, v.range_max) for k, v in leader.calibration.items()})
    check(leader.calibration["shoulder_pan"].homing_offset == 2100 - 2047, "homing offset = middle - 2047")
    check(leader.calibration["wrist_roll"].range_min == 0 and leader.calibration["wrist_roll"].range_max == 4095,
          "wrist_roll gets the full turn")
    action = leader.get_action()
    print("get_action ->", {k: round(v, 3) for k, v in action.items()})
    leader.disconnect()
    check(emu.all_torque_off(), "leader left torque off")
    return leader.calibration_fpath


def follower_session(emu, calibration_file: Path, calibration_dir: Path) -> None:
    from lerobot.robots.so_follower import SO101Follower, SO101FollowerConfig

    print("\n== LeRobot SO101Follower with that calibration file")
    shutil.copy(calibration_file, calibration_dir / "emulated_follower.json")
    robot = SO101Follower(SO101FollowerConfig(port=emu.port, id="emulated_follower", calibration_dir=calibration_dir,
                                              max_relative_target=5.0))
    n_before = emu.counters()[0]
    t0 = time.perf_counter()
    robot.connect(calibrate=False)
    print(f"connect took {(time.perf_counter() - t0) * 1e3:.1f} ms, {emu.counters()[0] - n_before} instructions")
    check(all(emu.torque_enabled(i) for i in range(1, 7)), "SO101Follower.connect left torque on")
    first = robot.get_observation()
    for _ in range(100):  # LeRobot switched torque on without Goal_Position := Present_Position first
        time.sleep(0.02)
        if not any(robot.bus.sync_read("Moving", normalize=False).values()):
            break
    obs = robot.get_observation()
    jump = max(abs(obs[k] - first[k]) for k in obs)
    print(f"after connect the arm moved on its own by up to {jump:.1f} (degrees / gripper %): torque went on with "
          "the Goal_Position the servos held from before (jaxact's arm writes Goal_Position := Present_Position "
          "first)")
    print("get_observation ->", {k: round(v, 3) for k, v in obs.items()})
    target = {k: v + 20.0 for k, v in obs.items()}
    sent = robot.send_action(target)
    print("send_action(+20) -> sent", {k: round(v, 3) for k, v in sent.items()}, "(max_relative_target = 5)")
    check(all(abs(sent[k] - obs[k] - 5.0) < 1e-6 for k in obs), "LeRobot capped every step at +5")
    durations = []
    for _ in range(100):
        t = time.perf_counter()
        robot.get_observation()
        durations.append(time.perf_counter() - t)
    durations.sort()
    print(f"get_observation over the emulator: median {durations[50] * 1e3:.2f} ms, max {durations[-1] * 1e3:.2f} ms")
    robot.disconnect()
    check(emu.all_torque_off(), "SO101Follower.disconnect switched torque off")


def error_byte_gap(emu) -> None:
    from lerobot.motors import MotorCalibration
    from lerobot.motors.feetech import FeetechMotorsBus

    from jaxact.hw.feetech import FeetechBus, FeetechServoError

    print("\n== an overload latched on servo 3: what each bus reports")
    emu.power_cycle()
    emu.inject_error(3, 0x20)
    calibration = {name: MotorCalibration(id=i + 1, drive_mode=0, homing_offset=0, range_min=0, range_max=4095)
                   for i, name in enumerate(JOINTS)}
    bus = FeetechMotorsBus(port=emu.port, motors=motors(), calibration=calibration)
    bus.connect(handshake=False)
    values = bus.sync_read("Present_Position", normalize=False)
    print("LeRobot sync_read ->", values, "(no exception: the error byte is dropped)")
    try:
        bus.read("Present_Position", "elbow_flex", normalize=False)
        print("LeRobot read -> no exception")
    except RuntimeError as error:
        print("LeRobot read -> RuntimeError:", str(error).strip().splitlines()[-1])
    bus.disconnect(disable_torque=False)
    with FeetechBus(emu.port) as ours:
        try:
            ours.sync_read("Present_Position", range(1, 7))
            check(False, "jaxact's sync_read reports the overload")
        except FeetechServoError as error:
            print("jaxact FeetechBus.sync_read -> FeetechServoError:", error)
            check(error.servo_id == 3 and error.faults == ["overload error"], "jaxact's sync_read reports the overload")
    emu.power_cycle()


def normalization_cases() -> dict:
    """LeRobot's own _normalize / _unnormalize on a grid of values, one motor per norm mode, as a fixture."""
    from lerobot.motors import Motor, MotorCalibration, MotorNormMode
    from lerobot.motors.feetech import FeetechMotorsBus

    modes = {1: MotorNormMode.DEGREES, 2: MotorNormMode.RANGE_0_100, 3: MotorNormMode.RANGE_M100_100}
    calibrations = [
        {"homing_offset": 0, "range_min": 500, "range_max": 3500, "drive_mode": 0},
        {"homing_offset": -1024, "range_min": 757, "range_max": 3255, "drive_mode": 0},
        {"homing_offset": 31, "range_min": 1012, "range_max": 2934, "drive_mode": 1},
        {"homing_offset": 0, "range_min": 0, "range_max": 4095, "drive_mode": 0},
        {"homing_offset": 5, "range_min": 2047, "range_max": 2050, "drive_mode": 0},
    ]
    raws = [0, 1, 499, 500, 757, 1000, 1500, 2047, 2048, 2049, 2113, 2999, 3255, 3500, 3501, 4095]
    units = [-200.0, -180.0, -100.0, -90.5, -33.3, -10.0, -0.04, 0.0, 0.04, 4.2198, 10.0, 33.3, 50.0, 99.9, 100.0,
             180.0, 250.0]
    cases = []
    for cal_fields in calibrations:
        bus = FeetechMotorsBus(port="/dev/null", motors={f"m{i}": Motor(i, "sts3215", mode) for i, mode in modes.items()},
                               calibration={f"m{i}": MotorCalibration(id=i, **cal_fields) for i in modes})
        for raw in raws:
            out = bus._normalize(dict.fromkeys(modes, raw))
            cases.append({"calibration": cal_fields, "direction": "normalize", "input": raw,
                          "output": {modes[i].value: out[i] for i in modes}})
        for value in units:
            out = bus._unnormalize(dict.fromkeys(modes, value))
            cases.append({"calibration": cal_fields, "direction": "unnormalize", "input": value,
                          "output": {modes[i].value: out[i] for i in modes}})
    import lerobot

    return {"lerobot_version": lerobot.__version__, "cases": cases}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--write-fixtures", type=Path, help="save LeRobot's calibration JSON and normalisation here")
    args = parser.parse_args()
    import lerobot

    print(f"lerobot {lerobot.__version__}, python {sys.version.split()[0]}")
    work = Path(tempfile.mkdtemp(prefix="lerobot_emulator_"))
    try:
        with EmulatorProcess() as process:
            emu = process.Emulator(ids=range(1, 7), time_scale=5.0)
            emu.start()
            emu.port = emu.get_port()
            bus_tour(emu)
            calibration_file = leader_calibration(emu, work)
            print(f"LeRobot wrote {calibration_file}:")
            print(calibration_file.read_text())
            follower_session(emu, calibration_file, work)
            error_byte_gap(emu)
            decoded, skipped, dropped = emu.counters()
            print(f"\nthe emulator decoded {decoded} instructions, skipped {skipped} stray bytes, dropped {dropped} "
                  "bad packets")
            emu.stop()
        if args.write_fixtures:
            args.write_fixtures.mkdir(parents=True, exist_ok=True)
            shutil.copy(calibration_file, args.write_fixtures / "lerobot_so101_leader_calibration.json")
            (args.write_fixtures / "lerobot_normalization.json").write_text(
                json.dumps(normalization_cases()) + "\n")
            print("fixtures written to", args.write_fixtures)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print("\nall checks passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
