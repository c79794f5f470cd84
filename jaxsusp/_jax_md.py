"""Load jax-md's submodules on demand instead of all of jax-md at once.

``import jax_md`` (any ``from jax_md import ...``) runs jax_md/__init__.py, which
imports every submodule: the neural-network potentials (e3nn-jax, flax, sympy,
scipy.signal/stats, equinox) and rigid_body, which evaluates shapes with eager
jax operations at import time. Measured on 2 CPU cores: 10-20 s, against
0.1-0.4 s for the two modules the simulator uses (``partition``, ``space``).

:func:`install` puts a package object for ``jax_md`` in ``sys.modules`` whose
submodules are imported when first named (``from jax_md import energy`` and
``jax_md.energy`` both still work), so only what is used is loaded. The
submodules themselves are jax-md's own, unchanged: results are identical. If
jax_md is already imported, nothing is done.
"""
from __future__ import annotations

import importlib
import importlib.util
import sys
import types

__all__ = ["install"]


class _LazyPackage(types.ModuleType):
    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        try:
            module = importlib.import_module(f"{self.__name__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{self.__name__}.{name}":
                raise
            raise AttributeError(f"module {self.__name__!r} has no attribute {name!r}") from None
        setattr(self, name, module)
        return module


def install(name: str = "jax_md") -> bool:
    """Register the on-demand ``jax_md`` package; True if installed, False if already imported."""
    if name in sys.modules:
        return False
    spec = importlib.util.find_spec(name)
    if spec is None or spec.submodule_search_locations is None:
        return False
    module = _LazyPackage(name, "jax-md, submodules imported on first use (jaxsusp._jax_md)")
    module.__spec__ = spec
    module.__file__ = spec.origin
    module.__path__ = list(spec.submodule_search_locations)
    module.__package__ = name
    module.__loader__ = spec.loader
    sys.modules[name] = module
    return True
