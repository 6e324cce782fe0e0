"""Environments: a synthetic moving-pattern camera env (no renderer needed) and MuJoCo drone courses."""
from __future__ import annotations

from evrl.envs.synthetic import MovingBarEnv

__all__ = ["MovingBarEnv"]
