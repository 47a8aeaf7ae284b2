"""The neighbouring-extremal correction on the nonlinear rover problem (the dynamic unicycle).

Truths: a fine-step RK4 sweep and SciPy's matrix exponential (the ``"magnus"`` sweep), an
independent indirect solution of the tracking problem by ``scipy.integrate.solve_bvp`` with the
Pontryagin conditions written out here (the correction with a reference), and the NMPC re-solved
at the perturbed state (the active-set correction on the wheel-torque rows).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_bvp, solve_ivp

from rhc import extremal
from rhc.models import dynamic_unicycle
from rhc.ocp import OCP, differential_drive_rows
from rhc.plan import Plan, SolveStatus
from rhc.references import lemniscate
from rhc.solvers.nmpc import NMPCSettings, NMPCSolver

M, J = 4.817020643276582, 0.08040878510413857
"""The compiled rover's effective mass (kg) and yaw inertia (kg m^2), as in the scenarios."""
WHEEL_R, HALF_TRACK = 0.06, 0.17
"""Wheel radius and half track of the rover (m)."""


def _pose_ocp(**kw) -> OCP:
    """``rover_unicycle_pose_v1``'s weights: 1/J = 12.4 rad/s^2 per N m with ``P_ww = 1``, the
    case where RK4 at the default ``max_step = 0.02 s`` overflows."""
    return OCP(
        model=dynamic_unicycle(mass=M, inertia=J),
        horizon=3.0,
        Q=np.diag([4.0, 4.0, 1.0, 0.5, 0.5]),
        R=np.diag([0.05, 0.5]),
        P=np.diag([20.0, 20.0, 5.0, 1.0, 1.0]),
        **kw,
    )


@pytest.fixture(scope="module")
def pose_plan() -> tuple[OCP, Plan]:
    ocp = _pose_ocp()
    plan = NMPCSolver(ocp, NMPCSettings(tol=1e-10)).solve(np.array([-1.5, 1.0, np.pi / 2, 0, 0]))
    assert plan.success, plan.message
    return ocp, plan


def _prepare(ocp: OCP, plan: Plan, method: str, max_step: float, **kw) -> extremal.CorrectionData:
    return extremal.prepare(
        plan,
        extremal.Hamiltonian(ocp),
        extremal.SweepSettings(max_step=max_step, method=method),
        **kw,
    )


def _at_common_nodes(fine, data) -> np.ndarray:
    """Indices into ``fine.t`` of ``data.t`` (every node of a coarser grid is a fine node)."""
    idx = np.searchsorted(fine.t, data.t - 1e-12)
    assert np.allclose(fine.t[idx], data.t, atol=1e-12)
    return idx


def test_expm_batch_equals_scipy() -> None:
    """The sweep's batched exponential (Taylor, scaling and squaring) against SciPy's Pade."""
    rng = np.random.default_rng(3)
    for scale in (1e-3, 0.1, 1.0, 10.0, 60.0):
        a = rng.standard_normal((7, 10, 10)) * scale
        want = scipy.linalg.expm(a)
        got = extremal._expm_batch(a)
        rel = np.abs(got - want).max(axis=(1, 2)) / np.abs(want).max(axis=(1, 2))
        assert rel.max() < 1e-11, (scale, rel)


def test_magnus_sweep_matches_fine_rk4_where_rk4_overflows(pose_plan) -> None:
    """On the pose problem RK4 at 0.025 s (and at the default 0.02 s) diverges; the Magnus sweep
    at that step matches RK4 at 0.0005 s (50x finer) in S, the gains and the transition, to
    5e-6 relative."""
    ocp, plan = pose_plan
    for step in (0.02, 0.025):
        with pytest.raises(RuntimeError, match="Riccati sweep diverged"):
            with np.errstate(all="ignore"):
                _prepare(ocp, plan, "rk4", step)
    fine = _prepare(ocp, plan, "rk4", 0.0005)
    for step in (0.0125, 0.025):
        data = _prepare(ocp, plan, "magnus", step)
        idx = _at_common_nodes(fine, data)
        for name in ("S", "gain", "transition", "gain_transition"):
            got, want = getattr(data, name), getattr(fine, name)[idx]
            rel = np.abs(got - want).max() / np.abs(want).max()
            # measured at most 1.7e-6 at 0.025 s (the transition), 3.2e-7 at 0.0125 s
            assert rel < 5e-6, (step, name, rel)


