"""Figures of docs/results_offset_free.md: each mode with and without the disturbance observer.

For each scenario, one PNG with two panels: the state norm ``|x(t)|`` (log scale) of every
mode, and the observer's estimate ``g_hat`` against the period means of the ``g`` the plant
reports. Run from the repository root::

    python examples/offset_free_figures.py docs/figures \
        [--sweep runs/sweeps/sweep_rover_offset_free_v1]

(about two minutes on two cores: the three rover scenarios and the ch. 4 plant, seed 0). With
``--sweep`` also the sweep's steady-state error against the drawn bearing friction.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from harness.experiment import compare_scenario  # noqa: E402
from harness.scenario import load_scenario  # noqa: E402

SCENARIOS = (
    "rover_offset_free_losses_v1",
    "rover_offset_free_push_v1",
    "rover_offset_free_payload_v1",
    "thesis_ch4_offset_free_v1",
)
MODES = ("ideal", "ideal+observer", "corrected", "corrected+observer")


def period_means(log, column: int) -> np.ndarray:
    """Mean of the plant's ``g`` column over each control period ``(K,)``."""
    g = np.asarray(log.extra["g"], dtype=float)
    n = round(log.period / log.dt)
    k = len(log.t_k)
    return g[: k * n, column].reshape(k, n).mean(axis=1)


def figure(name: str, out: Path) -> Path:
    """Write ``offset_free_<name>.png`` into ``out`` and return its path."""
    scenario = load_scenario(name)
    logs = compare_scenario(scenario, MODES)
    fig, (ax0, ax1) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    for mode, log in logs.items():
        ax0.semilogy(log.t, np.linalg.norm(log.x, axis=1) + 1e-12, label=mode, lw=1.2)
    ax0.set_ylabel("|x| (m, m/s)")
    ax0.set_ylim(1e-5, 20)
    ax0.legend(fontsize=8, ncol=2)
    ax0.set_title(name, fontsize=10)
    log = logs["corrected+observer"]
    g = np.asarray(log.extra["g"])
    cols = (1, 3) if g.shape[1] == 4 else (0, 1)
    for axis, (state, col) in enumerate(zip(("x2", "x4"), cols, strict=True)):
        color = f"C{axis}"
        ax1.step(
            log.t_k,
            period_means(log, col),
            where="post",
            color=color,
            lw=0.9,
            label=f"g on {state}' (period mean, plant)",
        )
        ax1.plot(
            log.t_k,
            log.info[f"g_hat_{state}"],
            "o",
            ms=2.5,
            color=color,
            label=f"estimate g_hat_{state} (corrected+observer)",
        )
    ax1.set_xlabel("t (s)")
    ax1.set_ylabel("m/s^2")
    ax1.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path = out / f"offset_free_{name}.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def sweep_figure(folder: Path, out: Path) -> Path:
    """Steady-state error of every run of the sweep against its drawn Coulomb friction."""
    loaded = [json.loads(p.read_text()) for p in sorted((folder / "runs").glob("*.json"))]
    records = [r for r in loaded if r.get("status") == "ok"]
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for i, mode in enumerate(MODES):
        rs = [r for r in records if r["mode"] == mode]
        f = [r["params"]["plant.params.wheel_frictionloss"] * 1e3 for r in rs]
        ss = [r["metrics"]["steady_state_error"] * 1e3 for r in rs]
        ax.semilogy(f, ss, "os^v"[i], ms=4, alpha=0.7, label=mode, mfc="none" if i % 2 else None)
    ax.axhline(5.0, color="k", lw=0.8, ls="--")
    ax.set_xlabel("Coulomb bearing friction per wheel (mN m)")
    ax.set_ylabel("steady-state error (mm)")
    name = json.loads((folder / "manifest.json").read_text()).get("name", folder.name)
    ax.set_title(f"{name}: {len(records)} runs", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "offset_free_sweep_steady_state_vs_friction.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main(argv: list[str]) -> int:
    """``offset_free_figures.py OUT_DIR [--sweep FOLDER]``."""
    sweep = None
    if "--sweep" in argv:
        i = argv.index("--sweep")
        sweep = Path(argv[i + 1])
        argv = argv[:i] + argv[i + 2 :]
    out = Path(argv[0] if argv else "docs/figures")
    out.mkdir(parents=True, exist_ok=True)
    if sweep is not None:
        print(f"wrote {sweep_figure(sweep, out)}")
    for name in SCENARIOS:
        print(f"wrote {figure(name, out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
