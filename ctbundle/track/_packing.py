"""Track the fibres of a dense packing: detect them along their direction, then link them through z.

:func:`ctbundle.track.track_volume` follows n filaments from clamp to clamp and
splits merged blobs with what it knows of their motion. A measured volume of a
fibre composite, or a crop inside a dense packing, is another scene: hundreds
of fibres a few voxels across, nearly parallel to z, touching, entering and
leaving through the sides of the image, with one connected foreground in every
slice and a contrast of two or three noise deviations per voxel. There the
fibres' own straightness is the strongest evidence, so this tracker works the
way fibre trackers for composites do, detection then linking (as trackpy does
for particles):

1. **Plan** (:func:`plan_packing`): the fibres' mean direction from the
   structure tensor (:func:`fibre_direction`); the threshold half-way between
   the fibres' and the gaps' levels in the detection filter's output (the
   medians of its local maxima and minima: in a packing of fibres a few pixels
   across most pixels are partial volumes and a histogram does not separate
   them); the diameter from the spacing of neighbouring centres, refined by
   fitting the model of round sections (:func:`_fitted_diameter`).
2. **Detect** (:func:`detect_centres`): slabs of slices are sheared so that the
   fibres stand along z, smoothed by a Gaussian of ``_ALONG d`` along them and
   ``_ACROSS d`` across; the 3 x 3 maxima above the threshold of every slice,
   the dimmer of any two closer than ``_PEAK_SEPARATION d`` dropped, placed by
   a parabola, are the centres (averaged along the fibre over about 1.5 d either
   way).
3. **Link** (:func:`link_centres`): slice by slice, each track's straight-line
   prediction from its last ``_HISTORY`` detections is matched to the detections
   by least total distance within ``_GATE d`` (neighbours lie a diameter apart);
   a track missed for up to ``_MEMORY`` slices is kept on its prediction; a
   detection no track claims starts one; tracks broken for longer are joined
   where their extrapolations meet (:func:`_join_broken`); tracks shorter than
   ``_MIN_LENGTH`` diameters are kept as ``filament = -1``. Gaps are bridged by
   interpolation (``interpolated``).
4. **Say when unsure** (:func:`_residuals`): every slice is compared with the
   model of its tracked sections (the union model of :mod:`ctbundle.track`,
   round sections moving as their tracks, edge blur fitted), its two levels
   fitted by least squares, in units of the noise measured from slices two
   apart; pixels within a diameter of the image's sides are left out. A lost
   fibre leaves a section's worth of residual (``unexplained``, by a matched
   filter), a track across matrix a section off the fibres (``unsupported``);
   runs of such slices raise ``model_residual``. Track ends are classified
   (``volume``, ``left_field_of_view``, ``lost``) as in :mod:`ctbundle.track`,
   and detection is judged over the slices where a fibre lies more than a
   diameter inside the image (``filaments_lost``).

Cross-section rows carry the centre, the pixels above the threshold within d/2
of it (``area``, ``intensity_area``), ``minor = d``, ``major`` and the tilt
from the track's slope; ``blob`` is -1, since sections are not split from blobs.
Validated on random phantoms (:func:`ctbundle.validation.run_packing_cases`) and
on a measured fibre composite (``sample_volumes/measured``, README "Dense
packings and a measured volume").
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pandas as pd
from scipy import ndimage
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from . import _kernels
from .._shared.findings import issue
from .._shared.columns import CROSS_SECTION_COLUMNS, SLICE_MEASURED
from ..segment import SegmentationPlan, denoise_slice, robust_sigma
from ._quality import close_gaps, poor_fit_runs, slice_ranges, track_ends
from ._result import TrackingResult
from ._sections import linear_fit

__all__ = ["track_packing", "plan_packing", "detect_centres", "link_centres", "fibre_direction"]

_HISTORY = 8          # detections used for a track's prediction
_GATE = 0.4           # diameters: farthest a detection may lie from a track's prediction
_MEMORY = 8           # slices a track may be missed in before it ends
_MIN_LENGTH = 2.0     # diameters: shorter tracks are kept as filament -1
_PEAK_SEPARATION = 0.6  # diameters: a local maximum closer than this to a brighter one is dropped
_ALONG = 1.5          # diameters: sigma of the detection filter along the fibres
_ACROSS = 0.2         # diameters: its sigma across them (d/4 merged close neighbours' peaks: 2026-12-16)
_JOIN_GAP = 8.0       # diameters: longest gap (in slices) across which broken tracks are joined
_FIT_WINDOW = 128     # pixels: the central window of a slice in which diameter and edge blur are fitted
# filter-noise deviations between the fibres' and the gaps' levels below which there are no fibres: pure
# noise gives 3-4, the random packings of validate 44 and more, the measured volume 72 (2026-12-16)
_MIN_CONTRAST = 10.0


def _smoothing(d_px: float) -> tuple[float, float]:
    """(sigma along the fibres, sigma in the plane) of the detection filter, pixels."""
    return _ALONG * d_px, _ACROSS * d_px


def _peaks(image: np.ndarray, level: float, d_px: float) -> np.ndarray:
    """Sub-pixel local maxima (P, 2) (y, x) of one smoothed slice above ``level``.

    Maxima of 3 x 3 neighbourhoods, then, brightest first, every maximum closer than
    ``_PEAK_SEPARATION d`` to a brighter one kept is dropped (a wide maximum filter would also drop
    a fibre beside a brighter one whose shoulder outshines its peak); each is placed by a parabola
    through it and its neighbours along y and along x.
    """
    top = (image == ndimage.maximum_filter(image, size=3, mode="nearest")) & (image > level)
    ys, xs = np.nonzero(top)
    ny, nx = image.shape
    inner = (ys > 0) & (ys < ny - 1) & (xs > 0) & (xs < nx - 1)
    ys, xs = ys[inner], xs[inner]
    c = image[ys, xs]
    order = np.argsort(-c, kind="stable")
    ys, xs, c = ys[order], xs[order], c[order]
    if len(ys) > 1:
        pairs = cKDTree(np.column_stack([ys, xs])).query_pairs(_PEAK_SEPARATION * d_px, output_type="ndarray")
        keep = np.ones(len(ys), bool)
        later = {}
        for i, j in pairs:                          # i < j (query_pairs): j is the dimmer of the two
            later.setdefault(int(i), []).append(int(j))
        for i in range(len(ys)):
            if keep[i]:
                for j in later.get(i, ()):
                    keep[j] = False
        ys, xs, c = ys[keep], xs[keep], c[keep]
    dyy = image[ys + 1, xs] - 2 * c + image[ys - 1, xs]
    dxx = image[ys, xs + 1] - 2 * c + image[ys, xs - 1]
    dy = 0.5 * (image[ys + 1, xs] - image[ys - 1, xs])
    dx = 0.5 * (image[ys, xs + 1] - image[ys, xs - 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        oy = np.where(dyy < 0, -dy / dyy, 0.0).clip(-0.5, 0.5)
        ox = np.where(dxx < 0, -dx / dxx, 0.0).clip(-0.5, 0.5)
    return np.column_stack([ys + oy, xs + ox])


def fibre_direction(volume, n_samples: int = 4, half_depth: int = 6) -> np.ndarray:
    """The fibres' mean direction as an in-plane slope (dy/dz, dx/dz, pixels per slice).

    The eigenvector of the smallest eigenvalue of the structure tensor (gradients at sigma 1 pixel,
    averaged over ``n_samples`` slabs of ``2 half_depth + 1`` slices): intensity changes least
    along the fibres. Infinite where the fibres lie in the slice plane.
    """
    nz = volume.shape[0]
    tensor = np.zeros((3, 3))
    for k in np.unique(np.linspace(0, nz - 1, min(nz, n_samples)).round().astype(int)):
        lo, hi = max(0, k - half_depth), min(nz, k + half_depth + 1)
        block = np.asarray(volume[lo:hi], dtype=np.float32)
        if block.shape[0] < 3:
            continue
        grads = np.gradient(ndimage.gaussian_filter(block, 1.0, mode="nearest"))
        tensor += np.array([[np.mean(a * b) for b in grads] for a in grads])
    _, vectors = np.linalg.eigh(tensor)
    axis = vectors[:, 0]
    if abs(axis[0]) < 1e-9:
        return np.array([np.inf, np.inf])
    return axis[1:] / axis[0]


def _sheared(block: np.ndarray, z_first: int, slope: np.ndarray, z_ref: float):
    """Each slice of ``block`` (its first is slice ``z_first``) shifted by ``-(z - z_ref) * slope``, so that
    fibres along ``slope`` stand parallel to z (linear interpolation), on a canvas padded (by
    mirroring) by the largest shift so that nothing near the sides is shifted out of it. Returns the
    canvas and its padding ``(py, px)``: pixel (y, x) of slice ``z_ref`` lies at ``(y + py, x + px)``."""
    reach = max(abs(z_first - z_ref), abs(z_first + block.shape[0] - 1 - z_ref))
    py, px = (int(math.ceil(reach * abs(s))) + 1 for s in slope)
    padded = np.pad(block, ((0, 0), (py, py), (px, px)), mode="reflect")
    out = np.empty_like(padded)
    for k in range(block.shape[0]):
        out[k] = ndimage.shift(padded[k], -(z_first + k - z_ref) * slope, order=1, mode="mirror")
    return out, (py, px)


def _filtered(block, sz, sxy):
    """The detection filter on a sheared block: a Gaussian cut at 3 sigma (the reach read either side
    of a slab, so that a slice's result does not depend on where the slabs begin); mirrored at
    the volume's ends and sides, so that a section near them is not stretched into the border."""
    return ndimage.gaussian_filter(block, (sz, sxy, sxy), mode="mirror", truncate=3.0)


def detect_centres(volume, plan: SegmentationPlan, slope=(0.0, 0.0), *, slab: int = 32,
                   progress: bool = False) -> list[np.ndarray]:
    """Fibre centres (P_z, 2) (y, x, voxels) in every slice, from the volume smoothed along the fibres.

    Slices are sheared so that fibres of in-plane ``slope`` (pixels per slice, see
    :func:`fibre_direction`) run along z, smoothed by ``_ALONG d`` along z and ``_ACROSS d`` in the
    plane, searched for local maxima (see the module's docstring), and the centres shifted back.
    The volume is read ``slab`` slices at a time plus the filter's reach either side, so a
    memory-mapped volume is never loaded whole.
    """
    nz = volume.shape[0]
    y0, y1, x0, x1 = plan.roi
    slope = np.asarray(slope, float)
    z_ref = (nz - 1) / 2
    sz, sxy = _smoothing(plan.diameter_px)
    reach = int(math.ceil(3 * sz))
    out = []
    starts = range(0, nz, slab)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc="detecting", unit="slab")
    for z0 in starts:
        z1 = min(nz, z0 + slab)
        lo, hi = max(0, z0 - reach), min(nz, z1 + reach)
        block = np.asarray(volume[lo:hi, y0:y1, x0:x1], dtype=np.float32)
        canvas, (py, px) = _sheared(block, lo, slope, z_ref)
        smooth = _filtered(canvas, sz, sxy)
        for z in range(z0, z1):
            found = (_peaks(smooth[z - lo], plan.threshold, plan.diameter_px) + [y0 - py, x0 - px]
                     + (z - z_ref) * slope)
            inside = ((found[:, 0] >= y0) & (found[:, 0] <= y1 - 1) & (found[:, 1] >= x0) & (found[:, 1] <= x1 - 1))
            out.append(found[inside])
    return out


