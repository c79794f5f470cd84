"""Argument checks shared by the simulation-based fits."""
from __future__ import annotations

import math

__all__ = ["positive_finite"]


def positive_finite(name: str, value, allow_zero: bool = False) -> float:
    """``value`` as a float, or ValueError naming ``name`` unless finite and > 0 (>= 0
    with ``allow_zero``)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    ok = math.isfinite(v) and (v >= 0 if allow_zero else v > 0)
    if not ok:
        raise ValueError(f"{name} = {value!r} must be finite and {'>= 0' if allow_zero else '> 0'}")
    return v
