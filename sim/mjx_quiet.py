"""``mujoco.mjx`` imported without the optional-backend notices it prints.

mujoco-mjx 3.17 tries to import its Warp backend when ``mujoco.mjx`` is first imported
and, where Warp is not installed, prints ``Failed to import warp: ...`` and ``Failed to
import mujoco_warp: ...`` to stdout. jaxtog runs MJX's JAX implementation only, so these
lines tell the user nothing about their run (and every CPU MuJoCo worker process
printed them again). The import here captures stdout while ``mujoco.mjx`` loads and
passes on every other line unchanged.
"""
from __future__ import annotations

import contextlib
import io
import sys

WARP_NOTICES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def import_mjx():
    """The ``mujoco.mjx`` module (imported once, the Warp notices dropped)."""
    if "mujoco.mjx" in sys.modules:
        return sys.modules["mujoco.mjx"]
    captured = io.StringIO()
    try:
        with contextlib.redirect_stdout(captured):
            from mujoco import mjx
    finally:
        kept = [line for line in captured.getvalue().splitlines(keepends=True)
                if not line.startswith(WARP_NOTICES)]
        if kept:
            sys.stdout.write("".join(kept))
    return mjx


mjx = import_mjx()
