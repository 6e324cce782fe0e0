"""DroneObstacleEnv: courses, kinematics per control rate, collisions, success, seeding, gym and TorchRL checks."""
from __future__ import annotations

import functools
import math
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.envs import Compose, ExcludeTransform, SerialEnv, TransformedEnv, check_env_specs

import evrl.envs  # noqa: F401  (registers the gymnasium ids)
from evrl.envs import DroneObstacleEnv, make_drone_env
from evrl.envs.courses import HELDOUT_DENSITY, LANE_DENSITY, OBSTACLE_KINDS, CourseSpec, build_course
from evrl.transforms import EventSimulator, EventsToFrame, PadEvents

SMALL = dict(camera_size=16)


def _fly(env, action, max_steps=10_000):
    """Step with one action until the episode ends; returns (steps, total reward, last reward, terminated, info)."""
    total = 0.0
    for steps in range(1, max_steps + 1):
        _, reward, term, trunc, info = env.step(action)
        total += reward
        if term or trunc:
            break
    return steps, total, reward, term, info


def _obstacles_per_lane(layout, parts_per_obstacle):
    return (np.bincount(layout.obstacle_lane, minlength=len(layout.lane_y)) // parts_per_obstacle).tolist()


@pytest.mark.parametrize("course, parts", [("poles", 1), ("cones", 1), ("gates", 3)])
def test_obstacle_counts_per_lane(course, parts):
    _, layout = build_course(CourseSpec(course=course, seed=3))
    counts = _obstacles_per_lane(layout, parts)
    assert counts == list(LANE_DENSITY[course]) + [HELDOUT_DENSITY[course]]
    assert counts[:4] == sorted(counts[:4]) and len(counts) >= 5  # density increases over >= 4 lanes


def _geoms(course, variant):
    model = build_course(CourseSpec(course=course, variant=variant, seed=1))[0].compile()
    names = [model.geom(i).name for i in range(model.ngeom)]
    obs = [i for i, n in enumerate(names) if n.startswith("ob_")]
    mat = model.geom_matid[obs]
    textured = bool((model.mat_texid[mat] >= 0).any())
    return model, obs, textured


@pytest.mark.parametrize("course", ["poles", "cones", "gates"])
def test_variants_change_only_their_property(course):
    base, ob0, tex0 = _geoms(course, "train")
    for variant, want_tex, want_shape in (("texture", True, False), ("shape", False, True), ("texture_shape", True, True)):
        m, ob, tex = _geoms(course, variant)
        assert len(ob) == len(ob0)
        assert np.allclose(m.geom_pos[ob][:, :2], base.geom_pos[ob0][:, :2])  # same layout
        assert tex == want_tex and not tex0
        same_shape = np.array_equal(m.geom_type[ob], base.geom_type[ob0]) and (
            course != "cones" or np.array_equal(m.mesh_vertnum, base.mesh_vertnum))
        assert same_shape != want_shape


@pytest.mark.parametrize("hz", [45, 200, 400])
def test_step_length_and_time_per_control_rate(hz):
    env = DroneObstacleEnv(course="empty", control_hz=hz, **SMALL)
    obs, info = env.reset(seed=0)
    x0 = float(info["distance"])
    for k in range(1, 6):
        obs, reward, term, trunc, info = env.step(0)
        assert info["distance"] == pytest.approx(x0 + k * 20.0 / hz)
        assert obs["time"][0] == pytest.approx(k / hz)
        assert reward == pytest.approx(20.0 / hz)
    y_before = env._pos[1]
    env.step(1)
    assert env._pos[1] - y_before == pytest.approx(20.0 / hz * math.sin(math.pi / 4))
    env.step(2)
    assert env._pos[1] == pytest.approx(y_before)


def test_lateral_is_the_offset_from_the_lane_centre_in_half_widths():
    env = DroneObstacleEnv(course="empty", lane=2, **SMALL)  # lanes 14 m apart, 10 m wide
    obs, _ = env.reset(seed=0, options={"start": (0.0, 2 * 14.0 + 1.0)})
    assert obs["lateral"].dtype == np.float32 and obs["lateral"][0] == pytest.approx(1.0 / 5.0)
    obs, *_ = env.step(1)  # 45 deg left: +0.1 sin(45 deg) m
    assert obs["lateral"][0] == pytest.approx((1.0 + 0.1 * math.sin(math.pi / 4)) / 5.0, abs=1e-6)
    # flying left, the drone (radius 0.2) meets the left wall (y = +5 m) at lateral (5 - 0.2) / 5 = 0.96
    steps, _, _, term, info = _fly(env, 1)
    lateral = (env._pos[1] - 28.0) / 5.0
    assert term and info["collision"] and lateral == pytest.approx(0.96, abs=0.1 * math.sin(math.pi / 4) / 5 + 1e-6)


def test_collision_terminates_with_minus_100():
    env = DroneObstacleEnv(course="empty", course_kwargs={"extra_obstacles": ((10.0, 0.0, 0.4),)}, **SMALL)
    env.reset(seed=0, options={"start": (0.0, 0.0)})
    _, _, reward, term, info = _fly(env, 0)
    assert term and info["collision"] and not info["success"]
    assert reward == pytest.approx(0.1 - 100.0)
    # the drone (radius 0.2) meets the pole surface (x = 9.6) at x = 9.4
    assert float(info["distance"]) == pytest.approx(9.4, abs=0.1)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)


