"""Trust model: a scenario file is data; user code runs only when the user allows it.

A module that writes a marker file when imported stands for hostile code: ``show`` (and any
validation) of a scenario naming it must leave the marker absent, ``--plugin`` makes it run.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import numpy as np
import pytest

from harness import plugins
from harness.scenario import ScenarioError, parse_scenario

REPO = Path(__file__).resolve().parents[1]
SUBPROCESS_TIMEOUT = 300  # s; a hang guard only

BASE = """
name = "trust_case_v1"
[plant]
kind = "ode"
dt = 0.01
[model]
name = "double_integrator_2d"
[ocp]
horizon = 2.0
Q = [1.0, 1.0, 1.0, 1.0]
R = [1.0, 1.0]
[solver]
name = "lq_exact"
[controller]
modes = ["ideal"]
period = 0.1
[run]
x0 = [1.0, 0.0, -1.0, 0.0]
duration = 1.0
"""


def _with_callable(target: str) -> str:
    return BASE + f'\n[[disturbance]]\nkind = "callable"\ntarget = "{target}"\n'


def _evil_folder(tmp_path: Path) -> tuple[Path, Path, Path]:
    """``evil.py`` (writes ``MARKER`` when imported) next to a scenario naming ``evil:g``."""
    marker = tmp_path / "MARKER"
    (tmp_path / "evil.py").write_text(
        textwrap.dedent(
            f"""
            import pathlib
            pathlib.Path({str(marker)!r}).write_text("module-level code ran")

            def g(t, x, u):
                return [0.0, 0.01, 0.0, 0.0]
            """
        ),
        encoding="utf-8",
    )
    scenario = tmp_path / "evil_v1.toml"
    scenario.write_text(_with_callable("evil:g"), encoding="utf-8")
    return tmp_path / "evil.py", scenario, marker


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [sys.executable, "-m", "harness", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=SUBPROCESS_TIMEOUT,
    )


@pytest.fixture
def clean_plugins(monkeypatch: pytest.MonkeyPatch) -> None:
    """No module allowed, nothing loaded (each test starts as a fresh process would)."""
    monkeypatch.setattr(plugins, "_ALLOWED", set())
    monkeypatch.setattr(plugins, "_SPECS", [])


def test_show_of_an_evil_scenario_runs_nothing_and_names_the_option(tmp_path: Path) -> None:
    _, scenario, marker = _evil_folder(tmp_path)
    # ``python -m`` puts the working folder, where evil.py lies, on sys.path: importable, and
    # still not imported
    for command in (["show", scenario.name], ["run", scenario.name, "--quiet"]):
        res = _cli(*command, cwd=tmp_path)
        assert res.returncode == 2, res.stderr
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
        assert "disturbance[0].target" in lines[0] and "'evil:g'" in lines[0]
        assert "--plugin evil" in lines[0]
        assert not marker.exists(), command
    assert not (tmp_path / "runs").exists()


def test_plugin_option_allows_the_module_by_file_or_by_name(tmp_path: Path) -> None:
    evil, scenario, marker = _evil_folder(tmp_path)
    res = _cli("show", scenario.name, "--plugin", str(evil), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert marker.read_text() == "module-level code ran"
    assert 'target = "evil:g"' in res.stdout
    marker.unlink()
    res = _cli("show", scenario.name, "--plugin", "evil", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert marker.exists()


def test_plugin_option_errors_are_one_line(tmp_path: Path) -> None:
    _, scenario, _ = _evil_folder(tmp_path)
    for spec, message in (
        ("os", "'os' is a module of the Python standard library"),
        ("no_such_module_xyz", "no module named 'no_such_module_xyz'"),
        (str(tmp_path / "missing.py"), "no such .py file"),
    ):
        res = _cli("show", scenario.name, "--plugin", spec, cwd=tmp_path)
        assert res.returncode == 2, res.stderr
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], res.stderr
    broken = tmp_path / "broken.py"
    broken.write_text("raise RuntimeError('plugin import failed on purpose')\n")
    res = _cli("list", "--plugin", str(broken), cwd=tmp_path)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [
        f"rhc-harness: error: --plugin {broken}: import failed: RuntimeError: plugin import "
        "failed on purpose"
    ]


@pytest.mark.parametrize(
    ("target", "message"),
    [
        ("builtins:print", "'builtins' is a standard-library module"),
        ("os:system", "'os' is a standard-library module"),
        ("subprocess:run", "'subprocess' is a standard-library module"),
        ("evil_not_allowed:g", "module 'evil_not_allowed', which is not allowed"),
    ],
)
def test_targets_outside_the_allowed_modules_are_refused(
    clean_plugins: None, target: str, message: str
) -> None:
    with pytest.raises(ScenarioError, match=message) as info:
        parse_scenario(_with_callable(target))
    assert "disturbance[0].target" in str(info.value)
    assert "\n" not in str(info.value)


def test_allowing_a_stdlib_module_is_refused(clean_plugins: None) -> None:
    with pytest.raises(plugins.PluginError, match="standard library"):
        plugins.allow("os")
    with pytest.raises(plugins.PluginError, match="standard library"):
        plugins.load_plugin("subprocess")


def _write_module(tmp_path: Path, name: str, body: str) -> Path:
    path = tmp_path / f"{name}.py"
    path.write_text(textwrap.dedent(body), encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("def g(t, x):\n    return x\n", r"does not fit g\(t, x, u\)"),
        ("def g(*args):\n    return args[1]\n", r"takes \*args"),
        ("def g(t, x, u):\n    return [0.0, 0.0]\n", r"returned shape \(2,\) at t = 0 s, expected"),
        ("def g(t, x, u):\n    return None\n", r"returned shape \(\) at t = 0 s"),
        ("def g(t, x, u):\n    return 'abc'\n", r"returned str at t = 0 s"),
        ("def g(t, x, u):\n    return [float('nan')] * 4\n", "non-finite"),
        ("def g(t, x, u):\n    return 1 / 0\n", "raised at t = 0, x = 0, u = 0: ZeroDivisionError"),
        ("g = 3\n", "is a int, not callable"),
    ],
)
def test_signature_and_return_shape_are_checked_at_load_time(
    clean_plugins: None, tmp_path: Path, body: str, message: str, request: pytest.FixtureRequest
) -> None:
    name = f"user_g_{request.node.callspec.id.replace('-', '_').replace('.', '_')}"[:60]
    name = "".join(c if c.isalnum() or c == "_" else "_" for c in name)
    plugins.load_plugin(str(_write_module(tmp_path, name, body)))
    try:
        with pytest.raises(ScenarioError, match=message) as info:
            parse_scenario(_with_callable(f"{name}:g"))
        assert "disturbance[0].target" in str(info.value) and "\n" not in str(info.value)
    finally:
        sys.modules.pop(name, None)


def test_model_factory_is_refused_until_allowed(clean_plugins: None, tmp_path: Path) -> None:
    marker = tmp_path / "MODEL_MARKER"
    module = _write_module(
        tmp_path,
        "trust_model_mod",
        f"""
        import pathlib
        import casadi as ca
        from rhc.models import NominalModel
        pathlib.Path({str(marker)!r}).write_text("ran")

        def make(gain=1.0):
            x = ca.SX.sym("x", 4)
            u = ca.SX.sym("u", 2)
            f = ca.Function("di", [x, u], [ca.vertcat(x[1], gain * u[0], x[3], gain * u[1])])
            return NominalModel("scaled_di", f, ("a", "b", "c", "d"), ("u1", "u2"))
        """,
    )
    text = BASE.replace(
        '[model]\nname = "double_integrator_2d"',
        '[model]\nfactory = "trust_model_mod:make"\n[model.params]\ngain = 2.0',
    )
    sys.path.insert(0, str(tmp_path))  # importable, as a module beside the scenario would be
    try:
        with pytest.raises(ScenarioError, match="--plugin trust_model_mod") as info:
            parse_scenario(text)
        assert "model.factory" in str(info.value)
        assert not marker.exists()
        plugins.load_plugin(str(module))
        scenario = parse_scenario(text)
        assert marker.exists()
        assert scenario.model.factory == "trust_model_mod:make"
        assert dict(scenario.model.params) == {"gain": 2.0}
        assert parse_scenario(scenario.resolved()) == scenario  # round trip
        bad = text.replace("gain = 2.0", "gian = 2.0")
        with pytest.raises(ScenarioError, match=r"model\.params.*gian"):
            parse_scenario(bad)
    finally:
        sys.path.remove(str(tmp_path))
        sys.modules.pop("trust_model_mod", None)


def _plugin_g(t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A constant push on x2 (importable as ``tests.test_trust:_plugin_g``)."""
    return np.array([0.0, 0.05, 0.0, 0.0])


