"""The Feetech STS3215 serial bus ("SCS/STS protocol 0"): packets, the control table, and a safe bus driver.

Wire format (both directions)::

    FF FF | ID | LEN | INSTR (host -> servo) or ERROR (servo -> host) | params... | CHK
    LEN = len(params) + 2        CHK = ~(ID + LEN + INSTR/ERROR + sum(params)) & 0xFF

Multi-byte registers are little-endian; some are sign-magnitude (a sign bit, not two's complement): bit 15 for
positions and velocities, bit 11 for Homing_Offset, bit 10 for Present_Load (:data:`CONTROL_TABLE`).

:class:`FeetechBus` differs from LeRobot's bus on purpose: the error byte of every status packet is checked (each
sync-read reply too), timeouts come from the wire time plus a margin instead of a flat 50 ms, retries are bounded
and only follow communication failures (never a servo's error status), the input buffer is cleared before each
transaction and drained after a failed one (a late reply cannot be taken for the next one's), one bus owns a port
(a lock per bus, an exclusive flock on the device, and one open bus per port in the process), and every error
names the port, the servo, the register and the fault.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence

import serial

# ------------------------------------------------------------------------------------------------ constants
HEADER = b"\xff\xff"
BROADCAST_ID = 0xFE
MAX_SERVO_ID = 0xFD  # the highest id a status packet may carry (the SDK rejects more)
MAX_PACKET_LEN = 250  # the SDK's TXPACKET_MAX_LEN / RXPACKET_MAX_LEN (LEN field bound)
DEFAULT_BAUDRATE = 1_000_000

PING = 0x01
READ = 0x02
WRITE = 0x03
REG_WRITE = 0x04
ACTION = 0x05
SYNC_READ = 0x82
SYNC_WRITE = 0x83
INSTRUCTION_NAMES = {PING: "PING", READ: "READ", WRITE: "WRITE", REG_WRITE: "REG_WRITE", ACTION: "ACTION",
                     SYNC_READ: "SYNC_READ", SYNC_WRITE: "SYNC_WRITE"}

# Error byte of a status packet (and the Status register, address 65): bit -> fault.
ERROR_VOLTAGE = 0x01
ERROR_ANGLE_SENSOR = 0x02
ERROR_OVERHEAT = 0x04
ERROR_OVERCURRENT = 0x08
ERROR_OVERLOAD = 0x20
ERROR_BITS = {
    ERROR_VOLTAGE: "input voltage error",
    ERROR_ANGLE_SENSOR: "angle sensor error",
    ERROR_OVERHEAT: "overheat error",
    ERROR_OVERCURRENT: "overcurrent error",
    ERROR_OVERLOAD: "overload error",
}

# Baud_Rate register codes (Feetech's SDKs; LeRobot's table differs from code 5 on, but only ever writes 0).
BAUD_RATE_CODES = {0: 1_000_000, 1: 500_000, 2: 250_000, 3: 128_000, 4: 115_200, 5: 76_800, 6: 57_600, 7: 38_400}
BITS_PER_BYTE = 10  # 8N1


def describe_error_bits(error: int) -> list[str]:
    """The faults set in a status error byte, e.g. ``0x21`` -> ``["input voltage error", "overload error"]``."""
    faults = [name for bit, name in ERROR_BITS.items() if error & bit]
    unknown = error & ~sum(ERROR_BITS) & 0xFF
    if unknown:
        faults.append(f"unknown error bits 0x{unknown:02X}")
    return faults


# ------------------------------------------------------------------------------------------ control table
@dataclasses.dataclass(frozen=True)
class Register:
    """One entry of the control table: name, address, size in bytes, memory area and sign bit (or None).

    Areas: ``"eeprom"`` (kept over power cycles when written with Lock = 0), ``"sram"`` (reset at power-on),
    ``"readonly"``, ``"factory"`` (writable factory settings above address 80).
    """

    name: str
    address: int
    size: int
    area: str
    sign_bit: int | None = None

    @property
    def writable(self) -> bool:
        return self.area != "readonly"

    @property
    def max_raw(self) -> int:
        return (1 << (8 * self.size)) - 1


def _table(*rows: tuple) -> dict[str, Register]:
    return {row[0]: Register(*row) for row in rows}


# STS3215 / STS-SMS series control table, LeRobot's names ("STS_SMS_SERIES_CONTROL_TABLE") and addresses.
CONTROL_TABLE: dict[str, Register] = _table(
    ("Firmware_Major_Version", 0, 1, "readonly"),
    ("Firmware_Minor_Version", 1, 1, "readonly"),
    ("Model_Number", 3, 2, "readonly"),
    ("ID", 5, 1, "eeprom"),
    ("Baud_Rate", 6, 1, "eeprom"),
    ("Return_Delay_Time", 7, 1, "eeprom"),  # 2 us units
    ("Response_Status_Level", 8, 1, "eeprom"),  # 0: reply to READ/PING only, 1: reply to all
    ("Min_Position_Limit", 9, 2, "eeprom"),
    ("Max_Position_Limit", 11, 2, "eeprom"),
    ("Max_Temperature_Limit", 13, 1, "eeprom"),  # deg C
    ("Max_Voltage_Limit", 14, 1, "eeprom"),  # 0.1 V
    ("Min_Voltage_Limit", 15, 1, "eeprom"),  # 0.1 V
    ("Max_Torque_Limit", 16, 2, "eeprom"),  # 0..1000 (0.1 %)
    ("Phase", 18, 1, "eeprom"),  # bit 4: angle feedback mode (0: single turn 0..4095)
    ("Unloading_Condition", 19, 1, "eeprom"),  # error bits that cut torque
    ("LED_Alarm_Condition", 20, 1, "eeprom"),
    ("P_Coefficient", 21, 1, "eeprom"),
    ("D_Coefficient", 22, 1, "eeprom"),
    ("I_Coefficient", 23, 1, "eeprom"),
    ("Minimum_Startup_Force", 24, 2, "eeprom"),
    ("CW_Dead_Zone", 26, 1, "eeprom"),
    ("CCW_Dead_Zone", 27, 1, "eeprom"),
    ("Protection_Current", 28, 2, "eeprom"),
    ("Angular_Resolution", 30, 1, "eeprom"),
    ("Homing_Offset", 31, 2, "eeprom", 11),  # Present = Actual - Homing_Offset
    ("Operating_Mode", 33, 1, "eeprom"),  # 0 position, 1 velocity, 2 PWM, 3 step
    ("Protective_Torque", 34, 1, "eeprom"),
    ("Protection_Time", 35, 1, "eeprom"),
    ("Overload_Torque", 36, 1, "eeprom"),
    ("Velocity_closed_loop_P_proportional_coefficient", 37, 1, "eeprom"),
    ("Over_Current_Protection_Time", 38, 1, "eeprom"),
    ("Velocity_closed_loop_I_integral_coefficient", 39, 1, "eeprom"),
    ("Torque_Enable", 40, 1, "sram"),  # 0 off, 1 on, 128: offset calibration (current position -> 2048)
    ("Acceleration", 41, 1, "sram"),  # 100 step/s^2 units
    ("Goal_Position", 42, 2, "sram", 15),
    ("Goal_Time", 44, 2, "sram"),
    ("Goal_Velocity", 46, 2, "sram", 15),  # step/s
    ("Torque_Limit", 48, 2, "sram"),
    ("Lock", 55, 1, "sram"),  # 0: EEPROM writes persist, 1: locked
    ("Present_Position", 56, 2, "readonly", 15),
    ("Present_Velocity", 58, 2, "readonly", 15),
    ("Present_Load", 60, 2, "readonly", 10),  # 0.1 % of max duty
    ("Present_Voltage", 62, 1, "readonly"),  # 0.1 V
    ("Present_Temperature", 63, 1, "readonly"),  # deg C
    ("Status", 65, 1, "readonly"),  # the error bits
    ("Moving", 66, 1, "readonly"),
    ("Present_Current", 69, 2, "readonly", 15),  # 6.5 mA; sign bit 15 as Feetech's SDK (LeRobot: unsigned)
    ("Goal_Position_2", 71, 2, "readonly"),
    ("Moving_Velocity_Threshold", 80, 1, "factory"),
    ("DTs", 81, 1, "factory"),
    ("Velocity_Unit_factor", 82, 1, "factory"),
    ("Hts", 83, 1, "factory"),
    ("Maximum_Velocity_Limit", 84, 1, "factory"),
    ("Maximum_Acceleration", 85, 1, "factory"),
    ("Acceleration_Multiplier", 86, 1, "factory"),
)
EEPROM_END = 40  # addresses below this are EEPROM (and the read-only identity bytes 0..4)
REGISTER_AT = {reg.address: reg for reg in CONTROL_TABLE.values()}


def register(name_or_register: str | Register) -> Register:
    """Look a register up by its LeRobot name (``"Present_Position"``); unknown names list close matches."""
    if isinstance(name_or_register, Register):
        return name_or_register
    try:
        return CONTROL_TABLE[name_or_register]
    except KeyError:
        close = difflib.get_close_matches(str(name_or_register), CONTROL_TABLE, n=3)
        raise FeetechValueError(f"unknown STS3215 register {name_or_register!r}"
                                + (f"; did you mean {', '.join(close)}?" if close else "")) from None


def register_label(address: int, length: int) -> str:
    """The register's name when ``address``/``length`` is exactly one register, ``"First..Last"`` for a block
    from one register's start to another's end (``"Present_Load..Status"``), else ``"addr A..B"``."""
    first = REGISTER_AT.get(address)
    if first is not None and first.size == length:
        return first.name
    end = address + length
    last = next((r for r in CONTROL_TABLE.values() if r.address + r.size == end and r.address >= address), None)
    if first is not None and last is not None:
        return f"{first.name}..{last.name}"
    return f"addr {address}..{end - 1}"


def describe_address(address: int, length: int) -> str:
    label = register_label(address, length)
    if label.startswith("addr"):
        return label
    return f"{label} (addr {address})" if length == REGISTER_AT[address].size else f"{label} (addr {address}..{address + length - 1})"


# ----------------------------------------------------------------------------------------- value encoding
def encode_sign_magnitude(value: int, sign_bit: int) -> int:
    """``value`` -> sign-magnitude with the sign at ``sign_bit`` (|value| must fit below that bit)."""
    magnitude = abs(int(value))
    if magnitude > (1 << sign_bit) - 1:
        raise FeetechValueError(f"magnitude {magnitude} exceeds {(1 << sign_bit) - 1}, the most a sign-magnitude "
                                f"value with sign bit {sign_bit} holds")
    return ((1 << sign_bit) if value < 0 else 0) | magnitude


def decode_sign_magnitude(raw: int, sign_bit: int) -> int:
    """Sign-magnitude -> int; bits above ``sign_bit`` are ignored (as the SDK and LeRobot do)."""
    magnitude = raw & ((1 << sign_bit) - 1)
    return -magnitude if (raw >> sign_bit) & 1 else magnitude


def encode_value(reg: str | Register, value: int) -> bytes:
    """A register value -> its little-endian bytes (sign-magnitude where the register is signed)."""
    reg = register(reg)
    if isinstance(value, bool) or not isinstance(value, (int,)) and not hasattr(value, "__index__"):
        raise FeetechValueError(f"{reg.name}: expected an int, got {value!r}")
    value = int(value)
    if reg.sign_bit is not None:
        try:
            raw = encode_sign_magnitude(value, reg.sign_bit)
        except FeetechValueError as error:
            raise FeetechValueError(f"{reg.name} = {value}: {error}", register=reg.name) from None
    else:
        raw = value
    if not 0 <= raw <= reg.max_raw:
        raise FeetechValueError(f"{reg.name} = {value}: outside 0..{reg.max_raw} ({reg.size} B)", register=reg.name)
    return raw.to_bytes(reg.size, "little")


def decode_value(reg: str | Register, data: bytes) -> int:
    """A register's little-endian bytes -> its value (sign-magnitude decoded where the register is signed)."""
    reg = register(reg)
    if len(data) != reg.size:
        raise FeetechValueError(f"{reg.name}: expected {reg.size} bytes, got {len(data)}", register=reg.name)
    raw = int.from_bytes(data, "little")
    return decode_sign_magnitude(raw, reg.sign_bit) if reg.sign_bit is not None else raw


