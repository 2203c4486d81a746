"""The SO-101 follower and leader arms on a Feetech STS3215 bus, in LeRobot's units and calibration files.

    config = ArmConfig(port="/dev/ttyACM0", arm_id="my_follower", max_relative_target=10.0)
    with SO101Follower(config) as arm:              # handshake, calibration check, configure, goal := present,
        state = arm.read_positions()                # torque on; (6,) float32: degrees x5, gripper 0..100
        sent = arm.send_action(state + delta)       # clamped to the calibrated range and max_relative_target
    # leaving the block (normally, on an exception, on SIGINT/SIGTERM, at interpreter exit) switches torque off

    with SO101Leader(ArmConfig(port="/dev/ttyACM1", arm_id="my_leader")) as leader:   # torque stays off
        action = leader.read_positions()

Units are LeRobot 0.6's (``MotorNormMode.DEGREES`` for the arm joints, ``RANGE_0_100`` for the gripper, computed
by :mod:`jaxact.so101` exactly as LeRobot does), so recordings and policies carry over. Calibration files are
LeRobot's JSON (``<calibration_dir>/<arm_id>.json``; default directory LeRobot's), read and written byte for byte;
:meth:`calibrate` is LeRobot's procedure (homing at the middle of the range, then the range of motion of every
joint but the wrist roll).

Safety, always on: Goal_Position := Present_Position before torque goes on; goals clamped to the calibrated range;
a per-tick ``max_relative_target`` (LeRobot's semantics: per-joint cap on goal - present, in LeRobot units);
health polled every ``health_period_s`` (the Status error bits, temperature, voltage) besides the error byte of
every reply; any bus fault or health fault switches torque off on every servo (a broadcast, then one
acknowledged write per servo) and raises the error, which names the servo, the register and the fault; after
that the arm refuses to move until reconnected.
"""

from __future__ import annotations

import atexit
import dataclasses
import logging
import signal
import threading
import time
import weakref
from collections.abc import Callable, Mapping

import numpy as np

from jaxact import so101
from jaxact.hw import feetech as ft
from jaxact.so101 import CalibrationError, MotorCalibration, NormMode

logger = logging.getLogger(__name__)

JOINT_IDS = tuple(so101.MOTOR_IDS[name] for name in so101.JOINT_NAMES)
_HALF_TURN = so101.SERVO_MAX_STEP // 2  # 2047: where LeRobot's homing puts the middle pose


@dataclasses.dataclass(frozen=True)
class ArmConfig:
    """Settings of one SO-101 arm (follower or leader).

    ``arm_id`` names the calibration file (LeRobot's robot / teleoperator ``id``); ``calibration_dir`` None is
    LeRobot's default folder. ``max_relative_target``: None, a float for every joint, or {joint: float} naming
    every joint (LeRobot units per tick). ``health_period_s``: seconds between health polls (0: every tick).
    ``max_temperature_c``: stop at or above this temperature (the servo's own limit is 70 C).
    ``min_voltage_dv`` / ``max_voltage_dv``: optional stop thresholds in 0.1 V (the servo's Min/Max_Voltage_Limit
    raise its voltage error bit in any case). The PID and gripper limits are LeRobot's (written only where the
    servo holds another value). ``handle_signals``: SIGINT / SIGTERM end the program through the torque-off path.
    """

    port: str
    arm_id: str | None = None
    calibration_dir: str | None = None
    baudrate: int = ft.DEFAULT_BAUDRATE
    max_relative_target: float | Mapping[str, float] | None = None
    read_retries: int = 2
    latency_margin_s: float = 0.02
    health_period_s: float = 0.5
    max_temperature_c: int = 65
    min_voltage_dv: int | None = None
    max_voltage_dv: int | None = None
    position_p_coefficient: int = 16
    position_i_coefficient: int = 0
    position_d_coefficient: int = 32
    gripper_max_torque: int = 500
    gripper_protection_current: int = 250
    gripper_overload_torque: int = 25
    acceleration: int = 254
    disable_torque_on_exit: bool = True
    handle_signals: bool = True

    def __post_init__(self):
        cap = self.max_relative_target
        if cap is not None:
            if isinstance(cap, Mapping):
                if set(cap) != set(so101.JOINT_NAMES):
                    raise ValueError(f"ArmConfig.max_relative_target: keys {sorted(cap)} must be the joints "
                                     f"{list(so101.JOINT_NAMES)}")
                values = list(cap.values())
            else:
                values = [cap]
            if any(isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 for v in values):
                raise ValueError(f"ArmConfig.max_relative_target: expected positive numbers, got {cap!r}")
        if self.health_period_s < 0:
            raise ValueError(f"ArmConfig.health_period_s: expected >= 0, got {self.health_period_s}")

    def relative_caps(self) -> np.ndarray | None:
        """max_relative_target as a (6,) array in joint order, or None."""
        cap = self.max_relative_target
        if cap is None:
            return None
        if isinstance(cap, Mapping):
            return np.array([float(cap[name]) for name in so101.JOINT_NAMES])
        return np.full(so101.NUM_JOINTS, float(cap))


