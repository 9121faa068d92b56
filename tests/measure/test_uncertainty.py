"""Error bars (ctbundle.measure._uncertainty): their terms carried through, their flags, how they are shown.

Whether they cover like a normal is measured on phantoms by scripts/validate_uncertainty.py (too long for the
suite); here each piece is checked against what it must be.
"""

import math
import warnings

import numpy as np
import pandas as pd
import pytest

from ctbundle._shared.describe import pm
from ctbundle._shared.findings import CtbundleWarning
from ctbundle.measure import measure_bundle
from ctbundle.measure._bundle import AXIS_DEPENDENT_FLAGS, UNCERTAINTY_FLAGS
from ctbundle.measure._uncertainty import COEFFICIENTS, TERMS, TOLERANCES, track_noise_mm

SPACING = (0.2, 0.2, 0.2)


def _helix_bundle(rng, sigma_mm=0.0, n=6, tilt=(0.0, 0.0), radius_mm=3.0):
    """n filaments on a helix of radius ``radius_mm`` (3 mm) turning 0.2 rad/mm about an axis tilted by ``tilt``
    (dy/dz, dx/dz), 400 slices of 0.2 mm, every centre moved by normal noise of ``sigma_mm`` in y and x: a tracks
    table."""
    z = np.arange(400)
    s = (z - 200) * SPACING[0]
    rows = []
    for k in range(n):
        a = 0.2 * s + 2 * np.pi * k / n
        y = 50 + (radius_mm * np.cos(a) + tilt[0] * s) / SPACING[1] + rng.normal(0, sigma_mm, len(z)) / SPACING[1]
        x = 50 + (radius_mm * np.sin(a) + tilt[1] * s) / SPACING[2] + rng.normal(0, sigma_mm, len(z)) / SPACING[2]
        rows.append(pd.DataFrame({"filament": k, "z": z, "y": y, "x": x}))
    return pd.concat(rows, ignore_index=True)


def _measure(tracks, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CtbundleWarning)
        return measure_bundle(tracks, SPACING, 2.5, **kw)


def test_every_term_has_a_coefficient_and_every_quantity_a_tolerance():
    for quantity, terms in TERMS.items():
        assert set(COEFFICIENTS[quantity]) == set(terms), quantity
        assert all(c >= 0 and math.isfinite(c) for c in COEFFICIENTS[quantity].values())
        # the axis' point, I, F and the contacts have no stated tolerance (and so no flag of their own)
        assert quantity in TOLERANCES or quantity in ("axis_point_mm", "intensity_per_mm", "frequency_per_mm",
                                                      "contacts_per_section")


def test_track_noise_is_read_from_the_paths():
    rng = np.random.default_rng(1)
    for sigma in (0.02, 0.06):
        assert track_noise_mm(_helix_bundle(rng, sigma), SPACING) == pytest.approx(sigma, rel=0.15)


def test_the_axis_jackknife_matches_the_scatter_of_repeated_measurements():
    """The axis term of the tilt (a delete-a-block jackknife of the axis fit) against the spread of the axis
    direction over repeated noisy copies of one bundle: the same within the jackknife's own noise (8 blocks)."""
    rng = np.random.default_rng(7)
    directions, jackknife = [], []
    for _ in range(12):
        m = _measure(_helix_bundle(rng, 0.08, tilt=(0.02, -0.01)))
        directions.append(np.asarray(m.axis_direction))
        jackknife.append(float(m.error_terms["tilt_deg"]["axis"].iloc[0]))
    d = np.array(directions)
    # per direction across the axis (the tilt's error bar is that), deg
    scatter = math.degrees(float(np.sqrt(((d - d.mean(axis=0)) ** 2).sum(axis=1).mean() / 2)))
    assert 0.5 * scatter < np.median(jackknife) < 2.0 * scatter


