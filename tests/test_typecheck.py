"""The control library ``rhc/`` type-checks cleanly under mypy (config in pyproject.toml)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

mypy_api = pytest.importorskip(
    "mypy.api", reason="mypy is not installed (it is part of the 'test' extra)"
)

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "pyproject.toml"


def _run_mypy(target: Path) -> tuple[str, str, int]:
    """mypy on ``target`` with the project's configuration: (report, errors, exit status)."""
    return mypy_api.run(["--config-file", str(CONFIG), str(target)])


def test_rhc_is_type_clean() -> None:
    report, errors, status = _run_mypy(ROOT / "rhc")
    assert status == 0, f"mypy found problems in rhc/:\n{report}{errors}"
    # every module of the package was checked, not a subset that happened to be found
    n_modules = len(list((ROOT / "rhc").rglob("*.py")))
    match = re.search(r"no issues found in (\d+) source files?", report)
    assert match is not None, f"unexpected mypy report:\n{report}{errors}"
    assert int(match.group(1)) == n_modules, report


def test_mypy_reports_a_known_error(tmp_path: Path) -> None:
    # the check above can fail: the same call flags a deliberate type error
    bad = tmp_path / "bad_module.py"
    bad.write_text("import numpy as np\n\nx: int = np.zeros(3)\n")
    report, errors, status = _run_mypy(bad)
    assert status == 1, f"{report}{errors}"
    assert "Incompatible types in assignment" in report
    assert "bad_module.py:3:" in report