class ArmFaultError(ft.FeetechError):
    """A health check failed (temperature, voltage, Status bits): names the servo, the register and the fault."""


class ArmStoppedError(RuntimeError):
    """The arm was stopped after a fault and refuses to move until it is connected again."""


@dataclasses.dataclass(frozen=True)
class Health:
    """One health poll, per joint in joint order: voltage (0.1 V), temperature (C), Status bits, load (0.1 %)."""

    voltage_dv: tuple[int, ...]
    temperature_c: tuple[int, ...]
    status: tuple[int, ...]
    load: tuple[int, ...]


def _close_at_exit(ref: weakref.ref) -> None:
    arm = ref()
    if arm is not None and arm.is_connected:
        logger.warning("%s still connected at interpreter exit: disconnecting (torque off)", arm)
        arm.disconnect()


class _SO101Arm:
    """What the follower and leader share: bus, handshake, calibration, reading, safety stop."""

    leader = False

    def __init__(self, config: ArmConfig):
        self.config = config
        self.calibration_path = so101.calibration_path(config.arm_id, leader=self.leader,
                                                       calibration_dir=config.calibration_dir)
        self.calibration: dict[str, MotorCalibration] | None = None
        self.bus: ft.FeetechBus | None = None
        self._lock = threading.RLock()
        self._stopped_by: BaseException | None = None
        self._last_present: np.ndarray | None = None
        self._present_fresh = False
        self._last_health_s = -np.inf
        self._previous_handlers: dict[int, object] = {}
        self._stopping = False  # inside a torque-off: signals must not cut it short
        self._atexit_registered = False
        self._limits: np.ndarray | None = None  # (6, 2) calibrated range in LeRobot units

    def __repr__(self) -> str:
        return f"{type(self).__name__}(port={self.config.port!r}, arm_id={self.config.arm_id!r})"

    @property
    def is_connected(self) -> bool:
        return self.bus is not None and self.bus.is_open

    # -- connection ----------------------------------------------------------------------------------
    def connect(self, *, calibrate: bool = False, input_fn: Callable[[str], str] = input,
                print_fn: Callable[..., None] = print) -> _SO101Arm:
        """Open the bus, check the six servos (ids 1..6, model 777, same firmware), load the calibration file
        and bring the servos in line with it, configure them, and (follower) switch torque on holding the present
        pose. Without a calibration file: runs :meth:`calibrate` when ``calibrate`` is True, else raises
        :class:`CalibrationError` naming the missing file."""
        if self.is_connected:
            return self
        names = {so101.MOTOR_IDS[name]: name for name in so101.JOINT_NAMES}
        self.bus = ft.FeetechBus(self.config.port, self.config.baudrate, retries=self.config.read_retries,
                                 latency_margin_s=self.config.latency_margin_s, servo_names=names)
        self._stopped_by = None
        try:
            self.bus.check_servos(JOINT_IDS, model_number=so101.SERVO_MODEL_NUMBER)
            if self.calibration_path.is_file():
                self.calibration = so101.load_calibration(self.calibration_path)
                self._sync_calibration_to_servos()
            elif calibrate:
                self.calibrate(input_fn=input_fn, print_fn=print_fn)
            else:
                raise CalibrationError(f"{self.calibration_path}: no calibration file for {self}; connect with "
                                       "calibrate=True (or call calibrate()) to make one")
            self._set_limits()
            self._configure()
        except BaseException:
            self._close(torque_off=True)
            raise
        self._install_exit_paths()
        return self

    def __enter__(self):
        return self.connect()

    def __exit__(self, exc_type, exc, tb) -> None:
        self.disconnect()

    def disconnect(self) -> None:
        """Torque off (always for the leader; for the follower unless ``disable_torque_on_exit`` is False),
        close the bus, restore the signal handlers. Idempotent."""
        self._restore_signal_handlers()
        self._close(torque_off=self.leader or self.config.disable_torque_on_exit)

    def _close(self, *, torque_off: bool) -> None:
        with self._lock:
            if self.bus is None:
                return
            try:
                if torque_off and self.bus.is_open:
                    failed = self.torque_off()
                    if failed:
                        logger.error("%s: torque off not confirmed on %s", self, failed)
            finally:
                self.bus.close()
                self.bus = None

    def _install_exit_paths(self) -> None:
        if not self._atexit_registered:
            atexit.register(_close_at_exit, weakref.ref(self))
            self._atexit_registered = True
        if not self.config.handle_signals or threading.current_thread() is not threading.main_thread():
            return
        for signum in (signal.SIGINT, signal.SIGTERM):
            self._previous_handlers[signum] = signal.getsignal(signum)
            signal.signal(signum, self._on_signal)

    def _on_signal(self, signum, frame) -> None:
        # Unwind to the caller's `with` / finally (or to atexit): the torque-off path runs there, outside any bus
        # transaction. SIGINT keeps its usual KeyboardInterrupt; SIGTERM becomes SystemExit.
        if self._stopping:
            logger.warning("%s: signal %s received while switching torque off: finishing that first", self,
                           signal.Signals(signum).name)
            return
        logger.warning("%s: signal %s received: stopping (torque off)", self, signal.Signals(signum).name)
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise SystemExit(128 + signum)

    def _restore_signal_handlers(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for signum, handler in self._previous_handlers.items():
            if signal.getsignal(signum) == self._on_signal:
                signal.signal(signum, handler)
        self._previous_handlers.clear()

    def _require_bus(self) -> ft.FeetechBus:
        if self.bus is None or not self.bus.is_open:
            raise ArmStoppedError(f"{self} is not connected")
        if self._stopped_by is not None:
            raise ArmStoppedError(f"{self} was stopped (torque off) after: {self._stopped_by}; reconnect to go on")
        return self.bus

    # -- torque --------------------------------------------------------------------------------------
    def torque_off(self) -> list[str]:
        """Torque off on every servo: a broadcast write (reaches servos whose replies are lost), then an
        acknowledged write per servo (a reply with error bits or a bad checksum still shows the servo took it).
        Returns the joints whose torque off could not be confirmed."""
        bus = self.bus
        if bus is None:
            return list(so101.JOINT_NAMES)
        failed = []
        with self._lock:
            stopping, self._stopping = self._stopping, True
            try:
                self._torque_off_each(bus, failed)
            finally:
                self._stopping = stopping
        return failed

    def _torque_off_each(self, bus: ft.FeetechBus, failed: list[str]) -> None:
        try:
            bus.broadcast_write("Torque_Enable", 0)
        except ft.FeetechError as error:
            logger.error("%s: broadcast torque off failed: %s", self, error)
        for name, servo_id in zip(so101.JOINT_NAMES, JOINT_IDS):
            try:
                bus.write(servo_id, "Torque_Enable", 0)
            except (ft.FeetechServoError, ft.FeetechChecksumError):
                pass  # the servo answered (with a fault, or a garbled reply): it took the write
            except ft.FeetechError as error:
                failed.append(name)
                logger.error("%s: torque off of %s not confirmed: %s", self, name, error)

    def _safe_stop(self, error: BaseException) -> None:
        """After a fault: torque off everywhere, remember why, annotate the error."""
        self._stopped_by = error
        failed = self.torque_off()
        note = f"{self}: safe stop: torque switched off on every servo"
        if failed:
            note = f"{self}: safe stop: torque off NOT confirmed on {', '.join(failed)} (broadcast off sent)"
        if hasattr(error, "add_note"):
            error.add_note(note)
        logger.error("%s (%s)", error, note)

    def _guarded(self, operation: Callable[[], object]):
        with self._lock:
            self._require_bus()
            try:
                return operation()
            except ft.FeetechError as error:
                self._safe_stop(error)
                raise

    # -- calibration ---------------------------------------------------------------------------------
    def read_calibration(self) -> dict[str, MotorCalibration]:
        """What the servos hold (Homing_Offset, Min/Max_Position_Limit), as a calibration; drive_mode is not
        stored on the servo and reads back as the file's (0 without one), as LeRobot does."""
        bus = self.bus
        out = {}
        for name, servo_id in zip(so101.JOINT_NAMES, JOINT_IDS):
            drive_mode = self.calibration[name].drive_mode if self.calibration else 0
            out[name] = MotorCalibration(
                id=servo_id, drive_mode=drive_mode, homing_offset=bus.read(servo_id, "Homing_Offset"),
                range_min=bus.read(servo_id, "Min_Position_Limit"), range_max=bus.read(servo_id, "Max_Position_Limit"))
        return out

    def _write_calibration_to_servos(self, calibration: Mapping[str, MotorCalibration]) -> None:
        bus = self.bus
        for servo_id in JOINT_IDS:  # torque off and EEPROM unlocked, so the values persist
            bus.write(servo_id, "Torque_Enable", 0)
            bus.write(servo_id, "Lock", 0)
        for name, servo_id in zip(so101.JOINT_NAMES, JOINT_IDS):
            cal = calibration[name]
            bus.write(servo_id, "Homing_Offset", cal.homing_offset)
            bus.write(servo_id, "Min_Position_Limit", cal.range_min)
            bus.write(servo_id, "Max_Position_Limit", cal.range_max)

    def _sync_calibration_to_servos(self) -> None:
        on_servos = self.read_calibration()
        differs = [name for name in so101.JOINT_NAMES
                   if dataclasses.replace(on_servos[name], drive_mode=0)
                   != dataclasses.replace(self.calibration[name], drive_mode=0)]
        if differs:
            logger.warning("%s: the servos' calibration differs from %s on %s: writing the file's values",
                           self, self.calibration_path, differs)
            self._write_calibration_to_servos(self.calibration)

    def calibrate(self, *, input_fn: Callable[[str], str] = input, print_fn: Callable[..., None] = print,
                  poll_s: float = 0.02) -> dict[str, MotorCalibration]:
        """LeRobot's calibration: torque off; the user puts the arm in the middle of its range and presses
        Enter (homing: Homing_Offset = position - 2047, so that pose reads 2047); then the user moves every joint
        but the wrist roll through its whole range and presses Enter while the positions are polled every
        ``poll_s`` (the wrist roll gets the full turn 0..4095). Writes the result to the servos and to
        ``calibration_path`` (LeRobot's JSON), and returns it. ``input_fn`` answers the two prompts (the second
        one runs in a thread while the joints are polled)."""
        bus = self.bus
        if bus is None:
            raise ArmStoppedError(f"{self} is not connected")
        for servo_id in JOINT_IDS:
            bus.write(servo_id, "Torque_Enable", 0)
            bus.write(servo_id, "Lock", 0)
            bus.write(servo_id, "Operating_Mode", 0)
        input_fn(f"Move {self} to the middle of its range of motion and press ENTER...")
        for servo_id in JOINT_IDS:  # reset: no offset, full range
            bus.write(servo_id, "Homing_Offset", 0)
            bus.write(servo_id, "Min_Position_Limit", 0)
            bus.write(servo_id, "Max_Position_Limit", so101.SERVO_MAX_STEP)
        raw = bus.sync_read("Present_Position", JOINT_IDS)
        offsets = {}
        for name, servo_id in zip(so101.JOINT_NAMES, JOINT_IDS):
            offset = raw[servo_id] - _HALF_TURN
            if abs(offset) > 2047:
                raise CalibrationError(
                    f"{self}: {name} (servo {servo_id}) reads {raw[servo_id]} at the middle pose: its homing offset "
                    f"{offset} does not fit Homing_Offset (-2047..2047); the joint sits at the encoder's wrap, so "
                    "move it a little away from there (or re-seat its horn) and calibrate again")
            offsets[name] = offset
        for name, servo_id in zip(so101.JOINT_NAMES, JOINT_IDS):
            bus.write(servo_id, "Homing_Offset", offsets[name])

        recorded = [n for n in so101.JOINT_NAMES if n != so101.FULL_TURN_JOINT]
        recorded_ids = [so101.MOTOR_IDS[n] for n in recorded]
        print_fn(f"Move all joints except '{so101.FULL_TURN_JOINT}' sequentially through their entire ranges of "
                 "motion.\nRecording positions. Press ENTER to stop...")
        done = threading.Event()

        def wait_for_enter():
            try:
                input_fn("")
            finally:
                done.set()

        waiter = threading.Thread(target=wait_for_enter, name="calibration-input", daemon=True)
        positions = bus.sync_read("Present_Position", recorded_ids, retries=5)
        mins, maxes = dict(positions), dict(positions)
        waiter.start()
        while True:
            finished = done.wait(poll_s)
            positions = bus.sync_read("Present_Position", recorded_ids, retries=5)
            for servo_id, value in positions.items():
                mins[servo_id] = min(mins[servo_id], value)
                maxes[servo_id] = max(maxes[servo_id], value)
            if finished:
                break
        still = [n for n, i in zip(recorded, recorded_ids) if mins[i] == maxes[i]]
        if still:
            raise CalibrationError(f"{self}: no motion recorded on {still} (min == max); move every joint through "
                                   "its range before pressing ENTER")
        calibration = {}
        for name, servo_id in zip(so101.JOINT_NAMES, JOINT_IDS):
            if name == so101.FULL_TURN_JOINT:
                lo, hi = 0, so101.SERVO_MAX_STEP
            else:
                lo, hi = mins[servo_id], maxes[servo_id]
            calibration[name] = MotorCalibration(id=servo_id, drive_mode=0, homing_offset=offsets[name],
                                                 range_min=lo, range_max=hi)
        self._write_calibration_to_servos(calibration)
        so101.save_calibration(self.calibration_path, calibration)
        self.calibration = calibration
        self._set_limits()
        print_fn(f"Calibration saved to {self.calibration_path}")
        return calibration

    def _set_limits(self) -> None:
        self._limits = np.array([so101.unit_limits(self.calibration[n], so101.NORM_MODES[n])
                                 for n in so101.JOINT_NAMES])

    # -- configuration -------------------------------------------------------------------------------
    def _settings(self, name: str) -> list[tuple[str, int]]:
        settings = [("Return_Delay_Time", 0), ("Maximum_Acceleration", 254), ("Acceleration", self.config.acceleration),
                    ("Operating_Mode", 0)]
        if not self.leader:
            settings += [("P_Coefficient", self.config.position_p_coefficient),
                         ("I_Coefficient", self.config.position_i_coefficient),
                         ("D_Coefficient", self.config.position_d_coefficient)]
            if name == so101.GRIPPER_JOINT:
                settings += [("Max_Torque_Limit", self.config.gripper_max_torque),
                             ("Torque_Limit", self.config.gripper_max_torque),
                             ("Protection_Current", self.config.gripper_protection_current),
                             ("Overload_Torque", self.config.gripper_overload_torque)]
        return settings

    def _configure(self) -> None:
        """Torque off and unlocked; write each setting only where the servo holds another value (EEPROM wear);
        clear Phase bit 4 (single-turn positions 0..4095); then the follower holds its pose and goes stiff."""
        bus = self.bus
        for servo_id in JOINT_IDS:
            bus.write(servo_id, "Torque_Enable", 0)
            bus.write(servo_id, "Lock", 0)
        for name, servo_id in zip(so101.JOINT_NAMES, JOINT_IDS):
            for register, value in self._settings(name):
                if bus.read(servo_id, register) != value:
                    bus.write(servo_id, register, value)
            phase = bus.read(servo_id, "Phase")
            if phase & 0x10:
                bus.write(servo_id, "Phase", phase & ~0x10)
        bus.return_delay_s = 2e-6 * max(bus.read(i, "Return_Delay_Time") for i in JOINT_IDS)
        if not self.leader:
            self._torque_on_holding_pose()

    def _torque_on_holding_pose(self) -> None:
        bus = self.bus
        present = bus.sync_read("Present_Position", JOINT_IDS)
        bus.sync_write("Goal_Position", present)
        echoed = bus.sync_read("Goal_Position", JOINT_IDS)
        if echoed != present:
            raise ft.FeetechError(f"{self}: Goal_Position did not take the present position before torque on "
                                  f"(wrote {present}, read {echoed}); torque stays off", port=bus.port,
                                  register="Goal_Position", fault="goal not aligned")
        for servo_id in JOINT_IDS:
            bus.write(servo_id, "Torque_Enable", 1)
            bus.write(servo_id, "Lock", 1)

    # -- reading -------------------------------------------------------------------------------------
    def steps_to_units(self, steps: Mapping[int, int]) -> np.ndarray:
        """{servo id: steps} -> (6,) float32 LeRobot units, joint order (LeRobot's normalisation)."""
        return np.array([so101.steps_to_units(steps[so101.MOTOR_IDS[n]], self.calibration[n], so101.NORM_MODES[n])
                         for n in so101.JOINT_NAMES], np.float32)

    def units_to_steps(self, units) -> dict[int, int]:
        """(6,) LeRobot units -> {servo id: steps}, clamped to each joint's calibrated range."""
        out = {}
        for n, value in zip(so101.JOINT_NAMES, np.asarray(units, np.float64)):
            cal = self.calibration[n]
            steps = so101.units_to_steps(float(value), cal, so101.NORM_MODES[n])
            out[so101.MOTOR_IDS[n]] = min(max(steps, cal.range_min), cal.range_max)
        return out

    def read_positions(self) -> np.ndarray:
        """One sync read of Present_Position: (6,) float32 in LeRobot units (degrees x5, gripper 0..100)."""
        def read():
            self._maybe_check_health()
            steps = self.bus.sync_read("Present_Position", JOINT_IDS)
            units = self.steps_to_units(steps)
            self._last_present, self._present_fresh = units, True
            return units.copy()
        return self._guarded(read)

    def get_observation(self) -> dict[str, float]:
        """LeRobot's ``{"shoulder_pan.pos": ..., "gripper.pos": ...}`` (floats)."""
        return dict(zip(so101.MOTOR_FEATURE_NAMES, map(float, self.read_positions())))

    def check_health(self) -> Health:
        """Poll load, voltage, temperature and Status of every servo (one sync read of addresses 60..65); raise
        :class:`ArmFaultError` (after a safe stop) on a fault."""
        return self._guarded(self._check_health)

    def _maybe_check_health(self) -> None:
        if time.monotonic() - self._last_health_s >= self.config.health_period_s:
            self._check_health()

    def _check_health(self) -> Health:
        bus = self.bus
        block = bus.sync_read_raw(60, 6, JOINT_IDS)  # load (2), voltage, temperature, (64), Status
        self._last_health_s = time.monotonic()
        load = tuple(ft.decode_value("Present_Load", block[i][0:2]) for i in JOINT_IDS)
        voltage = tuple(block[i][2] for i in JOINT_IDS)
        temperature = tuple(block[i][3] for i in JOINT_IDS)
        status = tuple(block[i][5] for i in JOINT_IDS)
        health = Health(voltage, temperature, status, load)
        cfg = self.config
        for name, servo_id, v, t, s in zip(so101.JOINT_NAMES, JOINT_IDS, voltage, temperature, status):
            problem = None
            if s:
                problem = ("Status", f"status bits 0x{s:02X}: {', '.join(ft.describe_error_bits(s))}")
            elif t >= cfg.max_temperature_c:
                problem = ("Present_Temperature", f"temperature {t} C >= the {cfg.max_temperature_c} C limit")
            elif cfg.min_voltage_dv is not None and v < cfg.min_voltage_dv:
                problem = ("Present_Voltage", f"voltage {v / 10:.1f} V < {cfg.min_voltage_dv / 10:.1f} V")
            elif cfg.max_voltage_dv is not None and v > cfg.max_voltage_dv:
                problem = ("Present_Voltage", f"voltage {v / 10:.1f} V > {cfg.max_voltage_dv / 10:.1f} V")
            if problem:
                register, fault = problem
                raise ArmFaultError(f"servo {servo_id} ({name}) on {bus.port}: health check: {register}: {fault}",
                                    port=bus.port, servo_id=servo_id, servo_name=name, register=register,
                                    fault=fault)
        return health


class SO101Follower(_SO101Arm):
    """The SO-101 follower: stiff, commanded through :meth:`send_action`. Calibration file default:
    ``<LeRobot calibration root>/robots/so_follower/<arm_id>.json``."""

    leader = False

    def send_action(self, action) -> np.ndarray:
        """Command goal positions: ``action`` (6,) in LeRobot units (or LeRobot's ``{"<joint>.pos": value}``).
        Clamped to the calibrated range, then to ``present +- max_relative_target`` (present: this tick's
        :meth:`read_positions`, else one extra sync read), then one sync write of Goal_Position. Returns the goal
        actually sent, (6,) float32. Non-finite values raise ValueError and send nothing."""
        if isinstance(action, Mapping):
            missing = [k for k in so101.MOTOR_FEATURE_NAMES if k not in action]
            if missing:
                raise ValueError(f"send_action: missing {missing}; expected the keys {list(so101.MOTOR_FEATURE_NAMES)}")
            action = [action[k] for k in so101.MOTOR_FEATURE_NAMES]
        goal = so101.check_lerobot_units(action, name="send_action: action").astype(np.float64)
        if goal.shape != (so101.NUM_JOINTS,):
            raise ValueError(f"send_action: expected one action of shape ({so101.NUM_JOINTS},), got {goal.shape}")

        def send():
            self._maybe_check_health()
            lo, hi = self._limits[:, 0], self._limits[:, 1]
            target = np.clip(goal, lo, hi)
            caps = self.config.relative_caps()
            if caps is not None:
                if self._present_fresh and self._last_present is not None:
                    present = self._last_present.astype(np.float64)
                else:
                    present = self.steps_to_units(self.bus.sync_read("Present_Position", JOINT_IDS)).astype(np.float64)
                target = np.clip(present + np.clip(target - present, -caps, caps), lo, hi)
            self.bus.sync_write("Goal_Position", self.units_to_steps(target))
            self._present_fresh = False
            return target.astype(np.float32)
        return self._guarded(send)


class SO101Leader(_SO101Arm):
    """The SO-101 leader (teleoperator): torque always off, moved by hand, read with :meth:`read_positions`.
    Calibration file default: ``<LeRobot calibration root>/teleoperators/so_leader/<arm_id>.json``."""

    leader = True

    def get_action(self) -> dict[str, float]:
        """LeRobot's teleoperator ``get_action()``: ``{"shoulder_pan.pos": ..., ...}``."""
        return self.get_observation()
