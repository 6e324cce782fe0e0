"""DroneBatchEnv: specs, equality with a SerialEnv of single courses (seeds, resets, partial resets), errors."""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch
from torchrl.envs import SerialEnv, check_env_specs

from evrl.envs import DroneBatchEnv, make_drone_env

KW = dict(course="poles", camera_size=16, speed=80.0)  # fast flights: many episodes end within the test


def _fly(env, steps: int, seed: int) -> torch.Tensor:
    """``steps`` steps of a seeded random discrete policy with auto-resets; the stacked step TensorDicts."""
    n = env.batch_size[0]
    env.set_seed(seed)
    td = env.reset()
    gen = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(steps):
        td["action"] = torch.randint(3, (n,), generator=gen)
        td, nxt = env.step_and_maybe_reset(td)
        out.append(td.clone())
        td = nxt
    return torch.stack(out)


def test_specs_match_a_serial_env_and_pass_check_env_specs():
    batched, serial = DroneBatchEnv(3, **KW), SerialEnv(3, lambda: make_drone_env(**KW))
    check_env_specs(batched)
    for name in ("full_observation_spec", "full_action_spec", "full_reward_spec", "full_done_spec"):
        assert getattr(batched, name) == getattr(serial, name), name
    assert batched.batch_size == torch.Size([3])
    batched.close(), serial.close(raise_if_closed=False)


def test_equals_a_serial_env_step_for_step_through_resets():
    batched, serial = DroneBatchEnv(3, **KW), SerialEnv(3, lambda: make_drone_env(**KW))
    assert batched.set_seed(5) == serial.set_seed(5)  # the same seed chain: the next seed agrees
    a, b = _fly(batched, 120, seed=5), _fly(serial, 120, seed=5)
    assert int(a["next", "done"].sum()) >= 3  # the comparison crosses episode ends (partial auto-resets)
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key
    batched.close(), serial.close(raise_if_closed=False)


def test_a_partial_reset_resets_only_the_marked_courses():
    env = DroneBatchEnv(3, **KW)
    env.set_seed(0)
    td = env.reset()
    for _ in range(4):
        td["action"] = torch.ones(3, dtype=torch.int64)
        td = env.step(td)["next"]
    assert td["time"].flatten().tolist() == pytest.approx([4 / 200] * 3)
    td["_reset"] = torch.tensor([[False], [True], [False]])
    out = env.reset(td)
    assert out["time"].flatten().tolist() == pytest.approx([4 / 200, 0.0, 4 / 200])
    env.close()


def test_each_course_gets_its_own_seed():
    env = DroneBatchEnv(2, course="poles", camera_size=16, randomize_layout=True)
    env.set_seed(1)
    env.reset()
    a, b = (g.layout.obstacle_xy for g in env.gym_envs)
    assert a.shape == b.shape and not (a == b).all()
    env.close()


@pytest.mark.parametrize("bad", [0, -2, 2.0, True, None])
def test_bad_num_envs_is_refused(bad):
    with pytest.raises(ValueError, match="num_envs must be an int >= 1"):
        DroneBatchEnv(bad, **KW)


def test_get_state_set_state_continues_mid_episode_exactly():
    """A batch restored from get_state (into a new batch, as a resumed run does) flies on as the original:
    the same steps through episode ends, whatever the new batch's own seed and first reset were."""
    env = DroneBatchEnv(3, **KW)
    env.set_seed(3)
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(10):
        td["action"] = torch.randint(3, (3,), generator=gen)
        td = env.step_and_maybe_reset(td)[1]
    state, gen_state, carrier = env.get_state(), gen.get_state(), td.clone()

    def go(e, td):
        out = []
        for _ in range(60):
            td["action"] = torch.randint(3, (3,), generator=gen)
            td, nxt = e.step_and_maybe_reset(td)
            out.append(td.clone())
            td = nxt
        return torch.stack(out)

    ref = go(env, td)
    fresh = DroneBatchEnv(3, **KW)
    fresh.set_seed(99)
    fresh.reset()  # a new batch starts its own episodes, as a resumed run's collector does
    fresh.set_state(state)
    gen.set_state(gen_state)
    got = go(fresh, carrier)
    assert int(ref["next", "done"].sum()) >= 1  # partial resets after the restore are compared too
    for key in ref.keys(True, True):
        assert torch.equal(ref[key], got[key]), key
    with pytest.raises(ValueError, match="state holds 3 courses, this DroneBatchEnv has 2"):
        DroneBatchEnv(2, **KW).set_state(state)
    env.close(), fresh.close()


def test_is_open_until_closed():
    """A run's checkpoint keeps its envs' mid-episode state only for open envs (EnvBase starts 'closed')."""
    env, single = DroneBatchEnv(2, **KW), make_drone_env(**KW)
    assert not env.is_closed and not single.is_closed
    env.close(), single.close()
    assert env.is_closed and single.is_closed


def test_held_courses_are_not_flown_and_see_a_still_scene():
    env = DroneBatchEnv(2, **KW)
    env.set_seed(3)
    td = env.reset()
    act = torch.ones(2, dtype=torch.int64)
    td = env.step(td.set("action", act))["next"]
    env.hold(torch.tensor([True, False]))
    course = env.gym_envs[0]
    state, pixels = course.get_state(), td["pixels"][0].clone()
    for k in range(3):
        td = env.step(td.set("action", act))["next"]
        assert td["time"].flatten().tolist() == pytest.approx([(2 + k) / 200] * 2)  # both clocks run on
        assert torch.equal(td["pixels"][0], pixels) and not bool(td["done"][0])  # the parked view, never done
        assert float(td["reward"][0]) == 0.0 and float(td["reward"][1]) != 0.0
    assert course.get_state()["steps"] == state["steps"]  # the parked course was not stepped
    assert float(td["distance"][1]) > float(td["distance"][0])
    td["_reset"] = torch.tensor([[True], [False]])
    env.reset(td)  # its reset releases it
    assert not env._held.any()
    with pytest.raises(ValueError, match="one bool per course"):
        env.hold(torch.ones(3, dtype=torch.bool))
    env.close()


def test_evaluation_with_held_courses_flies_the_same_episodes_as_a_serial_env():
    from evrl.rl import evaluate

    def actor(td):  # deterministic, different per course: some crash early, some fly on
        return td.set("action", ((td["time"] * 1000).long() + (td["lateral"] * 7).long()).reshape(-1) % 3)

    batched, serial = DroneBatchEnv(3, **KW), SerialEnv(3, lambda: make_drone_env(**KW))
    parked, hold = [], batched.hold
    batched.hold = lambda mask: (parked.append(mask.clone()), hold(mask))
    a, b = evaluate(batched, actor, 6, seed=11), evaluate(serial, actor, 6, seed=11)
    assert a == b  # the same episodes, whether the finished courses fly on (serial) or are parked
    assert a["mean_distance_se"] > 0 and any(0 < int(m.sum()) < 3 for m in parked)  # some were parked early
    batched.close(), serial.close(raise_if_closed=False)
