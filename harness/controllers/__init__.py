"""External controllers: modes beyond the thesis's four, run by the same harness.

Any object that satisfies :class:`rhc.controller.Controller` (``mode``, ``period``, ``reset()``,
``decide(k, t, x) -> ControlDecision``) runs on the same plants, disturbances, seeds, metrics,
videos and sweeps as ``ideal`` / ``delayed`` / ``unmodified`` / ``corrected``. This package is
the name -> factory table that makes such a controller a *mode* a scenario file or the command
line can name (``rhc-harness compare thesis_ch4_delay_v1 --modes ideal,corrected,dompc``).

A factory is called once per run, after the scenario's model, OCP and solver are built::

    factory(setup, period, **params) -> Controller

with ``setup`` the :class:`harness.experiment.Setup`, ``period`` the scenario's ``h`` in s and
``params`` the fields of the mode's table ``[controller.<mode>]`` (validated against the entry's
``settings`` dataclass when it has one). ``docs/controllers.md`` states the timing contract.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from rhc.controller import ALL_MODES, MODES, Controller

if TYPE_CHECKING:
    from harness.experiment import Setup

ControllerFactory = Callable[..., Controller]
"""``factory(setup, period, **params) -> Controller`` (see the module docstring)."""


@dataclass(frozen=True)
class ControllerEntry:
    """One registered external controller mode.

    Attributes:
        factory: ``factory(setup, period, **params) -> Controller``; the controller's ``mode``
            must be the registered name (the run logs are labelled with it).
        settings: Frozen dataclass whose fields are the accepted ``[controller.<mode>]`` keys,
            every one defaulted (a scenario's table is validated against it when parsed), or
            None to accept no table.
        requires: Module names the controller imports (checked before a run starts, so a
            missing optional package is one message, not a traceback mid-comparison).
        extra: The ``pip install -e ".[extra]"`` extra that provides ``requires``.
        description: One line for listings.
    """

    factory: ControllerFactory
    settings: type | None = None
    requires: tuple[str, ...] = ()
    extra: str | None = None
    description: str = ""

    def __post_init__(self) -> None:
        if not callable(self.factory):
            raise TypeError(f"ControllerEntry.factory must be callable, got {self.factory!r}")
        if self.settings is not None and not dataclasses.is_dataclass(self.settings):
            raise TypeError(
                f"ControllerEntry.settings must be a dataclass type or None, got {self.settings!r}"
            )

    def missing(self) -> str | None:
        """Why the controller cannot be built here (a module it needs is absent), or None."""
        absent = [m for m in self.requires if importlib.util.find_spec(m) is None]
        if not absent:
            return None
        hint = f'; install it with: pip install -e ".[{self.extra}]"' if self.extra else ""
        return f"needs the package(s) {', '.join(absent)}, not installed{hint}"


def _dompc_factory(setup: Setup, period: float, **params: Any) -> Controller:
    from harness.controllers.dompc import build

    return build(setup, period, **params)


def _dompc_settings() -> type:
    from harness.controllers.dompc import DompcSettings

    return DompcSettings


CONTROLLERS: dict[str, ControllerEntry] = {
    "dompc": ControllerEntry(
        factory=_dompc_factory,
        settings=_dompc_settings(),
        requires=("do_mpc",),
        extra="dompc",
        description="do-mpc's MPC (orthogonal collocation, IPOPT) on the nominal model, "
        "ideal timing",
    ),
}
"""External mode name -> :class:`ControllerEntry`. Thesis modes (:data:`rhc.controller.MODES`)
are not in it; :func:`register_controller` adds entries."""


def register_controller(
    name: str,
    factory: ControllerFactory,
    *,
    settings: type | None = None,
    requires: tuple[str, ...] = (),
    extra: str | None = None,
    description: str = "",
    replace: bool = False,
) -> ControllerEntry:
    """Make ``factory``'s controller a mode named ``name`` (see :class:`ControllerEntry`).

    Raises:
        ValueError: ``name`` is a thesis mode, not an identifier, or already registered
            (without ``replace=True``).
    """
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"controller mode name must be an identifier, got {name!r}")
    if name in ALL_MODES:
        raise ValueError(f"{name!r} is a built-in mode ({', '.join(MODES)}); choose another name")
    if name in CONTROLLERS and not replace:
        raise ValueError(f"controller mode {name!r} is already registered (pass replace=True)")
    entry = ControllerEntry(factory, settings, tuple(requires), extra, description)
    CONTROLLERS[name] = entry
    return entry


def known_modes() -> tuple[str, ...]:
    """Every mode a scenario may name: the thesis modes, then the registered ones."""
    return (*ALL_MODES, *CONTROLLERS)


def is_external(mode: str) -> bool:
    """True when ``mode`` is a registered external controller (not a thesis mode)."""
    return mode in CONTROLLERS and mode not in ALL_MODES


def make_external(
    mode: str, setup: Setup, period: float, params: Mapping[str, Any] | None = None
) -> Controller:
    """Build the registered controller ``mode`` for one run.

    Args:
        mode: A name in :data:`CONTROLLERS`.
        setup: The scenario's built model, OCP and solver.
        period: Control period ``h`` in s.
        params: The mode's validated ``[controller.<mode>]`` fields (plain values).

    Raises:
        ValueError: ``mode`` is not registered, or its package is missing.
        TypeError: the factory returned something that is not a Controller, or one labelled
            with another mode.
    """
    try:
        entry = CONTROLLERS[mode]
    except KeyError:
        raise ValueError(
            f"unknown controller mode {mode!r}; known modes: {', '.join(known_modes())}"
        ) from None
    reason = entry.missing()
    if reason is not None:
        raise ValueError(f"controller mode {mode!r} {reason}")
    controller = entry.factory(setup, float(period), **dict(params or {}))
    if not isinstance(controller, Controller):
        raise TypeError(
            f"controller mode {mode!r}: the factory returned {type(controller).__name__}, "
            "which lacks the Controller protocol (mode, period, reset, decide)"
        )
    if controller.mode != mode:
        raise TypeError(
            f"controller mode {mode!r}: the factory's controller reports mode "
            f"{controller.mode!r}; it must be the registered name"
        )
    return controller
