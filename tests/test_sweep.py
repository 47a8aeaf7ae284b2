"""Sweeps: expansion, identical results on every executor, resume, crashes, killed workers."""

from __future__ import annotations

import json
import math
import os
import signal
import tomllib
from pathlib import Path

import numpy as np
import pytest

from harness.sweeps import cli as sweep_cli
from harness.sweeps import records
from harness.sweeps import run as sw
from harness.sweeps import spec as sweep_spec

BASE = """
name = "tiny_sweep_base_v1"
[plant]
kind = "ode"
dt = 0.05
[model]
name = "double_integrator_2d"
[ocp]
horizon = 2.0
Q = [1.0, 1.0, 1.0, 1.0]
R = [1.0, 1.0]
terminal = "lyapunov"
[solver]
name = "lq_exact"
[controller]
modes = ["unmodified", "corrected"]
period = 0.25
delay_source = "simulated"
correction = "unconstrained"
[[disturbance]]
kind = "uniform_random"
amp = 0.5
period = 0.25
[run]
x0 = [1.0, 0.0, -1.0, 0.5]
duration = 2.0
seeds = [0]
"""

SWEEP = """
[sweep]
seeds = 3
[sweep.grid]
"disturbance.0.amp" = [0.2, 0.6]
"""

DETERMINISTIC = ("final_error", "ultimate_bound", "g_max", "bh", "t_end")
"""Metrics that depend only on the simulation (not on wall-clock solve times)."""


