"""Environments: MuJoCo drone obstacle courses (gymnasium ids registered on import) and a synthetic camera env.

Registered ids: ``evrl/DroneObstacles-v2`` (course, variant, lane... as kwargs) and named courses:
``evrl/DronePoles-v2``, ``evrl/DroneCones-v2``, ``evrl/DroneGates-v2`` (training variants), and for
evaluation ``evrl/DronePolesTexture-v2``, ``evrl/DronePolesShape-v2``, ``evrl/DronePolesTextureShape-v2``
(and the same for cones and gates), ``evrl/DronePolesMovingTexture-v2`` and ``evrl/DroneConesMovingTexture-v2``.
"""
from __future__ import annotations

import gymnasium as gym

# first: MuJoCo's GL backend loads at its import, and torchrl.envs (imported below) imports MuJoCo too; this import
# turns a missing or broken backend into evrl's error that says what to do
from evrl.envs import _mujoco  # noqa: F401
from evrl.envs.batched_env import DroneBatchEnv
from evrl.envs.drone import DroneObstacleEnv
from evrl.envs.synthetic import MovingBarEnv
from evrl.envs.torchrl_env import DroneTorchEnv, make_drone_env

_ENTRY = "evrl.envs.drone:DroneObstacleEnv"
# the id (with its version, see DroneObstacleEnv's version history) that policy checkpoints record and check
ENV_ID = f"evrl/DroneObstacles-v{DroneObstacleEnv.VERSION}"


def _register() -> None:
    if ENV_ID in gym.registry:
        return
    gym.register(id=ENV_ID, entry_point=_ENTRY)
    for course in ("poles", "cones", "gates"):
        for variant, tag in (("train", ""), ("texture", "Texture"), ("shape", "Shape"),
                             ("texture_shape", "TextureShape"), ("moving_texture", "MovingTexture")):
            if variant == "moving_texture" and course == "gates":
                continue  # square posts would turn too (CourseSpec refuses it)
            gym.register(id=f"evrl/Drone{course.capitalize()}{tag}-v{DroneObstacleEnv.VERSION}", entry_point=_ENTRY,
                         kwargs={"course": course, "variant": variant})


_register()

__all__ = ["ENV_ID", "DroneBatchEnv", "DroneObstacleEnv", "DroneTorchEnv", "MovingBarEnv", "make_drone_env"]
