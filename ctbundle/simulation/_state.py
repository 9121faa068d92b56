"""What one simulated state is: the filaments' centrelines and the bundle's numbers read from them.

A state is the rods' nodes in the apparatus' frame (mm): the twist axis is z through (0, 0), the turned
clamp at z = 0 and the sliding one at z = L. Its numbers are read from the centrelines as a phantom's
truth is, with the same words:

* ``R_g_mm, R_min_mm, R_max_mm``: the filaments' distances r_i from the axis where they cross the
  central plane z = L / 2.
* contact: two filaments touch where their surfaces come within ``CONTACT_GAP`` d of each other (the
  penalty contact presses touching pairs a few micrometres into each other); ``contacts`` counts the
  pairs touching across the central plane (within half an element of it), ``contact_pairs`` the pairs
  touching anywhere, ``min_gap_mm`` the closest approach of two surfaces (negative: overlap).
* the bundle: each filament's first and last point of contact along z; the bundle reaches from the
  latest first contact to the earliest last one (every filament touches a neighbour at both ends of
  it: the length over which every filament is in the bundle, as the phantoms' truth has it); L_B is
  its length, 0 before contact. ``R_B_mm`` is the mean over the bundle of the largest r_i in a
  cross-section (the bundle's radius as a side view shows it, to the outermost filament's centre).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from .._shared.columns import SIMULATED_NODE_COLUMNS

__all__ = ["state_table", "state_numbers", "CONTACT_GAP"]

# two surfaces closer than this fraction of d touch (the penalty overlap is about 1e-3 d)
CONTACT_GAP = 0.02


def state_table(nodes_mm: np.ndarray, diameters_mm: np.ndarray) -> pd.DataFrame:
    """The centrelines as a table: one row per filament and node, ``filament, node, z_mm, y_mm, x_mm``,
    ``diameter_mm`` (the node's mean of its elements'), ``r_mm`` (distance from the axis) and ``s_mm``
    (z from the central plane).

    ``nodes_mm`` is (n, K + 1, 3) as (x, y, z) from the rods; ``diameters_mm`` (n, K) per element.
    """
    n, m, _ = nodes_mm.shape
    d_node = np.empty((n, m))
    d_node[:, 1:-1] = 0.5 * (diameters_mm[:, 1:] + diameters_mm[:, :-1])
    d_node[:, 0], d_node[:, -1] = diameters_mm[:, 0], diameters_mm[:, -1]
    L = float(nodes_mm[:, -1, 2].mean())
    x, y, z = nodes_mm[..., 0], nodes_mm[..., 1], nodes_mm[..., 2]
    table = pd.DataFrame({"filament": np.repeat(np.arange(n), m), "node": np.tile(np.arange(m), n),
                          "z_mm": z.ravel(), "y_mm": y.ravel(), "x_mm": x.ravel(), "diameter_mm": d_node.ravel(),
                          "r_mm": np.hypot(x, y).ravel(), "s_mm": (z - L / 2).ravel()})
    return table[SIMULATED_NODE_COLUMNS]


def _segment_gaps(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Shortest distances between every segment of polyline p (m + 1, 3) and every one of q: (m, m')."""
    p0, u = p[:-1, None], np.diff(p, axis=0)[:, None]
    q0, v = q[None, :-1], np.diff(q, axis=0)[None]
    w = p0 - q0
    uu, uv, vv = (u * u).sum(-1), (u * v).sum(-1), (v * v).sum(-1)
    uw, vw = (u * w).sum(-1), (v * w).sum(-1)
    den = uu * vv - uv * uv
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(den > 1e-12 * uu * vv, (uv * vw - vv * uw) / den, 0.0)
    s = np.clip(s, 0, 1)
    t = (vw + s * uv) / vv
    t_c = np.clip(t, 0, 1)
    s = np.where(t == t_c, s, np.clip((t_c * uv - uw) / uu, 0, 1))
    diff = w + s[..., None] * u - t_c[..., None] * v
    return np.sqrt((diff * diff).sum(-1))


def state_numbers(table: pd.DataFrame) -> dict:
    """The bundle's numbers of one state (see the module docstring) from :func:`state_table`'s table."""
    fils = [g for _, g in table.groupby("filament")]
    n = len(fils)
    L = float(np.mean([g.z_mm.iloc[-1] for g in fils]))
    pts = [g[["x_mm", "y_mm", "z_mm"]].to_numpy() for g in fils]
    diam = [0.5 * (g.diameter_mm.to_numpy()[1:] + g.diameter_mm.to_numpy()[:-1]) for g in fils]
    d = float(np.mean(np.concatenate(diam)))
    # radii in the central plane
    r_mid = np.array([math.hypot(np.interp(L / 2, p[:, 2], p[:, 0]), np.interp(L / 2, p[:, 2], p[:, 1])) for p in pts])
    element = L / (len(pts[0]) - 1)
    first = np.full(n, np.inf)
    last = np.full(n, -np.inf)
    min_gap, pairs, central = np.inf, 0, 0
    for a in range(n):
        for b in range(a + 1, n):
            dist = _segment_gaps(pts[a], pts[b])
            gap = dist - 0.5 * (diam[a][:, None] + diam[b][None])
            min_gap = min(min_gap, float(gap.min()))
            touch = gap < CONTACT_GAP * d
            if not touch.any():
                continue
            pairs += 1
            ia, jb = np.nonzero(touch)
            za = 0.5 * (pts[a][ia, 2] + pts[a][ia + 1, 2])
            zb = 0.5 * (pts[b][jb, 2] + pts[b][jb + 1, 2])
            for k, zz in ((a, za), (b, zb)):
                first[k], last[k] = min(first[k], zz.min()), max(last[k], zz.max())
            central += bool(np.any(np.abs(0.5 * (za + zb) - L / 2) <= element / 2))
    bundled = bool(np.all(np.isfinite(first))) and first.max() < last.min()
    z_lo, z_hi = (float(first.max()), float(last.min())) if bundled else (math.nan, math.nan)
    R_B = math.nan
    if bundled:
        zq = np.linspace(z_lo, z_hi, 41)
        r_q = np.array([np.hypot(np.interp(zq, p[:, 2], p[:, 0]), np.interp(zq, p[:, 2], p[:, 1])) for p in pts])
        R_B = float(r_q.max(axis=0).mean())
    return {"L_mm": L, "L_B_mm": z_hi - z_lo if bundled else 0.0, "bundle_z_mm": (z_lo, z_hi),
            "R_B_mm": R_B, "R_g_mm": float(math.sqrt(np.mean(r_mid**2))), "R_min_mm": float(r_mid.min()),
            "R_max_mm": float(r_mid.max()), "contacts": int(central), "contact_pairs": int(pairs),
            "min_gap_mm": float(min_gap), "diameter_mm": d}
