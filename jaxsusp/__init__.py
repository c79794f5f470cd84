"""jaxsusp: differentiable JAX simulator of dense suspensions of rough frictional
spheres in shear, after Lobry, Lemaire, Blanc, Gallier & Peters (JFM 2019).

Public surface (everything else is internal):

- physics laws, pure and differentiable: :mod:`jaxsusp.contact` (eqs 2.3-2.10),
  :mod:`jaxsusp.friction` (eq 2.11 and general laws), :mod:`jaxsusp.closure`
  (section 3.3), :mod:`jaxsusp.lubrication` (two-sphere resistance),
  :mod:`jaxsusp.fcm` (far field);
- configuration: :class:`Scene`, :func:`random_packing`,
  :func:`validate_configuration`;
- running: :func:`run` (HDF5 run files, resume), :func:`make_simulation`
  (the pure init/evaluate/advance functions), :class:`Params`;
- statistics: :func:`block_average`.

Heavy modules (jax-md) are imported on first use.
"""
from __future__ import annotations

import importlib

from . import closure as closure
from . import contact as contact
from . import friction as friction
from . import stats as stats
from .scene import Scene as Scene
from .stats import block_average as block_average

__version__ = "0.1.0"

_LAZY = {
    "run": ("runner", "run"),
    "RunResult": ("runner", "RunResult"),
    "make_simulation": ("simulate", "make_simulation"),
    "Params": ("simulate", "Params"),
    "SimState": ("simulate", "SimState"),
    "random_packing": ("packing", "random_packing"),
    "validate_configuration": ("packing", "validate_configuration"),
    "lubrication": ("lubrication", None),
    "fcm": ("fcm", None),
    "farfield": ("farfield", None),
    "runfile": ("runfile", None),
}

__all__ = ["closure", "contact", "friction", "stats", "Scene", "block_average"] + list(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        module, attr = _LAZY[name]
        mod = importlib.import_module(f".{module}", __name__)
        value = mod if attr is None else getattr(mod, attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'jaxsusp' has no attribute {name!r}")