def calm(t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A harmless user disturbance."""
    return np.zeros(4)


def exploding(t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A user disturbance that raises after 1 s."""
    if t > 1.0:
        raise RuntimeError("boom: the user function failed")
    return np.zeros(4)


def _spec(extra: str = SWEEP) -> sweep_spec.SweepSpec:
    return sweep_spec.parse_sweep(tomllib.loads(BASE + extra), source="tiny.toml")


def _deterministic(records):
    return {
        rid: (rec["status"], tuple(rec["metrics"][k] for k in DETERMINISTIC))
        for rid, rec in records.items()
    }


def test_expansion_ids_and_overrides():
    spec = _spec()
    tasks = spec.tasks()
    assert len(tasks) == 2 * 3 * 2
    assert len({t.run_id for t in tasks}) == 12
    assert [t.run_id for t in _spec().tasks()] == [t.run_id for t in tasks]  # stable
    amps = sorted({t.scenario["disturbance"][0]["amp"] for t in tasks})
    assert amps == [0.2, 0.6]
    assert {t.seed for t in tasks} == {0, 1, 2}
    assert sweep_spec.run_id({"a": 1}, 0, "corrected") != sweep_spec.run_id(
        {"a": 1}, 1, "corrected"
    )
    data = sweep_spec.apply_overrides(
        {"plant": {"kind": "ode", "dt": 0.01}}, {"plant.params.dt": 0.02}
    )
    assert data["plant"]["dt"] == 0.02


def test_random_draws_are_seeded_and_in_range():
    extra = """
[sweep]
seeds = 1
samples = 5
random_seed = 4
[sweep.random]
"disturbance.0.amp" = { dist = "uniform", low = 0.1, high = 0.3 }
"""
    a, b = _spec(extra), _spec(extra)
    amps = [p["disturbance.0.amp"] for p in a.points]
    assert amps == [p["disturbance.0.amp"] for p in b.points]
    rng = np.random.default_rng(4)
    np.testing.assert_allclose(amps, rng.uniform(0.1, 0.3, size=5), rtol=0, atol=0)


def test_bad_sweep_files_are_rejected_with_the_field():
    with pytest.raises(sweep_spec.SweepError, match="no table 'plantt'"):
        _spec('[sweep]\n[sweep.grid]\n"plantt.dt" = [0.1]\n')
    with pytest.raises(sweep_spec.SweepError, match="controller.period"):
        _spec('[sweep]\n[sweep.grid]\n"controller.period" = [0.33]\n')
    with pytest.raises(sweep_spec.SweepError, match="sweep.seeds"):
        _spec("[sweep]\nseeds = 0\n")
    with pytest.raises(
        sweep_spec.SweepError,
        match=r"^tiny.toml: sweep.random.\"run.duration\".dist: unknown distribution 'gamma' ",
    ):
        _spec('[sweep]\nsamples = 2\n[sweep.random]\n"run.duration" = { dist = "gamma" }\n')
    with pytest.raises(
        sweep_spec.SweepError, match=r"^tiny.toml: sweep.seed: unknown key 'seed'; did you mean"
    ):
        _spec("[sweep]\nseed = 3\n")


def test_local_and_dask_give_identical_results(tmp_path: Path):
    from harness.experiment import run_scenario
    from harness.scenario import parse_scenario

    spec = _spec()
    inline = sw.run_sweep(spec, tmp_path / "inline", workers=0)
    assert inline.complete and inline.finished == 12 and inline.failed == 0
    local = sw.run_sweep(spec, tmp_path / "local", workers=2)
    assert local.complete and local.finished == 12
    assert {r["worker_pid"] for r in local.records.values()} != {os.getpid()}

    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True) as cluster:
        with Client(cluster) as client:
            dask = sw.run_sweep(spec, tmp_path / "dask", scheduler=client)
    assert dask.complete and dask.finished == 12
    for rec in inline.records.values():
        # ODE plant: g is the disturbance, |g| <= amp * sqrt(4 components) (rounding slack).
        amp = rec["params"]["disturbance.0.amp"]
        assert 0 < rec["metrics"]["g_max"] <= 2 * amp + 1e-12
        assert rec["metrics"]["bh"] == pytest.approx(rec["metrics"]["g_max"] * 0.25, rel=1e-12)
    want = _deterministic(inline.records)
    # Same seeds, same simulation on every executor: bit-identical floats.
    assert _deterministic(local.records) == want
    assert _deterministic(dask.records) == want

    # Independent truth: the same run done directly in this process.
    task = spec.tasks()[5]
    log = run_scenario(parse_scenario(task.scenario), task.mode, task.seed)
    assert inline.records[task.run_id]["metrics"]["final_error"] == float(np.linalg.norm(log.x[-1]))
    # Summary table: one row per run, the grid parameter and the metrics as columns.
    rows = (tmp_path / "local" / "summary.csv").read_text().splitlines()
    assert len(rows) == 13
    header = rows[0].split(",")
    assert {"run_id", "mode", "seed", "disturbance.0.amp", "status", "final_error"} <= set(header)


