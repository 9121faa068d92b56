"""The filament diameter of a fused bundle, learned from its sections (no slice shows one apart).

Where every slice shows the bundle as one bright region (a scan of its middle, soft contacts), no
isolated section gives the diameter, and the distance map's ridges of a packing come out up to 30%
large. With the count n given and the bundle's common rotation read from the image
(:mod:`ctbundle.track._twist`), two estimates follow from the sections themselves:

1. **Area.** A pixel at r from the axis belongs to an oblique section of area
   ``(pi d^2 / 4) sqrt(1 + (Omega r)^2)``, so a slice's occupancy weighted by
   ``1 / sqrt(1 + (Omega r)^2)`` is n round sections' worth: ``d = sqrt(4 W / (pi n))``
   (the median over slices spread through the volume).
2. **Model fit.** Around that estimate, the diameter whose n helical sections best explain the
   pixels of a slice (the median over three slices near the volume's middle): the start's split
   (:func:`ctbundle.track._start._split_blob`, shapes from the rotation) at the middle of the range,
   refitted at diameters 0.88-1.12 times the area's, the least misfit refined by a parabola. The
   minor axis of an oblique section is d, and the fit sees it in the blob's outline and interstices.

:func:`area_diameter` gives the first, :func:`fused_diameter` both. ``track_volume`` checks a given
``--diameter`` against the area's, and replaces a guessed one with the fit's
(:func:`ctbundle.track._volume._diameter_checked`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..segment import iter_segmented
from ._binning import bin_factor, to_bins
from ._start import _blob_counts, _split_blob
from ._twist import common_rotation, section_worth

_BLOCKS = 5            # blocks of slices spread over the volume, each giving the rotation and an area
_BLOCK_SLICES = 13     # slices in each block
_FACTORS = np.linspace(0.88, 1.12, 7)  # diameters tried by the model fit, times the area's estimate
_FIT_SLICES = 3        # blocks whose middle slice is fitted (the median of their diameters is taken); every
                       # block's for a bundle of four or fewer, whose few sections say less and cost little
_AGREEMENT = 0.9       # the slices must turn as one pattern (see track.volume._ROTATION_AGREEMENT)
_FUSED_SHARE = 0.9     # a fused slice: its largest blob holds this share of its foreground or more


@dataclass(frozen=True)
class FusedDiameter:
    """Diameters (pixels) of a fused bundle: from the weighted area and from the model fit."""

    area_px: float
    fit_px: float
    slices: tuple[int, ...]   # the slices the fit was made in (the median of their fits is taken)
    omega_rad_per_mm: float


def _blocks(volume, plan, spacing, workers):
    """(rotation, centre slice) of each block of ``_BLOCK_SLICES`` slices spread over the middle 80% of
    the volume whose slices turn as one pattern and whose centre slice is fused (one blob holds 90% of its
    foreground or more: the bundle, not its fan-outs)."""
    nz = volume.shape[0]
    half = _BLOCK_SLICES // 2
    if nz < _BLOCK_SLICES:
        return []
    centres = np.linspace(max(half, 0.1 * nz), min(nz - 1 - half, 0.9 * nz), _BLOCKS)
    centres = np.unique(centres.round().astype(int))
    out = []
    for z in centres:
        block = list(iter_segmented(volume, plan, range(z - half, z + half + 1), workers=workers))
        rotation = common_rotation(block, volume.shape[1:], spacing)
        middle = next(b for b in block if b.z == z)
        fused = middle.n_blobs and not middle.clamp and middle.areas.max() >= _FUSED_SHARE * middle.areas.sum()
        if fused and rotation is not None and rotation.agreement >= _AGREEMENT:
            out.append((rotation, middle))
    return out


def _weighted_area(blobs, rotation, spacing_yx) -> float:
    """The slice's occupancy in round sections' pixels: each pixel by 1 / sqrt(1 + (Omega r)^2), r from
    the slice's centroid."""
    return float((np.clip(blobs.weights.astype(float), 0.0, 1.0) * section_worth(blobs, rotation, spacing_yx)).sum())


def area_diameter(volume, plan, spacing, n_filaments, *, workers=None):
    """The area's estimate (pixels) and the blocks it came from, or (None, []) where no block of slices
    turns as one pattern."""
    blocks = _blocks(volume, plan, spacing, workers)
    if not blocks:
        return None, []
    areas = [_weighted_area(b, rotation, spacing[1:]) for rotation, b in blocks]
    return math.sqrt(4.0 * float(np.median(areas)) / (math.pi * n_filaments)), blocks


