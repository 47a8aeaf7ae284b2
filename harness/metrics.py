"""Closed-loop performance metrics: pure functions on arrays, and :func:`summarize` for a RunLog.

Conventions (shapes and quadrature):

* ``t`` ``(N+1,)`` physics-step times in s, ``x`` ``(N+1, nx)`` states on ``t``, ``u``
  ``(N, nu)`` inputs held (zero-order hold) on ``[t[i], t[i+1])``.
* State integrals use the trapezoid rule on the physics grid; input integrals are exact for the
  held input (``sum u_i' R u_i (t[i+1] - t[i])``).
* Norms are Euclidean.
* "The last part" of a run is ``t >= t_end - L`` with ``L = fraction * (t_end - t[0])`` or
  ``L = seconds``.
* The steady-state error is the time mean of ``|x(t)|`` over the last
  :data:`STEADY_STATE_FRACTION` (a quarter) of the run, ``(1/L) int |x| dt`` (trapezoid): a run
  that passes through the origin at ``T`` but oscillates, or one that stops short of it, is
  not ranked by where it happens to be at ``T``.
* Ball metrics interpolate ``|x(t)|`` linearly between grid points, so crossing times are not
  quantised to the grid.
* A log that covers no time (one sample: the plant failed on its first step) has no integrals:
  :func:`integrated_cost`, :func:`iae` and :func:`ise` are ``nan`` for it (a 0 would read as a
  perfect run), and :func:`summarize` also gives ``nan`` for an empty log's state metrics; its
  ``failed`` key records the failure either way.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = [
    "as_json_ready",
    "channel_norm_stats",
    "deadline_misses",
    "disturbance_estimate_error",
    "fallback_count",
    "final_state_error",
    "fraction_inside_ball",
    "iae",
    "integrated_cost",
    "ise",
    "last_part",
    "peak_abs",
    "rms",
    "seconds_label",
    "solve_time_stats",
    "steady_state_error",
    "summarize",
    "tail_metrics",
    "time_to_enter_ball",
    "tracking_metrics",
    "tracking_summary",
    "window_amplitudes",
    "window_costs",
    "window_edges",
]


def _grid(t: Any, x: Any) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t, dtype=float).reshape(-1)
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        x = x[:, None]
    if x.shape[0] != t.shape[0] or t.shape[0] < 1:
        raise ValueError(f"t {t.shape} and x {x.shape} must have the same (non-zero) length")
    if np.any(np.diff(t) < 0):
        raise ValueError("t must be non-decreasing")
    return t, x


_TRAPEZOID = getattr(np, "trapezoid", None) or np.trapz  # numpy >= 2 renamed trapz  # noqa: NPY201


def _trapz(y: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Trapezoid integral along axis 0; ``nan`` (of shape ``y.shape[1:]``) with < 2 samples."""
    if len(t) < 2:
        return np.full(y.shape[1:], np.nan)
    return _TRAPEZOID(y, t, axis=0)


def _inputs(u: Any, n: int, nu: int) -> np.ndarray:
    """Held inputs as ``(n, nu)``: a 2-D array as given, else reshaped (``nu`` from ``R``)."""
    u = np.asarray(u, dtype=float)
    if u.ndim == 2:
        if u.shape[0] != n:
            raise ValueError(f"u has {u.shape[0]} rows for {n} steps (t has {n + 1} samples)")
        return u
    return u.reshape(n, nu)


def final_state_error(x: Any, target: Any = None) -> float:
    """``|x[-1] - target|``; ``x`` ``(N+1, nx)``, target ``(nx,)`` (default the origin);
    ``nan`` for an empty ``x``."""
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return float("nan")
    last = x[-1] if x.ndim == 2 else x
    ref = np.zeros_like(last) if target is None else np.asarray(target, dtype=float)
    return float(np.linalg.norm(last - ref))


STEADY_STATE_FRACTION = 0.25
"""The steady-state window: the last quarter of a run (7.5 s of a 30 s run)."""


def steady_state_error(t: Any, x: Any, fraction: float = STEADY_STATE_FRACTION) -> float:
    """``(1/L) int |x(t)| dt`` over ``t >= t_end - L``, ``L = fraction (t_end - t[0])``
    (trapezoid on the physics grid; ``nan`` for a single sample). Units of the state."""
    t, x = _grid(t, x)
    if len(t) < 2:
        return float("nan")
    mask = last_part(t, fraction=fraction)
    tw, nw = t[mask], _norms(x[mask])
    span = float(tw[-1] - tw[0])
    return float(_trapz(nw, tw) / span) if span > 0 else float(nw[-1])


