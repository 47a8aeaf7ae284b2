"""Van der Pol optimal control by three methods: shooting, collocation, direct transcription.

Solves ``min 1/2 int_0^5 (x1^2 + x2^2 + u^2) dt`` subject to the controlled Van der Pol
oscillator, ``x(0) = [1, 0]`` and ``x2(5) - x1(5) - 1 = 0``; prints J*, nu, u(0), x(5)
per method and writes ``docs/figures/van_der_pol.png``.

Run from the repository root (with the package installed, ``pip install -e .``, or
``PYTHONPATH=.``): ``.venv/bin/python examples/van_der_pol_tpbvp.py [--out PATH]``
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from rhc.plan import Plan
from rhc.solvers.tpbvp import (
    CollocationTPBVPSolver,
    ShootingTPBVPSolver,
    van_der_pol_problem,
)
from rhc.solvers.transcription import DirectTranscriptionSolver, TranscriptionSettings

X0 = np.array([1.0, 0.0])
DEFAULT_OUT = Path(__file__).resolve().parent.parent / "docs" / "figures" / "van_der_pol.png"


def solve_all() -> dict[str, Plan]:
    """The three plans, keyed by a label."""
    ocp = van_der_pol_problem()
    return {
        "multiple shooting (5 segments)": ShootingTPBVPSolver(ocp).solve(X0),
        "collocation (solve_bvp)": CollocationTPBVPSolver(ocp).solve(X0),
        "direct transcription (Radau, N = 200)": DirectTranscriptionSolver(
            ocp, TranscriptionSettings(n_intervals=200, method="collocation")
        ).solve(X0),
    }


def print_table(plans: dict[str, Plan]) -> None:
    """One row per method: status, J*, nu, u(0), x(5), solve time."""
    print(
        f"{'method':40s} {'status':8s} {'J*':>12s} {'nu':>11s} {'u(0)':>11s} "
        f"{'x1(5)':>11s} {'x2(5)':>11s} {'time/s':>8s}"
    )
    for label, p in plans.items():
        nu = float(np.ravel(p.multipliers["nu"])[0]) if p.multipliers else float("nan")
        print(
            f"{label:40s} {p.status.value:8s} {p.cost:12.8f} {nu:11.7f} {p.u[0, 0]:11.7f} "
            f"{p.x[-1, 0]:11.7f} {p.x[-1, 1]:11.7f} {p.solve_time:8.3f}"
        )


def plot(plans: dict[str, Plan], out: Path) -> None:
    """States, input and costates of every method overlaid."""
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 8.0), sharex=True)
    styles = [dict(lw=2.5, alpha=0.6), dict(lw=1.2, ls="--"), dict(lw=1.0, ls=":")]
    for (label, p), st in zip(plans.items(), styles, strict=True):
        axes[0].plot(p.t, p.x[:, 0], color="C0", **st, label=f"x1, {label}")
        axes[0].plot(p.t, p.x[:, 1], color="C1", **st, label=f"x2, {label}")
        if p.u_interp == "zoh":
            axes[1].step(p.t, p.u[:, 0], where="post", color="C2", **st, label=label)
        else:
            axes[1].plot(p.t, p.u[:, 0], color="C2", **st, label=label)
        if p.lam is not None:
            axes[2].plot(p.t, p.lam[:, 0], color="C3", **st, label=f"lambda1, {label}")
            axes[2].plot(p.t, p.lam[:, 1], color="C4", **st, label=f"lambda2, {label}")
    axes[0].set_ylabel("state (dimensionless)")
    axes[0].set_title("Van der Pol, x(0) = [1, 0], terminal constraint x2(5) - x1(5) = 1")
    axes[1].set_ylabel("input u (dimensionless)")
    axes[2].set_ylabel("costate (cost per unit state)")
    axes[2].set_xlabel("time t (s)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6.5, loc="best")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="PNG path")
    args = parser.parse_args()
    plans = solve_all()
    print_table(plans)
    plot(plans, args.out)
    print(f"figure: {args.out}")


if __name__ == "__main__":
    main()
