"""The one validation pass: every cross-field rule, cap and finiteness check at parse time.

Each case is one malformed file and the exact one-line message it must give (file, field,
what was found, what was expected). The same line must come out of the CLI (``show``,
``run`` and ``sweep`` for scenario rules, ``sweep`` for sweep rules) with exit code 2, no
traceback and nothing written.
"""

from __future__ import annotations

import inspect
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from harness import cli
from harness.runner import check_timing, whole_multiple
from harness.scenario import MAX_STEPS, ScenarioError, load_scenario
from harness.sweeps.spec import MAX_RUNS, SweepError, load_sweep
from harness.typed_toml import MAX_NESTING
from rhc.flat import FlatParams
from rhc.models import double_integrator_2d
from rhc.ocp import OCP, FlatDrive
from rhc.solvers import SOLVERS, make_solver

BASE = """\
name = "validation_case_v1"

[plant]
kind = "ode"
dt = 0.01

[model]
name = "double_integrator_2d"

[ocp]
horizon = 5.0
Q = [1.0, 1.0, 1.0, 1.0]
R = [1.0, 1.0]

[solver]
name = "lq_exact"

[controller]
modes = ["ideal"]
period = 0.5

[[disturbance]]
kind = "uniform_random"
amp = 0.5
period = 0.5

[run]
x0 = [1.0, 0.0, -1.0, 0.5]
duration = 2.0
"""

FINITE = "expected a finite number of magnitude <= 1e+12"
DEEP = "[" * 5000 + "]" * 5000
CONTROLLER = 'modes = ["ideal"]\nperiod = 0.5\n'


def _edit(old: str, new: str, text: str = BASE) -> str:
    if text.count(old) != 1:
        raise KeyError(f"test setup: {old!r} is not once in the base scenario")
    return text.replace(old, new)


