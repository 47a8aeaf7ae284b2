"""Regression goldens: final-state error and integrated cost of every library scenario.

Re-bless after an intended behaviour change with ``rhc-harness regress --bless`` and review
the diff of ``harness/goldens/*.json``.
"""

from __future__ import annotations

import functools
import math

import pytest

from harness.regress import (
    Golden,
    compare,
    golden_path,
    load_golden,
    measure,
    scenarios_with_goldens,
)
from harness.scenario import load_scenario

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
    report = compare(one, {mode: values[mode]}, [m for m in failed if m == mode])
    # the tolerance band is the golden file's own: |got - want| <= abs + rel |want|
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


def test_compare_flags_a_value_outside_the_band():
    golden = Golden("x_v1", 0, rel=0.01, abs=0.001, values={"ideal": {"final_state_error": 1.0}})
    inside = compare(golden, {"ideal": {"final_state_error": 1.0 + 0.0109}})  # band 0.011
    outside = compare(golden, {"ideal": {"final_state_error": 1.0 + 0.0111}})
    assert inside.ok and not outside.ok
    nan = compare(golden, {"ideal": {"final_state_error": math.nan}})
    assert not nan.ok
    missing = compare(golden, {"ideal": {"final_state_error": 1.0}, "corrected": {}})
    assert not missing.ok and "no golden" in missing.problems[0]
