"""Faults and resources, driven through the command line as a user meets them.

Every case asserts the exit code, the one-line message on stderr (no traceback) and that
nothing already computed is lost: a user's folder, a previous run folder, finished sweep
records.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import time
import tomllib
import zipfile
from pathlib import Path

import numpy as np
import pytest

import rhc.solvers
from harness import cli
from harness.artifacts import load_run_folder, tool_folder_kind
from harness.sweeps import records
from harness.sweeps import run as sw
from harness.sweeps import spec as sweep_spec
from rhc.plan import SolveStatus, failed_plan

REPO = Path(__file__).resolve().parents[1]
RHC_HARNESS = REPO / ".venv" / "bin" / "rhc-harness"
LIBRARY_CH4 = REPO / "harness" / "scenarios" / "thesis_ch4_delay_v1.toml"
SUBPROCESS_TIMEOUT = 300  # s; a hang guard only, never a performance threshold
DIVERGE_DT = 0.01  # s, the library scenario's plant step


def _case(tmp_path: Path, duration: float = 1.0, name: str = "case.toml") -> Path:
    """The library's ``thesis_ch4_delay_v1`` (T = 5 s, h = 0.5 s) shortened to ``duration`` s."""
    text = LIBRARY_CH4.read_text().replace("duration = 20.0", f"duration = {duration}")
    path = tmp_path / name
    path.write_text(text)
    return path


def _diverging(tmp_path: Path) -> Path:
    """A scenario whose ODE state leaves ``state_limit`` (1e6) on the very first step."""
    text = LIBRARY_CH4.read_text()
    start, end = text.index("[[disturbance]]"), text.index("[run]")
    text = (
        text[:start] + '[[disturbance]]\nkind = "constant"\nvalue = [0.0, 1e12, 0.0, 0.0]\n\n'
    ) + text[end:].replace("duration = 20.0", "duration = 2.0")
    path = tmp_path / "diverge.toml"
    path.write_text(text)
    return path


def _one_line(err: str) -> str:
    """The single error line on stderr (progress output aside); fails on a traceback."""
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if "error:" in ln]
    assert len(lines) == 1, err
    return lines[0]


def _main(capsys, *args: str) -> tuple[int, str, str]:
    code = cli.main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def _previous_run(tmp_path: Path, capsys, out: str = "prev") -> Path:
    """A finished run folder of this tool, with a marker file."""
    case = _case(tmp_path, duration=0.5, name="prev.toml")
    code, _, _ = _main(capsys, "run", str(case), "--mode", "ideal", "--out", out, "--quiet")
    assert code == 0
    folder = Path(out)
    (folder / "marker.txt").write_text("computed before")
    return folder


# ------------------------------------------------------------------------------ --force / --out


@pytest.mark.parametrize("force", [False, True])
def test_force_never_deletes_a_folder_this_tool_did_not_make(tmp_path, capsys, monkeypatch, force):
    monkeypatch.chdir(tmp_path)
    case = _case(tmp_path)
    precious = tmp_path / "precious"
    precious.mkdir()
    (precious / "thesis.tex").write_text("\\chapter{One}")
    args = ["run", str(case), "--out", "precious", "--quiet"] + (["--force"] if force else [])
    code, out, err = _main(capsys, *args)
    assert code == 2
    line = _one_line(err)
    assert line.startswith("rhc-harness: error: refusing to replace precious: it holds no ")
    assert "1 entry: thesis.tex" in line
    assert "running" not in err  # refused before anything was simulated
    assert (precious / "thesis.tex").read_text() == "\\chapter{One}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["case.toml", "precious"]


