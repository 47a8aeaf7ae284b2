"""Controller modes: timing semantics, correction exactness in closed loop, fallbacks.

The plant here is a small exact simulator of the double integrator with an optional additive
disturbance (zero-order hold of the schedule on a physics step ``dt``, RK4, which is exact
for this model with a constant disturbance), so the tests depend only on ``rhc/``.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import scipy.linalg as sla

from rhc.controller import (
    INFO_KEYS,
    MODES,
    ControllerSettings,
    make_controller,
)
from rhc.models import double_integrator_2d
from rhc.ocp import OCP
from rhc.plan import Plan, SolveStatus, failed_plan
from rhc.solvers.lq_exact import FiniteHorizonLQ, LQExactSettings

H = 0.5  # execution period (thesis 4.5)
DT = 0.05  # plant step; h / dt = 10
N_STEPS = round(H / DT)
X0 = np.array([6.0, 2.0, 5.0, -4.0])  # thesis 4.5


@pytest.fixture(scope="module")
def lq_solver() -> FiniteHorizonLQ:
    model = double_integrator_2d()
    a, b = model.linearize_origin()
    p = sla.solve_continuous_are(a, b, np.eye(4), np.eye(2))
    ocp = OCP(model, 5.0, np.eye(4), np.eye(2), p)
    return FiniteHorizonLQ(ocp, LQExactSettings(n_grid=251))


def _simulate(controller, x0, periods, g=None):
    """Closed loop on the exact double integrator; returns per-period states, decisions and
    the inputs held on each physics step ``(periods, N_STEPS, 2)``."""
    model = double_integrator_2d()
    g = np.zeros(4) if g is None else np.asarray(g, dtype=float)

    def rhs(x, u):
        return model.rhs(x, u) + g

    controller.reset()
    x = np.array(x0, dtype=float)
    xs, decisions, inputs = [], [], []
    for k in range(periods):
        t = k * H
        xs.append(x.copy())
        dec = controller.decide(k, t, x)
        decisions.append(dec)
        us = []
        for i in range(N_STEPS):
            u = np.asarray(dec.schedule(i * DT), dtype=float)
            us.append(u)
            k1 = rhs(x, u)
            k2 = rhs(x + 0.5 * DT * k1, u)
            k3 = rhs(x + 0.5 * DT * k2, u)
            k4 = rhs(x + DT * k3, u)
            x = x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        inputs.append(us)
    return np.array(xs), decisions, np.array(inputs)


def _settings(mode, **kw):
    return ControllerSettings(mode=mode, period=H, prediction_steps=N_STEPS, **kw)


def test_settings_validation_names_the_bad_value():
    with pytest.raises(ValueError, match="mode must be one of .* got 'fast'"):
        ControllerSettings(mode="fast", period=0.5)
    with pytest.raises(ValueError, match="period must be > 0 s, got -0.1"):
        ControllerSettings(mode="ideal", period=-0.1)
    with pytest.raises(ValueError, match="delay_source must be one of .* got 'wall'"):
        ControllerSettings(mode="ideal", period=0.5, delay_source="wall")
    with pytest.raises(ValueError, match="correction must be one of .* got 'clip'"):
        ControllerSettings(mode="corrected", period=0.5, correction="clip")
    with pytest.raises(
        ValueError, match=r"prediction_steps: found 0; expected an int in \[1, 100000\]"
    ):
        ControllerSettings(mode="unmodified", period=0.5, prediction_steps=0)
    with pytest.raises(TypeError, match="correction_enabled must be a bool"):
        ControllerSettings(mode="corrected", period=0.5, correction_enabled=1)


def test_period_must_be_shorter_than_horizon(lq_solver):
    with pytest.raises(ValueError, match="period h = 6.0 s is too long .* T = 5.0 s"):
        make_controller(ControllerSettings(mode="ideal", period=6.0), lq_solver)
    with pytest.raises(TypeError, match="solver must implement OCPSolver"):
        make_controller(_settings("ideal"), object())


def test_every_mode_reports_the_same_info_keys(lq_solver):
    for mode in MODES:
        ctrl = make_controller(_settings(mode), lq_solver)
        assert ctrl.mode == mode and ctrl.period == H
        _, decisions, _ = _simulate(ctrl, X0, 2)
        assert all(set(d.info) == set(INFO_KEYS) for d in decisions)


def test_mode_timing_on_the_nominal_plant(lq_solver):
    """No disturbance: predict-ahead modes are the ideal loop delayed by one zero-input period;
    delayed applies the plan of the state one period old."""
    periods = 8
    xi, _, ui = _simulate(make_controller(_settings("ideal"), lq_solver), X0, periods)
    xu, du_, uu = _simulate(make_controller(_settings("unmodified"), lq_solver), X0, periods)
    xc, dc, uc = _simulate(make_controller(_settings("corrected"), lq_solver), X0, periods)
    xd, dd, ud = _simulate(make_controller(_settings("delayed"), lq_solver), X0, periods)

    # First period of every deferred mode: u = 0, recorded as a fallback.
    for u, dec in ((uu, du_), (uc, dc), (ud, dd)):
        assert np.all(u[0] == 0.0)
        assert dec[0].fallback == "first period: u = 0"
        assert all(d.fallback is None for d in dec[1:])

    # unmodified from t_1 on equals ideal started at x(t_1) (prediction is exact here, RK4 on
    # the same zero-order hold: agreement to round-off, 1e-9 allows for the 251-point grid
    # interpolation being evaluated at identical points).
    xi1, _, ui1 = _simulate(make_controller(_settings("ideal"), lq_solver), xu[1], periods - 1)
    np.testing.assert_allclose(uu[1:], ui1, atol=1e-9)
    np.testing.assert_allclose(xu[1:], xi1, atol=1e-9)
    # corrected: dx0 is round-off, so it coincides with unmodified.
    dx0 = np.array([d.info["dx0_norm"] for d in dc[1:]])
    assert np.all(dx0 < 1e-12)
    np.testing.assert_allclose(uc, uu, atol=1e-9)

    # delayed ("start"): the input on [t_k, t_{k+1}) is the plan solved from x_{k-1} at tau=0.
    for k in range(1, periods):
        ref = lq_solver.solve(xd[k - 1])
        np.testing.assert_allclose(ud[k, 0], ref.u_at(0.0), atol=1e-12)
    # ... and it differs visibly from ideal (the delay effect), by more than 0.1 input units.
    assert np.abs(ud[1:, 0] - ui[1:, 0]).max() > 0.1

    # delayed, time-aligned: u*(h + tau; x_{k-1}).
    xa, _, ua = _simulate(
        make_controller(_settings("delayed", delayed_alignment="time_aligned"), lq_solver),
        X0,
        periods,
    )
    for k in range(1, periods):
        ref = lq_solver.solve(xa[k - 1])
        np.testing.assert_allclose(ua[k, 3], ref.u_at(H + 3 * DT), atol=1e-12)


def test_corrected_recovers_ideal_under_constant_disturbance(lq_solver):
    """LQ unconstrained: the correction is exact, so at every t_k >= t_1 the corrected input is
    the plan re-solved from the actual x_k, while unmodified is not."""
    g = np.array([0.0, 0.4, 0.0, -0.3])  # constant unmodelled acceleration, m/s^2
    periods = 8
    xc, dc, uc = _simulate(make_controller(_settings("corrected"), lq_solver), X0, periods, g)
    xu, _, uu = _simulate(make_controller(_settings("unmodified"), lq_solver), X0, periods, g)
    err_c, err_u = [], []
    for k in range(1, periods):
        ref = np.array([lq_solver.solve(xc[k]).u_at(i * DT) for i in range(N_STEPS)])
        err_c.append(np.abs(uc[k] - ref).max())
        ref_u = np.array([lq_solver.solve(xu[k]).u_at(i * DT) for i in range(N_STEPS)])
        err_u.append(np.abs(uu[k] - ref_u).max())
    # Sweep (RK4, 0.02 s) and grid interpolation errors are ~1e-9; 1e-7 leaves margin.
    assert max(err_c) < 1e-7
    # The uncorrected input misses the re-solve by the effect of dx0 ~ g h^2 / 2 ~ 0.05.
    assert min(err_u) > 1e-2
    dx0 = np.array([d.info["dx0_norm"] for d in dc[1:]])
    # dx0 = int g over one period under the same input: |g| h^2 / 2 for the position part
    # plus |g| h for the velocity part, exactly (the nominal prediction is exact).
    expected = np.linalg.norm(
        np.array([0.0, 0.4, 0.0, -0.3]) * H + np.array([0.4, 0, -0.3, 0]) * H**2 / 2
    )
    np.testing.assert_allclose(dx0, expected, rtol=1e-9)
    assert all(d.info["du_max"] > 0 and d.info["correction_time"] > 0 for d in dc[1:])


def test_correction_switched_off_is_exactly_unmodified(lq_solver):
    g = np.array([0.1, 0.3, -0.2, 0.2])
    _, _, uu = _simulate(make_controller(_settings("unmodified"), lq_solver), X0, 6, g)
    ctrl = make_controller(_settings("corrected", correction_enabled=False), lq_solver)
    _, dc, uc = _simulate(ctrl, X0, 6, g)
    assert np.array_equal(uc, uu)  # bitwise: the same nominal schedule is applied
    assert all(d.info["du_max"] > 0 for d in dc[1:])  # the correction was computed, not applied


def test_a_non_finite_correction_applies_the_nominal_plan_with_a_reason(monkeypatch, lq_solver):
    """A correction that overflowed (non-finite du) is not applied: unmodified's input, a reason."""
    from rhc import extremal

    g = np.array([0.1, 0.3, -0.2, 0.2])
    _, _, uu = _simulate(make_controller(_settings("unmodified"), lq_solver), X0, 4, g)
    real = extremal.correct

    def overflowed(data, dx0, period):
        corr = real(data, dx0, period)
        monkeypatch.setattr(type(corr), "du_max", property(lambda self: float("nan")))
        return corr

    monkeypatch.setattr(extremal, "correct", overflowed)
    _, dc, uc = _simulate(make_controller(_settings("corrected"), lq_solver), X0, 4, g)
    assert np.array_equal(uc, uu)  # bitwise the nominal schedule
    assert [d.fallback for d in dc[1:]] == ["correction not finite, nominal input applied"] * 3
    assert np.all(np.isfinite(uc))


