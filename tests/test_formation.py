"""Multi-rover formations: the N-rover MuJoCo world, the formation controllers, the scenarios.

Oracles: the discrete Riccati solution (scipy) for the centralised stacked LQ and for each
uncoupled distributed rover; the single-rover plant for rovers far apart in the N-rover world;
the network's delivery rule written out by hand; the closed form of the parameter draws.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.linalg as sla

from harness.formation import (
    FormationScenarioError,
    compare_formation,
    formation_metrics,
    list_formations,
    load_formation,
    parse_formation,
    run_formation,
)
from harness.plants import mujoco_formation as mf
from harness.plants import mujoco_rover as mr
from harness.plants.conformance import CheckSettings, check_plant
from rhc import formation as F
from rhc.models import double_integrator_2d

MODEL = double_integrator_2d()
SQUARE = 0.75 * np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])


# -- the N-rover world -------------------------------------------------------------------


def test_formation_plant_keeps_the_plant_contract_with_per_rover_draws():
    params = mf.Params(
        n_rovers=3, friction_spread=0.3, actuator_lag=0.004, lag_spread=0.02, mass_spread=0.1
    )
    x0 = np.array([0.3, 0.1, -0.2, 0.05, 0.3, 0.0, 1.1, 0.0, -1.0, 0.0, 0.4, 0.1])
    check_plant(lambda: mf.build(params, MODEL), x0, CheckSettings(random=False, n_steps=12))


def test_draws_are_the_stated_uniforms_per_rover_and_reach_the_compiled_model():
    params = mf.Params(
        n_rovers=5,
        draw_seed=7,
        friction_spread=0.3,
        actuator_lag=0.004,
        lag_spread=0.02,
        mass_spread=0.1,
    )
    draws = mf.draw_rovers(params)
    rng = np.random.default_rng(7)
    plant = mf.build(params, MODEL)
    for k, d in enumerate(draws):
        a, b, c = rng.uniform(-1, 1), rng.uniform(0, 1), rng.uniform(-1, 1)
        assert d.geometry.wheel_friction == pytest.approx(1.0 * (1 + 0.3 * a), rel=1e-15)
        assert d.geometry.actuator_lag == pytest.approx(0.004 + 0.02 * b, rel=1e-15)
        assert d.mass_factor == pytest.approx(1 + 0.1 * c, rel=1e-15)
        geom = plant.model.geom(f"rover{k}/right_wheel_geom")
        assert plant.model.geom_friction[geom.id][0] == pytest.approx(d.geometry.wheel_friction)
        act = plant.model.actuator(f"rover{k}/left_motor")
        assert plant.model.actuator_dynprm[act.id][0] == pytest.approx(d.geometry.actuator_lag)
    # rover i's draw does not depend on N
    assert mf.draw_rovers(replace(params, n_rovers=3)) == draws[:3]
    assert len({tuple(c) for c in mf.rover_colors(32)}) == 32


def test_a_lag_draw_that_could_diverge_is_refused():
    """MuJoCo's explicit motor filter diverges for a lag below dt / 2 (the one-rover plant
    flips within 0.02 s at 0.5 ms): drawn lags must start at dt or more."""
    with pytest.raises(ValueError, match="actuator_lag must be >= dt"):
        mf.Params(n_rovers=2, lag_spread=0.02)


def test_rovers_far_apart_each_follow_the_single_rover_plant():
    """Three rovers 10 m apart, each with its own draw, against the single-rover plant with that
    rover's parameters: the same trajectory to 1e-10 m (measured 2.5e-14). Not bit for bit:
    MuJoCo solves all contacts of the scene as one constraint problem, so the iterations and
    sums run over more rows in another order."""
    params = mf.Params(
        n_rovers=3,
        arena_half_size=30.0,
        friction_spread=0.3,
        actuator_lag=0.004,
        lag_spread=0.02,
        mass_spread=0.1,
    )
    plant = mf.build(params, MODEL)
    x0 = np.array([0.3, 0.1, -0.2, 0.05, 10.3, 0.0, -0.2, 0.2, -9.7, -0.1, 10.0, 0.0])
    plant.reset(x0, np.random.default_rng(0))
    singles = []
    for k, d in enumerate(plant.draws):
        sp = replace(
            mr.Params(arena_half_size=30.0),
            wheel_friction=d.geometry.wheel_friction,
            actuator_lag=d.geometry.actuator_lag,
            mass_factor=d.mass_factor,
        )
        single = mr.build(sp, MODEL)
        single.reset(x0[4 * k : 4 * k + 4], np.random.default_rng(0))
        singles.append(single)

    def inputs(tau: float) -> np.ndarray:
        return np.array([0.8 * np.sin(3 * tau), 0.5 * np.cos(2 * tau)])

    worst = 0.0
    for _ in range(10):
        seg = plant.advance(lambda tau: np.tile(inputs(tau), 3), 50)
        for k, single in enumerate(singles):
            ref = single.advance(inputs, 50)
            np.testing.assert_array_equal(seg.t, ref.t)
            worst = max(worst, float(np.abs(seg.x[:, 4 * k : 4 * k + 4] - ref.x).max()))
            np.testing.assert_allclose(
                seg.extra["heading"][:, k], ref.extra["heading"], rtol=0, atol=1e-10
            )
    assert worst < 1e-10
    assert plant.collisions == []


def test_a_head_on_collision_is_marked_not_a_failure():
    plant = mf.build(mf.Params(n_rovers=2), MODEL)
    x0 = np.array([-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])  # facing each other (target 0)
    plant.reset(x0, np.random.default_rng(0))
    seg = plant.advance(lambda tau: np.array([1.5, 0.0, -1.5, 0.0]), 750)
    assert seg.failure is None
    assert [(i, j) for _, i, j in plant.collisions] == [(0, 1)]
    assert seg.extra["rover_contacts"].max() == 1.0
    t_hit = plant.collisions[0][0]
    first = int(np.flatnonzero(seg.extra["rover_contacts"])[0])
    assert t_hit == seg.t[first]
    # the off-axis points (front edges) were apart by less than twice the chassis reach
    assert seg.extra["min_separation"][first] < 2 * plant.physics.reach


def test_a_rover_failure_names_the_rover_and_sticks():
    params = mf.Params(n_rovers=3, spin_rate=0.5, spin_duration=0.05)
    plant = mf.build(params, MODEL)
    x0 = np.array([0.0, 0.0, -1.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.5, 0.0])
    plant.reset(x0, np.random.default_rng(0))
    u = np.zeros(6)
    u[3] = 3.0  # rover1 pushed sideways: it turns on the spot
    seg = plant.advance(lambda tau: u, 500)
    assert seg.failure is not None and seg.failure.cause.startswith("rover1: chassis spinning")
    assert seg.t[-1] < 1.0
    again = plant.advance(lambda tau: u, 5)
    assert again.failure == seg.failure and again.u.shape == (0, 6)


# -- the controllers ---------------------------------------------------------------------


def _dare_gain(a, b, q, r):
    p = sla.solve_discrete_are(a, b, q, r)
    return np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)


@pytest.mark.parametrize("graph", ["line", "ring", "star", "complete"])
def test_centralised_stacked_lq_is_the_riccati_feedback(graph):
    """Terminal weight = the stacked DARE solution, so the finite-horizon optimum is the
    infinite-horizon LQ: u(k) = -K e(k) all along the plan (scipy solve_discrete_are)."""
    problem = F.FormationProblem(offsets=SQUARE, adjacency=F.neighbour_graph(graph, 4))
    ctrl = F.CentralisedFormationRHC(problem)
    x = np.random.default_rng(1).normal(size=16)
    plan = ctrl.solve(x)
    a1, b1 = F.double_integrator_zoh(problem.period)
    a, b = np.kron(np.eye(4), a1), np.kron(np.eye(4), b1)
    q, r = problem.stacked_weights()
    k = _dare_gain(a, b, problem.period * q, problem.period * r)
    e = x - problem.slots
    for step in range(problem.horizon):
        np.testing.assert_allclose(plan.u[step], -k @ e, rtol=0, atol=1e-10)
        np.testing.assert_allclose(plan.e[step], e, rtol=0, atol=1e-10)
        e = (a - b @ k) @ e
    # the relative-position weight is the graph Laplacian: the sum over edges
    lap_cost = sum(
        np.sum((x[[4 * i, 4 * i + 2]] - x[[4 * j, 4 * j + 2]] - SQUARE[i] + SQUARE[j]) ** 2)
        for i, j in zip(*np.nonzero(np.triu(problem.adjacency)), strict=True)
    )
    ev = x - problem.slots
    own = sum(ev[4 * i : 4 * i + 4] @ problem.stage_q() @ ev[4 * i : 4 * i + 4] for i in range(4))
    assert problem.stage_cost(x, np.zeros(8)) == pytest.approx(own + lap_cost, rel=1e-13)


def test_uncoupled_distributed_equals_independent_single_rover_controllers():
    """w_rel = 0, no collision term: each rover's plan is its own single-rover LQ (the DARE
    feedback of one rover) and the centralised solver run on that rover alone, whatever the
    network does (delay 3, 40 % loss)."""
    rng = np.random.default_rng(4)
    problem = F.FormationProblem(
        offsets=SQUARE, adjacency=F.neighbour_graph("complete", 4), w_rel=0.0
    )
    net = F.Network(problem.adjacency, default=F.Link(delay=3, loss=0.4), rng=rng)
    dist = F.DistributedFormationRHC(problem, net)
    singles = [
        F.CentralisedFormationRHC(
            replace(problem, offsets=SQUARE[i : i + 1], adjacency=np.zeros((0, 0)))
        )
        for i in range(4)
    ]
    a1, b1 = F.double_integrator_zoh(problem.period)
    k1 = _dare_gain(
        a1, b1, problem.period * problem.stage_q(), problem.period * problem.r * np.eye(2)
    )
    x = rng.normal(size=16)
    a, b = np.kron(np.eye(4), a1), np.kron(np.eye(4), b1)
    for _ in range(8):
        plan = dist.solve(x)
        e = (x - problem.slots).reshape(4, 4)
        for i, single in enumerate(singles):
            ref = single.solve(x[4 * i : 4 * i + 4])
            np.testing.assert_allclose(plan.u[:, 2 * i : 2 * i + 2], ref.u, rtol=0, atol=1e-12)
            np.testing.assert_allclose(plan.u[0, 2 * i : 2 * i + 2], -k1 @ e[i], atol=1e-12)
        x = a @ x + b @ plan.u[0]
    assert net.sent == 8 * 12


def test_network_delivers_the_newest_plan_after_its_delay_and_counts_messages():
    adj = F.neighbour_graph("line", 3)
    net = F.Network(adj, {(0, 1): F.Link(delay=2)}, default=F.Link(delay=0))
    plans = [np.full((3, 3, 4), float(k)) for k in range(6)]
    got = {}
    for k in range(6):
        for i, j, sent, plan in net.deliver(k):
            got.setdefault((i, j), []).append((k, sent, plan[0, 0, 0] if plan.ndim == 3 else 0))
        net.broadcast(k, plans[k][:, :, :])
    # link 1 -> 0 has delay 2: the plan sent at k arrives at k + 3; the others at k + 1
    assert [(k, s) for k, s, _ in got[(0, 1)]] == [(3, 0), (4, 1), (5, 2)]
    assert [(k, s) for k, s, _ in got[(1, 0)]] == [(k, k - 1) for k in range(1, 6)]
    assert net.sent == 6 * 4 and net.lost == 0
    lossy = F.Network(adj, default=F.Link(loss=0.25), rng=np.random.default_rng(0))
    for k in range(500):
        lossy.broadcast(k, plans[0])
    assert lossy.sent == 2000 and abs(lossy.lost / 2000 - 0.25) < 0.03


def test_distributed_uses_the_delayed_plan_shifted_to_now():
    """Rover 0's assumed plan of rover 1 is the plan rover 1 sent d + 1 periods ago, moved on
    by d + 1 steps (the tail continued by rover 1's terminal feedback)."""
    problem = F.FormationProblem(offsets=SQUARE[:2], adjacency=F.neighbour_graph("line", 2))
    net = F.Network(problem.adjacency, default=F.Link(delay=2))
    ctrl = F.DistributedFormationRHC(problem, net)
    a1, b1 = F.double_integrator_zoh(problem.period)
    x = np.array([1.0, 0.0, -2.0, 0.5, -1.0, 0.3, 2.0, 0.0])
    sent = []
    for _ in range(6):
        plan = ctrl.solve(x)
        sent.append(plan.e[:, 4:8].copy())
        x = np.kron(np.eye(2), a1) @ x + np.kron(np.eye(2), b1) @ plan.u[0]
    # after period 5's solve, the next solve (period 6) uses the plan of period 3, 3 steps on
    a_cl = a1 - b1 @ ctrl.k_terminal[1]
    want = sent[3]
    for _ in range(3):
        want = np.vstack([want[1:], a_cl @ want[-1]])
    # advance the stored view to period 6 the way solve does, by a dry solve on a copy
    ctrl.solve(x)
    np.testing.assert_allclose(ctrl._assumed[0, 1], want, rtol=0, atol=1e-14)


def test_distributed_is_close_to_centralised_on_the_linear_formation():
    """On the exact discrete model (no plant mismatch), 4 rovers, scattered starts: the
    distributed closed-loop cost is within 5 % of the centralised one for every graph."""
    rng = np.random.default_rng(3)
    x0 = np.zeros(16)
    x0[0::4], x0[2::4] = rng.uniform(-3, 3, 4), rng.uniform(-3, 3, 4)
    a1, b1 = F.double_integrator_zoh(0.1)
    a, b = np.kron(np.eye(4), a1), np.kron(np.eye(4), b1)
    for graph in ("line", "ring", "star", "complete"):
        problem = F.FormationProblem(offsets=SQUARE, adjacency=F.neighbour_graph(graph, 4))
        costs = []
        for ctrl in (F.CentralisedFormationRHC(problem), F.DistributedFormationRHC(problem)):
            x, cost = x0.copy(), 0.0
            for _ in range(80):
                u = ctrl.solve(x).u[0]
                cost += 0.1 * problem.stage_cost(x, u)
                x = a @ x + b @ u
            assert np.abs(x - problem.slots).max() < 0.05
            costs.append(cost)
        assert costs[1] <= 1.05 * costs[0], (graph, costs)


def test_compatibility_bound_holds_on_the_exact_model():
    """With compat = 5 mm every distributed plan stays within 5 mm (inf norm, positions) of
    the rover's previous plan moved one step on, and some rovers needed the bound."""
    problem = F.FormationProblem(
        offsets=SQUARE, adjacency=F.neighbour_graph("ring", 4), compat=0.005
    )
    ctrl = F.DistributedFormationRHC(problem)
    a1, b1 = F.double_integrator_zoh(0.1)
    a, b = np.kron(np.eye(4), a1), np.kron(np.eye(4), b1)
    x = np.random.default_rng(0).normal(size=16) * 2
    previous, bound_used = None, 0
    for _ in range(30):
        before = None if ctrl._own is None else ctrl._own.copy()
        plan = ctrl.solve(x)
        if before is not None:
            e = plan.e.reshape(-1, 4, 4).transpose(1, 0, 2)
            dev = np.abs((e[:, 1:] - before[:, 1:])[:, :, [0, 2]]).max(axis=(1, 2))
            relaxed = plan.relaxed
            assert np.all(dev[~relaxed] <= 0.005 + 1e-6)  # DAQP's primal tolerance 1e-6
            bound_used += int(np.sum(dev[~relaxed] > 0.004))
        previous = plan
        x = a @ x + b @ previous.u[0]
    assert bound_used > 0


def test_bad_problem_and_graph_are_one_clear_line():
    with pytest.raises(ValueError, match="graph must be one of"):
        F.neighbour_graph("tree", 3)
    with pytest.raises(ValueError, match="offsets must be a finite"):
        F.FormationProblem(offsets=np.zeros(3))
    with pytest.raises(ValueError, match="link loss must be a probability"):
        F.Link(loss=1.0)


# -- scenarios and the closed loop on the MuJoCo world -----------------------------------


def test_library_formations_parse():
    assert {"formation_square_v1", "formation_wedge_v1", "formation_swap_v1"} <= set(
        list_formations()
    )
    for name in list_formations():
        sc = load_formation(name)
        assert sc.name == name and sc.formation.offsets().shape == (sc.formation.n_rovers, 2)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("formation", "graph", "tree"), r"formation\.graph: found 'tree'; expected one of"),
        (("formation", "n_rovers", 40), r"formation\.n_rovers: found 40; expected an integer"),
        (("formation", "comm_graph", "line"), r"formation\.comm_graph: found 'line'"),
        (("plant", "lag_spread", -1.0), "plant"),
        (("formation", "colour", 1), "formation.colour"),
        (("run", "modes", ["ideal"]), "modes"),
    ],
)
def test_bad_formation_scenario_is_one_line(edit, message):
    import tomllib

    from harness.formation import FORMATION_DIR

    data = tomllib.loads((FORMATION_DIR / "formation_square_v1.toml").read_text())
    table, key, value = edit
    data[table][key] = value
    with pytest.raises(FormationScenarioError, match=message) as err:
        parse_formation(data, "x.toml")
    assert "\n" not in str(err.value) and str(err.value).startswith("x.toml: ")


