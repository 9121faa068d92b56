"""Scans of the bundle's middle: soft contacts that hide every seam, an image just wider than the
bundle, no slice where the filaments lie apart; the common rotation read from the image."""

import math

import numpy as np
import pytest

from ctbundle import make_phantom
from ctbundle.segment import iter_segmented, plan_segmentation
from ctbundle.track import track_volume
from ctbundle.track._twist import common_rotation, helix_slopes
from ctbundle.phantoms import make_tube_phantom
from ctbundle.validation import roi_cases, score_tracks

from common import assert_tracks_follow_truth, findings as quiet_findings, quiet

ROI = dict(compression=0.05, roi_margin_mm=1.25, voxel_size_mm=0.25, migration_amplitude_mm=0.25, tilt_deg=3.0,
           tilt_azimuth_deg=35.0, cnr=8.0)


@pytest.fixture(scope="module")
def tube_roi():
    """n = 12 tubes pressed 5% of d into each other, the middle 80% of the bundle in an image 1.25 mm
    wider than it (d = 10 voxels)."""
    return quiet(make_tube_phantom, n_filaments=12, bundle_twist_deg=1100.0, rng=5, **ROI)


@pytest.fixture(scope="module")
def paper_roi():
    return quiet(make_phantom, n_filaments=10, theta_deg=1080.0, max_inclination_deg=50.0, rng=3, **ROI)


def _fused(vol, truth):
    """The slices whose sections all lie in one blob, and the segmentation plan."""
    plan = plan_segmentation(vol, truth.voxel_size_mm, diameter_mm=2.5, n_filaments=truth.centres.filament.nunique())
    blobs = list(iter_segmented(vol, plan, range(0, vol.shape[0], 10)))
    return plan, [b for b in blobs if b.n_blobs == 1]


@pytest.mark.parametrize("which", ["tube_roi", "paper_roi"])
def test_region_of_interest_phantoms_are_fused_and_cut(which, request):
    vol, truth = request.getfixturevalue(which)
    _, fused = _fused(vol, truth)
    assert len(fused) >= 0.7 * len(range(0, vol.shape[0], 10))   # most slices show one bright region
    # the image is the bundle's outer radius, d/2 and the margin (and the tilt's excursion) about the axis
    half_mm = (vol.shape[1] - 1) / 2 * 0.25
    r = np.hypot(truth.centres.y - (vol.shape[1] - 1) / 2, truth.centres.x - (vol.shape[2] - 1) / 2) * 0.25
    assert r.max() + 1.25 < half_mm < r.max() + 1.25 + 1.25 + 0.4 * 60 * math.sin(math.radians(3)) + 0.5


@pytest.mark.slow
def test_compression_presses_neighbours_into_each_other():
    kw = dict(n_filaments=8, bundle_twist_deg=700.0, cnr=None, voxel_size_mm=0.4, rng=2)
    _, plain = make_tube_phantom(**kw)
    _, pressed = make_tube_phantom(**kw, compression=0.08)
    assert plain.min_separation_mm > -0.01
    assert -0.08 * 2.5 - 0.01 < pressed.min_separation_mm < -0.04 * 2.5
    with pytest.raises(ValueError, match="compression"):
        make_tube_phantom(**kw, compression=0.3)
    with pytest.raises(ValueError, match="compression"):
        make_phantom(n_filaments=4, theta_deg=720, compression=-0.1)


def test_roi_needs_a_bundle():
    with pytest.raises(ValueError, match="roi_margin_mm"):
        make_phantom(n_filaments=4, theta_deg=60, roi_margin_mm=1.0, voxel_size_mm=0.5)


