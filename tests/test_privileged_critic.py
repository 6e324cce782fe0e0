"""evrl.rl.privileged_critic: the asymmetric critic reads the privileged entry, the actor never; PPO trains with it."""
from __future__ import annotations

import torch
from tensordict import TensorDict

from evrl.rl.config import EnvConfig, RepresentationConfig
from evrl.rl.env_factory import EnvFactory
from evrl.rl.privileged_critic import PrivilegedValueNet, actor_critic
from evrl.rl.representations import REPRESENTATIONS

import pytest


def test_the_features_are_the_nearest_parts_ahead_sorted():
    """Parts behind (dx + r <= -1) and masked rows are left out; the rest sorted by dx; short lists padded with 0."""
    net = PrivilegedValueNet(obs_dim=1, nearest=3)
    obstacles = torch.tensor([[[30.0, 1.0, 0.4, 2], [-5.0, 0.0, 0.3, 2], [10.0, -2.0, 0.5, 2], [5.0, 0.0, 0.3, 2]]])
    mask = torch.tensor([[True, True, True, False]])
    feats = net.features(obstacles, mask).reshape(3, 4)
    expected = torch.tensor([[10.0 / 20, -2.0 / 5, 0.5, 1.0], [30.0 / 20, 1.0 / 5, 0.4, 1.0], [0.0, 0.0, 0.0, 0.0]])
    torch.testing.assert_close(feats, expected)


def test_the_actor_reads_no_privileged_key_and_the_critic_does():
    factory = EnvFactory(EnvConfig(num_envs=2), RepresentationConfig(name="none", obs_norm_steps=0))
    env = factory.make("train", 0, 2, privileged=True)
    rep = REPRESENTATIONS["none"]
    actor, critic = actor_critic("privileged", rep, RepresentationConfig(name="none"), env.observation_spec,
                                 env.action_spec)
    td = env.reset()
    assert not any(isinstance(k, tuple) and k[0] == "privileged" for k in actor.in_keys)
    assert ("privileged", "obstacles") in critic.in_keys
    v0 = critic(td.clone())["state_value"]
    moved = td.clone()
    moved["privileged", "obstacles"][..., 0] -= 3.0  # every obstacle 3 m nearer: the critic's value changes
    assert not torch.equal(v0, critic(moved)["state_value"])
    env.close()
    with pytest.raises(ValueError, match="critic"):
        actor_critic("oracle", rep, RepresentationConfig(name="none"), env.observation_spec, env.action_spec)


def test_an_image_representation_is_refused_a_privileged_critic():
    spec = TensorDict(observation=torch.zeros(6, 64, 64), batch_size=[])
    from torchrl.data import Categorical, Composite, Unbounded
    obs = Composite(observation=Unbounded(shape=(6, 64, 64)), lateral=Unbounded(shape=(1,)))
    with pytest.raises(ValueError, match="vector observation"):
        actor_critic("privileged", REPRESENTATIONS["eip"], RepresentationConfig(name="eip"), obs, Categorical(3))
    assert spec is not None
