"""Migration (Hearle, Gupta and Merchant 1965): how far each filament moves in and out along the bundle.

Over the bundle region: Y_i = (r_i / R_B)^2 with R_B the mean over the region of the per-slice
largest radius; the mean position Ybar_i, the RMS deviation D_i = RMS(Y_i - Ybar_i), the intensity
I_i = RMS(dY_i/ds) per mm (from Y smoothed over a diameter) and the frequency F_i = I_i / (2 sqrt(3) D_i).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy.signal import savgol_filter

from ..columns import MIGRATION_COLUMNS
from .inclination import contiguous_runs


def migration_statistics(tr, d, dz) -> pd.DataFrame:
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
        intensity = _intensity(Y, s, g.z.to_numpy(), d, dz)
        freq = intensity / (2 * math.sqrt(3) * D) if D > 0 else np.nan
        rows.append({"filament": int(fid), "mean_position": ybar, "rms_deviation": D,
                     "intensity_per_mm": intensity, "frequency_per_mm": freq})
    return pd.DataFrame(rows, columns=cols)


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
        win = max(5, int(round(d / dz)) | 1)
        win = min(win, len(rows) if len(rows) % 2 else len(rows) - 1)
        ds = np.gradient(s[rows])
        ds[ds == 0] = np.nan
        dY = savgol_filter(Y[rows], win, 2, deriv=1) / np.nanmedian(ds)
        squares.append(dY[np.isfinite(dY)] ** 2)
    squares = np.concatenate(squares) if squares else np.zeros(0)
    return float(np.sqrt(np.mean(squares))) if len(squares) else np.nan
