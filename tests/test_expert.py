"""DroneExpert: the privileged expert flies real courses; the sensor variant uses only what the camera could see;
a layout with no flight is reported, not crashed into blindly."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from evrl.envs import DroneObstacleEnv, make_drone_env
from evrl.rl.expert import DroneExpert


def _entry(obstacles, seen=None, position=(0.0, 0.0), lane=(5.0, -5.0, 100.0)):
    """A hand-built privileged entry: ``obstacles`` rows (dx, dy, radius) relative to the drone."""
    k = max(len(obstacles), 1)
    rows = np.zeros((k, 4), dtype=np.float32)
    rows[:len(obstacles), :3] = np.asarray(obstacles, dtype=np.float32).reshape(-1, 3)
    mask = np.zeros(k, dtype=bool)
    mask[:len(obstacles)] = True
    seen = mask if seen is None else np.r_[seen, np.zeros(k - len(seen), dtype=bool)]
    return TensorDict({"privileged": {"obstacles": torch.from_numpy(rows), "mask": torch.from_numpy(mask),
                                      "seen": torch.from_numpy(seen), "lane": torch.tensor(lane, dtype=torch.float32),
                                      "position": torch.tensor(position, dtype=torch.float64)}}, batch_size=[])


def test_the_sensor_expert_ignores_what_the_camera_has_not_seen():
    """A pole 1 m dead ahead that the camera has not seen (behind a frame edge, say): the sensor expert flies on as if
    it were not there, the full one turns; seen, the sensor expert turns too."""
    pole = [[1.0, 0.0, 0.4]]
    unseen, seen = _entry(pole, seen=np.array([False])), _entry(pole, seen=np.array([True]))
    empty = _entry([])
    sensor = DroneExpert(step=0.5, variant="sensor")
    assert int(sensor(unseen.clone())["action"]) == int(DroneExpert(0.5, "sensor")(empty.clone())["action"]) == 0
    assert int(sensor(seen.clone())["action"]) in (1, 2)
    assert int(DroneExpert(step=0.5, variant="full")(unseen.clone())["action"]) in (1, 2)


def test_what_the_env_marks_seen_is_the_frustum_and_view_distance():
    """Poles behind the drone, beyond the view distance, or outside the 90-degree field of view are not seen; one
    ahead in view is; a part once seen stays seen for the episode."""
    poles = ((10.0, 0.0, 0.3), (-5.0, 0.0, 0.3), (35.0, 0.0, 0.3), (3.0, 4.5, 0.3))  # ahead, behind, far, aside
    env = DroneObstacleEnv(course="empty", lane=0, camera=False, privileged=True, view_distance=30.0,
                           course_kwargs={"extra_obstacles": poles})
    obs, _ = env.reset(seed=0, options={"start": (0.0, 0.0)})
    assert obs["privileged"]["seen"].tolist() == [True, False, False, False]
    rel = obs["privileged"]["obstacles"]
    assert rel[:, :2].ravel().tolist() == pytest.approx([10.0, 0.0, -5.0, 0.0, 35.0, 0.0, 3.0, 4.5])
    assert rel[:, 2].tolist() == pytest.approx([0.3] * 4)
    assert obs["privileged"]["lane"].tolist() == pytest.approx([5.0, -5.0, 100.0])
    for _ in range(60):  # 6 m on: the pole 56 degrees off axis is behind, never seen; the far one is in range
        obs, *_ = env.step(0)
    assert obs["privileged"]["seen"].tolist() == [True, False, True, False]


def test_the_expert_flies_fresh_layouts_of_every_course():
    for course in ("poles", "cones", "gates"):
        env = make_drone_env(course=course, lane="heldout", control_hz=100, camera=False, privileged=True,
                             randomize_layout=True, num_envs=4)
        expert = DroneExpert.for_env(env, "sensor")
        env.set_seed(5)
        roll = env.rollout(2000, expert, break_when_any_done=True)
        done = roll["next", "done"][:, -1, 0]
        assert bool(roll["next", "success"][:, -1, 0][done].all()), course
        assert not bool(roll["expert", "stuck"].any())


def test_a_wall_of_poles_leaves_the_expert_stuck_and_says_so():
    wall = [[3.0, y, 0.45] for y in np.arange(-5.0, 5.01, 0.8)]
    out = DroneExpert(step=0.1, variant="full")(_entry(wall))
    assert bool(out["expert", "stuck"]) and torch.isinf(out["expert", "action_value"]).all()


def test_continuous_actions_are_headings():
    env = make_drone_env(course="poles", lane="heldout", camera=False, privileged=True, action_type="continuous")
    expert = DroneExpert.for_env(env)
    td = expert(env.reset())
    assert td["action"].shape == (1,) and float(td["action"]) in (-1.0, 0.0, 1.0)
    env.rand_step(td)  # the action is in the env's own space


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="variant"):
        DroneExpert(0.1, variant="oracle")
    with pytest.raises(ValueError, match="privileged=True"):
        DroneExpert.for_env(make_drone_env(course="poles", camera=False))
    with pytest.raises(ValueError, match="step"):
        DroneExpert(-1.0)
    assert math.isfinite(DroneExpert(0.1).step)
