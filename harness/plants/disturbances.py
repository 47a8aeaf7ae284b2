"""Seeded disturbance library: additive perturbations ``g(t, x, u)`` on ``x' = f(x, u)``.

Every disturbance implements :class:`harness.plants.base.Disturbance`: ``reset(rng)`` draws all of
its randomness, ``g(t, x, u)`` returns an array shaped like ``x`` (``(nx,)``, nominal-model
coordinates, units of the state derivative). Besides the protocol each one offers

* ``bound`` -- a known ``sup_{t,x,u} |g|_2`` (Euclidean norm), or ``None`` when no bound is
  known; the chapter-3 robustness certificate uses it as ``b``;
* ``breakpoints(t0, t1)`` -- the times strictly inside ``(t0, t1)`` where ``g`` jumps in ``t``
  (``g`` is right-continuous there), so a plant can integrate exactly across them;
* ``check_dimension(nx)`` -- raises ``ValueError`` at build time when the disturbance cannot act
  on a state of dimension ``nx``.

Kinds (registry :data:`DISTURBANCES`, built by :func:`make_disturbance`):

============== ====================================================================
uniform_random each selected ``a_i ~ U[-amp, amp]``, held for ``period`` s (thesis 3.4)
sinusoid_state ``amp * sin(t * x_j)`` added to component ``i`` (thesis 4.5)
constant       a constant bias vector
step           a vector ``value`` from time ``t0`` on (zero before)
impulse        a rectangular pulse of given ``area`` (per component) and ``width``
callable       a user function ``"package.module:function"``, ``g(t, x, u) -> (nx,)``
============== ====================================================================

A ``callable`` target is imported only from a module the user allowed (``--plugin``, an
installed plugin package; see :mod:`harness.plugins`), and a kind outside
:data:`DISTURBANCES` is a disturbance plugin built by its factory.

Several disturbances add up to one with :class:`DisturbanceSum`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

__all__ = [
    "DISTURBANCES",
    "CallableDisturbance",
    "CallableParams",
    "ConstantDisturbance",
    "ConstantParams",
    "DisturbanceSum",
    "ImpulseDisturbance",
    "ImpulseParams",
    "SinusoidStateDisturbance",
    "SinusoidStateParams",
    "StepDisturbance",
    "StepParams",
    "UniformRandomDisturbance",
    "UniformRandomParams",
    "make_disturbance",
]


def _float_tuple(name: str, values: Any) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except TypeError:
        raise TypeError(f"{name} must be a sequence of numbers, got {values!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{name} must be finite, got {out}")
    return out


def _index_tuple(name: str, values: Any) -> tuple[int, ...]:
    try:
        out = tuple(values)
    except TypeError:
        raise TypeError(f"{name} must be a sequence of state indices, got {values!r}") from None
    for v in out:
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0:
            raise ValueError(f"{name} must hold non-negative integer state indices, got {out}")
    if len(set(out)) != len(out):
        raise ValueError(f"{name} must not repeat a state index, got {out}")
    return tuple(int(v) for v in out)


def _check_indices(kind: str, name: str, indices: Sequence[int], nx: int) -> None:
    bad = [i for i in indices if i >= nx]
    if bad:
        raise ValueError(
            f"{kind} disturbance: {name} {tuple(indices)} refers to state index {bad[0]}, "
            f"but the state has nx = {nx} components (indices 0..{nx - 1})"
        )


def _check_length(kind: str, name: str, values: Sequence[float], nx: int) -> None:
    if len(values) != nx:
        raise ValueError(
            f"{kind} disturbance: {name} has {len(values)} entries, the state has nx = {nx}"
        )


# --------------------------------------------------------------------------------------------
# uniform_random
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class UniformRandomParams:
    """Piecewise-constant uniform noise ``a_i ~ U[-amp, amp]`` on selected components.

    Attributes:
        amp: Half-width of the uniform distribution (state-derivative units); thesis: 1.
        components: State indices (0-based) that receive noise; thesis: all four.
        period: Hold time between resamples in s; a new ``a`` is drawn at every ``k * period``.
            The thesis does not state its rate; the default is its execution horizon, 0.1 s.
    """

    amp: float = 1.0
    components: tuple[int, ...] = (0, 1, 2, 3)
    period: float = 0.1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.amp) and self.amp >= 0):
            raise ValueError(f"uniform_random.amp must be a finite number >= 0, got {self.amp}")
        object.__setattr__(
            self, "components", _index_tuple("uniform_random.components", self.components)
        )
        if not (math.isfinite(self.period) and self.period > 0):
            raise ValueError(f"uniform_random.period must be > 0 s, got {self.period}")


class UniformRandomDisturbance:
    """Sample-and-hold uniform noise; the realisation is fixed by the generator given to reset.

    Sample ``k`` holds on ``[k * period, (k + 1) * period)`` (floating-point switch times
    ``k * period`` exactly). Samples are drawn in index order from a private child generator
    and cached, so the value at a time never depends on the order or number of evaluations
    (integrator step choices, evaluation at the same time twice, ...).
    """

    _CHUNK = 256

    def __init__(self, params: UniformRandomParams) -> None:
        self.params = params
        self._gen: np.random.Generator | None = None
        self._samples = np.zeros((0, len(params.components)))

    def reset(self, rng: np.random.Generator) -> None:
        """Fix the realisation: one child generator is spawned from ``rng``."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"reset needs a numpy.random.Generator, got {type(rng).__name__}")
        self._gen = np.random.default_rng(int(rng.integers(0, 2**63 - 1)))
        self._samples = np.zeros((0, len(self.params.components)))

    def check_dimension(self, nx: int) -> None:
        """Raise ``ValueError`` when a selected component is not a state index."""
        _check_indices("uniform_random", "components", self.params.components, nx)

    @property
    def bound(self) -> float:
        """``sup |g|_2 = amp * sqrt(len(components))`` (thesis 3.4: ``b = 2``)."""
        return self.params.amp * math.sqrt(len(self.params.components))

    def sample_index(self, t: float) -> int:
        """Index ``k`` with ``k * period <= t < (k + 1) * period`` in floating point."""
        p = self.params.period
        k = math.floor(t / p)
        if (k + 1) * p <= t:
            k += 1
        elif k * p > t:
            k -= 1
        return k

    def samples(self, k: int) -> np.ndarray:
        """The held values ``(len(components),)`` of sample ``k >= 0``."""
        if self._gen is None:
            raise RuntimeError("uniform_random disturbance used before reset(rng)")
        if k < 0:
            raise ValueError(f"uniform_random disturbance has no sample before t = 0 (k = {k})")
        while k >= len(self._samples):
            amp = self.params.amp
            block = self._gen.uniform(-amp, amp, size=(self._CHUNK, len(self.params.components)))
            self._samples = np.vstack([self._samples, block])
        return self._samples[k]

    def breakpoints(self, t0: float, t1: float) -> tuple[float, ...]:
        """Resample times ``k * period`` strictly inside ``(t0, t1)``."""
        p = self.params.period
        k = max(self.sample_index(t0) + 1, 0)
        out = []
        while k * p < t1:
            if k * p > t0:
                out.append(k * p)
            k += 1
        return tuple(out)

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        g = np.zeros(np.shape(x))
        g[list(self.params.components)] = self.samples(self.sample_index(max(t, 0.0)))
        return g


