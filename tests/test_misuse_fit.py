"""Misuse of ``jaxsusp fit``: fits that judge themselves, and bad inputs.

Each test builds a small synthetic data set (inverse.simulate_flow_curves or
random numbers) and checks what the user sees: the exit status, the verdict
in the summary and in FIT.json, warnings for parameters at a bound or
unphysical, consistent identifiability wording, and error messages that name
the file, the column or field and the bad value.
"""
import json
import os
import re

import numpy as np
import pytest

from inverse import fit_flow_curves, flow_curves_from_arrays, read_flow_curves, simulate_flow_curves
from inverse.cli import _table_text, build_parser, main
from inverse.flowcurve import write_flow_curves
from inverse.jamming import JammingTable
from jaxsusp.friction import brizmer_law

EXAMPLE = os.path.join(os.path.dirname(__file__), "..", "data", "example_flow_curves.csv")
ETA0, A1 = 0.487, 16e-6
PHI = (0.40, 0.43, 0.45, 0.47, 0.49)
STRESS = np.logspace(-1, 3, 12)
LAW = brizmer_law(0.27, 0.35)


def _write(tmp_path, name, curves):
    path = tmp_path / f"{name}.csv"
    write_flow_curves(path, curves)
    return str(path)


def _noise(with_errors: bool, seed: int = 1):
    """Viscosities drawn log-uniformly at random: no dependence on phi or stress."""
    rng = np.random.default_rng(seed)
    phi = np.repeat(PHI, STRESS.size)
    stress = np.tile(STRESS, len(PHI))
    eta = ETA0 * np.exp(rng.uniform(np.log(2.0), np.log(500.0), phi.size))
    return flow_curves_from_arrays(phi, stress, eta, eta0=ETA0, a1=A1,
                                   viscosity_err=0.03 * eta if with_errors else None, source="noise")


def _run(tmp_path, path, *extra):
    out = tmp_path / "fit.json"
    if out.exists():
        out.unlink()
    rc = main([path, "--out", str(out), *extra])
    return rc, (json.loads(out.read_text()) if out.exists() else None)


def test_noise_with_errors_is_rejected(tmp_path, capsys):
    path = _write(tmp_path, "noise_err", _noise(True))
    rc, d = _run(tmp_path, path)
    text = capsys.readouterr()
    assert rc == 3  # inverse.cli.EXIT_REJECTED
    g = d["goodness_of_fit"]
    assert g["verdict"] == "rejected" and g["p_value"] < 1e-3 and g["threshold"] == 1e-3
    assert g["dof"] == d["dof"] and g["chi2"] == pytest.approx(d["chi2"])
    assert "REJECTED: the model does not describe the data (chi2/dof = " in text.out
    assert "REJECTED" in text.err and "--accept-misfit" in text.err
    assert d["warnings"], "a fit of noise must warn about its parameters"
    # The explicit flag accepts it (exit 0), the verdict still written and printed.
    rc, d = _run(tmp_path, path, "--accept-misfit")
    assert rc == 0 and d["goodness_of_fit"]["verdict"] == "rejected"
    assert "REJECTED" in capsys.readouterr().out


def test_noise_without_errors_is_rejected_and_rescaling_stated(tmp_path, capsys):
    rc, d = _run(tmp_path, _write(tmp_path, "noise", _noise(False)))
    out = capsys.readouterr().out
    assert rc == 3
    g = d["goodness_of_fit"]
    assert g["verdict"] == "rejected" and g["errors"] == "estimated"
    assert g["null_model"]["p_value"] >= 1e-3  # no better than one constant viscosity
    assert g["error_rescaling"]["applied"] is True and g["error_rescaling"]["error_factor"] > 0
    assert "RESCALED" in out and "no better than one constant viscosity" in out


def test_misfit_far_beyond_the_scatter_is_rejected(tmp_path):
    """Smooth, shear-thickening curves (1 % scatter) that the closure cannot describe, no error column."""
    rng = np.random.default_rng(2)
    phi = np.repeat(PHI, STRESS.size)
    stress = np.tile(STRESS, len(PHI))
    eta = ETA0 / (1 - phi / 0.6) ** 2 * (stress / 10.0) ** 0.4 * np.exp(0.01 * rng.standard_normal(phi.size))
    curves = flow_curves_from_arrays(phi, stress, eta, eta0=ETA0, a1=A1, check_units=False)
    result = fit_flow_curves(curves)
    g = result.goodness_of_fit
    assert result.rejected and g["p_value"] < 1e-3 and "scatter" in g["message"]
    assert "REJECTED" in result.summary()


