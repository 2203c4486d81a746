"""The one SO-101 description, shared by ``jaxact.sim`` and ``jaxact.hw``.

Joint names and motor ids, the joint ranges, the sim <-> LeRobot unit map, and LeRobot's servo calibration (its
JSON file and its step <-> unit normalisation). Depends on numpy and the standard library only, so it sits below
every other package (``data`` <- ``models`` <- ``sim``, ``hw``; all of them may import it).

LeRobot units (``observation.state`` and ``action``, as LeRobot 0.6's SO-101 follower and leader record them):

* the five arm joints in **degrees** (LeRobot's ``MotorNormMode.DEGREES``): on the arm,
  ``deg = (steps - mid) * 360 / 4095`` with ``mid`` the middle of the calibrated range; in the sim,
  ``deg = rad * 180 / pi`` (the sim's zero is the middle of every arm joint range, so the two zeros agree; the
  sign follows the sim's joint axes, an assumption to verify joint by joint on the real arm).
* the gripper in **0-100** (``MotorNormMode.RANGE_0_100``: 0 = closed, 100 = open): on the arm,
  ``100 * (clamp(steps) - range_min) / (range_max - range_min)``; in the sim an affine map of the gripper range,
  ``100 * (rad - GRIPPER_CLOSED_RAD) / (GRIPPER_OPEN_RAD - GRIPPER_CLOSED_RAD)``.

Servo steps are the STS3215's offset-corrected ``Present_Position`` / ``Goal_Position`` (0..4095, 4096 a turn).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from jaxact.files import atomic_write_text
import numpy as np

# ------------------------------------------------------------------------------------------------ joints, motors
JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
ARM_JOINT_NAMES = JOINT_NAMES[:5]
GRIPPER_JOINT = "gripper"
NUM_JOINTS = len(JOINT_NAMES)
# Names of the state/action vector entries as LeRobot's SO-101 follower records them.
MOTOR_FEATURE_NAMES = tuple(f"{name}.pos" for name in JOINT_NAMES)
# Bus ids of the six servos (LeRobot's SO follower and leader: 1..6 in joint order).
MOTOR_IDS: dict[str, int] = {name: index + 1 for index, name in enumerate(JOINT_NAMES)}
# LeRobot's calibration records no range for the wrist roll: it is set to the full turn.
FULL_TURN_JOINT = "wrist_roll"

SERVO_MODEL = "sts3215"
SERVO_MODEL_NUMBER = 777  # Model_Number register (address 3) of an STS3215
SERVO_RESOLUTION = 4096  # encoder steps per turn
SERVO_MAX_STEP = SERVO_RESOLUTION - 1  # 4095, the "max_res" of LeRobot's normalisation


class NormMode(str, enum.Enum):
    """LeRobot's ``MotorNormMode`` (same values)."""

    RANGE_0_100 = "range_0_100"
    RANGE_M100_100 = "range_m100_100"
    DEGREES = "degrees"


# LeRobot 0.6's SO-101 (``use_degrees=True``, the default since LeRobot 0.4).
NORM_MODES: dict[str, NormMode] = {
    **{name: NormMode.DEGREES for name in ARM_JOINT_NAMES},
    GRIPPER_JOINT: NormMode.RANGE_0_100,
}

# -------------------------------------------------------------------------------------- sim ranges and unit map
# Joint ranges in radians (the real arm's "new calibration" model; wrist_roll symmetric as in MuJoCo Menagerie).
JOINT_RANGES_RAD: dict[str, tuple[float, float]] = {
    "shoulder_pan": (-1.91986, 1.91986),
    "shoulder_lift": (-1.7453293, 1.7453293),
    "elbow_flex": (-1.69, 1.69),
    "wrist_flex": (-1.658063, 1.658063),
    "wrist_roll": (-2.7438473, 2.7438473),
    "gripper": (-0.174533, 1.7453292),
}
GRIPPER_CLOSED_RAD, GRIPPER_OPEN_RAD = JOINT_RANGES_RAD[GRIPPER_JOINT]
JOINT_LOWER_RAD = np.array([JOINT_RANGES_RAD[n][0] for n in JOINT_NAMES], np.float32)
JOINT_UPPER_RAD = np.array([JOINT_RANGES_RAD[n][1] for n in JOINT_NAMES], np.float32)