def _filtered_sample(volume, slope, d_px, picks):
    """The detection filter's output (see :func:`detect_centres`) at slices ``picks``."""
    nz = volume.shape[0]
    sz, sxy = _smoothing(d_px)
    reach = int(math.ceil(3 * sz))
    out = []
    for k in picks:
        lo, hi = max(0, k - reach), min(nz, k + reach + 1)
        block = np.asarray(volume[lo:hi], dtype=np.float32)
        canvas, (py, px) = _sheared(block, lo, slope, k)
        out.append(_filtered(canvas, sz, sxy)[k - lo, py:py + block.shape[1], px:px + block.shape[2]])
    return out


def _filter_noise(volume, picks, d_px) -> float:
    """The noise of the detection filter's output: the noise of single voxels (robust deviation of the
    differences of slices two apart, over sqrt 2) times the L2 norm of the filter's kernel."""
    pairs = [int(k) for k in picks if k + 2 < volume.shape[0]]
    if not pairs:
        return 0.0
    sz, sxy = _smoothing(d_px)
    norm = 1.0
    for sigma in (sz, sxy, sxy):
        x = np.arange(-int(3 * sigma + 0.5), int(3 * sigma + 0.5) + 1)
        g = np.exp(-0.5 * (x / sigma) ** 2)
        norm *= math.sqrt(float(np.sum((g / g.sum()) ** 2)))
    return _noise_between(volume, pairs, 2, lambda image: np.asarray(image, np.float32)) * norm