def test_resume_after_interruption_recomputes_nothing(tmp_path: Path):
    spec = _spec()
    out = tmp_path / "sweep"
    seen: list[str] = []

    def stop_after_four(record, finished, total):
        seen.append(record["run_id"])
        if len(seen) == 4:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sw.run_sweep(spec, out, workers=0, progress=stop_after_four)
    first = {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.json")}
    assert sorted(first) == sorted(f"{r}.json" for r in seen)
    with pytest.raises(sweep_spec.SweepError, match="resume"):
        sw.run_sweep(spec, out, workers=0)  # an existing sweep folder is not overwritten
    again: list[str] = []
    result = sw.run_sweep(
        spec, out, workers=0, resume=True, progress=lambda r, f, t: again.append(r["run_id"])
    )
    assert result.complete and result.skipped == 4 and result.finished == 8
    assert not set(again) & set(seen)  # nothing finished is recomputed
    files = sorted((out / "runs").glob("*.json"))
    assert len(files) == 12  # nothing duplicated
    for name, mtime in first.items():
        assert (out / "runs" / name).stat().st_mtime_ns == mtime
    rows = (out / "summary.csv").read_text().splitlines()
    assert len(rows) == 13 and len({r.split(",")[0] for r in rows[1:]}) == 12
    nothing = sw.run_sweep(spec, out, workers=0, resume=True)
    assert nothing.finished == 0 and nothing.skipped == 12


def test_a_crashing_run_is_recorded_and_the_sweep_goes_on(tmp_path: Path, monkeypatch):
    from harness import plugins

    monkeypatch.setattr(plugins, "_ALLOWED", {"tests.test_sweep"})  # as --plugin would
    extra = """
[[disturbance]]
kind = "callable"
target = "tests.test_sweep:calm"
[sweep]
seeds = 2
modes = ["corrected"]
[sweep.grid]
"disturbance.1.target" = ["tests.test_sweep:calm", "tests.test_sweep:exploding"]
"""
    spec = _spec(extra)
    result = sw.run_sweep(spec, tmp_path / "crash", workers=0)
    assert result.complete and result.total == 4
    by_target = {}
    for rec in result.records.values():
        by_target.setdefault(rec["params"]["disturbance.1.target"], []).append(rec)
    assert all(r["status"] == "ok" for r in by_target["tests.test_sweep:calm"])
    bad = by_target["tests.test_sweep:exploding"]
    assert len(bad) == 2 and all(r["status"] in ("failed", "error") for r in bad)
    assert all("boom" in r["cause"] for r in bad)
    assert result.failed == 2
    text = (tmp_path / "crash" / "summary.csv").read_text()
    assert text.count("boom") == 2


def test_killed_worker_loses_nothing_and_resume_completes(tmp_path: Path):
    spec = _spec(SWEEP.replace("seeds = 3", "seeds = 10"))  # 40 runs in batches of 3
    out = tmp_path / "killed"
    before: dict[str, dict] = {}

    def kill_one_worker(record, finished, total):
        before[record["run_id"]] = record
        if len(before) == 1:
            os.kill(record["worker_pid"], signal.SIGKILL)

    first = sw.run_sweep(spec, out, workers=2, progress=kill_one_worker)
    assert not first.complete and first.pending > 0
    assert "BrokenProcessPool" in first.interruption
    on_disk = records.load_records(out)
    assert set(before) <= set(on_disk)  # every result that came back is kept, unchanged
    for rid, rec in before.items():
        assert json.loads((out / "runs" / f"{rid}.json").read_text()) == rec
    second = sw.run_sweep(spec, out, workers=2, resume=True)
    assert second.complete and second.skipped == len(on_disk)
    assert second.finished == 40 - len(on_disk)
    assert len(list((out / "runs").glob("*.json"))) == 40
    for rid, rec in before.items():
        assert second.records[rid] == rec  # kept as it was, not recomputed


def test_plots_are_written(tmp_path: Path):
    from harness.sweeps.plots import correction_pairs, write_sweep_plots

    spec = _spec('[sweep]\nseeds = 2\n[sweep.grid]\n"disturbance.0.amp" = [0.3]\n')
    result = sw.run_sweep(spec, tmp_path / "p", workers=0)
    pairs = correction_pairs(list(result.records.values()))
    assert len(pairs) == 2  # one (unmodified, corrected) pair per seed
    recs = {(r["mode"], r["seed"]): r for r in result.records.values()}
    bh, ratio = pairs[0]
    seed = 0 if bh == recs[("unmodified", 0)]["metrics"]["bh"] else 1
    want = (
        recs[("corrected", seed)]["metrics"]["final_error"]
        / recs[("unmodified", seed)]["metrics"]["final_error"]
    )
    assert ratio == pytest.approx(want, rel=1e-12)
    paths = write_sweep_plots(tmp_path / "p")
    assert set(paths) == {"final_error_by_mode", "correction_ratio_vs_bh", "ultimate_bound_vs_r"}
    for path in paths.values():
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_library_sweeps_resolve_by_bare_name_and_unknown_names_list_them():
    names = sweep_spec.list_sweeps()
    assert "sweep_thesis_ch4_period_v1" in names and "sweep_thesis_ch4_mc_v1" in names
    by_name = sweep_spec.load_sweep("sweep_thesis_ch4_period_v1")
    by_path = sweep_spec.load_sweep(sweep_spec.SWEEP_DIR / "sweep_thesis_ch4_period_v1.toml")
    assert by_name.fingerprint == by_path.fingerprint
    assert [t.run_id for t in by_name.tasks()] == [t.run_id for t in by_path.tasks()]
    with pytest.raises(
        sweep_spec.SweepError, match="did you mean 'sweep_thesis_ch4_period_v1'"
    ) as err:
        sweep_spec.load_sweep("sweep_thesis_ch4_perod_v1")
    for name in names:  # the message lists every library sweep
        assert name in str(err.value)


X0_BOX_SWEEP = """
[sweep]
seeds = 3
x0_box = [0.5, 0.0, 1.0, 2.0]
[sweep.grid]
"disturbance.0.amp" = [0.2, 0.6]
"""


def test_x0_box_draws_one_initial_state_per_seed_uniformly_in_the_box():
    spec = _spec(X0_BOX_SWEEP)
    x0 = np.array([1.0, 0.0, -1.0, 0.5])
    by_seed: dict[int, set] = {}
    for task in spec.tasks():  # every mode and every grid point of a seed: the same x0
        by_seed.setdefault(task.seed, set()).add(tuple(task.scenario["run"]["x0"]))
    assert all(len(v) == 1 for v in by_seed.values())
    assert len({next(iter(v)) for v in by_seed.values()}) == 3  # seeds differ
    assert spec.fingerprint != _spec().fingerprint  # a folder resumes only the same box
    # Independent truth: U[-w, w] has mean 0, variance w^2 / 3, support [-w, w]. Over 4000
    # seeds the sample mean is within 5 standard errors (w / sqrt(3 * 4000)) of x0 and the
    # sample std within 5 % of w / sqrt(3) (its standard error is about 0.8 % here).
    draws = np.array([spec.initial_state(s) for s in range(4000)]) - x0
    w = np.array([0.5, 0.0, 1.0, 2.0])
    assert np.all(np.abs(draws) <= w)
    assert np.all(np.abs(draws.mean(axis=0)) <= 5 * w / math.sqrt(3 * 4000))
    np.testing.assert_allclose(draws.std(axis=0)[w > 0], (w / math.sqrt(3))[w > 0], rtol=0.05)
    np.testing.assert_array_equal(draws[:, 1], 0.0)  # zero half-width: the base value exactly
    # The run starts where the record says.
    from harness.experiment import run_scenario
    from harness.scenario import parse_scenario

    task = spec.tasks()[3]
    record = sw.execute_run(task)
    log = run_scenario(parse_scenario(task.scenario), task.mode, task.seed)
    np.testing.assert_array_equal(log.x[0], record["x0"])
    np.testing.assert_array_equal(record["x0"], spec.initial_state(task.seed))
    with pytest.raises(
        sweep_spec.SweepError, match=r"sweep.x0_box: found \[1.0, 2.0\]; expected 4"
    ):
        _spec("[sweep]\nx0_box = [1.0, 2.0]\n")
    with pytest.raises(sweep_spec.SweepError, match="half-widths >= 0"):
        _spec("[sweep]\nx0_box = [1.0, -2.0, 0.0, 0.0]\n")


def test_linked_grid_axes_vary_together():
    extra = """
[sweep]
seeds = 1
[sweep.grid]
"disturbance.0.amp, run.duration" = [[0.2, 1.0], [0.6, 1.5]]
"controller.period" = [0.25, 0.5]
"""
    spec = _spec(extra)
    pairs = sorted((p["disturbance.0.amp"], p["run.duration"]) for p in spec.points)
    assert len(spec.points) == 4  # 2 linked pairs x 2 periods, not 2 x 2 x 2
    assert pairs == [(0.2, 1.0), (0.2, 1.0), (0.6, 1.5), (0.6, 1.5)]
    for task in spec.tasks():
        assert (
            task.scenario["run"]["duration"]
            == {0.2: 1.0, 0.6: 1.5}[task.scenario["disturbance"][0]["amp"]]
        )
    with pytest.raises(sweep_spec.SweepError, match="expected a list of 2 values"):
        _spec('[sweep]\n[sweep.grid]\n"disturbance.0.amp, run.duration" = [[0.2]]\n')


def _record(mode: str, seed: int, amp: float, **metrics: float) -> dict:
    return {
        "run_id": sweep_spec.run_id({"a": amp}, seed, mode),
        "mode": mode,
        "seed": seed,
        "params": {"a": amp, "fixed": 1},
        "status": "ok",
        "metrics": metrics,
    }


def test_campaign_tables_count_paired_wins_and_ball_endings():
    from harness.sweeps.campaign import ball_table, grid_axes, markdown_table, win_table

    recs = []
    # amp 0.1: corrected wins on seeds 0 and 1, loses on seed 2; ideal is the reference.
    for seed, (corr, unmod, ideal) in enumerate(
        [(1.0, 2.0, 0.0), (1.0, 3.0, 1.0), (4.0, 3.0, 1.0)]
    ):
        recs.append(_record("corrected", seed, 0.1, final_error=corr, bh=0.2, r_certificate=2.5))
        recs.append(_record("unmodified", seed, 0.1, final_error=unmod, bh=0.2, r_certificate=2.5))
        recs.append(_record("ideal", seed, 0.1, final_error=ideal, bh=0.1, r_certificate=2.5))
    # amp 0.2: one pair only (the unmodified run of seed 1 failed and is left out).
    recs.append(_record("corrected", 0, 0.2, final_error=1.0, bh=0.4))
    recs.append(_record("unmodified", 0, 0.2, final_error=1.0, bh=0.4))  # a tie is no win
    recs.append(_record("corrected", 1, 0.2, final_error=1.0, bh=0.4))
    recs.append({**_record("unmodified", 1, 0.2, final_error=9.0), "status": "failed"})
    assert grid_axes(recs) == ["a"]  # "fixed" takes one value
    rows = win_table(recs, "final_error")
    assert [(r["a"], r["n"], r["wins"]) for r in rows] == [(0.1, 3, 2), (0.2, 1, 0)]
    assert rows[0]["fraction"] == pytest.approx(2 / 3, rel=1e-12)
    assert rows[0]["median_ratio"] == pytest.approx(0.5, rel=1e-12)  # of 1/2, 1/3, 4/3
    # Penalty shares (unmod - corr) / (unmod - ideal): 1/2, 2/2, -1/2 -> median 1/2.
    assert rows[0]["recovered_median"] == pytest.approx(0.5, rel=1e-12)
    balls = ball_table(recs)
    by_mode = {r["mode"]: r for r in balls}
    assert set(by_mode) == {"corrected", "unmodified", "ideal"}  # amp 0.2 has no certificate
    assert (by_mode["corrected"]["inside"], by_mode["corrected"]["n"]) == (2, 3)  # 1, 1 <= 2.5
    assert (by_mode["unmodified"]["inside"], by_mode["ideal"]["inside"]) == (1, 3)  # 2 <= 2.5
    text = markdown_table(rows)
    assert text.splitlines()[0].startswith("| a | n | wins | fraction |")
    assert len(text.splitlines()) == 2 + len(rows)


def test_cli_unknown_bare_name_exits_2_and_lists_the_library(capsys):
    import argparse

    args = argparse.Namespace(
        spec="sweep_no_such_v1", out=None, workers=1, scheduler=None, resume=False, no_plots=True
    )
    assert sweep_cli.sweep_main(args) == 2
    err = capsys.readouterr().err
    assert "no such sweep file" in err
    assert all(name in err for name in sweep_spec.list_sweeps())


def test_local_workers_get_single_threaded_math_libraries(monkeypatch):
    for name in sw.WORKER_THREAD_ENV:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "3")  # a user's choice is kept
    with sw.single_threaded_children():
        assert os.environ["OMP_NUM_THREADS"] == os.environ["OPENBLAS_NUM_THREADS"] == "1"
        assert os.environ["MKL_NUM_THREADS"] == "3"
    assert not {"OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"} & set(os.environ)  # restored
    assert os.environ["MKL_NUM_THREADS"] == "3"


