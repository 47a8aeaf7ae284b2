"""The chapter-3 certificate as a report: numbers, a verdict in words, and two figures.

:func:`certificate_report` takes a closed-loop trajectory and the scenario's numbers and
tells whether the ball ``B_r`` says anything: ``r`` must lie inside the region on which the
Lipschitz constant ``K_J`` was estimated, otherwise the certificate is vacuous there.
Each entry may carry the name of the method that gave its ``K_J`` (e.g. ``lq_exact``, the
closed form ``2 |Pi|_2 rho`` of the unconstrained LQ value function, or ``sampled``, the
largest sampled costate norm of the constrained problem), so several estimates of the same
region sit side by side. :meth:`CertificateReport.save` writes ``certificate.txt``,
``certificate.json`` and the PNGs.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from rhc import robustness as rb


@dataclass(frozen=True)
class CertificateEntry:
    """The certificate for one ``K_J`` region.

    Attributes:
        region_radius: Radius ``rho`` of the ball ``K_J`` was estimated on (state units).
        K_J: Lipschitz constant of ``J*_T`` on it.
        certificate: The :class:`rhc.robustness.Certificate`.
        vacuous: ``r > rho``: ``B_r`` is not inside the region, nothing is certified.
        enter_time: First time in s after which ``|x(t)| <= r`` for the rest of the run
            (``nan`` if the state does not stay inside).
        fraction_inside: Share of samples with ``|x| <= r``.
        method: How ``K_J`` was obtained (free text, e.g. ``"lq_exact"``, ``"sampled"``).
        first_entry_time: First sample time in s with ``|x| <= r`` (``nan`` if never).
    """

    region_radius: float
    K_J: float
    certificate: rb.Certificate
    vacuous: bool
    enter_time: float
    fraction_inside: float
    method: str = ""
    first_entry_time: float = float("nan")

    @property
    def stays(self) -> bool:
        """True when the state is inside ``B_r`` from :attr:`enter_time` to the end."""
        return math.isfinite(self.enter_time)

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-ready numbers of the entry (non-finite values as None)."""
        c = self.certificate

        def num(v: float) -> float | None:
            return float(v) if math.isfinite(v) else None

        return {
            "region_radius": num(self.region_radius),
            "method": self.method,
            "K_J": num(self.K_J),
            "lambda_min_H": num(c.lambda_min_H),
            "ellipsoid_radius": num(c.ellipsoid_radius),
            "R_c": num(c.R_c),
            "r": num(c.r),
            "r_with_offset": num(c.r_with_offset),
            "vacuous": bool(self.vacuous),
            "first_entry_time": num(self.first_entry_time),
            "enter_time": num(self.enter_time),
            "stays_inside": self.stays,
            "fraction_inside": num(self.fraction_inside),
        }


