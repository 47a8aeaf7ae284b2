"""Indirect TPBVP solvers on the Van der Pol example (SPEC section 2.3) and an LQ oracle."""

from __future__ import annotations

from dataclasses import replace

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import simpson

from rhc.models import double_integrator_2d
from rhc.ocp import OCP
from rhc.plan import Plan, SolveStatus
from rhc.solvers.lq_exact import FiniteHorizonLQ
from rhc.solvers.tpbvp import (
    CollocationSettings,
    CollocationTPBVPSolver,
    ShootingSettings,
    ShootingTPBVPSolver,
    van_der_pol_problem,
)
from rhc.solvers.transcription import DirectTranscriptionSolver, TranscriptionSettings

X0 = np.array([1.0, 0.0])
OCP_VDP = van_der_pol_problem()


@pytest.fixture(scope="module")
def shooting() -> Plan:
    return ShootingTPBVPSolver(OCP_VDP).solve(X0)


@pytest.fixture(scope="module")
def collocation() -> Plan:
    return CollocationTPBVPSolver(OCP_VDP).solve(X0)


def direct_hermite_simpson(n_intervals: int = 100) -> dict[str, object]:
    """An independent direct method: Hermite-Simpson collocation in CasADi Opti + IPOPT.

    Inputs are continuous piecewise quadratic (values at nodes and midpoints), the cost
    uses Simpson's rule, so the discretisation error is O(h^4).
    """
    f = OCP_VDP.model.f
    h = OCP_VDP.horizon / n_intervals
    opti = ca.Opti()
    x = opti.variable(2, n_intervals + 1)
    u = opti.variable(1, n_intervals + 1)
    um = opti.variable(1, n_intervals)

    def stage(xx, uu):
        return 0.5 * ca.sumsqr(xx) + 0.5 * ca.sumsqr(uu)

    cost = 0
    for k in range(n_intervals):
        xk, xk1 = x[:, k], x[:, k + 1]
        fk, fk1 = f(xk, u[:, k]), f(xk1, u[:, k + 1])
        xm = 0.5 * (xk + xk1) + h / 8 * (fk - fk1)
        opti.subject_to(xk1 == xk + h / 6 * (fk + 4 * f(xm, um[:, k]) + fk1))
        cost += h / 6 * (stage(xk, u[:, k]) + 4 * stage(xm, um[:, k]) + stage(xk1, u[:, k + 1]))
    opti.subject_to(x[:, 0] == X0)
    psi_con = OCP_VDP.terminal_constraint(x[:, -1]) == 0
    opti.subject_to(psi_con)
    opti.minimize(cost)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": 1e-12})
    sol = opti.solve()
    return {
        "cost": float(sol.value(cost)),
        # Opti's Lagrangian is J + mu' g, the same sign as PMP's terminal Phi + nu' psi.
        "nu": float(sol.value(opti.dual(psi_con))),
        "u0": float(np.ravel(sol.value(u))[0]),
        "xT": np.ravel(sol.value(x)[:, -1]),
    }


@pytest.fixture(scope="module")
def direct() -> dict[str, object]:
    return direct_hermite_simpson()


def test_both_indirect_methods_converge(shooting: Plan, collocation: Plan) -> None:
    assert shooting.status is SolveStatus.OPTIMAL, shooting.message
    assert collocation.status is SolveStatus.OPTIMAL, collocation.message


def test_shooting_and_collocation_agree(shooting: Plan, collocation: Plan) -> None:
    # Shooting integrates to rtol 1e-10; solve_bvp's tolerance is 1e-8 on the relative
    # collocation residual. Observed gaps are ~1e-11; 1e-7 leaves a wide margin while a
    # wrong costate sign or a missing factor 2 would move these values at 1e-1.
    assert shooting.cost == pytest.approx(collocation.cost, rel=1e-7)
    np.testing.assert_allclose(shooting.multipliers["nu"], collocation.multipliers["nu"], atol=1e-7)
    np.testing.assert_allclose(shooting.u[0], collocation.u[0], atol=1e-7)
    np.testing.assert_allclose(shooting.x[-1], collocation.x[-1], atol=1e-7)
    # Whole trajectories on the common grid.
    np.testing.assert_allclose(shooting.x, collocation.x, atol=1e-6)
    np.testing.assert_allclose(shooting.lam, collocation.lam, atol=1e-6)


