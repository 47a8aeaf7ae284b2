"""Formation runs as the command line writes them: recorded runs, metrics, tables, run folders.

:func:`harness.formation.run_formation` keeps the period samples of a run; a run folder and
its video also need every physics step's poses. :func:`record_formation` runs a mode on a
plant wrapped in a :class:`PoseRecorder` and returns a :class:`FormationRecord`: the
:class:`~harness.formation.FormationLog` plus the per-step times, states, inputs and MuJoCo
``qpos`` of all rovers and the plant failure. A record has what
:func:`harness.artifacts.write_run_folder` writes of a log (``save_npz``, ``to_step_table``,
``failure``) and what a video replays (``t``, ``x``, ``u``, ``extra["qpos"]``).

Also here: telling a formation scenario from a one-OCP scenario (:func:`is_formation`),
loading it with ``--set`` overrides (:func:`load_formation_with`), its resolved form for the
run folder (:func:`resolved_formation`), the per-run metrics of the folder
(:func:`record_metrics`) and the results table (:func:`results_table`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from harness.formation import (
    FormationLog,
    FormationScenario,
    FormationScenarioError,
    build_formation_plant,
    formation_metrics,
    list_formations,
    parse_formation,
    run_formation,
)
from harness.plants.base import PlantFailure
from harness.runner import StepTable
from harness.scenario import ScenarioError, apply_set_options
from harness.typed_toml import FieldError, build_dataclass, parse_toml, plain, read_config

TABLE_KEYS = (
    "formation_error",
    "final_error_max",
    "min_separation",
    "collisions",
    "cost",
    "solve_time_mean",
    "messages",
    "lost",
    "failed",
)
"""Columns of the printed and written results table (besides the mode)."""


def is_formation(path_or_name: str) -> bool:
    """Whether ``path_or_name`` names a formation scenario: a name in the formation library,
    or a ``.toml`` file with a ``[formation]`` table (a file that does not decode is left to
    the one-OCP reader, which reports it)."""
    if path_or_name in list_formations():
        return True
    path = Path(path_or_name)
    if path.suffix != ".toml" or not path.is_file():
        return False
    try:
        data = parse_toml(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, FieldError):
        return False
    return isinstance(data.get("formation"), dict)


def load_formation_with(
    path_or_name: str, overrides: Mapping[str, Any] | None = None
) -> FormationScenario:
    """Read a formation scenario with ``--set`` overrides applied before validation.

    Raises:
        FormationScenarioError: the file is missing or malformed, an override's path does not
            lead into it, or a field is invalid (one line naming file and field).
    """
    from harness.formation import FORMATION_DIR

    path, data = read_config(
        path_or_name, FORMATION_DIR, "formation scenario", FormationScenarioError
    )
    try:
        data = apply_set_options(data, overrides or {}, str(path))
    except ScenarioError as err:
        raise FormationScenarioError(str(err)) from None
    return parse_formation(data, str(path))


def resolved_formation(scenario: FormationScenario) -> dict[str, Any]:
    """Every field of ``scenario``, defaults filled in, as plain values (``parse_formation``
    of it gives the same formation, network, run and plant parameters)."""
    from harness.plants import mujoco_formation

    formation = asdict(scenario.formation)
    net = scenario.network
    formation["network"] = {
        "delay": net.delay,
        "loss": net.loss,
        "links": [asdict(link) for link in net.links],
    }
    if not net.links:
        del formation["network"]["links"]
    if math.isinf(formation["compat"]):  # no bound: the default, which a file cannot spell
        del formation["compat"]
    params = build_dataclass(mujoco_formation.Params, scenario.plant, "plant", skip=("n_rovers",))
    plant = {k: v for k, v in asdict(params).items() if k != "n_rovers"}
    return plain(
        {
            "name": scenario.name,
            "description": scenario.description,
            "formation": formation,
            "plant": plant,
            "run": asdict(scenario.run),
        }
    )


class PoseRecorder:
    """A formation plant that keeps every physics step of its segments since the last reset.

    Every attribute but :meth:`reset` and :meth:`advance` is the wrapped plant's.

    Attributes:
        t: Step times, list of ``(n,)`` arrays in s; x: states ``(n, 4N)``; u: inputs
            ``(n, 2N)`` (one row fewer than the states overall); qpos: ``(n, 9N)``.
        failure: The plant failure that stopped a segment, or None.
    """

    def __init__(self, plant: Any) -> None:
        self.plant = plant
        self.t: list[np.ndarray] = []
        self.x: list[np.ndarray] = []
        self.u: list[np.ndarray] = []
        self.qpos: list[np.ndarray] = []
        self.failure: PlantFailure | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self.plant, name)

    def reset(self, x0: np.ndarray, rng: np.random.Generator) -> None:
        """Reset the plant and forget what was recorded."""
        self.plant.reset(x0, rng)
        self.t, self.x, self.u, self.qpos, self.failure = [], [], [], [], None

    def advance(self, schedule: Any, n_steps: int) -> Any:
        """Advance the plant; keep the segment's steps (its first row only for the first)."""
        seg = self.plant.advance(schedule, n_steps)
        first = 0 if not self.t else 1
        qpos = np.asarray(seg.extra["qpos"])
        self.t.append(np.asarray(seg.t)[first:])
        self.x.append(np.asarray(seg.x)[first:])
        self.qpos.append(qpos[first:])
        self.u.append(np.asarray(seg.u))
        if seg.failure is not None:
            self.failure = seg.failure
        return seg


