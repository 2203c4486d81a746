"""A pseudo-terminal bus of emulated Feetech STS3215 servos, for tests and for trying clients without an arm.

    with FeetechEmulator(ids=range(1, 7)) as emu:
        bus = FeetechBus(emu.port)              # or LeRobot's FeetechMotorsBus(emu.port, ...), any serial client
        emu.set_position(3, 1000)               # move a joint by hand (a leader arm, torque off)
        emu.inject(2, "bad_checksum", count=1)  # the next reply of servo 2 is corrupted

From a shell: ``python -m jaxact.hw.emulator --ids 1-6 --link /tmp/so101`` serves until Ctrl-C.

Each servo has the STS3215 register file: EEPROM (addresses 0..39 and the factory bytes 80..86) kept over a
:meth:`FeetechEmulator.power_cycle` only when written while Lock = 0, SRAM reset at power-on, read-only bytes
that ignore writes; the homing offset (Present = Actual - Homing_Offset, wrapped to 0..4095 while Phase bit 4 is
0), goal clamping to Min/Max_Position_Limit, motion toward the goal under Goal_Velocity (or 3400 step/s) and
Acceleration x 100 step/s^2 (time scaled by ``time_scale``), Torque_Enable (128: offset calibration), health
(voltage, temperature, Status and the error byte; overload, overcurrent and angle-sensor faults latch, cut
torque and are cleared only by a power cycle) and faults injected per servo and per reply.

The framing mirrors the real receivers: resync on ``FF FF``, packets with a bad checksum are dropped silently,
instructions to absent ids get no reply, broadcast instructions get none either except PING and SYNC_READ, and a
servo hears nothing when the host's baud rate (read from the pty's termios; 1 Mbps until a client sets another)
differs from its own Baud_Rate. Needs only the standard library (and pyserial through :mod:`jaxact.hw.feetech`).
"""

from __future__ import annotations

import argparse
import array
import collections
import dataclasses
import errno
import math
import os
import select
import signal
import sys
import termios
import threading
import time
import tty
from collections.abc import Iterable, Mapping

from jaxact.hw import feetech as ft

MAX_VELOCITY_STEPS_S = 3400.0  # no-load speed of an STS3215 at 7.4 V (~50 rpm)
MAX_ACCELERATION_STEPS_S2 = 254 * 100.0  # Acceleration = 0 means "no limit": the largest settable value
FAULT_KINDS = ("silent", "bad_checksum", "garbage", "late", "truncated")
LATCHING_ERRORS = ft.ERROR_OVERLOAD | ft.ERROR_OVERCURRENT | ft.ERROR_ANGLE_SENSOR
_REG = ft.CONTROL_TABLE
_FACTORY = range(80, 87)
_FIELDS = {name: (reg.address, reg.size, reg.sign_bit) for name, reg in _REG.items()}


def _default_registers(servo_id: int, model_number: int, firmware: tuple[int, int]) -> bytearray:
    """STS3215 defaults at power-on (EEPROM as shipped)."""
    regs = bytearray(256)

    def put(name: str, value: int) -> None:
        reg = _REG[name]
        regs[reg.address:reg.address + reg.size] = ft.encode_value(reg, value)

    regs[0], regs[1] = firmware
    for name, value in (
        ("Model_Number", model_number), ("ID", servo_id), ("Baud_Rate", 0), ("Return_Delay_Time", 250),
        ("Response_Status_Level", 1), ("Min_Position_Limit", 0), ("Max_Position_Limit", 4095),
        ("Max_Temperature_Limit", 70), ("Max_Voltage_Limit", 80), ("Min_Voltage_Limit", 40),
        ("Max_Torque_Limit", 1000), ("Phase", 0), ("Unloading_Condition", 44), ("LED_Alarm_Condition", 47),
        ("P_Coefficient", 32), ("D_Coefficient", 32), ("I_Coefficient", 0), ("Minimum_Startup_Force", 16),
        ("CW_Dead_Zone", 1), ("CCW_Dead_Zone", 1), ("Protection_Current", 500), ("Angular_Resolution", 1),
        ("Homing_Offset", 0), ("Operating_Mode", 0), ("Protective_Torque", 20), ("Protection_Time", 200),
        ("Overload_Torque", 80), ("Velocity_closed_loop_P_proportional_coefficient", 10),
        ("Over_Current_Protection_Time", 200), ("Velocity_closed_loop_I_integral_coefficient", 200),
        ("Moving_Velocity_Threshold", 2), ("DTs", 32), ("Velocity_Unit_factor", 1), ("Hts", 0),
        ("Maximum_Velocity_Limit", 254), ("Maximum_Acceleration", 254), ("Acceleration_Multiplier", 0),
    ):
        put(name, value)
    return regs


