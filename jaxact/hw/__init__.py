"""The hardware side of jaxact: the Feetech STS3215 bus, the SO-101 arms, policy bundles, cameras, the real-time
loop, recording and replay.

- ``jaxact.hw.feetech``: packets, the STS3215 control table, :class:`~jaxact.hw.feetech.FeetechBus` (a safe bus
  driver) and its ``FeetechError`` hierarchy.
- ``jaxact.hw.emulator``: :class:`~jaxact.hw.emulator.FeetechEmulator`, a pty bus of emulated STS3215 servos for
  tests and for trying clients without an arm (``python -m jaxact.hw.emulator``).
- ``jaxact.hw.so101``: :class:`~jaxact.hw.so101.SO101Follower` and :class:`~jaxact.hw.so101.SO101Leader` in
  LeRobot's units and calibration files, with the safety stops.
- ``jaxact.hw.export``: ``export_policy`` / ``load_policy``, self-contained policy bundles (loading needs only
  JAX, numpy and safetensors).
- ``jaxact.hw.camera``: :class:`~jaxact.hw.camera.Camera` (PyAV: a V4L2 device, a URL or a video file), read by a
  background thread that keeps the newest frame.
- ``jaxact.hw.loop``: ``run_policy``, the real-time loop (fixed rate, deadline accounting, a per-tick log, chunk
  inference in the background, the arm's safe stop on every exit).
- ``jaxact.hw.record``: ``teleop``, ``record`` (LeRobotDataset v3.0 episodes) and ``replay``.

The SO-101 description (joint names, ids, units, calibration format) is ``jaxact.so101``. The bus modules need
pyserial (the ``hw`` extra) and nothing from ``jaxact.sim``.
"""

import importlib

# Names -> their modules, imported on first use, so that ``import jaxact.hw.so101`` (the bus and the arms) loads
# neither JAX nor PyAV.
_EXPORTS = {
    "jaxact.hw.camera": ("Camera", "CameraConfig", "CameraError", "CameraFrame", "open_cameras"),
    "jaxact.hw.export": ("ExportedPolicy", "PolicyBundleError", "export_policy", "load_policy"),
    "jaxact.hw.loop": ("LoopError", "RunConfig", "RunResult", "run_policy", "safe_stop"),
    "jaxact.hw.record": ("RecordConfig", "RecordEvents", "RecordResult", "ReplayResult", "record", "replay",
                         "teleop"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module 'jaxact.hw' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_MODULE_OF))
