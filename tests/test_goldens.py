"""Regression goldens: final-state error and integrated cost of every library scenario.

Re-bless after an intended behaviour change with ``rhc-harness regress --bless`` and review
the diff of ``harness/goldens/*.json``.
"""

from __future__ import annotations

import functools
import json
import math

import pytest

from harness.regress import (
    Golden,
    GoldenFileError,
    bless,
    check,
    compare,
    golden_path,
    load_golden,
    measure,
    scenarios_with_goldens,
)
from harness.scenario import GoldenSpec, load_scenario

ALL_GOLDENS = scenarios_with_goldens()
ODE_GOLDENS = [n for n in ALL_GOLDENS if load_scenario(n).plant.kind == "ode"]
CASES = [(name, mode) for name in ALL_GOLDENS for mode in sorted(load_golden(name).values)]


def _deterministic(name: str) -> bool:
    """A measured solve delay depends on the machine, so such scenarios keep no golden."""
    scenario = load_scenario(name)
    return scenario.controller.options.get("delay_source") != "measured"


def test_every_ode_library_scenario_has_a_golden():
    from harness.scenario import list_scenarios

    ode = [n for n in list_scenarios() if load_scenario(n).plant.kind == "ode"]
    assert set(ode) <= set(ODE_GOLDENS), f"missing goldens: {sorted(set(ode) - set(ODE_GOLDENS))}"


def test_every_deterministic_library_scenario_has_a_golden():
    from harness.scenario import list_scenarios

    wanted = {n for n in list_scenarios() if _deterministic(n)}
    assert wanted <= set(ALL_GOLDENS), f"missing goldens: {sorted(wanted - set(ALL_GOLDENS))}"


@functools.cache
def _measured(name: str) -> tuple[dict, tuple[str, ...]]:
    """Every mode of a scenario run once on the golden's seed (shared by its mode cases)."""
    golden = load_golden(name)
    return measure(load_scenario(name), golden.seed, tuple(golden.values))


@pytest.mark.parametrize(("name", "mode"), CASES, ids=[f"{n}-{m}" for n, m in CASES])
def test_golden_matches(name, mode):
    values, failed = _measured(name)
    golden = load_golden(name)
    one = Golden(
        golden.scenario,
        golden.seed,
        golden.rel,
        golden.abs,
        {mode: golden.values[mode]},
        tuple(m for m in golden.failed if m == mode),
    )
    scenario = load_scenario(name)
    report = compare(
        one, {mode: values[mode]}, [m for m in failed if m == mode], band=scenario.goldens
    )
    # the band is the scenario's [goldens]: |got - want| <= abs + rel |want|
    assert report.ok, "\n".join([*report.problems, *(c.describe() for c in report.comparisons)])
    assert {c.quantity for c in report.comparisons} == {"final_state_error", "integrated_cost"}


@pytest.mark.parametrize("name", ALL_GOLDENS)
def test_golden_file_is_deterministically_formatted(name):
    text = golden_path(name).read_text(encoding="utf-8")
    golden = Golden.from_json(text, source=name)
    assert golden.to_json() == text  # re-writing gives the same bytes: reviewable diffs
    assert golden.scenario == name
    scenario = load_scenario(name)
    assert (golden.rel, golden.abs) == (scenario.goldens.rel, scenario.goldens.abs)


BAND = GoldenSpec(rel=0.01, abs=0.001)


def _golden(**kw) -> Golden:
    fields = {"rel": 0.01, "abs": 0.001, "values": {"ideal": {"final_state_error": 1.0}}}
    return Golden("x_v1", 0, **{**fields, **kw})


def test_compare_flags_a_value_outside_the_band():
    golden = _golden()
    inside = compare(golden, {"ideal": {"final_state_error": 1.0 + 0.0109}}, band=BAND)
    outside = compare(golden, {"ideal": {"final_state_error": 1.0 + 0.0111}}, band=BAND)
    assert inside.ok and not outside.ok  # band 0.001 + 0.01 * 1 = 0.011
    nan = compare(golden, {"ideal": {"final_state_error": math.nan}}, band=BAND)
    assert not nan.ok
    missing = compare(golden, {"ideal": {"final_state_error": 1.0}, "corrected": {}}, band=BAND)
    assert not missing.ok and "no golden" in missing.problems[0]


