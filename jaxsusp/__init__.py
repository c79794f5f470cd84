"""jaxsusp: differentiable JAX simulator of dense suspensions of rough frictional
spheres in shear, after Lobry, Lemaire, Blanc, Gallier & Peters (JFM 2019).

Public surface (everything else is internal):

- physics laws, pure and differentiable: :mod:`jaxsusp.contact` (eqs 2.3-2.10),
  :mod:`jaxsusp.friction` (eq 2.11 and general laws), :mod:`jaxsusp.closure`
  (section 3.3), :mod:`jaxsusp.lubrication` (two-sphere resistance),
  :mod:`jaxsusp.fcm` (far field);
- configuration: :class:`Scene` (with its :class:`Structure`, the
  compilation key, and :class:`Protocol`), :func:`random_packing`,
  :func:`validate_configuration`;
- running: :func:`run` (HDF5 run files, resume), :func:`make_simulation`
  (the pure init/evaluate/advance functions), :class:`Params`,
  :class:`SimState`, :func:`advance_until` (advance with neighbour overflow
  handled), :mod:`jaxsusp.members` (members of one scene in one vmapped
  program), :mod:`jaxsusp.compilation_cache`;
- statistics: :func:`block_average`.

Heavy modules (jax-md) are imported on first use, and of jax-md only the
submodules used (:mod:`jaxsusp._jax_md`).
"""
from __future__ import annotations

import importlib

from . import _jax_md

# jax-md's package __init__ imports all of jax-md (10-20 s); load only what is used.
_jax_md.install()

from . import closure as closure  # noqa: E402
from . import contact as contact  # noqa: E402
from . import friction as friction  # noqa: E402
from . import stats as stats  # noqa: E402
from .scene import Protocol as Protocol  # noqa: E402
from .scene import Scene as Scene  # noqa: E402
from .scene import Structure as Structure  # noqa: E402
from .stats import block_average as block_average  # noqa: E402

__version__ = "0.1.0"

_LAZY = {
    "run": ("runner", "run"),
    "RunResult": ("runner", "RunResult"),
    "make_simulation": ("simulate", "make_simulation"),
    "Params": ("state", "Params"),
    "SimState": ("state", "SimState"),
    "advance_until": ("neighbours", "advance_until"),
    "compilation_cache": ("compilation_cache", None),
    "random_packing": ("packing", "random_packing"),
    "validate_configuration": ("packing", "validate_configuration"),
    "members": ("members", None),
    "lubrication": ("lubrication", None),
    "fcm": ("fcm", None),
    "farfield": ("farfield", None),
    "runfile": ("runfile", None),
}

__all__ = ["closure", "contact", "friction", "stats", "Scene", "Structure", "Protocol", "block_average"] + list(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        module, attr = _LAZY[name]
        mod = importlib.import_module(f".{module}", __name__)
        value = mod if attr is None else getattr(mod, attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'jaxsusp' has no attribute {name!r}")
