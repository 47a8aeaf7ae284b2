"""Regression goldens on final-state error and integrated cost.

A golden file ``harness/goldens/<scenario>.json`` stores, per controller mode, the
final-state error norm ``|x(t_end)|_2`` and the integrated cost
``int_0^t_end (x'Qx + u'Ru) dt`` of one seeded run, and the modes whose run ended in a
plant failure. The tolerance band ``|got - want| <= abs + rel |want|`` is always the
scenario's ``[goldens]`` table (validated there: finite, non-negative, capped); the file
repeats the band it was blessed with, for the reader, and a file whose band differs from
the scenario's is reported, never used. :func:`bless` rewrites a file deterministically
(sorted keys, fixed indentation, values rounded to 12 significant digits) so its diff is
reviewable; :func:`check` re-runs the scenario's modes and compares: a number outside its
band, a mode whose plant-failure status changed, a mode in the golden that was not run or a
run mode without a golden each fail the check. A malformed golden file is one line naming
the file, the field, what was found and what was expected.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from harness import metrics
from harness.scenario import GoldenSpec, Scenario, load_scenario

GOLDENS_DIR = Path(str(resources.files("harness") / "goldens"))
"""Folder of the golden files (``<scenario name>.json``)."""

QUANTITIES = ("final_state_error", "integrated_cost")
"""What a golden stores per mode (the keys of :func:`measure_log`)."""

FORMAT_VERSION = 1
"""Version of the golden file layout."""

_SIGNIFICANT = 12
"""Significant digits written: far below any tolerance, stable across platforms' last bits."""


def measure_log(log: Any, scenario: Scenario) -> dict[str, float]:
    """The golden quantities of one run log (definitions of :mod:`harness.metrics`).

    ``final_state_error = |x(t_end)|_2``; ``integrated_cost = int (x'Qx + u'Ru) dt`` over
    the physics steps (trapezoid for the state term, exact for the held input).
    """
    return {
        "final_state_error": metrics.final_state_error(log.x),
        "integrated_cost": metrics.integrated_cost(
            log.t, log.x, log.u, scenario.ocp.Q_array, scenario.ocp.R_array
        ),
    }


