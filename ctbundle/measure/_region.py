"""The bundle region: where the filaments are wrapped together, its ends and its length L_B.

First where the largest filament radius R_max(s) stays within d/4 of its median over the central
third of the tracked slices (d the filament diameter); then each end from the fan-outs
(:func:`exits`): a fan-out is a straight line that leaves the helix where it meets the cylinder of
its filament's radius in the bundle; the outer filaments leave first and together, inner ones
later, so each end is the mean of the earliest quarter of the exits. There is no bundle (the
hyperboloid regime, before contact) when no two filaments touch in the central third. L_B is the
length between the two ends along the axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd


@dataclass(frozen=True)
class BundleRegion:
    """Where the filaments are wrapped together.

    z_start, z_end : its first and last slice (voxels).
    length_mm : L_B, between its ends along the twist axis.
    s_start_mm, s_end_mm : its ends along the axis (mm; from the central cross-section once measured).
    cut_by_field_of_view : the region reaches the end of the tracked slices, so L_B is a lower bound.
    s_start_se_mm, s_end_se_mm : the standard error of each end from the scatter of the exits it is the mean of
        (NaN where an end has fewer than two exits, or none: the region's own end, cut by the field of view).
    """

    z_start: int
    z_end: int
    length_mm: float
    s_start_mm: float
    s_end_mm: float
    cut_by_field_of_view: bool = False
    s_start_se_mm: float = math.nan
    s_end_se_mm: float = math.nan

    @property
    def length_se_mm(self) -> float:
        """L_B's standard error from its ends' (an end without one counts as 0; NaN where neither has one)."""
        ends = [v for v in (self.s_start_se_mm, self.s_end_se_mm) if np.isfinite(v)]
        return float(math.sqrt(sum(v * v for v in ends))) if ends else math.nan

    def summary(self) -> dict:
        """The ``"bundle"`` entry of ``summary.json`` (the cut is reported as the flag
        ``bundle_cut_by_field_of_view``, and ``length_is_lower_bound`` says it beside the number)."""
        return {"z_start": int(self.z_start), "z_end": int(self.z_end), "length_mm": float(self.length_mm),
                "length_is_lower_bound": bool(self.cut_by_field_of_view),
                "s_start_mm": float(self.s_start_mm), "s_end_mm": float(self.s_end_mm)}


def region_labels(tr: pd.DataFrame, region: BundleRegion | None) -> np.ndarray:
    """Each row's part of the structure: ``bundle``, ``fanout_low``, ``fanout_high`` or, without a
    bundle, ``hyperboloid`` (from ``tr.s_mm``)."""
    labels = np.full(len(tr), "hyperboloid" if region is None else "bundle", dtype=object)
    if region is not None:
        labels[tr.s_mm.to_numpy() < region.s_start_mm] = "fanout_low"
        labels[tr.s_mm.to_numpy() > region.s_end_mm] = "fanout_high"
    return labels


def bundle_region(tr, perp, d, per_slice_contacts) -> tuple[BundleRegion | None, np.ndarray | None]:
    """The :class:`BundleRegion` from R_max(s), or None before contact; and the slices to refit the axis on.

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
    s_start, s_end, cut, (se_start, se_end) = exits(tr, perp, s[lo], s[hi], d)
    cut = cut or lo == 0 or hi == len(zs) - 1
    if s_end - s_start < 2 * d:
        return None, zs[middle]
    keep = zs[lo:hi + 1]
    # the region's slices, trimmed by a diameter at each end where exits are staggered
    trim = keep[(s[lo:hi + 1] >= s_start + d) & (s[lo:hi + 1] <= s_end - d)]
    region = BundleRegion(z_start=int(zs[lo]), z_end=int(zs[hi]), length_mm=float(s_end - s_start),
                          s_start_mm=float(s_start), s_end_mm=float(s_end), cut_by_field_of_view=bool(cut),
                          s_start_se_mm=se_start, s_end_se_mm=se_end)
    return region, (trim if len(trim) >= 3 else keep)


def exits(tr, perp, s_lo, s_hi, d) -> tuple[float, float, bool, tuple[float, float]]:
    """Bundle ends: at each end, the earliest exit of a filament from the helix.

    A filament's exit is where the straight line fitted to its fan-out (least squares in 3D through
    its centres at least a diameter beyond the region ``s_lo .. s_hi`` where R_max stays at the
    bundle radius; ``perp`` holds each row's offset from the axis) meets the cylinder of the
    filament's radius in the bundle, on the clamp side: the fan-out starts on the helix. That
    radius is first the filament's median over the region's central half, then (as migration
    changes it along the bundle) its mean between one and two diameters inside the exit found
    (beyond the bend of the junction), twice more. Where a line never comes that close (a tangent
    fan-out, with noise), its closest approach. Without fan-outs at an end, the region's own end
    there (and ``cut``). The last item: each end's standard error, the scatter of the exits it averages
    (the earliest quarter, at least two for the scatter) over the square root of their number.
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
        k = max(1, len(values) // 4)
        se = float(values[:max(2, k)].std(ddof=1) / math.sqrt(k)) if len(values) >= 2 else math.nan
        return float(sign * values[:k].mean()), se

    s_start, se_start = earliest(found["low"], -1.0) if found["low"] else (s_lo, math.nan)
    s_end, se_end = earliest(found["high"], 1.0) if found["high"] else (s_hi, math.nan)
    return float(s_start), float(s_end), not (found["low"] and found["high"]), (se_start, se_end)