def _extrema_levels(sample, d_px) -> tuple[float, float]:
    """(fibre, matrix) levels of the detection filter's output: the medians of its local maxima and
    of its local minima within ``_PEAK_SEPARATION d``. In a packing nearly every such maximum is a
    fibre's centre and every minimum a gap between fibres."""
    radius = max(1, int(round(_PEAK_SEPARATION * d_px)))
    yy, xx = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    footprint = yy**2 + xx**2 <= radius**2
    tops, bottoms = [], []
    for s in sample:
        tops.append(s[s == ndimage.maximum_filter(s, footprint=footprint, mode="nearest")])
        bottoms.append(s[s == ndimage.minimum_filter(s, footprint=footprint, mode="nearest")])
    return float(np.median(np.concatenate(tops))), float(np.median(np.concatenate(bottoms)))


def _occupancy(pts, data, centres, slopes, a_mm, scale, edge, tile: int = 24):
    """:func:`ctbundle.track.union_occupancy` over a whole slice, tile by tile: each square tile of
    ``tile`` pixels sees only the sections whose centres lie within the tile plus a section's reach,
    so the cost grows with the pixels, not with pixels times sections. Returns the same
    ``(model, owner, mass)``."""
    model = np.zeros(len(pts))
    owner = np.full(len(pts), -1, np.int64)
    mass = np.zeros(len(centres))
    if not len(pts):
        return model, owner, mass
    h = math.sqrt(scale[0] * scale[1])
    slope_len = np.hypot(slopes[:, 0], slopes[:, 1]) if len(slopes) else np.zeros(0)
    reach = (a_mm / h) * (1.0 + (slope_len.max() if len(slope_len) else 0.0)) + 4.0 * edge + 2.0
    keys = np.floor(pts / tile).astype(np.int64)
    order = np.lexsort((keys[:, 1], keys[:, 0]))
    bounds = np.flatnonzero(np.any(np.diff(keys[order], axis=0) != 0, axis=1)) + 1
    for part in np.split(order, bounds):
        lo, hi = pts[part].min(axis=0) - reach, pts[part].max(axis=0) + reach
        near = np.flatnonzero(np.all((centres >= lo) & (centres <= hi), axis=1)) if len(centres) else np.zeros(0, int)
        if not len(near):
            continue                                   # no section reaches this tile: model 0, no owner
        m, own, ms = _kernels.union_occupancy(pts[part], data[part], centres[near], slopes[near],
                                              np.zeros((len(near), 2)), a_mm, scale, edge)
        model[part] = m
        owner[part] = np.where(own >= 0, near[np.maximum(own, 0)], -1)
        mass[near] += ms
    return model, owner, mass


def _central_window(shape, margin: int, size: int = _FIT_WINDOW):
    """Slices (rows, columns) of the central square of at most ``size`` pixels, ``margin`` from the sides."""
    out = []
    for n in shape:
        lo, hi = margin, n - margin
        if hi - lo > size:
            lo = (n - size) // 2
            hi = lo + size
        out.append(slice(lo, max(lo, hi)))
    return tuple(out)


def _levels(model, intensity) -> tuple[float, float]:
    """(background, contrast) of ``intensity = background + contrast * model`` by least squares."""
    background, contrast = linear_fit(np.asarray(model, np.float64), np.asarray(intensity, np.float64)[:, None])[:, 0]
    return float(background), float(contrast)


def _section_misfit(pts, intensity, centres, slopes, a_mm, scale, edge) -> float:
    """Sum of squared misfits of the union model at ``pts`` with least-squares levels."""
    model = _occupancy(pts, np.zeros(len(pts)), centres, slopes, a_mm, scale, edge)[0]
    background, contrast = _levels(model, intensity)
    return float(np.sum((intensity - background - contrast * model) ** 2))


