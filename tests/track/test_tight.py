"""Tight bundles, the second phantom generator, and what tracking says when it is unsure."""

import math
import numpy as np
import pytest
from scipy import ndimage

from ctbundle import make_phantom
from ctbundle.track import _kernels
from ctbundle.cli import main
from ctbundle.io import write_volume
from ctbundle.segment import plan_segmentation, segment_slice
from ctbundle.track import track_volume
from ctbundle.phantoms import helix_distance
from ctbundle.phantoms import make_tube_phantom, tight_packing
from ctbundle.validation import RANDOM_RANGES, random_cases, score_tracks

from common import quiet


@pytest.fixture(scope="module")
def tight16():
    """n = 16, 1080 deg, every filament touching its neighbours in 3D (d = 12 voxels, CNR 8)."""
    vol, truth = make_tube_phantom(n_filaments=16, bundle_twist_deg=940.0, bundle_length_mm=48.0, length_mm=80.0, cnr=8.0,
                                   rng=1)
    return vol, truth, quiet(track_volume, vol, truth.voxel_size_mm, n_filaments=16, diameter_mm=2.5)


def test_tight_packing_touches_in_3d_without_overlap():
    omega = math.radians(900) / 48.0
    pos, gap = tight_packing(np.full(10, 2.5), omega, np.random.default_rng(4))
    r, psi = np.hypot(*pos.T), np.arctan2(pos[:, 0], pos[:, 1])
    iu = np.triu_indices(10, 1)
    dist, _ = helix_distance(r[iu[0]], psi[iu[0]], r[iu[1]], psi[iu[1]], omega, 6.0)
    assert gap > -0.005 and dist.min() > 2.5 * 0.995          # no two helices overlap
    nearest = np.full(10, np.inf)
    for i, j, d in zip(*iu, dist):
        nearest[i], nearest[j] = min(nearest[i], d), min(nearest[j], d)
    assert np.all(nearest < 2.5 * 1.01)                       # and every one touches a neighbour


@pytest.mark.slow
def test_tube_phantom_truth_and_degradations():
    kw = dict(n_filaments=4, bundle_twist_deg=400.0, cnr=None, voxel_size_mm=0.3, rng=2)
    vol, truth = make_tube_phantom(**kw)
    assert vol.dtype == np.uint16 and truth.centres.groupby("z").size().max() == 4
    inside = truth.centres
    assert inside.y.between(0, vol.shape[1] - 1).all() and inside.x.between(0, vol.shape[2] - 1).all()
    # every true centre lies on filament, and the middle slice shows one bright bundle (no seams)
    z = vol.shape[0] // 2
    row = truth.centres[truth.centres.z == z]
    level = vol[z][np.round(row.y).astype(int), np.round(row.x).astype(int)]
    assert np.all(level > 25000)
    # cupping dims the middle of the bundle; the drift raises the contrast along z
    cupped, _ = make_tube_phantom(**kw, cupping=0.2)
    axis = (np.array(vol.shape[1:]) - 1) / 2
    inner = row.iloc[int(np.argmin(np.hypot(row.y - axis[0], row.x - axis[1])))]
    yi, xi = int(round(inner.y)), int(round(inner.x))
    assert (float(cupped[z, yi, xi]) - 10000) < 0.9 * (float(vol[z, yi, xi]) - 10000)
    drifting, _ = make_tube_phantom(**kw, drift=0.3)
    assert drifting[-1].max() > drifting[0].max() + 0.2 * 20000
    # an in-plane crop makes the image smaller, and the truth keeps only centres inside it
    cropped, ctruth = make_tube_phantom(**kw, crop_fraction=0.6)
    assert cropped.shape[1] < vol.shape[1] and len(ctruth.centres) < len(truth.centres)


