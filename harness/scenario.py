"""Scenario files: TOML -> frozen, validated dataclasses.

This is the only module that parses configuration. A scenario names the plant, the
nominal model, the optimal control problem, the solver, the controller mode(s), the
disturbances, the initial state, the duration and the seeds. Any defect is reported
as one :class:`ScenarioError` whose message names the file, the field path
(``ocp.Q``), what was found and what is expected.

Layout of a file (see ``docs/scenarios.md`` for the full reference)::

    name = "thesis_ch4_delay_v1"          # versioned: must end in _vN
    description = "..."
    [plant]       kind = "ode", then the plant's own Params fields (dt, ...)
    [model]       name = "double_integrator_2d", then the model constructor's arguments
    [ocp]         horizon, Q, R, terminal, P, alpha, kappa, terminal_set, u_min, u_max
    [solver]      name = "bspline_flat", then the solver's settings fields
    [controller]  modes, period, then ControllerSettings fields (delay_source, correction, ...)
    [[disturbance]]  kind = "...", then that disturbance's params fields (zero or more tables)
    [run]         x0, duration, seeds
    [robustness]  optional: b, region_radius, n_samples, region_radii
    [estimator]   optional: rhc.estimation.EstimatorSettings fields (the ``+observer`` modes)
    [goldens]     optional: rel, abs

Parameters of plants, solvers, controllers and disturbances are validated generically
against the owning module's frozen dataclass from its type hints (unknown key, wrong
type, wrong number of entries), so the scenario format follows those modules without
being edited when they gain a field.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
import inspect
import json
import re
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from harness.runner import whole_multiple
from harness.typed_toml import (
    FieldError,
    InvalidField,
    build_dataclass,
    check_choice,
    check_keys,
    closest,
    coerce,
    coerce_array,
    describe,
    did_you_mean,
    drop_none,
    field_error,
    finite_float,
    join_path,
    library_names,
    library_path,
    parse_toml,
    plain,
    read_config,
    require,
)
from harness.typed_toml import to_toml as _to_toml

LIBRARY_DIR = Path(str(resources.files("harness") / "scenarios"))
"""Folder of the versioned scenario library (``<name>.toml``; package data of ``harness``)."""

NAME_PATTERN = re.compile(r"^[a-z][a-z0-9_]*_v[0-9]+$")
"""Scenario names are lower-case identifiers ending in a version suffix ``_vN``."""

TERMINAL_KINDS = ("lyapunov", "explicit", "none")
"""``lyapunov``: quasi-infinite ``P`` (and ``alpha``) from ``rhc.terminal``;
``explicit``: ``P`` (and ``alpha``) given in the file; ``none``: ``P = 0``."""

MAX_CERTIFICATE_SAMPLES = 100_000
"""Most sampled states of a certificate's ``K_J`` estimate (``robustness.n_samples``)."""

MAX_SWEEP_SUBSTEPS = 100_000
"""Most RK4 substeps of the correction's backward sweep, ``ocp.horizon /
controller.sweep_max_step`` (250 at the default 0.02 s over T = 5 s)."""

MAX_STEPS = 10_000_000
"""Most physics steps a run may take, ``duration / plant.dt`` (20000 s at dt = 2 ms): a longer
run, or a typo such as ``dt = 1e-300``, is refused before anything is built."""


class ScenarioError(ValueError):
    """A scenario file is malformed or inconsistent; the message names file and field."""


# --------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------

Matrix = tuple[tuple[float, ...], ...]


def _as_matrix(a: np.ndarray) -> Matrix:
    return tuple(tuple(float(v) for v in row) for row in a)


@dataclass(frozen=True)
class PlantSpec:
    """The "real" system: a kind from :data:`harness.plants.PLANTS` and its ``Params``."""

    kind: str
    params: Any
    """Instance of the plant module's frozen ``Params`` dataclass."""

    @property
    def dt(self) -> float:
        """Physics step in s."""
        return float(self.params.dt)