# Home / rest pose in radians: arm folded, gripper pointing forward-down 7 cm above the table, rolled -90 deg so
# the wrist-camera mount is on top. The same pose in LeRobot units is HOME_LEROBOT.
HOME_QPOS_RAD = np.array([0.0, -1.6, 1.5, 0.6, -math.pi / 2, 0.0], np.float32)

_DEG_PER_RAD = 180.0 / math.pi
_GRIPPER_SPAN_RAD = GRIPPER_OPEN_RAD - GRIPPER_CLOSED_RAD
# units = rad * UNIT_SCALE + UNIT_OFFSET, per joint (numpy, so it works for numpy and jax arrays alike)
UNIT_SCALE = np.array([_DEG_PER_RAD] * 5 + [100.0 / _GRIPPER_SPAN_RAD], np.float32)
UNIT_OFFSET = np.array([0.0] * 5 + [-100.0 * GRIPPER_CLOSED_RAD / _GRIPPER_SPAN_RAD], np.float32)


def radians_to_lerobot(q_rad):
    """Sim joint positions (..., 6) in radians -> LeRobot units (degrees x5, gripper 0-100)."""
    return q_rad * UNIT_SCALE + UNIT_OFFSET


def lerobot_to_radians(units):
    """LeRobot units (..., 6) (degrees x5, gripper 0-100) -> sim joint positions in radians."""
    return (units - UNIT_OFFSET) / UNIT_SCALE


HOME_LEROBOT = radians_to_lerobot(HOME_QPOS_RAD)
JOINT_LOWER_LEROBOT = radians_to_lerobot(JOINT_LOWER_RAD)
JOINT_UPPER_LEROBOT = radians_to_lerobot(JOINT_UPPER_RAD)


def check_lerobot_units(values, *, name: str = "action") -> np.ndarray:
    """Validate a host-side (..., 6) array in LeRobot units; raises ValueError naming the field and joint."""
    array = np.asarray(values, dtype=np.float32)
    if array.shape[-1:] != (NUM_JOINTS,):
        raise ValueError(f"{name}: expected shape (..., {NUM_JOINTS}) in LeRobot units ({', '.join(JOINT_NAMES)}), "
                         f"got {array.shape}")
    if not np.all(np.isfinite(array)):
        bad = sorted({JOINT_NAMES[i] for i in np.argwhere(~np.isfinite(array))[:, -1]})
        raise ValueError(f"{name}: expected finite joint positions, got non-finite values for {', '.join(bad)}")
    return array


# ---------------------------------------------------------------------------------------------- calibration
class CalibrationError(ValueError):
    """A calibration file or value that does not fit: the message names the file, joint and field."""


@dataclasses.dataclass(frozen=True)
class MotorCalibration:
    """One servo's calibration, LeRobot's ``MotorCalibration`` (same fields, same order, all ints).

    ``homing_offset``: the servo's Homing_Offset register (Present = Actual - offset, +-2047);
    ``range_min`` / ``range_max``: the Min/Max_Position_Limit registers, offset-corrected steps;
    ``drive_mode``: 0 or 1 (1 inverts the RANGE_* modes; LeRobot's SO arms always store 0).
    """

    id: int
    drive_mode: int
    homing_offset: int
    range_min: int
    range_max: int


_CALIBRATION_FIELDS = tuple(field.name for field in dataclasses.fields(MotorCalibration))
# LeRobot's calibration folders under the calibration root (LeRobot >= 0.4.3; before: robots/so101_follower and
# teleoperators/so101_leader).
FOLLOWER_CALIBRATION_SUBDIR = Path("robots") / "so_follower"
LEADER_CALIBRATION_SUBDIR = Path("teleoperators") / "so_leader"


def default_calibration_root() -> Path:
    """LeRobot's calibration root: $HF_LEROBOT_CALIBRATION, else $HF_LEROBOT_HOME/calibration, else
    ~/.cache/huggingface/lerobot/calibration ($HF_HOME/lerobot/calibration when HF_HOME is set)."""
    if os.environ.get("HF_LEROBOT_CALIBRATION"):
        return Path(os.environ["HF_LEROBOT_CALIBRATION"]).expanduser()
    if os.environ.get("HF_LEROBOT_HOME"):
        home = Path(os.environ["HF_LEROBOT_HOME"]).expanduser()
    else:
        hf_home = os.environ.get("HF_HOME") or os.path.join(
            os.environ.get("XDG_CACHE_HOME") or os.path.join("~", ".cache"), "huggingface")
        home = Path(hf_home).expanduser() / "lerobot"
    return home / "calibration"


