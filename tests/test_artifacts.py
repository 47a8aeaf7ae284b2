"""Run folders: contents, round trips, refusal, atomicity under failure midway."""

from __future__ import annotations

import csv
import json
import math
import os
import tomllib

import numpy as np
import pytest
from matplotlib.figure import Figure

from harness import figure_writing
from harness.artifacts import (
    FORMAT,
    OutputError,
    OutputRefused,
    check_output_folder,
    load_run_folder,
    pid_alive,
    tool_folder_kind,
    write_run_folder,
)
from harness.metrics import summarize
from harness.plants.disturbances import make_disturbance
from harness.plants.ode import Params, build
from harness.runner import logs_equal, run_closed_loop
from rhc.controller import ControlDecision
from rhc.models import double_integrator_2d

SCENARIO = {
    "name": "unit_v1",
    "plant": {"kind": "ode", "dt": 0.01},
    "controller": {"modes": ["a", "b"], "period": 0.1},
    "ocp": {"Q": [[1.0, 0.0], [0.0, 1.0]], "u_lb": [-1.0, -1.0]},
    "disturbance": [{"kind": "uniform_random", "amp": 1.0}],
    "run": {"x0": [5.0, -1.0, -6.0, 0.0], "duration": 1.0, "seeds": [3]},
    "note": None,
}


class _Gain:
    period = 0.1

    def __init__(self, mode: str, k: float) -> None:
        self.mode, self.k = mode, k

    def reset(self) -> None:
        pass

    def decide(self, k, t, x):
        u = -self.k * np.array([x[0] + 1.7 * x[1], x[2] + 1.7 * x[3]])
        return ControlDecision(schedule=lambda tau: u, info={"dx0_norm": float(k)})


@pytest.fixture(scope="module")
def logs():
    out = {}
    for mode, k in (("a", 1.0), ("b", 0.5)):
        plant = build(Params(), double_integrator_2d(), make_disturbance("uniform_random"))
        x0 = np.array([5.0, -1.0, -6.0, 0.0])
        out[mode] = run_closed_loop(plant, _Gain(mode, k), x0, 1.0, np.random.default_rng(3))
    return out


def _metrics(logs):
    return {m: summarize(log, np.eye(4), np.eye(2)) for m, log in logs.items()}


def _figure() -> Figure:
    fig = Figure(figsize=(2, 2))
    fig.subplots().plot([0, 1], [1, 0])
    return fig


class _ExplodingFigure:
    """Stands in for a Figure whose rendering fails midway through the folder."""

    def __init__(self, exc: BaseException) -> None:
        self.exc = exc

    def savefig(self, *args, **kwargs):
        raise self.exc


def _siblings(path):
    return sorted(p.name for p in path.parent.iterdir() if p.name != path.name)


