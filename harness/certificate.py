"""The chapter-3 certificate as a report: numbers, a verdict in words, and two figures.

:func:`certificate_report` takes a closed-loop trajectory and the scenario's numbers and
tells whether the ball ``B_r`` says anything: ``r`` must lie inside the region on which the
Lipschitz constant ``K_J`` was estimated, otherwise the certificate is vacuous there.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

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
    """

    region_radius: float
    K_J: float
    certificate: rb.Certificate
    vacuous: bool
    enter_time: float
    fraction_inside: float


@dataclass(frozen=True)
class CertificateReport:
    """Entries per region, the text, the figures (``"norm_vs_r"``, ``"r_vs_region"``)."""

    entries: tuple[CertificateEntry, ...]
    text: str
    figures: dict[str, Figure]

    def save(self, out_dir: str | Path) -> list[Path]:
        """Write ``certificate.txt`` and one PNG per figure into ``out_dir``; returns paths."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = [out / "certificate.txt"]
        paths[0].write_text(self.text)
        for name, fig in self.figures.items():
            p = out / f"certificate_{name}.png"
            fig.savefig(p, dpi=120)
            paths.append(p)
        return paths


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
    norms = np.linalg.norm(x, axis=1)
    entries = []
    for rho, kj in zip(region_radii, lipschitz, strict=True):
        cert = rb.certificate(Q, A, B, d, kj, b, (u_lb, u_ub))
        entries.append(
            CertificateEntry(
                region_radius=float(rho),
                K_J=float(kj),
                certificate=cert,
                vacuous=cert.vacuous_for(rho),
                enter_time=_enter_time(t, norms, cert.r),
                fraction_inside=float(np.mean(norms <= cert.r)),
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
        stay = (
            f"|x| stays inside B_r from t = {e.enter_time:.3g} s"
            if np.isfinite(e.enter_time)
            else "|x| does not stay inside B_r by the end of the run"
        )
        lines.append(
            f"  region rho = {e.region_radius:.4g}: K_J = {e.K_J:.4g}, lambda_min(H) = "
            f"{c.lambda_min_H:.4g}, r = {c.r:.4g} (with x_c'Qt x_c kept: "
            f"{c.r_with_offset:.4g}); {verdict}; {stay} "
            f"({100 * e.fraction_inside:.0f}% of samples inside)"
        )
    text = "\n".join(lines) + "\n"

    fig1 = Figure(figsize=(7, 4))
    ax = fig1.add_subplot()
    ax.plot(t, norms, color="k", label="|x(t)|")
    for e in entries:
        style = ":" if e.vacuous else "--"
        ax.axhline(
            e.certificate.r,
            ls=style,
            label=f"r = {e.certificate.r:.3g} (rho = {e.region_radius:.3g}"
            f"{', vacuous' if e.vacuous else ''})",
        )
    ax.set_xlabel("t [s]")
    ax.set_ylabel("|x|")
    ax.set_title(f"{title} trajectory norm against B_r".strip())
    ax.legend(fontsize=8)
    fig1.tight_layout()

    fig2 = Figure(figsize=(6, 5))
    ax = fig2.add_subplot()
    rhos = np.array([e.region_radius for e in entries])
    rs = np.array([e.certificate.r for e in entries])
    top = 1.1 * max(rhos.max(), rs[np.isfinite(rs)].max() if np.any(np.isfinite(rs)) else 1)
    ax.plot([0, top], [0, top], color="grey", label="r = rho")
    ax.fill_between([0, top], [0, top], [top, top], color="red", alpha=0.08)
    ax.text(0.05 * top, 0.9 * top, "vacuous: r > rho", color="red", fontsize=9)
    ax.plot(rhos, rs, "o-", label="certificate r")
    for rho, r in zip(rhos, rs, strict=True):
        ax.annotate(f"{r:.3g}", (rho, r), textcoords="offset points", xytext=(5, -10))
    ax.axhline(norms[0], color="k", ls=":", label=f"|x(0)| = {norms[0]:.3g}")
    ax.set_xlim(0, top)
    ax.set_ylim(0, top)
    ax.set_xlabel("K_J region radius rho")
    ax.set_ylabel("r")
    ax.set_title(f"{title} r against the K_J region".strip())
    ax.legend(fontsize=8, loc="lower right")
    fig2.tight_layout()
    return CertificateReport(tuple(entries), text, {"norm_vs_r": fig1, "r_vs_region": fig2})
