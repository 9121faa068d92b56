"""Measure the bundle from tracked filament paths: the paper's structural quantities.

From a tracks table (``filament, z, y, x`` in voxels, one row per filament and
slice, as :func:`ctbundle.track.track_volume` gives it) :func:`measure_bundle`
derives, in this order:

1. **Twist axis**: first a line fitted (least squares) to the per-slice mean
   of the filament centres; in a bundle then the line about which every
   filament turns at one rate (:func:`_refine_axis`, a fit of the centres'
   azimuths that leaves their radii free, so that neither an uneven packing nor
   migration pulls it); before contact the line through the mean centres at
   common axial positions (:func:`_fit_axis_s`). A point, the unit direction and
   the tilt against the scanner z axis. Every radius is the distance of a centre
   from that line and every axial position ``s_mm`` its projection on it, so a
   tilted scan measures the same as an aligned one. The region and the axis are
   refined together (three rounds), starting from the middle half of the
   tracked slices.
2. **Bundle region**: first where the largest filament radius R_max(s) stays
   within d/4 of its median over the central third of the tracked slices (d the
   filament diameter); then each end from the fan-outs (:func:`_exits`): a
   fan-out is a straight line that leaves the helix where it meets the cylinder
   of its filament's radius in the bundle; the outer filaments leave first and
   together, inner ones later, so each end is the mean of the earliest quarter of
   the exits. There is no bundle (the hyperboloid regime, before contact) when no
   two filaments touch in the central third. L_B is the length between the two
   ends along the axis.
3. **Radial statistics** at the central cross-section (perpendicular to the
   axis at the middle of the bundle region, or of the tracked slices without a
   bundle; each r_i the mean over the filament's centres within d/2 of it):
   R_g = sqrt(mean r_i^2), R_min, R_max; and the same per slice (``profiles``).
4. **Inclination phi_i**: the angle between the axis and the tangent of the
   path, from a local cubic (Savitzky-Golay) fit of y(z) and x(z) over a
   window of twice the diameter; the cross-section ellipse gives an independent
   estimate (``phi_ellipse_deg``: of the two tangents an ellipse allows, the one
   nearer the path's).
5. **Eq. (2)**: Omega_B from tan(phi_i) = Omega_B r_i by least squares through
   the origin, on each filament's mean tan(phi) and r over the central half of
   the bundle region, with its standard error; with theta and theta_c given,
   the predicted (theta - theta_c) / L_B with the measured L_B.
6. **Fan-out inclination alpha_i**: a straight line fitted to each filament's
   centres in each fan-out (beyond the bundle end and at least a diameter
   outside the bundle radius), its angle to the axis; alpha_f their mean. With
   the clamp radius R_0, the clamp planes are where the fan-out lines reach
   r = R_0 (their mean over filaments), L their distance, and Eq. (9)
   tan(alpha_i) = 2 sqrt(R_0^2 - r_i^2) / (L - L_B) is compared. Before contact
   the whole path is the straight line, compared with
   tan(alpha_f) = 2 R_0 sin(theta/2) / L.
7. **Migration** (Hearle, Gupta and Merchant 1965) over the bundle region:
   Y_i = (r_i / R_B)^2 with R_B the mean over the region of the per-slice largest
   radius; Ybar_i, D_i = RMS(Y_i - Ybar_i), I_i = RMS(dY_i/ds) per mm (from Y
   smoothed over a diameter), F_i = I_i / (2 sqrt(3) D_i).
8. **Contacts**: per slice, the pairs of filaments whose axes are within
   ``(1 + contact_tolerance) d`` (the distance of one centre from the other's
   path in the slices around, so oblique sections are not mistaken for distant
   ones); their number per cross-section and its mean over the bundle region (the
   paper had to assume n_c = 1, 4, 12, 22 for n = 2, 4, 8, 16).

Units: positions in voxels (``z, y, x``), physical quantities in mm, degrees
or rad/mm, named so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy.signal import savgol_filter

from . import model
from .columns import CONTACT_COLUMNS, MIGRATION_COLUMNS, PROFILE_COLUMNS

__all__ = ["BundleMeasurement", "measure_bundle"]

_AXIS_ROUNDS = 3


@dataclass(frozen=True)
class BundleMeasurement:
    """The bundle's structure measured from tracked paths (see the module docstring for the methods).

    axis_point_vox : (z, y, x) point of the twist axis at the central cross-section.
    axis_direction : unit direction (dz, dy, dx) in physical space, dz > 0.
    tilt_deg : angle of the axis to the scanner z axis.
    bundle : ``{"z_start", "z_end", "length_mm", "s_start_mm", "s_end_mm"}`` or None (no bundle).
    central_z : slice of the central cross-section.
    R_g_mm, R_min_mm, R_max_mm : at the central cross-section.
    twist_rate_rad_per_mm, twist_rate_se_rad_per_mm : Omega_B of Eq. (2) and its standard error.
    predicted_twist_rate_rad_per_mm : (theta - theta_c) / L_B when theta and theta_c are given.
    alpha_f_deg, alpha_f_spread_deg : mean and standard deviation of the fan-out inclinations.
    length_mm : clamp-to-clamp distance L from the fan-outs (with the clamp radius), else None.
    contacts_mean_per_section : mean number of touching pairs per cross-section in the bundle.
    tracks : the input tracks with ``s_mm, r_mm, phi_deg, region`` added.
    filaments : one row per filament (see ``FILAMENT_COLUMNS`` in the README).
    profiles : one row per slice: ``z, s_mm, n, R_g_mm, R_min_mm, R_max_mm, contacts, region``.
    contacts : one row per touching pair and slice: ``z, filament_a, filament_b, distance_mm``.
    """

    n_filaments: int
    voxel_size_mm: tuple[float, float, float]
    diameter_mm: float
    axis_point_vox: tuple[float, float, float]
    axis_direction: tuple[float, float, float]
    tilt_deg: float
    bundle: dict | None
    central_z: int
    R_g_mm: float
    R_min_mm: float
    R_max_mm: float
    twist_rate_rad_per_mm: float | None
    twist_rate_se_rad_per_mm: float | None
    predicted_twist_rate_rad_per_mm: float | None
    alpha_f_deg: float | None
    alpha_f_spread_deg: float | None
    length_mm: float | None
    contacts_mean_per_section: float
    tracks: pd.DataFrame = field(repr=False)
    filaments: pd.DataFrame = field(repr=False)
    profiles: pd.DataFrame = field(repr=False)
    contacts: pd.DataFrame = field(repr=False)
    warnings: tuple[str, ...] = ()
    flags: tuple[str, ...] = ()

    def summary(self) -> dict:
        """The JSON summary: the keys of ``summary.json``."""
        def num(v):
            return None if v is None or not np.isfinite(v) else float(v)

        fil = []
        for r in self.filaments.itertuples():
            fil.append({"filament": int(r.filament), "r_mm": num(r.r_mm), "phi_deg": num(r.phi_deg),
                        "phi_ellipse_deg": num(r.phi_ellipse_deg), "alpha_deg": num(r.alpha_deg),
                        "alpha_low_deg": num(r.alpha_low_deg), "alpha_high_deg": num(r.alpha_high_deg),
                        "migration": {"mean_position": num(r.mean_position), "rms_deviation": num(r.rms_deviation),
                                      "intensity_per_mm": num(r.intensity_per_mm),
                                      "frequency_per_mm": num(r.frequency_per_mm)}})
        return {
            "n_filaments": int(self.n_filaments),
            "voxel_size_mm": [float(v) for v in self.voxel_size_mm],
            "diameter_mm": float(self.diameter_mm),
            "axis": {"point_vox": [float(v) for v in self.axis_point_vox],
                     "direction": [float(v) for v in self.axis_direction], "tilt_deg": float(self.tilt_deg)},
            "bundle": None if self.bundle is None else {k: (int(v) if k.startswith("z_") else float(v))
                                                        for k, v in self.bundle.items()},
            "central": {"z": int(self.central_z), "R_g_mm": num(self.R_g_mm), "R_min_mm": num(self.R_min_mm),
                        "R_max_mm": num(self.R_max_mm)},
            "twist_rate_rad_per_mm": num(self.twist_rate_rad_per_mm),
            "twist_rate_se_rad_per_mm": num(self.twist_rate_se_rad_per_mm),
            "predicted_twist_rate_rad_per_mm": num(self.predicted_twist_rate_rad_per_mm),
            "alpha_f_deg": num(self.alpha_f_deg), "alpha_f_spread_deg": num(self.alpha_f_spread_deg),
            "length_mm": num(self.length_mm),
            "filaments": fil,
            "contacts": {"mean_per_section": num(self.contacts_mean_per_section)},
            "warnings": list(self.warnings), "flags": list(self.flags),
        }


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _fit_axis(pos_mm: np.ndarray, slices: np.ndarray, keep: np.ndarray):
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


def _fit_axis_s(pos_mm, fids, point, direction, s_range, rounds: int = 2):
    """Line through the mean centres at common axial positions ``s`` (not in common slices).

    In a slice of a tilted bundle the filaments are cut at different positions along the axis, so
    the per-slice mean of their centres is off the axis; at a common s, for a symmetric
    arrangement (a hyperboloid from uniform clamps), it lies on the axis.
    """
    for _ in range(rounds):
        s, _, _ = _radial(pos_mm, point, direction)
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


def _refine_axis(pos_mm, fids, slices, keep, point, direction):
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

    fit = least_squares(residuals, start)
    c, a, _, _ = frame(fit.x)
    return c, a


def _radial(pos_mm, point, direction):
    rel = pos_mm - point
    s = rel @ direction
    perp = rel - s[:, None] * direction
    return s, np.linalg.norm(perp, axis=1), perp


def _tangents(track: pd.DataFrame, spacing, window_slices: int) -> np.ndarray:
    """Unit tangents (n, 3) in physical (z, y, x) of one filament's path (rows sorted by z, every slice)."""
    dz, dy, dx = spacing
    n = len(track)
    if n < 3:
        return np.tile([1.0, 0.0, 0.0], (max(n, 0), 1))
    win = min(window_slices | 1, n if n % 2 else n - 1)
    order = min(3, win - 1)  # a cubic: a quadratic's slope is 5% low over a window turning 40 deg
    vy = savgol_filter(track.y.to_numpy() * dy, win, order, deriv=1, delta=dz, mode="interp")
    vx = savgol_filter(track.x.to_numpy() * dx, win, order, deriv=1, delta=dz, mode="interp")
    t = np.column_stack([np.ones(n), vy, vx])
    return t / np.linalg.norm(t, axis=1)[:, None]


