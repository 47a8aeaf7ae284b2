"""Regression goldens of the library formation scenarios (``harness/goldens/formations``):
cost, final error, formation error and smallest separation per mode, in
``harness.regress.FORMATION_BAND``.

Re-bless after an intended behaviour change with ``rhc-harness regress --bless NAME`` and
review the diff of ``harness/goldens/formations/*.json``.
"""

from __future__ import annotations

import pytest

from harness.formation import load_formation
from harness.regress import (
    FORMATION_BAND,
    FORMATION_QUANTITIES,
    Golden,
    check_formation,
    formation_golden_dir,
    formation_names_with_goldens,
    load_golden,
)

FORMATIONS = formation_names_with_goldens()
LIBRARY = ("formation_square_v1", "formation_wedge_v1", "formation_swap_v1")


def test_the_library_formations_have_goldens():
    assert set(LIBRARY) <= set(FORMATIONS)


@pytest.mark.parametrize("name", FORMATIONS)
def test_formation_golden_matches(name):
    report = check_formation(load_formation(name))
    assert report.ok, "\n".join([*report.problems, *(c.describe() for c in report.comparisons)])
    modes = load_formation(name).run.modes
    assert {(c.mode, c.quantity) for c in report.comparisons} == {
        (m, q) for m in modes for q in FORMATION_QUANTITIES
    }


@pytest.mark.parametrize("name", FORMATIONS)
def test_formation_golden_file_is_deterministic_and_records_the_band(name):
    path = formation_golden_dir() / f"{name}.json"
    golden = load_golden(name, formation_golden_dir(), FORMATION_QUANTITIES)
    assert path.read_text(encoding="utf-8") == golden.to_json()
    assert (golden.rel, golden.abs) == (FORMATION_BAND.rel, FORMATION_BAND.abs)
    assert golden.seed == load_formation(name).run.seeds[0]


def test_a_formation_golden_with_the_one_ocp_quantities_is_refused():
    text = Golden("x_v1", 0, 1e-6, 1e-9, {"centralised": {"cost": 1.0}}).to_json()
    with pytest.raises(ValueError, match="modes.centralised: found \\['cost'\\]; expected"):
        Golden.from_json(text, "f.json", FORMATION_QUANTITIES)
