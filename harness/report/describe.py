"""The scenario in words: what the controller designs on and what the plant does that it does
not model, read from a resolved scenario (the ``scenario.json`` of a run folder).

Each phrase is plain text (the pages escape it). The lists below name, per plant kind, the
parameters that make the plant differ from the nominal model and the value at which that
effect is absent; only parameters away from that value are reported.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["MODEL_WORDS", "model_words", "plant_effects", "plant_words"]

MODEL_WORDS: dict[str, str] = {
    "double_integrator_2d": (
        "2D double integrator: x = [p_x, v_x, p_y, v_y] (m, m/s), u = [a_x, a_y] (m/s^2), "
        "x1' = x2, x2' = u1, x3' = x4, x4' = u2"
    ),
    "dynamic_unicycle": (
        "dynamic unicycle with force and torque inputs (mass, yaw inertia and the off-axis "
        "distance La as parameters), linearised exactly through its flat map"
    ),
    "van_der_pol": "controlled Van der Pol oscillator: x1' = x2, x2' = -x1 + (1 - x1^2) x2 + u",
}
"""The built-in nominal models in words (a registered model is named by its name only)."""

# (parameter, phrase, unit, value at which the effect is absent)
_MUJOCO_EFFECTS: tuple[tuple[str, str, str, float], ...] = (
    ("actuator_lag", "first-order motor lag", "s", 0.0),
    ("wheel_damping", "viscous wheel-bearing damping", "N m s/rad", 0.0),
    ("wheel_frictionloss", "Coulomb wheel-bearing friction", "N m", 0.0),
    ("caster_friction", "caster friction coefficient", "", 0.0),
    ("mass_factor", "nominal mass / true mass", "", 1.0),
    ("inertia_factor", "nominal yaw inertia / true inertia", "", 1.0),
    ("nominal_gear_factor", "assumed gear / true gear", "", 1.0),
    ("heading_noise", "initial heading error (standard deviation)", "rad", 0.0),
)
_PYMUNK_EFFECTS: tuple[tuple[str, str, str, float], ...] = (
    ("actuator_lag", "first-order motor lag", "s", 0.0),
    ("linear_damping", "viscous drag on the chassis", "N s/m", 0.0),
    ("angular_damping", "viscous drag on the yaw rate", "N m s/rad", 0.0),
    ("wheel_damping", "viscous wheel-bearing damping", "N s/m", 0.0),
    ("rolling_resistance", "rolling-resistance coefficient", "", 0.0),
    ("com_offset", "centre of mass behind the axle", "m", 0.0),
    ("nominal_mass_scale", "nominal mass / true mass", "", 1.0),
    ("nominal_inertia_scale", "nominal yaw inertia / true inertia", "", 1.0),
    ("wheel_friction", "wheel-ground friction coefficient (wheels can slip)", "", math.inf),
    ("torque_limit", "motor torque limit", "N m", math.inf),
)
_EFFECTS = {"mujoco_rover": _MUJOCO_EFFECTS, "pymunk_rover": _PYMUNK_EFFECTS}
_ALWAYS = {
    "mujoco_rover": (
        "rigid-body contact physics (MuJoCo): wheel-ground friction, a caster, chassis "
        "dynamics and the flat map's input path, none of which the nominal model holds"
    ),
    "pymunk_rover": "planar rigid-body physics (pymunk) of a two-wheeled rover",
}

_DISTURBANCE_WORDS = {
    "uniform_random": "uniform random state perturbation",
    "sinusoid_state": "state-dependent sinusoid",
    "constant": "constant additive perturbation",
    "step": "step perturbation",
    "impulse": "impulse perturbation",
    "callable": "user-supplied perturbation",
}


def _num(value: Any) -> float | None:
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def _params(plant: Mapping[str, Any]) -> Mapping[str, Any]:
    params = plant.get("params")
    return params if isinstance(params, Mapping) else plant


def model_words(scenario: Mapping[str, Any]) -> str:
    """The nominal model the controller designs on, in words."""
    model = scenario.get("model", {}) if isinstance(scenario.get("model"), Mapping) else {}
    name = str(model.get("name", "?"))
    words = MODEL_WORDS.get(name, f"registered model {name!r}")
    params = model.get("params") or {}
    if isinstance(params, Mapping) and params:
        words += " (" + ", ".join(f"{k} = {v}" for k, v in params.items()) + ")"
    return words


def _disturbance_words(d: Mapping[str, Any]) -> str:
    kind = str(d.get("kind", "?"))
    head = _DISTURBANCE_WORDS.get(kind, f"disturbance {kind!r}")
    if kind == "sinusoid_state":
        amp = d.get("amp", "?")
        pairs = d.get("pairs") or []
        terms = ", ".join(
            f"x{int(a) + 1}' += {amp} sin(t x{int(b) + 1})"
            for a, b in pairs
            if isinstance(a, int | float) and isinstance(b, int | float)
        )
        return f"{head}: {terms}" if terms else head
    rest = {k: v for k, v in d.items() if k != "kind"}
    return head + (": " + ", ".join(f"{k} = {v}" for k, v in rest.items()) if rest else "")


def plant_effects(plant: Mapping[str, Any]) -> list[str]:
    """The plant's parameters that the nominal model does not hold, each as a phrase."""
    kind = str(plant.get("kind", "?"))
    params = _params(plant)
    out = []
    for name, phrase, unit, absent in _EFFECTS.get(kind, ()):
        value = _num(params.get(name))
        if value is None or value == absent:
            continue
        out.append(f"{phrase}: {name} = {value:g}" + (f" {unit}" if unit else ""))
    return out


def plant_words(scenario: Mapping[str, Any]) -> list[str]:
    """What makes the plant differ from the nominal model: one phrase per effect."""
    plant = scenario.get("plant", {}) if isinstance(scenario.get("plant"), Mapping) else {}
    kind = str(plant.get("kind", "?"))
    disturbances: Sequence[Any] = scenario.get("disturbance") or []
    lines = []
    if kind == "ode":
        lines.append(
            "the nominal model itself, integrated finely "
            f"({plant.get('integrator', '?')}, dt = {plant.get('dt', '?')} s), plus the "
            "perturbations below"
        )
    elif kind in _ALWAYS:
        lines.append(_ALWAYS[kind])
    else:
        lines.append(f"plant kind {kind!r}")
    lines += plant_effects(plant)
    lines += [_disturbance_words(d) for d in disturbances if isinstance(d, Mapping)]
    if kind == "ode" and not disturbances:
        lines.append("no perturbation: the plant is the nominal model")
    return lines
