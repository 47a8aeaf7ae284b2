"""The thesis reproductions (sections 3.4 and 4.5) end to end: the claims, checked numerically.

Each scenario is run once per module (fixtures) on its default seed; the assertions compare
modes with each other and the chapter-3 certificate with an independent closed-form
computation (the Riccati differential equation integrated by scipy, hand-derived LMI and
ellipsoid centres).
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from harness import cli
from harness import metrics as mt
from harness.experiment import (
    build_setup,
    certificate_report_for,
    compare_scenario,
    lipschitz_estimates,
    run_mode,
)
from harness.scenario import load_scenario

CH3 = "thesis_ch3_bounded_perturbation_v1"
CH4 = "thesis_ch4_delay_v1"
CH4_SAT = "thesis_ch4_delay_bounded_v1"
CH4_AS = "thesis_ch4_delay_bounded_active_set_v1"


@pytest.fixture(scope="module")
def ch4_logs():
    return compare_scenario(load_scenario(CH4), ("ideal", "unmodified", "corrected"))


@pytest.fixture(scope="module")
def bounded_logs():
    sat = compare_scenario(load_scenario(CH4_SAT), ("unmodified", "corrected"))
    act = compare_scenario(load_scenario(CH4_AS), ("corrected",))
    return {"unmodified": sat["unmodified"], "saturate": sat["corrected"],
            "active_set": act["corrected"]}  # fmt: skip


@pytest.fixture(scope="module")
def ch3():
    setup = build_setup(load_scenario(CH3))
    log = run_mode(setup, "ideal", 0)
    estimates = lipschitz_estimates(setup, 0)
    return setup, log, estimates, certificate_report_for(setup, log, estimates)


# ----------------------------------------------------------------------------- chapter 4


def test_corrected_recovers_ideal_and_beats_unmodified(ch4_logs):
    fse = {m: mt.final_state_error(log.x) for m, log in ch4_logs.items()}
    tail = {m: mt.tail_metrics(log.t, log.x, log.state_names, 10.0) for m, log in ch4_logs.items()}
    # Both end on the same small residual motion forced by the sinusoid (measured difference
    # 6e-6 on |x(20)| = 0.209); 1e-3 is far above integration noise and far below the
    # unmodified-ideal gap of 0.069.
    assert fse["corrected"] == pytest.approx(fse["ideal"], abs=1e-3)
    assert fse["unmodified"] > fse["ideal"] + 0.05
    rms = {m: t["rms_state_last_10s"] for m, t in tail.items()}
    # RMS state over the last 10 s: corrected within 1 % of ideal (measured 0.03 %);
    # unmodified at least 30 % above it (measured 48 %).
    assert rms["corrected"] == pytest.approx(rms["ideal"], rel=1e-2)
    assert rms["unmodified"] > 1.3 * rms["ideal"]
    peak = {m: t["peak_abs_x4_last_10s"] for m, t in tail.items()}
    assert peak["unmodified"] > 10 * peak["corrected"]  # measured 0.376 against 0.026


def test_unmodified_x4_oscillation_grows_corrected_decays(ch4_logs):
    amp = {}
    for mode, log in ch4_logs.items():
        edges, a = mt.window_amplitudes(log.t, log.x, 5.0)
        assert edges.tolist() == [0.0, 5.0, 10.0, 15.0, 20.0]
        amp[mode] = a[1:, 3]  # x4 after the transient: windows 5-10, 10-15, 15-20 s
    # Thesis claim (a): growing amplitude in x4 (measured 0.185, 0.274, 0.366 m/s)
    assert np.all(np.diff(amp["unmodified"]) > 0)
    assert amp["unmodified"][-1] > 1.5 * amp["unmodified"][0]
    # ... while corrected decays like ideal (measured 0.062, 0.0097, 0.0057 m/s)
    assert np.all(np.diff(amp["corrected"]) < 0)
    assert amp["corrected"][-1] == pytest.approx(amp["ideal"][-1], rel=0.05)


def test_window_costs_add_up_to_the_integrated_cost(ch4_logs):
    log = ch4_logs["unmodified"]
    q, r = np.eye(4), np.eye(2)
    parts = mt.window_costs(log.t, log.x, log.u, q, r, 5.0)
    # the windows split the grid at samples, so the sum is the same quadrature (round-off)
    assert parts.sum() == pytest.approx(mt.integrated_cost(log.t, log.x, log.u, q, r), rel=1e-12)


def test_saturate_costs_more_than_unmodified_while_the_bounds_are_active(bounded_logs):
    q, r = np.eye(4), np.eye(2)
    total = {m: mt.integrated_cost(log.t, log.x, log.u, q, r) for m, log in bounded_logs.items()}
    first = {m: mt.window_costs(log.t, log.x, log.u, q, r, 5.0) for m, log in bounded_logs.items()}
    # the stored numbers the explanation in docs/results.md is about (golden band 1 %)
    assert total["saturate"] == pytest.approx(548.0, rel=1e-2)
    assert total["unmodified"] == pytest.approx(488.1, rel=1e-2)
    assert total["saturate"] > total["unmodified"] > total["active_set"]
    # In 0-5 s every input of every nominal plan is on a bound: the active-set correction is
    # zero there, so active_set equals unmodified to round-off, while the unconstrained du
    # of saturate pulls inputs off their bounds and costs 35 more in that window alone.
    np.testing.assert_allclose(
        bounded_logs["active_set"].u[:500], bounded_logs["unmodified"].u[:500], atol=1e-9
    )
    assert first["saturate"][0] > first["unmodified"][0] + 20.0
    # Once the bounds are inactive (after 10 s) both corrections beat unmodified.
    for m in ("saturate", "active_set"):
        assert first[m][2:].sum() < 0.6 * first["unmodified"][2:].sum()


# ----------------------------------------------------------------------------- chapter 3


def _riccati_pi0(a, b, q, r, p, horizon):
    """Pi(0) of -Pi' = A'Pi + Pi A - Pi B R^-1 B' Pi + Q, Pi(T) = P, integrated backwards."""
    n = a.shape[0]
    brb = b @ np.linalg.solve(r, b.T)

    def rhs(_t, y):
        pi = y.reshape(n, n)
        return -(a.T @ pi + pi @ a - pi @ brb @ pi + q).reshape(-1)

    sol = solve_ivp(rhs, (horizon, 0.0), p.reshape(-1), rtol=1e-11, atol=1e-12, method="DOP853")
    return sol.y[:, -1].reshape(n, n)


