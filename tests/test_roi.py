"""Scans of the bundle's middle: soft contacts that hide every seam, an image just wider than the
bundle, no slice where the filaments lie apart; the common rotation read from the image."""

import math

import numpy as np
import pytest

from ctbundle import make_phantom
from ctbundle.segment import iter_segmented, plan_segmentation
from ctbundle.track import track_volume
from ctbundle.track.twist import common_rotation, helix_slopes
from ctbundle.tube_phantom import make_tube_phantom
from ctbundle.validate import roi_cases, score_tracks

from common import assert_tracks_follow_truth, quiet

ROI = dict(compression=0.05, roi_margin_mm=1.25, voxel_size_mm=0.25, migration_amplitude_mm=0.25, tilt_deg=3.0,
           tilt_azimuth_deg=35.0, cnr=8.0)


@pytest.fixture(scope="module")
def tube_roi():
    """n = 12 tubes pressed 5% of d into each other, the middle 80% of the bundle in an image 1.25 mm
    wider than it (d = 10 voxels)."""
    return quiet(make_tube_phantom, n_filaments=12, twist_deg=1100.0, rng=5, **ROI)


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


def test_compression_presses_neighbours_into_each_other():
    kw = dict(n_filaments=8, twist_deg=700.0, cnr=None, voxel_size_mm=0.4, rng=2)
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


def test_roi_cases_cover_the_grid():
    cases = roi_cases()
    assert len(cases) == 40
    assert {c.n_filaments for c in cases} == {4, 8, 16, 24, 32}
    assert {c.generator for c in cases} == {"paper", "tube"}
    assert {dict(c.kwargs)["compression"] for c in cases} == {0.0, 0.05}
