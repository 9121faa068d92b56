"""The simulated apparatus (ctbundle.simulation): a short sweep of two rods against the model's hyperboloid,
the equilibrium checks, the folder it writes and going on from it."""

import json
import math

import numpy as np
import pandas as pd
import pytest

import ctbundle as cb
from ctbundle.model import ModelParams, contact_angle, hyperboloid_length, torque_hyperboloid
from ctbundle.simulation import SIMULATION_COLUMNS, read_simulation, state_numbers, state_table
from ctbundle.simulation._state import SAMPLE_MM

ANGLES = [0.0, 60.0, 120.0, 172.0, 174.0, 180.0]  # two just before contact (174.1 deg), for theta_c
PARAMS = ModelParams.setup("bench", 2, F_mu_N=0.0)
ELEMENTS = 20  # coarse (8 mm elements) to keep the sweep to seconds; the checks below hold at 40 too


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "n2"
    table = cb.simulate(PARAMS, ANGLES, out, elements=ELEMENTS)
    return out, table


def test_every_state_comes_to_rest_and_is_written(sweep):
    out, table = sweep
    assert list(table.columns) == SIMULATION_COLUMNS
    assert table.theta_deg.tolist() == ANGLES
    assert table.equilibrium.all()
    for t in ANGLES:
        nodes = pd.read_csv(out / "centrelines" / f"theta_{t:g}.csv")
        assert len(nodes) == 2 * (ELEMENTS + 1)
    meta = json.loads((out / "simulation.json").read_text())
    assert meta["apparatus"]["n"] == 2 and meta["numerics"]["elements"] == ELEMENTS
    pd.testing.assert_frame_equal(pd.read_csv(out / "simulation.csv"), table, check_dtype=False, atol=1e-5)


def test_before_contact_the_rods_lie_on_the_hyperboloid(sweep):
    """Clamp distance and waist against the straight-generator hyperboloid at the rods' own stretched length
    (PyElastica's stretch law is not quite the model's linear one: L_0 is read from the state at 0 deg)."""
    out, table = sweep
    L_0 = float(table.L_mm.iloc[0])
    for row in table[(table.theta_deg > 0) & (table.theta_deg < 170)].itertuples():
        theta = math.radians(row.theta_deg)
        assert row.L_mm == pytest.approx(float(hyperboloid_length(L_0, PARAMS.R_0_mm, theta)), rel=0.003)
        assert row.R_g_mm == pytest.approx(PARAMS.R_0_mm * math.cos(theta / 2), abs=0.01 * PARAMS.R_0_mm)
        assert row.contact_pairs == 0 and row.min_gap_mm > 0
        # the turned and the sliding clamp hold the same torque
        assert row.torque_sliding_Nmm == pytest.approx(row.torque_Nmm, rel=0.01)
        # above Eq. (4), by what it drops: the rods leave the clamps straight and bend over sqrt(EI / T) (no
        # less than one element here: the pivots of the straight spans lie that far inside the clamps), and
        # each rod is twisted about itself by theta
        EI = math.pi * PARAMS.mu_MPa * 3 * PARAMS.d_0_mm**4 / 64  # N mm^2, E = 3 mu
        bending = math.sqrt(EI / PARAMS.F_1_N)
        element = PARAMS.L_f_mm / ELEMENTS
        twist = 2 * (PARAMS.mu_MPa * math.pi * PARAMS.d_0_mm**4 / 32) * theta / PARAMS.L_f_mm
        eq4 = float(torque_hyperboloid(theta, PARAMS.load_N, PARAMS.R_0_mm, L_0))  # at the hyperboloid's L
        assert eq4 == pytest.approx(PARAMS.load_N * PARAMS.R_0_mm**2 * math.sin(theta) / row.L_mm, rel=0.003)
        low = eq4 * row.L_mm / (row.L_mm - 2 * bending) + twist
        high = eq4 * row.L_mm / (row.L_mm - 2 * (bending + element)) + twist
        assert eq4 < low <= row.torque_Nmm <= high


def test_the_pair_touches_at_the_contact_angle(sweep):
    out, table = sweep
    theta_c = math.degrees(contact_angle(2, float(table.diameter_mm.iloc[0]), PARAMS.R_0_mm, float(table.L_mm.iloc[0])))
    assert 120 < theta_c < 180
    last = table.iloc[-1]
    assert last.contact_pairs == 1 and last.min_gap_mm < 0.02 * last.diameter_mm
    assert last.R_g_mm == pytest.approx(last.diameter_mm / 2, rel=0.05)  # the pair's centres a diameter apart


