"""Segmentation and tracking against phantom truth, on small phantoms (d = 10 voxels)."""

import numpy as np
import pandas as pd
import pytest
from skimage import measure

from ctbundle import make_phantom
from ctbundle.cli import main
from ctbundle.segment import ellipse_from_moments, plan_segmentation, segment_slice
from ctbundle.track import CROSS_SECTION_COLUMNS, track_volume
from ctbundle.validation import score_tracks

from common import D_PX, SMALL, quiet, track_phantom

_track = track_phantom  # phantom, tracking result and score; the tracker's findings (clamps left out) are pinned


@pytest.fixture(scope="module")
def ring4():
    # clamp to clamp: clean fan-outs at both ends, an ordered bundle of four in the middle
    return _track(4, 720, cnr=8.0)


def test_ordered_bundle_meets_the_cnr8_targets(ring4):
    _, truth, result, score = ring4
    assert score["recall"] >= 0.995
    assert score["rms_px"] <= 0.3
    assert score["switches"] == 0 and score["complete"] == 4
    assert result.n_filaments == 4 and not result.flags


def test_tracks_table_schema(ring4):
    vol, _, result, _ = ring4
    assert list(result.tracks.columns[:5]) == ["filament", "z", "y", "x", "interpolated"]
    assert list(result.cross_sections.columns) == CROSS_SECTION_COLUMNS
    q = result.quality
    assert set(q.columns) >= {"filament", "fraction_detected", "longest_gap", "largest_jump_px"}
    # one row per filament and slice between its first and last detection
    for _, rows in result.tracks.groupby("filament"):
        assert np.all(np.diff(rows.z) == 1)


@pytest.mark.slow
def test_disordered_tilted_migrating_bundle():
    _, truth, result, score = _track(8, 720, cnr=8.0, tilt_deg=3.0, tilt_azimuth_deg=35, migration_amplitude_mm=0.25,
                                     length_mm=80.0, rng=2)
    assert score["recall"] >= 0.99
    assert score["switches"] == 0
    assert score["complete"] == 8
    assert score["rms_px"] <= 0.5  # the grid's 0.3 is not met inside tight bundles yet: see the README


def test_hyperboloid_at_cnr4():
    _, truth, result, score = _track(16, 120, cnr=4.0, fov_mm=(-30, 30), rng=3)
    assert score["recall"] >= 0.98
    assert score["rms_px"] <= 0.6
    assert score["switches"] == 0


def test_clamp_slices_are_left_out_and_reported():
    vol, truth, result, score = _track(4, 360, cnr=8.0, clamp_thickness_mm=2.0, tilt_deg=2.0, rng=4)
    assert len(result.excluded) == 2
    (low0, low1), (high0, high1) = sorted(result.excluded)
    assert low0 == 0 and high1 == vol.shape[0] - 1
    shown = truth.clamp_slices
    # every slice showing a clamp is left out, but for a sliver of a tilted clamp in the last one
    assert low1 >= shown[0][1] - 1 and high0 <= shown[-1][0] + 1
    assert result.tracks.z.between(low1 + 1, high0 - 1).all()
    assert score["recall"] >= 0.99 and score["switches"] == 0


def test_parallel_segmentation_gives_identical_results():
    vol, truth = make_phantom(n_filaments=4, theta_deg=540, fov_mm=(-25, 5), rng=5, **SMALL)
    one = track_volume(vol, truth.voxel_size_mm, n_filaments=4, diameter_mm=2.5, workers=1)
    two = track_volume(vol, truth.voxel_size_mm, n_filaments=4, diameter_mm=2.5, workers=2)
    pd.testing.assert_frame_equal(one.tracks, two.tracks)
    pd.testing.assert_frame_equal(one.cross_sections, two.cross_sections)


def test_filament_number_and_diameter_are_inferred():
    vol, truth = make_phantom(n_filaments=6, theta_deg=90, fov_mm=(-10, 10), rng=6, **SMALL)
    with pytest.warns(UserWarning, match="inferred 6 filaments"):
        result = track_volume(vol, truth.voxel_size_mm)
    assert result.n_filaments == 6
    assert result.plan.diameter_px == pytest.approx(D_PX, rel=0.08)


