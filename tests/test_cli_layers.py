"""Dependencies point one way: the simulator (jaxsusp) never imports the inverse package;
the ``jaxsusp`` console script is the dispatcher inverse.cli.jaxsusp_main."""
import ast
import os
import pkgutil
import subprocess
import sys
from importlib import metadata

import pytest

import jaxsusp
from inverse.cli import USAGE, jaxsusp_main

ROOT = os.path.join(os.path.dirname(__file__), "..")


def _jaxsusp_modules():
    return ["jaxsusp"] + [f"jaxsusp.{m.name}" for m in pkgutil.iter_modules(jaxsusp.__path__)]


def test_no_jaxsusp_module_imports_inverse():
    """Import jaxsusp.cli, then every jaxsusp module, in a fresh process: inverse never loads."""
    code = (
        "import importlib, sys\n"
        "import jaxsusp.cli\n"
        "assert not [m for m in sys.modules if m == 'inverse' or m.startswith('inverse.')], 'after jaxsusp.cli'\n"
        f"for name in {_jaxsusp_modules()!r}:\n"
        "    importlib.import_module(name)\n"
        "bad = sorted(m for m in sys.modules if m == 'inverse' or m.startswith('inverse.'))\n"
        "assert not bad, bad\n"
        "print('ok', len(sys.modules))\n"
    )
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env,
                          cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith("ok")


def test_no_jaxsusp_source_names_inverse():
    """Also statically: no import statement under jaxsusp/ names the inverse package."""
    pkg = os.path.dirname(jaxsusp.__file__)
    offenders = []
    for name in sorted(os.listdir(pkg)):
        if not name.endswith(".py"):
            continue
        tree = ast.parse(open(os.path.join(pkg, name)).read())
        for node in ast.walk(tree):
            mods = []
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                mods = [node.module]
            offenders += [f"{name}:{node.lineno} {m}" for m in mods if m.split(".")[0] == "inverse"]
    assert not offenders


def test_console_script_is_the_dispatcher():
    eps = [ep for ep in metadata.entry_points(group="console_scripts") if ep.name == "jaxsusp"]
    assert eps and eps[0].value == "inverse.cli:jaxsusp_main"


def test_dispatcher_usage_and_exit_codes(capsys):
    assert jaxsusp_main([]) == 2
    assert capsys.readouterr().out.strip() == USAGE
    assert jaxsusp_main(["--help"]) == 0 and jaxsusp_main(["-h"]) == 0
    assert "jaxsusp {run,sweep,calibrate,fit}" in capsys.readouterr().out
    assert jaxsusp_main(["bogus"]) == 2
    err = capsys.readouterr().err
    assert "jaxsusp: unknown command 'bogus'" in err and USAGE in err


@pytest.mark.parametrize("cmd, text", [("run", "--no-compilation-cache"), ("fit", "--law {brizmer,monotone}")])
def test_dispatcher_subcommand_help(cmd, text, capsys):
    with pytest.raises(SystemExit) as exc:
        jaxsusp_main([cmd, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert f"usage: jaxsusp {cmd}" in out and text in out