def test_lq_certificate_matches_an_independent_closed_form(ch3):
    setup, log, _, report = ch3
    d, bnd = 0.1, 2.0
    a = np.zeros((4, 4))
    a[0, 1] = a[2, 3] = 1.0
    bm = np.zeros((4, 2))
    bm[1, 0] = bm[3, 1] = 1.0
    pi = _riccati_pi0(a, bm, np.eye(4), np.eye(2), np.asarray(setup.ocp.P), 5.0)
    # Q = I: LMI matrix I + (d/2)(A + A') has eigenvalues 1 +- d/2, so lambda_min = 0.95
    lam_m = 1.0 - d / 2.0
    qt = d * np.eye(4) + 0.5 * d**2 * (a + a.T)
    verts = np.array([[s1, s2] for s1 in (-1, 1) for s2 in (-1, 1)], dtype=float)
    r_c = max(np.linalg.norm(0.5 * d**2 * np.linalg.solve(qt, bm @ v)) for v in verts)
    norms = np.linalg.norm(log.x, axis=1)
    entries = [e for e in report.entries if e.method == "lq_exact"]
    assert [e.region_radius for e in entries] == [1.0, 8.0, 10.0, 50.0]
    for e in entries:
        k_j = 2.0 * np.linalg.eigvalsh(pi).max() * e.region_radius
        r = r_c + np.sqrt(2.0 * k_j * bnd / lam_m)
        # rel 1e-8: the Riccati ODE is integrated at rtol 1e-11, the project uses expm
        assert e.K_J == pytest.approx(k_j, rel=1e-8)
        assert e.certificate.lmi_min_eig == pytest.approx(lam_m, abs=1e-12)
        assert e.certificate.r == pytest.approx(r, rel=1e-8)
        assert e.vacuous == (r > e.region_radius)
        outside = np.flatnonzero(norms > r)
        want = log.t[0] if outside.size == 0 else log.t[outside[-1] + 1]
        assert e.stays and e.enter_time == pytest.approx(want, abs=1e-12)
    # the one non-vacuous region of the closed form: rho = 50, r = 33.99
    assert [e.region_radius for e in entries if not e.vacuous] == [50.0]