@pytest.mark.slow
def test_helical_sections_are_fitted_as_curved_tubes(tight16):
    """The section of a helical filament is curved along its circle; fitted as a straight ellipse the
    centres of a tight 16-filament bundle (940 deg over 48 mm) come out 0.56 px off, as a tube about a
    parabolic centreline (curvature omega^2 r towards the axis) 0.03 px (noise-free, started on the
    truth, additive partial volumes; measured 2026-12-16)."""
    vol, truth = make_tube_phantom(n_filaments=16, bundle_twist_deg=940.0, bundle_length_mm=48.0, length_mm=80.0, cnr=None,
                                   rng=1)
    sp = truth.voxel_size_mm
    plan = plan_segmentation(vol, sp, diameter_mm=2.5)
    z = vol.shape[0] // 2
    c = truth.centres
    now = c[c.z == z].sort_values("filament")
    nxt = c[c.z == z + 1].set_index("filament").loc[now.filament]
    true = now[["y", "x"]].to_numpy()
    slopes = (nxt[["y", "x"]].to_numpy() - true) * sp[1] / sp[0]
    axis = (np.array(vol.shape[1:]) - 1) / 2
    curvature = truth.twist_rate_rad_per_mm**2 * (axis - true) * sp[1]
    blobs = segment_slice(vol[z], z, plan)
    b = int(np.argmax(blobs.areas))
    (coords, w), (hc, hw) = blobs.blob(b), blobs.halo(b)
    pts, ww = np.vstack([coords, hc]).astype(float), np.concatenate([w, hw]).astype(float)
    errors = {}
    for name, k in (("straight", 0 * curvature), ("curved", curvature)):
        fitted, _ = _kernels.union_fit(pts, ww, true.copy(), slopes.copy(), k, 1.25, np.array(sp[1:]), 1.0, True,
                                       1.0, 20, 0.0, 4.0)
        errors[name] = float(np.sqrt(np.mean(np.sum((fitted - true) ** 2, axis=1))))
    assert errors["curved"] < 0.1 < 0.5 < errors["straight"], errors


@pytest.mark.slow
def test_tight_bundle_is_tracked_and_explained(tight16):
    vol, truth, result = tight16
    score = score_tracks(result.tracks, truth.centres, 2.5 / truth.voxel_size_mm[1])
    assert score["recall"] >= 0.995 and score["switches"] == 0 and score["complete"] == 16
    assert score["rms_px"] <= 0.5
    assert "tracks_incomplete" not in result.flags and "model_residual" not in result.flags
    q = result.quality
    assert (q.coverage >= 0.99).all() and set(q.end_low) | set(q.end_high) <= {"volume", "clamp"}
    sl = result.slices
    assert len(sl) == vol.shape[0] and sl.n_sections.median() == 16
    assert 0.8 < sl.residual.median() < 2.5     # the model of the tracked sections explains the data
    assert sl.unexplained.quantile(0.99) < 0.6 and not sl.poor_fit.any()   # a slice or two where fan-outs bend
    worst = result.worst_slice                      # the arrays behind the report's worst-slice figure
    assert worst["z"] == sl.z[sl.residual.idxmax()]
    rms = np.sqrt(np.mean((worst["data"] - worst["model"]) ** 2)) / worst["noise"]
    assert rms == pytest.approx(sl.residual.max(), rel=1e-4) and len(worst["yx"]) == len(worst["data"])


@pytest.mark.slow
def test_a_bundle_only_view_starts_inside_the_bundle():
    """No slice shows an isolated section: the start slice's one blob is split into 16 sections by the
    model fit (round sections moved to where the others leave filament, then shaped), every centre
    within a pixel of the truth, and the tracks hold from there both ways."""
    vol, truth = make_tube_phantom(n_filaments=16, bundle_twist_deg=1300.0, cnr=8.0, z_range_mm=(-10, 10), rng=5)
    result = quiet(track_volume, vol, truth.voxel_size_mm, n_filaments=16, diameter_mm=2.5)
    assert "start_not_clean" in result.flags
    start = result.cross_sections[result.cross_sections.z == result.start_slice]
    true = truth.centres[truth.centres.z == result.start_slice]
    dist = np.hypot(true.y.to_numpy()[:, None] - start.y.to_numpy()[None], true.x.to_numpy()[:, None] -
                    start.x.to_numpy()[None])
    assert len(start) == 16 and dist.min(axis=1).max() < 1.0
    score = score_tracks(result.tracks, truth.centres, 2.5 / truth.voxel_size_mm[1])
    assert score["recall"] >= 0.995 and score["switches"] == 0 and score["complete"] == 16
    assert "tracks_incomplete" not in result.flags


