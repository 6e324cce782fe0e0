"""Teacher -> student distillation (DAgger, Ross et al. 2011) on TorchRL pieces: what ``recipes/distill.py`` composes.

Each round, a TorchRL ``Collector`` flies the training lanes with a :class:`MixedPolicy`: the privileged expert
(:mod:`evrl.rl.expert`) labels every visited step with its action values, and the step flown is the teacher's
with probability ``beta`` (decaying over the rounds, :func:`beta_schedule`), else the student's. The visited
steps (the student's observation, never the privileged entry, and the teacher's labels) extend a ``ReplayBuffer``;
the student is fitted on samples of all of it (:func:`distillation_loss`).

The student learns from the teacher's value of every action, not only its choice (``target="soft"``): the
teacher's costs to go (in steps) become a distribution ``softmax(-(q - min q) / temperature)`` over its safe
actions, so a step where turning and flying on are equally good teaches both, and an unsafe action gets no mass.
``target="argmax"`` is the plain DAgger label; ``balance=1`` weights the classes inversely to their share of
the labels (98% of a full-knowledge teacher's labels are "forward"; unweighted, the student learns to fly
straight).

Examples:
    >>> import torch
    >>> q = torch.tensor([[10.0, 10.0, float("inf")], [12.0, 11.0, 14.0]])
    >>> [[round(v, 3) for v in row] for row in soft_targets(q, temperature=1.0).tolist()]
    [[0.5, 0.5, 0.0], [0.259, 0.705, 0.035]]
    >>> [beta_schedule(r, 1.0, 4) for r in range(6)]
    [1.0, 0.75, 0.5, 0.25, 0.0, 0.0]
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

TARGETS = ("soft", "argmax")
LABEL_KEY = ("expert", "action_value")
TEACHER_ACTION_KEY = ("expert", "action")


def beta_schedule(round_index: int, beta: float, rampdown_rounds: int) -> float:
    """The teacher's share of round ``round_index``'s steps: ``beta`` at round 0, falling linearly to 0 at round
    ``rampdown_rounds`` (imitation's linear schedule); 0 rounds: ``beta`` for ever."""
    if not 0.0 <= beta <= 1.0:
        raise ValueError(f"beta must be a probability in [0, 1], got {beta!r}.")
    if rampdown_rounds <= 0:
        return float(beta)
    return float(beta) * max(0.0, 1.0 - round_index / rampdown_rounds)


class MixedPolicy(TensorDictModuleBase):
    """The DAgger rollout policy: the teacher labels every step (``("expert", "action_value")`` and its choice
    ``("expert", "action")``); the step flown is the teacher's with probability ``beta``, else the student's most
    likely action. The coin is drawn from ``generator`` (a round's own), so a round replays exactly.

    Args:
        student: the policy being distilled (reads its representation's keys only).
        teacher: a :class:`~evrl.rl.expert.DroneExpert` (reads ``"privileged"``).
        beta: the teacher's probability.
        generator: the coin's random numbers.
    """

    def __init__(self, student, teacher, beta: float, generator: torch.Generator):
        super().__init__()
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta must be a probability in [0, 1], got {beta!r}.")
        self.student, self.teacher, self.beta, self.generator = student, teacher, float(beta), generator
        self.in_keys = list(dict.fromkeys([*student.in_keys, *teacher.in_keys]))
        self.out_keys = ["action", LABEL_KEY, TEACHER_ACTION_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.teacher(tensordict)
        teacher_action = tensordict.get("action").clone()
        tensordict.set(TEACHER_ACTION_KEY, teacher_action)
        if self.beta < 1.0:
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                self.student(tensordict)
        batch = tensordict.batch_size
        coin = torch.rand(batch.numel(), generator=self.generator) < self.beta
        student_action = tensordict.get("action")
        # one coin per env, broadcast over the action's own dims (a continuous action's [1])
        coin = coin.reshape(*batch, *([1] * (teacher_action.dim() - len(batch))))
        mixed = torch.where(coin, teacher_action, student_action)
        tensordict.set("action", mixed)
        return tensordict


def soft_targets(action_value: torch.Tensor, temperature: float) -> torch.Tensor:
    """``softmax(-(q - min q) / temperature)`` over the finite costs ``q`` (an unsafe action, inf, gets 0); rows with
    no finite cost are all zeros (the teacher was stuck: nothing to learn there)."""
    finite = torch.isfinite(action_value)
    best = torch.where(finite, action_value, torch.inf).amin(-1, keepdim=True)
    logits = torch.where(finite, -(action_value - best) / temperature, -torch.inf)
    probs = torch.softmax(logits, -1)
    return torch.nan_to_num(probs, nan=0.0)


def class_weights(labels: torch.Tensor, n_classes: int, power: float = 1.0) -> torch.Tensor:
    """Weights proportional to each class's share of ``labels`` to the ``-power`` (1: inversely proportional, every
    class weighing the same in the loss; 0.5: the square root of that; 0: all 1), scaled to a mean of 1 over the
    labels; a class that never occurs gets weight 0."""
    counts = torch.bincount(labels, minlength=n_classes).double()
    w = torch.where(counts > 0, (counts.sum() / (n_classes * counts.clamp(min=1))) ** power, 0.0)
    w = w * labels.numel() / (w * counts).sum()
    return w.float()


def distillation_loss(logits: torch.Tensor, action_value: torch.Tensor, target: str = "soft",
                      temperature: float = 1.0, weights: torch.Tensor | None = None,
                      teacher_action: torch.Tensor | None = None) -> torch.Tensor:
    """Cross-entropy of the student's ``logits`` against the teacher's labels from its ``action_value`` (soft
    targets) or its choice (``"argmax"``: ``teacher_action`` where given, which carries the teacher's tie-break,
    else the cheapest action), each row weighted by its label's class weight (``weights``); rows where the teacher
    was stuck are left out."""
    if target not in TARGETS:
        raise ValueError(f"target must be one of {TARGETS}, got {target!r}.")
    usable = torch.isfinite(action_value).any(-1)
    if not bool(usable.any()):
        return logits.sum() * 0.0
    logits, action_value = logits[usable], action_value[usable]
    labels = (teacher_action.reshape(-1)[usable].long() if teacher_action is not None
              else torch.where(torch.isfinite(action_value), action_value, torch.inf).argmin(-1))
    if target == "soft":
        per_row = -(soft_targets(action_value, temperature) * torch.log_softmax(logits, -1)).sum(-1)
    else:
        per_row = torch.nn.functional.cross_entropy(logits, labels, reduction="none")
    w = weights[labels] if weights is not None else torch.ones_like(per_row)
    return (per_row * w).sum() / w.sum().clamp(min=1e-12)


def student_logits(actor, batch: TensorDictBase) -> torch.Tensor:
    """The student's action logits on ``batch`` (its ProbabilisticActor's ``"logits"``), with gradients."""
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = actor(batch.clone(False))
    return out.get("logits")


def agreement(logits: torch.Tensor, teacher_action: torch.Tensor) -> tuple[float, float]:
    """The share of rows where the student's most likely action is the teacher's, and the same over the rows where
    the teacher turned (a student that never turns agrees on ~97% of the rows and on none of these); NaN where
    there are none."""
    teacher_action = teacher_action.reshape(-1).long()
    hit = (logits.argmax(-1) == teacher_action).float()
    turns = teacher_action != 0
    return float(hit.mean()), float(hit[turns].mean()) if bool(turns.any()) else math.nan


def check_student_inputs(actor) -> None:
    """Refuse a student that reads the privileged entry (its ``in_keys``): only experts, critics and evaluations
    may read it."""
    leaked = [k for k in actor.in_keys if (k[0] if isinstance(k, tuple) else k) == "privileged"]
    if leaked:
        raise ValueError(f"the student's in_keys {leaked} read the privileged entry; a student policy sees only its "
                         f"representation's observation.")


def collect_round(make_env, student, teacher, beta: float, seed: int, frames: int, buffer, keys) -> dict:
    """Fly ``frames`` env steps of a fresh ``make_env(seed=seed)`` (its courses and layouts drawn from ``seed``) with
    the :class:`MixedPolicy` of ``student`` and ``teacher`` through a TorchRL ``Collector``, and extend ``buffer``
    with each step's ``keys`` (the student's inputs and the teacher's labels); returns the round's counts (steps,
    episodes, the teacher's action shares, the steps where it was stuck). A round is a function of ``seed`` and the
    student's weights alone (a resumed run replays it exactly)."""
    from torchrl.collectors import Collector

    policy = MixedPolicy(student, teacher, beta, torch.Generator().manual_seed(seed))
    collector = Collector(lambda: make_env(seed=seed), policy, frames_per_batch=frames, total_frames=frames,
                          exploration_type=ExplorationType.DETERMINISTIC)
    counts = {"steps": 0, "episodes": 0, "stuck": 0, "teacher_actions": [0, 0, 0]}
    try:
        for data in collector:
            flat = data.reshape(-1)
            if len(buffer) + flat.numel() > buffer.storage.max_size:
                raise ValueError(f"the replay buffer holds {buffer.storage.max_size} labels and this round would "
                                 f"bring it to {len(buffer) + flat.numel()}; raise dagger.buffer_size.")
            buffer.extend(flat.select(*keys).clone())
            counts["steps"] += flat.numel()
            counts["episodes"] += int(flat["next", "done"].sum())
            counts["stuck"] += int(flat["expert", "stuck"].sum())
            shares = torch.bincount(flat[TEACHER_ACTION_KEY].reshape(-1).long(), minlength=3)
            counts["teacher_actions"] = [a + int(b) for a, b in zip(counts["teacher_actions"], shares)]
    finally:
        collector.shutdown()
    return counts


def fit_round(actor, buffer, optimizer, updates: int, target: str, temperature: float, balance: float) -> dict:
    """``updates`` optimiser steps of :func:`distillation_loss` on samples of ``buffer`` (class weights from every
    label in it, :func:`class_weights` with ``power=balance``; 0: unweighted); returns the last step's loss and the student's agreement with the teacher on a
    fresh sample (over all rows, and over the teacher's turns: :func:`agreement`)."""
    weights = None
    if balance:
        stored = buffer[:]
        usable = torch.isfinite(stored[LABEL_KEY]).any(-1)
        weights = class_weights(stored[TEACHER_ACTION_KEY].reshape(-1)[usable].long(), stored[LABEL_KEY].shape[-1],
                                balance)
    loss = torch.zeros(())
    for _ in range(updates):
        batch = buffer.sample()
        logits = student_logits(actor, batch)
        loss = distillation_loss(logits, batch[LABEL_KEY], target, temperature, weights, batch[TEACHER_ACTION_KEY])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        batch = buffer.sample()
        agree, turns = agreement(student_logits(actor, batch), batch[TEACHER_ACTION_KEY])
    return {"loss": float(loss.detach()), "agreement": agree, "turn_agreement": turns}
