"""evrl: TorchRL components for learning visuomotor policies from event cameras."""
from __future__ import annotations

import os

# Headless rendering by default. MuJoCo reads MUJOCO_GL once, at its first import (torchrl.envs imports it),
# so this only helps when evrl is imported first; export MUJOCO_GL yourself to choose another backend.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
