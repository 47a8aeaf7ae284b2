"""Vectorised schedule sampling: ``sample(taus)[i]`` is bit for bit ``schedule(taus[i])``.

The truth is the per-step call each plant made before sampling existed; every comparison is
on the raw bytes of float64 arrays (no tolerance: the two paths must perform the same IEEE
operations), and the plants must produce identical segments on either path.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from harness.plants import mujoco_rover, pymunk_rover
from harness.plants.base import SampledSchedule, sample_schedule
from rhc import extremal as ex
from rhc.controller import CorrectedInput, PlanInput, ZeroInput
from rhc.models import double_integrator_2d
from rhc.ocp import OCP
from rhc.solvers.bspline_flat import BSplineFlatSolver
from rhc.solvers.lq_exact import FiniteHorizonLQ, LQExactSettings
from rhc.solvers.transcription import DirectTranscriptionSolver, TranscriptionSettings

MODEL = double_integrator_2d()
A_DI, B_DI = MODEL.linearize_origin()
P_ARE = sla.solve_continuous_are(A_DI, B_DI, np.eye(4), np.eye(2))
X0 = np.array([5.0, -1.0, -6.0, 0.0])
BOX = np.array([1.0, 1.0])


def _bits(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype=np.float64).tobytes()


def _assert_rows_identical(schedule, taus: np.ndarray) -> None:
    rows = schedule.sample(taus)
    assert rows.dtype == np.float64 and rows.ndim == 2 and rows.shape[0] == len(taus)
    for i, tau in enumerate(taus.tolist()):
        one = schedule(tau)
        assert _bits(rows[i]) == _bits(one), (tau, rows[i], one)


def _taus(plan_t: np.ndarray, offset: float, h: float) -> np.ndarray:
    """Times at and between the plan's grid points, the physics steps of two ``dt``, the
    period ends and their float neighbours, and values outside the plan."""
    grid = plan_t - offset
    mids = 0.5 * (grid[:-1] + grid[1:])
    steps = np.concatenate([np.arange(round(h / dt)) * dt for dt in (0.002, 0.01)])
    edges = np.array(
        [0.0, -0.0, np.nextafter(0.0, 1.0), np.nextafter(h, 0.0), h, -0.3, grid[-1] + 0.7, 1e9]
    )
    near = np.concatenate([np.nextafter(grid, -np.inf), np.nextafter(grid, np.inf)])
    return np.concatenate([grid, mids, steps, edges, near, [np.nan]])


@pytest.fixture(scope="module")
def plans():
    """Real plans: the exact LQ optimum (linear), the flat QP against a box (linear, inputs
    on the bound) and IPOPT transcription (zero-order hold), plus tails of them."""
    lq_ocp = OCP(MODEL, 5.0, np.eye(4), np.eye(2), P_ARE)
    box_ocp = OCP(MODEL, 5.0, np.eye(4), np.eye(2), P_ARE, u_lb=-BOX, u_ub=BOX)
    out = {
        "lq": FiniteHorizonLQ(lq_ocp, LQExactSettings(n_grid=501)).solve(X0),
        "flat_box": BSplineFlatSolver(box_ocp).solve(X0),
        "zoh_box": DirectTranscriptionSolver(box_ocp, TranscriptionSettings(n_intervals=20)).solve(
            X0
        ),
    }
    for name, plan in out.items():
        assert plan.success, name
    assert out["zoh_box"].u_interp == "zoh" and out["lq"].u_interp == "linear"
    assert np.max(np.abs(out["flat_box"].u)) == pytest.approx(1.0, abs=1e-9)  # the box binds
    out["lq_tail"] = out["lq"].tail(0.37)
    out["zoh_tail"] = out["zoh_box"].tail(0.37)
    return out, lq_ocp, box_ocp


@pytest.mark.parametrize("name", ["lq", "flat_box", "zoh_box", "lq_tail", "zoh_tail"])
@pytest.mark.parametrize("offset", [0.0, 0.5])
def test_plan_input_sample_is_the_per_step_call(plans, name, offset):
    plan = plans[0][name]
    _assert_rows_identical(PlanInput(plan, offset), _taus(plan.t, offset, 0.5))


@pytest.mark.parametrize("variant", ex.VARIANTS)
@pytest.mark.parametrize("h", [0.1, 0.5])
def test_corrected_input_sample_is_the_per_step_call(plans, variant, h):
    out, _, box_ocp = plans
    plan = out["flat_box"]
    data = ex.prepare(plan, ex.Hamiltonian(box_ocp), ex.SweepSettings(variant=variant))
    for dx0 in (np.array([0.3, -0.2, 0.25, 0.1]), np.zeros(4)):
        corr = ex.correct(data, dx0, h)
        schedule = CorrectedInput(corr)
        _assert_rows_identical(schedule, _taus(corr.t, 0.0, h))
        # and against the reference evaluation of the correction itself
        taus = np.arange(round(h / 0.002)) * 0.002
        ref = np.array([corr.u_at(tau) for tau in taus.tolist()])
        assert _bits(schedule.sample(taus)) == _bits(ref)
    if variant != "unconstrained":  # the clip acted somewhere: a non-trivial check
        big = ex.correct(data, np.array([3.0, 2.0, -3.0, -2.0]), h)
        rows = CorrectedInput(big).sample(taus)
        assert np.max(np.abs(rows)) == 1.0
        _assert_rows_identical(CorrectedInput(big), _taus(big.t, 0.0, h))


def test_corrected_input_of_a_zoh_plan_uses_the_reference_path(plans):
    out, _, box_ocp = plans
    data = ex.prepare(out["zoh_box"], ex.Hamiltonian(box_ocp), ex.SweepSettings("saturate"))
    corr = ex.correct(data, np.array([0.3, -0.2, 0.25, 0.1]), 0.5)
    _assert_rows_identical(CorrectedInput(corr), _taus(corr.t, 0.0, 0.5))


def test_zero_input_sample():
    z = ZeroInput(3)
    rows = z.sample(np.array([0.0, 0.1, np.nan]))
    assert rows.shape == (3, 3) and _bits(rows) == _bits(np.zeros((3, 3)))
    assert z.sample(np.zeros(0)).shape == (0, 3)
    with pytest.raises(ValueError, match="1-D"):
        z.sample(np.zeros((2, 2)))


def test_schedules_satisfy_the_protocol(plans):
    plan = plans[0]["lq"]
    for schedule in (ZeroInput(2), PlanInput(plan)):
        assert isinstance(schedule, SampledSchedule)
    assert not isinstance(lambda tau: np.zeros(2), SampledSchedule)


def test_sample_schedule_uses_the_loop_step_times():
    seen: list[np.ndarray] = []

    class Recorder:
        def __call__(self, tau: float) -> np.ndarray:
            return np.zeros(2)

        def sample(self, taus: np.ndarray) -> np.ndarray:
            seen.append(taus)
            return np.zeros((len(taus), 2))

    dt = 0.002
    assert sample_schedule(Recorder(), 250, dt, 2).shape == (250, 2)
    assert _bits(seen[0]) == _bits(np.array([i * dt for i in range(250)]))  # same float product
    assert sample_schedule(lambda tau: np.zeros(2), 5, dt, 2) is None

    class Wrong(Recorder):
        def sample(self, taus: np.ndarray) -> np.ndarray:
            return np.zeros((len(taus), 3))

    with pytest.raises(ValueError, match=r"expected \(5, 2\)"):
        sample_schedule(Wrong(), 5, dt, 2)


def _segments_equal(a, b) -> None:
    assert _bits(a.t) == _bits(b.t) and _bits(a.x) == _bits(b.x) and _bits(a.u) == _bits(b.u)
    assert set(a.extra) == set(b.extra)
    for key in a.extra:
        assert _bits(a.extra[key]) == _bits(b.extra[key]), key
    assert a.failure == b.failure


def _plants():
    return {
        "mujoco": lambda: mujoco_rover.build(mujoco_rover.Params(), MODEL),
        "pymunk": lambda: pymunk_rover.build(pymunk_rover.Params(), MODEL),
    }


@pytest.mark.parametrize("kind", ["mujoco", "pymunk"])
def test_plants_give_identical_segments_on_either_path(plans, kind):
    """The sampled path (``PlanInput``) against the same schedule hidden behind a plain
    callable (the per-step path), period after period, from a moving start."""
    out, _, box_ocp = plans
    data = ex.prepare(out["flat_box"], ex.Hamiltonian(box_ocp), ex.SweepSettings("saturate"))
    corrected = CorrectedInput(ex.correct(data, np.array([0.3, -0.2, 0.25, 0.1]), 0.5))
    schedules = [PlanInput(out["flat_box"]), corrected, PlanInput(out["zoh_box"], 0.5)]
    x0 = np.array([1.0, 0.2, -0.8, 0.1])
    build = _plants()[kind]
    fast, slow = build(), build()
    fast.reset(x0, np.random.default_rng(3))
    slow.reset(x0, np.random.default_rng(3))
    n = round(0.5 / fast.dt)
    moved = 0.0
    for schedule in schedules:
        a = fast.advance(schedule, n)
        b = slow.advance(lambda tau, s=schedule: s(tau), n)
        _segments_equal(a, b)
        moved += float(np.abs(a.u).max())
    assert moved > 0.5  # the inputs were not trivially zero