def test_the_start_method_forks_only_where_that_is_safe(tmp_path: Path, monkeypatch):
    monkeypatch.setattr(sw, "fork_is_safe", lambda: True)
    assert sw.resolve_start_method("auto") == "fork"
    assert sw.resolve_start_method("spawn") == "spawn"
    monkeypatch.setattr(sw, "fork_is_safe", lambda: False)
    assert sw.resolve_start_method("auto") == "spawn"
    with pytest.raises(ValueError, match=r"start_method must be one of \('auto', 'spawn'\)"):
        sw.run_sweep(_spec(), tmp_path / "sw", workers=2, start_method="forkserver")
    assert not (tmp_path / "sw").exists()  # refused before the folder was made


FORKED_WORKERS = """
import gc, json, sys, threading
import threadpoolctl
from harness.forking import fork_is_safe
from harness.sweeps import run as sw, spec as sweep_spec

out = {"safe_alone": fork_is_safe()}
stop = threading.Event()
other = threading.Thread(target=stop.wait)
other.start()
out["safe_with_a_thread"] = fork_is_safe()
with sw.LocalPool(1) as pool:
    out["with_a_thread"] = pool.start_method
stop.set()
other.join()
with threadpoolctl.threadpool_limits(limits=2):  # what the child inherits unless limited
    with sw.LocalPool(1) as pool:
        out["alone"] = pool.start_method
        info = pool.submit(threadpoolctl.threadpool_info).result()
        out["parent_blas_threads"] = [lib["num_threads"] for lib in threadpoolctl.threadpool_info()]
        out["worker_frozen"] = pool.submit(gc.get_freeze_count).result()
        out["parent_frozen"] = gc.get_freeze_count()
out["worker_blas_threads"] = [lib["num_threads"] for lib in info]
methods = []
real_pool = sw._worker_pool
sw._worker_pool = lambda n, method, barrier=False: methods.append(method) or real_pool(n, method)
freezes = []
real_frozen = sw.frozen_heap
sw.frozen_heap = lambda: freezes.append(1) or real_frozen()
spec = sweep_spec.load_sweep(sys.argv[1])
runs = {m: sw.run_sweep(spec, sys.argv[2] + "/" + m, workers=2, start_method=m).records
        for m in ("auto", "spawn")}
out["sweep_methods"] = methods
out["sweep_freezes"] = len(freezes)
out["records"] = runs
print(json.dumps(out))
"""


