"""The paper's model (ctbundle.model): numbers the paper states, limits, symmetries and consistency."""

import json
import math

import numpy as np
import pandas as pd
import pytest

from ctbundle.model import _elastic as m  # the equations, private helpers among them
from ctbundle.cli import main

from common import SAMPLES



def test_prestretch_and_thinning_against_the_paper():
    p = m.ModelParams(16)
    # the printed formula with the printed values gives 5.23 mm; the paper quotes "about 5.5 mm"
    assert p.delta_L_mm == pytest.approx(2 * 0.735 * 162 / (math.pi * 1.43 * 1.5 * 2.60**2))
    assert p.delta_L_mm == pytest.approx(5.5, rel=0.06)
    # the neo-Hookean law of the energy model gives 5.40 mm, and mu = 1.43 +- 0.1 MPa spans 5.5
    nh = m.prestretch_neo_hookean(0.735, 162.0, 2.60, 1.43)
    assert nh == pytest.approx(5.40, abs=0.01)
    assert m.prestretch_neo_hookean(0.735, 162.0, 2.60, 1.33) > 5.5 > m.prestretch_neo_hookean(0.735, 162.0, 2.60, 1.53)
    lam = 1 + nh / 162.0
    assert 0.735 / (1.43 * math.pi * 2.6**2 / 4) == pytest.approx(lam - lam**-2, rel=1e-10)
    # the footnote: the tension grows by sec(alpha_f), sin(alpha_f) = 2 R_0 / L_0, "5.76 mm instead of 5.5"
    assert 5.5 / math.cos(math.asin(2 * 25.0 / 168.0)) == pytest.approx(5.76, abs=0.005)
    assert p.L_0_mm == pytest.approx(168, abs=1.0)        # "L_0 = L_f + Delta L ~ 168 mm"
    assert p.d_mm == pytest.approx(2.5, abs=0.06)         # "d ~ 2.5 mm"
    assert p.d_mm == pytest.approx(2.60 / math.sqrt(1 + p.delta_L_mm / 162), abs=0.01)


def test_contact_angle_near_180_on_the_bench_and_140_in_the_xray_setup():
    for n in (2, 4):  # "theta_c is close to 180 deg" for the 25 mm clamps
        assert 170 < math.degrees(m.ModelParams(n).theta_c(exact=False)) < 180
    xray = m.ModelParams.xray(16)
    assert math.degrees(xray.theta_c(exact=False)) == pytest.approx(140, abs=2)   # "theta_c ~ 140 deg"
    assert math.degrees(xray.theta_c()) == pytest.approx(math.degrees(xray.theta_c(exact=False)), abs=1)
    # fewer filaments touch later
    angles = [m.ModelParams(n).theta_c(exact=False) for n in (2, 4, 8, 16)]
    assert angles == sorted(angles, reverse=True)


def test_two_filaments_touch_when_their_centres_are_d_apart():
    # the corrected n = 2 case of Eq. (1): R_c = d/2, and the exact contact of the two straight lines agrees
    d, R_0, L_0 = 2.5, 25.0, 168.0
    tc = m.contact_angle_eq1(2, d, R_0, L_0)
    assert 2 * R_0 * math.cos(tc / 2) == pytest.approx(d)
    assert m.contact_angle(2, d, R_0, L_0) == pytest.approx(tc, abs=1e-7)
    assert m._generator_distance(tc, 2, R_0, L_0) == pytest.approx(d, abs=1e-9)
    with pytest.raises(ValueError, match="do not fit"):
        m.contact_angle_eq1(40, 2.5, 10.0, 100.0)


def test_hyperboloid_length_inclination_and_waist():
    theta = np.radians([0.0, 60.0, 120.0, 180.0])
    L = m.hyperboloid_length(168.0, 25.0, theta)
    assert L[0] == pytest.approx(168.0)
    np.testing.assert_allclose(L**2 + (2 * 25 * np.sin(theta / 2)) ** 2, 168.0**2)  # straight filaments of length L_0
    np.testing.assert_allclose(np.tan(m.fanout_inclination(168.0, 25.0, theta)), 2 * 25 * np.sin(theta / 2) / L)
    np.testing.assert_allclose(m.closest_approach(25.0, theta), [25.0, 25 * math.sqrt(3) / 2, 12.5, 0.0], atol=1e-12)
    with pytest.raises(ValueError, match="cannot span"):
        m.hyperboloid_length(40.0, 25.0, math.pi)