@dataclass(frozen=True)
class Golden:
    """The content of one golden file.

    Attributes:
        scenario: Scenario name (also the file name).
        seed: Seed of the runs.
        rel: Relative tolerance it was blessed with (informative: checks use the
            scenario's ``[goldens]``).
        abs: Absolute tolerance it was blessed with (units of each quantity; informative).
        values: ``{mode: {quantity: value}}``.
        failed: Modes whose run ended in a plant failure when blessed (kept, flagged).
    """

    scenario: str
    seed: int
    rel: float
    abs: float
    values: Mapping[str, Mapping[str, float]]
    failed: tuple[str, ...] = ()

    def to_json(self) -> str:
        """Deterministic JSON text (sorted keys, 2-space indent, trailing newline)."""
        data = {
            "format": FORMAT_VERSION,
            "scenario": self.scenario,
            "seed": self.seed,
            "tolerance": {
                "rel": self.rel,
                "abs": self.abs,
                "rule": "|got - want| <= abs + rel * |want|",
            },
            "failed_modes": sorted(self.failed),
            "modes": {
                mode: {q: _round(v) for q, v in sorted(vals.items())}
                for mode, vals in sorted(self.values.items())
            },
        }
        return json.dumps(data, indent=2, sort_keys=True, allow_nan=False) + "\n"

    @classmethod
    def from_json(
        cls, text: str, source: str = "<string>", quantities: Sequence[str] = QUANTITIES
    ) -> Golden:
        """Parse and validate a golden file (each mode holding exactly ``quantities``).

        Raises:
            GoldenFileError: not JSON, or a field missing, of the wrong type or not finite;
                one line naming ``source``, the field, what was found and what was expected.
        """

        def bad(field: str, found: object, expected: str) -> GoldenFileError:
            shown = repr(found)
            shown = shown if len(shown) <= 60 else shown[:57] + "..."
            return GoldenFileError(
                f"{source}: malformed golden file: {field}: found {shown}; expected {expected}"
            )

        def constant(name: str) -> float:
            raise bad("(text)", name, "finite JSON numbers (NaN and Infinity are not JSON)")

        try:
            data = json.loads(text, parse_constant=constant)
        except json.JSONDecodeError as err:
            raise GoldenFileError(f"{source}: malformed golden file: not JSON: {err}") from None
        except RecursionError:
            raise bad("(text)", "arrays or objects nested too deeply", "a golden file") from None
        if not isinstance(data, dict):
            raise bad("(top level)", type(data).__name__, "a JSON object")
        for key in ("format", "scenario", "seed", "tolerance", "modes"):
            if key not in data:
                raise bad(key, "nothing", "the field (re-bless to rewrite the file)")
        if data["format"] != FORMAT_VERSION:
            raise bad("format", data["format"], str(FORMAT_VERSION))
        if not isinstance(data["scenario"], str):
            raise bad("scenario", data["scenario"], "the scenario name, a string")
        seed = data["seed"]
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise bad("seed", seed, "an integer >= 0")
        tol = data["tolerance"]
        if not isinstance(tol, dict):
            raise bad("tolerance", tol, "an object with rel and abs")
        for key in ("rel", "abs"):
            if not _is_finite_number(tol.get(key)):
                raise bad(f"tolerance.{key}", tol.get(key, "nothing"), "a finite number")
        modes = data["modes"]
        if not isinstance(modes, dict) or not modes:
            raise bad("modes", modes, "a non-empty object {mode: {quantity: value}}")
        values: dict[str, dict[str, float]] = {}
        for mode, vals in modes.items():
            if not isinstance(vals, dict) or set(vals) != set(quantities):
                found = sorted(vals) if isinstance(vals, dict) else vals
                raise bad(f"modes.{mode}", found, f"exactly the quantities {list(quantities)}")
            for quantity, value in vals.items():
                if not _is_finite_number(value):
                    raise bad(f"modes.{mode}.{quantity}", value, "a finite number")
            values[mode] = {q: float(v) for q, v in vals.items()}
        failed = data.get("failed_modes", [])
        if not isinstance(failed, list) or not all(
            isinstance(m, str) and m in values for m in failed
        ):
            raise bad("failed_modes", failed, f"a list of modes among {sorted(values)}")
        return cls(
            scenario=data["scenario"],
            seed=seed,
            rel=float(tol["rel"]),
            abs=float(tol["abs"]),
            values=values,
            failed=tuple(failed),
        )


class GoldenFileError(ValueError):
    """A golden file is unreadable or malformed; the message is one line naming the file."""


def _is_finite_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _round(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError(f"golden values must be finite, got {value}")
    return float(f"{value:.{_SIGNIFICANT}g}")


@dataclass(frozen=True)
class Comparison:
    """One checked number: ``ok`` when ``|got - want| <= tolerance``."""

    mode: str
    quantity: str
    want: float
    got: float
    tolerance: float

    @property
    def ok(self) -> bool:
        """Within the band (NaN never is)."""
        return bool(abs(self.got - self.want) <= self.tolerance)

    def describe(self) -> str:
        """One line for the regression report."""
        flag = "ok  " if self.ok else "FAIL"
        return (
            f"{flag} {self.mode:<11} {self.quantity:<18} want {self.want:.6g}  got "
            f"{self.got:.6g}  |diff| {abs(self.got - self.want):.3g} <= {self.tolerance:.3g}"
        )


@dataclass(frozen=True)
class Report:
    """Result of checking one scenario's golden."""

    scenario: str
    comparisons: tuple[Comparison, ...]
    problems: tuple[str, ...] = ()
    """Structural mismatches: modes missing on either side, failures that changed."""

    @property
    def ok(self) -> bool:
        """Every number within its band and no structural mismatch."""
        return not self.problems and all(c.ok for c in self.comparisons)


def golden_path(name: str, goldens_dir: Path | str = GOLDENS_DIR) -> Path:
    """Path of the golden file of scenario ``name``."""
    return Path(goldens_dir) / f"{name}.json"


def scenarios_with_goldens(goldens_dir: Path | str = GOLDENS_DIR) -> list[str]:
    """Scenario names that have a golden file, sorted."""
    return sorted(p.stem for p in Path(goldens_dir).glob("*.json"))


def load_golden(
    name: str, goldens_dir: Path | str = GOLDENS_DIR, quantities: Sequence[str] = QUANTITIES
) -> Golden:
    """Read the golden of scenario ``name`` (each mode holding exactly ``quantities``).

    Raises:
        FileNotFoundError: the scenario has no golden file.
        GoldenFileError: the file is unreadable or malformed (one line naming it).
    """
    path = golden_path(name, goldens_dir)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError) as err:
        raise GoldenFileError(f"{path}: unreadable golden file: {err}") from None
    return Golden.from_json(text, source=str(path), quantities=quantities)