def _fitted_diameter(volume, picks, centres, spacing_px, denoise, sigma_px, spacing_yx) -> float:
    """The diameter (pixels) whose round sections at ``centres`` best explain slices ``picks``.

    The union model of :mod:`ctbundle.track` (sections added, clipped at 1, edges blurred) with
    levels fitted by least squares, over diameters from 0.5 to 1.05 times the spacing of
    neighbouring centres (10% steps, then 1.25% about the best) and edge widths of 0.5-3 pixels; the
    sum of squared misfits over the slices is least at the answer. Each slice is compared in its
    central window of at most ``_FIT_WINDOW`` pixels, a spacing or more from the sides.
    """
    band = int(math.ceil(spacing_px)) + 1
    scale = np.asarray(spacing_yx, np.float64)
    h = math.sqrt(spacing_yx[0] * spacing_yx[1])
    slices = []
    for k, pts_k in zip(picks, centres):
        image = denoise_slice(volume[int(k)], denoise, sigma_px)
        rows, cols = _central_window(image.shape, band)
        if rows.stop - rows.start < 4 or cols.stop - cols.start < 4 or not len(pts_k):
            continue
        yy, xx = np.mgrid[rows, cols]
        slices.append((np.column_stack([yy.ravel(), xx.ravel()]).astype(np.float64),
                       image[rows, cols].ravel().astype(np.float64), pts_k.astype(np.float64)))
    if not slices:
        return spacing_px

    def misfit(d, edge):
        return sum(_section_misfit(pts, inten, c, np.zeros((len(c), 2)), d * h / 2, scale, edge)
                   for pts, inten, c in slices)

    edges = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0)
    coarse = [(misfit(d, e), d, e) for d in spacing_px * np.arange(0.5, 1.0501, 0.1) for e in edges]
    _, d0, e0 = min(coarse)
    near = [e for e in edges if abs(edges.index(e) - edges.index(e0)) <= 1]
    fine = [(misfit(d, e), d, e) for d in d0 + spacing_px * np.arange(-0.075, 0.0751, 0.0125) for e in near
            if 0.5 * spacing_px <= d <= 1.05 * spacing_px]
    return float(min(fine + coarse)[1])


def plan_packing(volume, voxel_size_mm, *, diameter_mm: float | None = None, threshold: float | None = None,
                 denoise: str = "gaussian", sigma_px: float = 1.0, n_samples: int = 8):
    """The fibres' direction, diameter and threshold for :func:`track_packing`.

    The threshold lies half-way between the fibres' and the gaps' levels in the detection filter's
    output (the volume smoothed along the fibres, see :func:`detect_centres`, at the scale of the
    fibres' spacing): the medians of its local maxima and minima (:func:`_extrema_levels`). A
    histogram does not serve: in a packing of fibres a few pixels across most pixels are partial
    volumes, and fibre and matrix overlap in it (the qim3d fibre volume: Ashman's D 1.8-1.9 for a
    two-Gaussian mixture). Where those levels differ by less than ``_MIN_CONTRAST`` noise deviations
    of the filter (:func:`_filter_noise`) there are no fibres (or too few among the maxima: a sparse
    field); a given threshold is used as it is. The diameter, unless given, is first
    the median distance from each detected centre to its nearest neighbour (the diameter of a
    touching packing, larger by the typical gap where fibres do not touch), detected with a guess of
    6 pixels and again with each answer until it changes by less than 5% (at most five rounds), then
    refined by fitting the model of round sections at those centres to the slices
    (:func:`_fitted_diameter`): where the fibres do not touch, their spacing exceeds their diameter.

    Returns
    -------
    plan : SegmentationPlan
        The whole image as the region of interest; ``background, foreground`` the gaps' and the
        fibres' levels (refitted to the tracked sections later); no ring correction.
    slope : (2,) in-plane slope of the fibres (pixels per slice), see :func:`fibre_direction`.
    notes : what had to be guessed, for the run's warnings.

    Raises
    ------
    ValueError
        If the fibres lie closer to the slice plane than to z, the volume shows no fibres, or no
        centre is found.
    """
    nz, ny, nx = volume.shape
    _, dy, dx = voxel_size_mm
    slope = fibre_direction(volume)
    if not np.all(np.abs(slope) <= 1.0):
        raise ValueError(f"the fibres run closer to the slice plane than to z (mean slope "
                         f"{float(np.hypot(*slope)):.2f} pixels per slice); reslice the volume so that z runs along them")
    picks = np.unique(np.linspace(0, nz - 1, min(nz, n_samples)).round().astype(int))
    given = diameter_mm is not None
    d = diameter_mm / math.sqrt(dy * dx) if given else 6.0
    notes = []
    for _ in range(1 if given else 5):
        sample = _filtered_sample(volume, slope, d, picks)
        if all(np.ptp(s) == 0 for s in sample):
            raise ValueError("the volume is constant; nothing to track")
        fibre, matrix = _extrema_levels(sample, d)
        contrast = (fibre - matrix) / max(_filter_noise(volume, picks, d), 1e-12)
        if threshold is None and contrast < _MIN_CONTRAST:
            raise ValueError(f"no fibres: along the fibres' direction the maxima and minima of the volume differ by "
                             f"{contrast:.1f} noise deviations, as noise alone would (at least {_MIN_CONTRAST:g} "
                             f"expected in a packing, where most maxima lie on fibres); check the volume, or give "
                             f"a threshold")
        level = float(threshold) if threshold is not None else 0.5 * (fibre + matrix)
        if given:
            break
        gaps = []
        for s in sample:
            pts = _peaks(s, level, d)
            if len(pts) > 2:
                gaps.extend(cKDTree(pts).query(pts, 2)[0][:, 1])
        if not gaps:
            raise ValueError(f"no fibre centre brighter than the threshold {level:.4g} was found; give a threshold")
        new = float(np.median(gaps))
        done = abs(new - d) < 0.05 * d
        d = new
        if done:
            break
    if not given:
        spacing_px = d
        fit = picks[np.unique(np.linspace(0, len(picks) - 1, min(len(picks), 3)).round().astype(int))]
        centres = [_peaks(sample[list(picks).index(k)], level, d) for k in fit]
        d = _fitted_diameter(volume, fit, centres, spacing_px, denoise, sigma_px, (dy, dx))
        notes.append(f"fibre diameter {d:.2f} px ({d * math.sqrt(dy * dx):.3g} mm) fitted to the sections "
                     f"(neighbouring centres lie {spacing_px:.2f} px apart); give --diameter to be sure")
    means = (matrix, fibre)
    plan = SegmentationPlan(threshold=float(level), background=float(means[0]), foreground=float(means[1]),
                            denoise=denoise, sigma_px=float(sigma_px), roi=(0, ny, 0, nx), diameter_px=float(d),
                            min_area_px=0.1 * math.pi * d**2 / 4, clamp_area_px=math.inf, notes=tuple(notes))
    return plan, slope, notes