@dataclasses.dataclass
class FaultPlan:
    """An injected reply fault: ``kind`` (one of FAULT_KINDS), how many replies it still hits (None: all)."""

    kind: str
    remaining: int | None = None
    delay_s: float = 0.05  # "late": how long after the request the reply leaves
    garbage: bytes = b"\x00\xff\x13\xfe\x55"  # "garbage": bytes sent before the reply
    after: int = 0  # replies that pass untouched before the fault starts


@dataclasses.dataclass(frozen=True)
class LoggedInstruction:
    """One decoded instruction the emulator received (``time_s`` on the host's monotonic clock)."""

    time_s: float
    servo_id: int
    instruction: int
    params: bytes

    @property
    def name(self) -> str:
        return ft.INSTRUCTION_NAMES.get(self.instruction, f"0x{self.instruction:02X}")


class EmulatedServo:
    """One STS3215: register file, shaft position, motion, health and faults. Times are simulated seconds."""

    def __init__(self, servo_id: int, *, model_number: int = 777, firmware: tuple[int, int] = (3, 10),
                 position: int = 2048, voltage_dv: int = 74, temperature_c: int = 30):
        self.defaults = _default_registers(servo_id, model_number, firmware)
        self.eeprom = bytearray(self.defaults)  # what survives a power cycle
        self.regs = bytearray(self.defaults)
        self.actual = float(position)  # shaft position in encoder steps (unwrapped)
        self.velocity = 0.0  # step/s, present frame
        self.voltage_dv = voltage_dv
        self.temperature_c = temperature_c
        self.latched_errors = 0
        self.faults: list[FaultPlan] = []
        self.obstacle: float | None = None  # a stop the shaft cannot pass (in the present frame)
        self.stall_s = 0.0
        self.overload_after_s = 0.5
        self.registered: tuple[int, bytes] | None = None  # REG_WRITE buffer
        self.time_s = 0.0
        self._power_on()

    # -- registers -----------------------------------------------------------------------------------
    def get(self, name: str) -> int:
        address, size, sign_bit = _FIELDS[name]
        raw = self.regs[address] if size == 1 else self.regs[address] | (self.regs[address + 1] << 8)
        if sign_bit is not None and raw >> sign_bit & 1:
            return -(raw & ((1 << sign_bit) - 1))
        return raw if sign_bit is None else raw & ((1 << sign_bit) - 1)

    def put(self, name: str, value: int) -> None:
        address, size, sign_bit = _FIELDS[name]
        if sign_bit is not None:
            value = ft.encode_sign_magnitude(value, sign_bit)
        self.regs[address] = value & 0xFF
        if size == 2:
            self.regs[address + 1] = (value >> 8) & 0xFF

    @property
    def servo_id(self) -> int:
        return self.regs[_REG["ID"].address]

    @property
    def baudrate(self) -> int:
        return ft.BAUD_RATE_CODES.get(self.regs[_REG["Baud_Rate"].address], 0)

    def _power_on(self) -> None:
        self.regs = bytearray(self.defaults)
        self.regs[:ft.EEPROM_END] = self.eeprom[:ft.EEPROM_END]
        self.regs[_FACTORY.start:_FACTORY.stop] = self.eeprom[_FACTORY.start:_FACTORY.stop]
        self.put("Torque_Limit", self.get("Max_Torque_Limit"))
        self.put("Lock", 1)
        self.put("Torque_Enable", 0)
        self.latched_errors = 0
        self.velocity = 0.0
        self.stall_s = 0.0
        self.registered = None
        self.put("Goal_Position", self.present_position())

    def power_cycle(self) -> None:
        self._power_on()

    # -- position frames -----------------------------------------------------------------------------
    def _full_angle(self) -> bool:
        return bool(self.regs[_REG["Phase"].address] & 0x10)

    def _present_float(self) -> float:
        p = self.actual - self.get("Homing_Offset")
        return p if self._full_angle() else p % 4096.0

    def present_position(self) -> int:
        p = int(round(self._present_float()))
        return p if self._full_angle() else p % 4096

    def set_present(self, present: float) -> None:
        """Move the shaft (by hand) so that Present_Position reads ``present``."""
        self.actual += float(present) - self._present_float()
        self.velocity = 0.0

    def goal_in_limits(self) -> float:
        goal = float(self.get("Goal_Position"))
        lo, hi = self.get("Min_Position_Limit"), self.get("Max_Position_Limit")
        if lo or hi:  # both 0: multi-turn mode, no limits
            goal = min(max(goal, lo), hi)
        return goal

    # -- health --------------------------------------------------------------------------------------
    def error_bits(self) -> int:
        bits = self.latched_errors
        if not self.get("Min_Voltage_Limit") <= self.voltage_dv <= self.get("Max_Voltage_Limit"):
            bits |= ft.ERROR_VOLTAGE
        if self.temperature_c > self.get("Max_Temperature_Limit"):
            bits |= ft.ERROR_OVERHEAT
        return bits

    def latch(self, bits: int) -> None:
        self.latched_errors |= bits & LATCHING_ERRORS
        self._apply_unloading()

    def _apply_unloading(self) -> None:
        if self.error_bits() & self.regs[_REG["Unloading_Condition"].address]:
            self.put("Torque_Enable", 0)
            self.velocity = 0.0

    def torque_enabled(self) -> bool:
        return self.regs[_REG["Torque_Enable"].address] == 1

    # -- motion --------------------------------------------------------------------------------------
    def advance(self, time_s: float) -> None:
        """Integrate the motion up to simulated time ``time_s`` (1 ms substeps, at most 20 000 per call)."""
        dt_total = time_s - self.time_s
        self.time_s = time_s
        if dt_total <= 0:
            return
        self._apply_unloading()
        if not self.torque_enabled() or self.get("Operating_Mode") != 0:
            self.velocity = 0.0
            self.stall_s = 0.0
            return
        goal = self.goal_in_limits()
        vmax = abs(self.get("Goal_Velocity")) or MAX_VELOCITY_STEPS_S
        acc = self.regs[_REG["Acceleration"].address] * 100.0 or MAX_ACCELERATION_STEPS_S2
        p = self._present_float()
        start = p
        steps = min(20_000, max(1, math.ceil(dt_total / 0.001)))
        h = dt_total / steps
        v = self.velocity
        blocked = False
        arrive_speed = math.sqrt(acc) + acc * h  # braking speed within half a step of the goal
        for _ in range(steps):
            dist = goal - p
            if abs(dist) < 0.5 and abs(v) <= arrive_speed:
                p, v = goal, 0.0
                break
            v_want = math.copysign(min(vmax, math.sqrt(2.0 * acc * abs(dist))), dist)
            v += max(-acc * h, min(acc * h, v_want - v))
            p_next = p + v * h
            if (goal - p_next) * dist < 0:  # passed the goal
                p_next, v = goal, 0.0
            if self.obstacle is not None and (p - self.obstacle) * (p_next - self.obstacle) <= 0 \
                    and p_next != self.obstacle:
                p_next, v, blocked = self.obstacle, 0.0, True
            elif self.obstacle is not None and p == self.obstacle and (goal - p) * (p_next - p) > 0:
                p_next, v, blocked = p, 0.0, True
            p = p_next
        self.actual += p - start
        self.velocity = v
        if blocked and abs(goal - p) > 20:
            self.stall_s += dt_total
            if self.stall_s >= self.overload_after_s:
                self.latch(ft.ERROR_OVERLOAD)
        else:
            self.stall_s = 0.0

    def refresh_status(self) -> None:
        """Write the live values (position, velocity, load, voltage, temperature, Status, Moving)."""
        self.put("Present_Position", self.present_position())
        velocity = int(round(self.velocity))
        self.put("Present_Velocity", max(-32767, min(32767, velocity)))
        error = self.goal_in_limits() - self._present_float() if self.torque_enabled() else 0.0
        # a load proxy (0.1 % of full duty): proportional to the tracking error, full while pushing a stop
        load = math.copysign(1000, error) if self.stall_s > 0 else max(-1000.0, min(1000.0, 2.0 * error))
        load = int(load)
        self.put("Present_Load", load)
        self.put("Present_Current", max(-32767, min(32767, int(abs(load) * 1.5))))
        self.regs[_REG["Present_Voltage"].address] = max(0, min(255, self.voltage_dv))
        self.regs[_REG["Present_Temperature"].address] = max(0, min(255, self.temperature_c))
        self.regs[_REG["Status"].address] = self.error_bits()
        moving = self.torque_enabled() and (abs(self.velocity) > 0 or abs(error) >= 0.5)
        self.regs[_REG["Moving"].address] = int(moving)

    # -- writes --------------------------------------------------------------------------------------
    def write(self, address: int, data: bytes) -> None:
        """A WRITE / SYNC_WRITE / ACTION as the servo applies it."""
        unlocked = self.regs[_REG["Lock"].address] == 0
        for offset, byte in enumerate(data):
            addr = address + offset
            if addr > 255:
                break
            reg = ft.REGISTER_AT.get(addr)
            if addr < 5 or 56 <= addr <= 79 or (reg is not None and not reg.writable):
                continue  # read-only bytes ignore writes
            self.regs[addr] = byte
            if unlocked and (addr < ft.EEPROM_END or addr in _FACTORY):
                self.eeprom[addr] = byte
        torque_address = _REG["Torque_Enable"].address
        if address <= torque_address < address + len(data):
            value = self.regs[torque_address]
            if value == 128:  # offset calibration: the current position reads 2048
                encoder = int(round(self.actual)) % 4096
                self.put("Homing_Offset", max(-2047, min(2047, encoder - 2048)))
                self.put("Torque_Enable", 0)
            elif value and self.error_bits() & self.regs[_REG["Unloading_Condition"].address]:
                self.put("Torque_Enable", 0)  # a latched fault keeps torque off until power-off
            elif value:
                self.put("Torque_Enable", 1)


