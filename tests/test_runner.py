"""Closed-loop runner: timing contract, exact discrete-time oracle, robustness, persistence."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from scipy.linalg import expm

from harness.plants.base import PlantSegment
from harness.plants.disturbances import make_disturbance
from harness.plants.ode import Params, build
from harness.runner import RunLog, check_timing, logs_equal, run_closed_loop
from rhc.controller import ControlDecision, Controller
from rhc.models import double_integrator_2d

DI = double_integrator_2d()
GAIN = np.array([[1.0, 1.7, 0.0, 0.0], [0.0, 0.0, 1.0, 1.7]])


class FixedGain:
    """Test controller: ``u = -K x(t_k)`` held over the period; optionally fails at step k."""

    mode = "fixed_gain"

    def __init__(self, period: float, fail_at: int | None = None) -> None:
        self.period = period
        self.fail_at = fail_at
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1

    def decide(self, k: int, t: float, x: np.ndarray) -> ControlDecision:
        if k == self.fail_at:
            raise RuntimeError("solver exploded")
        u = -GAIN @ x
        info = {"k": float(k)} if k % 2 == 0 else {"odd": 1.0}
        return ControlDecision(
            schedule=lambda tau: u,
            solve_status="optimal",
            fallback="first period: u = 0" if k == 0 else None,
            deadline_missed=k == 2,
            info=info,
        )


def _plant(disturbance=None, **kw):
    return build(Params(**kw), DI, disturbance)


def test_fixed_gain_controller_satisfies_protocol() -> None:
    assert isinstance(FixedGain(0.1), Controller)


def test_timing_error_is_named() -> None:
    with pytest.raises(
        ValueError, match=r"^h = 0.15 s is not a whole multiple of the plant step dt = 0.1 s$"
    ):
        check_timing(0.15, 0.1)
    assert check_timing(0.5, 0.01) == 50
    assert check_timing(0.3, 0.1) == 3  # 0.3 / 0.1 = 2.9999999999999996 in floats
    with pytest.raises(ValueError, match="h = 0.15 s is not a whole multiple"):
        run_closed_loop(_plant(dt=0.1), FixedGain(0.15), np.zeros(4), 1.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="duration = 1.005 s is not a whole multiple"):
        run_closed_loop(_plant(), FixedGain(0.1), np.zeros(4), 1.005, np.random.default_rng(0))
    with pytest.raises(TypeError, match="numpy.random.Generator"):
        run_closed_loop(_plant(), FixedGain(0.1), np.zeros(4), 1.0, 0)


def test_closed_loop_matches_exact_discretisation() -> None:
    h = 0.2
    x0 = np.array([5.0, -1.0, -6.0, 0.0])
    log = run_closed_loop(_plant(), FixedGain(h), x0, 4.0, np.random.default_rng(0))
    a, b = DI.linearize_origin()
    m = np.zeros((6, 6))
    m[:4, :4], m[:4, 4:] = a, b
    e = expm(m * h)
    phi = e[:4, :4] - e[:4, 4:] @ GAIN  # x_{k+1} = (Ad - Bd K) x_k under zero-order hold
    xs = [x0]
    for _ in range(20):
        xs.append(phi @ xs[-1])
    # RK4 is exact for piecewise-polynomial solutions; 1e-11 covers expm and rounding
    assert np.allclose(log.x_k, xs[:20], rtol=0, atol=1e-11)
    assert np.allclose(log.x[-1], xs[20], rtol=0, atol=1e-11)
    assert log.n_periods == 20 and log.t.shape == (401,) and log.u.shape == (400, 2)
    assert np.allclose(log.u_k, -(GAIN @ np.array(xs[:20]).T).T, rtol=0, atol=1e-11)
    assert np.array_equal(log.u[::20], log.u_k)  # u at each period start is u_k
    assert log.failure is None and log.mode == "fixed_gain"
    assert log.state_names == ("x1", "x2", "x3", "x4")


def test_per_period_columns() -> None:
    log = run_closed_loop(_plant(), FixedGain(0.1), np.ones(4), 0.5, np.random.default_rng(0))
    assert list(log.solve_status) == ["optimal"] * 5
    assert list(log.fallback) == ["first period: u = 0", "", "", "", ""]
    assert list(log.deadline_missed) == [False, False, True, False, False]
    assert np.array_equal(log.info["k"], [0.0, np.nan, 2.0, np.nan, 4.0], equal_nan=True)
    assert np.array_equal(log.info["odd"], [np.nan, 1.0, np.nan, 1.0, np.nan], equal_nan=True)
    assert np.all(np.isnan(log.solve_time))


def test_partial_last_period_and_progress() -> None:
    calls = []
    log = run_closed_loop(
        _plant(),
        FixedGain(0.1),
        np.ones(4),
        1.05,
        np.random.default_rng(0),
        progress=lambda t, d: calls.append((t, d)),
    )
    assert log.n_periods == 11
    assert log.t[-1] == pytest.approx(1.05, abs=1e-12)
    assert len(log.t) == 106
    assert [c[1] for c in calls] == [1.05] * 11
    assert np.all(np.diff([c[0] for c in calls]) > 0) and calls[-1][0] == pytest.approx(1.05)


def test_controller_exception_ends_run_and_keeps_data() -> None:
    log = run_closed_loop(
        _plant(), FixedGain(0.1, fail_at=3), np.ones(4), 2.0, np.random.default_rng(0)
    )
    assert log.failure is not None
    assert log.failure.cause == "controller raised RuntimeError: solver exploded"
    assert log.failure.time == pytest.approx(0.3, abs=1e-12)
    assert log.n_periods == 4  # the failed period is logged with nan input
    assert np.all(np.isnan(log.u_k[3])) and log.solve_status[3] == "none"
    assert log.t[-1] == pytest.approx(0.3, abs=1e-12) and log.x.shape == (31, 4)


def test_plant_failure_ends_run_and_keeps_data() -> None:
    d = make_disturbance("constant", {"value": (0.0, 0.0, 0.0, 50.0)})
    plant = _plant(d, state_limit=20.0)
    log = run_closed_loop(plant, FixedGain(0.1), np.zeros(4), 5.0, np.random.default_rng(0))
    assert log.failed and "state_limit 20" in log.failure.cause
    assert log.t[-1] < log.failure.time <= log.t[-1] + 0.01 + 1e-12
    assert len(log.t) == len(log.x) == len(log.u) + 1 == len(log.extra["g"]) + 1


class _RaisingPlant:
    """A plant whose advance raises on its second call (to test the runner's guard)."""

    dt, nx, nu = 0.1, 1, 1

    def reset(self, x0, rng):
        self.calls, self.t = 0, 0.0

    @property
    def time(self):
        return self.t

    def measure(self):
        return np.zeros(1)

    def advance(self, schedule, n_steps):
        self.calls += 1
        if self.calls == 2:
            raise FloatingPointError("boom")
        t = self.t + np.arange(n_steps + 1) * self.dt
        self.t = float(t[-1])
        return PlantSegment(
            t=t,
            x=np.zeros((n_steps + 1, 1)),
            u=np.zeros((n_steps, 1)),
            extra={"node": np.arange(n_steps + 1.0)},
        )


class _ZeroController:
    mode, period = "zero", 0.2

    def reset(self):
        pass

    def decide(self, k, t, x):
        return ControlDecision(schedule=lambda tau: np.zeros(1))


def test_plant_exception_is_recorded_and_node_channels_concatenate() -> None:
    log = run_closed_loop(
        _RaisingPlant(), _ZeroController(), np.zeros(1), 1.0, np.random.default_rng(0)
    )
    assert log.failure.cause == "plant raised FloatingPointError: boom"
    assert log.t.shape == (3,) and log.extra["node"].shape == (3,)


def test_npz_round_trip_is_exact(tmp_path) -> None:
    d = make_disturbance("uniform_random")
    plant = _plant(d, state_limit=1e3)
    log = run_closed_loop(
        plant, FixedGain(0.1, fail_at=7), np.ones(4), 2.0, np.random.default_rng(3)
    )
    path = tmp_path / "run.npz"
    log.save_npz(path)
    back = RunLog.load_npz(path)
    assert logs_equal(log, back)
    assert back.failure == log.failure and back.wall_time == log.wall_time
    assert np.array_equal(back.extra["g"], log.extra["g"])
    assert set(back.info) == {"k", "odd"}
    assert back.solve_status.dtype.kind == "U"


def test_step_table_csv(tmp_path) -> None:
    log = run_closed_loop(_plant(), FixedGain(0.1), np.ones(4), 0.3, np.random.default_rng(0))
    table = log.to_step_table()
    assert table.columns == (
        "t", "x1", "x2", "x3", "x4", "u1", "u2",
        "solve_time", "solve_status", "fallback", "deadline_missed", "k", "odd",
    )  # fmt: skip
    path = tmp_path / "steps.csv"
    table.to_csv(path)
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == list(table.columns) and len(rows) == 4
    assert float(rows[2][1]) == log.x_k[1, 0]  # repr precision: exact float round trip
    assert rows[1][9] == "first period: u = 0" and rows[3][10] == "True"


def test_same_seed_identical_logs_different_seed_differs() -> None:
    def once(seed: int) -> RunLog:
        plant = _plant(make_disturbance("uniform_random"))
        return run_closed_loop(
            plant, FixedGain(0.1), np.array([5.0, -1, -6, 0]), 3.0, np.random.default_rng(seed)
        )

    a, b, c = once(2024), once(2024), once(2025)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)
    assert np.array_equal(a.extra["g"], b.extra["g"])
    assert logs_equal(a, b, ignore_timing=True)
    assert not np.array_equal(a.extra["g"], c.extra["g"])
    assert not np.array_equal(a.x, c.x)
    # the realisation is a property of the seed, not of the run: |g_i| <= 1 and not all equal
    assert np.max(np.abs(a.extra["g"])) <= 1.0 and np.std(a.extra["g"]) > 0.1