def link_centres(centres: list[np.ndarray], d_px: float) -> pd.DataFrame:
    """Tracks through z from the detections of every slice: ``z, y, x, filament`` (one row per detection).

    See the module's docstring (step 3). Detections left unclaimed start tracks; tracks shorter
    than ``_MIN_LENGTH`` diameters get ``filament = -1``.
    """
    gate = _GATE * d_px
    tracks: list[dict] = []          # zs, ys, xs lists and missing count
    active: list[int] = []
    rows = []
    for z, pts in enumerate(centres):
        matched = _match(_predictions(tracks, active, z) if active else np.zeros((0, 2)), pts, gate)
        claimed = set(matched.values())
        still = []
        for k, t in enumerate(active):
            tr = tracks[t]
            if k in matched:
                y, x = pts[matched[k]]
                tr["zs"].append(z), tr["ys"].append(float(y)), tr["xs"].append(float(x))
                tr["missing"] = 0
                still.append(t)
            else:
                tr["missing"] += 1
                if tr["missing"] <= _MEMORY:
                    still.append(t)
        for j in range(len(pts)):
            if j not in claimed:
                tracks.append({"zs": [z], "ys": [float(pts[j, 0])], "xs": [float(pts[j, 1])], "missing": 0})
                still.append(len(tracks) - 1)
        active = still
    tracks = _join_broken(tracks, d_px)
    fid = 0
    for tr in tracks:
        long_enough = tr["zs"][-1] - tr["zs"][0] + 1 >= _MIN_LENGTH * d_px
        label = fid if long_enough else -1
        fid += long_enough
        rows.extend({"z": z, "y": y, "x": x, "filament": label} for z, y, x in zip(tr["zs"], tr["ys"], tr["xs"]))
    return pd.DataFrame(rows, columns=["z", "y", "x", "filament"])


def _match(preds: np.ndarray, pts: np.ndarray, gate: float) -> dict:
    """Predictions matched to detections (index -> index) by least total distance, none farther than
    ``gate``: one assignment per group of predictions and detections linked by candidate pairs
    (a k-d tree finds them), so the cost grows with the number of fibres, not with its square."""
    if not len(preds) or not len(pts):
        return {}
    pairs = cKDTree(preds).sparse_distance_matrix(cKDTree(pts), gate, output_type="ndarray")
    if not len(pairs):
        return {}
    i, j, dist = pairs["i"], pairs["j"], pairs["v"]
    n = len(preds)
    # a prediction and a detection that are each other's only candidate: matched at once
    alone = (np.bincount(i, minlength=n)[i] == 1) & (np.bincount(j, minlength=len(pts))[j] == 1)
    matched = {int(a): int(b) for a, b in zip(i[alone], j[alone])}
    i, j, dist = i[~alone], j[~alone], dist[~alone]
    if not len(i):
        return matched
    graph = coo_matrix((np.ones(len(i)), (i, n + j)), shape=(n + len(pts), n + len(pts)))
    _, group = connected_components(graph, directed=False)
    order = np.argsort(group[i], kind="stable")
    i, j, dist = i[order], j[order], dist[order]
    bounds = np.flatnonzero(np.diff(group[i])) + 1
    for sel in np.split(np.arange(len(i)), bounds):
        rows, cols = np.unique(i[sel]), np.unique(j[sel])
        cost = np.full((len(rows), len(cols)), 1e6)
        cost[np.searchsorted(rows, i[sel]), np.searchsorted(cols, j[sel])] = dist[sel]
        r, c = linear_sum_assignment(cost)
        for a, b in zip(r, c):
            if cost[a, b] < 1e6:
                matched[int(rows[a])] = int(cols[b])
    return matched


def _line_at(track: dict, z: float, head: bool) -> np.ndarray:
    """A track's centre at slice z extrapolated by a straight line through its first (``head``) or
    last ``_HISTORY`` detections."""
    part = slice(0, _HISTORY) if head else slice(-_HISTORY, None)
    zs = np.array(track["zs"][part], float)
    yx = np.column_stack([track["ys"][part], track["xs"][part]])
    if len(zs) < 3:
        return yx[0] if head else yx[-1]
    intercept, slope = linear_fit(zs, yx)
    return intercept + slope * z


def _join_broken(tracks: list[dict], d_px: float) -> list[dict]:
    """Join tracks broken where a fibre's detections vanished for longer than ``_MEMORY`` slices.

    A track that ends and another that begins up to ``_JOIN_GAP`` diameters of slices later are the
    same fibre when one's straight-line extrapolation across the gap (from its last, or first,
    ``_HISTORY`` detections; a track shorter than ``_MIN_LENGTH`` diameters is only extrapolated
    onto) meets the other within ``_GATE d`` plus 2% of the gap, and the other's within twice that
    (the last detections before a fibre fades are often pulled aside): neighbouring fibres lie a
    diameter apart. Pairs are taken best first (the mean of those distances), each end and each
    start once; chains (a then b then c) are followed.
    """
    max_gap = _JOIN_GAP * d_px
    long_enough = [tr["zs"][-1] - tr["zs"][0] + 1 >= _MIN_LENGTH * d_px for tr in tracks]
    first = np.array([tr["zs"][0] for tr in tracks])
    last = np.array([tr["zs"][-1] for tr in tracks])
    heads = np.array([[tr["ys"][0], tr["xs"][0]] for tr in tracks]).reshape(-1, 2)
    tails = np.array([[tr["ys"][-1], tr["xs"][-1]] for tr in tracks]).reshape(-1, 2)
    # candidate pairs: a start within the farthest a fibre can drift over the longest gap of an end
    drift = 2 * (_GATE * d_px + 0.02 * max_gap) + max_gap * 0.25
    candidates = cKDTree(tails).query_ball_tree(cKDTree(heads), drift) if len(tracks) else []
    options = []
    for a, near in enumerate(candidates):
        for b in near:
            gap = first[b] - last[a]
            if not (0 < gap <= max_gap) or not (long_enough[a] or long_enough[b]):
                continue
            gate = _GATE * d_px + 0.02 * gap
            misses = []
            if long_enough[a]:
                misses.append(float(np.hypot(*(_line_at(tracks[a], first[b], head=False) - heads[b]))))
            if long_enough[b]:
                misses.append(float(np.hypot(*(_line_at(tracks[b], last[a], head=True) - tails[a]))))
            if min(misses) <= gate and max(misses) <= 2 * gate:
                options.append((float(np.mean(misses)), a, b))
    after: dict[int, int] = {}
    taken = set()
    for _, a, b in sorted(options):                    # best first; each end and each start once
        if a not in after and b not in taken:
            after[a] = b
            taken.add(b)
    before = set(after.values())
    joined = []
    for a in range(len(tracks)):
        if a in before:
            continue                                   # part of a chain begun earlier
        chain = {"zs": [], "ys": [], "xs": []}
        k = a
        while True:
            for key in chain:
                chain[key].extend(tracks[k][key])
            if k not in after:
                break
            k = after[k]
        joined.append(chain)
    return joined