def test_common_rotation_is_the_twist(tube_roi):
    vol, truth = tube_roi
    plan, _ = _fused(vol, truth)
    z0 = vol.shape[0] // 2
    near = list(iter_segmented(vol, plan, range(z0 - 6, z0 + 7)))
    rotation = common_rotation(near, vol.shape[1:], truth.voxel_size_mm)
    assert rotation.agreement > 0.9
    assert rotation.omega_rad_per_mm == pytest.approx(truth.twist_rate_rad_per_mm, rel=0.03)
    # the helix's slopes are the true centres' motion (migration and tilt aside)
    c = truth.centres
    now, then = c[c.z == z0].set_index("filament"), c[c.z == z0 + 1].set_index("filament")
    moved = (then[["y", "x"]] - now[["y", "x"]]).to_numpy()  # voxels per slice = mm per mm (cubic voxels)
    slopes = helix_slopes(now[["y", "x"]].to_numpy(), rotation, truth.voxel_size_mm[1:])
    assert np.abs(moved - slopes).max() < 0.1 + 0.15 * np.abs(moved).max()


@pytest.mark.parametrize("which", ["tube_roi", "paper_roi"])
def test_region_of_interest_tracks_every_filament(which, request):
    vol, truth = request.getfixturevalue(which)
    n = truth.centres.filament.nunique()
    result = quiet(track_volume, vol, truth.voxel_size_mm, n_filaments=n, diameter_mm=2.5, workers=2)
    score = score_tracks(result.tracks, truth.centres_outside_clamps(), 10.0)
    assert_tracks_follow_truth(score, n=n, recall=0.995, rms_px=0.4)
    assert any("common rotation" in w for w in result.warnings)


@pytest.mark.parametrize("diameter_mm", [2.5, None])
def test_a_fused_double_helix_is_two_filaments(diameter_mm):
    # n = 2 in a view 0.9 mm wider than the pair: every slice one blob that passes for one oblique section
    # (minor axis 1.22 d); its pattern correlates as well turned by pi, which must not be read as its rate
    vol, truth = quiet(make_tube_phantom, n_filaments=2, bundle_twist_deg=800.0, cnr=10.0, compression=0.03,
                       roi_margin_mm=0.9, voxel_size_mm=0.21, tilt_deg=0.7, migration_amplitude_mm=0.18, rng=2066)
    d_px = 2.5 / 0.21
    result = quiet(track_volume, vol, truth.voxel_size_mm, n_filaments=2, diameter_mm=diameter_mm)
    assert_tracks_follow_truth(score_tracks(result.tracks, truth.centres, d_px), n=2, recall=0.995, rms_px=0.3)
    assert result.scan_kind == "region of interest"
    assert "filament_count_disagrees" not in result.flags
    # two sections say less than many: learned 3.0-4.6% large on five such pairs (2026-12-21), three of them
    # flagged diameter_uncertain; within 2.6% for n = 4-32 (the region-of-interest grid)
    assert result.plan.diameter_px == pytest.approx(d_px, rel=0.05 if diameter_mm is None else 1e-9)
    plan = plan_segmentation(vol, truth.voxel_size_mm, diameter_mm=2.5, n_filaments=2)
    z0 = vol.shape[0] // 2
    rotation = common_rotation(list(iter_segmented(vol, plan, range(z0 - 6, z0 + 7))), vol.shape[1:],
                               truth.voxel_size_mm)
    assert abs(rotation.omega_rad_per_mm) == pytest.approx(abs(truth.twist_rate_rad_per_mm), rel=0.05)


def test_roi_cases_cover_the_grid():
    cases = roi_cases()
    assert len(cases) == 40
    assert {c.n_filaments for c in cases} == {4, 8, 16, 24, 32}
    assert {c.generator for c in cases} == {"paper", "tube"}
    assert {dict(c.kwargs)["compression"] for c in cases} == {0.0, 0.05}


@pytest.fixture(scope="module")
def tube_roi_tracked(tube_roi):
    vol, truth = tube_roi
    return quiet(track_volume, vol, truth.voxel_size_mm, n_filaments=12, diameter_mm=2.5, workers=2)


def test_scan_kind_is_recognised(tube_roi_tracked):
    assert tube_roi_tracked.scan_kind == "region of interest"
    assert ("scan", "region of interest") in tube_roi_tracked.describe()
    # a whole sample with its fan-outs and clamps in view is not one
    vol, truth = quiet(make_phantom, n_filaments=4, theta_deg=720, voxel_size_mm=0.5, clamp_thickness_mm=2.0, rng=1)
    assert quiet(track_volume, vol, truth.voxel_size_mm, n_filaments=4, diameter_mm=2.5).scan_kind == "whole sample"