def test_ellipse_fit_matches_regionprops():
    vol, truth = make_phantom(n_filaments=4, theta_deg=100, fov_mm=(-1, 1), cnr=None, rng=0, **SMALL)
    plan = plan_segmentation(vol, truth.voxel_size_mm, diameter_mm=2.5)
    blobs = segment_slice(vol[2], 2, plan)
    labels = np.zeros(vol.shape[1:], int)
    for b in range(blobs.n_blobs):
        coords, _ = blobs.blob(b)
        labels[coords[:, 0], coords[:, 1]] = b + 1
    for prop in measure.regionprops(labels):
        coords, _ = blobs.blob(prop.label - 1)
        e = ellipse_from_moments(coords)
        assert e["axis_major_length"] == pytest.approx(prop.axis_major_length, rel=1e-6)
        assert e["axis_minor_length"] == pytest.approx(prop.axis_minor_length, rel=1e-6)
        assert np.cos(2 * (e["orientation"] - prop.orientation)) == pytest.approx(1.0, abs=1e-9)


def test_ellipse_tilt_of_isolated_sections(ring4):
    # in the fan-outs (alpha near 30 deg) the tilt implied by the ellipse, arccos(minor/major), recovers
    # the section's true tilt; at small tilts the ratio is too close to 1 for pixels to resolve it
    _, truth, result, _ = ring4
    cs = result.cross_sections[(result.cross_sections.blob_filaments == 1) & (result.cross_sections.filament >= 0)]
    merged = cs.merge(truth.centres, on="z", suffixes=("", "_true"))
    merged = merged[np.hypot(merged.y - merged.y_true, merged.x - merged.x_true) < 2]
    fan = merged[merged.tilt_deg_true > 25]
    assert len(fan) > 100
    assert np.median(np.abs(fan.tilt_deg - fan.tilt_deg_true)) < 2.0


def test_extra_objects_are_flagged_not_tracked():
    vol, truth = make_phantom(n_filaments=4, theta_deg=90, fov_mm=(-10, 10), rng=7, **SMALL)
    with pytest.warns(UserWarning, match="no filament explains"):
        result = track_volume(vol, truth.voxel_size_mm, n_filaments=3, diameter_mm=2.5)
    assert "unexplained_blobs" in result.flags and "more_objects_at_start" in result.flags
    assert result.tracks.filament.nunique() == 3
    assert (result.cross_sections.filament == -1).any()


def test_constant_and_empty_volumes_are_refused():
    with pytest.raises(ValueError, match="constant"):
        track_volume(np.full((10, 20, 20), 7, np.uint8), (0.25, 0.25, 0.25), n_filaments=2)
    noise = np.random.default_rng(0).normal(100, 5, (12, 40, 40)).astype(np.float32)
    with pytest.raises(ValueError, match="(no sampled slice|no isolated filament|no slice)"):
        track_volume(noise, (0.25, 0.25, 0.25), n_filaments=2, threshold=1000.0)


def test_track_command(tmp_path, capsys):
    vol, truth = make_phantom(n_filaments=4, theta_deg=360, fov_mm=(-20, 0), rng=8, **SMALL)
    from ctbundle import write_volume

    path = write_volume(tmp_path / "v.tif", vol, truth.voxel_size_mm)
    code = main(["track", str(path), "--filaments", "4", "--diameter", "2.5", "--out", str(tmp_path / "res")])
    out = capsys.readouterr().out
    assert code == 0 and "tracked      4 filaments" in out
    tracks = pd.read_csv(tmp_path / "res" / "tracks.csv")
    cross = pd.read_csv(tmp_path / "res" / "cross_sections.csv")
    assert list(tracks.columns[:5]) == ["filament", "z", "y", "x", "interpolated"]
    assert list(cross.columns) == CROSS_SECTION_COLUMNS
    assert main(["track", str(path), "--out", str(tmp_path / "res")]) == 2  # exists: needs --force
    assert "--force" in capsys.readouterr().err


def test_filaments_leaving_the_field_of_view():
    # a narrow image: near the clamps the fan-outs run out of it, in the bundle all are inside
    vol, truth = make_phantom(n_filaments=4, theta_deg=720, shape_yx=(60, 60), fov_mm=(-40, 0), rng=9, **SMALL)
    assert truth.centres.groupby("filament").z.min().max() > 0  # some enter the view late
    with pytest.warns(UserWarning):
        result = track_volume(vol, truth.voxel_size_mm, n_filaments=4, diameter_mm=2.5)
    score = score_tracks(result.tracks, truth.centres, D_PX)
    assert score["switches"] == 0
    assert score["recall"] >= 0.95
    assert result.tracks.filament.nunique() == 4


