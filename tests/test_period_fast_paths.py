"""The controller's per-period fast paths against their references, bit for bit.

* ``_interp_rows_many`` for step times all inside the plan (the plants' case) takes a
  shorter path without the masks of points outside: its rows must be the general path's and
  the per-step scalar evaluation's, byte for byte.
* ``PlanInput.sample`` / ``CorrectedInput.sample`` remember their last rows (the predict-ahead
  modes' prediction and then the plant sample the same step times): the remembered rows are
  the computed ones and cannot be changed through a returned array.
* ``NominalPredictor`` evaluates its CasADi function through a function buffer: the result is
  the function's own ``__call__`` result, also after pickling.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import scipy.linalg as sla

from rhc import extremal as ex
from rhc.controller import (
    CorrectedInput,
    NominalPredictor,
    PlanInput,
    _interp_rows,
    _interp_rows_many,
)
from rhc.models import double_integrator_2d
from rhc.ocp import OCP
from rhc.solvers.bspline_flat import BSplineFlatSolver

MODEL = double_integrator_2d()
A_DI, B_DI = MODEL.linearize_origin()
P_ARE = sla.solve_continuous_are(A_DI, B_DI, np.eye(4), np.eye(2))
X0 = np.array([5.0, -1.0, -6.0, 0.0])


def _bits(a) -> bytes:
    return np.ascontiguousarray(a, dtype=np.float64).tobytes()


@pytest.fixture(scope="module")
def plan():
    ocp = OCP(MODEL, 5.0, np.eye(4), np.eye(2), P_ARE, u_lb=-np.ones(2), u_ub=np.ones(2))
    out = BSplineFlatSolver(ocp).solve(X0)
    assert out.success and out.u_interp == "linear"
    return out, ocp


def _inside_times(t: np.ndarray) -> np.ndarray:
    """Step times of several periods, the grid points, their float neighbours and midpoints,
    all in ``[t_0, t_end)``."""
    steps = np.concatenate([off + np.arange(50) * 0.002 for off in (0.0, 0.1, 1.25, 4.9)])
    near = np.concatenate([np.nextafter(t, -np.inf), np.nextafter(t, np.inf)])
    s = np.concatenate([steps, t, near, 0.5 * (t[:-1] + t[1:])])
    return s[(s >= t[0]) & (s < t[-1])]


def test_rows_inside_the_plan_equal_the_general_path_and_the_scalar_one(plan) -> None:
    """The plan's own inputs (on the box in places; its knot spacing 1/16 s divides
    exactly) and random rows on an irregular grid (where the order of the operations shows
    in the last bits)."""
    p, _ = plan
    rng = np.random.default_rng(2)
    irregular = np.concatenate([[0.0], np.cumsum(rng.uniform(0.03, 0.09, 80))])
    for t, rows in ((p.t, p.u.copy()), (irregular, rng.standard_normal((81, 3)))):
        s = _inside_times(t)
        assert t[0] <= s.min() and s.max() < t[-1] and s.size > 400
        rows[3] = -0.0  # a signed zero at a grid point: the hit keeps it, a + 0.0 would not
        inside = _interp_rows_many(t, rows, s)
        general = _interp_rows_many(t, rows, np.concatenate([s, [t[-1] + 1.0]]))[:-1]
        assert _bits(inside) == _bits(general)
        scalar = np.array([_interp_rows(t.tolist(), rows.tolist(), v) for v in s.tolist()])
        assert _bits(inside) == _bits(scalar)
        assert np.signbit(_interp_rows_many(t, rows, t[3:4])).all()


def test_sampled_rows_are_remembered_and_never_shared(plan) -> None:
    p, ocp = plan
    taus = np.arange(50) * 0.002
    data = ex.prepare(p, ex.Hamiltonian(ocp), ex.SweepSettings("saturate"))
    corrected = CorrectedInput(ex.correct(data, np.array([0.3, -0.2, 0.25, 0.1]), 0.1))
    for schedule in (PlanInput(p, 0.3), corrected):
        first = schedule.sample(taus)
        want = np.array([schedule(tau) for tau in taus.tolist()])
        assert _bits(first) == _bits(want)
        first[:] = 7.0  # the caller's array is not the remembered one
        again = schedule.sample(taus)
        assert _bits(again) == _bits(want)
        again[:] = 8.0
        assert _bits(schedule.sample(taus)) == _bits(want)
        other = taus + 0.001
        assert _bits(schedule.sample(other)) == _bits(
            np.array([schedule(tau) for tau in other.tolist()])
        )
        assert _bits(schedule.sample(taus)) == _bits(want)


def test_predictor_buffer_is_the_casadi_call(plan) -> None:
    p, _ = plan
    rng = np.random.default_rng(5)
    pred = NominalPredictor(MODEL.f, 0.1, 50)
    for k in range(20):
        x0 = rng.standard_normal(4)
        schedule = PlanInput(p, 0.1 * k)
        u = np.array([schedule(tau) for tau in pred.taus.tolist()]).T
        want = np.asarray(pred._run(x0, u), dtype=float)[:, -1]
        assert _bits(pred(x0, schedule)) == _bits(want)
        assert _bits(pred(x0, lambda tau, s=schedule: s(tau))) == _bits(want)  # per-tau calls
    copy = pickle.loads(pickle.dumps(pred))
    x0 = rng.standard_normal(4)
    assert _bits(copy(x0, PlanInput(p))) == _bits(pred(x0, PlanInput(p)))
    first = pred(x0, PlanInput(p))
    kept = first.copy()
    pred(-x0, PlanInput(p, 0.2))  # the next prediction leaves an earlier result alone
    assert _bits(first) == _bits(kept)