def disturbance_estimate_error(
    t: Any, t_k: Any, info: Mapping[str, Any], g: Any, state_names: tuple[str, ...]
) -> dict[str, float]:
    """The observer's estimate against the mismatch ``g`` the plant reports.

    The estimate ``g_hat_<state>`` logged at ``t_k`` (``B_d d_k`` on each state it enters) is
    used over ``[t_k, t_{k+1})``; it is compared with the mean of the plant's ``g`` over that
    period. ``g`` ``(N, ng)`` per physics step on ``t[:-1]`` is either full-state
    (``ng = nx``: the column of each estimated state) or has one column per estimated state, in
    state order (the rover's ``g = p'' - u``: the accelerations of ``x2``, ``x4``).

    Returns:
        ``{"g_hat_error_rms": sqrt(mean_k |g_hat_k - g_bar_k|^2), "g_hat_error_rms_tail": the
        same over the periods of the steady-state window}``; empty when nothing was estimated.
    """
    keys = [f"g_hat_{n}" for n in state_names if f"g_hat_{n}" in info]
    g = np.asarray(g, dtype=float)
    if not keys or g.ndim != 2 or g.shape[0] == 0:
        return {}
    if g.shape[1] == len(state_names):
        g = g[:, [state_names.index(k[len("g_hat_") :]) for k in keys]]
    elif g.shape[1] != len(keys):
        return {}
    t = np.asarray(t, dtype=float)[: g.shape[0]]
    t_k = np.asarray(t_k, dtype=float)
    est = np.column_stack([np.asarray(info[k], dtype=float) for k in keys])
    edges = np.append(t_k, np.inf)
    which = np.searchsorted(edges, t, side="right") - 1
    err = np.full(len(t_k), np.nan)
    for k in range(len(t_k)):
        rows = which == k
        if rows.any():
            err[k] = float(np.sum((est[k] - g[rows].mean(axis=0)) ** 2))
    tail = t_k >= t_k[-1] - STEADY_STATE_FRACTION * (t_k[-1] - t_k[0]) if len(t_k) else t_k
    out = {}
    for name, sel in (("g_hat_error_rms", np.isfinite(err)), ("g_hat_error_rms_tail", tail)):
        vals = err[sel & np.isfinite(err)]
        out[name] = float(np.sqrt(np.mean(vals))) if len(vals) else float("nan")
    return out


def integrated_cost(t: Any, x: Any, u: Any, Q: Any, R: Any) -> float:
    """``int (x'Qx + u'Ru) dt``: trapezoid for the state term, exact zoh for the input term.

    Args:
        t: ``(N+1,)`` s. x: ``(N+1, nx)``. u: ``(N, nu)`` held on each step.
        Q: ``(nx, nx)``. R: ``(nu, nu)``.

    Returns:
        The cost; ``nan`` when ``t`` has a single sample (no time elapsed).
    """
    t, x = _grid(t, x)
    Q, R = np.asarray(Q, dtype=float), np.asarray(R, dtype=float)
    u = _inputs(u, len(t) - 1, R.shape[0] if R.ndim == 2 else 0)
    if Q.shape != (x.shape[1],) * 2 or R.shape != (u.shape[1],) * 2:
        raise ValueError(
            f"Q {Q.shape} / R {R.shape} do not match nx = {x.shape[1]}, nu = {u.shape[1]}"
        )
    xq = np.einsum("ni,ij,nj->n", x, Q, x)
    ur = np.einsum("ni,ij,nj->n", u, R, u)
    return float(_trapz(xq, t) + np.sum(ur * np.diff(t)))


def iae(t: Any, x: Any) -> np.ndarray:
    """Integral of absolute error per state, ``int |x_i| dt`` ``(nx,)`` (trapezoid; ``nan``
    for a single sample)."""
    t, x = _grid(t, x)
    return _trapz(np.abs(x), t)


def ise(t: Any, x: Any) -> np.ndarray:
    """Integral of squared error per state, ``int x_i^2 dt`` ``(nx,)`` (trapezoid; ``nan``
    for a single sample)."""
    t, x = _grid(t, x)
    return _trapz(x**2, t)


