"""Bench section ``formation``: the N-rover closed loop against the number of rovers.

Rows, one per ``N`` in :data:`FORMATION_NS` (:func:`harness.formation.scaling_rows`): the
distributed linear RHC (line cost and communication graphs, delay 0, no loss) on the N-rover
MuJoCo world, ``loop_duration`` s simulated, no rendering: real-time factor, wall time per
physics step (controller included) and per rover, the controller's time per period, and a bare
``mj_step`` of the same world (the physics floor). ``N = 1`` is the one-rover plant under the
same per-rover LQ. Target: ``N = 16`` at least 5x real time.
"""

from __future__ import annotations

from harness.bench.results import Results

FORMATION_NS = (1, 2, 4, 8, 16, 32)
"""Numbers of rovers of the scaling rows."""
TARGET_N = 16
TARGET_RTF = 5.0


def row_name(n: int) -> str:
    """The row of ``N = n`` rovers."""
    return f"formation distributed closed loop, N = {n} (dt = 0.002 s, h = 0.1 s)"


def bench_formation(cfg: object, res: Results) -> None:
    """Add the scaling rows and the ``N = 16`` real-time target to ``res``."""
    from harness.formation import scaling_rows

    sec = "formation"
    for row in scaling_rows(FORMATION_NS, float(cfg.loop_duration)):
        n = int(row.pop("n_rovers"))
        res.add(sec, row_name(n), None, **row)
    target = res.row(sec, row_name(TARGET_N))
    res.target(
        f"{TARGET_N} rovers, distributed linear RHC closed loop (x real time)",
        float("nan") if target is None else target["rtf"],
        TARGET_RTF,
        ">=",
        "x",
    )
