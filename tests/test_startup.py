"""Start-up cuts: the run path loads only the jax-md modules it uses (jaxsusp._jax_md), and the
rest of jax-md stays reachable on demand."""
import os
import subprocess
import sys

ROOT = os.path.join(os.path.dirname(__file__), "..")

_CODE = r"""
import sys
import jaxsusp.cli, jaxsusp.runner
loaded = sorted(m for m in sys.modules if m == "jax_md" or m.startswith("jax_md."))
heavy = [m for m in loaded if m.split(".")[1:2] in (["energy"], ["nn"], ["rigid_body"], ["_nn"], ["simulate"])]
assert "jax_md.partition" in loaded and "jax_md.space" in loaded, loaded
assert not heavy, heavy
assert not any(m.startswith(("e3nn_jax", "flax", "sympy")) for m in sys.modules)
import jax_md
from jax_md import quantity          # from-import of a not yet loaded submodule
assert jax_md.energy.soft_sphere     # attribute access loads it too
assert "jax_md.energy" in sys.modules and quantity is jax_md.quantity
try:
    jax_md.no_such_module
except AttributeError:
    pass
else:
    raise AssertionError("missing attribute must raise AttributeError")
print("ok")
"""


def test_run_path_loads_only_the_jax_md_it_uses():
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", _CODE], capture_output=True, text=True, timeout=300, env=env,
                          cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().endswith("ok")
