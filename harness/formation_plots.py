"""matplotlib figures of formation runs (the PNGs of a formation run folder).

* ``formation_paths``: one panel per mode, every rover's off-axis point path in the plant's
  rover colour from its start (dot) to its end (cross), the slots at the end as rings (and
  their paths dotted when the formation centre moves) and the desired shape's polygon;
* ``formation_error``: the formation error (RMS over rover pairs, m) per period, one line per
  mode;
* ``separation``: the smallest distance between two off-axis points per physics step (m), one
  line per mode, with the scenario's collision-penalty distance when it has one.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from harness.formation_runs import formation_error_series, shape_order, slot_path

MODE_STYLES = {"centralised": "-", "distributed": "--", "distributed_ideal": ":"}
"""Line style per mode in the time-history figures."""


def formation_figures(records: Mapping[str, Any], safe_distance: float = 0.0) -> dict[str, Any]:
    """``name -> Figure`` of the runs ``records`` (mode -> FormationRecord)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from harness.plants.mujoco_formation import rover_colors

    first = next(iter(records.values()))
    n = first.n_rovers
    colors = rover_colors(n)
    slots = slot_path(first.log)[-1]  # where the shape is at the end
    order = list(shape_order(slots))
    order.append(order[0])
    figs: dict[str, Any] = {}

    fig, axes = plt.subplots(1, len(records), figsize=(4.5 * len(records), 4.5), squeeze=False)
    for ax, (mode, rec) in zip(axes[0], records.items(), strict=True):
        ax.plot(slots[order, 0], slots[order, 1], color="0.6", lw=0.8)
        path = slot_path(rec.log)
        for i in range(n):
            if np.ptp(path[:, i], axis=0).max() > 1e-9:  # a moving slot: its path, dotted
                ax.plot(path[:, i, 0], path[:, i, 1], ":", color=colors[i], lw=0.8)
            px, py = rec.x[:, 4 * i], rec.x[:, 4 * i + 2]
            ax.plot(px, py, color=colors[i], lw=1.2)
            ax.plot(px[0], py[0], "o", color=colors[i], ms=4)
            ax.plot(px[-1], py[-1], "x", color=colors[i], ms=6)
            ax.plot(*slots[i], "o", mfc="none", mec=colors[i], ms=10)
        ax.set_title(mode)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    figs["formation_paths"] = fig

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for mode, rec in records.items():
        err = formation_error_series(rec.log.x, rec.log.offsets)
        ax.plot(rec.log.t, err, MODE_STYLES.get(mode, "-"), label=mode)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("formation error [m]")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    figs["formation_error"] = fig

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for mode, rec in records.items():
        sep = rec.log.min_separation
        ax.plot(rec.t[: sep.size], sep[: rec.t.size], MODE_STYLES.get(mode, "-"), label=mode)
    if safe_distance > 0:
        ax.axhline(safe_distance, color="0.5", lw=0.8, label="safe distance")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("min distance between rovers [m]")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    figs["separation"] = fig
    return figs
