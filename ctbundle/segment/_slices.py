"""Per-slice segmentation: denoise, threshold, fill holes, drop specks, label blobs.

A segmentation stage is a pure function of one slice: :func:`segment_slice`
returns the foreground of the slice as sparse pixels (coordinates, weights and
blob labels), which is all the tracking stage needs to split merged blobs
among the filaments it knows. Slices are independent, so
:func:`iter_segmented` runs them on all cores (threads: scipy.ndimage releases
the GIL) and yields them in order; the results do not depend on the number of
workers.

:func:`plan_segmentation` looks at an evenly spaced subsample of the volume
once, before any slice is segmented: the threshold (Otsu's, of the pixels
around what is surely brighter than the background), the background and
filament levels, the region of interest that holds the filaments (work is
cropped to it), the filament diameter when it is not given, and which sampled
slices show clamps (a disc much larger than any bundle section).
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Iterable, Iterator

import numpy as np
from scipy import ndimage
from skimage.filters import threshold_otsu

__all__ = ["NothingBrighter", "SegmentationPlan", "SliceBlobs", "plan_segmentation", "segment_slice", "iter_segmented",
           "ellipse_from_moments", "pixel_covariance", "default_workers"]


def default_workers() -> int:
    import os

    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


class NothingBrighter(ValueError):
    """No sampled slice holds anything surely brighter than the background: the median is not the
    background (a crop inside a low-contrast packing), or the volume holds no filament."""


HALO_PX = 3  # how far below-threshold pixels around a blob are kept for fitting section shapes


@dataclass(frozen=True)
class SegmentationPlan:
    """What is fixed for the whole volume before slices are segmented (voxel units).

    threshold : intensity level separating filament from background (after denoising).
    background, foreground : median levels below and above the threshold; pixel
        weights are ``(I - background) / (foreground - background)`` clipped to [0, 1].
    denoise, sigma_px : ``"gaussian"`` (sigma in pixels) or ``"median"`` (size
        ``2 * round(sigma_px) + 1``), or ``"none"``.
    roi : ``(y0, y1, x0, x1)``, the part of every slice that is segmented.
    diameter_px : filament diameter in pixels (the minor axis of any oblique section).
    min_area_px : blobs smaller than this are specks and dropped.
    clamp_area_px : a blob larger than this marks a slice that shows a clamp.
    clamp_slices_sampled : sampled slices that showed a clamp.
    rings : ring artefacts (an image) subtracted from every denoised slice, or None.
    noise : standard deviation of the denoised background, in occupancy units (the scale of the
        model residual).
    notes : what the planning had to guess, for the run's warnings.
    diameter_source : ``"given"``, ``"isolated"`` (the median minor axis of clean single sections),
        ``"ridges"`` (a packing's distance map: a rough guess) or ``"fused fit"`` (the model fit of a fused
        bundle's sections, :mod:`ctbundle.track._diameter`).
    """

    threshold: float
    background: float
    foreground: float
    denoise: str
    sigma_px: float
    roi: tuple[int, int, int, int]
    diameter_px: float
    min_area_px: float
    clamp_area_px: float
    clamp_slices_sampled: tuple[int, ...] = ()
    rings: np.ndarray | None = field(default=None, repr=False, compare=False)
    noise: float = float("nan")
    notes: tuple[str, ...] = ()
    diameter_source: str = "given"

    @property
    def single_area_px(self) -> float:
        """Area of an untilted section, pi d^2 / 4 (pixels)."""
        return math.pi * self.diameter_px**2 / 4.0


@dataclass(frozen=True)
class SliceBlobs:
    """The segmented foreground of one slice (full-slice pixel coordinates).

    coords : (P, 2) int32 ``y, x`` of every foreground pixel, sorted by blob label.
    weights : (P,) float32, occupancy estimate of each pixel in [0, 1].
    levels : (P,) float32, the same before clipping (noise and all: what a model is compared with).
    labels : (P,) int32 blob label, 0 .. n_blobs - 1.
    starts : (n_blobs + 1,) index of each blob's first pixel in ``coords``.
    clamp : the slice shows a clamp (a blob larger than ``plan.clamp_area_px``).
    blank : the slice is constant over the region of interest (a detector dropout, or the padding a
        reconstruction writes beyond the measured slices): nothing was measured there, and it holds no blob.
    halo_coords, halo_weights, halo_starts : the background pixels within
        ``HALO_PX`` (chessboard distance) of exactly one blob, sorted by that blob, with
        their unclipped occupancy: a section's blurred edge reaches below the threshold,
        and a fit of its shape that saw only the thresholded pixels would be biased.
    """

    z: int
    coords: np.ndarray
    weights: np.ndarray
    levels: np.ndarray
    labels: np.ndarray
    starts: np.ndarray
    clamp: bool
    largest_area_px: int
    halo_coords: np.ndarray | None = None
    halo_weights: np.ndarray | None = None
    halo_starts: np.ndarray | None = None
    blank: bool = False

    @property
    def n_blobs(self) -> int:
        return len(self.starts) - 1

    @property
    def areas(self) -> np.ndarray:
        return np.diff(self.starts)

    def blob(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        s, e = self.starts[b], self.starts[b + 1]
        return self.coords[s:e], self.weights[s:e]

    @property
    def halo_labels(self) -> np.ndarray:
        """The blob label of every halo pixel (empty without a halo)."""
        if self.halo_starts is None:
            return np.zeros(0, np.int64)
        return np.repeat(np.arange(self.n_blobs), np.diff(self.halo_starts))

    def halo(self, b: int) -> tuple[np.ndarray, np.ndarray]:
        if self.halo_starts is None:
            return np.zeros((0, 2), np.int32), np.zeros(0, np.float32)
        s, e = self.halo_starts[b], self.halo_starts[b + 1]
        return self.halo_coords[s:e], self.halo_weights[s:e]


def denoise_slice(image: np.ndarray, method: str, sigma_px: float) -> np.ndarray:
    image = np.asarray(image, dtype=np.float32)
    if method == "gaussian" and sigma_px > 0:
        return ndimage.gaussian_filter(image, sigma_px, mode="nearest")
    if method == "median" and sigma_px > 0:
        return ndimage.median_filter(image, size=2 * int(round(sigma_px)) + 1, mode="nearest")
    if method in ("gaussian", "median", "none"):
        return image
    raise ValueError(f"denoise must be 'gaussian', 'median' or 'none', got {method!r}")


# a slice whose values vary by less than this share of the filament contrast (or of the sample's spread) is
# constant: no reconstructed slice is that flat (its noise alone is a few percent of the contrast)
_BLANK_SPREAD = 1e-3


def _is_blank(image: np.ndarray, scale: float) -> bool:
    """Whether ``image`` is constant: its values span no more than ``_BLANK_SPREAD`` of ``scale``."""
    if not image.size:
        return True
    return bool(float(image.max()) - float(image.min()) <= _BLANK_SPREAD * abs(scale))  # bool images too


def _blank_slice(z: int) -> "SliceBlobs":
    """The segmentation of a constant slice: no blob, and ``blank``."""
    return SliceBlobs(z=int(z), coords=np.zeros((0, 2), np.int32), weights=np.zeros(0, np.float32),
                      levels=np.zeros(0, np.float32), labels=np.zeros(0, np.int32), starts=np.zeros(1, np.int64),
                      clamp=False, largest_area_px=0, halo_coords=np.zeros((0, 2), np.int32),
                      halo_weights=np.zeros(0, np.float32), halo_starts=np.zeros(1, np.int64), blank=True)


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """``ndimage.binary_fill_holes`` by one labelling of the background (several times faster)."""
    background, n = ndimage.label(~mask)
    if n == 0:
        return mask
    edge = np.unique(np.concatenate([background[0], background[-1], background[:, 0], background[:, -1]]))
    hole = np.ones(n + 1, bool)
    hole[edge] = False
    hole[0] = False
    return mask | hole[background]


def _foreground(smooth: np.ndarray, threshold: float, min_area_px: float):
    """Mask with holes filled and specks dropped, and its blob labels (0 = background)."""
    mask = _fill_holes(smooth > threshold)
    labels, n = ndimage.label(mask)
    if n:
        areas = np.bincount(labels.ravel(), minlength=n + 1)
        keep = areas >= min_area_px
        keep[0] = False
        if not keep[1:].all():
            relabel = np.zeros(n + 1, np.int32)
            relabel[keep] = np.arange(1, int(keep.sum()) + 1)
            labels = relabel[labels]
            n = int(keep.sum())
    return labels, n


def segment_slice(image: np.ndarray, z: int, plan: SegmentationPlan) -> SliceBlobs:
    """Segment one slice inside the plan's region of interest.

    Parameters
    ----------
    image : 2D array
        The whole slice ``z`` (only ``plan.roi`` of it is used).
    z : int
        Its slice index.
    plan : SegmentationPlan

    Returns
    -------
    SliceBlobs
    """
    y0, y1, x0, x1 = plan.roi
    crop = np.asarray(image)[y0:y1, x0:x1]
    if crop.dtype.kind == "f" and not np.isfinite(crop).all():
        # the plan checked only its sample of slices; a NaN here would reach scipy's filters raw
        raise ValueError(f"slice {z} holds {int(np.count_nonzero(~np.isfinite(crop)))} NaN or infinite voxels; "
                         f"replace them (for example with the background level) before tracking")
    if _is_blank(crop, plan.foreground - plan.background):
        return _blank_slice(z)
    smooth = denoise_slice(crop, plan.denoise, plan.sigma_px)
    if plan.rings is not None:
        smooth -= plan.rings[y0:y1, x0:x1]
    labels, n = _foreground(smooth, plan.threshold, plan.min_area_px)
    flat = labels.ravel()
    index = np.flatnonzero(flat)
    order = np.argsort(flat[index], kind="stable")
    index = index[order]
    lab = flat[index] - 1
    ys, xs = np.divmod(index, labels.shape[1])
    coords = np.column_stack([ys + y0, xs + x0]).astype(np.int32)
    scale = plan.foreground - plan.background
    levels = ((smooth.ravel()[index] - plan.background) / scale).astype(np.float32)
    weights = np.clip(levels, 0.0, 1.0)
    starts = np.searchsorted(lab, np.arange(n + 1)).astype(np.int64)
    largest = int(np.diff(starts).max()) if n else 0
    # the halo: background pixels near exactly one blob (nearest and farthest label in the window agree)
    size = 2 * HALO_PX + 1
    near_max = ndimage.maximum_filter(labels, size=size)
    near_min = ndimage.minimum_filter(np.where(labels > 0, labels, np.iinfo(np.int32).max), size=size)
    hflat = np.flatnonzero(((labels == 0) & (near_max > 0) & (near_max == near_min)).ravel())
    hlab = near_max.ravel()[hflat]
    order = np.argsort(hlab, kind="stable")
    hflat, hlab = hflat[order], hlab[order] - 1
    hy, hx = np.divmod(hflat, labels.shape[1])
    halo_starts = np.searchsorted(hlab, np.arange(n + 1)).astype(np.int64)
    halo_weights = ((smooth.ravel()[hflat] - plan.background) / scale).astype(np.float32)
    return SliceBlobs(z=int(z), coords=coords, weights=weights, levels=levels, labels=lab.astype(np.int32),
                      starts=starts, clamp=largest > plan.clamp_area_px, largest_area_px=largest,
                      halo_coords=np.column_stack([hy + y0, hx + x0]).astype(np.int32), halo_weights=halo_weights,
                      halo_starts=halo_starts)


def iter_segmented(volume, plan: SegmentationPlan, slices: Iterable[int], *, workers: int | None = None,
                   chunk: int = 16, done: dict | None = None) -> Iterator[SliceBlobs]:
    """Segment ``slices`` of ``volume`` in order, ``workers`` slices at a time.

    Reads each slice once from the (memory-mapped or lazy) volume; at most about
    ``workers * chunk`` slices are held at once. Slices already in ``done``
    (z -> SliceBlobs) are not segmented again.
    """
    slices = list(slices)
    done = {} if done is None else done
    workers = default_workers() if workers is None else max(1, int(workers))

    def one(z):
        return done[z] if z in done else segment_slice(volume[z], z, plan)

    if workers == 1:
        for z in slices:
            yield one(z)
        return
    # a window of workers * chunk slices in flight, refilled as each is consumed: the threads segment
    # ahead while the caller tracks (scipy's filters and the compiled kernels release the GIL)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        ahead = iter(slices)
        pending = deque(pool.submit(one, z) for z in itertools.islice(ahead, workers * chunk))
        while pending:
            result = pending.popleft().result()
            for z in itertools.islice(ahead, 1):
                pending.append(pool.submit(one, z))
            yield result


def ellipse_from_moments(coords: np.ndarray, spacing=(1.0, 1.0), weights: np.ndarray | None = None) -> dict:
    """Ellipse of a set of pixels, with scikit-image's regionprops definitions.

    ``axis_major_length``, ``axis_minor_length`` (4 sqrt of the eigenvalues of
    the covariance of the pixel coordinates) and ``orientation`` (angle between
    the row axis and the major axis, radians in [-pi/2, pi/2]) are in pixels, as
    regionprops gives them. ``tilt_deg`` is the tilt of a cylinder of circular
    section implied by the ellipse, arccos(minor / major), computed in physical
    space (``spacing = (dy, dx)``) so that anisotropic pixels do not bias it, and
    ``tilt_direction_deg`` the direction of the major axis in the image plane,
    degrees from +x towards +y in [0, 180). With ``weights`` (the pixels'
    partial-volume occupancy) the tilt comes from the weighted moments, which
    are far less coarse than the binary ones at small tilts.
    """
    pts = coords.astype(np.float64)
    if len(pts) < 3:
        return dict(axis_major_length=np.nan, axis_minor_length=np.nan, orientation=np.nan, tilt_deg=np.nan,
                    tilt_direction_deg=np.nan)
    major, minor, orientation = _axes(pixel_covariance(pts))
    sy, sx = (float(v) for v in spacing)
    cov = pixel_covariance(pts, weights)
    phys = cov * np.array([[sy * sy, sy * sx], [sy * sx, sx * sx]])
    pmaj, pmin, porient = _axes(phys)
    tilt = np.degrees(np.arccos(np.clip(pmin / pmaj, 0.0, 1.0))) if pmaj > 0 else np.nan
    # orientation is measured from the row (y) axis: the major axis points along (cos o, sin o) in (y, x)
    direction = np.degrees(np.arctan2(np.cos(porient), np.sin(porient))) % 180.0
    return dict(axis_major_length=major, axis_minor_length=minor, orientation=orientation, tilt_deg=tilt,
                tilt_direction_deg=direction)


def pixel_covariance(pts: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """2 x 2 (weighted) covariance of pixel coordinates, normalised by the total weight."""
    if weights is None or not np.sum(weights) > 0:
        mean = pts.mean(axis=0)
        d = pts - mean
        return (d.T @ d) / len(pts)
    w = np.asarray(weights, np.float64)
    mean = (w @ pts) / w.sum()
    d = pts - mean
    return (d.T * w) @ d / w.sum()


def _axes(cov: np.ndarray) -> tuple[float, float, float]:
    return axes_of(cov[0, 0], cov[0, 1], cov[1, 1])


def axes_of(c_rr: float, c_rc: float, c_cc: float) -> tuple[float, float, float]:
    """regionprops' major and minor axis lengths (4 sqrt of the eigenvalues) and orientation of the
    covariance ``[[c_rr, c_rc], [c_rc, c_cc]]``."""
    half_trace = (c_rr + c_cc) / 2
    root = math.sqrt(max(0.0, ((c_rr - c_cc) / 2) ** 2 + c_rc**2))
    l1, l2 = half_trace + root, max(0.0, half_trace - root)
    orientation = 0.5 * math.atan2(2 * c_rc, c_rr - c_cc) if (c_rr != c_cc or c_rc != 0) else 0.0
    # scikit-image returns orientation in [-pi/2, pi/2] measured from the row axis
    return 4 * math.sqrt(max(l1, 0.0)), 4 * math.sqrt(l2), orientation


def _sure_level(sample, smooth, step):
    """A level surely above the background, and Otsu's threshold when the histogram is plainly bimodal.

    Filaments may fill 2% of a slice (a whole bundle in a wide field of view) or 90% (a tight crop of
    a dense packing). Otsu's threshold of the whole sample is right when both classes are well
    represented: taken when the brighter class holds 20-95% of the pixels (a tight crop) and the
    class medians lie more than 6 of the classes' pooled robust deviations apart. Where the filament
    is the majority (a crop inside a dense packing: 5% of the pixels lie 5 robust sigma below the
    median, and the brightest (99.9th percentile) not 5 above it, so the median is the filament's
    level; dark ring artefacts alone leave the filaments far brighter), the threshold is Otsu's of
    the pixels around those surely dark ones. Otherwise (filaments a few percent of the slice) the
    background is the median, and what is brighter than the median plus 5 robust sigma, and half-way
    to the filament level (the median over slices of the 99.9th percentile; ring artefacts can pass
    the first), is surely filament; the threshold is then taken from the pixels around it (see
    :func:`plan_segmentation`). Returns ``(sure, threshold or None)``.
    """
    otsu = float(threshold_otsu(sample))
    low, high = sample[sample <= otsu], sample[sample > otsu]
    if 0.2 <= len(high) / len(sample) <= 0.95:
        spread = math.sqrt(0.5 * (robust_sigma(low) ** 2 + robust_sigma(high) ** 2))
        if np.median(high) - np.median(low) > 6.0 * max(spread, 1e-12 * max(1.0, abs(otsu))):
            return otsu, otsu
    median = float(np.median(sample))
    sigma = max(robust_sigma(sample), 1e-12 * max(1.0, abs(median)))
    bright = float(np.median([np.percentile(sm[::step, ::step], 99.9) for sm in smooth]))
    if np.mean(sample < median - 5.0 * sigma) > 0.05 and bright < median + 5.0 * sigma:
        # a crop inside a dense packing: filament is the majority, the background the dark minority;
        # Otsu's threshold of the pixels around what is surely darker than the filament
        dark = [ndimage.binary_dilation(sm < median - 5.0 * sigma, iterations=4) for sm in smooth]
        near = np.concatenate([sm[d] for sm, d in zip(smooth, dark)])
        level = float(threshold_otsu(near)) if np.ptp(near) > 0 else median - 5.0 * sigma
        return level, level
    sure = median + 5.0 * sigma
    return max(sure, median + 0.5 * (bright - median)), None


def _refuse_inverted(sample, smooth) -> None:
    """Refuse a volume whose filaments are darker than their surroundings: at least 1% of the sample lies 5
    robust sigma below its median and almost none (0.1%) as far above, and those dark pixels form compact
    blobs inside the image (median solidity 0.85 or more, most not touching its edge), as sections do. The
    dark interstices of a dense packing's crop are concave and run to the edge: they pass (see
    :func:`_sure_level`). Measured on the shipped samples inverted (2026-12-21): 7-10% dark, solidity
    0.93-0.95, no blob at the edge; as shipped: nothing dark."""
    from skimage.measure import regionprops

    median = float(np.median(sample))
    sigma = max(robust_sigma(sample), 1e-12 * max(1.0, abs(median)))
    dark = float(np.mean(sample < median - 5.0 * sigma))
    if dark < 0.01 or np.mean(sample > median + 5.0 * sigma) > 0.001:
        return
    solidity, at_edge = [], []
    for sm in smooth:
        labels, _ = ndimage.label(sm < median - 5.0 * sigma)
        for p in regionprops(labels):
            if p.area >= 12:
                y0, x0, y1, x1 = p.bbox
                solidity.append(p.solidity)
                at_edge.append(y0 == 0 or x0 == 0 or y1 == sm.shape[0] or x1 == sm.shape[1])
    if solidity and np.median(solidity) >= 0.85 and np.mean(at_edge) < 0.5:
        raise ValueError(f"the filaments look darker than their surroundings (inverted contrast: {100 * dark:.1f}% "
                         f"of the sampled voxels lie far below the median level, in {len(solidity)} compact blobs, "
                         f"and none far above it); ctbundle finds filaments brighter than the background: invert "
                         f"the volume (Fiji: Edit > Invert; numpy: volume.max() - volume)")


def _lying_along(labels, n) -> tuple[str, int, float] | None:
    """The image axis (``"x"`` or ``"y"``) along which the slice's largest blob runs the whole image (90% of
    it or more) and is at least 4 times longer than wide (a filament lying in the slice, not crossing it),
    with its length (pixels) and elongation; None where it does not."""
    if not n:
        return None
    from skimage.measure import regionprops

    areas = np.bincount(labels.ravel())
    areas[0] = 0
    biggest = labels == int(np.argmax(areas))
    (p,) = regionprops(biggest.astype(np.uint8))
    y0, x0, y1, x1 = p.bbox
    elongation = p.axis_major_length / max(p.axis_minor_length, 1.0)
    if elongation < 4.0:
        return None
    for axis, extent, size in (("x", x1 - x0, labels.shape[1]), ("y", y1 - y0, labels.shape[0])):
        if extent >= 0.9 * size:
            return axis, int(extent), float(elongation)
    return None


def _refuse_lying(lying) -> None:
    """Refuse a volume whose filaments run along x or y: in two sampled slices or more the largest blob lies
    along the whole image (:func:`_lying_along`). A z slice of a bundle that runs along z crosses every
    filament: its sections are at most a few diameters long; a clamp is a disc."""
    seen = [v for v in lying if v is not None]
    if len(seen) < 2:
        return
    axis = max({"x", "y"}, key=lambda a: sum(v[0] == a for v in seen))
    along = [v for v in seen if v[0] == axis]
    order = "(2, 1, 0)" if axis == "x" else "(1, 0, 2)"
    raise ValueError(f"the filaments run along {axis}, not z: in {len(along)} sampled slices a blob lies along the "
                     f"whole image ({max(v[1] for v in along)} px along {axis}, {max(v[2] for v in along):.0f} times "
                     f"longer than wide); ctbundle follows filaments through the z slices: reslice the volume so "
                     f"that the twist axis is z (Fiji: Image > Stacks > Reslice; numpy: volume.transpose{order})")


def robust_sigma(values) -> float:
    """1.4826 times the median absolute deviation: the standard deviation of Gaussian noise."""
    return 1.4826 * float(np.median(np.abs(values - np.median(values)))) if len(values) else 0.0


def plan_segmentation(volume, voxel_size_mm, *, threshold: float | None = None, denoise: str = "gaussian",
                      sigma_px: float = 1.0, diameter_mm: float | None = None, n_filaments: int | None = None,
                      n_samples: int = 24) -> SegmentationPlan:
    """Fix threshold, levels, ring artefacts, region of interest and diameter from a subsample of slices.

    Parameters
    ----------
    volume : array-like (z, y, x)
    voxel_size_mm : (dz, dy, dx)
    threshold : float, optional
        Intensity level; default Otsu's threshold of the denoised subsample when
        its histogram is plainly bimodal (filaments fill 20-95% of it), of the
        pixels around surely dark ones where filament is the majority (a crop inside
        a dense packing), else of the pixels within 4 pixels of surely bright ones
        (brighter than the median plus 5 robust sigma and half-way to the filament
        level), excluding slices that show clamps (see :func:`_sure_level`).
    denoise : {"gaussian", "median", "none"}
    sigma_px : float
        Gaussian sigma (or median half-size) in pixels.
    diameter_mm : float, optional
        Filament diameter; default the median minor axis of the clean,
        single-filament blobs of the subsample.
    n_filaments : int, optional
        With ``diameter_mm``, bounds the area a bundle can cover, so that a bundle
        filling a tightly cropped slice is not taken for a clamp.
    n_samples : int
        Number of evenly spaced slices to look at.

    Raises
    ------
    ValueError
        If the volume is constant, or the threshold finds no filament.
    """
    _, dy, dx = voxel_size_mm
    picks, smooth = _sampled_slices(volume, denoise, sigma_px, n_samples)
    ny, nx = smooth[0].shape
    step = max(1, int(math.sqrt(ny * nx / 200_000)))
    sample = np.concatenate([s[::step, ::step].ravel() for s in smooth])
    if threshold is None:
        _refuse_inverted(sample, smooth)
    sure, bimodal = _sure_level(sample, smooth, step) if threshold is None else (float(threshold), None)
    clamp, clamp_area = _clamp_slices(smooth, sure, n_filaments, diameter_mm, (dy, dx))
    if threshold is not None:
        level = float(threshold)
    elif bimodal is not None:
        level = bimodal
    else:
        level = _level_near_bright(smooth, clamp, sure, sample)
    kept = np.concatenate([sm[::step, ::step].ravel() for sm, c in zip(smooth, clamp) if not c] or [sample])
    below, above = kept[kept <= level], kept[kept > level]
    if len(above) == 0 or len(below) == 0:
        raise ValueError(f"the threshold {level:.6g} leaves no background or no filament; give another threshold")
    background, foreground = float(np.median(below)), float(np.median(above))
    # the noise of the denoised image in occupancy units, from the background's robust spread
    noise = robust_sigma(below) / max(foreground - background, 1e-12)
    rings = _ring_profile(smooth, clamp, level, background)
    if rings is not None:
        smooth = [sm - rings for sm in smooth]
    without_clamps = [sm for sm, c in zip(smooth, clamp) if not c]
    labelled = [_foreground(sm, level, 4)[0] for sm in without_clamps]
    diameter_px, source, notes = _diameter(without_clamps, labelled, level, diameter_mm, (dy, dx))
    roi = _region_of_interest(labelled, level, diameter_px)
    return SegmentationPlan(threshold=level, background=background, foreground=foreground, denoise=denoise,
                            sigma_px=float(sigma_px), roi=roi, diameter_px=float(diameter_px),
                            min_area_px=0.1 * math.pi * diameter_px**2 / 4.0, clamp_area_px=float(clamp_area),
                            clamp_slices_sampled=tuple(int(k) for k in picks[clamp]), rings=rings,
                            noise=float(noise), notes=tuple(notes), diameter_source=source)


def _sampled_slices(volume, denoise: str, sigma_px: float, n_samples: int):
    """``n_samples`` evenly spaced slices, denoised: their indices and images, the constant ones (a dropout,
    a reconstruction's padded ends: no level to learn) left out. Refuses NaN or infinite values and a
    constant volume."""
    nz = volume.shape[0]
    picks = np.unique(np.linspace(0, nz - 1, min(nz, n_samples)).round().astype(int))
    smooth = [denoise_slice(volume[int(k)], denoise, sigma_px) for k in picks]
    if not all(np.isfinite(sm).all() for sm in smooth):
        raise ValueError("the volume holds NaN or infinite values; replace them before segmenting")
    spreads = np.array([np.ptp(sm) for sm in smooth])
    if spreads.max() == 0:
        raise ValueError(f"the volume is constant (every sampled voxel is {float(smooth[0].flat[0]):g}); "
                         f"nothing to segment")
    measured = spreads > _BLANK_SPREAD * spreads.max()
    return picks[measured], [sm for sm, m in zip(smooth, measured) if m]


def _clamp_slices(smooth, sure: float, n_filaments, diameter_mm, spacing_yx):
    """Which sampled slices show a clamp, and the area above which a blob is one. A clamp is a disc far
    larger than any bundle section: larger than 8 times the typical largest blob (above the surely-bright
    level ``sure``), and (when n and d are known) than n oblique sections of twice the area of a
    cross-section; without them, than 5% of the slice. A bundle that fills a tightly cropped slice is not
    a clamp. Refuses a volume whose filaments lie along x or y, or with nothing brighter than the noise."""
    dy, dx = spacing_yx
    ny, nx = smooth[0].shape
    largest, lying = [], []
    for sm in smooth:
        labels, n = _foreground(sm, sure, 1)
        largest.append(np.bincount(labels.ravel())[1:].max() if n else 0)
        lying.append(_lying_along(labels, n))
    largest = np.array(largest)
    _refuse_lying(lying)
    if not (largest > 0).any():
        raise NothingBrighter("no sampled slice holds anything brighter than the background noise; "
                              "check the volume, or give a threshold")
    typical = np.median(largest[largest > 0])
    if n_filaments and diameter_mm:
        floor = 2.0 * n_filaments * math.pi * (diameter_mm / 2) ** 2 / (dy * dx)
    else:
        floor = 0.05 * ny * nx
    clamp_area = max(8.0 * typical, floor)
    return largest > clamp_area, clamp_area


def _level_near_bright(smooth, clamp, sure: float, sample) -> float:
    """Otsu's threshold of the pixels within 4 pixels of surely bright ones, in the slices without clamps
    (of the whole sample where there are none)."""
    near = [sm[ndimage.binary_dilation(sm > sure, iterations=4)] for sm, c in zip(smooth, clamp) if not c]
    near = np.concatenate(near) if near else sample
    return float(threshold_otsu(near)) if np.ptp(near) > 0 else sure


def _diameter(images, labelled, level: float, diameter_mm, spacing_yx) -> tuple[float, str, list]:
    """The filament diameter in pixels, where it came from (``given``, ``isolated``: the median minor axis
    of clean single-filament blobs of the ``labelled`` images; ``ridges``: the packing's distance map) and a
    note where it is a guess."""
    dy, dx = spacing_yx
    if diameter_mm is not None:
        return diameter_mm / math.sqrt(dy * dx), "given", []
    minors = [minor for labels in labelled for minor in _single_blob_minor_axes(labels)]
    if minors:
        return float(np.median(minors)), "isolated", []
    diameter_px = _packed_diameter(images, level)
    if diameter_px is None:
        raise ValueError("no isolated filament section found to learn the diameter from; give diameter_mm (--diameter MM)")
    return diameter_px, "ridges", [f"no isolated section to learn the diameter from: {diameter_px:.1f} px "
                                   f"({diameter_px * math.sqrt(dy * dx):.3g} mm) from the ridges of the packing's "
                                   f"distance map; give --diameter to be sure"]


def _region_of_interest(labelled, level: float, diameter_px: float) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1): the box of every blob (above ``level``) of the ``labelled`` sampled slices without
    clamps, widened by two diameters."""
    boxes = [(sl[0].start, sl[0].stop, sl[1].start, sl[1].stop)
             for labels in labelled for sl in ndimage.find_objects(labels)]
    if not boxes:
        raise ValueError(f"the threshold {level:.6g} finds no blob of a few pixels in any sampled slice; "
                         f"give a lower threshold or check the volume")
    ny, nx = labelled[0].shape
    boxes = np.array(boxes)
    margin = int(math.ceil(2 * diameter_px))
    return (max(0, int(boxes[:, 0].min()) - margin), min(ny, int(boxes[:, 1].max()) + margin),
            max(0, int(boxes[:, 2].min()) - margin), min(nx, int(boxes[:, 3].max()) + margin))


def _ring_profile(smooth, clamp, level, background):
    """Ring artefacts as an image: the mean background level at each distance from the image centre
    (half-pixel bins), over the sampled slices without clamps, minus the overall background; pixels
    within 3 pixels of anything above the threshold are left out. None where fewer than two slices
    without clamps were sampled."""
    kept = [sm for sm, c in zip(smooth, clamp) if not c]
    if len(kept) < 2:
        return None
    ny, nx = kept[0].shape
    rho = np.hypot(np.arange(ny)[:, None] - (ny - 1) / 2, np.arange(nx)[None, :] - (nx - 1) / 2)
    bins = np.round(2 * rho).astype(np.int64).ravel()
    total = np.zeros(bins.max() + 1)
    count = np.zeros(bins.max() + 1)
    for sm in kept:
        bg = ~ndimage.binary_dilation(sm > level, iterations=3).ravel()
        total += np.bincount(bins[bg], sm.ravel()[bg].astype(np.float64), len(total))
        count += np.bincount(bins[bg], minlength=len(total))
    profile = np.where(count > 0, total / np.maximum(count, 1) - background, 0.0)
    return profile[bins].reshape(ny, nx).astype(np.float32)


def _packed_diameter(smooth, level) -> float | None:
    """Filament diameter (pixels) where no section is isolated: twice the median height of the
    ridges of the foreground's distance map (its local maxima at least 3 pixels deep lie on the
    filaments' axes), plus the 0.4 pixel by which the distance to the nearest background pixel
    centre falls short of a disc's radius. A rough guess: in a tight packing the sections fill
    their contacts and it comes out up to 30% large (tight crops of the tube phantom, 2026-12);
    the run's warnings say to give the diameter. None if no ridge is found."""
    peaks = []
    for sm in smooth:
        edt = ndimage.distance_transform_edt(sm > level)
        top = (edt == ndimage.maximum_filter(edt, size=5)) & (edt >= 3)
        peaks.extend(edt[top].tolist())
    return 2.0 * (float(np.median(peaks)) + 0.4) if peaks else None


def _single_blob_minor_axes(labels: np.ndarray) -> list[float]:
    """Minor axes of blobs that look like one convex elliptical section."""
    from skimage.measure import regionprops

    out = []
    ny, nx = labels.shape
    for p in regionprops(labels):
        y0, x0, y1, x1 = p.bbox
        if p.area < 12 or p.solidity < 0.93 or y0 == 0 or x0 == 0 or y1 == ny or x1 == nx:
            continue  # too small, not convex, or cut by the image's edge
        ellipse_area = math.pi / 4 * p.axis_major_length * p.axis_minor_length
        if abs(p.area / ellipse_area - 1) < 0.1:
            out.append(p.axis_minor_length)
    if not out:
        return out
    # merged pairs are convex too, but wider: keep the narrow mode
    out = np.array(out)
    return list(out[out < 1.3 * np.percentile(out, 25)])