def _ellipse_angle(row_tilt_deg, row_direction_deg, tangent, axis):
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


def _line_angle(points_mm, axis):
    """Angle (deg) between the principal direction of points and the axis, and that direction."""
    centred = points_mm - points_mm.mean(axis=0)
    direction = np.linalg.svd(centred, full_matrices=False)[2][0]
    return math.degrees(math.acos(min(1.0, abs(float(direction @ axis))))), direction


def measure_bundle(tracks: pd.DataFrame, voxel_size_mm, diameter_mm: float, *, cross_sections=None,
                   theta_deg: float | None = None, theta_c_deg: float | None = None,
                   clamp_radius_mm: float | None = None, contact_tolerance: float = 0.05) -> BundleMeasurement:
    """Measure twist axis, bundle region, radii, inclinations, Eq. (2), fan-outs, migration and contacts.

    Parameters
    ----------
    tracks : DataFrame
        ``filament, z, y, x`` (voxels), one row per filament and slice (gaps closed), and optionally
        ``tilt_deg``; the ``tracks`` of :func:`ctbundle.track.track_volume`.
    voxel_size_mm : (dz, dy, dx)
    diameter_mm : filament diameter d.
    cross_sections : DataFrame, optional
        The cross-section table (for the ellipse's tilt direction, ``phi_ellipse_deg``).
    theta_deg, theta_c_deg : optional
        Applied twist and contact angle, for the Eq. (2) prediction (both needed) and, before
        contact, the fan-out prediction (theta).
    clamp_radius_mm : optional
        R_0, for L and the Eq. (9) comparison.
    contact_tolerance : float
        Axes within (1 + tolerance) d touch.

    Returns
    -------
    BundleMeasurement
    """
    from ._validation import RULES, check_number
    from .io import parse_voxel_size

    if tracks is None or not len(tracks):
        raise ValueError("no tracks to measure")
    missing = [c for c in ("filament", "z", "y", "x") if c not in getattr(tracks, "columns", ())]
    if missing:
        raise ValueError(f"tracks: no {', '.join(missing)} column(s); give the tracks of ctbundle.track_volume "
                         f"(tracks.csv)")
    spacing = parse_voxel_size(voxel_size_mm, name="voxel_size_mm")
    dz, dy, dx = spacing
    d = check_number("diameter_mm", diameter_mm, RULES["diameter"], warn=False)
    found: list[str] = []
    flags: list[str] = []
    tr = tracks.sort_values(["filament", "z"]).reset_index(drop=True).copy()
    ids = np.sort(tr.filament.unique())
    n = len(ids)
    if n < 2:
        raise ValueError(f"the tracks hold {n} filament(s): a bundle needs at least two")
    complete_slices = int((tr.groupby("z").size() == n).sum())
    if complete_slices < 5:
        raise ValueError(f"only {complete_slices} slices show all {n} filaments: too few to measure a bundle")
    pos = np.column_stack([tr.z * dz, tr.y * dy, tr.x * dx]).astype(float)
    slices = tr.z.to_numpy().astype(int)
    z_all = np.unique(slices)
    z_lo, z_hi = int(z_all.min()), int(z_all.max())

    # -- tangents and contacts: they do not depend on the axis
    window = max(5, int(round(2 * d / dz)))
    tangents = np.zeros((len(tr), 3))
    for rows in tr.groupby("filament").indices.values():
        tangents[rows] = _tangents(tr.iloc[rows], spacing, window)
    contacts = _contacts(tr, spacing, d, contact_tolerance)
    per_slice_contacts = contacts.groupby("z").size().reindex(z_all, fill_value=0)

    # -- axis and bundle region, refined together
    span = z_hi - z_lo
    keep = z_all[(z_all >= z_lo + span / 4) & (z_all <= z_hi - span / 4)]
    bundle = None
    point, direction = _fit_axis(pos, slices, keep)
    for _ in range(_AXIS_ROUNDS):
        s, r, perp = _radial(pos, point, direction)
        tr["s_mm"], tr["r_mm"] = s, r
        bundle, keep_new = _bundle_region(tr, perp, d, per_slice_contacts)
        if keep_new is None or len(keep_new) < 3:
            break
        keep = keep_new
        point, direction = _fit_axis(pos, slices, keep)
        if bundle is not None:  # in a helix every filament turns about the true axis at one rate
            point, direction = _refine_axis(pos, tr.filament.to_numpy(), slices, keep, point, direction)
    if bundle is None:  # a hyperboloid (or no bundle found): the mean centres at common s
        s, _, _ = _radial(pos, point, direction)
        lo, hi = np.percentile(s, [10, 90])
        point, direction = _fit_axis_s(pos, tr.filament.to_numpy(), point, direction, (lo, hi))
    s, r, perp = _radial(pos, point, direction)
    tr["s_mm"], tr["r_mm"] = s, r
    if bundle is not None:
        bundle, _ = _bundle_region(tr, perp, d, per_slice_contacts)

    # the central cross-section: middle of the bundle (or of the tracks without one); the axis point there
    if bundle is not None:
        s_mid = 0.5 * (bundle["s_start_mm"] + bundle["s_end_mm"])
    else:
        s_mid = 0.5 * (tr.s_mm.min() + tr.s_mm.max())
    axis_mid = point + s_mid * direction
    central_z = int(np.clip(round(axis_mid[0] / dz), z_lo, z_hi))
    tr["s_mm"] = tr.s_mm - s_mid
    if bundle is not None:
        bundle["s_start_mm"] -= s_mid
        bundle["s_end_mm"] -= s_mid
    point = axis_mid
    tilt_deg = math.degrees(math.acos(min(1.0, abs(direction[0]))))

    # -- inclinations
    tr["phi_deg"] = np.degrees(np.arccos(np.clip(np.abs(tangents @ direction), 0.0, 1.0)))

    region = np.full(len(tr), "hyperboloid" if bundle is None else "bundle", dtype=object)
    if bundle is not None:
        region[tr.s_mm.to_numpy() < bundle["s_start_mm"]] = "fanout_low"
        region[tr.s_mm.to_numpy() > bundle["s_end_mm"]] = "fanout_high"
    tr["region"] = region

    # -- per-slice profiles
    profiles = _profiles(tr, per_slice_contacts)
    prof_in = profiles[profiles.region == "bundle"] if bundle is not None else profiles.iloc[0:0]
    contacts_mean = float(prof_in.contacts.mean()) if len(prof_in) else 0.0

    # -- per filament: central r and phi, ellipse estimate, fan-outs, migration
    # each filament's radius and inclination at the central cross-section: its mean over the centres
    # within half a diameter of it along the axis (a z slice of a tilted bundle is not a cross-section;
    # and a single centre's 0.03 mm of noise is 3% of a central filament's radius)
    at_c = tr[tr.s_mm.abs() <= d / 2].groupby("filament")[["r_mm", "phi_deg"]].mean()
    ell = _ellipse_estimates(tr, tangents, direction, central_z, cross_sections)
    rows = []
    core = None
    if bundle is not None:
        half = 0.25 * (bundle["s_end_mm"] - bundle["s_start_mm"])
        core = tr[(tr.region == "bundle") & (tr.s_mm.abs() <= half)]
    for fid in ids:
        ft = tr[tr.filament == fid]
        row = {"filament": int(fid), "r_mm": float(at_c.r_mm.get(fid, np.nan)),
               "phi_deg": float(at_c.phi_deg.get(fid, np.nan)), "phi_ellipse_deg": ell.get(fid, np.nan)}
        if core is not None:
            fc = core[core.filament == fid]
            row["r_core_mm"] = float(fc.r_mm.mean()) if len(fc) else np.nan
            row["tan_phi_core"] = float(np.tan(np.radians(fc.phi_deg)).mean()) if len(fc) else np.nan
            row["r_entry_mm"] = _entry_radius(ft, bundle, d)
        row.update(_fanout_alphas(ft, bundle, direction, point, spacing, d, profiles, clamp_radius_mm))
        rows.append(row)
    fil = pd.DataFrame(rows)
    alphas = fil[["alpha_low_deg", "alpha_high_deg"]].to_numpy().ravel()
    alphas = alphas[np.isfinite(alphas)]
    fil["alpha_deg"] = fil[["alpha_low_deg", "alpha_high_deg"]].mean(axis=1, skipna=True)
    alpha_f = float(alphas.mean()) if len(alphas) else None
    alpha_spread = float(alphas.std()) if len(alphas) > 1 else None

    # -- Eq. (2)
    omega = omega_se = omega_pred = None
    if core is not None:
        ok = np.isfinite(fil.r_core_mm) & np.isfinite(fil.tan_phi_core)
        rr, tt = fil.r_core_mm[ok].to_numpy(), fil.tan_phi_core[ok].to_numpy()
        if len(rr) >= 2 and (rr**2).sum() > 0:
            omega = float((rr * tt).sum() / (rr**2).sum())
            resid = tt - omega * rr
            omega_se = float(math.sqrt((resid**2).sum() / max(len(rr) - 1, 1) / (rr**2).sum()))
            fil["eq2_residual_deg"] = np.degrees(np.arctan(fil.tan_phi_core) - np.arctan(omega * fil.r_core_mm))
            if omega_se > 0.1 * abs(omega):
                flags.append("poor_eq2_fit")
                found.append(f"Eq. (2) fits poorly: Omega_B = {omega:.4f} +- {omega_se:.4f} rad/mm")
        if theta_deg is not None and theta_c_deg is not None:
            omega_pred = math.radians(theta_deg - theta_c_deg) / bundle["length_mm"]
            fil["phi_predicted_deg"] = np.degrees(model.bundle_inclination(
                math.radians(theta_deg), math.radians(theta_c_deg), bundle["length_mm"], fil.r_core_mm))

    # -- migration over the bundle region
    mig = _migration(tr, d, dz)
    fil = fil.merge(mig, on="filament", how="left")

    # -- clamp-to-clamp length and Eq. (9) / hyperboloid prediction
    length_mm = None
    if clamp_radius_mm is not None:
        ends = fil[["s_clamp_low_mm", "s_clamp_high_mm"]].mean(skipna=True)
        if np.isfinite(ends).all():
            length_mm = float(ends.iloc[1] - ends.iloc[0])
    if length_mm is not None:
        R0 = float(clamp_radius_mm)
        if bundle is not None:  # Eq. (9) at each filament's entry radius
            fil["alpha_predicted_deg"] = np.degrees(model.fanout_inclination_bundle(
                fil.r_entry_mm, R0, length_mm, bundle["length_mm"])) if length_mm > bundle["length_mm"] else np.nan
        elif theta_deg is not None:
            fil["alpha_predicted_deg"] = math.degrees(math.atan(2 * R0 * math.sin(math.radians(theta_deg) / 2)
                                                                / length_mm))

    if bundle is None:
        flags.append("no_bundle")
        touching = int((per_slice_contacts > 0).sum())
        if touching:
            # past contact, but the filaments touch over too short a stretch for a bundle region: say so, not
            # "before contact" (series phantoms just past contact, 2026-12-16: true L_B 0.9-6.6 mm)
            flags.append("bundle_too_short")
            found.append(f"filaments touch in {touching} slices, but no region where they are wrapped together "
                         f"is longer than 2 d = {2 * d:.1f} mm along the axis (just past contact): no bundle "
                         f"region is measured, and L_B is below that")
        else:
            found.append("no two filaments touch in the central third of the tracked slices: no bundle region "
                         "(the hyperboloid regime, before contact)")
    elif bundle.pop("cut"):
        flags.append("bundle_cut_by_field_of_view")
        found.append(f"the bundle region reaches the end of the tracked slices ({bundle['z_start']}-"
                     f"{bundle['z_end']}): L_B = {bundle['length_mm']:.2f} mm is only a lower bound, and the "
                     f"central cross-section is the middle of what is seen")
    if len(at_c) < n:
        flags.append("central_section_incomplete")
        found.append(f"only {len(at_c)} of {n} filaments are tracked at the central cross-section "
                     f"(slice {central_z})")
    rc = at_c.r_mm.to_numpy()
    for col in ("r_core_mm", "r_entry_mm", "tan_phi_core", "s_clamp_low_mm", "s_clamp_high_mm"):
        if col not in fil:
            fil[col] = np.nan
    return BundleMeasurement(
        n_filaments=n, voxel_size_mm=spacing, diameter_mm=d,
        axis_point_vox=(float(point[0] / dz), float(point[1] / dy), float(point[2] / dx)),
        axis_direction=tuple(float(v) for v in direction), tilt_deg=tilt_deg, bundle=bundle, central_z=central_z,
        R_g_mm=float(np.sqrt(np.mean(rc**2))) if len(rc) else np.nan,
        R_min_mm=float(rc.min()) if len(rc) else np.nan, R_max_mm=float(rc.max()) if len(rc) else np.nan,
        twist_rate_rad_per_mm=omega, twist_rate_se_rad_per_mm=omega_se,
        predicted_twist_rate_rad_per_mm=omega_pred, alpha_f_deg=alpha_f, alpha_f_spread_deg=alpha_spread,
        length_mm=length_mm, contacts_mean_per_section=contacts_mean, tracks=tr, filaments=fil,
        profiles=profiles, contacts=contacts, warnings=tuple(found), flags=tuple(flags))