def test_a_second_run_goes_on_from_the_checkpoint(sweep, tmp_path):
    out, table = sweep
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    more = cb.simulate(PARAMS, ANGLES + [200.0], copy, elements=ELEMENTS)
    assert more.theta_deg.tolist() == ANGLES + [200.0]
    pd.testing.assert_frame_equal(more.iloc[:-1], table, check_dtype=False)  # nothing redone
    assert more.equilibrium.all() and more.L_mm.iloc[-1] < table.L_mm.iloc[-1]
    with pytest.raises(ValueError, match="other parameters"):
        cb.simulate(PARAMS, ANGLES, copy, elements=ELEMENTS + 2)
    with pytest.warns(UserWarning, match="below the last state"):
        cb.simulate(PARAMS, [90.0], copy, elements=ELEMENTS)


def test_a_state_that_does_not_come_to_rest_is_flagged(tmp_path, monkeypatch):
    monkeypatch.setattr("ctbundle.simulation._sweep.MAX_HOLD_S", 0.01)
    with pytest.warns(UserWarning, match="did not come to rest"):
        table = cb.simulate(PARAMS, [0.0, 90.0], tmp_path / "s", elements=ELEMENTS, turn_rate_deg_per_s=900.0)
    assert not table.equilibrium.iloc[-1]
    sim = read_simulation(tmp_path / "s")
    with pytest.raises(ValueError, match="did not come to rest"):
        sim.centrelines(90.0)
    assert len(sim.centrelines(90.0, allow_unconverged=True)) == 2 * (ELEMENTS + 1)
    with pytest.raises(ValueError, match="no state at that angle"):
        sim.centrelines(45.0)


def test_a_folder_that_is_no_simulation_is_refused(tmp_path):
    (tmp_path / "other.txt").write_text("x")
    with pytest.raises(ValueError, match="holds no simulation"):
        cb.simulate(PARAMS, [0.0], tmp_path, elements=ELEMENTS)
    with pytest.raises(ValueError, match="no simulation.json"):
        read_simulation(tmp_path)


def test_state_numbers_of_drawn_centrelines():
    """The numbers of a state against centrelines whose answer is known: two straight rods crossing at
    a point (touching there only) and three parallel ones in a touching row."""
    z = np.linspace(0.0, 100.0, 51)
    d = 2.0
    # a pair of crossing lines, a diameter apart at z = 50 (closest approach of two skew lines)
    a = np.column_stack([np.full_like(z, 1.0), (z - 50) * 0.2, z])
    b = np.column_stack([np.full_like(z, -1.0), -(z - 50) * 0.2, z])
    nums = state_numbers(state_table(np.stack([a, b]), np.full((2, 50), d)))
    assert nums["contact_pairs"] == 1 and nums["contacts"] == 1
    assert nums["min_gap_mm"] == pytest.approx(0.0, abs=1e-9)
    assert nums["R_g_mm"] == pytest.approx(1.0) and nums["L_mm"] == pytest.approx(100.0)
    # three parallel touching rods in a row: a "bundle" over the whole length (no fan-outs: the region
    # reaches the first and last sampled heights), in contact between the first and last element midpoints
    rows = np.stack([np.column_stack([np.full_like(z, x), np.zeros_like(z), z]) for x in (-2.0, 0.0, 2.0)])
    nums = state_numbers(state_table(rows, np.full((3, 50), d)))
    assert nums["contact_pairs"] == 2 and nums["contact_length_mm"] == pytest.approx(98.0)
    assert nums["L_B_mm"] == pytest.approx(100.0 - 2 * SAMPLE_MM)
    assert nums["R_min_mm"] == 0.0 and nums["R_max_mm"] == 2.0 and nums["R_B_mm"] == pytest.approx(2.0)
    assert not nums["turns_back"]
    # one of them running back along z over an element: a slice crosses it twice
    rows[1, 20, 2], rows[1, 21, 2] = rows[1, 21, 2], rows[1, 20, 2]
    assert state_numbers(state_table(rows, np.full((3, 50), d)))["turns_back"]


