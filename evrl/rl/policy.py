"""A trained policy from its checkpoint alone, with the env it was trained for (or a changed one, checked)."""
from __future__ import annotations

import pathlib

from torchrl.envs import TransformedEnv
from torchrl.modules import ProbabilisticActor

from evrl.rl.config import PPOBRPConfig, from_dict, value
from evrl.rl.env_factory import EnvFactory
from evrl.rl.ppo import make_loss
from evrl.rl.privileged_critic import actor_critic
from evrl.rl.representations import REPRESENTATIONS
from evrl.rl.runs import load_ppo_checkpoint


def load_policy(path: str | pathlib.Path, lane: str = "heldout", seed: int = 10_000, num_envs: int | None = None,
                env_overrides: dict | None = None, allow_mismatch: tuple[str, ...] = ()
                ) -> tuple[ProbabilisticActor, TransformedEnv, PPOBRPConfig]:
    """A checkpoint's policy and an env to fly it in, from the checkpoint alone (its config, embedded eVAE and
    observation normalisation).

    Args:
        path: a ``ppo_brp.py`` checkpoint (``checkpoints/best.pt`` or ``last.pt``).
        lane: ``"heldout"`` or ``"train"``.
        seed: seeds the env (start positions, fresh layouts, the simulator's noise).
        num_envs: episodes flown together (None: the run's ``env.num_envs``).
        env_overrides: ``env.*`` keys to change, e.g. ``{"heldout_layouts": "fresh"}`` or
            ``{"randomize_layout": True}`` (type-checked like the command line).
        allow_mismatch: camera keys (``"threshold"``, ``"control_hz"``) that may differ from what the eVAE was
            trained on; any other difference is refused, naming both values.

    Returns:
        ``(actor, env, cfg)``.
    """
    ckpt = load_ppo_checkpoint(path)
    cfg = from_dict(PPOBRPConfig, ckpt["config"], {f"env.{k}": v for k, v in (env_overrides or {}).items()})
    rep = REPRESENTATIONS[cfg.representation.name]
    factory = EnvFactory(cfg.env, cfg.representation, ckpt["evae"], ckpt["obs_norm"], cfg.ppo.reward_scale,
                         allow_mismatch)
    env = factory.make(lane, seed=seed, num_envs=num_envs or cfg.env.num_envs)
    actor, critic = actor_critic(value(cfg.critic), rep, cfg.representation, env.observation_spec, env.action_spec)
    make_loss(cfg.ppo, actor, critic).load_state_dict(ckpt["loss_module"])  # the loss module shares the weights
    return actor, env, cfg