@dataclass(frozen=True)
class ModelSpec:
    """The nominal model: a name (:data:`rhc.models.MODELS` or a model plugin) or a factory
    import path ``"package.module:function"`` (``[model] factory``, allowed plugins only), and
    the constructor arguments."""

    name: str
    params: Mapping[str, Any] = field(default_factory=dict)
    factory: str | None = None
    """``[model] factory``; then ``name`` is the built model's own name."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "params", types.MappingProxyType(dict(self.params)))

    def __hash__(self) -> int:
        return hash((self.name, self.factory, json.dumps(plain(self.params), sort_keys=True)))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ModelSpec):
            return NotImplemented
        return (self.name, self.factory, dict(self.params)) == (
            other.name,
            other.factory,
            dict(other.params),
        )

    def table(self) -> dict[str, Any]:
        """The ``[model]`` table as written back (``resolved()``)."""
        params = drop_none(plain(dict(self.params)))
        if self.factory is not None:
            return {"factory": self.factory, "params": params}
        return {"name": self.name, **params}


@dataclass(frozen=True, kw_only=True)
class WheelSpec:
    """``[ocp.wheels]``: ``|tau_r|, |tau_l| <= torque_limit`` and optionally
    ``|omega_r|, |omega_l| <= speed_limit`` through the wheel geometry: linear rows of the
    dynamic unicycle, or, on the double integrator of a rover plant, nonlinear constraints
    through the flat map (``rhc.ocp.FlatDrive``; the geometry, ``M``, ``J`` and ``La`` are
    then the plant's own and ``radius``, ``half_track`` are not given).

    Attributes:
        radius: Wheel radius in m, or None. half_track: Half the wheel distance in m, or None.
        torque_limit: Wheel torque limit in N m. speed_limit: Wheel speed limit in rad/s, or
            None.
    """

    radius: float | None = None
    half_track: float | None = None
    torque_limit: float
    speed_limit: float | None = None


@dataclass(frozen=True)
class ReferenceSpec:
    """``[ocp.reference]``: ``kind = "lemniscate"`` (:func:`rhc.references.lemniscate`, with
    the nominal model's ``M`` and ``J``).

    Attributes:
        kind: ``"lemniscate"``. half_width: ``a`` in m. period: One loop in s.
        center: Centre ``(x, y)`` in m.
    """

    kind: str
    half_width: float
    period: float
    center: tuple[float, float] = (0.0, 0.0)


REFERENCE_KINDS = ("lemniscate",)
"""Kinds of ``[ocp.reference]``."""


@dataclass(frozen=True)
class OCPSpec:
    """The optimal control problem, as stored in the file.

    Attributes:
        horizon: Prediction horizon ``T`` in s.
        Q: State weight ``(nx, nx)`` (symmetric PSD).
        R: Input weight ``(nu, nu)`` (symmetric PD).
        terminal: One of :data:`TERMINAL_KINDS`.
        P: Explicit terminal weight ``(nx, nx)`` (only with ``terminal = "explicit"``).
        alpha: Explicit terminal-set level (only with ``terminal = "explicit"``).
        kappa: Quasi-infinite ``kappa`` (``lyapunov`` only); None lets rhc.terminal choose.
        terminal_set: Impose ``x(T)'Px <= alpha``.
        u_min: Lower input bound ``(nu,)`` or None (unbounded).
        u_max: Upper input bound ``(nu,)`` or None (unbounded).
        wheels: ``[ocp.wheels]``, the differential drive's wheel limits as linear rows
            (:func:`rhc.ocp.differential_drive_rows`), or None.
        reference: ``[ocp.reference]``, a time-varying reference (:mod:`rhc.references`), or
            None (regulation to the origin).
    """

    horizon: float
    Q: Matrix
    R: Matrix
    terminal: str = "lyapunov"
    P: Matrix | None = None
    alpha: float | None = None
    kappa: float | None = None
    terminal_set: bool = False
    u_min: tuple[float, ...] | None = None
    u_max: tuple[float, ...] | None = None
    wheels: WheelSpec | None = None
    reference: ReferenceSpec | None = None

    @property
    def Q_array(self) -> np.ndarray:  # noqa: N802 - matrix name from the thesis
        """``Q`` as a ``(nx, nx)`` array."""
        return np.array(self.Q, dtype=float)

    @property
    def R_array(self) -> np.ndarray:  # noqa: N802
        """``R`` as a ``(nu, nu)`` array."""
        return np.array(self.R, dtype=float)

    @property
    def P_array(self) -> np.ndarray | None:  # noqa: N802
        """Explicit ``P`` as ``(nx, nx)`` array, or None."""
        return None if self.P is None else np.array(self.P, dtype=float)

    @property
    def u_lb(self) -> np.ndarray | None:
        """Lower input bound ``(nu,)`` or None."""
        return None if self.u_min is None else np.array(self.u_min, dtype=float)

    @property
    def u_ub(self) -> np.ndarray | None:
        """Upper input bound ``(nu,)`` or None."""
        return None if self.u_max is None else np.array(self.u_max, dtype=float)


@dataclass(frozen=True)
class SolverSpec:
    """A solver name from :data:`rhc.solvers.SOLVERS` and an instance of its settings class."""

    name: str
    settings: Any


@dataclass(frozen=True)
class ControllerSpec:
    """Controller modes to run, the period ``h`` in s and further ControllerSettings fields."""

    modes: tuple[str, ...]
    period: float
    options: Mapping[str, Any] = field(default_factory=dict)
    """Validated ``ControllerSettings`` fields other than ``mode`` and ``period``."""
    external: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    """External mode -> its validated ``[controller.<mode>]`` fields (``harness.controllers``)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "options", types.MappingProxyType(dict(self.options)))
        object.__setattr__(
            self,
            "external",
            types.MappingProxyType(
                {k: types.MappingProxyType(dict(v)) for k, v in self.external.items()}
            ),
        )

    def __hash__(self) -> int:
        key = json.dumps(plain({"o": self.options, "e": self.external}), sort_keys=True)
        return hash((self.modes, self.period, key))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ControllerSpec):
            return NotImplemented

        def parts(c: ControllerSpec) -> tuple[Any, ...]:
            ext = {k: dict(v) for k, v in c.external.items()}
            return (c.modes, c.period, dict(c.options), ext)

        return parts(self) == parts(other)

    def params(self, mode: str) -> dict[str, Any]:
        """The ``[controller.<mode>]`` fields of an external mode (empty when not given)."""
        return dict(self.external.get(mode, {}))

    def settings(self, mode: str) -> Any:
        """The ``rhc.controller.ControllerSettings`` for one mode."""
        from rhc.controller import ControllerSettings

        return ControllerSettings(mode=mode, period=self.period, **dict(self.options))


@dataclass(frozen=True)
class DisturbanceSpec:
    """A disturbance kind from :data:`harness.plants.disturbances.DISTURBANCES` and its params."""

    kind: str
    params: Any


@dataclass(frozen=True)
class RunSpec:
    """Initial state ``x0`` ``(nx,)``, duration in s, seeds (the first is the default)."""

    x0: tuple[float, ...]
    duration: float
    seeds: tuple[int, ...] = (0,)


@dataclass(frozen=True)
class RobustnessSpec:
    """Chapter-3 certificate settings.

    Attributes:
        b: Perturbation bound ``|g| <= b`` (units of the state derivative), > 0.
        region_radius: Radius of the ball on which the Lipschitz constant ``K_J`` of
            ``J*`` is estimated (state units), > 0.
        n_samples: Number of sampled states for the ``K_J`` estimate (one OCP solve each),
            1..MAX_CERTIFICATE_SAMPLES.
        region_radii: Further region radii (state units, each > 0) for which the
            certificate is also reported (``region_radius`` is always included and stays
            the one whose ``r`` feeds the ball metrics).
    """

    b: float
    region_radius: float
    n_samples: int = 200
    region_radii: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not self.b > 0:
            raise InvalidField("b", repr(self.b), "a bound > 0")
        if not self.region_radius > 0:
            raise InvalidField("region_radius", repr(self.region_radius), "a radius > 0")
        if not 1 <= self.n_samples <= MAX_CERTIFICATE_SAMPLES:
            raise InvalidField(
                "n_samples", repr(self.n_samples), f"an int in [1, {MAX_CERTIFICATE_SAMPLES}]"
            )
        bad = [v for v in self.region_radii if not v > 0]
        if bad:
            raise InvalidField("region_radii", repr(bad), "every radius > 0")

    @property
    def all_radii(self) -> tuple[float, ...]:
        """``region_radius`` and ``region_radii``, sorted, without repeats."""
        return tuple(sorted({float(self.region_radius), *map(float, self.region_radii)}))


@dataclass(frozen=True)
class GoldenSpec:
    """Tolerance band of the regression goldens: ``|got - want| <= abs + rel |want|``."""

    rel: float = 1e-2
    abs: float = 1e-3


