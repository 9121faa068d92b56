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
import math
import time
import warnings
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment


__all__ = ["score_tracks", "run_validation", "grid_verdicts", "score_labels", "truth_sections", "truth_section_labels",
           "validation_grid", "ValidationCase", "TARGETS", "BAND_TARGETS", "PhantomCase", "draw_case", "random_cases",
           "tight_cases", "roi_cases", "run_phantom_cases", "RANDOM_RANGES", "PACKING_TARGETS", "PACKING_RANGES",
           "draw_packing_case", "score_packing", "run_packing_cases", "fibres_staying_inside", "truth_migration",
           "score_bundle", "truth_fanout_alphas", "bundle_cases", "truth_torque_Nmm", "score_model_comparison",
           "run_bundle_validation", "central_slice_errors", "radius_errors"]

# ctbundle's tracking targets on the grid, with d about 12 voxels
TARGETS = {8.0: dict(recall=0.995, rms_px=0.3, switches=0, complete=True),
           4.0: dict(recall=0.98, rms_px=0.6, switches=0, complete=False)}


def score_tracks(tracks: pd.DataFrame, truth_centres: pd.DataFrame, diameter_px: float) -> dict:
    """Score tracks against true centres (both with ``filament, z, y, x`` in voxels).

    In each slice the tracked centres are matched to the true ones (one global assignment, within
    half a diameter); a track's identity is the true filament it follows most.

    Parameters
    ----------
    tracks : DataFrame
        ``filament, z, y, x`` and optionally ``interpolated``.
    truth_centres : DataFrame
        ``filament, z, y, x``.
    diameter_px : float

    Returns
    -------
    dict
        One row of a validation table: ``recall`` (true centres matched), ``recall_detected`` (by
        measured, not interpolated, rows), ``rms_px`` (of the measured rows' distances), ``purity``,
        ``switches`` (identity changes along the tracks), ``complete`` (true filaments followed by
        one track over 95% of their slices without a switch), ``n_true_filaments``.

    Examples
    --------
    >>> import pandas as pd, ctbundle as cb
    >>> truth = pd.DataFrame({"filament": [0, 0, 1, 1], "z": [0, 1, 0, 1],
    ...                       "y": [5.0, 5, 20, 20], "x": [5.0, 6, 20, 21]})
    >>> swapped = truth.assign(filament=[0, 1, 1, 0])
    >>> score = cb.score_tracks(swapped, truth, diameter_px=10.0)
    >>> score["recall"], score["switches"], score["complete"]
    (1.0, 2, 0)
    """
    from .._shared.checks import check_number, check_table

    check_table("tracks", tracks, ("filament", "z", "y", "x"), "tracks with filament, z, y, x in voxels")
    check_table("truth_centres", truth_centres, ("filament", "z", "y", "x"), "the phantom truth's centres")
    radius = check_number("diameter_px", diameter_px, low=0, open_low=True, what="a diameter in pixels > 0") / 2.0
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
        from ..phantoms import PhantomParams

        base = dict(n_filaments=self.n_filaments, theta_deg=self.theta_deg, cnr=self.cnr, tilt_deg=self.tilt_deg,
                    tilt_azimuth_deg=35.0, migration_amplitude_mm=0.25 if self.migration else 0.0,
                    ring_amplitude=0.1 if self.rings else 0.0, voxel_size_mm=0.21, clamp_thickness_mm=2.0,
                    length_mm=None if self.theta_deg <= 180 else 80.0)
        base.update(overrides)
        return PhantomParams(**base)


def validation_grid(*, quick: bool = False) -> list[ValidationCase]:
    """The validation grid: n in {2, 4, 8, 16}, theta in {120, 360, 720, 1080}, cnr {8, 4}, tilt {0, 3},
    migration and rings off/on (256 cases); ``quick`` keeps a representative 12."""
    if quick:
        return [ValidationCase(n, th, cnr, tilt, mig, rings) for n, th, cnr, tilt, mig, rings in (
            (2, 720, 8, 0, False, False), (4, 360, 8, 3, False, True), (8, 720, 8, 3, True, False),
            (16, 120, 8, 0, False, False), (16, 720, 8, 3, True, True), (16, 1080, 8, 0, True, False),
            (2, 1080, 4, 3, False, True), (4, 720, 4, 0, False, False), (8, 360, 4, 3, True, True),
            (16, 120, 4, 3, False, True), (16, 720, 4, 0, True, False), (16, 1080, 4, 3, True, True))]
    return [ValidationCase(*c) for c in itertools.product((2, 4, 8, 16), (120, 360, 720, 1080), (8.0, 4.0),
                                                          (0.0, 3.0), (False, True), (False, True))]


# targets by contrast-to-noise band for tight bundles and random draws (d about 12 voxels)
BAND_TARGETS = {"high": dict(recall=0.995, rms_px=0.4, switches=0, complete=True),   # cnr >= 6
                "low": dict(recall=0.98, rms_px=0.6, switches=0, complete=True)}     # 3 <= cnr < 6
# flags that say tracking itself may have failed (the others describe the volume or the start)
FAILURE_FLAGS = ("tracks_incomplete", "filaments_lost", "filaments_missing", "model_residual", "identities_uncertain")

# the ranges random cases are drawn from (uniform unless said): see draw_case
RANDOM_RANGES = dict(generator=("paper", "tube"), n_filaments=(2, 32), theta_deg=(90.0, 1800.0), cnr=(3.0, 12.0),
                     tilt_deg=(0.0, 5.0), migration_mm=(0.0, 0.3), crop=(0.6, 1.0), cupping=(0.0, 0.2),
                     drift=(0.0, 0.3), rings=(0.0, 0.1), max_inclination_deg=(35.0, 60.0),
                     compression=(0.0, 0.08), roi_margin_mm=(0.6, 2.5))


