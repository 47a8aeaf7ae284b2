"""harness: plants, scenarios, the closed-loop runner, recording and the CLI."""

__version__ = "0.1.0"
