"""The twist axis: where every radius and axial position is measured from.

First a line fitted (least squares) to the per-slice mean of the filament centres; in a bundle
then the line about which every filament turns at one rate (:func:`refine_axis`, a fit of the
centres' azimuths that leaves their radii free, so that neither an uneven packing nor migration
pulls it); before contact the line through the mean centres at common axial positions
(:func:`fit_axis_s`). The bundle region and the axis are refined together
(:func:`axis_and_region`, three rounds), starting from the middle half of the tracked slices.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ._region import BundleRegion, bundle_region

AXIS_ROUNDS = 3
# the axis' uncertainty from a jackknife over this many blocks of consecutive slices (neighbouring slices' errors
# are correlated: the packing and migration change over a diameter or more, not from slice to slice)
AXIS_BLOCKS = 8


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def fit_axis(pos_mm: np.ndarray, slices: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Line through the per-slice mean centres of the kept slices: (point (3,), direction (3,))."""
    rows = np.isin(slices, keep)
    frame = pd.DataFrame(pos_mm[rows], columns=["z", "y", "x"]).assign(k=slices[rows])
    centres = frame.groupby("k")[["z", "y", "x"]].mean().to_numpy()
    if len(centres) < 3:
        centres = pd.DataFrame(pos_mm, columns=["z", "y", "x"]).assign(k=slices).groupby("k").mean().to_numpy()
    zc = centres[:, 0]
    A = np.column_stack([np.ones_like(zc), zc - zc.mean()])
    (y0, by), *_ = np.linalg.lstsq(A, centres[:, 1], rcond=None)
    (x0, bx), *_ = np.linalg.lstsq(A, centres[:, 2], rcond=None)
    return np.array([zc.mean(), y0, x0]), _unit([1.0, by, bx])