def test_torque_before_contact_zero_at_0_and_180_and_peaks_near_90():
    assert m.torque_hyperboloid(0.0, 12.76, 25.0, 168.0) == pytest.approx(0.0, abs=1e-12)
    assert m.torque_hyperboloid(math.pi, 12.76, 25.0, 168.0) == pytest.approx(0.0, abs=1e-12)
    theta_peak, M_peak = m.torque_peak(1.0, 1.0, 100.0)    # L_0 >> R_0
    assert math.degrees(theta_peak) == pytest.approx(90.0, abs=0.05)
    assert M_peak == pytest.approx(1.0 / 100.0, rel=1e-3)
    theta_peak, _ = m.torque_peak(12.76, 25.0, 168.0)      # the bench: the peak moves a little past 90 deg
    assert 90.0 < math.degrees(theta_peak) < 93.0
    # Eq. (4) is linear in the load
    single = m.torque_hyperboloid(1.0, 12.76, 25.0, 168.0)
    assert m.torque_hyperboloid(1.0, 2 * 12.76, 25.0, 168.0) == pytest.approx(2 * single)


def test_bundle_torque_and_its_tight_approximation():
    r = np.array([1.0, 1.5, 2.0, 2.5])
    F_1, R_0, L, L_B = 0.735, 20.0, 90.0, 40.0
    full = m.torque_bundle(r, F_1, R_0, L, L_B)
    assert full == pytest.approx(2 * F_1 / (L - L_B) * np.sum(r * np.sqrt(R_0**2 - r**2)))
    tight = m.torque_bundle_tight(r, F_1, R_0, L, L_B)
    assert tight == pytest.approx(2 * R_0 * F_1 * r.sum() / (L - L_B))
    # the approximation drops sqrt(1 - r^2/R_0^2): over by at most r_max^2 / (2 R_0^2)
    assert 0 < tight / full - 1 < (r.max() / R_0) ** 2
    with pytest.raises(ValueError, match="shorter than the clamp distance"):
        m.torque_bundle(r, F_1, R_0, 40.0, 40.0)


def test_phi_bound_for_a_pair():
    d = 2.5
    # the paper's 57.5 deg is tan(phi) = pi/2: the pitch holding the two filaments stacked along the axis
    assert math.degrees(m.phi_bound_paper(2, d / 2, d)) == pytest.approx(57.5, abs=0.05)
    # the exact bound of two touching helices at r = d/2 is 45 deg: beyond it they overlap off the cross-section
    assert math.degrees(m.phi_bound_pair(d / 2, d)) == pytest.approx(45.0)
    r = d / 2
    assert m.helix_gap(r, math.pi, 0.99 / r) == pytest.approx(d, abs=1e-9)
    assert m.helix_gap(r, math.pi, 1.10 / r) < d - 1e-4
    # farther apart they can twist more, and the bound is where the gap closes
    wide = m.phi_bound_pair(0.6 * d, d)
    assert wide > math.pi / 4
    assert m.helix_gap(0.6 * d, math.pi, math.tan(wide) / (0.6 * d)) == pytest.approx(d, abs=1e-6)


def test_eq2_and_eq9_agree_with_the_phantoms_truth():
    truth = json.loads((SAMPLES / "n04_theta720.truth.json").read_text())
    params = truth["params"]
    fil = pd.DataFrame(truth["filaments"])
    phi = m.bundle_inclination(math.radians(params["theta_deg"]), math.radians(truth["theta_c_deg"]),
                               truth["bundle_length_mm"], fil.r_mm)
    np.testing.assert_allclose(np.degrees(phi), fil.phi_deg, atol=1e-6)   # no migration: the helix exactly
    # the ordered ring enters tangentially: Eq. (9) holds, and equals phi (the model's equilibrium)
    alpha = m.fanout_inclination_bundle(fil.r_low_mm, params["clamp_radius_mm"], truth["length_mm"],
                                        truth["bundle_length_mm"])
    np.testing.assert_allclose(np.degrees(alpha), fil.alpha_low_deg, atol=0.05)
    np.testing.assert_allclose(fil.alpha_low_deg, fil.phi_deg, atol=0.05)
    # and the phantom's theta_c is the model's exact contact angle
    assert math.degrees(m.contact_angle(4, params["diameter_mm"], params["clamp_radius_mm"],
                                        params["filament_length_mm"])) == pytest.approx(truth["theta_c_deg"], abs=1e-6)


def test_energies_vanish_without_load_and_twist():
    p = m.ModelParams(8, F_1_N=0.0, F_mu_N=0.0)
    L = m.equilibrium_length(p, 0.0)
    assert L == pytest.approx(p.L_f_mm, rel=1e-9)
    e = m.energies(p, 0.0, L)
    for col in ("E_s_mJ", "E_t_mJ", "E_b_mJ", "E_c_mJ", "E_el_mJ"):
        assert e[col].iloc[0] == pytest.approx(0.0, abs=1e-9)


def test_equilibrium_at_zero_twist_is_the_neo_hookean_prestretch():
    p = m.ModelParams(16)
    per_filament = p.load_N / p.n
    expected = p.L_f_mm + m.prestretch_neo_hookean(per_filament, p.L_f_mm, p.d_0_mm, p.mu_MPa)
    assert m.equilibrium_length(p, 0.0) == pytest.approx(expected, rel=1e-7)


