"""Shared pieces of the hw loop tests: a flat-colour video file, a tiny robot, tiny policies."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np


def frame_level(index: int) -> int:
    """The grey level of frame ``index`` in :func:`write_video` files (readable back within a few levels)."""
    return 16 + 20 * (index % 11)


def write_video(path: Path, num_frames: int = 8, fps: int = 20, size_hw=(48, 64)) -> Path:
    """An H.264 file whose frame i is one flat grey ``frame_level(i)``, ``fps`` frames a second."""
    height, width = size_hw
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps, options={"crf": "0", "g": "1"})
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for index in range(num_frames):
            image = np.full((height, width, 3), frame_level(index), np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def read_level(image: np.ndarray) -> int:
    """The frame index (mod 11) a flat grey frame of :func:`write_video` encodes."""
    return int(round((float(image.mean()) - 16) / 20)) % 11


class FakeArm:
    """An arm for loop tests: ``read_positions`` returns (6,) whose first entry counts the reads (so each
    observation says which read it was), ``send_action`` records the goals; faults are injected per call."""

    def __init__(self, faults=None, send_delay_s=None):
        self.reads = 0
        self.sent: list[np.ndarray] = []
        self.connected = True
        self.faults = dict(faults or {})  # {("read" | "send", call number): exception}
        self.send_delay_s = dict(send_delay_s or {})  # {call number: seconds}

    def read_positions(self) -> np.ndarray:
        error = self.faults.get(("read", self.reads))
        self.reads += 1
        if error is not None:
            raise error
        if not self.connected:
            raise RuntimeError("FakeArm is disconnected")
        return np.array([self.reads - 1, 0, 0, 0, 0, 50], np.float32)

    def send_action(self, action) -> np.ndarray:
        import time

        call = len(self.sent)
        if not self.connected:
            raise RuntimeError("FakeArm is disconnected")
        error = self.faults.get(("send", call))
        if error is not None:
            raise error
        if call in self.send_delay_s:
            time.sleep(self.send_delay_s[call])
        self.sent.append(np.asarray(action, np.float32))
        return self.sent[-1]

    def disconnect(self) -> None:
        self.connected = False


def counting_policy(execution, chunk_size=6, image_key="observation.images.top"):
    """A Policy whose chunk from an observation with state[0] = r holds action j = 1000 * r + j (all joints,
    joint k + k / 10), plus 0 * the image mean (the image is read)."""
    import jax.numpy as jnp

    from jaxact.models.policy import Policy, PolicySpec

    def chunk_fn(params, obs):
        read = obs["observation.state"][:, :1]
        offsets = jnp.arange(chunk_size, dtype=jnp.float32)[None, :, None]
        joints = jnp.arange(6, dtype=jnp.float32)[None, None, :] / 10
        brightness = obs[image_key].mean(axis=(1, 2, 3))[:, None, None]
        return 1000.0 * read[:, :, None] + offsets + joints + 0.0 * brightness

    spec = PolicySpec(image_keys=(image_key,), state_dim=6, action_dim=6, chunk_size=chunk_size)
    return Policy(chunk_fn, {}, spec, execution)


def holding_policy(execution, chunk_size=6, image_key="observation.images.top"):
    """A Policy whose chunk holds the observed state, plus j / 10 degree on the shoulder pan at step j."""
    import jax.numpy as jnp

    from jaxact.models.policy import Policy, PolicySpec

    def chunk_fn(params, obs):
        state = obs["observation.state"][:, None, :]
        ramp = jnp.arange(chunk_size, dtype=jnp.float32)[None, :, None] / 10 * jnp.eye(6)[0]
        brightness = obs[image_key].mean(axis=(1, 2, 3))[:, None, None]
        return state + ramp + 0.0 * brightness

    spec = PolicySpec(image_keys=(image_key,), state_dim=6, action_dim=6, chunk_size=chunk_size)
    return Policy(chunk_fn, {}, spec, execution)


def write_calibration(directory, arm_id: str, *, leader: bool):
    """A LeRobot calibration file for an emulated arm: no homing offset, range 1000..3000 (the wrist roll the full
    turn), where jaxact.hw.so101 looks for ``arm_id``."""
    from jaxact import so101

    calibration = {}
    for name in so101.JOINT_NAMES:
        full = name == so101.FULL_TURN_JOINT
        calibration[name] = so101.MotorCalibration(id=so101.MOTOR_IDS[name], drive_mode=0, homing_offset=0,
                                                   range_min=0 if full else 1000, range_max=4095 if full else 3000)
    path = so101.calibration_path(arm_id, leader=leader, calibration_dir=directory)
    so101.save_calibration(path, calibration)
    return path


def inject_after_goals(emulator, goals: int, inject):
    """Run ``inject()`` on a thread once the emulator has received ``goals`` more SYNC_WRITEs (goal writes)."""
    import threading

    start = len(emulator.instructions("SYNC_WRITE"))

    def wait_then_inject():
        emulator.wait_for_instructions(start + goals, "SYNC_WRITE", timeout_s=30.0)
        inject()

    thread = threading.Thread(target=wait_then_inject, daemon=True)
    thread.start()
    return thread


def apply_fault(emulator, kind: str, servo_id: int = 3) -> None:
    """One of the emulator's faults on a servo: its reply faults (persistent), a latched overload, overheating."""
    from jaxact.hw import feetech

    if kind == "overload":
        emulator.inject_error(servo_id, feetech.ERROR_OVERLOAD)
    elif kind == "overheat":
        emulator.set_temperature(servo_id, 80)
    elif kind == "undervoltage":
        emulator.set_voltage(servo_id, 30)
    else:
        emulator.inject(servo_id, kind, delay_s=0.2)


def printed_json(out: str):
    """The JSON object a command printed (importing MuJoCo may print a line or two before it)."""
    import json

    return json.loads(out[out.index("{"):])
