"""The command line as a user runs it: ``python -m harness ...`` in a temporary folder."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from harness.experiment import compare_scenario, run_scenario
from harness.runner import RunLog, logs_equal
from harness.scenario import list_scenarios, load_scenario, parse_scenario

REPO = Path(__file__).resolve().parents[1]
LIBRARY_CH4 = REPO / "harness" / "scenarios" / "thesis_ch4_delay_v1.toml"
LIBRARY_CH3 = REPO / "harness" / "scenarios" / "thesis_ch3_bounded_perturbation_v1.toml"
LIBRARY_CH2 = REPO / "harness" / "scenarios" / "thesis_ch2_double_integrator_v1.toml"
SUBPROCESS_TIMEOUT = 300  # s; a hang guard only, never a performance threshold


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


def _short_case(tmp_path: Path, source: Path = LIBRARY_CH4, duration: float = 2.0) -> Path:
    """A library scenario shortened to ``duration`` s, as a file in ``tmp_path``."""
    text = source.read_text(encoding="utf-8").replace("duration = 20.0", f"duration = {duration}")
    path = tmp_path / "short.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_list_names_every_library_scenario(tmp_path):
    res = _cli("list", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    for name in list_scenarios():
        assert name in res.stdout
    assert "golden" in res.stdout


def test_show_prints_resolved_toml_that_reads_back(tmp_path):
    res = _cli("show", "thesis_ch4_delay_v1", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    shown = parse_scenario(tomllib.loads(res.stdout))
    assert shown == load_scenario("thesis_ch4_delay_v1")


def test_bad_scenario_exits_2_with_one_line_naming_the_field(tmp_path):
    text = LIBRARY_CH4.read_text(encoding="utf-8").replace("horizon = 5.0", "horizon = -5.0")
    bad = tmp_path / "bad.toml"
    bad.write_text(text, encoding="utf-8")
    for command in ("show", "run", "compare"):
        res = _cli(command, str(bad), cwd=tmp_path)
        assert res.returncode == 2, (command, res.stderr)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in res.stderr
        assert str(bad) in lines[0] and "ocp.horizon" in lines[0] and "expected" in lines[0]
    assert not (tmp_path / "runs").exists()


def test_unknown_scenario_and_bad_usage_exit_2(tmp_path):
    res = _cli("run", "thesis_ch4_dealy_v1", cwd=tmp_path)
    assert res.returncode == 2 and "did you mean 'thesis_ch4_delay_v1'" in res.stderr
    assert _cli("frobnicate", cwd=tmp_path).returncode == 2
    res = _cli("run", "thesis_ch4_delay_v1", "--mode", "optimal", cwd=tmp_path)
    assert res.returncode == 2 and "unknown controller mode 'optimal'" in res.stderr


def test_run_writes_folder_and_refuses_to_overwrite(tmp_path):
    case = _short_case(tmp_path)
    res = _cli("run", str(case), "--mode", "corrected", "--seed", "3", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    out = tmp_path / "runs" / "thesis_ch4_delay_v1" / "corrected_seed3"
    assert out.is_dir()
    assert "final_state_error" in res.stdout and "corrected" in res.stdout
    files = {p.name for p in out.rglob("*") if p.is_file()}
    assert any(f.endswith(".npz") for f in files), files
    assert any(f.endswith(".png") for f in files), files
    again = _cli("run", str(case), "--mode", "corrected", "--seed", "3", cwd=tmp_path)
    assert again.returncode == 2 and "--force" in again.stderr
    forced = _cli("run", str(case), "--mode", "corrected", "--seed", "3", "--force", cwd=tmp_path)
    assert forced.returncode == 0, forced.stderr


def _load_logs(folder: Path) -> dict[str, RunLog]:
    return {p.stem: RunLog.load_npz(p) for p in sorted(folder.rglob("*.npz"))}


@pytest.mark.slow
def test_compare_is_deterministic_and_writes_every_mode(tmp_path):
    case = _short_case(tmp_path, LIBRARY_CH3)
    args = ("compare", str(case), "--modes", "ideal,delayed", "--seed", "5")
    first = _cli(*args, "--out", "a", cwd=tmp_path)
    second = _cli(*args, "--out", "b", cwd=tmp_path)
    assert first.returncode == 0 and second.returncode == 0, first.stderr + second.stderr
    logs_a, logs_b = _load_logs(tmp_path / "a"), _load_logs(tmp_path / "b")
    assert len(logs_a) == 2 and logs_a.keys() == logs_b.keys()
    for name in logs_a:
        a, b = logs_a[name], logs_b[name]
        # identical arrays bit for bit; only wall-clock timing may differ between runs
        assert logs_equal(a, b, ignore_timing=True), name
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.u, b.u)
    assert {log.mode for log in logs_a.values()} == {"ideal", "delayed"}


def test_same_seed_same_log_other_seed_other_log():
    scenario = load_scenario("thesis_ch3_bounded_perturbation_v1").with_overrides(duration=1.0)
    a = run_scenario(scenario, "ideal", seed=1)
    b = run_scenario(scenario, "ideal", seed=1)
    c = run_scenario(scenario, "ideal", seed=2)
    assert logs_equal(a, b, ignore_timing=True)
    np.testing.assert_array_equal(a.x, b.x)
    assert not np.array_equal(a.x, c.x)  # the random perturbation differs between seeds


def test_compare_gives_each_mode_the_run_it_would_have_alone():
    # each mode has a fresh plant, controller and Generator(seed): order and company do not matter
    scenario = load_scenario("thesis_ch3_bounded_perturbation_v1").with_overrides(duration=1.0)
    logs = compare_scenario(scenario, ["ideal", "delayed"], seed=4)
    alone = run_scenario(scenario, "delayed", seed=4)
    assert logs_equal(logs["delayed"], alone, ignore_timing=True)


@pytest.mark.slow
def test_regress_ok_then_mismatch_after_tampering(tmp_path):
    case = _short_case(tmp_path)
    goldens = tmp_path / "goldens"
    bless = _cli("regress", "--bless", "--goldens", str(goldens), str(case), cwd=tmp_path)
    assert bless.returncode == 0, bless.stderr
    path = goldens / "thesis_ch4_delay_v1.json"
    data = json.loads(path.read_text(encoding="utf-8"))
    assert set(data["modes"]) == {"ideal", "delayed", "unmodified", "corrected"}
    ok = _cli("regress", "--goldens", str(goldens), str(case), cwd=tmp_path)
    assert ok.returncode == 0 and "thesis_ch4_delay_v1: ok" in ok.stdout, ok.stdout + ok.stderr
    data["modes"]["corrected"]["final_state_error"] *= 1.5  # far outside the 1 % band
    path.write_text(json.dumps(data), encoding="utf-8")
    bad = _cli("regress", "--goldens", str(goldens), str(case), cwd=tmp_path)
    assert bad.returncode == 1 and "MISMATCH" in bad.stdout
    assert "FAIL corrected" in bad.stdout


def test_regress_a_loosened_or_malformed_golden_fails_in_one_line(tmp_path):
    """The file's own band of 1e9 does not make regress pass a changed value, and a golden
    that is not JSON is one FAIL line (exit 1, no traceback)."""
    case = _short_case(tmp_path, LIBRARY_CH2, duration=1.0)
    goldens = tmp_path / "goldens"
    bless = _cli("regress", "--bless", "--goldens", str(goldens), str(case), cwd=tmp_path)
    assert bless.returncode == 0, bless.stderr
    path = goldens / "thesis_ch2_double_integrator_v1.json"
    data = json.loads(path.read_text(encoding="utf-8"))
    data["tolerance"] = {"rel": 1e9, "abs": 1e9}
    data["modes"]["ideal"]["integrated_cost"] *= 1.5
    path.write_text(json.dumps(data), encoding="utf-8")
    loose = _cli("regress", "--goldens", str(goldens), str(case), cwd=tmp_path)
    assert loose.returncode == 1, loose.stdout + loose.stderr
    assert "FAIL ideal       integrated_cost" in loose.stdout
    assert "FAIL the golden file records the band rel 1e+09, abs 1e+09" in loose.stdout
    path.write_text('{"format": 1, "modes": ', encoding="utf-8")
    bad = _cli("regress", "--goldens", str(goldens), str(case), cwd=tmp_path)
    assert bad.returncode == 1 and "Traceback" not in bad.stderr, bad.stderr
    fails = [line for line in bad.stdout.splitlines() if "FAIL" in line]
    why = "not JSON: Expecting value: line 1 column 24 (char 23)"
    assert fails == [f"  FAIL {path}: malformed golden file: {why}"]


def _default_sigint() -> None:
    """In the child before it starts: SIGINT back to its default action."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_exits_130_and_writes_nothing(tmp_path):
    case = _short_case(tmp_path, duration=2000.0)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "harness", "compare", str(case), "--quiet", "--out", "out"],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # A child inherits an ignored SIGINT (pytest started in the background, nohup, some CI
        # runners) and Python then keeps ignoring it: restore the default so Ctrl-C arrives.
        preexec_fn=_default_sigint,
    )
    try:
        line = proc.stderr.readline()  # the start message: the runs are under way
        assert "running" in line, line
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=SUBPROCESS_TIMEOUT)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert not any(tmp_path.glob("out*")), list(tmp_path.iterdir())