@dataclass(frozen=True)
class Scenario:
    """A fully validated scenario. Build with :func:`load_scenario` / :func:`parse_scenario`."""

    name: str
    description: str
    plant: PlantSpec
    model: ModelSpec
    ocp: OCPSpec
    solver: SolverSpec
    controller: ControllerSpec
    disturbances: tuple[DisturbanceSpec, ...]
    run: RunSpec
    robustness: RobustnessSpec | None = None
    goldens: GoldenSpec = GoldenSpec()
    estimator: Any = None
    """``rhc.estimation.EstimatorSettings`` of the ``[estimator]`` table, or None."""
    source: str = field(default="<string>", compare=False)
    """Where the scenario was read from (file path or ``<string>``)."""

    @property
    def modes(self) -> tuple[str, ...]:
        """Controller modes the scenario runs."""
        return self.controller.modes

    @property
    def seed(self) -> int:
        """Default seed (the first of ``run.seeds``)."""
        return self.run.seeds[0]

    @property
    def steps_per_period(self) -> int:
        """Physics steps per control period, ``h / dt``."""
        return round(self.controller.period / self.plant.dt)

    @property
    def n_periods(self) -> int:
        """Control periods in a run, ``duration / h``."""
        return round(self.run.duration / self.controller.period)

    def resolved(self) -> dict[str, Any]:
        """Everything, defaults filled in, as a JSON/TOML-serialisable dict.

        Parsing the result again (:func:`parse_scenario`) gives an equal scenario.
        """
        ocp = drop_none(plain(self.ocp))
        out: dict[str, Any] = {
            "name": self.name,
            "description": self.description,
            "plant": {"kind": self.plant.kind, **drop_none(plain(self.plant.params))},
            "model": self.model.table(),
            "ocp": ocp,
            "solver": {"name": self.solver.name, **drop_none(plain(self.solver.settings))},
            "controller": {
                "modes": list(self.controller.modes),
                "period": self.controller.period,
                **drop_none(plain(dict(self.controller.options))),
                **plain(dict(self.controller.external)),
            },
            "disturbance": [
                {"kind": d.kind, **drop_none(plain(d.params))} for d in self.disturbances
            ],
            "run": plain(self.run),
            "goldens": plain(self.goldens),
        }
        if self.robustness is not None:
            out["robustness"] = plain(self.robustness)
        if self.estimator is not None:
            out["estimator"] = plain(self.estimator)
        return out

    def to_toml(self) -> str:
        """The resolved scenario as TOML text (what ``rhc-harness show`` prints)."""
        return _to_toml(self.resolved())

    def with_overrides(
        self,
        *,
        modes: Sequence[str] | None = None,
        seed: int | None = None,
        duration: float | None = None,
    ) -> Scenario:
        """A copy with other modes, a single seed and/or another duration, re-validated."""
        data = self.resolved()
        if modes is not None:
            data["controller"]["modes"] = list(modes)
        if seed is not None:
            data["run"]["seeds"] = [seed]
        if duration is not None:
            data["run"]["duration"] = duration
        return parse_scenario(data, source=self.source)


# --------------------------------------------------------------------------------------
# Registries (looked up lazily so that parsing needs only what a scenario names)
# --------------------------------------------------------------------------------------


PLUGIN_HINT = "; a plugin's name? pass its module with --plugin MODULE (or install its package)"
"""Appended to an unknown model, plant, disturbance or mode name: plugins are loaded on request."""


def _choice(kind: str, path: str, known: Sequence[str], what: str, plugin: bool = False) -> None:
    """:func:`check_choice`; ``plugin``: a plugin could provide the name (say how to load it)."""
    try:
        check_choice(kind, path, known, what)
    except FieldError as err:
        if plugin and closest(str(kind), known) is None:
            raise FieldError(err.path, err.message + PLUGIN_HINT) from None
        raise


def _plugin_call(path: str, fn: Any, *args: Any) -> Any:
    """``fn(*args)`` with a :class:`harness.plugins.PluginError` reported at ``path``."""
    from harness.plugins import PluginError

    try:
        return fn(*args)
    except PluginError as err:
        raise FieldError(path, str(err)) from None


def _plugin_factory(kind: str, name: str, path: str) -> Any:
    """The factory of plugin ``name`` of ``kind`` (:mod:`harness.plugins`), or None."""
    from harness import plugins

    return _plugin_call(path, plugins.lookup, kind, name)


def _plugin_names(kind: str) -> list[str]:
    from harness import plugins

    return list(plugins.names(kind))


def _plugin_params(kind: str, factory: Any, table: Mapping[str, Any], path: str, supplied=()):
    """A plugin's parameter table, checked against its factory's signature."""
    from harness import plugins

    params = plugins.PluginParams(table)
    what = f"{kind} plugin {_qualname(factory)}"
    _plugin_call(path, plugins.bind_params, factory, params, what, tuple(supplied))
    return params


def _qualname(fn: Any) -> str:
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', repr(fn))}"


def _plant_params_type(kind: str, path: str) -> type | None:
    """The built-in plant's ``Params`` class, or None for a plant plugin."""
    from harness import plants

    if kind not in plants.PLANTS and _plugin_factory("plants", kind, path) is not None:
        return None
    known_plants = sorted({*plants.PLANTS, *_plugin_names("plants")})
    _choice(kind, path, known_plants, "plant kind", plugin=True)
    return plants.params_type(kind)


def _solver_settings_type(name: str, path: str) -> type:
    solvers = importlib.import_module("rhc.solvers")
    _choice(name, path, list(solvers.SOLVERS), "solver")
    return solvers.SOLVERS[name][0]


def _disturbance_params_type(kind: str, path: str) -> type | None:
    """The built-in disturbance's params class, or None for a disturbance plugin."""
    disturbances = importlib.import_module("harness.plants.disturbances")
    known = disturbances.DISTURBANCES
    if kind not in known and _plugin_factory("disturbances", kind, path) is not None:
        return None
    known_kinds = sorted({*known, *_plugin_names("disturbances")})
    _choice(kind, path, known_kinds, "disturbance kind", plugin=True)
    return known[kind][0]


# --------------------------------------------------------------------------------------
# Section parsers
# --------------------------------------------------------------------------------------


def _optional_table(data: Mapping[str, Any], key: str) -> dict[str, Any] | None:
    """The table ``[key]`` of ``data``, or None when the file has none."""
    if key not in data:
        return None
    return _required_table(data, key)


def _required_table(data: Mapping[str, Any], key: str) -> dict[str, Any]:
    """The table ``[key]`` of ``data``; a missing table or another type is a FieldError."""
    if key not in data:
        raise FieldError(key, "missing required table; expected a [" + key + "] section")
    value = data[key]
    if not isinstance(value, dict):
        raise FieldError(key, f"found {describe(value)}; expected a table [{key}]")
    return value


