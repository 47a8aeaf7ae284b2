"""``bspline_flat_torque``: the thesis's flat B-splines with the rover's wheel torque limits.

Truths: the B-spline QP (``bspline_flat``, a second solver) where no limit is active; the
rover plant's own input path (the flat map with the plant's nominal ``M``, ``J``, ``La`` and
``MujocoRoverPlant``'s motor commands) on the spline evaluated by scipy's ``BSpline`` with the
heading integrated by ``solve_ivp`` (DOP853, rtol 1e-12) instead of the NLP's RK4 chain; the
applied torques a lag-free rover logs.
"""

from __future__ import annotations

import importlib.util
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.interpolate import BSpline

from harness.experiment import build_plant_for, build_setup, run_scenario
from harness.scenario import ScenarioError, apply_overrides, load_scenario, parse_scenario
from rhc.flat import flat_input_to_wrench_scalar
from rhc.models import dynamic_unicycle
from rhc.ocp import OCP
from rhc.plan import SolveStatus
from rhc.solvers import make_solver
from rhc.solvers.bspline_flat_torque import BSplineFlatTorqueSettings, BSplineFlatTorqueSolver

SCENARIO = "rover_ch4_delay_torque_v1"
LIMIT = 0.15  # N m, the scenario's motors
X0S = (
    np.array([1.5, 0.5, 1.25, -1.0]),  # the scenario's start: the limit is active early on
    np.array([-2.0, 0.0, 1.0, 0.8]),
    np.array([0.5, -1.2, -1.5, 0.3]),
)
HEADING_TOL = 1e-6
"""N m: the NLP's RK4 heading (2 steps per node spacing) is within 6e-7 rad of solve_ivp's
on these plans (measured), which moves a wheel torque by well under 1e-6 N m."""


@pytest.fixture(scope="module")
def setup():
    return build_setup(load_scenario(SCENARIO))


@pytest.fixture(scope="module")
def plant(setup):
    return build_plant_for(setup.scenario, setup.model)


def _plant_torques(plant, x: np.ndarray, u: np.ndarray, th: np.ndarray) -> np.ndarray:
    """Wheel torques ``(K, 2)`` of the plant's own input path at states ``x (K, 4)``,
    inputs ``u (K, 2)``, headings ``th (K,)`` (what ``MujocoRoverPlant.advance`` commands)."""
    flat, gear = plant.flat, plant.params.gear
    out = []
    for (_, vx, _, vy), (u1, u2), h in zip(x, u, th, strict=True):
        v = np.cos(h) * vx + np.sin(h) * vy
        w = (-np.sin(h) * vx + np.cos(h) * vy) / flat.la
        force, torque = flat_input_to_wrench_scalar(
            u1, u2, h, v, w, flat.mass, flat.inertia, flat.la
        )
        out.append([gear * c for c in plant._motor_commands(force, torque)])
    return np.array(out)


