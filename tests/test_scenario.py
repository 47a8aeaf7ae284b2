"""Scenario files: validation messages, the library, resolution and overrides."""

from __future__ import annotations

import json
import math
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from harness.plants.disturbances import make_disturbance
from harness.scenario import (
    LIBRARY_DIR,
    ScenarioError,
    list_scenarios,
    load_scenario,
    parse_scenario,
)

BASE = """\
name = "unit_case_v1"
description = "a small valid scenario"

[plant]
kind = "ode"
dt = 0.01

[model]
name = "double_integrator_2d"

[ocp]
horizon = 5.0
Q = [1.0, 1.0, 1.0, 1.0]
R = [1.0, 1.0]
terminal = "lyapunov"

[solver]
name = "lq_exact"

[controller]
modes = ["ideal", "corrected"]
period = 0.5

[[disturbance]]
kind = "sinusoid_state"
pairs = [[1, 0], [3, 2]]
amp = 0.5

[run]
x0 = [6.0, 2.0, 5.0, -4.0]
duration = 20.0
seeds = [0]
"""


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "case.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _replace(old: str, new: str) -> str:
    if old not in BASE:
        raise KeyError(f"test setup: {old!r} is not in the base scenario")
    return BASE.replace(old, new, 1)


# (id, scenario text, regex the one-line message must match after the file name)
BAD_CASES = [
    (
        "malformed_toml",
        _replace("horizon = 5.0", "horizon = = 5.0"),
        r"malformed TOML: Invalid value \(at line 12, column 11\)",
    ),
    (
        "missing_table",
        _replace('[solver]\nname = "lq_exact"\n', ""),
        r"solver: missing required table",
    ),
    ("missing_field", _replace("horizon = 5.0\n", ""), r"ocp\.horizon: missing required field"),
    (
        "typo_key",
        _replace("horizon = 5.0", "horizn = 5.0"),
        r"ocp\.horizn: unknown key 'horizn'; did you mean 'horizon'\?",
    ),
    (
        "typo_table",
        _replace("[controller]", "[controler]"),
        r"controler: unknown key 'controler'; did you mean 'controller'\?",
    ),
    (
        "wrong_type",
        _replace("horizon = 5.0", 'horizon = "5"'),
        r"ocp\.horizon: found string '5'; expected a number",
    ),
    (
        "Q_shape",
        _replace("Q = [1.0, 1.0, 1.0, 1.0]", "Q = [1.0, 1.0, 1.0]"),
        r"ocp\.Q: found shape \(3,\); expected a diagonal of 4 entries or a 4x4 matrix",
    ),
    (
        "Q_nonsymmetric",
        _replace("Q = [1.0, 1.0, 1.0, 1.0]", "Q = [[1,2,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]"),
        r"ocp\.Q: found a non-symmetric matrix",
    ),
    (
        "Q_indefinite",
        _replace("Q = [1.0, 1.0, 1.0, 1.0]", "Q = [1.0, -1.0, 1.0, 1.0]"),
        r"ocp\.Q: found smallest eigenvalue -1; expected positive semidefinite",
    ),
    (
        "R_not_pd",
        _replace("R = [1.0, 1.0]", "R = [1.0, 0.0]"),
        r"ocp\.R: found smallest eigenvalue 0; expected positive definite",
    ),
    (
        "h_not_multiple_of_dt",
        _replace("period = 0.5", "period = 0.015"),
        r"controller\.period: found h = 0\.015 s with plant\.dt = 0\.01 s; expected a whole",
    ),
    (
        "duration_not_multiple_of_h",
        _replace("duration = 20.0", "duration = 20.25"),
        r"run\.duration: found 20\.25 s .* expected a whole multiple of the period",
    ),
    (
        "unknown_plant",
        _replace('kind = "ode"', 'kind = "odee"'),
        r"plant\.kind: unknown plant kind 'odee'; did you mean 'ode'\?",
    ),
    (
        "unknown_model",
        _replace('name = "double_integrator_2d"', 'name = "double_integrator"'),
        r"model\.name: unknown nominal model 'double_integrator'; did you mean",
    ),
    (
        "unknown_solver",
        _replace('name = "lq_exact"', 'name = "lq_exakt"'),
        r"solver\.name: unknown solver 'lq_exakt'; did you mean 'lq_exact'\?",
    ),
    (
        "unknown_mode",
        _replace('"ideal", "corrected"', '"ideal", "corected"'),
        r"controller\.modes\[1\]: unknown controller mode 'corected'; did you mean 'corrected'\?",
    ),
    (
        "unknown_disturbance",
        _replace('kind = "sinusoid_state"', 'kind = "sinusoid"'),
        r"disturbance\[0\]\.kind: unknown disturbance kind 'sinusoid'",
    ),
    (
        "disturbance_param_type",
        _replace("amp = 0.5", 'amp = "big"'),
        r"disturbance\[0\]\.amp: found string 'big'; expected a number",
    ),
    (
        "disturbance_pair_shape",
        _replace("pairs = [[1, 0], [3, 2]]", "pairs = [[1, 0, 2]]"),
        r"disturbance\[0\]\.pairs\[0\]: found an array of 3 entries; expected an array of 2",
    ),
    (
        "disturbance_index_out_of_state",
        _replace("pairs = [[1, 0], [3, 2]]", "pairs = [[7, 0]]"),
        r"disturbance\[0\]: rejected for the model's nx = 4",
    ),
    (
        "plant_param_typo",
        _replace("dt = 0.01", "dtt = 0.01"),
        r"plant\.dtt: unknown key 'dtt'; did you mean 'dt'\?",
    ),
    (
        "plant_param_type",
        _replace("dt = 0.01", "dt = 0.01\nsubsteps = 2.5"),
        r"plant\.substeps: found float 2\.5; expected an integer",
    ),
    (
        "plant_param_value",
        _replace("dt = 0.01", 'dt = 0.01\nintegrator = "euler"'),
        r"plant.integrator: found 'euler'; expected one of \['rk4', 'dop853'\]",
    ),
    (
        "x0_shape",
        _replace("x0 = [6.0, 2.0, 5.0, -4.0]", "x0 = [6.0, 2.0, 5.0]"),
        r"run\.x0: found shape \(3,\); expected \(4,\)",
    ),
    (
        "unversioned_name",
        _replace('name = "unit_case_v1"', 'name = "unit_case"'),
        r"name: found 'unit_case'; expected .* _vN",
    ),
    (
        "empty_input_box",
        _replace('terminal = "lyapunov"', "u_min = 1.0\nu_max = -1.0"),
        r"ocp\.u_max: found u_min=\[1\.0, 1\.0\], u_max=\[-1\.0, -1\.0\]; expected u_min < u_max",
    ),
    (
        "negative_seed",
        _replace("seeds = [0]", "seeds = [-1]"),
        r"run\.seeds: found array \[-1\]; expected a non-empty array of integers >= 0",
    ),
    (
        "controller_value",
        _replace("period = 0.5", 'period = 0.5\ndelay_source = "wallclock"'),
        r"controller: rejected for mode 'ideal': .*delay_source",
    ),
    (
        "controller_typo",
        _replace("period = 0.5", 'period = 0.5\ncorection = "saturate"'),
        r"controller\.corection: unknown key 'corection'; did you mean 'correction'\?",
    ),
    (
        "explicit_P_missing",
        _replace('terminal = "lyapunov"', 'terminal = "explicit"'),
        r"ocp\.P: missing required field",
    ),
    (
        "terminal_kind",
        _replace('terminal = "lyapunov"', 'terminal = "riccati"'),
        r"ocp\.terminal: found string 'riccati'; expected one of lyapunov, explicit, none",
    ),
    (
        "model_param_typo",
        _replace('name = "double_integrator_2d"', 'name = "dynamic_unicycle"\nmas = 5.0'),
        r"model\.mas: unknown key 'mas'; did you mean 'mass'\?",
    ),
    (
        "horizon_shorter_than_h",
        _replace("horizon = 5.0", "horizon = 0.25"),
        r"ocp\.horizon: found T = 0\.25 s with controller\.period = 0\.5 s; expected T > h for "
        r"mode 'ideal'$",
    ),
    (
        "duplicate_mode",
        _replace('"ideal", "corrected"', '"ideal", "ideal"'),
        r"controller\.modes: found duplicates",
    ),
]


