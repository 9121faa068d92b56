"""Dense fibre packings (ctbundle.track): phantoms with truth, random draws, and a measured volume."""


import numpy as np
import pytest
import tifffile

from ctbundle.cli import main
from ctbundle.track import track_packing
from ctbundle.track._packing import _occupancy
from ctbundle.phantoms import PackingPhantomParams, make_packing_phantom
from ctbundle.track import track_volume
from ctbundle.validation import PACKING_TARGETS, fibres_staying_inside, run_packing_cases, score_packing

from common import SAMPLES

MEASURED = SAMPLES / "measured" / "qim3d_fibres_ply.tif"
FAILURES = ("tracks_incomplete", "filaments_lost", "model_residual")


@pytest.fixture(scope="module")
def touching():
    """Fibres packed as densely as random addition allows (gap 0: neighbours may touch), d = 6 voxels,
    at a contrast of 2.5 noise deviations, tilted 6 deg."""
    return make_packing_phantom(rng=11, cnr=2.5, gap=0.0, fill_attempts=60, tilt_deg=6.0)


@pytest.fixture(scope="module")
def measured():
    volume = tifffile.imread(MEASURED)
    with pytest.warns(UserWarning) as record:
        result = track_volume(volume, (0.001, 0.001, 0.001))
    assert any("tracked as a dense packing" in str(w.message) for w in record)
    return volume, result