def test_the_bundle_of_a_drawn_helix_with_straight_fanouts():
    """The model's geometry drawn: four filaments on a helix of radius 1.84 mm from z = 50 to 110 mm, straight
    fan-outs to clamps of radius 25 mm at z = 0 and 160. L_B is the helix' length (measure_bundle's
    definition: where the fan-outs' lines leave the helix' cylinder), its ends the helix' ends."""
    n, radius, omega, R_0, d = 4, 1.84, 0.2, 25.0, 2.56
    lines = []
    for k in range(n):
        phase = 2 * math.pi * k / n
        zh = np.arange(50.0, 110.01, 1.0)
        helix = np.column_stack([radius * np.cos(phase + omega * (zh - 50)), radius * np.sin(phase + omega * (zh - 50)),
                                 zh])
        c0 = np.array([R_0 * math.cos(phase - 1.0), R_0 * math.sin(phase - 1.0), 0.0])
        c1 = np.array([R_0 * math.cos(phase + 60 * omega + 1.0), R_0 * math.sin(phase + 60 * omega + 1.0), 160.0])
        t = np.linspace(0.0, 1.0, 51)[:, None]
        lines.append(np.vstack([c0 + t[:-1] * (helix[0] - c0), helix, helix[-1] + t[1:] * (c1 - helix[-1])]))
    nodes = np.stack(lines)
    nums = state_numbers(state_table(nodes, np.full((n, nodes.shape[1] - 1), d)))
    assert nums["L_B_mm"] == pytest.approx(60.0, abs=0.05)
    assert nums["bundle_z_mm"] == pytest.approx((50.0, 110.0), abs=0.05)
    # R_B from the nodes joined by straight chords: within the chords' sagitta, radius (1 - cos(omega / 2))
    assert nums["R_B_mm"] == pytest.approx(radius, abs=0.01) and nums["contact_pairs"] == 4


def _brute_distance(p, q, samples=2001):
    s = np.linspace(0.0, 1.0, samples)[:, None]
    a, b = p[0] + s * (p[1] - p[0]), q[0] + s * (q[1] - q[0])
    return float(np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1)).min())


def test_segment_distances_and_contact_forces_against_brute_force():
    """The closest approach of two segments (the state's gaps and the contact kernel's) against a dense
    search over both, for segments drawn at random; and the kernel's force on a pressed pair: the penalty
    k (gamma - delta / 2) along the line between the closest points, equal and opposite. (A closest point
    solved with the wrong dot product made the contact do work and kept bundles moving under damping.)"""
    from ctbundle.simulation._rods import contact_kernel
    from ctbundle.simulation._state import _segment_gaps

    rng = np.random.default_rng(7)
    for _ in range(200):
        p, q = rng.normal(size=(2, 3)), rng.normal(size=(2, 3))
        brute, exact = _brute_distance(p, q), _segment_gaps(p, q)[0, 0]
        assert brute - 1e-4 <= exact <= brute + 1e-12
        # the kernel: two one-element rods (x, y, z rows) whose surfaces overlap by 0.01
        gamma, k, delta = 0.01, 100.0, 1e-3
        radius = np.full((2, 1), 0.5 * (exact + gamma))
        pos = np.stack([p.T, q.T])
        out = np.zeros((2, 3, 2))
        contact_kernel(pos, np.zeros_like(pos), radius, k, 0.0, delta, out)
        force = out[0].sum(axis=1)
        assert np.linalg.norm(force) == pytest.approx(k * (gamma - delta / 2), rel=1e-3)
        assert np.allclose(out[0].sum(axis=1), -out[1].sum(axis=1))


def test_the_spline_gap_says_when_elements_cut_inside_a_tight_helix():
    """A pair wound at 0.24 rad/mm whose straight 4 mm elements touch (the chords' closest approach d) has
    its nodes, and the smooth centrelines through them, d / cos(omega h / 2) apart: a spline gap of
    d (1 / cos(omega h / 2) - 1) = 0.30 mm; with 0.5 mm elements it is about 0."""
    d, omega = 2.56, 0.24

    def pair(h, radius):
        z = np.arange(0.0, 120.0 + h / 2, h)
        return np.stack([np.column_stack([radius * np.cos(omega * z + k * math.pi),
                                          radius * np.sin(omega * z + k * math.pi), z]) for k in (0, 1)])

    coarse = pair(4.0, 0.5 * d / math.cos(omega * 4.0 / 2))
    nums = state_numbers(state_table(coarse, np.full((2, coarse.shape[1] - 1), d)))
    assert nums["contact_pairs"] == 1
    assert nums["spline_gap_mm"] == pytest.approx(d / math.cos(omega * 2.0) - d, rel=0.05)
    fine = pair(0.5, 0.5 * d / math.cos(omega * 0.5 / 2))
    assert state_numbers(state_table(fine, np.full((2, fine.shape[1] - 1), d)))["spline_gap_mm"] < 0.01


