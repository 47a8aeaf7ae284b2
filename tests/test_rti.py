"""Oracle tests of the real-time iteration's preparation and status (rhc.solvers.rti).

Truths: the full-space (uncondensed) SQP subproblem of the same NLP built from the
``ShootingNLP``'s own CasADi constraint rows and solved by qpOASES (a second QP formulation
and a second QP solver), IPOPT run to a tight tolerance, the ``ShootingNLP`` guess, and the
row set itself.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from rhc.models import dynamic_unicycle
from rhc.ocp import OCP, differential_drive_rows
from rhc.plan import SolveStatus
from rhc.solvers.nmpc import NMPCSettings, NMPCSolver
from rhc.solvers.rti import RTISettings, RTISolver, paired_rows
from rhc.solvers.tpbvp import van_der_pol_problem

X0 = np.array([-1.0, 0.6, 0.4, 0.0, 0.0])
"""Start 1.2 m from the target pose, at rest (as tests/test_nmpc.py)."""


def _unicycle_ocp(speed_limit: float = 12.0, y_floor: float | None = None) -> OCP:
    """The wheel rows, and with ``y_floor`` the state row ``y >= y_floor`` (m)."""
    gm, gv = differential_drive_rows(0.06, 0.17, 0.3, speed_limit)
    if y_floor is not None:
        gm = np.vstack([gm, [0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
        gv = np.append(gv, -y_floor)
    return OCP(
        model=dynamic_unicycle(),
        horizon=3.0,
        Q=np.diag([4.0, 4.0, 1.0, 0.5, 0.5]),
        R=np.diag([0.05, 0.5]),
        P=np.diag([20.0, 20.0, 5.0, 1.0, 1.0]),
        u_lb=np.array([-30.0, -3.0]),
        u_ub=np.array([30.0, 3.0]),
        G=gm,
        g=gv,
    )


def _vdp_ocp() -> OCP:
    """Van der Pol, ``J = 1/2 int (x1^2 + x2^2 + u^2)`` over 5 s from ``[1, 0]``, without the
    terminal equality (RTI refuses it)."""
    return dataclasses.replace(van_der_pol_problem(), terminal_constraint=None)


def _full_space_step(rti: RTISolver, x_lin: np.ndarray, u_lin: np.ndarray, x0: np.ndarray):
    """The SQP subproblem of the NLP at ``w = (x_lin, u_lin)`` in all of ``dw``, from the
    ``ShootingNLP``'s symbolic rows: ``min 0.5 dw'H dw + grad J'dw`` s.t. the linearised
    equality rows, the linear rows and the box, ``H`` the Gauss-Newton blocks; qpOASES."""
    nlp, ocp = rti.nlp, rti.ocp
    nx, nu, n = nlp.nx, nlp.nu, nlp.n
    w = np.concatenate([x_lin.reshape(-1), u_lin.reshape(-1)])
    p = np.append(x0, 0.0)
    fn = ca.Function(
        "lin",
        [nlp.w, nlp.p],
        [nlp.constraints, ca.jacobian(nlp.constraints, nlp.w), ca.gradient(nlp.cost, nlp.w)],
    )
    c, jac, grad = (np.asarray(v, dtype=float) for v in fn(w, p))
    c, grad = c.reshape(-1), grad.reshape(-1)
    h = nlp.interval
    blocks = [2.0 * ocp.Q * h] * n + [2.0 * ocp.P]
    hess = np.zeros((nlp.n_w, nlp.n_w))
    for k, b in enumerate(blocks):
        hess[k * nx : (k + 1) * nx, k * nx : (k + 1) * nx] = b
    off = (n + 1) * nx
    for k in range(n):
        hess[off + k * nu : off + (k + 1) * nu, off + k * nu : off + (k + 1) * nu] = 2.0 * ocp.R * h
    qp = ca.conic(
        "full",
        "qpoases",
        {"h": ca.Sparsity.dense(nlp.n_w, nlp.n_w), "a": ca.Sparsity.dense(*jac.shape)},
        {"printLevel": "none"},
    )
    sol = qp(
        h=hess,
        g=grad,
        a=jac,
        lba=nlp.lbc - c,
        uba=nlp.ubc - c,
        lbx=nlp.lbw - w,
        ubx=nlp.ubw - w,
    )
    return nlp.split(w + np.asarray(sol["x"], dtype=float).reshape(-1))


@pytest.mark.parametrize(
    ("start", "limit", "speed_limit"),
    [(X0, 0.3, 12.0), (np.array([1.0, -0.6, 0.4, 0.0, 0.0]), -0.3, 12.0), (X0, None, 4.0)],
    ids=["upper torque limit active", "lower torque limit active", "wheel speed limit active"],
)
def test_one_rti_step_equals_the_full_space_sqp_step(
    start: np.ndarray, limit: float | None, speed_limit: float
) -> None:
    """The condensed QP (SX recursion, paired two-sided rows, DAQP) gives the same step as
    the uncondensed subproblem with every node a variable, solved by qpOASES; a wheel torque
    is at its limit in the step (the row's upper bound, or its negated partner's), and with
    the 4 rad/s limit a wheel speed and the floor y >= 0.5 m (state rows, condensed through
    Gam and cc; the floor's y carries the defects that v and w, linear, do not)."""
    ocp = _unicycle_ocp(speed_limit, 0.5 if speed_limit < 5.0 else None)
    rti = RTISolver(ocp, RTISettings())
    plan = rti.solve(start)  # an RTI iterate: its continuity rows do not hold (defects)
    rti.prepare(plan, x_guess=start)
    prep = rti._prepared
    assert prep is not None and prep.defect_norm > 1e-4
    x0 = start + np.array([0.02, -0.03, 0.05, 0.1, -0.2])  # d0 = x0 - X_0 nonzero
    got = rti.feedback(x0)
    x_ref, u_ref = _full_space_step(rti, prep.x_lin, prep.u_plan[:-1], x0)
    np.testing.assert_allclose(got.x, x_ref, atol=1e-8)
    np.testing.assert_allclose(got.u[:-1], u_ref, atol=1e-8)
    torques = 0.03 * (u_ref[:, :1] + np.array([1.0, -1.0]) * u_ref[:, 1:] / 0.17)
    speeds = (x_ref[1:, 3:4] + np.array([1.0, -1.0]) * 0.17 * x_ref[1:, 4:5]) / 0.06
    if speed_limit < 5.0:
        assert np.max(np.abs(speeds)) == pytest.approx(speed_limit, abs=1e-8)
        assert np.min(x_ref[1:, 1]) == pytest.approx(0.5, abs=1e-9)
    else:
        assert limit is not None
        extreme = torques.max() if limit > 0 else torques.min()
        assert extreme == pytest.approx(limit, abs=1e-9)


def test_shifted_linearisation_point_is_the_nlp_guess() -> None:
    """The index shift of an own plan by one interval equals ShootingNLP.guess (the sampled
    shifted plan) to the rounding of the node times, the end held; other shifts sample."""
    ocp = _unicycle_ocp()
    rti = RTISolver(ocp, RTISettings())
    plan = rti.solve(X0)
    for shift in (rti.nlp.interval, 3 * rti.nlp.interval, 0.4 * rti.nlp.interval, 0.0):
        x_lin, u_lin = rti._linearisation_point(plan, shift, X0)
        ref_x, ref_u = rti.nlp.split(rti.nlp.guess(plan.x_at(shift), plan, shift))
        np.testing.assert_allclose(x_lin, ref_x, rtol=0, atol=1e-13)
        np.testing.assert_array_equal(u_lin, ref_u)


def test_paired_rows_keep_the_feasible_set() -> None:
    """The wheel rows come in +-pairs: four two-sided rows, and a point satisfies them exactly
    when it satisfies the eight one-sided rows."""
    gm, gv = differential_drive_rows(0.06, 0.17, 0.3, 12.0)
    kept, partner = paired_rows(gm, np.arange(gm.shape[0]))
    np.testing.assert_array_equal(kept, [0, 2, 4, 6])
    np.testing.assert_array_equal(partner, [1, 3, 5, 7])
    rng = np.random.default_rng(3)
    z = rng.normal(0.0, [1, 1, 1, 0.6, 3.0, 8.0, 1.5], size=(2000, 7))
    one_sided = np.all(z @ gm.T <= gv, axis=1)
    vals = z @ gm[kept].T
    two_sided = np.all((vals <= gv[kept]) & (vals >= -gv[partner]), axis=1)
    np.testing.assert_array_equal(one_sided, two_sided)
    assert 0 < one_sided.sum() < len(z)  # both kinds of points drawn
    _, none = paired_rows(gm, np.array([0, 2]))  # no negated partner among them
    np.testing.assert_array_equal(none, [-1, -1])


def test_one_step_from_a_cold_start_is_an_iterate_and_the_converged_one_optimal() -> None:
    """Van der Pol from x0 = [1, 0]: one RTI step from the cold guess (x0 held, u = 0) is far
    from the optimum, so it reports "iterate" (a usable plan, not "optimal") with its step
    norm; iterated at the same x0 the step vanishes and the plan is the IPOPT optimum,
    reported "optimal"."""
    ocp, x0 = _vdp_ocp(), np.array([1.0, 0.0])
    ref = NMPCSolver(ocp, NMPCSettings(tol=1e-12)).solve(x0)
    assert ref.success
    rti = RTISolver(ocp, RTISettings())
    first = rti.solve(x0)
    assert first.status is SolveStatus.ITERATE and first.success
    assert first.multipliers["step_norm"] > 0.1
    assert abs(first.cost - ref.cost) > 0.1  # 1.274 against the optimum 1.441
    plan = first
    for _ in range(40):
        plan = rti.solve(x0, warm_start=plan)
        if plan.status is SolveStatus.OPTIMAL:
            break
    assert plan.status is SolveStatus.OPTIMAL, plan.message
    assert plan.multipliers["step_norm"] <= RTISettings().converged_tol
    assert plan.cost == pytest.approx(ref.cost, rel=1e-9)
    np.testing.assert_allclose(plan.u, ref.u, atol=1e-7)
