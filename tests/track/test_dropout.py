"""Slices that hold nothing: a detector dropout inside the bundle, a reconstruction's padded ends.

A dropout slab is passed over (no track row, flag ``blank_slices``, counted unexplained in the slice table) and
every measurement is taken from the measured slices; padded ends are left out of the planning (the diameter
and threshold learned from the measured slices). The shipped n = 4 sample, its truth known.
"""

from __future__ import annotations


import numpy as np
import pandas as pd
import pytest

import ctbundle as cb
from ctbundle.phantoms import PhantomTruth
from ctbundle.validation import score_bundle

from common import SAMPLES, quiet

SAMPLE = SAMPLES / "n04_theta720.tif"


@pytest.fixture(scope="module")
def sample():
    truth = PhantomTruth.load(SAMPLE)
    return np.asarray(cb.read_volume(SAMPLE).data[:]).astype(np.float32), truth


def _within_tolerances(result, truth):
    score = score_bundle(result.bundle, truth)
    assert score["R_g_err_rel"] < 0.02 and score["R_max_err_rel"] < 0.02, score
    assert score["phi_err_deg"] < 1.0 and score["migration_err"] < 0.02, score
    assert score["L_B_err_rel"] < 0.05, score


@pytest.mark.parametrize("kind, z0, width", [("background", 96, 9), ("zeros", 90, 20), ("noise", 95, 11)])
def test_a_dropout_slab_is_passed_over_and_flagged(sample, kind, z0, width):
    volume, truth = sample
    damaged = volume.copy()
    level = float(np.median(volume))
    if kind == "background":
        damaged[z0:z0 + width] = level
    elif kind == "zeros":
        damaged[z0:z0 + width] = 0.0
    else:
        noise = float(np.std(volume[:, :4, :4]))
        damaged[z0:z0 + width] = level + np.random.default_rng(0).normal(0.0, noise, damaged[z0:z0 + width].shape)
    result = quiet(cb.analyze_volume, damaged, truth.voxel_size_mm, n_filaments=4)
    tracking = result.tracking
    assert tracking.blank == ((z0, z0 + width - 1),)
    assert "blank_slices" in result.flags
    assert not tracking.tracks.z.between(z0, z0 + width - 1).any()  # no position invented in the slab
    assert (tracking.quality.coverage > 0.99).all()  # the slab is not counted as the filaments' loss
    gap = tracking.slices[tracking.slices.z.between(z0, z0 + width - 1)]
    assert len(gap) == width and gap.blank.all() and gap.poor_fit.all() and (gap.unexplained == 4).all()
    # the middle of the bundle lay in the slab: the central cross-section is a measured slice, said so
    assert not z0 <= result.bundle.central_z < z0 + width
    assert any("central cross-section is taken at slice" in w for w in result.warnings)
    assert result.summary()["tracking"]["blank_slices"] == [[z0, z0 + width - 1]]
    _within_tolerances(result, truth)


def test_zero_padded_ends_are_left_out_of_the_planning(sample):
    volume, truth = sample
    padded = volume.copy()
    padded[:6] = 0.0
    padded[-6:] = 0.0
    result = quiet(cb.analyze_volume, padded, truth.voxel_size_mm, n_filaments=4)  # the diameter learned
    assert abs(result.tracking.plan.diameter_px * truth.voxel_size_mm[1] / 2.5 - 1) < 0.05
    assert "blank_slices" not in result.flags  # beyond the tracks: said, not flagged
    assert any("padded ends" in w for w in result.warnings)
    _within_tolerances(result, truth)