def test_force_replaces_a_run_folder_of_this_tool(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    prev = _previous_run(tmp_path, capsys)
    case = _case(tmp_path)
    code, _, _ = _main(capsys, "run", str(case), "--mode", "ideal", "--out", "prev", "--force")
    assert code == 0
    assert not (prev / "marker.txt").exists() and tool_folder_kind(prev) == "run"
    assert load_run_folder(prev)["logs"]["ideal"].t_end == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("out", "expected"),
    [
        (".", "output folder '.' names an existing directory itself"),
        ("..", "output folder '..' names an existing directory itself"),
        ("notes.txt", "output folder notes.txt is an existing file, not a folder"),
        ("notes.txt/run", "output folder notes.txt/run: notes.txt is a file, not a folder"),
    ],
)
def test_unusable_out_paths_are_one_line_errors(tmp_path, capsys, monkeypatch, out, expected):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    (work / "notes.txt").write_text("mine")
    case = _case(work)
    for force in ([], ["--force"]):
        code, _, err = _main(capsys, "run", str(case), "--out", out, "--quiet", *force)
        assert code == 2
        assert _one_line(err) == f"rhc-harness: error: {expected}" + (
            "; give a new folder name, e.g. --out runs/my_run" if out in (".", "..") else ""
        )
    assert (work / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in work.iterdir()) == ["case.toml", "notes.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["work"]


def test_overlay_force_refuses_a_users_folder_before_running(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    case = _case(tmp_path)
    (tmp_path / "precious").mkdir()
    (tmp_path / "precious" / "notes.md").write_text("mine")
    code, _, err = _main(
        capsys, "overlay", f"{case}:ideal=a", f"{case}:corrected=b", "--out", "precious", "--force"
    )
    assert code == 2
    assert _one_line(err).startswith("rhc-harness: error: refusing to replace precious")
    assert "running" not in err
    assert (tmp_path / "precious" / "notes.md").read_text() == "mine"


def test_force_refusal_through_the_installed_command(tmp_path):
    case = _case(tmp_path)
    (tmp_path / "precious").mkdir()
    (tmp_path / "precious" / "thesis.tex").write_text("text")
    res = subprocess.run(
        [str(RHC_HARNESS), "compare", str(case), "--out", "precious", "--force"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=SUBPROCESS_TIMEOUT,
    )
    assert res.returncode == 2
    assert _one_line(res.stderr).startswith("rhc-harness: error: refusing to replace precious")
    assert (tmp_path / "precious" / "thesis.tex").read_text() == "text"


# ---------------------------------------------------------------------- a plant failing at t = dt


@pytest.mark.parametrize("command", ["run", "compare"])
def test_plant_failing_on_its_first_step_writes_the_folder_with_the_cause(
    tmp_path, capsys, monkeypatch, command
):
    monkeypatch.chdir(tmp_path)
    case = _diverging(tmp_path)
    code, out, err = _main(capsys, command, str(case), "--out", "d", "--quiet")
    assert code == 1
    assert "Traceback" not in err
    failures = [ln for ln in err.splitlines() if "failed at t = 0.010 s: state diverged" in ln]
    expected_modes = 1 if command == "run" else 4
    assert len(failures) == expected_modes
    folder = load_run_folder(tmp_path / "d")
    for mode, failure in folder["manifest"]["failures"].items():
        assert failure["time"] == pytest.approx(DIVERGE_DT)
        assert failure["cause"].startswith("state diverged")
        log = folder["logs"][mode]
        assert log.failure is not None and len(log.t) == 1  # only x0 is on record
        metrics = folder["metrics"][mode]
        assert metrics["failed"] == 1.0
        assert metrics["final_state_error"] == pytest.approx(9.0)  # |x0| = |(6, 2, 5, -4)|
        assert math.isnan(metrics["integrated_cost"]) and math.isnan(metrics["iae_total"])


# --------------------------------------------------------------------------------- output faults


def _read_only_dir(tmp_path: Path) -> Path:
    """A folder in which no entry can be created (root ignores modes: use /sys there)."""
    if os.geteuid() == 0:
        return Path("/sys")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    return ro


def test_read_only_out_is_found_before_simulating(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    case = _case(tmp_path)
    ro = _read_only_dir(tmp_path)
    target = ro / "rhc-test-run"

    def no_run(*args, **kwargs):
        raise AssertionError("the simulation ran although the output folder is unwritable")

    monkeypatch.setattr("harness.cli.run_scenario", no_run)
    code, _, err = _main(capsys, "run", str(case), "--out", str(target), "--quiet")
    assert code == 1
    line = _one_line(err)
    assert re.fullmatch(
        rf"rhc-harness: error: cannot write output folder {re.escape(str(target))}: "
        rf"{re.escape(str(ro))}: \[Errno (1|13|30)\] .+",
        line,
    ), line
    assert not target.exists()


@pytest.fixture
def disk_full_zip(monkeypatch):
    """zipfile (inside ``numpy.savez_compressed``) raises ENOSPC when a member is opened."""
    real_open = zipfile.ZipFile.open

    def full(self, name, mode="r", *args, **kwargs):
        if mode == "w":
            raise OSError(28, "No space left on device")
        return real_open(self, name, mode, *args, **kwargs)

    monkeypatch.setattr(zipfile.ZipFile, "open", full)


def test_disk_full_while_writing_the_run_folder_keeps_the_previous_one(
    tmp_path, capsys, monkeypatch, request
):
    monkeypatch.chdir(tmp_path)
    prev = _previous_run(tmp_path, capsys)
    request.getfixturevalue("disk_full_zip")
    case = _case(tmp_path)
    code, _, err = _main(capsys, "run", str(case), "--mode", "ideal", "--out", "prev", "--force")
    assert code == 1
    assert _one_line(err) == (
        "rhc-harness: error: cannot write run folder prev (trajectories_ideal.npz): [Errno 28] "
        "No space left on device; the previous folder is kept"
    )
    assert (prev / "marker.txt").read_text() == "computed before"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["case.toml", "prev", "prev.toml"]


def test_disk_full_in_a_new_folder_leaves_no_temp_folder(tmp_path, capsys, monkeypatch, request):
    monkeypatch.chdir(tmp_path)
    request.getfixturevalue("disk_full_zip")
    case = _case(tmp_path)
    code, _, err = _main(capsys, "compare", str(case), "--out", "new", "--quiet")
    assert code == 1
    assert _one_line(err).endswith("[Errno 28] No space left on device; no folder was left")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["case.toml"]


def _dead_pid() -> int:
    proc = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    return int(proc.stdout)


def test_a_killed_writers_temp_folders_are_cleaned_by_the_next_run(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    dead = _dead_pid()
    prev = _previous_run(tmp_path, capsys, out="r1")
    # killed between moving the previous folder aside and renaming the new one in
    os.replace(prev, tmp_path / f"r1.old-{dead}")
    (tmp_path / f"r1.tmp-{dead}").mkdir()
    (tmp_path / f"r1.tmp-{dead}" / "scenario.toml").write_text("")
    case = _case(tmp_path)
    code, _, err = _main(capsys, "run", str(case), "--mode", "ideal", "--out", "r1", "--quiet")
    assert code == 2  # the previous result is back in place, so it is not overwritten
    assert "output folder r1 exists; pass --force" in _one_line(err)
    assert (tmp_path / "r1" / "marker.txt").read_text() == "computed before"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["case.toml", "prev.toml", "r1"]


# ------------------------------------------------------------------------------- sweep faults

SWEEP = """
[sweep]
seeds = 2
[sweep.grid]
"disturbance.0.amp" = [0.2, 0.6]
"""


def _sweep_file(tmp_path: Path) -> Path:
    text = LIBRARY_CH4.read_text().replace("duration = 20.0", "duration = 2.0")
    text = text.replace(
        'modes = ["ideal", "delayed", "unmodified", "corrected"]', 'modes = ["ideal"]'
    )
    path = tmp_path / "tiny_sweep.toml"
    path.write_text(text + SWEEP)
    sweep_spec.load_sweep(path)  # a valid sweep file of 4 runs
    return path


@pytest.fixture
def disk_full_for(monkeypatch):
    """``disk_full_for(pattern)``: ``os.fsync`` of a file whose name matches raises ENOSPC."""
    real_fsync = os.fsync

    def arm(pattern: str) -> None:
        def fsync(fd: int) -> None:
            if re.search(pattern, os.readlink(f"/proc/self/fd/{fd}")):
                raise OSError(28, "No space left on device")
            real_fsync(fd)

        monkeypatch.setattr(os, "fsync", fsync)

    return arm


def test_disk_full_writing_the_sweep_summary(tmp_path, capsys, disk_full_for, monkeypatch):
    path = _sweep_file(tmp_path)
    out = tmp_path / "sw"
    disk_full_for(r"summary\.csv")
    code, _, err = _main(capsys, "sweep", str(path), "--out", str(out), "--workers", "0")
    assert code == 1
    assert _one_line(err) == (
        f"rhc-harness sweep: error: cannot write {out / 'summary.csv'}: [Errno 28] No space "
        "left on device"
    )
    assert len(records.load_records(out)) == 4  # every finished run is kept
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "runs"]  # no temp left
    monkeypatch.undo()
    before = records.load_records(out)
    code, _, _ = _main(capsys, "sweep", str(path), "--out", str(out), "--resume", "--no-plots")
    assert code == 0 and records.load_records(out) == before  # nothing recomputed
    assert (out / "summary.csv").is_file()


def test_disk_full_writing_a_sweep_record_stops_and_keeps_the_others(
    tmp_path, capsys, disk_full_for, monkeypatch
):
    path = _sweep_file(tmp_path)
    out = tmp_path / "sw"
    spec = sweep_spec.load_sweep(path)
    third = spec.tasks()[2].run_id
    disk_full_for(re.escape(f".{third}.json."))
    code, _, err = _main(capsys, "sweep", str(path), "--out", str(out), "--workers", "0")
    assert code == 1
    line = _one_line(err)
    assert line.startswith(
        f"rhc-harness sweep: error: cannot write {out / 'runs' / (third + '.json')}: "
        "[Errno 28] No space left on device; the sweep stopped with 2 finished runs kept"
    )
    assert set(records.load_records(out)) == {t.run_id for t in spec.tasks()[:2]}
    assert [p.name for p in (out / "runs").iterdir() if p.name.startswith(".")] == []
    monkeypatch.undo()
    code, out_text, _ = _main(capsys, "sweep", str(path), "--out", str(out), "--resume")
    assert code == 0 and "2 runs done, 2 already there" in out_text


def test_sweep_resume_removes_a_killed_runs_temp_records(tmp_path, capsys):
    path = _sweep_file(tmp_path)
    out = tmp_path / "sw"
    code, _, _ = _main(capsys, "sweep", str(path), "--out", str(out), "--workers", "0")
    assert code == 0
    dead = _dead_pid()
    junk = [
        out / ".summary.csv.tmp",
        out / f".summary.csv.{dead}.tmp",
        out / "runs" / f".r_0.json.{dead}.tmp",
    ]
    for p in junk:
        p.write_bytes(b"")  # the 0-byte files a killed process leaves
    live = out / "runs" / f".r_1.json.{os.getpid()}.tmp"  # a live writer's is left alone
    live.write_bytes(b"")
    before = records.load_records(out)
    code, _, _ = _main(capsys, "sweep", str(path), "--out", str(out), "--resume", "--no-plots")
    assert code == 0 and records.load_records(out) == before
    assert not any(p.exists() for p in junk) and live.exists()


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--workers", "-1"], "--workers must be 0 (in this process) or more, got -1"),
        (
            ["--scheduler", "notaurl"],
            "--scheduler 'notaurl' is not a dask scheduler address; expected [tcp://]HOST:PORT "
            "with a port in 1..65535, e.g. tcp://10.0.0.5:8786",
        ),
        (["--scheduler", "tcp://10.0.0.5"], "--scheduler 'tcp://10.0.0.5' is not a dask"),
        (["--out", "notes.txt"], "sweep folder notes.txt is an existing file, not a folder"),
        (["--out", "precious"], "sweep folder precious holds files that are not a sweep's"),
    ],
)
def test_bad_sweep_options_are_one_line_errors(tmp_path, capsys, monkeypatch, args, expected):
    monkeypatch.chdir(tmp_path)
    path = _sweep_file(tmp_path)
    (tmp_path / "notes.txt").write_text("mine")
    (tmp_path / "precious").mkdir()
    (tmp_path / "precious" / "thesis.tex").write_text("text")
    code, _, err = _main(capsys, "sweep", str(path), *args)
    assert code == 2
    assert _one_line(err).startswith(f"rhc-harness sweep: error: {expected}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt", "precious", path.name]
    assert sorted(p.name for p in (tmp_path / "precious").iterdir()) == ["thesis.tex"]


def test_sweep_workers_flag_through_the_installed_command(tmp_path):
    path = _sweep_file(tmp_path)
    res = subprocess.run(
        [str(RHC_HARNESS), "sweep", str(path), "--workers", "-1", "--out", "sw"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=SUBPROCESS_TIMEOUT,
    )
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.strip().splitlines() == [
        "rhc-harness sweep: error: --workers must be 0 (in this process) or more, got -1"
    ]
    assert not (tmp_path / "sw").exists()


# --------------------------------------------------------------------------- orphaned workers


def _children(pid: int) -> set[int]:
    """Ids of the live processes whose parent is ``pid`` (from ``/proc/<id>/stat``)."""
    out = set()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.add(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"  # a zombie has exited; only its entry waits to be reaped


def test_killing_the_sweep_parent_leaves_no_orphans(tmp_path):
    path = _sweep_file(tmp_path)
    text = path.read_text().replace("seeds = 2", "seeds = 400")  # 1600 runs: still busy
    path.write_text(text)
    parent = subprocess.Popen(
        [str(RHC_HARNESS), "sweep", str(path), "--workers", "2", "--out", "sw", "--no-plots"],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    children: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        runs = tmp_path / "sw" / "runs"
        while time.monotonic() < deadline:  # workers started and results coming back
            children = _children(parent.pid)
            if len(children) >= 2 and runs.is_dir() and any(runs.glob("*.json")):
                break
            time.sleep(0.2)
        children = _children(parent.pid)
        # the two workers (forked; spawned ones would come with multiprocessing's resource tracker)
        assert len(children) >= 2, children
        finished = len(list(runs.glob("*.json")))
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(_alive(c) for c in children):
            time.sleep(0.1)
        assert [c for c in children if _alive(c)] == []
        assert len(list(runs.glob("*.json"))) >= finished  # finished records are kept
    finally:
        for pid in [parent.pid, *children]:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


# ------------------------------------------------------------- a controller that never succeeds


class _InfeasibleAfterFirst:
    """A built solver whose every solve after the first is ``Infeasible_Problem_Detected``."""

    def __init__(self, solver) -> None:
        self.inner = solver
        self.ocp = solver.ocp
        self.calls = 0

    def solve(self, x0, warm_start=None):
        self.calls += 1
        if self.calls == 1:
            return self.inner.solve(x0, warm_start=warm_start)
        model = self.ocp.model
        return failed_plan(
            model.nx,
            model.nu,
            self.ocp.horizon,
            "scripted",
            "Infeasible_Problem_Detected",
            status=SolveStatus.INFEASIBLE,
        )


@pytest.fixture
def infeasible_after_first(monkeypatch):
    real = rhc.solvers.make_solver

    def make(name, ocp, settings=None):
        return _InfeasibleAfterFirst(real(name, ocp, settings))

    monkeypatch.setattr(rhc.solvers, "make_solver", make)


def test_a_controller_that_never_succeeds_fails_the_run(
    tmp_path, capsys, monkeypatch, infeasible_after_first
):
    monkeypatch.chdir(tmp_path)
    case = _case(tmp_path, duration=10.0)  # T = 5 s, h = 0.5 s
    code, _, err = _main(capsys, "run", str(case), "--mode", "ideal", "--out", "r", "--quiet")
    assert code == 1
    assert _one_line(err) == (
        "rhc-harness: error: run 'ideal' failed at t = 5.000 s: controller failed: no fresh plan "
        "for 5 s, the plan horizon T = 5 s, so the fallback plan ran out; last: solve failed: "
        "infeasible: Infeasible_Problem_Detected"
    )
    folder = load_run_folder(tmp_path / "r")
    log = folder["logs"]["ideal"]
    # periods 0..10 decided; the plant stopped at t = 5 s, where the plan solved at 0 ends
    assert log.n_periods == 11 and log.t_end == pytest.approx(5.0)
    assert list(log.fallback[:1]) == [""] and all(
        f.startswith("solve failed") for f in log.fallback[1:]
    )
    assert folder["manifest"]["failures"]["ideal"]["cause"].startswith("controller failed")
    assert folder["metrics"]["ideal"]["failed"] == 1.0


def test_a_sweep_records_a_never_succeeding_controller_as_failed(tmp_path, infeasible_after_first):
    spec = sweep_spec.load_sweep(_sweep_file(tmp_path))
    sw.clear_setup_cache()  # the scripted solver must be built, and not outlive this test
    try:
        result = sw.run_sweep(spec, tmp_path / "sw", workers=0)
    finally:
        sw.clear_setup_cache()
    assert result.complete and result.failed == 4
    for rec in result.records.values():
        # 2 s runs with h = 0.5 s: at least 3 of the 4 periods had no fresh plan
        assert rec["status"] == "failed"
        assert re.fullmatch(
            r"t = 2 s: controller failed: [34] of 4 periods \((75|100)%\) applied no fresh "
            r"plan, more than 50%; last: solve failed: infeasible: Infeasible_Problem_Detected",
            rec["cause"],
        ), rec["cause"]


def test_library_scenario_is_untouched_by_the_policy(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    case = _case(tmp_path, duration=3.0)
    code, _, err = _main(capsys, "compare", str(case), "--out", "ok", "--quiet")
    assert code == 0 and "error" not in err
    manifest = json.loads((tmp_path / "ok" / "manifest.json").read_text())
    assert set(manifest["failures"].values()) == {None}
    assert tomllib.loads((tmp_path / "ok" / "scenario.toml").read_text())["run"]["duration"] == 3.0
    assert np.isfinite(load_run_folder(tmp_path / "ok")["metrics"]["corrected"]["integrated_cost"])
