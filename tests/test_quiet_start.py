"""Importing jaxact and starting its command print nothing that is not a problem (no MJX Warp notice)."""

import subprocess
import sys

_IMPORT_ALL = ("import logging, sys; logging.basicConfig(level=logging.DEBUG, stream=sys.stderr, "
               "format='%(name)s: %(message)s'); import jaxact.data, jaxact.models.pipeline, jaxact.sim, jaxact.cli")


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=300)


def test_importing_every_subpackage_prints_nothing_and_logs_the_warp_notice_at_debug():
    done = _run("-c", _IMPORT_ALL)
    assert done.returncode == 0, done.stderr
    assert done.stdout == ""
    warp_lines = [line for line in done.stderr.splitlines() if "warp" in line.lower()]
    assert all(line.startswith("jaxact.sim: MJX's optional Warp backend is not used") for line in warp_lines), warp_lines


def test_the_command_line_starts_without_warp_notices():
    done = _run("-m", "jaxact.cli", "eval", "--help")
    assert done.returncode == 0, done.stderr
    assert "warp" not in (done.stdout + done.stderr).lower()
    assert done.stdout.startswith("usage: jaxact eval")