@dataclass(frozen=True)
class CertificateReport:
    """Entries per region, the text, the figures (``"norm_vs_r"``, ``"r_vs_region"``).

    ``summary`` holds the numbers common to every entry (``d``, ``b``, the LMI).
    """

    entries: tuple[CertificateEntry, ...]
    text: str
    figures: dict[str, Figure]
    summary: dict[str, Any] | None = None

    def to_json(self) -> str:
        """``{"summary": {...}, "entries": [...]}`` as indented JSON text (strict: no NaN)."""
        data = {"summary": self.summary or {}, "entries": [e.as_dict() for e in self.entries]}
        return json.dumps(data, indent=2, allow_nan=False) + "\n"

    def save(self, out_dir: str | Path) -> list[Path]:
        """Write ``certificate.txt``, ``certificate.json`` and one PNG per figure into
        ``out_dir``; returns the paths."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = [out / "certificate.txt", out / "certificate.json"]
        paths[0].write_text(self.text)
        paths[1].write_text(self.to_json())
        for name, fig in self.figures.items():
            p = out / f"certificate_{name}.png"
            fig.savefig(p, dpi=120)
            paths.append(p)
        return paths


def _first_entry(t: np.ndarray, norms: np.ndarray, r: float) -> float:
    inside = np.flatnonzero(norms <= r)
    return float(t[inside[0]]) if inside.size else float("nan")


def _enter_time(t: np.ndarray, norms: np.ndarray, r: float) -> float:
    outside = np.flatnonzero(norms > r)
    if outside.size == 0:
        return float(t[0])
    if outside[-1] == norms.size - 1:
        return float("nan")
    return float(t[outside[-1] + 1])


def certificate_report(
    t: np.ndarray,
    x: np.ndarray,
    *,
    Q: np.ndarray,
    A: np.ndarray,
    B: np.ndarray,
    d: float,
    b: float,
    u_lb: np.ndarray,
    u_ub: np.ndarray,
    region_radii: Sequence[float],
    lipschitz: Sequence[float],
    title: str = "",
    methods: Sequence[str] | None = None,
) -> CertificateReport:
    """Certificate of Theorem 1 for each ``K_J`` region, checked against a trajectory.

    Args:
        t: Times ``(N,)`` in s. x: States ``(N, nx)``.
        Q, A, B: Weight ``(nx, nx)`` and nominal model ``(nx, nx)``, ``(nx, nu)``.
        d: Execution horizon in s. b: Perturbation bound.
        u_lb, u_ub: Input box ``(nu,)``.
        region_radii: Radii ``rho`` of the regions ``K_J`` was estimated on.
        lipschitz: ``K_J`` for each region (e.g. :func:`rhc.robustness.lipschitz_lq`).
        title: Figure title prefix (scenario name).
        methods: How each ``K_J`` was obtained (one label per entry; default none).
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[0] != t.size:
        raise ValueError(f"x must have shape ({t.size}, nx), got {x.shape}")
    if len(region_radii) != len(lipschitz) or not region_radii:
        raise ValueError(
            f"need one K_J per region radius, got {len(lipschitz)} K_J for "
            f"{len(region_radii)} radii"
        )
    labels = [""] * len(region_radii) if methods is None else [str(m) for m in methods]
    if len(labels) != len(region_radii):
        raise ValueError(
            f"need one method label per region radius, got {len(labels)} for "
            f"{len(region_radii)} radii"
        )
    norms = np.linalg.norm(x, axis=1)
    entries = []
    for rho, kj, method in zip(region_radii, lipschitz, labels, strict=True):
        cert = rb.certificate(Q, A, B, d, kj, b, (u_lb, u_ub))
        entries.append(
            CertificateEntry(
                region_radius=float(rho),
                K_J=float(kj),
                certificate=cert,
                vacuous=cert.vacuous_for(rho),
                enter_time=_enter_time(t, norms, cert.r),
                fraction_inside=float(np.mean(norms <= cert.r)),
                method=method,
                first_entry_time=_first_entry(t, norms, cert.r),
            )
        )
    lines = [f"Robustness certificate (thesis Theorem 1){': ' + title if title else ''}"]
    c0 = entries[0].certificate
    d_max = rb.max_execution_horizon(Q, A)
    lines.append(
        f"d = {d} s, b = {b}, LMI min eigenvalue = {c0.lmi_min_eig:.4g} "
        f"({'holds' if c0.lmi_ok else 'FAILS'}; largest d = {d_max:.4g} s), "
        f"R_c = {c0.R_c:.4g}, d^3 = {c0.d_cubed:.3g}"
    )
    for e in entries:
        c = e.certificate
        verdict = (
            f"r = {c.r:.4g} exceeds the K_J region radius {e.region_radius:.4g}: "
            "the certificate is vacuous here"
            if e.vacuous
            else f"r = {c.r:.4g} lies inside the K_J region radius {e.region_radius:.4g}"
        )
        if e.stays:
            stay = f"|x| stays inside B_r from t = {e.enter_time:.3g} s"
        elif math.isfinite(e.first_entry_time):
            stay = (
                f"|x| first enters B_r at t = {e.first_entry_time:.3g} s but does not stay "
                "inside to the end of the run"
            )
        else:
            stay = "|x| never enters B_r"
        how = f" [{e.method}]" if e.method else ""
        lines.append(
            f"  region rho = {e.region_radius:.4g}{how}: K_J = {e.K_J:.4g}, lambda_min(H) = "
            f"{c.lambda_min_H:.4g}, r = {c.r:.4g} (with x_c'Qt x_c kept: "
            f"{c.r_with_offset:.4g}); {verdict}; {stay} "
            f"({100 * e.fraction_inside:.0f}% of samples inside)"
        )
    text = "\n".join(lines) + "\n"

    summary = {
        "d": float(d),
        "b": float(b),
        "lmi_min_eig": float(c0.lmi_min_eig),
        "lmi_ok": bool(c0.lmi_ok),
        "largest_d": float(d_max) if math.isfinite(d_max) else None,
        "R_c": float(c0.R_c) if math.isfinite(c0.R_c) else None,
        "d_cubed": float(c0.d_cubed),
        "x0_norm": float(norms[0]),
    }
    figures = {"norm_vs_r": _norm_figure(t, norms, entries, title)}
    figures["r_vs_region"] = _region_figure(entries, float(norms[0]), title)
    return CertificateReport(tuple(entries), text, figures, summary)


