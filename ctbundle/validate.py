"""Validation harness: track phantoms whose truth is known and score the result.

:func:`score_tracks` compares a tracks table with a phantom's true centres;
:func:`run_validation` does it over a grid of phantoms (number of filaments,
twist, contrast-to-noise ratio, axis tilt, migration, ring artefacts) and
returns one row per case. ``ctbundle validate`` prints and writes that table.

Scores, per case:

True centres in slices that show a clamp are left out of the scores, as the
tracker leaves those slices out.

- ``recall``: fraction of true centres with a tracked centre within d/2 in
  the same slice (one-to-one, by minimum total distance); ``recall_detected``
  counts only measured, not interpolated, centres;
- ``rms_px``: RMS in-plane distance of the matched measured centres (voxels);
- ``purity``: fraction of matched centres whose track follows the true
  filament it follows most often;
- ``switches``: number of times a track's matched true filament changes;
- ``complete``: true filaments followed by one track, without a switch, over
  at least 95% of the slices they appear in.
"""

from __future__ import annotations

import itertools
import time
import warnings
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

__all__ = ["score_tracks", "run_validation", "validation_grid", "ValidationCase", "TARGETS"]

# the targets with d about 12 voxels
TARGETS = {8.0: dict(recall=0.995, rms_px=0.3, switches=0, complete=True),
           4.0: dict(recall=0.98, rms_px=0.6, switches=0, complete=False)}


def score_tracks(tracks: pd.DataFrame, truth_centres: pd.DataFrame, diameter_px: float) -> dict:
    """Score tracks against true centres (both with ``filament, z, y, x`` in voxels)."""
    radius = diameter_px / 2.0
    n_true = len(truth_centres)
    matched_rows = []
    by_z = {z: g for z, g in tracks.groupby("z")}
    for z, true in truth_centres.groupby("z"):
        found = by_z.get(z)
        if found is None or not len(found):
            continue
        dist = np.hypot(true.y.to_numpy()[:, None] - found.y.to_numpy()[None, :],
                        true.x.to_numpy()[:, None] - found.x.to_numpy()[None, :])
        rows, cols = linear_sum_assignment(dist)
        ok = dist[rows, cols] <= radius
        interp = found.interpolated.to_numpy()[cols[ok]] if "interpolated" in found else np.zeros(ok.sum(), bool)
        matched_rows.append(pd.DataFrame({
            "z": z, "true": true.filament.to_numpy()[rows[ok]], "track": found.filament.to_numpy()[cols[ok]],
            "dist": dist[rows, cols][ok], "interpolated": interp}))
    if not matched_rows:
        return dict(recall=0.0, recall_detected=0.0, rms_px=np.nan, purity=np.nan, switches=0, complete=0,
                    n_true_filaments=int(truth_centres.filament.nunique()))
    m = pd.concat(matched_rows, ignore_index=True)
    measured = m[~m.interpolated]
    majority = m.groupby("track")["true"].agg(lambda v: v.value_counts().iloc[0])
    switches = 0
    for _, rows in m.sort_values("z").groupby("track"):
        ids = rows.true.to_numpy()
        switches += int(np.count_nonzero(ids[1:] != ids[:-1]))
    per_true = truth_centres.groupby("filament").size()
    complete = 0
    for fid, n_slices in per_true.items():
        rows = m[m.true == fid]
        if not len(rows):
            continue
        best = rows.track.value_counts()
        track = best.index[0]
        ids = m[m.track == track].sort_values("z").true.to_numpy()
        if best.iloc[0] >= 0.95 * n_slices and np.all(ids == fid):
            complete += 1
    return dict(recall=len(m) / n_true, recall_detected=len(measured) / n_true,
                rms_px=float(np.sqrt(np.mean(measured.dist**2))) if len(measured) else np.nan,
                purity=float(majority.sum() / len(m)), switches=switches, complete=complete,
                n_true_filaments=int(len(per_true)))


