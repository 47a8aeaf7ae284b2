"""Metrics against hand-computed values (ramps, exponentials, constructed logs)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from harness import metrics as M
from harness.plants.base import PlantFailure
from harness.runner import RunLog


def test_iae_ise_on_a_ramp() -> None:
    h = 0.01
    t = np.arange(0, 1001) * h  # [0, 10]
    x = np.column_stack([t, -2 * t])
    # trapezoid is exact for |x| linear: int_0^10 t = 50, int 2t = 100
    assert M.iae(t, x) == pytest.approx([50.0, 100.0], rel=1e-12)
    # trapezoid of t^2 overestimates by (b - a) h^2 f''/12 = 10 h^2 / 6 exactly
    exact = 1000 / 3 + 10 * h**2 / 6
    assert M.ise(t, x) == pytest.approx([exact, 4 * exact], rel=1e-12)


def test_ise_rms_peak_on_exponential_decay() -> None:
    t = np.linspace(0.0, 10.0, 10001)
    x = np.column_stack([np.exp(-t), -2 * np.exp(-t)])
    ise_exact = (1 - math.exp(-20)) / 2
    # trapezoid error ~ h^2/12 int f'' = 1e-6/12 * 2 = 1.7e-7: 1e-6 tolerance
    assert M.ise(t, x)[0] == pytest.approx(ise_exact, abs=1e-6)
    # RMS over the last 2 s: sqrt((1/2) int_8^10 e^{-2t}) = sqrt((e^-16 - e^-20) / 4)
    rms_exact = math.sqrt((math.exp(-16) - math.exp(-20)) / 4)
    assert M.rms(t, x, seconds=2.0)[0] == pytest.approx(rms_exact, rel=1e-6)
    # peak over the last 20 %: at t = 8 (a grid point) for a decreasing |x|
    assert M.peak_abs(t, x, fraction=0.2) == pytest.approx(
        [math.exp(-8), 2 * math.exp(-8)], rel=1e-12
    )
    assert M.final_state_error(x) == pytest.approx(math.sqrt(5) * math.exp(-10), rel=1e-12)
    # the time the decay enters B_r, r = sqrt(5) e^-2: t = 2 up to linear interpolation
    # of |x| between samples 1e-3 apart (error <= h^2 max|x''| / 8 / |x'| ~ 1.3e-7)
    assert M.time_to_enter_ball(t, x, math.sqrt(5) * math.exp(-2)) == pytest.approx(2.0, abs=1e-6)


def test_ball_metrics_on_a_descending_ramp() -> None:
    t = np.arange(0, 15) * 0.7  # [0, 9.8], the crossing at 6 lies inside a sample interval
    x = np.column_stack([0.6 * (10 - t), 0.8 * (10 - t)])  # |x| = 10 - t
    assert M.time_to_enter_ball(t, x, 4.0) == pytest.approx(6.0, abs=1e-12)
    # inside on [6, 9.8]: 3.8 of 9.8 s
    assert M.fraction_inside_ball(t, x, 4.0) == pytest.approx(3.8 / 9.8, abs=1e-12)
    assert math.isnan(M.time_to_enter_ball(t, x, 0.1))  # ends at |x| = 0.2 > 0.1
    assert M.time_to_enter_ball(t, x, 20.0) == 0.0  # never outside
    # leave and come back: |x| = 1, 3, 1, 3, 1 at t = 0..4, r = 2: inside half the time
    t2 = np.arange(5.0)
    x2 = np.array([[1.0], [3.0], [1.0], [3.0], [1.0]])
    assert M.fraction_inside_ball(t2, x2, 2.0) == pytest.approx(0.5, abs=1e-15)
    assert M.time_to_enter_ball(t2, x2, 2.0) == pytest.approx(3.5, abs=1e-15)


def test_integrated_cost_uses_trapezoid_for_x_and_zoh_for_u() -> None:
    t = np.array([0.0, 0.5, 1.5, 3.0])  # uneven grid
    x = np.full((4, 1), 2.0)
    u = np.array([[1.0], [2.0], [0.0]])
    # state: 3 * 2^2 * 3 s = 36; input: 0.5 * (1 * 0.5 + 4 * 1.0 + 0 * 1.5) = 2.25
    assert M.integrated_cost(t, x, u, [[3.0]], [[0.5]]) == pytest.approx(38.25, rel=1e-15)
    # linear x on [0, 1]: trapezoid of x^2 = t^2 with one interval is 0.5 (exact 1/3)
    assert M.integrated_cost([0.0, 1.0], [[0.0], [1.0]], [[0.0]], [[1.0]], [[1.0]]) == 0.5
    with pytest.raises(ValueError, match="do not match nx = 1, nu = 1"):
        M.integrated_cost(t, x, u, np.eye(2), [[1.0]])


def test_last_part_validation_and_single_sample() -> None:
    t = np.linspace(0, 10, 11)
    assert M.last_part(t, fraction=0.2).sum() == 3  # t = 8, 9, 10
    assert M.last_part(t, seconds=0.5).sum() == 1
    assert M.rms(t, np.arange(11.0)[:, None], seconds=0.5) == pytest.approx([10.0])
    with pytest.raises(ValueError, match="exactly one of fraction or seconds"):
        M.last_part(t, fraction=0.2, seconds=1.0)
    with pytest.raises(ValueError, match=r"fraction must be in \(0, 1\], got 1.5"):
        M.last_part(t, fraction=1.5)


def test_timing_and_count_statistics() -> None:
    st = M.solve_time_stats([1.0, 2.0, 3.0, 4.0, np.nan])
    # numpy's linear percentile of [1, 2, 3, 4] at 95 %: 1 + 0.95 * 3 = 3.85
    assert st == {"median": 2.5, "p95": pytest.approx(3.85, rel=1e-12), "max": 4.0}
    assert all(math.isnan(v) for v in M.solve_time_stats([np.nan]).values())
    assert M.deadline_misses([True, False, True]) == 2
    assert M.fallback_count(["", "first period: u = 0", "", "deadline missed"]) == 2
    g = np.array([[3.0, 4.0], [0.0, 1.0], [np.nan, 0.0], [6.0, 8.0]])
    stats = M.channel_norm_stats(g)  # finite norms 5, 1, 10
    assert stats["mean"] == pytest.approx(16 / 3, rel=1e-15) and stats["max"] == 10.0
    assert stats["p95"] == pytest.approx(5 + 0.9 * 5, rel=1e-12)  # position 1.9 of [1, 5, 10]


def _constructed_log() -> RunLog:
    t = np.linspace(0.0, 2.0, 5)  # dt = 0.5, 4 steps, 2 periods of h = 1
    x = np.column_stack([2.0 - t, np.zeros(5)])  # |x| = 2 - t
    return RunLog(
        mode="ideal",
        period=1.0,
        dt=0.5,
        duration=2.0,
        t_k=np.array([0.0, 1.0]),
        x_k=x[[0, 2]],
        u_k=np.array([[1.0], [-1.0]]),
        solve_time=np.array([0.01, 0.03]),
        solve_status=np.array(["optimal", "optimal"]),
        fallback=np.array(["first period: u = 0", ""]),
        deadline_missed=np.array([False, True]),
        t=t,
        x=x,
        u=np.array([[1.0], [1.0], [-1.0], [-1.0]]),
        info={"dx0_norm": np.array([np.nan, 0.25])},
        extra={"g": np.array([[3.0, 4.0]] * 4)},
        failure=PlantFailure(2.0, "test"),
        wall_time=0.5,
        state_names=("p", "v"),
        input_names=("a",),
    )


def test_summarize_a_constructed_log() -> None:
    s = M.summarize(_constructed_log(), np.eye(2), np.eye(1), r=1.0, tail_fraction=0.5)
    assert s["final_state_error"] == 0.0
    # int (2 - t)^2 on 5 points by trapezoid: 0.5 * (4/2 + 2.25 + 1 + 0.25 + 0/2) = 2.75; u: 2
    assert s["integrated_cost"] == pytest.approx(2.75 + 2.0, rel=1e-15)
    assert s["iae_p"] == pytest.approx(2.0) and s["iae_v"] == 0.0 and s["iae_total"] == 2.0
    assert s["peak_p"] == pytest.approx(1.0)  # last half: t >= 1, |p| <= 1
    assert s["time_to_ball"] == pytest.approx(1.0) and s["fraction_in_ball"] == 0.5
    assert s["solve_time_median"] == pytest.approx(0.02) and s["solve_time_max"] == 0.03
    assert s["deadline_misses"] == 1.0 and s["fallback_count"] == 1.0
    assert s["g_norm_mean"] == 5.0 and s["g_norm_max"] == 5.0
    assert s["dx0_norm_mean"] == 0.25 and s["dx0_norm_max"] == 0.25
    assert s["failed"] == 1.0 and s["real_time_factor"] == pytest.approx(4.0)
    assert "time_to_ball" not in M.summarize(_constructed_log(), np.eye(2), np.eye(1))
    no_weights = M.summarize(_constructed_log())
    assert "integrated_cost" not in no_weights and no_weights["iae_p"] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="both Q and R"):
        M.summarize(_constructed_log(), np.eye(2))
    with pytest.raises(ValueError, match="no extra channel 'qpos'"):
        M.summarize(_constructed_log(), np.eye(2), np.eye(1), channels=("qpos",))


def test_json_ready_replaces_non_finite() -> None:
    assert M.as_json_ready({"a": 1.0, "b": float("nan"), "c": float("inf")}) == {
        "a": 1.0,
        "b": None,
        "c": None,
    }


def _one_sample_log(n_samples: int) -> RunLog:
    """A run whose plant failed on its first step (one sample: x0) or before it (none)."""
    x = np.array([[6.0, 2.0, 5.0, -4.0]])[:n_samples]
    return RunLog(
        mode="ideal",
        period=0.5,
        dt=0.01,
        duration=2.0,
        t_k=np.zeros(n_samples),
        x_k=x,
        u_k=np.full((n_samples, 2), np.nan),
        solve_time=np.full(n_samples, 0.001),
        solve_status=np.array(["optimal"] * n_samples),
        fallback=np.array([""] * n_samples),
        deadline_missed=np.zeros(n_samples, dtype=bool),
        t=np.zeros(n_samples),
        x=x.reshape(n_samples, 4),
        u=np.zeros((0, 2)),
        failure=PlantFailure(0.01, "state diverged"),
        wall_time=0.01,
    )


def test_metrics_of_a_log_that_covers_no_time_are_nan_and_the_failure_is_kept() -> None:
    log = _one_sample_log(1)
    assert math.isnan(M.integrated_cost(log.t, log.x, log.u, np.eye(4), np.eye(2)))
    assert np.isnan(M.iae(log.t, log.x)).all() and np.isnan(M.ise(log.t, log.x)).all()
    edges, amp = M.window_amplitudes(log.t, log.x, 5.0)
    costs = M.window_costs(log.t, log.x, log.u, np.eye(4), np.eye(2), 5.0)
    assert len(costs) == len(amp) == 1 and math.isnan(costs[0]) and (amp == 0).all()
    s = M.summarize(log, np.eye(4), np.eye(2), r=1.0)
    assert s["final_state_error"] == 9.0  # |x0| = sqrt(36 + 4 + 25 + 16)
    assert math.isnan(s["integrated_cost"]) and math.isnan(s["iae_total"])
    assert s["failed"] == 1.0 and s["t_end"] == 0.0 and s["n_periods"] == 1.0
    assert math.isnan(s["time_to_ball"])  # it ends outside B_1
    empty = M.summarize(_one_sample_log(0), np.eye(4), np.eye(2), r=1.0)
    assert set(empty) == set(s)  # the same keys, every trajectory value nan
    assert all(math.isnan(empty[k]) for k in ("final_state_error", "integrated_cost", "t_end"))
    assert empty["failed"] == 1.0 and empty["n_periods"] == 0.0
    # a flat 1-D input of a one-sample log takes its width from R
    assert math.isnan(M.integrated_cost([0.0], [[1.0, 2.0]], [], np.eye(2), np.eye(3)))
