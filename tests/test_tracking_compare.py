"""The comparison of the tracking scenarios as a user meets it: ``rhc-harness compare`` prints,
tables and writes the tracking metrics (``harness.metrics.tracking_summary``), and plots the
reference path, for a scenario on the dynamic unicycle; every other scenario keeps its own
output (the CLI, artifact and golden tests guard that byte for byte).

Truth: the metrics of synthetic logs in closed form, and the lemniscate's own formula.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from harness import cli, tables
from harness.artifacts import load_run_folder
from harness.experiment import is_tracking, reference_poses, tracking_run_metrics
from harness.metrics import TRACKING_KEYS, tracking_summary
from harness.plants.base import PlantFailure
from harness.scenario import load_scenario

Q = np.diag([4.0, 2.0, 1.0, 0.5, 0.5])
R = np.diag([0.1, 0.3])


@dataclass
class Log:
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    solve_time: np.ndarray
    deadline_missed: np.ndarray
    info: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)
    failure: object = None


def parked_log(n: int = 101, dt: float = 0.01) -> Log:
    """Parked at ``[0.3, -0.4, 2 pi + 0.25, 0, 0]`` for ``(n - 1) dt`` s with the held input
    ``[1, -0.5]``; the right wheel at the 0.6 N m limit on the first 40 steps."""
    t = dt * np.arange(n)
    x = np.tile([0.3, -0.4, 2 * math.pi + 0.25, 0.0, 0.0], (n, 1))
    torque = np.tile([0.2, -0.1], (n - 1, 1))
    torque[:40, 0] = 0.6
    return Log(
        t=t,
        x=x,
        u=np.tile([1.0, -0.5], (n - 1, 1)),
        solve_time=np.array([0.010, 0.020, 0.030, np.nan, 0.040]),
        deadline_missed=np.array([False, True, False, True, False]),
        info={"correction_time": np.array([1e-4, np.nan, 3e-4, 2e-4, 5e-4])},
        extra={"wheel_torque": torque},
    )


def test_tracking_summary_of_a_parked_log_is_its_closed_form() -> None:
    log = parked_log()
    got = tracking_summary(log, None, Q, R, torque_limit=0.6)
    assert tuple(got) == TRACKING_KEYS
    assert got["tracking_rms"] == pytest.approx(0.5, abs=1e-12)  # |(0.3, -0.4)|
    assert got["final_position_error"] == pytest.approx(0.5, abs=1e-12)
    assert got["lateral_max"] == pytest.approx(0.4, abs=1e-12)  # heading 0: the y error
    assert got["final_heading_error"] == pytest.approx(0.25, abs=1e-12)  # wrapped
    stage = 4 * 0.09 + 2 * 0.16 + (2 * math.pi + 0.25) ** 2 + 0.1 * 1.0 + 0.3 * 0.25
    assert got["tracking_cost"] == pytest.approx(stage * 1.0, rel=1e-12)  # over 1 s
    assert got["torque_saturation_time"] == pytest.approx(0.40, abs=1e-12)
    assert got["solve_time_median"] == pytest.approx(0.025)  # nan ignored
    assert got["solve_time_max"] == pytest.approx(0.040)
    assert got["online_time_median"] == pytest.approx(2.5e-4)
    assert got["deadline_misses"] == 2.0 and got["failed"] == 0.0 and got["t_end"] == 1.0


def test_a_log_without_time_has_no_trajectory_metrics_but_keeps_its_timing() -> None:
    log = parked_log(n=1)
    log.extra = {"wheel_torque": np.zeros((0, 2))}
    log.failure = PlantFailure(0.0, "diverged")
    got = tracking_summary(log, None, Q, R, torque_limit=0.6)
    for key in TRACKING_KEYS[:6]:
        assert math.isnan(got[key]), key
    assert got["solve_time_max"] == pytest.approx(0.040)
    assert got["failed"] == 1.0


def test_the_markdown_row_shows_ms_dashes_and_a_failure() -> None:
    ok = tracking_summary(parked_log(), None, Q, R, 0.6)
    failed = dict(ok, failed=1.0, t_end=3.3)
    text = tables.tracking_markdown({"corrected": ok, "corrected (measured)": failed})
    head, rule, row, bad = text.strip().splitlines()
    assert head.count("|") == rule.count("|") == row.count("|") == bad.count("|") == 11
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[:7] == ["corrected", "0.5000", "0.4000", "0.5000", "0.2500", cells[5], "0.40"]
    assert cells[7] == "25.000 / 38.500 / 40.000"  # ms; p95 of 10..40 ms: 30 + 0.85 * 10
    assert cells[8] == "0.250" and cells[9] == "2"
    bad_cells = [c.strip() for c in bad.strip("|").split("|")]
    assert bad_cells[1] == "failed at 3.3 s" and bad_cells[2:7] == [""] * 5
    assert bad_cells[7] == cells[7]  # the timing of a failed run stays
    no_online = dict(ok, online_time_median=math.nan)
    assert "| - |" in tables.tracking_markdown({"rti": no_online})


def test_only_the_unicycle_scenarios_are_tracking_ones() -> None:
    assert is_tracking(load_scenario("rover_unicycle_lemniscate_v1"))
    assert is_tracking(load_scenario("rover_unicycle_pose_v1"))
    for name in ("thesis_ch4_delay_v1", "rover_ch4_delay_v1"):
        scenario = load_scenario(name)
        assert not is_tracking(scenario)
        assert tracking_run_metrics(scenario, parked_log()) is None
        assert reference_poses(scenario, [0.0]) is None


def test_reference_poses_are_the_lemniscate_of_the_file() -> None:
    scenario = load_scenario("rover_unicycle_lemniscate_v1")  # a = 2 m, one loop in 9 s
    t = np.linspace(0.0, 9.0, 37)
    got = reference_poses(scenario, t)
    s = 2 * math.pi * t / 9.0
    np.testing.assert_allclose(got[:, 0], 2 * np.sin(s), atol=1e-12)
    np.testing.assert_allclose(got[:, 1], 2 * np.sin(s) * np.cos(s), atol=1e-12)
    # the heading is the direction of p' = a om (cos s, cos 2s)
    dx, dy = np.cos(s), np.cos(2 * s)
    np.testing.assert_allclose(np.cos(got[:, 2]), dx / np.hypot(dx, dy), atol=1e-9)
    np.testing.assert_allclose(np.sin(got[:, 2]), dy / np.hypot(dx, dy), atol=1e-9)
    assert np.all(reference_poses(load_scenario("rover_unicycle_pose_v1"), t) == 0.0)


@pytest.fixture(scope="module")
def lemniscate_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("cmp") / "lem"
    argv = ["compare", "rover_unicycle_lemniscate_v1", "--modes", "ideal,rti"]
    argv += ["--set", "run.duration=0.9", "--out", str(out), "--quiet"]
    return out, argv


def test_compare_prints_and_writes_the_tracking_metrics(lemniscate_folder, capsys) -> None:
    out, argv = lemniscate_folder
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    assert "tracking metrics against the reference lemniscate of [ocp.reference]" in printed
    assert "RMS (m)" in printed and "final th (rad)" in printed
    assert "final_state_error" not in printed  # the origin's metrics are not the table
    folder = load_run_folder(out)
    metrics = json.loads((out / "metrics.json").read_text())
    with open(out / "results_table.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["mode", *TRACKING_KEYS]
    for mode, log in folder["logs"].items():
        # the errors against the lemniscate's closed form (a = 2 m, one loop in 9 s)
        s = 2 * math.pi * log.t / 9.0
        ex = log.x[:, 0] - 2 * np.sin(s)
        ey = log.x[:, 1] - 2 * np.sin(s) * np.cos(s)
        dx, dy = np.cos(s), np.cos(2 * s)  # the direction of p'
        lateral = (dx * ey - dy * ex) / np.hypot(dx, dy)
        e2 = ex**2 + ey**2
        rms = math.sqrt(np.sum(0.5 * (e2[1:] + e2[:-1]) * np.diff(log.t)) / log.t[-1])
        got = metrics[mode]
        assert got["tracking_rms"] == pytest.approx(rms, rel=1e-9)
        assert got["lateral_max"] == pytest.approx(np.max(np.abs(lateral)), rel=1e-9)
        assert got["final_position_error"] == pytest.approx(math.sqrt(e2[-1]), rel=1e-9)
        assert got["integrated_cost"] is not None  # summarize's keys stay in metrics.json
        row = next(row for row in rows if row[0] == mode)
        assert float(row[1]) == got["tracking_rms"]
    md = (out / "results_table.md").read_text()
    assert "| mode | tracking RMS (m) |" in md
    assert not (out / "windows.csv").exists()  # windows against the origin: not for tracking
    assert (out / "phase.png").exists()


def _record(mode: str, draw: int, status: str = "ok", **metrics: float) -> dict:
    return {"mode": mode, "seed": 0, "params": {"draw": draw}, "status": status,
            "metrics": metrics}  # fmt: skip


def test_pair_summary_counts_the_paired_wins_and_the_failures() -> None:
    from harness.sweeps.campaign import pair_summary, status_by_mode

    records = [
        _record("unmodified", 0, tracking_rms=2.0, tracking_cost=10.0),
        _record("unmodified", 1, tracking_rms=1.0, tracking_cost=10.0),
        _record("unmodified", 2, tracking_rms=4.0, tracking_cost=8.0),
        _record("rti", 0, tracking_rms=1.0, tracking_cost=12.0),
        _record("rti", 1, tracking_rms=3.0, tracking_cost=5.0),
        _record("rti", 2, "failed", tracking_rms=0.1, tracking_cost=0.1),  # not a pair
    ]
    (row,) = pair_summary(records, [("rti", "unmodified")], ["tracking_rms", "tracking_cost"])
    assert row["n"] == 2
    assert row["tracking_rms wins"] == "1/2" and row["tracking_cost wins"] == "1/2"
    assert row["tracking_rms a/b"] == pytest.approx(np.median([0.5, 3.0]))
    assert row["tracking_cost a/b"] == pytest.approx(np.median([1.2, 0.5]))
    by_mode = {r["mode"]: r for r in status_by_mode(records, ["tracking_rms"])}
    assert (by_mode["rti"]["ok"], by_mode["rti"]["failed"]) == (2, 1)
    assert by_mode["rti"]["tracking_rms median"] == pytest.approx(2.0)  # ok runs only