# (id, scenario text, the message after "FILE: ")
SCENARIO_CASES = [
    (
        "rti_preparation_too_large",
        _edit(
            'name = "lq_exact"',
            'name = "nmpc"\nn_intervals = 401',
            _edit('modes = ["ideal"]', 'modes = ["rti"]'),
        ),
        "solver.n_intervals: found 401; expected at most 400 with mode 'rti' (its condensed "
        "preparation grows as N^2)",
    ),
    (
        "horizon_equal_to_period",
        _edit("horizon = 5.0", "horizon = 0.5"),
        "ocp.horizon: found T = 0.5 s with controller.period = 0.5 s; expected T > h for mode "
        "'ideal'",
    ),
    (
        "horizon_not_above_2h_time_aligned_delayed",
        _edit(
            'modes = ["ideal"]',
            'modes = ["ideal", "delayed"]\ndelayed_alignment = "time_aligned"',
            _edit("horizon = 5.0", "horizon = 1.0"),
        ),
        "ocp.horizon: found T = 1.0 s with controller.period = 0.5 s; expected T > 2h = 1 s "
        "(time-aligned delayed) for mode 'delayed'",
    ),
    ("x0_nan", _edit("x0 = [1.0,", "x0 = [nan,"), f"run.x0[0]: found nan; {FINITE}"),
    ("x0_inf", _edit("0.0, -1.0, 0.5]", "-inf, -1.0, 0.5]"), f"run.x0[1]: found -inf; {FINITE}"),
    ("x0_huge", _edit("x0 = [1.0,", "x0 = [1e300,"), f"run.x0[0]: found 1e+300; {FINITE}"),
    ("dt_nan", _edit("dt = 0.01", "dt = nan"), f"plant.dt: found nan; {FINITE}"),
    ("horizon_inf", _edit("horizon = 5.0", "horizon = inf"), f"ocp.horizon: found inf; {FINITE}"),
    (
        "duration_huge",
        _edit("duration = 2.0", "duration = 1e300"),
        f"run.duration: found 1e+300; {FINITE}",
    ),
    (
        "Q_scalar_huge",
        _edit("Q = [1.0, 1.0, 1.0, 1.0]", "Q = 1e300"),
        f"ocp.Q: found 1e+300; {FINITE}",
    ),
    ("R_entry_nan", _edit("R = [1.0, 1.0]", "R = [1.0, nan]"), f"ocp.R[1]: found nan; {FINITE}"),
    (
        "controller_float_inf",
        _edit(CONTROLLER, CONTROLLER + "sweep_max_step = inf\n"),
        f"controller.sweep_max_step: found inf; {FINITE}",
    ),
    (
        "disturbance_resample_cap",
        _edit("amp = 0.5\nperiod = 0.5", "amp = 0.5\nperiod = 1e-9"),
        "disturbance[0].period: found period = 1e-09 s over run.duration = 2.0 s, 2e+09 "
        "resamples; expected at most 10000000 (MAX_STEPS)",
    ),
    (
        "disturbance_float_huge",
        _edit("amp = 0.5", "amp = 1e300"),
        f"disturbance[0].amp: found 1e+300; {FINITE}",
    ),
    (
        "x0_nested",
        _edit("x0 = [1.0, 0.0, -1.0, 0.5]", "x0 = [[1.0, 0.0], [-1.0, 0.5]]"),
        "run.x0: found shape (2, 2); expected (4,) for the model",
    ),
    (
        "u_min_nested",
        _edit("R = [1.0, 1.0]\n", "R = [1.0, 1.0]\nu_min = [[-1.0, -1.0]]\n"),
        "ocp.u_min: found shape (1, 2); expected a number or 2 entries",
    ),
    (
        "Q_three_levels",
        _edit("Q = [1.0, 1.0, 1.0, 1.0]", "Q = [[[1.0], [1.0]], [[1.0], [1.0]]]"),
        "ocp.Q: found shape (2, 2, 1); expected a diagonal of 4 entries or a 4x4 matrix",
    ),
    (
        "integer_array_nested",
        _edit("period = 0.5\n\n[run]", "period = 0.5\ncomponents = [[1, 3]]\n\n[run]"),
        "disturbance[0].components: found an array of shape (1, 2); expected an array of integers",
    ),
    (
        "nested_5000_deep",
        _edit("x0 = [1.0, 0.0, -1.0, 0.5]", f"x0 = {DEEP}"),
        f"run.x0: found arrays or inline tables nested more than {MAX_NESTING} deep (line 28); "
        f"expected at most {MAX_NESTING} levels",
    ),
    (
        "step_count_by_tiny_dt",
        _edit("dt = 0.01", "dt = 1e-300"),
        "run.duration: found duration = 2.0 s with plant.dt = 1e-300 s, 2e+300 physics steps; "
        f"expected at most {MAX_STEPS} steps (MAX_STEPS)",
    ),
    (
        "step_count_by_long_duration",
        _edit("duration = 2.0", "duration = 200000.0"),
        "run.duration: found duration = 200000.0 s with plant.dt = 0.01 s, 2e+07 physics steps; "
        f"expected at most {MAX_STEPS} steps (MAX_STEPS)",
    ),
    (
        "lq_grid_cap",
        _edit('name = "lq_exact"', 'name = "lq_exact"\nn_grid = 1000000000'),
        "solver.n_grid: found 1000000000; expected an int in [2, 100001]",
    ),
    (
        "bspline_interval_cap",
        _edit('name = "lq_exact"', 'name = "bspline_flat"\nn_intervals = 100000'),
        "solver.n_intervals: found 100000; expected an int in [1, 500]",
    ),
    (
        "bspline_plan_grid_cap",
        _edit(
            'name = "lq_exact"',
            'name = "bspline_flat"\nn_intervals = 500\nsamples_per_interval = 21',
        ),
        "solver.samples_per_interval: found 21; expected n_intervals * samples_per_interval + 1 "
        "<= 10001 plan points (n_intervals = 500)",
    ),
    (
        "transcription_interval_cap",
        _edit('name = "lq_exact"', 'name = "transcription"\nn_intervals = 1000000'),
        "solver.n_intervals: found 1000000; expected an int in [1, 10000]",
    ),
    (
        "tpbvp_grid_cap",
        _edit('name = "lq_exact"', 'name = "tpbvp_collocation"\nn_output = 1000000000'),
        "solver.n_output: found 1000000000; expected an int in [2, 100001]",
    ),
    (
        "prediction_steps_cap",
        _edit(CONTROLLER, CONTROLLER + "prediction_steps = 1000000000\n"),
        "controller.prediction_steps: found 1000000000; expected an int in [1, 100000]",
    ),
    (
        "correction_sweep_substep_cap",
        _edit(CONTROLLER, CONTROLLER + "sweep_max_step = 1e-12\n"),
        "controller.sweep_max_step: found 1e-12 s with ocp.horizon = 5.0 s, 5e+12 sweep "
        "substeps; expected at most 100000 (MAX_SWEEP_SUBSTEPS)",
    ),
    (
        "certificate_samples_cap",
        BASE + "\n[robustness]\nb = 1.0\nregion_radius = 5.0\nn_samples = 1000000000\n",
        "robustness.n_samples: found 1000000000; expected an int in [1, 100000]",
    ),
    (
        "period_not_whole_multiple_of_dt",
        _edit(CONTROLLER, 'modes = ["ideal"]\nperiod = 0.015\n'),
        "controller.period: found h = 0.015 s with plant.dt = 0.01 s; expected a whole multiple "
        "of dt",
    ),
    (
        "duration_not_whole_multiple_of_period",
        _edit("duration = 2.0", "duration = 2.25"),
        "run.duration: found 2.25 s with controller.period = 0.5 s; expected a whole multiple of "
        "the period",
    ),
]

