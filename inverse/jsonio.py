"""JSON-ready numbers and arrays for the fit results (inf and nan become null)."""
from __future__ import annotations

import math

import numpy as np

__all__ = ["json_array", "json_number"]


def json_number(x) -> float | None:
    """float(x), or None where it is inf or nan."""
    x = float(x)
    return x if math.isfinite(x) else None


def json_array(a) -> list:
    """Nested lists of :func:`json_number` of the array ``a`` (any shape)."""
    a = np.asarray(a, dtype=float)
    return [json_number(v) for v in a.ravel()] if a.ndim <= 1 else [json_array(r) for r in a]
