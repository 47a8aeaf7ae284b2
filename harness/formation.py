"""Formation scenarios: ``N`` MuJoCo rovers under centralised or distributed RHC.

A formation scenario (``harness/scenarios/formations/<name>_vN.toml``) has the tables

* ``[formation]`` (:class:`FormationSpec`): number of rovers, shape and spacing, neighbour
  graph, start layout, the OCP weights and horizon, the control period and input clip;
* ``[formation.network]`` (:class:`NetworkSpec`): delay and loss of every link, with
  per-link overrides;
* ``[plant]``: the :class:`harness.plants.mujoco_formation.Params` fields except
  ``n_rovers`` (set by ``[formation]``);
* ``[run]`` (:class:`FormationRun`): duration, seeds and the modes.

Modes (:data:`MODES`): ``centralised`` (one stacked OCP), ``distributed`` (Dunbar-Murray over
the scenario's network), ``distributed_ideal`` (the same without delay or loss), and
``distributed_unmodified`` / ``distributed_corrected`` (the scenario's network, each rover's
own solve taking one period: :class:`rhc.formation.PredictAheadFormationRHC`). Every mode
of one seed gets a fresh plant with the same draws and starts, so modes are comparable seed by
seed. The controller holds its first input over each period (clipped to ``u_max`` per axis).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from harness.scenario import LIBRARY_DIR
from harness.typed_toml import (
    FieldError,
    InvalidField,
    build_dataclass,
    check_keys,
    join_path,
    library_names,
    read_config,
)
from rhc.formation import (
    GRAPHS,
    ORDERS,
    CentralisedFormationRHC,
    DistributedFormationRHC,
    FormationProblem,
    LemniscatePath,
    Link,
    Network,
    PredictAheadFormationRHC,
    neighbour_graph,
)

FORMATION_DIR = LIBRARY_DIR / "formations"
"""The library of formation scenarios."""

MODES = (
    "centralised",
    "distributed",
    "distributed_ideal",
    "distributed_unmodified",
    "distributed_corrected",
)
PATHS = ("none", "lemniscate")
"""Centre paths: ``none`` (the centre at rest) or ``lemniscate`` (the figure eight of
:class:`rhc.formation.LemniscatePath` about ``centre``, starting there at ``t = 0``)."""
SHAPES = ("square", "wedge", "swap", "grid", "line")
"""Formation shapes: ``square`` (a ring of ``N`` on a square's perimeter; 4: its corners),
``wedge`` (a V behind a tip rover), ``swap`` (start on a circle, each slot the antipode of the
start), ``grid`` (a square grid), ``line`` (side by side along y)."""
STARTS = ("scattered", "circle", "shifted")


class FormationScenarioError(ValueError):
    """A formation scenario file is invalid; the message is one line."""


PROBLEM_FIELDS = (
    "period",
    "horizon",
    "q_pos",
    "q_vel",
    "w_rel",
    "r",
    "safe_distance",
    "w_col",
    "compat",
    "coupling_share",
    "u_max",
)
"""The ``[formation]`` fields handed to :class:`rhc.formation.FormationProblem` as they are."""
_PROBLEM_DEFAULTS = {f.name: f.default for f in fields(FormationProblem)}


@dataclass(frozen=True)
class FormationSpec:
    """The ``[formation]`` table. The controller's weights and timing default to
    :class:`rhc.formation.FormationProblem`'s (one home); ``u_max`` has a finite default here,
    the rovers' input box."""

    n_rovers: int = 4
    """Number of rovers, 2..32 (the plant takes up to 64)."""
    shape: str = "square"
    """One of :data:`SHAPES`."""
    spacing: float = 1.5
    """Distance in m between neighbouring slots (``swap``: the circle's radius)."""
    centre: tuple[float, float] = (0.0, 0.0)
    """Formation centre (virtual leader) in m."""
    graph: str = "ring"
    """Neighbour graph of the formation cost, one of ``line``, ``ring``, ``star``,
    ``complete``, ``none``."""
    comm_graph: str = "complete"
    """Communication graph of the distributed modes (the same choices): the rovers whose
    plans a rover receives, for the formation cost (its cost neighbours must be among them)
    and for the collision penalty."""
    start: str = "scattered"
    """Start layout: ``scattered`` (uniform in a disc of ``start_radius`` at least
    ``start_separation`` apart, from the run seed), ``circle`` (evenly on a circle of
    ``start_radius``) or ``shifted`` (the slots moved by ``start_radius`` along x); the last
    two jittered by ``start_jitter`` per axis from the seed."""
    start_radius: float = 3.0
    """Radius in m of the start disc or circle."""
    start_separation: float = 1.2
    """Smallest distance in m between two scattered starts."""
    start_jitter: float = 0.0
    """Half width in m of the uniform jitter of circle and shifted starts (per axis)."""
    period: float = _PROBLEM_DEFAULTS["period"]
    """Control period in s."""
    horizon: int = _PROBLEM_DEFAULTS["horizon"]
    """Prediction steps (horizon ``horizon * period`` s)."""
    q_pos: float = _PROBLEM_DEFAULTS["q_pos"]
    q_vel: float = _PROBLEM_DEFAULTS["q_vel"]
    w_rel: float = _PROBLEM_DEFAULTS["w_rel"]
    r: float = _PROBLEM_DEFAULTS["r"]
    safe_distance: float = _PROBLEM_DEFAULTS["safe_distance"]
    """Off-axis point separation in m below which the collision penalty acts (0: none)."""
    w_col: float = _PROBLEM_DEFAULTS["w_col"]
    compat: float = _PROBLEM_DEFAULTS["compat"]
    """Compatibility bound in m of the distributed rovers (inf: none)."""
    update_order: str = "synchronous"
    """The distributed rovers' update order: ``synchronous`` or ``sequential`` (see
    :class:`rhc.formation.DistributedFormationRHC`)."""
    coupling_share: float = _PROBLEM_DEFAULTS["coupling_share"]
    """Share of each edge and collision term in a distributed rover's OCP, 0.5 (the even
    split) to 1 (each rover holds the whole term); see :class:`rhc.formation.FormationProblem`."""
    u_max: float = 2.0
    """Input box of each component in m/s^2: in the controllers' QPs (a plan leaving it is
    solved again with the box) and a clip of the applied input."""
    path: str = "none"
    """The centre's path, one of :data:`PATHS`."""
    path_half_width: float = 3.0
    """``lemniscate``: half width ``a`` in m (the figure spans ``2a`` by ``a``)."""
    path_period: float = 40.0
    """``lemniscate``: time of one loop in s."""

    def __post_init__(self) -> None:
        n = self.n_rovers
        if isinstance(n, bool) or not isinstance(n, int) or not 2 <= n <= 32:
            raise InvalidField("n_rovers", repr(n), "an integer in [2, 32]")
        for name, known in (
            ("shape", SHAPES),
            ("graph", GRAPHS),
            ("comm_graph", GRAPHS),
            ("start", STARTS),
            ("path", PATHS),
            ("update_order", ORDERS),
        ):
            if getattr(self, name) not in known:
                raise InvalidField(name, repr(getattr(self, name)), f"one of {', '.join(known)}")
        for name in (
            "spacing",
            "start_radius",
            "period",
            "u_max",
            "path_half_width",
            "path_period",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InvalidField(name, repr(v), "a finite number > 0")
        for name in ("start_separation", "start_jitter"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise InvalidField(name, repr(v), "a finite number >= 0")
        self.problem(np.zeros((n, 2)))  # the OCP fields' own checks
        cost, comm = neighbour_graph(self.graph, n), neighbour_graph(self.comm_graph, n)
        if (cost & ~comm).any():
            raise InvalidField(
                "comm_graph",
                repr(self.comm_graph),
                f"a graph holding every edge of graph {self.graph!r} (a rover must receive its "
                "cost neighbours' plans)",
            )

    def offsets(self) -> np.ndarray:
        """The slots relative to the centre ``(N, 2)`` m (``swap``: the antipodes of the
        circle starts, which are then the shape)."""
        n, s = self.n_rovers, self.spacing
        if self.shape == "swap":
            return -_circle(n, s)
        if self.shape == "line":
            return np.column_stack([np.zeros(n), (np.arange(n) - 0.5 * (n - 1)) * s])
        if self.shape == "grid":
            side = math.ceil(math.sqrt(n))
            k = np.arange(n)
            g = np.column_stack([k // side, k % side]).astype(float) - 0.5 * (side - 1)
            return s * g
        if self.shape == "wedge":  # tip ahead (+x), arms back at 45 degrees
            pts = [(0.0, 0.0)]
            for k in range(1, n):
                arm, side = (k + 1) // 2, 1.0 if k % 2 else -1.0
                pts.append((-arm * s / math.sqrt(2), side * arm * s / math.sqrt(2)))
            p = np.array(pts)
            return p - p.mean(axis=0)
        # square: N points evenly on the perimeter of a square of side s * N / 4
        side = s * max(n, 4) / 4.0
        per = np.arange(n) * 4.0 * side / n
        pts = []
        for d in per:
            edge, a = int(d // side), d % side
            corner = [(-1, -1), (1, -1), (1, 1), (-1, 1)][edge]
            direction = [(1, 0), (0, 1), (-1, 0), (0, -1)][edge]
            pts.append(
                (
                    0.5 * side * corner[0] + a * direction[0],
                    0.5 * side * corner[1] + a * direction[1],
                )
            )
        return np.array(pts)

    def problem(self, offsets: np.ndarray) -> FormationProblem:
        """The :class:`rhc.formation.FormationProblem` with these weights and ``offsets``."""
        return FormationProblem(
            offsets=offsets,
            centre=np.array(self.centre, dtype=float),
            adjacency=neighbour_graph(self.graph, offsets.shape[0]),
            **{name: getattr(self, name) for name in PROBLEM_FIELDS},
            path=None
            if self.path == "none"
            else LemniscatePath(self.path_half_width, self.path_period, self.centre),
        )

    def starts(self, rng: np.random.Generator) -> np.ndarray:
        """Start positions ``(N, 2)`` m (drawn from ``rng``)."""
        n, c = self.n_rovers, np.array(self.centre, dtype=float)
        if self.start in ("circle", "shifted"):
            jitter = rng.uniform(-self.start_jitter, self.start_jitter, (n, 2))
            if self.start == "shifted":
                return c + self.offsets() + [self.start_radius, 0.0] + jitter
            return c + _circle(n, self.start_radius) + jitter
        pts: list[np.ndarray] = []
        for _ in range(10000 * n):
            r = self.start_radius * math.sqrt(rng.uniform())
            a = rng.uniform(0.0, 2.0 * math.pi)
            p = c + r * np.array([math.cos(a), math.sin(a)])
            if all(np.hypot(*(p - q)) >= self.start_separation for q in pts):
                pts.append(p)
                if len(pts) == n:
                    return np.array(pts)
        raise ValueError(
            f"cannot place {n} starts {self.start_separation} m apart in a disc of radius "
            f"{self.start_radius} m (raise start_radius)"
        )


def _circle(n: int, radius: float) -> np.ndarray:
    a = 2.0 * math.pi * np.arange(n) / n
    return radius * np.column_stack([np.cos(a), np.sin(a)])


@dataclass(frozen=True)
class LinkSpec:
    """One ``[[formation.network.links]]`` entry: the link from ``sender`` to ``receiver``."""

    sender: int
    receiver: int
    delay: int = 0
    loss: float = 0.0


@dataclass(frozen=True)
class NetworkSpec:
    """The ``[formation.network]`` table: every link's delay (whole control periods beyond
    the next) and loss probability, and per-link overrides."""

    delay: int = 0
    loss: float = 0.0
    links: tuple[LinkSpec, ...] = ()

    def __post_init__(self) -> None:
        Link(self.delay, self.loss)

    def network(self, adjacency: np.ndarray, rng: np.random.Generator) -> Network:
        """The :class:`rhc.formation.Network` on ``adjacency``."""
        links = {(ln.receiver, ln.sender): Link(ln.delay, ln.loss) for ln in self.links}
        return Network(adjacency, links, Link(self.delay, self.loss), rng)


@dataclass(frozen=True)
class FormationRun:
    """The ``[run]`` table."""

    duration: float = 20.0
    """Simulated time in s."""
    seeds: tuple[int, ...] = (0,)
    modes: tuple[str, ...] = ("centralised", "distributed")

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"duration must be a finite number > 0 s, got {self.duration!r}")
        if not self.seeds:
            raise ValueError("seeds must name at least one seed")
        for m in self.modes:
            if m not in MODES:
                raise ValueError(f"modes: {m!r} is not one of {MODES}")


@dataclass(frozen=True)
class FormationScenario:
    """A validated formation scenario."""

    name: str
    description: str
    formation: FormationSpec
    network: NetworkSpec
    plant: Mapping[str, Any]
    run: FormationRun
    source: str = "<string>"


def parse_formation(data: Mapping[str, Any], source: str = "<string>") -> FormationScenario:
    """Validate a decoded formation scenario.

    Raises:
        FormationScenarioError: one line naming ``source``, the field, what was found and what
            was expected.
    """
    from harness.plants import mujoco_formation

    try:
        check_keys(data, "", ("name", "description", "formation", "plant", "run"))
        name = data.get("name")
        if not isinstance(name, str) or not name.endswith(tuple(f"_v{i}" for i in range(1, 10))):
            raise FieldError("name", f"found {name!r}; expected a versioned name like 'x_v1'")
        table = dict(data.get("formation", {}))
        net_table = dict(table.pop("network", {}))
        links = net_table.pop("links", [])
        if not isinstance(links, list):
            raise FieldError("formation.network.links", "expected an array of tables")
        link_specs = tuple(
            build_dataclass(LinkSpec, ln, join_path("formation.network.links", k))
            for k, ln in enumerate(links)
        )
        formation = build_dataclass(FormationSpec, table, "formation")
        network = build_dataclass(NetworkSpec, net_table, "formation.network")
        network = NetworkSpec(network.delay, network.loss, link_specs)
        adjacency = neighbour_graph(formation.comm_graph, formation.n_rovers)
        for k, ln in enumerate(link_specs):
            n = formation.n_rovers
            if (
                not (0 <= ln.sender < n and 0 <= ln.receiver < n)
                or not adjacency[ln.receiver, ln.sender]
            ):
                raise FieldError(
                    join_path("formation.network.links", k),
                    f"found the link {ln.sender} -> {ln.receiver}; expected an edge of the "
                    f"{formation.comm_graph} communication graph on {n} rovers",
                )
            Link(ln.delay, ln.loss)
        plant = dict(data.get("plant", {}))
        build_dataclass(mujoco_formation.Params, plant, "plant", skip=("n_rovers",))
        run = build_dataclass(FormationRun, dict(data.get("run", {})), "run")
    except FieldError as err:
        raise FormationScenarioError(f"{source}: {err}") from None
    except ValueError as err:
        raise FormationScenarioError(f"{source}: {err}") from None
    return FormationScenario(
        name=name,
        description=str(data.get("description", "")),
        formation=formation,
        network=network,
        plant=plant,
        run=run,
        source=source,
    )


def list_formations() -> list[str]:
    """Names of the formation scenarios in the library, sorted."""
    return library_names(FORMATION_DIR)


def load_formation(path_or_name: str | Path) -> FormationScenario:
    """Read and validate a formation scenario (a path or a library name)."""
    path, data = read_config(
        path_or_name, FORMATION_DIR, "formation scenario", FormationScenarioError
    )
    return parse_formation(data, str(path))


class ConstantInput:
    """``u(tau) = u`` ``(nu,)`` over the whole period, with the vectorised ``sample``."""

    def __init__(self, u: np.ndarray) -> None:
        self._u = np.array(u, dtype=float)

    def __call__(self, tau: float) -> np.ndarray:
        return self._u.copy()

    def sample(self, taus: np.ndarray) -> np.ndarray:
        """``(n, nu)`` copies of ``u`` for ``taus`` ``(n,)``."""
        return np.tile(self._u, (len(np.asarray(taus)), 1))


@dataclass
class FormationLog:
    """One closed-loop run of one mode.

    Attributes:
        mode, seed: What ran.
        t: Period starts ``(K+1,)`` s; x: stacked states there ``(K+1, 4N)``;
        u: applied inputs ``(K, 2N)`` (at each period start); slots: the slots' states at
        ``t = 0`` ``(4N,)``; slot_states: the slots' states at every ``t`` ``(K+1, 4N)``
        (moving with a centre path; None in a log made without it: ``slots`` throughout).
        min_separation, rover_contacts: per physics step (all segments joined).
        solve_time: per period and rover ``(K, N)`` s; relaxed: compatibility dropped ``(K, N)``.
        messages, lost: messages sent and lost; collisions: ``(t, i, j)`` first contacts.
        failure: the plant failure's cause, or None; wall_time: s of the whole loop.
    """

    mode: str
    seed: int
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    slots: np.ndarray
    offsets: np.ndarray
    min_separation: np.ndarray
    rover_contacts: np.ndarray
    solve_time: np.ndarray
    relaxed: np.ndarray
    messages: int
    lost: int
    collisions: list[tuple[float, int, int]] = field(default_factory=list)
    failure: str | None = None
    wall_time: float = 0.0
    cost: float = 0.0
    slot_states: np.ndarray | None = None
    cpu_time: float = 0.0
    """CPU seconds of this process over the loop (``time.process_time``)."""


def build_formation_plant(scenario: FormationScenario, seed: int) -> Any:
    """The N-rover plant of ``scenario`` (its per-rover draws from ``draw_seed + seed``)."""
    from harness.plants import mujoco_formation
    from rhc.models import double_integrator_2d

    params = build_dataclass(mujoco_formation.Params, scenario.plant, "plant", skip=("n_rovers",))
    n = scenario.formation.n_rovers
    floor = scenario.formation.start_radius + scenario.formation.spacing * n / 4.0 + 1.0

    params = replace(
        params,
        n_rovers=n,
        draw_seed=params.draw_seed + seed,
        arena_half_size=max(params.arena_half_size, floor),
    )
    return mujoco_formation.build(params, double_integrator_2d())


def run_formation(
    scenario: FormationScenario,
    mode: str,
    seed: int,
    plant: Any | None = None,
    executor: Any | None = None,
    chunks: int = 2,
) -> FormationLog:
    """Run ``mode`` of ``scenario`` with ``seed`` in closed loop on a fresh plant.

    ``executor`` (with ``chunks``, see :func:`formation_executor`) solves the distributed
    rovers' own QPs in parallel; the log is the serial one bit for bit.

    The starts come from ``numpy.random.default_rng(seed)`` (first draw), the network's
    losses from a generator spawned from the same seed, so every mode sees the same starts,
    plant draws and (for the distributed modes) the same loss pattern.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    spec = scenario.formation
    rng = np.random.default_rng(seed)
    starts = spec.starts(rng)
    offsets = spec.offsets()
    problem = spec.problem(offsets)
    net_rng = np.random.default_rng([seed, 1])
    plant = build_formation_plant(scenario, seed) if plant is None else plant
    steps = int(round(spec.period / plant.dt))
    delayed = None
    if mode == "centralised":
        ctrl: Any = CentralisedFormationRHC(problem)
    else:
        net = NetworkSpec() if mode == "distributed_ideal" else scenario.network
        comm = neighbour_graph(spec.comm_graph, spec.n_rovers)
        ctrl = DistributedFormationRHC(
            problem, net.network(comm, net_rng), executor, chunks, spec.update_order
        )
        if mode in ("distributed_unmodified", "distributed_corrected"):
            delayed = PredictAheadFormationRHC(ctrl, mode.removeprefix("distributed_"), steps)
    n = spec.n_rovers
    x0 = np.zeros(4 * n)
    x0[0::4], x0[2::4] = starts[:, 0], starts[:, 1]
    plant.reset(x0, np.random.default_rng([seed, 2]))
    periods = int(round(scenario.run.duration / spec.period))
    ts, xs, us, sep, contacts, solve, relaxed = [0.0], [plant.measure()], [], [], [], [], []
    failure = None
    cost = 0.0
    start, cpu_start = time.perf_counter(), time.process_time()
    for _ in range(periods):
        x, t = xs[-1], ts[-1]
        if delayed is None:
            plan = ctrl.solve(x, t)
            u = np.clip(plan.u[0], -spec.u_max, spec.u_max)
            schedule: Any = ConstantInput(u)
        else:
            schedule, plan = delayed.decide(x, t)
            u = schedule.sample(np.zeros(1))[0]
        cost += spec.period * problem.stage_cost(x, u, t)
        seg = plant.advance(schedule, steps)
        us.append(u)
        solve.append(plan.solve_time)
        relaxed.append(plan.relaxed)
        sep.append(seg.extra["min_separation"][1:] if ts[-1] > 0 else seg.extra["min_separation"])
        contacts.append(
            seg.extra["rover_contacts"][1:] if ts[-1] > 0 else seg.extra["rover_contacts"]
        )
        ts.append(float(seg.t[-1]))
        xs.append(seg.x[-1])
        if seg.failure is not None:
            failure = f"t = {seg.failure.time:.3f} s: {seg.failure.cause}"
            break
    wall = time.perf_counter() - start
    cpu = time.process_time() - cpu_start
    net = getattr(ctrl, "network", None)
    return FormationLog(
        mode=mode,
        seed=seed,
        t=np.array(ts),
        x=np.array(xs),
        u=np.array(us).reshape(-1, 2 * n),
        slots=problem.slots,
        offsets=offsets,
        min_separation=np.concatenate(sep) if sep else np.zeros(0),
        rover_contacts=np.concatenate(contacts) if contacts else np.zeros(0),
        solve_time=np.array(solve).reshape(-1, n),
        relaxed=np.array(relaxed).reshape(-1, n),
        messages=0 if net is None else net.sent,
        lost=0 if net is None else net.lost,
        collisions=list(plant.collisions),
        failure=failure,
        wall_time=wall,
        cost=cost,
        slot_states=np.array([problem.slots_at(t) for t in ts]),
        cpu_time=cpu,
    )


def formation_metrics(log: FormationLog) -> dict[str, float]:
    """The metrics of one run.

    * ``formation_error`` (m): RMS over all rover pairs and periods of
      ``|p_i - p_j - (d_i - d_j)|``; ``final_formation_error`` the same at the end;
    * ``final_error_max`` / ``final_error_mean`` (m): per-rover distance of the off-axis point
      from its slot at the end;
    * ``min_separation`` (m): the smallest off-axis point distance over every physics step;
    * ``collisions``: rover pairs that touched (first contacts); ``contact_steps``: physics
      steps with a contact;
    * ``solve_time_mean`` / ``solve_time_max`` (s): per rover and period;
    * ``messages`` / ``lost``; ``cost``: ``h sum (e'Q_s e + u'R_s u)`` at the period samples;
    * ``real_time_factor``: simulated time / wall time of the loop; ``failed``: 1 or 0.
    """
    n = log.offsets.shape[0]
    pos = log.x.reshape(len(log.t), n, 4)[:, :, [0, 2]]
    i, j = np.triu_indices(n, 1)
    rel = (pos[:, i] - pos[:, j]) - (log.offsets[i] - log.offsets[j])[None]
    err = np.hypot(rel[..., 0], rel[..., 1])
    slots = log.slots if log.slot_states is None else log.slot_states[-1]
    final = np.hypot(*(pos[-1] - slots.reshape(n, 4)[:, [0, 2]]).T)
    return {
        "formation_error": float(np.sqrt(np.mean(err**2))),
        "final_formation_error": float(np.sqrt(np.mean(err[-1] ** 2))),
        "final_error_max": float(final.max()),
        "final_error_mean": float(final.mean()),
        "min_separation": float(log.min_separation.min()) if log.min_separation.size else math.nan,
        "collisions": float(len(log.collisions)),
        "contact_steps": float(np.count_nonzero(log.rover_contacts)),
        "solve_time_mean": float(log.solve_time.mean()) if log.solve_time.size else math.nan,
        "solve_time_max": float(log.solve_time.max()) if log.solve_time.size else math.nan,
        "messages": float(log.messages),
        "lost": float(log.lost),
        "relaxed": float(log.relaxed.sum()),
        "cost": float(log.cost),
        "real_time_factor": float(log.t[-1] / log.wall_time) if log.wall_time > 0 else math.nan,
        "failed": 0.0 if log.failure is None else 1.0,
    }


def compare_formation(
    scenario: FormationScenario, seed: int, modes: Sequence[str] | None = None
) -> dict[str, FormationLog]:
    """Every mode of ``scenario`` (or ``modes``) on ``seed``, each on a fresh plant."""
    return {m: run_formation(scenario, m, seed) for m in (modes or scenario.run.modes)}


def scaling_scenario(n_rovers: int, duration: float) -> FormationScenario:
    """The scaling benchmark's formation: ``N`` rovers on a 1.5 m grid driving 2 m along -x
    into the same grid, line cost and communication graphs (each rover talks to two), no
    collision penalty (the rovers move in parallel), nominal rovers (no draws)."""
    return parse_formation(
        {
            "name": f"formation_scaling_{n_rovers}_v1",
            "formation": {
                "n_rovers": n_rovers,
                "shape": "grid",
                "spacing": 1.5,
                "graph": "line",
                "comm_graph": "line",
                "start": "shifted",
                "start_radius": 2.0,
            },
            "plant": {"dt": 0.002},
            "run": {"duration": duration, "seeds": [0], "modes": ["distributed"]},
        },
        f"scaling benchmark N = {n_rovers}",
    )


def scaling_rows(
    ns: Sequence[int], duration: float, mode: str = "distributed"
) -> list[dict[str, float]]:
    """Closed-loop real-time factor and cost per physics step for each ``N`` in ``ns``.

    Each row: ``n_rovers``, ``rtf`` (simulated / wall time of the loop), ``rtf_cpu`` (simulated
    time / this process's CPU time over the loop: less sensitive to other jobs on the
    machine), ``us_per_physics_step``
    (wall time per physics step, controller included), ``us_per_rover_step`` (that / N),
    ``solve_ms_per_period`` (all rovers' controller time per period) and
    ``mj_step_us`` (a bare ``mj_step`` of the same world, the physics floor). ``N = 1`` is
    run as two rovers' worth of nothing: the single rover plant is not a formation, so the
    row is the one-rover MuJoCo plant under the same per-rover LQ (centralised on one rover).
    """
    import mujoco

    rows = []
    for n in ns:
        if n == 1:
            rows.append(_single_rover_row(duration))
            continue
        sc = scaling_scenario(n, duration)
        plant = build_formation_plant(sc, 0)
        log = run_formation(sc, mode, 0, plant)
        steps = (len(log.t) - 1) * int(round(sc.formation.period / plant.dt))
        t0 = time.perf_counter()
        for _ in range(500):
            mujoco.mj_step(plant.model, plant.data)
        bare = (time.perf_counter() - t0) / 500
        rows.append(
            {
                "n_rovers": float(n),
                "rtf": float(log.t[-1] / log.wall_time),
                "rtf_cpu": float(log.t[-1] / log.cpu_time) if log.cpu_time > 0 else math.nan,
                "us_per_physics_step": log.wall_time / steps * 1e6,
                "us_per_rover_step": log.wall_time / steps / n * 1e6,
                "solve_ms_per_period": float(log.solve_time.sum(axis=1).mean() * 1e3),
                "mj_step_us": bare * 1e6,
                "final_error_max": formation_metrics(log)["final_error_max"],
            }
        )
    return rows


def _single_rover_row(duration: float) -> dict[str, float]:
    """The ``N = 1`` row: the one-rover plant driven 2 m by the same per-rover LQ."""
    import mujoco

    from harness.plants import mujoco_rover
    from rhc.models import double_integrator_2d

    plant = mujoco_rover.build(mujoco_rover.Params(), double_integrator_2d())
    problem = FormationProblem(offsets=np.zeros((1, 2)))
    ctrl = CentralisedFormationRHC(problem)
    plant.reset(np.array([-2.0, 0.0, 0.0, 0.0]), np.random.default_rng(0))
    steps = int(round(problem.period / plant.dt))
    periods = int(round(duration / problem.period))
    x = plant.measure()
    start, cpu_start = time.perf_counter(), time.process_time()
    for _ in range(periods):
        u = np.clip(ctrl.solve(x).u[0], -2.0, 2.0)
        x = plant.advance(ConstantInput(u), steps).x[-1]
    wall = time.perf_counter() - start
    cpu = time.process_time() - cpu_start
    t0 = time.perf_counter()
    for _ in range(500):
        mujoco.mj_step(plant.model, plant.data)
    bare = (time.perf_counter() - t0) / 500
    return {
        "n_rovers": 1.0,
        "rtf": periods * problem.period / wall,
        "rtf_cpu": periods * problem.period / cpu if cpu > 0 else math.nan,
        "us_per_physics_step": wall / (periods * steps) * 1e6,
        "us_per_rover_step": wall / (periods * steps) * 1e6,
        "solve_ms_per_period": math.nan,
        "mj_step_us": bare * 1e6,
        "final_error_max": float(np.hypot(x[0], x[2])),
    }


SUMMARY_KEYS = (
    "cost",
    "formation_error",
    "final_error_max",
    "min_separation",
    "collisions",
    "failed",
    "solve_time_mean",
    "messages",
    "real_time_factor",
)
"""The metrics of :func:`summarize` (mean over seeds; ``min_separation`` also its minimum,
``collisions`` and ``failed`` also the number of seeds with one)."""


def summarize(
    scenario: FormationScenario,
    seeds: Sequence[int],
    executor: Any | None = None,
    chunks: int = 2,
) -> dict[str, dict[str, Any]]:
    """Every mode of ``scenario`` on every seed: per mode the means of :data:`SUMMARY_KEYS`,
    the worst ``min_separation``, the seeds with a collision or a failure, and the
    distributed modes' cost relative to ``centralised`` on the same seeds (mean and max).
    ``executor`` and ``chunks``: as :func:`run_formation`."""
    per: dict[str, list[dict[str, float]]] = {m: [] for m in scenario.run.modes}
    for seed in seeds:
        for mode in scenario.run.modes:
            log = run_formation(scenario, mode, seed, executor=executor, chunks=chunks)
            per[mode].append(formation_metrics(log))
    out: dict[str, dict[str, Any]] = {}
    for mode, rows in per.items():
        summary: dict[str, Any] = {k: float(np.mean([r[k] for r in rows])) for k in SUMMARY_KEYS}
        summary["min_separation_worst"] = float(min(r["min_separation"] for r in rows))
        summary["seeds_with_collision"] = [
            s for s, r in zip(seeds, rows, strict=True) if r["collisions"] > 0
        ]
        summary["seeds_failed"] = [s for s, r in zip(seeds, rows, strict=True) if r["failed"]]
        if "centralised" in per and mode != "centralised":
            ratio = [r["cost"] / c["cost"] for r, c in zip(rows, per["centralised"], strict=True)]
            summary["cost_vs_centralised_mean"] = float(np.mean(ratio))
            summary["cost_vs_centralised_max"] = float(np.max(ratio))
        out[mode] = summary
    return out


@contextmanager
def formation_executor(workers: int = 0, scheduler: str | None = None) -> Iterator[tuple[Any, int]]:
    """``(executor, chunks)`` for the distributed rovers' parallel QPs: ``workers``
    processes (started once, ``spawn``), or the workers of the Dask cluster at ``scheduler``
    (``"tcp://host:8786"``; needs ``pip install -e ".[distributed]"``); ``(None, 1)`` for
    neither (in this process). Closed on exit."""
    if scheduler:
        from distributed import Client

        client = Client(scheduler)
        try:
            yield client.get_executor(), max(1, len(client.scheduler_info()["workers"]))
        finally:
            client.close()
    elif workers > 0:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
        try:
            yield pool, workers
        finally:
            pool.shutdown(cancel_futures=True)
    else:
        yield None, 1


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m harness.formation NAME [--seeds N] [--modes a,b] [--workers W | --scheduler
    ADDR]``: :func:`summarize` of the modes (default: the scenario's) over seeds ``0..N-1``
    (default: the scenario's seeds), printed as JSON; the distributed rovers' own QPs in ``W``
    processes or on a Dask cluster."""
    import argparse
    import json
    import sys

    parser = argparse.ArgumentParser(prog="python -m harness.formation")
    parser.add_argument("scenario", help="formation scenario name or .toml path")
    parser.add_argument("--seeds", type=int, default=None, help="run seeds 0..N-1")
    parser.add_argument("--workers", type=int, default=0, help="processes for the rovers' QPs")
    parser.add_argument("--scheduler", default=None, help="Dask scheduler address")
    parser.add_argument("--modes", default=None, help="comma-separated modes (default: the file's)")
    args = parser.parse_args(argv)
    if args.workers < 0:
        print(f"error: --workers: found {args.workers}; expected an integer >= 0", file=sys.stderr)
        return 2
    try:
        scenario = load_formation(args.scenario)
    except FormationScenarioError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.modes:
        modes = tuple(m.strip() for m in args.modes.split(","))
        unknown = [m for m in modes if m not in MODES]
        if unknown:
            print(
                f"error: --modes: found {unknown[0]!r}; expected one of {', '.join(MODES)}",
                file=sys.stderr,
            )
            return 2
        scenario = replace(scenario, run=replace(scenario.run, modes=modes))
    seeds = list(range(args.seeds)) if args.seeds else list(scenario.run.seeds)
    with formation_executor(args.workers, args.scheduler) as (executor, chunks):
        summary = summarize(scenario, seeds, executor, chunks)
    print(json.dumps({"scenario": scenario.name, "seeds": len(seeds), **summary}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
