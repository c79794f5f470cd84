"""Test configuration: float64 everywhere (docs/numerics.md, "Precision": 1/xi at
xi ~ 1e-3 and stiff springs lose too much in float32). Tests that check float32 behaviour cast
explicitly."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")
# Hermetic: the suite neither reads nor fills the user's compilation cache
# (tests/test_compilation_cache.py switches it on in subprocesses of its own).
os.environ.setdefault("JAXSUSP_COMPILATION_CACHE", "0")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