def test_sweep_workers_get_the_allowed_plugins(clean_plugins: None, tmp_path: Path) -> None:
    from harness.sweeps import run as sw
    from harness.sweeps import spec as sweep_spec

    text = (
        _with_callable("tests.test_trust:_plugin_g") + '\n[sweep]\nseeds = 2\nmodes = ["ideal"]\n'
    )
    with pytest.raises(sweep_spec.SweepError, match="not allowed"):
        sweep_spec.parse_sweep(tomllib.loads(text), source="trust_sweep")
    plugins.load_plugin("tests.test_trust")
    spec = sweep_spec.parse_sweep(tomllib.loads(text), source="trust_sweep")
    from distributed import Client, LocalCluster

    spawned = sw.run_sweep(spec, tmp_path / "spawn", workers=1)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True) as cluster:
        with Client(cluster) as client:
            dask = sw.run_sweep(spec, tmp_path / "dask", scheduler=client)
    here = sw.run_sweep(spec, tmp_path / "here", workers=0)
    for result in (spawned, dask):
        assert result.complete and result.failed == 0, [r["cause"] for r in result.records.values()]
        assert os.getpid() not in {r["worker_pid"] for r in result.records.values()}
        for run_id, record in here.records.items():
            got = result.records[run_id]["metrics"]
            assert got["g_max"] == pytest.approx(0.05, rel=1e-12)  # the plugin's push, applied
            for key in ("final_error", "ultimate_bound", "g_max"):
                assert got[key] == record["metrics"][key], key  # same arithmetic in the worker