def test_direct_method_agrees(shooting: Plan, direct: dict[str, object]) -> None:
    # Hermite-Simpson with h = 0.05 s: states and cost converge as O(h^4) (~6e-6), the
    # controls only as O(h^2) (~2.5e-3; observed 4e-4 at t = 0), the multiplier in between.
    assert direct["cost"] == pytest.approx(shooting.cost, rel=1e-5)
    assert direct["nu"] == pytest.approx(float(shooting.multipliers["nu"][0]), abs=1e-4)
    assert direct["u0"] == pytest.approx(float(shooting.u[0, 0]), abs=1.5e-3)
    np.testing.assert_allclose(direct["xT"], shooting.x[-1], atol=1e-5)


def test_project_direct_transcription_agrees(collocation: Plan) -> None:
    plan = DirectTranscriptionSolver(
        OCP_VDP, TranscriptionSettings(n_intervals=200, method="collocation")
    ).solve(X0)
    assert plan.status is SolveStatus.OPTIMAL, plan.message
    # Piecewise-constant inputs on h = 0.025 s: the gaps shrink as O(h^2) (halving h
    # quarters them; observed at N = 200: cost 4.5e-5 rel., nu 1.6e-5, x(5) 4e-6,
    # lam(0) 1e-4, first input 1e-4). Tolerances are about 4x those.
    assert plan.cost == pytest.approx(collocation.cost, rel=2e-4)
    np.testing.assert_allclose(plan.multipliers["nu"], collocation.multipliers["nu"], atol=1e-4)
    np.testing.assert_allclose(plan.x[-1], collocation.x[-1], atol=2e-5)
    np.testing.assert_allclose(plan.lam[0], collocation.lam[0], atol=5e-4)
    # The held first input against the indirect input averaged over the first interval.
    h = OCP_VDP.horizon / 200
    tt = np.linspace(0.0, h, 51)
    u_avg = simpson([collocation.u_at(t)[0] for t in tt], x=tt) / h
    assert plan.u[0, 0] == pytest.approx(u_avg, abs=5e-4)


@pytest.mark.parametrize("which", ["shooting", "collocation"])
def test_optimality_conditions_hold(which: str, request: pytest.FixtureRequest) -> None:
    plan: Plan = request.getfixturevalue(which)
    x_t = plan.x[-1]
    nu = float(plan.multipliers["nu"][0])
    # Terminal constraint x2 - x1 - 1 = 0: boundary conditions are solved to ~1e-10.
    assert abs(x_t[1] - x_t[0] - 1.0) < 1e-9
    # Transversality lam(5) = nu [-1, 1] (P = 0).
    np.testing.assert_allclose(plan.lam[-1], nu * np.array([-1.0, 1.0]), atol=1e-8)
    # u = -lam2 along the plan (R = 1/2, f_u = [0, 1]).
    np.testing.assert_allclose(plan.u[:, 0], -plan.lam[:, 1], atol=1e-12)
    np.testing.assert_allclose(plan.x[0], X0, atol=1e-12)
    # The reported cost is the integral of the plan: Simpson on 201 points, error O(h^4).
    stage = 0.5 * np.sum(plan.x**2, axis=1) + 0.5 * plan.u[:, 0] ** 2
    assert plan.cost == pytest.approx(simpson(stage, x=plan.t), rel=1e-6)


def test_single_shooting_from_a_warm_start(collocation: Plan, shooting: Plan) -> None:
    warm = replace(
        collocation,
        lam=collocation.lam + 0.2,
        multipliers={"nu": collocation.multipliers["nu"] + 0.2},
    )
    single = ShootingTPBVPSolver(OCP_VDP, ShootingSettings(n_segments=1)).solve(X0, warm)
    assert single.status is SolveStatus.OPTIMAL, single.message
    # Single vs multiple shooting: same integrator tolerance; 1e-8 relative.
    assert single.cost == pytest.approx(shooting.cost, rel=1e-8)
    np.testing.assert_allclose(single.lam[0], shooting.lam[0], atol=1e-7)


