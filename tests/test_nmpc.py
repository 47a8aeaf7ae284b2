"""Oracle tests of the nonlinear MPC solvers on the dynamic unicycle (rhc.solvers.nmpc, rti).

Truths: IPOPT run to a tight tolerance, the ``"transcription"`` solver's multiple shooting (a
second implementation of the same NLP), finite differences of re-solves, and the constraint
rows themselves evaluated on every returned plan.
"""

from __future__ import annotations

import numpy as np
import pytest

from rhc.models import dynamic_unicycle
from rhc.ocp import OCP, differential_drive_rows
from rhc.solvers import make_solver
from rhc.solvers.nmpc import AdvancedStepNMPC, NMPCSettings, NMPCSolver
from rhc.solvers.rti import RTISettings, RTISolver
from rhc.solvers.transcription import DirectTranscriptionSolver, TranscriptionSettings

X0 = np.array([-1.0, 0.6, 0.4, 0.0, 0.0])
"""Start 1.2 m from the target pose (the origin, heading 0), at rest."""
WHEEL_R, HALF_TRACK, TORQUE_LIMIT, SPEED_LIMIT = 0.06, 0.17, 0.3, 12.0
"""The MuJoCo rover's wheel radius (m) and half track (m), half its torque limit (N m, so that
the limit bites from X0) and a wheel-speed limit (rad/s, 0.72 m/s rim speed)."""


def _ocp(limits: bool) -> OCP:
    kw = {}
    if limits:
        kw["G"], kw["g"] = differential_drive_rows(WHEEL_R, HALF_TRACK, TORQUE_LIMIT, SPEED_LIMIT)
    return OCP(
        model=dynamic_unicycle(),
        horizon=3.0,
        Q=np.diag([4.0, 4.0, 1.0, 0.5, 0.5]),
        R=np.diag([0.05, 0.5]),
        P=np.diag([20.0, 20.0, 5.0, 1.0, 1.0]),
        u_lb=np.array([-30.0, -3.0]),
        u_ub=np.array([30.0, 3.0]),
        **kw,
    )


@pytest.fixture(scope="module")
def limited() -> OCP:
    return _ocp(True)


@pytest.fixture(scope="module")
def tight(limited: OCP) -> NMPCSolver:
    return NMPCSolver(limited, NMPCSettings(tol=1e-12))


def _row_violation(ocp: OCP, plan) -> float:
    """Largest ``G [x_j; u_k] - g`` over every node pair of the shooting placement and the
    box, on the plan's own arrays (the input of interval k is ``plan.u[k]``)."""
    n = len(plan.t) - 1
    worst = 0.0
    for k in range(n):
        for j in (k, k + 1):
            if j == 0:
                z = np.concatenate([np.zeros(5), plan.u[k]])  # only the input-only rows at X_0
                rows = np.flatnonzero(~np.any(ocp.G[:, :5] != 0, axis=1))
            else:
                z = np.concatenate([plan.x[j], plan.u[k]])
                rows = np.arange(ocp.G.shape[0])
            worst = max(worst, float(np.max(ocp.G[rows] @ z - ocp.g[rows])))
        worst = max(worst, float(np.max(plan.u[k] - ocp.u_ub)), float(np.max(ocp.u_lb - plan.u[k])))
    return worst


def _wheel_torques(u: np.ndarray) -> np.ndarray:
    f, tau = u[:, 0], u[:, 1]
    return np.stack([WHEEL_R / 2 * (f + tau / HALF_TRACK), WHEEL_R / 2 * (f - tau / HALF_TRACK)])


def test_differential_drive_rows_are_the_wheel_map() -> None:
    """The rows reproduce tau_r,l = r/2 (F +- tau/b) and omega_r,l = (v +- b w)/r."""
    gm, gv = differential_drive_rows(WHEEL_R, HALF_TRACK, TORQUE_LIMIT, SPEED_LIMIT)
    z = np.array([0.3, -0.2, 1.0, 0.4, 1.5, 7.0, 0.5])
    tr, tl = _wheel_torques(z[None, 5:])[:, 0]
    wr, wl = (0.4 + HALF_TRACK * 1.5) / WHEEL_R, (0.4 - HALF_TRACK * 1.5) / WHEEL_R
    np.testing.assert_allclose(gm @ z, [tr, -tr, tl, -tl, wr, -wr, wl, -wl], rtol=1e-14)
    np.testing.assert_array_equal(gv, [0.3] * 4 + [12.0] * 4)