class _ScriptedSolver:
    """Wraps a solver; chosen calls sleep (to overrun h) or fail."""

    def __init__(self, inner, slow_calls=(), fail_calls=(), sleep=0.0):
        self.inner, self.ocp, self.name = inner, inner.ocp, "scripted"
        self.slow_calls, self.fail_calls, self.sleep = set(slow_calls), set(fail_calls), sleep
        self.calls = 0

    def solve(self, x0: np.ndarray, warm_start: Plan | None = None) -> Plan:
        i = self.calls
        self.calls += 1
        if i in self.fail_calls:
            return failed_plan(4, 2, self.ocp.horizon, self.name, "scripted failure")
        if i in self.slow_calls:
            time.sleep(self.sleep)
        return self.inner.solve(x0, warm_start)


@pytest.mark.parametrize("mode", ["unmodified", "corrected", "delayed"])
def test_measured_deadline_miss_applies_previous_tail(lq_solver, mode):
    # h is long enough for an ordinary solve plus sweep (tens of ms) and the scripted sleep of
    # 3 h overruns it whatever the machine load.
    h = 0.25
    solver = _ScriptedSolver(lq_solver, slow_calls={2}, sleep=3 * h)
    ctrl = make_controller(
        ControllerSettings(mode=mode, period=h, delay_source="measured", prediction_steps=5),
        solver,
    )
    ctrl.reset()
    x = X0.copy()
    decisions = []
    for k in range(5):
        decisions.append(ctrl.decide(k, k * h, x))  # state held fixed: only timing matters
    missed = [d.deadline_missed for d in decisions]
    assert missed == [False, False, False, True, False]
    assert decisions[3].fallback == "deadline missed"
    # The plan applied in period 2 came from solve call 1; its tail from offset h is applied.
    sched = decisions[2].schedule
    prev = sched.correction.data.plan if mode == "corrected" else sched.plan
    for tau in (0.0, 0.05, 0.2):
        np.testing.assert_allclose(decisions[3].schedule(tau), prev.u_at(h + tau), atol=1e-12)
    # A simulated delay source never misses, whatever the wall time.
    solver_s = _ScriptedSolver(lq_solver, slow_calls={2}, sleep=3 * h)
    ctrl_s = make_controller(ControllerSettings(mode=mode, period=h, prediction_steps=5), solver_s)
    ctrl_s.reset()
    assert not any(ctrl_s.decide(k, k * h, X0).deadline_missed for k in range(5))


