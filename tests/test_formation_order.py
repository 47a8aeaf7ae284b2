"""The distributed rovers' sequential update order.

Oracle: rover ``i``'s plan is the minimiser of its own cost written out by hand (its rollout,
its slot error, half of each edge's relative-position error against its neighbours' plans,
its input energy, the terminal weight), with the neighbours before it in the order holding
the plans they made in the same period: the cost's finite-difference gradient in its inputs
vanishes there, and does not against last period's plans.
"""

from __future__ import annotations

import numpy as np
import pytest

from rhc import formation as F

OFFSETS = np.array([[0.0, 0.0], [1.5, 0.0], [0.0, 1.5]])


def _problem() -> F.FormationProblem:
    return F.FormationProblem(offsets=OFFSETS, adjacency=F.neighbour_graph("complete", 3))


def _rover_cost(
    ctrl: F.DistributedFormationRHC, i: int, e0: np.ndarray, u: np.ndarray, others: np.ndarray
) -> float:
    """Rover ``i``'s cost of inputs ``u (H, 2)`` from ``e0 (4,)`` against the neighbours'
    error plans ``others (N, H+1, 4)`` (its own row unused)."""
    p = ctrl.problem
    h, hz = p.period, p.horizon
    e = [e0]
    for k in range(hz):
        e.append(ctrl.a @ e[-1] + ctrl.b @ u[k])
    q = p.stage_q()
    cost = 0.0
    for k in range(hz):
        cost += h * (e[k] @ q @ e[k] + p.r * u[k] @ u[k])
        for j in np.flatnonzero(p.adjacency[i]):
            rel = e[k][[0, 2]] - others[j, k][[0, 2]]
            cost += h * 0.5 * p.w_rel * rel @ rel
    return float(cost + e[hz] @ ctrl.p_terminal[int(ctrl.degree[i])] @ e[hz])


def _gradient(fn, u: np.ndarray, step: float = 1e-6) -> np.ndarray:
    g = np.zeros(u.size)
    for k in range(u.size):
        du = np.zeros(u.size)
        du[k] = step
        g[k] = (
            fn((u.reshape(-1) + du).reshape(u.shape)) - fn((u.reshape(-1) - du).reshape(u.shape))
        ) / (2 * step)
    return g


def test_sequential_rover_solves_against_this_periods_earlier_plans():
    problem = _problem()
    hz = problem.horizon
    seq = F.DistributedFormationRHC(problem, order="sequential")
    sync = F.DistributedFormationRHC(problem)
    x = problem.slots + np.array([1.0, 0.0, -0.5, 0.2, -1.0, 0.3, 0.8, 0.0, 0.4, -0.2, 1.2, 0.1])
    first = seq.solve(x)
    # rover 0 goes first: its plan is the synchronous one
    np.testing.assert_array_equal(first.u[:, :2], sync.solve(x).u[:, :2])
    rover0_then = first.e.reshape(hz + 1, 3, 4)[:, 0]
    x2 = x + 0.05
    plan = seq.solve(x2)
    e0 = (x2 - problem.slots).reshape(3, 4)
    fresh = plan.e.reshape(hz + 1, 3, 4).transpose(1, 0, 2)
    u = plan.u.reshape(hz, 3, 2)
    zero = np.zeros((3, hz + 1, 4))
    scale = np.abs(_gradient(lambda v: _rover_cost(seq, 1, e0[1], v, zero), u[:, 1])).max()
    for i in (1, 2):
        # the neighbours before i hold their plans of this period, those after it their last
        others = seq._assumed[i].copy()
        np.testing.assert_array_equal(others[:i], fresh[:i])
        g = _gradient(lambda v, i=i, o=others: _rover_cost(seq, i, e0[i], v, o), u[:, i])
        assert np.abs(g).max() < 1e-7 * scale
    # against rover 0's plan of the last period (one period on), rover 1's is not optimal
    stale = seq._assumed[1].copy()
    stale[0] = seq._extend(rover0_then[None], np.array([0]), 1)[0]
    g = _gradient(lambda v: _rover_cost(seq, 1, e0[1], v, stale), u[:, 1])
    assert np.abs(g).max() > 1e-3 * scale


def test_an_unknown_order_is_refused():
    with pytest.raises(ValueError, match="order must be one of"):
        F.DistributedFormationRHC(_problem(), order="random")