def test_bad_link_is_named():
    import tomllib

    from harness.formation import FORMATION_DIR

    data = tomllib.loads((FORMATION_DIR / "formation_square_v1.toml").read_text())
    data["formation"]["comm_graph"] = "ring"
    data["formation"]["network"]["links"] = [{"sender": 0, "receiver": 2, "delay": 1}]
    with pytest.raises(FormationScenarioError, match=r"formation\.network\.links\[0\]"):
        parse_formation(data, "x.toml")


def test_square_scenario_closed_loop_on_the_mujoco_world():
    """4 rovers (drawn friction, lag, mass) reach the square: final error per rover below
    5 cm, no collision, off-axis points kept apart by nearly the 1 m safe distance. The
    cost ratio distributed / centralised depends on which way the rovers go round each other
    (measured 1.42 on seed 0 with delay 1 and 10 % loss, 1.03 and 1.02 on seeds 1, 2; the
    seed tables are in docs/formations.md), so only a loose bound is asserted here."""
    sc = load_formation("formation_square_v1")
    sc = replace(sc, run=replace(sc.run, duration=10.0))
    logs = compare_formation(sc, 0, ["centralised", "distributed"])
    met = {m: formation_metrics(log) for m, log in logs.items()}
    for m in met.values():
        assert m["failed"] == 0 and m["collisions"] == 0
        assert m["final_error_max"] < 0.05
        assert m["min_separation"] > 0.9
    assert met["distributed"]["cost"] <= 1.5 * met["centralised"]["cost"]
    assert met["distributed"]["messages"] == 100 * 12
    log = logs["distributed"]
    assert log.solve_time.shape == (100, 4) and log.x.shape == (101, 16)
    assert np.abs(log.u).max() <= sc.formation.u_max


