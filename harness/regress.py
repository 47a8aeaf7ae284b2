"""Regression goldens on final-state error and integrated cost.

A golden file ``harness/goldens/<scenario>.json`` stores, per controller mode, the
final-state error norm ``|x(t_end)|_2`` and the integrated cost
``int_0^t_end (x'Qx + u'Ru) dt`` of one seeded run, with the tolerance band
``|got - want| <= abs + rel |want|`` stated in the file (taken from the scenario's
``[goldens]`` table when blessed). :func:`bless` rewrites a file deterministically
(sorted keys, fixed indentation, values rounded to 12 significant digits) so its diff
is reviewable; :func:`check` re-runs the scenario and compares.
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
from harness.scenario import Scenario, load_scenario

GOLDENS_DIR = Path(str(resources.files("harness") / "goldens"))
"""Folder of the golden files (``<scenario name>.json``)."""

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
        rel: Relative tolerance.
        abs: Absolute tolerance (units of each quantity).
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
    def from_json(cls, text: str, source: str = "<string>") -> Golden:
        """Parse a golden file; raises ValueError naming ``source`` on a malformed one."""
        try:
            data = json.loads(text)
            if data.get("format") != FORMAT_VERSION:
                raise ValueError(f"format {data.get('format')!r}, expected {FORMAT_VERSION}")
            tol = data["tolerance"]
            values = {
                str(m): {str(q): float(v) for q, v in vals.items()}
                for m, vals in data["modes"].items()
            }
            return cls(
                scenario=str(data["scenario"]),
                seed=int(data["seed"]),
                rel=float(tol["rel"]),
                abs=float(tol["abs"]),
                values=values,
                failed=tuple(data.get("failed_modes", ())),
            )
        except (ValueError, KeyError, TypeError, AttributeError) as err:
            raise ValueError(f"{source}: malformed golden file: {err}") from None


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


def load_golden(name: str, goldens_dir: Path | str = GOLDENS_DIR) -> Golden:
    """Read the golden of scenario ``name``; FileNotFoundError when it has none."""
    path = golden_path(name, goldens_dir)
    return Golden.from_json(path.read_text(encoding="utf-8"), source=str(path))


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
    path = golden_path(scenario.name, goldens_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(golden.to_json(), encoding="utf-8")
    tmp.replace(path)
    return golden


def compare(
    golden: Golden, values: Mapping[str, Mapping[str, float]], failed: Sequence[str] = ()
) -> Report:
    """Compare measured values with a golden."""
    problems = []
    for mode in sorted(set(golden.values) - set(values)):
        problems.append(f"mode {mode!r} has a golden but was not run")
    for mode in sorted(set(values) - set(golden.values)):
        problems.append(f"mode {mode!r} was run but has no golden (re-bless to add it)")
    for mode in sorted(set(failed) ^ set(golden.failed)):
        was = "failed" if mode in golden.failed else "succeeded"
        problems.append(f"mode {mode!r} {was} when blessed and does not now")
    comparisons = []
    for mode in golden.values:
        if mode not in values:
            continue
        for quantity, want in sorted(golden.values[mode].items()):
            got = float(values[mode].get(quantity, math.nan))
            tol = golden.abs + golden.rel * abs(want)
            comparisons.append(Comparison(mode, quantity, want, got, tol))
    return Report(golden.scenario, tuple(comparisons), tuple(problems))


def check(
    scenario: Scenario | str,
    modes: Sequence[str] | None = None,
    goldens_dir: Path | str = GOLDENS_DIR,
) -> Report:
    """Re-run a scenario with its golden's seed and compare.

    Args:
        scenario: A scenario, or a library name / file path, with a golden file.
        modes: Only these modes (default: every mode in the golden).
        goldens_dir: Folder of the golden files.

    Raises:
        FileNotFoundError: the scenario has no golden.
    """
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    golden = load_golden(scenario.name, goldens_dir)
    run_modes = tuple(golden.values) if modes is None else tuple(modes)
    values, failed = measure(scenario, golden.seed, run_modes)
    if modes is not None:
        golden = Golden(
            scenario=golden.scenario,
            seed=golden.seed,
            rel=golden.rel,
            abs=golden.abs,
            values={m: v for m, v in golden.values.items() if m in run_modes},
            failed=tuple(m for m in golden.failed if m in run_modes),
        )
    return compare(golden, values, failed)