def _bundle_region(tr, perp, d, per_slice_contacts):
    """The bundle's ends from R_max(s), or None before contact; and the slices to refit the axis on.

    ``perp``: each row's offset from the axis (mm, 3D, perpendicular to it), aligned with ``tr``.
    """
    per = tr.groupby("z").agg(s=("s_mm", "mean"), rmax=("r_mm", "max"), count=("r_mm", "size"))
    per = per[per["count"] == per["count"].max()]  # slices that show every filament
    if len(per) < 5:
        return None, None
    zs = per.index.to_numpy()
    span = zs.max() - zs.min()
    middle = (zs >= zs.min() + span / 3) & (zs <= zs.max() - span / 3)
    if per_slice_contacts.reindex(zs[middle], fill_value=0).sum() == 0:
        return None, zs[middle]
    r_core = float(np.median(per.rmax.to_numpy()[middle]))
    ok = per.rmax.to_numpy() <= r_core + d / 4
    centre = int(np.argmin(np.abs(zs - np.median(zs[middle]))))
    lo = centre
    while lo > 0 and ok[lo - 1]:
        lo -= 1
    hi = centre
    while hi < len(zs) - 1 and ok[hi + 1]:
        hi += 1
    s = per.s.to_numpy()
    s_start, s_end, cut = _exits(tr, perp, s[lo], s[hi], d)
    cut = cut or lo == 0 or hi == len(zs) - 1
    if s_end - s_start < 2 * d:
        return None, zs[middle]
    keep = zs[lo:hi + 1]
    # the region's slices, trimmed by a diameter at each end where exits are staggered
    trim = keep[(s[lo:hi + 1] >= s_start + d) & (s[lo:hi + 1] <= s_end - d)]
    bundle = {"z_start": int(zs[lo]), "z_end": int(zs[hi]), "length_mm": float(s_end - s_start),
              "s_start_mm": float(s_start), "s_end_mm": float(s_end), "cut": bool(cut)}
    return bundle, (trim if len(trim) >= 3 else keep)