def test_every_number_carries_its_error_bar_in_the_summary_and_the_tables():
    m = _measure(_helix_bundle(np.random.default_rng(2), 0.03))
    s = m.summary()
    for value in (s["axis"]["tilt_err_deg"], s["axis"]["point_err_mm"], s["central"]["R_g_err_mm"],
                  s["central"]["R_min_err_mm"], s["central"]["R_max_err_mm"], s["twist_rate_err_rad_per_mm"]):
        assert value is not None and value > 0
    for f in s["filaments"]:
        assert f["r_err_mm"] > 0 and f["phi_err_deg"] > 0
        for key in ("mean_position_err", "rms_deviation_err", "intensity_err_per_mm", "frequency_err_per_mm"):
            assert f["migration"][key] > 0, key
    # the twist rate's error bar holds the truth (0.2 rad/mm) within two of it, and the describe line shows it
    assert abs(m.twist_rate_rad_per_mm - 0.2) <= 2 * m.error("twist_rate_rad_per_mm")
    assert any("+-" in text for label, text in m.describe() if label in ("twist axis", "central", "Eq. (2)"))


def test_uncertain_identities_flag_the_numbers_measured_over_them():
    tracks = _helix_bundle(np.random.default_rng(3), 0.01)
    clean = _measure(tracks)
    doubtful = _measure(tracks, uncertain_identities=((0, 1, 150, 250),))  # the central slices
    fil, ref = doubtful.filaments.set_index("filament"), clean.filaments.set_index("filament")
    assert (fil.phi_err_deg[[0, 1]] > 5 * ref.phi_err_deg[[0, 1]]).all()
    assert np.allclose(fil.phi_err_deg[[2, 3, 4, 5]], ref.phi_err_deg[[2, 3, 4, 5]])
    assert "phi_uncertain" in doubtful.flags and "phi_uncertain" not in clean.flags
    note = next(w for w in doubtful.warnings if w.startswith("phi of filaments"))
    assert "0 (+-" in note and "1 (+-" in note and "2 (+-" not in note
    assert set(doubtful.flags) - set(clean.flags) <= set(UNCERTAINTY_FLAGS)


def test_an_axis_that_cannot_be_refitted_flags_every_number_measured_about_it():
    """Two filaments over 20 slices: too few for the axis' jackknife, so its uncertainty is in no error bar and
    every number measured about the axis is flagged; over 60 slices the jackknife runs and nothing is."""
    tracks = _helix_bundle(np.random.default_rng(4), 0.02, n=2)
    short, longer = _measure(tracks[tracks.z < 20]), _measure(tracks[tracks.z < 60])
    assert not np.isfinite(short.error_terms["tilt_deg"]["axis"].iloc[0])
    assert set(AXIS_DEPENDENT_FLAGS) <= set(short.flags)
    assert any("is not in their error bars" in w for w in short.warnings)
    assert np.isfinite(longer.error_terms["tilt_deg"]["axis"].iloc[0])
    assert not {"radii_uncertain", "phi_uncertain", "migration_uncertain"} & set(longer.flags)


def test_error_bars_round_the_number_they_go_with():
    assert pm(48.5317, 0.43, " deg") == "48.5 +- 0.4 deg"
    assert pm(0.2652, 0.00013, " rad/mm") == "0.26520 +- 0.00013 rad/mm"
    assert pm(52.0, float("nan"), " deg", ".2f") == "52.00 deg"
    assert pm(None, 0.1) == "n/a"


