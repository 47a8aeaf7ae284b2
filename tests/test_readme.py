"""The README stays true: its scenario example parses, and CI runs its test command."""

from __future__ import annotations

import re
from pathlib import Path

from harness.scenario import load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")


def _quick_start_commands() -> list[str]:
    section = README.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```bash\n(.*?)```", section, re.S).group(1)
    return [line for line in block.splitlines() if line and not line.startswith("#")]


def test_quick_start_is_two_commands_and_ci_runs_the_second():
    commands = _quick_start_commands()
    assert len(commands) == 2, commands
    main_job, tests = commands
    assert "rhc-harness compare" in main_job and "--video" in main_job
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert tests in ci, "the README's test command must be what .ci/run executes"


def test_main_job_scenario_exists_and_uses_the_mujoco_rover():
    main_job = _quick_start_commands()[0]
    name = re.search(r"compare (\S+)", main_job).group(1)
    scenario = load_scenario(name)
    assert scenario.plant.kind == "mujoco_rover"
    assert {"unmodified", "corrected"} <= set(scenario.modes)


def test_annotated_scenario_example_parses_and_matches_the_library_file():
    block = re.search(r"```toml\n(.*?)```", README, re.S).group(1)
    example = parse_scenario(block, source="README.md example")
    library = load_scenario(example.name)
    # same behaviour as the shipped file (descriptions may be abridged)
    assert example.resolved() | {"description": ""} == library.resolved() | {"description": ""}


def test_every_docs_page_is_in_the_readme_documentation_table():
    section = README.split("## Documentation", 1)[1].split("\n## ", 1)[0]
    linked = set(re.findall(r"\]\((docs/[a-z_]+\.md)\)", section))
    pages = {p.relative_to(ROOT).as_posix() for p in (ROOT / "docs").glob("*.md")}
    assert pages - linked == set(), "docs pages a reader of the README cannot find"
    assert linked - pages == set(), "the README links docs pages that do not exist"
