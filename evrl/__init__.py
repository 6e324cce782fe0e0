"""evrl: TorchRL components for learning visuomotor policies from event cameras."""
from __future__ import annotations

import os

# Headless rendering by default. MuJoCo reads MUJOCO_GL once, at its first import (torchrl.envs imports it),
# so this only helps when evrl is imported first; export MUJOCO_GL yourself to choose another backend.
os.environ.setdefault("MUJOCO_GL", "egl")
# Mesa's llvmpipe renders a 64x64 frame faster in the calling thread than with a pool of render threads that
# compete with torch for the cores (1.5-1.7 against 2.3 ms per drone step with rendering, measured on 2 cores).
os.environ.setdefault("LP_NUM_THREADS", "0")

from evrl import _tensordict_fastpath  # noqa: E402  (after the environment above)

_tensordict_fastpath.install()

__version__ = "0.1.0"
