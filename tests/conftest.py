"""Test-session setup shared by every test module.

Two CPU host devices, so data-parallel training can be tested against the single-device step on a laptop/CI CPU.
XLA reads this flag when the first backend initialises, which happens after this file is imported (pytest
imports conftest.py before any test module touches a device). Single-device code is unaffected: arrays still
land on device 0 unless sharded explicitly.
"""

import atexit
import os
import shutil
import sys
import tempfile

import pytest

_FLAG = "--xla_force_host_platform_device_count=2"
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()

# A persistent compilation cache private to this test session: MJX programs take minutes to compile on a CPU, and
# the session compiles some of them more than once (in the subprocesses of command-line tests, in each pytest-xdist
# worker, after a cache of compiled functions dropped them). The first process of the session makes the folder and
# removes it at exit; the processes it starts inherit it through the environment. Never a user's own cache: an
# inherited JAX_COMPILATION_CACHE_DIR is replaced for the session.
_CACHE_ENV = "JAXACT_TEST_SESSION_COMPILATION_CACHE"
if not os.path.isdir(os.environ.get(_CACHE_ENV, "")):
    os.environ[_CACHE_ENV] = tempfile.mkdtemp(prefix="jaxact-test-xla-cache-")
    atexit.register(shutil.rmtree, os.environ[_CACHE_ENV], ignore_errors=True)
os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[_CACHE_ENV]
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "1"  # programs that compile in under a second: not kept
if "jax" in sys.modules:  # imported before this file (a plugin): its config already read the environment
    import jax

    jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE_ENV])

# The ACT fixtures' LeRobot weights are committed xz-compressed (tests/fixtures/unpack.py); unpack them once.
from pathlib import Path as _Path

sys.path.insert(0, str(_Path(__file__).resolve().parent / "fixtures"))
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


# ------------------------------------------------------------------------------------------ pytest-xdist
# The whole suite (``python -m pytest`` with no paths) runs in worker processes: XLA compiles a program on one core,
# and compiling dominates this suite, so two workers on a 2-core CPU take about half the time. Each test file is
# one unit of work (its module fixtures are built once); the sim files that share the compiled rollouts of
# tests/sim/sim_cases.py are one unit, so those are compiled once. The two longest units start first, one per
# worker; the others follow in file order.
_SHARED_SIM_CASES = ("test_collect.py", "test_env.py", "test_evaluate.py", "test_evaluate_sharded.py",
                     "test_expert.py")
_LONGEST_FIRST = ("sim/sim_cases", "test_cli.py")
_MAX_WORKERS = 4  # each worker holds its own compiled programs (~2 GB)


def _cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (pyproject's addopts): up to 4 workers for the whole suite; in-process when given paths."""
    if config.args_source != pytest.Config.ArgsSource.TESTPATHS or _cpu_count() < 2:
        return 0
    return min(_cpu_count(), _MAX_WORKERS)


def _work_unit(nodeid: str) -> str:
    """The unit of work of a test id (``tests/sim/test_env.py::test_x`` -> ``tests/sim/sim_cases``)."""
    path = nodeid.split("::", 1)[0]
    folder, _, name = path.rpartition("/")
    return f"{folder}/sim_cases" if folder.endswith("sim") and name in _SHARED_SIM_CASES else path


try:  # pytest-xdist, the dev extra's: it calls the hook below; without it pytest never does
    from xdist.scheduler import LoadScopeScheduling
except ImportError:
    LoadScopeScheduling = None


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    class _WorkUnits(LoadScopeScheduling):
        def _split_scope(self, nodeid):
            return _work_unit(nodeid)

    return _WorkUnits(config, log)


def pytest_collection_modifyitems(config, items):
    if hasattr(config, "workerinput"):  # an xdist worker: its order is the order units are handed out
        def rank(item):
            unit = _work_unit(item.nodeid)
            return next((i for i, first in enumerate(_LONGEST_FIRST) if unit.endswith(first)), len(_LONGEST_FIRST))

        items.sort(key=rank)  # stable: file order otherwise
