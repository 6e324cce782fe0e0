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
