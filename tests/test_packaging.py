"""The built wheel holds everything the package needs, and runs from an unrelated folder.

The wheel is built from this checkout (``pip wheel --no-build-isolation``), so its contents are
what ``pip install <checkout>`` installs: the scenario and sweep library, the goldens and the
rover's MJCF are package data resolved with ``importlib.resources``, not files beside a checkout.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA_GLOBS = (
    "harness/scenarios/*.toml",
    "harness/scenarios/sweeps/*.toml",
    "harness/goldens/*.json",
    "harness/plants/mjcf/*.xml",
)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    done = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation"]
        + ["-q", "-w", str(out)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    (path,) = out.glob("rhc_testbed-*.whl")
    return path


def test_the_wheel_holds_the_library_goldens_and_mjcf(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = {p.relative_to(ROOT).as_posix() for g in DATA_GLOBS for p in ROOT.glob(g)}
    assert len(expected) >= 20  # the globs match the real library, not nothing
    missing = sorted(expected - names)
    assert not missing, f"package data missing from the wheel: {missing}"
    assert "harness/plants/mjcf/rover.xml" in names and "rhc/solvers/bspline_flat.py" in names


def test_pyproject_lists_no_package_data_that_does_not_exist() -> None:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    package_data = config["tool"]["setuptools"]["package-data"]
    for package, globs in package_data.items():
        folder = ROOT / package.replace(".", "/")
        for glob in globs:
            assert list(folder.glob(glob)), f"package-data {package}: {glob!r} matches no file"


def test_the_installed_wheel_runs_the_rover_from_an_empty_folder(
    wheel: Path, tmp_path: Path
) -> None:
    target, cwd = tmp_path / "site", tmp_path / "elsewhere"
    cwd.mkdir()
    done = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target)]
        + [str(wheel)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    probe = (
        "import harness, harness.plants.rover_model as rm\n"
        "from harness.experiment import build_setup, run_mode\n"
        "from harness.scenario import load_scenario, parse_scenario\n"
        "s = load_scenario('rover_ch4_delay_v1').resolved()\n"
        "s['run']['duration'] = 0.5\n"
        "log = run_mode(build_setup(parse_scenario(s)), 'corrected', 0)\n"
        "print(harness.__file__)\n"
        "print(rm.ROVER_XML)\n"
        "print(log.failure, len(log.t), log.extra['qpos'].shape)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(target)}
    done = subprocess.run(
        [sys.executable, "-c", probe], cwd=cwd, env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    module_file, xml, summary = done.stdout.splitlines()[-3:]
    assert Path(module_file).is_relative_to(target), module_file  # not this checkout
    assert Path(xml).is_relative_to(target) and Path(xml).is_file()
    assert summary.startswith("None 251 (251, 9)"), summary
    assert list(cwd.iterdir()) == []  # the library run wrote nothing into the folder