def test_no_tunnelling_at_45_hz():
    step = 20.0 / 45
    x_pole = 22.5 * step  # midway between two step positions
    env = DroneObstacleEnv(course="empty", control_hz=45,
                           course_kwargs={"extra_obstacles": ((x_pole, 0.0, 0.01),)}, **SMALL)
    env.reset(seed=0, options={"start": (0.0, 0.0)})
    positions = np.arange(0, 40) * step
    assert np.min(np.abs(positions - x_pole)) > 0.2 + 0.01  # sampling positions alone would miss the pole
    _, _, _, _, info = _fly(env, 0, max_steps=40)
    assert info["collision"] and float(info["distance"]) == pytest.approx(23 * step)


def test_walls_bound_the_lane():
    env = DroneObstacleEnv(course="empty", **SMALL)
    env.reset(seed=0, options={"start": (0.0, 0.0)})
    _, _, _, _, info = _fly(env, 1, max_steps=200)  # keep veering left
    assert info["collision"] and env._pos[1] == pytest.approx(5.0 - 0.05 - 0.2, abs=0.1)


def test_success_at_100_m_on_an_empty_course():
    env = DroneObstacleEnv(course="empty", **SMALL)
    env.reset(seed=0, options={"start": (-1.0, 0.0)})
    steps, total, _, term, info = _fly(env, 0)
    assert term and info["success"] and not info["collision"]
    assert steps == math.ceil(101.0 / 0.1 - 1e-9)
    assert total == pytest.approx(steps * 0.1 + 100.0)


def test_same_seed_same_course_and_observations():
    def run(course_seed, seed):
        env = DroneObstacleEnv(course="poles", course_seed=course_seed, **SMALL)
        obs, _ = env.reset(seed=seed)
        frames = [obs["pixels"]]
        rng = np.random.default_rng(0)
        for _ in range(30):
            obs, _, term, trunc, _ = env.step(int(rng.integers(3)))
            frames.append(obs["pixels"])
            if term or trunc:
                break
        return np.stack(frames), env.layout.obstacle_xy
    a, la = run(0, 5)
    b, lb = run(0, 5)
    assert np.array_equal(a, b) and np.array_equal(la, lb)
    c, lc = run(1, 5)
    assert not np.array_equal(la, lc)


def test_lanes_and_heldout():
    env = DroneObstacleEnv(course="poles", lane="heldout", **SMALL)
    _, info = env.reset(seed=0)
    assert info["lane"] == env.course_spec.num_lanes - 1
    env = DroneObstacleEnv(course="poles", lane="train", **SMALL)
    lanes = {int(env.reset(seed=s)[1]["lane"]) for s in range(30)}
    assert lanes == {0, 1, 2, 3}


def test_gymnasium_check_env_and_ids():
    check_env(DroneObstacleEnv(course="poles", **SMALL), skip_render_check=True)
    env = gym.make("evrl/DroneConesTexture-v2", camera_size=16)
    assert env.unwrapped.course_spec.course == "cones" and env.unwrapped.course_spec.variant == "texture"
    env = gym.make("evrl/DroneObstacles-v2", course="gates", variant="shape", control_hz=100, camera_size=16)
    assert env.unwrapped.step_length == pytest.approx(0.2)