def test_validation_harness_scores_a_case():
    from ctbundle.validation import ValidationCase, run_validation

    table = run_validation([ValidationCase(4, 360, 8.0, 0.0, False, False)], voxel_size_mm=0.3,
                           clamp_thickness_mm=0.0, fov_mm=(-30, 0))
    row = table.iloc[0]
    assert row.recall >= 0.99 and row.switches == 0 and row.complete == 4
    assert {"rms_px", "purity", "phantom_s", "track_s"} <= set(table.columns)
    # cases run in two processes give the same rows (the same phantoms), in order
    cases = [ValidationCase(4, 360, 8.0, 0.0, False, False), ValidationCase(2, 120, 4.0, 0.0, False, False)]
    kw = dict(voxel_size_mm=0.3, clamp_thickness_mm=0.0, fov_mm=(-30, 0), indices=[0, 5])
    one, two = run_validation(cases, **kw), run_validation(cases, processes=2, **kw)
    timing = ["phantom_s", "track_s"]
    pd.testing.assert_frame_equal(one.drop(columns=timing), two.drop(columns=timing))
    assert one.case.tolist() == [0, 5] and one.iloc[0].recall == row.recall


def test_score_counts_switches_and_misses():
    truth = pd.DataFrame({"filament": [0, 1] * 4, "z": np.repeat(np.arange(4), 2),
                          "y": [0.0, 20.0] * 4, "x": [0.0, 0.0] * 4})
    tracks = truth.copy()
    tracks["interpolated"] = False
    tracks.loc[tracks.z >= 2, "filament"] = 1 - tracks.loc[tracks.z >= 2, "filament"]  # identities swap
    tracks = tracks[~((tracks.z == 3) & (tracks.filament == 0))]                          # and one is missed
    score = score_tracks(tracks, truth, diameter_px=10.0)
    assert score["switches"] == 2 and score["complete"] == 0
    assert score["recall"] == pytest.approx(7 / 8) and score["rms_px"] == pytest.approx(0.0)


def test_long_parallel_merged_sections_make_identities_uncertain():
    """The flag's geometry: long sections side by side and nearly parallel are recorded, others not."""
    from ctbundle.track._repair import _ambiguous_runs, _parallel_pairs

    recorded = []
    slope = np.array([2.0, 0.5])                          # a section 2.1 times as long as wide
    turned = np.array([[np.cos(0.5), -np.sin(0.5)], [np.sin(0.5), np.cos(0.5)]]) @ slope   # 29 degrees off
    for z, other, gap in ((10, slope, 8.0), (11, turned, 8.0), (12, slope, 30.0), (13, slope[::-1] * [1, -1], 8.0),
                          (14, slope / 4, 8.0)):
        recorded += _parallel_pairs(z, [3, 5], np.array([[0.0, 0.0], [gap, 0.0]]), np.array([slope, other]), 12.0)
    # parallel and 29 degrees apart, side by side: recorded; far apart, crossing at right angles, or short: not
    assert recorded == [(10, 3, 5), (11, 3, 5)]
    records = [(z, 3, 5) for z in range(100, 106)] + [(z, 5, 3) for z in (107, 108)] + [(z, 1, 2) for z in (5, 6, 7)]
    # one gap of a slice is bridged; a run shorter than five slices is not reported
    assert _ambiguous_runs(records) == [(3, 5, 100, 108)]


def test_tracks_closer_than_the_fit_allows_make_identities_uncertain():
    """Two detected centres within 0.7 d of each other in two or more slices are reported as a run;
    one such slice, pairs 0.8 d apart, and interpolated rows are not."""
    from ctbundle.track._repair import _crowded_runs

    d = 12.0
    rows = []
    for z in range(20):
        gap = 0.6 * d if z in (5, 6, 7, 12) else 0.8 * d       # too close in 5-7 (a run) and 12 (alone)
        rows += [dict(filament=0, z=z, y=0.0, x=0.0, interpolated=False),
                 dict(filament=1, z=z, y=gap, x=0.0, interpolated=False),
                 dict(filament=2, z=z, y=0.0, x=0.5 * d, interpolated=z in (15, 16))]   # bridged, not seen
    tracks = pd.DataFrame(rows)
    tracks.loc[(tracks.filament == 2) & ~tracks.z.isin([15, 16]), "x"] = 5 * d
    assert _crowded_runs(tracks, d) == [(0, 1, 5, 7)]


