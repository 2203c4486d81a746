"""jaxact.so101: the one SO-101 description (names, units, LeRobot's calibration file and normalisation)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from jaxact import so101
from jaxact.so101 import CalibrationError, MotorCalibration, NormMode

FIXTURES = Path(__file__).parent / "fixtures"
# Written by LeRobot 0.6.1's SO101Leader.calibrate() (draccus) over the emulator: scripts/lerobot_feetech_emulator.py
LEROBOT_CALIBRATION = FIXTURES / "lerobot_so101_leader_calibration.json"
# LeRobot 0.6.1's FeetechMotorsBus._normalize / _unnormalize on a grid of values, same script
LEROBOT_NORMALIZATION = FIXTURES / "lerobot_normalization.json"


def calibration(**overrides):
    cal = {name: MotorCalibration(id=i + 1, drive_mode=0, homing_offset=0, range_min=500, range_max=3500)
           for i, name in enumerate(so101.JOINT_NAMES)}
    cal.update(overrides)
    return cal


def test_names_ids_and_modes():
    assert so101.JOINT_NAMES == ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
    assert so101.MOTOR_FEATURE_NAMES[0] == "shoulder_pan.pos" and so101.MOTOR_IDS["gripper"] == 6
    assert so101.NORM_MODES["elbow_flex"] is NormMode.DEGREES and so101.NORM_MODES["gripper"] is NormMode.RANGE_0_100
    assert NormMode.DEGREES.value == "degrees" and NormMode.RANGE_0_100.value == "range_0_100"


def test_sim_and_features_use_the_description():
    import importlib.util

    from jaxact import features

    # jaxact/sim/so101.py on its own (the jaxact.sim package would import JAX and MuJoCo first)
    spec = importlib.util.spec_from_file_location("sim_so101", Path(so101.__file__).parent / "sim" / "so101.py")
    sim_so101 = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sim_so101)

    assert sim_so101.radians_to_lerobot is so101.radians_to_lerobot
    assert sim_so101.JOINT_RANGES_RAD is so101.JOINT_RANGES_RAD and sim_so101.HOME_LEROBOT is so101.HOME_LEROBOT
    assert features.SO101_JOINT_NAMES is so101.JOINT_NAMES
    assert features.SO101_MOTOR_FEATURE_NAMES is so101.MOTOR_FEATURE_NAMES


def test_hw_and_description_import_neither_sim_nor_jax():
    code = ("import sys, jaxact.so101, jaxact.hw.so101, jaxact.hw.emulator\n"
            "bad = sorted(m for m in sys.modules if m.startswith(('jaxact.sim', 'jaxact.models', 'jax.', 'flax', "
            "'mujoco')) or m == 'jax')\n"
            "print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr


def test_normalisation_matches_lerobot_exactly():
    cases = json.loads(LEROBOT_NORMALIZATION.read_text())["cases"]
    assert len(cases) > 100
    for case in cases:
        cal = MotorCalibration(id=1, **case["calibration"])
        for mode_name, expected in case["output"].items():
            mode = NormMode(mode_name)
            if case["direction"] == "normalize":
                assert so101.steps_to_units(case["input"], cal, mode) == expected, case
            else:
                assert so101.units_to_steps(case["input"], cal, mode) == expected, case


def test_known_values_of_lerobots_units():
    cal = MotorCalibration(id=1, drive_mode=0, homing_offset=0, range_min=500, range_max=3500)
    assert so101.steps_to_units(2048, cal, NormMode.DEGREES) == pytest.approx(4.2198, abs=1e-4)
    assert so101.units_to_steps(10.0, cal, NormMode.DEGREES) == 2113
    assert so101.units_to_steps(10.0, cal, NormMode.RANGE_0_100) == 800
    assert so101.steps_to_units(5000, cal, NormMode.RANGE_0_100) == 100.0  # RANGE modes clamp
    assert so101.unit_limits(cal, NormMode.DEGREES) == pytest.approx((-131.868, 131.868), abs=1e-3)
    assert so101.unit_limits(cal, NormMode.RANGE_0_100) == (0.0, 100.0)
    with pytest.raises(CalibrationError, match="range_min == range_max"):
        so101.steps_to_units(5, MotorCalibration(1, 0, 0, 7, 7), NormMode.DEGREES)


@given(st.integers(0, 4000), st.integers(1, 4095), st.integers(0, 4095))
def test_degrees_round_trip_within_one_step(lo, span, steps):
    cal = MotorCalibration(1, 0, 0, lo, min(4095, lo + span))
    back = so101.units_to_steps(so101.steps_to_units(steps, cal, NormMode.DEGREES), cal, NormMode.DEGREES)
    assert abs(back - steps) <= 1


@given(st.integers(0, 4000), st.integers(1, 4095), st.integers(0, 4095), st.integers(0, 1))
def test_range_0_100_stays_in_range_and_round_trips(lo, span, steps, drive_mode):
    cal = MotorCalibration(1, drive_mode, 0, lo, min(4095, lo + span))
    value = so101.steps_to_units(steps, cal, NormMode.RANGE_0_100)
    assert 0.0 <= value <= 100.0
    back = so101.units_to_steps(value, cal, NormMode.RANGE_0_100)
    assert abs(back - min(max(steps, cal.range_min), cal.range_max)) <= 1


def test_reads_the_file_lerobot_wrote_and_writes_it_back_byte_for_byte(tmp_path):
    cal = so101.load_calibration(LEROBOT_CALIBRATION)
    assert list(cal) == list(so101.JOINT_NAMES)
    assert cal["shoulder_pan"] == MotorCalibration(id=1, drive_mode=0, homing_offset=53, range_min=900, range_max=3300)
    assert (cal["wrist_roll"].range_min, cal["wrist_roll"].range_max) == (0, 4095)
    out = so101.save_calibration(tmp_path / "copy.json", cal)
    assert out.read_bytes() == LEROBOT_CALIBRATION.read_bytes()


def test_calibration_round_trip(tmp_path):
    cal = calibration(gripper=MotorCalibration(6, 1, -2047, 0, 4095))
    path = so101.save_calibration(tmp_path / "robots" / "so_follower" / "arm.json", cal)
    assert so101.load_calibration(path) == cal
    assert path.read_text() == so101.calibration_to_json(cal)
    assert not path.read_text().endswith("\n")  # as draccus writes it
    assert [p.name for p in path.parent.iterdir()] == ["arm.json"]  # the temporary file is gone


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.pop("gripper"), r"missing \['gripper'\]"),
    (lambda d: d.update(tail=dict(d["gripper"])), r"unexpected \['tail'\]"),
    (lambda d: d["elbow_flex"].pop("range_max"), r"joint 'elbow_flex': .*missing \['range_max'\]"),
    (lambda d: d["elbow_flex"].update(speed=3), r"joint 'elbow_flex': .*unexpected \['speed'\]"),
    (lambda d: d["wrist_flex"].update(homing_offset=1.5), r"joint 'wrist_flex': field 'homing_offset' must be an int"),
    (lambda d: d["wrist_flex"].update(id=True), r"field 'id' must be an int"),
    (lambda d: d["shoulder_lift"].update(id=7), r"joint 'shoulder_lift': id 7, expected 2"),
    (lambda d: d["gripper"].update(homing_offset=2048), r"homing_offset 2048 outside -2047..2047"),
    (lambda d: d["gripper"].update(range_min=3000, range_max=3000), r"range_min 3000, range_max 3000"),
    (lambda d: d["gripper"].update(drive_mode=2), r"drive_mode 2, expected 0 or 1"),
])
def test_bad_calibration_files_name_file_joint_and_field(tmp_path, mutate, message):
    data = json.loads(LEROBOT_CALIBRATION.read_text())
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(CalibrationError, match=message) as info:
        so101.load_calibration(path)
    assert str(path) in str(info.value)


def test_unreadable_calibration_files(tmp_path):
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(CalibrationError, match="x.json: not valid JSON"):
        so101.load_calibration(tmp_path / "x.json")
    (tmp_path / "y.json").write_text("[1, 2]")
    with pytest.raises(CalibrationError, match="expected a JSON object of joints, got list"):
        so101.load_calibration(tmp_path / "y.json")
    with pytest.raises(CalibrationError, match="no calibration file"):
        so101.load_calibration(tmp_path / "missing.json")


def test_calibration_paths_follow_lerobot(monkeypatch, tmp_path):
    monkeypatch.delenv("HF_LEROBOT_CALIBRATION", raising=False)
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "home"))
    assert so101.calibration_path("arm", leader=False) == tmp_path / "home/calibration/robots/so_follower/arm.json"
    assert so101.calibration_path("arm", leader=True) == tmp_path / "home/calibration/teleoperators/so_leader/arm.json"
    monkeypatch.setenv("HF_LEROBOT_CALIBRATION", str(tmp_path / "cal"))
    assert so101.calibration_path(None, leader=False) == tmp_path / "cal/robots/so_follower/None.json"
    assert so101.calibration_path("a", leader=True, calibration_dir=tmp_path) == tmp_path / "a.json"
    monkeypatch.delenv("HF_LEROBOT_CALIBRATION")
    monkeypatch.delenv("HF_LEROBOT_HOME")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    assert so101.default_calibration_root() == tmp_path / "hf/lerobot/calibration"


def test_check_lerobot_units_names_the_joint():
    with pytest.raises(ValueError, match="action: expected shape"):
        so101.check_lerobot_units([1.0, 2.0])
    with pytest.raises(ValueError, match="non-finite values for elbow_flex"):
        so101.check_lerobot_units([0, 0, float("nan"), 0, 0, 0])
