"""A cost-to-go planner for the drone's lane, in the env's own action space and step length (numba kernels).

The drone moves ``step`` metres a control period along one of three headings: forward (+x), 45 degrees left or
right. In the lane's frame (x along the lane, y from its centre line) a 45-degree step moves ``h = step / sqrt(2)``
in x and in y, a forward step ``sqrt(2) * h`` in x alone, so from a start ``(x0, y0)`` the drone's y stays on the
lattice ``y0 + k * h`` for ever: the planner's rows are that lattice, exact. Its columns are ``sub`` per ``h`` in x,
and a forward step lands between two columns (linear interpolation; a column pair with an unreachable end counts as
unreachable: the planner never relies on a value it does not have).

:func:`cost_to_go` fills ``V[column, row]``: the cost of the cheapest flight from that point to the goal line,
each step costing 1 plus a clearance penalty ``weight * (1 - d / clear)^2`` for every obstacle part passed within
``clear`` metres of its footprint (so ties between equally short flights go the same way every time, to the one
with the most clearance), infinite where every flight collides. A step collides when its segment passes within
``drone_radius + margin`` of a part's footprint (a circle of its bounding radius) or ends beyond a wall. Obstacle
footprints are bounding circles, so the planner is conservative: a flight it finds is collision-free in the env.

Examples:
    >>> import numpy as np
    >>> obstacles = np.array([[1.0, 0.0, 0.4]])                # a pole 1 m ahead, on the centre line
    >>> plan = Plan.build(obstacles, x0=0.0, y0=0.0, step=0.5, goal=10.0, wall=(-4.95, 4.95))
    >>> plan.value(0.0, 0.0) < np.inf                          # a flight around it exists
    True
    >>> q = plan.action_values(0.0, 0.0)                       # forward, left, right: forward is too late
    >>> bool(q[0] == np.inf), bool(q[1] == q[2])
    (True, True)
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

#: the three headings (rad, positive = left) of the discrete action space: forward, forward-left, forward-right
HEADINGS = (0.0, math.pi / 4, -math.pi / 4)
SQRT2 = math.sqrt(2.0)


@numba.njit(cache=True)
def _step_cost(x0, y0, x1, y1, obs, lo, hi, reach, clear, weight, y_min, y_max):
    """1 + clearance penalties of the segment (x0, y0) -> (x1, y1), or inf where it collides."""
    if y1 < y_min or y1 > y_max:
        return np.inf
    dx, dy = x1 - x0, y1 - y0
    norm = dx * dx + dy * dy
    cost = 1.0
    for k in range(lo, hi):
        ox, oy, r = obs[k, 0], obs[k, 1], obs[k, 2]
        t = ((ox - x0) * dx + (oy - y0) * dy) / norm
        t = min(max(t, 0.0), 1.0)
        d = math.hypot(ox - x0 - t * dx, oy - y0 - t * dy) - r  # from the footprint's edge
        if d <= reach:
            return np.inf
        if d < clear:
            cost += weight * (1.0 - d / clear) ** 2
    return cost


@numba.njit(cache=True)
def _interp(V, c, j):
    """V at fractional column ``c`` (>= 0) of row ``j``; inf unless both neighbouring columns are reachable."""
    i = int(math.floor(c))
    if i >= V.shape[0] - 1:
        return V[V.shape[0] - 1, j]
    f = c - i
    a, b = V[i, j], V[i + 1, j]
    if f <= 1e-9:
        return a
    if a == np.inf or b == np.inf:
        return np.inf
    return a + f * (b - a)


@numba.njit(cache=True)
def _fill(V, obs, xs, y0, h, sub, y0_row, nrows, goal, reach, clear, weight, y_min, y_max, pad):
    """The backward sweep of :func:`cost_to_go` over the columns (``obs`` sorted by x)."""
    ncols = V.shape[0]
    hx = h / sub
    for i in range(ncols - 1, -1, -1):
        x = xs + i * hx
        if x >= goal:
            for j in range(nrows):
                V[i, j] = 0.0
            continue
        lo = np.searchsorted(obs[:, 0], x - pad)
        hi = np.searchsorted(obs[:, 0], x + SQRT2 * h + pad)
        for j in range(nrows):
            y = y0 + (j - y0_row) * h
            best = np.inf
            # forward: SQRT2 * h ahead, between columns
            c = i + SQRT2 * sub
            nxt = 0.0 if x + SQRT2 * h >= goal else _interp(V, c, j)
            if nxt < np.inf:
                best = _step_cost(x, y, x + SQRT2 * h, y, obs, lo, hi, reach, clear, weight, y_min, y_max) + nxt
            for dj in (1, -1):
                jj = j + dj
                if jj < 0 or jj >= nrows:
                    continue
                nxt = 0.0 if x + h >= goal else V[min(i + sub, ncols - 1), jj]
                if nxt < best:
                    cost = _step_cost(x, y, x + h, y + dj * h, obs, lo, hi, reach, clear, weight, y_min, y_max) + nxt
                    if cost < best:
                        best = cost
            V[i, j] = best


@dataclass
class Plan:
    """A filled cost-to-go over the lane ahead of ``(x0, y0)``; :meth:`build` makes one.

    Attributes:
        V: ``[columns, rows]`` cost to the goal line (inf: no collision-free flight from there).
        x0, y0: the lattice's origin (the drone's position when it was planned).
        h: the lattice's step (``step / sqrt(2)``); ``sub`` columns per ``h``.
        y0_row: the row of ``y0``.
    """

    V: np.ndarray
    obstacles: np.ndarray
    x0: float
    y0: float
    h: float
    sub: int
    y0_row: int
    step: float
    goal: float
    wall: tuple[float, float]
    reach: float
    clear: float
    weight: float

    @classmethod
    def build(cls, obstacles: np.ndarray, x0: float, y0: float, step: float, goal: float,
              wall: tuple[float, float], drone_radius: float = 0.2, margin: float = 0.05, clear: float = 1.0,
              weight: float = 0.5, sub: int = 2) -> Plan:
        """Plan from ``(x0, y0)`` to the goal line ``x = goal`` between the walls' inner faces ``wall = (y_right,
        y_left)``, around ``obstacles`` (``[M, 3]``: x, y, footprint radius in the lane's frame).

        Args:
            step: the env's step length (m): speed / control rate.
            drone_radius, margin: a step collides within ``drone_radius + margin`` of a footprint or a wall.
            clear, weight: the clearance penalty (m, cost per step at contact).
            sub: columns per lattice step in x.
        """
        if not step > 0 or sub < 1:
            raise ValueError(f"step must be > 0 m and sub >= 1, got step={step!r}, sub={sub!r}.")
        obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 3)
        obstacles = obstacles[np.argsort(obstacles[:, 0], kind="stable")]
        h = step / SQRT2
        reach = drone_radius + margin
        y_min, y_max = wall[0] + reach, wall[1] - reach
        y0_row = int(math.floor((y0 - y_min) / h + 1e-9)) if y0 >= y_min else 0
        nrows = y0_row + int(math.floor((y_max - y0) / h + 1e-9)) + 1 if y0 <= y_max else y0_row + 1
        ncols = max(int(math.ceil((goal - x0) / h * sub)) + 2 * sub + 2, 2)
        V = np.full((ncols, max(nrows, 1)), np.inf)
        rmax = float(obstacles[:, 2].max()) if len(obstacles) else 0.0
        pad = rmax + reach + clear
        _fill(V, obstacles, float(x0), float(y0), h, int(sub), y0_row, V.shape[1], float(goal), reach, float(clear),
              float(weight), y_min, y_max, pad)
        return cls(V, obstacles, float(x0), float(y0), h, int(sub), y0_row, float(step), float(goal),
                   (float(wall[0]), float(wall[1])), reach, float(clear), float(weight))

    def _row(self, y: float) -> int:
        return self.y0_row + int(round((y - self.y0) / self.h))

    def value(self, x: float, y: float) -> float:
        """The cost to the goal from ``(x, y)`` (y on the lattice; x anywhere from ``x0`` on)."""
        if x >= self.goal:
            return 0.0
        j = self._row(y)
        if not 0 <= j < self.V.shape[1] or x < self.x0 - 1e-9:
            return math.inf
        return float(_interp(self.V, max(x - self.x0, 0.0) / self.h * self.sub, j))

    def action_values(self, x: float, y: float) -> np.ndarray:
        """``[3]``: the cost of each heading (forward, left, right) from ``(x, y)``: the step's own cost (from the
        exact position) plus the cost to go from where it lands; inf where the step collides or leads nowhere."""
        obs = self.obstacles
        pad = (float(obs[:, 2].max()) if len(obs) else 0.0) + self.reach + self.clear
        lo = int(np.searchsorted(obs[:, 0], x - pad))
        hi = int(np.searchsorted(obs[:, 0], x + self.step + pad))
        y_min, y_max = self.wall[0] + self.reach, self.wall[1] - self.reach
        q = np.empty(3)
        for a, theta in enumerate(HEADINGS):
            x1 = x + self.step * math.cos(theta)
            y1 = y + self.step * math.sin(theta)
            cost = _step_cost(x, y, x1, y1, obs, lo, hi, self.reach, self.clear, self.weight, y_min, y_max)
            q[a] = cost + self.value(x1, y1) if cost < math.inf else math.inf
        return q
