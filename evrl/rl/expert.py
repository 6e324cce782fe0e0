"""The privileged expert: a TensorDict policy that flies the drone's lane from the env's ``"privileged"`` entry.

It plans in the env's own action space at the env's own step length (:mod:`evrl.rl.planner`), so what it flies is
what the task allows at that control rate, not what a controller manages. Two variants:

- ``"full"``: it knows every obstacle part of the lane;
- ``"sensor"``: it knows only the parts the camera could have seen so far this episode (the entry's ``"seen"``:
  inside the horizontal field of view and the view distance at some step, occlusion aside), the ceiling a camera
  policy can aspire to. It replans whenever a part comes into view.

Beside ``"action"`` it writes ``("expert", "action_value")`` (``[3]``: what forward, left and right each cost over
the best of them, in steps: 0 for the best, inf where the step collides or leads only to collisions; what a student
can learn soft targets or the set of safe actions from; relative, so float32 keeps the small differences that a
cost to go of ~1000 steps would round away), ``("expert", "cost_to_go")`` (float64 ``[1]``: the best action's
cost to the goal, inf when stuck) and ``("expert", "stuck")`` (no action is safe under what it knows: it then takes the one
that keeps the most clearance). Actions within ``tie`` steps of the best count as tied (the planner's costs carry
interpolation noise far below a step), and a tie goes to the tied action whose step ends farthest from every known
part and wall (so a dodge starts as soon as it costs nothing more, the same way every time), then to forward, left,
right in that order.

Examples:
    >>> from evrl.envs import make_drone_env
    >>> env = make_drone_env(course="poles", lane="heldout", control_hz=45, camera=False, privileged=True)
    >>> expert = DroneExpert.for_env(env, variant="full")
    >>> _ = env.set_seed(0)
    >>> roll = env.rollout(1000, expert)
    >>> bool(roll["next", "success"][-1]), roll["expert", "action_value"].shape[-1]
    (True, 3)
"""
from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from evrl.envs.courses import DRONE_RADIUS
from evrl.rl.config import ExpertVariant
from evrl.rl.planner import HEADINGS, Plan

VARIANTS = tuple(v.value for v in ExpertVariant)
PRIVILEGED_KEYS = tuple(("privileged", k) for k in ("obstacles", "mask", "seen", "lane", "position"))


def known_obstacles(obstacles: np.ndarray, mask: np.ndarray, seen: np.ndarray, position: np.ndarray,
                    variant: str, horizon: float | None = None) -> np.ndarray:
    """``[M, 3]`` (x, y, radius) in the lane's frame of the parts the ``variant`` knows, from one course's
    privileged entry (``obstacles`` ``[K, 4]`` relative to the drone, ``position`` the drone's ``(x, y)``), those
    at most ``horizon`` metres ahead where one is given."""
    keep = mask & seen if variant == "sensor" else mask.copy()
    if horizon is not None:
        keep &= obstacles[:, 0] - obstacles[:, 2] <= horizon
    known = obstacles[keep, :3].astype(np.float64)
    known[:, :2] += position
    return known


