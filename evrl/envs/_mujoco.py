"""Imports MuJoCo, turning a missing or broken OpenGL backend into an error that says what to do."""
from __future__ import annotations

import os

GL_HELP = (
    "Try MUJOCO_GL=egl (Debian: apt-get install libegl1 libgl1-mesa-dri) or MUJOCO_GL=osmesa "
    "(Debian: apt-get install libosmesa6); MUJOCO_GL=glfw needs a display. MuJoCo reads MUJOCO_GL once, when "
    "it is first imported (torchrl.envs imports it too): export it in the shell, or set os.environ before "
    "those imports."
)


def gl_error(exc: BaseException) -> RuntimeError:
    backend = os.environ.get("MUJOCO_GL", "<unset>")
    return RuntimeError(f"could not set up OpenGL for MuJoCo rendering (MUJOCO_GL={backend}): {exc}. {GL_HELP}")


try:
    import mujoco  # noqa: E402  (mujoco loads its GL backend at import time)
except (RuntimeError, AttributeError, ImportError, OSError) as exc:  # what the GL backends raise
    raise gl_error(exc) from exc

__all__ = ["GL_HELP", "gl_error", "mujoco"]