def test_forked_workers_run_single_threaded_and_give_the_same_records(tmp_path: Path):
    """In a process with no other thread the workers are forked (a thread alive: spawned),
    with the parent's heap frozen for them, their BLAS pools are set to one thread although
    the parent's had two, and a sweep's records are those of spawned workers and of the sweep
    run in process."""
    import subprocess
    import sys

    path = tmp_path / "tiny.toml"
    path.write_text(BASE + SWEEP)
    env = {k: v for k, v in os.environ.items() if k not in sw.WORKER_THREAD_ENV}
    done = subprocess.run(
        [sys.executable, "-c", FORKED_WORKERS, str(path), str(tmp_path)],
        capture_output=True, text=True, env=env, timeout=600, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.splitlines()[-1])
    assert (out["safe_alone"], out["safe_with_a_thread"]) == (True, False)
    assert (out["alone"], out["with_a_thread"]) == ("fork", "spawn")
    assert out["parent_blas_threads"] and set(out["parent_blas_threads"]) == {2}
    assert set(out["worker_blas_threads"]) == {1}
    assert out["sweep_methods"] == ["fork", "spawn"]
    # the parent's heap frozen for the forked workers only, and given back here after
    assert out["sweep_freezes"] == 1 and out["parent_frozen"] == 0 and out["worker_frozen"] > 1000
    inline = sw.run_sweep(_spec(), tmp_path / "inline", workers=0)
    for method in ("auto", "spawn"):
        assert records.differing_runs(inline.records, out["records"][method]) == [], method
        assert len(out["records"][method]) == 12  # 2 amplitudes x 3 seeds x 2 modes