def test_continuous_actions_and_grayscale():
    env = DroneObstacleEnv(course="empty", action_type="continuous", grayscale=True, **SMALL)
    obs, _ = env.reset(seed=0, options={"start": (0.0, 0.0)})
    assert obs["pixels"].shape == (16, 16)
    env.step(np.array([0.5], dtype=np.float32))
    assert env._pos[1] == pytest.approx(0.1 * math.sin(math.pi / 8))
    with pytest.raises(ValueError, match=r"must lie in \[-1, 1\]"):
        env.step(np.array([2.0], dtype=np.float32))


def test_render_third_person():
    env = DroneObstacleEnv(course="poles", render_mode="rgb_array", render_size=64, **SMALL)
    env.reset(seed=0)
    img = env.render()
    assert img.shape == (64, 64, 3) and img.std() > 5


def test_torchrl_specs_and_event_composition():
    check_env_specs(make_drone_env(course="poles", **SMALL))
    env = TransformedEnv(make_drone_env(course="poles", **SMALL),
                         Compose(EventSimulator(0.2), EventsToFrame("count"), ExcludeTransform("events")))
    check_env_specs(env)
    td = env.rollout(20)
    assert td["next", "event_frame"].sum() > 0  # the poles move in view: events
    check_env_specs(TransformedEnv(make_drone_env(course="cones", **SMALL), Compose(EventSimulator(0.2), PadEvents(512))))


def test_partial_resets_under_serial_env():
    factories = [functools.partial(make_drone_env, course="empty", max_steps=n, **SMALL) for n in (3, 5)]
    env = TransformedEnv(SerialEnv(2, factories), Compose(EventSimulator(0.2), PadEvents(256)))
    check_env_specs(env)
    td = env.rollout(11, break_when_any_done=False)
    for b, n in enumerate((3, 5)):
        times = td[b]["next", "time"].squeeze(-1)
        expected = torch.tensor([((k % n) + 1) / 200.0 for k in range(11)], dtype=torch.float64)
        assert torch.allclose(times, expected)
        starts = td[b]["time"].squeeze(-1)
        assert (starts[torch.arange(11) % n == 0] == 0).all()


def test_clear_error_without_an_opengl_backend():
    code = "from evrl.envs import DroneObstacleEnv; DroneObstacleEnv(camera_size=8)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "MUJOCO_GL": "no-such-backend"})
    assert out.returncode != 0
    assert "MUJOCO_GL=no-such-backend" in out.stderr and "libegl1" in out.stderr and "osmesa" in out.stderr


def test_randomize_layout_moves_the_lanes_obstacles_and_their_collisions():
    env = DroneObstacleEnv(course="poles", lane=0, randomize_layout=True, **SMALL)
    fixed = DroneObstacleEnv(course="poles", lane=0, **SMALL)
    lane0 = np.flatnonzero(env.layout.obstacle_lane == 0)
    heldout = np.flatnonzero(env.layout.obstacle_lane == env.course_spec.num_lanes - 1)
    ids = env._ob_ids
    env.reset(seed=3)
    xy3 = env.layout.obstacle_xy.copy()
    assert np.allclose(env.data.geom_xpos[ids][:, :2], xy3)  # the geoms are where the layout says
    assert not np.allclose(xy3[lane0], fixed.layout.obstacle_xy[lane0])  # moved from the built layout
    assert np.allclose(xy3[heldout], fixed.layout.obstacle_xy[heldout])  # the held-out lane never moves
    gaps = np.hypot(*(xy3[lane0, None] - xy3[None, lane0]).transpose(2, 0, 1))
    assert gaps[~np.eye(len(lane0), dtype=bool)].min() >= 3.0  # the placement rules hold
    assert env.course_spec.wall_margin == 0.0 and np.abs(xy3[lane0, 1] - env.layout.lane_y[0]).max() <= 5.0
    env.reset(seed=4)
    assert not np.allclose(env.layout.obstacle_xy[lane0], xy3[lane0])
    env.reset(seed=3)
    assert np.allclose(env.layout.obstacle_xy, xy3)  # same seed, same layout
    # fly straight at the nearest moved pole from 2.5 m before it (no other pole fits in that corridor)
    j = lane0[np.argmin(xy3[lane0, 0])]
    (x, y), r = xy3[j], float(env.model.geom_size[ids[j], 0])
    env.reset(seed=3, options={"start": (x - 2.5, y)})
    _, _, _, term, info = _fly(env, 0)
    assert term and info["collision"]
    assert float(info["distance"]) == pytest.approx(2.5 - r - 0.2, abs=0.1)


