"""Every command the documentation shows exists: its subcommand and options parse, the library
scenario or sweep it names is in the library, and each documented module command answers --help.

The README's everyday-use block is also run for real, with short overrides, in
``test_readme_everyday_use_block_runs``.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from harness.cli import build_parser
from harness.formation import list_formations
from harness.scenario import list_scenarios
from harness.sweeps.spec import list_sweeps

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PLACEHOLDERS = {
    "NAME": "thesis_ch4_delay_v1",
    "<name>": "thesis_ch4_delay_v1",
    "SPEC": "sweep_thesis_ch4_mc_v1",
    "M": "ideal",
    "S": "0",
    "a,b": "ideal,corrected",
    "...": "out",
    "N": "2",
}
"""What the docs' placeholders stand for when a documented command is parsed."""


def _documented_commands() -> list[tuple[str, list[str]]]:
    """``(page, argv)`` of every ``rhc-harness ...`` line in a fenced block or inline code."""
    found = []
    for page in DOCS:
        text = page.read_text(encoding="utf-8")
        spans = re.findall(r"```(?:bash|sh|console)?\n(.*?)```", text, re.S)
        spans += re.findall(r"`([^`\n]*rhc-harness [^`\n]*)`", text)
        for span in spans:
            for line in span.splitlines():
                line = line.split(" #", 1)[0].strip()
                m = re.search(r"(?:^|[\s;&|])(?:\S*/)?rhc-harness (.+)$", line)
                if m:
                    argv = shlex.split(m.group(1).split("&&")[0])
                    found.append((page.name, argv))
    return found


COMMANDS = _documented_commands()


def test_the_docs_show_commands_at_all() -> None:
    assert len(COMMANDS) >= 25, COMMANDS
    assert {argv[0] for _, argv in COMMANDS} >= {"list", "show", "run", "compare", "sweep", "bench"}


@pytest.mark.parametrize(("page", "argv"), COMMANDS, ids=[" ".join(a) for _, a in COMMANDS])
def test_documented_command_parses_and_names_a_real_library_entry(page: str, argv: list[str]):
    parser = build_parser()
    tokens = [a.strip("[]") for a in argv]
    concrete = [PLACEHOLDERS.get(a, a) for a in tokens if a]
    positional = {"sweep": "SPEC", "run": "NAME", "compare": "NAME", "show": "NAME"}
    if len(concrete) > 1 and concrete[1].startswith("-") and concrete[0] in positional:
        concrete.insert(1, PLACEHOLDERS[positional[concrete[0]]])  # an option named in prose
    if len(concrete) == 1:  # a mention of the command's name in prose: it must exist
        concrete.append("--help")
        with pytest.raises(SystemExit) as exc:
            parser.parse_args(concrete)
        assert exc.value.code == 0, f"{page}: `rhc-harness {argv[0]}` is not a command"
        return
    try:
        parser.parse_args(concrete)
    except SystemExit as exc:  # argparse's usage error
        pytest.fail(f"{page}: `rhc-harness {' '.join(argv)}` does not parse (exit {exc.code})")
    known = set(list_scenarios()) | set(list_sweeps()) | set(list_formations())
    for arg in concrete[1:]:
        if re.fullmatch(r"[a-z][a-z0-9_]*_v[0-9]+", arg):
            assert arg in known, (
                f"{page}: `rhc-harness {' '.join(argv)}` names {arg!r}, not in the library"
            )


MODULE_COMMANDS = sorted(
    {
        m
        for page in DOCS
        for m in re.findall(r"python3? -m ((?:harness|rhc)[a-z_.]*)", page.read_text())
    }
)


def test_the_docs_show_module_commands() -> None:
    assert {"harness", "harness.bench", "harness.sweeps.campaign"} <= set(MODULE_COMMANDS)


@pytest.mark.parametrize("module", MODULE_COMMANDS)
def test_documented_module_command_answers_help(module: str) -> None:
    done = subprocess.run(
        [sys.executable, "-m", module, "--help"], capture_output=True, text=True, cwd=ROOT
    )
    assert done.returncode == 0, done.stderr
    assert "usage:" in done.stdout


def _python_blocks() -> list[tuple[str, str]]:
    blocks = []
    for page in [*DOCS, *sorted((ROOT / "examples").glob("*.md"))]:
        for block in re.findall(r"```python\n(.*?)```", page.read_text(encoding="utf-8"), re.S):
            blocks.append((page.name, block))
    return blocks


def test_every_import_in_the_docs_python_examples_resolves() -> None:
    import ast

    blocks = _python_blocks()
    assert blocks
    for page, block in blocks:
        tree = ast.parse(block)  # the example is valid Python
        imports = [n for n in ast.walk(tree) if isinstance(n, ast.Import | ast.ImportFrom)]
        for node in imports:
            code = ast.unparse(node)
            try:
                exec(code, {})  # noqa: S102 - the project's own documentation
            except ImportError as exc:
                pytest.fail(f"{page}: `{code}` fails: {exc}")


EVERYDAY_SHORTENING = {
    "run": ["--set", "run.duration=1.0"],
    "compare": ["--set", "run.duration=1.0"],
    "regress": ["thesis_ch2_double_integrator_v1"],
    "sweep": [
        "--set",
        "sweep.seeds=1",
        "--set",
        'sweep.grid={ "controller.period" = [0.5] }',
        "--set",
        "run.duration=1.0",
        "--no-plots",
    ],
    "bench": ["--only", "correction", "--no-dask"],
}
"""Short overrides that keep each everyday command to seconds (same command, less simulated
time)."""


def _everyday_commands() -> list[list[str]]:
    section = (ROOT / "README.md").read_text().split("## Everyday use", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    return [shlex.split(line.split("#", 1)[0]) for line in block.splitlines() if line.strip()]


@pytest.mark.slow
def test_readme_everyday_use_block_runs(tmp_path: Path, monkeypatch, capsys) -> None:
    from harness import cli

    commands = _everyday_commands()
    assert [c[1] for c in commands][:3] == ["list", "show", "run"], commands
    monkeypatch.chdir(tmp_path)
    for argv in commands:
        assert argv[0] == "rhc-harness"
        args = argv[1:] + EVERYDAY_SHORTENING.get(argv[1], [])
        code = cli.main(args)
        out, err = capsys.readouterr()
        assert code == 0, f"`{' '.join(args)}` exited {code}:\n{err[-2000:]}"
        assert "Traceback" not in err
    videos = list((tmp_path / "videos").glob("rover_ch4_delay_v1__*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 10_000
    assert (tmp_path / "runs" / "rover_ch4_delay_v1" / "compare_seed0" / "metrics.json").is_file()
    assert list((tmp_path / "runs" / "sweeps").glob("*/summary.csv"))


def test_the_architecture_map_names_every_module() -> None:
    """``docs/architecture.md``'s module map lists every module of ``rhc/`` and ``harness/``."""
    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    block = text.split("```", 2)[1]
    missing = [
        path.relative_to(ROOT).as_posix()
        for package in ("rhc", "harness")
        for path in sorted((ROOT / package).rglob("*.py"))
        if path.name not in ("__init__.py", "__main__.py") and path.name not in block
    ]
    assert not missing, f"modules missing from docs/architecture.md's map: {missing}"
    named = set(re.findall(r"([a-z_]+\.py)\b", block))
    existing = {p.name for package in ("rhc", "harness") for p in (ROOT / package).rglob("*.py")}
    assert named <= existing, f"the map names modules that do not exist: {named - existing}"
