"""EventEncoder: latents on step and reset, CatFrames stacking with resets, specs alone and batched."""
from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import CatFrames, Compose, ExcludeTransform, SerialEnv, TransformedEnv, check_env_specs

from evrl import events as ev
from evrl.envs import MovingBarEnv
from evrl.modules import EventVAE
from evrl.transforms import EventEncoder, EventSimulator


def _vae(pool: str = "max"):
    torch.manual_seed(0)
    time_code = {} if pool == "max" else {"use_time": False}  # the sum pool has no time code
    return EventVAE(sensor_size=(12, 12), widths=(8, 16, 32), latent_dim=4, pool=pool, **time_code).eval()


def _transforms(vae):
    return Compose(EventSimulator(0.2), EventEncoder(vae.encoder_module()),
                   CatFrames(N=3, dim=-1, in_keys=["latent"], out_keys=["observation"]),
                   ExcludeTransform("events", "pixels"))


@pytest.mark.parametrize("pool", ["max", "max_sum"])
def test_latent_equals_the_vae_mean_on_steps_and_reset(pool):
    vae = _vae(pool)
    env = TransformedEnv(MovingBarEnv(12, 12, seed=0), Compose(EventSimulator(0.2), EventEncoder(vae.encoder_module())))
    td = env.reset()
    assert torch.equal(td["latent"], vae.encode(*ev.empty(1), torch.zeros(1, 2))[0][0])  # no events at reset
    td = env.step(td.set("action", torch.tensor(1)))  # the bar moves: events
    values = td["next", "events"]
    mu, _ = vae.encode(values, torch.tensor([0, values.shape[0]]), td["next", "event_window"][None])
    assert values.shape[0] > 0 and torch.allclose(td["next", "latent"], mu[0], atol=1e-6)


def test_catframes_stack_resets_with_the_episode():
    vae = _vae()
    env = TransformedEnv(MovingBarEnv(12, 12, episode_steps=4, seed=0), _transforms(vae))
    check_env_specs(env)
    roll = env.rollout(10, break_when_any_done=False)
    obs, nxt = roll["observation"], roll["next", "observation"]
    assert obs.shape == (10, 12)
    lat = roll["next", "observation"][..., 8:]  # newest latent last
    # within an episode the stack shifts by one latent per step
    assert torch.allclose(nxt[1, :8], nxt[0, 4:], atol=1e-6)
    # after the reset at step 4, the stack is the reset latent repeated (CatFrames' padding="same")
    first = obs[4]
    assert torch.allclose(first[:4], first[4:8]) and torch.allclose(first[4:8], first[8:])
    assert lat.abs().sum() > 0


def test_batched_partial_resets_with_specs():
    vae = _vae()
    factories = [functools.partial(MovingBarEnv, 12, 12, episode_steps=n, seed=n) for n in (3, 5)]
    env = TransformedEnv(SerialEnv(2, factories), _transforms(vae))
    check_env_specs(env)
    roll = env.rollout(9, break_when_any_done=False)
    assert roll["next", "observation"].shape == (2, 9, 12)
    for b, n in enumerate((3, 5)):
        for k in range(0, 9, n):  # each episode starts with a repeated reset latent
            o = roll[b, k]["observation"]
            assert torch.allclose(o[:4], o[8:]), (b, k)


def test_offline_forward_and_checkpoint(tmp_path):
    vae = _vae()
    vae.save(tmp_path / "vae.pt")
    enc = EventEncoder.from_checkpoint(tmp_path / "vae.pt")
    values = torch.tensor([[1.0, 2.0, 0.004, 1.0], [3.0, 4.0, 0.009, -1.0]])
    td = TensorDict(events=ev.from_csr(values, torch.tensor([0, 1, 2, 2])),
                    event_window=torch.tensor([[0.0, 0.005], [0.005, 0.01], [0.01, 0.015]], dtype=torch.float64),
                    batch_size=[3])
    out = enc(td)
    mu, _ = vae.encode(values, torch.tensor([0, 1, 2, 2]), td["event_window"])
    assert torch.equal(out["latent"], mu) and "latent" not in td.keys()
    assert not any(p.requires_grad for p in enc.module.parameters())