# --------------------------------------------------------------------------------------------
# sinusoid_state
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SinusoidStateParams:
    """``g_i += amp * sin(t * x_j)`` for every ``(i, j)`` pair.

    Attributes:
        pairs: ``(i, j)`` pairs of 0-based state indices: component ``i`` receives
            ``amp * sin(t * x_j)``. Default: the thesis's ``x2' += 0.5 sin(t x1)``,
            ``x4' += 0.5 sin(t x3)``, i.e. ``((1, 0), (3, 2))``.
        amp: Amplitude (state-derivative units), one value for all pairs; thesis: 0.5.
    """

    pairs: tuple[tuple[int, int], ...] = ((1, 0), (3, 2))
    amp: float = 0.5

    def __post_init__(self) -> None:
        try:
            pairs = tuple(tuple(p) for p in self.pairs)
        except TypeError:
            raise TypeError(
                f"sinusoid_state.pairs must be a sequence of (i, j) pairs, got {self.pairs!r}"
            ) from None
        for p in pairs:
            if len(p) != 2:
                raise ValueError(f"sinusoid_state.pairs entries must be (i, j), got {p!r}")
            _index_tuple("sinusoid_state.pairs entry", p[:1])
            _index_tuple("sinusoid_state.pairs entry", p[1:])
        object.__setattr__(self, "pairs", tuple((int(i), int(j)) for i, j in pairs))
        if not (math.isfinite(self.amp) and self.amp >= 0):
            raise ValueError(f"sinusoid_state.amp must be a finite number >= 0, got {self.amp}")


