"""Formations about a moving centre: the figure-eight reference, its feedforward and defect.

Oracles: the closed-form derivatives of Gerono's lemniscate; the sampled error dynamics
``e(k+1) = A e(k) + B (u - u_ff) + w`` checked on the model itself; the centralised plan
against the same OCP written as an equality-constrained QP in states and inputs (not
condensed) and solved through its KKT system; the uncoupled distributed rovers against the
centralised controller on each rover alone.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from harness.formation import formation_metrics, load_formation, parse_formation, run_formation
from rhc import formation as F

A_HALF, LOOP = 3.0, 40.0
PATH = F.LemniscatePath(A_HALF, LOOP, (1.0, -0.5))
SQUARE = 0.75 * np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])


def test_lemniscate_centre_is_the_closed_form():
    t = np.linspace(0.0, 2 * LOOP, 97)
    pos, vel, acc = PATH.at(t)
    om = 2 * np.pi / LOOP
    s = om * t
    np.testing.assert_allclose(
        pos,
        np.column_stack([1.0 + A_HALF * np.sin(s), -0.5 + A_HALF * np.sin(s) * np.cos(s)]),
        atol=1e-12,
    )
    np.testing.assert_allclose(
        vel, A_HALF * om * np.column_stack([np.cos(s), np.cos(2 * s)]), atol=1e-12
    )
    np.testing.assert_allclose(
        acc, -A_HALF * om**2 * np.column_stack([np.sin(s), 2 * np.sin(2 * s)]), atol=1e-12
    )


def _problem(n: int, graph: str, w_rel: float = 1.0) -> F.FormationProblem:
    return F.FormationProblem(
        offsets=SQUARE[:n], adjacency=F.neighbour_graph(graph, n), w_rel=w_rel, path=PATH
    )


def test_feedforward_and_defect_give_the_error_dynamics_of_the_model():
    p = _problem(2, "line")
    a, b = F.double_integrator_zoh(p.period)
    rng = np.random.default_rng(4)
    t0 = 7.3
    uff, w = p.reference(t0, 5)
    assert np.abs(w).max() < 1e-3 * np.abs(uff).max()  # a small defect: smooth path
    for k in range(5):
        t = t0 + k * p.period
        x = p.slots_at(t) + rng.normal(size=8)
        u = rng.normal(size=4)
        x_next = (x.reshape(2, 4) @ a.T + u.reshape(2, 2) @ b.T).reshape(-1)
        e, e_next = x - p.slots_at(t), x_next - p.slots_at(t + p.period)
        v = u - np.tile(uff[k], 2)
        predicted = (e.reshape(2, 4) @ a.T + v.reshape(2, 2) @ b.T + w[k]).reshape(-1)
        np.testing.assert_allclose(e_next, predicted, atol=1e-12)


def test_centralised_plan_about_a_moving_centre_is_the_kkt_solution():
    p = _problem(3, "line")
    ctrl = F.CentralisedFormationRHC(p)
    t0 = 11.0
    x = p.slots_at(t0) + np.random.default_rng(1).normal(scale=0.3, size=12)
    plan = ctrl.solve(x, t0)
    # The same OCP in (e(0..H), v(0..H-1)) with the dynamics as equality constraints.
    n, hz, nx, nu = 3, p.horizon, 12, 6
    uff, w = p.reference(t0, hz)
    a, b = ctrl.a, ctrl.b
    nz = (hz + 1) * nx + hz * nu
    hess = sla.block_diag(*([ctrl.q] * hz + [ctrl.p_terminal] + [ctrl.r] * hz))
    rows, rhs = [], []
    ev = np.zeros((nx, nz))
    ev[:, :nx] = np.eye(nx)
    rows.append(ev)
    rhs.append(x - p.slots_at(t0))
    for k in range(hz):
        c = np.zeros((nx, nz))
        c[:, (k + 1) * nx : (k + 2) * nx] = np.eye(nx)
        c[:, k * nx : (k + 1) * nx] = -a
        c[:, (hz + 1) * nx + k * nu : (hz + 1) * nx + (k + 1) * nu] = -b
        rows.append(c)
        rhs.append(np.tile(w[k], n))
    c = np.vstack(rows)
    kkt = np.block([[2 * hess, c.T], [c, np.zeros((c.shape[0], c.shape[0]))]])
    z = np.linalg.solve(kkt, np.concatenate([np.zeros(nz), np.concatenate(rhs)]))
    v = z[(hz + 1) * nx : nz].reshape(hz, nu)
    assert np.abs(plan.u).max() < p.u_max or not np.isfinite(p.u_max)
    np.testing.assert_allclose(plan.u, v + np.tile(uff, (1, n)), atol=1e-9)
    np.testing.assert_allclose(plan.e.reshape(-1), z[: (hz + 1) * nx], atol=1e-9)


def test_uncoupled_distributed_rovers_track_the_centre_as_rovers_alone():
    p = _problem(4, "none", w_rel=0.0)
    dist = F.DistributedFormationRHC(p)
    t0 = 3.0
    x = p.slots_at(t0) + np.random.default_rng(2).normal(scale=0.4, size=16)
    plan = dist.solve(x, t0)
    for i in range(4):
        alone = F.FormationProblem(offsets=SQUARE[i : i + 1], w_rel=0.0, path=PATH)
        one = F.CentralisedFormationRHC(alone).solve(x[4 * i : 4 * i + 4], t0)
        np.testing.assert_allclose(plan.u[:, 2 * i : 2 * i + 2], one.u, atol=1e-12)


def test_figure_eight_scenario_tracks_the_moving_square():
    scenario = load_formation("formation_figure_eight_v1")
    data = {
        "name": "figure_eight_short_v1",
        "formation": {
            k: getattr(scenario.formation, k)
            for k in ("n_rovers", "shape", "spacing", "graph", "start", "start_radius")
            + ("start_jitter", "safe_distance", "path", "path_half_width", "path_period")
        },
        "plant": dict(scenario.plant),
        "run": {"duration": 12.0, "seeds": [0], "modes": ["distributed"]},
    }
    m = formation_metrics(run_formation(parse_formation(data), "distributed", 0))
    assert m["failed"] == 0 and m["collisions"] == 0
    assert m["final_error_max"] < 0.02  # m: on the moving slots after 12 s of 40 s
    assert m["final_formation_error"] < 0.02
