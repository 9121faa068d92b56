"""Say when unsure: gap closing, each track's ends and coverage, the slices the model does not explain (stage 8).

:func:`close_gaps` makes one row per filament and slice, interpolating where a filament was
missed; :func:`track_ends` says why each track ends (``volume``, ``clamp``,
``left_field_of_view``, ``lost``) and counts its detections where it must exist; :func:`poor_fit_runs`
marks the runs of slices whose tracked sections leave the data unexplained (flag ``model_residual``).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from .._shared.columns import QUALITY_COLUMNS, TRACK_SECTION_COLUMNS

# slices whose tracked sections leave more than this many noise deviations (RMS) unexplained, in runs of
# POOR_FIT_RUN or more, are flagged ``model_residual`` (see poor_fit_runs)
RESIDUAL_LEVEL = 5.0
POOR_FIT_RUN = 3


def poor_fit_runs(slices: pd.DataFrame) -> np.ndarray:
    """Slices in runs of at least ``POOR_FIT_RUN`` where the tracked sections leave three quarters of
    a section of filament uncovered (a lost filament leaves a whole one), or put a section off the
    filaments, or leave an RMS residual above ``RESIDUAL_LEVEL`` noise deviations. Single slices
    are spared: where a fan-out meets the bundle the tracker's section model is poorest for a few
    slices (residual 3-5 on phantoms tracked without error). A blank slice inside the tracks (``blank``:
    nothing measured where filaments are) is always unexplained, alone or not."""
    z = slices.z.to_numpy()
    bad = ((slices.unexplained >= 0.75) | (slices.unsupported >= 1) | (slices.residual > RESIDUAL_LEVEL)).to_numpy()
    blank = slices.blank.to_numpy(bool) if "blank" in slices else np.zeros(len(z), bool)
    keep = blank.copy()
    start = 0
    for i in range(1, len(z) + 1):  # runs of consecutive bad slices
        if i == len(z) or not bad[i] or not bad[i - 1] or z[i] != z[i - 1] + 1:
            if bad[start] and i - start >= POOR_FIT_RUN:
                keep[start:i] = True
            start = i
    return keep


def slice_runs(zs) -> tuple[tuple[int, int], ...]:
    """Slice numbers as runs (first, last), inclusive."""
    zs = np.unique(np.asarray(zs, int))
    if not len(zs):
        return ()
    breaks = np.flatnonzero(np.diff(zs) > 1)
    return tuple((int(a), int(b)) for a, b in zip(np.r_[zs[0], zs[breaks + 1]], np.r_[zs[breaks], zs[-1]]))


def slice_ranges(zs) -> str:
    """Slice numbers as runs: ``3-7, 12, 20-21``."""
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in slice_runs(zs))


def track_ends(quality: pd.DataFrame, tracks: pd.DataFrame, tracked, excluded, shape_yx, d_px,
                blank=()) -> pd.DataFrame:
    """Why each track ends at each end, and its detections over every slice where it must exist.

    An end is ``"clamp"`` within half a diameter of slices left out for a clamp (a tilted clamp
    merges with the sections next to it), ``"volume"`` as near the first or last slice that is
    tracked, ``"left_field_of_view"`` where the centre is within a diameter of the image's
    edge (the filament leaves the image), and ``"lost"`` anywhere else: a filament seen in one
    slice exists in the next unless it left the image or met a clamp. ``n_expected`` counts the
    slices from the track's ends that are not "lost" out to the tracked range, so a track that
    ends early cannot read as complete: ``coverage = n_detected / n_expected``. The ``blank`` slices
    (nothing measured there) are not expected.
    """
    lo, hi = tracked
    ny, nx = shape_yx
    near = max(1, int(math.ceil(d_px / 2)))  # a tilted clamp hides a section for a few slices before it
    clamp_edges = np.array([z0 - 1 for z0, _ in excluded] + [z1 + 1 for _, z1 in excluded], float)
    first = tracks.groupby("filament").first()
    last = tracks.groupby("filament").last()

    def reason(z, y, x, bound):
        if len(clamp_edges) and np.min(np.abs(clamp_edges - z)) <= near:
            return "clamp"
        if abs(z - bound) <= near:
            return "volume"
        if min(y, x, ny - 1 - y, nx - 1 - x) < d_px:
            return "left_field_of_view"
        return "lost"

    q = quality.copy()
    q["end_low"] = [reason(int(first.z[f]), first.y[f], first.x[f], lo) for f in q.filament]
    q["end_high"] = [reason(int(last.z[f]), last.y[f], last.x[f], hi) for f in q.filament]
    start = np.where(q.end_low == "lost", lo, q.z_first)
    stop = np.where(q.end_high == "lost", hi, q.z_last)
    blank = np.asarray(sorted(blank), int)
    passed = np.searchsorted(blank, stop, side="right") - np.searchsorted(blank, start, side="left")
    q["n_expected"] = (stop - start + 1 - passed).astype(int)
    q["coverage"] = q.n_detected / q.n_expected.clip(lower=1)
    return q[[c for c in QUALITY_COLUMNS if c in q]]


def close_gaps(cross: pd.DataFrame, blank=()) -> tuple[pd.DataFrame, pd.DataFrame]:
    """One row per filament and slice between its first and last detection; gaps interpolated, but no row in
    the ``blank`` slices (nothing was measured there: a position would be invented)."""
    tracks, quality = [], []
    blank = np.asarray(sorted(blank), int)
    for fid, rows in cross.groupby("filament", sort=True):
        rows = rows.drop_duplicates("z").sort_values("z")
        z_all = np.arange(int(rows.z.iloc[0]), int(rows.z.iloc[-1]) + 1)
        z_all = z_all[~np.isin(z_all, blank)]
        detected = np.isin(z_all, rows.z.to_numpy())
        y = np.interp(z_all, rows.z, rows.y)
        x = np.interp(z_all, rows.z, rows.x)
        t = pd.DataFrame({"filament": int(fid), "z": z_all, "y": y, "x": x, "interpolated": ~detected})
        t = t.merge(rows[["z", "area", "major", "minor", "tilt_deg"]], on="z", how="left")
        tracks.append(t)
        gaps = np.diff(np.flatnonzero(detected)) - 1
        steps = np.hypot(np.diff(y), np.diff(x))[np.diff(z_all) == 1]  # neighbouring slices, not across a blank
        quality.append({"filament": int(fid), "z_first": int(z_all[0]), "z_last": int(z_all[-1]),
                        "n_slices": len(z_all), "n_detected": int(detected.sum()),
                        "fraction_detected": float(detected.mean()),
                        "longest_gap": int(gaps.max()) if len(gaps) else 0,
                        "largest_jump_px": float(steps.max()) if len(steps) else 0.0})
    tracks = pd.concat(tracks, ignore_index=True) if tracks else pd.DataFrame(columns=TRACK_SECTION_COLUMNS)
    quality = pd.DataFrame(quality, columns=QUALITY_COLUMNS[:8])  # the ends and the residual come later
    return tracks, quality