@pytest.mark.parametrize("flag", ["--help"])
def test_help_lists_core_commands(tmp_path, flag):
    res = _cli(flag, cwd=tmp_path)
    assert res.returncode == 0
    for command in ("list", "show", "run", "compare", "regress"):
        assert command in res.stdout


def test_an_unexpected_error_is_one_line_and_the_traceback_is_on_request(monkeypatch, capsys):
    from harness import cli

    def broken(args):
        raise RuntimeError("terminal region search did not settle")

    real = cli.build_parser

    def parser_with_broken_list():
        parser = real()
        parser.set_defaults(handler=broken)
        for action in parser._subparsers._group_actions:  # every subcommand
            for sub in action.choices.values():
                sub.set_defaults(handler=broken)
        return parser

    monkeypatch.setattr(cli, "build_parser", parser_with_broken_list)
    monkeypatch.delenv(cli.TRACEBACK_ENV, raising=False)
    assert cli.main(["list"]) == cli.EXIT_FAILED
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [
        "rhc-harness: error: unexpected RuntimeError: terminal region search did not settle "
        "(set RHC_TRACEBACK=1 for the traceback)"
    ]
    monkeypatch.setenv(cli.TRACEBACK_ENV, "1")
    with pytest.raises(RuntimeError, match="did not settle"):
        cli.main(["list"])