def _straight_line_passes(wall_margin: float | None, episodes: int = 30) -> np.ndarray:
    """Per lateral offset y (a grid across the held-out lane), the fraction of fresh layouts that a straight flight
    at y clears: no obstacle within its radius plus the drone's (0.2 m) of the line (geometry, no flying)."""
    kwargs = {} if wall_margin is None else {"course_kwargs": {"wall_margin": wall_margin}}
    env = DroneObstacleEnv(course="poles", lane="heldout", randomize_layout=True, camera=False, **kwargs)
    held = np.flatnonzero(env.layout.obstacle_lane == env.course_spec.num_lanes - 1)
    ys = np.linspace(-4.75, 4.75, 96)  # inside the walls by the drone's radius and a margin
    clear = np.zeros(len(ys))
    for k in range(episodes):
        env.reset(seed=1000 + k)
        xy = env.layout.obstacle_xy[held] - [0.0, env.layout.lane_y[-1]]
        reach = env.model.geom_size[np.asarray(env._ob_ids)[held], 0] + 0.2
        clear += (np.abs(ys[:, None] - xy[None, :, 1]) >= reach[None, :]).all(1)
    env.close()
    return clear / episodes


def test_no_straight_line_clears_the_lane_blind_as_v1_walls_let_it():
    """v1's 1.2 m obstacle-free band along each wall was a corridor: a straight line in it cleared every layout,
    and a blind policy (the lateral offset alone) learnt to fly it. v2 places poles up to the walls."""
    v1 = _straight_line_passes(1.2)
    assert v1.max() == 1.0  # v1: some straight line clears every fresh layout
    v2 = _straight_line_passes(None)
    # 17 poles of 0.25-0.45 m (+0.2 m) across 10 m: a line clears one pole with p ~ 1 - 1.1/10, all 17 with
    # ~0.14; the best of 96 lines over 30 layouts stays far from certain
    assert v2.max() < 0.5 and v2.mean() < 0.3


def test_randomize_layout_on_the_heldout_lane_gives_each_episode_its_own_layout():
    env = DroneObstacleEnv(course="poles", lane="heldout", randomize_layout=True, **SMALL)
    fixed = DroneObstacleEnv(course="poles", lane="heldout", **SMALL)
    lanes = env.layout.obstacle_lane
    heldout, others = np.flatnonzero(lanes == env.course_spec.num_lanes - 1), np.flatnonzero(lanes < 4)
    assert heldout.size == 17  # HELDOUT_DENSITY["poles"]
    env.reset(seed=1)
    first = env.layout.obstacle_xy[heldout].copy()
    env.reset(seed=2)
    assert not np.allclose(first, fixed.layout.obstacle_xy[heldout])
    assert not np.allclose(env.layout.obstacle_xy[heldout], first)
    assert np.allclose(env.layout.obstacle_xy[others], fixed.layout.obstacle_xy[others])  # training lanes stay
    assert np.allclose(env.data.geom_xpos[env._ob_ids[heldout]][:, :2], env.layout.obstacle_xy[heldout])


def test_what_the_camera_sees_after_a_seeded_reset_depends_on_the_seed_alone():
    # two envs with different histories (other lanes flown, other layouts drawn), then one seed: one world (v1)
    a = DroneObstacleEnv(course="poles", lane="train", randomize_layout=True, **SMALL)
    b = DroneObstacleEnv(course="poles", lane="train", randomize_layout=True, **SMALL)
    for s in (5, 6, 7, 8):
        a.reset(seed=s)
    b.reset(seed=11)
    obs_a, _ = a.reset(seed=3)
    obs_b, _ = b.reset(seed=3)
    assert np.array_equal(a.layout.obstacle_xy, b.layout.obstacle_xy)
    assert np.array_equal(obs_a["pixels"], obs_b["pixels"])
    for action in (0, 1, 1, 2, 0):
        obs_a, ra, *_ = a.step(action)
        obs_b, rb, *_ = b.step(action)
        assert np.array_equal(obs_a["pixels"], obs_b["pixels"]) and ra == rb
    a.close()
    b.close()


