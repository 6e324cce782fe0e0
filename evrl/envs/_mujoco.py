"""Imports MuJoCo, turning a missing or broken OpenGL backend into an error that says what to do.

The drone envs render headless: where ``MUJOCO_GL`` is unset when MuJoCo is first imported here, it is set to
``egl`` (Mesa's EGL, which needs no display). MuJoCo reads it once, at its first import, so the default only helps
when nothing imported MuJoCo before (``torchrl.envs`` does): export ``MUJOCO_GL`` to be sure.
"""
from __future__ import annotations

import os
import sys

GL_HELP = (
    "Try MUJOCO_GL=egl (Debian: apt-get install libegl1 libgl1-mesa-dri) or MUJOCO_GL=osmesa "
    "(Debian: apt-get install libosmesa6); MUJOCO_GL=glfw needs a display. MuJoCo reads MUJOCO_GL once, when "
    "it is first imported (torchrl.envs imports it too): export it in the shell, or set os.environ before "
    "those imports."
)


def gl_error(exc: BaseException) -> RuntimeError:
    backend = os.environ.get("MUJOCO_GL", "<unset>")
    return RuntimeError(f"could not set up OpenGL for MuJoCo rendering (MUJOCO_GL={backend}): {exc}. {GL_HELP}")


if "mujoco" not in sys.modules:
    os.environ.setdefault("MUJOCO_GL", "egl")
try:
    import mujoco  # noqa: E402  (mujoco loads its GL backend at import time)
except (RuntimeError, AttributeError, ImportError, OSError) as exc:  # what the GL backends raise
    raise gl_error(exc) from exc

__all__ = ["GL_HELP", "gl_error", "mujoco"]
