"""The PPO update the benchmarks time: what ppo_brp.py's trainer does with a rollout (evrl.rl.ppo.PPOTrainer.update
without its KL stop, so every epoch runs)."""
from __future__ import annotations

import time

import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement

from evrl.rl.ppo import RatioKeepingClipPPOLoss, kl_from_log_ratio, policy_kl


def time_update(actor, loss, optimizer, advantage, data, minibatch_size: int, epochs: int,
                max_grad_norm: float) -> float:
    """Seconds for ``epochs`` passes over ``data``: GAE, then per minibatch the loss, the KL check (from the loss's
    own ratio where it keeps it, as the trainer's; else by a second forward of the actor, as before), backward,
    clipped gradients and the optimiser step."""
    rb = ReplayBuffer(storage=LazyTensorStorage(data.numel()), sampler=SamplerWithoutReplacement(),
                      batch_size=minibatch_size)
    t0 = time.perf_counter()
    for _ in range(epochs):
        with torch.no_grad():
            advantage(data)
        rb.extend(data.reshape(-1))
        for batch in rb:
            lv = loss(batch)
            if isinstance(loss, RatioKeepingClipPPOLoss):
                kl_from_log_ratio(loss.last_log_ratio)
            else:
                policy_kl(actor, batch, loss.tensor_keys)
            optimizer.zero_grad()
            (lv["loss_objective"] + lv["loss_critic"] + lv["loss_entropy"]).backward()
            torch.nn.utils.clip_grad_norm_(loss.parameters(), max_grad_norm)
            optimizer.step()
    return time.perf_counter() - t0