def test_nmpc_without_limits_equals_transcription_multiple_shooting() -> None:
    """Same NLP (RK4, 4 substeps, N = 20), two implementations, both to tol 1e-12."""
    ocp = _ocp(False)
    ours = NMPCSolver(ocp, NMPCSettings(tol=1e-12)).solve(X0)
    ref = DirectTranscriptionSolver(
        ocp, TranscriptionSettings(n_intervals=20, rk4_substeps=4, tol=1e-12)
    ).solve(X0)
    assert ours.success and ref.success
    np.testing.assert_allclose(ours.u, ref.u, atol=1e-7)
    np.testing.assert_allclose(ours.x, ref.x, atol=1e-8)
    np.testing.assert_allclose(ours.lam, ref.lam, atol=1e-6)
    assert ours.cost == pytest.approx(ref.cost, rel=1e-10)


def test_converged_nmpc_equals_tight_ipopt_and_holds_the_limits(
    limited: OCP, tight: NMPCSolver
) -> None:
    """Default tolerance, warm-started from the shifted optimum one interval on, against IPOPT
    at 1e-12 from a cold start; the torque rows are active (the limits bite)."""
    ref = tight.solve(X0)
    assert ref.success
    torques = _wheel_torques(ref.u[:-1])
    assert np.max(np.abs(torques)) == pytest.approx(TORQUE_LIMIT, abs=1e-6)  # active
    shift = ref.t[1]
    x1 = ref.x[1]
    warm = NMPCSolver(limited, NMPCSettings(warm_start_shift=shift))
    cold_ref = tight.solve(x1)
    got = warm.solve(x1, warm_start=ref)
    assert got.success
    np.testing.assert_allclose(got.u, cold_ref.u, atol=2e-5)
    assert got.cost == pytest.approx(cold_ref.cost, rel=1e-7)
    for plan in (ref, cold_ref, got):  # IPOPT's own feasibility (bound relaxation 1e-8)
        assert _row_violation(limited, plan) <= 1e-6


@pytest.mark.parametrize("hessian", ["gauss_newton", "exact"])
def test_rti_iterated_converges_to_the_nmpc_solution(
    limited: OCP, tight: NMPCSolver, hessian: str
) -> None:
    """Full-step SQP from a cold start: every iterate satisfies the rows and the box at the
    nodes (they are linear in the QP's own variables), and the iterates reach the IPOPT
    optimum with the active torque limits."""
    ref = tight.solve(X0)
    rti = RTISolver(limited, RTISettings(hessian=hessian))
    plan, errors = None, []
    for _ in range(40):
        plan = rti.solve(X0, warm_start=plan)
        assert plan.success, plan.message
        assert _row_violation(limited, plan) <= 1e-6
        errors.append(float(np.max(np.abs(plan.u - ref.u))))
    assert errors[0] > 1e-1  # the first step is far from the optimum
    assert errors[-1] < 1e-7
    np.testing.assert_allclose(plan.x, ref.x, atol=1e-8)
    # the feedback's objective (linearisation point + the QP's second-order model) is the NLP's
    assert plan.cost == pytest.approx(ref.cost, rel=1e-9)


def test_rti_feedback_is_affine_in_the_measured_state_between_preparations(limited: OCP) -> None:
    """Preparation once, feedback at x and at x + d: with no active-set change the QP solution
    is affine in d0, so two feedbacks bracket a third at the midpoint exactly."""
    rti = RTISolver(limited, RTISettings())
    plan = None
    for _ in range(5):
        plan = rti.solve(X0, warm_start=plan)
    rti.prepare(plan, x_guess=X0)
    d = np.array([0.01, -0.01, 0.02, 0.0, 0.01])
    a, b, mid = rti.feedback(X0), rti.feedback(X0 + d), rti.feedback(X0 + 0.5 * d)
    np.testing.assert_allclose(mid.u, 0.5 * (a.u + b.u), atol=1e-9)


