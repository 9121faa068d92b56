"""Radial statistics: R_g, R_min and R_max at the central cross-section and in every slice.

The central cross-section is perpendicular to the twist axis at the middle of the bundle region
(or of the tracked slices without a bundle); each r_i is the mean over the filament's centres
within d/2 of it along the axis (a z slice of a tilted bundle is not a cross-section, and a single
centre's 0.03 mm of noise is 3% of a central filament's radius). R_g = sqrt(mean r_i^2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from .._shared.columns import PROFILE_COLUMNS


@dataclass(frozen=True)
class CentralRadii:
    """The filaments' radii at the central cross-section (mm)."""

    R_g_mm: float
    R_min_mm: float
    R_max_mm: float


def at_central_section(tr: pd.DataFrame, d: float) -> pd.DataFrame:
    """Each filament's mean ``r_mm`` and ``phi_deg`` over its centres within d/2 of the central
    cross-section (``tr.s_mm`` measured from it); indexed by filament."""
    return tr[tr.s_mm.abs() <= d / 2].groupby("filament")[["r_mm", "phi_deg"]].mean()


def central_radii(at_c: pd.DataFrame) -> CentralRadii:
    """R_g, R_min, R_max of the radii :func:`at_central_section` gives (NaN where no filament is there)."""
    rc = at_c.r_mm.to_numpy()
    if not len(rc):
        return CentralRadii(np.nan, np.nan, np.nan)
    return CentralRadii(R_g_mm=float(np.sqrt(np.mean(rc**2))), R_min_mm=float(rc.min()), R_max_mm=float(rc.max()))


def radial_profiles(tr, per_slice_contacts) -> pd.DataFrame:
    """One row per slice: the mean s, the number of filaments, R_g, R_min, R_max, the touching pairs
    and the region most of its rows lie in (``PROFILE_COLUMNS``)."""
    g = tr.groupby("z")
    prof = g.agg(s_mm=("s_mm", "mean"), n=("r_mm", "size"), R_min_mm=("r_mm", "min"), R_max_mm=("r_mm", "max"),
                 region=("region", lambda v: v.mode().iloc[0]))
    prof["R_g_mm"] = np.sqrt(g.r_mm.apply(lambda v: np.mean(v**2)))
    prof["contacts"] = per_slice_contacts.reindex(prof.index, fill_value=0).astype(int)
    return prof.reset_index()[PROFILE_COLUMNS]




def central_section(s_mm, point, direction, region, dz: float, z_range) -> tuple[float, np.ndarray, int]:
    """The central cross-section: the middle of the bundle region (or of the tracked positions
    without one). Returns its axial position ``s_mid`` (mm, from ``point``), the axis point there
    (mm) and its slice (clipped to ``z_range``)."""
    if region is not None:
        s_mid = 0.5 * (region.s_start_mm + region.s_end_mm)
    else:
        s_mid = 0.5 * (s_mm.min() + s_mm.max())
    axis_mid = point + s_mid * direction
    central_z = int(np.clip(round(axis_mid[0] / dz), z_range[0], z_range[1]))
    return s_mid, axis_mid, central_z


def measured_centre(s_mm, z, filament, s_mid: float, central_z: int, d: float, margin: int = 0) -> float:
    """The central cross-section's position ``s_mid``, moved where slices left out of tracking (blank: no
    row there) lie within ``margin`` slices of its slice ``central_z`` (the window of the tangents' fit,
    :func:`~ctbundle.measure._inclination.path_tangents`, poorer at a run's end, and d/2), or leave a filament
    without a centre within d/2 of it: to the nearest slice that shows every filament (its mean s) with no
    blank slice within ``margin``, so that the central radii and inclinations come from measured centres,
    never from positions or tangents bridged across a gap. ``s_mid`` itself where nothing is blank there."""
    s_mm, z, filament = np.asarray(s_mm, float), np.asarray(z), np.asarray(filament)
    n = len(np.unique(filament))
    near = np.abs(s_mm - s_mid) <= d / 2
    table = pd.DataFrame({"z": z, "s": s_mm})
    per = table.groupby("z").s.agg(["mean", "size"])
    full = per[per["size"] == n]
    present = per.index.to_numpy()  # slices with rows: every slice of the tracks but the blank ones
    lo, hi = int(present.min()), int(present.max())

    def clear(k):  # no blank slice within the margin (inside the tracks)
        window = np.arange(max(lo, k - margin), min(hi, k + margin) + 1)
        return bool(np.isin(window, present).all())

    if len(np.unique(filament[near])) == n and central_z in full.index and clear(central_z):
        return s_mid
    if not len(full):
        return s_mid
    inside = np.array([clear(int(k)) for k in full.index])
    if inside.any():
        full = full[inside]
    return float(full["mean"].to_numpy()[np.argmin(np.abs(full["mean"].to_numpy() - s_mid))])