"""User code in the testbed: one plugin mechanism for models, plants, controllers, disturbances.

Trust model (``docs/scenarios.md``, "Trust model"): a scenario file is data. Reading, showing
or validating one never imports a module the user did not allow. User code comes from

* **Python registration**: :func:`register` (or :func:`register_plant`,
  :func:`register_controller`, :func:`register_disturbance`, and
  :func:`rhc.models.register_model` for the library side), called by the user's own program;
* **installed packages**: entry points in the groups of :data:`GROUPS`
  (``rhc_testbed.models``, ``rhc_testbed.plants``, ``rhc_testbed.controllers``,
  ``rhc_testbed.disturbances``), found lazily through :mod:`importlib.metadata`; installing
  the package is the user's consent;
* **modules named on the command line**: ``--plugin my_module`` or ``--plugin path/to/file.py``
  (:func:`load_plugin`), or :func:`allow` from Python.

A scenario refers to user code by a registered name (``[model] name``, ``[plant] kind``,
``[controller] modes``, ``[[disturbance]] kind``) or by an import path
``"package.module:function"`` (``[model] factory``, a ``callable`` disturbance's ``target``);
:func:`resolve_target` imports the module of such a path only when the module is allowed
(loaded as a plugin, allowed from Python, or part of an installed plugin package), and never
one of the standard library. Anything else is refused with one line naming the target and the
option that allows it.

Factories take the scenario's parameter table as keyword arguments:

============ ============================================================ =====================
kind         call                                                         returns
============ ============================================================ =====================
models       ``factory(**params)``                                        ``NominalModel``
plants       ``factory(nominal=..., disturbance=..., dt=..., **params)``  a ``Plant``
controllers  ``factory(setup, period, **params)``                         a ``Controller``
disturbances ``factory(**params)``                                        a ``Disturbance``
============ ============================================================ =====================

Worker processes of a sweep start empty: :func:`snapshot` captures what this process allowed
and registered, :func:`restore` repeats it in a worker.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import inspect
import json
import keyword
import pickle
import sys
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType, ModuleType
from typing import Any

__all__ = [
    "GROUPS",
    "KINDS",
    "PluginError",
    "PluginParams",
    "PluginState",
    "allow",
    "bind_params",
    "describe_plugins",
    "is_allowed",
    "load_plugin",
    "load_plugins",
    "lookup",
    "names",
    "OdePlantFactory",
    "register",
    "register_controller",
    "register_disturbance",
    "register_plant",
    "resolve_target",
    "restore",
    "snapshot",
    "unregister",
]

KINDS = ("models", "plants", "controllers", "disturbances")
"""The four kinds of plugin (controllers are the modes of :mod:`harness.controllers`)."""

GROUPS: Mapping[str, str] = MappingProxyType({kind: f"rhc_testbed.{kind}" for kind in KINDS})
"""Entry point group of each kind, e.g. ``rhc_testbed.models``."""

OPTION = "--plugin"
"""The command-line option that allows a module (named in refusal messages)."""


class PluginError(ValueError):
    """A plugin cannot be loaded, is not allowed, or does not keep its contract."""


_REGISTERED: dict[str, dict[str, Callable[..., Any]]] = {
    "plants": {},
    "controllers": {},
    "disturbances": {},
}
"""Python registrations of the harness kinds (models live in :data:`rhc.models.MODELS`)."""

_ALLOWED: set[str] = set()
"""Module names allowed from the command line or from Python (their submodules too)."""

_SPECS: list[str] = []
"""What :func:`load_plugin` loaded, in order: module names and absolute ``.py`` paths."""

_ENTRY_POINT_CACHE: dict[tuple[str, str], Callable[..., Any]] = {}
"""Loaded entry points by (kind, name)."""


# --------------------------------------------------------------------------------------------
# built-in names (looked up lazily so that importing this module stays cheap)
# --------------------------------------------------------------------------------------------


def builtin_names(kind: str) -> tuple[str, ...]:
    """The names the package itself defines for ``kind``."""
    _check_kind(kind)
    if kind == "models":
        from rhc.models import BUILTIN_MODELS

        return tuple(BUILTIN_MODELS)
    if kind == "plants":
        from harness.plants import PLANTS

        return tuple(PLANTS)
    if kind == "controllers":
        from harness.controllers import CONTROLLERS
        from rhc.controller import MODES

        return (*MODES, *(n for n, e in CONTROLLERS.items() if _is_package_code(e.factory)))
    from harness.plants.disturbances import DISTURBANCES

    return tuple(DISTURBANCES)


def _is_package_code(fn: Any) -> bool:
    return str(getattr(fn, "__module__", "")).partition(".")[0] in ("harness", "rhc")


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise PluginError(f"unknown plugin kind {kind!r}; kinds are: {', '.join(KINDS)}")


# --------------------------------------------------------------------------------------------
# registration from Python
# --------------------------------------------------------------------------------------------


def register(kind: str, name: str, factory: Callable[..., Any], *, replace: bool = False) -> None:
    """Register ``factory`` as plugin ``name`` of ``kind`` (see the module docstring's table).

    Args:
        kind: One of :data:`KINDS`.
        name: A lower-case identifier (how a scenario names it), not a built-in name.
        factory: The callable building the object from the scenario's parameters.
        replace: Allow replacing an earlier registration of the same name.

    Raises:
        PluginError: bad kind or name, a built-in name, a taken name, or a non-callable.
    """
    _check_kind(kind)
    _check_name(kind, name)
    if not callable(factory):
        raise PluginError(f"{kind} plugin {name!r}: factory must be callable, got {factory!r}")
    if kind == "models":
        from rhc.models import register_model

        try:
            register_model(name, factory, replace=replace)
        except ValueError as err:
            raise PluginError(str(err)) from None
        return
    if kind == "controllers":
        from harness.controllers import register_controller as add_mode

        try:
            add_mode(name, factory, replace=replace)
        except ValueError as err:
            raise PluginError(str(err)) from None
        return
    table = _REGISTERED[kind]
    if name in table and table[name] is not factory and not replace:
        raise PluginError(f"{kind} plugin {name!r} is already registered; pass replace=True")
    table[name] = factory


def register_plant(name: str, factory: Callable[..., Any], *, replace: bool = False) -> None:
    """``register("plants", name, factory)``: ``factory(nominal=, disturbance=, dt=, ...)``."""
    register("plants", name, factory, replace=replace)


def register_controller(name: str, factory: Callable[..., Any], *, replace: bool = False) -> None:
    """``register("controllers", name, factory)``: ``factory(setup, period, **params)``,
    a mode of :mod:`harness.controllers` (its ``register_controller`` takes more options)."""
    register("controllers", name, factory, replace=replace)


def register_disturbance(name: str, factory: Callable[..., Any], *, replace: bool = False) -> None:
    """``register("disturbances", name, factory)``: ``factory(**params) -> Disturbance``."""
    register("disturbances", name, factory, replace=replace)


def unregister(kind: str, name: str) -> None:
    """Forget a Python registration (no error when there is none)."""
    _check_kind(kind)
    if kind == "models":
        from rhc.models import unregister_model

        unregister_model(name)
    elif kind == "controllers":
        from harness.controllers import CONTROLLERS

        if name not in builtin_names(kind):
            CONTROLLERS.pop(name, None)
    else:
        _REGISTERED[kind].pop(name, None)


def _check_name(kind: str, name: str) -> None:
    if not isinstance(name, str) or not name.isidentifier() or keyword.iskeyword(name):
        raise PluginError(f"{kind} plugin name must be an identifier, got {name!r}")
    if name != name.lower():
        raise PluginError(f"{kind} plugin name must be lower-case, got {name!r}")
    if name in builtin_names(kind):
        raise PluginError(f"{kind} plugin name {name!r} is built in; choose another name")


def _registered(kind: str) -> Mapping[str, Callable[..., Any]]:
    if kind == "models":
        from rhc.models import BUILTIN_MODELS, MODELS

        return {k: v for k, v in MODELS.items() if k not in BUILTIN_MODELS}
    if kind == "controllers":
        from harness.controllers import CONTROLLERS

        return {k: e.factory for k, e in CONTROLLERS.items() if not _is_package_code(e.factory)}
    return _REGISTERED[kind]


# --------------------------------------------------------------------------------------------
# installed packages (entry points)
# --------------------------------------------------------------------------------------------


_ENTRY_POINT_SCAN: dict[tuple[str, tuple[str, ...]], dict[str, importlib.metadata.EntryPoint]] = {}
"""Entry points per (kind, ``sys.path``): the installed metadata is read once per search path
(about 5 ms a scan, several per parsed scenario otherwise)."""


def _entry_points(kind: str) -> dict[str, importlib.metadata.EntryPoint]:
    """Entry points of ``kind``'s group by name (metadata only: nothing is imported)."""
    key = (kind, tuple(sys.path))
    found = _ENTRY_POINT_SCAN.get(key)
    if found is None:
        found = {}
        for ep in importlib.metadata.entry_points(group=GROUPS[kind]):
            found.setdefault(ep.name, ep)
        _ENTRY_POINT_SCAN[key] = found
    return dict(found)


def _entry_point_modules() -> set[str]:
    """Modules that installed plugin packages name in their entry points (trusted)."""
    out: set[str] = set()
    for kind in KINDS:
        for ep in _entry_points(kind).values():
            out.add(ep.value.partition(":")[0].strip())
    return out


def names(kind: str) -> tuple[str, ...]:
    """Plugin names of ``kind`` (Python registrations, then entry points), sorted; built-ins
    are not included. Nothing is imported."""
    _check_kind(kind)
    builtin = set(builtin_names(kind))
    found = set(_registered(kind)) | set(_entry_points(kind))
    return tuple(sorted(found - builtin))


def lookup(kind: str, name: str) -> Callable[..., Any] | None:
    """The factory of plugin ``name`` of ``kind``, or None when no plugin has that name.

    Python registrations come first, then installed entry points (loaded on first use).

    Raises:
        PluginError: an entry point of that name exists but cannot be loaded.
    """
    _check_kind(kind)
    registered = _registered(kind)
    if name in registered:
        return registered[name]
    key = (kind, name)
    if key in _ENTRY_POINT_CACHE:
        return _ENTRY_POINT_CACHE[key]
    ep = _entry_points(kind).get(name)
    if ep is None:
        return None
    try:
        factory = ep.load()
    except Exception as exc:  # an installed package's import error, reported in one line
        dist = getattr(ep, "dist", None)
        owner = f" of package {dist.name}" if dist is not None else ""
        raise PluginError(
            f"{GROUPS[kind]} entry point {name!r}{owner} ({ep.value}) cannot be loaded: "
            f"{type(exc).__name__}: {exc}"
        ) from None
    if not callable(factory):
        raise PluginError(f"{GROUPS[kind]} entry point {name!r} ({ep.value}) is not callable")
    _ENTRY_POINT_CACHE[key] = factory
    if kind == "controllers":  # the external-controller table runs it as a mode
        register(kind, name, factory, replace=True)
    return factory


def describe_plugins() -> list[tuple[str, str, str]]:
    """``(kind, name, source)`` of every plugin, for ``rhc-harness list --plugins``.

    ``source`` is ``"python: module.function"`` for a Python registration and
    ``"package NAME VERSION: module:function"`` for an entry point. Nothing is imported.
    """
    rows: list[tuple[str, str, str]] = []
    for kind in KINDS:
        builtin = set(builtin_names(kind))
        registered = _registered(kind)
        for name in sorted(registered):
            fn = registered[name]
            where = _qualname(fn) if hasattr(fn, "__qualname__") else repr(fn)
            rows.append((kind, name, f"python: {where}"))
        for name, ep in sorted(_entry_points(kind).items()):
            if name in registered:
                continue
            dist = getattr(ep, "dist", None)
            owner = f"package {dist.name} {dist.version}" if dist is not None else "entry point"
            note = " (shadowed by the built-in)" if name in builtin else ""
            rows.append((kind, name, f"{owner}: {ep.value}{note}"))
    return rows


# --------------------------------------------------------------------------------------------
# modules the user allows
# --------------------------------------------------------------------------------------------


def _top(module_name: str) -> str:
    return module_name.partition(".")[0]


def _refuse_stdlib(module_name: str, what: str) -> None:
    if _top(module_name) in sys.stdlib_module_names:
        raise PluginError(
            f"{what}: {module_name!r} is a module of the Python standard library, not a plugin; "
            "name a module of your own"
        )


def allow(module_name: str) -> None:
    """Allow scenario files to name functions of ``module_name`` (and of its submodules).

    The module is not imported here. Raises PluginError for a standard-library module or a
    malformed name.
    """
    if not isinstance(module_name, str) or not all(
        part.isidentifier() for part in module_name.split(".")
    ):
        raise PluginError(f"allow needs a dotted module name, got {module_name!r}")
    _refuse_stdlib(module_name, "allow")
    _ALLOWED.add(module_name)


def is_allowed(module_name: str) -> bool:
    """Whether scenario files may import ``module_name`` (see the module docstring)."""
    if _top(module_name) in sys.stdlib_module_names:
        return False
    parts = module_name.split(".")
    prefixes = {".".join(parts[:i]) for i in range(1, len(parts) + 1)}
    if prefixes & _ALLOWED:
        return True
    return bool(prefixes & _entry_point_modules())


def load_plugin(spec: str) -> ModuleType:
    """Import a plugin the user named (``--plugin``) and allow its module.

    Args:
        spec: A dotted module name importable from ``sys.path`` (``my_package.models``), or
            the path of a ``.py`` file (imported under its file stem, which scenario files
            then use in import paths: ``--plugin lib/cart.py`` makes ``"cart:make"`` valid).

    Returns:
        The module (its top level ran: that is where it may call :func:`register`).

    Raises:
        PluginError: a standard-library module, a missing module or file, or an error while
            importing it (one line with the cause).
    """
    if not isinstance(spec, str) or not spec.strip():
        raise PluginError(f"{OPTION} needs a module name or a .py file, got {spec!r}")
    spec = spec.strip()
    if spec.endswith(".py") or "/" in spec or "\\" in spec:
        path = Path(spec).expanduser().resolve()
        module = _load_file(path)
        record = str(path)
    else:
        if not all(part.isidentifier() for part in spec.split(".")):
            raise PluginError(
                f"{OPTION} {spec!r}: expected a dotted module name or the path of a .py file"
            )
        _refuse_stdlib(spec, f"{OPTION} {spec}")
        try:
            module = importlib.import_module(spec)
        except ModuleNotFoundError as exc:
            if exc.name is not None and spec.startswith(exc.name):
                raise PluginError(
                    f"{OPTION} {spec}: no module named {exc.name!r} on the Python path "
                    "(install it, or give the path of a .py file)"
                ) from None
            raise PluginError(f"{OPTION} {spec}: import failed: {exc}") from None
        except Exception as exc:
            raise PluginError(
                f"{OPTION} {spec}: import failed: {type(exc).__name__}: {exc}"
            ) from None
        record = spec
    _ALLOWED.add(module.__name__)
    if record not in _SPECS:
        _SPECS.append(record)
    return module


def _load_file(path: Path) -> ModuleType:
    if path.suffix != ".py" or not path.is_file():
        raise PluginError(f"{OPTION} {path}: no such .py file")
    name = path.stem
    if not name.isidentifier():
        raise PluginError(f"{OPTION} {path}: the file stem {name!r} is not a module name")
    _refuse_stdlib(name, f"{OPTION} {path}")
    existing = sys.modules.get(name)
    if existing is not None:
        if Path(getattr(existing, "__file__", "") or "").resolve() == path:
            return existing
        raise PluginError(
            f"{OPTION} {path}: a different module named {name!r} is already imported; "
            "rename the file"
        )
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise PluginError(f"{OPTION} {path}: cannot be imported as a module")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as exc:
        del sys.modules[name]
        raise PluginError(f"{OPTION} {path}: import failed: {type(exc).__name__}: {exc}") from None
    return module


def load_plugins(specs: Iterator[str] | list[str] | tuple[str, ...]) -> None:
    """:func:`load_plugin` for each spec, in order."""
    for spec in specs:
        load_plugin(spec)


def resolve_target(target: str, what: str, entry_group: str | None = None) -> Callable[..., Any]:
    """The callable named by ``"package.module:function"``, under the trust rule.

    The module is imported only when :func:`is_allowed`; otherwise nothing is imported and
    the refusal names the target and the option that allows it.

    Args:
        target: ``"module:attribute"`` (the attribute may be dotted).
        what: How the caller names the target in messages (e.g. ``"callable disturbance"``).
        entry_group: The entry point group that would also allow it (named in the message).

    Raises:
        PluginError: malformed, not allowed, missing, or not callable.
    """
    if not isinstance(target, str) or target.count(":") != 1:
        raise PluginError(f"{what}: expected 'package.module:function', got {target!r}")
    module_name, _, attr = (s.strip() for s in target.partition(":"))
    if (
        not module_name
        or not attr
        or not all(p.isidentifier() for p in [*module_name.split("."), *attr.split(".")])
    ):
        raise PluginError(f"{what}: expected 'package.module:function', got {target!r}")
    if _top(module_name) in sys.stdlib_module_names:
        raise PluginError(
            f"{what} {target!r}: {module_name!r} is a standard-library module; a scenario may "
            "only name functions of plugins"
        )
    if not is_allowed(module_name):
        via = f" or install it with an {entry_group} entry point" if entry_group else ""
        raise PluginError(
            f"{what} {target!r} names code in module {module_name!r}, which is not allowed "
            f"(a scenario file never imports code itself): pass {OPTION} {module_name} (a module "
            f"on the Python path, or the path of its .py file){via}"
        )
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:
        raise PluginError(
            f"{what} {target!r}: cannot import module {module_name!r} ({type(exc).__name__}: {exc})"
        ) from None
    obj: Any = module
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise PluginError(
                f"{what} {target!r}: module {module_name!r} has no attribute {attr!r}"
            ) from None
    if not callable(obj):
        raise PluginError(f"{what} {target!r} is a {type(obj).__name__}, not callable")
    return obj


# --------------------------------------------------------------------------------------------
# parameters and signatures
# --------------------------------------------------------------------------------------------


class PluginParams(Mapping[str, Any]):
    """A plugin's parameter table from the scenario: immutable, hashable, attribute access.

    ``params.dt`` is ``params["dt"]`` (the scenario reads a plant's physics step that way).
    Values are TOML values (numbers, strings, booleans, lists, tables).
    """

    __slots__ = ("_values",)

    def __init__(self, values: Mapping[str, Any] | None = None) -> None:
        object.__setattr__(self, "_values", dict(values or {}))

    def __getitem__(self, key: str) -> Any:
        return self._values[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __getattr__(self, name: str) -> Any:
        try:
            return object.__getattribute__(self, "_values")[name]
        except KeyError:
            raise AttributeError(name) from None

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("PluginParams is immutable")

    def __hash__(self) -> int:
        return hash(json.dumps(self._values, sort_keys=True, default=repr))

    def __eq__(self, other: object) -> bool:
        if isinstance(other, Mapping):
            return self._values == dict(other)
        return NotImplemented

    def __repr__(self) -> str:
        return f"PluginParams({self._values!r})"

    def __reduce__(self) -> tuple[Any, ...]:
        return (PluginParams, (self._values,))


def bind_params(
    factory: Callable[..., Any],
    params: Mapping[str, Any],
    what: str,
    supplied: tuple[str, ...] = (),
) -> None:
    """Check that ``factory`` accepts ``params`` (and the ``supplied`` keywords) as keywords.

    Raises:
        PluginError: naming the unknown or missing parameters and the factory's signature.
    """
    try:
        signature = inspect.signature(factory)
    except (TypeError, ValueError):
        return  # no signature to check (a C function): the call itself will tell
    given = {**{k: None for k in supplied}, **dict(params)}
    try:
        signature.bind(**given)
    except TypeError as err:
        raise PluginError(
            f"{what}: parameters {sorted(params)} do not fit {_qualname(factory)}{signature} "
            f"({err})"
        ) from None


def _qualname(fn: Callable[..., Any]) -> str:
    return f"{getattr(fn, '__module__', '?')}.{getattr(fn, '__qualname__', repr(fn))}"


def check_positional(fn: Callable[..., Any], n: int, what: str, call: str) -> None:
    """Check that ``fn`` takes exactly ``n`` positional arguments (as in ``call``).

    A builtin without a signature, or a function that only takes ``*args``, is refused: a
    plugin states what it takes.
    """
    try:
        signature = inspect.signature(fn)
    except (TypeError, ValueError):
        raise PluginError(
            f"{what}: {_qualname(fn)} has no inspectable signature; expected a Python "
            f"function {call}"
        ) from None
    params = list(signature.parameters.values())
    if any(p.kind is p.VAR_POSITIONAL for p in params):
        raise PluginError(
            f"{what}: {_qualname(fn)}{signature} takes *args; expected exactly {call}"
        )
    try:
        signature.bind(*range(n))
    except TypeError:
        raise PluginError(f"{what}: {_qualname(fn)}{signature} does not fit {call}") from None


# --------------------------------------------------------------------------------------------
# worker processes
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PluginState:
    """What a process allowed and registered, to be repeated in a sweep worker.

    Attributes:
        specs: :func:`load_plugin` arguments (module names, absolute ``.py`` paths), in order.
        allowed: Module names allowed with :func:`allow`.
        registered: The pickled tuple of ``(kind, name, factory)`` of every Python
            registration (factories pickle by reference: module-level functions of importable
            modules). Kept as bytes so that a worker unpickles it only after loading ``specs``,
            whose modules the factories may live in.
    """

    specs: tuple[str, ...] = ()
    allowed: tuple[str, ...] = ()
    registered: bytes = b""

    @property
    def empty(self) -> bool:
        """True when there is nothing to restore."""
        return not (self.specs or self.allowed or self.registered)


def snapshot() -> PluginState:
    """This process's plugins, for :func:`restore` in a worker.

    Raises:
        PluginError: a registered factory cannot be pickled (a lambda, a nested function).
    """
    registered = tuple(
        (kind, name, factory)
        for kind in KINDS
        for name, factory in sorted(_registered(kind).items())
    )
    try:
        blob = pickle.dumps(registered) if registered else b""
    except Exception as exc:
        raise PluginError(
            f"a plugin registered in Python cannot be sent to worker processes "
            f"({type(exc).__name__}: {exc}); define its factory at module level of an importable "
            "module or a --plugin file"
        ) from None
    return PluginState(specs=tuple(_SPECS), allowed=tuple(sorted(_ALLOWED)), registered=blob)


def restore(state: PluginState | None) -> None:
    """Repeat ``state`` in this process (idempotent; a no-op for None)."""
    if state is None:
        return
    for spec in state.specs:
        load_plugin(spec)
    for name in state.allowed:
        _ALLOWED.add(name)
    registered = pickle.loads(state.registered) if state.registered else ()
    for kind, name, factory in registered:
        if lookup(kind, name) is not factory:
            register(kind, name, factory, replace=True)


# --------------------------------------------------------------------------------------------
# a plain numpy right-hand side as the true plant
# --------------------------------------------------------------------------------------------


class _NumpyDynamics:
    """The part of a NominalModel the ODE plant reads, with a numpy right-hand side."""

    is_linear = False

    def __init__(self, nominal: Any, rhs: Callable[..., Any]) -> None:
        self.nx = int(nominal.nx)
        self.nu = int(nominal.nu)
        self.state_names = tuple(nominal.state_names)
        self.input_names = tuple(nominal.input_names)
        self._rhs = rhs

    def rhs(self, x: Any, u: Any) -> Any:
        import numpy as np

        out = np.asarray(self._rhs(x, u), dtype=float)
        if out.shape != (self.nx,):
            raise ValueError(f"plant rhs returned shape {out.shape}, expected ({self.nx},)")
        return out


class OdePlantFactory:
    """A plant factory for the true system ``x' = rhs(x, u) + g(t, x, u)``, ``rhs`` in numpy.

    Calling it builds :class:`harness.plants.ode.OdePlant` (same integrators, same failure
    detection, same logs) on ``rhs`` instead of the controller's CasADi model, so the plant
    may differ from the nominal model in any way ``rhs`` likes. ``rhs(x (nx,), u (nu,)) ->
    (nx,)`` uses the nominal model's state and input order. The parameters are those of
    :class:`harness.plants.ode.Params` (``dt`` in s, ``integrator``, ``substeps``, ...).
    Register it with ``register_plant("my_plant", OdePlantFactory(my_rhs))``; it pickles
    (for sweep workers) when ``rhs`` is a module-level function.

    Raises:
        PluginError: ``rhs`` is not a function of two positional arguments.
    """

    def __init__(self, rhs: Callable[..., Any]) -> None:
        check_positional(rhs, 2, "OdePlantFactory", "rhs(x, u) -> xdot")
        self.rhs = rhs

    @property
    def __signature__(self) -> inspect.Signature:
        """``(*, nominal, disturbance=None, <ode.Params fields>)`` for parameter checks."""
        import dataclasses

        from harness.plants import ode

        kw = inspect.Parameter.KEYWORD_ONLY
        parameters = [
            inspect.Parameter("nominal", kw),
            inspect.Parameter("disturbance", kw, default=None),
        ]
        parameters += [
            inspect.Parameter(f.name, kw, default=f.default) for f in dataclasses.fields(ode.Params)
        ]
        return inspect.Signature(parameters)

    def __call__(self, *, nominal: Any, disturbance: Any = None, **params: Any) -> Any:
        """The plant for one run (``params``: :class:`harness.plants.ode.Params` fields)."""
        import numpy as np

        from harness.plants import ode

        dynamics = _NumpyDynamics(nominal, self.rhs)
        trial = np.asarray(self.rhs(np.zeros(dynamics.nx), np.zeros(dynamics.nu)), dtype=float)
        if trial.shape != (dynamics.nx,):
            raise PluginError(
                f"plant rhs {_qualname(self.rhs)} returned shape {trial.shape} at x = 0, u = 0; "
                f"expected ({dynamics.nx},), one entry per state of the nominal model"
            )
        return ode.OdePlant(ode.Params(**params), dynamics, disturbance)  # type: ignore[arg-type]

    def __repr__(self) -> str:
        return f"OdePlantFactory({_qualname(self.rhs)})"