@dataclass
class FormationRecord:
    """One recorded formation run: its :class:`FormationLog` and every physics step.

    Attributes:
        log: The period-sampled log of :func:`harness.formation.run_formation`.
        t: Physics-step times ``(n,)`` s; x: stacked off-axis states ``(n, 4N)``;
            u: inputs ``(n-1, 2N)`` held on each step; qpos: every rover's pose ``(n, 9N)``.
        failure: The plant failure (``time`` s, ``cause``) or None.
        centre: The formation centre ``(x, y)`` m; floor_half_size: the arena's, m;
        geometry: the rovers' ``RoverGeometry`` before the per-rover draws (for replay).
    """

    log: FormationLog
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    qpos: np.ndarray
    failure: PlantFailure | None = None
    centre: tuple[float, float] = (0.0, 0.0)
    floor_half_size: float = 4.0
    geometry: Any = None
    extra: dict[str, np.ndarray] = field(init=False)

    def __post_init__(self) -> None:
        self.extra = {"qpos": self.qpos}

    @property
    def n_rovers(self) -> int:
        """``N``."""
        return int(self.log.offsets.shape[0])

    def save_npz(self, path: str | Path) -> None:
        """Every array of the run into one ``.npz`` (names as the attributes; the log's
        period samples as ``t_period``, ``x_period``, ``u_period``, the slots' positions then
        as ``slot_path`` ``(K+1, N, 2)``; collisions ``(k, 3)`` rows ``(t s, i, j)``)."""
        lg = self.log
        np.savez_compressed(
            path,
            t=self.t,
            x=self.x,
            u=self.u,
            qpos=self.qpos,
            t_period=lg.t,
            x_period=lg.x,
            u_period=lg.u,
            slots=lg.slots,
            slot_path=slot_path(lg),
            offsets=lg.offsets,
            min_separation=lg.min_separation,
            rover_contacts=lg.rover_contacts,
            solve_time=lg.solve_time,
            relaxed=lg.relaxed,
            collisions=np.array(lg.collisions, dtype=float).reshape(-1, 3),
        )

    def to_step_table(self) -> StepTable:
        """Per-period rows: ``t``, each rover's state and applied input, its solve time and
        whether its compatibility bound was dropped, and the formation error then (m)."""
        lg, n = self.log, self.n_rovers
        names = ("px", "vx", "py", "vy")
        columns = ["t"]
        for i in range(n):
            columns += [f"{s}{i}" for s in names]
            columns += [f"ux{i}", f"uy{i}", f"solve_time{i}", f"relaxed{i}"]
        columns.append("formation_error")
        err = formation_error_series(lg.x, lg.offsets)
        rows = []
        for k in range(lg.u.shape[0]):
            row: list[Any] = [float(lg.t[k])]
            for i in range(n):
                row += [float(v) for v in lg.x[k, 4 * i : 4 * i + 4]]
                row += [float(lg.u[k, 2 * i]), float(lg.u[k, 2 * i + 1])]
                row += [float(lg.solve_time[k, i]), int(lg.relaxed[k, i])]
            row.append(float(err[k]))
            rows.append(tuple(row))
        return StepTable(tuple(columns), tuple(rows))


def slot_path(log: FormationLog) -> np.ndarray:
    """The slots' positions ``(K+1, N, 2)`` m at the log's period starts ``log.t``: moving with
    the formation centre's path (``log.slot_states``), or the fixed ``log.slots`` throughout."""
    n = log.offsets.shape[0]
    states = getattr(log, "slot_states", None)
    if states is None:
        states = np.tile(np.asarray(log.slots).reshape(1, 4 * n), (len(log.t), 1))
    return np.asarray(states, dtype=float).reshape(-1, n, 4)[:, :, [0, 2]]