class DroneExpert(TensorDictModuleBase):
    """The lane's planner as a policy (the module docstring): reads ``"privileged"``, writes ``"action"``.

    Args:
        step: the env's step length (m): speed / control rate.
        variant: ``"full"`` or ``"sensor"``.
        action_type: ``"discrete"`` (0 forward, 1 left, 2 right) or ``"continuous"`` (the heading in [-1, 1] times
            45 degrees: -1, 0 or 1).
        margin, clear, weight, sub: the planner's (:meth:`evrl.rl.planner.Plan.build`).
        horizon: plan around the known parts at most this many metres ahead only (None: every known part): a
            teacher that reacts to what is near, as a camera policy must (a part 40 m ahead is a few pixels), and
            replans as parts come within reach. Its flights are shorter-sighted than the ceiling's.
        tie: actions within this many steps of the best are tied (the module docstring).
    """

    def __init__(self, step: float, variant: str = "full", action_type: str = "discrete", margin: float = 0.05,
                 clear: float = 1.0, weight: float = 0.5, sub: int = 2, horizon: float | None = None,
                 tie: float = 1e-3):
        super().__init__()
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}.")
        if action_type not in ("discrete", "continuous"):
            raise ValueError(f"action_type must be 'discrete' or 'continuous', got {action_type!r}.")
        if not step > 0:
            raise ValueError(f"step must be a positive length (m), got {step!r}.")
        if horizon is not None and not horizon > 0:
            raise ValueError(f"horizon must be a positive distance (m) or None, got {horizon!r}.")
        self.horizon = None if horizon is None else float(horizon)
        self.tie = float(tie)
        self.step, self.variant, self.action_type = float(step), variant, action_type
        self.planner_kwargs = dict(margin=margin, clear=clear, weight=weight, sub=sub, drone_radius=DRONE_RADIUS)
        self.in_keys = list(PRIVILEGED_KEYS)
        self.out_keys = ["action", ("expert", "action_value"), ("expert", "cost_to_go"), ("expert", "stuck")]
        self._plans: list[tuple[tuple[np.ndarray, np.ndarray], Plan] | None] = []
        self.replans = 0  # plans built so far (each a backward sweep over the lane ahead)

    @classmethod
    def for_env(cls, env, variant: str = "full", **kwargs) -> DroneExpert:
        """An expert for a drone env (a :class:`~evrl.envs.DroneObstacleEnv`, a TorchRL drone env, batched or
        transformed) built with ``privileged=True``: its step length and action type."""
        gym_env = _first_course(env)
        if not gym_env.privileged:
            raise ValueError("the expert reads the 'privileged' entry: build the env with privileged=True.")
        return cls(gym_env.step_length, variant, gym_env.action_type, **kwargs)

    def _plan(self, row: int, known: np.ndarray, lane: np.ndarray, position: np.ndarray) -> Plan:
        x, y = float(position[0]), float(position[1])
        wall = (y + float(lane[1]), y + float(lane[0]))
        goal = x + float(lane[2])
        key = (known, np.array([wall[0], wall[1], goal]))
        while len(self._plans) <= row:
            self._plans.append(None)
        cached = self._plans[row]
        if cached is not None and _same(cached[0], key):
            plan = cached[1]
            on_lattice = abs((y - plan.y0) / plan.h - round((y - plan.y0) / plan.h)) < 1e-4
            if x >= plan.x0 - 1e-9 and on_lattice:
                return plan
        plan = Plan.build(known, x, y, self.step, goal, wall, **self.planner_kwargs)
        self.replans += 1
        self._plans[row] = (key, plan)
        return plan

    def act(self, row: int, obstacles, mask, seen, lane, position) -> tuple[int, np.ndarray, bool]:
        """One course's action (index into the headings), its action values and whether it is stuck."""
        known = known_obstacles(obstacles, mask, seen, position, self.variant, self.horizon)
        plan = self._plan(row, known, lane, position)
        q = plan.action_values(float(position[0]), float(position[1]))
        if not np.isfinite(q).any():
            return _most_clearance(known, lane, position, self.step), q, True
        tied = np.flatnonzero(q <= q.min() + self.tie)
        choice = int(tied[0]) if len(tied) == 1 else _most_clearance(known, lane, position, self.step, tied)
        return choice, q, False

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1) if batch else tensordict.unsqueeze(0)
        arrays = [flat.get(k).cpu().numpy() for k in self.in_keys]
        n = flat.batch_size[0]
        actions, values, stuck = np.zeros(n, dtype=np.int64), np.zeros((n, 3)), np.zeros((n, 1), dtype=bool)
        for i in range(n):
            actions[i], values[i], stuck[i, 0] = self.act(i, *(a[i] for a in arrays))
        best = values.min(-1, keepdims=True)
        relative = np.where(np.isfinite(best), values - np.where(np.isfinite(best), best, 0.0), np.inf)
        if self.action_type == "discrete":
            action = torch.from_numpy(actions)
        else:
            action = torch.tensor([[HEADINGS[a] / (math.pi / 4)] for a in actions], dtype=torch.float32)
        device = tensordict.device
        out = {"action": action, ("expert", "action_value"): torch.from_numpy(relative).float(),
               ("expert", "cost_to_go"): torch.from_numpy(best), ("expert", "stuck"): torch.from_numpy(stuck)}
        for key, value in out.items():
            value = value.reshape(*batch, *value.shape[1:]) if batch else value[0]
            tensordict.set(key, value.to(device) if device is not None else value)
        return tensordict


def _same(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray], atol: float = 1e-3) -> bool:
    """Whether two (known obstacles, walls and goal) describe the same lane, to the entry's float32 rounding."""
    return all(x.shape == y.shape and (x.size == 0 or float(np.abs(x - y).max()) <= atol) for x, y in zip(a, b))


def _first_course(env):
    """The first :class:`~evrl.envs.DroneObstacleEnv` under a (transformed, batched) drone env."""
    base = getattr(env, "base_env", env)
    for attr in ("gym_env", "gym_envs"):
        if hasattr(base, attr):
            got = getattr(base, attr)
            return got[0] if isinstance(got, list) else got
    if hasattr(base, "step_length"):
        return base
    raise TypeError(f"expected a drone env (DroneObstacleEnv, DroneTorchEnv, DroneBatchEnv or a TransformedEnv of "
                    f"one), got {type(env).__name__}.")


def _most_clearance(known: np.ndarray, lane: np.ndarray, position: np.ndarray, step: float,
                    candidates=(0, 1, 2)) -> int:
    """The heading among ``candidates`` whose step ends farthest from every known footprint and wall (the first of
    them on a tie): the stuck expert's choice, and its tie-break."""
    best, best_clear = int(candidates[0]), -math.inf
    y_left, y_right = float(lane[0]), float(lane[1])  # the walls' dy
    for a in candidates:
        theta = HEADINGS[a]
        dx, dy = step * math.cos(theta), step * math.sin(theta)
        clear = min(y_left - dy, dy - y_right)
        if len(known):
            rel = known[:, :2] - (position + np.array([dx, dy]))
            clear = min(clear, float(np.min(np.hypot(rel[:, 0], rel[:, 1]) - known[:, 2])))
        if clear > best_clear + 1e-9:
            best, best_clear = int(a), clear
    return best