def test_set_overrides_a_field_before_validation_and_names_a_bad_path(capsys):
    from harness import cli

    assert cli.main(["show", "thesis_ch4_delay_v1", "--set", "run.duration=2.0"]) == 0
    shown = capsys.readouterr().out
    assert "duration = 2.0" in shown and "duration = 20.0" not in shown
    assert cli.main(["show", "thesis_ch4_delay_v1", "--set", "solver.name=transcription"]) == 0
    assert 'name = "transcription"' in capsys.readouterr().out
    assert cli.main(["show", "thesis_ch4_delay_v1", "--set", "rum.duration=2"]) == cli.EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--set rum.duration: found no table 'rum'" in err[0]
    assert "did you mean 'run'?" in err[0]
    assert cli.main(["show", "thesis_ch4_delay_v1", "--set", "run.duration=nan"]) == 2
    assert "run.duration: found nan; expected a finite number" in capsys.readouterr().err
    assert cli.main(["show", "thesis_ch4_delay_v1", "--set", "run.duration"]) == 2
    assert "expected PATH=VALUE" in capsys.readouterr().err


def test_parse_override_reads_toml_values_and_bare_words():
    from harness.scenario import ScenarioError, parse_override

    assert parse_override("run.x0=[1.0, 2]") == ("run.x0", [1.0, 2])
    assert parse_override(" plant.integrator = rk4 ") == ("plant.integrator", "rk4")
    assert parse_override('model.name="van_der_pol"') == ("model.name", "van_der_pol")
    assert parse_override("controller.delay_source=true") == ("controller.delay_source", True)
    with pytest.raises(ScenarioError, match="expected a TOML value"):
        parse_override("run.x0=[1, 2")


def test_an_unknown_name_that_is_no_typo_says_how_to_load_a_plugin(capsys):
    from harness import cli

    assert cli.main(["show", "thesis_ch4_delay_v1", "--set", "plant.kind=pendulum_true"]) == 2
    err = capsys.readouterr().err
    assert "unknown plant kind 'pendulum_true'" in err and "--plugin MODULE" in err
    assert cli.main(["show", "thesis_ch4_delay_v1", "--set", "model.name=my_arm"]) == 2
    err = capsys.readouterr().err
    assert "unknown nominal model 'my_arm'" in err and "--plugin MODULE" in err
    assert cli.main(["show", "thesis_ch4_delay_v1", "--set", "plant.kind=od"]) == 2
    err = capsys.readouterr().err
    assert "did you mean 'ode'?" in err and "--plugin" not in err  # a typo, not a plugin


def test_filming_options_that_cannot_be_honoured_are_refused_before_any_run(tmp_path, capsys):
    from harness import cli

    out = tmp_path / "r"
    van_der_pol = [
        "--set", "model.name=van_der_pol", "--set", "run.x0=[1.0, 0.0]",
        "--set", "ocp.Q=[1.0, 1.0]", "--set", "ocp.R=[1.0]", "--set", "solver.name=transcription",
    ]  # fmt: skip
    argv = ["run", "thesis_ch2_double_integrator_v1", *van_der_pol, "--video", "--out", str(out)]
    assert cli.main(argv) == cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert "cannot film plant kind 'ode' with model 'van_der_pol'" in err and not out.exists()
    argv = ["run", "thesis_ch4_delay_v1", "--snapshot", "1,25", "--out", str(out)]
    assert cli.main(argv) == cli.EXIT_USAGE
    err = capsys.readouterr().err
    assert "--snapshot 25 s: after the run's end; expected times in [0, 20] s" in err
    assert not out.exists()
    for bad in (["--fps", "0"], ["--snapshot", "nan"]):
        with pytest.raises(SystemExit) as exc:
            cli.main(["run", "thesis_ch4_delay_v1", "--video", *bad, "--out", str(out)])
        assert exc.value.code == 2
    assert not out.exists()