def _string(table: Mapping[str, Any], key: str, path: str, expected: str) -> str:
    value = require(table, key, path, expected)
    if not isinstance(value, str):
        raise FieldError(join_path(path, key), f"found {describe(value)}; expected {expected}")
    return value


def _number(value: Any, path: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise FieldError(path, f"found {describe(value)}; expected a number")
    out = finite_float(value, path)
    if positive and out <= 0:
        raise FieldError(path, f"found {out}; expected a number > 0")
    return out


def _parse_plant(data: Mapping[str, Any]) -> PlantSpec:
    table = _required_table(data, "plant")
    kind = _string(table, "kind", "plant", "a plant kind string, e.g. 'ode'")
    params_cls = _plant_params_type(kind, "plant.kind")
    rest = {k: v for k, v in table.items() if k != "kind"}
    if params_cls is None:
        factory = _plugin_factory("plants", kind, "plant.kind")
        params = _plugin_params("plant", factory, rest, "plant", ("nominal", "disturbance"))
    else:
        params = build_dataclass(params_cls, rest, "plant")
    dt = getattr(params, "dt", None)
    if not isinstance(dt, float | int) or not dt > 0:
        raise FieldError("plant.dt", f"found {dt!r}; expected a physics step > 0 s")
    return PlantSpec(kind=kind, params=params)


def _check_plugin_plant(plant: PlantSpec, model: Any) -> None:
    """Build a plant plugin once on the nominal model, so that a factory that fails, or returns
    something that is not a Plant, is reported when the file is read (not in the middle of a
    comparison, after other modes ran)."""
    from harness import plants

    if plant.kind in plants.PLANTS:
        return
    try:
        plants.build_plant(plant.kind, plant.params, model, None)
    except Exception as err:  # user code: any failure becomes one line
        raise FieldError(
            "plant", f"plant plugin {plant.kind!r} failed to build: {type(err).__name__}: {err}"
        ) from None


def _parse_model(data: Mapping[str, Any]) -> tuple[ModelSpec, Any]:
    from rhc.models import MODELS

    table = _required_table(data, "model")
    if "factory" in table:
        return _parse_model_factory(table)
    name = _string(table, "name", "model", "a nominal model name (or factory = 'module:function')")
    ctor = MODELS.get(name) or _plugin_factory("models", name, "model.name")
    if ctor is None:
        known_models = sorted({*MODELS, *_plugin_names("models")})
        _choice(name, "model.name", known_models, "nominal model", plugin=True)
    raw = {k: v for k, v in table.items() if k != "name"}
    params = _model_params(ctor, raw, "model")
    return ModelSpec(name=name, params=params), _build_model(ctor, params, name)


def _model_params(ctor: Any, raw: Mapping[str, Any], path: str) -> dict[str, Any]:
    """The constructor's keyword arguments, validated against its signature and hints."""
    signature = inspect.signature(ctor)
    try:
        hints = typing.get_type_hints(ctor)
    except Exception:  # a user factory's unresolvable annotations: take values as written
        hints = {}
    accepts_any = any(p.kind is p.VAR_KEYWORD for p in signature.parameters.values())
    if not accepts_any:
        check_keys(raw, path, list(signature.parameters))
    return {k: coerce(v, hints.get(k, Any), join_path(path, k)) for k, v in raw.items()}


def _build_model(ctor: Any, params: Mapping[str, Any], label: str) -> Any:
    """``ctor(**params)``, which must be a NominalModel; any failure is one FieldError."""
    from rhc.models import BUILTIN_MODELS, NominalModel

    try:
        model = ctor(**params)
    except (ValueError, TypeError) as err:
        raise FieldError("model", f"rejected by {label}: {err}") from None
    except Exception as err:  # user code: any failure becomes one line
        if label in BUILTIN_MODELS:
            raise
        raise FieldError("model", f"{label} raised {type(err).__name__}: {err}") from None
    if not isinstance(model, NominalModel):
        raise FieldError(
            "model",
            f"{label} returned {type(model).__name__}; expected a rhc.models.NominalModel "
            "(a casadi.Function f(x, u) with state and input names)",
        )
    return model


def _parse_model_factory(table: Mapping[str, Any]) -> tuple[ModelSpec, Any]:
    """``[model] factory = "package.module:function"`` with ``[model.params]``."""
    from harness import plugins

    check_keys(table, "model", ("factory", "params"))
    target = _string(table, "factory", "model", "'package.module:function'")
    raw = table.get("params", {})
    if not isinstance(raw, dict):
        raise FieldError("model.params", f"found {describe(raw)}; expected a table")
    ctor = _plugin_call(
        "model.factory",
        plugins.resolve_target,
        target,
        "model factory",
        plugins.GROUPS["models"],
    )
    params = _model_params(ctor, raw, "model.params")
    model = _build_model(ctor, params, repr(target))
    return ModelSpec(name=model.name, params=params, factory=target), model


def _weight(value: Any, n: int, path: str, *, definite: bool) -> np.ndarray:
    """A weight matrix from a scalar (times I), a diagonal list, or a full matrix."""
    if isinstance(value, bool):
        raise FieldError(path, f"found {describe(value)}; expected a number or array")
    if isinstance(value, int | float):
        mat = finite_float(value, path) * np.eye(n)
    else:
        arr = coerce_array(value, path, None)
        if arr.shape == (n,):
            mat = np.diag(arr)
        elif arr.shape == (n, n):
            mat = arr
        else:
            raise FieldError(
                path,
                f"found shape {arr.shape}; expected a diagonal of {n} entries or a {n}x{n} matrix",
            )
    if not np.all(np.isfinite(mat)):
        raise FieldError(path, "found non-finite entries; expected finite numbers")
    if not np.allclose(mat, mat.T, rtol=0.0, atol=1e-12):
        raise FieldError(path, f"found a non-symmetric matrix {mat.tolist()}; expected symmetric")
    eig_min = float(np.linalg.eigvalsh(mat).min())
    if definite and eig_min <= 0:
        raise FieldError(
            path, f"found smallest eigenvalue {eig_min:.6g}; expected positive definite"
        )
    if not definite and eig_min < -1e-12:
        raise FieldError(
            path, f"found smallest eigenvalue {eig_min:.6g}; expected positive semidefinite"
        )
    return mat


def _bound(value: Any, nu: int, path: str) -> tuple[float, ...]:
    if isinstance(value, int | float) and not isinstance(value, bool):
        return (finite_float(value, path),) * nu
    arr = coerce_array(value, path, None)
    if arr.shape != (nu,):
        raise FieldError(path, f"found shape {arr.shape}; expected a number or {nu} entries")
    return tuple(float(v) for v in arr)


_OCP_KEYS = (
    "horizon",
    "Q",
    "R",
    "terminal",
    "P",
    "alpha",
    "kappa",
    "terminal_set",
    "u_min",
    "u_max",
    "wheels",
    "reference",
)


def _parse_wheels(value: Any) -> WheelSpec:
    if not isinstance(value, dict):
        raise FieldError("ocp.wheels", f"found {describe(value)}; expected a table")
    check_keys(value, "ocp.wheels", ("radius", "half_track", "torque_limit", "speed_limit"))
    limit = require(value, "torque_limit", "ocp.wheels", "a number > 0")
    got = {"torque_limit": _number(limit, "ocp.wheels.torque_limit", positive=True)}
    for key in ("radius", "half_track", "speed_limit"):
        if value.get(key) is not None:
            got[key] = _number(value[key], f"ocp.wheels.{key}", positive=True)
    return WheelSpec(**got)


def _parse_reference(value: Any) -> ReferenceSpec:
    if not isinstance(value, dict):
        raise FieldError("ocp.reference", f"found {describe(value)}; expected a table")
    check_keys(value, "ocp.reference", ("kind", "half_width", "period", "center"))
    kind = _string(value, "kind", "ocp.reference", "a reference kind, e.g. 'lemniscate'")
    if kind not in REFERENCE_KINDS:
        raise FieldError(
            "ocp.reference.kind",
            f"found {describe(kind)}; expected one of {', '.join(REFERENCE_KINDS)}",
        )
    half_width = _number(
        require(value, "half_width", "ocp.reference", "a size in m"),
        "ocp.reference.half_width",
        positive=True,
    )
    period = _number(
        require(value, "period", "ocp.reference", "a time in s"),
        "ocp.reference.period",
        positive=True,
    )
    center = value.get("center", [0.0, 0.0])
    arr = coerce_array(center, "ocp.reference.center", None)
    if arr.shape != (2,):
        raise FieldError("ocp.reference.center", f"found shape {arr.shape}; expected [x, y] in m")
    return ReferenceSpec(kind, half_width, period, (float(arr[0]), float(arr[1])))


def _parse_ocp(data: Mapping[str, Any], nx: int, nu: int) -> OCPSpec:
    table = _required_table(data, "ocp")
    check_keys(table, "ocp", _OCP_KEYS)
    horizon = _number(require(table, "horizon", "ocp", "T in s"), "ocp.horizon", positive=True)
    q = _weight(require(table, "Q", "ocp", "a weight"), nx, "ocp.Q", definite=False)
    r = _weight(require(table, "R", "ocp", "a weight"), nu, "ocp.R", definite=True)
    terminal = table.get("terminal", "lyapunov")
    if terminal not in TERMINAL_KINDS:
        raise FieldError(
            "ocp.terminal",
            f"found {describe(terminal)}; expected one of {', '.join(TERMINAL_KINDS)}",
        )
    p = None
    alpha = None
    if terminal == "explicit":
        p = _as_matrix(
            _weight(require(table, "P", "ocp", "a terminal weight"), nx, "ocp.P", definite=True)
        )
        if "alpha" in table:
            alpha = _number(table["alpha"], "ocp.alpha", positive=True)
    else:
        for key in ("P", "alpha"):
            if key in table:
                raise FieldError(
                    f"ocp.{key}",
                    f"given with terminal = {terminal!r}; expected only with terminal = 'explicit'",
                )
    kappa = None
    if "kappa" in table:
        if terminal != "lyapunov":
            raise FieldError("ocp.kappa", "expected only with terminal = 'lyapunov'")
        kappa = _number(table["kappa"], "ocp.kappa")
        if kappa < 0:
            raise FieldError("ocp.kappa", f"found {kappa}; expected kappa >= 0")
    terminal_set = table.get("terminal_set", False)
    if not isinstance(terminal_set, bool):
        raise FieldError("ocp.terminal_set", f"found {describe(terminal_set)}; expected a boolean")
    if terminal_set and terminal == "none":
        raise FieldError("ocp.terminal_set", "true needs terminal = 'lyapunov' or 'explicit'")
    if terminal_set and terminal == "explicit" and alpha is None:
        raise FieldError("ocp.alpha", "missing; expected a level > 0 with terminal_set = true")
    u_min = _bound(table["u_min"], nu, "ocp.u_min") if "u_min" in table else None
    u_max = _bound(table["u_max"], nu, "ocp.u_max") if "u_max" in table else None
    if (
        u_min is not None
        and u_max is not None
        and any(a >= b for a, b in zip(u_min, u_max, strict=True))
    ):
        raise FieldError(
            "ocp.u_max", f"found u_min={list(u_min)}, u_max={list(u_max)}; expected u_min < u_max"
        )
    return OCPSpec(
        horizon=horizon,
        Q=_as_matrix(q),
        R=_as_matrix(r),
        terminal=terminal,
        P=p,
        alpha=alpha,
        kappa=kappa,
        terminal_set=terminal_set,
        u_min=u_min,
        u_max=u_max,
        wheels=_parse_wheels(table["wheels"]) if "wheels" in table else None,
        reference=_parse_reference(table["reference"]) if "reference" in table else None,
    )


def _parse_solver(data: Mapping[str, Any]) -> SolverSpec:
    table = _required_table(data, "solver")
    name = _string(table, "name", "solver", "a solver name, e.g. 'bspline_flat'")
    settings_cls = _solver_settings_type(name, "solver.name")
    settings = build_dataclass(
        settings_cls, {k: v for k, v in table.items() if k != "name"}, "solver"
    )
    return SolverSpec(name=name, settings=settings)


def _check_rti_size(solver: SolverSpec, controller: ControllerSpec) -> None:
    """Mode ``rti`` builds its preparation on the scenario solver's intervals, and that
    function grows as ``N^2``: more than :data:`rhc.solvers.rti.RTI_MAX_INTERVALS` is refused
    here, at the field the user wrote, instead of when the controller is built."""
    from rhc.solvers.rti import RTI_MAX_INTERVALS

    n = getattr(solver.settings, "n_intervals", None)
    if "rti" in controller.modes and isinstance(n, int) and n > RTI_MAX_INTERVALS:
        raise FieldError(
            "solver.n_intervals",
            f"found {n}; expected at most {RTI_MAX_INTERVALS} with mode 'rti' (its condensed "
            "preparation grows as N^2)",
        )


def check_modes(value: Any, path: str) -> tuple[str, ...]:
    """A non-empty array of distinct known controller modes (thesis modes and registered
    external controllers), as a tuple; the one check of ``controller.modes`` and
    ``sweep.modes``.

    Raises:
        FieldError: at ``path`` (or ``path[i]`` for an unknown mode, with the closest name).
    """
    from harness.controllers import known_modes
    from rhc import controller as ctl

    if not isinstance(value, list) or not value or not all(isinstance(m, str) for m in value):
        raise FieldError(path, f"found {describe(value)}; expected a non-empty array of mode names")
    for i, mode in enumerate(value):
        if mode not in ctl.ALL_MODES:  # an installed controller plugin joins harness.controllers
            _plugin_factory("controllers", mode, f"{path}[{i}]")
        _choice(mode, f"{path}[{i}]", list(known_modes()), "controller mode", plugin=True)
    if len(set(value)) != len(value):
        raise FieldError(path, f"found duplicates in {value}; expected each once")
    return tuple(value)


def _parse_controller(data: Mapping[str, Any]) -> ControllerSpec:
    from harness.controllers import CONTROLLERS
    from rhc import controller as ctl

    table = _required_table(data, "controller")
    modes_raw = list(
        check_modes(
            require(table, "modes", "controller", "an array of mode names"), "controller.modes"
        )
    )
    period = _number(
        require(table, "period", "controller", "the period h in s"),
        "controller.period",
        positive=True,
    )
    external = _external_params(table)
    rest = {k: v for k, v in table.items() if k not in ("modes", "period", *external)}
    hints = typing.get_type_hints(ctl.ControllerSettings)
    fields = {
        f.name: f
        for f in dataclasses.fields(ctl.ControllerSettings)
        if f.init and f.name not in ("mode", "period")
    }
    check_keys(rest, "controller", ["modes", "period", *fields, *CONTROLLERS])
    options = {
        k: coerce(v, hints.get(k, Any), join_path("controller", k), None) for k, v in rest.items()
    }
    built = None
    # external modes take no ControllerSettings; the options are checked with a thesis mode
    for mode in [m for m in modes_raw if m in ctl.MODES] or [ctl.MODES[0]]:
        try:
            built = ctl.ControllerSettings(mode=mode, period=period, **options)
        except (ValueError, TypeError) as err:
            if getattr(err, "field", None):  # the settings name the field: report it there
                raise field_error("controller", ctl.ControllerSettings, err) from None
            raise FieldError("controller", f"rejected for mode {mode!r}: {err}") from None
    # every ControllerSettings field, defaults filled in, so resolved() is complete
    options = {name: getattr(built, name) for name in fields}
    return ControllerSpec(modes=tuple(modes_raw), period=period, options=options, external=external)


def _external_params(table: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """The ``[controller.<mode>]`` tables of external controller modes, validated against
    their entries' settings dataclasses, every field filled in (plain values)."""
    from harness.controllers import CONTROLLERS

    out: dict[str, dict[str, Any]] = {}
    for name, entry in CONTROLLERS.items():
        if name not in table:
            continue
        path = join_path("controller", name)
        raw = table[name]
        if not isinstance(raw, dict):
            raise FieldError(path, f"found {describe(raw)}; expected a table [{path}]")
        if entry.settings is None:
            if raw:
                raise FieldError(path, f"found keys {sorted(raw)}; mode {name!r} takes none")
            out[name] = {}
            continue
        out[name] = plain(build_dataclass(entry.settings, raw, path))
    return out


def _parse_disturbances(data: Mapping[str, Any], nx: int, nu: int) -> tuple[DisturbanceSpec, ...]:
    raw = data.get("disturbance", [])
    if isinstance(raw, dict):
        raw = [raw]
    if not isinstance(raw, list):
        raise FieldError("disturbance", f"found {describe(raw)}; expected [[disturbance]] tables")
    out = []
    for i, table in enumerate(raw):
        path = f"disturbance[{i}]"
        if not isinstance(table, dict):
            raise FieldError(path, f"found {describe(table)}; expected a table")
        kind = _string(table, "kind", path, "a disturbance kind string")
        params_cls = _disturbance_params_type(kind, f"{path}.kind")
        rest = {k: v for k, v in table.items() if k != "kind"}
        if params_cls is None:
            factory = _plugin_factory("disturbances", kind, f"{path}.kind")
            params = _plugin_params("disturbance", factory, rest, path)
        else:
            params = build_dataclass(params_cls, rest, path)
        _check_disturbance_dimension(kind, params, nx, nu, path, plugin=params_cls is None)
        out.append(DisturbanceSpec(kind=kind, params=params))
    return tuple(out)


def _check_disturbance_dimension(
    kind: str, params: Any, nx: int, nu: int, path: str, *, plugin: bool = False
) -> None:
    """Build the disturbance once to let it reject a state dimension it cannot act on; a user
    function (``callable``, a plugin) is also evaluated once to check what it returns."""
    from harness.plugins import PluginError

    disturbances = importlib.import_module("harness.plants.disturbances")
    where = join_path(path, "target") if kind == "callable" else path
    try:
        instance = disturbances.make_disturbance(kind, params)
    except PluginError as err:
        raise FieldError(where, str(err)) from None
    except (ValueError, TypeError) as err:
        raise FieldError(path, f"rejected: {err}") from None
    except Exception as err:  # a plugin factory's own failure, in one line
        if not plugin:
            raise
        raise FieldError(path, f"{kind} plugin raised {type(err).__name__}: {err}") from None
    try:
        check = getattr(instance, "check_dimension", None)
        if check is not None:
            check(nx)
        call_check = getattr(instance, "check_call", None)
        if call_check is not None:
            call_check(nx, nu)
        elif plugin:
            disturbances.check_call(instance, nx, nu, f"disturbance plugin {kind!r}")
    except (ValueError, TypeError) as err:
        raise FieldError(where, f"rejected for the model's nx = {nx}, nu = {nu}: {err}") from None


def _parse_run(data: Mapping[str, Any], nx: int) -> RunSpec:
    table = _required_table(data, "run")
    check_keys(table, "run", ("x0", "duration", "seeds"))
    x0 = coerce_array(require(table, "x0", "run", f"{nx} numbers"), "run.x0", None)
    if x0.shape != (nx,):
        raise FieldError("run.x0", f"found shape {x0.shape}; expected ({nx},) for the model")
    duration = _number(require(table, "duration", "run", "s"), "run.duration", positive=True)
    seeds_raw = table.get("seeds", [0])
    if (
        not isinstance(seeds_raw, list)
        or not seeds_raw
        or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds_raw)
    ):
        raise FieldError(
            "run.seeds",
            f"found {describe(seeds_raw)}; expected a non-empty array of integers >= 0",
        )
    return RunSpec(
        x0=tuple(float(v) for v in x0), duration=duration, seeds=tuple(int(s) for s in seeds_raw)
    )


def _parse_robustness(data: Mapping[str, Any]) -> RobustnessSpec | None:
    table = _optional_table(data, "robustness")
    if table is None:
        return None
    return build_dataclass(RobustnessSpec, table, "robustness")


GOLDEN_CAPS = {"rel": 0.1, "abs": 0.1}
"""Largest ``[goldens]`` tolerances: a band wider than 10 % (or 0.1 in a quantity's units)
checks nothing; goldens are for deterministic runs, whose bands are far below."""


def _parse_goldens(data: Mapping[str, Any]) -> GoldenSpec:
    table = _optional_table(data, "goldens")
    if table is None:
        return GoldenSpec()
    spec = build_dataclass(GoldenSpec, table, "goldens")
    for key, cap in GOLDEN_CAPS.items():
        value = getattr(spec, key)
        if not 0 <= value <= cap:  # NaN fails it too
            raise FieldError(f"goldens.{key}", f"found {value}; expected a number in [0, {cap}]")
    return spec


def _check_resample_count(disturbances: Sequence[DisturbanceSpec], run: RunSpec) -> None:
    """A disturbance resampled every ``period`` s draws at most :data:`MAX_STEPS` values over
    the run (``period = 1e-9`` would otherwise draw 10^9 samples a second of simulated time)."""
    for i, spec in enumerate(disturbances):
        period = getattr(spec.params, "period", None)
        if period is None:
            continue
        draws = run.duration / period
        if draws > MAX_STEPS:
            raise FieldError(
                f"disturbance[{i}].period",
                f"found period = {period} s over run.duration = {run.duration} s, {draws:.3g} "
                f"resamples; expected at most {MAX_STEPS} (MAX_STEPS)",
            )


def _check_timing(plant: PlantSpec, ocp: OCPSpec, controller: ControllerSpec, run: RunSpec) -> None:
    """The cross-field timing rules, all before anything is built: the run's step count is
    at most :data:`MAX_STEPS`, ``h`` is a whole multiple of ``dt``, the duration a whole
    multiple of ``h``, the horizon ``T`` exceeds what each controller mode needs, and the
    correction sweep takes at most :data:`MAX_SWEEP_SUBSTEPS` substeps over ``T``."""
    from rhc.controller import ALL_MODES

    h, dt = controller.period, plant.dt
    steps = run.duration / dt
    if steps > MAX_STEPS:
        raise FieldError(
            "run.duration",
            f"found duration = {run.duration} s with plant.dt = {dt} s, {steps:.3g} physics "
            f"steps; expected at most {MAX_STEPS} steps (MAX_STEPS)",
        )
    if whole_multiple(h, dt) is None:
        raise FieldError(
            "controller.period",
            f"found h = {h} s with plant.dt = {dt} s; expected a whole multiple of dt",
        )
    if whole_multiple(run.duration, h) is None:
        raise FieldError(
            "run.duration",
            f"found {run.duration} s with controller.period = {h} s; expected a whole multiple "
            "of the period",
        )
    for mode in controller.modes:
        if mode not in ALL_MODES:  # an external controller checks its own horizon
            continue
        floor = controller.settings(mode).horizon_floor
        if not ocp.horizon > floor:
            need = "h" if floor == h else f"2h = {floor:g} s (time-aligned delayed)"
            raise FieldError(
                "ocp.horizon",
                f"found T = {ocp.horizon} s with controller.period = {h} s; expected T > {need} "
                f"for mode {mode!r}",
            )
    max_step = controller.options.get("sweep_max_step")
    if isinstance(max_step, float) and max_step > 0 and ocp.horizon / max_step > MAX_SWEEP_SUBSTEPS:
        raise FieldError(
            "controller.sweep_max_step",
            f"found {max_step} s with ocp.horizon = {ocp.horizon} s, "
            f"{ocp.horizon / max_step:.3g} sweep substeps; expected at most {MAX_SWEEP_SUBSTEPS} "
            "(MAX_SWEEP_SUBSTEPS)",
        )


_TOP_KEYS = (
    "name",
    "description",
    "plant",
    "model",
    "ocp",
    "solver",
    "controller",
    "disturbance",
    "run",
    "robustness",
    "goldens",
    "estimator",
)


def _parse_estimator(
    data: Mapping[str, Any], model: Any, ocp: OCPSpec, controller: ControllerSpec
) -> Any:
    """The optional ``[estimator]`` table; with an observer mode the estimator is designed once
    for the model and period, so a failed offset-free condition is one message here."""
    from rhc import estimation, offset_free

    table = _optional_table(data, "estimator")
    settings = None
    if table is not None:
        settings = build_dataclass(estimation.EstimatorSettings, table, "estimator")
    observed = [m for m in controller.modes if offset_free.split_mode(m)[1]]
    if not observed:
        return settings
    boxed = any(b is not None and bool(np.any(np.isfinite(b))) for b in (ocp.u_lb, ocp.u_ub))
    try:
        chosen = settings or estimation.EstimatorSettings()
        offset_free.check_design(
            model, boxed, observed, ocp.Q_array, ocp.R_array, controller.period, chosen
        )
    except estimation.EstimatorError as err:
        where = join_path("estimator", err.field) if err.field else "estimator"
        if not err.field and "+observer" in err.detail:  # a mode this model cannot have
            where = "controller.modes"
        raise FieldError(where, err.detail) from None
    return settings


def _parse(data: Mapping[str, Any], source: str) -> Scenario:
    check_keys(data, "", _TOP_KEYS)
    name = _string(data, "name", "", "a versioned name like 'my_case_v1'")
    if not NAME_PATTERN.match(name):
        raise FieldError(
            "name",
            f"found {name!r}; expected lower-case letters, digits and '_' ending in a version "
            "suffix _vN (e.g. 'thesis_ch4_delay_v1')",
        )
    description = data.get("description", "")
    if not isinstance(description, str):
        raise FieldError("description", f"found {describe(description)}; expected a string")
    plant = _parse_plant(data)
    model_spec, model = _parse_model(data)
    _check_plugin_plant(plant, model)
    ocp = _parse_ocp(data, model.nx, model.nu)
    solver = _parse_solver(data)
    controller = _parse_controller(data)
    _check_rti_size(solver, controller)
    run = _parse_run(data, model.nx)
    _check_timing(plant, ocp, controller, run)  # before a disturbance is built
    disturbances = _parse_disturbances(data, model.nx, model.nu)
    _check_resample_count(disturbances, run)
    robustness = _parse_robustness(data)
    goldens = _parse_goldens(data)
    estimator = _parse_estimator(data, model, ocp, controller)
    return Scenario(
        name=name,
        description=description,
        plant=plant,
        model=model_spec,
        ocp=ocp,
        solver=solver,
        controller=controller,
        disturbances=disturbances,
        run=run,
        robustness=robustness,
        goldens=goldens,
        estimator=estimator,
        source=source,
    )


# --------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------


def parse_scenario(data: Mapping[str, Any] | str, source: str = "<string>") -> Scenario:
    """Validate a scenario given as TOML text or as an already parsed mapping.

    Raises:
        ScenarioError: one message naming ``source``, the field path, what was found and
            what is expected.
    """
    if isinstance(data, str):
        try:
            data = parse_toml(data)
        except FieldError as err:
            raise ScenarioError(f"{source}: {err}") from None
    if not isinstance(data, Mapping):
        raise TypeError(f"parse_scenario needs TOML text or a mapping, got {type(data).__name__}")
    try:
        return _parse(data, source)
    except FieldError as err:
        raise ScenarioError(f"{source}: {err}") from None


def list_scenarios() -> list[str]:
    """Names of the scenarios in the library, sorted."""
    return library_names(LIBRARY_DIR)


def scenario_path(path_or_name: str | Path) -> Path:
    """Resolve a file path, or a bare library name (``thesis_ch4_delay_v1``), to a path."""
    return library_path(path_or_name, LIBRARY_DIR)


def load_scenario(path_or_name: str | Path, overrides: Mapping[str, Any] | None = None) -> Scenario:
    """Load and validate a scenario file or a library scenario by bare name.

    Args:
        path_or_name: A ``.toml`` path or a library name.
        overrides: Dotted path -> value set before validation (``--set``; see
            :func:`apply_overrides`).

    Raises:
        ScenarioError: the file is missing, malformed or fails validation.
    """
    path, data = read_config(path_or_name, LIBRARY_DIR, "scenario", ScenarioError)
    data = apply_set_options(data, overrides or {}, str(path))
    return parse_scenario(data, source=str(path))


# --------------------------------------------------------------------------------------
# Overrides (sweep points, --set)
# --------------------------------------------------------------------------------------


def _split_path(path: str) -> list[str]:
    """The keys of a dotted override path; ``plant.params.X`` and ``solver.settings.X`` are the
    flat ``[plant]`` / ``[solver]`` keys ``X`` (the tables' documented nesting)."""
    parts = path.split(".")
    if not path or any(not p for p in parts):
        raise ScenarioError(f"found {path!r}; expected dotted names like 'plant.params.dt'")
    if parts[0] == "plant" and len(parts) > 2 and parts[1] == "params":
        parts = ["plant", *parts[2:]]
    elif parts[0] == "solver" and len(parts) > 2 and parts[1] == "settings":
        parts = ["solver", *parts[2:]]
    return parts


def apply_overrides(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """A deep copy of the scenario dict ``base`` with dotted-path ``overrides`` set.

    ``plant.params.X`` sets ``X`` in ``[plant]``; ``disturbance.N.X`` indexes the list of
    ``[[disturbance]]`` tables. Intermediate tables must exist (a typo is an error, not a new
    table); the last key may be new (a field left at its default).

    Raises:
        ScenarioError: a path does not lead into the scenario (``found ...; expected ...``).

    Used by sweeps (their grid points and draws) and by the command line's ``--set``.
    """
    data = copy.deepcopy(dict(base))
    for path, value in overrides.items():
        parts = _split_path(path)
        node: Any = data
        for depth, key in enumerate(parts[:-1]):
            where = ".".join(parts[: depth + 1])
            if isinstance(node, list):
                if not key.isdigit() or int(key) >= len(node):
                    raise ScenarioError(
                        f"found {where!r}; expected an index below {len(node)} there"
                    )
                node = node[int(key)]
            elif isinstance(node, dict):
                if key not in node:
                    known = sorted(str(k) for k in node)
                    raise ScenarioError(
                        f"found no table {where!r} in the scenario; expected one of "
                        f"{', '.join(known)}{did_you_mean(key, known)}"
                    )
                node = node[key]
            else:
                raise ScenarioError(f"found {where!r} is a value; expected a table")
        last = parts[-1]
        if isinstance(node, list):
            if not last.isdigit() or int(last) >= len(node):
                raise ScenarioError(f"found index {last!r}; expected an index below {len(node)}")
            node[int(last)] = copy.deepcopy(value)
        elif isinstance(node, dict):
            node[last] = copy.deepcopy(value)
        else:
            raise ScenarioError(f"found {'.'.join(parts[:-1])!r} is a value; expected a table")
    return data


def apply_set_options(
    data: Mapping[str, Any], overrides: Mapping[str, Any], source: str
) -> dict[str, Any]:
    """:func:`apply_overrides` for the ``--set`` option: an error names ``source`` and the option.

    Raises:
        ScenarioError: ``SOURCE: --set PATH: found ...; expected ...``.
    """
    out = dict(data)
    for key, value in overrides.items():
        try:
            out = apply_overrides(out, {key: value})
        except ScenarioError as err:
            raise ScenarioError(f"{source}: --set {key}: {err}") from None
    return out


def parse_override(text: str) -> tuple[str, Any]:
    """``"PATH=VALUE"`` (the ``--set`` option) as ``(path, value)``.

    VALUE is read as a TOML value (``2.5``, ``[1.0, 0.0]``, ``"rk4"``, ``true``); a bare word
    that is not one (``rk4``) is taken as that string.

    Raises:
        ScenarioError: no ``=``, or an empty path.
    """
    path, sep, raw = text.partition("=")
    path = path.strip()
    if not sep or not path:
        raise ScenarioError(f"--set {text!r}: expected PATH=VALUE, e.g. run.duration=2.0")
    raw = raw.strip()
    try:
        value = parse_toml(f"value = {raw}")["value"]
    except FieldError:  # malformed, or nested deeper than MAX_NESTING
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.+-]*", raw):
            raise ScenarioError(
                f"--set {text!r}: found {raw!r}; expected a TOML value (a number, "
                '"string", [array], true/false) or a bare word'
            ) from None
        value = raw
    return path, value
