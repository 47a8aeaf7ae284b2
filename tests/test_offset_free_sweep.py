"""The observer modes' metrics in sweep records and summaries (harness.sweeps).

Oracle: the same run done directly (``harness.experiment.run_mode``) and summarised by
``harness.metrics.summarize``; the estimator table's statistics recomputed from the records.
"""

from __future__ import annotations

import numpy as np
import pytest

from harness.experiment import build_setup, run_mode
from harness.metrics import summarize
from harness.scenario import parse_scenario
from harness.sweeps.campaign import ESTIMATOR_METRICS, campaign_report, estimator_table
from harness.sweeps.run import execute_run
from harness.sweeps.spec import load_sweep


@pytest.fixture(scope="module")
def short_sweep():
    """sweep_rover_offset_free_v1 cut to 2 rovers of 4 s: 8 records."""
    spec = load_sweep("sweep_rover_offset_free_v1", {"sweep.samples": 2, "run.duration": 4.0})
    tasks = spec.tasks()
    assert len(tasks) == 8
    return tasks, [execute_run(task) for task in tasks]


def test_records_keep_the_estimator_metrics(short_sweep):
    tasks, records = short_sweep
    assert all(r["status"] == "ok" for r in records)
    for task, rec in zip(tasks, records, strict=True):
        observer = task.mode.endswith("+observer")
        for key in ("g_hat_error_rms", "g_hat_error_rms_tail", "estimation_time_mean"):
            assert (key in rec["metrics"]) == observer, (task.mode, key)
        assert "steady_state_error" in rec["metrics"]
    task, rec = next(
        (t, r) for t, r in zip(tasks, records, strict=True) if t.mode == "ideal+observer"
    )
    scenario = parse_scenario(task.scenario, "task")
    log = run_mode(build_setup(scenario), task.mode, task.seed)
    direct = summarize(log, scenario.ocp.Q_array, scenario.ocp.R_array)
    for key in ("g_hat_error_rms", "g_hat_error_rms_tail", "steady_state_error"):
        assert rec["metrics"][key] == pytest.approx(direct[key], rel=1e-12), key
    assert 0.0 < rec["metrics"]["g_hat_error_rms_tail"] < 0.1  # m/s^2: the friction's 0.035


def test_estimator_table_summarises_the_observer_modes(short_sweep):
    _, records = short_sweep
    rows = estimator_table(records)
    assert {r["mode"] for r in rows} == {"ideal+observer", "corrected+observer"}
    assert {r["metric"] for r in rows} == set(ESTIMATOR_METRICS)
    for row in rows:
        values = [r["metrics"][row["metric"]] for r in records if r["mode"] == row["mode"]]
        assert row["n"] == 2
        assert row["median"] == pytest.approx(np.median(values), rel=1e-12)
        assert row["max"] == max(values)
    text = campaign_report(records, [("ideal+observer", "ideal")], pool=True)
    assert "the disturbance observer, per mode" in text and "g_hat_error_rms_tail" in text
