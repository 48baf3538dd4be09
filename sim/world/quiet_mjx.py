"""`mujoco.mjx`, imported without its two "Failed to import warp" lines.

mujoco.mjx.warp tries the optional NVIDIA Warp backend at import and `print`s to stdout when it is
missing ("Failed to import warp: ...", "Failed to import mujoco_warp: ..."); the simulator uses
MJX's JAX backend (`impl="jax"`), so those lines are noise for every command. This module imports
mjx once with stdout captured, drops exactly those two lines and passes anything else through.
"""

from __future__ import annotations

import contextlib
import io
import re
import sys

WARP_MISSING = re.compile(r"^Failed to import (warp|mujoco_warp): ")


def _import_mjx():
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        from mujoco import mjx
    kept = [line for line in captured.getvalue().splitlines(keepends=True) if not WARP_MISSING.match(line)]
    sys.stdout.write("".join(kept))
    return mjx


mjx = _import_mjx()
