"""Bench section ``nonlinear``: the rover's own nonlinear problem (``rover_unicycle_pose_v1``).

Rows (all measured side by side in one process, the timed calls interleaved state by state):

* full IPOPT solve (``"nmpc"``, warm-started from the shifted plan) vs one RTI period
  (preparation + feedback) on the same NLP, and the feedback phase alone, in CPU time of this
  process (``clock = "cpu"``; the wall-clock medians ride along as ``wall_median_s`` and
  ``wall_speedup_vs_ipopt``); targets: RTI at least 20x faster, feedback median <= 100 us;
* the feedback QP handed to DAQP (the RTI's choice; from an empty working set, as in the
  feedback), OSQP and qpOASES -- the measurement the choice of DAQP rests on;
* the on-line part of ``corrected`` (:func:`rhc.extremal.correct`) and of ``advanced_step``
  (the sensitivity update) vs the full NMPC solve; target <= 10 %;
* the closed loop with ``rti`` on the MuJoCo rover: real-time factor (simulated time over the
  loop's own wall time, ``RunLog.wall_time``: plant, controller and log, without building the
  plant and the controller; no rendering); target >= 20x;
* the RTI per period inside that loop, from the phases it logs (wall clock, the first period's
  initialisation left out) against the IPOPT solve inside its own closed loop (mode ``ideal``
  of the same scenario, its logged solve times): each solver as it runs in a loop, with its
  code and data in the caches (the interleaved rows above put an IPOPT solve and three QP
  solvers between the RTI's calls); targets as above; the ratio to the interleaved IPOPT CPU
  median rides along.

States: the nodes of an ideal NMPC closed loop on the nominal model from the scenario's
``x0`` (so every warm start is the shifted plan of the previous period, as in the loop).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as spm

from harness.bench.results import Results, summarize_samples

SCENARIO = "rover_unicycle_pose_v1"
TARGET_RTI_SPEEDUP = 20.0
TARGET_FEEDBACK_S = 100e-6
TARGET_ONLINE_SHARE = 0.10
TARGET_RTI_REALTIME = 20.0


def _loop_states(setup: Any, n: int) -> list[np.ndarray]:
    """``n`` period-start states of an ideal NMPC closed loop on the nominal model."""
    from rhc.controller import NominalPredictor

    h = setup.scenario.controller.period
    step = NominalPredictor(setup.model.f, h, 75)
    x, plan, out = np.array(setup.scenario.run.x0, dtype=float), None, []
    for _ in range(n):
        out.append(x)
        plan = setup.solver.solve(x, warm_start=plan)
        x = step(x, lambda tau, p=plan: p.u_at(tau))
    return out


def _timed(fn: Callable[[], Any]) -> tuple[Any, float, float]:
    """``(fn(), CPU time, wall time)`` of one call, in s. The ratio rows use the CPU time of
    this process, which a loaded machine inflates less than the wall time."""
    cpu, wall = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.process_time() - cpu, time.perf_counter() - wall


def _osqp_solver(h: np.ndarray, f: np.ndarray, a: np.ndarray, lo: np.ndarray, up: np.ndarray):
    prob = osqp.OSQP()
    prob.setup(
        spm.csc_matrix(np.triu(h)),
        f,
        spm.csc_matrix(a),
        lo,
        up,
        verbose=False,
        eps_abs=1e-8,
        eps_rel=1e-8,
        polishing=True,
    )
    return prob


def bench_nonlinear(cfg: Any, res: Results) -> None:
    """The rows of this section into ``res`` (``cfg.n_ipopt`` states, 8 to 30)."""
    from harness.experiment import build_setup, run_mode
    from harness.scenario import load_scenario
    from rhc import extremal
    from rhc.solvers.nmpc import AdvancedStepNMPC
    from rhc.solvers.rti import RTISettings, RTISolver

    sec = "nonlinear"
    scenario = load_scenario(SCENARIO)
    setup = build_setup(scenario)
    ocp, h = setup.ocp, scenario.controller.period
    n_states = min(30, max(8, int(cfg.n_ipopt)))  # quick: 8 states
    states = _loop_states(setup, n_states + 1)
    nmpc = setup.solver
    rti = RTISolver(ocp, RTISettings(n_intervals=20, rk4_substeps=4, warm_start_shift=h))
    asn = AdvancedStepNMPC(ocp, setup.solver.settings)
    ham = extremal.Hamiltonian(ocp)
    sweep = scenario.controller.settings("corrected").sweep_settings()
    qp_opts = {"printLevel": "none", "error_on_fail": False}
    t_ipopt, t_prep, t_fb, t_daqp, t_osqp, t_qpoases, t_corr, t_as = ([] for _ in range(8))
    wall_ipopt, wall_prep, wall_fb = [], [], []
    cold = None  # DAQP's working set emptied before its timed solve, as in the feedback
    prev = nmpc.solve(states[0])
    prev_rti = prev
    qpoases = None
    rng = np.random.default_rng(0)
    for x in states[1:]:
        plan, cpu, wall = _timed(lambda: nmpc.solve(x, warm_start=prev))  # noqa: B023
        t_ipopt.append(cpu)
        wall_ipopt.append(wall)
        _, cpu, wall = _timed(lambda: rti.prepare(prev_rti, x_guess=x))  # noqa: B023
        t_prep.append(cpu)
        wall_prep.append(wall)
        fb, cpu, wall = _timed(lambda: rti.feedback(x))  # noqa: B023
        t_fb.append(cpu)
        wall_fb.append(wall)
        # the same feedback QP by three solvers
        hq, fq, aq, lo, up = rti.condensed_qp(x)
        m_daqp = rti.qp_model()  # the workspace the feedback used (set up in prepare)
        cold = np.zeros(up.size, dtype=np.intc) if cold is None else cold
        start = time.perf_counter()
        m_daqp.update(f=fq, bupper=up, blower=lo, sense=cold)
        m_daqp.solve()
        t_daqp.append(time.perf_counter() - start)
        prob = _osqp_solver(hq, fq, aq, lo, up)
        start = time.perf_counter()
        prob.update(q=fq, l=lo, u=up)
        prob.solve(raise_error=False)
        t_osqp.append(time.perf_counter() - start)
        if qpoases is None:
            qpoases = ca.conic(
                "rti_qp",
                "qpoases",
                {"h": ca.Sparsity.dense(*hq.shape), "a": ca.Sparsity.dense(*aq.shape)},
                qp_opts,
            )
        start = time.perf_counter()
        qpoases(h=hq, g=fq, a=aq, lba=lo, uba=up)
        t_qpoases.append(time.perf_counter() - start)
        # the correcting modes' on-line parts against this period's plan
        if plan.success:
            dx0 = rng.normal(0.0, 0.02, size=5)
            try:
                data = extremal.prepare(plan, ham, sweep)
            except RuntimeError:
                data = None
            if data is not None:
                start = time.perf_counter()
                extremal.correct(data, dx0, h)
                t_corr.append(time.perf_counter() - start)
            if asn.prepare(x, prev).success:
                t_as.append(asn.update(x + dx0).solve_time)
            prev = plan
        prev_rti = fb if fb.success else prev_rti
    ipopt_s = summarize_samples(t_ipopt)
    per_period = summarize_samples(np.add(t_prep, t_fb))
    fb_s = summarize_samples(t_fb)
    res.add(
        sec,
        "full NMPC solve (IPOPT, shifted warm start)",
        ipopt_s,
        clock="cpu",
        wall_median_s=float(np.median(wall_ipopt)),
    )
    speedup = ipopt_s.median / per_period.median
    res.add(
        sec,
        "RTI per period (preparation + feedback)",
        per_period,
        clock="cpu",
        speedup_vs_ipopt=speedup,
        wall_speedup_vs_ipopt=float(np.median(wall_ipopt) / np.median(np.add(wall_prep, wall_fb))),
        target_met=bool(speedup >= TARGET_RTI_SPEEDUP),
    )
    res.add(
        sec,
        "RTI preparation phase",
        summarize_samples(t_prep),
        clock="cpu",
        wall_median_s=float(np.median(wall_prep)),
    )
    res.add(
        sec,
        "RTI feedback phase",
        fb_s,
        clock="cpu",
        wall_median_s=float(np.median(wall_fb)),
        target_met=bool(fb_s.median <= TARGET_FEEDBACK_S),
    )
    daqp_s = summarize_samples(t_daqp)
    for label, samples in (("DAQP", t_daqp), ("OSQP", t_osqp), ("qpOASES", t_qpoases)):
        s = summarize_samples(samples)
        res.add(sec, f"feedback QP by {label}", s, ratio_to_daqp=s.median / daqp_s.median)
    for label, samples in (
        ("corrected: extremal.correct", t_corr),
        ("advanced_step: sensitivity update", t_as),
    ):
        s = summarize_samples(samples)
        share = s.median / ipopt_s.median
        res.add(
            sec,
            f"{label} (on-line part)",
            s,
            ratio_to_nmpc=share,
            target_met=bool(share <= TARGET_ONLINE_SHARE),
        )
    start = time.perf_counter()
    log = run_mode(setup, "rti", scenario.seed)
    total = time.perf_counter() - start
    rtf = scenario.run.duration / log.wall_time  # the loop itself: plant, controller, log
    res.add(
        sec,
        "closed loop rti on the MuJoCo rover (9 s, no rendering)",
        None,
        loop_wall_s=log.wall_time,
        with_construction_s=total,
        realtime_factor=rtf,
        target_met=bool(rtf >= TARGET_RTI_REALTIME and log.failure is None),
    )
    # the same phases as the loop logs them (wall clock; period 0 holds the initialisation)
    prep_loop = np.asarray(log.info["preparation_time"], dtype=float)[1:]
    fb_loop = np.asarray(log.info["feedback_time"], dtype=float)[1:]
    loop_period = summarize_samples(prep_loop + fb_loop)
    # the full NMPC in its own closed loop (mode ideal: the IPOPT solve at each period start)
    ideal = run_mode(setup, "ideal", scenario.seed)
    ipopt_loop = summarize_samples(np.asarray(ideal.solve_time, dtype=float)[1:])
    res.add(
        sec,
        "full NMPC solve in its closed loop (ideal, as logged)",
        ipopt_loop,
        clock="wall",
    )
    loop_speedup = ipopt_loop.median / loop_period.median
    res.add(
        sec,
        "RTI per period in its closed loop (preparation + feedback, as logged)",
        loop_period,
        clock="wall",
        speedup_vs_ipopt=loop_speedup,
        speedup_vs_interleaved_ipopt_cpu=ipopt_s.median / loop_period.median,
        feedback_median_s=float(np.median(fb_loop)),
        target_met=bool(
            loop_speedup >= TARGET_RTI_SPEEDUP and np.median(fb_loop) <= TARGET_FEEDBACK_S
        ),
    )