def test_measure_bundle_fits_no_derivative_across_a_gap():
    """Tracks with slices missing (as blank slices leave them): the tangents and the migration's derivative
    are taken within each run of consecutive slices, so a helix's phi comes out right on both sides."""
    z = np.r_[np.arange(0, 90), np.arange(110, 200)]
    rate, r_px = 0.02, 10.0  # rad per slice, pixels: tan(phi) = rate * r_px in 0.1 mm voxels
    paths = [pd.DataFrame({"filament": k, "z": z, "y": 50 + r_px * np.cos(rate * z + np.pi * k),
                           "x": 50 + r_px * np.sin(rate * z + np.pi * k)}) for k in (0, 1)]
    m = quiet(cb.measure_bundle, pd.concat(paths), (0.1, 0.1, 0.1), diameter_mm=2.0)
    true_phi = np.degrees(np.arctan(rate * r_px))
    assert np.abs(m.tracks.phi_deg - true_phi).max() < 0.05
    assert m.central_z not in range(90, 110)


def test_handedness_is_reported_and_flips_with_the_slice_order(sample):
    """The sample's filaments turn counter-clockwise in (x, y) as z grows (their truth's azimuth rises):
    right-handed; the same volume with its slices in reverse order is its mirror image: left-handed."""
    volume, truth = sample
    c = truth.centres[truth.centres.filament == 0].sort_values("z")
    psi = np.unwrap(np.arctan2(c.y - truth.axis_point_vox[1], c.x - truth.axis_point_vox[2]))
    assert psi[-1] > psi[0]
    right = quiet(cb.analyze_volume, volume, truth.voxel_size_mm, n_filaments=4)
    left = quiet(cb.analyze_volume, volume[::-1].copy(), truth.voxel_size_mm, n_filaments=4)
    assert right.summary()["twist_handedness"] == "right" and left.summary()["twist_handedness"] == "left"
    assert any("right-handed twist" in text for _, text in right.bundle.describe())


def test_coarse_slices_call_a_short_fan_out_short_not_out_of_view():
    """Every second slice of the n = 16 sample (dz 0.46 mm, dxy 0.23 mm): a fan-out that separated from the
    bundle in view but left fewer centres than a fit needs is ``fanout_too_short``; ``fanout_out_of_view``
    only where no centre of it lies a diameter outside the bundle radius."""
    path = SAMPLE.parent / "n16_theta720.tif"
    volume = np.asarray(cb.read_volume(path).data[::2])
    result = quiet(cb.analyze_volume, volume, (0.46, 0.23, 0.23), n_filaments=16)
    m = result.bundle
    assert m.alpha_f_missing.get("fanout_too_short", 0) >= 1
    r_core = float(m.profiles[m.profiles.region == "bundle"].R_max_mm.median())
    for row in m.filaments.itertuples():
        for end, beyond in (("low", m.tracks.s_mm < m.region.s_start_mm), ("high", m.tracks.s_mm > m.region.s_end_mm)):
            if getattr(row, f"alpha_{end}_reason") == "fanout_out_of_view":
                apart = beyond & (m.tracks.filament == row.filament) & (m.tracks.r_mm >= r_core + m.diameter_mm)
                assert not apart.any(), (row.filament, end)


def test_noise_padded_ends_are_the_volumes_end_not_lost_tracks(sample):
    """Eight slices of background noise at each end (padding that is not constant): passed over as blank beyond
    the tracks, the tracks' ends the volume's (not ``lost``), no flag."""
    volume, truth = sample
    padded = volume.copy()
    level, noise = float(np.median(volume)), float(np.std(volume[:, :4, :4]))
    rng = np.random.default_rng(1)
    for ends in (slice(0, 8), slice(-8, None)):
        padded[ends] = level + rng.normal(0.0, noise, padded[ends].shape)
    result = quiet(cb.analyze_volume, padded, truth.voxel_size_mm, n_filaments=4, diameter_mm=2.5)
    nz = volume.shape[0]
    assert result.tracking.blank == ((0, 7), (nz - 8, nz - 1))
    assert "blank_slices" not in result.flags and "tracks_incomplete" not in result.flags
    assert set(result.tracking.quality.end_low) | set(result.tracking.quality.end_high) == {"volume"}
    _within_tolerances(result, truth)
