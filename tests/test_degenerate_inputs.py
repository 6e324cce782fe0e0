"""Degenerate parameters and inputs are refused at once with a message naming them (not deep in a later step)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from evrl import events as ev
from evrl.envs import DroneObstacleEnv
from evrl.transforms import BackgroundActivity, EventSimulator, PadEvents


@pytest.mark.parametrize("kwargs, match", [({"threshold": math.inf}, "threshold must be a finite"),
                                           ({"threshold": 1e-300}, "threshold must be at least"),
                                           ({"threshold": 0.2, "threshold_off": 1e-9}, "threshold_off must be at"),
                                           ({"threshold": 0.2, "shot_noise_rate_hz": math.inf},
                                            "shot_noise_rate_hz must be a finite")])
def test_simulator_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        EventSimulator(**kwargs)


def test_zero_pixel_frames_are_refused():
    td = TensorDict(pixels=torch.zeros(2, 0, 0, 3, dtype=torch.uint8), time=torch.zeros(2, 1, dtype=torch.float64),
                    batch_size=[2])
    with pytest.raises(ValueError, match="at least one pixel"):
        EventSimulator(0.2)(td)


def test_background_activity_rate_and_windows():
    with pytest.raises(ValueError, match="rate_hz must be a finite"):
        BackgroundActivity(math.inf)
    td = TensorDict(events=ev.from_csr(torch.zeros(0, 4), torch.tensor([0, 0])),
                    event_window=torch.tensor([[0.01, 0.0]], dtype=torch.float64), batch_size=[1])
    with pytest.raises(ValueError, match="t_end >= t_start"):
        BackgroundActivity(10.0, sensor_size=(4, 4), seed=0)(td)


def test_decreasing_offsets_and_fractional_capacity():
    with pytest.raises(ValueError, match="non-decreasing"):
        ev.from_csr(torch.zeros(2, 4), torch.tensor([0, 2, 1, 2]))
    with pytest.raises(ValueError, match="capacity"):
        PadEvents(capacity=2.7)


def test_drone_env_camera_size_and_fractional_actions():
    with pytest.raises(ValueError, match="camera_size"):
        DroneObstacleEnv(camera_size=0)
    env = DroneObstacleEnv(camera_size=16)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="discrete action"):
        env.step(np.float64(1.5))
    env.close()