def test_batches_keep_a_setup_together_and_bound_their_size():
    extra = """
[sweep]
seeds = 10
modes = ["unmodified"]
[sweep.grid]
"ocp.horizon" = [2.0, 3.0]
"disturbance.0.amp" = [0.2, 0.6]
"""
    tasks = _spec(extra).tasks()  # 2 horizons (setups) x 2 amps x 10 seeds = 40 runs
    assert len({sw.setup_key(t) for t in tasks}) == 2
    # guided sizes, ceil(left / (2 x workers)) at most 8, written out by hand: each setup
    # group of 20 is cut where it ends (2 workers: 10 -> 8 first, then 32 left -> 8, 4 of
    # the group's 20 left; the second group starts at 20 left -> 5, 15 -> 4, ...)
    expected = {
        1: [8, 8, 4, 8, 6, 3, 2, 1],
        2: [8, 8, 4, 5, 4, 3, 2, 2, 1, 1, 1, 1],
        8: [3, 3, 3, 2, 2, 2, 2, 2, 1, 2, 2] + [1] * 16,
        0: [8, 8, 4, 8, 6, 3, 2, 1],
    }
    for workers, sizes in expected.items():
        cut = sw.batches(tasks, workers)
        assert [len(b) for b in cut] == sizes
        assert all(len({sw.setup_key(t) for t in b}) == 1 for b in cut)  # one setup each
        assert [t.run_id for b in cut for t in b] == [t.run_id for t in tasks]  # same order
    assert sw.batches([], 2) == []
    assert max(len(b) for b in sw.batches(tasks * 20, 1)) == sw.BATCH_RUNS
    dask_cut = sw.batches(tasks * 20, 2, sw.DASK_BATCH_RUNS)  # a dask cluster's bound
    assert max(len(b) for b in dask_cut) == sw.DASK_BATCH_RUNS and len(dask_cut[-1]) == 1