@pytest.mark.parametrize(
    ("text", "pattern"), [c[1:] for c in BAD_CASES], ids=[c[0] for c in BAD_CASES]
)
def test_bad_scenario_is_rejected_with_file_field_and_expectation(tmp_path, text, pattern):
    path = _write(tmp_path, text)
    with pytest.raises(ScenarioError, match=re.escape(str(path)) + ": " + pattern) as info:
        load_scenario(path)
    assert "\n" not in str(info.value), "the message must be a single line"


def test_base_scenario_is_valid(tmp_path):
    scenario = load_scenario(_write(tmp_path, BASE))
    assert scenario.modes == ("ideal", "corrected")
    assert scenario.steps_per_period == 50  # h / dt = 0.5 / 0.01
    assert scenario.n_periods == 40  # 20 s / 0.5 s
    np.testing.assert_array_equal(scenario.ocp.Q_array, np.eye(4))
    assert scenario.ocp.u_lb is None and scenario.ocp.u_ub is None


def test_missing_file_suggests_library_name():
    with pytest.raises(
        ScenarioError, match=r"no such scenario file; did you mean 'thesis_ch4_delay_v1'"
    ):
        load_scenario("thesis_ch4_dealy_v1")


@pytest.mark.parametrize(
    "q_text",
    ["Q = 2.0", "Q = [2.0, 2.0, 2.0, 2.0]", "Q = [[2,0,0,0],[0,2,0,0],[0,0,2,0],[0,0,0,2]]"],
)
def test_weight_forms_scalar_diagonal_matrix_agree(tmp_path, q_text):
    scenario = load_scenario(_write(tmp_path, _replace("Q = [1.0, 1.0, 1.0, 1.0]", q_text)))
    np.testing.assert_array_equal(scenario.ocp.Q_array, 2.0 * np.eye(4))