def _predictions(tracks: list[dict], active: list[int], z: int) -> np.ndarray:
    """Each active track's centre at slice z (A, 2): a straight line through its last ``_HISTORY``
    detections, least squares for all tracks at once; the last detection where there are fewer than 3."""
    n = len(active)
    zs = np.full((n, _HISTORY), np.nan)
    yx = np.zeros((n, _HISTORY, 2))
    for row, t in enumerate(active):
        tr = tracks[t]
        m = min(_HISTORY, len(tr["zs"]))
        zs[row, :m] = tr["zs"][-m:]
        yx[row, :m, 0] = tr["ys"][-m:]
        yx[row, :m, 1] = tr["xs"][-m:]
    have = np.isfinite(zs)
    count = have.sum(axis=1)
    last = yx[np.arange(n), np.maximum(count - 1, 0)]
    w = have.astype(float)
    zc = np.where(have, zs, 0.0)
    mz = (w * zc).sum(axis=1) / np.maximum(count, 1)
    dz = np.where(have, zc - mz[:, None], 0.0)
    myx = (w[:, :, None] * yx).sum(axis=1) / np.maximum(count, 1)[:, None]
    var = (dz**2).sum(axis=1)
    slope = (dz[:, :, None] * (yx - myx[:, None, :])).sum(axis=1) / np.where(var > 0, var, 1.0)[:, None]
    line = myx + slope * (z - mz)[:, None]
    return np.where((count >= 3)[:, None] & (var > 0)[:, None], line, last)


def _slice_noise(volume, plan: SegmentationPlan, n_pairs: int = 8, lag: int = 2) -> float:
    """Noise of the denoised slices (intensity units), from the differences between slices ``lag``
    apart (robust deviation over sqrt 2): the fibres barely move over two slices, and the noise of
    slices two apart is independent (a reconstruction often correlates the noise of neighbouring
    slices: in the qim3d fibre volume, lag 1 gives 0.73 of lags 2-3)."""
    nz = volume.shape[0]
    y0, y1, x0, x1 = plan.roi
    lag = min(lag, nz - 1)
    if lag < 1:
        return plan.noise * (plan.foreground - plan.background)
    picks = np.unique(np.linspace(0, nz - 1 - lag, min(nz - lag, n_pairs)).round().astype(int))
    return _noise_between(volume, picks, lag,
                          lambda image: denoise_slice(image[y0:y1, x0:x1], plan.denoise, plan.sigma_px))


def _noise_between(volume, picks, lag, prepare) -> float:
    """The robust deviation of ``prepare(slice k) - prepare(slice k + lag)`` over ``picks``, over sqrt 2:
    the noise of one prepared slice where the structure barely changes over ``lag`` slices."""
    diffs = [(prepare(volume[int(k)]) - prepare(volume[int(k) + lag])).ravel() for k in picks]
    return robust_sigma(np.concatenate(diffs)) / math.sqrt(2)


