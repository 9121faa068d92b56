"""The fan-outs: each filament's inclination alpha_i beyond the bundle, the clamps and L, Eq. (9).

The fan-out region of a filament's end is where its centres lie beyond the bundle end and at least a
diameter outside the bundle radius, in view. There, as the paper defines it:

* ``alpha_<end>_deg``: the mean local inclination, the mean over the region of the angle between
  the path's tangent (``phi_deg`` of the tracks) and the twist axis;
* beside it ``alpha_<end>_line_deg``, the inclination of a straight line fitted to the region's
  centres, and ``fanout_<end>_curvature_per_mm``, the mean curvature (the turn of the tangent
  between the region's first and last fifth over the arc between them): where a fan-out curves
  (pushed aside by its neighbours) the two inclinations differ, by about 1 deg at 0.005 /mm;
* ``fanout_<end>_s_start_mm`` / ``_s_end_mm``: the region used, along the axis;
* ``alpha_<end>_reason`` where no inclination is measured: ``fanout_out_of_view`` (the scan ends
  before the fan-out separates from the bundle), ``cut_by_image_edge`` (the filament leaves the
  image at its side first), ``fanout_too_short`` (fewer than ``MIN_FANOUT_ROWS`` centres).

A fan-out whose straight line misses the clamp ring that the other fan-outs of its end reach (by
more than ``OUTLIER_MARGIN_MM``, at the plane where they come closest to one radius: R_0 when given)
is an outlier (:func:`fanout_outliers`): flagged, named in the warnings, and left out of alpha_f,
its spread and L. alpha_f is the mean over the other measured fan-outs, with their number.

With the clamp radius R_0, the clamp planes are where the fan-outs' straight lines reach r = R_0
(their mean over filaments), L their distance, and Eq. (9) tan(alpha_i) = 2 sqrt(R_0^2 - r_i^2) /
(L - L_B) is compared. Before contact the whole path is the fan-out (a straight generator of the
hyperboloid), compared with tan(alpha_f) = 2 R_0 sin(theta/2) / L.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from .. import model
from ._inclination import local_tangents, second_difference_noise

# a fan-out needs this many centres in its region to have an inclination
MIN_FANOUT_ROWS = 5
# a fan-out whose straight line passes further than this from the clamp ring the others reach, plus a tenth of
# the distance it is extrapolated over (a short or curved fan-out's line is less sure far away), is an outlier;
# the test needs this many measured fan-outs at an end (a median of three is fragile)
OUTLIER_MARGIN_MM = 3.0
OUTLIER_SLACK = 0.1
OUTLIER_MIN_FANOUTS = 4
ENDS = ("low", "high")


def alpha_statistics(fil: pd.DataFrame, outliers=()) -> tuple[float | None, float | None, int]:
    """alpha_f and its spread (deg): mean and standard deviation over the fan-outs that have an
    inclination, but for the ``outliers`` ((filament, end) pairs); and how many fan-outs that is
    (alpha_f None without one, the spread None with fewer than two)."""
    skip = set(outliers)
    alphas = np.array([a for fid, lo, hi in zip(fil.filament, fil.alpha_low_deg, fil.alpha_high_deg)
                       for end, a in (("low", lo), ("high", hi)) if np.isfinite(a) and (int(fid), end) not in skip])
    alpha_f = float(alphas.mean()) if len(alphas) else None
    spread = float(alphas.std()) if len(alphas) > 1 else None
    return alpha_f, spread, int(len(alphas))


def fanout_outliers(fil: pd.DataFrame, lines: dict, point, direction, clamp_radius_mm=None,
                    margin_mm: float = OUTLIER_MARGIN_MM) -> list[tuple]:
    """The fan-outs whose straight lines miss the clamp ring the others reach.

    Every fan-out of one end runs to the same clamp: a ring of radius R_0 in one plane. At that plane
    (where the fan-outs' lines lie closest to one radius: ``clamp_radius_mm`` when given, else their
    median) a fan-out whose line passes more than ``margin_mm`` plus ``OUTLIER_SLACK`` times the
    distance from its region to that plane from the ring disagrees with its neighbours and with the
    geometry Eq. (9) rests on. (Comparing inclinations directly would flag true ones: an inner
    filament leaves the bundle later and rises more steeply, 60 deg against its neighbours' 40-44 deg
    on an n = 8 phantom.) Needs ``OUTLIER_MIN_FANOUTS`` measured fan-outs at an end.

    ``lines``: ``{(filament, end): (point, direction)}`` in mm; ``point``, ``direction``: the twist
    axis. Returns ``(filament, end, alpha_deg, neighbours' median alpha, radius of its line at the
    clamp plane, the ring's radius)`` for each outlier.

    >>> axis, centre = np.array([1.0, 0.0, 0.0]), np.zeros(3)
    >>> ring = [np.array([-60.0, 20 * np.cos(a), 20 * np.sin(a)]) for a in np.linspace(0, 6, 6)]
    >>> starts = [np.array([-30.0, 8 * np.cos(a), 8 * np.sin(a)]) for a in np.linspace(0, 6, 6)]
    >>> lines = {(k, "low"): (b, (a - b) / np.linalg.norm(a - b)) for k, (a, b) in enumerate(zip(ring, starts))}
    >>> lines[2, "low"] = (starts[2], np.array([-1.0, 0.1, 0.0]) / np.hypot(1, 0.1))  # 5.7 deg: misses the ring
    >>> fil = pd.DataFrame({"filament": range(6), "alpha_low_deg": 24.0, "alpha_high_deg": np.nan})
    >>> [(f, end) for f, end, *_ in fanout_outliers(fil, lines, centre, axis)]
    [(2, 'low')]
    """
    out = []
    for end in ENDS:
        keys = [k for k in lines if k[1] == end]
        if len(keys) < OUTLIER_MIN_FANOUTS:
            continue
        p0 = np.array([lines[k][0] for k in keys])
        u = np.array([lines[k][1] for k in keys])
        s0 = (p0 - point) @ direction
        far = s0.min() if end == "low" else s0.max()
        grid = far + (-1.0 if end == "low" else 1.0) * np.arange(0.0, 300.0, 0.5)
        radii = np.array([_radius_at(p, v, point, direction, grid) for p, v in zip(p0, u)])   # (fan-outs, grid)
        ring = np.nanmedian(radii, axis=0) if clamp_radius_mm is None else np.full(len(grid), float(clamp_radius_mm))
        with np.errstate(invalid="ignore"):
            miss = np.nanmedian(np.abs(radii - ring), axis=0)
        if not np.isfinite(miss).any():
            continue
        at = int(np.nanargmin(miss))
        alpha = fil.set_index("filament")[f"alpha_{end}_deg"]
        for (fid, _), r_k, s_k in zip(keys, radii[:, at], s0):
            if np.isfinite(r_k) and abs(r_k - ring[at]) <= margin_mm + OUTLIER_SLACK * abs(grid[at] - s_k):
                continue
            others = [alpha[f] for f, e in keys if f != fid and np.isfinite(alpha[f])]
            out.append((int(fid), end, float(alpha[fid]), float(np.median(others)) if others else np.nan,
                        float(r_k), float(ring[at])))
    return out


def _radius_at(p0, u, point, direction, s) -> np.ndarray:
    """The distance from the axis of the line through ``p0`` along ``u`` where it reaches the axial
    positions ``s`` (NaN for a line across the axis' direction)."""
    along = float(u @ direction)
    if abs(along) < 1e-9:
        return np.full(np.shape(s), np.nan)
    t = (np.asarray(s, float) - float((p0 - point) @ direction)) / along
    q = (p0 - point)[None, :] + t[:, None] * u[None, :]
    return np.linalg.norm(q - (q @ direction)[:, None] * direction[None, :], axis=1)


def missing_alphas(fil: pd.DataFrame) -> dict:
    """How many fan-outs have no inclination, by reason (``alpha_<end>_reason``)."""
    reasons = pd.concat([fil[f"alpha_{end}_reason"] for end in ENDS])
    counts = reasons[reasons != ""].value_counts()
    return {str(k): int(v) for k, v in counts.items()}


def clamp_length(fil: pd.DataFrame, outliers=()) -> float | None:
    """L: the distance between the clamp planes, each the mean over filaments of where its fan-out's
    line reaches R_0 (``s_clamp_low_mm``, ``s_clamp_high_mm``), but for the ``outliers``; None unless
    both ends have one."""
    clamps = fil[["s_clamp_low_mm", "s_clamp_high_mm"]].copy()
    for fid, end, *_ in outliers:
        clamps.loc[fil.filament == fid, f"s_clamp_{end}_mm"] = np.nan
    ends = clamps.mean(skipna=True)
    if np.isfinite(ends).all():
        return float(ends.iloc[1] - ends.iloc[0])
    return None


def predicted_alpha_deg(fil, region, length_mm: float, clamp_radius_mm: float,
                        theta_deg: float | None) -> np.ndarray | float | None:
    """Eq. (9) at each filament's entry radius (``r_entry_mm``) in a bundle; before contact the
    hyperboloid's tan(alpha_f) = 2 R_0 sin(theta/2) / L (with theta; else None)."""
    R0 = float(clamp_radius_mm)
    if region is not None:
        if length_mm > region.length_mm:
            return np.degrees(model.fanout_inclination_bundle(fil.r_entry_mm, R0, length_mm, region.length_mm))
        return np.nan
    if theta_deg is not None:
        return math.degrees(math.atan(2 * R0 * math.sin(math.radians(theta_deg) / 2) / length_mm))
    return None


def _line_angle(points_mm, axis) -> tuple[float, np.ndarray]:
    """Angle (deg) between the principal direction of points and the axis, and that direction."""
    centred = points_mm - points_mm.mean(axis=0)
    direction = np.linalg.svd(centred, full_matrices=False)[2][0]
    return math.degrees(math.acos(min(1.0, abs(float(direction @ axis))))), direction


def entry_radius(ft, region, d) -> float:
    """Where a filament enters the bundle: its mean r within d of each bundle end, averaged over the ends."""
    inside = ft[ft.region == "bundle"]
    ends = [inside.r_mm[inside.s_mm <= region.s_start_mm + d], inside.r_mm[inside.s_mm >= region.s_end_mm - d]]
    values = [float(e.mean()) for e in ends if len(e)]
    return float(np.mean(values)) if values else np.nan


def _clamp_positions(points, u, point, direction, radius) -> tuple[float, float]:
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


def fanout_alphas(ft, region, direction, point, spacing, d, profiles, clamp_radius_mm,
                  track_ends=None) -> tuple[dict, dict]:
    """Each fan-out's inclinations, curvature and region, or the reason it has none; and where its straight
    line reaches the clamp radius (with R_0). ``ft``: one filament's tracks (``z, y, x, s_mm, r_mm``);
    ``track_ends``: why its track ends at its low and high z (``quality.csv``'s ``end_low``,
    ``end_high``), where known. The local tangents are fitted to the region's own centres
    (:func:`_region_tangents`): the path's smoothed tangents (``phi_deg``) reach back into the bundle's
    junction and biased alpha by up to 1 deg towards the helix on dense bundles (n = 30, 2026-12-17).
    Returns the row of the filaments table and the fitted lines, ``{end: (point, direction)}`` (mm),
    of the fan-outs measured."""
    dz, dy, dx = spacing
    pos = np.column_stack([ft.z * dz, ft.y * dy, ft.x * dx]).astype(float)
    out, lines = {}, {}
    for end in ENDS:
        out.update({f"alpha_{end}_deg": np.nan, f"alpha_{end}_line_deg": np.nan,
                    f"fanout_{end}_curvature_per_mm": np.nan, f"fanout_{end}_s_start_mm": np.nan,
                    f"fanout_{end}_s_end_mm": np.nan, f"alpha_{end}_reason": "", f"s_clamp_{end}_mm": np.nan,
                    f"alpha_{end}_other_fit_deg": np.nan})
    s, r = ft.s_mm.to_numpy(), ft.r_mm.to_numpy()
    if region is None:  # the hyperboloid: the whole path is one straight generator, both its "fan-outs"
        if len(pos) < 3:
            out["alpha_low_reason"] = out["alpha_high_reason"] = "fanout_too_short"
            return out, lines
        fields, u = _inclinations(pos, _region_tangents(pos, d), s, direction)
        for end in ENDS:
            out.update({k.format(end=end): v for k, v in fields.items()})
            lines[end] = (pos.mean(axis=0), u)
        if clamp_radius_mm is not None:
            out["s_clamp_low_mm"], out["s_clamp_high_mm"] = _clamp_positions(pos, u, point, direction,
                                                                             clamp_radius_mm)
        return out, lines
    inside = profiles[profiles.region == "bundle"]
    r_core = float(inside.R_max_mm.median()) if len(inside) else 0.0
    for end, beyond in (("low", s < region.s_start_mm), ("high", s > region.s_end_mm)):
        sel = _without_partial_end(beyond & (r >= r_core + d), ft, end)
        if sel.sum() < MIN_FANOUT_ROWS:
            out[f"alpha_{end}_reason"] = _missing_reason(int(sel.sum()), (track_ends or {}).get(end))
            continue
        fit = _tangent_fit(pos[sel], d)
        fields, u = _inclinations(pos[sel], _tangents_by(pos[sel], d, fit), s[sel], direction)
        out.update({k.format(end=end): v for k, v in fields.items()})
        out[f"alpha_{end}_other_fit_deg"] = _other_fit_alpha(pos[sel], d, direction, fit)
        lines[end] = (pos[sel].mean(axis=0), u)
        if clamp_radius_mm is not None:
            low, high = _clamp_positions(pos[sel], u, point, direction, clamp_radius_mm)
            out[f"s_clamp_{end}_mm"] = low if end == "low" else high
    return out, lines


# a section at a track's far end smaller than this share of its fan-out's median area is cut (the volume's first or
# last slices, dimmed by the reconstruction and the blur beyond them, or the image's side): its centroid is pulled
# towards the part in view, and the path's tangent with it
PARTIAL_AREA = 0.85


def _without_partial_end(sel: np.ndarray, ft, end: str) -> np.ndarray:
    """The fan-out's rows ``sel`` less the run of partial sections at the track's far end (area below
    ``PARTIAL_AREA`` of the region's median, at most half its rows): measured on tube phantoms (2026-12-21), the
    first slices of a volume dimmed the sections to 55-85% of their area and tilted the fitted tangents there by
    up to 30 deg, which took a fan-out's mean inclination 1.4-2.0 deg off. Rows without an area (tracks from
    elsewhere) are kept."""
    if "area" not in ft or sel.sum() < 2 * MIN_FANOUT_ROWS:
        return sel
    rows = np.flatnonzero(sel)  # in order of z: the far end is the first rows at the low end, the last at the high
    area = ft.area.to_numpy(float)[rows]
    if not np.isfinite(area).any():
        return sel
    small = area < PARTIAL_AREA * np.nanmedian(area)
    order = small if end == "low" else small[::-1]
    run = int(np.argmin(order)) if not order.all() else len(order)
    run = min(run, len(rows) // 2)
    if run == 0:
        return sel
    out = sel.copy()
    out[rows[:run] if end == "low" else rows[len(rows) - run:]] = False
    return out


def _inclinations(pos, tangents, s, direction) -> tuple[dict, np.ndarray]:
    """The mean local inclination, the straight line's, the mean curvature and the s range of one fan-out
    region (rows in order of z, their unit tangents); and the line's direction."""
    phi = np.degrees(np.arccos(np.clip(np.abs(tangents @ direction), 0.0, 1.0)))
    line, u = _line_angle(pos, direction)
    fifth = max(1, len(pos) // 5)
    t0, t1 = (_unit(tangents[:fifth].mean(axis=0)), _unit(tangents[-fifth:].mean(axis=0)))
    turn = math.acos(min(1.0, max(-1.0, float(t0 @ t1))))
    arc = float(np.linalg.norm(pos[-fifth:].mean(axis=0) - pos[:fifth].mean(axis=0)))
    return {"alpha_{end}_deg": float(np.mean(phi)), "alpha_{end}_line_deg": line,
            "fanout_{end}_curvature_per_mm": turn / arc if arc > 0 else np.nan,
            "fanout_{end}_s_start_mm": float(s.min()), "fanout_{end}_s_end_mm": float(s.max())}, u


def _region_tangents(pos: np.ndarray, d: float) -> np.ndarray:
    """Unit tangents at the centres ``pos`` (mm, (z, y, x), in order of z, one per slice) of a fan-out
    region: where it spans at least 4 d along z, local cubic fits over 2 d (Savitzky-Golay, as the
    path's tangents), which follow a curvature that changes along it; a shorter region, whose local
    windows would reach its ends' scatter, by one parabola (y and x quadratic in z; a line with fewer
    than six centres). Measured on phantoms (2026-12-17): the local fits took the tube generator's
    curved fan-outs to 0.16 deg where a parabola left 1.6, and a parabola took 6-9 mm fan-outs of an
    n = 16 bundle to 0.67 deg where local fits left 1.2."""
    return _tangents_by(pos, d, _tangent_fit(pos, d))


def _tangent_fit(pos: np.ndarray, d: float) -> str:
    """Which tangents :func:`_region_tangents` takes for a fan-out region: ``"local"`` (cubics over 2 d) or
    ``"parabola"`` (one parabola, a line with fewer than six centres)."""
    n = len(pos)
    dz, window = _local_window(pos, d)
    if n * dz >= 4 * d and n >= window:
        return "local"
    return "local" if n >= window and _curves_beyond(pos, _polynomial_fits(pos)) else "parabola"


def _tangents_by(pos: np.ndarray, d: float, fit: str) -> np.ndarray:
    """Unit tangents of a fan-out region's centres by local cubics over 2 d or by one parabola (``fit``)."""
    if fit == "local":
        dz, window = _local_window(pos, d)
        return local_tangents(pos[:, 1], pos[:, 2], dz, window)
    z = pos[:, 0] - pos[:, 0].mean()
    slopes = [np.polyval(np.polyder(f), z) for f in _polynomial_fits(pos)]
    t = np.column_stack([np.ones(len(pos)), *slopes])
    return t / np.linalg.norm(t, axis=1, keepdims=True)


def _polynomial_fits(pos: np.ndarray) -> list:
    """y and x of a fan-out region quadratic in z about its mean (linear with fewer than six centres)."""
    z = pos[:, 0] - pos[:, 0].mean()
    degree = 2 if len(pos) >= 6 else 1
    return [np.polyfit(z, pos[:, k], degree) for k in (1, 2)]


def _local_window(pos: np.ndarray, d: float) -> tuple[float, int]:
    """A fan-out region's slice spacing along z (mm) and its local cubics' window: 2 d, odd, at least 5."""
    dz = float(np.median(np.diff(pos[:, 0]))) if len(pos) > 1 else 1.0
    return dz, max(5, int(round(2 * d / dz))) | 1


def _other_fit_alpha(pos: np.ndarray, d: float, direction, fit: str) -> float:
    """A fan-out region's mean inclination by the tangents not chosen (``fit``: the :func:`_tangent_fit` taken;
    one parabola where it took local cubics, local cubics where it took the parabola; NaN where the region is
    too short for local cubics): how much alpha depends on that choice, one of its error terms
    (ctbundle.measure._uncertainty)."""
    if len(pos) < max(_local_window(pos, d)[1], 6):
        return np.nan
    other = _tangents_by(pos, d, "parabola" if fit == "local" else "local")
    return float(np.mean(np.degrees(np.arccos(np.clip(np.abs(other @ direction), 0.0, 1.0)))))


def _curves_beyond(pos, fits) -> bool:
    """Whether a fan-out region's centres curve more than one parabola follows: its residual (RMS over y and x)
    above three times the centres' own scatter (from their second differences, robust). A tube phantom's
    fan-outs bent apart by their neighbours turned 30-56 deg along 10 mm; one parabola took their mean
    inclination 2.3 deg off where local cubics follow them (2026-12-21)."""
    z = pos[:, 0] - pos[:, 0].mean()
    resid = np.concatenate([pos[:, k] - np.polyval(f, z) for k, f in zip((1, 2), fits)])
    noise = second_difference_noise(np.concatenate([np.diff(pos[:, k], 2) for k in (1, 2)]))
    return bool(np.sqrt(np.mean(resid**2)) > 3.0 * max(noise, 1e-6))


def _missing_reason(rows_apart: int, track_end: str | None) -> str:
    """Why a fan-out has no inclination: the image's side cut it, the scan ends before it separates from the
    bundle (no centre of it a diameter outside the bundle radius: ``rows_apart`` 0), or too few centres of it
    were tracked where it had separated (a short fan-out, or coarse slices: dz = 0.46 mm leaves 4 centres
    over 2 mm)."""
    if track_end == "left_field_of_view":
        return "cut_by_image_edge"
    if rows_apart == 0 and track_end in ("volume", None):
        return "fanout_out_of_view"
    return "fanout_too_short"


def _unit(v) -> np.ndarray:
    return v / np.linalg.norm(v)
