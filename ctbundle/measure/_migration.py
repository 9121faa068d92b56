"""Migration (Hearle, Gupta and Merchant 1965): how far each filament moves in and out along the bundle.

Over the bundle region: Y_i = (r_i / R_B)^2 with R_B the mean over the region of the per-slice
largest radius; the mean position Ybar_i, the RMS deviation D_i = RMS(Y_i - Ybar_i), the intensity
I_i = RMS(dY_i/ds) per mm (from Y smoothed over a diameter) and the frequency F_i = I_i / (2 sqrt(3) D_i).

The means over the region weight each row by the share of its slice (dz along the axis about the row) that
lies inside the region, so that Ybar and D move smoothly with the region's ends: counted whole or not at all,
a row at an end, where r rises into the fan-out, moved D by 0.006 as the ends crossed it (a tilted pair whose
central cross-section had moved a millimetre off a blank slice, 2026-12-21; tolerance 0.02).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy.signal import savgol_filter

from .._shared.columns import MIGRATION_COLUMNS
from ._inclination import contiguous_runs


def migration_statistics(tr, d, dz, s_range=None) -> pd.DataFrame:
    """Migration statistics of each filament over the rows of ``tr`` in the bundle (``region == "bundle"``;
    none before contact): Ybar, D, I (per mm, from Y smoothed over d) and F. With the region's ends
    ``s_range`` (mm, on ``tr.s_mm``), Ybar, D and R_B weight each row by its slice's share inside it
    (:func:`region_weights`)."""
    cols = MIGRATION_COLUMNS
    inb = tr[tr.region == "bundle"]
    if not len(inb):
        return pd.DataFrame(columns=cols)
    positions, R_B = mean_positions(tr, dz, s_range)
    rows = []
    in_bundle = {fid: g for fid, g in inb.groupby("filament")}
    for fid, ybar, D in positions.itertuples():
        b = in_bundle.get(fid, inb.iloc[0:0]).sort_values("s_mm")
        intensity = _intensity((b.r_mm.to_numpy() / R_B) ** 2, b.s_mm.to_numpy(), b.z.to_numpy(), d, dz)
        freq = intensity / (2 * math.sqrt(3) * D) if D > 0 else np.nan
        rows.append({"filament": int(fid), "mean_position": ybar, "rms_deviation": D,
                     "intensity_per_mm": intensity, "frequency_per_mm": freq})
    return pd.DataFrame(rows, columns=cols)


def mean_positions(tr, dz, s_range=None) -> tuple[pd.DataFrame, float]:
    """Each filament's Ybar and D over the bundle (``tr.region == "bundle"``, or with ``s_range`` each row
    weighted by its slice's share of it): a table indexed by filament (``mean_position, rms_deviation``) and
    R_B. The bundle must hold rows."""
    if s_range is None:
        part = tr[tr.region == "bundle"].assign(weight=1.0)
    else:
        weight = region_weights(tr.s_mm.to_numpy(), *s_range, dz)
        part = tr.assign(weight=weight)[weight > 0]
    per = part.groupby("z").agg(rmax=("r_mm", "max"), weight=("weight", "mean"))
    R_B = float(np.average(per.rmax, weights=per.weight))
    Y, w = (part.r_mm.to_numpy() / R_B) ** 2, part.weight.to_numpy()
    fid = part.filament.to_numpy()
    frame = pd.DataFrame({"filament": fid, "wY": w * Y, "w": w})
    sums = frame.groupby("filament").sum()
    ybar = sums.wY / sums.w
    frame["wdd"] = w * (Y - ybar.reindex(fid).to_numpy()) ** 2
    D = np.sqrt(frame.groupby("filament").wdd.sum() / sums.w)
    return pd.DataFrame({"mean_position": ybar.astype(float), "rms_deviation": D.astype(float)}), R_B


def region_weights(s_mm, s_start_mm: float, s_end_mm: float, dz: float) -> np.ndarray:
    """Each row's share of the region: the overlap of [s - dz/2, s + dz/2] (its slice along the axis) with
    [s_start, s_end], over dz; 1 inside, 0 beyond half a slice outside.

    >>> region_weights([0.0, 9.9, 10.0, 10.05, 10.2], 0.0, 10.0, 0.2)
    array([0.5 , 1.  , 0.5 , 0.25, 0.  ])
    """
    s = np.asarray(s_mm, float)
    h = dz / 2
    return np.clip((np.minimum(s + h, s_end_mm) - np.maximum(s - h, s_start_mm)) / dz, 0.0, 1.0)


def _intensity(Y, s, z, d, dz) -> float:
    """RMS(dY/ds) per mm of one filament's rows (sorted by s), from Y smoothed over d by a Savitzky-Golay
    derivative within each run of consecutive slices (none across slices left out: nothing measured there);
    NaN without a run of 5 rows."""
    order = np.argsort(z, kind="stable")
    squares = []
    for run in contiguous_runs(z[order]):
        rows = order[run]
        if len(rows) < 5:
            continue
        win = min(intensity_window(d, dz), len(rows) if len(rows) % 2 else len(rows) - 1)
        ds = np.gradient(s[rows])
        ds[ds == 0] = np.nan
        dY = savgol_filter(Y[rows], win, 2, deriv=1) / np.nanmedian(ds)
        squares.append(dY[np.isfinite(dY)] ** 2)
    squares = np.concatenate(squares) if squares else np.zeros(0)
    return float(np.sqrt(np.mean(squares))) if len(squares) else np.nan


def intensity_window(d, dz) -> int:
    """The Savitzky-Golay window of I's smoothed derivative (slices, odd): a diameter, at least 5."""
    return max(5, int(round(d / dz)) | 1)
