"""The package's layers hold: ruff's banned-import rule (TID251) refuses an import across them.

``rhc/`` (the control library) imports neither ``harness`` nor a physics engine; the core
modules of ``harness`` import none of the leaf packages ``harness.sweeps``, ``harness.video``,
``harness.bench``, ``harness.report`` (only ``harness/cli.py`` and the leaves do). Probe sources
are linted as if they stood at a path in the tree (``--stdin-filename``), so nothing is written
into it.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import skip_or_fail_in_ci

ROOT = Path(__file__).resolve().parents[1]


def _ruff() -> list[str]:
    exe = Path(sys.executable).with_name("ruff")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("ruff")
    if found is None:
        skip_or_fail_in_ci("ruff is not installed (it is part of the 'test' extra)")
    return [found]


def _lint(source: str, as_path: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*_ruff(), "check", "--select", "TID251", "--stdin-filename", as_path, "-"],
        input=source,
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=False,
    )


def test_the_tree_is_ruff_clean() -> None:
    done = subprocess.run(
        [*_ruff(), "check", "."], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert done.returncode == 0, done.stdout + done.stderr


@pytest.mark.parametrize(
    ("as_path", "source", "banned"),
    [
        ("rhc/_probe.py", "import harness.scenario\n", "harness"),
        ("rhc/solvers/_probe.py", "from harness.plants import base\n", "harness"),
        ("rhc/_probe.py", "import mujoco\n", "mujoco"),
        ("harness/experiment.py", "from harness.sweeps.run import run_sweep\n", "harness.sweeps"),
        ("harness/plants/_probe.py", "import harness.video.compose\n", "harness.video"),
        ("harness/runner.py", "def f():\n    from harness.bench import suite\n", "harness.bench"),
        ("harness/artifacts.py", "from harness.report import run_page\n", "harness.report"),
    ],
)
def test_an_import_across_a_layer_is_refused(as_path: str, source: str, banned: str) -> None:
    done = _lint(source, as_path)
    assert done.returncode == 1, done.stdout + done.stderr
    assert f"`{banned}` is banned" in done.stdout


@pytest.mark.parametrize(
    ("as_path", "source"),
    [
        ("harness/cli.py", "from harness.sweeps import cli\n"),
        ("harness/bench/_probe.py", "from harness.video import compose\n"),
        ("harness/sweeps/_probe.py", "from harness.experiment import run_mode\n"),
        ("harness/report/_probe.py", "from harness.sweeps.records import load_records\n"),
        ("harness/sweeps/cli.py", "from harness.report.cli import after_sweep\n"),
        ("tests/_probe.py", "from harness.sweeps import run\n"),
    ],
)
def test_an_import_along_the_layers_is_allowed(as_path: str, source: str) -> None:
    done = _lint(source, as_path)
    assert done.returncode == 0, done.stdout + done.stderr
