"""The comparison tables and path figures of docs/results_nonlinear.md.

Runs the unicycle scenarios (``rover_unicycle_pose_v1``, ``rover_unicycle_lemniscate_v1``) on
the MuJoCo rover as ``rhc-harness compare`` does -- ``ideal``, ``unmodified``, ``corrected``,
``advanced_step``, ``rti`` with the simulated delay -- and ``unmodified`` / ``corrected`` once
more with ``delay_source = "measured"`` (the solve's wall time decides when the plan arrives),
and prints one Markdown table per scenario: the tracking metrics of
:func:`harness.experiment.tracking_run_metrics` in the layout of
:func:`harness.tables.tracking_markdown` (the table ``compare`` writes to
``results_table.md``). Writes ``docs/figures/<scenario>_paths.png``: the paths of the
simulated-delay modes with the reference drawn (:func:`harness.plots.plot_phase`, the run
folder's ``phase`` figure).

Run from the repository root: ``.venv/bin/python examples/nonlinear_comparison.py [--out DIR]``
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from harness import plots, tables
from harness.experiment import compare_scenario, reference_poses, tracking_run_metrics
from harness.scenario import Scenario, apply_overrides, load_scenario, parse_scenario

SCENARIOS = ("rover_unicycle_pose_v1", "rover_unicycle_lemniscate_v1")
SIMULATED = ("ideal", "unmodified", "corrected", "advanced_step", "rti")
MEASURED = ("unmodified", "corrected")
DEFAULT_OUT = Path(__file__).resolve().parent.parent / "docs" / "figures"


def measured(scenario: Scenario) -> Scenario:
    """The scenario with ``controller.delay_source = "measured"``."""
    data = apply_overrides(scenario.resolved(), {"controller.delay_source": "measured"})
    return parse_scenario(data, source=f"{scenario.source} (delay_source = measured)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="folder of the figures")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for name in SCENARIOS:
        scenario = load_scenario(name)
        logs = compare_scenario(scenario, SIMULATED)
        rows = {mode: tracking_run_metrics(scenario, log) for mode, log in logs.items()}
        late = measured(scenario)
        for mode, log in compare_scenario(late, MEASURED).items():
            rows[f"{mode} (measured)"] = tracking_run_metrics(late, log)
        print(f"\n### `{name}`\n")
        print(tables.tracking_markdown(rows))
        path = reference_poses(scenario, np.linspace(0.0, scenario.run.duration, 600))
        fig = plots.plot_phase(logs, i=0, j=1, unit="m", reference=path[:, :2], title=name)
        print(f"figure: {plots.save_png(fig, args.out / f'{name}_paths.png', dpi=110)}")


if __name__ == "__main__":
    main()