@pytest.mark.parametrize("n", [2, 4, 8, 16])
def test_length_and_energy_continuous_at_contact(n):
    p = m.ModelParams(n)
    tc = p.theta_c_energy()
    assert p.R_0_mm * math.cos(tc / 2) == pytest.approx(p.bundle_radius())
    below, above = m.equilibrium_length(p, np.array([tc - 1e-7, tc + 1e-7]))
    assert above == pytest.approx(below, abs=1e-5)
    e = m.energies(p, np.array([tc - 1e-7, tc + 1e-7]), np.array([below, above]))
    assert e.E_el_mJ.iloc[1] == pytest.approx(e.E_el_mJ.iloc[0], abs=1e-5)
    # after contact the filaments contract faster: L falls, energies grow with theta
    thetas = np.radians([360.0, 720.0, 1080.0])
    L = m.equilibrium_length(p, thetas)
    assert np.all(np.diff(L) < 0)
    assert np.all(np.diff(m.energies(p, thetas, L).E_el_mJ) > 0)


@pytest.mark.parametrize("theta_deg", [20.0, 60.0, 90.0, 130.0])
def test_energy_torque_matches_eq4_before_contact(theta_deg):
    p = m.ModelParams(16)
    theta = math.radians(theta_deg)
    L = m.equilibrium_length(p, theta)
    lam = float(m.energies(p, theta, L)["lambda"].iloc[0])
    M = m.energy_torque(p, theta, L)
    # dE/dtheta at fixed L = F R_0^2 sin(theta) / L (stretching, at force balance) + the twisting term
    twist = p.n / 2 * p.mu_MPa * p.volume_mm3 * p.a_0_mm**2 * theta / (p.L_f_mm**2 * lam)
    assert M == pytest.approx(p.load_N * p.R_0_mm**2 * math.sin(theta) / L + twist, rel=1e-5)
    # and so Eq. (4) (with the hyperboloid's L), within the small twisting torque and the stretch
    assert M == pytest.approx(float(m.torque_hyperboloid(theta, p.load_N, p.R_0_mm, p.L_0_mm)), rel=0.04)


def test_model_table_columns_and_contraction():
    p = m.ModelParams(4)
    table = m.model_table(p, np.radians(np.arange(0, 1081, 30)))
    assert table.epsilon_L.iloc[0] == pytest.approx(0.0, abs=1e-12)
    assert np.all(np.diff(table.L_mm) < 0)
    # Eq. (32): epsilon_L = 1 - (L_f / L_0) sqrt(lambda^2 - (W / L_f)^2)
    L0 = table.L_mm.iloc[0]
    eq31 = 1 - p.L_f_mm / L0 * np.sqrt(table["lambda"] ** 2 - (table.W_mm / p.L_f_mm) ** 2)
    np.testing.assert_allclose(table.epsilon_L, eq31, atol=1e-9)
    assert set(table.regime) == {"hyperboloid", "bundle"}
    assert table.M_eq4_Nmm[table.regime == "bundle"].isna().all()
    assert (table.E_b_mJ[table.regime == "hyperboloid"] == 0).all()


def test_params_reject_bad_values():
    with pytest.raises(ValueError, match="n must be"):
        m.ModelParams(1)
    with pytest.raises(ValueError, match="mu_MPa"):
        m.ModelParams(4, mu_MPa=-1.0)
    with pytest.raises(ValueError, match="n_c must be"):
        m.ModelParams(4, n_c=-1)
    with pytest.raises(ValueError, match="R_B_mm must lie"):
        m.ModelParams(4, R_B_mm=30.0)
    with pytest.raises(ValueError, match="give R_B_mm"):
        m.ModelParams(5).bundle_radius()
    with pytest.raises(ValueError, match="setup must be"):
        m.ModelParams.setup("lab", 4)


def test_model_command(tmp_path, capsys):
    out, plot = tmp_path / "model.csv", tmp_path / "model.png"
    assert main(["model", "--filaments", "16", "--theta", "0:1800:30", "--out", str(out), "--plot", str(plot)]) == 0
    text = capsys.readouterr().out
    assert "theta_c = 148.3 deg (Eq. 1)" in text and "torque peak" in text and "at contact" in text
    table = pd.read_csv(out)
    assert len(table) == 61 and {"theta_deg", "L_over_L0", "M_Nmm", "E_el_mJ"} <= set(table.columns)
    assert plot.stat().st_size > 10_000
    assert main(["model", "--filaments", "5", "--bundle-radius", "2", "--contacts", "6", "--setup", "xray",
                 "--theta", "90,360"]) == 0


@pytest.mark.parametrize("argv, message", [
    (["model", "--filaments", "16", "--theta", "0:1800"], "--theta"),
    (["model", "--filaments", "5"], "--bundle-radius"),
    (["model", "--filaments", "4", "--shear-modulus", "0"], "--shear-modulus 0.0"),
])
def test_model_command_bad_input(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