def fused_diameter(volume, plan, spacing, n_filaments, *, workers=None, area=None, base_px=None,
                   factors=None) -> FusedDiameter | None:
    """The diameter of a fused bundle of ``n_filaments`` (see the module docstring), or None where the
    slices do not turn as one pattern (no bundle) or no slice holds the bundle in one blob of three
    sections or more. ``area``: the result of :func:`area_diameter` where it was computed already;
    ``base_px`` and ``factors``: the diameters the model fit tries (default the area's estimate times
    0.88-1.12)."""
    d_area, blocks = area if area is not None else area_diameter(volume, plan, spacing, n_filaments,
                                                                 workers=workers)
    if d_area is None:
        return None
    spacing_yx = spacing[1:]
    edge_px = max(0.5, plan.sigma_px if plan.denoise == "gaussian" else 0.5)  # as the tracker's (track.tracker)
    base = d_area if base_px is None else float(base_px)
    factors = _FACTORS if factors is None else np.asarray(factors, float)
    fits = [fit for fit in (_fit_factor(blobs, rotation, base, n_filaments, spacing_yx, edge_px, factors)
                            for rotation, blobs in _middle(blocks, _FIT_SLICES if n_filaments > 4 else _BLOCKS))
            if fit is not None]
    if not fits:
        return None
    factor = float(np.median([f for f, _ in fits]))
    return FusedDiameter(area_px=d_area, fit_px=factor * base, slices=tuple(z for _, z in fits),
                         omega_rad_per_mm=blocks[len(blocks) // 2][0].omega_rad_per_mm)


def _binned_blob(coords, weights, halo, factor):
    """A blob's pixels and its halo averaged over ``factor x factor`` bins (pixels absent from both count as
    empty): (coords, weights, (halo coords, halo weights)) in bins; a bin holding a pixel of the blob is the
    blob's."""
    hc, hw = halo
    pts = np.vstack([coords, hc]).astype(np.int64) // factor
    w = np.concatenate([weights, hw]).astype(np.float64)
    inside = np.concatenate([np.ones(len(coords), bool), np.zeros(len(hc), bool)])
    bins, index = np.unique(pts, axis=0, return_inverse=True)
    index = index.ravel()
    mean = (np.bincount(index, w, len(bins)) / factor**2).astype(np.float32)
    blob = np.bincount(index, inside, len(bins)) > 0
    bins = bins.astype(np.int32)
    return bins[blob], mean[blob], (bins[~blob], mean[~blob])


def _middle(blocks, k):
    """The ``k`` blocks nearest the middle of the list, in order."""
    start = max(0, (len(blocks) - k + 1) // 2)
    return blocks[start:start + k]


def _fit_factor(blobs, rotation, d_base, n_filaments, spacing_yx, edge_px, factors):
    """(the diameter over ``d_base`` whose sections best explain the slice's largest blob, of ``factors``
    refined by a parabola; the slice), or None where that blob holds fewer than three sections (two of
    a bundle of two)."""
    counts = _blob_counts(blobs, d_base, spacing_yx, n_filaments, rotation)[0]
    b = int(np.argmax(counts))
    k = int(counts[b])
    if k < min(3, n_filaments):  # three sections or more; both of a fused double helix
        return None
    coords, weights = blobs.blob(b)
    halo = blobs.halo(b)
    scale = bin_factor(float(np.median(factors)) * d_base)
    if scale > 1:  # wide sections: fitted on bins, as the tracker does (track.binning)
        coords, weights, halo = _binned_blob(coords, weights, halo, scale)
        spacing_yx = (spacing_yx[0] * scale, spacing_yx[1] * scale)
        d_base = d_base / scale
        edge_px = max(0.5, math.hypot(edge_px / scale, 0.3))  # the blur, and the bin's own (a box: 0.29 bin)
        rotation = replace(rotation, axis_yx_px=tuple(to_bins(np.asarray(rotation.axis_yx_px, float), scale)))
    # one full split at the middle of the range; the other diameters refit its centres
    centres = _split_blob(coords, weights, halo, k, spacing_yx, float(np.median(factors)) * d_base, edge_px,
                          rotation)[1]
    misfits = np.array([_split_blob(coords, weights, halo, k, spacing_yx, f * d_base, edge_px, rotation,
                                    seeds=centres)[0] for f in factors])
    j = int(np.argmin(misfits))
    factor = float(factors[j])
    if 0 < j < len(factors) - 1:  # the parabola through the least misfit and its neighbours
        left, mid, right = misfits[j - 1:j + 2]
        curve = left - 2 * mid + right
        if curve > 0:
            factor += 0.5 * (left - right) / curve * float(factors[1] - factors[0])
    return factor, int(blobs.z)