def test_get_state_and_set_state_continue_an_episode_exactly():
    a = DroneObstacleEnv(course="poles", lane="train", randomize_layout=True, **SMALL)
    b = DroneObstacleEnv(course="poles", lane="train", randomize_layout=True, **SMALL)
    a.reset(seed=2)
    for action in (1, 1, 0):
        a.step(action)
    state = a.get_state()
    b.reset(seed=9)  # another episode, another layout
    b.set_state(state)
    for action in (2, 0, 0, 1):
        obs_a, ra, ta, _, _ = a.step(action)
        obs_b, rb, tb, _, _ = b.step(action)
        assert np.array_equal(obs_a["pixels"], obs_b["pixels"]) and (ra, ta) == (rb, tb)
    assert a.reset()[0]["pixels"].tobytes() == b.reset()[0]["pixels"].tobytes()  # the RNG went on alike
    a.close()
    b.close()


def test_nearest_obstacle_is_the_closest_centre_in_the_field_of_view():
    # poles at (10, 3): bearing atan(3/10) left; (6, -8): 53 deg right, outside the 45 deg half field of view;
    # (-3, 0): behind
    env = DroneObstacleEnv(course="empty", course_kwargs={"extra_obstacles": ((10.0, 3.0, 0.3), (6.0, -8.0, 0.3),
                                                                               (-3.0, 0.0, 0.3))}, **SMALL)
    env.reset(seed=0, options={"start": (0.0, 0.0)})
    distance, bearing = env.nearest_obstacle()
    assert distance == pytest.approx(math.hypot(10, 3)) and bearing == pytest.approx(math.atan2(3, 10))
    env.reset(seed=0, options={"start": (11.0, 0.0)})  # every pole behind: none in view
    assert all(math.isnan(v) for v in env.nearest_obstacle())
    env = DroneObstacleEnv(course="empty", **SMALL)
    env.reset(seed=0)
    assert all(math.isnan(v) for v in env.nearest_obstacle())


def test_a_moving_texture_moves_while_the_poles_stay_where_they_are():
    """moving_texture turns each pole about its axis: the camera sees the pattern move; the flight (an analytic
    cylinder's collisions) is the texture variant's, step for step."""
    still = DroneObstacleEnv(course="poles", variant="texture", lane="heldout", camera_size=32)
    moving = DroneObstacleEnv(course="poles", variant="moving_texture", lane="heldout", camera_size=32,
                              course_kwargs={"spin_hz": 2.0})
    a, _ = still.reset(seed=3)
    b, _ = moving.reset(seed=3)
    assert np.array_equal(a["pixels"], b["pixels"])  # t = 0: not turned yet
    changed = 0
    for action in [0, 1, 1, 2, 0, 0, 2, 2, 1, 0] * 8:
        a, ra, ta, _, ia = still.step(action)
        b, rb, tb, _, ib = moving.step(action)
        assert (ra, ta, ia["distance"], ia["collision"]) == (rb, tb, ib["distance"], ib["collision"])
        changed += int(not np.array_equal(a["pixels"], b["pixels"]))
        if ta:
            break
    assert changed > 10
    # the angle is spin_hz turns per second of simulated time: after k steps, 2 pi * 2 * k / 200 about z
    k, i = moving._steps, moving._ob_ids[0]
    angle = 2 * math.pi * 2.0 * k / 200.0
    want = np.array([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1]])
    assert np.allclose(moving.data.geom_xmat[i].reshape(3, 3), want, atol=1e-9)
    # the same pose at another time: the moving texture's frame changes, the still one's does not
    for env in (still, moving):
        state = env.get_state()
        first = env._observe()["pixels"]
        env.set_state({**state, "steps": state["steps"] + 7})
        assert np.array_equal(env._observe()["pixels"], first) == (env is still)
        env.close()


def test_a_moving_texture_is_refused_where_the_shape_would_turn():
    with pytest.raises(ValueError, match="variant='moving_texture' turns each obstacle.*course='gates'"):
        CourseSpec(course="gates", variant="moving_texture")
    cones = gym.make("evrl/DroneConesMovingTexture-v2", camera_size=16).unwrapped
    assert cones.course_spec.spinning and "evrl/DroneGatesMovingTexture-v1" not in gym.registry