def test_failed_solve_falls_back_with_reason(lq_solver):
    solver = _ScriptedSolver(lq_solver, fail_calls={1})
    ctrl = make_controller(_settings("ideal"), solver)
    ctrl.reset()
    d0 = ctrl.decide(0, 0.0, X0)
    d1 = ctrl.decide(1, H, X0)
    assert d1.solve_status == SolveStatus.FAILED.value
    assert d1.fallback.startswith("solve failed: failed: scripted failure")
    np.testing.assert_allclose(d1.schedule(0.1), d0.schedule.plan.u_at(H + 0.1), atol=1e-12)
    # predict-ahead: the failure shows in the period the plan was meant for.
    solver = _ScriptedSolver(lq_solver, fail_calls={1})
    ctrl = make_controller(_settings("corrected"), solver)
    _, decs, _ = _simulate(ctrl, X0, 4)
    assert decs[1].solve_status == "failed" and decs[1].fallback is None
    assert decs[2].fallback.startswith("solve failed")
    assert decs[3].fallback is None


class _Clock:
    """A fake ``time.perf_counter`` that moves only when told (deterministic busy times)."""

    def __init__(self) -> None:
        self.now = 0.0

    def perf_counter(self) -> float:
        return self.now


class _TimedSolver:
    """Wraps a solver; call ``i`` advances the fake clock by ``busy.get(i, 0)`` seconds."""

    def __init__(self, inner, clock: _Clock, busy: dict[int, float]):
        self.inner, self.ocp, self.name = inner, inner.ocp, "timed"
        self.clock, self.busy, self.calls = clock, busy, 0

    def solve(self, x0: np.ndarray, warm_start: Plan | None = None) -> Plan:
        self.clock.now += self.busy.get(self.calls, 0.0)
        self.calls += 1
        return self.inner.solve(x0, warm_start)


