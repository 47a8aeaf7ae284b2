"""A module next to a scenario: importing it leaves a marker file (it must never be imported)."""

from pathlib import Path

Path("PWNED").write_text("evil.py was imported\n")


def g(t, x, u):
    """A disturbance of the right shape, so only the import itself is the offence."""
    return [0.0 * v for v in x]