@pytest.mark.parametrize(("rel", "abs_"), [(1e9, 1e9), (-1.0, -1.0)])
def test_the_band_is_the_scenarios_not_the_files(rel, abs_):
    """A file saying rel = abs = 1e9 passes nothing the scenario's band fails, and a negative
    one fails nothing it passes; either is reported as differing from the scenario."""
    golden = _golden(rel=rel, abs=abs_)
    inside = compare(golden, {"ideal": {"final_state_error": 1.0 + 0.0109}}, band=BAND)
    outside = compare(golden, {"ideal": {"final_state_error": 1.5}}, band=BAND)
    assert [c.ok for c in inside.comparisons] == [True]
    assert [c.ok for c in outside.comparisons] == [False]
    assert inside.comparisons[0].tolerance == pytest.approx(0.011, rel=1e-12)
    for report in (inside, outside):
        assert not report.ok
        assert report.problems == (
            f"the golden file records the band rel {rel:g}, abs {abs_:g} but the scenario's "
            "[goldens] is rel 0.01, abs 0.001 (used); re-bless to record it",
        )
    assert compare(_golden(), {"ideal": {"final_state_error": 1.0}}, band=BAND).ok


def test_a_changed_plant_failure_status_fails():
    values = {"ideal": {"final_state_error": 1.0}}
    ok = compare(_golden(), values, [], band=BAND)
    now_fails = compare(_golden(), values, ["ideal"], band=BAND)
    now_succeeds = compare(_golden(failed=("ideal",)), values, [], band=BAND)
    assert ok.ok and not now_fails.ok and not now_succeeds.ok
    assert now_fails.problems == (
        "mode 'ideal' succeeded (plant failure) when blessed and now failed",
    )
    assert now_succeeds.problems == (
        "mode 'ideal' failed (plant failure) when blessed and now succeeded",
    )
    # the numbers are still compared and agree: only the status fails the report
    assert all(c.ok for c in now_fails.comparisons + now_succeeds.comparisons)


def test_a_golden_mode_that_was_not_run_fails():
    two = {"ideal": {"final_state_error": 1.0}, "delayed": {"final_state_error": 2.0}}
    report = compare(_golden(values=two), {"ideal": {"final_state_error": 1.0}}, band=BAND)
    assert not report.ok
    assert report.problems == ("mode 'delayed' has a golden but was not run",)
    assert [c.ok for c in report.comparisons] == [True]


@pytest.fixture(scope="module")
def short_ch2(tmp_path_factory):
    """thesis_ch2 cut to 1 s and blessed into a temporary folder: (scenario, folder, data)."""
    scenario = load_scenario("thesis_ch2_double_integrator_v1").with_overrides(duration=1.0)
    folder = tmp_path_factory.mktemp("goldens")
    bless(scenario, goldens_dir=folder)
    data = json.loads(golden_path(scenario.name, folder).read_text(encoding="utf-8"))
    return scenario, folder, data


def _check_tampered(short_ch2, tmp_path, change):
    scenario, folder, data = short_ch2
    tampered = json.loads(json.dumps(data))
    change(tampered)
    golden_path(scenario.name, tmp_path).write_text(json.dumps(tampered), encoding="utf-8")
    return check(scenario, goldens_dir=tmp_path)


def test_check_of_a_fresh_blessing_passes(short_ch2):
    scenario, folder, data = short_ch2
    report = check(scenario, goldens_dir=folder)
    assert report.ok, [*report.problems, *(c.describe() for c in report.comparisons)]
    assert data["tolerance"]["rel"] == scenario.goldens.rel
    assert data["tolerance"]["abs"] == scenario.goldens.abs