@pytest.mark.slow
def test_tube_truth_reports_how_close_filaments_come():
    """The truth's fanout_gap_mm is the closest approach of two surfaces anywhere: never above the
    packing's in the helix, nor above what the true centres show (in-plane distances bound 3D ones)."""
    vol, truth = make_tube_phantom(n_filaments=16, bundle_twist_deg=440.0, cnr=None, voxel_size_mm=0.3, rng=8)
    h = truth.voxel_size_mm[0]
    seen = np.inf
    for z, g in truth.centres.groupby("z"):
        yx = g[["y", "x"]].to_numpy() * h
        if len(g) > 1:
            seen = min(seen, np.hypot(*(yx[:, None] - yx[None]).transpose(2, 0, 1))[np.triu_indices(len(g), 1)].min())
    assert truth.fanout_gap_mm <= truth.min_separation_mm + 0.05
    assert truth.fanout_gap_mm <= seen - 2.5 + 0.05
    # the fan-outs bend around each other: surfaces pressed together (-0.28 mm here), never passing
    # through each other as straight lines from a jammed bundle do (-2.4 mm at worst in the validation sets)
    assert truth.fanout_gap_mm > -0.15 * 2.5


@pytest.mark.slow
def test_a_filament_left_out_is_unexplained_and_flagged(tight16):
    """Tracking 15 of 16 filaments leaves one section of filament uncovered in every slice."""
    vol, truth, _ = tight16
    result = quiet(track_volume, vol[:120], truth.voxel_size_mm, n_filaments=15, diameter_mm=2.5)
    assert "model_residual" in result.flags
    assert result.slices.unexplained.median() > 0.75


def _vanishing_filament():
    """Four filaments, of which filament 0 vanishes from slice 150 on (as if a tracker had lost it)."""
    vol, truth = make_phantom(n_filaments=4, theta_deg=720, voxel_size_mm=0.25, cnr=8.0, rng=0)
    vol = vol.copy()
    rows = truth.centres[(truth.centres.filament == 0) & (truth.centres.z >= 150)]
    background = np.median(vol[0])
    yy, xx = np.ogrid[:vol.shape[1], :vol.shape[2]]
    for z, y, x in rows[["z", "y", "x"]].to_numpy():
        vol[int(z)][(yy - y) ** 2 + (xx - x) ** 2 <= 7.5**2] = background
    return vol, truth


def test_a_track_that_stops_inside_the_image_is_lost_not_complete():
    vol, truth = _vanishing_filament()
    result = quiet(track_volume, vol, truth.voxel_size_mm, n_filaments=4, diameter_mm=2.5)
    assert "tracks_incomplete" in result.flags and "filaments_lost" in result.flags
    q = result.quality.set_index("filament")
    lost = q[(q.end_low == "lost") | (q.end_high == "lost")]
    assert len(lost) == 1 and lost.coverage.iloc[0] < 0.8 < lost.fraction_detected.iloc[0]


def test_fanouts_leaving_the_image_end_at_the_field_of_view():
    vol, truth = make_phantom(n_filaments=4, theta_deg=720, voxel_size_mm=0.25, cnr=8.0, crop_fraction=0.7, rng=0)
    result = quiet(track_volume, vol, truth.voxel_size_mm, n_filaments=4, diameter_mm=2.5)
    q = result.quality
    ends = set(q.end_low) | set(q.end_high)
    assert "left_field_of_view" in ends and "lost" not in ends
    assert "tracks_incomplete" not in result.flags and (q.coverage > 0.95).all()


def test_sections_cut_by_the_image_edge_are_fitted_not_averaged():
    """The centroid of what is left of a section the image edge cuts is pulled inside (RMS 0.73 px within
    a diameter of the edge, 4 filaments cropped to 0.7 of the field); the fit of the model to the
    visible pixels is not (0.28 px measured 2026-12-16; 0.09 px away from the edge)."""
    vol, truth = make_phantom(n_filaments=4, theta_deg=720, voxel_size_mm=0.25, cnr=8.0, crop_fraction=0.7, rng=0)
    result = quiet(track_volume, vol, truth.voxel_size_mm, n_filaments=4, diameter_mm=2.5)
    d, (ny, nx) = 10.0, vol.shape[1:]
    found = result.tracks[~result.tracks.interpolated].merge(truth.centres_outside_clamps(), on="z",
                                                           suffixes=("", "_true"))
    found["err"] = np.hypot(found.y - found.y_true, found.x - found.x_true)
    found = found[found.err < d / 2]                              # each tracked centre with its true one
    edge = np.minimum.reduce([found.y_true, found.x_true, ny - 1 - found.y_true, nx - 1 - found.x_true])
    near = found[edge < d]
    assert len(near) > 50 and np.sqrt(np.mean(near.err**2)) < 0.45
    assert "unexplained_blobs" not in result.flags and "model_residual" not in result.flags


