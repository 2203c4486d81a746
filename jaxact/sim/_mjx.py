"""``mujoco.mjx``, imported once without the notice its optional Warp backend prints when Warp is absent.

MJX 3.3+ prints ``Failed to import warp: ...`` and ``Failed to import mujoco_warp: ...`` on standard output at
import time when NVIDIA Warp is not installed. jaxact runs MJX's JAX backend only, so that is no problem and is
logged at DEBUG level (logger ``jaxact.sim``) instead; any other output of the import is passed through.
"""

from __future__ import annotations

import contextlib
import io
import logging
import sys

_LOGGER = logging.getLogger("jaxact.sim")
_WARP_NOTICES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def _import_mjx():
    if "mujoco.mjx" in sys.modules:  # imported before jaxact: whatever it printed has been printed
        return sys.modules["mujoco.mjx"]
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        from mujoco import mjx
    for line in captured.getvalue().splitlines():
        if line.startswith(_WARP_NOTICES):
            _LOGGER.debug("MJX's optional Warp backend is not used: %s", line)
        else:
            print(line)
    return mjx


mjx = _import_mjx()