def formation_error_series(x: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """RMS over all rover pairs of ``|p_i - p_j - (d_i - d_j)|`` at each row of ``x``
    ``(K, 4N)``; ``offsets`` ``(N, 2)`` m. Returns ``(K,)`` m (the per-instant term of
    :func:`harness.formation.formation_metrics`' ``formation_error``)."""
    n = offsets.shape[0]
    pos = np.asarray(x).reshape(-1, n, 4)[:, :, [0, 2]]
    i, j = np.triu_indices(n, 1)
    rel = (pos[:, i] - pos[:, j]) - (offsets[i] - offsets[j])[None]
    return np.sqrt(np.mean(rel[..., 0] ** 2 + rel[..., 1] ** 2, axis=1))


def record_formation(scenario: FormationScenario, mode: str, seed: int) -> FormationRecord:
    """Run ``mode`` of ``scenario`` on ``seed`` (as :func:`harness.formation.run_formation`,
    on a fresh plant) and keep every physics step."""
    plant = build_formation_plant(scenario, seed)
    recorder = PoseRecorder(plant)
    log = run_formation(scenario, mode, seed, recorder)
    u = np.concatenate(recorder.u) if recorder.u else np.zeros((0, 2 * len(log.offsets)))
    return FormationRecord(
        log=log,
        t=np.concatenate(recorder.t),
        x=np.concatenate(recorder.x),
        u=u,
        qpos=np.concatenate(recorder.qpos),
        failure=recorder.failure,
        centre=(float(scenario.formation.centre[0]), float(scenario.formation.centre[1])),
        floor_half_size=float(plant.params.floor_half_size),
        geometry=plant.params.geometry(),
    )


def record_metrics(record: FormationRecord) -> dict[str, float]:
    """:func:`harness.formation.formation_metrics` of the run, plus per rover ``i``:
    ``final_error_rover<i>`` (m, off-axis point to slot at the end) and
    ``solve_time_mean_rover<i>`` (s per period)."""
    lg = record.log
    out = formation_metrics(lg)
    n = record.n_rovers
    pos = lg.x[-1].reshape(n, 4)[:, [0, 2]]
    final = np.hypot(*(pos - slot_path(lg)[-1]).T)
    for i in range(n):
        out[f"final_error_rover{i}"] = float(final[i])
        column = lg.solve_time[:, i]
        out[f"solve_time_mean_rover{i}"] = float(column.mean()) if column.size else math.nan
    return out


def results_table(
    metrics: Mapping[str, Mapping[str, float]],
) -> tuple[list[str], list[list[Any]]]:
    """Header and rows of the results table: one row per mode, :data:`TABLE_KEYS`."""
    rows = [[mode, *(m.get(k, math.nan) for k in TABLE_KEYS)] for mode, m in metrics.items()]
    return ["mode", *TABLE_KEYS], rows


def rover_table(
    metrics: Mapping[str, Mapping[str, float]], n_rovers: int
) -> tuple[list[str], list[list[Any]]]:
    """Header and rows of the per-rover table: mode, rover, final error (m), mean solve
    time (s)."""
    rows = [
        [mode, i, m[f"final_error_rover{i}"], m[f"solve_time_mean_rover{i}"]]
        for mode, m in metrics.items()
        for i in range(n_rovers)
    ]
    return ["mode", "rover", "final_error", "solve_time_mean"], rows


def check_modes(scenario: FormationScenario, modes: Sequence[str]) -> None:
    """Raise FormationScenarioError (one line) when a mode is not a formation mode."""
    from harness.formation import MODES

    for mode in modes:
        if mode not in MODES:
            raise FormationScenarioError(
                f"{scenario.source}: mode {mode!r}: expected one of {', '.join(MODES)}"
            )


def shape_order(slots: np.ndarray) -> tuple[int, ...]:
    """The slots ``(N, 2)`` in angular order about their centroid: the desired shape's
    polygon drawn by the figures and the video."""
    s = np.asarray(slots, dtype=float)
    c = s.mean(axis=0)
    return tuple(int(i) for i in np.argsort(np.arctan2(s[:, 1] - c[1], s[:, 0] - c[0])))


def folder_files(
    title: str, metrics: Mapping[str, Mapping[str, float]], n_rovers: int
) -> tuple[dict[str, str], str]:
    """The results tables of a formation run folder (file name -> text) and their printed
    form: one row per mode (:data:`TABLE_KEYS`), and one per mode and rover."""
    from harness import tables

    head, rows = results_table(metrics)
    rhead, rrows = rover_table(metrics, n_rovers)
    printed = (
        tables.plain_table(head, rows)
        + "\n\nper rover (final error m, mean solve time s):\n"
        + tables.plain_table(rhead, rrows)
    )
    md = (
        f"# {title}\n\n"
        + tables.markdown_table(head, rows)
        + "\nPer rover: distance of its off-axis point from its slot at the end (m) and mean "
        "solve time per period (s).\n\n" + tables.markdown_table(rhead, rrows)
    )
    files = {
        "results_table.md": md,
        "results_table.csv": tables.csv_table(head, rows),
        "rovers.csv": tables.csv_table(rhead, rrows),
    }
    return files, printed