def test_good_fits_pass(tmp_path, capsys):
    # With errors: the README's first command on the shipped example exits 0.
    rc, d = _run(tmp_path, EXAMPLE)
    assert rc == 0 and d["goodness_of_fit"]["verdict"] == "accepted" and d["warnings"] == []
    assert "goodness of fit: accepted" in capsys.readouterr().out
    # Without errors: accepted against the scatter along each curve, the rescaling stated.
    curves = simulate_flow_curves(sigma_c=9.53, law=LAW, phi=PHI, stress=STRESS, eta0=ETA0, a1=A1,
                                  noise=0.03, seed=5, with_errors=False)
    rc, d = _run(tmp_path, _write(tmp_path, "good", curves))
    assert rc == 0
    g = d["goodness_of_fit"]
    assert g["verdict"] == "accepted" and g["errors"] == "estimated" and g["error_rescaling"]["applied"]
    assert "RESCALED" in capsys.readouterr().out


def test_parameters_at_a_bound_are_warned_about(tmp_path):
    # Every stress far above Sigma_c: the data do not show the transition.
    curves = simulate_flow_curves(sigma_c=9.53, law=LAW, phi=PHI, stress=np.logspace(5, 7, 8), eta0=ETA0, a1=A1)
    result = fit_flow_curves(curves)
    assert any("Sigma_c" in w for w in result.warnings), result.warnings
    assert any(w.startswith("WARNING: ") and "Sigma_c" in w for w in result.summary().splitlines()
               for w in [w.strip()])
    assert result.to_dict()["warnings"] == list(result.warnings)


def test_unphysical_per_stress_phi_m_is_warned_about():
    stress = np.array([1.0, 2.0])
    table = _table(stress, phi_m=np.array([1.9, 0.55]))
    assert any("phi_m > 1" in w for w in table.warnings)
    assert "phi_m>1" in table.flags[0] and table.flags[1] == ""


def _table(stress, phi_m=None):
    """A JammingTable of len(stress) levels with plausible values (flags from the real rule)."""
    from inverse.jamming import _level_flags

    L = stress.size
    pm = np.full(L, 0.55) if phi_m is None else phi_m
    one = np.ones(L)
    valid = np.ones((L, len(PHI)), bool)
    flags, warnings = _level_flags(stress, pm, 0.01 * one, one, valid, np.asarray(PHI), one)
    return JammingTable(stress=stress, reduced_stress=stress / 9.53, n_phi=np.full(L, 5), alpha0=one,
                        alpha0_err=0.1 * one, phi_m=pm, phi_m_err=0.01 * one, chi2=one,
                        invertible=np.ones(L, bool), mu_eff=0.3 * one, mu_eff_err=0.01 * one,
                        mu_eff_lo=0.29 * one, mu_eff_hi=0.31 * one, fn=1e-9 * one, error_model="given",
                        fn_err=0 * one, flags=flags, warnings=warnings)


def test_identifiability_wording_is_consistent(tmp_path, capsys):
    """One stress for every phi: nothing but mu_eff at one load is identified."""
    phi = np.linspace(0.30, 0.49, 8)
    parts = [simulate_flow_curves(sigma_c=9.53, law=LAW, phi=[p], stress=[10.0], eta0=ETA0, a1=A1, seed=k)
             for k, p in enumerate(phi)]
    curves = flow_curves_from_arrays(np.concatenate([c.phi for c in parts]), np.full(8, 10.0),
                                     np.concatenate([c.viscosity for c in parts]), eta0=ETA0, a1=A1,
                                     viscosity_err=np.concatenate([c.viscosity_err for c in parts]),
                                     min_points_per_phi=1)
    rc, d = _run(tmp_path, _write(tmp_path, "one_level", curves), "--min-points", "1")
    out = capsys.readouterr().out
    ident = d["identifiability"]["identified"]
    assert ident["sigma_c_times_stress_scale"] == "not identified"
    lines = out.splitlines()
    not_id = next(line for line in lines if line.strip().startswith("NOT IDENTIFIED:"))
    # Every line agrees with the one source of truth.
    labels = {"sigma_c": "Sigma_c   ", "Lc": "Lc = ", "mu_inf": "mu_inf", "exponent": "exponent",
              "sigma_c_times_stress_scale": "Sigma_c x stress_scale ="}
    for name, label in labels.items():
        line = next(line for line in lines if line.strip().startswith(label.strip()) and "=" in line
                    or line.strip().startswith(label))
        if ident[name] == "not identified":
            assert "(identified)" not in line and "NOT IDENTIFIED" in line, line
        else:
            assert "NOT IDENTIFIED" not in line, line
    for shown in ("Sigma_c x stress_scale", "mu_inf", "exponent"):
        assert shown in not_id
    assert "(identified)" not in out


def test_unit_message_names_an_option_that_exists(tmp_path, capsys):
    good = simulate_flow_curves(sigma_c=9.53, law=LAW, phi=PHI, stress=STRESS, eta0=ETA0, a1=A1, seed=3)
    mpas = flow_curves_from_arrays(good.phi, good.stress, good.viscosity * 1000, eta0=ETA0, a1=A1,
                                   viscosity_err=good.viscosity_err * 1000, check_units=False)
    path = _write(tmp_path, "mpas", mpas)
    rc, _ = _run(tmp_path, path)
    err = capsys.readouterr().err
    assert rc == 2 and "mPa s" in err and "mpas.csv" in err
    options = {a for action in build_parser()._actions for a in action.option_strings}
    named = set(re.findall(r"--[a-z][a-z0-9-]*", err))
    assert named and named <= options, (named, err)
    rc, _ = _run(tmp_path, path, *sorted(named))
    assert rc != 2