@dataclass(frozen=True)
class PhantomCase:
    """One validation phantom from either generator: ``generator`` ("paper": :func:`ctbundle.phantoms.make_phantom`,
    "tube": :func:`ctbundle.phantoms.make_tube_phantom`) and its keyword arguments."""

    generator: str
    kwargs: tuple

    @property
    def n_filaments(self) -> int:
        return int(dict(self.kwargs)["n_filaments"])

    @property
    def cnr(self) -> float:
        return float(dict(self.kwargs)["cnr"])

    def make(self, rng):
        if self.generator == "paper":
            from ..phantoms import make_phantom

            return make_phantom(rng=rng, **dict(self.kwargs))
        from ..phantoms import make_tube_phantom

        return make_tube_phantom(rng=rng, **dict(self.kwargs))

    def describe(self) -> dict:
        return {"generator": self.generator, **{k: (list(v) if isinstance(v, tuple) else v) for k, v in self.kwargs}}


def draw_case(rng: np.random.Generator, *, soft_contacts: bool = True) -> PhantomCase:
    """A case drawn from :data:`RANDOM_RANGES`: either generator; n, theta, contrast-to-noise, tilt,
    migration uniform; in-plane crop (a field of view of 0.6-1.0 of what holds every filament) in
    3 of 10 draws, or a scan of the bundle's middle (a region of interest: the image the bundle's outer
    radius plus half a diameter plus 0.6-2.5 mm, the middle 80% of L_B) in 2 of 10 draws past 360 deg;
    soft contacts pressed by 0-8% of d; cupping and drift (tube generator) and rings (paper generator)
    uniform.
    d = 2.5 mm at 0.21 mm voxels (12 voxels). In both generators the outermost filament's inclination
    in the bundle is drawn from 35-60 deg and sets the bundle's length (the paper's bundles grow with
    the twist; a fixed length would make them steeper than any measured); the paper generator twists
    by theta (theta_c follows), the tube generator turns each filament by theta - 140 deg inside the
    bundle (at least 90); both show at most 120 mm along the axis. Filtered back-projection is left out
    (minutes per case). ``soft_contacts=False`` draws neither contacts nor regions of interest: the draws
    of ctbundle's random set until 2026-12-21, the same cases for the same seed."""
    R = RANDOM_RANGES

    def u(key):
        lo, hi = R[key]
        return float(rng.uniform(lo, hi))

    generator = str(rng.choice(R["generator"]))
    n = int(rng.integers(R["n_filaments"][0], R["n_filaments"][1] + 1))
    theta, cnr, tilt, migration = u("theta_deg"), u("cnr"), u("tilt_deg"), u("migration_mm")
    crop = u("crop") if rng.random() < 0.3 else None
    base = dict(n_filaments=n, cnr=round(cnr, 2), tilt_deg=round(tilt, 2), migration_amplitude_mm=round(migration, 3),
                voxel_size_mm=0.21)
    base["tilt_azimuth_deg"] = round(float(rng.uniform(0.0, 360.0)), 1)
    if generator == "paper":
        kw = dict(base, theta_deg=round(theta, 1), ring_amplitude=round(u("rings"), 3), clamp_thickness_mm=2.0,
                  max_inclination_deg=round(u("max_inclination_deg"), 1), max_view_mm=60.0)
    else:
        kw = dict(base, bundle_twist_deg=round(max(90.0, theta - 140.0), 1), cupping=round(u("cupping"), 3),
                  drift=round(u("drift"), 3), diameter_spread=round(float(rng.uniform(0, 0.05)), 3),
                  max_inclination_deg=round(u("max_inclination_deg"), 1))
    if soft_contacts:
        kw["compression"] = round(u("compression"), 3)
    if crop is not None:
        kw["crop_fraction"] = round(crop, 3)
    elif soft_contacts and theta >= 360.0 and rng.random() < 2 / 7:  # 2 of the 7 draws in 10 not cropped
        kw["roi_margin_mm"] = round(u("roi_margin_mm"), 2)
        kw.pop("max_view_mm", None)
    return PhantomCase(generator, tuple(sorted(kw.items())))


def random_cases(k: int, seed: int = 0, *, soft_contacts: bool = True) -> list[PhantomCase]:
    """``k`` cases drawn by :func:`draw_case` from one seeded generator (the same seed gives the same cases)."""
    rng = np.random.default_rng(seed)
    return [draw_case(rng, soft_contacts=soft_contacts) for _ in range(k)]