def test_sensitivity_equals_finite_differences_of_resolves(limited: OCP, tight: NMPCSolver) -> None:
    """dw*/dx0 from the KKT system (torque rows active) against central differences of
    IPOPT re-solves at 1e-12, step 1e-5."""
    base = tight.solve(X0)
    assert base.success
    sens = tight.sensitivity()
    eps = 1e-5
    worst = 0.0
    for i in range(5):
        e = np.zeros(5)
        e[i] = eps
        tight.solve(X0 + e, base)
        wp = tight.last.w.copy()
        tight.solve(X0 - e, base)
        wm = tight.last.w.copy()
        worst = max(worst, float(np.max(np.abs((wp - wm) / (2 * eps) - sens[:, i]))))
    assert worst < 1e-5
    tight.solve(X0)  # leave the fixture at the base solution


def test_advanced_step_is_second_order_accurate(limited: OCP) -> None:
    """Prepared at x_pred, updated at x_pred + dx: the error against a re-solve at the
    measured state shrinks like |dx|^2 (log-log slope near 2), and the update keeps the box."""
    tight = NMPCSolver(limited, NMPCSettings(tol=1e-12))
    asn = AdvancedStepNMPC(limited, NMPCSettings(tol=1e-12))
    assert asn.prepare(X0).success
    direction = np.array([0.6, -0.5, 0.4, 0.3, -0.4])
    sizes = np.array([0.04, 0.02, 0.01, 0.005])
    errs = []
    for s in sizes:
        upd = asn.update(X0 + s * direction)
        ref = tight.solve(X0 + s * direction)
        errs.append(float(np.max(np.abs(upd.u - ref.u))))
        assert np.all(upd.u <= limited.u_ub + 1e-12)
    slope = np.polyfit(np.log(sizes), np.log(errs), 1)[0]
    assert 1.7 < slope < 2.4, (slope, errs)
    same = asn.solve(X0)
    np.testing.assert_allclose(same.u, tight.solve(X0).u, atol=1e-8)


def test_solvers_without_general_constraints_refuse_them(limited: OCP) -> None:
    for name in ("bspline_flat", "transcription", "lq_exact", "tpbvp_shooting"):
        with pytest.raises(ValueError, match=f"solver '{name}' cannot honour linear constraints"):
            make_solver(name, limited)
    assert isinstance(make_solver("rti", limited, {"n_intervals": 10}), RTISolver)


def test_rti_refuses_a_terminal_set() -> None:
    ocp = _ocp(False)
    boxed = OCP(model=ocp.model, horizon=3.0, Q=ocp.Q, R=ocp.R, P=ocp.P, terminal_alpha=1.0)
    with pytest.raises(ValueError, match="rti: the terminal set"):
        RTISolver(boxed)


def test_ocp_linear_rows_are_checked() -> None:
    ocp = _ocp(False)
    with pytest.raises(ValueError, match=r"OCP.G must have shape \(m, 7\)"):
        OCP(model=ocp.model, horizon=1.0, Q=ocp.Q, R=ocp.R, P=ocp.P, G=np.ones((2, 6)), g=[1, 1])
    with pytest.raises(ValueError, match="given together"):
        OCP(model=ocp.model, horizon=1.0, Q=ocp.Q, R=ocp.R, P=ocp.P, G=np.ones((2, 7)))


def test_corrected_is_second_order_on_the_unicycle() -> None:
    """The thesis's correction (general AD Hessians along the unicycle plan) against re-solves
    by the indirect method (solve_bvp, an independent continuous-time truth): the error is
    second order in |dx0| (log-log slope near 2), the uncorrected plan's first order."""
    from rhc import extremal
    from rhc.solvers.tpbvp import CollocationSettings, CollocationTPBVPSolver

    base = _ocp(False)
    ocp = OCP(model=base.model, horizon=3.0, Q=base.Q, R=base.R, P=base.P)
    bvp = CollocationTPBVPSolver(ocp, CollocationSettings(n_output=601, tol=1e-9))
    nominal = bvp.solve(X0, NMPCSolver(ocp).solve(X0))
    assert nominal.success, nominal.message
    data = extremal.prepare(
        nominal, extremal.Hamiltonian(ocp), extremal.SweepSettings(max_step=0.002)
    )
    direction = np.array([0.6, -0.5, 0.4, 0.3, -0.4])
    eps = np.logspace(-3, -1, 4)
    err_c, err_u = [], []
    for e in eps:
        ref = bvp.solve(X0 + e * direction, nominal)
        cp = extremal.corrected_plan(data, e * direction)
        u_ref = np.array([ref.u_at(t) for t in cp.t])
        err_c.append(float(np.max(np.abs(cp.u - u_ref))))
        err_u.append(float(np.max(np.abs(np.array([nominal.u_at(t) for t in cp.t]) - u_ref))))
    slope_c = np.polyfit(np.log(eps), np.log(err_c), 1)[0]
    slope_u = np.polyfit(np.log(eps), np.log(err_u), 1)[0]
    # measured 2.01 and 1.00 (max_step 0.002; the default 0.02 s makes RK4 unstable here)
    assert slope_c == pytest.approx(2.0, abs=0.15), err_c
    assert slope_u == pytest.approx(1.0, abs=0.15), err_u
    assert err_c[0] < 1e-3 * err_u[0]


