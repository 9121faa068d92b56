"""The start: the cleanest slice near an end of the volume and its first sections (stage 1).

:func:`_choose_start` picks the slice where every blob is one isolated oblique section (or, failing
that, the one with the fewest merged blobs); :func:`_blob_counts` judges how many sections each blob
holds by its area; :func:`_split_start` splits the merged ones with no history to predict from
(k-means restarts and moves, then the union fit of :mod:`ctbundle.track._sections`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from . import _kernels
from ..segment import SliceBlobs, ellipse_from_moments
from ._sections import _MIN_SEPARATION, _fit_union, _measured_metric, _partition, _single_like, _slopes_of
from ._twist import helix_slopes, section_worth

_START_RESTARTS = 3      # k-means starts of the start slice's split (a farthest-point one, then k-means++)
_START_MOVES = 3         # sections tried for each move of the start slice's split (cheapest removals first)
_START_MOVES_MAX_K = 48  # blobs of more sections are split without moves (each move refits all of them)


@dataclass(frozen=True)
class _StartSlice:
    blobs: SliceBlobs
    counts: np.ndarray        # filaments each blob holds, judged by its area
    singles: np.ndarray       # blob looks like one isolated oblique section
    unit_area: float          # area of one section in this slice (pixels)


def _blob_counts(blobs: SliceBlobs, d_px, spacing_yx, n_filaments,
                 rotation=None) -> tuple[np.ndarray, np.ndarray, float]:
    """How many sections each blob of a slice holds, judged by area against the slice's single sections.

    With the bundle's ``rotation`` a merged blob's pixels count by the oblique section they belong to:
    a pixel at r from the slice's centroid is worth 1 / sqrt(1 + (Omega r)^2) of a round section's pixel
    (an outer filament at 50 deg has a section 1.56 times a round one's area: counted by round sections,
    a fused bundle of 16 read as 22-24).
    """
    singles = np.array([_single_like(blobs.blob(b)[0], d_px, spacing_yx) for b in range(blobs.n_blobs)], bool)
    areas = blobs.areas.astype(float)
    unit = float(np.median(areas[singles])) if singles.any() else math.pi * d_px**2 / 4
    if rotation is not None and blobs.n_blobs:
        worth = np.add.reduceat(section_worth(blobs, rotation, spacing_yx), blobs.starts[:-1])
        areas = np.where(singles, areas, worth)
    raw = areas / unit
    singles &= raw < 1.5  # two sections touching end to end look like one long ellipse, of twice the area
    counts = np.maximum(np.where(singles, 1, np.round(raw)), 1).astype(int)
    if n_filaments:  # largest remainders: make the counts add up to N when the areas allow it
        if counts.sum() < n_filaments and singles.all():
            # every blob passes for one section, but there are fewer blobs than filaments: the widest
            # (minor axis over 1.1 d) is two sections side by side (a fused double helix, 2026-12-21: two
            # oblique sections pressed together read as one of minor axis 1.22 d) and counts by round area
            wide = _minor_over_d(blobs, d_px, spacing_yx)
            b = int(np.argmax(wide))
            others = np.delete(areas, b)
            unit_b = float(np.median(others)) if len(others) else math.pi * d_px**2 / 4
            if wide[b] > 1.1 and areas[b] / unit_b >= 1.5:  # and of one and a half sections' area or more
                singles[b] = False
                raw = areas / unit_b
                counts = np.maximum(np.where(singles, 1, np.round(raw)), 1).astype(int)
        while counts.sum() < n_filaments and (~singles).any():
            spare = np.where(~singles, raw - counts, -np.inf)
            counts[int(np.argmax(spare))] += 1
        while counts.sum() > n_filaments and (counts > 1).any():
            excess = np.where(counts > 1, counts - raw, -np.inf)
            counts[int(np.argmax(excess))] -= 1
    return counts, singles, unit


def _minor_over_d(blobs: SliceBlobs, d_px, spacing_yx) -> np.ndarray:
    """Each blob's minor axis (regionprops' definition) over the diameter."""
    return np.array([ellipse_from_moments(blobs.blob(b)[0], spacing_yx)["axis_minor_length"] / d_px
                     for b in range(blobs.n_blobs)])


def _choose_start(candidates: list[SliceBlobs], n_filaments, d_px, spacing_yx, nz) -> _StartSlice | None:
    """The cleanest slice near an end: all blobs isolated sections, as many as wanted; else fewest merged.

    Among equally clean slices, those within a diameter of a clamp are avoided: a tilted clamp
    reaches into them.
    """
    clamp_z = np.array([b.z for b in candidates if b.clamp])
    best, best_key = None, None
    for blobs in candidates:
        if blobs.clamp or blobs.n_blobs == 0:
            continue
        near_clamp = len(clamp_z) and np.min(np.abs(clamp_z - blobs.z)) < d_px
        counts, singles, unit = _blob_counts(blobs, d_px, spacing_yx, n_filaments)
        # filaments whose start would come from splitting a blob, plus those the slice cannot account
        # for (hidden, or extra objects), plus twice how far the blobs' areas are from the counts given
        # them (a pair of sections overlapping end to end can pass for one, and the count it lacks is
        # then forced onto another blob: in a shipped sample that slice looked cleaner than its
        # correctly counted neighbours); then blobs of one section's area that do not look like one
        misfit = float(np.abs(counts - blobs.areas / unit).sum())
        uncertain = int(counts[counts > 1].sum()) + (abs(int(counts.sum()) - n_filaments) if n_filaments else 0)
        odd = int(np.count_nonzero((counts == 1) & ~singles))
        key = (round(uncertain + 2.0 * misfit, 1), odd, bool(near_clamp), min(blobs.z, nz - 1 - blobs.z))
        if best_key is None or key < best_key:
            best, best_key = _StartSlice(blobs, counts, singles, unit), key
    return best


def _split_start(start: SliceBlobs, counts, spacing_yx, d_px, edge_px, *, fixed_total: bool,
                 rotation=None) -> tuple[np.ndarray, dict]:
    """Split the start slice's merged blobs: the counts and, per merged blob, (centres, slopes).

    A blob's area miscounts its sections where they overlap or leave it (tube phantoms of 28
    filaments at the volume's first slice, 2026-12-16: one blob given a section too many, its
    neighbour one too few, and two tracks then shared a filament for 12 slices). Where the total
    is fixed (the counts add up to the n filaments given), one section is moved from one merged
    blob to another while that lowers the summed misfit of their model fits
    (:func:`_split_blob`) by more than 5% of a section's area, each blob keeping two or more. (On
    a blob of three round sections counted as two beside two oblique ones counted as three, at CNR
    4-8 and noise-free: the right move gains 7-10% of a section; an extra section in a blob whose
    count is right gains nothing, -1.3 to -2%: the sections cannot come closer than 0.7 d.)
    """
    cache = {}

    def split(b, k):
        if (b, k) not in cache:
            coords, weights = start.blob(b)
            cache[b, k] = _split_blob(coords, weights, start.halo(b), k, spacing_yx, d_px, edge_px, rotation)
        return cache[b, k]

    counts = np.array(counts, int)
    merged = [b for b in range(start.n_blobs) if counts[b] > 1]
    margin = 0.05 * math.pi * d_px**2 / 4
    for _ in range(len(merged) if fixed_total else 0):
        best = None
        for a in (a for a in merged if counts[a] > 2):  # a donor keeps two sections or more
            for b in (b for b in merged if b != a):
                gain = (split(a, counts[a])[0] + split(b, counts[b])[0]
                        - split(a, counts[a] - 1)[0] - split(b, counts[b] + 1)[0])
                if gain > margin and (best is None or gain > best[0]):
                    best = (gain, a, b)
        if best is None:
            break
        counts[best[1]] -= 1
        counts[best[2]] += 1
    return counts, {b: split(b, counts[b])[1:] for b in merged}


def _split_blob(coords, weights, halo, k, spacing_yx, d_px, edge_px, rotation=None, seeds=None) -> tuple:
    """The misfit, centres (k, 2) and slopes (k, 2) of the k sections that best explain one merged
    blob, where no motion tells where they are (the start slice).

    First round sections alone (the union fit without shapes, which cannot stretch a section over
    its neighbours' pixels): from a start, the section whose removal costs the model least (or the
    next two) is moved to the peak of the smoothed occupancy that the others leave unexplained,
    weighted by the depth inside the blob (round sections leave the tips of oblique ones uncovered
    at its boundary, which must not draw a section), and the union refitted, while that lowers the
    misfit by 0.1% (at most 3k moves; none beyond ``_START_MOVES_MAX_K`` sections, where they would
    cost minutes). Then the shapes: each section's slope from the second moments of its cell,
    refitted with the centres. Of the starts (k-means from a farthest-point start and from
    k-means++ draws, and sections inserted one at a time where the others leave most filament) the
    one with the least misfit is kept. Measured on the tight tube bundles (2026-12-16, n = 16 and 24
    at CNR 8 and 4, views inside the bundle): all centres within a pixel of the truth, where one
    k-means start with no moves left several a diameter or more off. The misfit is the summed squared
    difference of model and occupancies over the blob and its halo.

    With the bundle's ``rotation`` (:class:`ctbundle.track._twist.CommonRotation`) every section has the
    shape its helix implies wherever it is placed (:func:`~ctbundle.track._twist.helix_slopes`), in the
    moves and the final fit alike: a fused slice of a tight bundle, where the sections' ends hide in
    their neighbours, gives no cell moments to read the shapes from. With ``seeds`` (k, 2) the split
    starts from those centres alone and makes no moves (a refit, as of another diameter).
    """
    hc, hw = halo
    a_mm = d_px * math.sqrt(spacing_yx[0] * spacing_yx[1]) / 2
    pts = np.vstack([coords, hc]).astype(np.float64)
    data = np.clip(np.concatenate([weights, hw]), 0.0, 1.0).astype(np.float64)
    scale = np.asarray(spacing_yx, np.float64)
    flat = np.zeros((k, 2))
    round_metrics = np.repeat(np.eye(2)[None], k, axis=0)  # the partition's metric for round sections

    def shapes(c):  # the slopes a section has before its own are fitted: round, or the helix's
        return helix_slopes(c, rotation, spacing_yx) if rotation is not None else flat[:len(c)]

    def misfit(c):
        model = _kernels.union_occupancy(pts, data, c, shapes(c), flat[:len(c)], a_mm, scale, edge_px)[0]
        return model, float(((model - data) ** 2).sum())

    def round_fit(c):
        for _ in range(3 if rotation is not None else 1):  # the helix's shapes follow the moving centres
            c = _fit_union(pts, data, c, shapes(c), a_mm, spacing_yx, edge_px, fit_shape=False,
                           iterations=20 if rotation is None else 8, min_separation_px=_MIN_SEPARATION * d_px)[0]
        return c, misfit(c)[1]

    origin = pts.min(axis=0).astype(int)
    grid = tuple(pts.max(axis=0).astype(int) - origin + 1)
    index = tuple((pts.astype(int) - origin).T)

    inside = np.zeros(grid, bool)
    inside[index] = data > 0.5
    # a section's centre lies half a diameter inside the blob; the tips of oblique sections that round ones
    # leave uncovered lie at its boundary and must not draw a section there
    depth = np.clip(ndimage.distance_transform_edt(np.pad(inside, 1))[1:-1, 1:-1] / (0.5 * d_px), 0.0, 1.0)

    def peak_left_by(others):  # where the smoothed occupancy that the sections ``others`` leave is largest
        gap = np.zeros(grid)
        np.add.at(gap, index, data - misfit(others)[0])
        gap = ndimage.gaussian_filter(gap, d_px / 4) * depth
        return np.array(np.unravel_index(int(np.argmax(gap)), grid), float) + origin

    def settle(centres):
        centres, best = round_fit(centres)
        for _ in range(3 * k if 1 < k <= _START_MOVES_MAX_K and seeds is None else 0):
            removal = np.argsort([misfit(np.delete(centres, i, axis=0))[1] for i in range(k)])
            for worst in removal[:_START_MOVES]:
                others = np.delete(centres, worst, axis=0)
                moved, cost = round_fit(np.vstack([others, peak_left_by(others)]))
                if cost < best * (1.0 - 1e-3):
                    centres, best = moved, cost
                    break
            else:
                break
        if rotation is not None:
            slopes = shapes(centres)
        else:
            _, member = _partition(coords, weights, centres, round_metrics, spacing_yx, q_max=np.inf, iterations=0)
            metrics = [_measured_metric(coords[m], spacing_yx) for m in member]
            slopes = _slopes_of(np.array([m if m is not None else np.eye(2) / a_mm**2 for m in metrics]), a_mm)
        centres, slopes = _fit_union(pts, data, centres, slopes, a_mm, spacing_yx, edge_px, iterations=20,
                                     min_separation_px=_MIN_SEPARATION * d_px)
        model = _kernels.union_occupancy(pts, data, centres, slopes, flat, a_mm, scale, edge_px)[0]
        return float(((model - data) ** 2).sum()), centres, slopes

    if seeds is not None:
        return settle(np.asarray(seeds, np.float64))
    pts0 = coords.astype(np.float64)
    rng = np.random.default_rng(len(coords))  # the same blob gives the same split
    starts = []
    for restart in range(_START_RESTARTS):  # k-means from a farthest-point start, then k-means++ starts
        seeds = [pts0[int(np.argmax(weights))] if restart == 0 else pts0[rng.integers(len(pts0))]]
        for _ in range(k - 1):
            dist = np.min([((pts0 - c) ** 2).sum(1) for c in seeds], axis=0)
            pick = int(np.argmax(dist)) if restart == 0 else int(rng.choice(len(pts0), p=dist / dist.sum()))
            seeds.append(pts0[pick])
        starts.append(_partition(coords, weights, np.array(seeds), round_metrics, spacing_yx, q_max=np.inf)[0])
    inserted = np.zeros((0, 2))  # and sections put one at a time where the others leave most filament
    for _ in range(k):
        inserted = round_fit(np.vstack([inserted, peak_left_by(inserted)]))[0]
    starts.append(inserted)
    return min((settle(c) for c in starts), key=lambda found: found[0])
