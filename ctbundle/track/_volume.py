"""track_volume: check the inputs, start, run the slice loop both ways, repair, package.

The stages live in the modules named after them (see :mod:`ctbundle.track`); this module calls
them in order. Every finding goes into the result's ``warnings`` (with a ``flags`` entry where it
qualifies a number) and is also issued as a Python warning, once, at the end of the run.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Literal

import numpy as np
import pandas as pd

from .._shared.findings import issue
from .._shared.columns import CROSS_SECTION_COLUMNS, SLICE_MEASURED
from ..segment import NothingBrighter, iter_segmented, plan_segmentation
from ._quality import close_gaps, poor_fit_runs, slice_ranges, slice_runs, track_ends
from ._repair import _ambiguous_runs, _crowded_runs, _repair_swaps
from ._result import TrackingResult
from ._sections import _MIN_SEPARATION, _cell_row, _cell_rows, _centreline_correction, _metrics_of, _partition
from ._binning import BinnedSlices, bin_factor, binned_spacing, unbinned
from ._start import _blob_counts, _choose_start, _split_start
from ._diameter import area_diameter, fused_diameter
from ._tracker import _HISTORY, _Filament, _Tracker
from ._twist import common_rotation, section_worth

# a track's direction needs slices before and after: fewer than this is refused
MIN_SLICES = 3
# the start's sections take the shapes of the common rotation only where the slices near it turn as one
# pattern: the correlation of slices rotated onto each other (0.96-0.98 inside a tight bundle of 16
# at CNR 8, 2026-12-21)
_ROTATION_AGREEMENT = 0.9
# a given diameter that the fused sections' area contradicts by more than this share is flagged (the
# area's estimate lies 0-6% below the truth on the region-of-interest grid, 2026-12-21)
_DIAMETER_DISAGREES = 0.2
# the learned diameter is flagged uncertain where its two estimates (model fit, area) differ by more
_DIAMETER_SPREAD = 0.1
# the diameters (times the given one) the model fit tries before a given diameter is called contradicted
_CHECK_FACTORS = np.linspace(0.75, 1.3, 12)


def track_volume(volume, voxel_size_mm, *, n_filaments: int | None = None, diameter_mm: float | None = None,
                 threshold: float | None = None, denoise: Literal["gaussian", "median", "none"] = "gaussian",
                 sigma_px: float = 1.0, workers: int | None = None, progress: bool = False,
                 mode: Literal["auto", "bundle", "packing"] = "auto") -> TrackingResult:
    """Segment every slice and track every filament through z.

    ``mode="bundle"`` follows n filaments from clamp to clamp (this module); ``mode="packing"``
    detects and links the fibres of a dense packing (:func:`ctbundle.track.track_packing`).
    ``"auto"`` (without ``n_filaments``) takes a packing where nothing in the volume is surely
    brighter than its median (a crop inside a low-contrast packing: the median lies inside the
    fibres), and says so in the warnings. A sparse field of many isolated fibres stays with the
    bundle tracker: the packing's threshold assumes that most local maxima lie on fibres.

    Parameters
    ----------
    volume : array-like (z, y, x)
        A memory-mapped or lazy volume is read one slice at a time.
    voxel_size_mm : (dz, dy, dx)
    n_filaments : int, optional
        Number of filaments N; inferred from the cleanest slice when not given
        (and said so in the warnings).
    diameter_mm : float, optional
        Filament diameter; learned from isolated sections when not given.
    threshold : float, optional
        Intensity level; default from :func:`ctbundle.segment.plan_segmentation`.
    denoise, sigma_px : see :func:`ctbundle.segment.plan_segmentation`.
    workers : int, optional
        Threads for the per-slice segmentation (default: all cores). The result
        does not depend on it.
    progress : bool
        Show a progress bar per pass (tqdm).
    mode : {"auto", "bundle", "packing"}

    Returns
    -------
    TrackingResult
        Its ``warnings`` say what had to be guessed or could not be tracked, its ``flags`` which
        numbers that qualifies; each warning is also issued (a :class:`~ctbundle._shared.findings.CtbundleWarning`).

    Examples
    --------
    Two filaments twisted by 720 deg, in 0.5 mm voxels (195 slices of 23 x 97 pixels):

    >>> import ctbundle as cb
    >>> vol, truth = cb.make_phantom(n_filaments=2, theta_deg=720, voxel_size_mm=0.5, rng=1)
    >>> result = cb.track_volume(vol, truth.voxel_size_mm, n_filaments=2)
    >>> result.n_filaments, bool(result.quality.coverage.min() > 0.99), result.flags
    (2, True, ())
    """
    spacing, n_filaments, diameter_mm = _checked(volume, voxel_size_mm, n_filaments, diameter_mm, threshold,
                                                 sigma_px, mode)
    packing = dict(diameter_mm=diameter_mm, threshold=threshold, denoise=denoise, sigma_px=sigma_px,
                   progress=progress)
    if mode == "packing":
        return _as_packing(volume, spacing, packing, None)
    try:
        plan = plan_segmentation(volume, spacing, threshold=threshold, denoise=denoise, sigma_px=sigma_px,
                                 diameter_mm=diameter_mm, n_filaments=n_filaments)
    except NothingBrighter as error:
        if mode != "auto" or n_filaments is not None:
            raise
        try:
            return _as_packing(volume, spacing, packing, "tracked as a dense packing of fibres: no sampled slice "
                                                          "holds anything brighter than its median (the median lies "
                                                          "inside the fibres)")
        except ValueError as packing_error:
            raise ValueError(f"{str(error).split(';')[0]}, and as a dense packing: {packing_error}") from None
    found: list[str] = list(plan.notes)
    flags: list[str] = []
    plan = _diameter_checked(volume, plan, spacing, n_filaments, workers, found, flags)
    factor = bin_factor(plan.diameter_px)
    if factor > 1:  # wide sections: tracked on binned slices (track.binning), given back in voxels
        seen, seen_plan, seen_spacing = _binned(volume, plan, spacing, factor, threshold, n_filaments, found)
    else:
        seen, seen_plan, seen_spacing = volume, plan, spacing
    tracker, start_z, done, n_filaments = _start(seen, seen_plan, seen_spacing, n_filaments, workers, found, flags,
                                                 factor)
    excluded, blank = _follow(tracker, seen, seen_plan, start_z, done, workers, progress)
    result = _package(tracker, seen_plan, seen_spacing, seen.shape, n_filaments, start_z, excluded, blank, found,
                      flags)
    if factor > 1:
        result = unbinned(result, factor, plan)
    issue(result.warnings)
    return result


def _binned(volume, plan, spacing, factor, threshold, n_filaments, found):
    """The binned view of ``volume`` that sections of ``plan.diameter_px`` are tracked on, its plan (the
    diameter known, the threshold the one given or the bins' own) and voxel size. The denoising's sigma is
    taken in bins: on the d = 40 px region-of-interest cases half a bin (the voxels' physical sigma) left
    more noise in the centres, RMS 0.23-0.31 px against 0.18-0.27 px with one bin, in 4 of 5 (2026-12-21)."""
    seen, seen_spacing = BinnedSlices(volume, factor), binned_spacing(spacing, factor)
    d_mm = plan.diameter_px * math.sqrt(spacing[1] * spacing[2])
    seen_plan = plan_segmentation(seen, seen_spacing, threshold=threshold, denoise=plan.denoise,
                                  sigma_px=plan.sigma_px, diameter_mm=d_mm, n_filaments=n_filaments)
    seen_plan = replace(seen_plan, notes=(), diameter_source=plan.diameter_source)
    found.append(f"sections {plan.diameter_px:.0f} px across are tracked on {factor} x {factor} bins of every slice "
                 f"(d = {plan.diameter_px / factor:.1f} px there: as precise, {factor**2} times fewer pixels); "
                 f"positions and sizes are given in the volume's voxels")
    return seen, seen_plan, seen_spacing


def _checked(volume, voxel_size_mm, n_filaments, diameter_mm, threshold, sigma_px,
             mode) -> tuple[tuple[float, float, float], int | None, float | None]:
    """The voxel size, the count and the diameter, checked (the command line has checked and warned
    already; these checks refuse the same values from Python)."""
    from .._shared.checks import RULES, check_number, check_volume_3d
    from ..io import parse_voxel_size

    check_volume_3d(volume)
    nz = volume.shape[0]
    if nz < MIN_SLICES:
        raise ValueError(f"the volume has {nz} slice(s): too few to follow filaments through z (at least "
                         f"{MIN_SLICES})")
    spacing = parse_voxel_size(voxel_size_mm, name="voxel_size_mm")
    if n_filaments is not None:
        n_filaments = int(check_number("n_filaments (--filaments)", n_filaments, RULES["filaments"], warn=False))
    if diameter_mm is not None:
        diameter_mm = check_number("diameter_mm (--diameter)", diameter_mm, RULES["diameter"], warn=False)
        width = min(volume.shape[1] * spacing[1], volume.shape[2] * spacing[2])
        if diameter_mm > width:
            raise ValueError(f"diameter_mm (--diameter) {diameter_mm:g} mm is wider than the image "
                             f"({width:.3g} mm across): give the filaments' diameter in mm")
        if diameter_mm < 2 * min(spacing[1:]):
            raise ValueError(f"diameter_mm (--diameter) {diameter_mm:g} mm is less than two pixels of "
                             f"{min(spacing[1:]):g} mm: a section must span a few pixels to be found")
    check_number("sigma_px (--sigma)", sigma_px, RULES["sigma"], warn=False)
    if threshold is not None:
        check_number("threshold (--threshold)", threshold, RULES["threshold"], warn=False)
    if mode not in ("auto", "bundle", "packing"):
        raise ValueError(f"mode must be 'auto', 'bundle' or 'packing', got {mode!r}")
    if mode == "packing" and n_filaments is not None:
        raise ValueError(f"n_filaments={n_filaments} applies to bundles: a packing's fibres are counted, not "
                         f"given (leave --filaments out, or track with --mode bundle)")
    return spacing, n_filaments, diameter_mm


def _diameter_checked(volume, plan, spacing, n_filaments, workers, found, flags):
    """The plan with its diameter checked against the fused sections of the bundle (:mod:`ctbundle.track._diameter`)
    where the count is known: a given diameter that their area contradicts by more than 20% is a warning and
    ``diameter_disagrees``; a learned one that it contradicts (a small fused bundle taken for one isolated
    section), or one from the packing's ridges, is replaced by the fused sections' model fit. Without the
    count, or where no fused bundle turns in view, a diameter from the ridges is ``diameter_uncertain``."""
    scale = math.sqrt(spacing[1] * spacing[2])
    area = area_diameter(volume, plan, spacing, n_filaments, workers=workers) if n_filaments else (None, [])
    d_area = area[0]
    off = None if d_area is None else plan.diameter_px / d_area - 1.0
    if plan.diameter_source == "given":
        # the area alone misleads where the blob's holes are filled (a ring of 4 encloses one): the model fit of
        # the sections, at 0.75-1.3 times the given diameter, must contradict it too
        fit = fused_diameter(volume, plan, spacing, n_filaments, workers=workers, area=area, base_px=plan.diameter_px,
                             factors=_CHECK_FACTORS) if off is not None and abs(off) > _DIAMETER_DISAGREES else None
        if fit is not None and abs(plan.diameter_px / fit.fit_px - 1.0) > _DIAMETER_DISAGREES:
            off = plan.diameter_px / fit.fit_px - 1.0
            flags.append("diameter_disagrees")
            found.append(f"--diameter {plan.diameter_px * scale:.3g} mm given, but the fused sections of "
                         f"{n_filaments} filaments are d = {fit.fit_px * scale:.3g} mm across by their model fit and "
                         f"{d_area * scale:.3g} mm by their area ({100 * off:+.0f}%): check --diameter and --filaments")
        return plan
    if plan.diameter_source == "isolated" and (off is None or abs(off) <= _DIAMETER_DISAGREES):
        return plan
    fused = fused_diameter(volume, plan, spacing, n_filaments, workers=workers, area=area) if d_area else None
    if fused is None:
        if plan.diameter_source == "ridges":
            flags.append("diameter_uncertain")
        return plan
    replaced = [note for note in found if note.startswith("no isolated section to learn the diameter")]
    for note in replaced:
        found.remove(note)
    d = fused.fit_px
    why = ("no isolated section to learn the diameter from" if plan.diameter_source == "ridges" else
           f"the sections taken for isolated ones ({plan.diameter_px * scale:.3g} mm across) are fused bundles: "
           f"the slices' area holds {n_filaments} sections of {d_area * scale:.3g} mm")
    found.append(f"{why}: d = {d:.1f} px ({d * scale:.3g} mm) from the model fit of the {n_filaments} fused "
                 f"sections of slices {', '.join(map(str, fused.slices))} (their area gives "
                 f"{fused.area_px * scale:.3g} mm)")
    if abs(fused.area_px / d - 1.0) > _DIAMETER_SPREAD:
        flags.append("diameter_uncertain")
        found.append(f"the fused sections' model fit (d = {d * scale:.3g} mm) and their area "
                     f"({fused.area_px * scale:.3g} mm) disagree by more than {100 * _DIAMETER_SPREAD:.0f}%: "
                     f"give --diameter")
    return replace(plan, diameter_px=float(d), min_area_px=0.1 * math.pi * d**2 / 4.0, diameter_source="fused fit",
                   notes=tuple(n for n in plan.notes if n not in replaced))


def _start(volume, plan, spacing, n_filaments, workers, found, flags,
           factor: int = 1) -> tuple[_Tracker, int, dict, int]:
    """The tracker with the start slice's filaments (stage 1): the cleanest slice among the outer fifths of
    the volume, its merged blobs split; and the filament count checked against the slices near the ends.
    Returns the tracker, the start slice, the slices segmented so far and the count. ``factor``: the volume
    is :class:`~ctbundle.track._binning.BinnedSlices` of that bin (the messages give the voxels')."""
    nz, ny, nx = volume.shape
    d_px = plan.diameter_px
    spacing_yx = spacing[1:]
    reach = max(1, min(nz // 5, 80))
    candidate_z = sorted(set(range(0, reach)) | set(range(nz - reach, nz)))
    candidates = list(iter_segmented(volume, plan, candidate_z, workers=workers))
    done = {b.z: b for b in candidates}  # segmented once: the tracking passes reuse them
    chosen = _choose_start(candidates, n_filaments, d_px, spacing_yx, nz)
    if chosen is None:
        raise ValueError("no slice without clamps holds any filament; check the threshold and the volume")
    start = chosen.blobs
    tracker = _Tracker(plan, spacing, (ny, nx), n_filaments or 0)
    merged = chosen.counts > 1
    if merged.any() or not chosen.singles.all():
        flags.append("start_not_clean")
        found.append(f"no slice near the ends shows every filament isolated; tracking starts from slice "
                     f"{start.z}, splitting {int(merged.sum())} merged blob(s) into as many sections as their "
                     f"areas hold, placed by the model of the sections alone, so the identities of those "
                     f"filaments at the start are less certain")
    use = np.ones(start.n_blobs, bool)
    if n_filaments and chosen.counts.sum() > n_filaments:  # more sections than filaments: keep the typical ones
        excess = int(chosen.counts.sum() - n_filaments)
        odd = np.argsort(-np.abs(start.areas - np.median(start.areas)))
        use[[b for b in odd if chosen.counts[b] == 1][:excess]] = False
        flags.append("more_objects_at_start")
        found.append(f"slice {start.z} holds {int(chosen.counts.sum())} sections for {n_filaments} filaments; "
                     f"the {excess} least typical are left untracked")
    rotation = _start_rotation(start, chosen.counts, done, (ny, nx), spacing, d_px, found, factor)
    counts, splits = _split_start(start, chosen.counts, spacing_yx, d_px, tracker.edge_px,
                                  fixed_total=bool(n_filaments) and chosen.counts.sum() == n_filaments,
                                  rotation=rotation)
    tracker.rotation = rotation
    moved = np.flatnonzero(counts != chosen.counts)
    if len(moved):
        found.append(f"the areas of slice {start.z}'s merged blobs miscounted their sections; the model fit "
                     f"counts " + ", ".join(f"{counts[b]} (not {chosen.counts[b]}) in the blob at y, x = "
                                            f"{(start.blob(b)[0].mean(axis=0) * factor).round().astype(int).tolist()}"
                                            for b in moved))
    for b in range(start.n_blobs):
        coords, weights = start.blob(b)
        if not use[b]:
            tracker.rows.append(_cell_row(start.z, coords, weights, spacing_yx, b, 0, len(coords), -1))
            tracker.unexplained_slices += 1
            continue
        if counts[b] == 1:
            f = tracker.new_filament(coords, weights, start.z)
            tracker.rows.append(_cell_row(start.z, coords, weights, spacing_yx, b, 1, len(coords), f.id))
            continue
        centres, slopes = splits[b]
        metrics = _metrics_of(slopes, tracker.d_mm / 2)
        _, member = _partition(coords, weights, centres, metrics, spacing_yx, iterations=0)
        ids = list(range(len(tracker.filaments), len(tracker.filaments) + len(centres)))
        for row, (y, x), shape, fid in zip(_cell_rows(start.z, coords, weights, member, spacing_yx, b, len(coords),
                                                      ids), centres, metrics, ids):
            row["y"], row["x"] = float(y), float(x)  # the centre of the fitted section, not of the cell
            f = _Filament(id=fid)
            f.add(start.z, row["y"], row["x"], shape)
            tracker.filaments.append(f)
            tracker.rows.append(row)
    tracker._residual(start, [], np.zeros((0, 2, 2)), np.zeros((0, 2)))
    tracker._record_centre(start.z)
    # a blob larger than all filaments together is a clamp reaching into the slice
    tracker.foreign_area = 2.5 * max(n_filaments or 0, len(tracker.filaments), 1) * max(chosen.unit_area,
                                                                                      plan.single_area_px)
    n_found = len(tracker.filaments)
    if n_filaments is not None:
        _check_count_fits(volume, plan, n_filaments, spacing_yx, rotation, workers, factor=factor)
    counted = [_slice_count(b, d_px, spacing_yx, rotation) for b in candidates if not b.clamp and b.n_blobs]
    totals = [count for count in counted if count is not None]
    values, times = np.unique(totals, return_counts=True)
    usual = int(values[np.argmax(times)]) if len(values) else n_found
    # too few slices counted (the others fused) tell no count: the model residual judges it there
    countable = len(totals) >= max(10, 0.25 * len(counted))
    disagrees = countable and usual != n_filaments and np.mean(np.asarray(totals) == usual) >= 0.5
    if n_filaments is not None and disagrees:
        flags.append("filament_count_disagrees")
        found.append(f"--filaments {n_filaments} given, but most of the {len(totals)} slices near the ends "
                     f"({100 * np.mean(np.asarray(totals) == usual):.0f}%) show {usual} sections: check the count")
    if n_filaments is None:
        n_filaments = n_found
        tracker.n_target = n_found
        found.append(f"inferred {n_found} filaments from the isolated sections of slice {start.z}")
        # the other slices near the ends, counted the same way, must agree: a count read from one
        # unclean slice (merged blobs split by area) is a guess
        agree = float(np.mean(np.asarray(totals) == n_found)) if totals else 1.0
        if usual != n_found or agree < 0.5 or "start_not_clean" in flags:
            flags.append("filament_count_uncertain")
            found.append(f"the filament count {n_found} was inferred from slice {start.z}, but the {len(totals)} "
                         f"slices near the ends count {usual} most often ({100 * agree:.0f}% of them {n_found}); "
                         f"give --filaments")
    elif n_found < n_filaments:
        flags.append("fewer_filaments_at_start")
        found.append(f"only {n_found} of {n_filaments} filaments are isolated in the start slice {start.z}; "
                     f"the others are picked up where they appear")

    return tracker, start.z, done, n_filaments


def _slice_count(blobs, d_px, spacing_yx, rotation) -> int | None:
    """The sections a slice holds by its blobs' areas (:func:`~ctbundle.track._start._blob_counts`), or None
    for a fused slice (a blob of three sections or more, or one blob alone) of a bundle whose rotation is
    known: its area tells the count only within 10-15% (blur fills the interstices, soft contacts overlap),
    too coarse to check a count by (:func:`_check_count_fits` refuses one it cannot hold)."""
    counts = _blob_counts(blobs, d_px, spacing_yx, None)[0]
    fused = counts.max() >= 3 or blobs.n_blobs == 1  # one blob where the bundle turns: a fused pair passes for one
    return None if rotation is not None and fused else int(counts.sum())


def _check_count_fits(volume, plan, n_filaments, spacing_yx, rotation, workers, samples: int = 9,
                      factor: int = 1) -> None:
    """Refuse a count that the foreground cannot hold: in none of ``samples`` slices spread over the volume
    do the blobs' areas make 60% of what ``n_filaments`` sections need (oblique sections counted by the
    common rotation where it is known)."""
    zs = np.unique(np.linspace(0, volume.shape[0] - 1, samples).round().astype(int))
    most = 0.0
    for blobs in iter_segmented(volume, plan, zs, workers=workers):
        if blobs.clamp or not blobs.n_blobs:
            continue
        # sections' worth of d by area (not by the slice's own single-looking blobs: a fused pair passes for one)
        area = blobs.areas.sum() if rotation is None else section_worth(blobs, rotation, spacing_yx).sum()
        most = max(most, float(area) / plan.single_area_px)
    if most < 0.6 * n_filaments:
        raise ValueError(f"n_filaments (--filaments) {n_filaments}: no slice's foreground holds more than about "
                         f"{max(1, int(round(most)))} sections of d = {plan.diameter_px * factor:.1f} px (fewer than "
                         f"60% of {n_filaments}); give the count the volume shows, or check --diameter")


def _start_rotation(start, counts, done, shape_yx, spacing, d_px, found, factor=1):
    """The bundle's common rotation about the start slice (:mod:`ctbundle.track._twist`) where the start
    must split a blob of three sections or more (or its only blob holds two: a fused double helix) and the
    slices within half a diameter of it turn as one pattern (agreement at least ``_ROTATION_AGREEMENT``);
    else None (round sections, the cells' moments)."""
    counts = np.asarray(counts)
    if not ((counts >= 3).any() or (len(counts) == 1 and counts[0] == 2)):  # a fused pair: a double helix
        return None
    reach = max(3, int(round(0.5 * d_px * min(spacing[1:]) / spacing[0])))
    near = [done[z] for z in range(start.z - reach, start.z + reach + 1) if z in done]
    rotation = common_rotation(near, shape_yx, spacing, lag_slices=max(1, reach // 4))
    if rotation is None or rotation.agreement < _ROTATION_AGREEMENT:
        return None
    found.append(f"the start slice's sections are shaped by the bundle's common rotation read from slices "
                 f"{near[0].z}-{near[-1].z}: {rotation.omega_rad_per_mm:+.4f} rad/mm about y, x = "
                 f"{rotation.axis_yx_px[0] * factor:.1f}, {rotation.axis_yx_px[1] * factor:.1f} (agreement "
                 f"{rotation.agreement:.3f})")
    return rotation


def _follow(tracker, volume, plan, start_z, done, workers, progress) -> tuple[list[tuple[int, int]], list[int]]:
    """The slice loop (stages 2-5) from the start slice to each end of the volume; a pass ends at a clamp
    (a blob larger than all filaments together) or where no filament is left. Returns the slice ranges
    left out (clamps), (first, last) inclusive, and the blank slices passed over (:func:`_holds_nothing`)."""
    nz = volume.shape[0]
    excluded, blank = [], []
    forward = range(start_z + 1, nz)
    backward = range(start_z - 1, -1, -1)
    for direction, order in ((1, forward), (-1, backward)):
        if direction == -1:  # restart every filament from its first centres, now looking the other way
            for f in tracker.filaments:
                keep = np.argsort(f.zs)[:_HISTORY]
                f.zs, f.ys, f.xs = ([lst[i] for i in keep][::-1] for lst in (f.zs, f.ys, f.xs))
                f.active = bool(f.zs) and f.zs[-1] <= start_z + 2  # only those seen at the start go down
                if f.active:
                    f.last, f.missing = (f.zs[-1], f.ys[-1], f.xs[-1]), 0
            near = sorted(z for z in tracker.centre_of if z >= start_z)[:_HISTORY]
            tracker.centres = [(z, tracker.centre_of[z]) for z in near[::-1]]
        iterator = iter_segmented(volume, plan, order, workers=workers, done=done)
        if progress:
            from tqdm import tqdm

            iterator = tqdm(iterator, total=len(order), desc="tracking " + ("up" if direction > 0 else "down"),
                            unit="slice")
        passed, vanished_inside = [], False  # slices passed over that hold nothing, until filaments show again
        for blobs in iterator:
            if blobs.clamp or blobs.largest_area_px > tracker.foreign_area:
                end = nz - 1 if direction > 0 else 0
                excluded.append((min(blobs.z, end), max(blobs.z, end)))
                break
            if blobs.blank:  # constant: nothing was measured here
                blank.append(blobs.z)
                tracker.blank_z = np.unique(np.r_[tracker.blank_z, blobs.z])
                continue
            if _holds_nothing(blobs, tracker):
                if not passed:  # where the filaments vanish: all well inside the image (padding), or leaving it
                    vanished_inside = _all_inside(tracker)
                passed.append(blobs.z)
                continue
            if passed:  # filaments again beyond them: those slices dropped out
                blank.extend(passed)
                tracker.blank_z = np.unique(np.r_[tracker.blank_z, passed])
                passed = []
            tracker.step(blobs)
            if not any(f.active for f in tracker.filaments):
                break
        else:  # the volume's end: slices there that hold nothing, after filaments well inside the image, are
            if passed and vanished_inside:  # its padding; filaments that left through the image's sides did not
                blank.extend(passed)
        if hasattr(iterator, "close"):
            iterator.close()
    return excluded, sorted(blank)


def _all_inside(tracker) -> bool:
    """Whether every filament measured in the last slice lies more than a diameter inside the image."""
    ny, nx = tracker.shape_yx
    d = tracker.d_px
    return all(min(f.last[1], f.last[2], ny - 1 - f.last[1], nx - 1 - f.last[2]) > d
               for f in tracker.filaments if f.active and f.missing == 0)


def _holds_nothing(blobs, tracker) -> bool:
    """Whether a slice that is not constant still holds nothing where filaments are being tracked: no blob of
    half a section's area while some filament was measured in the slice before. Between slices that show the
    filaments, such a slice is a dropout (a detector row lost, a slab reconstructed from nothing): the filaments
    cannot have vanished, so it is passed over like a constant one rather than counted as missing them."""
    if not any(f.active and f.missing == 0 for f in tracker.filaments):
        return False
    return not (blobs.n_blobs and blobs.areas.max() >= 0.5 * tracker.plan.single_area_px)


def _package(tracker, plan, spacing, shape, n_filaments, start_z, excluded, blank, found,
             flags) -> TrackingResult:
    """The tables of the run, repaired (stage 6), moved onto the centreline (stage 7), gaps closed and
    judged (stage 8), with what was found on the way. The ``blank`` slices hold no track row: nothing was
    measured there."""
    nz, ny, nx = shape
    d_px = plan.diameter_px
    cross = pd.DataFrame(tracker.rows, columns=CROSS_SECTION_COLUMNS[:-1] + ["_ky", "_kx"])
    cross = cross.sort_values(["z", "filament"], kind="stable").reset_index(drop=True)
    runs = _ambiguous_runs(tracker.ambiguous)
    repaired = _repair_swaps(cross, runs, start_z, d_px)
    # the crowding check judges the centres as measured (the fit keeps those apart), before the model
    # of the centreline moves them
    measured = cross.loc[cross.filament >= 0, ["z", "filament", "y", "x"]].drop_duplicates(["filament", "z"])
    measured["interpolated"] = False
    cross = _centreline_correction(cross, spacing, tracker.d_mm)
    tracks, quality = close_gaps(cross[cross.filament >= 0], blank)
    tracks["residual"] = np.array([tracker.filament_residual.get((int(f), int(z)), np.nan)
                                   for f, z in zip(tracks.filament, tracks.z)], float)
    by_filament = tracks.groupby("filament").residual
    quality["residual_median"] = quality.filament.map(by_filament.median()).to_numpy(float)
    quality["residual_max"] = quality.filament.map(by_filament.max()).to_numpy(float)
    slices = pd.DataFrame(tracker.slice_quality, columns=SLICE_MEASURED).sort_values("z", ignore_index=True)
    slices = _with_blank(slices, blank, quality, found, flags)
    for z0, z1 in excluded:
        found.append(f"slices {z0}-{z1} show a clamp and were left out of tracking")
    if tracker.unexplained_slices:
        found.append(f"{tracker.unexplained_slices} slices hold blobs that no filament explains "
                     f"(more objects than {n_filaments} filaments, or specks); they are kept with filament = -1")
        flags.append("unexplained_blobs")
    for a, b, z0, z1 in repaired:
        found.append(f"filaments {a} and {b} had exchanged identities in slices {z0}-{z1}, where their sections "
                     f"lay merged side by side; their straight fan-outs beyond tell them apart, and their rows "
                     f"beyond were exchanged back")
    if runs:
        found.append("pairs of long, nearly parallel oblique sections merged side by side, where the identities "
                     "rest on the motion's prediction: " + ", ".join(f"filaments {a} and {b} in slices {z0}-{z1}"
                                                                     for a, b, z0, z1 in runs))
    crowded = _crowded_runs(measured, d_px)
    if crowded:
        found.append(f"pairs of tracked centres closer than {_MIN_SEPARATION} diameters (two filaments' sections "
                     "overlapping by more than the fit allows: one track may follow the other's filament): "
                     + ", ".join(f"filaments {a} and {b} in slices {z0}-{z1}" for a, b, z0, z1 in crowded))
    if runs or crowded:
        flags.append("identities_uncertain")
    clamped = np.zeros(nz, bool)
    for z0, z1 in excluded:
        clamped[z0:z1 + 1] = True
    clamped[blank] = True
    open_slices = np.flatnonzero(~clamped)  # where a filament must be tracked (a pass may stop short of it)
    quality = track_ends(quality, tracks, (int(open_slices[0]), int(open_slices[-1])), excluded, (ny, nx), d_px,
                          blank)
    poor = quality[quality.coverage < 0.95]
    if len(poor):
        flags.append("filaments_lost")
        found.append("filaments detected in less than 95% of the slices where they must be (tracked slices, "
                     "in the field of view): " + ", ".join(f"{int(r.filament)} ({100 * r.coverage:.0f}%)"
                                                           for r in poor.itertuples()))
    slices["poor_fit"] = poor_fit_runs(slices)
    bad = slices[slices.poor_fit & ~slices.blank]  # blank slices have their own finding (_with_blank)
    if len(bad):
        flags.append("model_residual")
        found.append(f"the tracked sections do not explain {len(bad)} slices ({slice_ranges(bad.z.to_numpy())}; "
                     f"residual up to {bad.residual.max():.1f} noise deviations, up to "
                     f"{bad.unexplained.max():.1f} sections' worth of filament uncovered, up to "
                     f"{int(bad.unsupported.max())} sections off the filaments): filaments may be lost, "
                     f"doubled or misplaced there, or their sections' shapes poorly modelled; see slices.csv")
    if len(quality) < n_filaments:
        flags.append("filaments_missing")
        found.append(f"{n_filaments - len(quality)} of {n_filaments} filaments were never found")
    lost = quality[(quality.end_low == "lost") | (quality.end_high == "lost")]
    if len(lost) or len(quality) < n_filaments:
        flags.append("tracks_incomplete")
        found.append("tracks end inside the image, away from a clamp and the volume's ends (the filament was "
                     "lost there): " + (", ".join(
                         f"{int(r.filament)} (slices {int(r.z_first)}-{int(r.z_last)})" for r in lost.itertuples())
                         or "none, but filaments are missing"))
    return TrackingResult(cross_sections=cross, tracks=tracks, quality=quality, n_filaments=n_filaments,
                          start_slice=start_z, excluded=tuple(excluded), blank=slice_runs(blank), plan=plan,
                          warnings=tuple(found),
                          flags=tuple(flags), slices=slices, worst_slice=tracker.worst_slice,
                          scan_kind=_scan_kind(tracker, quality, excluded),
                          uncertain_identities=tuple((int(a), int(b), int(z0), int(z1))
                                                     for a, b, z0, z1 in (*runs, *crowded)))


def _with_blank(slices, blank, quality, found, flags) -> pd.DataFrame:
    """The slice table with a row for every blank slice inside the tracks' span (nothing measured where
    filaments are: every section there unexplained, ``blank``), and the finding: flag ``blank_slices``, the
    ranges in the warnings; blank slices beyond the tracks (a reconstruction's padded ends) are only said."""
    slices = slices.assign(blank=False)
    if not len(blank) or not len(quality):
        return slices
    blank = np.asarray(blank, int)
    first, last = quality.z_first.to_numpy(), quality.z_last.to_numpy()
    spanning = ((first[None, :] < blank[:, None]) & (last[None, :] > blank[:, None])).sum(axis=1)
    inside = blank[spanning > 0]
    outside = blank[spanning == 0]
    if len(outside):
        found.append(f"slices {slice_ranges(outside)} are constant or empty beyond the tracks (a reconstruction's "
                     f"padded ends, or slices without filaments): left out of tracking, and of the planning "
                     f"where constant")
    if len(inside):
        flags.append("blank_slices")
        found.append(f"slices {slice_ranges(inside)} show nothing where the filaments are tracked on both sides (a "
                     f"dropout: constant, or no section in them): left out of tracking, the tracks hold no row "
                     f"there, and every measurement is taken from the measured slices; those slices count as "
                     f"unexplained")
        rows = pd.DataFrame({"z": inside, "n_sections": spanning[spanning > 0], "n_pixels": 0, "residual": np.nan,
                             "unexplained": spanning[spanning > 0].astype(float), "unsupported": 0, "blank": True})
        slices = pd.concat([slices, rows], ignore_index=True).sort_values("z", ignore_index=True)
    return slices.astype({"blank": bool})


def _scan_kind(tracker, quality, excluded) -> str:
    """What the volume shows (:attr:`TrackingResult.scan_kind`): a region of interest where the start had to be
    read from the bundle's common rotation (no slice near the ends shows the filaments apart), no clamp is in
    view and nine in ten track ends are the volume's (the bundle fills it from end to end); cropped where
    tracks leave through the image's sides; else the whole sample."""
    ends = np.concatenate([quality.end_low.to_numpy(str), quality.end_high.to_numpy(str)]) if len(quality) else \
        np.zeros(0, str)
    if tracker.rotation is not None and not excluded and len(ends) and np.mean(ends == "volume") >= 0.9:
        return "region of interest"
    return "cropped" if "left_field_of_view" in ends else "whole sample"


def _as_packing(volume, spacing, options, reason) -> TrackingResult:
    """:func:`ctbundle.track.track_packing` with ``reason`` first among its warnings."""
    from ._packing import track_packing

    if reason is not None:
        issue([reason], stacklevel=4)
    result = track_packing(volume, spacing, **options)
    return result if reason is None else replace(result, warnings=(reason,) + result.warnings)
