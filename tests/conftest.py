"""Test configuration: float64 everywhere (DESIGN.md: 1/xi at xi ~ 1e-3 and stiff
springs lose too much in float32). Tests that check float32 behaviour cast
explicitly."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