def test_folder_contents_round_trip(tmp_path, logs) -> None:
    out = tmp_path / "runs" / "r1"
    metrics = _metrics(logs)
    got = write_run_folder(out, SCENARIO, logs, metrics, {"norm": _figure()})
    assert got == out
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(
        [
            "scenario.toml", "scenario.json", "metrics.json", "manifest.json", "norm.png",
            "trajectories_a.npz", "trajectories_b.npz", "steps_a.csv", "steps_b.csv",
        ]
    )  # fmt: skip
    expected = {k: v for k, v in SCENARIO.items() if v is not None}  # TOML has no null
    assert tomllib.loads((out / "scenario.toml").read_text()) == expected
    assert json.loads((out / "scenario.json").read_text()) == SCENARIO
    back = load_run_folder(out)
    assert back["manifest"]["format"] == FORMAT and back["manifest"]["modes"] == ["a", "b"]
    for mode in logs:
        assert logs_equal(back["logs"][mode], logs[mode])
        assert np.array_equal(back["logs"][mode].x, logs[mode].x)
    # metrics: finite values exact through JSON, nan (no solve times here) -> null -> nan
    assert back["metrics"]["a"]["final_state_error"] == metrics["a"]["final_state_error"]
    assert math.isnan(metrics["a"]["solve_time_median"])
    assert math.isnan(back["metrics"]["a"]["solve_time_median"])
    assert "NaN" not in (out / "metrics.json").read_text()
    with open(out / "steps_b.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert len(rows) == 1 + logs["b"].n_periods and rows[0][-1] == "dx0_norm"
    assert (out / "norm.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert _siblings(out) == []  # no temporary folders left behind


def _previous_run(out, logs):
    """A run folder of this tool at ``out`` with a marker file added to it."""
    write_run_folder(out, SCENARIO, {"a": logs["a"]}, {}, {})
    (out / "keep.txt").write_text("previous")


def test_existing_folder_is_refused_without_force(tmp_path, logs) -> None:
    out = tmp_path / "r"
    _previous_run(out, logs)
    with pytest.raises(FileExistsError, match="exists; pass force=True"):
        write_run_folder(out, SCENARIO, logs, {}, {})
    assert (out / "keep.txt").read_text() == "previous"


def test_force_replaces_only_after_completion(tmp_path, logs) -> None:
    out = tmp_path / "r"
    _previous_run(out, logs)
    write_run_folder(out, SCENARIO, logs, _metrics(logs), {}, force=True)
    assert not (out / "keep.txt").exists() and (out / "trajectories_b.npz").exists()
    assert _siblings(out) == []


@pytest.mark.parametrize("force", [False, True])
def test_a_folder_this_tool_did_not_make_is_never_replaced(tmp_path, logs, force) -> None:
    out = tmp_path / "precious"
    out.mkdir()
    (out / "thesis.tex").write_text("\\documentclass{book}")
    with pytest.raises(OutputRefused, match=r"refusing to replace .*precious: it holds no "):
        write_run_folder(out, SCENARIO, logs, {}, {}, force=force)
    assert (out / "thesis.tex").read_text() == "\\documentclass{book}"
    assert _siblings(out) == []
    # a manifest.json that is not this tool's does not make the folder replaceable either
    (out / "manifest.json").write_text('{"format": "someone-else/1"}')
    with pytest.raises(OutputRefused):
        write_run_folder(out, SCENARIO, logs, {}, {}, force=True)
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json", "thesis.tex"]


def test_an_empty_folder_and_a_sweep_folder_are_replaceable(tmp_path, logs) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    write_run_folder(empty, SCENARIO, logs, {}, {}, force=True)
    assert tool_folder_kind(empty) == "run"
    sweep = tmp_path / "sweep"
    sweep.mkdir()
    manifest = {"format": 1, "fingerprint": "ab", "points": [{}], "seeds": [0]}
    (sweep / "manifest.json").write_text(json.dumps(manifest))
    assert tool_folder_kind(sweep) == "sweep"
    write_run_folder(sweep, SCENARIO, logs, {}, {}, force=True)
    assert tool_folder_kind(sweep) == "run"


def test_stale_leftovers_of_a_killed_writer_are_cleaned(tmp_path, logs) -> None:
    dead = _dead_pid()
    out = tmp_path / "r1"
    tmp = tmp_path / f"r1.tmp-{dead}"
    tmp.mkdir()
    (tmp / "scenario.toml").write_text("half")
    old = tmp_path / f"r1.old-{dead}"  # the previous result, moved aside when the writer died
    _previous_run(old, logs)
    with pytest.raises(FileExistsError):  # cleans up first: the previous result is put back
        check_output_folder(out, force=False)
    assert not tmp.exists() and not old.exists()
    assert (out / "keep.txt").read_text() == "previous"
    other = tmp_path / f"r10.tmp-{dead}"  # another target's leftover is not touched
    other.mkdir()
    write_run_folder(out, SCENARIO, logs, {}, {}, force=True)
    assert _siblings(out) == [other.name]


def _dead_pid() -> int:
    """The id of a process that has exited (and been reaped)."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], check=True,
                          capture_output=True, text=True)  # fmt: skip
    pid = int(proc.stdout)
    assert not pid_alive(pid)
    return pid


def test_disk_full_while_writing_is_one_output_error(tmp_path, logs, monkeypatch) -> None:
    out = tmp_path / "r"
    _previous_run(out, logs)

    def full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez_compressed", full)  # zipfile's write inside RunLog.save_npz
    with pytest.raises(OutputError) as err:
        write_run_folder(out, SCENARIO, logs, {}, {}, force=True)
    message = str(err.value)
    assert message == (
        f"cannot write run folder {out} (trajectories_a.npz): [Errno 28] No space left on "
        "device; the previous folder is kept"
    )
    assert (out / "keep.txt").read_text() == "previous" and _siblings(out) == []


@pytest.mark.parametrize("exc", [RuntimeError("render failed"), KeyboardInterrupt()])
def test_failure_midway_leaves_no_partial_folder(tmp_path, logs, exc) -> None:
    out = tmp_path / "r"
    figures = {"ok": _figure(), "bad": _ExplodingFigure(exc)}
    with pytest.raises(type(exc)):
        write_run_folder(out, SCENARIO, logs, _metrics(logs), figures)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # the temporary sibling is gone too


def test_failure_midway_with_force_keeps_the_old_folder(tmp_path, logs) -> None:
    out = tmp_path / "r"
    _previous_run(out, logs)
    with pytest.raises(RuntimeError, match="render failed"):
        write_run_folder(
            out, SCENARIO, logs, {}, {"bad": _ExplodingFigure(RuntimeError("render failed"))},
            force=True,
        )  # fmt: skip
    assert (out / "keep.txt").read_text() == "previous"
    assert _siblings(out) == []


def test_names_are_validated(tmp_path, logs) -> None:
    with pytest.raises(ValueError, match="mode name '../x' cannot be used in a file name"):
        write_run_folder(tmp_path / "r", SCENARIO, {"../x": logs["a"]}, {}, {})
    with pytest.raises(ValueError, match="metrics given for mode"):
        write_run_folder(tmp_path / "r", SCENARIO, {"a": logs["a"]}, {"zz": {}}, {})
    assert not (tmp_path / "r").exists()


# ------------------------------------------------------------------ figures drawn on two cores
class _ChildFailingFigure:
    """A figure that draws in the parent and fails in a forked child (``exc``)."""

    def __init__(self, exc: BaseException) -> None:
        self.exc, self.parent = exc, os.getpid()
        self.fig = _figure()

    def savefig(self, *args, **kwargs):
        if os.getpid() != self.parent:
            raise self.exc
        return self.fig.savefig(*args, **kwargs)


def _many_figures(n: int = 6) -> dict:
    out = {}
    for i in range(n):
        fig = Figure(figsize=(3, 2))
        ax = fig.subplots()
        ax.plot(np.linspace(0, 1, 50), np.sin(np.linspace(0, 1, 50) * (i + 1)))
        ax.set_title(f"figure {i}")
        out[f"f{i}"] = fig
    return out


@pytest.fixture
def forking_allowed(monkeypatch):
    """The figure fork allowed although an earlier test of this pytest process may have left
    an idle thread (Dask's offload thread lives as long as the process): these tests check the
    drawing in a child; when a fork is safe is tested in a fresh process
    (``tests/test_sweep.py``, ``harness.forking.fork_is_safe``)."""
    monkeypatch.setattr(figure_writing, "fork_is_safe", lambda: True)


def test_figures_drawn_by_a_child_are_the_bytes_drawn_here(
    tmp_path, logs, monkeypatch, forking_allowed
) -> None:
    assert figure_writing.can_fork()  # Linux, 2 CPUs: the forked path runs
    forks = []
    real_fork = os.fork

    def counting_fork():
        forks.append(1)
        return real_fork()

    monkeypatch.setattr(os, "fork", counting_fork)
    figures = _many_figures()
    two = write_run_folder(tmp_path / "two", SCENARIO, logs, _metrics(logs), figures)
    assert forks == [1]
    monkeypatch.setattr(figure_writing, "can_fork", lambda: False)
    one = write_run_folder(tmp_path / "one", SCENARIO, logs, _metrics(logs), figures)
    assert forks == [1]  # the serial path forks nothing
    names = sorted(p.name for p in two.iterdir())
    assert names == sorted(p.name for p in one.iterdir())
    for name in names:
        if name.endswith(".png"):
            assert (two / name).read_bytes() == (one / name).read_bytes(), name
    assert json.loads((two / "manifest.json").read_text()) == json.loads(
        (one / "manifest.json").read_text()
    )


@pytest.mark.parametrize(
    ("exc", "raised", "text"),
    [
        (OSError(28, "No space left on device"), OutputError, "(f3.png): [Errno 28] No space"),
        (ValueError("bad limits"), RuntimeError, "ValueError: bad limits (drawing f3.png)"),
    ],
)
def test_a_figure_failing_in_the_child_is_one_error_naming_it(
    tmp_path, logs, exc, raised, text, monkeypatch, forking_allowed
) -> None:
    children = []
    real_fork = os.fork

    def recording_fork():
        pid = real_fork()
        if pid:
            children.append(pid)
        return pid

    monkeypatch.setattr(os, "fork", recording_fork)
    figures = _many_figures()
    figures["f3"] = _ChildFailingFigure(exc)  # every second figure is the child's: f1, f3, f5
    out = tmp_path / "r"
    with pytest.raises(raised) as err:
        write_run_folder(out, SCENARIO, logs, _metrics(logs), figures)
    assert text in str(err.value)
    assert list(tmp_path.iterdir()) == []  # no folder, no temporary sibling
    assert len(children) == 1
    with pytest.raises(ChildProcessError):  # the child was waited for: no zombie left
        os.waitpid(children[0], os.WNOHANG)
