"""Inclinations: phi_i of each filament against the twist axis, and Omega_B of Eq. (2).

phi is the angle between the axis and the tangent of the path, from a local cubic
(Savitzky-Golay) fit of y(z) and x(z) over a window of twice the diameter, with the fit's attenuation of a
path that turns about the axis undone (:func:`local_tangents`: a cubic's slope is 0.9% low over a window of
25 slices turning 0.12 rad per slice, a twisted pair at 1080 deg in 0.21 mm voxels); the cross-section
ellipse gives an independent estimate (``phi_ellipse_deg``: of the two tangents an ellipse allows,
the one nearer the path's). Eq. (2), tan(phi_i) = Omega_B r_i: Omega_B by least squares through the
origin on each filament's mean tan(phi) and r over the central half of the bundle region, with its
standard error (:func:`twist_rate`); with theta and theta_c given, the predicted (theta - theta_c)/L_B.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy.signal import savgol_coeffs, savgol_filter

# Omega_B's standard error beyond this fraction of Omega_B flags ``poor_eq2_fit``
EQ2_RELATIVE_SE = 0.1


def path_tangents(tr: pd.DataFrame, spacing, d: float, axis=None) -> np.ndarray:
    """Unit tangents (rows of ``tr``, 3) in physical (z, y, x): each filament's path fitted over a
    window of twice the diameter (at least 5 slices); with the twist ``axis`` (z, y, x) given, the fit's
    attenuation of the turning about it undone (:func:`local_tangents`)."""
    window = tangent_window(d, spacing[0])
    tangents = np.zeros((len(tr), 3))
    z = tr.z.to_numpy()
    for rows in tr.groupby("filament").indices.values():
        runs = contiguous_runs(z[rows])
        for run in runs:  # no fit across slices left out (blank): nothing was measured there
            # a run of one or two rows between blank slices has no tangent of its own
            short = len(runs) > 1 and len(run) < 3
            tangents[rows[run]] = np.nan if short else _tangents(tr.iloc[rows[run]], spacing, window, axis)
    return tangents


def handedness(tr: pd.DataFrame, pos_mm: np.ndarray, point, direction, d: float) -> str | None:
    """The twist's hand: ``"right"`` where the filaments turn about the axis counter-clockwise in (x, y) as they
    advance along it (a right-handed helix in the volume's frame x = column, y = row, z = slice), ``"left"``
    the other way; None where fewer than two thirds of the filaments agree or none turns (all on the axis).

    Per filament the turn is the sum of its azimuth's steps between neighbouring slices (none across a gap),
    over its rows in the bundle region (all its rows without one) farther than d/4 from the axis, where the
    azimuth is defined. ``pos_mm``: the rows' (z, y, x) in mm, aligned with ``tr``; ``point`` and
    ``direction`` the axis in (z, y, x)."""
    axis = np.asarray(direction, float)[::-1]               # (x, y, z)
    rel = (pos_mm - np.asarray(point, float))[:, ::-1]
    e1 = np.array([1.0, 0.0, 0.0]) - axis[0] * axis
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)                                 # e1 x e2 = axis: a right-handed frame about it
    u, v = rel @ e1, rel @ e2
    use = (np.hypot(u, v) > d / 4) & ((tr.region == "bundle").to_numpy() if "region" in tr and
                                      (tr.region == "bundle").any() else True)
    psi = np.arctan2(v, u)
    turns = []
    z, fil = tr.z.to_numpy(), tr.filament.to_numpy()
    for f in np.unique(fil):
        rows = np.flatnonzero((fil == f) & use)
        rows = rows[np.argsort(z[rows], kind="stable")]
        step = np.diff(z[rows]) == 1
        if not step.any():
            continue
        turn = float(np.angle(np.exp(1j * np.diff(psi[rows])))[step].sum())
        if abs(turn) > 0.1:  # a tenth of a radian or more: a filament that turns
            turns.append(turn)
    if not turns:
        return None
    right = float(np.mean(np.asarray(turns) > 0))
    return "right" if right >= 2 / 3 else "left" if right <= 1 / 3 else None


def tangent_window(d: float, dz: float) -> int:
    """The slices the tangents are fitted over: twice the diameter, at least 5."""
    return max(5, int(round(2 * d / dz)))


def contiguous_runs(z) -> list[np.ndarray]:
    """Index arrays of the runs of consecutive slices in ``z`` (sorted): a filament's rows split where slices
    are missing (blank slices hold no row), so that no derivative bridges them.

    >>> [r.tolist() for r in contiguous_runs([3, 4, 5, 9, 10])]
    [[0, 1, 2], [3, 4]]
    """
    z = np.asarray(z)
    if not len(z):
        return []
    return np.split(np.arange(len(z)), np.flatnonzero(np.diff(z) != 1) + 1)


def second_difference_noise(values) -> float:
    """The white noise in a path sampled once per slice: the robust spread (1.4826 MAD) of its second differences
    over sqrt(6) (noise of sigma gives second differences of sigma sqrt(6); a smooth path's own curvature adds
    little over one slice). ``values``: one coordinate's second differences, or several concatenated."""
    values = np.asarray(values, float)
    return float(1.4826 * np.median(np.abs(values - np.median(values))) / math.sqrt(6))


def inclination_deg(tangents: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """phi: the angle (deg) of each tangent to the axis ``direction``."""
    return np.degrees(np.arccos(np.clip(np.abs(tangents @ direction), 0.0, 1.0)))


def azimuthal_tan(tangents: np.ndarray, radial: np.ndarray, direction) -> np.ndarray:
    """tan of each tangent's turn about the axis: its component around the axis (along u x the radial unit
    vector; ``radial``: each row's offset from the axis, :func:`~ctbundle.measure._axis.radial_offsets`' third
    item) over its component along it, |t . e_psi| / |t . u| (NaN on the axis). A filament that migrates
    moves radially too, which tan(phi) counts and Eq. (2)'s Omega_B r does not: with migration of 0.25 mm the
    twist rate fitted to tan(phi) was 0.14-0.21% high even from the true centres (2026-12-21)."""
    u = np.asarray(direction, float)
    radial = np.asarray(radial, float)
    norm = np.linalg.norm(radial, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        e_psi = np.cross(u, radial / norm[:, None])
        return np.abs((tangents * e_psi).sum(axis=1)) / np.abs(tangents @ u)


def twist_rate(r_core_mm, tan_phi_core) -> tuple[float | None, float | None]:
    """Omega_B of Eq. (2), tan(phi_i) = Omega_B r_i, by least squares through the origin.

    Returns ``(omega, omega_se)`` in rad/mm over the filaments with both values, or ``(None, None)``
    with fewer than two.

    >>> omega, se = twist_rate([1.0, 2.0, 3.0], [0.1, 0.2, 0.3])
    >>> round(omega, 6), round(se, 6)
    (0.1, 0.0)
    """
    r_core_mm, tan_phi_core = np.asarray(r_core_mm, float), np.asarray(tan_phi_core, float)
    ok = np.isfinite(r_core_mm) & np.isfinite(tan_phi_core)
    rr, tt = r_core_mm[ok], tan_phi_core[ok]
    if len(rr) < 2 or (rr**2).sum() <= 0:
        return None, None
    omega = float((rr * tt).sum() / (rr**2).sum())
    resid = tt - omega * rr
    omega_se = float(math.sqrt((resid**2).sum() / max(len(rr) - 1, 1) / (rr**2).sum()))
    return omega, omega_se


def _tangents(track: pd.DataFrame, spacing, window_slices: int, axis=None) -> np.ndarray:
    """Unit tangents (n, 3) in physical (z, y, x) of one filament's path (rows sorted by z, every slice)."""
    dz, dy, dx = spacing
    if len(track) < 3:
        return np.tile([1.0, 0.0, 0.0], (max(len(track), 0), 1))
    return local_tangents(track.y.to_numpy() * dy, track.x.to_numpy() * dx, dz, window_slices, axis)


def local_tangents(y_mm: np.ndarray, x_mm: np.ndarray, dz: float, window_slices: int, axis=None) -> np.ndarray:
    """Unit tangents (n, 3) of a path sampled once per slice (``y_mm, x_mm`` at slices ``dz`` apart, n >= 3)
    from local cubic fits (Savitzky-Golay) over ``window_slices`` (at most the path).

    With ``axis`` (a unit vector, z, y, x) given, the slope the path takes beyond the axis's own is divided by
    the fit's gain at the rate its direction turns (:func:`turning_gain`): a cubic passes a line exactly but
    flattens a helix, whose slope it gives low by 1 - gain (0.9% over 25 slices turning 0.12 rad per slice;
    tan(phi) as low, and Omega_B with it). The rate is the slope of the direction's azimuth, fitted over the
    same window, where the path leans more than 5 deg from the axis (nearer, the azimuth is noise and the
    slope too small to matter); rows within half a window of the path's ends, where the fit is not centred,
    keep the fit's slope."""
    n = len(y_mm)
    win = min(window_slices | 1, n if n % 2 else n - 1)
    order = min(3, win - 1)  # a cubic: a quadratic's slope is 5% low over a window turning 40 deg
    vy = savgol_filter(y_mm, win, order, deriv=1, delta=dz, mode="interp")
    vx = savgol_filter(x_mm, win, order, deriv=1, delta=dz, mode="interp")
    if axis is not None and order == 3 and n > win:
        a = np.asarray(axis, float)
        ay, ax = a[1] / a[0], a[2] / a[0]
        uy, ux = vy - ay, vx - ax
        rate = np.abs(savgol_filter(np.unwrap(np.arctan2(uy, ux)), win, 2, deriv=1, mode="interp"))  # rad/slice
        leaning = np.hypot(uy, ux) > math.tan(math.radians(5.0))
        inner = np.zeros(n, bool)
        inner[win // 2:n - win // 2] = True
        gain = np.where(leaning & inner, turning_gain(win, rate), 1.0)
        vy, vx = ay + uy / gain, ax + ux / gain
    t = np.column_stack([np.ones(n), vy, vx])
    return t / np.linalg.norm(t, axis=1)[:, None]


def turning_gain(window: int, rate) -> np.ndarray:
    """The gain of the cubic Savitzky-Golay slope over ``window`` slices (odd) on a path turning ``rate``
    rad per slice (a helix about the axis: sin(rate k)): sum_k c_k sin(rate k) / rate, 1 for a line; the rate
    is capped where the gain falls to 0.95 (1.5 pi / window, beyond which the window spans most of a turn and
    the fit is not to be corrected but shortened).

    >>> print(np.round(turning_gain(25, [0.0, 0.06, 0.12]), 4))
    [1.     0.9994 0.9908]
    """
    k = np.arange(window) - window // 2
    c = savgol_coeffs(window, 3, deriv=1, use="dot")
    w = np.clip(np.atleast_1d(np.asarray(rate, float)), 1e-9, 1.5 * np.pi / window)
    return (c[None, :] * np.sin(np.outer(w, k))).sum(axis=1) / w


def _ellipse_angle(row_tilt_deg, row_direction_deg, tangent, axis) -> float:
    """Angle to the axis of the tangent an ellipse implies (two candidates: the one nearer ``tangent``)."""
    if not np.isfinite(row_tilt_deg):
        return np.nan
    tilt = math.radians(row_tilt_deg)
    a = math.radians(row_direction_deg)  # major-axis direction, from +x towards +y
    best, best_dot = np.nan, -1.0
    for sign in (1.0, -1.0):
        t = np.array([math.cos(tilt), sign * math.sin(tilt) * math.sin(a), sign * math.sin(tilt) * math.cos(a)])
        dot = abs(float(t @ tangent))
        if dot > best_dot:
            best_dot, best = dot, math.degrees(math.acos(min(1.0, abs(float(t @ axis)))))
    return best


def ellipse_estimates(tr, tangents, direction, central_z, cross_sections) -> dict:
    """phi from the cross-section ellipse at the central slice (median over +-2 slices), per filament."""
    if cross_sections is None or "tilt_direction_deg" not in cross_sections:
        return {}
    cs = cross_sections[(cross_sections.filament >= 0) & (cross_sections.z.between(central_z - 2, central_z + 2))]
    out = {}
    tan_of = {(int(f), int(z)): tangents[i] for i, (f, z) in enumerate(zip(tr.filament, tr.z))}
    for fid, rows in cs.groupby("filament"):
        vals = [_ellipse_angle(r.tilt_deg, r.tilt_direction_deg, tan_of.get((int(fid), int(r.z)), direction),
                               direction) for r in rows.itertuples()]
        vals = [v for v in vals if np.isfinite(v)]
        if vals:
            out[int(fid)] = float(np.median(vals))
    return out


