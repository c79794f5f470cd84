"""Reading and validating flow-curve files (inverse.flowcurve).

Every bad-input case raises a ValueError whose message names the problem, the
file and the row; each has its own test that checks the message.
"""
import os
import re
import warnings

import numpy as np
import pytest

import inverse
from inverse import FlowCurves, flow_curves_from_arrays, read_flow_curves, write_flow_curves

DATA = os.path.join(os.path.dirname(__file__), "..", "data")
EXAMPLE = os.path.join(DATA, "example_flow_curves.csv")

HEADER = "phi,stress_Pa,viscosity_Pa_s\n"


def _good_rows(phis=(0.40, 0.45), n=5):
    rows = []
    for p in phis:
        for k, s in enumerate(np.logspace(-1, 2, n)):
            rows.append(f"{p},{s:.6g},{5.0 + 10 * p - 0.1 * k}")
    return rows


def _write(tmp_path, text, name="curves.csv", toml=None):
    path = tmp_path / name
    path.write_text(text)
    if toml is not None:
        path.with_suffix(".toml").write_text(toml)
    return str(path)


def _read(path, **kw):
    kw.setdefault("eta0", 0.487)
    kw.setdefault("a1", 16e-6)
    return read_flow_curves(path, **kw)


# --------------------------------------------------------------------------- good input
def test_example_file_reads_with_its_metadata():
    c = read_flow_curves(EXAMPLE)
    assert isinstance(c, FlowCurves)
    assert c.n_points == 120
    np.testing.assert_allclose(c.phi_values, [0.40, 0.43, 0.45, 0.47, 0.49])
    # Metadata from example_flow_curves.toml (paper sections 4.1, 5).
    assert c.eta0 == 0.487 and c.a1 == 16e-6
    assert c.particle_radius == 20e-6 and c.delta_rho == 72.0
    assert c.viscosity_err is not None and not np.any(c.apparent)
    np.testing.assert_allclose(c.log_viscosity_err, 0.03, rtol=1e-12)
    np.testing.assert_allclose(c.stress, c.viscosity * c.shear_rate, rtol=1e-12)
    # Lines are file lines: two comment lines and the header precede row 1.
    assert c.lines[0] == 4


def test_write_read_round_trip(tmp_path):
    c = read_flow_curves(EXAMPLE)
    out = str(tmp_path / "copy.csv")
    write_flow_curves(out, c, header_comment="copy", provenance={"seed": 7, "note": "x"})
    d = read_flow_curves(out)
    for name in ("phi", "stress", "viscosity", "shear_rate", "viscosity_err", "apparent"):
        np.testing.assert_array_equal(getattr(c, name), getattr(d, name))
    assert (d.eta0, d.a1, d.delta_rho, d.particle_radius) == (c.eta0, c.a1, c.delta_rho, c.particle_radius)


def test_arguments_override_toml_with_a_warning(tmp_path):
    path = _write(tmp_path, HEADER + "\n".join(_good_rows()) + "\n", toml="eta0_Pa_s = 0.5\na1_m = 16e-6\n")
    with pytest.warns(UserWarning, match="eta0 = 0.487 given as argument overrides eta0_Pa_s = 0.5"):
        c = read_flow_curves(path, eta0=0.487)
    assert c.eta0 == 0.487 and c.a1 == 16e-6
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert read_flow_curves(path).eta0 == 0.5


def test_apparent_flag_from_metadata(tmp_path):
    path = _write(tmp_path, HEADER + "\n".join(_good_rows()) + "\n",
                  toml="eta0_Pa_s = 0.487\na1_m = 16e-6\napparent = true\n")
    assert np.all(read_flow_curves(path).apparent)


