"""Checks shared by the solver settings dataclasses, and the one error type they raise.

Every solver's settings dataclass lives next to its solver (``BSplineFlatSettings`` in
``bspline_flat.py``, ...) and states its defaults, limits and checks there, once; the solver
constructors take an instance and never restate them. A rejected field raises
:class:`SettingsError`, which names the field, what was found and what is expected (the
scenario parser reports it at the field's path in the file).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

__all__ = ["SettingsError", "check_bool", "check_choice", "check_int", "check_positive"]


class SettingsError(ValueError):
    """A settings field is out of its domain.

    Attributes:
        field: Name of the rejected field.
        detail: ``"found ...; expected ..."``.
    """

    def __init__(self, owner: str, field: str, found: Any, expected: str) -> None:
        self.field = field
        self.detail = f"found {found!r}; expected {expected}"
        super().__init__(f"{owner}.{field}: {self.detail}")


def check_int(settings: Any, name: str, low: int, high: int | None = None) -> None:
    """Field ``name`` of ``settings`` must be an int in ``[low, high]`` (``high`` None: no cap)."""
    value = getattr(settings, name)
    if (
        not isinstance(value, int)
        or isinstance(value, bool)
        or value < low
        or (high is not None and value > high)
    ):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise SettingsError(type(settings).__name__, name, value, f"an int {bound}")


def check_positive(settings: Any, name: str) -> None:
    """Field ``name`` of ``settings`` must be a finite number > 0."""
    value = getattr(settings, name)
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not math.isfinite(value)
        or not value > 0
    ):
        raise SettingsError(type(settings).__name__, name, value, "a finite number > 0")


def check_choice(settings: Any, name: str, choices: Sequence[str]) -> None:
    """Field ``name`` of ``settings`` must be one of ``choices``."""
    value = getattr(settings, name)
    if value not in choices:
        raise SettingsError(
            type(settings).__name__, name, value, f"one of {', '.join(map(repr, choices))}"
        )


def check_bool(settings: Any, name: str) -> None:
    """Field ``name`` of ``settings`` must be a bool."""
    value = getattr(settings, name)
    if not isinstance(value, bool):
        raise SettingsError(type(settings).__name__, name, value, "true or false")