class FeetechEmulator:
    """A bus of emulated STS3215 servos served on a pseudo-terminal (``port``), in a background thread.

    ``ids``: the servos on the bus; ``model_numbers`` / ``firmwares``: per-id overrides (default 777, (3, 10));
    ``positions``: initial Present_Position per id (default 2048); ``time_scale``: simulated seconds per real
    second (motion and overload timers; 10 makes everything ten times faster); ``timing``: when True, each reply
    leaves after its wire time at the servo's baud rate plus Return_Delay_Time x 2 us (default False: at once);
    ``link``: also expose the port under this path (a symlink).
    """

    def __init__(self, ids: Iterable[int] = range(1, 7), *, model_numbers: Mapping[int, int] | None = None,
                 firmwares: Mapping[int, tuple[int, int]] | None = None,
                 positions: Mapping[int, int] | None = None, time_scale: float = 1.0, timing: bool = False,
                 link: str | os.PathLike | None = None, voltage_dv: int = 74):
        self.time_scale = float(time_scale)
        self.timing = timing
        self.link = None if link is None else os.fspath(link)
        model_numbers, firmwares, positions = model_numbers or {}, firmwares or {}, positions or {}
        self.servos: dict[int, EmulatedServo] = {}
        for servo_id in ids:
            self.servos[int(servo_id)] = EmulatedServo(
                int(servo_id), model_number=model_numbers.get(servo_id, 777),
                firmware=tuple(firmwares.get(servo_id, (3, 10))), position=positions.get(servo_id, 2048),
                voltage_dv=voltage_dv)
        self.log: list[LoggedInstruction] = []
        self.garbage_received = 0  # bytes skipped while looking for a header
        self.bad_packets = 0  # instruction packets dropped for their checksum
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._out: collections.deque[tuple[float, bytes]] = collections.deque()
        self._thread: threading.Thread | None = None
        self._running = False
        self._t0 = time.monotonic()
        self.port: str | None = None
        self._master = self._slave = None

    # -- lifecycle -----------------------------------------------------------------------------------
    def start(self) -> FeetechEmulator:
        if self._thread is not None:
            return self
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        if hasattr(termios, "B1000000"):  # a client that sets no speed talks at the servos' 1 Mbps
            attrs = termios.tcgetattr(self._slave)
            attrs[4] = attrs[5] = termios.B1000000
            termios.tcsetattr(self._slave, termios.TCSANOW, attrs)
        self.port = os.ttyname(self._slave)
        if self.link:
            if os.path.islink(self.link):
                os.unlink(self.link)
            os.symlink(self.port, self.link)
        self._wake_r, self._wake_w = os.pipe()
        self._running = True
        self._thread = threading.Thread(target=self._serve, name="feetech-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._thread is None:
            return
        self._running = False
        os.write(self._wake_w, b"x")
        self._thread.join(timeout=2.0)
        self._thread = None
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        if self.link and os.path.islink(self.link) and os.readlink(self.link) == self.port:
            os.unlink(self.link)

    def __enter__(self) -> FeetechEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- clock ---------------------------------------------------------------------------------------
    def sim_time_s(self) -> float:
        return (time.monotonic() - self._t0) * self.time_scale

    def _update(self) -> None:
        now = self.sim_time_s()
        for servo in self.servos.values():
            servo.advance(now)

    # -- test-facing API -----------------------------------------------------------------------------
    def servo(self, servo_id: int) -> EmulatedServo:
        return self.servos[servo_id]

    def register(self, servo_id: int, name: str) -> int:
        """A register's current value (the live values refreshed first)."""
        with self._lock:
            self._update()
            servo = self.servos[servo_id]
            servo.refresh_status()
            return servo.get(name)

    def set_register(self, servo_id: int, name: str, value: int, *, persist: bool = False) -> None:
        """Set a register behind the bus's back (``persist``: also in the EEPROM image)."""
        with self._lock:
            servo = self.servos[servo_id]
            servo.put(name, value)
            if persist:
                reg = _REG[name]
                servo.eeprom[reg.address:reg.address + reg.size] = servo.regs[reg.address:reg.address + reg.size]

    def position(self, servo_id: int) -> int:
        """Present_Position of a servo (offset-corrected steps)."""
        return self.register(servo_id, "Present_Position")

    def set_position(self, servo_id: int, present: float) -> None:
        """Move a joint by hand so that it reads ``present`` (a torque-on servo then drives back to its goal)."""
        with self._lock:
            self._update()
            self.servos[servo_id].set_present(present)
            self._changed.notify_all()

    def torque_enabled(self, servo_id: int) -> bool:
        with self._lock:
            self._update()
            self.servos[servo_id]._apply_unloading()
            return self.servos[servo_id].torque_enabled()

    def all_torque_off(self) -> bool:
        return not any(self.torque_enabled(i) for i in self.servos)

    def set_voltage(self, servo_id: int, voltage_dv: int) -> None:
        with self._lock:
            self.servos[servo_id].voltage_dv = int(voltage_dv)

    def set_temperature(self, servo_id: int, temperature_c: int) -> None:
        with self._lock:
            self.servos[servo_id].temperature_c = int(temperature_c)
            self.servos[servo_id]._apply_unloading()

    def inject_error(self, servo_id: int, bits: int) -> None:
        """Raise error bits: overload / overcurrent / angle sensor latch (torque cut per Unloading_Condition)
        until :meth:`power_cycle`; voltage and temperature follow :meth:`set_voltage` / :meth:`set_temperature`."""
        with self._lock:
            self._update()
            self.servos[servo_id].latch(bits)

    def obstruct(self, servo_id: int, at_steps: float | None, *, overload_after_s: float = 0.5) -> None:
        """Put a hard stop at ``at_steps`` (present frame): pushing into it for ``overload_after_s`` simulated
        seconds trips the (latching) overload protection. None removes it."""
        with self._lock:
            self._update()
            servo = self.servos[servo_id]
            servo.obstacle = None if at_steps is None else float(at_steps)
            servo.overload_after_s = overload_after_s
            servo.stall_s = 0.0

    def inject(self, servo_id: int, kind: str, *, count: int | None = None, after: int = 0, delay_s: float = 0.05,
               garbage: bytes = b"\x00\xff\x13\xfe\x55") -> None:
        """Fault ``count`` replies of a servo (None: every reply until :meth:`clear_faults`), starting after
        ``after`` untouched ones: ``silent`` (the servo executes but does not answer), ``bad_checksum``,
        ``garbage`` (bytes before the reply), ``late`` (the reply leaves ``delay_s`` real seconds after the
        request; replies queued behind it wait), ``truncated``."""
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault {kind!r}; expected one of {FAULT_KINDS}")
        with self._lock:
            self.servos[servo_id].faults.append(FaultPlan(kind, count, delay_s, bytes(garbage), after))

    def clear_faults(self, servo_id: int | None = None) -> None:
        with self._lock:
            for i, servo in self.servos.items():
                if servo_id is None or i == servo_id:
                    servo.faults.clear()

    def power_cycle(self, servo_id: int | None = None) -> None:
        """Power off and on: SRAM defaults, EEPROM as last written unlocked, latched faults cleared."""
        with self._lock:
            self._update()
            for i, servo in self.servos.items():
                if servo_id is None or i == servo_id:
                    servo.power_cycle()

    def instructions(self, name: str | None = None) -> list[LoggedInstruction]:
        with self._lock:
            return [entry for entry in self.log if name is None or entry.name == name]

    def wait_for_instructions(self, count: int, name: str | None = None, timeout_s: float = 2.0) -> None:
        """Block until at least ``count`` instructions (of that name) have been received in total."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while len([e for e in self.log if name is None or e.name == name]) < count:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"emulator: fewer than {count} {name or 'instructions'} within {timeout_s} s")
                self._changed.wait(remaining)

    # -- serving -------------------------------------------------------------------------------------
    def _host_baudrate(self) -> int | None:
        try:
            if sys.platform.startswith("linux"):
                import fcntl

                buf = array.array("i", [0] * 64)
                fcntl.ioctl(self._slave, 0x802C542A, buf)  # TCGETS2: c_ispeed / c_ospeed
                return buf[10] or None
        except OSError:
            pass
        return None  # unknown: every servo hears the host

    def _serve(self) -> None:
        parser = ft.PacketParser(status=False)
        while self._running:
            with self._lock:
                now = time.monotonic()
                while self._out and self._out[0][0] <= now:
                    _, data = self._out.popleft()
                    try:
                        os.write(self._master, data)
                    except OSError:
                        pass
                wait = min(0.05, max(0.0, self._out[0][0] - now)) if self._out else 0.05
            ready, _, _ = select.select([self._master, self._wake_r], [], [], wait)
            if self._wake_r in ready:
                os.read(self._wake_r, 64)
            if self._master not in ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError as error:
                if error.errno in (errno.EIO, errno.EAGAIN):
                    time.sleep(0.001)
                    continue
                raise
            baudrate = self._host_baudrate()
            with self._lock:
                parser.feed(data)
                while True:
                    packet = parser.next()
                    if packet is None:
                        break
                    if isinstance(packet, ft.BadPacket):
                        self.bad_packets += 1
                        continue
                    self._handle(packet, baudrate)
                self.garbage_received = parser.skipped_bytes
                self._changed.notify_all()

    def _hears(self, servo: EmulatedServo, host_baudrate: int | None) -> bool:
        return host_baudrate is None or host_baudrate == servo.baudrate

    def _queue_reply(self, servo: EmulatedServo, error: int, data: bytes, request_time: float) -> None:
        packet = ft.status_packet(servo.servo_id, error, data)
        send_at = request_time
        if self.timing:
            send_at += len(packet) * ft.BITS_PER_BYTE / max(servo.baudrate, 1) \
                + servo.regs[_REG["Return_Delay_Time"].address] * 2e-6
        for plan in list(servo.faults):
            if plan.after > 0:
                plan.after -= 1
                continue
            if plan.kind == "silent":
                packet = b""
            elif plan.kind == "bad_checksum" and packet:
                packet = packet[:-1] + bytes(((packet[-1] ^ 0x5A) or 1,))
            elif plan.kind == "garbage":
                packet = plan.garbage + packet
            elif plan.kind == "late":
                send_at = request_time + plan.delay_s
            elif plan.kind == "truncated" and packet:
                packet = packet[:max(1, len(packet) // 2)]
            if plan.remaining is not None:
                plan.remaining -= 1
                if plan.remaining <= 0:
                    servo.faults.remove(plan)
        if packet:
            if self._out:
                send_at = max(send_at, self._out[-1][0])
            self._out.append((send_at, packet))

    def _handle(self, packet: ft.Packet, host_baudrate: int | None) -> None:
        now = time.monotonic()
        self.log.append(LoggedInstruction(now, packet.servo_id, packet.code, packet.params))
        sim_now = self.sim_time_s()
        instruction, params = packet.code, packet.params
        broadcast = packet.servo_id == ft.BROADCAST_ID
        if broadcast:
            targets = [s for _, s in sorted(self.servos.items())]
        else:
            targets = [s for s in self.servos.values() if s.servo_id == packet.servo_id]
        targets = [s for s in targets if self._hears(s, host_baudrate)]
        for servo in targets:  # each servo integrates its own motion up to now (lazily)
            servo.advance(sim_now)
        if instruction in (ft.READ, ft.SYNC_READ):
            for servo in targets:
                servo.refresh_status()

        def reply_level_ok(servo: EmulatedServo) -> bool:
            return servo.regs[_REG["Response_Status_Level"].address] >= 1

        if instruction == ft.PING:
            for servo in targets:
                self._queue_reply(servo, servo.error_bits(), b"", now)
        elif instruction == ft.READ and len(params) == 2 and not broadcast:
            address, length = params
            for servo in targets:
                self._queue_reply(servo, servo.error_bits(), bytes(servo.regs[address:address + length]), now)
        elif instruction in (ft.WRITE, ft.REG_WRITE) and len(params) >= 2:
            address, data = params[0], params[1:]
            for servo in targets:
                old_baud = servo.regs[_REG["Baud_Rate"].address]
                if instruction == ft.WRITE:
                    servo.write(address, data)
                else:
                    servo.registered = (address, bytes(data))
                if not broadcast and reply_level_ok(servo):
                    # The reply leaves from the old id at the old baud rate; the changes apply after it.
                    new_id, new_baud = servo.servo_id, servo.regs[_REG["Baud_Rate"].address]
                    servo.regs[_REG["ID"].address] = packet.servo_id
                    servo.regs[_REG["Baud_Rate"].address] = old_baud
                    self._queue_reply(servo, servo.error_bits(), b"", now)
                    servo.regs[_REG["ID"].address] = new_id
                    servo.regs[_REG["Baud_Rate"].address] = new_baud
        elif instruction == ft.ACTION:
            for servo in targets:
                if servo.registered is not None:
                    servo.write(*servo.registered)
                    servo.registered = None
                if not broadcast and reply_level_ok(servo):
                    self._queue_reply(servo, servo.error_bits(), b"", now)
        elif instruction == ft.SYNC_WRITE and broadcast and len(params) >= 2:
            address, length = params[0], params[1]
            body = params[2:]
            for start in range(0, len(body) - length, length + 1):
                servo_id, data = body[start], body[start + 1:start + 1 + length]
                for servo in targets:
                    if servo.servo_id == servo_id:
                        servo.write(address, data)
        elif instruction == ft.SYNC_READ and broadcast and len(params) >= 2:
            address, length = params[0], params[1]
            by_id = {s.servo_id: s for s in targets}
            for servo_id in params[2:]:
                servo = by_id.get(servo_id)
                if servo is not None:
                    self._queue_reply(servo, servo.error_bits(), bytes(servo.regs[address:address + length]), now)
        for servo in targets:
            servo._apply_unloading()


# ----------------------------------------------------------------------------------------------------- CLI
def _parse_ids(text: str) -> list[int]:
    ids: list[int] = []
    for part in text.split(","):
        if "-" in part:
            lo, hi = part.split("-")
            ids.extend(range(int(lo), int(hi) + 1))
        elif part:
            ids.append(int(part))
    return ids


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m jaxact.hw.emulator",
                                     description="Serve a bus of emulated Feetech STS3215 servos on a pty.")
    parser.add_argument("--ids", default="1-6", help="servo ids, e.g. 1-6 or 1,2,5 (default 1-6)")
    parser.add_argument("--link", help="also expose the port under this path (a symlink)")
    parser.add_argument("--time-scale", type=float, default=1.0, help="simulated seconds per real second")
    parser.add_argument("--timing", action="store_true", help="delay replies by wire time + Return_Delay_Time")
    args = parser.parse_args(argv)
    emulator = FeetechEmulator(_parse_ids(args.ids), time_scale=args.time_scale, timing=args.timing, link=args.link)
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    with emulator:
        print(f"Feetech STS3215 emulator: servos {sorted(emulator.servos)} on {emulator.port}"
              + (f" (linked as {emulator.link})" if emulator.link else "") + "; Ctrl-C stops", flush=True)
        while not stop.wait(0.5):
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