def test_library_is_complete_and_names_match_files():
    names = list_scenarios()
    for required in (
        "thesis_ch2_double_integrator_v1",
        "thesis_ch3_bounded_perturbation_v1",
        "thesis_ch4_delay_v1",
        "thesis_ch4_delay_bounded_v1",
    ):
        assert required in names
    for name in names:
        assert load_scenario(name).name == name, f"{name}.toml must declare name = {name!r}"


@pytest.mark.parametrize("name", list_scenarios())
def test_resolved_round_trips_through_toml_and_json(name):
    scenario = load_scenario(name)
    resolved = scenario.resolved()
    json.dumps(resolved, allow_nan=False)  # JSON-serialisable: raises otherwise
    again = parse_scenario(tomllib.loads(scenario.to_toml()), source="resolved")
    assert again == scenario
    assert again.resolved() == resolved


def test_resolved_fills_in_defaults():
    resolved = load_scenario("thesis_ch4_delay_v1").resolved()
    # defaults of the plant Params and of ControllerSettings appear although the file omits them
    assert "state_limit" in resolved["plant"] and "rtol" in resolved["plant"]
    assert "prediction_steps" in resolved["controller"]
    assert "warm_start" in resolved["controller"]
    assert resolved["ocp"]["terminal_set"] is False


def test_thesis_ch2_values():
    s = load_scenario("thesis_ch2_double_integrator_v1")
    assert s.run.x0 == (5.0, -1.0, -6.0, 0.0)
    assert s.ocp.horizon == 5.0 and s.controller.period == 0.1
    np.testing.assert_array_equal(s.ocp.Q_array, np.eye(4))
    np.testing.assert_array_equal(s.ocp.R_array, np.eye(2))
    np.testing.assert_array_equal(s.ocp.u_ub, [1.0, 1.0])
    np.testing.assert_array_equal(s.ocp.u_lb, [-1.0, -1.0])
    assert s.solver.name == "bspline_flat" and s.solver.settings.n_intervals == 10
    assert s.disturbances == ()


def test_thesis_ch3_bound_matches_disturbance():
    s = load_scenario("thesis_ch3_bounded_perturbation_v1")
    (dist,) = s.disturbances
    # b = 2 of thesis 3.4 must be the actual sup |g|_2 of the configured noise: sqrt(4) * 1
    bound = make_disturbance(dist.kind, dist.params).bound
    assert math.isclose(bound, 2.0, rel_tol=1e-15)  # exact arithmetic: sqrt(4) = 2
    assert s.robustness is not None and s.robustness.b == bound
    assert s.controller.period == 0.1 and dist.params.period == 0.1  # d = h = 0.1 s


def test_thesis_ch4_values():
    s = load_scenario("thesis_ch4_delay_v1")
    assert s.run.x0 == (6.0, 2.0, 5.0, -4.0)
    assert s.controller.period == 0.5 and s.ocp.horizon == 5.0 and s.run.duration == 20.0
    assert s.modes == ("ideal", "delayed", "unmodified", "corrected")
    assert s.ocp.u_min is None and s.ocp.u_max is None
    bounded = load_scenario("thesis_ch4_delay_bounded_v1")
    np.testing.assert_array_equal(bounded.ocp.u_ub, [1.0, 1.0])
    # the plant term 0.5 sin(t x1) on x2' and 0.5 sin(t x3) on x4', evaluated at one point
    (dist,) = s.disturbances
    g = make_disturbance(dist.kind, dist.params)
    x, t = np.array([0.3, 0.0, -1.1, 0.0]), 2.0
    np.testing.assert_allclose(
        g(t, x, np.zeros(2)),
        [0.0, 0.5 * np.sin(t * 0.3), 0.0, 0.5 * np.sin(-t * 1.1)],
        rtol=0,
        atol=1e-15,  # same floating-point expression
    )


def test_with_overrides_revalidates():
    s = load_scenario("thesis_ch4_delay_v1")
    o = s.with_overrides(modes=["corrected"], seed=7, duration=5.0)
    assert o.modes == ("corrected",) and o.run.seeds == (7,) and o.run.duration == 5.0
    assert o.ocp == s.ocp and o.plant == s.plant
    with pytest.raises(ScenarioError, match=r"controller\.modes\[0\]: unknown controller mode"):
        s.with_overrides(modes=["optimal"])
    with pytest.raises(ScenarioError, match=r"run\.duration: .*whole multiple"):
        s.with_overrides(duration=5.2)


def test_library_folder_holds_only_scenarios():
    assert LIBRARY_DIR.is_dir()
    assert all(p.suffix == ".toml" for p in LIBRARY_DIR.iterdir() if p.is_file())


def test_misspelt_required_key_names_the_typo_and_the_intended_key(tmp_path):
    text = (LIBRARY_DIR / "thesis_ch2_double_integrator_v1.toml").read_text(encoding="utf-8")
    bad = tmp_path / "typo_v1.toml"
    bad.write_text(text.replace("period =", "perod ="), encoding="utf-8")
    with pytest.raises(
        ScenarioError, match=r"controller\.perod: unknown key 'perod'; did you mean 'period'"
    ):
        load_scenario(bad)
