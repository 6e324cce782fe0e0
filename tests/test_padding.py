"""PadEvents: the padded export through TorchRL's batched paths, overflow counted, invertible."""
from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer
from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv, check_env_specs

from evrl import events as ev
from evrl.envs import MovingBarEnv
from evrl.transforms import EventSimulator, PadEvents


def _env(capacity=256, episode_steps=4, seed=0):
    return TransformedEnv(MovingBarEnv(8, 8, episode_steps=episode_steps, seed=seed),
                          Compose(EventSimulator(0.2), PadEvents(capacity)))


def test_overflow_is_counted_not_hidden():
    pad = PadEvents(capacity=4)
    table = torch.arange(40.0).reshape(10, 4)
    out = pad(TensorDict(events=ev.from_csr(table, torch.tensor([0, 3, 10])), batch_size=[2]))
    assert out["events", "count"].tolist() == [3, 4] and out["events", "overflow"].tolist() == [0, 3]
    assert pad.total_overflow == 3
    assert torch.equal(out["events", "xytp"][1], table[3:7])


def test_padded_env_in_batched_paths_and_storages(tmp_path):
    env = SerialEnv(2, [functools.partial(_env, episode_steps=n) for n in (3, 4)])
    check_env_specs(env)
    roll = env.rollout(7, break_when_any_done=False)
    for storage in (LazyTensorStorage(32), LazyMemmapStorage(32, scratch_dir=tmp_path)):
        rb = ReplayBuffer(storage=storage, batch_size=4)
        rb.extend(roll.reshape(-1))
        sample = rb.sample()
        assert sample["next", "events", "xytp"].shape == (4, 256, 4)


def test_padded_env_under_parallel_env():
    env = ParallelEnv(2, functools.partial(_env, episode_steps=3), mp_start_method="fork")
    try:
        check_env_specs(env)
        roll = env.rollout(5, break_when_any_done=False)
        assert roll["next", "events", "count"].shape == (2, 5)
        assert int(roll["next", "events", "count"].sum()) > 0
    finally:
        env.close()


def test_offline_trajectories_padded():
    frames = MovingBarEnv(8, 8, episode_steps=6, seed=0).rollout(5)
    video = torch.stack([frames["next"].select("pixels", "time")] * 2)
    out = PadEvents(128)(EventSimulator(0.2)(video))
    assert out["events", "xytp"].shape == (2, 5, 128, 4)
    assert torch.equal(out["events", "count"][0], out["events", "count"][1])


def test_an_env_that_still_carries_ragged_events_is_named_with_its_remedies():
    from torchrl.envs import TransformedEnv

    from evrl.envs import MovingBarEnv
    from evrl.transforms import EventSimulator, PadEvents, check_events_contained

    with pytest.raises(ValueError, match=r"ragged events under \['events'\].*PadEvents\(capacity\)"):
        check_events_contained(TransformedEnv(MovingBarEnv(8, 8, seed=0), EventSimulator(0.2)))
    check_events_contained(TransformedEnv(MovingBarEnv(8, 8, seed=0), Compose(EventSimulator(0.2), PadEvents(64))))
