"""``mujoco.mjx`` imported without its two "Failed to import warp" lines.

mujoco-mjx tries its optional Warp (GPU) backend at import and ``print``s the ImportError when the ``warp``
package is absent, which it always is here (the Warp backend is not used: this project runs MJX-JAX or
MuJoCo C). Only those exact lines, for exactly that missing module, are dropped; anything else the import
prints (another import error of Warp, a real warning) is passed on unchanged.
"""

from __future__ import annotations

import contextlib
import io
import sys

_EXPECTED = ("Failed to import warp: No module named 'warp'",
             "Failed to import mujoco_warp: No module named 'warp'")


def import_mjx():
    """The ``mujoco.mjx`` module (imported once per process, quietly)."""
    if "mujoco.mjx" in sys.modules:
        return sys.modules["mujoco.mjx"]
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):
        import mujoco.mjx as mjx
    for line in passed_on(captured.getvalue()):
        print(line)
    return mjx


def passed_on(printed: str) -> list[str]:
    """The lines of what the import printed that are not the expected missing-Warp notices."""
    return [line for line in printed.splitlines() if line.strip() not in _EXPECTED]