class SinusoidStateDisturbance:
    """State- and time-dependent sinusoid of the thesis's chapter-4 example (deterministic)."""

    def __init__(self, params: SinusoidStateParams) -> None:
        self.params = params
        self._rows = np.array([i for i, _ in params.pairs], dtype=int)
        self._cols = np.array([j for _, j in params.pairs], dtype=int)

    def reset(self, rng: np.random.Generator) -> None:
        """Nothing random; present for the protocol."""

    def check_dimension(self, nx: int) -> None:
        """Raise ``ValueError`` when a pair refers to a missing state index."""
        flat = [i for p in self.params.pairs for i in p]
        _check_indices("sinusoid_state", "pairs", flat, nx)

    @property
    def bound(self) -> float:
        """``sqrt(sum_i (amp * n_i)^2)``, ``n_i`` the number of pairs acting on component ``i``.

        Thesis 4.5: ``0.5 * sqrt(2) = 0.707`` (so ``(b h)^2 = 0.125`` at ``h = 0.5``).
        """
        counts = np.bincount(self._rows) if len(self._rows) else np.zeros(0)
        return float(self.params.amp * np.linalg.norm(counts))

    def breakpoints(self, t0: float, t1: float) -> tuple[float, ...]:
        """Continuous in ``t``: no breakpoints."""
        return ()

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        g = np.zeros(x.shape)
        np.add.at(g, self._rows, self.params.amp * np.sin(t * x[self._cols]))
        return g


# --------------------------------------------------------------------------------------------
# constant, step, impulse
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ConstantParams:
    """A constant bias.

    Attributes:
        value: The bias ``(nx,)`` (state-derivative units); its length must equal ``nx``.
    """

    value: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "value", _float_tuple("constant.value", self.value))


class ConstantDisturbance:
    """``g = value`` at all times."""

    def __init__(self, params: ConstantParams) -> None:
        self.params = params
        self._value = np.array(params.value)

    def reset(self, rng: np.random.Generator) -> None:
        """Nothing random; present for the protocol."""

    def check_dimension(self, nx: int) -> None:
        """Raise ``ValueError`` when ``value`` does not have ``nx`` entries."""
        _check_length("constant", "value", self.params.value, nx)

    @property
    def bound(self) -> float:
        """``|value|_2``."""
        return float(np.linalg.norm(self._value))

    def breakpoints(self, t0: float, t1: float) -> tuple[float, ...]:
        """Constant in ``t``: no breakpoints."""
        return ()

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self._value.copy()


@dataclass(frozen=True)
class StepParams:
    """A step: zero before ``t0``, ``value`` from ``t0`` on.

    Attributes:
        value: Size of the step ``(nx,)`` (state-derivative units).
        t0: Switch-on time in s (``g(t0) = value``).
    """

    value: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    t0: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "value", _float_tuple("step.value", self.value))
        if not math.isfinite(self.t0):
            raise ValueError(f"step.t0 must be a finite time in s, got {self.t0}")