SWEEP_ONE_SEED = "\n[sweep]\nseeds = 1\n"
RANDOM = '\n[sweep]\n[sweep.random]\n"disturbance.0.amp" = '

# (id, sweep table appended to BASE, the message after "FILE: ")
SWEEP_CASES = [
    (
        "mode_typo",
        '\n[sweep]\nmodes = ["idael", "corrected"]\n',
        re.escape("sweep.modes[0]: unknown controller mode 'idael'; did you mean 'ideal'? (known: ")
        + ".*corrected.*delayed.*ideal.*unmodified.*\\)",
    ),
    (
        "mode_needing_a_longer_horizon",
        '\n[sweep]\nmodes = ["delayed"]\n',
        None,  # built below: the base with T = 1 s and time-aligned delayed
    ),
    (
        "run_count_cap",
        '\n[sweep]\nseeds = 1000000000\n[sweep.grid]\n"disturbance.0.amp" = [0.1, 0.2]\n',
        re.escape(
            "sweep: found 2 points x 1000000000 seeds x 1 modes = 2000000000 runs; expected at "
            f"most {MAX_RUNS} runs (MAX_RUNS)"
        ),
    ),
    (
        "seeds_zero",
        "\n[sweep]\nseeds = 0\n",
        re.escape(
            "sweep.seeds: found 0; expected a count (int >= 1), an array of ints >= 0, or a "
            "table {start = int, count = int}"
        ),
    ),
    (
        "x0_box_nan",
        "\n[sweep]\nx0_box = [0.1, nan, 0.1, 0.1]\n",
        re.escape(f"sweep.x0_box[1]: found nan; {FINITE}"),
    ),
    (
        "x0_box_nested",
        "\n[sweep]\nx0_box = [[0.1, 0.1], [0.1, 0.1]]\n",
        re.escape("sweep.x0_box: found an array of shape (2, 2); expected an array of numbers"),
    ),
    (
        "x0_box_length",
        "\n[sweep]\nx0_box = [0.1, 0.1]\n",
        re.escape(
            "sweep.x0_box: found [0.1, 0.1]; expected 4 finite half-widths >= 0 (one per state "
            "component)"
        ),
    ),
    (
        "grid_value_breaking_the_horizon",
        '\n[sweep]\n[sweep.grid]\n"controller.period" = [0.25, 1.0]\n"ocp.horizon" = [1.0]\n',
        re.escape(
            "at {'controller.period': 1.0, 'ocp.horizon': 1.0}: ocp.horizon: found T = 1.0 s "
            "with controller.period = 1.0 s; expected T > h for mode 'ideal'"
        ),
    ),
    (
        "grid_path_typo",
        '\n[sweep]\n[sweep.grid]\n"plantt.dt" = [0.01]\n',
        re.escape("sweep.grid.\"plantt.dt\": found no table 'plantt' in the scenario; expected ")
        + ".*; did you mean 'plant'\\?",
    ),
    (
        "grid_nested_too_deep",
        f'\n[sweep]\n[sweep.grid]\n"disturbance.0.amp" = {DEEP}\n',
        re.escape(
            f'sweep.grid."disturbance.0.amp": found arrays or inline tables nested more than '
            f"{MAX_NESTING} deep (line 33); expected at most {MAX_NESTING} levels"
        ),
    ),
    (
        "draw_low_not_below_high",
        RANDOM + '{dist = "uniform", low = 1.0, high = 1.0}\n',
        re.escape(
            'sweep.random."disturbance.0.amp".high: found low = 1.0, high = 1.0; expected low '
            "< high"
        ),
    ),
    (
        "draw_bound_inf",
        RANDOM + '{dist = "uniform", low = 0.0, high = inf}\n',
        re.escape(f'sweep.random."disturbance.0.amp".high: found inf; {FINITE}'),
    ),
]


