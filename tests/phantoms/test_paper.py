"""Phantom volumes: rendered sections against their truth, degradations, determinism."""

import numpy as np
import pandas as pd
import pytest
from skimage import measure

from ctbundle import PhantomParams, PhantomTruth, make_phantom

# small and fast: d = 2.5 mm at 0.25 mm voxels is 10 voxels across
CLEAN = dict(voxel_size_mm=0.25, psf_sigma_mm=None, cnr=None, dtype="float32")


def _components(image, level=0.5):
    labels = measure.label(image > level)
    return measure.regionprops(labels, intensity_image=image)


def _match(props, truth_rows):
    """Nearest rendered component for every true centre: (truth row, region)."""
    pairs = []
    for row in truth_rows.itertuples():
        best = min(props, key=lambda p: np.hypot(p.centroid_weighted[0] - row.y, p.centroid_weighted[1] - row.x))
        pairs.append((row, best))
    return pairs


@pytest.mark.parametrize("tilt", [0.0, 4.0])
def test_isolated_sections_are_exact_oblique_ellipses(tilt):
    # before contact every section is isolated: centroid, area and axes can be compared one by one
    vol, truth = make_phantom(n_filaments=6, theta_deg=100, fov_mm=(-4, 4), tilt_deg=tilt, tilt_azimuth_deg=30,
                              rng=0, **CLEAN)
    d_vox = 2.5 / 0.25
    for k in (0, vol.shape[0] // 2, vol.shape[0] - 1):
        rows = truth.centres[truth.centres.z == k]
        assert len(rows) == 6
        for row, prop in _match(_components(vol[k], level=0.0), rows):
            cy, cx = prop.centroid_weighted
            assert np.hypot(cy - row.y, cx - row.x) < 0.05, "centroid within 0.05 voxel"
            area = prop.image_intensity.sum()  # partial-volume area in voxels
            expected = np.pi * (d_vox / 2) ** 2 / np.cos(np.radians(row.tilt_deg))
            assert area == pytest.approx(expected, rel=0.01)
    # the sections grow as 1/cos(tilt) and their axes are d and d / cos(tilt)
    mid = truth.centres[truth.centres.z == vol.shape[0] // 2]
    binary_props = _components(vol[vol.shape[0] // 2])
    for row, prop in _match(binary_props, mid):
        assert prop.axis_minor_length == pytest.approx(d_vox, rel=0.04)
        assert prop.axis_major_length == pytest.approx(d_vox / np.cos(np.radians(row.tilt_deg)), rel=0.04)


def test_section_area_grows_as_one_over_cos_tilt():
    areas, expected = [], []
    for theta in (40, 80, 120, 150):
        vol, truth = make_phantom(n_filaments=4, theta_deg=theta, fov_mm=(-0.5, 0.5), rng=0, **CLEAN)
        k = vol.shape[0] // 2
        rows = truth.centres[truth.centres.z == k]
        areas.append(vol[k].sum() / len(rows))
        expected.append(np.pi * 5.0**2 / np.cos(np.radians(rows.tilt_deg.mean())))
    np.testing.assert_allclose(areas, expected, rtol=0.01)
    assert np.all(np.diff(areas) > 0)


def test_bundled_truth_follows_eq2_and_fanout_formula():
    vol, truth = make_phantom(n_filaments=8, theta_deg=720, voxel_size_mm=0.4, cnr=None, rng=2)
    assert truth.bundled
    omega = truth.twist_rate_rad_per_mm
    assert omega == pytest.approx(np.radians(720 - truth.theta_c_deg) / truth.bundle_length_mm)
    c = truth.centres
    f = truth.filaments
    bend = 3 * 0.5 * 2.5  # the path bends smoothly within three bending lengths of a junction
    ends = c.merge(f[["filament", "exit_low_mm", "exit_high_mm"]], on="filament")
    away = ((ends.s_mm - ends.exit_low_mm).abs() > bend) & ((ends.s_mm - ends.exit_high_mm).abs() > bend)
    bundle = c[(c.region == "bundle") & away.to_numpy()]
    off = np.abs(np.tan(np.radians(bundle.inclination_deg)) / (omega * bundle.r_mm) - 1)
    assert np.mean(off < 1e-3) > 0.99  # all but the slices that cut the rounded junction
    np.testing.assert_allclose(np.tan(np.radians(f.phi_deg)), omega * f.r_mm, rtol=1e-9)
    L, LB, R0 = truth.length_mm, truth.bundle_length_mm, 20.0
    # fan-outs are close to the paper's tangent-entry estimate, Eq. (9), with each filament's own exit
    paper = np.degrees(np.arctan(2 * np.sqrt(R0**2 - f.r_low_mm**2) / (L - 2 * np.abs(f.exit_low_mm))))
    np.testing.assert_allclose(f.alpha_low_deg, paper, atol=6.0)
    assert np.all(np.abs(f.exit_low_mm) >= LB / 2)
    # fan-outs that would overlap are bent around each other: alpha is their mean inclination
    for region, col in (("fanout_low", "alpha_low_deg"), ("fanout_high", "alpha_high_deg")):
        fan = c[(c.region == region) & away.to_numpy()].merge(f[["filament", col]], on="filament")
        mean = fan.groupby("filament").agg(seen=("inclination_deg", "mean"), truth=(col, "first"))
        np.testing.assert_allclose(mean.seen, mean.truth, atol=0.3)  # slices vs samples along s
        assert np.abs(fan.inclination_deg - fan[col]).max() < 5.0  # gently bent, not kinked
    # no two surfaces overlap by more than a tenth of d (at the junctions; measured -0.004 mm here)
    assert truth.fanout_gap_mm > -0.1 * 2.5
    assert truth.R_g_mm == pytest.approx(np.sqrt(np.mean(f.r_mm**2)))
    assert truth.R_min_mm <= truth.R_g_mm <= truth.R_max_mm
    # the bundle ends lie L_B apart along z (no tilt)
    z0, z1 = truth.bundle_z_vox
    assert (z1 - z0) * 0.4 == pytest.approx(LB, rel=1e-6)


def test_hyperboloid_closest_approach():
    vol, truth = make_phantom(n_filaments=16, theta_deg=120, voxel_size_mm=0.4, cnr=None, rng=0)
    assert not truth.bundled and truth.bundle_z_vox is None
    assert truth.centres.r_mm.min() == pytest.approx(20 * np.cos(np.radians(60)), abs=1e-3)
    expected_alpha = np.degrees(np.arctan(2 * 20 * np.sin(np.radians(60)) / truth.length_mm))
    np.testing.assert_allclose(truth.centres.inclination_deg, expected_alpha, atol=1e-6)


def test_tilted_axis_and_offset():
    vol, truth = make_phantom(n_filaments=4, theta_deg=360, voxel_size_mm=0.4, cnr=None, tilt_deg=5,
                              tilt_azimuth_deg=90, offset_mm=(1.0, -2.0), fov_mm=(-10, 10), rng=0)
    direction = np.array(truth.axis_direction)
    assert np.degrees(np.arccos(direction[0])) == pytest.approx(5)
    assert direction[1] == pytest.approx(np.sin(np.radians(5)))  # tilted towards +y
    nz, ny, nx = vol.shape
    _, py, px = truth.axis_point_vox
    assert (py - (ny - 1) / 2) * 0.4 == pytest.approx(1.0) and (px - (nx - 1) / 2) * 0.4 == pytest.approx(-2.0)
    # the centroid of the four filaments in each slice follows the tilted axis
    mean = truth.centres.groupby("z")[["y", "x"]].mean()
    slope_y = np.polyfit(mean.index * 0.4, mean.y * 0.4, 1)[0]
    assert slope_y == pytest.approx(np.tan(np.radians(5)), abs=0.005)


def test_noise_level_matches_cnr():
    vol, truth = make_phantom(n_filaments=4, theta_deg=60, voxel_size_mm=0.3, fov_mm=(-3, 3), cnr=4.0,
                              psf_sigma_mm=None, dtype="float32", rng=5)
    k = vol.shape[0] // 2
    clean, _ = make_phantom(truth.params, cnr=None, rng=5)
    background = clean[k] == 0
    noise = vol[k][background]
    assert noise.std() == pytest.approx(0.25, rel=0.05)
    assert vol[k][clean[k] == 1].mean() - noise.mean() == pytest.approx(1.0, abs=0.05)


def test_integer_output_levels_and_no_clipping():
    vol, truth = make_phantom(n_filaments=4, theta_deg=60, voxel_size_mm=0.3, fov_mm=(-3, 3), cnr=4.0, rng=1)
    assert vol.dtype == np.uint8 and not truth.warnings
    assert np.median(vol) == pytest.approx(0.35 * 255, abs=3)


def test_ring_artefacts_are_concentric():
    params = PhantomParams(n_filaments=4, theta_deg=60, voxel_size_mm=0.3, fov_mm=(-3, 3), cnr=None,
                           psf_sigma_mm=None, dtype="float32", ring_amplitude=0.2)
    vol, _ = make_phantom(params, rng=3)
    clean, _ = make_phantom(params, ring_amplitude=0.0, rng=3)
    rings = vol[0] - clean[0]
    assert rings.std() == pytest.approx(0.2, rel=0.1)
    np.testing.assert_allclose(vol[-1] - clean[-1], rings, atol=1e-6)  # fixed detector defects: every slice
    ny, nx = rings.shape
    yy, xx = np.indices(rings.shape)
    rho = np.hypot(yy - (ny - 1) / 2, xx - (nx - 1) / 2)
    same_radius = np.abs(rho - 10) < 0.2
    assert np.ptp(rings[same_radius]) < 0.2 * np.ptp(rings)


def test_filtered_back_projection_acquisition():
    params = PhantomParams(n_filaments=4, theta_deg=60, voxel_size_mm=0.35, fov_mm=(-1, 1), cnr=6.0,
                           dtype="float32", fbp=True, ring_amplitude=0.05)
    vol, truth = make_phantom(params, rng=0)
    clean, _ = make_phantom(params, fbp=False, cnr=None, ring_amplitude=0.0, shape_yx=vol.shape[1:], rng=0)
    k = vol.shape[0] // 2
    background = clean[k] < 0.01
    disc = np.hypot(*np.indices(clean[k].shape) - (np.array(clean[k].shape)[:, None, None] - 1) / 2) < clean.shape[1] / 2 - 3
    noise = vol[k][background & disc]
    assert noise.std() == pytest.approx(1 / 6.0, rel=0.25)
    inside = clean[k] > 0.99
    assert vol[k][inside].mean() - noise.mean() == pytest.approx(1.0, abs=0.1)


@pytest.mark.parametrize("tilt", [0.0, 4.0])
def test_clamps_are_bright_discs_beyond_the_clamp_planes(tilt):
    vol, truth = make_phantom(n_filaments=4, theta_deg=90, voxel_size_mm=0.5, cnr=None, psf_sigma_mm=None,
                              dtype="float32", clamp_thickness_mm=3.0, tilt_deg=tilt, rng=0)
    nz, ny, nx = vol.shape
    half_slices = truth.length_mm / 2 / 0.5
    mid = truth.axis_point_vox[0]
    slab = vol[: int(3.0 / 0.5)]
    assert slab.max() == pytest.approx(1.5)
    assert (slab > 1).any(axis=0).mean() > 0.5  # a large (tilted) disc fills the end of the volume
    assert vol[int(mid)].max() <= 1.0
    reach = (20 + 2.5) * np.sin(np.radians(tilt)) / 0.5  # a tilted disc spreads over these many slices
    inside_clamps = [k for k in range(nz) if abs(k - mid) < half_slices * np.cos(np.radians(tilt)) - reach - 1]
    assert len(inside_clamps) > 0.8 * nz
    assert all(vol[k].max() <= 1.0 for k in inside_clamps)


def test_same_seed_same_bytes_and_different_seed_differs():
    kw = dict(n_filaments=8, theta_deg=540, voxel_size_mm=0.5, fov_mm=(-5, 5), migration_amplitude_mm=0.4)
    a, ta = make_phantom(rng=7, **kw)
    b, tb = make_phantom(rng=7, **kw)
    c, tc = make_phantom(rng=8, **kw)
    assert a.tobytes() == b.tobytes()
    pd.testing.assert_frame_equal(ta.centres, tb.centres)
    assert a.tobytes() != c.tobytes()
    assert not np.allclose(ta.filaments.r_mm, tc.filaments.r_mm)


def test_truth_save_and_load(tmp_path):
    vol, truth = make_phantom(n_filaments=4, theta_deg=360, voxel_size_mm=0.5, fov_mm=(-4, 4), rng=0)
    json_path, csv_path = truth.save(tmp_path / "p.tif")
    assert json_path.name == "p.truth.json" and csv_path.name == "p.truth.csv"
    back = PhantomTruth.load(tmp_path / "p.tif")
    assert back.params == truth.params
    assert back.bundle_length_mm == pytest.approx(truth.bundle_length_mm)
    np.testing.assert_allclose(back.centres[["z", "y", "x"]], truth.centres[["z", "y", "x"]], atol=1e-4)
    assert list(back.centres.columns) == list(truth.centres.columns)
    pd.testing.assert_frame_equal(back.filaments, truth.filaments, check_dtype=False)


def test_truth_table_schema_matches_tracking():
    _, truth = make_phantom(n_filaments=4, theta_deg=360, voxel_size_mm=0.5, fov_mm=(-2, 2), rng=0)
    assert list(truth.centres.columns[:4]) == ["filament", "z", "y", "x"]
    assert set(truth.centres.filament) == {0, 1, 2, 3}


def test_bad_parameters_name_the_argument():
    with pytest.raises(ValueError, match="n_filaments"):
        PhantomParams(n_filaments=1)
    with pytest.raises(ValueError, match="cnr"):
        PhantomParams(cnr=-1)
    with pytest.raises(ValueError, match="voxel_size_mm"):
        PhantomParams(voxel_size_mm=(0.1, 0.2))
    with pytest.raises(ValueError, match="tilt_deg"):
        PhantomParams(tilt_deg=60)


def test_truth_before_contact_round_trips(tmp_path):
    _, truth = make_phantom(n_filaments=4, theta_deg=60, voxel_size_mm=0.5, fov_mm=(-2, 2), rng=0)
    truth.save(tmp_path / "h.tif")
    back = PhantomTruth.load(tmp_path / "h.tif")
    assert not back.bundled and back.bundle_z_vox is None and np.isnan(back.min_separation_mm)


def test_migration_truth():
    _, truth = make_phantom(n_filaments=8, theta_deg=720, voxel_size_mm=0.4, cnr=None, psf_sigma_mm=None,
                            migration_amplitude_mm=0.25, migration_wavelength_mm=15, rng=4)
    f = truth.filaments
    assert np.all(f.migration_amplitude_mm <= 0.25) and np.all(f.migration_amplitude_mm > 0)
    c = truth.centres.merge(f[["filament", "exit_low_mm", "exit_high_mm"]], on="filament")
    bend = 3 * 0.5 * 2.5
    bundle = c[(c.region == "bundle") & (c.s_mm > c.exit_low_mm + bend) & (c.s_mm < c.exit_high_mm - bend)]
    for fid, rows in bundle.groupby("filament"):
        amp = f.migration_amplitude_mm[fid]
        assert np.ptp(rows.r_mm) == pytest.approx(2 * amp, rel=0.05)  # the bundle spans several wavelengths
    assert truth.min_separation_mm > 0.7 * 2.5


def test_bundle_length_from_the_outermost_inclination_and_a_limited_view():
    """max_inclination_deg sets L_B (and L through the fan-outs' equilibrium) instead of L_0;
    max_view_mm limits the volume along the axis, as a scan of limited height does."""
    vol, truth = make_phantom(n_filaments=8, theta_deg=1080, max_inclination_deg=45, max_view_mm=30, cnr=None,
                              voxel_size_mm=0.3, rng=0)
    assert truth.filaments.phi_deg.max() == pytest.approx(45.0, abs=0.5)
    assert truth.length_mm > 60 and vol.shape[0] == pytest.approx(60 / 0.3 + 1, abs=2)
    steeper, t2 = make_phantom(n_filaments=8, theta_deg=1080, max_inclination_deg=60, max_view_mm=30, cnr=None,
                               voxel_size_mm=0.3, rng=0)
    assert t2.bundle_length_mm < truth.bundle_length_mm
