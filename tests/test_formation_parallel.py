"""The distributed rovers' own QPs solved in parallel: in processes and on a Dask cluster,
the closed loop is the serial one bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from harness.formation import formation_executor, load_formation, parse_formation, run_formation


def _short_swap() -> object:
    """Eight rovers swapping through the centre for 3 s: collision terms active, so most
    rovers solve their own QP every period."""
    sc = load_formation("formation_swap_v1")
    data = {
        "name": "swap_short_v1",
        "formation": {
            k: getattr(sc.formation, k)
            for k in ("n_rovers", "shape", "spacing", "graph", "start", "start_radius")
            + ("start_jitter", "w_rel", "r", "safe_distance", "u_max")
        },
        "plant": dict(sc.plant),
        "run": {"duration": 3.0, "seeds": [0], "modes": ["distributed"]},
    }
    return parse_formation(data)


def _same(a: object, b: object) -> None:
    for name in ("x", "u", "min_separation", "relaxed"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.cost == b.cost and a.messages == b.messages


def test_processes_give_the_serial_run():
    sc = _short_swap()
    serial = run_formation(sc, "distributed", 0)
    with formation_executor(workers=2) as (executor, chunks):
        parallel = run_formation(sc, "distributed", 0, executor=executor, chunks=chunks)
    _same(serial, parallel)
    assert serial.solve_time.max() > 5 * serial.solve_time.min()  # some rovers solved a QP


def test_dask_cluster_gives_the_serial_run():
    pytest.importorskip("distributed")
    from distributed import LocalCluster

    sc = _short_swap()
    serial = run_formation(sc, "distributed", 0)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True) as cluster:
        with formation_executor(scheduler=cluster.scheduler_address) as (executor, chunks):
            assert chunks == 2
            parallel = run_formation(sc, "distributed", 0, executor=executor, chunks=chunks)
    _same(serial, parallel)


def test_bad_chunks_are_refused():
    from rhc import formation as F

    problem = F.FormationProblem(offsets=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="chunks must be an integer >= 1"):
        F.DistributedFormationRHC(problem, chunks=0)