def test_an_exchange_inside_an_ambiguous_run_is_undone_by_the_fan_outs_beyond():
    """Two fan-outs whose tracks exchanged identities in a run get them back where they passed closest."""
    from ctbundle.track import CROSS_SECTION_COLUMNS
    from ctbundle.track._repair import _repair_swaps

    z = np.arange(0, 60)
    true_a = np.column_stack([100 + 0.8 * z, 100 + 0.3 * z])
    # the other filament passes closest (6 px) at slice 30 and bends there: its fan-out beyond is straight
    true_b = true_a + np.column_stack([np.zeros(60), 6 + 0.3 * np.abs(z - 30)])

    def table(swapped):
        rows = []
        for k, zz in enumerate(z):
            pa, pb = true_a[k], true_b[k]
            if swapped and zz > 30:                                     # exchanged inside the run 25-35
                pa, pb = pb, pa
            for fid, (y, x) in ((0, pa), (1, pb)):
                rows.append(dict.fromkeys(CROSS_SECTION_COLUMNS, 0.0) | {"z": zz, "y": y, "x": x, "filament": fid})
        return pd.DataFrame(rows, columns=CROSS_SECTION_COLUMNS)

    bad = table(swapped=True)
    assert _repair_swaps(bad, [(0, 1, 25, 35)], start_z=0, d_px=12.0) == [(0, 1, 25, 35)]
    # exchanged back right where the exchange happened: both paths whole again
    np.testing.assert_allclose(bad[bad.filament == 0][["y", "x"]].to_numpy(), true_a)
    np.testing.assert_allclose(bad[bad.filament == 1][["y", "x"]].to_numpy(), true_b)
    good = table(swapped=False)
    assert _repair_swaps(good, [(0, 1, 25, 35)], start_z=0, d_px=12.0) == []
    np.testing.assert_allclose(good[good.filament == 0][["y", "x"]].to_numpy(), true_a)


def test_start_counts_of_merged_blobs_follow_the_model_fit():
    """Two oblique sections (60 deg) counted as three by their area beside three round ones counted as
    two: the start slice's split moves one section across, at CNR 4 and 8, and finds every centre."""
    import math

    from scipy import ndimage

    from ctbundle.phantoms import draw_tubes
    from ctbundle.segment import SegmentationPlan
    from ctbundle.track._start import _blob_counts, _split_start

    d = 12.0
    s, c = math.sin(math.radians(60)), math.cos(math.radians(60))
    sections = [(40, 30, 0, s, c), (52, 30, 0, s, c), (100, 80, 0, 0, 1), (100, 92, 0, 0, 1), (110.4, 86, 0, 0, 1)]
    volume = np.zeros((1, 140, 140), np.float32)
    t = np.linspace(-3 * d, 3 * d, 1201)[:, None]
    draw_tubes(volume, [np.array([0.0, y, x]) + t * np.array([tz, ty, tx]) for y, x, ty, tx, tz in sections],
                     d, (1.0, 1.0, 1.0), progress=False)
    clean = ndimage.gaussian_filter(volume[0], 1.0)
    plan = SegmentationPlan(threshold=0.5, background=0.0, foreground=1.0, denoise="gaussian", sigma_px=1.0,
                            roi=(0, 140, 0, 140), diameter_px=d, min_area_px=5.0, clamp_area_px=1e9)
    for cnr in (4.0, 8.0):
        image = (clean + np.random.default_rng(int(cnr)).normal(0, 1 / cnr, clean.shape)).astype(np.float32)
        blobs = segment_slice(image, 0, plan)
        counts, _, _ = _blob_counts(blobs, d, (1.0, 1.0), 5)
        oblique = int(np.argmin([blobs.blob(b)[0][:, 0].mean() for b in range(blobs.n_blobs)]))
        assert blobs.n_blobs == 2 and counts[oblique] == 3  # the areas miscount
        counts, splits = _split_start(blobs, counts, (1.0, 1.0), d, 1.0, fixed_total=True)
        assert counts[oblique] == 2 and counts[1 - oblique] == 3
        found = np.vstack([splits[b][0] for b in range(2)])
        dist = np.hypot(*(found[:, None] - np.array(sections)[None, :, :2]).transpose(2, 0, 1)).min(axis=0)
        assert dist.max() < 1.5
        # counts that are right stay
        assert np.array_equal(_split_start(blobs, counts, (1.0, 1.0), d, 1.0, fixed_total=True)[0], counts)


