"""The task's ceiling: the privileged expert flown on fresh held-out layouts, per course, control rate and variant.

A cell is one (course, control rate, expert variant). Its episodes are flown by :func:`~evrl.rl.evaluation.evaluate`
(the same rounds, layout seeds and per-episode records as a policy's evaluation, so a cell's layouts are the ones a
policy evaluated with the same seed and ``num_envs`` flies); at each reset a ``full`` planner also judges whether
any collision-free flight exists from the start (``flyable``): a layout that is not flyable is reported as such, not
counted against the expert. ``success`` is over the flyable layouts, with its Wilson 95% interval.

The planner's footprints are bounding circles (:mod:`evrl.rl.planner`), so "not flyable" means "no flight with
``drone_radius + margin`` of clearance around every bounding circle": a layout it calls unflyable might still be
flown by a policy squeezing closer to a pole than the expert dares. That count is reported per cell.

Examples:
    >>> cell = fly_cell("poles", 45.0, "full", episodes=2, seed=0, num_envs=2)
    >>> cell["episodes"], cell["flyable"], cell["success"]
    (2, 1.0, 1.0)
"""
from __future__ import annotations

import math

import numpy as np

from evrl.envs import make_drone_env
from evrl.rl.evaluation import evaluate, wilson_interval
from evrl.rl.expert import DroneExpert


def fly_cell(course: str, control_hz: float, variant: str, episodes: int, seed: int, num_envs: int = 8,
             speed: float = 20.0, lane: int | str = "heldout", course_kwargs: dict | None = None) -> dict:
    """One cell of the ceiling table (the module docstring): its summary and ``outcomes`` (evaluate's per-episode
    columns plus ``flyable``). ``lane`` and ``course_kwargs`` go to the env (the held-out lane, the course's own
    layouts by default), which places the lane's obstacles afresh at every reset."""
    env = make_drone_env(course=course, lane=lane, control_hz=control_hz, speed=speed, camera=False,
                         privileged=True, randomize_layout=True, num_envs=num_envs, course_kwargs=course_kwargs)
    expert = DroneExpert.for_env(env, variant)
    # a full expert judges each start; the full variant is its own judge (its plan, cached, then flies the episode)
    judge = expert if variant == "full" else DroneExpert.for_env(env, "full")

    def flyable(td):
        judge(td)
        values = td["expert", "action_value"].reshape(-1, 3)
        return {"flyable": [bool(v) for v in np.isfinite(values.numpy()).any(-1)]}

    try:
        result = evaluate(env, expert, episodes, seed, on_reset=flyable)
    finally:
        env.close()
    out = result["outcomes"]
    ok = np.array(out["flyable"], dtype=bool)
    success = np.array(out["success"], dtype=bool)
    n_ok = int(ok.sum())
    wins = int((success & ok).sum())
    ci = wilson_interval(wins, n_ok) if n_ok else (math.nan, math.nan)
    return {"course": course, "control_hz": float(control_hz), "variant": variant, "episodes": len(ok),
            "flyable": n_ok / len(ok), "unflyable": len(ok) - n_ok,
            "success": wins / n_ok if n_ok else math.nan, "success_ci95": list(ci),
            "success_all": float(success.mean()), "unflyable_flown": int((success & ~ok).sum()),
            "mean_distance": result["mean_distance"], "replans_per_episode": expert.replans / len(ok),
            "seed": seed, "num_envs": num_envs, "outcomes": out}
