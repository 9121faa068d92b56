"""The fan-outs: each filament's inclination alpha_i beyond the bundle, the clamps and L, Eq. (9).

A straight line is fitted to each filament's centres in each fan-out (beyond the bundle end and
at least a diameter outside the bundle radius); alpha is its angle to the axis, alpha_f the mean
over filaments and ends. With the clamp radius R_0, the clamp planes are where the fan-out lines
reach r = R_0 (their mean over filaments), L their distance, and Eq. (9)
tan(alpha_i) = 2 sqrt(R_0^2 - r_i^2) / (L - L_B) is compared. Before contact the whole path is the
straight line, compared with tan(alpha_f) = 2 R_0 sin(theta/2) / L.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from .. import model


def alpha_statistics(fil: pd.DataFrame) -> tuple[float | None, float | None]:
    """alpha_f and its spread (deg): mean and standard deviation over every filament's ends that have an
    inclination (None without one; the spread None with fewer than two)."""
    alphas = fil[["alpha_low_deg", "alpha_high_deg"]].to_numpy().ravel()
    alphas = alphas[np.isfinite(alphas)]
    alpha_f = float(alphas.mean()) if len(alphas) else None
    spread = float(alphas.std()) if len(alphas) > 1 else None
    return alpha_f, spread


def clamp_length(fil: pd.DataFrame) -> float | None:
    """L: the distance between the clamp planes, each the mean over filaments of where its fan-out's
    line reaches R_0 (``s_clamp_low_mm``, ``s_clamp_high_mm``); None unless both ends have one."""
    ends = fil[["s_clamp_low_mm", "s_clamp_high_mm"]].mean(skipna=True)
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


def fanout_alphas(ft, region, direction, point, spacing, d, profiles, clamp_radius_mm) -> dict:
    """Each fan-out's inclination, and where its straight line reaches the clamp radius (with R_0)."""
    dz, dy, dx = spacing
    pos = np.column_stack([ft.z * dz, ft.y * dy, ft.x * dx]).astype(float)
    out = {"alpha_low_deg": np.nan, "alpha_high_deg": np.nan, "s_clamp_low_mm": np.nan, "s_clamp_high_mm": np.nan}
    if region is None:  # the hyperboloid: the whole path is one straight line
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
    for side, sel in (("low", s < region.s_start_mm), ("high", s > region.s_end_mm)):
        sel = sel & (r >= r_core + d)
        if sel.sum() < 5:
            continue
        a, u = _line_angle(pos[sel], direction)
        out[f"alpha_{side}_deg"] = a
        if clamp_radius_mm is not None:
            low, high = _clamp_positions(pos[sel], u, point, direction, clamp_radius_mm)
            out[f"s_clamp_{side}_mm"] = low if side == "low" else high
    return out