# ------------------------------------------------------------------------------------------------- packets
def checksum(body: bytes | bytearray) -> int:
    """``~(ID + LEN + INSTR/ERROR + params) & 0xFF`` of the bytes after the header."""
    return ~sum(body) & 0xFF


def _frame(servo_id: int, code: int, params: bytes) -> bytes:
    if not 0 <= servo_id <= BROADCAST_ID:
        raise FeetechValueError(f"servo id {servo_id} outside 0..{BROADCAST_ID}")
    length = len(params) + 2
    if length > MAX_PACKET_LEN:
        raise FeetechValueError(f"packet LEN {length} exceeds {MAX_PACKET_LEN}")
    body = bytes((servo_id, length, code)) + bytes(params)
    return HEADER + body + bytes((checksum(body),))


def instruction_packet(servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    """Host -> servo packet, e.g. ``instruction_packet(1, PING)`` = ``FF FF 01 02 01 FB``."""
    return _frame(servo_id, instruction, params)


def status_packet(servo_id: int, error: int = 0, data: bytes = b"") -> bytes:
    """Servo -> host packet, e.g. ``status_packet(1)`` = ``FF FF 01 02 00 FC``."""
    return _frame(servo_id, error, data)


def read_packet(servo_id: int, address: int, length: int) -> bytes:
    return instruction_packet(servo_id, READ, bytes((address, length)))


def write_packet(servo_id: int, address: int, data: bytes) -> bytes:
    return instruction_packet(servo_id, WRITE, bytes((address,)) + bytes(data))


def sync_read_packet(address: int, length: int, ids: Sequence[int]) -> bytes:
    return instruction_packet(BROADCAST_ID, SYNC_READ, bytes((address, length, *ids)))


def sync_write_packet(address: int, length: int, data_by_id: Mapping[int, bytes]) -> bytes:
    params = bytearray((address, length))
    for servo_id, data in data_by_id.items():
        if len(data) != length:
            raise FeetechValueError(f"SYNC_WRITE addr {address}: servo {servo_id} data has {len(data)} B, "
                                    f"expected {length}")
        params.append(servo_id)
        params += data
    return instruction_packet(BROADCAST_ID, SYNC_WRITE, bytes(params))


@dataclasses.dataclass(frozen=True)
class Packet:
    """A parsed packet: ``code`` is the instruction (host -> servo) or the error byte (servo -> host)."""

    servo_id: int
    code: int
    params: bytes

    def to_bytes(self) -> bytes:
        return _frame(self.servo_id, self.code, self.params)


@dataclasses.dataclass(frozen=True)
class BadPacket:
    """A frame whose header and length look right but whose checksum does not match."""

    servo_id: int
    code: int
    frame: bytes


class PacketParser:
    """Incremental packet parser with the SDK's resynchronisation rules.

    Feed it bytes in chunks of any size; :meth:`next` returns a :class:`Packet`, a :class:`BadPacket` (checksum
    mismatch: its first byte is dropped and parsing goes on, so a real packet inside is still found) or None
    (more bytes needed). A candidate is dropped one byte at a time when its ID, LEN or (status packets) error byte
    cannot be valid, as the SDK's ``rxPacket`` does, so garbage before a header is skipped.
    """

    def __init__(self, *, status: bool):
        self.status = status
        self.buffer = bytearray()
        self.skipped_bytes = 0

    def feed(self, data: bytes) -> None:
        self.buffer += data

    def _valid_start(self) -> bool:
        servo_id, length = self.buffer[2], self.buffer[3]
        if servo_id > (MAX_SERVO_ID if self.status else BROADCAST_ID):
            return False
        if length < 2 or length > MAX_PACKET_LEN:
            return False
        if self.status and len(self.buffer) > 4 and self.buffer[4] > 0x7F:
            return False
        return True

    def _drop(self, count: int) -> None:
        del self.buffer[:count]
        self.skipped_bytes += count

    def next(self) -> Packet | BadPacket | None:
        while True:
            start = self.buffer.find(HEADER)
            if start < 0:
                keep = 1 if self.buffer[-1:] == b"\xff" else 0
                self._drop(len(self.buffer) - keep)
                return None
            if start:
                self._drop(start)
            if len(self.buffer) < 5:
                if len(self.buffer) >= 4 and not self._valid_start():
                    self._drop(1)
                    continue
                return None
            if not self._valid_start():
                self._drop(1)
                continue
            total = self.buffer[3] + 4
            if len(self.buffer) < total:
                return None
            frame = bytes(self.buffer[:total])
            if frame[-1] == checksum(frame[2:-1]):
                del self.buffer[:total]
                return Packet(frame[2], frame[4], frame[5:-1])
            self._drop(1)
            return BadPacket(frame[2], frame[4], frame)

    def needed(self) -> int:
        """A lower bound on the bytes still missing for the packet being assembled (at least 1)."""
        if len(self.buffer) >= 4 and self.buffer[:2] == HEADER:
            return max(1, self.buffer[3] + 4 - len(self.buffer))
        return max(1, 6 - len(self.buffer))


# -------------------------------------------------------------------------------------------------- errors
class FeetechError(RuntimeError):
    """Base of the bus errors. Attributes (None where they do not apply): ``port``, ``servo_id``,
    ``servo_name``, ``register`` (a name or ``"addr N"``), ``fault`` (what went wrong, in words)."""

    def __init__(self, message: str, *, port: str | None = None, servo_id: int | None = None,
                 servo_name: str | None = None, register: str | None = None, fault: str | None = None):
        super().__init__(message)
        self.port = port
        self.servo_id = servo_id
        self.servo_name = servo_name
        self.register = register
        self.fault = fault


class FeetechValueError(FeetechError, ValueError):
    """A value, register name or id that does not fit (raised before anything is sent)."""


class FeetechPortError(FeetechError, ConnectionError):
    """The serial port cannot be opened, is owned by another bus, or failed during a transfer."""


class FeetechTimeoutError(FeetechError, TimeoutError):
    """No complete status packet within the timeout (after the bounded retries)."""


class FeetechChecksumError(FeetechError):
    """A status packet arrived with a wrong checksum (after the bounded retries)."""


class FeetechPacketError(FeetechError):
    """A status packet with a valid checksum but the wrong shape (e.g. a data length the request did not ask)."""


class FeetechServoError(FeetechError):
    """A servo answered with error bits set. ``error_bits``: the byte; ``faults``: their names;
    ``errors``: every failing servo's byte (a sync read may report several); ``values``: what was read."""

    def __init__(self, message: str, *, error_bits: int, errors: Mapping[int, int] | None = None,
                 values: Mapping[int, object] | None = None, **kwargs):
        super().__init__(message, **kwargs)
        self.error_bits = error_bits
        self.faults = describe_error_bits(error_bits)
        self.errors = dict(errors or {kwargs.get("servo_id"): error_bits})
        self.values = dict(values or {})


class FeetechHandshakeError(FeetechError):
    """The servos on the bus are not the ones expected (missing ids, model numbers, firmware)."""


# ---------------------------------------------------------------------------------------------------- bus
_OWNERS_LOCK = threading.Lock()
_OWNERS: dict[str, int] = {}  # realpath -> id() of the FeetechBus that owns it


@dataclasses.dataclass(frozen=True)
class ServoInfo:
    """What the handshake found on one servo."""

    servo_id: int
    model_number: int
    firmware: tuple[int, int]


def _read_length(address: int, length: int, attempt: int) -> int:
    """The length a read asks for on its ``attempt``-th try: one more byte each time (within the 256 addresses)."""
    return length + attempt if address + length + attempt <= 256 else length


class FeetechBus:
    """A safe STS3215 bus on one serial port.

    >>> with FeetechBus("/dev/ttyACM0") as bus:               # doctest: +SKIP
    ...     bus.ping(1)                                      # True
    ...     bus.read(1, "Present_Position")                  # 2048
    ...     bus.sync_read("Present_Position", [1, 2, 3])     # {1: 2048, 2: 1990, 3: 2101}
    ...     bus.sync_write("Goal_Position", {1: 2000, 2: 2010})

    Register values are ints in the register's own units (steps, 0.1 V, ...), sign-magnitude decoded.
    Timeouts: ``wire time (request + expected replies, 10 bits a byte at baudrate) + replies x return_delay_s
    + latency_margin_s`` (+ ``eeprom_write_s`` for a write below address 40); ``retries`` more attempts follow a
    timeout or a corrupted reply (never a servo error status, never a write to ID or Baud_Rate); a retried read
    asks for one more byte, so a late reply to the earlier attempt is told apart and skipped.
    ``servo_names`` ({id: name}) only makes error messages read better. One bus owns its port: a second bus on
    the same device raises :class:`FeetechPortError`. Methods are thread-safe (one transaction at a time).
    """

    def __init__(self, port: str, baudrate: int = DEFAULT_BAUDRATE, *, retries: int = 2,
                 latency_margin_s: float = 0.02, return_delay_s: float = 500e-6, eeprom_write_s: float = 0.03,
                 servo_names: Mapping[int, str] | None = None, exclusive: bool = True):
        if retries < 0:
            raise FeetechValueError(f"retries must be >= 0, got {retries}")
        self.port = str(port)
        self.baudrate = int(baudrate)
        self.retries = int(retries)
        self.latency_margin_s = float(latency_margin_s)
        self.return_delay_s = float(return_delay_s)
        self.eeprom_write_s = float(eeprom_write_s)
        self.servo_names = dict(servo_names or {})
        self._lock = threading.RLock()
        self._serial: serial.Serial | None = None
        self._owner_key: str | None = None
        self.transactions = 0  # instructions sent
        self.failures = 0  # failed attempts (timeouts, corrupted replies)
        self.late_replies = 0  # replies to an earlier attempt that arrived after its timeout (skipped)
        self._open(exclusive)

    # -- port ownership --------------------------------------------------------------------------------
    def _open(self, exclusive: bool) -> None:
        key = os.path.realpath(self.port)
        with _OWNERS_LOCK:
            if key in _OWNERS:
                raise FeetechPortError(f"{self.port}: already owned by another FeetechBus in this process; close it "
                                       "first (one owner per port)", port=self.port)
            _OWNERS[key] = id(self)
        try:
            self._serial = serial.Serial(self.port, self.baudrate, bytesize=serial.EIGHTBITS,
                                         parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE, timeout=0,
                                         write_timeout=1.0, exclusive=exclusive or None)
        except (serial.SerialException, OSError, ValueError) as error:
            with _OWNERS_LOCK:
                _OWNERS.pop(key, None)
            raise FeetechPortError(f"{self.port}: cannot open the serial port at {self.baudrate} baud ({error})",
                                   port=self.port) from error
        self._owner_key = key
        self._serial.reset_input_buffer()

    @property
    def is_open(self) -> bool:
        return self._serial is not None and self._serial.is_open

    def close(self) -> None:
        """Close the port (idempotent). Torque is the arm's business: see ``jaxact.hw.so101``."""
        with self._lock:
            if self._serial is not None:
                try:
                    self._serial.close()
                finally:
                    self._serial = None
                    with _OWNERS_LOCK:
                        if self._owner_key is not None and _OWNERS.get(self._owner_key) == id(self):
                            del _OWNERS[self._owner_key]
                    self._owner_key = None

    def __enter__(self) -> FeetechBus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def __repr__(self) -> str:
        return f"FeetechBus({self.port!r}, baudrate={self.baudrate}, open={self.is_open})"

    # -- naming ---------------------------------------------------------------------------------------
    def _servo(self, servo_id: int) -> str:
        name = self.servo_names.get(servo_id)
        return f"servo {servo_id} ({name})" if name else f"servo {servo_id}"

    def _error_kwargs(self, servo_id: int | None, register: str | None, fault: str) -> dict:
        return dict(port=self.port, servo_id=servo_id, servo_name=self.servo_names.get(servo_id),
                    register=register, fault=fault)

    # -- timing ---------------------------------------------------------------------------------------
    def wire_time_s(self, num_bytes: int) -> float:
        return num_bytes * BITS_PER_BYTE / self.baudrate

    def timeout_s(self, tx_bytes: int, rx_bytes: int, replies: int, *, eeprom: bool = False) -> float:
        """The receive timeout of one transaction (see the class docstring)."""
        return (self.wire_time_s(tx_bytes + rx_bytes) + replies * self.return_delay_s + self.latency_margin_s
                + (self.eeprom_write_s if eeprom else 0.0))

    # -- transactions ---------------------------------------------------------------------------------
    def _port(self) -> serial.Serial:
        if self._serial is None:
            raise FeetechPortError(f"{self.port}: the bus is closed", port=self.port)
        return self._serial

    def _send(self, packet: bytes) -> None:
        port = self._port()
        try:
            port.reset_input_buffer()
            port.write(packet)
            port.flush()
        except (serial.SerialException, OSError) as error:
            raise FeetechPortError(f"{self.port}: write failed ({error})", port=self.port) from error
        self.transactions += 1

    def _drain(self) -> None:
        """After a failed attempt: swallow bytes until the line is quiet, so a late reply is not taken for the
        next request's (quiet for one latency margin; at most 4 margins in all)."""
        port = self._port()
        quiet_s = max(self.latency_margin_s, 0.001)
        end = time.monotonic() + 4 * quiet_s
        try:
            port.timeout = quiet_s
            while time.monotonic() < end and port.read(256):
                pass
            port.reset_input_buffer()
        except (serial.SerialException, OSError) as error:
            raise FeetechPortError(f"{self.port}: read failed ({error})", port=self.port) from error

    def _receive(self, expected: Mapping[int, int], timeout_s: float, what: str, label: str | None,
                 stale_lengths: frozenset = frozenset()) -> dict[int, Packet]:
        """Collect one status packet per id in ``expected`` ({id: data length}); raises on a timeout, a corrupted
        or misshapen reply. Replies from other ids, and replies whose data length is one an earlier attempt of
        this transaction asked for (``stale_lengths``: late replies), are skipped."""
        port = self._port()
        parser = PacketParser(status=True)
        got: dict[int, Packet] = {}
        late: set[int] = set()
        deadline = time.monotonic() + timeout_s
        while len(got) < len(expected):
            packet = parser.next()
            if packet is None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                missing_bytes = sum(n + 6 for i, n in expected.items() if i not in got)
                try:
                    port.timeout = remaining
                    chunk = port.read(max(parser.needed(), missing_bytes - len(parser.buffer)))
                except (serial.SerialException, OSError) as error:
                    raise FeetechPortError(f"{self.port}: read failed ({error})", port=self.port) from error
                parser.feed(chunk)
                continue
            if packet.servo_id not in expected or packet.servo_id in got:
                continue  # a stale reply or a stray frame
            length = expected[packet.servo_id]
            if isinstance(packet, BadPacket):
                if len(packet.frame) == length + 6:
                    raise FeetechChecksumError(
                        f"{self._servo(packet.servo_id)} on {self.port}: {what}: corrupted status packet (checksum "
                        f"mismatch: {packet.frame.hex(' ')})",
                        **self._error_kwargs(packet.servo_id, label, "bad checksum"))
                continue
            if len(packet.params) != length:
                if len(packet.params) in stale_lengths:
                    late.add(packet.servo_id)
                    self.late_replies += 1
                    continue
                raise FeetechPacketError(
                    f"{self._servo(packet.servo_id)} on {self.port}: {what}: status packet with {len(packet.params)} "
                    f"data bytes, expected {length}", **self._error_kwargs(packet.servo_id, label, "wrong length"))
            got[packet.servo_id] = packet
        missing = [i for i in expected if i not in got]
        if missing:
            names = ", ".join(self._servo(i) for i in missing)
            partial = bytes(parser.buffer)
            if partial[:2] == HEADER and len(partial) >= 3 and partial[2] in missing:
                raise FeetechTimeoutError(
                    f"{names} on {self.port}: {what}: incomplete status packet within {timeout_s * 1e3:.1f} ms "
                    f"(got {partial.hex(' ')})", **self._error_kwargs(partial[2], label, "incomplete reply"))
            late_missing = [i for i in missing if i in late]
            if late_missing:
                raise FeetechTimeoutError(
                    f"{names} on {self.port}: {what}: no status packet within {timeout_s * 1e3:.1f} ms (only a late "
                    "reply to an earlier attempt came back)", **self._error_kwargs(late_missing[0], label, "late reply"))
            raise FeetechTimeoutError(
                f"{names} on {self.port}: {what}: no status packet within {timeout_s * 1e3:.1f} ms",
                **self._error_kwargs(missing[0], label, "no reply"))
        return got

    def _transact(self, build: Callable[[int], tuple[bytes, Mapping[int, int]]], what: str, label: str | None, *,
                  eeprom: bool = False, retries: int | None = None) -> dict[int, Packet]:
        """Send ``build(attempt)``'s packet and collect its replies, with the bounded retries. Reads ask for one
        more byte on each retry, so that a late reply to an earlier attempt (its data one byte shorter) cannot be
        taken for the retry's: it is recognised and skipped."""
        retries = self.retries if retries is None else retries
        asked: set[int] = set()
        with self._lock:
            for attempt in range(retries + 1):
                packet, expected = build(attempt)
                rx_bytes = sum(n + 6 for n in expected.values())
                timeout_s = self.timeout_s(len(packet), rx_bytes, len(expected), eeprom=eeprom)
                stale = frozenset(asked - set(expected.values()))
                asked.update(expected.values())
                self._send(packet)
                try:
                    return self._receive(expected, timeout_s, what, label, stale)
                except (FeetechTimeoutError, FeetechChecksumError, FeetechPacketError) as error:
                    self.failures += 1
                    self._drain()
                    if attempt == retries:
                        if retries:
                            error.args = (f"{error.args[0]} ({retries + 1} attempts)",)
                        raise
        raise AssertionError("unreachable")

    def _check_status(self, packets: Mapping[int, Packet], what: str, label: str | None,
                      values: Mapping[int, object] | None = None):
        errors = {i: p.code for i, p in packets.items() if p.code}
        if errors:
            first = next(iter(errors))

            def fault(e: int) -> str:
                return f"{', '.join(describe_error_bits(e))} (error byte 0x{e:02X})"

            message = f"{self._servo(first)} on {self.port}: {what}: {fault(errors[first])}"
            others = [f"{self._servo(i)}: {fault(e)}" for i, e in errors.items() if i != first]
            if others:
                message += "; also " + "; ".join(others)
            raise FeetechServoError(message,
                                    error_bits=errors[first], errors=errors, values=values,
                                    **self._error_kwargs(first, label, ", ".join(describe_error_bits(errors[first]))))

    @staticmethod
    def _check_id(servo_id: int, *, broadcast: bool = False) -> int:
        if isinstance(servo_id, bool) or not 0 <= int(servo_id) <= (BROADCAST_ID if broadcast else MAX_SERVO_ID):
            raise FeetechValueError(f"servo id {servo_id!r} outside 0..{MAX_SERVO_ID}")
        return int(servo_id)

    # -- public API -----------------------------------------------------------------------------------
    def ping(self, servo_id: int, *, retries: int | None = None) -> bool:
        """PING one servo: True if it answered, False if nothing came back (after the retries). A reply with
        error bits raises :class:`FeetechServoError`; a corrupted one :class:`FeetechChecksumError`."""
        servo_id = self._check_id(servo_id)
        try:
            packet = instruction_packet(servo_id, PING)
            packets = self._transact(lambda attempt: (packet, {servo_id: 0}), "PING", None, retries=retries)
        except FeetechTimeoutError:
            return False
        self._check_status(packets, "PING", None)
        return True

    def read_raw(self, servo_id: int, address: int, length: int, *, retries: int | None = None) -> bytes:
        """READ ``length`` bytes from ``address``; returns the data bytes."""
        servo_id = self._check_id(servo_id)
        what, label = f"READ {describe_address(address, length)}", register_label(address, length)

        def build(attempt: int):
            asked = _read_length(address, length, attempt)
            return read_packet(servo_id, address, asked), {servo_id: asked}

        packets = self._transact(build, what, label, retries=retries)
        data = packets[servo_id].params[:length]
        self._check_status(packets, what, label, {servo_id: data})
        return data

    def read(self, servo_id: int, reg: str | Register, *, retries: int | None = None) -> int:
        """READ one register, decoded (``bus.read(1, "Present_Position")`` -> 2048)."""
        reg = register(reg)
        return decode_value(reg, self.read_raw(servo_id, reg.address, reg.size, retries=retries))

    def write_raw(self, servo_id: int, address: int, data: bytes, *, retries: int | None = None) -> None:
        """WRITE bytes at ``address`` and wait for the acknowledgement (Response_Status_Level 1)."""
        servo_id = self._check_id(servo_id)
        what, label = f"WRITE {describe_address(address, len(data))}", register_label(address, len(data))
        if address in (CONTROL_TABLE["ID"].address, CONTROL_TABLE["Baud_Rate"].address):
            retries = 0  # the change takes effect after the reply: a retry would reach nobody
        packet = write_packet(servo_id, address, data)
        packets = self._transact(lambda attempt: (packet, {servo_id: 0}), what, label, eeprom=address < EEPROM_END,
                                 retries=retries)
        self._check_status(packets, what, label)

    def write(self, servo_id: int, reg: str | Register, value: int, *, retries: int | None = None) -> None:
        """WRITE one register (``bus.write(1, "Torque_Enable", 1)``); read-only registers are refused."""
        reg = register(reg)
        if not reg.writable:
            raise FeetechValueError(f"{reg.name} (addr {reg.address}) is read-only", register=reg.name)
        self.write_raw(servo_id, reg.address, encode_value(reg, value), retries=retries)

    def sync_read_raw(self, address: int, length: int, ids: Iterable[int], *, retries: int | None = None
                      ) -> dict[int, bytes]:
        """SYNC_READ ``length`` bytes at ``address`` from every id; every reply's error byte is checked."""
        ids = [self._check_id(i) for i in ids]
        if len(set(ids)) != len(ids) or not ids:
            raise FeetechValueError(f"SYNC_READ: ids must be distinct and non-empty, got {ids}")
        what, label = f"SYNC_READ {describe_address(address, length)}", register_label(address, length)

        def build(attempt: int):
            asked = _read_length(address, length, attempt)
            return sync_read_packet(address, asked, ids), dict.fromkeys(ids, asked)

        packets = self._transact(build, what, label, retries=retries)
        data = {i: packets[i].params[:length] for i in ids}
        self._check_status(packets, what, label, data)
        return data

    def sync_read(self, reg: str | Register, ids: Iterable[int], *, retries: int | None = None) -> dict[int, int]:
        """SYNC_READ one register from several servos: {id: value}, in the order of ``ids``."""
        reg = register(reg)
        try:
            data = self.sync_read_raw(reg.address, reg.size, ids, retries=retries)
        except FeetechServoError as error:
            error.values = {i: decode_value(reg, d) for i, d in error.values.items()}
            raise
        return {i: decode_value(reg, d) for i, d in data.items()}

    def sync_write_raw(self, address: int, length: int, data_by_id: Mapping[int, bytes]) -> None:
        """SYNC_WRITE (no reply: nothing to check but the transmission)."""
        data_by_id = {self._check_id(i): bytes(d) for i, d in data_by_id.items()}
        if not data_by_id:
            raise FeetechValueError("SYNC_WRITE: no values")
        packet = sync_write_packet(address, length, data_by_id)
        with self._lock:
            self._send(packet)

    def sync_write(self, reg: str | Register, values: Mapping[int, int]) -> None:
        """SYNC_WRITE one register on several servos: ``bus.sync_write("Goal_Position", {1: 2000, 2: 2100})``."""
        reg = register(reg)
        if not reg.writable:
            raise FeetechValueError(f"{reg.name} (addr {reg.address}) is read-only", register=reg.name)
        self.sync_write_raw(reg.address, reg.size, {i: encode_value(reg, v) for i, v in values.items()})

    def reg_write(self, servo_id: int, reg: str | Register, value: int, *, retries: int | None = None) -> None:
        """REG_WRITE: the servo stores the write and applies it on :meth:`action`."""
        reg = register(reg)
        servo_id = self._check_id(servo_id)
        if not reg.writable:
            raise FeetechValueError(f"{reg.name} (addr {reg.address}) is read-only", register=reg.name)
        packet = instruction_packet(servo_id, REG_WRITE, bytes((reg.address,)) + encode_value(reg, value))
        what = f"REG_WRITE {describe_address(reg.address, reg.size)}"
        packets = self._transact(lambda attempt: (packet, {servo_id: 0}), what, reg.name, retries=retries)
        self._check_status(packets, what, reg.name)

    def action(self) -> None:
        """ACTION to every servo (broadcast, no reply): apply the registered writes at once."""
        with self._lock:
            self._send(instruction_packet(BROADCAST_ID, ACTION))

    def broadcast_write(self, reg: str | Register, value: int) -> None:
        """WRITE to every servo at once (broadcast id, no reply): e.g. the emergency torque off."""
        reg = register(reg)
        if not reg.writable:
            raise FeetechValueError(f"{reg.name} (addr {reg.address}) is read-only", register=reg.name)
        packet = write_packet(BROADCAST_ID, reg.address, encode_value(reg, value))
        with self._lock:
            self._send(packet)

    def check_servos(self, ids: Iterable[int], *, model_number: int | Mapping[int, int],
                     same_firmware: bool = True) -> dict[int, ServoInfo]:
        """The handshake: PING every id, read its Model_Number and firmware; raise
        :class:`FeetechHandshakeError` listing every missing servo, wrong model number and firmware mismatch."""
        ids = list(ids)
        expected = model_number if isinstance(model_number, Mapping) else dict.fromkeys(ids, model_number)
        found: dict[int, ServoInfo] = {}
        missing, wrong = [], []
        for servo_id in ids:
            if not self.ping(servo_id):
                missing.append(servo_id)
                continue
            model = self.read(servo_id, "Model_Number")
            firmware = (self.read(servo_id, "Firmware_Major_Version"), self.read(servo_id, "Firmware_Minor_Version"))
            found[servo_id] = ServoInfo(servo_id, model, firmware)
            if model != expected[servo_id]:
                wrong.append(servo_id)
        problems = []
        if missing:
            problems.append("no reply from " + ", ".join(self._servo(i) for i in missing)
                            + f" (check power, cabling, ids and that the servos run at {self.baudrate} baud)")
        if wrong:
            problems.append("wrong model number: " + ", ".join(
                f"{self._servo(i)} reports {found[i].model_number}, expected {expected[i]}" for i in wrong))
        firmwares = {info.firmware for info in found.values()}
        if same_firmware and len(firmwares) > 1:
            problems.append("firmware versions differ: " + ", ".join(
                f"{self._servo(i)} {info.firmware[0]}.{info.firmware[1]}" for i, info in found.items()))
        if problems:
            first = (missing or wrong or [None])[0]
            fault = "missing servo" if missing else ("wrong model number" if wrong else "firmware mismatch")
            raise FeetechHandshakeError(f"{self.port}: handshake failed: " + "; ".join(problems),
                                        **self._error_kwargs(first, "Model_Number" if wrong else None, fault))
        return found
