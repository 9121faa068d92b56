"""Track every filament through z: one loop that splits merged blobs with what tracking knows.

Inside a tight bundle there is often no intensity valley between touching
filaments and a merged blob's distance transform has one maximum for several
filaments, so detecting centres from scratch in each slice fails. ctbundle uses
the positions predicted from the slices already tracked as markers instead:

1. **Start** in the cleanest slice near an end of the volume, where every blob
   is one isolated oblique section (or, failing that, the slice with the fewest
   merged blobs, split by area and k-means, and flagged).
2. **Predict** each filament's centre in the next slice by straight-line fits
   over its last ten centres, of radius and azimuth about the bundle's centre
   (inside the bundle every filament turns about the axis at nearly one rate)
   or of x and y (a fan-out), whichever fits better; where neither fits (a
   fan-out bending into the helix) only the last four; a filament without
   history turns with the median rate of the others (the common rotation).
3. **Assign** predicted filaments to the slice's blobs by one global
   assignment (``scipy.optimize.linear_sum_assignment``) whose cost is the
   distance from a prediction to a blob, with as many slots per blob as its
   area holds sections plus penalised spare slots, half as many again (a
   dense bundle packs its sections tighter than their expected areas).
4. **Measure** an isolated blob by its intensity-weighted centroid. Split a
   blob that holds several filaments by Lloyd iterations of an elliptical
   Voronoi partition of its pixels, started from the predictions, each
   filament's metric being the oblique section its motion implies (semi-minor
   d/2, semi-major (d/2)/cos(tilt) along the direction of motion); then refine
   the centres, and the sections' shapes, by fitting the blurred union of those
   sections to the pixel occupancies of the blob and of its halo below the
   threshold (:func:`_fit_union`). Each section is the cut of a tube about a
   locally parabolic centreline, so a helical filament's section is curved along
   the circle it turns on (the curvature comes from the turning rate of step 2);
   fitted centres are kept 0.7 d apart. That fit stays exact where long oblique
   sections overlap (a partition is biased there by pixels, up to 3 pixels in
   the fan-outs), and it corrects the shape the motion implies where a filament
   bends, which a fit of the last slices' motion gives late.
5. **Gap closing**: a filament that is missed (no blob, or a cell too small or
   too far from its prediction) keeps its prediction and is bridged by linear
   interpolation between its detections, flagged ``interpolated``. A blob no
   filament claimed that looks like one section goes to a filament not found in
   that slice (:meth:`_Tracker._unexplained`), so a filament whose prediction
   drifted is found again.
6. **Ambiguous stretches**: pairs of long, nearly parallel sections merged side
   by side (:meth:`_Tracker._note_ambiguous`) are flagged ``identities_uncertain``
   and, after the loop, checked against the straight fan-outs beyond them; an
   exchange of the two identities there is undone (:func:`_repair_swaps`). Tracks
   whose detected centres come closer than the fit allows (:func:`_crowded_runs`)
   raise the same flag.
7. **Centreline**: a curved filament's section is off-centre (up to 2.6 px on a sharply
   bending fan-out), so every centre is moved onto the centreline by the curvature its
   measurement did not assume, taken from the track (:func:`_centreline_correction`).
8. **Say when unsure**: every slice is compared with the model of its tracked
   sections (:meth:`_Tracker._residual`: ``slices``, flag ``model_residual``),
   and each track's ends are classified (:func:`_track_ends`: ``volume``,
   ``clamp``, ``left_field_of_view`` or ``lost``), its detections counted over
   every slice where it must be (flags ``filaments_lost``, ``tracks_incomplete``).

A dense packing of many fibres (a composite's ply, a crop inside a packing) is another scene,
tracked by :mod:`ctbundle.packing` (detection along the fibres, then linking); :func:`track_volume`
hands a volume to it where its ``mode`` says so (see there).

The loop runs from the start slice to both ends; slices that show clamps (a
blob far larger than any bundle section) end the pass and are reported. The
per-slice segmentation it consumes is computed in parallel
(:func:`ctbundle.segment.iter_segmented`); the loop itself is sequential, so
the result does not depend on the number of workers.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd
from scipy import ndimage
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from . import _kernels
from .columns import CROSS_SECTION_COLUMNS, QUALITY_COLUMNS, SLICE_COLUMNS, TRACK_COLUMNS, TRACK_SECTION_COLUMNS
from .segment import (NothingBrighter, SegmentationPlan, SliceBlobs, axes_of, ellipse_from_moments,
                      iter_segmented, pixel_covariance, plan_segmentation)

__all__ = ["TrackingResult", "track_volume", "CROSS_SECTION_COLUMNS", "TRACK_COLUMNS"]  # columns: ctbundle.columns

# slices whose tracked sections leave more than this many noise deviations (RMS) unexplained, in runs of
# POOR_FIT_RUN or more, are flagged ``model_residual`` (see _poor_fit)
RESIDUAL_LEVEL = 5.0
POOR_FIT_RUN = 3

_HISTORY = 10         # detected centres used for the prediction fit
_LLOYD_ITERATIONS = 5
_KINK_RESIDUAL_PX = 0.5  # RMS misfit of the history beyond which the motion changed (a kink)
_PARALLEL_COS = math.cos(math.radians(35.0))  # sections closer than this to parallel slide along each other
_AMBIGUOUS_RUN = 5       # consecutive slices of such a pair that make its identities uncertain
_SWAP_MARGIN = 3         # slices between an ambiguous run and the positions that judge a swap in it
_START_RESTARTS = 3      # k-means starts of the start slice's split (a farthest-point one, then k-means++)
_START_MOVES = 3         # sections tried for each move of the start slice's split (cheapest removals first)
_START_MOVES_MAX_K = 48  # blobs of more sections are split without moves (each move refits all of them)
_MIN_SEPARATION = 0.7    # diameters: fitted centres in one blob are kept at least this far apart
_CROWDED_RUN = 2         # slices in which two detected centres closer than _MIN_SEPARATION make identities uncertain


@dataclass(frozen=True)
class TrackingResult:
    """Cross-sections and tracks of one volume (voxel units).

    cross_sections : one row per measured section: ``z, y, x`` (where the filament's centreline
        crosses the slice: the section's intensity-weighted centroid, or the centre of its fitted
        model in a merged blob, moved by ``centreline_shift_px`` where the centreline curves, see
        :func:`_centreline_correction`), ``area`` (pixels), ``intensity_area`` (sum of occupancy
        weights, the partial-volume area), ``major, minor, orientation`` (ellipse
        by regionprops' definitions), ``tilt_deg`` = arccos(minor/major) and
        ``tilt_direction_deg``, ``blob`` (label of the connected blob in its
        slice), ``blob_filaments`` (how many filaments that blob held),
        ``blob_area``, ``filament`` (-1 for a blob no filament explains), ``centreline_shift_px``.
    tracks : one row per filament and slice from its first to its last detection:
        ``filament, z, y, x, interpolated`` and the section's ``area, major,
        minor, tilt_deg`` where it was measured.
    quality : one row per filament: ``z_first, z_last, n_slices, n_detected,
        fraction_detected`` (of its own slices), ``longest_gap, largest_jump_px``
        (largest in-plane step between neighbouring slices), ``end_low, end_high``
        (why the track ends: ``volume``, ``clamp``, ``left_field_of_view`` or
        ``lost``), ``n_expected`` (slices where it must exist: out to the tracked
        range where an end is ``lost``) and ``coverage = n_detected / n_expected``.
    start_slice : where tracking started; ``excluded`` : ranges of slices left
        out (clamps), as (first, last) inclusive.
    slices : one row per tracked slice: ``z, n_sections`` (filaments modelled there),
        ``n_pixels`` (blob and halo pixels compared), ``residual`` (RMS of the data less the
        model of the tracked sections, in units of the noise: about 1 where the sections explain
        the slice), ``unexplained`` (how many sections' worth of filament pixels no tracked
        section covers), ``unsupported`` (tracked sections with less than half their area on
        filament), ``poor_fit`` (the slice counts towards the flag ``model_residual``).
        ``tracks`` carries the residual per filament and slice (``residual``, over the pixels its
        section dominates) and ``quality`` its median and maximum.
    worst_slice : the slice with the largest residual, as compared: ``z``, ``yx`` (pixels, (P, 2)),
        ``data`` and ``model`` (occupancies at those pixels) and ``noise`` (occupancy units); None
        when nothing was compared.
    mode : ``"bundle"`` (n filaments followed from clamp to clamp) or ``"packing"`` (the fibres of a
        dense packing detected and linked, :mod:`ctbundle.packing`).
    """

    cross_sections: pd.DataFrame
    tracks: pd.DataFrame
    quality: pd.DataFrame
    n_filaments: int
    start_slice: int
    excluded: tuple[tuple[int, int], ...]
    plan: SegmentationPlan
    warnings: tuple[str, ...] = ()
    flags: tuple[str, ...] = ()
    slices: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=SLICE_COLUMNS))
    worst_slice: dict | None = None
    mode: str = "bundle"


@dataclass
class _Filament:
    id: int
    zs: list = field(default_factory=list)       # detected centres, in tracking order
    ys: list = field(default_factory=list)
    xs: list = field(default_factory=list)
    last: tuple = (0, 0.0, 0.0)                  # (z, y, x) last predicted or detected
    shape: np.ndarray | None = None               # metric (mm^-2) of the last measured section
    missing: int = 0
    active: bool = True

    def add(self, z, y, x, shape=None):
        self.zs.append(z)
        self.ys.append(y)
        self.xs.append(x)
        self.last = (z, y, x)
        self.missing = 0
        if shape is not None:
            self.shape = shape


def _linear_fit(t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Least-squares straight lines ``values ~ a + b t`` for every column: returns rows (a, b)."""
    tm = t.mean()
    dt = t - tm
    denom = float(dt @ dt)
    vm = values.mean(axis=0)
    slope = (dt @ (values - vm)) / denom if denom > 0 else np.zeros(values.shape[1])
    return np.vstack([vm - slope * tm, slope])


def _metric(velocity, d_mm, spacing):
    """Inverse-squared-axes matrix (mm^-2) of the oblique section implied by a velocity (px/slice): semi-minor
    d/2, semi-major (d/2) sqrt(1 + |s|^2) along the in-plane slope s (see :func:`_metrics_of`)."""
    dz, dy, dx = spacing
    if velocity is None:
        return np.eye(2) / (d_mm / 2.0) ** 2
    slope = np.array([[velocity[0] * dy / dz, velocity[1] * dx / dz]])
    return _metrics_of(slope, d_mm / 2.0)[0]


def _partition(coords, weights, seeds, metrics, spacing_yx, q_max=1.6, iterations=_LLOYD_ITERATIONS):
    """Lloyd iterations of the elliptical Voronoi partition of one blob's pixels.

    Each pixel belongs to the section nearest in that section's own metric (the
    oblique section its motion implies), if within ``q_max`` of it; each centre moves
    to the intensity-weighted centroid of its pixels, until no centre moves more than
    0.01 pixel. Returns the final centres (m, 2) and membership (m, P) booleans of the
    final centres; with ``iterations=0`` only the partition of the given centres.
    """
    centres, label = _kernels.lloyd(np.asarray(coords, np.float64), np.asarray(weights, np.float64),
                                    np.array(seeds, np.float64), np.ascontiguousarray(metrics, np.float64),
                                    np.asarray(spacing_yx, np.float64), float(q_max), int(iterations))
    return centres, label[None, :] == np.arange(len(centres))[:, None]


def _slopes_of(metrics, a_mm):
    """In-plane slopes (mm per mm of z, (m, 2)) of the sections with metrics (m, 2, 2) and semi-minor a.

    A section of a cylinder of radius a whose axis has slope s has the metric
    ``M = (I - s s^T / (1 + |s|^2)) / a^2``; the sign of s is immaterial.
    """
    p, q, r = metrics[:, 0, 0], metrics[:, 0, 1], metrics[:, 1, 1]       # the 2 x 2 eigenproblem in closed form
    root = np.hypot(0.5 * (p - r), q)
    small, large = 0.5 * (p + r) - root, 0.5 * (p + r) + root          # the major axis has the small eigenvalue
    angle = 0.5 * np.arctan2(2.0 * q, p - r)                           # the large eigenvalue's eigenvector
    length = np.sqrt(np.maximum(large / np.maximum(small, 1e-300) - 1.0, 0.0))
    return np.column_stack([-np.sin(angle), np.cos(angle)]) * length[:, None]


def _metrics_of(slopes, a_mm):
    """Inverse of :func:`_slopes_of`: metrics (m, 2, 2) in mm^-2."""
    n = 1.0 + (slopes**2).sum(axis=1)
    return (np.eye(2)[None] - slopes[:, :, None] * slopes[:, None, :] / n[:, None, None]) / a_mm**2


def _fit_union(coords, weights, centres, slopes, a_mm, spacing_yx, edge_px, *, curvatures=None, fit_shape=True,
               slope_weight=1.0, iterations=3, min_separation_px=0.0, separation_weight=4.0):
    """Centres (and shapes) of the oblique sections whose union best explains a merged blob.

    Each filament's section is the cut of a cylinder of radius ``a_mm`` whose axis has the
    in-plane slope ``s`` (mm per mm of z): an ellipse of semi-minor a and semi-major
    a sqrt(1 + |s|^2) along s. Alone it gives the occupancy ``E_i = erfc(d_i / (sqrt(2) edge_px)) / 2``
    at a pixel whose signed distance from its edge is ``d_i``; the union gives ``min(1, sum_i E_i)``:
    two sections touching share a pixel's volume, and their partial occupancies add (the product
    union ``1 - prod_i (1 - E_i)`` leaves a dip along every contact that the data do not show; fitted
    to touching pairs it biased their centres 0.1 px towards each other, 0.03 px with the sum,
    measured 2026-12-16). The centres, and with
    ``fit_shape`` the slopes too, are fitted to the pixel occupancies (pass the halo below the
    threshold with the blob: the edge profile is then seen whole) by Gauss-Newton steps on all
    sections together. The slopes are pulled towards the given ones (the motion's) with
    ``slope_weight`` (occupancy^2 per unit slope^2), which holds them where a section's ends are
    hidden in its neighbours; where an end is seen, the fit corrects the shape the motion implies,
    which lags where a filament bends (the junction of a fan-out and the bundle). A section sees
    the pixels within 1.3 times its semi-major axis plus 4 pixels of its starting centre; a step
    moves a centre by at most a pixel and a slope by at most 0.3; the fit stops when no centre
    moves more than 0.01 pixel (and no slope more than 0.001), or after ``iterations`` steps.

    Returns the centres (m, 2) and slopes (m, 2).
    """
    curvatures = np.zeros((len(centres), 2)) if curvatures is None else np.asarray(curvatures, np.float64)
    return _kernels.union_fit(np.asarray(coords, np.float64), np.asarray(weights, np.float64),
                              np.array(centres, np.float64), np.array(slopes, np.float64), curvatures, float(a_mm),
                              np.asarray(spacing_yx, np.float64), float(edge_px), bool(fit_shape),
                              float(slope_weight), int(iterations), float(min_separation_px),
                              float(separation_weight))


def _single_like(coords, d_px, spacing_yx):
    """One convex oblique section: minor axis close to d, area close to its ellipse's."""
    if len(coords) < 0.5 * math.pi * d_px**2 / 4:
        return False
    e = ellipse_from_moments(coords, spacing_yx)
    ellipse_area = math.pi / 4 * e["axis_major_length"] * e["axis_minor_length"]
    return 0.8 * d_px <= e["axis_minor_length"] <= 1.25 * d_px and abs(len(coords) / ellipse_area - 1) < 0.12


def _axes_batch(cyy, cyx, cxx):
    """``segment._axes`` for many covariances at once: 4 sqrt(eigenvalues) and the orientation."""
    half_trace = 0.5 * (cyy + cxx)
    root = np.sqrt(np.maximum(0.0, (0.5 * (cyy - cxx)) ** 2 + cyx**2))
    l1, l2 = half_trace + root, np.maximum(0.0, half_trace - root)
    return 4.0 * np.sqrt(l1), 4.0 * np.sqrt(l2), 0.5 * np.arctan2(2.0 * cyx, cyy - cxx)


def _cell_rows(z, coords, weights, member, spacing_yx, blob, blob_area, filaments, blob_filaments=None):
    """Cross-section rows of the cells ``member`` (m, P booleans) of one blob, filament ids ``filaments``.

    The definitions of :func:`ctbundle.segment.ellipse_from_moments` (regionprops' axes from the
    binary moments, the tilt from the weighted ones in physical units), for all cells at once.
    ``blob_filaments`` defaults to the number of cells.
    """
    pts = coords.astype(np.float64)
    w = weights.astype(np.float64)
    sy, sx = (float(v) for v in spacing_yx)
    b = member.astype(np.float64)
    rows = []
    for wt in (b, b * w[None, :]):  # binary moments (regionprops' axes), weighted ones (the tilt)
        tot = wt.sum(axis=1)
        safe = np.maximum(tot, 1e-300)
        my, mx = wt @ pts[:, 0] / safe, wt @ pts[:, 1] / safe
        cyy = wt @ pts[:, 0] ** 2 / safe - my**2
        cyx = wt @ (pts[:, 0] * pts[:, 1]) / safe - my * mx
        cxx = wt @ pts[:, 1] ** 2 / safe - mx**2
        rows.append((tot, my, mx, cyy, cyx, cxx))
    (area, *_, byy, byx, bxx), (mass, cy, cx, wyy, wyx, wxx) = rows
    major, minor, orientation = _axes_batch(byy, byx, bxx)
    pmaj, pmin, porient = _axes_batch(wyy * sy * sy, wyx * sy * sx, wxx * sx * sx)
    with np.errstate(invalid="ignore", divide="ignore"):
        tilt = np.degrees(np.arccos(np.clip(pmin / pmaj, 0.0, 1.0)))
    direction = np.degrees(np.arctan2(np.cos(porient), np.sin(porient))) % 180.0
    out = []
    for j, fid in enumerate(filaments):
        out.append({"z": z, "y": float(cy[j]), "x": float(cx[j]), "area": int(area[j]),
                    "intensity_area": float(mass[j]), "major": float(major[j]), "minor": float(minor[j]),
                    "orientation": float(orientation[j]), "tilt_deg": float(tilt[j]),
                    "tilt_direction_deg": float(direction[j]), "blob": blob,
                    "blob_filaments": len(filaments) if blob_filaments is None else blob_filaments,
                    "blob_area": blob_area, "filament": fid})
    return out


def _cell_row(z, coords, weights, spacing_yx, blob, blob_filaments, blob_area, filament):
    """The cross-section row of one whole blob: :func:`_cell_rows` for a single cell, in scalars (the
    tracker measures an isolated section this way in most slices; the matrix form costs 5 times more)."""
    pts = coords.astype(np.float64)
    w = weights.astype(np.float64)
    sy, sx = (float(v) for v in spacing_yx)
    y, x = pts[:, 0], pts[:, 1]
    yy, yx, xx = y * y, y * x, x * x
    n = len(pts)
    area = max(float(n), 1e-300)
    my, mx = y.sum() / area, x.sum() / area
    major, minor, orientation = axes_of(yy.sum() / area - my * my, yx.sum() / area - my * mx,
                                        xx.sum() / area - mx * mx)
    mass = float(w.sum())
    safe = max(mass, 1e-300)
    cy, cx = float(w @ y) / safe, float(w @ x) / safe
    pmaj, pmin, porient = axes_of((float(w @ yy) / safe - cy * cy) * sy * sy,
                                  (float(w @ yx) / safe - cy * cx) * sy * sx,
                                  (float(w @ xx) / safe - cx * cx) * sx * sx)
    tilt = math.degrees(math.acos(min(max(pmin / pmaj, 0.0), 1.0))) if pmaj > 0 else math.nan
    direction = math.degrees(math.atan2(math.cos(porient), math.sin(porient))) % 180.0
    return {"z": z, "y": cy, "x": cx, "area": n, "intensity_area": mass, "major": major, "minor": minor,
            "orientation": orientation, "tilt_deg": tilt, "tilt_direction_deg": direction, "blob": blob,
            "blob_filaments": blob_filaments, "blob_area": blob_area, "filament": filament}


class _Tracker:
    """State of one tracking run: the filaments, their rows, and the slice loop."""

    def __init__(self, plan: SegmentationPlan, spacing, shape_yx, n_filaments):
        self.plan = plan
        self.spacing = spacing
        self.spacing_yx = spacing[1:]
        self.shape_yx = shape_yx
        self.d_px = plan.diameter_px
        self.d_mm = plan.diameter_px * math.sqrt(spacing[1] * spacing[2])
        # edge width of a section in the segmented image: the denoising blur, at least half a pixel
        self.edge_px = max(0.5, plan.sigma_px if plan.denoise == "gaussian" else 0.5)
        self.n_target = n_filaments
        self.filaments: list[_Filament] = []
        self.rows: list[dict] = []
        self.centres: list[tuple[int, np.ndarray]] = []   # bundle centre per tracked slice, in order
        self.centre_of: dict[int, np.ndarray] = {}
        self.unexplained_slices = 0
        self.ambiguous: list[tuple[int, int, int]] = []   # (z, filament, filament): see _note_ambiguous
        self.slice_slopes: dict[int, np.ndarray] = {}       # filament -> slope of its section in this slice
        self.slice_quality: list[dict] = []                 # see _residual
        self.filament_residual: dict[tuple[int, int], float] = {}
        self.worst_slice: dict | None = None                # see TrackingResult.worst_slice
        self.foreign_area = np.inf

    # -- one slice -------------------------------------------------------------------------------
    def step(self, blobs: SliceBlobs):
        """Predict, assign, measure and record every active filament in one slice."""
        z = blobs.z
        active = [f for f in self.filaments if f.active]
        preds, metrics, curvatures = self._predict(active, z)
        owner = self._assign(blobs, preds, metrics)
        self.slice_slopes = {}
        for b in sorted(set(owner.values())):
            self._measure(blobs, b, [k for k, bb in owner.items() if bb == b], active, preds, metrics, curvatures)
        for k, f in enumerate(active):
            if k not in owner:
                self._miss(f, z, preds[k])
        foreign = self._unexplained(blobs, set(owner.values()))
        self._residual(blobs, active, metrics, curvatures, foreign)
        self._record_centre(z)

    def _residual(self, blobs: SliceBlobs, active, metrics, curvatures, foreign=()):
        """How well the sections tracked in this slice explain its pixels, in units of the noise.

        The model is the fitted union of every filament's section where it is this slice (measured,
        or predicted where it was missed; the fitted or predicted slope, the curvature of its
        turning), compared with the denoised occupancies of every blob's pixels and of their halo:
        ``sqrt(mean((data - model)^2)) / noise``, about 1 where the model explains the data, large
        where a filament was lost, doubled or put on the wrong pixels. Per filament over the
        pixels its section dominates. Recorded in ``slice_quality`` and ``filament_residual``. The
        pixels of ``foreign`` blobs (objects no filament explains, reported apart) are left out.
        """
        z = blobs.z
        index = {f.id: k for k, f in enumerate(active)}
        predicted = _slopes_of(metrics, self.d_mm / 2) if len(metrics) else np.zeros((0, 2))
        ids, centres, slopes, curves = [], [], [], []
        for f in self.filaments:
            if not f.zs or f.last[0] != z or not (f.active or f.missing == 0):
                continue
            k = index.get(f.id)
            ids.append(f.id)
            centres.append(f.last[1:])
            if f.id in self.slice_slopes:
                slopes.append(self.slice_slopes[f.id])
            elif k is not None:
                slopes.append(predicted[k])
            elif f.shape is not None:  # found in this slice: the shape of its pixels
                slopes.append(_slopes_of(f.shape[None], self.d_mm / 2)[0])
            else:
                slopes.append(np.zeros(2))
            curves.append(curvatures[k] if k is not None else np.zeros(2))
        hc, hw = (blobs.halo_coords, blobs.halo_weights) if blobs.halo_coords is not None else (
            np.zeros((0, 2), np.int32), np.zeros(0, np.float32))
        pts = np.vstack([blobs.coords, hc]).astype(np.float64)
        data = np.concatenate([blobs.levels, hw]).astype(np.float64)
        if len(foreign):
            keep = ~np.isin(np.concatenate([blobs.labels, blobs.halo_labels]), np.asarray(foreign))
            pts, data = pts[keep], data[keep]
        if not len(pts):
            return
        slopes = np.array(slopes, np.float64).reshape(-1, 2)
        if ids:
            model, own, mass = _kernels.union_occupancy(pts, data, np.array(centres, np.float64), slopes,
                                                        np.array(curves, np.float64), self.d_mm / 2,
                                                        np.asarray(self.spacing_yx, np.float64), self.edge_px)
        else:
            model, own, mass = np.zeros(len(pts)), np.full(len(pts), -1), np.zeros(0)
        sq = (data - model) ** 2
        noise = self.plan.noise if self.plan.noise > 0 else 1.0
        single = math.pi * self.d_px**2 / 4
        # sections' worth of plain filament that no tracked section covers, and tracked sections of which
        # less than half the area (pi a^2 / cos(tilt)) lies on filament
        area = single * np.sqrt(1.0 + (slopes**2).sum(axis=1))
        if ids:  # of a section that leaves the image only the part inside can lie on filament
            area = area * _inside_fraction(np.array(centres, np.float64), slopes, self.d_px / 2, self.spacing_yx,
                                           self.plan.roi)
        residual = float(np.sqrt(sq.mean()) / noise)
        if self.worst_slice is None or residual > self.worst_slice["residual"]:
            self.worst_slice = {"z": int(z), "yx": pts.astype(np.int32), "data": data.astype(np.float32),
                                "model": np.asarray(model, np.float32), "noise": float(noise), "residual": residual}
        self.slice_quality.append({
            "z": int(z), "n_sections": len(ids), "n_pixels": len(pts),
            "residual": residual,
            "unexplained": float(np.count_nonzero((data > 0.5) & (model < 0.25)) / single),
            "unsupported": int(np.count_nonzero(mass < 0.5 * area)) if ids else 0})
        if ids:
            total = np.bincount(own[own >= 0], sq[own >= 0], len(ids))
            count = np.bincount(own[own >= 0], minlength=len(ids))
            for j, fid in enumerate(ids):
                if count[j]:
                    self.filament_residual[(fid, int(z))] = float(np.sqrt(total[j] / count[j]) / noise)

    def _predict(self, active, z):
        """Predicted centres (m, 2) and section metrics (m, 2, 2) of the active filaments at slice z."""
        centre, centre_velocity = self._centre_at(z)
        fits = self._fits(active, z, centre)
        rates = [fit[3] for fit in fits if fit is not None and fit[2] > self.d_px]
        common_rate = float(np.median(rates)) if rates else 0.0
        preds, metrics, curvatures, velocities = [], [], [], []
        round_section = np.eye(2) / (self.d_mm / 2) ** 2
        for f, fit in zip(active, fits):
            if fit is None:  # no history: turn with the others about the centre
                zl, yl, xl = f.last
                rel = np.array([yl, xl]) - centre
                step_angle = common_rate * (z - zl)
                c, s_ = math.cos(step_angle), math.sin(step_angle)
                p = centre + np.array([c * rel[0] + s_ * rel[1], -s_ * rel[0] + c * rel[1]])
                v = None if not rates else centre_velocity + common_rate * np.array([rel[1], -rel[0]])
            else:
                p, v = fit[0], fit[1]
            preds.append(p)
            velocities.append(v)
            metrics.append(f.shape if f.shape is not None else round_section)
            # a filament turning about the centre at rate w (rad per mm of z) curves towards it by w^2 rel
            rate = fit[3] / self.spacing[0] if fit is not None else 0.0
            curvatures.append(rate**2 * (centre - p) * np.asarray(self.spacing_yx))
        metrics = np.array(metrics).reshape(-1, 2, 2)
        moving = [k for k, v in enumerate(velocities) if v is not None]
        if moving:  # the oblique section each motion implies (slope in mm per mm of z)
            dz, dy, dx = self.spacing
            slopes = np.array([velocities[k] for k in moving], float) * np.array([dy / dz, dx / dz])
            metrics[moving] = _metrics_of(slopes, self.d_mm / 2)
        return np.array(preds).reshape(-1, 2), metrics, np.array(curvatures).reshape(-1, 2)

    def _measure(self, blobs: SliceBlobs, b: int, members: list, active, preds, metrics, curvatures):
        """Measure the filaments ``members`` (indices into ``active``) assigned to blob ``b``."""
        z = blobs.z
        coords, weights = blobs.blob(b)
        area_b = len(coords)
        expected = self._expected_areas(metrics[members])
        if area_b > self.foreign_area:
            # larger than every filament together: a clamp reaching into the slice, not a section
            for k in members:
                self._miss(active[k], z, preds[k])
            return
        slopes = _slopes_of(metrics[members], self.d_mm / 2)
        if len(members) == 1 and area_b <= 1.5 * expected[0] and not self._cut_by_edge(coords):
            member = np.ones((1, area_b), bool)
            rows = [_cell_row(z, coords, weights, self.spacing_yx, b, 1, area_b, active[members[0]].id)]
            row = rows[0]
            if 0.8 * self.d_px <= row["minor"] <= 1.25 * self.d_px and np.isfinite(row["tilt_deg"]):
                # an isolated section shows its own shape: the model residual takes it, not the motion's,
                # which lags where a fan-out straightens into its clamp
                direction = math.radians(row["tilt_direction_deg"])
                slopes = math.tan(math.radians(row["tilt_deg"])) * np.array([[math.sin(direction),
                                                                              math.cos(direction)]])
        else:
            centres, member = _partition(coords, weights, preds[members], metrics[members], self.spacing_yx)
            hc, hw = blobs.halo(b)
            refined, fitted_slopes = _fit_union(np.vstack([coords, hc]), np.concatenate([weights, hw]), centres,
                                                slopes, self.d_mm / 2, self.spacing_yx, self.edge_px,
                                                curvatures=curvatures[members],
                                                min_separation_px=_MIN_SEPARATION * self.d_px)
            _, member = _partition(coords, weights, refined, metrics[members], self.spacing_yx, iterations=0)
            rows = _cell_rows(z, coords, weights, member, self.spacing_yx, b, area_b,
                              [active[k].id for k in members])
            for row, (y, x), (ky, kx) in zip(rows, refined, curvatures[members]):
                row["y"], row["x"] = float(y), float(x)  # the centre of the fitted section, not of the cell
                row["_ky"], row["_kx"] = float(ky), float(kx)  # the curvature that fit assumed
            self._note_ambiguous(z, [active[k].id for k in members], refined, fitted_slopes)
            slopes = fitted_slopes
        for j, (k, row, exp) in enumerate(zip(members, rows, expected)):
            f = active[k]
            jump = math.hypot(row["y"] - preds[k][0], row["x"] - preds[k][1])
            if row["area"] < 3 or row["intensity_area"] < 0.35 * exp or jump > 0.5 * self.d_px:
                self._miss(f, z, preds[k])
                continue
            # the measured shape only matters until the motion gives the section's shape
            shape = _measured_metric(coords[member[j]], self.spacing_yx) if len(f.zs) < 3 else None
            f.add(z, row["y"], row["x"], shape)
            self.rows.append(row)
            self.slice_slopes[f.id] = slopes[j]

    def _cut_by_edge(self, coords) -> bool:
        """The blob reaches the edge of the segmented region (the image's, or the region of interest's):
        its centroid would be pulled inside, and the model fit, which sees only the pixels there are,
        is not (paper phantoms cropped to 0.7 of the field, 2026-12-16: RMS 0.7-1.2 px within a
        diameter of the edge by centroid)."""
        y0, y1, x0, x1 = self.plan.roi
        lo, hi = coords.min(axis=0), coords.max(axis=0)
        return bool(lo[0] <= y0 or lo[1] <= x0 or hi[0] >= y1 - 1 or hi[1] >= x1 - 1)

    def _note_ambiguous(self, z, ids, centres, slopes):
        """Record pairs of sections in one blob whose positions along their long axes the pixels hardly fix.

        Both at least twice as long as wide (tilted 60 degrees or more), within 35 degrees of
        parallel, and side by side (centres closer than the shorter half-length): their union
        changes little when one slides along the other, so the identities there rest on the
        motion's prediction (:func:`_repair_swaps` checks them against the fan-outs beyond). On
        the validation grid: raised in 16 of 256 cases (all n = 16, 720 and 1080 degrees),
        including the one whose pair had exchanged identities (sections 25-32 degrees apart for
        15 slices).
        """
        elong = np.sqrt(1.0 + (slopes**2).sum(axis=1))
        half_length = 0.5 * self.d_px * elong
        for j in range(len(ids)):
            for k in range(j + 1, len(ids)):
                if min(elong[j], elong[k]) < 2.0:
                    continue
                cos = abs(slopes[j] @ slopes[k]) / (np.linalg.norm(slopes[j]) * np.linalg.norm(slopes[k]))
                if cos >= _PARALLEL_COS and np.hypot(*(centres[j] - centres[k])) < min(half_length[j], half_length[k]):
                    self.ambiguous.append((int(z), int(ids[j]), int(ids[k])))

    def _centre_at(self, z):
        """Bundle centre (y, x) extrapolated to slice z from the last centres, and its velocity per slice."""
        known = self.centres[-_HISTORY:]
        if not known:
            return np.zeros(2), np.zeros(2)
        zs = np.array([k[0] for k in known], float)
        cs = np.array([k[1] for k in known])
        if len(known) < 3:
            return cs[-1], np.zeros(2)
        coef = _linear_fit(zs - z, cs)
        return coef[0], coef[1]

    def _record_centre(self, z):
        """The centre of slice z: the mean of every active filament's latest centre."""
        pts = [(f.last[1], f.last[2]) for f in self.filaments if f.active]
        if pts:
            centre = np.mean(pts, axis=0)
            self.centres.append((z, centre))
            self.centre_of[int(z)] = centre

    def _fits(self, active, z, centre):
        """:meth:`_polar_fit` for every active filament, in one batch for those with a full history."""
        full = [k for k, f in enumerate(active) if len(f.zs) >= _HISTORY]
        in_batch = set(full)
        fits = [None if k in in_batch else self._polar_fit(f, z, centre) for k, f in enumerate(active)]
        if not full:
            return fits
        W = _HISTORY
        zs = np.array([active[k].zs[-W:] for k in full], float)                      # (m, W)
        pts = np.stack([np.column_stack([active[k].ys[-W:], active[k].xs[-W:]]) for k in full])
        cs = np.array([[self.centre_of.get(int(q), centre) for q in row] for row in zs])
        _, centre_velocity = self._centre_at(z)
        t = zs - z
        tm = t.mean(axis=1, keepdims=True)
        dt = t - tm
        denom = np.maximum((dt * dt).sum(axis=1), 1e-12)

        def lines(values):  # batched straight lines over axis 1: intercept at t = 0 and slope
            vm = values.mean(axis=1)
            slope = np.einsum("mw,mwc->mc", dt, values - vm[:, None, :]) / denom[:, None]
            return vm - slope * tm, slope

        a, b = lines(pts)
        line_sse = ((a[:, None, :] + t[..., None] * b[:, None, :] - pts) ** 2).sum(axis=(1, 2))
        rel = pts - cs
        r = np.hypot(rel[..., 0], rel[..., 1])
        psi = np.unwrap(np.arctan2(rel[..., 0], rel[..., 1]), axis=1)
        (r0, p0), (r1, p1) = (v.T for v in lines(np.stack([r, psi], axis=2)))
        rr, pp = r0[:, None] + r1[:, None] * t, p0[:, None] + p1[:, None] * t
        polar_sse = ((cs + np.stack([rr * np.sin(pp), rr * np.cos(pp)], axis=2) - pts) ** 2).sum(axis=(1, 2))
        use_polar = (polar_sse < line_sse) & (r.min(axis=1) > 0.5 * self.d_px)
        for j, k in enumerate(full):
            sse = polar_sse[j] if use_polar[j] else line_sse[j]
            if sse / W > _KINK_RESIDUAL_PX**2:
                fits[k] = self._polar_fit(active[k], z, centre, window=4)
            elif use_polar[j]:
                u_r = np.array([math.sin(p0[j]), math.cos(p0[j])])
                u_psi = np.array([math.cos(p0[j]), -math.sin(p0[j])])
                fits[k] = (centre + r0[j] * u_r, centre_velocity + r1[j] * u_r + r0[j] * p1[j] * u_psi,
                           r0[j], p1[j])
            else:
                fits[k] = (a[j], b[j], float(np.hypot(*(a[j] - centre))), 0.0)
        return fits

    def _polar_fit(self, f: _Filament, z, centre, window: int = _HISTORY):
        """Predicted centre, velocity (px/slice), radius and turning rate at z, or None without history.

        The filament's last detections are fitted by straight lines in z, of radius and azimuth
        about the bundle centre (a helix in the bundle) or of x and y (a fan-out), whichever fits
        them better; near the axis, where the azimuth is ill-defined, always x and y. Where
        neither fits (the kink where a fan-out meets the helix), only the last four centres are
        used, which lie on one side of the kink sooner.
        """
        n = len(f.zs)
        if n < 2:
            return None
        zs = np.asarray(f.zs[-window:], float)
        pts = np.column_stack([f.ys[-window:], f.xs[-window:]])
        cs = np.array([self.centre_of.get(int(k), centre) for k in zs])
        rel = pts - cs
        r = np.hypot(rel[:, 0], rel[:, 1])
        t = zs - z
        _, centre_velocity = self._centre_at(z)
        coef = _linear_fit(t, pts)
        line = (coef[0], coef[1], float(np.hypot(*(coef[0] - centre))), 0.0)
        line_sse = float(np.sum((coef[0] + t[:, None] * coef[1] - pts) ** 2))
        best, best_sse = line, line_sse
        if len(zs) >= 3 and r.min() > 0.5 * self.d_px:
            psi = np.unwrap(np.arctan2(rel[:, 0], rel[:, 1]))
            (r0, r1), (p0, p1) = _linear_fit(t, np.column_stack([r, psi])).T
            rr, pp = r0 + r1 * t, p0 + p1 * t
            polar_sse = float(np.sum((cs + np.column_stack([rr * np.sin(pp), rr * np.cos(pp)]) - pts) ** 2))
            if polar_sse < line_sse:
                u_r = np.array([math.sin(p0), math.cos(p0)])
                u_psi = np.array([math.cos(p0), -math.sin(p0)])
                best = (centre + r0 * u_r, centre_velocity + r1 * u_r + r0 * p1 * u_psi, r0, p1)
                best_sse = polar_sse
        if window > 4 and len(zs) > 4 and best_sse / len(zs) > _KINK_RESIDUAL_PX**2:
            return self._polar_fit(f, z, centre, window=4)
        return best

    def _expected_areas(self, metrics):
        """Areas (pixels) of the sections x^T M x <= 1 of metrics (m, 2, 2): pi a b in mm^2, converted."""
        det = metrics[:, 0, 0] * metrics[:, 1, 1] - metrics[:, 0, 1] * metrics[:, 1, 0]
        return math.pi / np.sqrt(det) / (self.spacing[1] * self.spacing[2])

    def _assign(self, blobs: SliceBlobs, preds, metrics) -> dict:
        """Filament index -> blob index, by one global assignment with capacities."""
        if blobs.n_blobs == 0 or len(preds) == 0:
            return {}
        gate, spare_cost, big = 0.6 * self.d_px, 0.25 * self.d_px, 1e6
        to_blob = _kernels.distance_to_blobs(blobs.coords, blobs.labels, blobs.n_blobs,
                                             np.ascontiguousarray(preds, np.float64))
        typical = float(np.median(self._expected_areas(metrics)))
        capacity = np.maximum(1, np.round(blobs.areas / typical)).astype(int)
        # one column per slot of every blob within the gate: its capacity, plus penalised spares. A
        # dense bundle packs sections tighter than their expected areas (and the median expected area
        # is an oblique fan-out's where filaments enter the bundle), so its area undercounts them:
        # half as many spares again as its capacity, at least two.
        near = np.flatnonzero(to_blob.min(axis=0) <= gate)
        if not len(near):
            return {}
        # and never fewer slots than predictions within the gate: a blob's area must not drop a filament
        n_near = (to_blob[:, near] <= gate).sum(axis=0)
        slots = np.maximum(capacity[near] + np.maximum(2, (capacity[near] + 1) // 2), n_near)
        columns = np.repeat(near, slots)
        rank = np.arange(len(columns)) - np.repeat(np.cumsum(slots) - slots, slots)  # slot number in its blob
        cost = to_blob[:, columns] + np.where(rank >= np.repeat(capacity[near], slots), spare_cost, 0.0)
        cost[cost > gate + spare_cost] = big
        rows, cols = linear_sum_assignment(cost)
        return {int(r): int(columns[c]) for r, c in zip(rows, cols) if cost[r, c] < big}

    def _miss(self, f: _Filament, z, pred):
        f.last = (z, float(pred[0]), float(pred[1]))
        f.missing += 1
        ny, nx = self.shape_yx
        outside = not (-0.5 * self.d_px <= pred[0] <= ny - 1 + 0.5 * self.d_px
                       and -0.5 * self.d_px <= pred[1] <= nx - 1 + 0.5 * self.d_px)
        if outside or f.missing > 4 * self.d_px:
            f.active = False

    def _unexplained(self, blobs: SliceBlobs, seen):
        """Blobs no filament claimed: a missing filament found again, a filament entering, or an extra object.

        A blob that looks like one section goes to a filament not measured in this slice (missing
        for a while, or lost), by one assignment on the distance from where that filament is
        expected (its prediction, or its last centre when lost) with a gate of 4 d: with N
        filaments known, a section nobody claims next to a filament nobody found is that filament,
        even after its prediction drifted. Else, while fewer than N are known, a new filament.
        Returns the blobs left unexplained that are larger than two sections (a clamp reaching into
        the slice, another object: reported as ``unexplained_blobs``, and left out of the residual).
        """
        spare = [b for b in range(blobs.n_blobs) if b not in seen]
        if not spare:
            return []
        # the tip of a section leaving (or entering) the image, too small to measure, is not an extra object
        if any(blobs.areas[b] >= 0.5 * self.plan.single_area_px or not self._cut_by_edge(blobs.blob(b)[0])
               for b in spare):
            self.unexplained_slices += 1
        singles = [b for b in spare if _single_like(blobs.blob(b)[0], self.d_px, self.spacing_yx)]
        centres = {b: _centroid(*blobs.blob(b)) for b in singles}
        wanting = [f for f in self.filaments if f.zs and (not f.active or f.missing > 0)]
        claimed = {}
        if singles and wanting:
            gate = 4.0 * self.d_px
            cost = np.array([[math.hypot(f.last[1] - centres[b][0], f.last[2] - centres[b][1]) for b in singles]
                             for f in wanting])
            for i, j in zip(*linear_sum_assignment(np.where(cost <= gate, cost, 1e6))):
                if cost[i, j] <= gate:
                    claimed[singles[j]] = wanting[i]
        for b in spare:
            coords, weights = blobs.blob(b)
            fid = -1
            if b in claimed:
                f = claimed[b]
                f.active = True
                f.add(blobs.z, *centres[b], _measured_metric(coords, self.spacing_yx))
                fid = f.id
            elif b in centres and len(self.filaments) < self.n_target:
                fid = self.new_filament(coords, weights, blobs.z).id
            self.rows.append(_cell_row(blobs.z, coords, weights, self.spacing_yx, b, int(fid >= 0),
                                       len(coords), fid))
        return [b for b in spare if b not in claimed and b not in centres and
                blobs.areas[b] > 2.0 * self.plan.single_area_px]

    def new_filament(self, coords, weights, z) -> _Filament:
        f = _Filament(id=len(self.filaments))
        f.add(z, *_centroid(coords, weights), _measured_metric(coords, self.spacing_yx))
        self.filaments.append(f)
        return f


def _inside_fraction(centres, slopes, a_px, spacing_yx, roi) -> np.ndarray:
    """Fraction of each oblique section (semi-minor ``a_px``, longer by sqrt(1 + |s|^2) along its slope
    s, mm per mm) that lies inside the region ``roi`` = (y0, y1, x0, x1), from 128 points spread
    evenly over the ellipse."""
    y0, y1, x0, x1 = roi
    rho = np.sqrt((np.arange(8) + 0.5) / 8)[:, None]                  # equal-area rings
    ang = 2 * np.pi * (np.arange(16) + 0.5) / 16
    u, v = (rho * np.cos(ang)).ravel(), (rho * np.sin(ang)).ravel()   # the unit disc
    length = np.hypot(slopes[:, 0], slopes[:, 1])
    # the slope's direction in pixels (the spacing scales it), the major axis along it
    e = np.where(length[:, None] > 1e-12, slopes, [1.0, 0.0]) / np.asarray(spacing_yx, float)
    e = e / np.hypot(e[:, 0], e[:, 1])[:, None]
    major = a_px * np.sqrt(1.0 + length**2)
    out = np.ones(len(centres))
    # only sections within a semi-major axis of the region's edge can reach out of it
    edge = np.minimum.reduce([centres[:, 0] - y0, y1 - 1 - centres[:, 0], centres[:, 1] - x0, x1 - 1 - centres[:, 1]])
    near = edge < major + 1.0
    if near.any():
        c, e, mj = centres[near], e[near], major[near]
        y = c[:, :1] + mj[:, None] * u * e[:, :1] - a_px * v * e[:, 1:]
        x = c[:, 1:] + mj[:, None] * u * e[:, 1:] + a_px * v * e[:, :1]
        out[near] = np.mean((y >= y0 - 0.5) & (y <= y1 - 0.5) & (x >= x0 - 0.5) & (x <= x1 - 0.5), axis=1)
    return out


def _centroid(coords, weights) -> tuple[float, float]:
    w = weights.astype(np.float64)
    cy, cx = (w @ coords) / w.sum() if w.sum() > 0 else coords.mean(axis=0)
    return float(cy), float(cx)


def _measured_metric(coords, spacing_yx):
    """Metric (mm^-2) of the ellipse with the same second moments as a section: x^T M x <= 1 inside."""
    if len(coords) < 3:
        return None
    cov = pixel_covariance(coords * np.asarray(spacing_yx, float))
    try:
        return np.linalg.inv(4.0 * cov)
    except np.linalg.LinAlgError:
        return None


@dataclass(frozen=True)
class _StartSlice:
    blobs: SliceBlobs
    counts: np.ndarray        # filaments each blob holds, judged by its area
    singles: np.ndarray       # blob looks like one isolated oblique section
    unit_area: float          # area of one section in this slice (pixels)


def _blob_counts(blobs: SliceBlobs, d_px, spacing_yx, n_filaments):
    """How many sections each blob of a slice holds, judged by area against the slice's single sections."""
    singles = np.array([_single_like(blobs.blob(b)[0], d_px, spacing_yx) for b in range(blobs.n_blobs)], bool)
    areas = blobs.areas.astype(float)
    unit = float(np.median(areas[singles])) if singles.any() else math.pi * d_px**2 / 4
    raw = areas / unit
    singles &= raw < 1.5  # two sections touching end to end look like one long ellipse, of twice the area
    counts = np.maximum(np.where(singles, 1, np.round(raw)), 1).astype(int)
    if n_filaments:  # largest remainders: make the counts add up to N when the areas allow it
        while counts.sum() < n_filaments and (~singles).any():
            spare = np.where(~singles, raw - counts, -np.inf)
            counts[int(np.argmax(spare))] += 1
        while counts.sum() > n_filaments and (counts > 1).any():
            excess = np.where(counts > 1, counts - raw, -np.inf)
            counts[int(np.argmax(excess))] -= 1
    return counts, singles, unit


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


def _split_start(start: SliceBlobs, counts, spacing_yx, d_px, edge_px, *, fixed_total: bool):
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
            cache[b, k] = _split_blob(coords, weights, start.halo(b), k, spacing_yx, d_px, edge_px)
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


def _split_blob(coords, weights, halo, k, spacing_yx, d_px, edge_px):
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
    """
    hc, hw = halo
    a_mm = d_px * math.sqrt(spacing_yx[0] * spacing_yx[1]) / 2
    pts = np.vstack([coords, hc]).astype(np.float64)
    data = np.clip(np.concatenate([weights, hw]), 0.0, 1.0).astype(np.float64)
    scale = np.asarray(spacing_yx, np.float64)
    flat = np.zeros((k, 2))
    round_metrics = np.repeat(np.eye(2)[None], k, axis=0)  # the partition's metric for round sections

    def misfit(c):
        model = _kernels.union_occupancy(pts, data, c, flat[:len(c)], flat[:len(c)], a_mm, scale, edge_px)[0]
        return model, float(((model - data) ** 2).sum())

    def round_fit(c):
        c = _fit_union(pts, data, c, flat[:len(c)], a_mm, spacing_yx, edge_px, fit_shape=False, iterations=20,
                       min_separation_px=_MIN_SEPARATION * d_px)[0]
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
        for _ in range(3 * k if 1 < k <= _START_MOVES_MAX_K else 0):
            removal = np.argsort([misfit(np.delete(centres, i, axis=0))[1] for i in range(k)])
            for worst in removal[:_START_MOVES]:
                others = np.delete(centres, worst, axis=0)
                moved, cost = round_fit(np.vstack([others, peak_left_by(others)]))
                if cost < best * (1.0 - 1e-3):
                    centres, best = moved, cost
                    break
            else:
                break
        _, member = _partition(coords, weights, centres, round_metrics, spacing_yx, q_max=np.inf, iterations=0)
        metrics = [_measured_metric(coords[m], spacing_yx) for m in member]
        slopes = _slopes_of(np.array([m if m is not None else np.eye(2) / a_mm**2 for m in metrics]), a_mm)
        centres, slopes = _fit_union(pts, data, centres, slopes, a_mm, spacing_yx, edge_px, iterations=20,
                                     min_separation_px=_MIN_SEPARATION * d_px)
        model = _kernels.union_occupancy(pts, data, centres, slopes, flat, a_mm, scale, edge_px)[0]
        return float(((model - data) ** 2).sum()), centres, slopes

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


# a track's direction needs slices before and after: fewer than this is refused
MIN_SLICES = 3


def track_volume(volume, voxel_size_mm, *, n_filaments: int | None = None, diameter_mm: float | None = None,
                 threshold: float | None = None, denoise: str = "gaussian", sigma_px: float = 1.0,
                 workers: int | None = None, progress: bool = False, mode: str = "auto") -> TrackingResult:
    """Segment every slice and track every filament through z.

    ``mode="bundle"`` follows n filaments from clamp to clamp (this module); ``mode="packing"``
    detects and links the fibres of a dense packing (:func:`ctbundle.packing.track_packing`).
    ``"auto"`` (without ``n_filaments``) takes a packing where nothing in the volume is surely
    brighter than its median (a crop inside a low-contrast packing: the median lies inside the
    fibres), and says so in the warnings. A sparse field of many isolated fibres stays with the
    bundle tracker: the packing's threshold assumes that most local maxima lie on fibres.

    Parameters
    ----------
    volume : array-like (z, y, x)
        A memory-mapped or lazy volume is read one slice at a time.
    voxel_size_mm : (dz, dy, dx)
    n_filaments : int, optional
        Number of filaments N; inferred from the cleanest slice when not given
        (and said so in the warnings).
    diameter_mm : float, optional
        Filament diameter; learned from isolated sections when not given.
    threshold : float, optional
        Intensity level; default from :func:`ctbundle.segment.plan_segmentation`.
    denoise, sigma_px : see :func:`ctbundle.segment.plan_segmentation`.
    workers : int, optional
        Threads for the per-slice segmentation (default: all cores). The result
        does not depend on it.

    Returns
    -------
    TrackingResult
    """
    from ._validation import RULES, check_number

    if len(getattr(volume, "shape", ())) != 3:
        raise ValueError(f"volume: shape {getattr(volume, 'shape', '?')}; give a 3D (z, y, x) volume")
    nz, ny, nx = volume.shape
    if nz < MIN_SLICES:
        raise ValueError(f"the volume has {nz} slice(s): too few to follow filaments through z (at least "
                         f"{MIN_SLICES})")
    from .io import parse_voxel_size

    spacing = parse_voxel_size(voxel_size_mm, name="voxel_size_mm")
    # (the command line has checked and warned already; these calls refuse the same values from Python)
    if n_filaments is not None:
        n_filaments = int(check_number("n_filaments (--filaments)", n_filaments, RULES["filaments"], warn=False))
    if diameter_mm is not None:
        diameter_mm = check_number("diameter_mm (--diameter)", diameter_mm, RULES["diameter"], warn=False)
        width = min(volume.shape[1] * spacing[1], volume.shape[2] * spacing[2])
        if diameter_mm > width:
            raise ValueError(f"diameter_mm (--diameter) {diameter_mm:g} mm is wider than the image "
                             f"({width:.3g} mm across): give the filaments' diameter in mm")
        if diameter_mm < 2 * min(spacing[1:]):
            raise ValueError(f"diameter_mm (--diameter) {diameter_mm:g} mm is less than two pixels of "
                             f"{min(spacing[1:]):g} mm: a section must span a few pixels to be found")
    check_number("sigma_px (--sigma)", sigma_px, RULES["sigma"], warn=False)
    if threshold is not None:
        check_number("threshold (--threshold)", threshold, RULES["threshold"], warn=False)
    if mode not in ("auto", "bundle", "packing"):
        raise ValueError(f"mode must be 'auto', 'bundle' or 'packing', got {mode!r}")
    packing = dict(diameter_mm=diameter_mm, threshold=threshold, denoise=denoise, sigma_px=sigma_px,
                   progress=progress)
    if mode == "packing":
        if n_filaments is not None:
            raise ValueError(f"n_filaments={n_filaments} applies to bundles: a packing's fibres are counted, not "
                             f"given (leave --filaments out, or track with --mode bundle)")
        return _as_packing(volume, spacing, packing, None)
    try:
        plan = plan_segmentation(volume, spacing, threshold=threshold, denoise=denoise, sigma_px=sigma_px,
                                 diameter_mm=diameter_mm, n_filaments=n_filaments)
    except NothingBrighter as error:
        if mode != "auto" or n_filaments is not None:
            raise
        try:
            return _as_packing(volume, spacing, packing, "tracked as a dense packing of fibres: no sampled slice "
                                                          "holds anything brighter than its median (the median lies "
                                                          "inside the fibres)")
        except ValueError as packing_error:
            raise ValueError(f"{str(error).split(';')[0]}, and as a dense packing: {packing_error}") from None
    found: list[str] = list(plan.notes)
    flags: list[str] = []
    d_px = plan.diameter_px
    spacing_yx = spacing[1:]

    # -- the start slice: the cleanest slice among the outer fifths of the volume
    reach = max(1, min(nz // 5, 80))
    candidate_z = sorted(set(range(0, reach)) | set(range(nz - reach, nz)))
    candidates = list(iter_segmented(volume, plan, candidate_z, workers=workers))
    done = {b.z: b for b in candidates}  # segmented once: the tracking passes reuse them
    chosen = _choose_start(candidates, n_filaments, d_px, spacing_yx, nz)
    if chosen is None:
        raise ValueError("no slice without clamps holds any filament; check the threshold and the volume")
    start = chosen.blobs
    tracker = _Tracker(plan, spacing, (ny, nx), n_filaments or 0)
    merged = chosen.counts > 1
    if merged.any() or not chosen.singles.all():
        flags.append("start_not_clean")
        found.append(f"no slice near the ends shows every filament isolated; tracking starts from slice "
                     f"{start.z}, splitting {int(merged.sum())} merged blob(s) into as many sections as their "
                     f"areas hold, placed by the model of the sections alone, so the identities of those "
                     f"filaments at the start are less certain")
    use = np.ones(start.n_blobs, bool)
    if n_filaments and chosen.counts.sum() > n_filaments:  # more sections than filaments: keep the typical ones
        excess = int(chosen.counts.sum() - n_filaments)
        odd = np.argsort(-np.abs(start.areas - np.median(start.areas)))
        use[[b for b in odd if chosen.counts[b] == 1][:excess]] = False
        flags.append("more_objects_at_start")
        found.append(f"slice {start.z} holds {int(chosen.counts.sum())} sections for {n_filaments} filaments; "
                     f"the {excess} least typical are left untracked")
    counts, splits = _split_start(start, chosen.counts, spacing_yx, d_px, tracker.edge_px,
                                  fixed_total=bool(n_filaments) and chosen.counts.sum() == n_filaments)
    moved = np.flatnonzero(counts != chosen.counts)
    if len(moved):
        found.append(f"the areas of slice {start.z}'s merged blobs miscounted their sections; the model fit "
                     f"counts " + ", ".join(f"{counts[b]} (not {chosen.counts[b]}) in the blob at y, x = "
                                            f"{start.blob(b)[0].mean(axis=0).round().astype(int).tolist()}"
                                            for b in moved))
    for b in range(start.n_blobs):
        coords, weights = start.blob(b)
        if not use[b]:
            tracker.rows.append(_cell_row(start.z, coords, weights, spacing_yx, b, 0, len(coords), -1))
            tracker.unexplained_slices += 1
            continue
        if counts[b] == 1:
            f = tracker.new_filament(coords, weights, start.z)
            tracker.rows.append(_cell_row(start.z, coords, weights, spacing_yx, b, 1, len(coords), f.id))
            continue
        centres, slopes = splits[b]
        metrics = _metrics_of(slopes, tracker.d_mm / 2)
        _, member = _partition(coords, weights, centres, metrics, spacing_yx, iterations=0)
        ids = list(range(len(tracker.filaments), len(tracker.filaments) + len(centres)))
        for row, (y, x), shape, fid in zip(_cell_rows(start.z, coords, weights, member, spacing_yx, b, len(coords),
                                                      ids), centres, metrics, ids):
            row["y"], row["x"] = float(y), float(x)  # the centre of the fitted section, not of the cell
            f = _Filament(id=fid)
            f.add(start.z, row["y"], row["x"], shape)
            tracker.filaments.append(f)
            tracker.rows.append(row)
    tracker._residual(start, [], np.zeros((0, 2, 2)), np.zeros((0, 2)))
    tracker._record_centre(start.z)
    # a blob larger than all filaments together is a clamp reaching into the slice
    tracker.foreign_area = 2.5 * max(n_filaments or 0, len(tracker.filaments), 1) * max(chosen.unit_area,
                                                                                      plan.single_area_px)
    n_found = len(tracker.filaments)
    totals = [int(_blob_counts(b, d_px, spacing_yx, None)[0].sum()) for b in candidates if not b.clamp and b.n_blobs]
    values, times = np.unique(totals, return_counts=True)
    usual = int(values[np.argmax(times)]) if len(values) else n_found
    if n_filaments is not None and totals and usual != n_filaments and np.mean(np.asarray(totals) == usual) >= 0.5:
        flags.append("filament_count_disagrees")
        found.append(f"--filaments {n_filaments} given, but most of the {len(totals)} slices near the ends "
                     f"({100 * np.mean(np.asarray(totals) == usual):.0f}%) show {usual} sections: check the count")
    if n_filaments is None:
        n_filaments = n_found
        tracker.n_target = n_found
        found.append(f"inferred {n_found} filaments from the isolated sections of slice {start.z}")
        # the other slices near the ends, counted the same way, must agree: a count read from one
        # unclean slice (merged blobs split by area) is a guess
        agree = float(np.mean(np.asarray(totals) == n_found)) if totals else 1.0
        if usual != n_found or agree < 0.5 or "start_not_clean" in flags:
            flags.append("filament_count_uncertain")
            found.append(f"the filament count {n_found} was inferred from slice {start.z}, but the {len(totals)} "
                         f"slices near the ends count {usual} most often ({100 * agree:.0f}% of them {n_found}); "
                         f"give --filaments")
    elif n_found < n_filaments:
        flags.append("fewer_filaments_at_start")
        found.append(f"only {n_found} of {n_filaments} filaments are isolated in the start slice {start.z}; "
                     f"the others are picked up where they appear")

    excluded = []
    forward = range(start.z + 1, nz)
    backward = range(start.z - 1, -1, -1)
    for direction, order in ((1, forward), (-1, backward)):
        if direction == -1:  # restart every filament from its first centres, now looking the other way
            for f in tracker.filaments:
                keep = np.argsort(f.zs)[:_HISTORY]
                f.zs, f.ys, f.xs = ([lst[i] for i in keep][::-1] for lst in (f.zs, f.ys, f.xs))
                f.active = bool(f.zs) and f.zs[-1] <= start.z + 2  # only those seen at the start go down
                if f.active:
                    f.last, f.missing = (f.zs[-1], f.ys[-1], f.xs[-1]), 0
            near = sorted(z for z in tracker.centre_of if z >= start.z)[:_HISTORY]
            tracker.centres = [(z, tracker.centre_of[z]) for z in near[::-1]]
        iterator = iter_segmented(volume, plan, order, workers=workers, done=done)
        if progress:
            from tqdm import tqdm

            iterator = tqdm(iterator, total=len(order), desc="tracking " + ("up" if direction > 0 else "down"),
                            unit="slice")
        for blobs in iterator:
            if blobs.clamp or blobs.largest_area_px > tracker.foreign_area:
                end = nz - 1 if direction > 0 else 0
                excluded.append((min(blobs.z, end), max(blobs.z, end)))
                break
            tracker.step(blobs)
            if not any(f.active for f in tracker.filaments):
                break
        if hasattr(iterator, "close"):
            iterator.close()

    cross = pd.DataFrame(tracker.rows, columns=CROSS_SECTION_COLUMNS[:-1] + ["_ky", "_kx"])
    cross = cross.sort_values(["z", "filament"], kind="stable").reset_index(drop=True)
    runs = _ambiguous_runs(tracker.ambiguous)
    repaired = _repair_swaps(cross, runs, start.z, d_px)
    # the crowding check judges the centres as measured (the fit keeps those apart), before the model
    # of the centreline moves them
    measured = cross.loc[cross.filament >= 0, ["z", "filament", "y", "x"]].drop_duplicates(["filament", "z"])
    measured["interpolated"] = False
    cross = _centreline_correction(cross, spacing, tracker.d_mm)
    tracks, quality = _close_gaps(cross[cross.filament >= 0])
    tracks["residual"] = np.array([tracker.filament_residual.get((int(f), int(z)), np.nan)
                                   for f, z in zip(tracks.filament, tracks.z)], float)
    by_filament = tracks.groupby("filament").residual
    quality["residual_median"] = quality.filament.map(by_filament.median()).to_numpy(float)
    quality["residual_max"] = quality.filament.map(by_filament.max()).to_numpy(float)
    slices = pd.DataFrame(tracker.slice_quality, columns=SLICE_COLUMNS[:-1]).sort_values("z", ignore_index=True)
    for z0, z1 in excluded:
        found.append(f"slices {z0}-{z1} show a clamp and were left out of tracking")
    if tracker.unexplained_slices:
        found.append(f"{tracker.unexplained_slices} slices hold blobs that no filament explains "
                     f"(more objects than {n_filaments} filaments, or specks); they are kept with filament = -1")
        flags.append("unexplained_blobs")
    for a, b, z0, z1 in repaired:
        found.append(f"filaments {a} and {b} had exchanged identities in slices {z0}-{z1}, where their sections "
                     f"lay merged side by side; their straight fan-outs beyond tell them apart, and their rows "
                     f"beyond were exchanged back")
    if runs:
        found.append("pairs of long, nearly parallel oblique sections merged side by side, where the identities "
                     "rest on the motion's prediction: " + ", ".join(f"filaments {a} and {b} in slices {z0}-{z1}"
                                                                     for a, b, z0, z1 in runs))
    crowded = _crowded_runs(measured, d_px)
    if crowded:
        found.append(f"pairs of tracked centres closer than {_MIN_SEPARATION} diameters (two filaments' sections "
                     "overlapping by more than the fit allows: one track may follow the other's filament): "
                     + ", ".join(f"filaments {a} and {b} in slices {z0}-{z1}" for a, b, z0, z1 in crowded))
    if runs or crowded:
        flags.append("identities_uncertain")
    clamped = np.zeros(nz, bool)
    for z0, z1 in excluded:
        clamped[z0:z1 + 1] = True
    open_slices = np.flatnonzero(~clamped)  # where a filament must be tracked (a pass may stop short of it)
    quality = _track_ends(quality, tracks, (int(open_slices[0]), int(open_slices[-1])), excluded, (ny, nx), d_px)
    poor = quality[quality.coverage < 0.95]
    if len(poor):
        flags.append("filaments_lost")
        found.append("filaments detected in less than 95% of the slices where they must be (tracked slices, "
                     "in the field of view): " + ", ".join(f"{int(r.filament)} ({100 * r.coverage:.0f}%)"
                                                           for r in poor.itertuples()))
    slices["poor_fit"] = _poor_fit(slices)
    bad = slices[slices.poor_fit]
    if len(bad):
        flags.append("model_residual")
        found.append(f"the tracked sections do not explain {len(bad)} slices ({_ranges(bad.z.to_numpy())}; "
                     f"residual up to {bad.residual.max():.1f} noise deviations, up to "
                     f"{bad.unexplained.max():.1f} sections' worth of filament uncovered, up to "
                     f"{int(bad.unsupported.max())} sections off the filaments): filaments may be lost, "
                     f"doubled or misplaced there, or their sections' shapes poorly modelled; see slices.csv")
    if len(quality) < n_filaments:
        flags.append("filaments_missing")
        found.append(f"{n_filaments - len(quality)} of {n_filaments} filaments were never found")
    lost = quality[(quality.end_low == "lost") | (quality.end_high == "lost")]
    if len(lost) or len(quality) < n_filaments:
        flags.append("tracks_incomplete")
        found.append("tracks end inside the image, away from a clamp and the volume's ends (the filament was "
                     "lost there): " + (", ".join(
                         f"{int(r.filament)} (slices {int(r.z_first)}-{int(r.z_last)})" for r in lost.itertuples())
                         or "none, but filaments are missing"))
    for message in found:
        warnings.warn(message, stacklevel=2)
    return TrackingResult(cross_sections=cross, tracks=tracks, quality=quality, n_filaments=n_filaments,
                          start_slice=start.z, excluded=tuple(excluded), plan=plan, warnings=tuple(found),
                          flags=tuple(flags), slices=slices, worst_slice=tracker.worst_slice)


def _as_packing(volume, spacing, options, reason) -> TrackingResult:
    """:func:`ctbundle.packing.track_packing` with ``reason`` first among its warnings."""
    from .packing import track_packing

    if reason is not None:
        warnings.warn(reason, stacklevel=3)
    result = track_packing(volume, spacing, **options)
    return result if reason is None else replace(result, warnings=(reason,) + result.warnings)


def _poor_fit(slices: pd.DataFrame) -> np.ndarray:
    """Slices in runs of at least ``POOR_FIT_RUN`` where the tracked sections leave three quarters of
    a section of filament uncovered (a lost filament leaves a whole one), or put a section off the
    filaments, or leave an RMS residual above ``RESIDUAL_LEVEL`` noise deviations. Single slices
    are spared: where a fan-out meets the bundle the tracker's section model is poorest for a few
    slices (residual 3-5 on phantoms tracked without error)."""
    z = slices.z.to_numpy()
    bad = ((slices.unexplained >= 0.75) | (slices.unsupported >= 1) | (slices.residual > RESIDUAL_LEVEL)).to_numpy()
    keep = np.zeros(len(z), bool)
    start = 0
    for i in range(1, len(z) + 1):  # runs of consecutive bad slices
        if i == len(z) or not bad[i] or not bad[i - 1] or z[i] != z[i - 1] + 1:
            if bad[start] and i - start >= POOR_FIT_RUN:
                keep[start:i] = True
            start = i
    return keep


def _ranges(zs) -> str:
    """Slice numbers as runs: ``3-7, 12, 20-21``."""
    zs = np.unique(np.asarray(zs, int))
    if not len(zs):
        return ""
    breaks = np.flatnonzero(np.diff(zs) > 1)
    runs = zip(np.r_[zs[0], zs[breaks + 1]], np.r_[zs[breaks], zs[-1]])
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs)


def _ambiguous_runs(records) -> list[tuple[int, int, int, int]]:
    """(filament, filament, z_first, z_last) of every run of at least ``_AMBIGUOUS_RUN`` slices (gaps of one
    slice bridged) in which the pair was recorded by :meth:`_Tracker._note_ambiguous`."""
    return _pair_runs(records, _AMBIGUOUS_RUN)


def _pair_runs(records, min_run: int) -> list[tuple[int, int, int, int]]:
    """(filament, filament, z_first, z_last) of every run of at least ``min_run`` slices (gaps of one slice
    bridged) among ``records`` of (z, filament, filament)."""
    by_pair: dict[tuple[int, int], list[int]] = {}
    for z, a, b in records:
        by_pair.setdefault((min(a, b), max(a, b)), []).append(z)
    runs = []
    for (a, b), zs in sorted(by_pair.items()):
        zs = np.unique(zs)
        breaks = np.flatnonzero(np.diff(zs) > 2)
        for first, last in zip(np.r_[0, breaks + 1], np.r_[breaks, len(zs) - 1]):
            if zs[last] - zs[first] + 1 >= min_run:
                runs.append((a, b, int(zs[first]), int(zs[last])))
    return runs


def _crowded_runs(tracks: pd.DataFrame, d_px: float) -> list[tuple[int, int, int, int]]:
    """(filament, filament, z_first, z_last) of every run of at least ``_CROWDED_RUN`` slices (gaps of
    one slice bridged) in which the two filaments' detected centres (``tracks``: ``z, filament, y, x,
    interpolated``) lie closer than ``_MIN_SEPARATION`` diameters.

    Two filaments that do not overlap have centres at least their closest 3D approach apart in any
    slice (about d where they touch), and the fit keeps the centres of one blob 0.7 d apart; tracks
    closer than that come from a prediction or a step that left the fit's guard, as where one track
    takes over a neighbour's section and leaves its own filament uncovered (tube phantoms of 28
    filaments, 2026-12-16: two such exchanges at a volume's end, 3-4 slices within 0.6-0.7 d; true
    centres came no closer than 0.76 d there, with migration).
    """
    detected = tracks[~tracks.interpolated]
    reach = _MIN_SEPARATION * d_px
    # one tree for all slices: z spread out by more than the reach, so only pairs within a slice are found
    pts = np.column_stack([detected.z.to_numpy(float) * (2.0 * reach + 1.0), detected[["y", "x"]].to_numpy(float)])
    pairs = cKDTree(pts).query_pairs(reach, output_type="ndarray")
    z, ids = detected.z.to_numpy(), detected.filament.to_numpy()
    return _pair_runs([(int(z[i]), int(ids[i]), int(ids[j])) for i, j in pairs], _CROWDED_RUN)


def _fanout_line_at(seg: pd.DataFrame, z: float, d_px: float):
    """Where the straight line through a track's rows ``seg`` (``z, y, x``) is at slice z, or None.

    None unless the rows (after leaving out those 1.5 pixels off a first line) span at least half a
    diameter of slices and lie on the line to a tenth of a diameter RMS: a straight fan-out.
    """
    t, pts = seg.z.to_numpy(float), seg[["y", "x"]].to_numpy(float)
    if len(t) < 0.5 * d_px:
        return None
    for _ in range(2):
        coef = np.polyfit(t, pts, 1)                                      # (2, 2): slopes, intercepts
        off = np.hypot(*(pts - (np.outer(t, coef[0]) + coef[1])).T)
        t, pts, off = t[off <= 1.5], pts[off <= 1.5], off[off <= 1.5]
        if len(t) < 0.5 * d_px:
            return None
    return coef[0] * z + coef[1] if np.sqrt((off**2).mean()) <= 0.1 * d_px else None


def _repair_swaps(cross: pd.DataFrame, runs, start_z: int, d_px: float) -> list:
    """Undo an exchange of two filaments' identities inside an ambiguous run, in place; the runs repaired.

    The tracker enters each run (:func:`_ambiguous_runs`) from the start slice's side with the
    identities right. Beyond the run, where the sections have separated, each filament goes on as
    a straight fan-out: the line through each of the two tracks there (``_SWAP_MARGIN`` to 3 d
    slices past the run; :func:`_fanout_line_at`) is extended back to ``_SWAP_MARGIN`` slices
    before the run and compared with where the two filaments were there. The pairing with the
    smaller total miss is taken, if its misses average less than the two filaments' distance
    there (else the lines say nothing: near a bend they miss by far more). When the exchanged
    pairing wins, the two filaments' rows beyond the slice of the run where they were closest
    are exchanged back. On the validation grid this repairs the one case that lost identities
    (misses 12 against 24 pixels, 11 pixels apart) and no other: where the extension is
    meaningful the kept pairing misses 3-9 times less, and where it is not (a bend) both miss
    by 70-100 pixels.
    """
    repaired = []
    for a, b, z0, z1 in runs:
        ahead = 1 if z0 > start_z else -1
        entry, exit_ = (z0, z1) if ahead > 0 else (z1, z0)
        entry -= ahead * _SWAP_MARGIN
        rows = cross[cross.filament.isin([a, b])]
        past = ahead * (rows.z - exit_)
        beyond = rows[(past >= _SWAP_MARGIN) & (past <= 3 * d_px)]
        at_entry = rows[rows.z == entry].set_index("filament")
        if not {a, b} <= set(at_entry.index):
            continue
        ends = [_fanout_line_at(beyond[beyond.filament == f], entry, d_px) for f in (a, b)]
        if ends[0] is None or ends[1] is None:
            continue
        pa, pb = (at_entry.loc[f, ["y", "x"]].to_numpy(float) for f in (a, b))
        keep = np.hypot(*(ends[0] - pa)) + np.hypot(*(ends[1] - pb))
        swap = np.hypot(*(ends[0] - pb)) + np.hypot(*(ends[1] - pa))
        if not (swap < keep and 0.5 * swap < np.hypot(*(pa - pb))):
            continue
        # exchange back beyond the slice of the run where the two were closest (where they slid past
        # each other; cutting where the exchanged paths step least instead left the grid's case with
        # four switches)
        inside = rows[(rows.z >= z0) & (rows.z <= z1)]
        diff = (inside[inside.filament == a].set_index("z")[["y", "x"]]
                - inside[inside.filament == b].set_index("z")[["y", "x"]]).dropna()
        cut = int(diff.index[int(np.argmin(np.hypot(diff.y, diff.x)))]) if len(diff) else entry
        tail = cross.filament.isin([a, b]) & (ahead * (cross.z - cut) > 0)
        cross.loc[tail, "filament"] = np.where(cross.filament[tail] == a, b, a)
        repaired.append((a, b, z0, z1))
    return repaired




def _track_ends(quality: pd.DataFrame, tracks: pd.DataFrame, tracked, excluded, shape_yx, d_px) -> pd.DataFrame:
    """Why each track ends at each end, and its detections over every slice where it must exist.

    An end is ``"clamp"`` within half a diameter of slices left out for a clamp (a tilted clamp
    merges with the sections next to it), ``"volume"`` as near the first or last slice that is
    tracked, ``"left_field_of_view"`` where the centre is within a diameter of the image's
    edge (the filament leaves the image), and ``"lost"`` anywhere else: a filament seen in one
    slice exists in the next unless it left the image or met a clamp. ``n_expected`` counts the
    slices from the track's ends that are not "lost" out to the tracked range, so a track that
    ends early cannot read as complete: ``coverage = n_detected / n_expected``.
    """
    lo, hi = tracked
    ny, nx = shape_yx
    near = max(1, int(math.ceil(d_px / 2)))  # a tilted clamp hides a section for a few slices before it
    clamp_edges = np.array([z0 - 1 for z0, _ in excluded] + [z1 + 1 for _, z1 in excluded], float)
    first = tracks.groupby("filament").first()
    last = tracks.groupby("filament").last()

    def reason(z, y, x, bound):
        if len(clamp_edges) and np.min(np.abs(clamp_edges - z)) <= near:
            return "clamp"
        if abs(z - bound) <= near:
            return "volume"
        if min(y, x, ny - 1 - y, nx - 1 - x) < d_px:
            return "left_field_of_view"
        return "lost"

    q = quality.copy()
    q["end_low"] = [reason(int(first.z[f]), first.y[f], first.x[f], lo) for f in q.filament]
    q["end_high"] = [reason(int(last.z[f]), last.y[f], last.x[f], hi) for f in q.filament]
    start = np.where(q.end_low == "lost", lo, q.z_first)
    stop = np.where(q.end_high == "lost", hi, q.z_last)
    q["n_expected"] = (stop - start + 1).astype(int)
    q["coverage"] = q.n_detected / q.n_expected.clip(lower=1)
    return q[[c for c in QUALITY_COLUMNS if c in q]]


def _section_offset(slopes, curvatures, a_mm):
    """Centroid of a curved tube's section less its centreline's crossing (mm, (m, 2)), to first order.

    Near its slice a centreline is the parabola ``c + s t + k t^2 / 2`` (slope s, in-plane curvature k
    per mm of z, as in :func:`ctbundle._kernels._tube_point`). The section of the tube of radius a
    about it is the ellipse of the straight line, pushed out by ``t^2 (q - s t) . k`` where its pixels'
    nearest centreline points lie above or below the slice; integrated round the ellipse, its centroid
    moves by ``a^2 s^2 / (1 + s^2)`` times 3/8 of k along the slope's direction and 1/8 of k across it.
    A section 1.8 times as long as wide (57 deg) on a fan-out bending in its plane with a radius of
    16 mm (k = 0.39 / mm), d = 2.5 mm, moves by 0.16 mm: a centroid, or a fit of sections about
    straight lines, misses the centreline by that much (the validation grid's n = 16, 1080 deg cases,
    2026-12-16: up to 2.6 px in the fan-outs, 0.95 correlated with this formula).
    """
    s2 = (slopes * slopes).sum(axis=1)
    s = np.sqrt(s2)
    along = np.where(s[:, None] > 1e-9, slopes / np.maximum(s, 1e-9)[:, None], 0.0)
    across = np.column_stack([-along[:, 1], along[:, 0]])
    scale = a_mm * a_mm * s2 / (1.0 + s2)
    return (scale * 0.375 * (curvatures * along).sum(axis=1))[:, None] * along \
        + (scale * 0.125 * (curvatures * across).sum(axis=1))[:, None] * across


def _centreline_correction(cross: pd.DataFrame, spacing, d_mm: float) -> pd.DataFrame:
    """Move every measured centre onto its filament's centreline, where the centreline curves.

    A section's centroid, or the centre of a section fitted about a centreline of assumed curvature
    (``_ky, _kx``: zero for a centroid or a straight section, the helix's about the bundle centre in
    a merged blob), lies off the centreline by :func:`_section_offset` of the curvature it did not
    assume. The centreline's slope and curvature at each detection come from a parabola fitted to the
    filament's detected centres within 0.8 d along z either way (at least two detections on each
    side, else the centre is left as measured: the ends of a track). The centres' own offsets vary
    slowly along z, so their curvature is the centreline's to first order. The shift is at most d/4
    and is kept in ``centreline_shift_px``. Validation grid (2026-12-16): n = 16 at 1080 deg, RMS
    0.31-0.38 -> 0.16-0.20 px; no case worse by more than 0.005 px.
    """
    dz, dy, dx = spacing
    half = max(3, int(round(0.8 * d_mm / dz)))
    offsets = np.arange(-half, half + 1)
    t = offsets * dz
    basis = np.stack(np.broadcast_arrays(1.0, t, 0.5 * t * t), axis=1)          # (W, 3)
    fil, z = cross.filament.to_numpy(), cross.z.to_numpy(np.int64)
    y, x = cross.y.to_numpy(float).copy(), cross.x.to_numpy(float).copy()
    assumed = cross[["_ky", "_kx"]].fillna(0.0).to_numpy(float)
    moved = np.zeros(len(cross))
    for fid in np.unique(fil[fil >= 0]):
        rows = np.flatnonzero(fil == fid)
        rows = rows[np.argsort(z[rows], kind="stable")]
        rows = rows[np.r_[True, np.diff(z[rows]) > 0]]                           # one detection per slice
        n = len(rows)
        if n < 5:
            continue
        zf = z[rows]
        want = zf[:, None] + offsets[None, :]                                     # (n, W) slices of each window
        idx = np.minimum(np.searchsorted(zf, want), n - 1)
        seen = zf[idx] == want
        fit = ((seen & (offsets < 0)).sum(axis=1) >= 2) & ((seen & (offsets > 0)).sum(axis=1) >= 2)
        if not fit.any():
            continue
        A = basis[None] * seen[fit][..., None]                                    # (m, W, 3)
        pts = np.stack([y[rows] * dy, x[rows] * dx], axis=1)[idx[fit]]            # (m, W, 2) mm
        coef = np.linalg.solve(np.einsum("mwi,mwj->mij", A, A), np.einsum("mwi,mwc->mic", A, pts))
        slopes, curvatures = coef[:, 1], coef[:, 2]
        at = rows[fit]
        shift = _section_offset(slopes, curvatures, d_mm / 2) - _section_offset(slopes, assumed[at], d_mm / 2)
        # at most a quarter diameter (the sharpest fan-out bends move centres by 0.15 d): a track that
        # steps to a neighbour and back is no curve to correct for
        size = np.hypot(shift[:, 0], shift[:, 1])
        shift *= np.minimum(1.0, 0.25 * d_mm / np.maximum(size, 1e-12))[:, None]
        y[at] -= shift[:, 0] / dy
        x[at] -= shift[:, 1] / dx
        moved[at] = np.hypot(shift[:, 0] / dy, shift[:, 1] / dx)
    cross["y"], cross["x"], cross["centreline_shift_px"] = y, x, moved
    return cross.drop(columns=["_ky", "_kx"])


def _close_gaps(cross: pd.DataFrame):
    """One row per filament and slice between its first and last detection; gaps interpolated."""
    tracks, quality = [], []
    for fid, rows in cross.groupby("filament", sort=True):
        rows = rows.drop_duplicates("z").sort_values("z")
        z_all = np.arange(int(rows.z.iloc[0]), int(rows.z.iloc[-1]) + 1)
        detected = np.isin(z_all, rows.z.to_numpy())
        y = np.interp(z_all, rows.z, rows.y)
        x = np.interp(z_all, rows.z, rows.x)
        t = pd.DataFrame({"filament": int(fid), "z": z_all, "y": y, "x": x, "interpolated": ~detected})
        t = t.merge(rows[["z", "area", "major", "minor", "tilt_deg"]], on="z", how="left")
        tracks.append(t)
        gaps = np.diff(np.flatnonzero(detected)) - 1
        steps = np.hypot(np.diff(y), np.diff(x))
        quality.append({"filament": int(fid), "z_first": int(z_all[0]), "z_last": int(z_all[-1]),
                        "n_slices": len(z_all), "n_detected": int(detected.sum()),
                        "fraction_detected": float(detected.mean()),
                        "longest_gap": int(gaps.max()) if len(gaps) else 0,
                        "largest_jump_px": float(steps.max()) if len(steps) else 0.0})
    tracks = pd.concat(tracks, ignore_index=True) if tracks else pd.DataFrame(columns=TRACK_SECTION_COLUMNS)
    quality = pd.DataFrame(quality, columns=QUALITY_COLUMNS[:8])  # the ends and the residual come later
    return tracks, quality