def calibration_path(arm_id: str | None, *, leader: bool, calibration_dir: str | os.PathLike | None = None) -> Path:
    """Where LeRobot keeps an arm's calibration: ``<calibration_dir>/<arm_id>.json``; the default directory is
    ``default_calibration_root() / robots/so_follower`` (or ``teleoperators/so_leader`` for a leader). LeRobot
    names the file ``None.json`` when the arm has no id; so does this."""
    if calibration_dir is None:
        root = default_calibration_root()
        calibration_dir = root / (LEADER_CALIBRATION_SUBDIR if leader else FOLLOWER_CALIBRATION_SUBDIR)
    return Path(calibration_dir) / f"{arm_id}.json"


def _check_int(value, where: str, field: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise CalibrationError(f"{where}: field {field!r} must be an int, got {value!r}")
    return value


def check_calibration(calibration: Mapping[str, MotorCalibration], *, where: str = "calibration",
                      joint_names: Sequence[str] = JOINT_NAMES) -> dict[str, MotorCalibration]:
    """Validate a calibration against the SO-101: every joint present (no other), ids as in ``MOTOR_IDS``,
    drive_mode 0/1, homing offset within +-2047, 0 <= range_min < range_max <= 4095. Returns it in joint order."""
    names = list(calibration)
    missing = [name for name in joint_names if name not in calibration]
    extra = [name for name in names if name not in joint_names]
    if missing or extra:
        raise CalibrationError(f"{where}: expected the joints {list(joint_names)}; missing {missing}, unexpected "
                               f"{extra}")
    out = {}
    for name in joint_names:
        cal = calibration[name]
        at = f"{where}: joint {name!r}"
        for field in _CALIBRATION_FIELDS:
            _check_int(getattr(cal, field), at, field)
        if name in MOTOR_IDS and cal.id != MOTOR_IDS[name]:
            raise CalibrationError(f"{at}: id {cal.id}, expected {MOTOR_IDS[name]} (the SO-101's bus id)")
        if cal.drive_mode not in (0, 1):
            raise CalibrationError(f"{at}: drive_mode {cal.drive_mode}, expected 0 or 1")
        if abs(cal.homing_offset) > 2047:
            raise CalibrationError(f"{at}: homing_offset {cal.homing_offset} outside -2047..2047 (the Homing_Offset "
                                   "register's sign-magnitude range)")
        if not 0 <= cal.range_min < cal.range_max <= SERVO_MAX_STEP:
            raise CalibrationError(f"{at}: range_min {cal.range_min}, range_max {cal.range_max}; expected "
                                   f"0 <= range_min < range_max <= {SERVO_MAX_STEP}")
        out[name] = cal
    return out


def calibration_to_json(calibration: Mapping[str, MotorCalibration]) -> str:
    """The file text, byte for byte as LeRobot writes it (``draccus.dump(..., indent=4)``: json with 4-space
    indent, fields in MotorCalibration order, no trailing newline)."""
    return json.dumps({name: dataclasses.asdict(cal) for name, cal in calibration.items()}, indent=4)


def calibration_from_json(text: str, *, where: str = "calibration",
                          joint_names: Sequence[str] = JOINT_NAMES) -> dict[str, MotorCalibration]:
    """Parse LeRobot's calibration JSON (``{joint: {id, drive_mode, homing_offset, range_min, range_max}}``)."""
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as error:
        raise CalibrationError(f"{where}: not valid JSON ({error})") from None
    if not isinstance(raw, dict):
        raise CalibrationError(f"{where}: expected a JSON object of joints, got {type(raw).__name__}")
    calibration = {}
    for name, fields in raw.items():
        at = f"{where}: joint {name!r}"
        if not isinstance(fields, dict):
            raise CalibrationError(f"{at}: expected an object with {list(_CALIBRATION_FIELDS)}, got {fields!r}")
        missing = [f for f in _CALIBRATION_FIELDS if f not in fields]
        extra = [f for f in fields if f not in _CALIBRATION_FIELDS]
        if missing or extra:
            raise CalibrationError(f"{at}: expected the fields {list(_CALIBRATION_FIELDS)}; missing {missing}, "
                                   f"unexpected {extra}")
        calibration[name] = MotorCalibration(**{f: _check_int(fields[f], at, f) for f in _CALIBRATION_FIELDS})
    return check_calibration(calibration, where=where, joint_names=joint_names)


def load_calibration(path: str | os.PathLike, *, joint_names: Sequence[str] = JOINT_NAMES
                     ) -> dict[str, MotorCalibration]:
    """Read a LeRobot calibration file (as written by LeRobot or by :func:`save_calibration`)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise CalibrationError(f"{path}: no calibration file (run the arm's calibrate() first)") from None
    return calibration_from_json(text, where=str(path), joint_names=joint_names)


def save_calibration(path: str | os.PathLike, calibration: Mapping[str, MotorCalibration]) -> Path:
    """Write a calibration file as LeRobot does (see :func:`calibration_to_json`), atomically: a temporary file
    beside the target, then a rename, so an existing calibration is never left half-written."""
    path = Path(path)
    text = calibration_to_json(check_calibration(calibration, where=str(path), joint_names=list(calibration)))
    return atomic_write_text(path, text)


# ------------------------------------------------------------------------------------------- normalisation
def steps_to_units(steps: int, calibration: MotorCalibration, mode: NormMode) -> float:
    """One servo reading (offset-corrected steps) -> LeRobot units, exactly as LeRobot's ``_normalize``.

    RANGE_0_100 / RANGE_M100_100 clamp to the calibrated range first and honour ``drive_mode``; DEGREES does
    neither: ``(steps - mid) * 360 / 4095`` with ``mid = (range_min + range_max) / 2``.
    """
    lo, hi = calibration.range_min, calibration.range_max
    if hi == lo:
        raise CalibrationError(f"servo {calibration.id}: range_min == range_max == {lo}")
    if mode is NormMode.DEGREES:
        mid = (lo + hi) / 2
        return (steps - mid) * 360 / SERVO_MAX_STEP
    bounded = min(hi, max(lo, steps))
    if mode is NormMode.RANGE_0_100:
        norm = ((bounded - lo) / (hi - lo)) * 100
        return 100 - norm if calibration.drive_mode else norm
    if mode is NormMode.RANGE_M100_100:
        norm = (((bounded - lo) / (hi - lo)) * 200) - 100
        return -norm if calibration.drive_mode else norm
    raise ValueError(f"unknown norm mode {mode!r}")


def units_to_steps(value: float, calibration: MotorCalibration, mode: NormMode) -> int:
    """LeRobot units -> servo steps, exactly as LeRobot's ``_unnormalize`` (``int()`` truncates toward zero;
    RANGE modes clamp the value to 0..100 / -100..100 first, DEGREES does not clamp)."""
    lo, hi = calibration.range_min, calibration.range_max
    if hi == lo:
        raise CalibrationError(f"servo {calibration.id}: range_min == range_max == {lo}")
    value = float(value)
    if mode is NormMode.DEGREES:
        mid = (lo + hi) / 2
        return int((value * SERVO_MAX_STEP / 360) + mid)
    if mode is NormMode.RANGE_0_100:
        value = 100 - value if calibration.drive_mode else value
        bounded = min(100.0, max(0.0, value))
        return int((bounded / 100) * (hi - lo) + lo)
    if mode is NormMode.RANGE_M100_100:
        value = -value if calibration.drive_mode else value
        bounded = min(100.0, max(-100.0, value))
        return int(((bounded + 100) / 200) * (hi - lo) + lo)
    raise ValueError(f"unknown norm mode {mode!r}")


def unit_limits(calibration: MotorCalibration, mode: NormMode) -> tuple[float, float]:
    """The calibrated range in LeRobot units, (low, high): the values of range_min and range_max."""
    a = steps_to_units(calibration.range_min, calibration, mode)
    b = steps_to_units(calibration.range_max, calibration, mode)
    return (min(a, b), max(a, b))
