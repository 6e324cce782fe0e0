"""What evrl's recipes share: typed configs, the env factory, representations, the frozen eVAE, the PPO loop,
evaluation with intervals, and policies loaded from their checkpoints alone."""
from __future__ import annotations

from evrl.rl.config import PPOBRPConfig, as_dict, config_hash, from_dict, to_config
from evrl.rl.encoders import (check_encoder_fits, choose_evae, encoder_payload, evae_payload, pretrained_eivae,
                              pretrained_evae, random_evae, representation_encoder)
from evrl.rl.env_factory import EnvFactory
from evrl.rl.evaluation import EVAL_POLICIES, evaluate, summarize, wilson_interval
from evrl.rl.policy import load_policy
from evrl.rl.ppo import PPOTrainer, make_loss, policy_kl
from evrl.rl.representations import REPRESENTATIONS, Representation, register
from evrl.rl.runs import load_ppo_checkpoint, resolve_ppo_config, start_run, untrained_baseline

__all__ = ["EVAL_POLICIES", "REPRESENTATIONS", "EnvFactory", "PPOBRPConfig", "PPOTrainer", "Representation", "as_dict",
           "check_encoder_fits", "choose_evae", "config_hash", "encoder_payload", "evae_payload", "evaluate", "from_dict", "load_policy",
           "load_ppo_checkpoint", "make_loss", "policy_kl", "pretrained_eivae", "pretrained_evae", "random_evae", "register",
           "representation_encoder", "resolve_ppo_config", "start_run", "summarize", "to_config", "untrained_baseline", "wilson_interval"]
