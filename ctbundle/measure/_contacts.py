"""Contacts between filaments: which pairs touch in each slice, and how many per cross-section.

A pair touches where their axes come within ``(1 + contact_tolerance) d`` (the distance of one
centre from the other's path in the slices around, so oblique sections are not mistaken for distant
ones). The paper had to assume n_c = 1, 4, 12, 22 for n = 2, 4, 8, 16; ctbundle counts them.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from .._shared.columns import CONTACT_COLUMNS

# a pair touches where its axes come within (1 + CONTACT_TOLERANCE) d (measure_bundle's default)
CONTACT_TOLERANCE = 0.05


def touching_pairs(tr, spacing, d, tolerance, margin_mm: float = 0.0) -> pd.DataFrame:
    """Touching pairs per slice: filaments whose axes come within ``(1 + tolerance) d`` (and ``margin_mm``
    beyond, for the pairs near the limit that :func:`contact_margin` counts).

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
    limit = (1 + tolerance) * d + margin_mm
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


def contacts_per_slice(contacts: pd.DataFrame, slices: np.ndarray) -> pd.Series:
    """The number of touching pairs in each of ``slices`` (0 where none touch)."""
    return contacts.groupby("z").size().reindex(slices, fill_value=0)


def contact_margin(near: pd.DataFrame, slices: np.ndarray, limit_mm: float, band_mm: float) -> float:
    """The pairs per slice (of ``slices``) whose distance lies within ``band_mm`` of the contact limit, on either
    side: those a tracking error of that size turns from touching to apart or back (``near``: every pair within
    ``limit_mm + band_mm``, from :func:`touching_pairs` with its margin). On phantoms (2026-12-21, 27 cases) the
    count within 2 sqrt(2) times the centres' noise correlated 0.66 with the error of the mean number of
    contacts; the number of pairs within the limit, 0.3."""
    if not len(slices):
        return np.nan
    inside = near.z.isin(slices) & ((near.distance_mm - limit_mm).abs() <= band_mm)
    return float(inside.sum()) / len(slices)