def _sweep_case(case_id: str, table: str) -> str:
    if case_id == "mode_needing_a_longer_horizon":
        base = _edit("horizon = 5.0", "horizon = 1.0")
        return _edit(CONTROLLER, CONTROLLER + 'delayed_alignment = "time_aligned"\n', base) + table
    return BASE + table


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, list[str]]:
    code = cli.main(argv)
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err + captured.out
    return code, captured.err.strip().splitlines()


@pytest.mark.parametrize(
    ("case_id", "text", "message"), SCENARIO_CASES, ids=[c[0] for c in SCENARIO_CASES]
)
def test_scenario_rule_gives_one_line_in_the_loader_and_in_every_command(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], case_id: str, text: str, message: str
) -> None:
    path = tmp_path / "case.toml"
    path.write_text(text, encoding="utf-8")
    expected = f"{path}: {message}"
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert str(err.value) == expected
    for command in (["show", str(path)], ["run", str(path), "--out", str(tmp_path / "out")]):
        code, lines = _cli(command, capsys)
        assert (code, lines) == (2, [f"rhc-harness: error: {expected}"]), command
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(text + SWEEP_ONE_SEED, encoding="utf-8")
    code, lines = _cli(["sweep", str(sweep), "--out", str(tmp_path / "out"), "--no-plots"], capsys)
    assert (code, lines) == (2, [f"rhc-harness sweep: error: {sweep}: {message}"])
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("case_id", "table", "pattern"), SWEEP_CASES, ids=[c[0] for c in SWEEP_CASES]
)
def test_sweep_rule_gives_one_line_in_the_loader_and_in_the_sweep_command(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    case_id: str,
    table: str,
    pattern: str | None,
) -> None:
    path = tmp_path / "sweep.toml"
    path.write_text(_sweep_case(case_id, table), encoding="utf-8")
    if pattern is None:
        pattern = re.escape(
            "ocp.horizon: found T = 1.0 s with controller.period = 0.5 s; expected T > 2h = 1 s "
            "(time-aligned delayed) for mode 'delayed'"
        )
    # a grid point's message names the point after the file: "FILE at {...}: ..."
    full = re.escape(str(path)) + (" " if pattern.startswith("at") else ": ") + pattern
    with pytest.raises(SweepError) as err:
        load_sweep(path)
    assert re.fullmatch(full, str(err.value)), str(err.value)
    code, lines = _cli(["sweep", str(path), "--out", str(tmp_path / "out"), "--no-plots"], capsys)
    assert code == 2 and len(lines) == 1, lines
    assert re.fullmatch("rhc-harness sweep: error: " + full, lines[0]), lines[0]
    assert not (tmp_path / "out").exists()


