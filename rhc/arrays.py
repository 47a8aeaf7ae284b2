"""Small array helpers shared by the immutable data types."""

from __future__ import annotations

import numpy as np


def readonly_copy(a: np.ndarray | None) -> np.ndarray | None:
    """A float copy of ``a`` that cannot be written to (None stays None)."""
    if a is None:
        return None
    out = np.array(a, dtype=float)
    out.setflags(write=False)
    return out