def test_runlog_arrays_are_read_only() -> None:
    log = run_closed_loop(_plant(), FixedGain(0.1), np.ones(4), 0.2, np.random.default_rng(0))
    with pytest.raises(ValueError, match="read-only"):
        log.x[0, 0] = 1.0
    assert math.isfinite(log.wall_time) and log.wall_time >= 0


class _ChannelDroppingPlant(_RaisingPlant):
    """Carries the ``node`` channel in its first segment only."""

    def advance(self, schedule, n_steps):
        self.calls += 1
        t = self.t + np.arange(n_steps + 1) * self.dt
        self.t = float(t[-1])
        extra = {"node": np.arange(n_steps + 1.0)} if self.calls == 1 else {}
        return PlantSegment(
            t=t, x=np.zeros((n_steps + 1, 1)), u=np.zeros((n_steps, 1)), extra=extra
        )


def test_changing_extra_channels_is_recorded_as_plant_failure() -> None:
    log = run_closed_loop(
        _ChannelDroppingPlant(), _ZeroController(), np.zeros(1), 1.0, np.random.default_rng(0)
    )
    assert log.failure is not None and "extra channels changed" in log.failure.cause
    assert log.t.shape == (3,) and log.extra["node"].shape == (3,)  # first period kept


class _Scripted:
    """Test controller: ``u = -K x`` held; periods in ``stale`` report a failed solve."""

    mode = "scripted"

    def __init__(self, period: float, stale: set[int], reason: str = "solve failed: x") -> None:
        self.period, self.stale, self.reason = period, stale, reason

    def reset(self) -> None:
        pass

    def decide(self, k: int, t: float, x: np.ndarray) -> ControlDecision:
        u = -GAIN @ x
        return ControlDecision(lambda tau: u, fallback=self.reason if k in self.stale else None)


