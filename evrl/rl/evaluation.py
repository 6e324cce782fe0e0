"""Evaluation: fly episodes with a policy -> success rate (with its Wilson 95% interval) and distance (mean +- SE).

Examples:
    >>> [round(x, 4) for x in wilson_interval(8, 10)]
    [0.4902, 0.9433]
    >>> summarize([True, False, True, True], [100.0, 40.0, 100.0, 100.0])["mean_distance_se"]
    15.0
"""
from __future__ import annotations

import hashlib
import itertools
import math
import pathlib
from collections.abc import Callable, Sequence

import torch
from torchrl._utils import seed_generator  # the seed chain batched envs seed their courses along
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from evrl.envs import DroneBatchEnv
from evrl.envs.courses import OBSTACLE_KINDS

# a lane's layouts when none are asked for: the held-out lane's own layout; the training lanes' moved afresh
DEFAULT_LAYOUTS = {"heldout": "fixed", "train": "fresh"}
# |lateral| from which a step counts as near a wall: within 1.2 m of a 10 m lane's walls (env v1's obstacle-free band)
NEAR_WALL = 1.0 - 1.2 / 5.0
# how evaluation episodes choose actions: the most likely one, or drawn from the policy as in training
EVAL_POLICIES = {"greedy": ExplorationType.DETERMINISTIC, "sampled": ExplorationType.RANDOM}
#: the columns of an evaluation's per-episode ``"outcomes"`` (one list each, one entry per episode)
OUTCOME_COLUMNS = ("layout_seed", "success", "distance", "steps", "hit_obstacle", "hit")


def layout_seeds(seed: int, n: int) -> list[int]:
    """The reset seeds of ``n`` courses side by side seeded with ``seed``: TorchRL's seed chain (course 0 gets
    ``seed``, each next course a seed derived from the previous one), what a ``DroneBatchEnv`` or ``SerialEnv``
    gives them. A fresh-layout episode's layout (and start) is a function of its seed alone, so two policies
    evaluated with the same seed and ``n`` fly the same layouts, episode for episode.

    Examples:
        >>> layout_seeds(7, 1)
        [7]
        >>> len(set(layout_seeds(7, 3)))
        3
    """
    seeds = [int(seed)]
    for _ in range(n - 1):
        seeds.append(int(seed_generator(seeds[-1])))
    return seeds


def policy_sha256(actor) -> str | None:
    """The SHA-256 of a policy's weights (names, shapes, dtypes and bytes of its state dict, in order): what an
    evaluation record names the policy it flew by; None for a policy that is not a module (a plain function).

    Examples:
        >>> a, b = torch.nn.Linear(2, 1), torch.nn.Linear(2, 1)
        >>> _ = b.load_state_dict(a.state_dict())
        >>> policy_sha256(a) == policy_sha256(b)
        True
    """
    if not isinstance(actor, torch.nn.Module):
        return None
    h = hashlib.sha256()
    for name, tensor in actor.state_dict().items():
        t = tensor.detach().cpu().contiguous()
        h.update(f"{name}:{tuple(t.shape)}:{t.dtype}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def episode_conditions(env) -> dict:
    """What an evaluation's episodes were flown under, read off the env: the course, variant and control rate of a
    drone env, and the event camera's threshold, dead-pixel fraction and noise rates where its transforms have them
    (0 where a corruption is absent)."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    gym_env = getattr(base, "gym_env", None) or getattr(base, "gym_envs", None)
    if isinstance(gym_env, (list, tuple)):  # a DroneBatchEnv's courses, or a SerialEnv's envs' (it forwards)
        gym_env = gym_env[0] if gym_env else None
    out = {}
    if gym_env is not None:
        cs = gym_env.course_spec
        out.update(course=cs.course, variant=cs.variant, control_hz=gym_env.control_hz)
    if isinstance(env, TransformedEnv):
        names = {type(t).__name__: t for t in env.transform}
        sim = names.get("EventSimulator")
        out.update(threshold=getattr(sim, "threshold_on", None),
                   dead_pixels=getattr(names.get("PixelDropout"), "p", 0.0),
                   background_rate_hz=getattr(names.get("BackgroundActivity"), "rate_hz", 0.0),
                   background_per_active=getattr(names.get("ActivityScaledNoise"), "level", 0.0))
    return {k: (float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v) for k, v in out.items()}


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval of a binomial rate (95% by default): sound at 0 and n successes, unlike the
    normal approximation's +-z*sqrt(p(1-p)/n), which collapses to a point there."""
    if n <= 0:
        raise ValueError(f"n must be a positive number of trials, got {n}.")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, n={n}], got {successes}.")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # it contains p exactly: at 0 (or n) successes centre - half (centre + half) is 0 (1) only up to rounding
    return min(max(0.0, centre - half), p), max(min(1.0, centre + half), p)


