"""Wide sections (d >= 32 px) are tracked on binned slices and given back in the volume's voxels."""

import numpy as np
import pytest
from scipy import ndimage

from ctbundle.track import track_volume
from ctbundle.track._binning import BinnedSlices, bin_factor, binned_spacing
from ctbundle.phantoms import make_tube_phantom
from ctbundle.validation import score_tracks

from common import quiet

ZOOM = 4  # a 0.25 mm phantom seen at 0.0625 mm in plane: d = 40 px


def test_binned_slices_average_bins():
    volume = np.arange(2 * 5 * 7, dtype=np.uint16).reshape(2, 5, 7)
    view = BinnedSlices(volume, 2)
    assert view.shape == (2, 3, 4) and view.dtype == np.float32
    assert view[1][0, 0] == pytest.approx(volume[1, :2, :2].mean())
    assert view[0][2, 3] == pytest.approx(volume[0, 4, 6])          # the odd corner: a bin of one pixel
    assert view[0][2, 1] == pytest.approx(volume[0, 4, 2:4].mean())  # the odd edge row: its own pixels
    with pytest.raises(TypeError, match="one slice at a time"):
        view[0:2]
    assert [bin_factor(d) for d in (12, 31.9, 32, 40, 47.9, 48)] == [1, 1, 2, 2, 2, 3]
    assert binned_spacing((0.1, 0.05, 0.06), 2) == (0.1, 0.1, 0.12)


@pytest.fixture(scope="module")
def wide():
    """A scan of a bundle's middle (n = 8 pressed 5% of d into each other) seen at 4 x the in-plane
    resolution by linear interpolation: a second way to make a volume of wide sections, d = 40 px."""
    vol, truth = quiet(make_tube_phantom, n_filaments=8, bundle_twist_deg=900.0, compression=0.05, roi_margin_mm=1.25,
                       voxel_size_mm=0.25, cnr=8.0, tilt_deg=2.0, rng=4)
    vol = vol[:160]
    fine = ndimage.zoom(vol.astype(np.float32), (1, ZOOM, ZOOM), order=1, grid_mode=True, mode="grid-constant",
                        cval=float(np.median(vol)))
    centres = truth.centres[truth.centres.z < 160].copy()
    centres["y"] = (centres.y + 0.5) * ZOOM - 0.5
    centres["x"] = (centres.x + 0.5) * ZOOM - 0.5
    return fine, centres, (0.25, 0.25 / ZOOM, 0.25 / ZOOM)


@pytest.fixture(scope="module")
def wide_tracked(wide):
    fine, _, spacing = wide
    return {d: quiet(track_volume, fine, spacing, n_filaments=8, diameter_mm=d) for d in (2.5, None)}


@pytest.mark.slow
@pytest.mark.parametrize("diameter_mm", [2.5, None])
def test_wide_sections_track_on_bins_in_the_volumes_voxels(wide, wide_tracked, diameter_mm):
    fine, centres, spacing = wide
    result = wide_tracked[diameter_mm]
    assert any("tracked on 2 x 2 bins" in w for w in result.warnings)
    d_px = 2.5 / spacing[1]
    # the plan is the volume's own (labels are made with it), the diameter learned within 3%
    assert result.plan.diameter_px == pytest.approx(d_px, rel=0.03)
    assert result.plan.roi[1] > fine.shape[1] * 0.9
    score = score_tracks(result.tracks, centres, d_px)
    assert score["recall"] >= 0.995 and score["switches"] == 0 and score["complete"] == 8
    # the volume holds a 10 px phantom's information: tracked at 10 px its RMS was 0.11 px (d given) and 0.13 px
    # (learned), i.e. 0.42 and 0.52 px at this scale; on the bins 0.38 and 0.44 px (2026-12-21)
    assert score["rms_px"] <= 0.015 * d_px
    # sizes in the volume's voxels: every section's minor axis is about d, its area about pi d^2 / 4 or more
    cross = result.cross_sections[result.cross_sections.filament >= 0]
    assert np.median(cross.minor) == pytest.approx(d_px, rel=0.15)
    assert np.median(cross.area) > 0.8 * np.pi * d_px**2 / 4
    assert result.slices.n_pixels.median() > 8 * 0.8 * np.pi * d_px**2 / 4
    worst = result.worst_slice
    assert worst["bin_px"] == 2 and worst["yx"].max() < fine.shape[1]
