"""Persistent JAX compilation cache for runs: a second run of the same scene skips XLA compilation.

A forward run compiles the jitted stepper once per process (tens of seconds on
2 CPU cores for the reference scene). With the cache on, the compiled
executables are written to a directory and read back by later processes that
compile the same computation (same scene shapes, same options, same jax/jaxlib
and CPU), so only the first run pays. Results are unchanged: the cached
executable is the one XLA produced for the identical program.

- :func:`enable` (called by ``jaxsusp run`` and by :func:`jaxsusp.run`) points
  JAX at ``path``, else ``$JAXSUSP_CACHE_DIR``, else ``~/.cache/jaxsusp/jax``
  (created if missing), and lowers JAX's thresholds (by default it only keeps
  executables that took >= 1 s to compile) so that the many sub-second
  compilations of a start-up are kept too;
- :func:`disable` turns it off for the rest of the process: later
  :func:`enable` calls do nothing unless ``force=True``;
- ``JAXSUSP_COMPILATION_CACHE=0`` (or ``off``, ``false``, ``no``) in the
  environment switches it off the same way; ``jaxsusp run --no-compilation-cache``
  too;
- :func:`enabled` tells whether it is on.

The cache is trusted code: do not point it at a directory others can write to.
Entries are keyed by JAX on the program, the compile options, the jax/jaxlib
versions and the backend, so a stale entry is never used; the directory can be
deleted at any time. It is not size-capped (JAX's cap, ``jax_compilation_cache_max_size``,
needs the ``filelock`` package, which is not a dependency): measured, the
94 entries of examples/small_rate.toml take 0.8 MB.
"""
from __future__ import annotations

import os

__all__ = ["ENV_DIR", "ENV_SWITCH", "MIN_COMPILE_TIME_SECS",
           "default_dir", "disable", "enable", "enabled", "switched_off_by_env"]

#: Environment variable naming the cache directory.
ENV_DIR = "JAXSUSP_CACHE_DIR"
#: Environment variable that switches the cache off with 0 / off / false / no.
ENV_SWITCH = "JAXSUSP_COMPILATION_CACHE"
#: Keep every executable that took at least this long to compile (JAX's default is 1 s).
MIN_COMPILE_TIME_SECS = 0.0

_OFF_WORDS = ("0", "off", "false", "no")
_disabled = False  # disable() was called: enable() is a no-op until enable(force=True)


def default_dir() -> str:
    """``$JAXSUSP_CACHE_DIR`` if set, else ``~/.cache/jaxsusp/jax``."""
    path = os.environ.get(ENV_DIR)
    return os.path.abspath(os.path.expanduser(path)) if path else os.path.join(
        os.path.expanduser("~"), ".cache", "jaxsusp", "jax")


def switched_off_by_env() -> bool:
    """True when ``$JAXSUSP_COMPILATION_CACHE`` is 0, off, false or no (any case)."""
    return os.environ.get(ENV_SWITCH, "").strip().lower() in _OFF_WORDS


def _reset_jax_cache() -> None:
    # JAX decides once per process whether the cache is used (at the first
    # compilation) and opens the directory once; reset so a change takes effect.
    from jax.experimental.compilation_cache import compilation_cache as cc

    cc.reset_cache()


def enable(path=None, *, min_compile_time_secs: float = MIN_COMPILE_TIME_SECS, force: bool = False):
    """Turn the persistent compilation cache on; returns its directory, or None if switched off.

    Args:
      path: cache directory (created if missing); None = ``$JAXSUSP_CACHE_DIR``, else a
        directory already set in JAX (``JAX_COMPILATION_CACHE_DIR``), else ``~/.cache/jaxsusp/jax``.
      min_compile_time_secs: cache executables whose compilation took at least this long.
      force: enable even after :func:`disable` or with ``JAXSUSP_COMPILATION_CACHE=0``.
    Idempotent: a second call with the same settings changes nothing.
    """
    global _disabled
    if not force and (_disabled or switched_off_by_env()):
        return None
    import jax

    if path is None and not os.environ.get(ENV_DIR) and jax.config.values.get("jax_compilation_cache_dir"):
        path = jax.config.values["jax_compilation_cache_dir"]  # the user's own JAX setting wins
    path = os.path.abspath(os.path.expanduser(os.fspath(path))) if path is not None else default_dir()
    os.makedirs(path, exist_ok=True)
    wanted = {
        "jax_enable_compilation_cache": True,
        "jax_compilation_cache_dir": path,
        "jax_persistent_cache_min_compile_time_secs": float(min_compile_time_secs),
        "jax_persistent_cache_min_entry_size_bytes": 0,
    }
    changed = [k for k, v in wanted.items() if jax.config.values.get(k) != v]
    for k in changed:
        jax.config.update(k, wanted[k])
    if changed:
        _reset_jax_cache()
    _disabled = False
    return path


def disable() -> None:
    """Turn the persistent cache off for this process (later :func:`enable` calls are no-ops)."""
    global _disabled
    _disabled = True
    import jax

    if jax.config.values.get("jax_compilation_cache_dir") is not None or jax.config.values.get(
            "jax_enable_compilation_cache"):
        jax.config.update("jax_compilation_cache_dir", None)
        jax.config.update("jax_enable_compilation_cache", False)
        _reset_jax_cache()


def enabled() -> bool:
    """True when JAX will read and write a persistent cache directory."""
    import jax

    return bool(jax.config.values.get("jax_enable_compilation_cache")) and bool(
        jax.config.values.get("jax_compilation_cache_dir"))