class StepDisturbance:
    """``g(t) = value`` for ``t >= t0``, else 0."""

    def __init__(self, params: StepParams) -> None:
        self.params = params
        self._value = np.array(params.value)

    def reset(self, rng: np.random.Generator) -> None:
        """Nothing random; present for the protocol."""

    def check_dimension(self, nx: int) -> None:
        """Raise ``ValueError`` when ``value`` does not have ``nx`` entries."""
        _check_length("step", "value", self.params.value, nx)

    @property
    def bound(self) -> float:
        """``|value|_2``."""
        return float(np.linalg.norm(self._value))

    def breakpoints(self, t0: float, t1: float) -> tuple[float, ...]:
        """``(t0_step,)`` when it falls strictly inside ``(t0, t1)``."""
        return (self.params.t0,) if t0 < self.params.t0 < t1 else ()

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self._value.copy() if t >= self.params.t0 else np.zeros_like(self._value)


@dataclass(frozen=True)
class ImpulseParams:
    """A short rectangular pulse on ``[t0, t0 + width)`` of height ``area / width``.

    Attributes:
        area: Integral of ``g`` over the pulse ``(nx,)`` (state units: the jump in ``x`` the
            pulse produces on its own, e.g. m/s for a velocity component).
        t0: Start of the pulse in s.
        width: Duration of the pulse in s (> 0); choose it at least one plant step ``dt``.
    """

    area: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    t0: float = 1.0
    width: float = 0.05

    def __post_init__(self) -> None:
        object.__setattr__(self, "area", _float_tuple("impulse.area", self.area))
        if not math.isfinite(self.t0):
            raise ValueError(f"impulse.t0 must be a finite time in s, got {self.t0}")
        if not (math.isfinite(self.width) and self.width > 0):
            raise ValueError(f"impulse.width must be > 0 s, got {self.width}")


class ImpulseDisturbance:
    """``g(t) = area / width`` on ``[t0, t0 + width)``, else 0."""

    def __init__(self, params: ImpulseParams) -> None:
        self.params = params
        self._height = np.array(params.area) / params.width
        self._t1 = params.t0 + params.width

    def reset(self, rng: np.random.Generator) -> None:
        """Nothing random; present for the protocol."""

    def check_dimension(self, nx: int) -> None:
        """Raise ``ValueError`` when ``area`` does not have ``nx`` entries."""
        _check_length("impulse", "area", self.params.area, nx)

    @property
    def bound(self) -> float:
        """``|area|_2 / width``."""
        return float(np.linalg.norm(self._height))

    def breakpoints(self, t0: float, t1: float) -> tuple[float, ...]:
        """Pulse start and end when strictly inside ``(t0, t1)``."""
        return tuple(s for s in (self.params.t0, self._t1) if t0 < s < t1)

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        if self.params.t0 <= t < self._t1:
            return self._height.copy()
        return np.zeros_like(self._height)


# --------------------------------------------------------------------------------------------
# callable
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CallableParams:
    """A user function given by import path.

    Attributes:
        target: ``"package.module:function"``; the function has signature
            ``g(t: float, x: ndarray (nx,), u: ndarray (nu,)) -> array-like (nx,)`` and must be
            deterministic (or draw only from state it builds itself, which breaks seeding).
            Its module is imported only when it is allowed (see :mod:`harness.plugins`:
            ``--plugin MODULE``, :func:`harness.plugins.allow`, or an installed plugin package);
            parsing the params imports nothing.
        bound: A known ``sup |g|_2`` the user vouches for, or None.
        smooth_in_time: Documentation only: True when ``g`` is continuous in ``t`` (a user
            function cannot announce its jumps, so the plant integrates straight across them).
    """

    target: str = ""
    bound: float | None = None
    smooth_in_time: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.target, str) or self.target.count(":") != 1:
            raise ValueError(
                f"callable.target must be 'package.module:function', got {self.target!r}"
            )
        if self.bound is not None and not (math.isfinite(self.bound) and self.bound >= 0):
            raise ValueError(f"callable.bound must be None or a number >= 0, got {self.bound}")


_CALL = "g(t, x, u) -> (nx,)"


