"""The hostile-input corpus: cases, their folders, and one way to run and judge each.

``cases.toml`` (next to this file) lists the cases; ``files/`` holds the small files they use.
Large or odd inputs (10 MB of comments, a 5000-deep array, a million seeds, a 10^7-point grid,
binary and non-UTF-8 bytes, a folder named ``*.toml``) are made by :data:`GENERATORS` in the
case's folder, never committed. :func:`run_case` runs one case's command line in a fresh
folder and returns an :class:`Outcome`; ``tests/test_hostile_inputs.py`` asserts on it and
``python tests/hostile/corpus.py`` prints the before/after table of ``docs/hardening.md``.

A case folder always holds ``prev/``, a run folder of this tool made before the case: it must be
byte-for-byte the same afterwards, whatever the case does.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
FILES = HERE / "files"
REPO = HERE.parents[1]
CASE_TIMEOUT = 60.0  # s per case; a hang guard, not a performance threshold
MEMORY_LIMIT = 6 * 2**30  # bytes of address space per case, so a runaway allocation fails fast
TEMP_MARKERS = (".tmp", "tmp-")  # names the tool gives to half-written files and folders


@dataclass(frozen=True)
class Case:
    """One hostile input: the command line and what the tool must answer.

    Attributes:
        id: Short name of the case (the test id and the table's first column).
        what: The input in words, for the table.
        args: Command line after the program name; ``{x}`` is replaced by the path of
            ``x`` in the case folder.
        exit: Expected exit status.
        message: Fragments the one-line message on stderr must contain (file, field, cause).
        files: Files or folders of ``files/`` copied into the case folder.
        generate: Names of :data:`GENERATORS` run in the case folder first.
        kept: Paths (relative to the case folder) that must exist afterwards: a result the
            command must not lose.
        absent: Paths that must not exist afterwards (nothing written, no code run).
        untouched: Paths whose content must be byte-for-byte the same afterwards (``prev``
            always is).
        sigint_after: Send SIGINT this many seconds after the command prints its first
            line on stderr (0: never).
        report_prefix: When set, the answer is a report on stdout (``regress``): the message
            is its first line starting with this prefix, and stderr needs no error line.
        timeout: Seconds the command may take (default :data:`CASE_TIMEOUT`).
        known_defect: Non-empty for a case the tool still gets wrong: what it does instead
            (the test expects the failure, strictly, so a fix shows up).
    """

    id: str
    what: str
    args: tuple[str, ...]
    exit: int
    message: tuple[str, ...] = ()
    files: tuple[str, ...] = ()
    generate: tuple[str, ...] = ()
    kept: tuple[str, ...] = ()
    absent: tuple[str, ...] = ()
    untouched: tuple[str, ...] = ()
    sigint_after: float = 0.0
    report_prefix: str = ""
    timeout: float = CASE_TIMEOUT
    known_defect: str = ""


@dataclass
class Outcome:
    """What one run of a case gave.

    Attributes:
        rc: Exit status (None when it hung past :data:`CASE_TIMEOUT` and was killed).
        stderr: Everything on stderr.
        stdout: Everything on stdout.
        seconds: Wall-clock time of the command, s.
        problems: Every violated expectation, in words (empty when the case passes).
    """

    rc: int | None
    stderr: str
    stdout: str
    seconds: float
    report_prefix: str = ""
    problems: list[str] = field(default_factory=list)

    @property
    def error_line(self) -> str:
        """The message: the first ``error:`` line of stderr (a report's line, else the last)."""
        if self.report_prefix:
            report = [ln.strip() for ln in self.stdout.splitlines()]
            found = [ln for ln in report if ln.startswith(self.report_prefix)]
            if found:
                return found[0]
        lines = [ln for ln in self.stderr.splitlines() if ln.strip()]
        errors = [ln for ln in lines if "error:" in ln]
        return errors[0] if errors else (lines[-1] if lines else "")

    def verdict(self) -> str:
        """One table cell: exit status and message, or traceback / hang / lost result."""
        if self.rc is None:
            return f"hang (killed after {self.seconds:.0f} s)"
        if "Traceback" in self.stderr:
            tail = self.stderr[self.stderr.rindex("Traceback") :].splitlines()
            raised = [
                ln for ln in tail if re.match(r"^[A-Za-z_][\w.]*(Error|Exception|Interrupt)", ln)
            ]
            return f"{self.rc}: traceback: {(raised or [tail[-1]])[-1].strip()}"
        harm = [p for p in self.problems if p.startswith(("lost", "changed", "left"))]
        harm += [
            p.replace(" exists but must not", " written") for p in self.problems if "exists" in p
        ]
        prefix = f"{self.rc}: [{'; '.join(harm)}] " if harm else f"{self.rc}: "
        return prefix + (self.error_line.strip() or "(no message)")


def load_cases(path: Path = HERE / "cases.toml") -> list[Case]:
    """The corpus, in file order."""
    data = tomllib.loads(path.read_text())
    cases = []
    for raw in data["case"]:
        tuples = {k: tuple(v) for k, v in raw.items() if isinstance(v, list)}
        cases.append(Case(**{**raw, **tuples}))
    ids = [c.id for c in cases]
    assert len(ids) == len(set(ids)), "duplicate case ids"
    return cases


# --- generated inputs -------------------------------------------------------------------------


def _base_text() -> str:
    return (FILES / "base.toml").read_text()


def _huge_comments(folder: Path) -> None:
    """``huge.toml``: the base file after 10 MB of comment lines."""
    line = "# " + "x" * 97 + "\n"
    (folder / "huge.toml").write_text(line * 100_000 + _base_text())


def _deep_nesting(folder: Path) -> None:
    """``deep.toml``: x0 as an array nested 5000 levels deep."""
    text = _base_text().replace("x0 = [6.0, 2.0, 5.0, -4.0]", "x0 = " + "[" * 5000 + "]" * 5000)
    (folder / "deep.toml").write_text(text)


def _million_seeds(folder: Path) -> None:
    """``seeds.toml``: a scenario whose ``run.seeds`` lists 10^6 seeds (about 7 MB)."""
    seeds = ", ".join(str(i) for i in range(1_000_000))
    (folder / "seeds.toml").write_text(_base_text().replace("seeds = [0]", f"seeds = [{seeds}]"))


def _grid_1e7(folder: Path) -> None:
    """``grid.toml``: a sweep whose grid has 57^4 = 10 556 001 points (a small file)."""
    values = ", ".join(f"{0.1 + 0.01 * i:.2f}" for i in range(57))
    grid = "\n".join(
        f'"{path}" = [{values}]' for path in ("disturbance.0.amp", "ocp.Q.0", "ocp.R.0", "ocp.Q.1")
    )
    sweep = (
        '[sweep]\nname = "hostile_grid_v1"\nseeds = 1\nmodes = ["ideal"]\n\n'
        f"[sweep.grid]\n{grid}\n\n"
    )
    (folder / "grid.toml").write_text(_base_text().replace("[plant]", sweep + "[plant]", 1))


def _binary(folder: Path) -> None:
    """``binary.toml``: 4 KiB of bytes that are no text (NUL and high bytes)."""
    (folder / "binary.toml").write_bytes(bytes(range(256)) * 16)


def _non_utf8(folder: Path) -> None:
    """``latin1.toml``: the base file with a Latin-1 byte in its description."""
    text = _base_text().replace("1 s: the valid", "1 s: caf\xe9, the valid")
    (folder / "latin1.toml").write_bytes(text.encode("latin-1"))


def _empty(folder: Path) -> None:
    """``empty.toml``: zero bytes."""
    (folder / "empty.toml").write_bytes(b"")


def _directory(folder: Path) -> None:
    """``folder.toml``: a directory where a file is expected."""
    (folder / "folder.toml").mkdir()


def _users_folder(folder: Path) -> None:
    """``precious/``: a user's folder (no manifest of this tool) with a thesis in it."""
    (folder / "precious").mkdir()
    (folder / "precious" / "thesis.tex").write_text("\\chapter{Results}\nthree years of work\n")


def _plain_file(folder: Path) -> None:
    """``notes.txt``: an existing file (an ``--out`` that is no folder)."""
    (folder / "notes.txt").write_text("a user's notes\n")


def _locked(folder: Path) -> None:
    """``locked/``: a folder nobody may write in, root included (immutable, else mode 0555)."""
    locked = folder / "locked"
    locked.mkdir()
    immutable = (
        shutil.which("chattr") is not None
        and subprocess.run(["chattr", "+i", str(locked)], capture_output=True).returncode == 0
    )
    if not immutable:
        locked.chmod(0o555)


def unlock(folder: Path) -> None:
    """Undo :func:`_locked` so the case folder can be removed."""
    locked = folder / "locked"
    if locked.exists():
        if shutil.which("chattr"):
            subprocess.run(["chattr", "-i", str(locked)], capture_output=True)
        locked.chmod(0o755)


def _long_run(folder: Path) -> None:
    """``long.toml``: the base file over 60 s with all four modes (a run to interrupt)."""
    (folder / "long.toml").write_text(_base_text().replace("duration = 1.0 ", "duration = 60.0 "))


def _corrupt_metrics(folder: Path) -> None:
    """``broken/``: a copy of the finished run ``prev/`` whose ``metrics.json`` is cut short."""
    shutil.copytree(folder / "prev", folder / "broken")
    (folder / "broken" / "metrics.json").write_text('{"ideal": {"final_state_error": 6.3')


GENERATORS: dict[str, Callable[[Path], None]] = {
    "huge_comments": _huge_comments,
    "deep_nesting": _deep_nesting,
    "million_seeds": _million_seeds,
    "grid_1e7": _grid_1e7,
    "binary": _binary,
    "non_utf8": _non_utf8,
    "empty": _empty,
    "directory": _directory,
    "users_folder": _users_folder,
    "plain_file": _plain_file,
    "locked": _locked,
    "long_run": _long_run,
    "corrupt_metrics": _corrupt_metrics,
}


# --- running and judging --------------------------------------------------------------------


def tree_digest(path: Path) -> str:
    """SHA-256 over the relative names and bytes of every file under ``path``."""
    digest = hashlib.sha256()
    if path.is_file():
        digest.update(path.read_bytes())
        return digest.hexdigest()
    for item in sorted(p for p in path.rglob("*")):
        digest.update(str(item.relative_to(path)).encode())
        if item.is_file():
            digest.update(item.read_bytes())
    return digest.hexdigest()


def make_previous_run(command: Sequence[str], folder: Path) -> Path:
    """A finished run folder of this tool, ``folder/prev`` (the base file, mode ideal)."""
    shutil.copy(FILES / "base.toml", folder / "base.toml")
    subprocess.run(
        [*command, "run", "base.toml", "--mode", "ideal", "--out", "prev", "--quiet"],
        cwd=folder,
        check=True,
        capture_output=True,
        timeout=300,
    )
    return folder / "prev"


def prepare(case: Case, folder: Path, previous_run: Path) -> None:
    """Fill an empty case folder: ``prev/``, the case's files, its generated inputs."""
    shutil.copytree(previous_run, folder / "prev")
    for name in case.files:
        src = FILES / name
        if src.is_dir():
            shutil.copytree(src, folder / name)
        else:
            shutil.copy(src, folder / name)
    for name in case.generate:
        GENERATORS[name](folder)


def _child_setup() -> None:
    """In the child before exec: cap its memory, and take SIGINT as a terminal would.

    A process started in the background inherits SIGINT ignored; reset to the default,
    Python installs its KeyboardInterrupt handler however the test run was launched.
    """
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _run(
    command: list[str], folder: Path, sigint_after: float, env: dict[str, str], timeout: float
):
    """Run ``command`` in ``folder``; returns (rc or None on a hang, stdout, stderr, seconds)."""
    start = time.monotonic()
    proc = subprocess.Popen(
        command,
        cwd=folder,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        errors="replace",
        preexec_fn=_child_setup,
        start_new_session=True,
    )
    try:
        if sigint_after > 0:
            assert proc.stderr is not None
            first = proc.stderr.readline()  # the "running ..." line: the run has started
            time.sleep(sigint_after)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole group
            out, rest = proc.communicate(timeout=timeout)
            return proc.returncode, out, first + rest, time.monotonic() - start
        out, err = proc.communicate(timeout=timeout)
        return proc.returncode, out, err, time.monotonic() - start
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        return None, out, err, time.monotonic() - start


def _leftovers(folder: Path) -> list[str]:
    return sorted(
        str(p.relative_to(folder))
        for p in folder.rglob("*")
        if any(marker in p.name for marker in TEMP_MARKERS)
    )


def run_case(
    case: Case,
    folder: Path,
    previous_run: Path,
    command: Sequence[str],
    env: dict[str, str] | None = None,
) -> Outcome:
    """Run one case in the empty ``folder`` with ``command`` (the program) and judge it."""
    prepare(case, folder, previous_run)
    watched = {p: tree_digest(folder / p) for p in ("prev", *case.untouched)}
    args = [_fill(a) for a in case.args]
    rc, stdout, err, seconds = _run(
        [*command, *args], folder, case.sigint_after, {**os.environ, **(env or {})}, case.timeout
    )
    out = Outcome(rc, err, stdout, seconds, case.report_prefix)
    if rc is None:
        out.problems.append(f"hang: no exit within {case.timeout:.0f} s")
    elif rc != case.exit:
        out.problems.append(f"exit status {rc}, expected {case.exit}")
    if "Traceback" in err:
        out.problems.append("traceback on stderr")
    errors = [ln for ln in err.splitlines() if "error:" in ln]
    if case.exit not in (0, 130) and not case.report_prefix and len(errors) != 1:
        out.problems.append(f"{len(errors)} error lines on stderr, expected one")
    for fragment in case.message:
        if fragment not in out.error_line:
            out.problems.append(f"message lacks {fragment!r}")
    for path, digest in watched.items():
        if not (folder / path).exists() or tree_digest(folder / path) != digest:
            out.problems.append(f"changed: {path} is not what it was before the command")
    for path in case.kept:
        if not (folder / path).exists():
            out.problems.append(f"lost result: {path} was not written")
    for path in case.absent:
        if (folder / path).exists():
            out.problems.append(f"{path} exists but must not")
    left = _leftovers(folder)
    if left:
        out.problems.append(f"left half-written: {', '.join(left)}")
    unlock(folder)
    return out


def _fill(arg: str) -> str:
    """An argument with its ``{x}`` placeholders replaced by ``x`` (relative to the folder)."""
    while "{" in arg and "}" in arg:
        start = arg.index("{")
        end = arg.index("}", start)
        arg = arg[:start] + arg[start + 1 : end] + arg[end + 1 :]
    return arg


# --- the before/after table -----------------------------------------------------------------


def _table(
    commands: dict[str, tuple[list[str], dict[str, str]]], root: Path, only: Sequence[str] = ()
) -> str:
    """Markdown rows: case, then one verdict per command (e.g. before and after)."""
    cases = [c for c in load_cases() if not only or c.id in only]
    rows = []
    base = root / "prev"
    base.mkdir(parents=True)
    previous_run = make_previous_run(commands["after"][0], base)
    for case in cases:
        cells = []
        for label, (command, env) in commands.items():
            folder = root / f"{label}-{case.id}"
            folder.mkdir()
            out = run_case(case, folder, previous_run, command, env)
            cells.append(out.verdict().replace("|", "\\|"))
            print(f"{case.id} [{label}] {out.seconds:.1f}s {cells[-1]}", file=sys.stderr)
        rows.append(f"| `{case.id}` | {case.what} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


if __name__ == "__main__":
    # python tests/hostile/corpus.py BEFORE_TREE ROOT [CASE_ID ...] > rows.md: before =
    # python -m harness with PYTHONPATH=BEFORE_TREE, after = the installed rhc-harness; ROOT a
    # folder that does not exist yet; case ids select cases (default: all).
    before_tree, root = Path(sys.argv[1]), Path(sys.argv[2])
    python = str(REPO / ".venv" / "bin" / "python")
    commands = {
        "before": ([python, "-m", "harness"], {"PYTHONPATH": str(before_tree)}),
        "after": ([str(REPO / ".venv" / "bin" / "rhc-harness")], {}),
    }
    print(_table(commands, root, sys.argv[3:]))