def test_a_sweep_warns_when_its_elements_do_not_resolve_the_contacts(tmp_path, monkeypatch):
    from ctbundle.simulation import _sweep

    monkeypatch.setattr(_sweep, "SPLINE_GAP", -1.0)  # every state in contact counts as unresolved
    with pytest.warns(UserWarning, match="do not resolve the contacts"):
        cb.simulate(PARAMS, [0.0, 180.0], tmp_path / "s", elements=ELEMENTS)


def test_the_command_line_runs_a_sweep(tmp_path, capsys):
    from ctbundle.cli import main

    rc = main(["simulate", "--filaments", "2", "--theta", "0:90:90", "--out", str(tmp_path / "s"), "--elements", "16"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "2 states (2 at rest)" in printed
    assert read_simulation(tmp_path / "s").table.equilibrium.all()


# -- the simulated states as CT volumes (ctbundle.phantoms.make_simulated_phantom) ---------------------------

def test_a_rendered_state_is_tracked_against_its_own_truth(sweep):
    from ctbundle.phantoms import make_simulated_phantom
    from ctbundle.track import track_volume
    from ctbundle.validation import score_tracks

    out, table = sweep
    volume, truth = make_simulated_phantom(out, 120.0, voxel_size_mm=0.25, z_range_mm=(-30.0, 30.0), rng=3)
    again, _ = make_simulated_phantom(out, 120.0, voxel_size_mm=0.25, z_range_mm=(-30.0, 30.0), rng=3)
    assert np.array_equal(volume, again)  # the same seed, the same bytes
    row = table[table.theta_deg == 120.0].iloc[0]
    assert not truth.bundled and truth.R_g_mm == pytest.approx(row.R_g_mm, rel=1e-3)
    assert truth.centres.groupby("z").size().eq(2).all() and len(truth.centres) == 2 * volume.shape[0]
    assert set(truth.centres.region) == {"hyperboloid"}
    # the centres' radii and inclinations are the state's: the waist at s = 0, and there the inclination of the
    # straight span, atan(2 R_0 sin(theta / 2) / (L - 2 l)), its pivots l (the bending length, at most one element
    # more) inside the clamps
    mid = truth.centres[truth.centres.s_mm.abs() < 0.2]
    assert mid.r_mm.to_numpy() == pytest.approx(row.R_g_mm, abs=0.02)
    chord = 2 * PARAMS.R_0_mm * math.sin(math.radians(60.0))
    bending = cb.simulation.bending_length_mm(PARAMS)
    low, high = (math.degrees(math.atan(chord / (row.L_mm - 2 * pivot)))
                 for pivot in (bending, bending + PARAMS.L_f_mm / ELEMENTS))
    assert np.all((mid.inclination_deg > low) & (mid.inclination_deg < high))
    result = track_volume(volume, truth.voxel_size_mm, n_filaments=2, diameter_mm=truth.diameter_mm)
    score = score_tracks(result.tracks, truth.centres_outside_clamps(), truth.diameter_mm / 0.25)
    assert score["recall"] > 0.98 and score["rms_px"] < 0.5 and score["switches"] == 0


def test_a_state_just_in_contact_is_a_touching_pair_in_its_truth(sweep, tmp_path):
    """6 deg past contact the pair touches over one element (contact_length_mm) but no bundle of 2 d has
    formed: L_B 0, as measure_bundle would say of a scan of it; the truth's pair a diameter apart."""
    from ctbundle.phantoms import make_simulated_phantom

    out, table = sweep
    last = table.iloc[-1]
    assert last.contact_length_mm > 0 and last.L_B_mm == 0.0
    volume, truth = make_simulated_phantom(out, 180.0, voxel_size_mm=0.4, cnr=None, rng=0)
    assert not truth.bundled and truth.bundle_length_mm == 0.0
    assert truth.R_g_mm == pytest.approx(truth.diameter_mm / 2, rel=0.05)
    assert truth.torque_Nmm == pytest.approx(float(table.torque_Nmm.iloc[-1]))
    json_path, csv_path = truth.save(tmp_path / "p.tif")
    saved = json.loads(json_path.read_text())
    assert saved["theta_deg"] == 180.0 and saved["n_filaments"] == 2
    assert len(pd.read_csv(csv_path)) == len(truth.centres)


def test_the_command_line_renders_a_state_and_refuses_what_it_cannot(sweep, tmp_path, capsys):
    from ctbundle.cli import main

    out, _ = sweep
    target = tmp_path / "state.tif"
    rc = main(["phantom", "--from-simulation", str(out), "--theta", "60", "-o", str(target), "--voxel-size", "0.5",
               "--fov", "-10", "10"])
    assert rc == 0 and target.is_file() and (tmp_path / "state.truth.json").is_file()
    assert "theta = 60 deg" in capsys.readouterr().out
    for extra, words in ((["--theta", "61"], "--theta 61: "), (["--theta", "60", "--filaments", "4"], "--filaments"),
                         (["--theta", "60", "--out-dtype", "uint8"], "--out-dtype uint8"),
                         (["--theta", "60", "--voxel-size", "0.5,0.4,0.4"], "cubic voxels")):
        rc = main(["phantom", "--from-simulation", str(out), "-o", str(tmp_path / "x.tif"), *extra])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and words in err[0], (extra, err)
    assert not (tmp_path / "x.tif").exists()


def test_validate_simulated_refuses_a_folder_without_the_states(sweep, capsys):
    from ctbundle.cli import main

    out, _ = sweep
    rc = main(["validate", "--simulated", str(out), "--states", "720"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "no state at rest (crossing every slice once) at 720 deg" in err[0]
    rc = main(["validate", "--simulated", str(out), "--states", "a,b"])
    assert rc == 2 and "--states 'a,b'" in capsys.readouterr().err


def test_model_beside_a_simulation(sweep, tmp_path, capsys):
    from ctbundle.cli import main
    from ctbundle.simulation import beside_model

    out, table = sweep
    side = beside_model(read_simulation(out))
    assert side.attrs["theta_c_sim_deg"] == pytest.approx(side.attrs["theta_c_exact_deg"], rel=0.003)
    before = side[(side.theta_deg > 0) & (side.theta_deg < 170)]
    assert before.L_err_rel.abs().max() < 0.003
    assert np.isnan(side.L_eq5_mm.iloc[-1])  # no hyperboloid after contact
    rc = main(["model", "--simulation", str(out), "--out", str(tmp_path / "side.csv"), "--plot",
               str(tmp_path / "side.png")])
    printed = capsys.readouterr().out
    assert rc == 0 and "simulated" in printed and (tmp_path / "side.png").stat().st_size > 10_000
    assert len(pd.read_csv(tmp_path / "side.csv")) == len(table)
    assert main(["model", "--simulation", str(out), "--load", "1"]) == 2
    assert "--load: with --simulation" in capsys.readouterr().err


def test_the_shipped_simulated_sample_is_tracked_and_measured_against_its_truth():
    """sample_volumes/sim_n04_theta360.tif (rendered from sample_volumes/simulated_n04): the tracks against the
    truth's centres, and the bundle's numbers against those measured on the truth's exact centres."""
    from pathlib import Path
    from types import SimpleNamespace

    from ctbundle.measure import measure_bundle
    from ctbundle.track import track_volume
    from ctbundle.validation import score_simulated, score_tracks

    root = Path(__file__).resolve().parents[2] / "sample_volumes"
    volume = cb.read_volume(root / "sim_n04_theta360.tif")
    truth_json = json.loads((root / "sim_n04_theta360.truth.json").read_text())
    centres = pd.read_csv(root / "sim_n04_theta360.truth.csv")
    states = read_simulation(root / "simulated_n04").table
    assert bool(states.equilibrium[states.theta_deg == 360].iloc[0])
    d = truth_json["diameter_mm"]
    result = track_volume(volume.data, volume.voxel_size_mm, n_filaments=4, diameter_mm=d)
    score = score_tracks(result.tracks, centres, d / volume.voxel_size_mm[1])
    assert score["recall"] > 0.99 and score["rms_px"] < 0.3 and score["switches"] == 0
    m = measure_bundle(result.tracks, volume.voxel_size_mm, d, cross_sections=result.cross_sections, theta_deg=360.0)

    keys = ("tilt_deg", "bundled", "bundle_length_mm", "twist_rate_rad_per_mm", "voxel_size_mm", "diameter_mm",
            "theta_deg")
    truth = SimpleNamespace(centres=centres, **{k: truth_json[k] for k in keys})
    errors = score_simulated(m, truth)  # against measure_bundle on the exact centres
    assert errors["R_err_rel"] < 0.02 and errors["phi_err_deg"] < 1.0 and errors["omega_err_rel"] < 0.02
    assert errors["tilt_err_deg"] < 0.3
    # the sample shows 8 mm of each fan-out: the exits are extrapolated from short lines (19.75 +- 0.50 mm
    # against 21.11 on the exact centres, 2026-12-22); beyond the 5% target the measurement must say so
    assert errors["L_B_err_rel"] < 0.05 or "bundle_length_uncertain" in m.flags
    # the reference's radii from its fitted axis sit within 3% of the truth's from the apparatus' axis
    assert errors["R_err_rel_frame"] < 0.03
