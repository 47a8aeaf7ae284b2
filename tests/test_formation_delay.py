"""The formation's own-solve delay modes (``unmodified``, ``corrected``).

Oracle: with no coupling the distributed controller in delay mode ``m`` gives every rover the
input schedule of the one-rover ``m`` controller of :mod:`rhc.controller`
(``PredictAheadController``: its nominal predictor, its neighbouring-extremal sweep and
correction) run on that rover alone, over the formation's one-rover OCP (round-off: the
stacked RK4 prediction and the batched plan sum in another order).
"""

from __future__ import annotations

import numpy as np
import pytest

from rhc import formation as F
from rhc.controller import ControllerSettings, make_controller

H, DT, STEPS = 0.1, 0.002, 50
OFFSETS = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]])


class OneRoverSolver:
    """The formation's one-rover OCP as an :class:`rhc.solvers.base.OCPSolver`: the
    centralised formation controller on one rover, its plan as a ``zoh`` Plan."""

    def __init__(self, problem: F.FormationProblem, p_terminal: np.ndarray) -> None:
        self.problem = problem
        self.ocp = F.rover_ocp(problem, 0, p_terminal)
        self._ctrl = F.CentralisedFormationRHC(problem)

    def solve(self, x0: np.ndarray, warm_start: object = None) -> object:
        plan = self._ctrl.solve(x0)
        return F.formation_plan_of_rover(self.problem, plan.e, plan.u)


def _problems() -> tuple[F.FormationProblem, F.FormationProblem]:
    weights = dict(period=H, horizon=20, q_pos=1.0, q_vel=0.5, w_rel=0.0, r=0.5)
    group = F.FormationProblem(offsets=OFFSETS, adjacency=F.neighbour_graph("none", 3), **weights)
    return group, F.FormationProblem(offsets=np.zeros((1, 2)), **weights)


def _plant_step(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The 'real' rovers: double integrators whose actuators give 80 % of the input plus a
    constant push (m/s^2), one physics step ``DT``."""
    a, b = F.double_integrator_zoh(DT)
    n = x.size // 4
    push = np.tile([0.05, -0.03], n)
    xs = x.reshape(n, 4)
    return (xs @ a.T + (0.8 * u + push).reshape(n, 2) @ b.T).reshape(-1)


@pytest.mark.parametrize("mode", ["unmodified", "corrected"])
def test_uncoupled_delay_mode_equals_one_rover_controllers(mode):
    group, one = _problems()
    dist = F.DistributedFormationRHC(group)
    ctrl = F.PredictAheadFormationRHC(dist, mode, STEPS)
    singles = [
        make_controller(
            ControllerSettings(mode=mode, period=H, prediction_steps=STEPS, warm_start=False),
            OneRoverSolver(one, dist.p_terminal[0]),
        )
        for _ in OFFSETS
    ]
    for s in singles:
        s.reset()
    slots = group.slots
    x = np.zeros(12)
    x[0::4], x[2::4] = [3.0, -1.0, 1.5], [1.0, 2.5, -2.0]
    taus = np.arange(STEPS) * DT
    worst, du_seen = 0.0, 0.0
    for k in range(30):
        schedule, _ = ctrl.decide(x, k * H)
        u_group = schedule.sample(taus)
        for i, single in enumerate(singles):
            e_i = x[4 * i : 4 * i + 4] - slots[4 * i : 4 * i + 4]
            u_one = single.decide(k, k * H, e_i).schedule.sample(taus)
            worst = max(worst, float(np.abs(u_group[:, 2 * i : 2 * i + 2] - u_one).max()))
        du_seen = max(du_seen, float(np.ptp(u_group, axis=0).max()))
        for j in range(STEPS):
            x = _plant_step(x, u_group[j])
    assert worst < 1e-12
    if mode == "corrected":  # the correction varies the input within a period, and acts
        assert du_seen > 1e-3
    else:
        assert du_seen == 0.0


def test_correction_of_an_exact_prediction_is_nothing():
    """On rovers that are the nominal model, every prediction is exact (``dx0 = 0``):
    ``corrected`` applies bit for bit what ``unmodified`` applies."""
    group, _ = _problems()
    runs = {}
    for mode in ("unmodified", "corrected"):
        ctrl = F.PredictAheadFormationRHC(F.DistributedFormationRHC(group), mode, STEPS)
        x = np.zeros(12)
        x[0::4], x[2::4] = [3.0, -1.0, 1.5], [1.0, 2.5, -2.0]
        us = []
        for k in range(15):
            schedule, _ = ctrl.decide(x, k * H)
            u = schedule.sample(np.arange(STEPS) * DT)
            us.append(u)
            x = ctrl.predictor(x, schedule)  # the plant is the nominal model
        runs[mode] = np.array(us)
    assert np.array_equal(runs["unmodified"], runs["corrected"])
    assert np.abs(runs["corrected"]).max() > 0.1


def test_an_unknown_delay_mode_is_refused():
    group, _ = _problems()
    with pytest.raises(ValueError, match="mode must be one of"):
        F.PredictAheadFormationRHC(F.DistributedFormationRHC(group), "ideal", STEPS)