def test_magnus_sweep_is_fourth_order(pose_plan) -> None:
    """Halving the step divides the error in ``S`` (time-varying coefficients) by about 16."""
    ocp, plan = pose_plan
    fine = _prepare(ocp, plan, "magnus", 0.0025)
    errs = []
    for step in (0.15, 0.075):
        data = _prepare(ocp, plan, "magnus", step)
        idx = _at_common_nodes(fine, data)
        errs.append(np.abs(data.S - fine.S[idx]).max())
    assert 10 < errs[0] / errs[1] < 24, errs


def test_magnus_sweep_is_exact_for_constant_coefficients() -> None:
    """A linear model with constant weights: one Magnus step per plan interval (0.5 s) gives
    the Riccati solution, against SciPy's Radau on the Riccati ODE at rtol 1e-12 (RK4 needs
    steps far below 0.5 s: the terminal rate ``2 |B S(T)|`` is 600 1/s here)."""
    from rhc.models import double_integrator_2d

    q, r, p = np.eye(4), np.eye(2) * 0.1, np.eye(4) * 30.0
    ocp = OCP(model=double_integrator_2d(), horizon=5.0, Q=q, R=r, P=p)
    a, b = ocp.model.linearize_origin()
    bb = b @ np.linalg.inv(2 * r) @ b.T  # B = f_u Huu^-1 f_u', Huu = 2R; C = Hxx = 2Q

    def riccati(_t: float, s: np.ndarray) -> np.ndarray:
        sm = s.reshape(4, 4)
        return -(sm @ a + a.T @ sm - sm @ bb @ sm + 2 * q).reshape(-1)

    t = np.linspace(0.0, 5.0, 11)
    sol = solve_ivp(
        riccati,
        (5.0, 0.0),
        (2 * p).reshape(-1),
        method="Radau",
        t_eval=t[::-1],
        rtol=1e-12,
        atol=1e-12,
    )
    want = sol.y.T[::-1].reshape(-1, 4, 4)
    plan = Plan(
        t=t,
        x=np.zeros((11, 4)),
        u=np.zeros((11, 2)),
        lam=None,
        cost=0.0,
        status=SolveStatus.OPTIMAL,
        message="",
        solve_time=0.0,
        solver="test",
    )
    coarse = _prepare(ocp, plan, "magnus", 0.5)
    assert np.abs(coarse.S - want).max() / np.abs(want).max() < 1e-9


def test_sweep_method_is_a_checked_setting() -> None:
    from rhc.controller import ControllerSettings
    from rhc.solvers.settings import SettingsError

    settings = ControllerSettings(mode="corrected", period=0.15, sweep_method="magnus")
    assert settings.sweep_settings().method == "magnus"
    assert ControllerSettings(mode="corrected", period=0.15).sweep_settings().method == "rk4"
    with pytest.raises(SettingsError, match=r"sweep_method: found 'euler'; expected one of"):
        ControllerSettings(mode="corrected", period=0.15, sweep_method="euler")
    with pytest.raises(ValueError, match="SweepSettings.method must be one of"):
        extremal.SweepSettings(method="euler")


# ----------------------------------------------------------------- tracking a reference
TRACK_Q = np.diag([20.0, 20.0, 2.0, 1.0, 0.5])
TRACK_R = np.diag([0.01, 0.1])
TRACK_P = np.diag([20.0, 20.0, 2.0, 0.1, 0.01])
"""``rover_unicycle_lemniscate_v1``'s weights."""
T0 = 1.2
"""Absolute start time of the plans (s): the path turns there."""


def _tracking_ocp() -> OCP:
    reference = lemniscate(half_width=2.0, period=9.0, mass=M, inertia=J)
    model = dynamic_unicycle(mass=M, inertia=J)
    return OCP(model=model, horizon=3.0, Q=TRACK_Q, R=TRACK_R, P=TRACK_P, reference=reference)