def fit_axis_s(pos_mm, fids, point, direction, s_range, rounds: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Line through the mean centres at common axial positions ``s`` (not in common slices).

    In a slice of a tilted bundle the filaments are cut at different positions along the axis, so
    the per-slice mean of their centres is off the axis; at a common s, for a symmetric
    arrangement (a hyperboloid from uniform clamps), it lies on the axis.
    """
    for _ in range(rounds):
        s, _, _ = radial_offsets(pos_mm, point, direction)
        grid = np.linspace(s_range[0], s_range[1], 64)
        means, ok = np.zeros((len(grid), 3)), np.zeros(len(grid), int)
        for f in np.unique(fids):
            sel = fids == f
            order = np.argsort(s[sel])
            sf, pf = s[sel][order], pos_mm[sel][order]
            inside = (grid >= sf[0]) & (grid <= sf[-1])
            for c in range(3):
                means[inside, c] += np.interp(grid[inside], sf, pf[:, c])
            ok += inside
        full = ok == ok.max()
        if full.sum() < 3:
            break
        pts = means[full] / ok[full, None]
        centre = pts.mean(axis=0)
        new_dir = np.linalg.svd(pts - centre, full_matrices=False)[2][0]
        direction = new_dir if new_dir[0] > 0 else -new_dir
        point = centre
    return point, direction


def refine_axis(pos_mm, fids, slices, keep, point, direction) -> tuple[np.ndarray, np.ndarray]:
    """The twist axis: the line about which every filament turns at one rate (a helix bundle).

    Least squares of the tangential (azimuthal) offsets of the centres of the kept slices from the
    model ``psi_i(s) = psi_i + Omega s``, over the axis (a point and a direction), Omega and one
    phase per filament; the radial offsets are left free, so migration (radii that vary along the
    bundle) does not pull the axis. The per-slice mean of the centres lies on the axis only for a
    symmetric packing, and a fit of the radii's constancy is pulled by migration.
    """
    from scipy.optimize import least_squares

    rows = np.isin(slices, keep)
    p, f = pos_mm[rows], fids[rows]
    labels, inverse = np.unique(f, return_inverse=True)
    z0 = float(point[0])
    y0 = point[1] + (z0 - point[0]) * direction[1] / direction[0]
    x0 = point[2] + (z0 - point[0]) * direction[2] / direction[0]

    def frame(q):
        a = _unit([1.0, q[2], q[3]])
        e1 = _unit(np.array([0.0, 1.0, 0.0]) - a[1] * a)
        return np.array([z0, q[0], q[1]]), a, e1, np.cross(a, e1)

    # starting rate and phases from the azimuths about the first estimate
    c, a, e1, e2 = frame([y0, x0, direction[1] / direction[0], direction[2] / direction[0]])
    rel = p - c
    s = rel @ a
    psi = np.arctan2(rel @ e2, rel @ e1)
    rates, phases = [], np.zeros(len(labels))
    for k in range(len(labels)):
        sel = inverse == k
        order = np.argsort(s[sel])
        ss, pp = s[sel][order], np.unwrap(psi[sel][order])
        if len(ss) >= 3:
            rates.append(np.polyfit(ss, pp, 1)[0])
    omega = float(np.median(rates)) if rates else 0.0
    for k in range(len(labels)):
        sel = inverse == k
        phases[k] = np.angle(np.mean(np.exp(1j * (psi[sel] - omega * s[sel]))))
    start = np.concatenate([[y0, x0, direction[1] / direction[0], direction[2] / direction[0], omega], phases])

    def residuals(q):
        c, a, e1, e2 = frame(q)
        rel = p - c
        s = rel @ a
        ang = q[5 + inverse] + q[4] * s
        # the offset across the expected radial direction: r sin(psi - psi_model)
        return (rel @ e2) * np.cos(ang) - (rel @ e1) * np.sin(ang)

    # each phase moves only its own filament's rows: a sparse Jacobian (7 evaluations per step for 16 filaments
    # where a dense one takes 22; the same fit)
    from scipy.sparse import csr_matrix

    rows = np.arange(len(p))
    sparsity = csr_matrix((np.ones(len(p)), (rows, 5 + inverse)), shape=(len(p), 5 + len(labels))).tolil()
    sparsity[:, :5] = 1
    fit = least_squares(residuals, start, jac_sparsity=sparsity)
    c, a, _, _ = frame(fit.x)
    return c, a


def radial_offsets(pos_mm, point, direction) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each position's axial position s, radius r and offset from the axis (3D, perpendicular to it); mm."""
    rel = pos_mm - point
    s = rel @ direction
    perp = rel - s[:, None] * direction
    return s, np.linalg.norm(perp, axis=1), perp




def axis_and_region(tr: pd.DataFrame, pos_mm: np.ndarray, d: float, per_slice_contacts: pd.Series, *,
                    replicates: bool = True) -> tuple[np.ndarray, np.ndarray, BundleRegion | None, list]:
    """The twist axis and the bundle region, refined together.

    ``tr``: the tracks (``filament, z``; rows aligned with ``pos_mm``, the centres in mm). Starts
    from the line through the middle half of the tracked slices; each round measures the region
    about the axis (:func:`ctbundle.measure._region.bundle_region`) and refits the axis on it. Returns
    ``point`` (mm), ``direction`` (unit, dz > 0), the :class:`BundleRegion` (None without one) and the
    axis' jackknife replicates (:func:`axis_replicates`; none with ``replicates`` False).
    """
    slices = tr.z.to_numpy().astype(int)
    fids = tr.filament.to_numpy()
    z_all = np.unique(slices)
    z_lo, z_hi = int(z_all.min()), int(z_all.max())
    span = z_hi - z_lo
    keep = z_all[(z_all >= z_lo + span / 4) & (z_all <= z_hi - span / 4)]
    frame = tr[["filament", "z"]].copy()  # the rows about the current axis
    region: BundleRegion | None = None
    point, direction = fit_axis(pos_mm, slices, keep)
    for _ in range(AXIS_ROUNDS):
        frame["s_mm"], frame["r_mm"], perp = radial_offsets(pos_mm, point, direction)
        region, keep_new = bundle_region(frame, perp, d, per_slice_contacts)
        if keep_new is None or len(keep_new) < 3:
            break
        keep = keep_new
        point, direction = fit_axis(pos_mm, slices, keep)
        if region is not None:  # in a helix every filament turns about the true axis at one rate
            point, direction = refine_axis(pos_mm, fids, slices, keep, point, direction)
    if region is None:  # a hyperboloid (or no bundle found): the mean centres at common s
        s, _, _ = radial_offsets(pos_mm, point, direction)
        s_range = tuple(np.percentile(s, [10, 90]))
        final = point, direction
        point, direction = fit_axis_s(pos_mm, fids, point, direction, s_range)

        def refit(rows):
            return fit_axis_s(pos_mm[rows], fids[rows], *final, s_range)
        replicate_slices = z_all
    else:
        def refit(rows):
            p, u = fit_axis(pos_mm[rows], slices[rows], keep)
            return refine_axis(pos_mm[rows], fids[rows], slices[rows], keep, p, u)
        replicate_slices = keep
    replicates = axis_replicates(refit, slices, replicate_slices, fids) if replicates else []
    if region is not None:
        frame["s_mm"], frame["r_mm"], perp = radial_offsets(pos_mm, point, direction)
        region, _ = bundle_region(frame, perp, d, per_slice_contacts)
    return point, direction, region, replicates


def axis_replicates(refit, slices: np.ndarray, fitted: np.ndarray, fids: np.ndarray | None = None,
                    blocks: int = AXIS_BLOCKS) -> list:
    """The axis refitted with each of ``blocks`` runs of consecutive slices of the ``fitted`` ones left out in
    turn (a delete-a-block jackknife): ``[(point, direction), ...]``, from ``refit(rows)`` (a boolean mask of the
    rows of ``slices`` to fit on). A short stretch (fewer than three slices per block) leaves out groups of
    filaments (``fids``, the rows' filaments) in turn instead: a bundle of a few diameters (5.5 mm, n = 20,
    2026-12-21) has too few slices to split, and its axis was 3 deg off. None with fewer than three of either."""
    fitted = np.unique(fitted)
    groups = []
    if len(fitted) >= 3 * blocks:
        groups = [~np.isin(slices, part) for part in np.array_split(fitted, blocks)]
    elif fids is not None and len(np.unique(fids)) >= 3:
        ids = np.unique(fids)
        groups = [~np.isin(fids, part) for part in np.array_split(ids, min(blocks, len(ids)))]
    out = []
    for rows in groups:
        try:
            point, direction = refit(rows)
        except (ValueError, np.linalg.LinAlgError):
            continue
        out.append((np.asarray(point, float), np.asarray(direction, float)))
    return out


def replicate_spread(values: np.ndarray) -> np.ndarray:
    """The jackknife standard error of an estimate from its delete-a-block replicates (axis 0):
    sqrt((B - 1) / B * sum (v_b - mean v)^2); NaN with fewer than three."""
    values = np.asarray(values, float)
    b = len(values)
    if b < 3:
        return np.full(values.shape[1:], np.nan)
    return np.sqrt((b - 1) / b * np.nansum((values - np.nanmean(values, axis=0)) ** 2, axis=0))
