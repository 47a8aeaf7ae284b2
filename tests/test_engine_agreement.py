"""pymunk vs MuJoCo: the ranking of the controller modes must not hinge on the physics engine.

The pair: ``rover_ch4_delay_v1`` on MuJoCo (physics-only ``g``: 50 ms motor lag, bearing damping
1e-3 N m s/rad and Coulomb loss 5e-3 N m per wheel) and the pymunk rover with the same losses
(:meth:`harness.plants.pymunk_rover.Params.like_mujoco_rover`), the same ``x0``, ``h = 0.5 s``,
``T = 5 s``, ``Q = R = I``, solver and modes. Both engines must rank ``ideal``, ``corrected``,
``unmodified`` the same way by final-state error and by integrated cost.
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np
import pytest

from harness.experiment import compare_scenario
from harness.metrics import summarize
from harness.plants.pymunk_rover import Params
from harness.scenario import load_scenario, parse_scenario
from harness.sweeps import spec

MODES = ("ideal", "unmodified", "corrected")
DURATION = 6.0
"""s: long enough for the delay's effect on the final error to show (about 12 periods)."""


def engine_pair(duration: float = DURATION) -> dict:
    """The comparable scenario pair ``{"mujoco": Scenario, "pymunk": Scenario}``."""
    common = {"run.duration": duration, "controller.modes": list(MODES), "solver.n_grid": 101}
    mujoco = spec.apply_overrides(load_scenario("rover_ch4_delay_v1").resolved(), common)
    pymunk = load_scenario("pymunk_rover_delay_v1").resolved()
    for table in ("model", "ocp", "solver", "controller", "run"):
        pymunk[table] = mujoco[table]
    plant = mujoco["plant"]
    params = Params.like_mujoco_rover(
        actuator_lag=plant["actuator_lag"],
        bearing_damping=plant["wheel_damping"],
        bearing_frictionloss=plant["wheel_frictionloss"],
        dt=plant["dt"],
    )
    fields = {k: v for k, v in asdict(params).items() if k in pymunk["plant"]}
    pymunk["plant"] = {"kind": "pymunk_rover", **fields}
    pymunk["name"] = "pymunk_rover_like_mujoco_v1"
    return {
        "mujoco": parse_scenario(mujoco, source="engine pair (mujoco)"),
        "pymunk": parse_scenario(pymunk, source="engine pair (pymunk)"),
    }


@pytest.fixture(scope="module")
def outcomes() -> dict:
    """``{engine: {mode: (final_error, integrated_cost, mean |g|)}}``."""
    out = {}
    for engine, scenario in engine_pair().items():
        logs = compare_scenario(scenario)
        q, r = scenario.ocp.Q_array, scenario.ocp.R_array
        out[engine] = {}
        for mode, log in logs.items():
            assert log.failure is None, f"{engine} {mode}: {log.failure}"
            s = summarize(log, q, r)
            out[engine][mode] = (
                float(np.linalg.norm(log.x[-1])),
                float(s["integrated_cost"]),
                float(s["g_norm_mean"]),
            )
    return out


def test_the_pair_differs_only_in_the_engine():
    pair = engine_pair()
    mj, pm = (pair[k].resolved() for k in ("mujoco", "pymunk"))
    for table in ("model", "ocp", "solver", "controller", "run"):
        assert mj[table] == pm[table]
    # Losses referred to the ground: viscous c / r^2, Coulomb c / (r N_wheel) (4.817 kg rover,
    # 85 % of the weight on the two driven wheels).
    assert pm["plant"]["wheel_damping"] == pytest.approx(0.001 / 0.06**2, rel=1e-12)
    n_wheel = 4.817 * 9.81 * 0.85 / 2
    assert pm["plant"]["rolling_resistance"] == pytest.approx(0.005 / (0.06 * n_wheel), rel=1e-12)
    assert pm["plant"]["actuator_lag"] == mj["plant"]["actuator_lag"] == 0.05


def test_similar_physics_only_g(outcomes):
    # The two engines' perturbation g differ in contact and loss models; their mean |g| along
    # the same closed loop agrees within 2 % (measured 2026-12-15: pymunk below MuJoCo by
    # 0.61 % ideal, 0.48 % unmodified, 0.45 % corrected, on |g| ~ 0.1 m/s^2; both runs are
    # deterministic, so the margin is for model changes, not noise).
    for mode in MODES:
        g_mj, g_pm = outcomes["mujoco"][mode][2], outcomes["pymunk"][mode][2]
        assert g_pm == pytest.approx(g_mj, rel=0.02), mode


@pytest.mark.parametrize("metric", [0, 1], ids=["final_error", "integrated_cost"])
def test_engines_rank_the_modes_alike(outcomes, metric):
    rankings = {
        engine: sorted(MODES, key=lambda m: by_mode[m][metric])
        for engine, by_mode in outcomes.items()
    }
    assert rankings["mujoco"] == rankings["pymunk"]
    # And the ranking is the thesis's: the ideal (no delay) first, the correction between it
    # and the uncorrected predict-ahead scheme.
    assert rankings["mujoco"] == ["ideal", "corrected", "unmodified"]


def test_engines_agree_on_how_much_the_correction_recovers(outcomes):
    # Share of the delay's final-error penalty (unmodified - ideal) the correction removes.
    # Measured 2026-12-15: 0.7872 (MuJoCo) and 0.7868 (pymunk); the engines must agree
    # within 0.05.
    share = {}
    for engine, m in outcomes.items():
        ideal, unmod, corr = (m[k][0] for k in ("ideal", "unmodified", "corrected"))
        share[engine] = (unmod - corr) / (unmod - ideal)
    assert share["mujoco"] > 0.5 and share["pymunk"] > 0.5
    assert abs(share["mujoco"] - share["pymunk"]) < 0.05