def test_the_base_case_and_its_sweep_are_valid(tmp_path: Path) -> None:
    """The cases above fail for their edit alone."""
    path = tmp_path / "case.toml"
    path.write_text(BASE, encoding="utf-8")
    assert load_scenario(path).n_periods == 4
    path.write_text(BASE + SWEEP_ONE_SEED, encoding="utf-8")
    assert len(load_sweep(path).tasks()) == 1


@pytest.mark.parametrize(
    ("text", "command"),
    [
        (_edit("x0 = [1.0, 0.0, -1.0, 0.5]", f"x0 = {DEEP}"), "show"),
        (_edit("horizon = 5.0", "horizon = 0.5"), "run"),
        (BASE + '\n[sweep]\nmodes = ["idael"]\n', "sweep"),
    ],
    ids=["show_deep", "run_T_equal_h", "sweep_mode_typo"],
)
def test_installed_command_exits_2_with_one_line(tmp_path: Path, text: str, command: str) -> None:
    """The console script itself (a fresh interpreter, default recursion limit)."""
    path = tmp_path / "case.toml"
    path.write_text(text, encoding="utf-8")
    exe = Path(sys.executable).with_name("rhc-harness")
    argv = [str(exe), command, str(path)] + (
        [] if command == "show" else ["--out", str(tmp_path / "o")]
    )
    done = subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert lines[0].startswith(
        f"rhc-harness{' sweep' if command == 'sweep' else ''}: error: {path}: "
    )
    assert "Traceback" not in done.stderr and not (tmp_path / "o").exists()


def test_whole_multiple_is_the_one_rule_of_runner_and_scenario(tmp_path: Path) -> None:
    # float noise within the relative slack 1e-9 is a whole multiple, a real remainder is not
    assert whole_multiple(0.3, 0.1) == 3  # 0.3 / 0.1 = 2.9999999999999996
    assert whole_multiple(0.1 * (1 + 5e-10), 0.01) == 10
    assert whole_multiple(0.1 * (1 + 5e-9), 0.01) is None
    assert whole_multiple(0.15, 0.1) is None and whole_multiple(0.04, 0.1) is None
    # the runner and the scenario parser decide the same on either side of the slack
    # 1.5e-9 relative sits between the slack (1e-9 of the value) and a looser 1e-9 absolute
    for period, ok in ((0.5 * (1 + 5e-10), True), (0.5 * (1 + 1.5e-9), False)):
        path = tmp_path / "case.toml"
        text = _edit(CONTROLLER, f'modes = ["ideal"]\nperiod = {period!r}\n')
        path.write_text(text.replace("duration = 2.0", f"duration = {4 * period!r}"), "utf-8")
        try:
            load_scenario(path)
            parsed = True
        except ScenarioError as err:
            assert "expected a whole multiple of dt" in str(err)
            parsed = False
        try:
            check_timing(period, 0.01)
            timed = True
        except ValueError:
            timed = False
        assert parsed == timed == ok, period


def test_solver_settings_have_one_home() -> None:
    """Constructors take the settings dataclass and restate none of its defaults."""
    ocp = OCP(double_integrator_2d(), 5.0, np.eye(4), np.eye(2), np.zeros((4, 4)))
    drive = FlatDrive(FlatParams(), wheel_radius=0.05, half_track=0.15, torque_limit=0.6)
    needs = {"bspline_flat_torque": replace(ocp, flat_drive=drive)}  # the wheels behind p''
    for name, (settings_cls, solver_cls) in SOLVERS.items():
        params = inspect.signature(solver_cls).parameters
        assert list(params)[:2] == ["ocp", "settings"], name
        assert params["settings"].default is None, name
        rest = [p for p in list(params)[2:] if p != "flat"]
        assert rest == [], (name, rest)
        if name.startswith("tpbvp"):
            continue  # the double integrator OCP suits them, but they take seconds to build
        assert make_solver(name, needs.get(name, ocp)).settings == settings_cls(), name