def test_the_choice_of_tangents_is_measured_by_the_other_fit():
    """A fan-out's 'choice' term: its mean inclination by the tangents not chosen. On a straight fan-out both
    agree; on a short one curving beyond a parabola (a cubic in z) they differ, and the chosen local cubics are
    the nearer to the true mean inclination."""
    from ctbundle.measure._fanout import _other_fit_alpha, _region_tangents, _tangent_fit

    axis = np.array([1.0, 0.0, 0.0])
    z = np.arange(40) * 0.2  # 8 mm along z: shorter than 4 d, so one parabola unless it curves beyond one
    for y, dy in ((0.5 * z, 0.5 + 0 * z), (0.5 * z + 0.01 * z**3, 0.5 + 0.03 * z**2)):
        pos = np.column_stack([z, y, np.zeros_like(z)])
        t = _region_tangents(pos, 2.5)
        chosen = float(np.mean(np.degrees(np.arccos(np.abs(t @ axis)))))
        other = _other_fit_alpha(pos, 2.5, axis, _tangent_fit(pos, 2.5))
        truth = float(np.mean(np.degrees(np.arctan(dy))))
        if np.allclose(dy, 0.5):
            assert other == pytest.approx(chosen, abs=1e-6) and chosen == pytest.approx(truth, abs=1e-6)
        else:
            assert abs(other - chosen) > 0.3
            assert abs(chosen - truth) < abs(other - truth)


def test_a_path_that_wanders_over_a_few_slices_carries_a_wider_phi_error_bar():
    """The 'wobble' term: filament 0's centres moved by a wave of 3 mm period (errors correlated over a few
    slices, as where touching sections are split) carry a phi error bar well above the others', whose
    centres scatter by the same white noise only."""
    tracks = _helix_bundle(np.random.default_rng(5), 0.01)
    zero = tracks.filament == 0
    s = (tracks.z[zero] - 200) * SPACING[0]
    tracks.loc[zero, "y"] += 0.06 * np.sin(2 * np.pi * s / 3.0) / SPACING[1]
    fil = _measure(tracks).filaments.set_index("filament")
    assert fil.phi_err_deg[0] > 2 * fil.phi_err_deg.drop(0).max()


def test_the_twist_rate_is_read_from_the_turn_about_the_axis_not_the_radial_motion():
    """A migrating filament, r = 3 + 0.25 sin(2 pi s / 10) mm turning 0.2 rad/mm: its path's turn about the axis
    gives tan = r Omega_B exactly, where tan(phi) also counts dr/ds (Omega_B from it 0.1-0.2% high)."""
    from ctbundle.measure._inclination import azimuthal_tan

    s = np.linspace(-20, 20, 2001)
    r = 3 + 0.25 * np.sin(2 * np.pi * s / 10)
    pos = np.column_stack([s, r * np.cos(0.2 * s), r * np.sin(0.2 * s)])
    t = np.gradient(pos, s, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    inner = slice(5, -5)
    radial = pos * [0.0, 1.0, 1.0]  # the offsets from the axis through the origin along z
    twist = azimuthal_tan(t, radial, np.array([1.0, 0.0, 0.0]))[inner]
    np.testing.assert_allclose(twist, 0.2 * r[inner], rtol=1e-4)
    tan_phi = np.tan(np.arccos(np.abs(t[inner, 0])))
    assert np.mean(tan_phi) / np.mean(twist) > 1.001


def test_contacts_are_uncertain_where_pairs_lie_at_the_contact_limit():
    # six filaments on a helix of 2.5 mm: neighbours 2.28 mm apart in 3D (the slice's 2.5 mm less the
    # inclination), far inside the limit of 1.05 d = 2.625 mm against noise of 0.01 mm, so the count is sure; on
    # one of 2.95 mm they are 2.60 mm apart, within the noise's reach of the limit, and the count is not
    rng = np.random.default_rng(5)
    sure = _measure(_helix_bundle(rng, 0.01, radius_mm=2.5))
    edge = _measure(_helix_bundle(rng, 0.01, radius_mm=2.95))
    assert sure.contacts_mean_per_section == pytest.approx(6.0)
    assert sure.error_terms["contacts_per_section"].margin.iloc[0] == 0.0
    assert edge.error_terms["contacts_per_section"].margin.iloc[0] > 2.0  # pairs per slice at the limit
    assert edge.error("contacts_per_section") > 5 * sure.error("contacts_per_section")
    assert edge.error("contacts_per_section") > 0.3
    summary = edge.summary()["contacts"]
    assert summary["mean_per_section_err"] == pytest.approx(edge.error("contacts_per_section"))