def _exits(tr, perp, s_lo, s_hi, d):
    """Bundle ends: at each end, the earliest exit of a filament from the helix.

    A filament's exit is where the straight line fitted to its fan-out (least squares in 3D through
    its centres at least a diameter beyond the region ``s_lo .. s_hi`` where R_max stays at the
    bundle radius; ``perp`` holds each row's offset from the axis) meets the cylinder of the
    filament's radius in the bundle, on the clamp side: the fan-out starts on the helix. That
    radius is first the filament's median over the region's central half, then (as migration
    changes it along the bundle) its mean between one and two diameters inside the exit found
    (beyond the bend of the junction), twice more. Where a line never comes that close (a tangent
    fan-out, with noise), its closest approach. Without fan-outs at an end, the region's own end
    there (and ``cut``).
    """
    found = {"low": [], "high": []}
    quarter = 0.25 * (s_hi - s_lo)
    middle = 0.5 * (s_hi + s_lo)
    for _, g in tr.groupby("filament"):
        s, r, q = g.s_mm.to_numpy(), g.r_mm.to_numpy(), perp[g.index.to_numpy()]
        core = np.abs(s - middle) <= quarter
        if not core.any():
            continue
        r_in = float(np.median(r[core]))
        for side, beyond in (("low", s < s_lo - d), ("high", s > s_hi + d)):
            if beyond.sum() < 5:
                continue
            # the fan-out's line: its offset from the axis linear in s, q(s) = q0 + s q1 (a least-squares
            # line in 3D); then r^2 = a s^2 + b s + c. (A quadratic fitted to r^2 alone extrapolates its
            # vertex from one side and put the closest approach of tangent fan-outs 0.6-1.3 mm off.)
            (q0, q1), *_ = np.linalg.lstsq(np.column_stack([np.ones(beyond.sum()), s[beyond]]), q[beyond],
                                           rcond=None)
            a, b, c = q1 @ q1, 2.0 * (q0 @ q1), q0 @ q0
            if a <= 0:
                continue
            s_min = -b / (2 * a)
            radius, exit_s = r_in, None
            for _ in range(3):  # the radius just inside the exit (migration changes it along the bundle)
                disc = b * b - 4 * a * (c - radius**2)
                root = math.sqrt(disc) / (2 * a) if disc > 0 else 0.0
                exit_s = s_min - root if side == "low" else s_min + root
                inward = 1.0 if side == "low" else -1.0
                near = (inward * (s - exit_s) >= d) & (inward * (s - exit_s) <= 2 * d)
                if not near.any():
                    break
                radius = float(np.mean(r[near]))
            found[side].append(exit_s)
    # the outer filaments leave first, together; the others later (staggered): the mean of the
    # earliest quarter of the exits (at least one) at each end
    def earliest(values, sign):
        values = np.sort(sign * np.asarray(values))
        return float(sign * values[:max(1, len(values) // 4)].mean())

    s_start = earliest(found["low"], -1.0) if found["low"] else s_lo
    s_end = earliest(found["high"], 1.0) if found["high"] else s_hi
    return float(s_start), float(s_end), not (found["low"] and found["high"])


def _contacts(tr, spacing, d, tolerance) -> pd.DataFrame:
    """Touching pairs per slice: filaments whose axes come within ``(1 + tolerance) d``.

    The distance of a pair in slice z is the smaller of the two distances from one filament's centre
    in z to the other's path (its centres in the slices within 2 d / dz of z). A tight helix curves
    too much for the distance to a tangent line, and oblique neighbours are closest at other z.
    """
    dz, dy, dx = spacing
    fids = np.sort(tr.filament.unique())
    index = {f: k for k, f in enumerate(fids)}
    z0, z1 = int(tr.z.min()), int(tr.z.max())
    path = np.full((len(fids), z1 - z0 + 1, 3), np.nan)
    path[tr.filament.map(index).to_numpy(), tr.z.to_numpy().astype(int) - z0] = np.column_stack(
        [tr.z * dz, tr.y * dy, tr.x * dx])
    w = max(1, int(math.ceil(2 * d / dz)))
    limit = (1 + tolerance) * d
    iu, ju = np.triu_indices(len(fids), 1)
    out = []
    for k in range(path.shape[1]):
        here = path[:, k]                                                 # (n, 3)
        if np.isnan(here[:, 0]).sum() > len(fids) - 2:
            continue
        window = path[:, max(0, k - w):k + w + 1]                        # (n, W, 3)
        diff = here[:, None, None, :] - window[None, :, :, :]            # (i, j, W, 3): centre i to path j
        sq = (diff**2).sum(axis=3)
        # a neighbour absent from the whole window (not yet entered, or left the view) is far away
        dist = np.sqrt(np.where(np.isnan(sq), np.inf, sq).min(axis=2))
        pair = np.fmin(dist[iu, ju], dist[ju, iu])
        with np.errstate(invalid="ignore"):
            touch = pair <= limit
        for a, b, dd in zip(fids[iu[touch]], fids[ju[touch]], pair[touch]):
            out.append((z0 + k, int(a), int(b), float(dd)))
    return pd.DataFrame(out, columns=CONTACT_COLUMNS)


def _profiles(tr, per_slice_contacts) -> pd.DataFrame:
    g = tr.groupby("z")
    prof = g.agg(s_mm=("s_mm", "mean"), n=("r_mm", "size"), R_min_mm=("r_mm", "min"), R_max_mm=("r_mm", "max"),
                 region=("region", lambda v: v.mode().iloc[0]))
    prof["R_g_mm"] = np.sqrt(g.r_mm.apply(lambda v: np.mean(v**2)))
    prof["contacts"] = per_slice_contacts.reindex(prof.index, fill_value=0).astype(int)
    return prof.reset_index()[PROFILE_COLUMNS]


def _ellipse_estimates(tr, tangents, direction, central_z, cross_sections) -> dict:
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


def _entry_radius(ft, bundle, d) -> float:
    """Where a filament enters the bundle: its mean r within d of each bundle end, averaged over the ends."""
    inside = ft[ft.region == "bundle"]
    ends = [inside.r_mm[inside.s_mm <= bundle["s_start_mm"] + d], inside.r_mm[inside.s_mm >= bundle["s_end_mm"] - d]]
    values = [float(e.mean()) for e in ends if len(e)]
    return float(np.mean(values)) if values else np.nan


def _clamp_positions(points, u, point, direction, radius):
    """Axial positions (low, high) where the line through ``points`` along ``u`` reaches ``radius``."""
    p0 = points.mean(axis=0)
    rel = p0 - point
    w0 = rel - (rel @ direction) * direction
    wu = u - (u @ direction) * direction
    A, B, C = wu @ wu, 2 * (w0 @ wu), w0 @ w0 - radius**2
    disc = B * B - 4 * A * C
    if A <= 1e-12 or disc < 0:
        return np.nan, np.nan
    s_roots = [float((p0 + t * u - point) @ direction) for t in ((-B - math.sqrt(disc)) / (2 * A),
                                                                  (-B + math.sqrt(disc)) / (2 * A))]
    return min(s_roots), max(s_roots)


def _fanout_alphas(ft, bundle, direction, point, spacing, d, profiles, clamp_radius_mm) -> dict:
    """Each fan-out's inclination, and where its straight line reaches the clamp radius (with R_0)."""
    dz, dy, dx = spacing
    pos = np.column_stack([ft.z * dz, ft.y * dy, ft.x * dx]).astype(float)
    out = {"alpha_low_deg": np.nan, "alpha_high_deg": np.nan, "s_clamp_low_mm": np.nan, "s_clamp_high_mm": np.nan}
    if bundle is None:  # the hyperboloid: the whole path is one straight line
        if len(pos) >= 3:
            a, u = _line_angle(pos, direction)
            out["alpha_low_deg"] = out["alpha_high_deg"] = a
            if clamp_radius_mm is not None:
                out["s_clamp_low_mm"], out["s_clamp_high_mm"] = _clamp_positions(pos, u, point, direction,
                                                                                 clamp_radius_mm)
        return out
    inside = profiles[profiles.region == "bundle"]
    r_core = float(inside.R_max_mm.median()) if len(inside) else 0.0
    s, r = ft.s_mm.to_numpy(), ft.r_mm.to_numpy()
    for side, sel in (("low", s < bundle["s_start_mm"]), ("high", s > bundle["s_end_mm"])):
        sel = sel & (r >= r_core + d)
        if sel.sum() < 5:
            continue
        a, u = _line_angle(pos[sel], direction)
        out[f"alpha_{side}_deg"] = a
        if clamp_radius_mm is not None:
            low, high = _clamp_positions(pos[sel], u, point, direction, clamp_radius_mm)
            out[f"s_clamp_{side}_mm"] = low if side == "low" else high
    return out


def _migration(tr, d, dz) -> pd.DataFrame:
    """Migration statistics of each filament over the rows of ``tr`` in the bundle (``region == "bundle"``;
    none before contact): Ybar, D, I (per mm, from Y smoothed over d) and F."""
    cols = MIGRATION_COLUMNS
    inb = tr[tr.region == "bundle"]
    if not len(inb):
        return pd.DataFrame(columns=cols)
    R_B = float(inb.groupby("z").r_mm.max().mean())
    rows = []
    for fid, g in inb.groupby("filament"):
        g = g.sort_values("s_mm")
        Y = (g.r_mm.to_numpy() / R_B) ** 2
        s = g.s_mm.to_numpy()
        ybar = float(Y.mean())
        D = float(np.sqrt(np.mean((Y - ybar) ** 2)))
        if len(Y) >= 5:
            win = max(5, int(round(d / dz)) | 1)
            win = min(win, len(Y) if len(Y) % 2 else len(Y) - 1)
            ds = np.gradient(s)
            ds[ds == 0] = np.nan
            dY = savgol_filter(Y, win, 2, deriv=1) / np.nanmedian(ds)
            intensity = float(np.sqrt(np.nanmean(dY**2)))
        else:
            intensity = np.nan
        freq = intensity / (2 * math.sqrt(3) * D) if D > 0 else np.nan
        rows.append({"filament": int(fid), "mean_position": ybar, "rms_deviation": D,
                     "intensity_per_mm": intensity, "frequency_per_mm": freq})
    return pd.DataFrame(rows, columns=cols)
