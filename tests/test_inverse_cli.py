"""``jaxsusp fit`` command line (inverse.cli.main) on the example data."""
import json
import os
import subprocess
import sys

import pytest

from inverse.cli import main

DATA = os.path.join(os.path.dirname(__file__), "..", "data")
EXAMPLE = os.path.join(DATA, "example_flow_curves.csv")
APPARENT = os.path.join(DATA, "example_flow_curves_apparent.csv")


def test_main_job(tmp_path, capsys):
    out = tmp_path / "FIT.json"
    figures = tmp_path / "figures"
    rc = main([EXAMPLE, "--eta0", "0.487", "--a1", "16e-6", "--out", str(out), "--figures", str(figures),
               "--material", "3e9", "60e6", "0.4"])
    assert rc == 0
    d = json.loads(out.read_text())
    # Generated with Sigma_c = 9.53 Pa, mu_inf = 0.27, exponent = 0.35 (data/README.md).
    assert abs(d["sigma_c_Pa"] - 9.53) < 3 * d["sigma_c_err_Pa"]
    assert abs(d["mu_law"]["mu_inf"] - 0.27) < 3 * d["mu_law"]["mu_inf_err"]
    assert abs(d["mu_law"]["exponent"] - 0.35) < 3 * d["mu_law"]["exponent_err"]
    assert d["Lc_N"] == pytest.approx(6 * 3.141592653589793 * (16e-6) ** 2 * d["sigma_c_Pa"], rel=1e-12)
    assert d["n_points"] == 120 and d["converged"]
    assert d["rheometry"]["shields"]["flagged_rows"] == 15
    assert d["rheometry"]["shields"]["stress_at_sh_1_Pa"] == pytest.approx(0.0282, abs=1e-4)
    assert abs(d["asperity_radius"]["hr_m"] - 156.1e-9) < 3 * d["asperity_radius"]["hr_err_m"]
    assert len(d["per_stress"]["stress_Pa"]) == 24
    for name in ("flow_curves.png", "friction_law.png", "jamming.png"):
        assert (figures / name).stat().st_size > 10_000
    text = capsys.readouterr().out
    assert "Sigma_c" in text and "mu_inf" in text and "Shields number < 10" in text
    assert "only the product Sigma_c x stress_scale is identified" in text


def test_apparent_rim_values_are_corrected(tmp_path):
    out = tmp_path / "FIT.json"
    assert main([APPARENT, "--out", str(out), "--quiet"]) == 0
    d = json.loads(out.read_text())
    assert d["rheometry"]["mooney_rabinowitsch"]["corrected_rows"] == 120
    assert abs(d["sigma_c_Pa"] - 9.53) < 3 * d["sigma_c_err_Pa"]
    assert abs(d["mu_law"]["exponent"] - 0.35) < 3 * d["mu_law"]["exponent_err"]


def test_bad_input_exits_with_status_2(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("phi,stress_Pa\n0.4,1\n")
    assert main([str(bad), "--eta0", "0.487", "--a1", "16e-6", "--out", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err
    assert "jaxsusp fit: error:" in err and "missing column(s) ['viscosity_Pa_s']" in err
    assert not (tmp_path / "x.json").exists()


def test_python_dash_m_entry_point():
    proc = subprocess.run([sys.executable, "-m", "inverse.cli", "--help"], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0
    assert "--law {brizmer,monotone}" in proc.stdout and "--figures" in proc.stdout
