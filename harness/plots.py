"""Headless figures of closed-loop runs (matplotlib; never ``plt.show``).

Every function takes one :class:`~harness.runner.RunLog` or a mapping ``label -> RunLog`` (the
modes of a comparison, drawn overlaid with a fixed colour and line style per mode) and returns
a :class:`matplotlib.figure.Figure` built without pyplot, so no global state or GUI backend is
touched (PNG output goes through Agg).

* :func:`plot_time_histories` -- the thesis's layout: states in a 2-column grid (``x1..x4`` as
  2x2), the inputs in a row below, time in s on the x axes, units on the y axes.
* :func:`plot_comparison` -- the same with a title and the legend of all modes.
* :func:`plot_phase` -- the trajectory in the ``(x_i, x_j)`` plane (default ``x1`` vs ``x3``,
  the position of the tracked point), start and end marked, optional ``B_r`` slice.
* :func:`plot_norm_ball` -- ``|x(t)|`` against a radius ``r`` (log scale by default), with the
  time each run enters ``B_r`` for good.
* :func:`plot_signals` -- chosen states / inputs stacked, one panel each (the thesis's figures
  8-10: ``x1, x2``; ``x3, x4``; ``u1, u2``).
* :func:`plot_state_zoom` -- one state of every run over the whole run and, below, over
  ``t >= zoom_from`` on its own scale (the thesis's figures 11-14, one per state).
* :func:`signal_figures` -- those figures for a run folder.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from harness.metrics import time_to_enter_ball

__all__ = [
    "mode_style",
    "plot_comparison",
    "plot_norm_ball",
    "plot_phase",
    "plot_signals",
    "plot_state_zoom",
    "plot_time_histories",
    "run_figures",
    "save_png",
    "signal_figures",
]

_MODE_STYLES: dict[str, dict[str, Any]] = {
    "ideal": {"color": "black", "linestyle": "-", "linewidth": 1.6},
    "delayed": {"color": "tab:gray", "linestyle": ":", "linewidth": 1.6},
    "unmodified": {"color": "tab:red", "linestyle": "--", "linewidth": 1.4},
    "corrected": {"color": "tab:blue", "linestyle": "-", "linewidth": 1.2},
}
_CYCLE_COLORS = ("tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive")
_CYCLE_STYLES = ("-", "--", "-.", ":")

_DOUBLE_INTEGRATOR_UNITS = {"x1": "m", "x2": "m/s", "x3": "m", "x4": "m/s"}
_DOUBLE_INTEGRATOR_INPUT_UNITS = {"u1": "m/s$^2$", "u2": "m/s$^2$"}


def mode_style(label: str, index: int = 0) -> dict[str, Any]:
    """Line properties for a mode: fixed for the four RHC modes, cycled for other labels."""
    if label in _MODE_STYLES:
        return dict(_MODE_STYLES[label])
    return {
        "color": _CYCLE_COLORS[index % len(_CYCLE_COLORS)],
        "linestyle": _CYCLE_STYLES[(index // len(_CYCLE_COLORS)) % len(_CYCLE_STYLES)],
        "linewidth": 1.3,
    }


def _as_logs(logs: Any) -> dict[str, Any]:
    if isinstance(logs, Mapping):
        if not logs:
            raise ValueError("need at least one RunLog to plot, got an empty mapping")
        return dict(logs)
    if hasattr(logs, "t") and hasattr(logs, "x"):
        return {str(logs.mode): logs}
    raise TypeError(f"expected a RunLog or a mapping label -> RunLog, got {type(logs).__name__}")


def _label(name: str, unit: str) -> str:
    return f"{name} [{unit}]" if unit else name


def _units(names: Sequence[str], given: Sequence[str] | None, defaults: Mapping[str, str]):
    if given is not None:
        if len(given) != len(names):
            raise ValueError(f"{len(given)} units given for {len(names)} signals {tuple(names)}")
        return tuple(given)
    return tuple(defaults.get(n, "") for n in names)


def _mark_failure(ax: Axes, log: Any, style: Mapping[str, Any]) -> None:
    if log.failure is not None:
        ax.axvline(log.failure.time, color=style["color"], linewidth=0.8, alpha=0.6)


def plot_time_histories(
    logs: Any,
    *,
    title: str | None = None,
    state_units: Sequence[str] | None = None,
    input_units: Sequence[str] | None = None,
    legend: bool | None = None,
) -> Figure:
    """States (2-column grid) and inputs (row below) against time.

    Args:
        logs: A RunLog or ``label -> RunLog`` (same state and input names).
        title: Figure title.
        state_units, input_units: One unit string per state / input; default m, m/s for the
            double integrator's ``x1..x4`` and m/s^2 for ``u1, u2``, none otherwise.
        legend: Draw the legend (default: when more than one run).
    """
    runs = _as_logs(logs)
    first = next(iter(runs.values()))
    sn, un = first.state_names, first.input_names
    for label, log in runs.items():
        if log.state_names != sn or log.input_names != un:
            raise ValueError(
                f"run {label!r} has signals {log.state_names}/{log.input_names}, "
                f"the first run has {sn}/{un}"
            )
    su = _units(sn, state_units, _DOUBLE_INTEGRATOR_UNITS)
    uu = _units(un, input_units, _DOUBLE_INTEGRATOR_INPUT_UNITS)
    ncol = 2
    srows = math.ceil(len(sn) / ncol)
    urows = math.ceil(len(un) / ncol)
    fig = Figure(figsize=(10, 2.3 * (srows + urows) + 0.6), layout="constrained")
    axes = fig.subplots(srows + urows, ncol, sharex=True, squeeze=False)
    for idx, (label, log) in enumerate(runs.items()):
        style = mode_style(label, idx)
        for i in range(len(sn)):
            ax = axes[i // ncol, i % ncol]
            ax.plot(log.t, log.x[:, i], label=label, **style)
            _mark_failure(ax, log, style)
        for j in range(len(un)):
            ax = axes[srows + j // ncol, j % ncol]
            if len(log.u):
                # zero-order hold: the value u[i] holds on [t[i], t[i+1])
                t_u = np.append(log.t[:-1], log.t[-1])
                u_u = np.vstack([log.u, log.u[-1:]])
                ax.step(t_u, u_u[:, j], where="post", label=label, **style)
            _mark_failure(ax, log, style)
    for i, name in enumerate(sn):
        axes[i // ncol, i % ncol].set_ylabel(_label(name, su[i]))
    for j, name in enumerate(un):
        axes[srows + j // ncol, j % ncol].set_ylabel(_label(name, uu[j]))
    for ax in axes.flat:
        ax.grid(True, alpha=0.3)
        ax.axhline(0.0, color="0.6", linewidth=0.6, zorder=0)
    used = {(i // ncol, i % ncol) for i in range(len(sn))}
    used |= {(srows + j // ncol, j % ncol) for j in range(len(un))}
    for r in range(srows + urows):
        for c in range(ncol):
            if (r, c) not in used:
                axes[r, c].set_visible(False)
    for c in range(ncol):
        for r in reversed(range(srows + urows)):
            if (r, c) in used:
                axes[r, c].set_xlabel("t [s]")
                axes[r, c].xaxis.set_tick_params(labelbottom=True)
                break
    if legend if legend is not None else len(runs) > 1:
        axes[0, 0].legend(loc="best", fontsize="small")
    if title:
        fig.suptitle(title)
    return fig


def plot_comparison(
    logs: Mapping[str, Any],
    *,
    title: str = "Controller comparison",
    state_units: Sequence[str] | None = None,
    input_units: Sequence[str] | None = None,
) -> Figure:
    """All runs of a comparison overlaid in the time-history layout, with a legend."""
    return plot_time_histories(
        logs, title=title, state_units=state_units, input_units=input_units, legend=True
    )


def plot_phase(
    logs: Any,
    *,
    i: int = 0,
    j: int = 2,
    r: float | None = None,
    unit: str | None = None,
    title: str | None = None,
    reference: Any = None,
) -> Figure:
    """Trajectory in the ``(x_i, x_j)`` plane; default ``x1`` vs ``x3`` (position).

    Args:
        logs: A RunLog or ``label -> RunLog``.
        i, j: 0-based state indices of the horizontal and vertical axes.
        r: Draw the circle ``|(x_i, x_j)| = r`` (the slice of ``B_r`` through the origin).
        unit: Axis unit (default m for the double integrator's ``x1``/``x3``).
        title: Axes title.
        reference: The reference path ``(n, 2)`` in the plane's units (e.g. the lemniscate
            of a tracking scenario, ``harness.experiment.reference_poses``), drawn dashed in
            place of the target marker when it is not a single point.
    """
    runs = _as_logs(logs)
    first = next(iter(runs.values()))
    nx = len(first.state_names)
    if not (0 <= i < nx and 0 <= j < nx and i != j):
        raise ValueError(
            f"phase plot needs two different state indices in 0..{nx - 1}, got {i}, {j}"
        )
    ni, nj = first.state_names[i], first.state_names[j]
    if unit is None:
        ui = _DOUBLE_INTEGRATOR_UNITS.get(ni, "")
        uj = _DOUBLE_INTEGRATOR_UNITS.get(nj, "")
    else:
        ui = uj = unit
    fig = Figure(figsize=(6.4, 6.0), layout="constrained")
    ax = fig.subplots()
    for idx, (label, log) in enumerate(runs.items()):
        style = mode_style(label, idx)
        ax.plot(log.x[:, i], log.x[:, j], label=label, **style)
        ax.plot(log.x[0, i], log.x[0, j], "o", color=style["color"], markersize=6)
        ax.plot(log.x[-1, i], log.x[-1, j], "s", color=style["color"], markersize=6)
    path = None if reference is None else np.asarray(reference, dtype=float).reshape(-1, 2)
    if path is not None and np.ptp(path, axis=0).max() > 0:
        ax.plot(path[:, 0], path[:, 1], color="0.35", linestyle="--", linewidth=2.0,
                label="reference", zorder=0)  # fmt: skip
    else:
        ax.plot(0.0, 0.0, marker="+", color="black", markersize=14, mew=2, linestyle="none",
                label="target")  # fmt: skip
    if r is not None:
        th = np.linspace(0.0, 2.0 * np.pi, 361)
        ax.plot(r * np.cos(th), r * np.sin(th), color="tab:green", linewidth=1.0,
                linestyle="-.", label=f"$B_r$, r = {r:.3g}")  # fmt: skip
    ax.set_xlabel(_label(ni, ui))
    ax.set_ylabel(_label(nj, uj))
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(
        loc="best", fontsize="small", title="circle: start, square: end", title_fontsize="small"
    )
    ax.set_title(title or f"Trajectory in the ({ni}, {nj}) plane")
    return fig


def plot_norm_ball(
    logs: Any,
    r: float | None,
    *,
    log_scale: bool = True,
    title: str | None = None,
) -> Figure:
    """``|x(t)|`` of every run against the radius ``r`` of ``B_r``.

    The region inside the ball is shaded; a dotted vertical line marks the time each run enters
    ``B_r`` for good (see :func:`harness.metrics.time_to_enter_ball`). With ``r = None`` only the
    norms are drawn.
    """
    if r is not None and not (math.isfinite(r) and r > 0):
        raise ValueError(f"ball radius r must be a positive number or None, got {r}")
    runs = _as_logs(logs)
    fig = Figure(figsize=(8.0, 4.2), layout="constrained")
    ax = fig.subplots()
    lo = math.inf
    for idx, (label, log) in enumerate(runs.items()):
        style = mode_style(label, idx)
        norm = np.linalg.norm(log.x, axis=1)
        positive = norm[norm > 0]
        if len(positive):
            lo = min(lo, float(positive.min()))
        ax.plot(log.t, norm, label=label, **style)
        _mark_failure(ax, log, style)
        if r is None:
            continue
        t_in = time_to_enter_ball(log.t, log.x, r)
        if math.isfinite(t_in):
            ax.axvline(t_in, color=style["color"], linestyle=":", linewidth=1.0)
            ax.annotate(f"{t_in:.2f} s", (t_in, r), textcoords="offset points", xytext=(3, 4),
                        color=style["color"], fontsize="small")  # fmt: skip
    if r is not None:
        ax.axhline(r, color="tab:green", linewidth=1.2, label=f"r = {r:.3g}")
        bottom = min(lo, r) * 0.5 if log_scale else 0.0
        ax.axhspan(bottom, r, color="tab:green", alpha=0.08, label="$B_r$")
    if log_scale:
        ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("|x(t)|")
    ax.grid(True, which="both" if log_scale else "major", alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    default = "State norm" if r is None else "State norm against the ball $B_r$"
    ax.set_title(title or default)
    return fig


def run_figures(
    logs: Mapping[str, Any],
    *,
    scenario: Any = None,
    r: float | None = None,
    reference: Any = None,
) -> dict[str, Figure]:
    """The standard figures of a run folder, name -> Figure.

    ``time_histories_<mode>`` for every run, ``comparison`` when there are several,
    ``phase`` (``x1`` vs ``x3`` when there are four states, else ``x1`` vs ``x2``) and
    ``norm`` (against ``B_r`` when ``r`` is given). ``scenario`` (optional) supplies the title.
    ``reference``: the reference path ``(n, 2)`` (m) of a tracking scenario; then ``phase``
    is the path in the ``(x, y)`` plane with the reference drawn (:func:`plot_phase`).
    """
    runs = _as_logs(logs)
    name = getattr(scenario, "name", None)
    prefix = f"{name}: " if name else ""
    figs: dict[str, Figure] = {}
    for mode, log in runs.items():
        figs[f"time_histories_{mode}"] = plot_time_histories({mode: log}, title=prefix + mode)
    if len(runs) > 1:
        figs["comparison"] = plot_comparison(runs, title=prefix + "controller comparison")
    nx = len(next(iter(runs.values())).state_names)
    if reference is not None:
        figs["phase"] = plot_phase(
            runs, i=0, j=1, r=r, unit="m", reference=reference, title=prefix + "paths"
        )
    elif nx >= 2:
        j = 2 if nx >= 4 else 1
        figs["phase"] = plot_phase(runs, i=0, j=j, r=r)
    figs["norm"] = plot_norm_ball(runs, r)
    return figs


def _signal(log: Any, name: str) -> tuple[np.ndarray, np.ndarray, bool]:
    """``(t, values, held)`` of a state (on ``t``) or an input (zero-order hold) by name."""
    if name in log.state_names:
        return log.t, log.x[:, log.state_names.index(name)], False
    if name in log.input_names:
        if not len(log.u):
            return log.t[:1], np.zeros(1), True
        j = log.input_names.index(name)
        return np.append(log.t[:-1], log.t[-1]), np.append(log.u[:, j], log.u[-1, j]), True
    raise ValueError(f"no signal {name!r}; states {log.state_names}, inputs {log.input_names}")


def _unit_of(name: str) -> str:
    return _DOUBLE_INTEGRATOR_UNITS.get(name, _DOUBLE_INTEGRATOR_INPUT_UNITS.get(name, ""))


def _draw(ax: Axes, t: np.ndarray, v: np.ndarray, held: bool, label: str, style: dict) -> None:
    if held:
        ax.step(t, v, where="post", label=label, **style)
    else:
        ax.plot(t, v, label=label, **style)


def plot_signals(
    logs: Any, names: Sequence[str], *, title: str | None = None, legend: bool = True
) -> Figure:
    """The named states / inputs stacked (one panel each, shared time axis), runs overlaid.

    Args:
        logs: A RunLog or ``label -> RunLog``.
        names: Signal names, e.g. ``("x1", "x2")`` or ``("u1", "u2")``.
        title: Figure title.
        legend: Draw the legend of the runs in the first panel.
    """
    runs = _as_logs(logs)
    if not names:
        raise ValueError("plot_signals needs at least one signal name")
    fig = Figure(figsize=(8.0, 2.4 * len(names) + 0.6), layout="constrained")
    axes = fig.subplots(len(names), 1, sharex=True, squeeze=False)[:, 0]
    for idx, (label, log) in enumerate(runs.items()):
        style = mode_style(label, idx)
        for ax, name in zip(axes, names, strict=True):
            _draw(ax, *_signal(log, name), label, style)
            _mark_failure(ax, log, style)
    for ax, name in zip(axes, names, strict=True):
        ax.set_ylabel(_label(name, _unit_of(name)))
        ax.grid(True, alpha=0.3)
        ax.axhline(0.0, color="0.6", linewidth=0.6, zorder=0)
    axes[-1].set_xlabel("t [s]")
    if legend:
        axes[0].legend(loc="best", fontsize="small")
    if title:
        fig.suptitle(title)
    return fig


def plot_state_zoom(
    logs: Any, name: str, *, zoom_from: float = 5.0, title: str | None = None
) -> Figure:
    """One signal of every run: the whole run (top) and ``t >= zoom_from`` (bottom, own scale).

    The bottom panel shows what the transient hides: whether the residual oscillation grows
    or decays. ``zoom_from`` is in s.
    """
    runs = _as_logs(logs)
    fig = Figure(figsize=(8.0, 6.0), layout="constrained")
    top, bottom = fig.subplots(2, 1)
    for idx, (label, log) in enumerate(runs.items()):
        style = mode_style(label, idx)
        t, v, held = _signal(log, name)
        _draw(top, t, v, held, label, style)
        keep = t >= zoom_from
        if np.any(keep):
            _draw(bottom, t[keep], v[keep], held, label, style)
        _mark_failure(top, log, style)
    unit = _unit_of(name)
    top.set_ylabel(_label(name, unit))
    bottom.set_ylabel(_label(name, unit))
    top.set_title("whole run", fontsize="medium")
    bottom.set_title(f"t >= {zoom_from:g} s (zoomed)", fontsize="medium")
    for ax in (top, bottom):
        ax.grid(True, alpha=0.3)
        ax.axhline(0.0, color="0.6", linewidth=0.6, zorder=0)
        ax.set_xlabel("t [s]")
    top.legend(loc="best", fontsize="small")
    fig.suptitle(title or f"Time history of {name}")
    return fig


def signal_figures(
    logs: Mapping[str, Any], *, scenario: Any = None, zoom_from: float = 5.0
) -> dict[str, Figure]:
    """Figures in the layout of the thesis's chapters 3 and 4, name -> Figure.

    ``states_<a>_<b>`` for consecutive state pairs and ``inputs`` (figures 8-10: states and
    inputs against time, runs overlaid); with several runs also ``state_<x>`` per state
    (figures 11-14: one state, the modes overlaid, the part after ``zoom_from`` s zoomed).
    """
    runs = _as_logs(logs)
    first = next(iter(runs.values()))
    name = getattr(scenario, "name", None)
    prefix = f"{name}: " if name else ""
    figs: dict[str, Figure] = {}
    sn = list(first.state_names)
    for k in range(0, len(sn), 2):
        pair = sn[k : k + 2]
        figs["states_" + "_".join(pair)] = plot_signals(
            runs, pair, title=prefix + "time history of " + " and ".join(pair)
        )
    if first.input_names:
        figs["inputs"] = plot_signals(
            runs,
            list(first.input_names),
            title=prefix + "time history of the inputs " + ", ".join(first.input_names),
        )
    if len(runs) > 1:
        for state in sn:
            figs[f"state_{state}"] = plot_state_zoom(
                runs, state, zoom_from=zoom_from, title=prefix + f"time history of {state}"
            )
    return figs


def save_png(fig: Figure, path: str | Path, *, dpi: int = 120) -> Path:
    """Write ``fig`` as PNG to ``path``; returns the path."""
    path = Path(path)
    fig.savefig(path, dpi=dpi, format="png")
    return path
