"""Repair: identities made uncertain where sections slide along each other, and swaps undone (stage 6).

Pairs of long, nearly parallel sections merged side by side for ``_AMBIGUOUS_RUN`` slices or more
(:func:`_ambiguous_runs`) and pairs of tracked centres closer than the fit allows
(:func:`_crowded_runs`) make the identities uncertain; an exchange of two identities inside an
ambiguous run is undone from the straight fan-outs beyond it (:func:`_repair_swaps`).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from ._sections import _MIN_SEPARATION

_PARALLEL_COS = math.cos(math.radians(35.0))  # sections closer than this to parallel slide along each other
_AMBIGUOUS_RUN = 5       # consecutive slices of such a pair that make its identities uncertain
_SWAP_MARGIN = 3         # slices between an ambiguous run and the positions that judge a swap in it
_CROWDED_RUN = 2         # slices in which two detected centres closer than _MIN_SEPARATION make identities uncertain


def _parallel_pairs(z, ids, centres, slopes, d_px: float) -> list[tuple[int, int, int]]:
    """(z, filament, filament) of the pairs of sections in one blob whose positions along their long axes
    the pixels hardly fix.

    Both at least twice as long as wide (tilted 60 degrees or more), within 35 degrees of
    parallel, and side by side (centres closer than the shorter half-length): their union
    changes little when one slides along the other, so the identities there rest on the
    motion's prediction (:func:`_repair_swaps` checks them against the fan-outs beyond). On
    the validation grid: raised in 16 of 256 cases (all n = 16, 720 and 1080 degrees),
    including the one whose pair had exchanged identities (sections 25-32 degrees apart for
    15 slices).
    """
    elong = np.sqrt(1.0 + (slopes**2).sum(axis=1))
    half_length = 0.5 * d_px * elong
    pairs = []
    for j in range(len(ids)):
        for k in range(j + 1, len(ids)):
            if min(elong[j], elong[k]) < 2.0:
                continue
            cos = abs(slopes[j] @ slopes[k]) / (np.linalg.norm(slopes[j]) * np.linalg.norm(slopes[k]))
            if cos >= _PARALLEL_COS and np.hypot(*(centres[j] - centres[k])) < min(half_length[j], half_length[k]):
                pairs.append((int(z), int(ids[j]), int(ids[k])))
    return pairs


def _ambiguous_runs(records) -> list[tuple[int, int, int, int]]:
    """(filament, filament, z_first, z_last) of every run of at least ``_AMBIGUOUS_RUN`` slices (gaps of one
    slice bridged) in which the pair was recorded by :func:`_parallel_pairs`."""
    return _pair_runs(records, _AMBIGUOUS_RUN)


def _pair_runs(records, min_run: int) -> list[tuple[int, int, int, int]]:
    """(filament, filament, z_first, z_last) of every run of at least ``min_run`` slices (gaps of one slice
    bridged) among ``records`` of (z, filament, filament)."""
    by_pair: dict[tuple[int, int], list[int]] = {}
    for z, a, b in records:
        by_pair.setdefault((min(a, b), max(a, b)), []).append(z)
    runs = []
    for (a, b), zs in sorted(by_pair.items()):
        zs = np.unique(zs)
        breaks = np.flatnonzero(np.diff(zs) > 2)
        for first, last in zip(np.r_[0, breaks + 1], np.r_[breaks, len(zs) - 1]):
            if zs[last] - zs[first] + 1 >= min_run:
                runs.append((a, b, int(zs[first]), int(zs[last])))
    return runs


def _crowded_runs(tracks: pd.DataFrame, d_px: float) -> list[tuple[int, int, int, int]]:
    """(filament, filament, z_first, z_last) of every run of at least ``_CROWDED_RUN`` slices (gaps of
    one slice bridged) in which the two filaments' detected centres (``tracks``: ``z, filament, y, x,
    interpolated``) lie closer than ``_MIN_SEPARATION`` diameters.

    Two filaments that do not overlap have centres at least their closest 3D approach apart in any
    slice (about d where they touch), and the fit keeps the centres of one blob 0.7 d apart; tracks
    closer than that come from a prediction or a step that left the fit's guard, as where one track
    takes over a neighbour's section and leaves its own filament uncovered (tube phantoms of 28
    filaments, 2026-12-16: two such exchanges at a volume's end, 3-4 slices within 0.6-0.7 d; true
    centres came no closer than 0.76 d there, with migration).
    """
    detected = tracks[~tracks.interpolated]
    reach = _MIN_SEPARATION * d_px
    # one tree for all slices: z spread out by more than the reach, so only pairs within a slice are found
    pts = np.column_stack([detected.z.to_numpy(float) * (2.0 * reach + 1.0), detected[["y", "x"]].to_numpy(float)])
    pairs = cKDTree(pts).query_pairs(reach, output_type="ndarray")
    z, ids = detected.z.to_numpy(), detected.filament.to_numpy()
    return _pair_runs([(int(z[i]), int(ids[i]), int(ids[j])) for i, j in pairs], _CROWDED_RUN)


def _fanout_line_at(seg: pd.DataFrame, z: float, d_px: float) -> np.ndarray | None:
    """Where the straight line through a track's rows ``seg`` (``z, y, x``) is at slice z, or None.

    None unless the rows (after leaving out those 1.5 pixels off a first line) span at least half a
    diameter of slices and lie on the line to a tenth of a diameter RMS: a straight fan-out.
    """
    t, pts = seg.z.to_numpy(float), seg[["y", "x"]].to_numpy(float)
    if len(t) < 0.5 * d_px:
        return None
    for _ in range(2):
        coef = np.polyfit(t, pts, 1)                                      # (2, 2): slopes, intercepts
        off = np.hypot(*(pts - (np.outer(t, coef[0]) + coef[1])).T)
        t, pts, off = t[off <= 1.5], pts[off <= 1.5], off[off <= 1.5]
        if len(t) < 0.5 * d_px:
            return None
    return coef[0] * z + coef[1] if np.sqrt((off**2).mean()) <= 0.1 * d_px else None


def _repair_swaps(cross: pd.DataFrame, runs, start_z: int, d_px: float) -> list:
    """Undo an exchange of two filaments' identities inside an ambiguous run, in place; the runs repaired.

    The tracker enters each run (:func:`_ambiguous_runs`) from the start slice's side with the
    identities right. Beyond the run, where the sections have separated, each filament goes on as
    a straight fan-out: the line through each of the two tracks there (``_SWAP_MARGIN`` to 3 d
    slices past the run; :func:`_fanout_line_at`) is extended back to ``_SWAP_MARGIN`` slices
    before the run and compared with where the two filaments were there. The pairing with the
    smaller total miss is taken, if its misses average less than the two filaments' distance
    there (else the lines say nothing: near a bend they miss by far more). When the exchanged
    pairing wins, the two filaments' rows beyond the slice of the run where they were closest
    are exchanged back. On the validation grid this repairs the one case that lost identities
    (misses 12 against 24 pixels, 11 pixels apart) and no other: where the extension is
    meaningful the kept pairing misses 3-9 times less, and where it is not (a bend) both miss
    by 70-100 pixels.
    """
    repaired = []
    for a, b, z0, z1 in runs:
        ahead = 1 if z0 > start_z else -1
        entry, exit_ = (z0, z1) if ahead > 0 else (z1, z0)
        entry -= ahead * _SWAP_MARGIN
        rows = cross[cross.filament.isin([a, b])]
        past = ahead * (rows.z - exit_)
        beyond = rows[(past >= _SWAP_MARGIN) & (past <= 3 * d_px)]
        at_entry = rows[rows.z == entry].set_index("filament")
        if not {a, b} <= set(at_entry.index):
            continue
        ends = [_fanout_line_at(beyond[beyond.filament == f], entry, d_px) for f in (a, b)]
        if ends[0] is None or ends[1] is None:
            continue
        pa, pb = (at_entry.loc[f, ["y", "x"]].to_numpy(float) for f in (a, b))
        keep = np.hypot(*(ends[0] - pa)) + np.hypot(*(ends[1] - pb))
        swap = np.hypot(*(ends[0] - pb)) + np.hypot(*(ends[1] - pa))
        if not (swap < keep and 0.5 * swap < np.hypot(*(pa - pb))):
            continue
        # exchange back beyond the slice of the run where the two were closest (where they slid past
        # each other; cutting where the exchanged paths step least instead left the grid's case with
        # four switches)
        inside = rows[(rows.z >= z0) & (rows.z <= z1)]
        diff = (inside[inside.filament == a].set_index("z")[["y", "x"]]
                - inside[inside.filament == b].set_index("z")[["y", "x"]]).dropna()
        cut = int(diff.index[int(np.argmin(np.hypot(diff.y, diff.x)))]) if len(diff) else entry
        tail = cross.filament.isin([a, b]) & (ahead * (cross.z - cut) > 0)
        cross.loc[tail, "filament"] = np.where(cross.filament[tail] == a, b, a)
        repaired.append((a, b, z0, z1))
    return repaired