@dataclass(frozen=True)
class ValidationCase:
    n_filaments: int
    theta_deg: float
    cnr: float
    tilt_deg: float
    migration: bool
    rings: bool

    def params(self, **overrides):
        """Phantom parameters for this case: d = 2.5 mm at 0.21 mm voxels (12 voxels), clamp to clamp."""
        from .phantom import PhantomParams

        base = dict(n_filaments=self.n_filaments, theta_deg=self.theta_deg, cnr=self.cnr, tilt_deg=self.tilt_deg,
                    tilt_azimuth_deg=35.0, migration_amplitude_mm=0.25 if self.migration else 0.0,
                    ring_amplitude=0.1 if self.rings else 0.0, voxel_size_mm=0.21, clamp_thickness_mm=2.0,
                    length_mm=None if self.theta_deg <= 180 else 80.0)
        base.update(overrides)
        return PhantomParams(**base)


def validation_grid(*, quick: bool = False) -> list[ValidationCase]:
    """The issue's grid: n in {2, 4, 8, 16}, theta in {120, 360, 720, 1080}, cnr {8, 4}, tilt {0, 3},
    migration and rings off/on (256 cases); ``quick`` keeps a representative 12."""
    if quick:
        return [ValidationCase(n, th, cnr, tilt, mig, rings) for n, th, cnr, tilt, mig, rings in (
            (2, 720, 8, 0, False, False), (4, 360, 8, 3, False, True), (8, 720, 8, 3, True, False),
            (16, 120, 8, 0, False, False), (16, 720, 8, 3, True, True), (16, 1080, 8, 0, True, False),
            (2, 1080, 4, 3, False, True), (4, 720, 4, 0, False, False), (8, 360, 4, 3, True, True),
            (16, 120, 4, 3, False, True), (16, 720, 4, 0, True, False), (16, 1080, 4, 3, True, True))]
    return [ValidationCase(*c) for c in itertools.product((2, 4, 8, 16), (120, 360, 720, 1080), (8.0, 4.0),
                                                          (0.0, 3.0), (False, True), (False, True))]


def run_validation(cases, *, seed: int = 0, workers: int | None = None, progress: bool = False,
                   indices=None, **phantom_overrides) -> pd.DataFrame:
    """Generate, track and score every case; one row per case with its scores and times.

    Case k is generated with ``rng = seed + k``, or ``seed + indices[k]`` when ``indices`` (the
    cases' positions in a larger grid) are given, so that a case of the whole grid can be rerun
    alone with the same phantom.
    """
    from .phantom import make_phantom
    from .track import track_volume

    rows = []
    iterator = cases
    if progress:
        from tqdm import tqdm

        iterator = tqdm(cases, desc="validating", unit="case")
    for k, case in enumerate(iterator):
        params = case.params(**phantom_overrides)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t0 = time.perf_counter()
            volume, truth = make_phantom(params, rng=seed + (k if indices is None else int(indices[k])))
            t1 = time.perf_counter()
            try:
                result = track_volume(volume, truth.voxel_size_mm, n_filaments=case.n_filaments,
                                      diameter_mm=params.diameter_mm, workers=workers)
            except ValueError as exc:  # a failed case is a result of the validation, not its end
                rows.append({"case": k if indices is None else int(indices[k]), **case.__dict__,
                             "shape": "x".join(map(str, volume.shape)), "recall": 0.0,
                             "flags": f"error: {exc}", "phantom_s": t1 - t0})
                continue
            t2 = time.perf_counter()
        d_px = params.diameter_mm / truth.voxel_size_mm[1]
        score = score_tracks(result.tracks, truth.centres_outside_clamps(), d_px)
        rows.append({"case": k if indices is None else int(indices[k]), **case.__dict__,
                     "shape": "x".join(map(str, volume.shape)), **score,
                     "flags": ",".join(result.flags), "phantom_s": t1 - t0, "track_s": t2 - t1})
    return pd.DataFrame(rows)
