"""TorchRL constructors for the drone env."""
from __future__ import annotations

import torch
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs import GymWrapper
from torchrl.envs.gym_like import default_info_dict_reader

from evrl.envs.drone import DroneObstacleEnv

INFO_KEYS = ("distance", "success", "collision")


def make_drone_env(device: str = "cpu", **kwargs) -> GymWrapper:
    """A TorchRL env (``GymWrapper``) around :class:`DroneObstacleEnv`; kwargs go to the gymnasium env.

    The TensorDict carries ``"pixels"``, ``"time"`` and the episode's ``"distance"``, ``"success"`` and
    ``"collision"`` (read from ``info``). Compose it with :class:`evrl.transforms.EventSimulator`.

    Examples:
        >>> from torchrl.envs import Compose, ExcludeTransform, TransformedEnv
        >>> from evrl.envs import make_drone_env
        >>> from evrl.transforms import EventSimulator, EventsToFrame
        >>> env = TransformedEnv(make_drone_env(course="poles", camera_size=32),
        ...                      Compose(EventSimulator(0.2), EventsToFrame("count"), ExcludeTransform("events")))
        >>> td = env.rollout(3)
        >>> td["next", "event_frame"].shape, td["next", "distance"].shape, td["next", "time"][-1].item()
        (torch.Size([3, 2, 32, 32]), torch.Size([3]), 0.015)
    """
    env = GymWrapper(DroneObstacleEnv(**kwargs), device=device)
    spec = Composite(
        distance=Unbounded(shape=(), dtype=torch.float64),
        success=Binary(n=None, shape=(), dtype=torch.bool),
        collision=Binary(n=None, shape=(), dtype=torch.bool),
        shape=(),
    )
    reader = default_info_dict_reader(list(INFO_KEYS), spec=spec)
    env.set_info_dict_reader(reader)
    return env
