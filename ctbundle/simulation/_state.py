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
* the bundle as :func:`ctbundle.measure_bundle` finds it in a scan, so that L_B has one definition
  throughout ctbundle (:mod:`ctbundle.measure._region`): the centrelines (cubic splines through the
  nodes, as a phantom renders them) sampled every ``SAMPLE_MM`` along z are measured as exact tracks
  (:func:`ctbundle.measure.bundle_axis_and_region`): the twist axis fitted to them, the region where
  the largest r_i stays within d/4 of its median over the central third, its ends where the fan-outs'
  straight lines leave the helix' cylinder (the mean of the earliest quarter of the exits at each end).
  L_B is its length, 0 where no bundle is found (before contact, while the region is shorter than 2 d,
  and where the largest r_i does not settle along z, as just after a radial collapse). ``R_B_mm`` is
  the mean over the bundle of the largest r_i in a cross-section (the bundle's radius as a side view
  shows it, to the outermost filament's centre, about the apparatus' axis).
* ``spline_gap_mm``: how well the elements resolve the contacts: over the pairs whose elements touch,
  the largest median gap, where they touch, between the surfaces about the smooth centrelines (the
  splines a phantom renders). Straight elements cut inside a tight helix, so touching elements leave
  their nodes, and the splines through them, further apart than d: above ``SPLINE_GAP`` d (the
  contact tolerance of :func:`ctbundle.measure_bundle`) a rendering shows touching filaments apart
  and the simulation warns (more elements resolve it).
* ``turns_back``: a filament somewhere runs back along z (an element whose far node lies lower than its
  near one: at large twist an outer filament of a disordered bundle of 16 loops out). A slice then
  crosses it twice: the slice-by-slice truth, tracking and the sampled numbers above (L_B,
  ``spline_gap_mm``) are not defined there.
* ``contact_length_mm``: the contact extent, from the latest first contact of any filament to the
  earliest last one along z (where every filament touches a neighbour), in steps of the elements'
  midpoints.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from .._shared.columns import SIMULATED_NODE_COLUMNS

__all__ = ["state_table", "state_numbers", "smooth_centrelines", "CONTACT_GAP", "SAMPLE_MM", "SPLINE_GAP"]

# two surfaces closer than this fraction of d touch (the penalty overlap is about 1e-3 d)
CONTACT_GAP = 0.02
# the spacing along z at which the centrelines are sampled for the bundle's measurement (mm)
SAMPLE_MM = 0.5
# the smooth centrelines of touching elements may stand this fraction of d apart (measure_bundle's contact
# tolerance): beyond it the elements do not resolve the contact
SPLINE_GAP = 0.05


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
    touching_at = []  # (a, b, z of a's touching elements) of every pair in contact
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
            touching_at.append((a, b, za))
    touching = bool(np.all(np.isfinite(first))) and first.max() < last.min()
    contact_length = float(last.min() - first.max()) if touching else 0.0
    spline_gap, ends = 0.0, None
    if touching_at:  # the smooth centrelines, sampled along z, for the spline gap and the bundle's ends
        z_s, xy_s = _sampled(table)
        spline_gap = max([0.0] + [_spline_gap(z_s, xy_s, a, b, za, d) for a, b, za in touching_at])
        ends = _bundle_ends(z_s, xy_s, d)
    bundled = ends is not None
    z_lo, z_hi = ends if bundled else (math.nan, math.nan)
    R_B = math.nan
    if bundled:
        zq = np.linspace(z_lo, z_hi, 41)
        r_q = np.array([np.hypot(np.interp(zq, p[:, 2], p[:, 0]), np.interp(zq, p[:, 2], p[:, 1])) for p in pts])
        R_B = float(r_q.max(axis=0).mean())
    return {"L_mm": L, "L_B_mm": z_hi - z_lo if bundled else 0.0, "bundle_z_mm": (z_lo, z_hi),
            "contact_length_mm": contact_length, "spline_gap_mm": spline_gap,
            "turns_back": bool(any(np.any(np.diff(p[:, 2]) <= 0) for p in pts)),
            "R_B_mm": R_B, "R_g_mm": float(math.sqrt(np.mean(r_mid**2))), "R_min_mm": float(r_mid.min()),
            "R_max_mm": float(r_mid.max()), "contacts": int(central), "contact_pairs": int(pairs),
            "min_gap_mm": float(min_gap), "diameter_mm": d}


