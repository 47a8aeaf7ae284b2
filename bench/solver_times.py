"""Median solve times of every solver / backend on the thesis double-integrator problem.

Problem: 2D double integrator, T = 5 s, Q = R = I, P = the algebraic Riccati solution,
|u_i| <= 1 (and without bounds for the unconstrained paths), from several initial states.
All solvers run in one process, one after another; the table is printed as Markdown.

    .venv/bin/python bench/solver_times.py [--repeats 30]
"""

from __future__ import annotations

import argparse
import platform

import numpy as np
import scipy.linalg as sla

from rhc.models import double_integrator_2d
from rhc.ocp import OCP
from rhc.solvers import make_solver

INITIAL_STATES = {
    "thesis [5,-1,-6,0]": np.array([5.0, -1.0, -6.0, 0.0]),
    "[6,2,5,-4]": np.array([6.0, 2.0, 5.0, -4.0]),
    "[0.5,0,-0.5,0] (box inactive)": np.array([0.5, 0.0, -0.5, 0.0]),
}


def _cases(boxed: OCP, free: OCP) -> list[tuple[str, OCP, str, dict, bool]]:
    """(label, ocp, solver, settings, is_ipopt)."""
    cases = [
        (f"bspline_flat N=10, QP {b}", boxed, "bspline_flat", {"qp_backend": b}, False)
        for b in ("daqp", "osqp", "qpoases")
    ]
    cases += [
        ("bspline_flat N=10, unconstrained map (no box)", free, "bspline_flat", {}, False),
        ("lq_exact (no box)", free, "lq_exact", {}, False),
        ("transcription N=50 multiple shooting", boxed, "transcription", {}, True),
        ("transcription N=50 collocation", boxed, "transcription", {"method": "collocation"}, True),
    ]
    return cases


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30, help="solves per case (QP paths)")
    args = parser.parse_args()
    model = double_integrator_2d()
    a, b = model.linearize_origin()
    p = sla.solve_continuous_are(a, b, np.eye(4), np.eye(2))
    boxed = OCP(model, 5.0, np.eye(4), np.eye(2), p, u_lb=-np.ones(2), u_ub=np.ones(2))
    free = OCP(model, 5.0, np.eye(4), np.eye(2), p)
    print(f"# {platform.processor() or platform.machine()}, Python {platform.python_version()}")
    header = "| solver | " + " | ".join(INITIAL_STATES) + " |"
    print(header)
    print("|" + "---|" * (len(INITIAL_STATES) + 1))
    for label, ocp, name, settings, is_ipopt in _cases(boxed, free):
        solver = make_solver(name, ocp, settings)
        reps = max(3, args.repeats // 6) if is_ipopt else args.repeats
        cells = []
        for x0 in INITIAL_STATES.values():
            solver.solve(x0)  # first call outside the timing (allocations, caches)
            times, cost = [], float("nan")
            for _ in range(reps):
                plan = solver.solve(x0)
                if not plan.success:
                    raise RuntimeError(f"{label} failed from {x0}: {plan.message}")
                times.append(plan.solve_time)
                cost = plan.cost
            cells.append(f"{1e3 * np.median(times):.3f} ms (J={cost:.3f})")
        print(f"| {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