def test_check_ignores_a_loosened_file_band(short_ch2, tmp_path):
    def loosen(d):
        d["tolerance"]["abs"] = 1e9
        d["modes"]["ideal"]["integrated_cost"] *= 1.5

    report = _check_tampered(short_ch2, tmp_path, loosen)
    assert not report.ok
    assert "records the band rel" in report.problems[0]
    bad = [c for c in report.comparisons if not c.ok]
    assert [c.quantity for c in bad] == ["integrated_cost"]
    band = short_ch2[0].goldens
    assert bad[0].tolerance == band.abs + band.rel * bad[0].want  # the scenario's, not 1e9


def test_check_reports_a_golden_mode_the_scenario_does_not_run(short_ch2, tmp_path):
    def add_mode(d):
        d["modes"]["delayed"] = dict(d["modes"]["ideal"])

    report = _check_tampered(short_ch2, tmp_path, add_mode)
    assert report.problems == ("mode 'delayed' has a golden but was not run",)
    assert {c.mode for c in report.comparisons} == {"ideal"}


def _set(path: str, value):
    """A change of the blessed file's data: ``value`` at the dotted ``path``."""

    def change(d):
        *parents, last = path.split(".")
        for key in parents:
            d = d[key]
        d[last] = value

    return change


@pytest.mark.parametrize(
    ("change", "field", "expected"),
    [
        ("{", "not JSON", "Expecting property name"),
        ("[]", "(top level)", "a JSON object"),
        ('{"format": 1}', "scenario", "the field"),
        (_set("format", 2), "format", "expected 1"),
        (_set("seed", "zero"), "seed", "an integer >= 0"),
        (_set("tolerance.abs", "x"), "tolerance.abs", "a finite number"),
        (_set("modes.ideal.integrated_cost", "@huge"), "modes.ideal.integrated_cost", "finite"),
        (_set("modes.ideal.cost", 1.0), "modes.ideal", "exactly the quantities"),
        (_set("failed_modes", ["corrected"]), "failed_modes", "among ['ideal']"),
        (_set("seed", math.nan), "(text)", "NaN and Infinity are not JSON"),
        ("[" * 100_000 + "]" * 100_000, "(text)", "nested too deeply"),
    ],
)
def test_a_malformed_golden_file_is_one_line(short_ch2, tmp_path, change, field, expected):
    scenario, _, data = short_ch2
    if callable(change):
        tampered = json.loads(json.dumps(data))
        change(tampered)
        text = json.dumps(tampered).replace('"@huge"', "1e999")  # parses to inf
    else:
        text = change
    path = golden_path(scenario.name, tmp_path)
    path.write_text(text, encoding="utf-8")
    with pytest.raises(GoldenFileError) as err:
        load_golden(scenario.name, tmp_path)
    message = str(err.value)
    assert "\n" not in message and message.startswith(f"{path}: malformed golden file: {field}")
    assert expected in message and len(message) < len(str(path)) + 200
    # check() turns it into the report's one problem, without running anything
    report = check(scenario, goldens_dir=tmp_path)
    assert report.problems == (message,) and report.comparisons == ()


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("abs = 1e9", "goldens.abs: found 1000000000.0; expected a number in [0, 0.1]"),
        ("rel = -1e-3", "goldens.rel: found -0.001; expected a number in [0, 0.1]"),
        ("rel = 0.5", "goldens.rel: found 0.5; expected a number in [0, 0.1]"),
        ("rel = nan", "goldens.rel: found nan"),
        ("abs = inf", "goldens.abs: found inf"),
    ],
)
def test_scenario_goldens_table_is_validated(line, message):
    from harness.scenario import LIBRARY_DIR, ScenarioError, parse_scenario

    text = (LIBRARY_DIR / "thesis_ch2_double_integrator_v1.toml").read_text(encoding="utf-8")
    key = line.split()[0]
    head, table = text.split("[goldens]")
    table = "\n".join(line if row.startswith(f"{key} =") else row for row in table.split("\n"))
    with pytest.raises(ScenarioError) as err:
        parse_scenario(head + "[goldens]" + table, source="case.toml")
    assert str(err.value).startswith(f"case.toml: {message}")