def test_sampled_K_J_is_a_true_gradient_norm_and_exceeds_the_lq_one(ch3):
    setup, _, estimates, report = ch3
    sampled = [e for e in estimates if e.method == "costate"]
    lq = {e.radius: e.K_J for e in estimates if e.method == "lq_exact"}
    assert len(sampled) == 4
    for est in sampled:
        # central differences of the constrained optimal cost at the maximising point:
        # the costate lambda(0) is dJ*/dx0 (QP solved to ~1e-9; step 1e-4 -> rel 1e-3)
        x, h = est.argmax, 1e-4
        grad = [
            (setup.solver.solve(x + h * e).cost - setup.solver.solve(x - h * e).cost) / (2 * h)
            for e in np.eye(4)
        ]
        assert np.linalg.norm(grad) == pytest.approx(est.K_J, rel=1e-3)
        # the box makes J* steeper than the unconstrained x'Pi x (measured ratio 1.3 .. 74)
        assert est.K_J > lq[est.radius]
    assert all(e.vacuous for e in report.entries if e.method == "sampled")


def test_compare_writes_certificate_and_tables(tmp_path, capsys):
    out = tmp_path / "ch3"
    assert cli.main(["compare", CH3, "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert printed.count("region rho = ") == 8  # four regions, two K_J estimates each
    data = json.loads((out / "certificate.json").read_text())
    entries = {(e["region_radius"], e["method"]): e for e in data["entries"]}
    assert set(entries) == {(rho, m) for rho in (1.0, 8.0, 10.0, 50.0)
                            for m in ("lq_exact", "sampled")}  # fmt: skip
    assert entries[(1.0, "lq_exact")]["stays_inside"] is True
    assert entries[(1.0, "lq_exact")]["enter_time"] == pytest.approx(2.18, abs=0.01)
    assert data["summary"]["lmi_min_eig"] == pytest.approx(0.95, abs=1e-12)
    with open(out / "results_table.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    metrics = json.loads((out / "metrics.json").read_text())
    assert [r["mode"] for r in rows] == ["ideal"]
    for key in ("final_state_error", "integrated_cost", "rms_state_last_10s",
                "peak_abs_x4_last_10s"):  # fmt: skip
        assert float(rows[0][key]) == metrics["ideal"][key]  # written at full precision
    for name in ("certificate_norm_vs_r", "certificate_r_vs_region", "states_x1_x2",
                 "states_x3_x4", "inputs"):  # fmt: skip
        assert (out / f"{name}.png").read_bytes()[:4] == b"\x89PNG"
    assert "results_table.md" in json.loads((out / "manifest.json").read_text())["files"]


def test_overlay_spec_parsing():
    assert cli.parse_overlay_spec("a_v1:corrected=saturate") == ("a_v1", "corrected", "saturate")
    assert cli.parse_overlay_spec("dir/a_v1.toml:ideal") == ("dir/a_v1.toml", "ideal", "ideal")
    for bad in ("a_v1", "a_v1:", ":ideal", "a_v1:ideal="):
        with pytest.raises(cli.UsageError, match="expected SCENARIO:MODE"):
            cli.parse_overlay_spec(bad)