def test_diameter_is_learned_from_the_fused_sections(tube_roi, tube_roi_tracked):
    vol, truth = tube_roi
    result = quiet(track_volume, vol, truth.voxel_size_mm, n_filaments=12, workers=2)
    assert result.plan.diameter_source == "fused fit"
    assert result.plan.diameter_px == pytest.approx(10.0, rel=0.03)
    assert any("model fit of the 12 fused sections" in w for w in result.warnings)
    assert "diameter_uncertain" not in result.flags
    score = score_tracks(result.tracks, truth.centres_outside_clamps(), 10.0)
    assert_tracks_follow_truth(score, n=12, recall=0.995, rms_px=0.4)
    # the same tracks as with the diameter given: centres of each filament in each slice within 0.3 px RMS
    given = tube_roi_tracked.tracks.set_index(["filament", "z"])[["y", "x"]]
    learned = result.tracks.set_index(["filament", "z"])[["y", "x"]]
    both = given.join(learned.add_suffix("_l"), how="inner")
    assert len(both) >= 0.99 * len(given)
    apart = np.hypot(both.y - both.y_l, both.x - both.x_l)
    assert np.sqrt(np.mean(apart**2)) < 0.3


def test_a_diameter_the_sections_contradict_is_flagged(tube_roi):
    vol, truth = tube_roi
    # 28% below the truth (the fused sections' area for 12 filaments makes it 2.4-2.5 mm)
    result, said = quiet_findings(track_volume, vol, truth.voxel_size_mm, n_filaments=12, diameter_mm=1.8, workers=2)
    assert "diameter_disagrees" in result.flags
    assert any("--diameter 1.8 mm given" in w for w in said)


@pytest.mark.slow
def test_a_count_the_foreground_cannot_hold_is_refused(tube_roi, tmp_path, capsys):
    vol, truth = tube_roi
    with pytest.raises(ValueError, match=r"n_filaments \(--filaments\) 30: no slice's foreground holds more than "
                                         r"about 1[1-3] sections"):
        track_volume(vol, truth.voxel_size_mm, n_filaments=30, diameter_mm=2.5, workers=2)
    from ctbundle.cli import main
    from ctbundle.io import write_volume

    path = write_volume(tmp_path / "roi.tif", vol, truth.voxel_size_mm)
    code = main(["track", str(path), "--out", str(tmp_path / "out"), "--filaments", "30", "--diameter", "2.5",
                 "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--filaments" in err[0] and not (tmp_path / "out").exists()
    # without the diameter the area cannot tell a wrong count from a wrong diameter: the tracks then fail
    # the model of the slices, and say so
    result = quiet(track_volume, vol, truth.voxel_size_mm, n_filaments=30, workers=2)
    assert {"model_residual", "tracks_incomplete"} <= set(result.flags)


def test_analysis_of_a_scan_of_the_middle_says_what_is_not_in_view(tube_roi, tube_roi_tracked):
    from ctbundle.measure import measure_bundle
    from ctbundle.model import ModelParams
    from ctbundle.model import compare_with_model

    r = tube_roi_tracked
    m = quiet(measure_bundle, r.tracks, (0.25,) * 3, 2.5, cross_sections=r.cross_sections, quality=r.quality,
              theta_deg=1240.0, theta_c_deg=140.0)
    assert m.region.cut_by_field_of_view and m.summary()["bundle"]["length_is_lower_bound"] is True
    assert "bundle_cut_by_field_of_view" in m.flags and m.predicted_twist_rate_rad_per_mm is None
    # what is in view is measured: Omega_B of Eq. (2) against the truth's
    assert abs(m.twist_rate_rad_per_mm) == pytest.approx(tube_roi[1].twist_rate_rad_per_mm, rel=0.02)
    assert m.alpha_f_count == 0 and set(m.alpha_f_missing) == {"fanout_out_of_view"}
    comparison = compare_with_model(m, ModelParams.xray(12), 1240.0)
    assert comparison.twist_rate.predicted_rad_per_mm is None
    assert any("field of view cuts it" in note for note in comparison.notes)