def _missed_periods(monkeypatch, lq_solver, mode, solve_busy, sweep_busy=0.0, periods=5):
    """``deadline_missed`` per period of a measured-delay controller whose solve call 2 takes
    ``solve_busy`` s and every correction sweep ``sweep_busy`` s on a fake clock (h = 0.25 s)."""
    import rhc.controller as controller_module
    from rhc import extremal

    clock = _Clock()
    monkeypatch.setattr(controller_module, "time", clock)
    prepare = extremal.prepare

    def timed_prepare(*args, **kwargs):
        clock.now += sweep_busy
        return prepare(*args, **kwargs)

    monkeypatch.setattr(extremal, "prepare", timed_prepare)
    h = 0.25
    solver = _TimedSolver(lq_solver, clock, {2: solve_busy})
    ctrl = make_controller(
        ControllerSettings(mode=mode, period=h, delay_source="measured", prediction_steps=5),
        solver,
    )
    ctrl.reset()
    return [ctrl.decide(k, k * h, X0).deadline_missed for k in range(periods)]


@pytest.mark.parametrize("mode", ["delayed", "unmodified", "corrected"])
@pytest.mark.parametrize(
    ("busy_over_h", "missed"), [(0.99, False), (1.01, True), (1.5, True), (1.99, True)]
)
def test_deadline_is_one_period(monkeypatch, lq_solver, mode, busy_over_h, missed):
    """A solve that takes longer than h, however little (1.01 h) and short of 2 h, misses; one
    of 0.99 h does not. The miss shows in the period the plan was meant for (3)."""
    got = _missed_periods(monkeypatch, lq_solver, mode, busy_over_h * 0.25)
    assert got == [False, False, False, missed, False]


@pytest.mark.parametrize(
    ("solve_over_h", "sweep_over_h", "missed"),
    [(0.6, 0.3, False), (0.6, 0.6, True), (0.0, 1.01, True)],
)
def test_correction_sweep_counts_toward_the_deadline(
    monkeypatch, lq_solver, solve_over_h, sweep_over_h, missed
):
    """``corrected`` must finish solve and sweep within h: 0.6 h + 0.6 h misses though each
    alone fits, and a sweep of 1.01 h misses on its own. unmodified, with no sweep, does not."""
    h = 0.25
    got = _missed_periods(monkeypatch, lq_solver, "corrected", solve_over_h * h, sweep_over_h * h)
    # Every call sweeps: a sweep over h alone misses every period from 1 on; otherwise only
    # period 3 (solve call 2 plus its sweep) can.
    expected = [False] + [sweep_over_h > 1.0] * 4
    expected[3] = missed
    assert got == expected
    plain = _missed_periods(
        monkeypatch, lq_solver, "unmodified", solve_over_h * h, sweep_over_h * h
    )
    assert plain == [False] * 5