def measure(
    scenario: Scenario, seed: int, modes: Sequence[str] | None = None
) -> tuple[dict[str, dict[str, float]], tuple[str, ...]]:
    """Run the modes on one seed; returns ``({mode: quantities}, failed modes)``."""
    from harness.experiment import compare_scenario

    logs = compare_scenario(scenario, modes=modes, seed=seed)
    values = {mode: measure_log(log, scenario) for mode, log in logs.items()}
    failed = tuple(mode for mode, log in logs.items() if log.failure is not None)
    return values, failed


def bless(
    scenario: Scenario, seed: int | None = None, goldens_dir: Path | str = GOLDENS_DIR
) -> Golden:
    """Run every mode of ``scenario`` and write its golden file; returns what was written.

    The file is written to a temporary sibling and renamed, so it is never half-written.
    """
    seed = scenario.seed if seed is None else seed
    values, failed = measure(scenario, seed)
    golden = Golden(
        scenario=scenario.name,
        seed=seed,
        rel=scenario.goldens.rel,
        abs=scenario.goldens.abs,
        values=values,
        failed=failed,
    )
    write_golden(golden, goldens_dir)
    return golden


def write_golden(golden: Golden, goldens_dir: Path | str = GOLDENS_DIR) -> Path:
    """Write ``golden`` to its file in ``goldens_dir`` through a temporary sibling and a
    rename, so it is never half-written; returns the path."""
    path = golden_path(golden.scenario, goldens_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(golden.to_json(), encoding="utf-8")
    tmp.replace(path)
    return path


def compare(
    golden: Golden,
    values: Mapping[str, Mapping[str, float]],
    failed: Sequence[str] = (),
    *,
    band: GoldenSpec,
) -> Report:
    """Compare measured values with a golden, in the scenario's tolerance ``band``.

    Args:
        golden: The golden.
        values: ``{mode: {quantity: value}}`` of the modes that were run.
        failed: Modes whose run ended in a plant failure.
        band: The scenario's ``[goldens]`` table, ``|got - want| <= abs + rel |want|``; a
            golden file recording another band is reported as a problem.
    """
    problems = []
    if (golden.rel, golden.abs) != (band.rel, band.abs):
        problems.append(
            f"the golden file records the band rel {golden.rel:g}, abs {golden.abs:g} but the "
            f"scenario's [goldens] is rel {band.rel:g}, abs {band.abs:g} (used); re-bless to "
            "record it"
        )
    for mode in sorted(set(golden.values) - set(values)):
        problems.append(f"mode {mode!r} has a golden but was not run")
    for mode in sorted(set(values) - set(golden.values)):
        problems.append(f"mode {mode!r} was run but has no golden (re-bless to add it)")
    for mode in sorted((set(failed) ^ set(golden.failed)) & set(values) & set(golden.values)):
        was, now = ("failed", "succeeded") if mode in golden.failed else ("succeeded", "failed")
        problems.append(f"mode {mode!r} {was} (plant failure) when blessed and now {now}")
    comparisons = []
    for mode in golden.values:
        if mode not in values:
            continue
        for quantity, want in sorted(golden.values[mode].items()):
            got = float(values[mode].get(quantity, math.nan))
            tol = band.abs + band.rel * abs(want)
            comparisons.append(Comparison(mode, quantity, want, got, tol))
    return Report(golden.scenario, tuple(comparisons), tuple(problems))


def check(
    scenario: Scenario | str,
    modes: Sequence[str] | None = None,
    goldens_dir: Path | str = GOLDENS_DIR,
) -> Report:
    """Re-run a scenario's modes with its golden's seed and compare in its ``[goldens]`` band.

    A malformed golden file, or one for another scenario, gives a report with that one
    problem and nothing run.

    Args:
        scenario: A scenario, or a library name / file path, with a golden file.
        modes: Only these modes (default: the scenario's ``controller.modes``); the golden's
            other modes are then not compared.
        goldens_dir: Folder of the golden files.

    Raises:
        FileNotFoundError: the scenario has no golden.
    """
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    try:
        golden = load_golden(scenario.name, goldens_dir)
    except GoldenFileError as err:
        return Report(scenario.name, (), (str(err),))
    if golden.scenario != scenario.name:
        path = golden_path(scenario.name, goldens_dir)
        return Report(
            scenario.name,
            (),
            (f"{path}: golden file is for scenario {golden.scenario!r}, not {scenario.name!r}",),
        )
    run_modes = tuple(scenario.modes if modes is None else modes)
    if modes is not None:
        golden = Golden(
            scenario=golden.scenario,
            seed=golden.seed,
            rel=golden.rel,
            abs=golden.abs,
            values={m: v for m, v in golden.values.items() if m in run_modes},
            failed=tuple(m for m in golden.failed if m in run_modes),
        )
    values, failed = measure(scenario, golden.seed, run_modes)
    return compare(golden, values, failed, band=scenario.goldens)


# ------------------------------------------------------------------------------ formations

FORMATION_GOLDENS_DIR = GOLDENS_DIR / "formations"
"""Folder of the formation scenarios' golden files (``<name>.json``, the same layout)."""

FORMATION_QUANTITIES = ("cost", "final_error_max", "formation_error", "min_separation")
"""What a formation golden stores per mode (:func:`harness.formation.formation_metrics`)."""

FORMATION_BAND = GoldenSpec(rel=1e-6, abs=1e-9)
"""The formation goldens' band ``|got - want| <= abs + rel |want|`` (a formation scenario has
no ``[goldens]`` table). Measured 2026-12-15 on the three library formations' golden seeds:
the starts scaled by 1 +- 1e-13 (a stand-in for another platform's round-off) move the values
by at most 2.8e-10 relative (square and wedge; 5.7e-12 for the swap), 1 + 1e-16 not at all,
and repeated runs are bit-identical (``tests/test_formation_cli.py``); rel = 1e-6 leaves a
factor 3600 over that; abs = 1e-9 only widens the band of values near zero."""


def formation_golden_dir(goldens_dir: Path | str = GOLDENS_DIR) -> Path:
    """The formation goldens' folder under ``goldens_dir``."""
    return Path(goldens_dir) / "formations"


def formation_names_with_goldens(goldens_dir: Path | str = GOLDENS_DIR) -> list[str]:
    """Formation scenario names that have a golden file, sorted."""
    return scenarios_with_goldens(formation_golden_dir(goldens_dir))


def measure_formation(
    scenario: Any, seed: int, modes: Sequence[str] | None = None
) -> tuple[dict[str, dict[str, float]], tuple[str, ...]]:
    """Run a formation scenario's modes on one seed; ``({mode: quantities}, failed modes)``."""
    from harness.formation import compare_formation, formation_metrics

    logs = compare_formation(scenario, seed, modes)
    values = {}
    for mode, log in logs.items():
        m = formation_metrics(log)
        values[mode] = {q: m[q] for q in FORMATION_QUANTITIES}
    failed = tuple(mode for mode, log in logs.items() if log.failure is not None)
    return values, failed


def bless_formation(scenario: Any, goldens_dir: Path | str = GOLDENS_DIR) -> Golden:
    """Run every mode of a formation scenario on its first seed and write its golden."""
    seed = scenario.run.seeds[0]
    values, failed = measure_formation(scenario, seed)
    golden = Golden(scenario.name, seed, FORMATION_BAND.rel, FORMATION_BAND.abs, values, failed)
    write_golden(golden, formation_golden_dir(goldens_dir))
    return golden


def check_formation(scenario: Any, goldens_dir: Path | str = GOLDENS_DIR) -> Report:
    """Re-run a formation scenario's modes on its golden's seed and compare in
    :data:`FORMATION_BAND` (a malformed golden: a report with that one problem).

    Raises:
        FileNotFoundError: the scenario has no golden.
    """
    folder = formation_golden_dir(goldens_dir)
    try:
        golden = load_golden(scenario.name, folder, FORMATION_QUANTITIES)
    except GoldenFileError as err:
        return Report(scenario.name, (), (str(err),))
    if golden.scenario != scenario.name:
        path = golden_path(scenario.name, folder)
        return Report(
            scenario.name,
            (),
            (f"{path}: golden file is for scenario {golden.scenario!r}, not {scenario.name!r}",),
        )
    values, failed = measure_formation(scenario, golden.seed)
    return compare(golden, values, failed, band=FORMATION_BAND)