def test_comments_blank_lines_and_optional_columns(tmp_path):
    text = "# comment\n\nphi,stress_Pa,viscosity_Pa_s,apparent,shear_rate_1_s\n"
    for p in (0.4, 0.45):
        for k, s in enumerate((0.1, 1.0, 10.0, 100.0, 1000.0)):
            eta = 5.0 - 0.1 * k
            text += f"{p},{s},{eta},{k % 2},{s / eta}\n"
    c = _read(_write(tmp_path, text))
    assert c.n_points == 10
    np.testing.assert_array_equal(c.apparent[:5], [False, True, False, True, False])


# --------------------------------------------------------------------------- bad input
def test_missing_column(tmp_path):
    path = _write(tmp_path, "phi,stress_Pa\n0.4,1\n")
    with pytest.raises(ValueError, match=r"curves\.csv: missing column\(s\) \['viscosity_Pa_s'\]"):
        _read(path)


def test_nan_value(tmp_path):
    rows = _good_rows()
    rows[2] = "0.4,0.5,nan"
    path = _write(tmp_path, HEADER + "\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"curves\.csv: row 3 \(line 4\): column 'viscosity_Pa_s' is NaN"):
        _read(path)


def test_empty_cell_counts_as_nan(tmp_path):
    rows = _good_rows()
    rows[1] = "0.4,,5.0"
    path = _write(tmp_path, HEADER + "\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"row 2 \(line 3\): column 'stress_Pa' is NaN or empty"):
        _read(path)


def test_not_a_number(tmp_path):
    rows = _good_rows()
    rows[0] = "0.4,abc,5.0"
    path = _write(tmp_path, HEADER + "\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"row 1 \(line 2\): column 'stress_Pa' = 'abc' is not a number"):
        _read(path)


def test_infinite_value(tmp_path):
    rows = _good_rows()
    rows[4] = "0.4,1000,inf"
    path = _write(tmp_path, HEADER + "\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"row 5 \(line 6\): column 'viscosity_Pa_s' is inf"):
        _read(path)


def test_non_positive_stress(tmp_path):
    rows = _good_rows()
    rows[0] = "0.4,-0.1,5.0"
    path = _write(tmp_path, HEADER + "\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"row 1 \(line 2\): column 'stress_Pa' = -0.1 is not positive"):
        _read(path)


def test_non_positive_viscosity(tmp_path):
    rows = _good_rows()
    rows[6] = "0.45,0.562341,0"
    path = _write(tmp_path, HEADER + "\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"row 7 \(line 8\): column 'viscosity_Pa_s' = 0 is not positive"):
        _read(path)


def test_duplicate_point(tmp_path):
    rows = _good_rows()
    rows[2] = rows[1]
    path = _write(tmp_path, HEADER + "\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"row 3 \(line 4\): duplicate point: stress 0.562341 Pa at phi = 0.4 "
                                         r"already given at row 2"):
        _read(path)


def test_unsorted_points(tmp_path):
    rows = _good_rows()
    rows[1], rows[2] = rows[2], rows[1]
    path = _write(tmp_path, HEADER + "\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"row 3 \(line 4\): unsorted points: at phi = 0.4 the stress must be "
                                         r"strictly increasing, but 0.562341 Pa follows 3.16228 Pa"):
        _read(path)


def test_phi_outside_range(tmp_path):
    rows = _good_rows(phis=(0.40, 0.75))
    path = _write(tmp_path, HEADER + "\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"row 6 \(line 7\): phi = 0.75 is outside \(0, 0.7\)"):
        _read(path)


def test_phi_zero(tmp_path):
    rows = _good_rows(phis=(0.0, 0.4))
    path = _write(tmp_path, HEADER + "\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"row 1 \(line 2\): phi = 0 is outside \(0, 0.7\)"):
        _read(path)


def test_phi_given_as_percentage(tmp_path):
    rows = _good_rows(phis=(40, 45))
    path = _write(tmp_path, HEADER + "\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"phi = 40 is outside \(0, 0.7\) \(phi looks like a percentage"):
        _read(path)


def test_relative_viscosity_below_one_means_wrong_units(tmp_path):
    # eta0 given in mPa s (487) while the column is in Pa s: eta/eta0 ~ 0.01.
    path = _write(tmp_path, HEADER + "\n".join(_good_rows()) + "\n")
    with pytest.raises(ValueError, match=r"row 1 \(line 2\): relative viscosity eta/eta0 = 0.0185 < 1 .*"
                                         r"check the units \(both in Pa s, not mPa s\)"):
        _read(path, eta0=487.0)


def test_viscosity_column_in_mpa_s(tmp_path):
    # The column in mPa s, eta0 in Pa s: eta/eta0 ~ 1e4 at phi = 0.40, a
    # hundred times beyond even the frictional jamming bound of Table 3.
    rows = [f"0.4,{s:.6g},{5000.0 - 10 * k}" for k, s in enumerate(np.logspace(-1, 2, 5))]
    path = _write(tmp_path, HEADER + "\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"row 1 \(line 2\): relative viscosity eta/eta0 = 1.03e\+04 is "
                                         r"implausibly large at phi = 0.4; check the units \(is "
                                         r"viscosity_Pa_s in mPa s\?\)"):
        _read(path)
    # A user whose units are right can switch the check off.
    assert _read(path, check_units=False).n_points == 5


def test_inconsistent_shear_rate(tmp_path):
    text = "phi,stress_Pa,viscosity_Pa_s,shear_rate_1_s\n"
    for k, s in enumerate((0.1, 1.0, 10.0, 100.0, 1000.0)):
        rate = s / 5.0 if k != 3 else 1000 * s / 5.0  # a rate column in 1/ms, say
        text += f"0.4,{s},5.0,{rate}\n"
    path = _write(tmp_path, text)
    with pytest.raises(ValueError, match=r"row 4 \(line 5\): stress_Pa = 100 but viscosity_Pa_s x "
                                         r"shear_rate_1_s = 100000 .* inconsistent, check their units"):
        _read(path)


def test_too_few_points_per_phi(tmp_path):
    rows = _good_rows(phis=(0.40,)) + _good_rows(phis=(0.45,), n=3)
    path = _write(tmp_path, HEADER + "\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"only 3 point\(s\) at phi = 0.45 \(rows 6, 7, 8\); at least 5 per "
                                         r"volume fraction are needed"):
        _read(path)
    assert _read(path, min_points_per_phi=3).n_points == 8


def test_missing_eta0(tmp_path):
    path = _write(tmp_path, HEADER + "\n".join(_good_rows()) + "\n")
    with pytest.raises(ValueError, match=r"curves\.csv: the suspending-fluid viscosity eta0 \[Pa s\] is missing"):
        read_flow_curves(path, a1=16e-6)


def test_missing_a1(tmp_path):
    path = _write(tmp_path, HEADER + "\n".join(_good_rows()) + "\n")
    with pytest.raises(ValueError, match=r"the particle radius a1 \[m\] is missing"):
        read_flow_curves(path, eta0=0.487)


def test_a1_in_micrometres(tmp_path):
    path = _write(tmp_path, HEADER + "\n".join(_good_rows()) + "\n")
    with pytest.raises(ValueError, match=r"a1 = 16 m is larger than a centimetre: a1 is in metres"):
        _read(path, a1=16.0)


def test_unknown_metadata_key(tmp_path):
    path = _write(tmp_path, HEADER + "\n".join(_good_rows()) + "\n", toml="eta0 = 0.487\n")
    with pytest.raises(ValueError, match=r"curves\.toml: unknown metadata key\(s\) \['eta0'\]"):
        read_flow_curves(path)


def test_metadata_value_not_a_number(tmp_path):
    path = _write(tmp_path, HEADER + "\n".join(_good_rows()) + "\n", toml='eta0_Pa_s = "0.487"\n')
    with pytest.raises(ValueError, match=r"curves\.toml: eta0_Pa_s = '0.487' must be a number"):
        read_flow_curves(path)


def test_error_larger_than_value(tmp_path):
    text = "phi,stress_Pa,viscosity_Pa_s,viscosity_err_Pa_s\n"
    for k, s in enumerate((0.1, 1.0, 10.0, 100.0, 1000.0)):
        text += f"0.4,{s},5.0,{0.15 if k != 2 else 5.0}\n"
    path = _write(tmp_path, text)
    with pytest.raises(ValueError, match=r"row 3 \(line 4\): viscosity_err_Pa_s = 5 is not smaller than "
                                         r"viscosity_Pa_s = 5"):
        _read(path)


def test_apparent_not_zero_or_one(tmp_path):
    text = "phi,stress_Pa,viscosity_Pa_s,apparent\n"
    for k, s in enumerate((0.1, 1.0, 10.0, 100.0, 1000.0)):
        text += f"0.4,{s},5.0,{2 if k == 1 else 0}\n"
    path = _write(tmp_path, text)
    with pytest.raises(ValueError, match=r"row 2 \(line 3\): column 'apparent' = 2 must be 0 or 1"):
        _read(path)


def test_apparent_in_column_and_metadata(tmp_path):
    text = "phi,stress_Pa,viscosity_Pa_s,apparent\n" + "".join(
        f"0.4,{s},5.0,0\n" for s in (0.1, 1.0, 10.0, 100.0, 1000.0))
    path = _write(tmp_path, text, toml="apparent = false\n")
    with pytest.raises(ValueError, match=r"both an 'apparent' column and 'apparent' in .*curves\.toml"):
        _read(path)


def test_wrong_number_of_fields(tmp_path):
    rows = _good_rows()
    rows[3] += ",7"
    path = _write(tmp_path, HEADER + "\n".join(rows) + "\n")
    with pytest.raises(ValueError, match=r"row 4 \(line 5\): 4 fields, the header has 3"):
        _read(path)


def test_empty_file(tmp_path):
    path = _write(tmp_path, "# only a comment\n")
    with pytest.raises(ValueError, match=r"curves\.csv: empty file"):
        _read(path)


def test_no_data_rows(tmp_path):
    path = _write(tmp_path, HEADER)
    with pytest.raises(ValueError, match=r"curves\.csv: no data rows"):
        _read(path)


def test_missing_file(tmp_path):
    with pytest.raises(ValueError, match=r"nope\.csv: no such file"):
        _read(str(tmp_path / "nope.csv"))


def test_explicit_metadata_file_missing(tmp_path):
    path = _write(tmp_path, HEADER + "\n".join(_good_rows()) + "\n")
    with pytest.raises(ValueError, match=r"meta\.toml: metadata file not found"):
        _read(path, metadata=str(tmp_path / "meta.toml"))


def test_arrays_are_checked_the_same_way():
    with pytest.raises(ValueError, match=r"<arrays>: row 2: column 'viscosity_Pa_s' = -1 is not positive"):
        flow_curves_from_arrays([0.4, 0.4], [1.0, 2.0], [5.0, -1.0], eta0=0.487, a1=16e-6,
                                min_points_per_phi=1)
    with pytest.raises(ValueError, match=r"column 'stress_Pa' has 1 rows, phi has 2"):
        flow_curves_from_arrays([0.4, 0.4], [1.0], [5.0, 4.0], eta0=0.487, a1=16e-6)


def test_select_revalidates():
    c = read_flow_curves(EXAMPLE)
    keep = c.phi == 0.40
    d = c.select(keep)
    assert d.n_points == 24 and np.all(d.phi == 0.40)
    with pytest.raises(ValueError, match=re.escape("mask shape (3,) != (120,)")):
        c.select(np.ones(3, bool))


def test_curated_namespace():
    for name in inverse.__all__:
        assert hasattr(inverse, name), name