def smooth_centrelines(table: pd.DataFrame, ds: float) -> list[np.ndarray]:
    """Each filament's centreline as a phantom renders it: a cubic spline through its nodes (by arc
    length), sampled every ``ds`` mm of it, as (z, y, x) rows in the apparatus' frame."""
    from scipy.interpolate import CubicSpline

    lines = []
    for _, g in table.groupby("filament"):
        p = g.sort_values("node")[["z_mm", "y_mm", "x_mm"]].to_numpy()
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
        lines.append(CubicSpline(arc, p, axis=0)(np.arange(0.0, arc[-1] + ds / 2, ds)))
    return lines


def _sampled(table: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """The heights ``z`` (every ``SAMPLE_MM``, inside the clamps) and each filament's (x, y) there, (n, len(z),
    2), from :func:`smooth_centrelines` (read at each z: the filaments rise from clamp to clamp but where
    one ``turns_back``)."""
    lines = smooth_centrelines(table, SAMPLE_MM / 4)
    L = float(np.mean([c[-1, 0] for c in lines]))
    z = np.arange(1, int((L - SAMPLE_MM / 2) / SAMPLE_MM) + 1) * SAMPLE_MM
    xy = np.empty((len(lines), len(z), 2))
    for k, c in enumerate(lines):
        order = np.argsort(c[:, 0])
        xy[k, :, 0] = np.interp(z, c[order, 0], c[order, 2])
        xy[k, :, 1] = np.interp(z, c[order, 0], c[order, 1])
    return z, xy


def _bundle_ends(z: np.ndarray, xy: np.ndarray, d: float) -> tuple[float, float] | None:
    """The bundle's ends (z, mm) as :func:`ctbundle.measure_bundle` finds them in a scan of the state (see the
    module docstring; :func:`ctbundle.measure.bundle_axis_and_region`) from :func:`_sampled`'s centrelines;
    None where it finds no bundle."""
    from ..measure import bundle_axis_and_region

    slices = np.rint(z / SAMPLE_MM).astype(int)
    tracks = pd.concat([pd.DataFrame({"filament": k, "z": slices, "y": xy[k, :, 1] / SAMPLE_MM,
                                      "x": xy[k, :, 0] / SAMPLE_MM}) for k in range(len(xy))], ignore_index=True)
    point, direction, region = bundle_axis_and_region(tracks, (SAMPLE_MM,) * 3, d)
    if region is None:
        return None
    return float(point[0] + direction[0] * region.s_start_mm), float(point[0] + direction[0] * region.s_end_mm)


def _spline_gap(z: np.ndarray, xy: np.ndarray, a: int, b: int, z_touch: np.ndarray, d: float) -> float:
    """The median gap between the surfaces of filaments ``a`` and ``b`` about their smooth centrelines (the
    splines of :func:`_sampled`) at the heights ``z_touch`` where their elements touch: the distance from
    a's centre there to b's centres within 2 d along z, less d."""
    w = max(1, int(math.ceil(2 * d / SAMPLE_MM)))
    k = np.clip(np.rint(z_touch / SAMPLE_MM).astype(int) - 1, 0, len(z) - 1)
    window = np.clip(k[:, None] + np.arange(-w, w + 1)[None], 0, len(z) - 1)
    here = np.column_stack([xy[a, k], z[k]])[:, None]
    there = np.concatenate([xy[b, window], z[window][..., None]], axis=2)
    return float(np.median(np.sqrt(((here - there) ** 2).sum(axis=2)).min(axis=1)) - d)