class CallableDisturbance:
    """Wraps a user function ``g(t, x, u)`` and checks its result's shape and finiteness.

    Building it resolves the target under the trust rule of :mod:`harness.plugins` and checks
    that the function takes ``(t, x, u)``; :meth:`check_call` evaluates it once to check what
    it returns.

    Raises:
        harness.plugins.PluginError: the target is not allowed, missing, or has another
            signature (a ``ValueError``).
    """

    def __init__(self, params: CallableParams) -> None:
        from harness import plugins

        self.params = params
        what = "callable disturbance"
        self._fn = plugins.resolve_target(params.target, what, plugins.GROUPS["disturbances"])
        plugins.check_positional(self._fn, 3, f"{what} {params.target!r}", _CALL)

    def reset(self, rng: np.random.Generator) -> None:
        """The user function is taken as deterministic; nothing to draw."""

    def check_dimension(self, nx: int) -> None:
        """Nothing to check without the input dimension (see :meth:`check_call`)."""

    def check_call(self, nx: int, nu: int) -> None:
        """Evaluate ``g(0, 0, 0)`` once; raise ``ValueError`` unless it is finite ``(nx,)``."""
        what = f"callable disturbance {self.params.target!r}"
        try:
            out = self._fn(0.0, np.zeros(nx), np.zeros(nu))
        except Exception as exc:  # user code: any failure becomes one line
            raise ValueError(
                f"{what} raised at t = 0, x = 0, u = 0: {type(exc).__name__}: {exc}"
            ) from None
        checked_output(out, (nx,), what, 0.0)

    @property
    def bound(self) -> float | None:
        """The user-given bound, or None."""
        return self.params.bound

    def breakpoints(self, t0: float, t1: float) -> tuple[float, ...]:
        """Unknown for a user function: none are announced."""
        return ()

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        out = self._fn(t, x.copy(), np.array(u, dtype=float))
        return checked_output(out, x.shape, f"callable disturbance {self.params.target!r}", t)


def checked_output(out: Any, shape: tuple[int, ...], what: str, t: float) -> np.ndarray:
    """``out`` as a float array of ``shape``, finite; else ``ValueError`` naming ``what``."""
    try:
        arr = np.asarray(out, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(
            f"{what} returned {type(out).__name__} at t = {t:.6g} s; expected an array of "
            f"shape {shape} (one entry per state)"
        ) from None
    if arr.shape != shape:
        raise ValueError(
            f"{what} returned shape {arr.shape} at t = {t:.6g} s, expected {shape} "
            "(one entry per state)"
        )
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} returned non-finite values {arr.tolist()} at t = {t:.6g} s")
    return arr


def check_call(disturbance: Any, nx: int, nu: int, what: str) -> None:
    """Evaluate a user disturbance once at ``t = 0, x = 0, u = 0`` after ``reset`` with a
    fixed generator, and check that it returns a finite ``(nx,)`` array.

    Raises:
        ValueError: it raised (the cause in one line) or returned something else.
    """
    try:
        disturbance.reset(np.random.default_rng(0))
        out = disturbance(0.0, np.zeros(nx), np.zeros(nu))
    except Exception as exc:  # user code: any failure becomes one line
        raise ValueError(
            f"{what} raised at t = 0, x = 0, u = 0: {type(exc).__name__}: {exc}"
        ) from None
    checked_output(out, (nx,), what, 0.0)


def check_plugin_disturbance(kind: str, obj: Any) -> Any:
    """Check that a plugin factory's result keeps the Disturbance protocol; returns it.

    Raises:
        TypeError: ``obj`` has no ``reset(rng)`` or is not callable as ``g(t, x, u)``.
    """
    if not (callable(obj) and callable(getattr(obj, "reset", None))):
        raise TypeError(
            f"disturbance plugin {kind!r} returned {type(obj).__name__}; expected a "
            "Disturbance: an object with reset(rng) and __call__(t, x, u) -> (nx,)"
        )
    return obj


# --------------------------------------------------------------------------------------------
# sum and registry
# --------------------------------------------------------------------------------------------