def test_packing_phantom_keeps_its_fibres_apart_and_inside_the_truth(touching):
    volume, truth = touching
    p = PackingPhantomParams()
    assert volume.shape == p.shape and volume.dtype == np.float32
    nz, ny, nx = volume.shape
    assert truth.y.between(0, ny - 1).all() and truth.x.between(0, nx - 1).all()
    for z in (0, nz // 2, nz - 1):
        c = truth[truth.z == z][["y", "x"]].to_numpy()
        gaps = np.hypot(*(c[:, None, :] - c[None, :, :]).transpose(2, 0, 1))
        np.fill_diagonal(gaps, np.inf)
        assert gaps.min() >= 0.9 * 6.0 * 0.9  # d (1 + gap) between the smallest diameters (0.9 d)
    # dense: random sequential addition jams with the median nearest neighbour 1.18 d away (7.09 px)
    c = truth[truth.z == nz // 2][["y", "x"]].to_numpy()
    gaps = np.hypot(*(c[:, None, :] - c[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(gaps, np.inf)
    assert np.median(gaps.min(axis=1)) < 1.25 * 6.0


def test_touching_fibres_at_low_contrast_are_tracked_and_explained(touching):
    volume, truth = touching
    with pytest.warns(UserWarning):
        result = track_volume(volume, (1.0, 1.0, 1.0))  # auto: nothing surely brighter than the median
    assert result.mode == "packing"
    score = score_packing(result.tracks, truth, volume.shape, 6.0)
    target = PACKING_TARGETS["low"]  # cnr 2.5; measured 2026-12-16: recall 1.0, RMS 0.19 px, 53 of 53 inside
    assert score["recall"] >= 0.99 and score["rms_px"] <= 0.3 and score["switches"] == 0
    assert score["recall"] >= target["recall"] and score["inside"] == 1.0 and score["n_inside"] >= 40
    # the diameter is learned (fitted to the sections: 5.9 px measured), the model explains the voxels
    assert result.plan.diameter_px == pytest.approx(6.0, rel=0.15)
    assert result.slices.residual.median() < 1.3
    assert not set(FAILURES) & set(result.flags)
    # the tables keep the columns of the bundle tracker; the sections' tilt is the fibres' (6 deg)
    assert {"z", "y", "x", "filament", "tilt_deg", "area"} <= set(result.cross_sections.columns)
    assert result.cross_sections[result.cross_sections.filament >= 0].tilt_deg.median() == pytest.approx(6.0, abs=0.5)
    assert {"end_low", "end_high", "coverage", "residual_median"} <= set(result.quality.columns)


@pytest.mark.slow
def test_random_packings_meet_their_targets():
    # four draws from validate.PACKING_RANGES (d 4-12 voxels, CNR 2-6, tilt 0-12 deg, clearance,
    # density, waviness, point-spread function); the 50-case run is in docs/validation_packing.csv
    table = run_packing_cases(4, seed=7)
    assert table.meets.all(), table[["case", "diameter_px", "cnr", "tilt_deg", "recall", "rms_px", "switches",
                                     "inside", "flags"]].to_string()


def test_a_fibre_missing_from_the_data_is_flagged(touching):
    volume, truth = touching
    volume = volume.copy()
    rng = np.random.default_rng(0)
    nz, ny, nx = volume.shape
    inner = truth[(truth.y.between(15, ny - 16)) & (truth.x.between(15, nx - 16))]
    fibre = inner.filament.value_counts().index[0]
    rows = truth[(truth.filament == fibre) & truth.z.between(40, 60)]
    yy, xx = np.mgrid[0:ny, 0:nx]
    for z, y, x in rows[["z", "y", "x"]].to_numpy():
        disc = np.hypot(yy - y, xx - x) <= 3.5
        volume[int(z)][disc] = 0.2 + rng.normal(0, 0.6 / 2.5, disc.sum())  # matrix where the fibre was
    with pytest.warns(UserWarning):
        result = track_packing(volume, (1.0, 1.0, 1.0), diameter_mm=6.0)
    # the track is either broken there (lost ends) or bridged across matrix (sections off the fibres)
    assert {"tracks_incomplete", "model_residual"} & set(result.flags)
    flagged = result.slices[result.slices.poor_fit].z
    assert "tracks_incomplete" in result.flags or flagged.between(38, 62).any()


def test_the_tiled_model_equals_the_kernel():
    from ctbundle.track import _kernels

    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[0:90, 0:70]
    pts = np.column_stack([yy.ravel(), xx.ravel()]).astype(float)
    centres = rng.uniform(0, 90, (120, 2))
    slopes = rng.normal(0, 0.2, (120, 2))
    data = rng.normal(0.5, 0.3, len(pts))
    for n in (120, 6):  # everywhere, and in one corner (tiles that no section reaches)
        c = centres[:n] if n == 120 else rng.uniform(0, 12, (n, 2))
        whole = _kernels.union_occupancy(pts, data, c, slopes[:n], np.zeros((n, 2)), 3.0, np.ones(2), 1.0)
        tiled = _occupancy(pts, data, c, slopes[:n], 3.0, np.ones(2), 1.0, tile=16)
        for a, b in zip(whole, tiled):
            np.testing.assert_allclose(a, b, atol=1e-12)


def test_fibres_in_the_slice_plane_are_refused():
    volume, _ = make_packing_phantom(rng=2, shape=(40, 48, 48), cnr=5.0)
    with pytest.raises(ValueError, match="reslice"):
        track_packing(np.ascontiguousarray(volume.transpose(2, 1, 0)), (1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="mode must be"):
        track_volume(volume, (1.0, 1.0, 1.0), mode="fibres")
    with pytest.raises(ValueError, match="applies to bundles"):
        track_volume(volume, (1.0, 1.0, 1.0), mode="packing", n_filaments=12)


def test_noise_is_no_packing():
    # noise alone: the filter's maxima and minima differ by 3-4 of its noise deviations (5.2-5.6 where
    # neighbouring slices share noise, as reconstructions do), fibres by 44 or more
    noise = np.random.default_rng(3).normal(100.0, 10.0, (61, 48, 48)).astype(np.float32)
    with pytest.raises(ValueError, match="no fibres|slice plane"):
        track_packing(noise[1:], (1.0, 1.0, 1.0))
    shared = noise[1:] + 0.6 * noise[:-1]  # smoothest along z: the structure tensor does not refuse it
    with pytest.raises(ValueError, match="no fibres"):
        track_packing(shared, (1.0, 1.0, 1.0))


# -- a measured volume: no truth, so what can be checked without one ---------------------------------------


def test_measured_fibres_are_tracked_end_to_end(measured):
    volume, result = measured
    assert result.mode == "packing"
    q = result.quality.set_index("filament")
    d = result.plan.diameter_px
    assert 4.5 < d < 6.5  # fitted: 5.31 px (2026-12-16); neighbouring centres lie 5.5 px apart
    inside = fibres_staying_inside(result.tracks, volume.shape, d)
    end_to_end = [f for f in inside if q.end_low[f] == "volume" and q.end_high[f] == "volume"]
    # measured 2026-12-16: 42 of 42 fibres that stay inside; about 100 fibres cross each slice
    assert len(inside) >= 35
    assert len(end_to_end) >= 0.95 * len(inside)
    assert result.slices.n_sections.median() >= 80
    # steps between slices are those of nearly straight fibres (3 deg from z: 0.05 px per slice)
    steps = result.tracks.groupby("filament")[["y", "x"]].diff().dropna()
    assert np.percentile(np.hypot(steps.y, steps.x), 99) < 0.15 * d
    assert q.largest_jump_px.max() < 0.4 * d
    # the model of the tracked sections explains the voxels to within twice the noise (1.66 measured)
    assert result.slices.residual.median() < 2.0
    assert result.slices.residual.max() < 3.0
    lost = q[(q.end_low == "lost") | (q.end_high == "lost")]
    assert len(lost) <= 0.05 * len(q)


def test_the_command_line_tracks_a_packing_and_analyze_refuses_it(tmp_path, capsys):
    code = main(["track", str(MEASURED), "--out", str(tmp_path / "t"), "--voxel-size", "0.001"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "fibres of a dense packing" in out and (tmp_path / "t" / "tracks.csv").exists()
    code = main(["analyze", str(MEASURED), "--out", str(tmp_path / "a"), "--voxel-size", "0.001"])
    out, err = capsys.readouterr()
    assert code == 2
    last = err.strip().splitlines()[-1]
    assert last.startswith("ctbundle: error: ") and "qim3d_fibres_ply.tif: the volume is a dense packing" in last
    assert not (tmp_path / "a" / "summary.json").exists()