def _closed_loop(mode: str, ocp: OCP, x0: np.ndarray, periods: int, mass_factor: float = 1.0):
    """Run ``mode`` on the nominal model as the plant (RK4, input sampled like the runner's
    plants, 75 steps per period); ``mass_factor`` scales the plant's mass. Returns the states
    at the period starts ``(periods + 1, 5)`` and the decisions."""
    from rhc.controller import ControllerSettings, NominalPredictor, make_controller
    from rhc.models import dynamic_unicycle

    h = 0.15
    settings = ControllerSettings(mode=mode, period=h, prediction_steps=75)
    solver = NMPCSolver(ocp, NMPCSettings(warm_start_shift=h))
    ctl = make_controller(settings, solver)
    plant = dynamic_unicycle(mass=4.8 * mass_factor).f
    step = NominalPredictor(plant, h, 75)
    xs, decisions = [np.array(x0, dtype=float)], []
    ctl.reset()
    for k in range(periods):
        d = ctl.decide(k, k * h, xs[-1])
        decisions.append(d)
        xs.append(step(xs[-1], d.schedule))
    return np.array(xs), decisions


def test_advanced_step_mode_with_an_exact_model_is_unmodified(limited: OCP) -> None:
    """With the plant equal to the prediction model, x(t_{k+1}) is the prediction, the
    sensitivity update is zero, and advanced_step applies exactly unmodified's inputs."""
    xa, da = _closed_loop("advanced_step", limited, X0, 8)
    xu, du = _closed_loop("unmodified", limited, X0, 8)
    np.testing.assert_allclose(xa, xu, atol=1e-9)
    assert max(d.info["dx0_norm"] for d in da[1:]) < 1e-12


def test_advanced_step_mode_corrects_a_mass_mismatch(limited: OCP) -> None:
    """Plant 10 % heavier than the model: at every period the corrected plan is closer to the
    NLP re-solved at the measured state than the plan solved at the prediction (which is what
    unmodified would apply), by a factor of 3 at least."""
    from rhc.controller import NominalPredictor

    xs, decisions = _closed_loop("advanced_step", limited, X0, 6, mass_factor=1.1)
    tight = NMPCSolver(limited, NMPCSettings(tol=1e-12))
    predict = NominalPredictor(limited.model.f, 0.15, 75)
    for k in range(2, 6):  # period 0 applies u = 0, under which the mass does not matter
        assert decisions[k].fallback is None
        corrected = decisions[k].schedule.plan
        truth = tight.solve(xs[k]).u
        nominal = tight.solve(predict(xs[k - 1], decisions[k - 1].schedule)).u
        assert decisions[k].info["dx0_norm"] > 1e-3
        err_c, err_n = np.max(np.abs(corrected.u - truth)), np.max(np.abs(nominal - truth))
        assert err_c < err_n / 3, (k, err_c, err_n)


def test_rti_mode_tracks_the_converged_nmpc_closed_loop(limited: OCP) -> None:
    """RTI (one SQP step per period, shift initialisation) in closed loop with the exact model
    stays within 1 % of the ideal NMPC's closed-loop states, its feedback phase reported."""
    xr, dr = _closed_loop("rti", limited, X0, 30)
    xi, _ = _closed_loop("ideal", limited, X0, 30)
    assert np.max(np.abs(xr - xi)) < 1e-2 * np.max(np.abs(xi))
    assert all(d.fallback is None for d in dr)
    assert all(np.isfinite(d.info["preparation_time"]) for d in dr)
    assert np.median([d.solve_time for d in dr]) < 5e-3  # feedback only: a QP, no NLP