class DisturbanceSum:
    """The sum of several disturbances, itself a disturbance.

    ``reset(rng)`` resets the parts in order from the same generator, so the realisation is a
    function of the seed and the (ordered) list of parts.
    """

    def __init__(self, parts: Sequence[Any]) -> None:
        self.parts = tuple(parts)
        for p in self.parts:
            if not (callable(p) and hasattr(p, "reset")):
                raise TypeError(f"DisturbanceSum parts must be disturbances, got {p!r}")

    def reset(self, rng: np.random.Generator) -> None:
        """Reset every part from ``rng`` in order."""
        for p in self.parts:
            p.reset(rng)

    def check_dimension(self, nx: int) -> None:
        """Check every part that can be checked."""
        for p in self.parts:
            check = getattr(p, "check_dimension", None)
            if check is not None:
                check(nx)

    @property
    def bound(self) -> float | None:
        """Sum of the parts' bounds (triangle inequality), None if any part has none."""
        total = 0.0
        for p in self.parts:
            b = getattr(p, "bound", None)
            if b is None:
                return None
            total += float(b)
        return total

    def breakpoints(self, t0: float, t1: float) -> tuple[float, ...]:
        """Union of the parts' breakpoints, sorted."""
        pts: set[float] = set()
        for p in self.parts:
            bp = getattr(p, "breakpoints", None)
            if bp is not None:
                pts.update(bp(t0, t1))
        return tuple(sorted(pts))

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        g = np.zeros(np.shape(x))
        for p in self.parts:
            g = g + p(t, x, u)
        return g


DISTURBANCES: Mapping[str, tuple[type, type]] = {
    "uniform_random": (UniformRandomParams, UniformRandomDisturbance),
    "sinusoid_state": (SinusoidStateParams, SinusoidStateDisturbance),
    "constant": (ConstantParams, ConstantDisturbance),
    "step": (StepParams, StepDisturbance),
    "impulse": (ImpulseParams, ImpulseDisturbance),
    "callable": (CallableParams, CallableDisturbance),
}
"""Registry: kind -> (frozen params dataclass, disturbance class taking the params)."""


def make_disturbance(kind: str, params: Any = None) -> Any:
    """Build a disturbance of a registered kind.

    Args:
        kind: One of :data:`DISTURBANCES`, or a disturbance plugin's name
            (:mod:`harness.plugins`: registered in Python or an installed entry point).
        params: An instance of the kind's params dataclass, a mapping of its fields (the
            others keep their defaults), or None for all defaults; for a plugin, the mapping
            of its factory's keyword arguments.

    Raises:
        ValueError: Unknown kind, unknown field name, or a bad field value.
        TypeError: ``params`` of the wrong type.
    """
    if kind not in DISTURBANCES:
        return _make_plugin_disturbance(kind, params)
    params_cls, cls = DISTURBANCES[kind]
    if params is None:
        params = params_cls()
    elif isinstance(params, Mapping):
        known = {f.name for f in fields(params_cls)}
        unknown = sorted(set(params) - known)
        if unknown:
            raise ValueError(
                f"{kind} disturbance has no field(s) {', '.join(unknown)}; "
                f"fields are: {', '.join(sorted(known))}"
            )
        params = params_cls(**params)
    elif not isinstance(params, params_cls):
        raise TypeError(
            f"{kind} disturbance needs {params_cls.__name__} or a mapping, "
            f"got {type(params).__name__}"
        )
    return cls(params)


def _make_plugin_disturbance(kind: str, params: Any) -> Any:
    from harness import plugins

    factory = plugins.lookup("disturbances", kind) if isinstance(kind, str) else None
    if factory is None:
        extra = plugins.names("disturbances")
        known = ", ".join(sorted([*DISTURBANCES, *extra]))
        raise ValueError(f"unknown disturbance kind {kind!r}; known kinds: {known}")
    if params is None:
        params = {}
    if not isinstance(params, Mapping):
        raise TypeError(
            f"disturbance plugin {kind!r} needs a mapping of parameters, "
            f"got {type(params).__name__}"
        )
    plugins.bind_params(factory, params, f"disturbance plugin {kind!r}")
    return check_plugin_disturbance(kind, factory(**dict(params)))