def last_part(t: Any, *, fraction: float | None = None, seconds: float | None = None) -> np.ndarray:
    """Boolean mask ``(N+1,)`` of ``t >= t_end - L``; give exactly one of fraction / seconds."""
    t = np.asarray(t, dtype=float).reshape(-1)
    if (fraction is None) == (seconds is None):
        raise ValueError(
            f"give exactly one of fraction or seconds, got fraction={fraction}, seconds={seconds}"
        )
    if fraction is not None:
        if not 0 < fraction <= 1:
            raise ValueError(f"fraction must be in (0, 1], got {fraction}")
        length = fraction * (t[-1] - t[0])
    else:
        if not seconds > 0:
            raise ValueError(f"seconds must be > 0, got {seconds}")
        length = seconds
    return t >= t[-1] - length - 1e-12 * max(1.0, abs(t[-1]))


def peak_abs(
    t: Any, x: Any, *, fraction: float | None = None, seconds: float | None = None
) -> np.ndarray:
    """``max |x_i|`` over the last part of the run, ``(nx,)``."""
    t, x = _grid(t, x)
    return np.max(np.abs(x[last_part(t, fraction=fraction, seconds=seconds)]), axis=0)


def rms(
    t: Any, x: Any, *, fraction: float | None = None, seconds: float | None = None
) -> np.ndarray:
    """Time-weighted RMS ``sqrt((1/L) int x_i^2 dt)`` over the last part, ``(nx,)``.

    With a single sample in the part, that sample's ``|x_i|``.
    """
    t, x = _grid(t, x)
    m = last_part(t, fraction=fraction, seconds=seconds)
    tm, xm = t[m], x[m]
    span = tm[-1] - tm[0]
    if span <= 0:
        return np.abs(xm[-1])
    return np.sqrt(_trapz(xm**2, tm) / span)


def _norms(x: np.ndarray) -> np.ndarray:
    return np.linalg.norm(x, axis=1)


def time_to_enter_ball(t: Any, x: Any, r: float) -> float:
    """First time from which ``|x(t)| <= r`` holds to the end of the run, in s; nan if never.

    ``|x|`` is interpolated linearly between samples, so the time is the last outward-to-inward
    crossing of the radius. Returns ``t[0]`` when the run never leaves the ball, nan when it
    ends outside.
    """
    t, x = _grid(t, x)
    if not r > 0:
        raise ValueError(f"ball radius r must be > 0, got {r}")
    n = _norms(x)
    if n[-1] > r:
        return float("nan")
    outside = np.nonzero(n > r)[0]
    if len(outside) == 0:
        return float(t[0])
    i = int(outside[-1])  # n[i] > r >= n[i+1]
    s = (n[i] - r) / (n[i] - n[i + 1])
    return float(t[i] + s * (t[i + 1] - t[i]))


def fraction_inside_ball(t: Any, x: Any, r: float) -> float:
    """Fraction of ``[t[0], t_end]`` with ``|x(t)| <= r`` (``|x|`` linear between samples)."""
    t, x = _grid(t, x)
    if not r > 0:
        raise ValueError(f"ball radius r must be > 0, got {r}")
    n = _norms(x)
    if len(t) < 2 or t[-1] == t[0]:
        return float(n[-1] <= r)
    n0, n1, dt = n[:-1], n[1:], np.diff(t)
    inside = np.zeros_like(dt)
    both = (n0 <= r) & (n1 <= r)
    inside[both] = dt[both]
    cross = (n0 <= r) != (n1 <= r)
    s = (r - n0[cross]) / (n1[cross] - n0[cross])  # where |x| = r along the interval
    inside[cross] = np.where(n0[cross] <= r, s, 1.0 - s) * dt[cross]
    return float(np.sum(inside) / (t[-1] - t[0]))


