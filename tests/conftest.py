"""Shared test policy.

Tests that need the machine's offscreen GL or a Chromium binary skip where those are absent
(a developer's laptop), but under CI (``CI=true``), where ``.ci/run`` installs them, a missing
dependency is an install defect and fails the test instead of hiding behind a skip.
"""

from __future__ import annotations

import os

import pytest


def skip_or_fail_in_ci(reason: str) -> None:
    """``pytest.skip(reason)`` locally; ``pytest.fail`` when running under CI."""
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{reason} (CI installs this dependency; its absence is an install defect)")
    pytest.skip(reason)