@pytest.mark.slow
def test_planning_holds_for_a_tight_crop():
    """A bundle filling most of a tightly cropped slice: bimodal levels, no clamp, a diameter from the
    packing's distance map when nothing is isolated."""
    vol, truth = make_tube_phantom(n_filaments=12, bundle_twist_deg=200.0, cnr=8.0, fov_radius_mm=4.0, z_range_mm=(-8, 8),
                                   rng=3)
    plan = plan_segmentation(vol, truth.voxel_size_mm, n_filaments=12, diameter_mm=2.5)
    assert not plan.clamp_slices_sampled
    assert 14000 < plan.threshold < 26000        # between background (10000) and filament (30000)
    guessed = plan_segmentation(vol, truth.voxel_size_mm)   # a rough guess, and said to be one
    # the distance map's ridges run wide where sections merge: 1.29-1.36 d measured on this crop (2026-12-16)
    assert guessed.diameter_px == pytest.approx(2.5 / 0.21, rel=0.4)
    assert any("distance map" in note for note in guessed.notes)


@pytest.mark.slow
def test_a_given_threshold_is_used_where_no_level_is_sure():
    """A dense, blurred, low-contrast crop (CNR 1.5) leaves no pixel surely brighter than the noise: the
    automatic planning says so and asks for a threshold; given one, it plans with it."""
    vol, truth = make_tube_phantom(n_filaments=12, bundle_twist_deg=200.0, cnr=1.5, fov_radius_mm=4.0, z_range_mm=(-8, 8),
                                   rng=3)
    vol = ndimage.gaussian_filter(vol.astype(np.float32), (0, 1.5, 1.5))
    with pytest.raises(ValueError, match="give a threshold"):
        plan_segmentation(vol, truth.voxel_size_mm, diameter_mm=2.5)
    assert plan_segmentation(vol, truth.voxel_size_mm, diameter_mm=2.5, threshold=20000).threshold == 20000


@pytest.mark.slow
def test_analyze_refuses_incomplete_tracks(tmp_path, capsys):
    vol, truth = _vanishing_filament()
    path = tmp_path / "cut.tif"
    write_volume(path, vol, truth.voxel_size_mm)
    out = tmp_path / "res"
    assert main(["analyze", str(path), "--filaments", "4", "--diameter", "2.5", "--out", str(out),
                 "--no-render"]) == 1
    err = capsys.readouterr().err
    assert "tracks_incomplete" in err and "ctbundle: warning: tracks end inside the image" in err
    assert sorted(p.name for p in out.iterdir()) == [".ctbundle", "cross_sections.csv", "quality.csv", "slices.csv",
                                                     "tracking.json", "tracks.csv", "worst_slice.npz"]
    out2 = tmp_path / "res2"
    assert main(["analyze", str(path), "--filaments", "4", "--diameter", "2.5", "--out", str(out2),
                 "--no-render", "--allow-incomplete"]) == 0
    assert (out2 / "summary.json").exists()


def test_random_cases_are_reproducible_and_within_their_ranges():
    a, b = random_cases(40, seed=7), random_cases(40, seed=7)
    assert a == b and random_cases(40, seed=8) != a
    assert any("roi_margin_mm" in dict(c.kwargs) for c in a)  # scans of the bundle's middle among them
    # without soft contacts: the set drawn until 2026-12-21, the same draws but for the contacts and views
    rigid = random_cases(40, seed=7, soft_contacts=False)
    assert not any({"compression", "roi_margin_mm"} & set(dict(c.kwargs)) for c in rigid)
    assert [c.n_filaments for c in rigid[:1]] == [a[0].n_filaments]
    assert {c.generator for c in a} == {"paper", "tube"}
    for case in a:
        kw = dict(case.kwargs)
        assert RANDOM_RANGES["n_filaments"][0] <= kw["n_filaments"] <= RANDOM_RANGES["n_filaments"][1]
        assert RANDOM_RANGES["cnr"][0] <= kw["cnr"] <= RANDOM_RANGES["cnr"][1]
        assert 0 <= kw["tilt_deg"] <= 5 and 0 <= kw["migration_amplitude_mm"] <= 0.3
        assert 0 <= kw["compression"] <= 0.08
        assert "crop_fraction" not in kw or "roi_margin_mm" not in kw
