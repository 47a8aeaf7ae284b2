"""The unicycle scenarios' OCP parts ([ocp.wheels], [ocp.reference]) and tracking metrics.

Truths: the rows of rhc.ocp.differential_drive_rows, the lemniscate's own geometry (heading
of p', speed |p'|, by finite differences), and closed-form metric values of shifted paths.
"""

from __future__ import annotations

import numpy as np
import pytest

from harness.experiment import build_setup
from harness.metrics import tracking_metrics
from harness.scenario import ScenarioError, load_scenario, parse_scenario
from rhc.ocp import differential_drive_rows
from rhc.references import lemniscate


def _data(name: str) -> dict:
    return load_scenario(name).resolved()


def test_library_scenarios_build_the_limits_and_the_reference() -> None:
    pose = build_setup(load_scenario("rover_unicycle_pose_v1"))
    gm, gv = differential_drive_rows(0.06, 0.17, 0.6, 20.0)
    np.testing.assert_array_equal(pose.ocp.G, gm)
    np.testing.assert_array_equal(pose.ocp.g, gv)
    assert pose.ocp.reference is None and pose.solver.name == "nmpc"
    track = build_setup(load_scenario("rover_unicycle_lemniscate_v1"))
    xr, ur = track.ocp.reference.at(0.0)
    np.testing.assert_allclose(xr[:3], [0.0, 0.0, np.pi / 4], atol=1e-15)
    assert xr[3] == pytest.approx(2.0 * 2 * np.pi / 9.0 * np.sqrt(2.0), rel=1e-12)


def test_lemniscate_is_consistent_with_its_path() -> None:
    """Heading and speed of the reference equal those of the path's finite-difference
    velocity; the heading is continuous over a whole loop."""
    ref = lemniscate(2.0, 9.0, 4.8, 0.08)
    ts = np.linspace(0.0, 9.0, 9001)
    xs = np.array([ref.at(t)[0] for t in ts])
    vx, vy = np.gradient(xs[:, 0], ts), np.gradient(xs[:, 1], ts)
    err = np.angle(np.exp(1j * (np.arctan2(vy, vx) - xs[:, 2])))
    assert np.max(np.abs(err[1:-1])) < 1e-5
    np.testing.assert_allclose(np.hypot(vx, vy)[1:-1], xs[1:-1, 3], rtol=1e-5)
    assert np.max(np.abs(np.diff(xs[:, 2]))) < 1e-2
    assert xs[:, 2].min() == pytest.approx(-5 * np.pi / 4, abs=1e-6)


def test_tracking_metrics_of_a_shifted_path() -> None:
    """A path offset by d = 0.1 m to the left of the reference, wrench equal to the
    feed-forward: RMS and max lateral error d, cost Q_yy d^2 T (heading along x)."""
    ref = lemniscate(2.0, 9.0, 4.8, 0.08)
    t = np.linspace(0.0, 9.0, 4501)
    pairs = [ref.at(ti) for ti in t]
    xr = np.array([p[0] for p in pairs])
    ur = np.array([p[1] for p in pairs])[:-1]
    d = 0.1
    x = xr.copy()
    x[:, 0] += -np.sin(xr[:, 2]) * d
    x[:, 1] += np.cos(xr[:, 2]) * d
    q = np.eye(5)
    m = tracking_metrics(t, x, ur, ref, q, np.eye(2), np.full((4500, 2), 0.25), 0.25)
    assert m["tracking_rms"] == pytest.approx(d, rel=1e-9)
    assert m["lateral_max"] == pytest.approx(d, rel=1e-9)
    assert m["final_position_error"] == pytest.approx(d, rel=1e-9)
    assert m["tracking_cost"] == pytest.approx(d**2 * 9.0, rel=1e-9)
    assert m["torque_saturation_time"] == pytest.approx(9.0, rel=1e-12)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            ("wheels", "torque_limit", -1.0),
            "ocp.wheels.torque_limit: found -1.0; expected a number > 0",
        ),
        (("wheels", "gear", 2.0), "ocp.wheels"),
        (("reference", "kind", "circle"), "ocp.reference.kind: found string 'circle'"),
        (("reference", "center", [1.0]), "ocp.reference.center: found shape (1,)"),
    ],
)
def test_bad_fields_are_one_line(edit: tuple, message: str) -> None:
    data = _data("rover_unicycle_lemniscate_v1")
    table, key, value = edit
    data["ocp"][table][key] = value
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data, source="x.toml")
    text = str(err.value)
    assert "\n" not in text and message in text, text


def test_a_solver_that_cannot_hold_the_limits_is_refused() -> None:
    data = _data("rover_unicycle_pose_v1")
    data["solver"] = {"name": "transcription", "n_intervals": 20}
    with pytest.raises(ScenarioError, match="cannot honour linear constraints"):
        build_setup(parse_scenario(data, source="x.toml"))


def test_bench_section_nonlinear_rows() -> None:
    """The bench section runs on 8 states and measures what its targets are about (ratios
    with wide margins: measured 12x, 42x and 0.4 % on the development machine)."""
    from types import SimpleNamespace

    from harness.bench.nonlinear import bench_nonlinear
    from harness.bench.results import Results

    res = Results()
    bench_nonlinear(SimpleNamespace(n_ipopt=8), res)
    row = {r["name"]: r for r in res.rows["nonlinear"]}
    assert row["RTI per period (preparation + feedback)"]["speedup_vs_ipopt"] > 2
    assert row["feedback QP by OSQP"]["ratio_to_daqp"] > 2
    assert row["corrected: extremal.correct (on-line part)"]["ratio_to_nmpc"] < 0.1
    loop = row["closed loop rti on the MuJoCo rover (9 s, no rendering)"]
    assert loop["realtime_factor"] > 1 and loop["loop_wall_s"] < loop["with_construction_s"]