def _residuals(volume, plan: SegmentationPlan, tracks: pd.DataFrame, spacing, noise: float):
    """Per slice and per filament, the RMS misfit of the round-section model of the tracks, in noise units.

    In each slice the levels are fitted with the model: ``I = background + contrast * M`` by least
    squares over the slice's pixels, M the model occupancy of the tracked sections (the classes of a
    low-contrast packing overlap too much for their medians to be the levels). A lost or doubled
    fibre leaves a section's worth of pixels that two levels cannot explain. Returns the slice
    table, the per-filament residuals and the worst slice (occupancies on the fitted levels), and
    the median fitted (background, foreground).
    """
    y0, y1, x0, x1 = plan.roi
    # sections whose centre lies within a pixel of the image's side have no maximum there and are not
    # always detected: pixels within a diameter and a pixel of the sides are left out of the comparison
    band = int(math.ceil(plan.diameter_px)) + 1
    yy, xx = np.mgrid[y0:y1, x0:x1]
    inner = ((yy >= y0 + band) & (yy < y1 - band) & (xx >= x0 + band) & (xx < x1 - band)).ravel()
    if not inner.any():
        inner[:] = True
        band = 0
    inner_shape = (y1 - y0 - 2 * band, x1 - x0 - 2 * band)
    r = plan.diameter_px / 2
    disc = np.add.outer(np.arange(-int(r), int(r) + 1) ** 2, np.arange(-int(r), int(r) + 1) ** 2) <= r * r
    pts = np.column_stack([yy.ravel(), xx.ravel()])[inner].astype(np.float64)
    d_mm = plan.diameter_px * math.sqrt(spacing[1] * spacing[2])
    single = math.pi * plan.diameter_px**2 / 4
    scale = np.asarray(spacing[1:], np.float64)
    half = plan.diameter_px / 2
    by_z = dict(tuple(tracks.groupby("z")))

    def slice_data(z):
        """The compared pixels' denoised intensities and the slice's sections (ids, centres, slopes)."""
        intensity = denoise_slice(volume[z][y0:y1, x0:x1], plan.denoise, plan.sigma_px).ravel()[inner]
        t = by_z.get(z)
        if t is None or not len(t):
            return intensity.astype(np.float64), np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 2))
        return (intensity.astype(np.float64), t.filament.to_numpy(), t[["y", "x"]].to_numpy(np.float64),
                t[["slope_y", "slope_x"]].to_numpy(np.float64) * scale / spacing[0])

    # the blur of the sections' edges (the scanner's and the denoising's together), fitted on a few slices
    nz = volume.shape[0]
    picks = np.unique(np.linspace(0, nz - 1, min(nz, 4)).round().astype(int))
    win_rows, win_cols = _central_window((y1 - y0, x1 - x0), band)
    window = np.zeros((y1 - y0, x1 - x0), bool)
    window[win_rows, win_cols] = True
    window = window.ravel()[inner]
    edges = [0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0, 2.5, 3.0]
    samples = [(intensity[window], centres, slopes) for intensity, ids, centres, slopes in map(slice_data, picks)
               if len(ids) and window.any()]
    edge = 1.0
    if samples:
        edge = edges[int(np.argmin([sum(_section_misfit(pts[window], inten, c, s, d_mm / 2, scale, e)
                                        for inten, c, s in samples) for e in edges]))]
    rows, per_filament, worst, levels = [], {}, None, []
    for z in range(nz):
        intensity, ids, centres, slopes = slice_data(z)
        model, own, _ = _occupancy(pts, np.zeros(len(pts)), centres, slopes, d_mm / 2, scale, edge)
        if np.ptp(model) > 0:
            background, contrast = _levels(model, intensity)
        else:
            contrast, background = plan.foreground - plan.background, plan.background
        contrast = max(float(contrast), 1e-12)
        levels.append((background, background + contrast))
        data = (intensity - background) / contrast
        # each section's filament: the data (clipped to [0, 1]) over the pixels where it is the largest term
        mass = np.bincount(own[own >= 0], np.clip(data[own >= 0], 0.0, 1.0), len(ids))
        sq = (intensity - background - contrast * model) ** 2
        residual = float(np.sqrt(sq.mean()) / noise)
        area = single * np.sqrt(1.0 + (slopes**2).sum(axis=1))
        near_side = ((centres[:, 0] - y0 < band + half) | (y1 - 1 - centres[:, 0] < band + half)
                     | (centres[:, 1] - x0 < band + half) | (x1 - 1 - centres[:, 1] < band + half))
        rows.append({"z": z, "n_sections": len(ids), "n_pixels": len(pts), "residual": residual,
                     "unexplained": _missing_sections(data - model, inner_shape, disc),
                     "unsupported": int(np.count_nonzero((mass < 0.5 * area) & ~near_side))})
        if worst is None or residual > worst["residual"]:
            worst = {"z": z, "yx": pts.astype(np.int32), "data": data.astype(np.float32),
                     "model": np.asarray(model, np.float32), "noise": float(noise / contrast), "residual": residual}
        if len(ids):
            total = np.bincount(own[own >= 0], sq[own >= 0], len(ids))
            count = np.bincount(own[own >= 0], minlength=len(ids))
            for j, fid in enumerate(ids):
                if count[j]:
                    per_filament[(int(fid), z)] = float(np.sqrt(total[j] / count[j]) / noise)
    background, foreground = np.median(np.array(levels), axis=0)
    return pd.DataFrame(rows, columns=SLICE_MEASURED), per_filament, worst, (background, foreground), edge


def _missing_sections(residual: np.ndarray, shape, disc) -> int:
    """Sections the model leaves out: places where the residual (data less model, occupancy units),
    averaged over a section's disc, exceeds half a section (a matched filter: one pixel's noise
    does not reach it, a lost fibre's section does). Counted as connected regions."""
    mean = ndimage.correlate(residual.reshape(shape), disc / disc.sum(), mode="constant")
    return int(ndimage.label(mean > 0.5)[1])