def _curved_tube_section(slope, curvature, a, h=0.015):
    """Centroid (mm) of the section z = 0 of the tube of radius a about c(t) = slope t + curvature t^2 / 2,
    from its points on a fine grid (the exact 3D distance to the densely sampled centreline)."""
    from scipy.spatial import cKDTree

    t = np.linspace(-4 * a, 4 * a, 4001)
    line = np.column_stack([t, slope[0] * t + 0.5 * curvature[0] * t * t, slope[1] * t + 0.5 * curvature[1] * t * t])
    reach = 1.3 * a * (1 + np.hypot(*slope))
    yy, xx = np.mgrid[-reach:reach:h, -reach:reach:h]
    dist, _ = cKDTree(line).query(np.column_stack([np.zeros(yy.size), yy.ravel(), xx.ravel()]),
                                  distance_upper_bound=a)
    inside = np.isfinite(dist)
    return np.array([yy.ravel()[inside].mean(), xx.ravel()[inside].mean()])


@pytest.mark.parametrize("slope, curvature", [((0.0, 1.5), (0.0, 0.06)), ((0.0, 1.5), (0.06, 0.0)),
                                              ((0.6, 0.6), (-0.04, 0.05)), ((0.0, 0.3), (0.0, 0.08))])
def test_section_offset_is_the_curved_tube_centroid(slope, curvature):
    # the first-order centroid shift of a curved tube's section (what a centroid or a straight fit misses)
    from ctbundle.track._sections import _section_offset

    a = 1.25
    exact = _curved_tube_section(slope, curvature, a)
    formula = _section_offset(np.array([slope]), np.array([curvature]), a)[0]
    assert np.hypot(*(formula - exact)) <= 0.1 * np.hypot(*exact) + 0.002
    assert np.allclose(_section_offset(np.array([slope]), np.zeros((1, 2)), a), 0.0)


def test_bent_filament_tracked_on_its_centreline():
    # one filament bending in the plane of its motion (x = 0.9 t + 0.125 t^2 mm, d = 2.5 mm): its sections'
    # centroids lie up to 0.4 px off the centreline (RMS 0.27); the tracked centres are within 0.09 px RMS
    from scipy.spatial import cKDTree

    spacing, a, n = 0.25, 1.25, 40
    t = (np.arange(n) - (n - 1) / 2) * spacing

    def path(t):
        return 16.0 + 0.9 * t + 0.125 * t * t

    fine = np.linspace(t[0] - 5, t[-1] + 5, 20000)
    centreline = np.column_stack([fine - t[0], np.full_like(fine, 10.0), path(fine)])
    zz, yy, xx = np.mgrid[:n, :80, :160] * spacing
    dist, _ = cKDTree(centreline).query(np.column_stack([zz.ravel(), yy.ravel(), xx.ravel()]),
                                        distance_upper_bound=a + spacing)
    occupancy = np.clip(0.5 - (np.minimum(dist, a + spacing).reshape(zz.shape) - a) / spacing, 0, 1)
    volume = (40 + 160 * occupancy + np.random.default_rng(0).normal(0, 20, zz.shape)).astype(np.float32)
    result = quiet(track_volume, volume, (spacing,) * 3, n_filaments=1, diameter_mm=2 * a, workers=1)
    assert not result.flags and not result.excluded
    tracks = result.tracks.set_index("z")
    zs = np.arange(8, n - 8)  # away from the track's ends (no parabola is fitted there)
    err = np.hypot(tracks.loc[zs, "y"] - 10.0 / spacing, tracks.loc[zs, "x"] - path(t[zs]) / spacing)
    shift = result.cross_sections.set_index("z").loc[zs, "centreline_shift_px"]
    assert shift.max() > 0.3  # what the centroid alone misses by
    assert np.sqrt(np.mean(err**2)) < 0.4 * np.sqrt(np.mean(shift**2))