class _TrackingBVP:
    """The Pontryagin conditions of the unconstrained tracking problem, written out:
    ``u = u_r - R^-1 f_u' lam / 2``, ``x' = f(x, u)``, ``lam' = -2Q(x - x_r) - f_x' lam``,
    ``x(0) = x0``, ``lam(T) = 2P(x(T) - x_r(T))``; solved by ``solve_bvp`` at tolerance 1e-10."""

    def __init__(self, ocp: OCP, t0: float, n_out: int) -> None:
        self.ocp, self.t0, self.n_out = ocp, t0, n_out
        self._last: tuple[bytes, tuple[np.ndarray, np.ndarray]] | None = None
        self._mesh0 = np.linspace(0.0, ocp.horizon, 301)
        xr, _ = self.reference(self._mesh0)
        self._guess = np.vstack([xr, np.zeros((5, len(self._mesh0)))])

    def reference(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(x_r (5, n), u_r (2, n))`` at plan times ``t (n,)`` (the last call's kept)."""
        key = t.tobytes()
        if self._last is None or self._last[0] != key:
            xr, ur = self.ocp.reference.fn.map(len(t))((self.t0 + t).reshape(1, -1))
            self._last = (key, (np.asarray(xr), np.asarray(ur)))
        return self._last[1]

    def inputs(self, t: np.ndarray, lam: np.ndarray) -> np.ndarray:
        _, ur = self.reference(t)
        r = np.diag(self.ocp.R)
        return ur - 0.5 * np.vstack([lam[3] / M, lam[4] / J]) / r[:, None]

    def rhs(self, t: np.ndarray, y: np.ndarray) -> np.ndarray:
        x, lam = y[:5], y[5:]
        xr, _ = self.reference(t)
        u = self.inputs(t, lam)
        th, v, w = x[2], x[3], x[4]
        xdot = np.vstack([v * np.cos(th), v * np.sin(th), w, u[0] / M, u[1] / J])
        fx_lam = np.vstack(
            [
                np.zeros_like(th),
                np.zeros_like(th),
                -v * np.sin(th) * lam[0] + v * np.cos(th) * lam[1],
                np.cos(th) * lam[0] + np.sin(th) * lam[1],
                lam[2],
            ]
        )
        lamdot = -2.0 * np.diag(self.ocp.Q)[:, None] * (x - xr) - fx_lam
        return np.vstack([xdot, lamdot])

    def solve(self, x0: np.ndarray, warm: Plan | None = None) -> Plan:
        horizon = self.ocp.horizon
        xr_end, _ = self.ocp.reference.at(self.t0 + horizon)

        def bc(ya: np.ndarray, yb: np.ndarray) -> np.ndarray:
            return np.concatenate([ya[:5] - x0, yb[5:] - 2.0 * self.ocp.P @ (yb[:5] - xr_end)])

        if warm is None:
            mesh, guess = self._mesh0, self._guess
        else:
            mesh, guess = warm.t, np.vstack([warm.x.T, warm.lam.T])
        sol = solve_bvp(self.rhs, bc, mesh, guess, tol=1e-10, max_nodes=200_000)
        assert sol.success, sol.message
        t = np.linspace(0.0, horizon, self.n_out)
        y = sol.sol(t)
        u = self.inputs(t, y[5:])
        return Plan(
            t=t,
            x=y[:5].T,
            u=u.T,
            lam=y[5:].T,
            cost=float("nan"),
            status=SolveStatus.OPTIMAL,
            message="",
            solve_time=0.0,
            solver="bvp",
        )


TRACK_DIRECTION = np.array([0.6, -0.5, 0.4, 0.3, -0.4])
TRACK_EPS = np.logspace(-3, -1, 4)
"""The perturbations ``dx0 = eps * direction`` of the slope test."""


@pytest.fixture(scope="module")
def tracking() -> tuple[OCP, Plan, list[Plan]]:
    """The nominal TPBVP solution on 61 nodes (0.05 s apart: the costates' Hermite slopes
    matter between them) and the re-solves at ``x0 + dx0``."""
    ocp = _tracking_ocp()
    bvp = _TrackingBVP(ocp, T0, n_out=61)
    x0 = ocp.reference.at(T0)[0] + np.array([0.05, -0.04, 0.05, 0.1, -0.1])
    nominal = bvp.solve(x0)
    nominal = bvp.solve(x0, nominal)
    resolved = [bvp.solve(x0 + e * TRACK_DIRECTION, nominal) for e in TRACK_EPS]
    return ocp, nominal, resolved


def tracking_errors(
    ocp: OCP, nominal: Plan, resolved: list[Plan], method: str, max_step: float
) -> tuple[list[float], list[float]]:
    """Largest input error of the corrected and of the nominal plan against the re-solves,
    per ``TRACK_EPS``, at the plan's own times (each is a sweep node; the plans' inputs are
    exact there, not interpolated)."""
    data = _prepare(ocp, nominal, method, max_step, t0=T0)
    at = _at_common_nodes(data, nominal)
    err_c, err_u = [], []
    for e, ref in zip(TRACK_EPS, resolved, strict=True):
        cp = extremal.corrected_plan(data, e * TRACK_DIRECTION)
        err_c.append(float(np.max(np.abs(cp.u[at] - ref.u))))
        err_u.append(float(np.max(np.abs(nominal.u - ref.u))))
    return err_c, err_u


@pytest.mark.parametrize(("method", "max_step"), [("rk4", 0.002), ("magnus", 0.01)])
def test_corrected_is_second_order_on_the_lemniscate(tracking, method, max_step) -> None:
    """Tracking the lemniscate (the reference term in the costates' slope ``-H_x``): the
    corrected plan's error against re-solves of the TPBVP is second order in |dx0|, the
    nominal's first. Measured slopes 2.008 and 1.001 (both methods); without the reference term
    in the slope the corrected slope is 1.63 (error 1.2e-5 instead of 2.0e-6 at 1e-3)."""
    ocp, nominal, resolved = tracking
    err_c, err_u = tracking_errors(ocp, nominal, resolved, method, max_step)
    slope_c = np.polyfit(np.log(TRACK_EPS), np.log(err_c), 1)[0]
    slope_u = np.polyfit(np.log(TRACK_EPS), np.log(err_u), 1)[0]
    assert slope_c == pytest.approx(2.0, abs=0.1), err_c
    assert slope_u == pytest.approx(1.0, abs=0.1), err_u
    assert err_c[0] < 1e-4 * err_u[0]


# ----------------------------------------------------------------- wheel-torque rows
TORQUE_LIMIT = 0.3
"""N m per wheel: half the rover's motors, so that the limit is active from ``X0``."""
X0 = np.array([-1.0, 0.6, 0.4, 0.0, 0.0])


@pytest.fixture(scope="module")
def torque_limited() -> tuple[OCP, NMPCSolver, Plan]:
    """The pose problem with the wheel-torque rows, by NMPC on 60 intervals of 0.05 s (fine
    enough that the continuous correction and the held-input NLP agree to first order); the
    left wheel is at its limit on the first three intervals."""
    g_rows, g_rhs = differential_drive_rows(WHEEL_R, HALF_TRACK, TORQUE_LIMIT)
    ocp = _pose_ocp(G=g_rows, g=g_rhs)
    solver = NMPCSolver(ocp, NMPCSettings(tol=1e-12, n_intervals=60, rk4_substeps=1))
    plan = solver.solve(X0)
    assert plan.success, plan.message
    return ocp, solver, plan


def _interval_means(corr: extremal.Correction, t: np.ndarray) -> np.ndarray:
    """The corrected input averaged over each plan interval (5 midpoint samples) ``(N, nu)``."""
    fr = (0.1, 0.3, 0.5, 0.7, 0.9)
    return np.array(
        [
            np.mean([corr.u_at(a + f * (b - a)) for f in fr], axis=0)
            for a, b in zip(t[:-1], t[1:], strict=True)
        ]
    )


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_active_set_correction_holds_the_torque_rows(torque_limited, sign) -> None:
    """Against the NMPC re-solved at ``x0 + dx0`` (interval by interval): the active-set
    correction, which keeps the active wheel-torque row as an equality, is at least 5x closer
    than the unconstrained correction (measured 14x and 7.7x), and never asks for more torque
    than the limit; the unconstrained one exceeds it for ``sign = -1`` (by 3.7e-4 N m)."""
    ocp, solver, plan = torque_limited
    g_rows, g_rhs = extremal.input_rows(ocp)
    torques = plan.u[:-1] @ g_rows.T
    active = np.abs(torques - g_rhs).min(axis=1) < 1e-6
    assert active[:3].all() and active.sum() == 3, torques[:5]
    ham = extremal.Hamiltonian(ocp)
    dx0 = sign * 1e-3 * np.array([0.6, -0.5, 0.4, 0.3, -0.4])
    truth = solver.solve(X0 + dx0, plan).u[:-1]
    errs, excess = {}, {}
    for variant in ("active_set", "unconstrained"):
        data = extremal.prepare(
            plan, ham, extremal.SweepSettings(variant=variant, max_step=0.01, method="magnus")
        )
        assert data.active_rows.any() == (variant == "active_set")
        corr = extremal.correct(data, dx0, ocp.horizon)
        errs[variant] = float(np.abs(_interval_means(corr, plan.t) - truth).max())
        u_fine = np.array([corr.u_at(tau) for tau in np.linspace(0.0, 3.0, 601)])
        excess[variant] = float((u_fine @ g_rows.T - g_rhs).max())
    nominal_err = float(np.abs(plan.u[:-1] - truth).max())
    assert errs["active_set"] < errs["unconstrained"] / 5, (errs, nominal_err)
    assert errs["active_set"] < nominal_err / 5, (errs, nominal_err)
    assert excess["active_set"] <= 1e-9, excess
    if sign < 0:
        assert excess["unconstrained"] > 1e-4, excess


def test_hold_rows_shortens_the_step_to_the_first_row() -> None:
    """Two rows ``u_1 <= 1`` and ``u_1 + u_2 <= 1.5``; from ``u* = (0, 0)`` to ``(2, 2)`` the
    first row crossed is the second, at ``s = 0.375``; a step inside both is kept as it is."""
    rows, rhs = np.array([[1.0, 0.0], [1.0, 1.0]]), np.array([1.0, 1.5])
    u_nom = np.array([[0.0, 0.0], [0.0, 0.0], [0.5, 0.5]])
    u = np.array([[2.0, 2.0], [0.2, -0.3], [0.5, 0.5]])
    got = extremal.hold_rows(u_nom, u, rows, rhs)
    np.testing.assert_allclose(got, [[0.75, 0.75], [0.2, -0.3], [0.5, 0.5]], rtol=0, atol=1e-15)
    for i in range(3):  # one row alone gives the same bits as inside the stack
        assert np.array_equal(
            extremal.hold_rows(u_nom[i : i + 1], u[i : i + 1], rows, rhs)[0], got[i]
        )


def test_corrected_input_with_rows_is_correction_u_at(torque_limited) -> None:
    """The controller's schedule (per call and vectorised) applies exactly ``u_at``, rows held."""
    from rhc.controller import CorrectedInput

    ocp, _, plan = torque_limited
    data = extremal.prepare(
        plan,
        extremal.Hamiltonian(ocp),
        extremal.SweepSettings(variant="active_set", max_step=0.01, method="magnus"),
    )
    corr = extremal.correct(data, -0.2 * np.array([0.6, -0.5, 0.4, 0.3, -0.4]), 0.3)
    sched = CorrectedInput(corr)
    taus = np.linspace(0.0, 0.3, 151)
    want = np.array([corr.u_at(tau) for tau in taus])
    assert np.array_equal(np.array([sched(tau) for tau in taus]), want)
    assert np.array_equal(sched.sample(taus), want)
    g_rows, g_rhs = extremal.input_rows(ocp)
    assert (want @ g_rows.T - g_rhs).max() <= 1e-12


def test_scenario_sweep_method_is_checked_at_its_field() -> None:
    """A scenario with an unknown sweep method is refused with one line naming the field; the
    unicycle scenarios use the Magnus sweep with the active-set correction."""
    from harness.scenario import ScenarioError, load_scenario

    with pytest.raises(ScenarioError) as err:
        load_scenario("rover_unicycle_pose_v1", {"controller.sweep_method": "euler"})
    message = str(err.value)
    assert "\n" not in message
    assert "controller.sweep_method: found 'euler'; expected one of 'rk4', 'magnus'" in message
    for name in ("rover_unicycle_pose_v1", "rover_unicycle_lemniscate_v1"):
        settings = load_scenario(name).controller.settings("corrected").sweep_settings()
        assert (settings.method, settings.variant, settings.max_step) == (
            "magnus",
            "active_set",
            0.01,
        )