def test_failure_policy_share_of_stale_periods() -> None:
    plant, rng = _plant(dt=0.1), np.random.default_rng(0)
    x0 = np.array([1.0, 0.0, -1.0, 0.0])
    # 10 periods of h = 0.1 s; 5 stale (half) is allowed, 6 is more than half
    ok = run_closed_loop(plant, _Scripted(0.1, {1, 3, 5, 7, 9}), x0, 1.0, rng)
    assert ok.failure is None and ok.t_end == pytest.approx(1.0)
    bad = run_closed_loop(_plant(dt=0.1), _Scripted(0.1, {0, 1, 3, 5, 7, 9}), x0, 1.0, rng)
    assert bad.failure is not None and bad.failure.time == pytest.approx(1.0)
    assert bad.failure.cause == (
        "controller failed: 6 of 10 periods (60%) applied no fresh plan, more than 50%; "
        "last: solve failed: x"
    )
    assert bad.t_end == pytest.approx(1.0)  # the share rule keeps the whole run
    # the deferred modes' designed first period and a failed sweep are not stale
    first = _Scripted(0.1, set(range(10)), reason="first period: u = 0")
    assert run_closed_loop(_plant(dt=0.1), first, x0, 1.0, rng).failure is None
    missed = _Scripted(0.1, set(range(10)), reason="deadline missed")
    assert run_closed_loop(_plant(dt=0.1), missed, x0, 1.0, rng).failure is not None


def test_failure_policy_fallback_plan_runs_out_after_the_horizon() -> None:
    from harness.runner import FailurePolicy

    x0 = np.array([1.0, 0.0, -1.0, 0.0])
    policy = FailurePolicy(max_stale_share=1.0, plan_horizon=0.35)
    # fresh at k = 0 (t = 0), stale from k = 1: at t = 0.4 no plan covers the period any more
    log = run_closed_loop(
        _plant(dt=0.1), _Scripted(0.1, set(range(1, 10))), x0, 1.0, np.random.default_rng(0),
        failure_policy=policy,
    )  # fmt: skip
    assert log.failure is not None and log.failure.time == pytest.approx(0.4)
    assert log.failure.cause.startswith("controller failed: no fresh plan for 0.4 s, the plan ")
    assert log.n_periods == 5 and log.t_end == pytest.approx(0.4)  # stopped before advancing
    # a fresh plan in between restarts the clock: stale 1-3 and 5-8, never 0.35 s without one
    log = run_closed_loop(
        _plant(dt=0.1), _Scripted(0.1, {1, 2, 3, 5, 6, 7}), x0, 1.0, np.random.default_rng(0),
        failure_policy=policy,
    )  # fmt: skip
    assert log.failure is None and log.t_end == pytest.approx(1.0)
    with pytest.raises(ValueError, match="max_stale_share must be in"):
        FailurePolicy(max_stale_share=1.5)
    with pytest.raises(ValueError, match="plan_horizon must be > 0 s"):
        FailurePolicy(plan_horizon=0.0)