def test_without_a_camera_the_same_episodes_fly_with_no_image():
    """camera=False (the blind control's courses): nothing rendered, no "pixels", every other number the same."""
    def fly(camera, **kw):
        env = DroneObstacleEnv(course="poles", camera=camera, randomize_layout=True, **SMALL, **kw)
        rows, rng = [], np.random.default_rng(3)
        for seed in (1, 2):  # two episodes, fresh layouts: the reset seeds place the same obstacles either way
            obs, info = env.reset(seed=seed)
            for _ in range(400):
                obs, reward, term, trunc, info = env.step(int(rng.integers(3)))
                rows.append((float(obs["time"][0]), float(obs["lateral"][0]), reward, term, trunc,
                             float(info["distance"]), bool(info["collision"])))
                if term or trunc:
                    break
        return rows, sorted(obs), env
    seen, keys_seen, _ = fly(True)
    blind, keys_blind, env = fly(False)
    assert blind == seen and any(r[3] for r in blind)  # an episode ended on an obstacle or the goal
    assert keys_seen == ["lateral", "pixels", "time"] and keys_blind == ["lateral", "time"]
    assert "pixels" not in env.observation_space.spaces and env._renderer is None
    check_env(env, skip_render_check=True)
    for num_envs in (None, 2):
        tenv = make_drone_env(course="poles", camera=False, num_envs=num_envs, **SMALL)
        assert "pixels" not in tenv.observation_spec.keys()
        check_env_specs(tenv, seed=0)
        tenv.close()


def test_a_collision_says_what_it_hit():
    """Flying straight into lane 0's first pole reports that pole's index and kind; turning left into the wall
    reports the wall; an episode without a collision reports nothing."""
    env = DroneObstacleEnv(course="poles", lane=0, camera=False, course_seed=2)
    lay = env.layout
    row = int(np.flatnonzero(lay.obstacle_lane == 0)[0])
    x, y = lay.obstacle_xy[row]
    env.reset(seed=0, options={"start": (x - 3.0, y)})
    *_, info = _fly(env, 0)
    assert info["collision"] and (int(info["hit_obstacle"]), int(info["hit_kind"])) == \
        (int(lay.obstacle_index[row]), OBSTACLE_KINDS.index("pole"))
    env.reset(seed=0, options={"start": (-1.0, lay.lane_y[0])})
    *_, info = _fly(env, 1)
    assert info["collision"] and OBSTACLE_KINDS[int(info["hit_kind"])] == "wall" and int(info["hit_obstacle"]) == -1
    free = DroneObstacleEnv(course="empty", lane=0, camera=False)
    free.reset(seed=0)
    *_, info = _fly(free, 0)
    assert info["success"] and OBSTACLE_KINDS[int(info["hit_kind"])] == "none"


@pytest.mark.parametrize("course", ["poles", "gates"])
def test_the_privileged_entry_is_the_lanes_parts_relative_to_the_drone(course):
    """Its rows are the flown lane's parts at flight altitude (a gate's two posts, not its bar), each at its own
    centre relative to the drone; TorchRL's spec checks pass with it, alone and batched."""
    env = DroneObstacleEnv(course=course, lane="heldout", camera=False, privileged=True)
    obs, _ = env.reset(seed=1)
    lay, p = env.layout, obs["privileged"]
    lane = lay.lane_y.size - 1
    rows = np.flatnonzero((lay.obstacle_lane == lane) & ~np.isnan(lay.obstacle_radius))
    assert int(p["mask"].sum()) == rows.size == HELDOUT_DENSITY[course] * (2 if course == "gates" else 1)
    pos = np.array([p["position"][0], p["position"][1] + lay.lane_y[lane]])
    np.testing.assert_allclose(p["obstacles"][:rows.size, :2], lay.part_xy[rows] - pos, atol=1e-4)
    if course == "gates":  # posts 1.3 m either side of the gate's centre
        assert np.allclose(np.abs(lay.obstacle_offset[rows, 1]), 1.3)
    check_env_specs(make_drone_env(course=course, camera=False, privileged=True))
    check_env_specs(make_drone_env(course=course, camera=False, privileged=True, num_envs=2))
