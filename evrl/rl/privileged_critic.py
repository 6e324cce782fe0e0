"""The privileged critic of asymmetric actor-critic PPO: a value network that reads the env's ``"privileged"`` entry
beside the policy's observation (Pinto et al. 2018), while the actor reads only its representation.

The value of a state of the drone's task is mostly where the obstacles ahead are, which the camera shows only
partly and the policy's latents encode only approximately; a critic that knows them gives PPO lower-variance
advantages without letting the policy see anything it could not see at test time (the critic is not flown).

Features: the ``nearest`` obstacle parts not yet passed (``dx + radius > -1`` m), sorted by ``dx``, each as
``(dx / 20, dy / 5, radius, present)``; the walls' and the goal's offsets (``lane / (5, 5, 100)``); the observation.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> critic = privileged_critic(obs_dim=25, hidden=(16, 16))
    >>> td = TensorDict({"observation": torch.zeros(2, 25), "privileged": {
    ...     "obstacles": torch.rand(2, 17, 4), "mask": torch.ones(2, 17, dtype=torch.bool),
    ...     "lane": torch.ones(2, 3)}}, batch_size=[2])
    >>> critic(td)["state_value"].shape
    torch.Size([2, 1])
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torchrl.modules import MLP, ValueOperator

PRIVILEGED_IN_KEYS = [("privileged", "obstacles"), ("privileged", "mask"), ("privileged", "lane")]
_LANE_SCALE = (5.0, 5.0, 100.0)


class PrivilegedValueNet(nn.Module):
    """``(observation, obstacles [.., K, 4], mask [.., K], lane [.., 3]) -> value [.., 1]`` (the module docstring)."""

    def __init__(self, obs_dim: int, nearest: int = 8, hidden: Sequence[int] = (64, 64)):
        super().__init__()
        self.nearest = int(nearest)
        self.mlp = MLP(in_features=obs_dim + 4 * self.nearest + 3, out_features=1, num_cells=list(hidden),
                       activation_class=nn.Tanh)
        self.register_buffer("lane_scale", torch.tensor(_LANE_SCALE), persistent=False)

    def features(self, obstacles: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``[.., 4 * nearest]``: the nearest parts ahead, sorted by ``dx``, zero rows where there are fewer."""
        dx, radius = obstacles[..., 0], obstacles[..., 2]
        ahead = mask & (dx + radius > -1.0)
        order = torch.where(ahead, dx, torch.inf).argsort(dim=-1)
        k = min(self.nearest, obstacles.shape[-2])
        idx = order[..., :k]
        rows = torch.gather(obstacles, -2, idx.unsqueeze(-1).expand(*idx.shape, 4))
        present = torch.gather(ahead, -1, idx).unsqueeze(-1).to(obstacles.dtype)
        feats = torch.cat([rows[..., :1] / 20.0, rows[..., 1:2] / 5.0, rows[..., 2:3], present], -1) * present
        if k < self.nearest:
            feats = torch.cat([feats, feats.new_zeros(*feats.shape[:-2], self.nearest - k, 4)], -2)
        return feats.flatten(-2)

    def forward(self, observation, obstacles, mask, lane):
        x = torch.cat([observation, self.features(obstacles.float(), mask.bool()), lane.float() / self.lane_scale], -1)
        return self.mlp(x)


def privileged_critic(obs_dim: int, hidden: Sequence[int] = (64, 64), nearest: int = 8,
                      observation_key: str = "observation") -> ValueOperator:
    """A TorchRL ``ValueOperator`` of :class:`PrivilegedValueNet` on the observation and the privileged entry."""
    return ValueOperator(PrivilegedValueNet(obs_dim, nearest, hidden), in_keys=[observation_key, *PRIVILEGED_IN_KEYS])


def actor_critic(critic_input: str, rep, cfg, observation_spec, action_spec):
    """The representation's policy and value networks (:meth:`~evrl.rl.representations.Representation.make_models`),
    the value network replaced by :func:`privileged_critic` when ``critic_input`` is ``"privileged"`` (a vector
    observation only: an image representation's critic would need its own CNN)."""
    actor, critic = rep.make_models(cfg, observation_spec, action_spec)
    if critic_input == "observation":
        return actor, critic
    if critic_input != "privileged":
        raise ValueError(f"critic must be 'observation' or 'privileged', got {critic_input!r}.")
    shape = observation_spec["observation"].shape[len(observation_spec.shape):]  # one env's, without the batch
    if len(shape) != 1:
        raise ValueError(f"critic=privileged needs a vector observation; representation {rep.name!r} observes "
                         f"{tuple(shape)} (an image).")
    return actor, privileged_critic(shape[-1], cfg.hidden)
