"""The plant registry: kind name -> module, imported only when a scenario names it.

Each plant module (``harness/plants/<kind>.py``) exposes a frozen dataclass ``Params``
(every field defaulted and documented with its unit, the physics step as ``dt`` in s)
and ``build(params, nominal, disturbance) -> Plant``. Importing this package does not
import MuJoCo or pymunk; :func:`plant_module` imports the one module asked for.
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import Any

from harness.plants.base import Disturbance, Plant, PlantFailure, PlantSegment

PLANTS: dict[str, str] = {
    "ode": "harness.plants.ode",
    "mujoco_rover": "harness.plants.mujoco_rover",
    "pymunk_rover": "harness.plants.pymunk_rover",
}
"""Plant kind (as written in a scenario's ``[plant] kind``) -> module path."""

__all__ = [
    "PLANTS",
    "Disturbance",
    "Plant",
    "PlantFailure",
    "PlantSegment",
    "build_plant",
    "params_type",
    "plant_module",
]


def plant_module(kind: str) -> ModuleType:
    """Import and return the module implementing plant ``kind``.

    Raises:
        ValueError: ``kind`` is not in :data:`PLANTS`.
        ImportError: the module (or the physics engine it needs) cannot be imported.
    """
    try:
        module_name = PLANTS[kind]
    except KeyError:
        raise ValueError(
            f"unknown plant kind {kind!r}; known kinds: {', '.join(sorted(PLANTS))}"
        ) from None
    module = importlib.import_module(module_name)
    for attr in ("Params", "build"):
        if not hasattr(module, attr):
            raise ImportError(f"plant module {module_name} does not define {attr!r}")
    return module


def params_type(kind: str) -> type:
    """The frozen ``Params`` dataclass of plant ``kind``."""
    return plant_module(kind).Params


def build_plant(
    kind: str, params: Any, nominal: Any, disturbance: Disturbance | None = None
) -> Plant:
    """Build plant ``kind`` from its ``Params`` instance, the nominal model and a disturbance.

    Raises:
        TypeError: ``params`` is not an instance of the plant's ``Params``.
    """
    module = plant_module(kind)
    if not isinstance(params, module.Params):
        raise TypeError(
            f"plant {kind!r} needs a {module.__name__}.Params instance, got {type(params).__name__}"
        )
    return module.build(params, nominal, disturbance)
