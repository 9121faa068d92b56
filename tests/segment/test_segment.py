"""Per-slice segmentation and the fit that splits merged blobs."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from ctbundle.phantoms import draw_tubes
from ctbundle.segment import HALO_PX, SegmentationPlan, segment_slice
from ctbundle.segment._slices import _fill_holes
from ctbundle.track._sections import _fit_union, _metric, _metrics_of, _partition, _slopes_of


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.3, 0.7))
def test_fill_holes_matches_scipy(seed, level):
    rng = np.random.default_rng(seed)
    mask = ndimage.gaussian_filter(rng.random((30, 41)), 1.2) > level
    assert np.array_equal(_fill_holes(mask), ndimage.binary_fill_holes(mask))


def _sections_image(sections, shape=(120, 120), d=12.0, blur_px=1.0):
    """Occupancy image of oblique sections (y, x, ty, tx, tz) drawn like the phantom, blurred."""
    volume = np.zeros((1, *shape), np.float32)
    # each section is the cut of a straight cylinder through (0, y, x) along the unit tangent (tz, ty, tx)
    t = np.linspace(-3 * d, 3 * d, 1201)[:, None]
    world = [np.array([0.0, y, x]) + t * np.array([tz, ty, tx]) for y, x, ty, tx, tz in sections]
    draw_tubes(volume, world, d, (1.0, 1.0, 1.0), progress=False)
    return ndimage.gaussian_filter(volume[0], blur_px)


def _plan(shape, d=12.0):
    return SegmentationPlan(threshold=0.5, background=0.0, foreground=1.0, denoise="gaussian", sigma_px=1.0,
                            roi=(0, shape[0], 0, shape[1]), diameter_px=d, min_area_px=5.0, clamp_area_px=1e9)


def test_halo_holds_the_background_next_to_one_blob():
    image = _sections_image([(40, 40, 0, 0, 1), (40, 58, 0, 0, 1), (90, 80, 0, 0, 1)])
    blobs = segment_slice(image, 0, _plan(image.shape))
    assert blobs.n_blobs == 3
    inside = np.zeros(image.shape, bool)
    inside[tuple(blobs.coords.T)] = True
    for b in range(blobs.n_blobs):
        hc, hw = blobs.halo(b)
        assert len(hc) > 0 and not inside[tuple(hc.T)].any()
        own = blobs.blob(b)[0]
        others = np.delete(blobs.coords, np.arange(blobs.starts[b], blobs.starts[b + 1]), axis=0)
        # chessboard distance to the own blob <= HALO_PX, to any other blob > HALO_PX
        cheb = lambda a, p: np.abs(a[:, None, :] - p[None, :, :]).max(axis=2).min(axis=1)  # noqa: E731
        assert cheb(hc, own).max() <= HALO_PX
        assert cheb(hc, others).min() > HALO_PX
        smooth = ndimage.gaussian_filter(image, 1.0, mode="nearest")  # the plan's denoising
        np.testing.assert_allclose(hw, smooth[tuple(hc.T)], atol=1e-5)  # unclipped occupancy


@pytest.mark.parametrize("angle_deg", [0.0, 30.0])
def test_union_fit_splits_overlapping_oblique_sections(angle_deg):
    """Two 70-deg oblique sections overlapping end to end: the Voronoi partition is biased by pixels,
    the union fit (with the halo below the threshold) finds both centres to a fraction of a pixel."""
    tilt = math.radians(70.0)
    spacing = (1.0, 1.0, 1.0)
    sections, velocities = [], []
    for k, (y, x) in enumerate([(60.0, 45.3), (63.7, 70.6)]):
        phi = math.radians(angle_deg * k)
        ty, tx = math.sin(tilt) * math.sin(phi), math.sin(tilt) * math.cos(phi)
        sections.append((y, x, ty, tx, math.cos(tilt)))
        velocities.append((ty / math.cos(tilt), tx / math.cos(tilt)))  # px per slice
    image = _sections_image(sections)
    blobs = segment_slice(image, 0, _plan(image.shape))
    assert blobs.n_blobs == 1  # merged
    true = np.array([s[:2] for s in sections])
    metrics = np.array([_metric(v, 12.0, spacing) for v in velocities])
    coords, weights = blobs.blob(0)
    start = true + np.array([[1.0, -0.8], [-0.7, 1.1]])
    centres, _ = _partition(coords, weights, start, metrics, spacing[1:])
    hc, hw = blobs.halo(0)
    slopes = _slopes_of(metrics, 6.0)
    np.testing.assert_allclose(_metrics_of(slopes, 6.0), metrics, atol=1e-12)
    fitted, _ = _fit_union(np.vstack([coords, hc]), np.concatenate([weights, hw]), centres, slopes, 6.0,
                           spacing[1:], edge_px=1.0)
    error = np.hypot(*(fitted - true).T)
    assert error.max() < 0.25, error
    assert error.max() < np.hypot(*(centres - true).T).max()


def test_union_fit_corrects_a_lagging_section_shape():
    """Where a filament bends, the slope its motion implies lags: a section drawn at 60 deg, predicted
    at 68 deg (too long by a third), next to a neighbour. With its shape fitted the centres stay within
    0.3 pixel (0.25 measured: the fitted union 1 - prod(1 - E_i) leaves a shallow seam where the
    drawn occupancies add up to 1 along the contact); with the shape held, the wrong length biases them."""
    spacing = (1.0, 1.0, 1.0)
    true_tilts, pred_tilts = np.radians([60.0, 66.0]), np.radians([68.0, 66.0])
    centres_true = np.array([[60.0, 48.0], [64.0, 70.0]])
    directions = np.radians([10.0, -20.0])
    sections, slopes_true, slopes_pred = [], [], []
    for (y, x), t, tp, phi in zip(centres_true, true_tilts, pred_tilts, directions):
        u = np.array([math.sin(phi), math.cos(phi)])
        sections.append((y, x, math.sin(t) * u[0], math.sin(t) * u[1], math.cos(t)))
        slopes_true.append(math.tan(t) * u)
        slopes_pred.append(math.tan(tp) * u)
    image = _sections_image(sections)
    blobs = segment_slice(image, 0, _plan(image.shape))
    assert blobs.n_blobs == 1
    coords, weights = blobs.blob(0)
    hc, hw = blobs.halo(0)
    pts, w = np.vstack([coords, hc]), np.concatenate([weights, hw])
    start = centres_true + np.array([[0.6, -0.5], [-0.4, 0.5]])
    fitted, slopes = _fit_union(pts, w, start, np.array(slopes_pred), 6.0, spacing[1:], edge_px=1.0,
                                iterations=10)
    held, _ = _fit_union(pts, w, start, np.array(slopes_pred), 6.0, spacing[1:], edge_px=1.0, fit_shape=False,
                         iterations=10)
    error = np.hypot(*(fitted - centres_true).T)
    assert error.max() < 0.3, error
    assert error.max() < np.hypot(*(held - centres_true).T).max()
    length = np.hypot(*slopes.T)
    assert abs(length[0] - math.tan(true_tilts[0])) < 0.5 * abs(math.tan(pred_tilts[0]) - math.tan(true_tilts[0]))


def test_ring_artefacts_are_estimated_and_removed():
    """Rings concentric about the image centre, the same in every slice, at 20% of the contrast: the plan
    recovers them from the background (correlation > 0.95) and segmentation subtracts them."""
    from ctbundle.phantoms import ring_image
    from ctbundle.segment import plan_segmentation

    rng = np.random.default_rng(5)
    shape = (120, 120)
    rings = 0.2 * ring_image(shape, rng)
    sections = [(30 + 60 * (k % 2), 30 + 20 * k, 0.0, 0.0, 1.0) for k in range(4)]
    base = _sections_image(sections, shape=shape, blur_px=0.5)
    volume = np.stack([base + rings + 0.05 * rng.standard_normal(shape) for _ in range(30)]).astype(np.float32)
    plan = plan_segmentation(volume, (0.2, 0.2, 0.2), diameter_mm=12 * 0.2)
    assert plan.rings is not None
    truth = ndimage.gaussian_filter(rings, 1.0, mode="nearest")   # the plan works on denoised slices
    inside = np.hypot(*np.mgrid[:120, :120] - 59.5) < 55
    estimate, truth = plan.rings[inside], truth[inside]
    assert np.corrcoef(estimate, truth)[0, 1] > 0.95
    assert np.std(estimate - truth) < 0.3 * np.std(truth)