def tight_cases() -> list[PhantomCase]:
    """Tight bundles: n = 8, 16, 24 at 720, 1080, 1440 and 1800 deg, CNR 8 and 4, from the tube generator
    (every filament touching its neighbours in 3D), tilted 0 or 3 deg, migrating or not, and tightly
    cropped in plane (a field of view of 0.7 of what holds every filament) in one case of four."""
    out = []
    for j, (n, theta, cnr) in enumerate(itertools.product((8, 16, 24), (720, 1080, 1440, 1800), (8.0, 4.0))):
        kw = dict(n_filaments=n, bundle_twist_deg=theta - 140.0, cnr=cnr, tilt_deg=3.0 * (j % 2), tilt_azimuth_deg=35.0,
                  migration_amplitude_mm=0.25 * ((j // 2) % 2), voxel_size_mm=0.21)
        if j % 4 == 3:
            kw["crop_fraction"] = 0.7
        out.append(PhantomCase("tube", tuple(sorted(kw.items()))))
    return out


def roi_cases() -> list[PhantomCase]:
    """Scans of the bundle's middle (regions of interest): n = 4, 8, 16, 24, 32, twisted by two of 720,
    1080, 1440 and 1800 deg each (in turn), CNR 8 and 4, soft contacts pressed by 0 or 5% of d; the image
    the bundle's outer radius plus half a diameter (1.25 mm) wide about the axis and the middle 80% of
    L_B long (the fan-outs leave it within a few slices); tilted 3 deg and migrating 0.25 mm; from both
    generators in turn. d = 2.5 mm at 0.21 mm voxels (12 voxels)."""
    out = []
    thetas = (720.0, 1080.0, 1440.0, 1800.0)
    combos = itertools.product((4, 8, 16, 24, 32), (8.0, 4.0), (0.0, 0.05))
    for j, (n, cnr, compression) in enumerate(combos):
        for k in range(2):
            theta = thetas[(2 * j + k) % len(thetas)]
            generator = ("paper", "tube")[(j + k) % 2]
            kw = dict(n_filaments=n, cnr=cnr, compression=compression, roi_margin_mm=1.25, voxel_size_mm=0.21,
                      tilt_deg=3.0, tilt_azimuth_deg=35.0, migration_amplitude_mm=0.25)
            kw.update(theta_deg=theta, max_inclination_deg=50.0) if generator == "paper" else \
                kw.update(bundle_twist_deg=theta - 140.0)
            out.append(PhantomCase(generator, tuple(sorted(kw.items()))))
    return out


def grid_verdicts(table: pd.DataFrame) -> list[str]:
    """One line per contrast-to-noise level of a :func:`run_validation` table: how many of its cases meet
    :data:`TARGETS` (recall, RMS, no identity switch, all tracks complete at the higher CNR)."""
    lines = []
    for cnr, target in TARGETS.items():
        part = table[table.cnr == cnr]
        if not len(part):
            continue
        ok = (part.recall >= target["recall"]) & (part.rms_px <= target["rms_px"]) & (part.switches == 0)
        if target["complete"]:
            ok &= part.complete == part.n_filaments
        lines.append(f"cnr {cnr:g}: {int(ok.sum())} of {len(part)} cases meet recall >= {target['recall']}, "
                     f"RMS <= {target['rms_px']} px, 0 switches" + (", all tracks complete" if target["complete"]
                                                                      else ""))
    return lines


def _tracks_meet(score: dict, target: dict) -> bool:
    """Recall and RMS within a band's ``target`` and no identity switch."""
    return bool(score["recall"] >= target["recall"] and score["rms_px"] <= target["rms_px"] and score["switches"] == 0)


def _each_case(score_one, items, processes: int, progress: bool, desc: str = "validating") -> pd.DataFrame:
    """``score_one`` (a module-level function, so that it pickles) applied to every item, in this process
    or in ``processes`` processes (each case is independent: the same phantoms and rows either way);
    one row per item, in order."""
    if processes > 1:
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(processes)
        rows = pool.map(score_one, items)
    else:
        pool, rows = None, map(score_one, items)
    if progress:
        from tqdm import tqdm

        rows = tqdm(rows, total=len(items), desc=desc, unit="case")
    try:
        return pd.DataFrame(list(rows))
    finally:
        if pool is not None:
            pool.shutdown()


def _phantom_case_row(item) -> dict:
    """Generate, track and score one :class:`PhantomCase`: ``item`` is (case number, case, rng, workers)."""
    from ..track import track_volume

    k, case, rng, workers, *rest = item
    diameter_mm = rest[0] if rest else 2.5
    row = {"case": k, **case.describe()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        try:
            volume, truth = case.make(rng)
        except ValueError as exc:  # a draw the generator cannot build
            return {**row, "flags": f"phantom refused: {exc}"}
        t1 = time.perf_counter()
        try:
            result = track_volume(volume, truth.voxel_size_mm, n_filaments=case.n_filaments,
                                  diameter_mm=diameter_mm, workers=workers)
            flags = result.flags
        except ValueError as exc:
            result, flags = None, (f"error: {exc}",)
        t2 = time.perf_counter()
    d_px = 2.5 / truth.voxel_size_mm[1]
    score = (score_tracks(result.tracks, truth.centres_outside_clamps(), d_px) if result is not None else
             dict(recall=0.0, rms_px=np.nan, switches=0, complete=0,
                  n_true_filaments=int(truth.centres.filament.nunique())))
    meets = _tracks_meet(score, BAND_TARGETS["high" if case.cnr >= 6 else "low"]) and \
        score["complete"] >= score["n_true_filaments"]
    flagged = result is None or any(f in FAILURE_FLAGS for f in flags)
    learned = result.plan.diameter_px / d_px - 1.0 if result is not None else np.nan
    return {**row, "shape": "x".join(map(str, volume.shape)), **score, "meets": meets, "flagged": flagged,
            "diameter_given": diameter_mm is not None, "diameter_err_rel": learned,
            "flags": ",".join(flags), "phantom_s": t1 - t0, "track_s": t2 - t1,
            "phantom_gap_mm": getattr(truth, "fanout_gap_mm", np.nan)}


def run_phantom_cases(cases, *, seed: int = 0, workers: int | None = None, progress: bool = False,
                      processes: int = 1, diameter_mm: float | None = 2.5) -> pd.DataFrame:
    """Generate (case k with ``rng = seed + k``), track and score :class:`PhantomCase` s; one row per case
    with its parameters, scores, flags, the CNR band's verdict (``meets``) and whether a miss was
    flagged (``flagged``: one of :data:`FAILURE_FLAGS` raised). ``phantom_gap_mm`` (either generator) is
    the truth's closest approach of two filaments' surfaces in the image (negative where they overlap).
    ``processes`` > 1 runs the cases in that many processes (the same table; ``workers`` is per case).
    ``diameter_mm=None`` tracks without the diameter (learned from the volume); ``diameter_err_rel`` is the
    diameter tracking used against the truth's (0 where it was given)."""
    items = [(k, case, seed + k, workers, diameter_mm) for k, case in enumerate(cases)]
    return _each_case(_phantom_case_row, items, processes, progress)


def _grid_case_row(item) -> dict:
    """Generate, track and score one grid :class:`ValidationCase`: ``item`` is (case number, case, rng,
    workers, phantom overrides)."""
    from ..phantoms import make_phantom
    from ..track import track_volume

    k, case, rng, workers, overrides = item
    params = case.params(**overrides)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        volume, truth = make_phantom(params, rng=rng)
        t1 = time.perf_counter()
        try:
            result = track_volume(volume, truth.voxel_size_mm, n_filaments=case.n_filaments,
                                  diameter_mm=params.diameter_mm, workers=workers)
        except ValueError as exc:  # a failed case is a result of the validation, not its end
            return {"case": k, **case.__dict__, "shape": "x".join(map(str, volume.shape)), "recall": 0.0,
                    "flags": f"error: {exc}", "phantom_s": t1 - t0}
        t2 = time.perf_counter()
    d_px = params.diameter_mm / truth.voxel_size_mm[1]
    score = score_tracks(result.tracks, truth.centres_outside_clamps(), d_px)
    return {"case": k, **case.__dict__, "shape": "x".join(map(str, volume.shape)), **score,
            "flags": ",".join(result.flags), "phantom_s": t1 - t0, "track_s": t2 - t1}


def run_validation(cases, *, seed: int = 0, workers: int | None = None, progress: bool = False,
                   indices=None, processes: int = 1, **phantom_overrides) -> pd.DataFrame:
    """Generate, track and score every case; one row per case with its scores and times.

    Parameters
    ----------
    cases : sequence of ValidationCase
        From :func:`validation_grid` (or a part of it).
    seed : int
        Case k is generated with ``rng = seed + k``, or ``seed + indices[k]`` when ``indices`` (the
        cases' positions in a larger grid) are given, so that a case of the whole grid can be rerun
        alone with the same phantom.
    workers : int, optional
        Threads of each tracking.
    progress : bool
    indices : sequence of int, optional
    processes : int
        > 1 runs the cases in that many processes (the same table).
    **phantom_overrides
        Fields of :class:`ctbundle.PhantomParams` set in every case.

    Returns
    -------
    DataFrame
        One row per case: its parameters, :func:`score_tracks`' scores, the flags and the times.

    Examples
    --------
    >>> import ctbundle as cb
    >>> from ctbundle.validation import ValidationCase
    >>> case = ValidationCase(n_filaments=2, theta_deg=720.0, cnr=8.0, tilt_deg=0.0, migration=False, rings=False)
    >>> table = cb.run_validation([case], voxel_size_mm=0.5)
    >>> float(table.recall.iloc[0]) > 0.95, int(table.switches.iloc[0])
    (True, 0)
    """
    numbers = range(len(cases)) if indices is None else [int(i) for i in indices]
    items = [(k, case, seed + k, workers, phantom_overrides) for k, case in zip(numbers, cases)]
    return _each_case(_grid_case_row, items, processes, progress)


# -- dense fibre packings (ctbundle.track) ---------------------------------------------------------------

# targets for packings of fibres a few voxels across, by contrast-to-noise band; scored over the truth more
# than half a diameter inside the image (a section cut by the side has no maximum); ``inside`` is the
# fraction of the fibres that stay a diameter inside the image in every slice followed end to end
PACKING_TARGETS = {"high": dict(recall=0.98, rms_px=0.4, switches=0, inside=0.95),   # cnr >= 3
                   "low": dict(recall=0.95, rms_px=0.6, switches=0, inside=0.90)}    # 2 <= cnr < 3
# the ranges packing cases are drawn from (uniform): see draw_packing_case
PACKING_RANGES = dict(diameter_px=(4.0, 12.0), cnr=(2.0, 6.0), tilt_deg=(0.0, 12.0), tilt_spread_deg=(0.0, 1.5),
                      wave_px=(0.0, 1.5), gap=(0.0, 0.15), fill_attempts=(5, 60), psf_px=(0.5, 1.2),
                      diameter_spread=(0.0, 0.06), depth_d=(10.0, 20.0), side_d=(8.0, 16.0))


def draw_packing_case(rng: np.random.Generator) -> dict:
    """Keyword arguments of :func:`ctbundle.phantoms.make_packing_phantom` drawn from
    :data:`PACKING_RANGES`: diameter, contrast-to-noise, common tilt (any azimuth), each fibre's
    deviation from it, waviness (period 10-30 d), clearance, packing density (placement attempts),
    point-spread function and diameter spread uniform; the volume 10-20 d deep and 8-16 d across."""
    R = PACKING_RANGES

    def u(key):
        lo, hi = R[key]
        return float(rng.uniform(lo, hi))

    d = round(u("diameter_px"), 2)
    shape = (int(u("depth_d") * d), int(u("side_d") * d), int(u("side_d") * d))
    return dict(shape=shape, diameter_px=d, cnr=round(u("cnr"), 2), tilt_deg=round(u("tilt_deg"), 2),
                tilt_azimuth_deg=round(float(rng.uniform(0, 360)), 1), tilt_spread_deg=round(u("tilt_spread_deg"), 2),
                wave_px=round(u("wave_px"), 2), wave_period_px=round(float(rng.uniform(10, 30)) * d, 1),
                gap=round(u("gap"), 3), fill_attempts=int(rng.integers(*R["fill_attempts"])),
                psf_px=round(u("psf_px"), 2), diameter_spread=round(u("diameter_spread"), 3))


def score_packing(tracks: pd.DataFrame, truth: pd.DataFrame, shape, diameter_px: float) -> dict:
    """:func:`score_tracks` over the true centres more than d/2 inside the image, and ``inside``:
    the fraction of the fibres that stay a diameter inside it in every slice that one track follows
    over 95% of them without a switch (``n_inside`` of them)."""
    nz, ny, nx = shape
    d = diameter_px

    def within(t, margin):
        return (t.y >= margin) & (t.y <= ny - 1 - margin) & (t.x >= margin) & (t.x <= nx - 1 - margin)

    score = score_tracks(tracks, truth[within(truth, d / 2)], d)
    per = truth.groupby("filament")
    stay = [f for f, t in per if len(t) == nz and within(t, d).all()]
    inner = score_tracks(tracks, truth[truth.filament.isin(stay)], d) if stay else dict(complete=0, switches=0)
    return {**score, "n_inside": len(stay), "inside": inner["complete"] / len(stay) if stay else np.nan,
            "inside_switches": inner["switches"]}


def fibres_staying_inside(tracks: pd.DataFrame, shape, diameter_px: float) -> list[int]:
    """Tracked fibres whose straight-line fit (over their detected centres) stays a diameter inside the
    image from the first slice to the last: on a measured volume without truth, the fibres that a
    tracker must follow from end to end."""
    nz, ny, nx = shape
    d = diameter_px
    out = []
    for f, t in tracks[~tracks.interpolated.astype(bool)].groupby("filament"):
        if len(t) < 2:
            continue
        a = np.polyfit(t.z.to_numpy(float), t[["y", "x"]].to_numpy(float), 1)
        ends = np.array([a[1], a[1] + a[0] * (nz - 1)])
        if ends[:, 0].min() >= d and ends[:, 0].max() <= ny - 1 - d and ends[:, 1].min() >= d \
                and ends[:, 1].max() <= nx - 1 - d:
            out.append(int(f))
    return out


def run_packing_cases(k: int, *, seed: int = 0, progress: bool = False) -> pd.DataFrame:
    """Draw ``k`` packing phantoms (:func:`draw_packing_case`, case j with ``rng = seed + j``), track
    them as :func:`ctbundle.track.track_packing` does with defaults (diameter learned) and score
    them; one row per case with its parameters, scores, the CNR band's verdict (``meets``) and
    whether a miss was flagged (``flagged``)."""
    rng = np.random.default_rng(seed)
    items = [(j, draw_packing_case(rng), seed + j) for j in range(k)]
    return _each_case(_packing_case_row, items, 1, progress, desc="validating packings")


def _packing_case_row(item) -> dict:
    """Generate, track and score one packing: ``item`` is (case number, phantom keywords, rng)."""
    from ..track import track_packing
    from ..phantoms import make_packing_phantom

    j, kw, rng = item
    row = {"case": j, **{key: ("x".join(map(str, v)) if isinstance(v, tuple) else v) for key, v in kw.items()}}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        volume, truth = make_packing_phantom(rng=rng, **kw)
        t1 = time.perf_counter()
        try:
            result = track_packing(volume, (1.0, 1.0, 1.0))
            flags = result.flags
        except ValueError as exc:
            return {**row, "recall": 0.0, "meets": False, "flagged": True, "flags": f"error: {exc}"}
        t2 = time.perf_counter()
    score = score_packing(result.tracks, truth, volume.shape, kw["diameter_px"])
    target = PACKING_TARGETS["high" if kw["cnr"] >= 3 else "low"]
    meets = _tracks_meet(score, target) and not (score["inside"] < target["inside"])
    return {**row, **score, "diameter_found_px": result.plan.diameter_px, "n_tracks": result.n_filaments,
            "residual": float(result.slices.residual.median()), "meets": meets,
            "flagged": any(f in FAILURE_FLAGS for f in flags), "flags": ",".join(flags),
            "phantom_s": t1 - t0, "track_s": t2 - t1}


# -- measurements of the bundle against phantom truth ----------------------------------------------------

# ctbundle's targets for the bundle measurements (d about 12 voxels, contrast-to-noise 8)
BUNDLE_TARGETS = dict(R_err_rel=0.02, phi_err_deg=1.0, omega_err_rel=0.02, alpha_err_deg=1.0, L_B_err_rel=0.05,
                      tilt_err_deg=0.3, migration_err=0.02)


def truth_migration(truth) -> pd.DataFrame:
    """The migration statistics of the phantom's own centres over its true bundle region."""
    from ..measure import migration_statistics

    c, s_range = truth.centres, None
    if truth.bundled:  # the bundle region as measured: every filament between the two ends, not each own helix
        s_range = truth.filaments.exit_low_mm.max(), truth.filaments.exit_high_mm.min()
        c = c.assign(region=np.where(c.s_mm.between(*s_range), "bundle", "fan"))
    return migration_statistics(c, truth.params.diameter_mm, truth.voxel_size_mm[0], s_range)


def radius_errors(measurement, R_g: float, R_min: float, R_max: float) -> dict:
    """``R_g_err_rel``, ``R_min_err_rel``, ``R_max_err_rel`` of a measured bundle against true radii, and the
    largest of them (``R_err_rel``)."""
    out = {f"{key}_err_rel": abs(getattr(measurement, f"{key}_mm") - value) / value
           for key, value in (("R_g", R_g), ("R_min", R_min), ("R_max", R_max))}
    out["R_err_rel"] = max(out.values())
    return out


def central_slice_errors(measurement, centres: pd.DataFrame) -> tuple[dict, dict]:
    """R_g, R_min, R_max and the largest phi error of a measured bundle against the true ``centres`` (with
    ``r_mm`` and ``inclination_deg``) in its central slice, the filaments matched there by position; and the
    match (measured filament -> true filament)."""
    m = measurement
    tc = centres[centres.z == m.central_z]
    mc = m.tracks[m.tracks.z == m.central_z]
    dist = np.hypot(mc.y.to_numpy()[:, None] - tc.y.to_numpy()[None], mc.x.to_numpy()[:, None] - tc.x.to_numpy()[None])
    rows, cols = linear_sum_assignment(dist)
    to_true = dict(zip(mc.filament.to_numpy()[rows], tc.filament.to_numpy()[cols]))
    r_true = tc.r_mm.to_numpy()
    out = radius_errors(m, math.sqrt(np.mean(r_true**2)), r_true.min(), r_true.max())
    true_phi = tc.set_index("filament").inclination_deg
    fil = m.filaments.set_index("filament")
    out["phi_err_deg"] = float(max(abs(fil.phi_deg[k] - true_phi[v]) for k, v in to_true.items()))
    return out, to_true


def score_bundle(measurement, truth) -> dict:
    """Errors of a :class:`ctbundle.measure.BundleMeasurement` against a phantom's truth.

    Radii and inclinations are compared with the true centres in the measured central slice
    (filaments matched there by position); each fan-out's alpha with the true filament's mean
    inclination over the same slices (:func:`truth_fanout_alphas`; ``alpha_err_deg`` the largest
    error, ``alpha_f_err_deg`` that of the mean over the fan-outs alpha_f averages); Ybar and D with
    the same statistics of the true centres over the true bundle region.
    """
    m, t = measurement, truth
    out, to_true = central_slice_errors(m, t.centres)
    fil = m.filaments.set_index("filament")
    tf = t.filaments.set_index("filament")
    alphas = truth_fanout_alphas(m, t, to_true)
    used = alphas[~alphas.outlier]
    out["alpha_err_deg"] = float((alphas.alpha_deg - alphas.true_deg).abs().max()) if len(alphas) else np.nan
    out["alpha_f_err_deg"] = float(abs(used.alpha_deg.mean() - used.true_deg.mean())) if len(used) else np.nan
    out["tilt_err_deg"] = abs(m.tilt_deg - t.tilt_deg)
    if t.bundled and m.region is not None:
        # the length over which every filament is in the helix: the phantom's L_B, unless even the
        # outermost filaments leave late (a tight pair: the staggered exits keep fan-outs apart)
        true_length = float(tf.exit_high_mm.min() - tf.exit_low_mm.max())
        out["L_B_err_rel"] = abs(m.region.length_mm - true_length) / true_length
        out["omega_err_rel"] = (abs(m.twist_rate_rad_per_mm - t.twist_rate_rad_per_mm) / t.twist_rate_rad_per_mm
                            if m.twist_rate_rad_per_mm is not None else np.nan)
        true_mig = truth_migration(t).set_index("filament")
        mig = fil[["mean_position", "rms_deviation"]]
        out["migration_err"] = float(max(max(abs(mig.mean_position[k] - true_mig.mean_position[v]),
                                         abs(mig.rms_deviation[k] - true_mig.rms_deviation[v]))
                                     for k, v in to_true.items()))
    else:
        out["L_B_err_rel"] = out["omega_err_rel"] = out["migration_err"] = np.nan
    out["bundle_found"] = m.region is not None
    out["bundled"] = bool(t.bundled)
    return out


def truth_fanout_alphas(measurement, truth, to_true: dict) -> pd.DataFrame:
    """Each measured fan-out's alpha beside the true filament's mean inclination over the same slices.

    ``to_true`` maps measured filament ids to true ones. One row per fan-out with an alpha:
    ``filament, end, alpha_deg, true_deg, outlier, rows, length_mm`` (the region's centres and its length along
    the axis); the slices are those of the measured fan-out
    region (its rows of ``tracks`` within ``fanout_<end>_s_start_mm`` .. ``_s_end_mm``), where the
    true centres lie (the truth's ``inclination_deg`` is the local tangent's angle to the true axis).
    """
    tr, fil = measurement.tracks, measurement.filaments.set_index("filament")
    true = truth.centres.set_index(["filament", "z"]).inclination_deg
    rows = []
    for k, v in to_true.items():
        ft = tr[tr.filament == k]
        for end in ("low", "high"):
            a = fil[f"alpha_{end}_deg"].get(k, np.nan)
            if not np.isfinite(a):
                continue
            lo, hi = fil[f"fanout_{end}_s_start_mm"][k], fil[f"fanout_{end}_s_end_mm"][k]
            zs = ft.z[(ft.s_mm >= lo) & (ft.s_mm <= hi)].to_numpy(int)
            values = [true[(v, z)] for z in zs if (v, z) in true.index]
            rows.append(dict(filament=int(k), end=end, alpha_deg=float(a),
                             true_deg=float(np.mean(values)) if values else np.nan,
                             outlier=bool(fil[f"alpha_{end}_outlier"][k]), rows=len(zs), length_mm=float(hi - lo)))
    return pd.DataFrame(rows, columns=["filament", "end", "alpha_deg", "true_deg", "outlier", "rows", "length_mm"]
                        ).astype({"alpha_deg": float, "true_deg": float, "outlier": bool})


def bundle_cases() -> list[dict]:
    """Phantoms for the measurement targets: every n, aligned and tilted by 5 deg and off-centre,
    with migration; one hyperboloid (before contact)."""
    cases = []
    for n in (2, 4, 8, 16):
        cases.append(dict(n_filaments=n, theta_deg=720.0, tilt_deg=0.0, offset_mm=(0.0, 0.0),
                          migration_amplitude_mm=0.25))
        cases.append(dict(n_filaments=n, theta_deg=720.0, tilt_deg=5.0, offset_mm=(2.0, -3.0),
                          migration_amplitude_mm=0.25))
        cases.append(dict(n_filaments=n, theta_deg=1080.0 if n < 16 else 360.0, tilt_deg=3.0, offset_mm=(-1.5, 1.0),
                          migration_amplitude_mm=0.0))
    cases.append(dict(n_filaments=16, theta_deg=120.0, tilt_deg=5.0, offset_mm=(2.0, -3.0), migration_amplitude_mm=0.0))
    return cases


def truth_torque_Nmm(truth, model_params) -> float:
    """Eq. (12) from a phantom's true entry radii, clamp distance and bundle length (the reference for the
    torque that :func:`ctbundle.compare_with_model` forms from measured ones)."""
    from .. import model

    r_entry = 0.5 * (truth.filaments.r_low_mm + truth.filaments.r_high_mm)
    tension = model_params.F_1_N + model_params.F_mu_N / model_params.n
    return float(model.torque_bundle(r_entry, tension, truth.params.clamp_radius_mm, truth.length_mm,
                                     truth.bundle_length_mm))


def score_model_comparison(measurement, truth) -> dict:
    """The model comparison of a measured bundle (the phantom's own L_0, d and R_0 given to the model):
    ``omega_model_ratio`` (measured Omega_B over (theta - theta_c)/L_B with the measured L_B),
    ``torque_err_rel`` (Eq. (12) from the measured entry radii, L and L_B against it on the truth),
    ``alpha_f_deg`` and ``alpha_f_eq9_deg`` (the measured mean fan-out inclination and Eq. (9)'s at the
    measured entry radii). NaN where the comparison cannot be formed (no bundle, no fan-out in view)."""
    from ..model import ModelParams
    from ..model import compare_with_model

    p = truth.params
    nan = dict(omega_model_ratio=np.nan, torque_err_rel=np.nan, alpha_f_deg=np.nan, alpha_f_eq9_deg=np.nan)
    if measurement.region is None or truth.bundle_length_mm is None:
        return nan
    mp = ModelParams.xray(p.n_filaments, R_0_mm=p.clamp_radius_mm, L_0_mm=p.filament_length_mm, d_mm=p.diameter_mm)
    comparison = compare_with_model(measurement, mp, p.theta_deg, truth.theta_c_deg)
    twist, torque = comparison.twist_rate, comparison.torque
    out = dict(nan)
    if twist and twist.ratio is not None:
        out["omega_model_ratio"] = float(twist.ratio)
    if torque and torque.eq12 is not None:
        out["torque_err_rel"] = float(torque.eq12 / truth_torque_Nmm(truth, mp) - 1.0)
    for key, value in (("alpha_f_deg", comparison.alpha_f_measured_deg),
                       ("alpha_f_eq9_deg", comparison.alpha_f_predicted_deg)):
        out[key] = np.nan if value is None else float(value)
    return out


def run_bundle_validation(cases=None, *, seed: int = 0, workers: int | None = None, progress: bool = False,
                          from_truth: bool = False) -> pd.DataFrame:
    """Generate, track, measure and score every case (``from_truth``: measure the true centres instead of
    tracking, which isolates the measurement's own error)."""
    from ..measure import measure_bundle
    from ..phantoms import PhantomParams, make_phantom
    from ..track import track_volume

    cases = bundle_cases() if cases is None else cases
    rows = []
    iterator = enumerate(cases)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, total=len(cases), desc="measuring", unit="case")
    for k, case in iterator:
        params = PhantomParams(voxel_size_mm=0.21, clamp_thickness_mm=2.0, cnr=8.0, tilt_azimuth_deg=35.0,
                               length_mm=None if case["theta_deg"] <= 180 else 80.0, **case)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            volume, truth = make_phantom(params, rng=seed + k)
            t0 = time.perf_counter()
            if from_truth:
                tracks, cross = truth.centres_outside_clamps()[["filament", "z", "y", "x"]], None
            else:
                result = track_volume(volume, truth.voxel_size_mm, n_filaments=params.n_filaments,
                                      diameter_mm=params.diameter_mm, workers=workers)
                tracks, cross = result.tracks, result.cross_sections
            t1 = time.perf_counter()
            m = measure_bundle(tracks, truth.voxel_size_mm, params.diameter_mm, cross_sections=cross,
                               theta_deg=params.theta_deg, theta_c_deg=truth.theta_c_deg,
                               clamp_radius_mm=params.clamp_radius_mm)
            t2 = time.perf_counter()
        rows.append({"case": k, "n_filaments": params.n_filaments, "theta_deg": params.theta_deg,
                     "tilt_deg": params.tilt_deg, "offset_mm": "%g,%g" % tuple(params.offset_mm),
                     "migration": params.migration_amplitude_mm > 0, **score_bundle(m, truth),
                     **score_model_comparison(m, truth), "contacts": m.contacts_mean_per_section,
                     "fanout_outliers": len(m.fanout_outliers), "flags": ",".join(m.flags),
                     "track_s": t1 - t0, "measure_s": t2 - t1})
    return pd.DataFrame(rows)


def truth_sections(centres: pd.DataFrame, voxel_size_mm) -> pd.DataFrame:
    """The phantom truth's sections: ``z, filament, y, x`` (voxels) and the path's slope ``slope_y,
    slope_x`` (mm per mm along z), from its unit tangents ``ty, tx, tz`` where the truth has them (the
    paper generator), else from its centres' change along z (the tube generator)."""
    if {"ty", "tx", "tz"} <= set(centres.columns):
        tz = centres.tz.to_numpy(float)
        tz = np.where(np.abs(tz) < 0.17, np.copysign(0.17, tz), tz)  # at most 80 deg from z
        return pd.DataFrame({"z": centres.z, "filament": centres.filament, "y": centres.y, "x": centres.x,
                             "slope_y": centres.ty / tz, "slope_x": centres.tx / tz})
    from ..segment import track_sections

    return track_sections(centres, voxel_size_mm)


def truth_section_labels(rows: pd.DataFrame, radius_mm: float, spacing_yx, shape_yx):
    """The true sections of one slice as labels: ``rows`` of :func:`truth_sections` in that slice, each
    the ellipse of semi-minor ``radius_mm`` and semi-major ``radius_mm sqrt(1 + |s|^2)`` along the slope
    s. Returns ``(labels, q1, q2)``: the label (filament + 1) of the section a pixel lies in (0 outside
    all), and the pixel's depth in units of the nearest and second-nearest section (1 on a rim)."""
    ny, nx = shape_yx
    scale = np.asarray(spacing_yx, float)
    yy, xx = np.mgrid[:ny, :nx]
    pix = np.column_stack([yy.ravel(), xx.ravel()]) * scale
    q = np.full((len(rows) + 1, len(pix)), np.inf)
    for k, r in enumerate(rows.itertuples()):
        slope = np.array([r.slope_y, r.slope_x])
        norm = float(np.hypot(*slope))
        u = slope / norm if norm > 1e-9 else np.array([1.0, 0.0])
        v = np.array([u[1], -u[0]])
        rel = pix - np.array([r.y, r.x]) * scale
        q[k] = (rel @ u / (radius_mm * math.sqrt(1.0 + norm**2))) ** 2 + (rel @ v / radius_mm) ** 2
    order = np.sort(q, axis=0)
    ids = np.append(rows.filament.to_numpy(int), -1)[np.argmin(q, axis=0)] + 1
    labels = np.where(order[0] <= 1.0, ids, 0).reshape(ny, nx)
    return labels, order[0].reshape(ny, nx), order[1].reshape(ny, nx)


# voxels deeper than this (in units of the section) are inside a filament whatever the blur; a section is
# apart from the others where the second-nearest lies beyond this many of its own units
CORE_DEPTH, APART = 0.8, 1.5


def score_labels(labels, truth, diameter_mm: float = 2.5) -> dict:
    """Agreement of a label volume with the phantom truth's sections (see :func:`truth_section_labels`;
    slices that show a clamp left out), after matching the tracked filament ids to the truth's (the
    assignment of most shared voxels in the cores):
    ``apart`` inside the cores of sections that touch no other (the promise), ``contact`` inside the
    cores near another section, ``all`` inside every whole section, ``unexplained`` the fraction of the
    cores labelled :data:`ctbundle.segment.UNEXPLAINED`, ``background`` the fraction labelled 0."""
    from ..segment import UNEXPLAINED

    sections = truth_sections(truth.centres_outside_clamps(), truth.voxel_size_mm)
    slices = [(int(z), rows) for z, rows in sections.groupby("z") if 0 <= int(z) < labels.shape[0]]
    n = int(sections.filament.max()) + 2
    radius, spacing = 0.5 * diameter_mm, truth.voxel_size_mm[1:]
    # one pass: how many voxels of each true label (column) carry each tracked label (row), per region
    regions = {name: np.zeros((UNEXPLAINED + 1, n), np.int64) for name in ("apart", "contact", "all")}
    for z, rows in slices:
        want, q1, q2 = truth_section_labels(rows, radius, spacing, labels.shape[1:])
        got = np.asarray(labels[z]).astype(np.int64)
        core = (want > 0) & (q1 <= CORE_DEPTH**2)
        for name, mask in (("apart", core & (q2 > APART**2)), ("contact", core & (q2 <= APART**2)),
                           ("all", want > 0)):
            np.add.at(regions[name], (got[mask], want[mask]), 1)
    overlap = regions["apart"] + regions["contact"]  # the cores: which tracked id is which true filament
    used = np.flatnonzero(overlap[1:UNEXPLAINED].sum(axis=1)) + 1
    mapping = np.full(UNEXPLAINED + 1, -1, np.int64)  # tracked label -> true label (-1: none)
    if len(used):
        rows_, cols = linear_sum_assignment(-overlap[used][:, 1:])
        mapping[used[rows_]] = cols + 1
    matched = np.flatnonzero(mapping > 0)
    counts = {name: [int(m[matched, mapping[matched]].sum()), int(m.sum())] for name, m in regions.items()}
    counts["unexplained"] = [int(overlap[UNEXPLAINED].sum()), int(overlap.sum())]
    counts["background"] = [int(overlap[0].sum()), int(overlap.sum())]
    out = {name: (hit / total if total else float("nan")) for name, (hit, total) in counts.items()}
    out["voxels_apart"], out["voxels_contact"] = counts["apart"][1], counts["contact"][1]
    return out