def test_collocation_warm_start_converges_to_the_same(collocation: Plan) -> None:
    again = CollocationTPBVPSolver(OCP_VDP).solve(X0, warm_start=collocation)
    assert again.status is SolveStatus.OPTIMAL
    assert again.cost == pytest.approx(collocation.cost, rel=1e-8)


def test_lq_problem_matches_the_riccati_oracle() -> None:
    # Unconstrained linear problem with a terminal weight and no terminal constraint:
    # J* = x0' S(0) x0 from the Riccati differential equation.
    model = double_integrator_2d()
    ocp = OCP(
        model=model,
        horizon=3.0,
        Q=np.diag([1.0, 0.5, 2.0, 0.1]),
        R=np.diag([0.7, 1.3]),
        P=np.diag([3.0, 1.0, 0.5, 2.0]),
    )
    x0 = np.array([1.0, -0.5, 0.3, 0.8])
    oracle = FiniteHorizonLQ(ocp).solve(x0)
    for solver in (ShootingTPBVPSolver(ocp), CollocationTPBVPSolver(ocp)):
        plan = solver.solve(x0)
        assert plan.status is SolveStatus.OPTIMAL, plan.message
        # Oracle integrates to rtol 1e-11; collocation tolerance 1e-8.
        assert plan.cost == pytest.approx(oracle.cost, rel=1e-7)
        np.testing.assert_allclose(plan.u[0], oracle.u[0], atol=1e-6)
        assert plan.multipliers["nu"].shape == (0,)


def test_failing_cases_return_a_status_with_a_reason() -> None:
    absurd = Plan(
        t=np.array([0.0, 5.0]),
        x=np.full((2, 2), 50.0),
        u=np.zeros((2, 1)),
        lam=np.full((2, 2), 1e4),
        cost=0.0,
        status=SolveStatus.OPTIMAL,
        message="",
        solve_time=0.0,
        solver="guess",
        multipliers={"nu": np.array([1e4])},
    )
    shoot = ShootingTPBVPSolver(OCP_VDP, ShootingSettings(n_segments=1, max_fev=3))
    plan = shoot.solve(X0, absurd)
    assert plan.status in (SolveStatus.MAX_ITER, SolveStatus.FAILED)
    assert not plan.success and plan.message
    assert "diverged" in plan.message or "evaluations" in plan.message
    colloc = CollocationTPBVPSolver(OCP_VDP, CollocationSettings(n_nodes=5, max_nodes=20))
    plan = colloc.solve(X0, absurd)
    assert plan.status is SolveStatus.MAX_ITER
    assert "maximum number of mesh nodes" in plan.message


def test_constructor_rejects_what_the_method_cannot_handle() -> None:
    boxed = replace(OCP_VDP, u_lb=np.array([-1.0]), u_ub=np.array([1.0]))
    for cls in (ShootingTPBVPSolver, CollocationTPBVPSolver):
        with pytest.raises(ValueError, match="unconstrained inputs only"):
            cls(boxed)
        with pytest.raises(ValueError, match="terminal inequality"):
            cls(replace(OCP_VDP, terminal_alpha=1.0))
    with pytest.raises(ValueError, match=r"n_segments: found 0; expected an int in \[1, 100001\]"):
        ShootingSettings(n_segments=0)
    with pytest.raises(
        ValueError, match="root_method: found 'newton'; expected one of 'hybr', 'lm'"
    ):
        ShootingSettings(root_method="newton")
    with pytest.raises(ValueError, match="tol: found 0.0; expected a finite number > 0"):
        CollocationSettings(tol=0.0)
    with pytest.raises(TypeError, match="settings must be ShootingSettings"):
        ShootingTPBVPSolver(OCP_VDP, CollocationSettings())
