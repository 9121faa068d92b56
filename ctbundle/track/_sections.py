"""Fit or split: the oblique sections of a slice, alone or merged in one blob (stage 4 of the tracker).

An isolated blob is one section, measured by its intensity-weighted centroid and its moments
(:func:`_cell_row`). A blob that holds several filaments is split by Lloyd iterations of an
elliptical Voronoi partition of its pixels (:func:`_partition`), each filament's metric the oblique
section its motion implies (:func:`_metric`, :func:`_metrics_of`), and its sections are then fitted
together as the blurred union of tube cuts (:func:`_fit_union`). A curved filament's section is
off its centreline (:func:`_section_offset`); :func:`_centreline_correction` moves every centre
back onto it after the loop (stage 7).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from . import _kernels
from ..segment import axes_of, ellipse_from_moments, pixel_covariance

_LLOYD_ITERATIONS = 5
_MIN_SEPARATION = 0.7    # diameters: fitted centres in one blob are kept at least this far apart


def linear_fit(t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Least-squares straight lines ``values ~ a + b t`` for every column: returns rows (a, b)."""
    tm = t.mean()
    dt = t - tm
    denom = float(dt @ dt)
    vm = values.mean(axis=0)
    slope = (dt @ (values - vm)) / denom if denom > 0 else np.zeros(values.shape[1])
    return np.vstack([vm - slope * tm, slope])


def _metric(velocity, d_mm, spacing) -> np.ndarray:
    """Inverse-squared-axes matrix (mm^-2) of the oblique section implied by a velocity (px/slice): semi-minor
    d/2, semi-major (d/2) sqrt(1 + |s|^2) along the in-plane slope s (see :func:`_metrics_of`)."""
    dz, dy, dx = spacing
    if velocity is None:
        return np.eye(2) / (d_mm / 2.0) ** 2
    slope = np.array([[velocity[0] * dy / dz, velocity[1] * dx / dz]])
    return _metrics_of(slope, d_mm / 2.0)[0]


def _partition(coords, weights, seeds, metrics, spacing_yx, q_max=1.6,
               iterations=_LLOYD_ITERATIONS) -> tuple[np.ndarray, np.ndarray]:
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


def _slopes_of(metrics, a_mm) -> np.ndarray:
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


def _metrics_of(slopes, a_mm) -> np.ndarray:
    """Inverse of :func:`_slopes_of`: metrics (m, 2, 2) in mm^-2."""
    n = 1.0 + (slopes**2).sum(axis=1)
    return (np.eye(2)[None] - slopes[:, :, None] * slopes[:, None, :] / n[:, None, None]) / a_mm**2


def _fit_union(coords, weights, centres, slopes, a_mm, spacing_yx, edge_px, *, curvatures=None, fit_shape=True,
               slope_weight=1.0, iterations=3, min_separation_px=0.0,
               separation_weight=4.0) -> tuple[np.ndarray, np.ndarray]:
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


def _single_like(coords, d_px, spacing_yx) -> bool:
    """One convex oblique section: minor axis close to d, area close to its ellipse's."""
    if len(coords) < 0.5 * math.pi * d_px**2 / 4:
        return False
    e = ellipse_from_moments(coords, spacing_yx)
    ellipse_area = math.pi / 4 * e["axis_major_length"] * e["axis_minor_length"]
    return 0.8 * d_px <= e["axis_minor_length"] <= 1.25 * d_px and abs(len(coords) / ellipse_area - 1) < 0.12


def _axes_batch(cyy, cyx, cxx) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``segment._axes`` for many covariances at once: 4 sqrt(eigenvalues) and the orientation."""
    half_trace = 0.5 * (cyy + cxx)
    root = np.sqrt(np.maximum(0.0, (0.5 * (cyy - cxx)) ** 2 + cyx**2))
    l1, l2 = half_trace + root, np.maximum(0.0, half_trace - root)
    return 4.0 * np.sqrt(l1), 4.0 * np.sqrt(l2), 0.5 * np.arctan2(2.0 * cyx, cyy - cxx)


def _cell_rows(z, coords, weights, member, spacing_yx, blob, blob_area, filaments, blob_filaments=None) -> list[dict]:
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


def _cell_row(z, coords, weights, spacing_yx, blob, blob_filaments, blob_area, filament) -> dict:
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


def _measured_metric(coords, spacing_yx) -> np.ndarray | None:
    """Metric (mm^-2) of the ellipse with the same second moments as a section: x^T M x <= 1 inside."""
    if len(coords) < 3:
        return None
    cov = pixel_covariance(coords * np.asarray(spacing_yx, float))
    try:
        return np.linalg.inv(4.0 * cov)
    except np.linalg.LinAlgError:
        return None


def _section_offset(slopes, curvatures, a_mm) -> np.ndarray:
    """Centroid of a curved tube's section less its centreline's crossing (mm, (m, 2)), to first order.

    Near its slice a centreline is the parabola ``c + s t + k t^2 / 2`` (slope s, in-plane curvature k
    per mm of z, as in :func:`ctbundle.track._kernels._tube_point`). The section of the tube of radius a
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