_METHOD_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown")


def _method_colors(entries: Sequence[CertificateEntry]) -> dict[str, str]:
    names = list(dict.fromkeys(e.method for e in entries))
    return {m: _METHOD_COLORS[i % len(_METHOD_COLORS)] for i, m in enumerate(names)}


def _norm_figure(
    t: np.ndarray, norms: np.ndarray, entries: Sequence[CertificateEntry], title: str
) -> Figure:
    """``|x(t)|`` (log scale) against every ``r``; dashed where the entry certifies, dotted
    where it is vacuous; a marker at the time the state enters ``B_r`` for good."""
    colors = _method_colors(entries)
    fig = Figure(figsize=(8, 4.6), layout="constrained")
    ax = fig.add_subplot()
    ax.plot(t, norms, color="k", label="|x(t)|")
    for e in entries:
        r = e.certificate.r
        if not math.isfinite(r):
            continue
        how = f"{e.method}, " if e.method else ""
        ax.axhline(
            r,
            ls=":" if e.vacuous else "--",
            color=colors[e.method],
            lw=1.1,
            label=f"r = {r:.3g} ({how}rho = {e.region_radius:.3g}"
            f"{', vacuous' if e.vacuous else ''})",
        )
        if e.stays and e.enter_time > t[0]:
            ax.plot(e.enter_time, r, "v", color=colors[e.method], ms=6)
    ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("|x| (state norm)")
    ax.set_title(f"{title} trajectory norm against B_r".strip())
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    return fig


def _region_figure(entries: Sequence[CertificateEntry], x0_norm: float, title: str) -> Figure:
    """``r`` against the region radius ``rho`` per method, with the diagonal ``r = rho``
    above which the certificate is vacuous (log-log)."""
    colors = _method_colors(entries)
    fig = Figure(figsize=(6.4, 5.2), layout="constrained")
    ax = fig.add_subplot()
    finite = [e for e in entries if math.isfinite(e.certificate.r)]
    vals = [e.region_radius for e in entries] + [e.certificate.r for e in finite] + [x0_norm]
    lo, hi = 0.5 * min(vals), 2.0 * max(vals)
    ax.plot([lo, hi], [lo, hi], color="grey", label="r = rho")
    ax.fill_between([lo, hi], [lo, hi], [hi, hi], color="red", alpha=0.08)
    ax.text(lo * 1.3, hi / 1.6, "vacuous: r > rho", color="red", fontsize=9)
    for method, color in colors.items():
        sel = sorted((e for e in finite if e.method == method), key=lambda e: e.region_radius)
        if not sel:
            continue
        rhos = [e.region_radius for e in sel]
        rs = [e.certificate.r for e in sel]
        ax.plot(rhos, rs, "o-", color=color, label=f"r ({method})" if method else "r")
        for rho, r in zip(rhos, rs, strict=True):
            ax.annotate(f"{r:.3g}", (rho, r), textcoords="offset points", xytext=(5, -10),
                        fontsize=8, color=color)  # fmt: skip
    ax.axhline(x0_norm, color="k", ls=":", label=f"|x(0)| = {x0_norm:.3g}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    ax.set_xlabel("K_J region radius rho (state norm)")
    ax.set_ylabel("certificate radius r (state norm)")
    ax.set_title(f"{title} r against the K_J region".strip())
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return fig
