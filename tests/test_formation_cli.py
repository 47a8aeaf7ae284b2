"""Formation scenarios through ``rhc-harness``: run folders, metrics against their definitions
recomputed from the saved trajectories, one-line refusals, list / show, regress, determinism.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from harness import cli
from harness.formation import parse_formation
from harness.formation_runs import load_formation_with, record_formation
from harness.plants.rover_model import ROVER_NQ
from rhc.formation import neighbour_graph

SHORT = ["--set", "run.duration=1.0"]


def _run(argv, capsys):
    code = cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("formation_cli") / "run"
    code = cli.main(["compare", "formation_square_v1", *SHORT, "--seed", "2", "--out", str(out)])
    assert code == 0
    return out


def test_compare_writes_the_run_folder(folder):
    manifest = json.loads((folder / "manifest.json").read_text())
    modes = ["centralised", "distributed", "distributed_ideal"]
    assert manifest["modes"] == modes
    assert manifest["failures"] == {m: None for m in modes}
    for name in (
        "metrics.json",
        "results_table.md",
        "results_table.csv",
        "rovers.csv",
        "scenario.toml",
        "formation_paths.png",
        "formation_error.png",
        "separation.png",
        *(f"trajectories_{m}.npz" for m in modes),
        *(f"steps_{m}.csv" for m in modes),
    ):
        assert (folder / name).is_file(), name
    resolved = tomllib.loads((folder / "scenario.toml").read_text())
    assert resolved["run"]["seeds"] == [2] and resolved["run"]["duration"] == 1.0
    # the resolved scenario reads back as the same formation
    again = parse_formation(resolved)
    base = load_formation_with("formation_square_v1", {"run.duration": 1.0})
    assert (again.formation, again.network) == (base.formation, base.network)


def test_metrics_are_their_definitions_on_the_saved_trajectories(folder):
    metrics = json.loads((folder / "metrics.json").read_text())
    n, periods = 4, 10
    comm = neighbour_graph("complete", n)
    for mode, m in metrics.items():
        z = np.load(folder / f"trajectories_{mode}.npz")
        x, slots, offsets = z["x"], z["slots"].reshape(n, 4), z["offsets"]
        assert z["t"].size == periods * 50 + 1 and z["qpos"].shape == (x.shape[0], ROVER_NQ * n)
        pos = x.reshape(-1, n, 4)[:, :, [0, 2]]
        # smallest distance between two off-axis points over every physics step
        gaps = [
            np.linalg.norm(pos[:, i] - pos[:, j], axis=1).min()
            for i in range(n)
            for j in range(i + 1, n)
        ]
        assert m["min_separation"] == pytest.approx(min(gaps), rel=1e-12)
        for i in range(n):  # each rover's off-axis point to its slot at the end
            want = math.hypot(*(pos[-1, i] - slots[i, [0, 2]]))
            assert m[f"final_error_rover{i}"] == pytest.approx(want, rel=1e-12)
            assert m[f"solve_time_mean_rover{i}"] == pytest.approx(z["solve_time"][:, i].mean())
        assert m["final_error_max"] == max(m[f"final_error_rover{i}"] for i in range(n))
        # formation error: RMS over pairs and periods of |p_i - p_j - (d_i - d_j)|
        pp = z["x_period"].reshape(-1, n, 4)[:, :, [0, 2]]
        rel = [
            np.linalg.norm(pp[:, i] - pp[:, j] - (offsets[i] - offsets[j]), axis=1)
            for i in range(n)
            for j in range(i + 1, n)
        ]
        assert m["formation_error"] == pytest.approx(np.sqrt(np.mean(np.square(rel))), rel=1e-12)
        # every rover broadcasts its plan to each of its comm-graph neighbours every period
        want_messages = 0 if mode == "centralised" else periods * int(comm.sum())
        assert m["messages"] == want_messages
        assert m["collisions"] == 0 and m["failed"] == 0
    assert metrics["distributed_ideal"]["lost"] == 0


def test_results_tables_hold_every_mode(folder):
    md = (folder / "results_table.md").read_text()
    rows = (folder / "rovers.csv").read_text().splitlines()
    assert all(f"| {m} |" in md for m in ("centralised", "distributed", "distributed_ideal"))
    assert rows[0] == "mode,rover,final_error,solve_time_mean" and len(rows) == 1 + 3 * 4


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--set", "formation.shape=blob"], "formation.shape: found 'blob'"),
        (["--set", "formation.nope=1"], "formation.nope: unknown key"),
        (["--set", "nosuch.table=1"], "--set nosuch.table"),
        (["--modes", "centralised,bogus"], "mode 'bogus': expected one of"),
        (["--report"], "--report: a formation scenario has no HTML report"),
        (["--snapshot", "99"], "--snapshot 99 s: after the run's end"),
    ],
)
def test_bad_input_is_one_line_and_nothing_is_run(argv, message, capsys, tmp_path):
    out = tmp_path / "never"
    code, _, err = _run(["compare", "formation_square_v1", *argv, "--out", str(out)], capsys)
    assert code == cli.EXIT_USAGE
    lines = err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in err, err
    assert not out.exists()


def test_an_existing_folder_needs_force(capsys, tmp_path):
    out = tmp_path / "run"
    argv = ["run", "formation_wedge_v1", "--set", "run.duration=0.3", "--out", str(out)]
    assert _run(argv, capsys)[0] == 0
    before = (out / "metrics.json").read_text()
    code, _, err = _run([*argv, "--mode", "distributed"], capsys)
    assert code == cli.EXIT_USAGE and "exists; pass --force" in err
    assert (out / "metrics.json").read_text() == before  # untouched
    assert _run([*argv, "--mode", "distributed", "--force"], capsys)[0] == 0
    assert list(json.loads((out / "metrics.json").read_text())) == ["distributed"]


def test_list_and_show_know_the_formations(capsys):
    code, out, _ = _run(["list"], capsys)
    assert code == 0
    for name in ("formation_square_v1", "formation_wedge_v1", "formation_swap_v1"):
        (line,) = [ln for ln in out.splitlines() if ln.startswith(name + " ")]
        assert "formation" in line and "golden" in line
    code, out, _ = _run(["show", "formation_swap_v1", "--set", "formation.w_rel=0.2"], capsys)
    shown = parse_formation(tomllib.loads(out))
    assert code == 0 and shown.formation.w_rel == 0.2 and shown.formation.n_rovers == 8


def test_same_seed_same_logs_other_seed_other_logs():
    scenario = load_formation_with("formation_square_v1", {"run.duration": 0.6})
    a, b, c = (record_formation(scenario, "distributed", s) for s in (4, 4, 5))
    for name in ("t", "x", "u", "qpos"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    for name in ("x", "u", "slots", "min_separation", "relaxed"):
        np.testing.assert_array_equal(getattr(a.log, name), getattr(b.log, name))
    assert (a.log.messages, a.log.lost, a.log.cost) == (b.log.messages, b.log.lost, b.log.cost)
    assert not np.array_equal(a.x, c.x)


def test_regress_blesses_checks_and_flags_a_changed_golden(capsys, tmp_path):
    text = Path("harness/scenarios/formations/formation_square_v1.toml").read_text()
    short = tmp_path / "formation_square_v1.toml"
    short.write_text(text.replace("duration = 15.0", "duration = 0.5"))
    goldens = tmp_path / "goldens"
    code, out, _ = _run(["regress", "--bless", str(short), "--goldens", str(goldens)], capsys)
    assert code == 0 and "blessed" in out
    path = goldens / "formations" / "formation_square_v1.json"
    data = json.loads(path.read_text())
    assert set(data["modes"]) == {"centralised", "distributed", "distributed_ideal"}
    code, out, _ = _run(["regress", str(short), "--goldens", str(goldens)], capsys)
    assert code == 0 and "formation_square_v1: ok" in out
    data["modes"]["distributed"]["cost"] *= 1.0 + 1e-5  # outside the 1e-6 band
    path.write_text(json.dumps(data))
    code, out, _ = _run(["regress", str(short), "--goldens", str(goldens)], capsys)
    assert code == cli.EXIT_FAILED and "MISMATCH" in out and "FAIL distributed" in out
