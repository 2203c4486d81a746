"""Test-session setup shared by every test module.

Two CPU host devices, so data-parallel training can be tested against the single-device step on a laptop/CI CPU.
XLA reads this flag when the first backend initialises, which happens after this file is imported (pytest
imports conftest.py before any test module touches a device). Single-device code is unaffected: arrays still
land on device 0 unless sharded explicitly.
"""

import os

_FLAG = "--xla_force_host_platform_device_count=2"
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()

# The ACT fixtures' LeRobot weights are committed xz-compressed (tests/fixtures/unpack.py); unpack them once.
import sys as _sys
from pathlib import Path as _Path

_sys.path.insert(0, str(_Path(__file__).resolve().parent / "fixtures"))
from unpack import unpack_fixtures as _unpack_fixtures  # noqa: E402

_unpack_fixtures()


def pytest_report_header(config):
    """The versions this run tested, in the session header (the README names the ones CI last used)."""
    import platform
    from importlib import metadata

    names = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "mujoco", "mujoco-mjx", "av", "pyarrow", "numpy")
    versions = []
    for name in names:
        try:
            versions.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            versions.append(f"{name} (not installed)")
    return [f"jaxact tested with Python {platform.python_version()}: " + ", ".join(versions)]
