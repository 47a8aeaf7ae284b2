"""The report pages: what they show is what the run folder holds, text is escaped, and the
commands (``report``, ``--report``, ``sweep --report``, ``bench --html``) write them.

Truth comes from outside the page code: ``metrics.json`` and the ``.npz`` logs (written by
:mod:`harness.artifacts`), the sweep's own records, and closed-form target margins. The
browser checks (scripts run, images load, video plays, sorting) are in
``tests/test_browser_report.py``.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from harness.cli import main
from harness.report import html
from harness.report.bench_page import target_margin
from harness.report.cli import after_run
from harness.report.run_page import best_cells, reproduce_command
from harness.runner import RunLog
from tests.report_data import (
    HOSTILE,
    SHORT_DURATION,
    SHORT_MODES,
    SWEEP_MODES,
    SWEEP_SEEDS,
    bench_result,
    compare_folder,
    parse_page,
    short_scenario,
    sweep_folder,
)


@pytest.fixture(scope="module")
def compare_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return compare_folder(tmp_path_factory.mktemp("report_compare"), "--report")


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return sweep_folder(tmp_path_factory.mktemp("report_sweep"), "--report")


def _page(folder: Path) -> str:
    return (folder / "report.html").read_text(encoding="utf-8")


def _table_with(page: str, *headers: str) -> list[list[tuple[str, str]]]:
    """The first table whose header row starts with ``headers``."""
    for t in parse_page(page).tables:
        if t and [c for c, _ in t[0][: len(headers)]] == list(headers):
            return t
    raise AssertionError(f"no table whose headers start with {headers}")


# ------------------------------------------------------------------------- helpers


def test_escaping_and_json_blocks_cannot_break_out() -> None:
    assert html.esc(HOSTILE) == (
        "probe &lt;script&gt;document.title = &quot;pwned&quot;&lt;/script&gt; &amp; "
        "&lt;b&gt;bold&lt;/b&gt;"
    )
    payload = {"d": "</script><script>alert(1)</script>", "x": [1.0, math.nan, math.inf]}
    block = html.json_block("b", payload)
    inner = block.removeprefix('<script type="application/json" id="b">').removesuffix("</script>")
    assert "<" not in inner and ">" not in inner  # nothing can close the block
    assert json.loads(inner) == {"d": payload["d"], "x": [1.0, None, None]}


def test_best_cells_mark_the_extreme_by_the_metric_direction() -> None:
    names = ["final_state_error", "real_time_factor", "g_norm_max", "iae_total", "ise", "cost"]
    values = [
        [0.3, 0.1, 0.2],
        [10.0, 30.0, 20.0],  # larger is better
        [1.0, 2.0, 3.0],  # descriptive: not ranked
        [5.0, 4.0, 4.0],  # a tie: both best
        [math.nan, 3.0, 4.0],  # nan is never best
        [5.0, 5.0, 5.0],  # all equal: nothing to mark
    ]
    assert best_cells(names, values) == {0: {1}, 1: {1}, 3: {1, 2}, 4: {1}}


def test_target_margins_are_the_ratio_to_the_limit() -> None:
    targets = bench_result()["targets"]
    # 100 x against >= 50 x; 500 x against >= 1000 x; 20 us against <= 50 us
    assert [target_margin(t) for t in targets] == pytest.approx([2.0, 0.5, 2.5])


# ------------------------------------------------------------------------- run page


def test_compare_report_shows_the_description_as_text(compare_dir: Path) -> None:
    page = _page(compare_dir)
    shown, raw = html.esc(HOSTILE) in page, HOSTILE in page or "<b>bold" in page
    assert shown and not raw
    parsed = parse_page(page)
    # nothing is fetched from elsewhere: every src / href is a relative path or an anchor
    remote = [u for u in parsed.urls if ":" in u.split("/")[0] or u.startswith("//")]
    assert remote == []
    # two scripts run (plotly.js, the page's own); the rest are inert JSON blocks
    assert parsed.scripts.count(None) == 2
    assert set(parsed.scripts) == {None, "application/json"}


def test_compare_metrics_table_marks_the_best_of_metrics_json(compare_dir: Path) -> None:
    metrics = json.loads((compare_dir / "metrics.json").read_text())
    rows = {r[0][0]: r for r in _table_with(_page(compare_dir), "metric")[1:]}
    for name, pick in (
        ("final_state_error", min),
        ("integrated_cost", min),
        ("real_time_factor", max),
    ):
        values = {m: metrics[m][name] for m in SHORT_MODES}
        best = pick(values.values())
        marked = {SHORT_MODES[j - 1] for j, (_, cls) in enumerate(rows[name]) if cls == "best"}
        assert marked == {m for m, v in values.items() if v == best}, name


def test_compare_histories_hold_the_logged_trajectories(compare_dir: Path) -> None:
    data = json.loads(parse_page(_page(compare_dir)).blocks["histories-data"])
    assert data["modes"] == list(SHORT_MODES)
    logs = {m: RunLog.load_npz(compare_dir / f"trajectories_{m}.npz") for m in SHORT_MODES}
    titles = [s["title"] for s in data["signals"]]
    first = logs[SHORT_MODES[0]]
    used_g = [
        i
        for i in range(first.extra["g"].shape[1])
        if any(np.abs(log.extra["g"][:, i]).max() > 0 for log in logs.values())
    ]
    assert len(titles) == first.x.shape[1] + first.u.shape[1] + len(used_g) + 1  # + |du|
    assert titles[-1].startswith("correction")
    for k in range(len(first.state_names)):
        for i, mode in enumerate(SHORT_MODES):
            s = data["signals"][k]["series"][i]
            # 301 samples (3 s at dt = 0.01) are under the stride limit: every sample, 6 digits
            np.testing.assert_allclose(s["t"], logs[mode].t, rtol=1e-6)
            np.testing.assert_allclose(s["y"], logs[mode].x[:, k], rtol=1e-5, atol=1e-12)
    x0 = [data["signals"][k]["series"][0]["y"][0] for k in range(4)]
    assert x0 == [6.0, 2.0, 5.0, -4.0]  # the scenario's initial state
    assert data["signals"][0]["series"][0]["t"][-1] == SHORT_DURATION


def test_compare_timing_table_agrees_with_metrics_json(compare_dir: Path) -> None:
    metrics = json.loads((compare_dir / "metrics.json").read_text())
    rows = {
        r[0][0]: [c for c, _ in r] for r in _table_with(_page(compare_dir), "mode", "periods")[1:]
    }
    for mode in SHORT_MODES:
        row = rows[mode]
        assert int(row[1]) == metrics[mode]["n_periods"]
        assert float(row[3]) == pytest.approx(metrics[mode]["solve_time_median"] * 1e3, rel=1e-3)
        assert int(row[6]) == metrics[mode]["deadline_misses"]
        assert int(row[7]) == metrics[mode]["fallback_count"]


def test_reproduce_command_recomputes_the_folder(compare_dir: Path, tmp_path: Path) -> None:
    scenario = json.loads((compare_dir / "scenario.json").read_text())
    cmd = reproduce_command(compare_dir, scenario, SHORT_MODES)
    shown = html.esc(cmd) in _page(compare_dir)
    assert shown
    argv = shlex.split(cmd)[1:]
    argv[argv.index("--out") + 1] = str(tmp_path / "again")
    assert main([*argv, "--quiet"]) == 0
    old = json.loads((compare_dir / "metrics.json").read_text())
    new = json.loads((tmp_path / "again" / "metrics.json").read_text())
    for mode in SHORT_MODES:  # the ODE plant is deterministic: the same numbers
        for name in ("final_state_error", "integrated_cost", "iae_total"):
            assert new[mode][name] == old[mode][name]


def test_a_failed_run_is_reported_with_its_time_and_cause(tmp_path: Path) -> None:
    path = short_scenario(tmp_path)
    text = path.read_text().replace("[plant]\n", "[plant]\nstate_limit = 6.05\n", 1)
    path.write_text(text)
    out = tmp_path / "failed"
    code = main(["run", str(path), "--mode", "delayed", "--out", str(out), "--quiet", "--report"])
    assert code == 1  # the run failed; the folder and the page are still written
    log = RunLog.load_npz(out / "trajectories_delayed.npz")
    assert log.failure is not None
    failure_rows = _table_with(_page(out), "mode", "time [s]", "cause")[1:]
    assert len(failure_rows) == 1 and failure_rows[0][0][0] == "delayed"
    assert float(failure_rows[0][1][0]) == pytest.approx(log.failure.time, rel=1e-4)
    assert failure_rows[0][2][0] == log.failure.cause


def test_compare_video_turns_the_report_on_and_no_report_off(compare_dir: Path) -> None:
    logs = {m: RunLog.load_npz(compare_dir / f"trajectories_{m}.npz") for m in SHORT_MODES}
    scenario = SimpleNamespace(name="report_probe_v1")
    page = compare_dir / "report.html"
    for report, video, n_logs, written in (
        (None, True, 3, True),  # compare --video: on by default
        (False, True, 3, False),  # --no-report
        (None, False, 3, False),  # compare without --video: off by default
        (None, True, 1, False),  # run --video: off by default
    ):
        page.unlink()
        args = argparse.Namespace(report=report, video=video, video_dir=str(compare_dir))
        chosen = dict(list(logs.items())[:n_logs])
        assert after_run(args, scenario, chosen, compare_dir) == 0
        assert page.is_file() == written, (report, video, n_logs)
        if not written:
            page.write_text("")


# ------------------------------------------------------------------------- sweep page


def test_sweep_page_tables_agree_with_the_records(sweep_dir: Path) -> None:
    records = [json.loads(p.read_text()) for p in sorted((sweep_dir / "runs").glob("*.json"))]
    assert len(records) == SWEEP_SEEDS * len(SWEEP_MODES)
    page = _page(sweep_dir)
    shown, raw = html.esc(HOSTILE) in page, HOSTILE in page
    assert shown and not raw
    runs = _table_with(page, "run")
    assert len(runs) - 1 == len(records)
    head = [c for c, _ in runs[0]]
    assert sum(1 for r in runs[1:] if r[head.index("log")][0] == "npz") == len(records)
    # the paired win count, counted here from the records
    by = {(r["seed"], r["mode"]): r["metrics"]["final_error"] for r in records}
    wins = sum(by[(s, "corrected")] < by[(s, "unmodified")] for s in range(SWEEP_SEEDS))
    table = _table_with(page.split("corrected beats unmodified on final_error", 1)[1], "n", "wins")
    assert (int(table[1][0][0]), int(table[1][1][0])) == (SWEEP_SEEDS, wins)
    assert any((sweep_dir / "plots").glob("campaign_*.png"))


def test_report_command_rewrites_a_sweep_page(sweep_dir: Path, capsys) -> None:
    (sweep_dir / "report.html").unlink()
    assert main(["report", str(sweep_dir)]) == 0
    assert (sweep_dir / "report.html").is_file()
    assert capsys.readouterr().out.strip() == f"wrote {sweep_dir / 'report.html'}"


# ------------------------------------------------------------------------- bench, errors


def test_bench_page_from_a_saved_result(tmp_path: Path) -> None:
    path = tmp_path / "bench.json"
    path.write_text(json.dumps(bench_result()))
    assert main(["report", str(path)]) == 0
    page = (tmp_path / "bench.html").read_text(encoding="utf-8")
    rows = _table_with(page, "result")[1:]
    assert [(r[0][0], r[0][1]) for r in rows] == [
        ("PASS", "pass"),
        ("MISS", "miss"),
        ("PASS", "pass"),
    ]
    charts = json.loads(parse_page(page).blocks["bars-data"])
    margins = next(c for c in charts if c["title"].startswith("every target"))
    assert margins["values"] == pytest.approx([2.0, 0.5, 2.5])
    assert [c["title"] for c in charts][-1] == "solvers: median times"


@pytest.mark.parametrize("what", ["empty folder", "missing", "other json"])
def test_report_of_something_else_is_one_line_exit_2(tmp_path: Path, capsys, what: str) -> None:
    target = {
        "empty folder": tmp_path,
        "missing": tmp_path / "nope",
        "other json": tmp_path / "x.json",
    }[what]
    if what == "other json":
        target.write_text("{}")
    assert main(["report", str(target)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(target) in err[0] and "expected" in err[0]
    assert not (tmp_path / "report.html").exists()


def test_overlay_report_labels_the_runs(compare_dir: Path, tmp_path: Path) -> None:
    scenario = compare_dir.parent / "report_probe_v1.toml"
    out = tmp_path / "overlay"
    runs = [f"{scenario}:unmodified=plain", f"{scenario}:corrected=fixed"]
    assert main(["overlay", *runs, "--out", str(out), "--quiet", "--report"]) == 0
    page = _page(out)
    data = json.loads(parse_page(page).blocks["histories-data"])
    assert data["modes"] == ["plain", "fixed"]
    rows = _table_with(page, "label", "scenario", "mode")[1:]
    assert [(r[0][0], r[2][0]) for r in rows] == [("plain", "unmodified"), ("fixed", "corrected")]
    # the page's command recomputes the same numbers
    cmd = reproduce_command(
        out, json.loads((out / "scenario.json").read_text()), ["plain", "fixed"]
    )
    argv = shlex.split(cmd)[1:]
    argv[argv.index("--out") + 1] = str(tmp_path / "again")
    assert main([*argv, "--quiet"]) == 0
    old = json.loads((out / "metrics.json").read_text())
    new = json.loads((tmp_path / "again" / "metrics.json").read_text())
    assert [new[k]["integrated_cost"] for k in ("plain", "fixed")] == [
        old[k]["integrated_cost"] for k in ("plain", "fixed")
    ]


def test_a_report_that_cannot_be_written_is_one_line_and_exit_1(tmp_path: Path, capsys) -> None:
    args = argparse.Namespace(report=True, video=False, video_dir=str(tmp_path))
    assert after_run(args, SimpleNamespace(name="x"), {}, tmp_path) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(tmp_path) in err[0] and "the folder is complete" in err[0]


def test_a_tracking_run_titles_its_results_table_as_tracking(tmp_path: Path) -> None:
    """The unicycle scenarios' results table holds the tracking metrics (not a tail window),
    and the page names it so; the thesis scenarios keep the tail-window title."""
    out = tmp_path / "pose"
    code = main(
        [
            "run",
            "rover_unicycle_pose_v1",
            "--set",
            'controller.modes=["rti"]',
            "--set",
            "run.duration=0.3",
            "--out",
            str(out),
            "--report",
        ]
    )
    assert code == 0
    page = _page(out)
    header = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert "tracking_rms" in header["rti"]
    assert "Tracking against the reference (results_table.csv)" in page
    assert "Tail window" not in page