def test_run_formation_refuses_an_unknown_mode():
    sc = load_formation("formation_square_v1")
    with pytest.raises(ValueError, match="mode must be one of"):
        run_formation(sc, "ideal", 0)


def test_segment_boundaries_change_nothing_including_the_failure_timers():
    """One 400-step segment and forty 10-step segments give the same states and the same
    spin failure (its timer runs across segment boundaries)."""
    params = mf.Params(n_rovers=2, spin_rate=0.5, spin_duration=0.05)
    x0 = np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    u = np.array([0.0, 0.0, 3.0, 0.0])  # rover1 faces -y (toward the origin): a lateral push
    runs = []
    for size in (400, 10):
        plant = mf.build(params, MODEL)
        plant.reset(x0, np.random.default_rng(0))
        xs, failure = [plant.measure()], None
        for _ in range(400 // size):
            seg = plant.advance(lambda tau: u, size)
            xs.extend(seg.x[1:])
            failure = failure or seg.failure
        runs.append((np.array(xs), failure))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1] and runs[0][1].cause.startswith("rover1: chassis spinning")


def test_input_box_is_kept_and_inactive_box_changes_nothing():
    """Far from the slots the unconstrained plans exceed 1 m/s^2; with u_max = 1 both
    controllers' plans stay in the box (DAQP), and a box the plans never reach gives the
    unconstrained plans bit for bit."""
    x = np.zeros(16)
    x[0::4], x[2::4] = [6.0, -5.0, 4.0, 0.0], [0.0, 3.0, -6.0, 5.0]
    adj = F.neighbour_graph("ring", 4)
    free = F.FormationProblem(offsets=SQUARE, adjacency=adj)
    boxed = replace(free, u_max=1.0)
    wide = replace(free, u_max=1e6)
    for cls in (F.CentralisedFormationRHC, F.DistributedFormationRHC):
        u_free = cls(free).solve(x).u
        assert np.abs(u_free).max() > 1.5
        u_box = cls(boxed).solve(x).u
        assert np.abs(u_box).max() <= 1.0 + 1e-9
        np.testing.assert_array_equal(cls(wide).solve(x).u, u_free)
