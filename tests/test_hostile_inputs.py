"""Hostile inputs through the installed command: malformed files, bad options, faults, Ctrl-C.

One case per entry of ``tests/hostile/cases.toml`` (the corpus; ``tests/hostile/corpus.py``
makes its folders and judges a run). Each case runs ``.venv/bin/rhc-harness`` in a fresh
folder, in a subprocess with a 60 s limit, and asserts

* the exit status, and no ``Traceback`` on stderr;
* one message line naming the file and the field where there is one (the case's fragments);
* ``prev/``, a finished run folder made before the case, byte-for-byte unchanged, and any
  other file the case protects (a user's folder, ``notes.txt``);
* what the command must keep (the run folder of a failed run) and nothing it must not write
  (a run folder for a rejected file, ``PWNED`` from an imported neighbour module), and no
  half-written ``*.tmp*`` / ``tmp-*`` entry left anywhere in the folder.

``docs/hardening.md`` holds the same corpus run against the code before the hardening.
"""

from __future__ import annotations

import sys
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "hostile"))
import corpus  # noqa: E402  (the corpus module lives next to its data, not in a package)

RHC_HARNESS = [str(corpus.REPO / ".venv" / "bin" / "rhc-harness")]
CASES = corpus.load_cases()
PARALLEL = 2  # cases run at once: each is a short subprocess, mostly start-up and waiting


@pytest.fixture(scope="module")
def previous_run(tmp_path_factory) -> Path:
    """One finished run folder of this tool, copied into every case's folder as ``prev/``."""
    return corpus.make_previous_run(RHC_HARNESS, tmp_path_factory.mktemp("previous"))


def test_the_corpus_is_complete():
    """At least 40 cases, unique ids, and every committed input used by some case."""
    assert len(CASES) >= 40
    used = {name for case in CASES for name in case.files}
    committed = {p.name for p in corpus.FILES.iterdir()}
    assert committed == used, (committed - used, used - committed)


@pytest.fixture(scope="module")
def outcomes(request, previous_run: Path, tmp_path_factory):
    """The selected cases, started :data:`PARALLEL` at a time; one future per case id."""
    selected = [
        item.callspec.params["case"]
        for item in request.session.items
        if item.originalname == "test_hostile_input" and hasattr(item, "callspec")
    ]
    pool = ThreadPoolExecutor(max_workers=PARALLEL)
    futures: dict[str, Future[corpus.Outcome]] = {
        case.id: pool.submit(
            corpus.run_case, case, tmp_path_factory.mktemp(case.id), previous_run, RHC_HARNESS
        )
        for case in selected
    }
    yield futures
    pool.shutdown(wait=True, cancel_futures=True)


def _param(case: corpus.Case):
    """A case as a test parameter; a known defect is an expected (strict) failure."""
    marks = [pytest.mark.xfail(reason=case.known_defect, strict=True)] if case.known_defect else []
    return pytest.param(case, id=case.id, marks=marks)


@pytest.mark.parametrize("case", [_param(c) for c in CASES])
def test_hostile_input(case: corpus.Case, outcomes: dict[str, Future[corpus.Outcome]]):
    out = outcomes[case.id].result()
    assert not out.problems, (
        f"{case.id} ({case.what}): {'; '.join(out.problems)}\n"
        f"message: {out.error_line}\nstderr tail:\n{out.stderr[-2000:]}"
    )
