"""evrl.rl.planner: the lattice cost-to-go against counts and paths worked out by hand."""
from __future__ import annotations

import math

import numpy as np
import pytest

from evrl.rl.planner import Plan

WALL = (-4.95, 4.95)


def test_an_empty_lane_costs_about_one_per_forward_step():
    """No obstacle: the true cost is the step count, ceil((goal - x) / step); the lattice interpolates a forward
    step's landing point between columns, so it is exact within a step of the goal and within one step far from it,
    and flying straight is the cheapest action (a diagonal step makes less progress)."""
    plan = Plan.build(np.zeros((0, 3)), x0=0.0, y0=0.0, step=0.5, goal=10.0, wall=WALL)
    assert plan.value(9.8, 0.0) == plan.value(9.6, 0.0) == 1.0 and plan.value(10.0, 0.0) == 0.0
    assert 20.0 <= plan.value(0.0, 0.0) < 21.0
    q = plan.action_values(0.0, 0.0)
    assert q[0] < q[1] == q[2]


def test_a_pole_dead_ahead_forces_a_turn_now():
    """A 0.4 m pole 1 m ahead: forward lands at 0.5 m, from where each next step (forward to 1.0, or diagonal to
    (0.854, +-0.354), 0.38 m from the pole's centre) passes within 0.4 + 0.2 + 0.05 m of it: forward is a dead end,
    and the two sides are mirror images, so they tie exactly."""
    plan = Plan.build(np.array([[1.0, 0.0, 0.4]]), 0.0, 0.0, 0.5, 10.0, WALL)
    q = plan.action_values(0.0, 0.0)
    assert q[0] == math.inf and q[1] == q[2] < math.inf


def test_the_clearance_penalty_breaks_ties_towards_room():
    """A pole off to the right: both sides of the lane are equally short, the left one keeps more clearance."""
    plan = Plan.build(np.array([[2.0, -0.8, 0.4]]), 0.0, 0.0, 0.5, 10.0, WALL)
    q = plan.action_values(0.0, 0.0)
    assert q[1] <= q[2] and q[1] < math.inf


def test_a_wall_of_poles_is_not_flyable():
    poles = np.array([[20.0, y, 0.45] for y in np.arange(-5.0, 5.01, 0.8)])  # 0.8 m apart: no gap wide enough
    plan = Plan.build(poles, 0.0, 0.0, 0.1, 100.0, WALL)
    assert plan.value(0.0, 0.0) == math.inf and np.isinf(plan.action_values(0.0, 0.0)).all()


def test_a_gap_wide_enough_is_found():
    """The same wall with one pole taken out: a 1.6 m gap minus two radii of 0.45 leaves 0.7 m > 2 * 0.25."""
    poles = np.array([[20.0, y, 0.45] for y in np.arange(-5.0, 5.01, 0.8) if abs(y - 0.6) > 1e-6])
    plan = Plan.build(poles, 0.0, 0.0, 0.1, 100.0, WALL)
    assert plan.value(0.0, 0.0) < math.inf


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="step"):
        Plan.build(np.zeros((0, 3)), 0.0, 0.0, 0.0, 10.0, WALL)