def test_a_scenario_is_parsed_once_per_point_and_keeps_each_runs_source():
    tasks = _spec().tasks()  # 2 points x 3 seeds x 2 modes: 2 distinct scenario dicts
    cache: dict = {}
    parsed = [sw._parsed(t, cache) for t in tasks]
    assert len({id(s.run) for s, _ in parsed}) == 2  # one parse per point
    assert [s.source for s, _ in parsed] == [f"sweep run {t.run_id}" for t in tasks]
    for (scenario, keys), task in zip(parsed, tasks, strict=True):
        assert keys == (sweep_spec.digest(task.scenario), sw.setup_key(task))
        assert scenario.disturbances[0].params.amp == task.params["disturbance.0.amp"]
    bad = sweep_spec.RunTask("bad1", {**tasks[0].scenario, "run": {"x0": [1.0]}}, {}, 0, "ideal")
    for _ in range(2):  # a failing parse is not kept: each run names itself
        with pytest.raises(Exception, match="sweep run bad1"):
            sw._parsed(bad, cache)


def test_workers_write_the_records_and_the_parent_only_collects(tmp_path: Path, monkeypatch):
    spec = _spec()
    inline = sw.run_sweep(spec, tmp_path / "inline", workers=0)
    written: list[str] = []
    real = sw.write_json_atomic

    def parent_write(path, obj):
        written.append(Path(path).parent.name)
        real(path, obj)

    monkeypatch.setattr(sw, "write_json_atomic", parent_write)
    local = sw.run_sweep(spec, tmp_path / "local", workers=2)
    assert local.complete and written == ["local"]  # the manifest; no record in runs/
    assert os.getpid() not in {r["worker_pid"] for r in local.records.values()}
    assert records.differing_runs(inline.records, local.records) == []
    for rid, rec in local.records.items():  # on disk as returned
        assert json.loads((tmp_path / "local" / "runs" / f"{rid}.json").read_text()) == rec