def _independent(solver, plan, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``x (n, 4)``, ``u (n, 2)``, heading ``(n,)`` at ``times`` from the plan's control points
    by scipy's BSpline (clamped uniform knots built here) and solve_ivp for the heading."""
    horizon, n = solver.ocp.horizon, solver.n_intervals
    knots = np.concatenate([[0.0] * 3, np.linspace(0.0, horizon, n + 1), [horizon] * 3])
    coef = np.asarray(plan.multipliers["spline_coefficients"]).reshape(2, -1)
    spl = [BSpline(knots, coef[j], 3) for j in range(2)]
    la = solver.drive.flat.la

    def rate(t: float, th: np.ndarray) -> list[float]:
        return [(-np.sin(th[0]) * spl[0](t, 1) + np.cos(th[0]) * spl[1](t, 1)) / la]

    sol = solve_ivp(
        rate,
        (0.0, horizon),
        [plan.multipliers["heading0"]],
        t_eval=times,
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
    )
    x = np.column_stack([spl[0](times), spl[0](times, 1), spl[1](times), spl[1](times, 1)])
    u = np.column_stack([spl[0](times, 2), spl[1](times, 2)])
    return x, u, sol.y[0]


def test_with_the_limits_inactive_it_is_the_qp_optimum(setup) -> None:
    """A limit no plan reaches (100 N m): the same optimum as the B-spline QP, with and
    without an input box (then the QP is DAQP's, the box active)."""
    drive = replace(setup.ocp.flat_drive, torque_limit=100.0)
    for box in (None, 0.4):
        bounds = {} if box is None else {"u_lb": np.full(2, -box), "u_ub": np.full(2, box)}
        ocp = replace(setup.ocp, flat_drive=drive, **bounds)
        nlp = BSplineFlatTorqueSolver(ocp)
        qp = make_solver("bspline_flat", replace(ocp, flat_drive=None))
        for x0 in X0S:
            a, b = nlp.solve(x0), qp.solve(x0)
            assert a.success and b.success, (a.message, b.message)
            # nothing active: the KKT point is the QP's to round-off (measured 1e-14 in the
            # points, 4e-13 in u); an active box: IPOPT's barrier at tol 1e-8 leaves the cost
            # 3e-9, the points 1e-7 and u 1.6e-6 off the DAQP vertex (measured)
            rel, atol, atol_u = (1e-12, 1e-10, 1e-10) if box is None else (1e-8, 1e-6, 1e-5)
            assert a.cost == pytest.approx(b.cost, rel=rel)
            np.testing.assert_allclose(
                a.multipliers["spline_coefficients"],
                b.multipliers["spline_coefficients"],
                atol=atol,
            )
            np.testing.assert_allclose(a.u, b.u, atol=atol_u)


def test_every_plan_holds_the_limits_at_the_nodes_by_the_plant_map(setup, plant) -> None:
    """The plant's own torques on the spline (scipy) with the exactly integrated heading are
    within the limit at every node, and the limit is reached (the test is not vacuous)."""
    solver = setup.solver
    for x0 in X0S:
        plan = solver.solve(x0)
        assert plan.success, plan.message
        x, u, th = _independent(solver, plan, plan.t)
        tau = np.abs(_plant_torques(plant, x, u, th))
        assert tau.max() <= LIMIT + HEADING_TOL
        assert tau.max() >= LIMIT - HEADING_TOL
        # the NLP's heading is the zero dynamics' (RK4 against solve_ivp)
        np.testing.assert_allclose(plan.multipliers["heading"], th, atol=1e-6)


def test_the_nlp_torques_are_the_plant_map_on_the_same_state(setup, plant) -> None:
    """On the plan's own nodes, states, inputs and headings the plant's input path gives the
    NLP's wheel torques to round-off."""
    plan = setup.solver.solve(X0S[0])
    own = plan.multipliers["wheel_rows"][:, [0, 2]]  # tau_r, tau_l rows of the drive
    tau = _plant_torques(plant, plan.x, plan.u, plan.multipliers["heading"])
    np.testing.assert_allclose(own, tau, rtol=0, atol=1e-13)


def test_between_the_nodes_the_excess_is_small(setup, plant) -> None:
    """Between the nodes nothing is imposed: on 16 points per node spacing the plant's
    torques exceed the limit by under 2 % of it (measured: 1.6 % from the second start,
    none from the other two)."""
    solver = setup.solver
    for x0 in X0S:
        plan = solver.solve(x0)
        fine = np.linspace(0.0, solver.ocp.horizon, 16 * (plan.t.size - 1) + 1)
        x, u, th = _independent(solver, plan, fine)
        excess = np.abs(_plant_torques(plant, x, u, th)).max() - LIMIT
        assert excess < 0.02 * LIMIT


def test_wheel_speed_rows_hold_at_the_nodes(setup, plant) -> None:
    """With ``speed_limit`` the wheel speeds ``(v +- b w) / r`` of the spline (scipy, exact
    heading) stay within it at the nodes, and it is reached. From rest: a start already
    faster than the limit is infeasible (IPOPT says so)."""
    limit = 10.0  # rad/s: the unlimited plan from this start peaks at 15 rad/s
    drive = replace(setup.ocp.flat_drive, torque_limit=100.0, speed_limit=limit)
    solver = BSplineFlatTorqueSolver(replace(setup.ocp, flat_drive=drive))
    plan = solver.solve(np.array([-2.0, 0.0, 1.0, 0.0]))
    assert plan.success, plan.message
    x, _, th = _independent(solver, plan, plan.t)
    v = np.cos(th) * x[:, 1] + np.sin(th) * x[:, 3]
    w = (-np.sin(th) * x[:, 1] + np.cos(th) * x[:, 3]) / drive.flat.la
    r, b = plant.constants.wheel_radius, plant.constants.half_track
    speeds = np.abs(np.column_stack([v + b * w, v - b * w]) / r)
    assert limit - 1e-5 <= speeds.max() <= limit + 1e-5
    too_fast = solver.solve(X0S[0])  # 18.6 rad/s at t = 0
    assert too_fast.status is SolveStatus.INFEASIBLE and "Infeasible" in too_fast.message


def test_the_warm_start_is_the_shifted_previous_plan(setup) -> None:
    """A solve warm-started from the previous plan starts from its heading at the shift
    (one period) and reaches the optimum a fresh start with that heading reaches."""
    solver = setup.solver
    first = solver.solve(X0S[0])
    shift = solver.warm_start_shift
    j = int(round(shift / (first.t[1] - first.t[0])))
    x1 = first.x[j]
    assert solver.initial_heading(x1, first) == pytest.approx(
        first.multipliers["heading"][j], abs=1e-15
    )
    warm = solver.solve(x1, first)
    qp_plan = make_solver("bspline_flat", replace(setup.ocp, flat_drive=None)).solve(x1)
    cold = solver.solve(x1, replace(qp_plan, multipliers={"heading": first.multipliers["heading"]}))
    assert warm.success and cold.success
    assert warm.multipliers["heading0"] == cold.multipliers["heading0"]
    assert warm.cost == pytest.approx(cold.cost, rel=1e-8)
    # without a plan of its own the heading is along the velocity
    assert solver.initial_heading(X0S[0], None) == pytest.approx(np.arctan2(-1.0, 0.5))


def test_solvers_refuse_what_they_cannot_honour(setup) -> None:
    with pytest.raises(ValueError, match="cannot honour wheel limits through the flat map"):
        make_solver("bspline_flat", setup.ocp)
    with pytest.raises(ValueError, match="needs OCP.flat_drive"):
        BSplineFlatTorqueSolver(replace(setup.ocp, flat_drive=None))
    with pytest.raises(ValueError, match="nx = 4, nu = 2"):
        model = dynamic_unicycle()
        OCP(model, 1.0, np.eye(5), np.eye(2), np.eye(5), flat_drive=setup.ocp.flat_drive)
    with pytest.raises(ValueError, match="torque_limit must be a finite number > 0"):
        replace(setup.ocp.flat_drive, torque_limit=-1.0)
    with pytest.raises(ValueError, match="heading_substeps"):
        BSplineFlatTorqueSettings(n_intervals=500, samples_per_interval=20, heading_substeps=20)


@pytest.mark.parametrize(
    ("name", "edit", "message"),
    [
        (SCENARIO, ("radius", 0.06), "ocp.wheels.radius: given for model 'double_integrator_2d'"),
        ("rover_unicycle_pose_v1", ("radius", None), "ocp.wheels.radius: missing; expected"),
        ("thesis_ch4_delay_v1", ("torque_limit", 0.2), "ocp.wheels: on model 'double_integr"),
    ],
)
def test_wheel_geometry_is_the_plants_on_the_double_integrator(name, edit, message) -> None:
    """The double integrator's wheel limits take the rover plant's geometry (refused with
    another plant or a geometry of their own); the unicycle's rows need theirs."""
    data = load_scenario(name).resolved()
    key, value = edit
    wheels = data["ocp"].setdefault("wheels", {})
    if value is None:
        del wheels[key]
    else:
        wheels[key] = value
    with pytest.raises(ScenarioError) as err:
        build_setup(parse_scenario(data, source="x.toml"))
    text = str(err.value)
    assert "\n" not in text and message in text and text.startswith("x.toml"), text


def test_the_drive_is_the_plants_own(setup, plant) -> None:
    """M, J, La, wheel radius and half track of the OCP are the compiled rover's."""
    drive, c = setup.ocp.flat_drive, plant.constants
    assert drive.flat == plant.flat
    assert (drive.flat.mass, drive.flat.inertia) == (c.m_eff, c.j_eff)
    assert (drive.wheel_radius, drive.half_track, drive.torque_limit) == (
        c.wheel_radius,
        c.half_track,
        LIMIT,
    )


def _torque_script():
    path = Path(__file__).resolve().parent.parent / "examples" / "torque_limits.py"
    spec = importlib.util.spec_from_file_location("torque_limits", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_commanded_torques_rebuilt_from_a_log_are_the_plants() -> None:
    """On a lag-free rover the applied torque is the commanded one clipped: the commanded
    torques rebuilt from the log (examples/torque_limits.py) match the logged applied ones
    to round-off where below the limit, and the limit where above it."""
    data = apply_overrides(
        load_scenario("rover_ideal_v1").resolved(),
        {"plant.torque_limit": LIMIT, "run.duration": 3.0},
    )
    scenario = parse_scenario(data, source="ideal.toml")
    log = run_scenario(scenario, "ideal")
    commanded, limit = _torque_script().commanded_torques(log, scenario)
    applied = log.extra["wheel_torque"]
    below = np.abs(commanded) < limit
    assert below.any() and (~below).any()  # both cases occur
    np.testing.assert_allclose(applied[below], commanded[below], rtol=0, atol=1e-12)
    np.testing.assert_allclose(applied[~below], np.sign(commanded[~below]) * limit, atol=1e-12)
