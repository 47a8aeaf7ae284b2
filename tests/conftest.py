"""Shared test policy.

Tests that need the machine's offscreen GL or a Chromium binary skip where those are absent
(a developer's laptop), but under CI (``CI=true``), where ``.ci/run`` installs them, a missing
dependency is an install defect and fails the test instead of hiding behind a skip.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest


def skip_or_fail_in_ci(reason: str) -> None:
    """``pytest.skip(reason)`` locally; ``pytest.fail`` when running under CI."""
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{reason} (CI installs this dependency; its absence is an install defect)")
    pytest.skip(reason)


CHROMIUM = Path("/usr/bin/chromium")
"""Debian's Chromium, which ``.ci/run`` installs; the browser tests drive it headless."""

CHROMIUM_ARGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--autoplay-policy=no-user-gesture-required",
)
"""Headless, offline, no first-run chores; media may play without a user gesture."""


def launch_chromium(playwright: object) -> object:
    """Playwright's browser on :data:`CHROMIUM` (skipped locally, failed in CI, if absent)."""
    if not CHROMIUM.exists():
        skip_or_fail_in_ci(f"no Chromium at {CHROMIUM}")
    return playwright.chromium.launch(  # type: ignore[attr-defined]
        executable_path=str(CHROMIUM), args=list(CHROMIUM_ARGS)
    )