def test_bom_is_accepted(tmp_path):
    good = simulate_flow_curves(sigma_c=9.53, law=LAW, phi=PHI, stress=STRESS, eta0=ETA0, a1=A1, seed=3)
    path = _write(tmp_path, "good", good)
    csv_text = open(path, encoding="utf-8").read()
    toml_text = open(path[:-4] + ".toml", encoding="utf-8").read()
    (tmp_path / "bom.csv").write_text(csv_text, encoding="utf-8-sig")
    (tmp_path / "bom.toml").write_text(toml_text, encoding="utf-8-sig")
    curves = read_flow_curves(tmp_path / "bom.csv")
    assert curves.n_points == good.n_points and curves.eta0 == ETA0
    np.testing.assert_allclose(curves.viscosity, good.viscosity, rtol=1e-15)


def _bad_file(tmp_path, name, edit=None, toml_edit=None, raw=None):
    good = simulate_flow_curves(sigma_c=9.53, law=LAW, phi=PHI, stress=STRESS, eta0=ETA0, a1=A1, seed=3)
    src = _write(tmp_path, "src", good)
    lines = open(src).read().split("\n")
    if edit:
        edit(lines)
    path = tmp_path / f"{name}.csv"
    if raw is not None:
        path.write_bytes(raw("\n".join(lines)))
    else:
        path.write_text("\n".join(lines))
    toml = open(src[:-4] + ".toml").read()
    (tmp_path / f"{name}.toml").write_text(toml_edit(toml) if toml_edit else toml)
    return path


def _cell(lines, row, col, value):
    cells = lines[row].split(",")
    cells[col] = value
    lines[row] = ",".join(cells)


@pytest.mark.parametrize("name, edit, toml_edit, raw, expected", [
    ("nan_visc", lambda ls: _cell(ls, 3, 2, "nan"), None, None, ["row 3 (line 4)", "'viscosity_Pa_s'", "'nan'"]),
    ("empty_cell", lambda ls: _cell(ls, 3, 2, ""), None, None, ["row 3 (line 4)", "'viscosity_Pa_s'", "empty"]),
    ("neg_stress", lambda ls: _cell(ls, 3, 1, "-1.0"), None, None, ["'stress_Pa'", "-1", "not positive"]),
    ("unsorted", lambda ls: ls.__setitem__(slice(3, 5), [ls[4], ls[3]]), None, None,
     ["row 4 (line 5)", "unsorted", "strictly increasing"]),
    ("missing", lambda ls: ls.__setitem__(0, ls[0].replace("viscosity_Pa_s", "viscosity_mPa_s")), None, None,
     ["missing column(s) ['viscosity_Pa_s']", "viscosity_mPa_s", "Pa s"]),
    ("semicolon", lambda ls: ls.__setitem__(slice(None), [x.replace(",", ";") for x in ls]), None, None,
     ["';'-separated", "comma-separated"]),
    ("latin1", lambda ls: ls.insert(0, "# viscosit\u00e9 [Pa\u00b7s]"), None, lambda t: t.encode("latin-1"),
     ["not UTF-8", "line 1", "0xe9"]),
    ("neg_eta0", None, lambda t: t.replace("eta0_Pa_s = 0.487", "eta0_Pa_s = -0.487"), None,
     ["neg_eta0.toml", "eta0_Pa_s", "-0.487"]),
    ("str_eta0", None, lambda t: t.replace("eta0_Pa_s = 0.487", 'eta0_Pa_s = "0.487"'), None,
     ["str_eta0.toml", "eta0_Pa_s", "'0.487'"]),
])
def test_input_errors_name_file_field_and_value(tmp_path, name, edit, toml_edit, raw, expected):
    path = _bad_file(tmp_path, name, edit, toml_edit, raw)
    with pytest.raises(ValueError) as info:
        read_flow_curves(path)
    msg = str(info.value)
    assert f"{name}.csv" in msg or f"{name}.toml" in msg
    for part in expected:
        assert part in msg, (part, msg)


def test_long_table_is_summarised(capsys, tmp_path):
    table = _table(np.logspace(-1, 3, 20_000))
    text = _table_text(table, "fit.json")
    lines = text.splitlines()
    assert len(lines) <= 45
    assert "... 19960 more rows (all 20000 in fit.json) ..." in text
    # And through the command line on a 5 x 200-point data set.
    curves = simulate_flow_curves(sigma_c=9.53, law=LAW, phi=PHI, stress=np.logspace(-1, 3, 200), eta0=ETA0,
                                  a1=A1, seed=4)
    rc, d = _run(tmp_path, _write(tmp_path, "long", curves))
    out = capsys.readouterr().out
    assert rc == 0 and len(d["per_stress"]["stress_Pa"]) == 200
    assert len(out.splitlines()) < 80 and "... 160 more rows (all 200 in" in out