def variance_of_mean(values: Sequence[float], mean: float) -> float:
    """The squared standard error of ``mean``, the mean of ``values`` (two or more): their sample variance over
    their count.

    Examples:
        >>> variance_of_mean([1.0, 2.0, 3.0], 2.0)  # sample variance 1, over 3
        0.3333333333333333
    """
    return sum((x - mean) ** 2 for x in values) / (len(values) - 1) / len(values)


def summarize(success: Sequence[bool], distance: Sequence[float]) -> dict:
    """Episodes -> success rate with its 95% Wilson interval, mean distance with its standard error."""
    n = len(success)
    if n == 0 or len(distance) != n:
        raise ValueError(f"success and distance must list the same episodes (> 0), got {n} and {len(distance)}.")
    k = int(sum(bool(s) for s in success))
    mean = sum(distance) / n
    se = math.sqrt(variance_of_mean(distance, mean)) if n > 1 else float("nan")
    low, high = wilson_interval(k, n)
    return {"success_rate": k / n, "success_ci95": [low, high], "mean_distance": mean, "mean_distance_se": se,
            "episodes": n}


@torch.no_grad()
def evaluate(env, actor, episodes: int, seed: int, max_steps: int | None = None, policy: str = "greedy",
             on_reset: Callable | None = None) -> dict:
    """Fly ``episodes`` episodes: :func:`summarize` of their success and distance, and every episode's outcome.

    ``result["outcomes"]`` keeps each episode (columns :data:`OUTCOME_COLUMNS`, one list each): its layout seed
    (:func:`layout_seeds`: the same seed and ``n`` give two policies the same layouts, so they compare per layout),
    success, distance (m), steps, and what it hit (``hit_obstacle``: the obstacle's index within its lane or -1;
    ``hit``: ``"none"``, ``"wall"``, ``"pole"``... :data:`~evrl.envs.courses.OBSTACLE_KINDS`). ``result`` also names
    the conditions (:func:`episode_conditions`) and the policy's weights (``policy_sha256``). ``on_reset``, if
    given, is called with each round's reset TensorDict and returns ``{column: [one value per course]}``: more
    per-episode columns (the ceiling's "flyable").

    ``env`` may hold several envs (a ``DroneBatchEnv`` or a ``SerialEnv``): each round seeds them, flies every one until its first
    episode ends and keeps that episode; rounds repeat until ``episodes`` episodes are done. ``max_steps``
    bounds a round (None: the env's own truncation ends every episode). ``policy="greedy"`` flies the most
    likely action (TorchRL's ``ExplorationType.DETERMINISTIC``); ``"sampled"`` draws actions from the policy's
    distribution as in training, from torch's RNG seeded with ``seed`` (the caller's RNG state is restored after).
    On a ``DroneBatchEnv`` (under its transforms) the courses whose kept episode is over are parked
    (:meth:`~evrl.envs.DroneBatchEnv.hold`) until the round ends: the same episodes, without flying the ones
    that would be thrown away.

    Round ``r`` seeds the batch with ``seed + r * n`` along the env's seed chain (TorchRL's: course 0 gets the
    seed, each next course a seed derived from the previous one), so which layouts the episodes fly depends on
    ``n``, the number of envs side by side: compare results flown with the same ``n`` (the recipes fly validation
    and the fresh-layout test on ``env.num_envs`` = 8 courses, the robustness sweeps on ``num_envs`` = 10).

    Where the env reports ``"lateral"`` (the offset from the lane's centre in half lane widths), the result also
    says where the policy flew: ``mean_abs_lateral`` (per episode, over its steps, then over episodes) and
    ``near_wall_fraction``, the share of steps within 1.2 m of a 10 m lane's walls (``|lateral| >= 0.76``: env v1's
    obstacle-free band, where a blind policy flew).
    """
    if policy not in EVAL_POLICIES:
        raise ValueError(f"policy must be one of {sorted(EVAL_POLICIES)}, got {policy!r}.")
    n = env.batch_size.numel() if env.batch_size else 1
    base = env.base_env if isinstance(env, TransformedEnv) else env
    hold = base.hold if isinstance(base, DroneBatchEnv) else None
    abs_lateral, near_wall = [], []
    outcomes: dict[str, list] = {k: [] for k in OUTCOME_COLUMNS}
    sampled = policy == "sampled"  # greedy episodes draw nothing from torch's RNG: a training run's stays as it was
    with torch.random.fork_rng(enabled=sampled), set_exploration_type(EVAL_POLICIES[policy]):
        if sampled:
            torch.manual_seed(seed)
        for r in range(-(-episodes // n)):
            env.set_seed(seed + r * n)
            td = env.reset()
            if on_reset is not None:
                for key, values in on_reset(td).items():
                    outcomes.setdefault(key, []).extend(values)
            finished = torch.zeros(n, dtype=torch.bool)
            ok, dist = torch.zeros(n, dtype=torch.bool), torch.zeros(n)
            lat_sum, wall_steps = torch.zeros(n, dtype=torch.float64), torch.zeros(n)
            flown = torch.zeros(n, dtype=torch.int64)  # each kept episode's steps
            hit_obstacle, hit_kind = torch.full((n,), -1), torch.zeros(n, dtype=torch.int64)
            lateral = "lateral" in td.keys()
            for _ in range(max_steps) if max_steps else itertools.count():
                if lateral:  # where each kept episode flies this step
                    lat = td["lateral"].reshape(n).abs().double()
                    live = ~finished
                    lat_sum += torch.where(live, lat, 0.0)
                    wall_steps += (live & (lat >= NEAR_WALL)).float()
                td, td_next = env.step_and_maybe_reset(actor(td))
                flown += (~finished).long()
                done = td["next", "done"].reshape(n)
                new = done & ~finished
                ok[new] = td["next", "success"].reshape(n)[new]
                dist[new] = td["next", "distance"].reshape(n)[new].float()
                if ("next", "hit_kind") in td.keys(True):
                    hit_obstacle[new] = td["next", "hit_obstacle"].reshape(n)[new]
                    hit_kind[new] = td["next", "hit_kind"].reshape(n)[new]
                finished |= done
                if finished.all():
                    break
                if hold is not None and bool(new.any()):
                    hold(finished)  # their next episode (just auto-reset) would be thrown away: park them
                td = td_next
            outcomes["layout_seed"] += layout_seeds(seed + r * n, n)
            outcomes["success"] += ok.tolist()
            outcomes["distance"] += dist.tolist()
            outcomes["steps"] += flown.tolist()
            outcomes["hit_obstacle"] += hit_obstacle.tolist()
            outcomes["hit"] += [OBSTACLE_KINDS[k] for k in hit_kind.tolist()]
            if lateral:
                abs_lateral += (lat_sum / flown.clamp(min=1)).tolist()
                near_wall += (wall_steps / flown.clamp(min=1)).tolist()
    result = summarize(outcomes["success"][:episodes], outcomes["distance"][:episodes])
    result.update(episode_conditions(env), policy_sha256=policy_sha256(actor),
                  outcomes={k: v[:episodes] for k, v in outcomes.items()})
    if abs_lateral:
        result.update(mean_abs_lateral=sum(abs_lateral[:episodes]) / episodes,
                      near_wall_fraction=sum(near_wall[:episodes]) / episodes)
    return result


def result_name(lane: str, layouts: str, checkpoint: str | pathlib.Path, policy: str = "greedy") -> str:
    """``eval_{lane}[_{layouts}][_{checkpoint}][_sampled].json``, the file an evaluation of a run writes beside it:
    the lane's default layouts, ``last.pt`` and the greedy policy add nothing.

    Examples:
        >>> result_name("heldout", "fresh", "run/checkpoints/best.pt")
        'eval_heldout_fresh_best.json'
    """
    stem = pathlib.Path(checkpoint).stem
    return (f"eval_{lane}" + ("" if layouts == DEFAULT_LAYOUTS[lane] else f"_{layouts}")
            + ("" if stem == "last" else f"_{stem}") + ("" if policy == "greedy" else f"_{policy}") + ".json")