def track_packing(volume, voxel_size_mm, *, diameter_mm: float | None = None, threshold: float | None = None,
                  denoise: str = "gaussian", sigma_px: float = 1.0, progress: bool = False) -> TrackingResult:
    """Detect and link every fibre of a dense packing (see the module's docstring).

    Parameters
    ----------
    volume : array-like (z, y, x)
        Read a slab of slices at a time.
    voxel_size_mm : (dz, dy, dx)
    diameter_mm, threshold : optional; default from :func:`plan_packing` (said so in the warnings).
        The threshold applies to the detection filter's output.
    denoise, sigma_px : how single slices are denoised for the model residual (see
        :func:`ctbundle.segment.plan_segmentation`).

    Returns
    -------
    TrackingResult
        ``n_filaments`` is the number of tracks; ``start_slice`` is 0.
    """
    nz, ny, nx = volume.shape
    spacing = tuple(float(s) for s in voxel_size_mm)
    plan, slope, notes = plan_packing(volume, spacing, diameter_mm=diameter_mm, threshold=threshold,
                                      denoise=denoise, sigma_px=sigma_px)
    found, flags = list(notes), []
    d_px = plan.diameter_px
    centres = detect_centres(volume, plan, slope, progress=progress)
    linked = link_centres(centres, d_px)
    tracks, quality = close_gaps(linked.assign(area=np.nan, major=np.nan, minor=np.nan, tilt_deg=np.nan)
                                  [linked.filament >= 0])
    # each track's local slope (px per slice) from a centred difference of its smoothed path
    tracks = tracks.sort_values(["filament", "z"], ignore_index=True)
    for axis in ("y", "x"):
        smooth = tracks.groupby("filament")[axis].transform(
            lambda s: s.rolling(int(max(3, d_px)), center=True, min_periods=1).mean())
        tracks[f"slope_{axis}"] = smooth.groupby(tracks.filament).transform(
            lambda s: np.gradient(s.to_numpy()) if len(s) > 1 else 0.0)
    noise = _slice_noise(volume, plan)
    slices, per_filament, worst, (background, foreground), edge = _residuals(volume, plan, tracks, spacing, noise)
    plan = replace(plan, background=float(background), foreground=float(foreground),
                   noise=float(noise / max(foreground - background, 1e-12)))
    tracks["residual"] = [per_filament.get((int(f), int(z)), np.nan) for f, z in zip(tracks.filament, tracks.z)]
    cross = _cross_sections(linked, tracks, plan, spacing, volume)
    tracks = tracks.drop(columns=["slope_y", "slope_x"])
    by_filament = tracks.groupby("filament").residual
    quality["residual_median"] = quality.filament.map(by_filament.median()).to_numpy(float)
    quality["residual_max"] = quality.filament.map(by_filament.max()).to_numpy(float)
    quality = track_ends(quality, tracks, (0, nz - 1), [], (ny, nx), d_px)
    short = int((linked.filament < 0).sum())
    if short:
        flags.append("unexplained_blobs")
        found.append(f"{short} detections belong to tracks shorter than {_MIN_LENGTH:g} diameters; they are kept "
                     f"with filament = -1")
    # within a diameter of the image's sides a section is cut and often missed; judge the detection
    # of every fibre over the slices where its centre lies farther inside
    inside = ((tracks.y >= d_px) & (tracks.y <= ny - 1 - d_px) & (tracks.x >= d_px) & (tracks.x <= nx - 1 - d_px))
    seen = (~tracks.interpolated)[inside].groupby(tracks.filament[inside]).agg(["mean", "size"])
    poor = seen[(seen["size"] >= _MIN_LENGTH * d_px) & (seen["mean"] < 0.95)]
    if len(poor):
        flags.append("filaments_lost")
        found.append(f"{len(poor)} of {len(quality)} fibres detected in less than 95% of their slices more than a "
                     f"diameter inside the image: " + ", ".join(f"{int(f)} ({100 * m:.0f}%)"
                                                                for f, m in poor["mean"].items()))
    slices["blank"] = False
    slices["poor_fit"] = poor_fit_runs(slices)
    bad = slices[slices.poor_fit]
    if len(bad):
        flags.append("model_residual")
        found.append(f"the tracked sections do not explain {len(bad)} slices ({slice_ranges(bad.z.to_numpy())}; "
                     f"residual up to {bad.residual.max():.1f} noise deviations); see slices.csv")
    lost = quality[(quality.end_low == "lost") | (quality.end_high == "lost")]
    if len(lost):
        flags.append("tracks_incomplete")
        found.append(f"{len(lost)} of {len(quality)} tracks end inside the image, away from its sides and ends "
                     f"(the fibre was lost there, or a track was broken in two)")
    issue(found)
    return TrackingResult(cross_sections=cross, tracks=tracks, quality=quality, n_filaments=len(quality),
                          start_slice=0, excluded=(), plan=plan, warnings=tuple(found), flags=tuple(flags),
                          slices=slices, worst_slice=worst, mode="packing", scan_kind="dense packing")


def _cross_sections(linked: pd.DataFrame, tracks: pd.DataFrame, plan, spacing, volume) -> pd.DataFrame:
    """Cross-section rows of the detections (see the module's docstring)."""
    slope = tracks.set_index(["filament", "z"])[["slope_y", "slope_x"]]
    key = pd.MultiIndex.from_arrays([linked.filament, linked.z])
    s = slope.reindex(key).fillna(0.0).to_numpy()
    sy, sx = s[:, 0] * spacing[1] / spacing[0], s[:, 1] * spacing[2] / spacing[0]
    d = plan.diameter_px
    out = linked.copy()
    out["area"], out["intensity_area"] = _section_areas(volume, plan, linked)
    out["major"] = d * np.sqrt(1 + sy**2 + sx**2)
    out["minor"] = d
    # regionprops' orientation (major axis from the row axis, -pi/2 to pi/2) and the bundle tracker's
    # tilt direction from it
    orientation = (np.arctan2(sx, sy) + np.pi / 2) % np.pi - np.pi / 2
    out["orientation"] = orientation
    out["tilt_deg"] = np.degrees(np.arctan(np.hypot(sy, sx)))
    out["tilt_direction_deg"] = np.degrees(np.arctan2(np.cos(orientation), np.sin(orientation))) % 180.0
    out["blob"], out["blob_filaments"], out["blob_area"] = -1, 0, 0
    out["centreline_shift_px"] = 0.0  # detected centres are not moved (a packing's fibres are nearly straight)
    return out[CROSS_SECTION_COLUMNS].sort_values(["z", "filament"], kind="stable", ignore_index=True)


def _section_areas(volume, plan, linked):
    """Pixels above the threshold within d/2 of each detection's nearest pixel, and the sum of their
    occupancies (each slice at once, from a disc of offsets)."""
    y0, y1, x0, x1 = plan.roi
    r = plan.diameter_px / 2
    k = int(math.ceil(r))
    oy, ox = np.mgrid[-k:k + 1, -k:k + 1]
    inside = oy**2 + ox**2 <= r * r
    oy, ox = oy[inside], ox[inside]
    area = np.zeros(len(linked))
    mass = np.zeros(len(linked))
    for z, rows in linked.groupby("z"):
        smooth = denoise_slice(volume[int(z)][y0:y1, x0:x1], plan.denoise, plan.sigma_px)
        occ = np.clip((smooth - plan.background) / (plan.foreground - plan.background), 0, 1)
        above = smooth > plan.threshold
        cy = np.round(rows.y.to_numpy()).astype(int)[:, None] + oy[None, :] - y0
        cx = np.round(rows.x.to_numpy()).astype(int)[:, None] + ox[None, :] - x0
        ok = (cy >= 0) & (cy < y1 - y0) & (cx >= 0) & (cx < x1 - x0)
        cy, cx = np.where(ok, cy, 0), np.where(ok, cx, 0)
        area[rows.index] = (above[cy, cx] & ok).sum(axis=1)
        mass[rows.index] = np.where(ok, occ[cy, cx], 0.0).sum(axis=1)
    return area, mass