def solve_time_stats(solve_time: Any) -> dict[str, float]:
    """``median``, ``p95``, ``max`` of the solve times in s, ignoring nan (all nan -> nan)."""
    st = np.asarray(solve_time, dtype=float).reshape(-1)
    st = st[np.isfinite(st)]
    if len(st) == 0:
        return {"median": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {
        "median": float(np.median(st)),
        "p95": float(np.percentile(st, 95)),
        "max": float(np.max(st)),
    }


def deadline_misses(deadline_missed: Any) -> int:
    """Number of periods whose measured solve overran its deadline."""
    return int(np.count_nonzero(np.asarray(deadline_missed, dtype=bool)))


def fallback_count(fallback: Any) -> int:
    """Number of periods that applied a fallback (non-empty reason string)."""
    return int(sum(1 for f in np.asarray(fallback).reshape(-1) if f not in ("", None)))


def channel_norm_stats(values: Any) -> dict[str, float]:
    """``mean``, ``p95``, ``max`` of the per-row Euclidean norms of a channel ``(n, ...)``.

    Non-finite rows are ignored; an empty channel gives nan.
    """
    v = np.asarray(values, dtype=float)
    if v.ndim == 0 or v.shape[0] == 0:
        return {"mean": float("nan"), "p95": float("nan"), "max": float("nan")}
    norms = np.linalg.norm(v.reshape(v.shape[0], -1), axis=1)
    norms = norms[np.isfinite(norms)]
    if len(norms) == 0:
        return {"mean": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {
        "mean": float(np.mean(norms)),
        "p95": float(np.percentile(norms, 95)),
        "max": float(np.max(norms)),
    }


def summarize(
    log: Any,
    Q: Any = None,
    R: Any = None,
    *,
    r: float | None = None,
    tail_fraction: float | None = 0.2,
    tail_seconds: float | None = None,
    channels: tuple[str, ...] | None = None,
) -> dict[str, float]:
    """All metrics of one :class:`~harness.runner.RunLog` as a flat ``name -> float`` dict.

    Args:
        log: The run.
        Q, R: Weights of the integrated cost ``(nx, nx)``, ``(nu, nu)``; without them the
            ``integrated_cost`` key is left out.
        r: Radius of the ball ``B_r`` (e.g. the chapter-3 ultimate bound); ball metrics are
            included only when given.
        tail_fraction, tail_seconds: The "last part" for peak / RMS (``tail_seconds`` wins
            when given).
        channels: Per-step extra channels to summarise by norm (default: all of the log's).

    Keys: ``final_state_error``, ``steady_state_error``, ``integrated_cost``, ``iae_total``,
    ``ise_total``, ``iae_<x>``, ``ise_<x>``, ``peak_<x>``, ``rms_<x>`` per state name,
    ``peak_norm_tail``, ``time_to_ball``, ``fraction_in_ball``, ``ball_radius`` (with ``r``),
    ``solve_time_median/p95/max``, ``deadline_misses``, ``fallback_count``, ``n_periods``,
    ``<channel>_norm_mean/p95/max``, ``<info>_mean/max`` per info column (e.g. correction
    norms), ``g_hat_error_rms(_tail)`` (:func:`disturbance_estimate_error`, observer modes),
    ``t_end``, ``failed`` (0/1), ``wall_time``, ``real_time_factor`` (simulated s per
    wall s).
    """
    tail = {"seconds": tail_seconds} if tail_seconds is not None else {"fraction": tail_fraction}
    if (Q is None) != (R is None):
        raise ValueError("summarize needs both Q and R for the integrated cost, or neither")
    t, x, u = log.t, log.x, log.u
    if np.asarray(t).size == 0:
        out = _empty_trajectory_metrics(log.state_names, Q is not None, r)
    else:
        out = _trajectory_metrics(t, x, u, Q, R, log.state_names, tail, r)
    for key, value in solve_time_stats(log.solve_time).items():
        out[f"solve_time_{key}"] = value
    out["deadline_misses"] = float(deadline_misses(log.deadline_missed))
    out["fallback_count"] = float(fallback_count(log.fallback))
    out["n_periods"] = float(log.n_periods)
    names = tuple(log.extra) if channels is None else channels
    for name in names:
        if name not in log.extra:
            raise ValueError(f"log has no extra channel {name!r}; it has {sorted(log.extra)}")
        for key, value in channel_norm_stats(log.extra[name]).items():
            out[f"{name}_norm_{key}"] = value
    for name, col in log.info.items():
        finite = np.asarray(col, dtype=float)
        finite = finite[np.isfinite(finite)]
        out[f"{name}_mean"] = float(np.mean(finite)) if len(finite) else float("nan")
        out[f"{name}_max"] = float(np.max(finite)) if len(finite) else float("nan")
    if "g" in log.extra and np.asarray(t).size:
        est = disturbance_estimate_error(t, log.t_k, log.info, log.extra["g"], log.state_names)
        out.update(est)
    out["t_end"] = float(t[-1]) if np.asarray(t).size else float("nan")
    out["failed"] = float(log.failure is not None)
    out["wall_time"] = float(log.wall_time)
    wall = float(log.wall_time)
    span = float(t[-1] - t[0]) if np.asarray(t).size else float("nan")
    out["real_time_factor"] = span / wall if math.isfinite(wall) and wall > 0 else float("nan")
    return out


def _trajectory_metrics(
    t: Any,
    x: Any,
    u: Any,
    Q: Any,
    R: Any,
    state_names: tuple[str, ...],
    tail: Mapping[str, float | None],
    r: float | None,
) -> dict[str, float]:
    """The state and input metrics of :func:`summarize` for a log with samples."""
    out: dict[str, float] = {"final_state_error": final_state_error(x)}
    out["steady_state_error"] = steady_state_error(t, x)
    if Q is not None:
        out["integrated_cost"] = integrated_cost(t, x, u, Q, R)
    iae_v, ise_v = iae(t, x), ise(t, x)
    out["iae_total"] = float(np.sum(iae_v))
    out["ise_total"] = float(np.sum(ise_v))
    peak_v, rms_v = peak_abs(t, x, **tail), rms(t, x, **tail)
    for i, name in enumerate(state_names):
        out[f"iae_{name}"] = float(iae_v[i])
        out[f"ise_{name}"] = float(ise_v[i])
        out[f"peak_{name}"] = float(peak_v[i])
        out[f"rms_{name}"] = float(rms_v[i])
    out["peak_norm_tail"] = float(np.max(_norms(np.asarray(x)[last_part(t, **tail)])))
    if r is not None:
        out["ball_radius"] = float(r)
        out["time_to_ball"] = time_to_enter_ball(t, x, r)
        out["fraction_in_ball"] = fraction_inside_ball(t, x, r)
    return out


def _empty_trajectory_metrics(
    state_names: tuple[str, ...], with_cost: bool, r: float | None
) -> dict[str, float]:
    """The keys of :func:`_trajectory_metrics`, all ``nan``, for a log without samples."""
    keys = ["final_state_error", "steady_state_error"]
    keys += ["integrated_cost"] if with_cost else []
    keys += ["iae_total", "ise_total"]
    for name in state_names:
        keys += [f"iae_{name}", f"ise_{name}", f"peak_{name}", f"rms_{name}"]
    keys.append("peak_norm_tail")
    out = dict.fromkeys(keys, float("nan"))
    if r is not None:
        out.update(ball_radius=float(r), time_to_ball=float("nan"), fraction_in_ball=float("nan"))
    return out


def seconds_label(seconds: float) -> str:
    """``10.0 -> "10s"``, ``2.5 -> "2.5s"``: the suffix of tail-window metric names."""
    if not (math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"window length must be a finite number of seconds > 0, got {seconds}")
    return f"{float(seconds):g}s"


def tail_metrics(
    t: Any, x: Any, state_names: tuple[str, ...], seconds: float = 10.0
) -> dict[str, float]:
    """RMS state norm and per-state peaks over the last ``seconds`` of a run.

    Args:
        t: ``(N+1,)`` s. x: ``(N+1, nx)``. state_names: ``nx`` names (e.g. ``x1..x4``).
        seconds: Tail length L in s (the whole run when it is shorter).

    Keys (``10s`` stands for the label of ``seconds``): ``rms_state_last_10s`` =
    ``sqrt((1/L) int |x|^2 dt)`` (trapezoid), ``peak_norm_last_10s`` = ``max |x|``,
    ``peak_abs_<x>_last_10s`` = ``max |x_i|`` per state, all over ``t >= t_end - L``.
    """
    t, x = _grid(t, x)
    if len(state_names) != x.shape[1]:
        raise ValueError(f"{len(state_names)} state names for nx = {x.shape[1]}")
    tag = seconds_label(seconds)
    mask = last_part(t, seconds=seconds)
    norm = _norms(x)[:, None]
    out = {f"rms_state_last_{tag}": float(rms(t, norm, seconds=seconds)[0])}
    out[f"peak_norm_last_{tag}"] = float(np.max(norm[mask]))
    peaks = np.max(np.abs(x[mask]), axis=0)
    for name, value in zip(state_names, peaks, strict=True):
        out[f"peak_abs_{name}_last_{tag}"] = float(value)
    return out


def window_edges(t: Any, window: float) -> np.ndarray:
    """Edges ``(n+1,)`` in s of the consecutive windows of length ``window`` from ``t[0]``;
    a last partial window shorter than half a window is merged into the one before."""
    t = np.asarray(t, dtype=float).reshape(-1)
    if not (math.isfinite(window) and window > 0):
        raise ValueError(f"window must be a finite length in s > 0, got {window}")
    span = t[-1] - t[0]
    n = max(1, int(math.floor(span / window + 0.5)))
    edges = t[0] + window * np.arange(n + 1)
    edges[-1] = t[-1]
    return edges


def window_amplitudes(t: Any, x: Any, window: float) -> tuple[np.ndarray, np.ndarray]:
    """Oscillation amplitude per window: half the peak-to-peak ``(max - min) / 2`` of every state.

    Args:
        t: ``(N+1,)`` s. x: ``(N+1, nx)``. window: Window length in s.

    Returns:
        ``edges (n+1,)`` in s (see :func:`window_edges`) and ``amplitude (n, nx)`` in state
        units; window ``k`` is ``edges[k] <= t <= edges[k+1]``.
    """
    t, x = _grid(t, x)
    edges = window_edges(t, window)
    amp = np.empty((len(edges) - 1, x.shape[1]))
    for k in range(len(edges) - 1):
        m = (t >= edges[k] - 1e-12) & (t <= edges[k + 1] + 1e-12)
        amp[k] = 0.5 * (np.max(x[m], axis=0) - np.min(x[m], axis=0))
    return edges, amp


def window_costs(t: Any, x: Any, u: Any, Q: Any, R: Any, window: float) -> np.ndarray:
    """``int (x'Qx + u'Ru) dt`` over each window of :func:`window_edges` ``(n,)``; the windows
    split the grid at the nearest sample, so the entries add up to :func:`integrated_cost`
    (``nan`` in the one window of a single-sample log)."""
    t, x = _grid(t, x)
    u = _inputs(u, len(t) - 1, np.asarray(R).shape[0] if np.ndim(R) == 2 else 0)
    edges = window_edges(t, window)
    if len(t) < 2:  # no time elapsed: one window without a cost
        return np.full(len(edges) - 1, np.nan)
    idx = np.unique(np.clip(np.searchsorted(t, edges - 1e-9), 0, len(t) - 1))
    idx[-1] = len(t) - 1
    return np.array(
        [
            integrated_cost(t[a : b + 1], x[a : b + 1], u[a:b], Q, R)
            for a, b in zip(idx[:-1], idx[1:], strict=True)
        ]
    )


def as_json_ready(metrics: Mapping[str, float]) -> dict[str, float | None]:
    """Metrics with non-finite values replaced by None (strict JSON has no NaN / Infinity)."""
    return {k: (float(v) if math.isfinite(float(v)) else None) for k, v in metrics.items()}


def tracking_metrics(
    t: Any,
    x: Any,
    u: Any,
    reference: Any,
    Q: Any,  # noqa: N803 - matrix name from the thesis
    R: Any,  # noqa: N803
    wheel_torque: Any = None,
    torque_limit: float | None = None,
) -> dict[str, float]:
    """Metrics of a dynamic-unicycle run against its reference (``rhc.ocp.Reference``, or
    None for the origin): ``x (N+1, 5)`` ``[x, y, th, v, w]`` on ``t (N+1,)``, ``u (N, 2)``.

    Returns:
        ``tracking_rms`` (m, RMS over time of ``|p - p_r|``), ``lateral_max`` (m, largest
        ``|-sin th_r (x - x_r) + cos th_r (y - y_r)|``), ``final_position_error`` (m) and
        ``final_heading_error`` (rad, wrapped to ``[-pi, pi]``) at the last sample,
        ``tracking_cost`` (``int (x - x_r)'Q(x - x_r) + (u - u_r)'R(u - u_r) dt``) and, with
        ``wheel_torque (N, 2)`` and ``torque_limit`` (N m), ``torque_saturation_time`` (s with
        a wheel within 0.1 % of the limit).
    """
    t, x = _grid(t, x)
    n = len(t)
    u = _inputs(u, n - 1, 2)
    if n < 2:  # no time elapsed: no integrals (a 0 would read as a perfect run)
        saturation = wheel_torque is not None and torque_limit is not None
        keys = [*TRACKING_KEYS[:5]] + (["torque_saturation_time"] if saturation else [])
        return dict.fromkeys(keys, float("nan"))
    if reference is None:
        xr, ur = np.zeros_like(x), np.zeros((n, u.shape[1]))
    else:
        pairs = [reference.at(ti) for ti in t]
        xr = np.array([p[0] for p in pairs])
        ur = np.array([p[1] for p in pairs])
    e = x - xr
    pos = np.hypot(e[:, 0], e[:, 1])
    lat = -np.sin(xr[:, 2]) * e[:, 0] + np.cos(xr[:, 2]) * e[:, 1]
    q, r = np.asarray(Q, dtype=float), np.asarray(R, dtype=float)
    eu = u - ur[:-1]
    stage = np.einsum("ij,jk,ik->i", e, q, e)
    stage_u = np.einsum("ij,jk,ik->i", eu, r, eu)
    dt = np.diff(t)
    out = {
        "tracking_rms": float(np.sqrt(_trapz(pos**2, t) / (t[-1] - t[0]))),
        "lateral_max": float(np.max(np.abs(lat))),
        "final_position_error": float(pos[-1]),
        "final_heading_error": float(abs((e[-1, 2] + np.pi) % (2 * np.pi) - np.pi)),
        "tracking_cost": float(_trapz(stage, t) + np.sum(stage_u * dt)),
    }
    if wheel_torque is not None and torque_limit is not None:
        tq = np.abs(np.asarray(wheel_torque, dtype=float)).reshape(-1, 2)
        sat = np.max(tq, axis=1) >= (1 - 1e-3) * float(torque_limit)
        out["torque_saturation_time"] = float(np.sum(dt[: len(sat)][sat]))
    return out


TRACKING_KEYS = (
    "tracking_rms",
    "lateral_max",
    "final_position_error",
    "final_heading_error",
    "tracking_cost",
    "torque_saturation_time",
    "solve_time_median",
    "solve_time_p95",
    "solve_time_max",
    "online_time_median",
    "deadline_misses",
    "t_end",
    "failed",
)
"""The keys of :func:`tracking_summary`, in the order the tracking tables show them."""


def tracking_summary(
    log: Any,
    reference: Any,
    Q: Any,  # noqa: N803 - matrix name from the thesis
    R: Any,  # noqa: N803
    torque_limit: float | None = None,
) -> dict[str, float]:
    """The tracking metrics of one dynamic-unicycle :class:`~harness.runner.RunLog`.

    :func:`tracking_metrics` against ``reference`` (``rhc.ocp.Reference``; None: the origin
    pose) with the log's ``wheel_torque`` channel and ``torque_limit`` (N m), and the timing:
    ``solve_time_median/p95/max`` (s, :func:`solve_time_stats` of the solve started each
    period), ``online_time_median`` (s, median of the ``correction_time`` info column: the
    on-line part of ``corrected`` and ``advanced_step``; nan for the other modes),
    ``deadline_misses``, ``t_end`` (s reached) and ``failed`` (0/1). Every key of
    :data:`TRACKING_KEYS` is present (nan where it does not apply;
    ``torque_saturation_time`` nan without a torque channel or limit).
    """
    out = dict.fromkeys(TRACKING_KEYS, float("nan"))
    if np.asarray(log.t).size:
        torque = log.extra.get("wheel_torque")
        out.update(tracking_metrics(log.t, log.x, log.u, reference, Q, R, torque, torque_limit))
    for key, value in solve_time_stats(log.solve_time).items():
        out[f"solve_time_{key}"] = value
    online = np.asarray(log.info.get("correction_time", []), dtype=float)
    online = online[np.isfinite(online)]
    out["online_time_median"] = float(np.median(online)) if online.size else float("nan")
    out["deadline_misses"] = float(deadline_misses(log.deadline_missed))
    out["t_end"] = float(np.asarray(log.t)[-1]) if np.asarray(log.t).size else float("nan")
    out["failed"] = float(log.failure is not None)
    return out
