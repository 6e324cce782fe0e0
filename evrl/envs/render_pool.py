"""RenderPool: the forward cameras of several drone courses rendered side by side in threads.

MuJoCo's bindings release the GIL while they build a scene and render it, and Mesa's llvmpipe (``MUJOCO_GL=egl``
on a machine without a GPU, with ``LP_NUM_THREADS=0``: evrl's default) rasterises in the calling thread, so the
courses of a :class:`~evrl.envs.DroneBatchEnv` render on as many cores as the pool has threads. Each course keeps
its own renderer and GL context; a context is current in one thread at a time (EGL refuses another thread's
``eglMakeCurrent`` of it), so every render here releases its context when done, and the calling thread releases
whatever it holds before handing courses to the workers: any thread may then render any course next. The frames
are the same bytes a serial loop renders (tests/test_batched_env.py): the run does not change, only its speed.
"""
from __future__ import annotations

import logging
import os
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from evrl.envs.drone import DroneObstacleEnv

log = logging.getLogger(__name__)


def threaded_rendering_supported() -> bool:
    """Whether MuJoCo renders through EGL here (``MUJOCO_GL=egl``), whose contexts this pool knows how to hand
    from thread to thread; other backends render serially."""
    return os.environ.get("MUJOCO_GL", "").strip().lower() == "egl"


def release_gl_context() -> None:
    """Make no EGL context current in the calling thread (so another thread may make it current)."""
    from mujoco import egl

    if egl.EGL_DISPLAY is not None and egl.EGL.eglGetCurrentContext():
        egl.EGL.eglMakeCurrent(egl.EGL_DISPLAY, egl.EGL.EGL_NO_SURFACE, egl.EGL.EGL_NO_SURFACE,
                               egl.EGL.EGL_NO_CONTEXT)


def _frame_released(env: DroneObstacleEnv) -> np.ndarray:
    try:
        return env._camera_frame()
    finally:
        release_gl_context()


class RenderPool:
    """Renders the forward camera of several courses in ``threads`` threads.

    Args:
        threads: worker threads (>= 2; one thread is a serial loop, which needs no pool).

    Examples:
        >>> from evrl.envs import DroneBatchEnv
        >>> env = DroneBatchEnv(4, course="poles", camera_size=16, render_threads=2)
        >>> env.rollout(3)["next", "pixels"].shape
        torch.Size([4, 3, 16, 16, 3])
        >>> env.close()
    """

    def __init__(self, threads: int):
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 2:
            raise ValueError(f"threads must be an int >= 2 (one thread renders serially, without a pool), "
                             f"got {threads!r}.")
        if not threaded_rendering_supported():
            raise RuntimeError(f"threaded rendering needs MUJOCO_GL=egl (got "
                               f"{os.environ.get('MUJOCO_GL', '<unset>')!r}); render serially (render_threads=1).")
        self.threads = threads
        self._executor: ThreadPoolExecutor | None = None

    def frames(self, envs: list[DroneObstacleEnv]) -> list[np.ndarray]:
        """Each env's camera frame of its current state (its :meth:`_observe_state` already taken), in order."""
        if self._executor is None:
            self._executor = ThreadPoolExecutor(self.threads, thread_name_prefix="evrl-render")
        release_gl_context()  # a context made or last used in this thread must be free for the workers
        return list(self._executor.map(_frame_released, envs))

    def close(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None

    def __getstate__(self):
        """A copy (pickling, ``copy.deepcopy``) starts its own threads when it first renders."""
        return {"threads": self.threads, "_executor": None}
