"""The plant registry: kind name -> module, imported only when a scenario names it.

Each plant module (``harness/plants/<kind>.py``) exposes a frozen dataclass ``Params``
(every field defaulted and documented with its unit, the physics step as ``dt`` in s)
and ``build(params, nominal, disturbance) -> Plant``. Importing this package does not
import MuJoCo or pymunk; :func:`plant_module` imports the one module asked for.

A kind outside :data:`PLANTS` is a plant plugin (:mod:`harness.plugins`: registered from
Python or an installed ``rhc_testbed.plants`` entry point); :func:`build_plant` calls its
factory with the scenario's ``[plant]`` table as keyword arguments.
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import Any

from harness.plants.base import Disturbance, Plant, PlantFailure, PlantSegment

PLANTS: dict[str, str] = {
    "ode": "harness.plants.ode",
    "mujoco_rover": "harness.plants.mujoco_rover",
    "mujoco_formation": "harness.plants.mujoco_formation",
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
    "plant_factory",
    "plant_module",
]


def plant_factory(kind: str) -> Any:
    """The factory of plant plugin ``kind`` (:mod:`harness.plugins`), or None."""
    from harness import plugins

    return None if kind in PLANTS else plugins.lookup("plants", kind)


def _build_plugin_plant(
    kind: str, params: Any, nominal: Any, disturbance: Disturbance | None
) -> Plant:
    factory = plant_factory(kind)
    if factory is None:
        from harness import plugins

        known = ", ".join(sorted([*PLANTS, *plugins.names("plants")]))
        raise ValueError(f"unknown plant kind {kind!r}; known kinds: {known}")
    plant = factory(nominal=nominal, disturbance=disturbance, **dict(params))
    missing = [a for a in ("reset", "measure", "advance") if not callable(getattr(plant, a, None))]
    if missing or not hasattr(plant, "time"):
        raise TypeError(
            f"plant plugin {kind!r} returned {type(plant).__name__}, which lacks "
            f"{', '.join(missing) or 'time'}; expected a harness.plants.base.Plant"
        )
    return plant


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

    A ``kind`` outside :data:`PLANTS` is a plant plugin (:mod:`harness.plugins`): its factory
    is called as ``factory(nominal=..., disturbance=..., **params)``, ``params`` the mapping
    of the scenario's ``[plant]`` table (``dt`` included).

    Raises:
        TypeError: ``params`` is not an instance of the plant's ``Params``, or a plugin
            returned something that is not a Plant.
        ValueError: ``kind`` is neither built in nor a plugin.
    """
    if kind not in PLANTS:
        return _build_plugin_plant(kind, params, nominal, disturbance)
    module = plant_module(kind)
    if not isinstance(params, module.Params):
        raise TypeError(
            f"plant {kind!r} needs a {module.__name__}.Params instance, got {type(params).__name__}"
        )
    return module.build(params, nominal, disturbance)