def test_a_batch_writes_only_into_the_folder_of_its_own_sweep(tmp_path: Path):
    spec = _spec()
    out = tmp_path / "s"
    (out / "runs").mkdir(parents=True)
    (out / "manifest.json").write_text(json.dumps({"session": "abc"}))
    tasks = spec.tasks()[:2]
    other = sw.execute_batch(tasks, str(out), None, "another-sweep")
    assert [written for _, written in other] == [False, False]  # a stale or foreign folder
    assert list((out / "runs").iterdir()) == []
    mine = sw.execute_batch(tasks, str(out), None, "abc")
    assert [written for _, written in mine] == [True, True]
    for rec, _ in mine:
        assert json.loads((out / "runs" / f"{rec['run_id']}.json").read_text()) == rec
    assert [r["run_id"] for r, _ in mine] == [t.run_id for t in tasks]


def test_a_started_local_pool_serves_several_sweeps_with_identical_results(tmp_path: Path):
    spec = _spec()
    inline = sw.run_sweep(spec, tmp_path / "inline", workers=0)
    other = _spec(SWEEP.replace("[0.2, 0.6]", "[0.4]"))
    with sw.LocalPool(2) as pool:
        assert len(pool.pids) == 2 and os.getpid() not in pool.pids
        # started with the built-in plants (and MuJoCo) imported, before any sweep
        loaded = "'harness.plants.mujoco_rover' in __import__('sys').modules"
        assert [pool.submit(eval, loaded).result() for _ in range(4)] == [True] * 4
        first = sw.run_sweep(spec, tmp_path / "a", scheduler=pool)
        second = sw.run_sweep(other, tmp_path / "b", scheduler=pool)
        assert {r["worker_pid"] for r in first.records.values()} <= set(pool.pids)
        assert {r["worker_pid"] for r in second.records.values()} <= set(pool.pids)
    assert first.complete and second.complete and second.total == 6
    assert records.differing_runs(inline.records, first.records) == []
    with pytest.raises(ValueError, match="LocalPool needs an int >= 1"):
        sw.LocalPool(0)


def test_wall_clock_metrics_are_told_from_simulated_ones():
    for name in ("wall_time", "real_time_factor", "solve_time_median", "sweep_time_max",
                 "correction_time_mean", "prediction_time_p95"):  # fmt: skip
        assert records.is_wall_clock_metric(name), name
    for name in ("time_to_ball", "final_error", "deadline_misses", "t_end", "integrated_cost"):
        assert not records.is_wall_clock_metric(name), name
    a = {"r1": {"status": "ok", "metrics": {"final_error": 1.0, "wall_time": 2.0}}}
    b = {"r1": {"status": "ok", "metrics": {"final_error": 1.0, "wall_time": 9.0}}}
    assert records.differing_runs(a, b) == []
    b["r1"]["metrics"]["final_error"] = 1.0 + 2**-52
    assert records.differing_runs(a, b) == ["r1"]
    assert records.differing_runs(a, {}) == ["r1"]
