"""The whole job: segment, track and measure a volume, and write the results.

>>> import ctbundle as cb
>>> vol = cb.read_volume("sample_volumes/n16_theta720.tif")                 # doctest: +SKIP
>>> result = cb.analyze_volume(vol.data, vol.voxel_size_mm, n_filaments=16)  # doctest: +SKIP
>>> result.bundle.R_g_mm, result.bundle.twist_rate_rad_per_mm                # doctest: +SKIP
>>> cb.write_results(result, "results/n16")                                  # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import glob
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ._shared import strict_json as _json
from ._shared.columns import FILAMENT_COLUMNS
from .measure import BundleMeasurement, measure_bundle
from .model import ModelParams
from .model import MODEL_SKIPPED, THETA_C_FROM_MODEL, ModelComparison, compare_with_model
from .track import TrackingResult, track_volume

__all__ = ["AnalysisResult", "IncompleteTrackingError", "analyze_volume", "write_results",
           "write_tracking", "check_output", "FILAMENT_COLUMNS"]


class IncompleteTrackingError(ValueError):
    """Tracking lost filaments inside the image: a bundle measured from those tracks would be wrong.

    ``tracking`` holds the result, so that the tracks can still be written and looked at.
    """

    def __init__(self, tracking: TrackingResult):
        self.tracking = tracking
        q = tracking.quality
        lost = q[(q.end_low == "lost") | (q.end_high == "lost")]
        what = (f"{len(lost)} of {tracking.n_filaments} tracks end inside the image, away from a clamp"
                if len(lost) else f"only {len(q)} of {tracking.n_filaments} filaments were found")
        super().__init__(f"tracking is incomplete ({what}; flag tracks_incomplete): no bundle is measured from "
                         f"such tracks; give allow_incomplete=True (--allow-incomplete) to measure it anyway")


IncompleteTracking = IncompleteTrackingError  # its former name, kept so that scripts written for it still run


@dataclass(frozen=True)
class AnalysisResult:
    """Tracking and measurement of one volume; ``summary()`` gives the keys of ``summary.json``."""

    tracking: TrackingResult
    bundle: BundleMeasurement
    model: ModelComparison | None = None    # :func:`compare_with_model`, when the twist angle was given

    @property
    def warnings(self) -> tuple[str, ...]:
        return tuple(self.tracking.warnings) + tuple(self.bundle.warnings)

    @property
    def flags(self) -> tuple[str, ...]:
        return tuple(self.tracking.flags) + tuple(self.bundle.flags)

    def summary(self) -> dict:
        out = self.bundle.summary()
        out["model"] = self.model.summary() if self.model is not None else {"skipped": MODEL_SKIPPED}
        out["warnings"], out["flags"] = list(self.warnings), list(self.flags)
        sl = self.tracking.slices
        out["tracking"] = {"start_slice": int(self.tracking.start_slice),
                           "excluded_slices": [list(map(int, r)) for r in self.tracking.excluded],
                           "blank_slices": [list(map(int, r)) for r in self.tracking.blank],
                           "threshold": float(self.tracking.plan.threshold),
                           "diameter_px": float(self.tracking.plan.diameter_px),
                           "residual_median": float(sl.residual.median()) if len(sl) else None,
                           "poor_fit_slices": int(sl.poor_fit.sum()) if len(sl) else 0}
        return out

    def filaments_table(self):
        table = self.bundle.filaments.copy()
        for col in FILAMENT_COLUMNS:
            if col not in table:
                table[col] = float("nan")
        return table[FILAMENT_COLUMNS]


def analyze_volume(volume, voxel_size_mm, *, n_filaments: int | None = None, diameter_mm: float | None = None,
                   theta_deg: float | None = None, theta_c_deg: float | None = None,
                   clamp_radius_mm: float | None = None, setup: Literal["xray", "bench"] = "xray",
                   model_options: dict | None = None, threshold: float | None = None,
                   denoise: Literal["gaussian", "median", "none"] = "gaussian", sigma_px: float = 1.0,
                   workers: int | None = None, progress: bool = False,
                   allow_incomplete: bool = False) -> AnalysisResult:
    """Segment, track (:func:`ctbundle.track_volume`), measure (:func:`ctbundle.measure_bundle`)
    and, with ``theta_deg``, compare with the model (:func:`ctbundle.compare_with_model`).

    Parameters
    ----------
    volume : array-like (z, y, x)
        Read one slice at a time (a memory-mapped or lazy volume stays on disk).
    voxel_size_mm : (dz, dy, dx)
    n_filaments, diameter_mm, threshold, denoise, sigma_px, workers, progress
        As for :func:`ctbundle.track_volume`; without ``diameter_mm`` the measurement uses the
        diameter the tracking learned.
    theta_deg : float, optional
        The applied twist: with it the structure is compared with the model.
    theta_c_deg : float, optional
        The contact angle; default the model's (exact contact of the straight filaments).
    clamp_radius_mm : float, optional
        R_0: for the clamp distance L (the fan-outs extended to it), alpha_f's Eq. (9) and the torque.
    setup : str
        The model's apparatus (:data:`ctbundle.model.SETUPS`; the paper's X-ray apparatus by
        default), with ``clamp_radius_mm`` and ``model_options`` (keyword arguments of
        :class:`ctbundle.ModelParams`) over it, ``n`` the tracked filaments and ``d`` the measured
        diameter.
    allow_incomplete : bool
        Measure tracks that end inside the image too (else :class:`IncompleteTrackingError`).

    Returns
    -------
    AnalysisResult
        ``tracking``, ``bundle`` and ``model`` (None without ``theta_deg``); ``warnings`` and
        ``flags`` of both stages.

    Raises
    ------
    IncompleteTrackingError
        When tracking lost filaments inside the image (flag ``tracks_incomplete``), unless
        ``allow_incomplete``: the bundle's length, radii and twist from tracks that stop early would
        read as measurements. It holds the tracking, to be written and looked at.

    Examples
    --------
    >>> import ctbundle as cb
    >>> vol, truth = cb.make_phantom(n_filaments=2, theta_deg=720, voxel_size_mm=0.5, rng=1)
    >>> result = cb.analyze_volume(vol, truth.voxel_size_mm, n_filaments=2, diameter_mm=2.5, theta_deg=720)
    >>> abs(result.bundle.R_g_mm / truth.R_g_mm - 1) < 0.05, result.model.regime_measured
    (True, 'bundle')
    """
    tracking = track_volume(volume, voxel_size_mm, n_filaments=n_filaments, diameter_mm=diameter_mm,
                            threshold=threshold, denoise=denoise, sigma_px=sigma_px, workers=workers,
                            progress=progress)
    if tracking.mode == "packing":
        raise ValueError("the volume is a dense packing of fibres, not a bundle between clamps (see the warnings); "
                         "analyze measures bundles: track its fibres with `ctbundle track`")
    if "tracks_incomplete" in tracking.flags and not allow_incomplete:
        raise IncompleteTrackingError(tracking)
    d_mm = diameter_mm if diameter_mm is not None else tracking.plan.diameter_px * (
        float(voxel_size_mm[1]) * float(voxel_size_mm[2])) ** 0.5
    params = theta_c_source = None
    if theta_deg is not None:  # the apparatus, with the tracked count and the measured diameter
        options = dict(model_options or {})
        if clamp_radius_mm is not None:
            options["R_0_mm"] = float(clamp_radius_mm)
        options["d_mm"] = float(d_mm)
        params = ModelParams.setup(setup, max(int(tracking.tracks.filament.nunique()), 2), **options)
        theta_c_source = "given"
        if theta_c_deg is None:
            theta_c_deg, theta_c_source = math.degrees(params.theta_c()), THETA_C_FROM_MODEL
    bundle = measure_bundle(tracking.tracks, voxel_size_mm, d_mm, cross_sections=tracking.cross_sections,
                            theta_deg=theta_deg, theta_c_deg=theta_c_deg, clamp_radius_mm=clamp_radius_mm,
                            quality=tracking.quality, uncertain_identities=tracking.uncertain_identities)
    comparison = None
    if params is not None:
        comparison = compare_with_model(bundle, params, theta_deg, theta_c_deg, theta_c_source=theta_c_source)
    return AnalysisResult(tracking=tracking, bundle=bundle, model=comparison)


# every output folder ctbundle writes holds this file: ``--force`` replaces only such a folder (or an empty
# one), never a file or a folder of someone's other work
MARKER = ".ctbundle"


def check_output(out, force: bool = False) -> Path:
    """``out`` as a Path, if a run may write it: absent, an empty folder, or (with ``force``) a folder
    ctbundle wrote (it holds :data:`MARKER`); else a ValueError naming it and what to do."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: is a file, not an output folder; give another output folder (--out)")
    if out.exists() and any(out.iterdir()):
        if not force:
            raise ValueError(f"{out}: exists and is not empty; use force=True (--force) to overwrite")
        if not (out / MARKER).is_file():
            others = sorted(p.name for p in out.iterdir())
            raise ValueError(f"{out}: holds files ctbundle did not write ({', '.join(others[:3])}"
                             f"{', ...' if len(others) > 3 else ''}); force (--force) replaces only ctbundle's "
                             f"own output folders: give another output folder (--out)")
    return out


# a folder being written is "<name>.partial-<pid>.XXXXXXXX" beside its destination, until renamed into place
PARTIAL = ".partial-"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process
    return True


def remove_stale_partials(out: Path) -> None:
    """Folders ``<out>.partial-<pid>.*`` left by runs that died (their process is gone)."""
    for stale in out.parent.glob(f"{glob.escape(out.name)}{PARTIAL}*"):
        pid = stale.name[len(out.name) + len(PARTIAL):].split(".")[0]
        if stale.is_dir() and pid.isdigit() and not _pid_alive(int(pid)):
            shutil.rmtree(stale, ignore_errors=True)


@contextlib.contextmanager
def output_lock(out):
    """Hold ``<out>.lock`` (the process id) while a run computes and writes ``out``: a second run into the
    same place is refused while the first lives; a lock left by a run that died is taken over."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    lock = out.with_name(out.name + ".lock")
    for _ in range(3):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
            break
        except FileExistsError:
            try:
                pid = int(lock.read_text().strip() or 0)
            except (OSError, ValueError):
                pid = 0
            if pid and pid != os.getpid() and _pid_alive(pid):
                raise ValueError(f"{out}: another ctbundle run (process {pid}) is writing it; wait for it to "
                                 f"finish or choose another output folder (--out)") from None
            lock.unlink(missing_ok=True)  # left by a run that died
    else:
        raise ValueError(f"{out}: could not take the lock {lock}; remove it if no ctbundle run is writing {out}")
    try:
        os.write(fd, str(os.getpid()).encode())
    finally:
        os.close(fd)
    try:
        yield out
    finally:
        lock.unlink(missing_ok=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_folder(out, writers: dict, force: bool, finish=None) -> Path:
    """Write files into a temporary folder beside ``out`` (``<out>.partial-<pid>.XXXXXXXX``), then call
    ``finish(folder)`` (figures and report drawn from the files), and move it into place only when all is
    written: an output is complete or absent. Stale partial folders of dead runs are removed first; the
    folder gets the permissions the umask gives (a temporary folder is created private)."""
    from . import __version__

    out = check_output(out, force)
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(out)
    tmp = Path(tempfile.mkdtemp(prefix=f"{out.name}{PARTIAL}{os.getpid()}.", dir=out.parent))
    try:
        os.chmod(tmp, 0o777 & ~_umask())
        (tmp / MARKER).write_text(f"written by ctbundle {__version__}; a run with --force may replace this "
                                  f"folder\n")
        for name, write in writers.items():
            write(tmp / name)
        if finish is not None:
            finish(tmp)
        if out.exists():
            shutil.rmtree(out) if out.is_dir() else out.unlink()
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _worst_slice_writer(result: TrackingResult) -> dict:
    """``worst_slice.npz`` (see :attr:`TrackingResult.worst_slice`), where a slice was compared."""
    w = result.worst_slice
    if w is None:
        return {}
    return {"worst_slice.npz": lambda p: np.savez_compressed(p, z=w["z"], yx=w["yx"], data=w["data"],
                                                             model=w["model"], noise=w["noise"])}


def tracking_summary(result: TrackingResult) -> dict:
    """What ``tracking.json`` holds: the count, where tracking started, what it left out (clamps) and passed over
    (blank slices), the plan's threshold and diameter, and the tracking's warnings and flags."""
    return {"n_filaments": int(result.n_filaments), "mode": result.mode, "scan_kind": result.scan_kind,
            "start_slice": int(result.start_slice),
            "excluded_slices": [list(map(int, r)) for r in result.excluded],
            "blank_slices": [list(map(int, r)) for r in result.blank],
            "threshold": float(result.plan.threshold), "diameter_px": float(result.plan.diameter_px),
            "warnings": list(result.warnings), "flags": list(result.flags)}


def write_tracking(result: TrackingResult, out, *, force: bool = False, run: dict | None = None,
                   input_warnings=(), input_flags=(), extra: dict | None = None, voxel_size_mm=None) -> Path:
    """The tracking files in ``out``, written whole or not at all (as ``ctbundle track`` writes them).

    Parameters
    ----------
    result : TrackingResult
    out : str or Path
        The output folder: absent, empty, or (with ``force``) a folder ctbundle wrote.
    force : bool
        Replace such a folder.
    run : dict, optional
        The volume and the options of the run, for ``tracking.json``'s ``"run"``.
    input_warnings, input_flags : sequence of str
        What reading the volume found (:attr:`ctbundle.Volume.warnings`), first among the warnings.
    extra : dict, optional
        More file names and their writers (the labels).
    voxel_size_mm : (dz, dy, dx), optional
        Recorded in ``tracking.json``.

    Returns
    -------
    Path
        The folder, holding ``tracking.json`` (:func:`tracking_summary`), ``cross_sections.csv``,
        ``tracks.csv``, ``quality.csv``, ``slices.csv`` and ``worst_slice.npz`` (see
        :data:`ctbundle.TABLES` for the columns).

    Examples
    --------
    >>> import tempfile, pathlib, ctbundle as cb
    >>> vol, truth = cb.make_phantom(n_filaments=2, theta_deg=720, voxel_size_mm=0.5, rng=1)
    >>> out = cb.write_tracking(cb.track_volume(vol, truth.voxel_size_mm, n_filaments=2),
    ...                         pathlib.Path(tempfile.mkdtemp()) / "tracks")
    >>> sorted(p.name for p in out.iterdir())[:3]
    ['.ctbundle', 'cross_sections.csv', 'quality.csv']
    """
    summary = tracking_summary(result)
    if voxel_size_mm is not None:
        summary = {"voxel_size_mm": [float(v) for v in voxel_size_mm], **summary}
    summary["warnings"] = list(input_warnings) + summary["warnings"]
    summary["flags"] = list(dict.fromkeys(list(input_flags) + summary["flags"]))
    if run is not None:
        summary["run"] = run
    return write_folder(out, {
        "tracking.json": lambda p: p.write_text(_json.dumps(summary, indent=2) + "\n"),
        "cross_sections.csv": lambda p: result.cross_sections.to_csv(p, index=False, float_format="%.4f"),
        "tracks.csv": lambda p: result.tracks.to_csv(p, index=False, float_format="%.4f"),
        "quality.csv": lambda p: result.quality.to_csv(p, index=False, float_format="%.4f"),
        "slices.csv": lambda p: result.slices.to_csv(p, index=False, float_format="%.4f"),
        **_worst_slice_writer(result),
        **(extra or {}),
    }, force)


def write_results(result: AnalysisResult, out, *, force: bool = False, run: dict | None = None,
                  input_warnings=(), input_flags=(), finish=None, extra: dict | None = None) -> Path:
    """The analysis files in ``out``, written to a temporary folder and moved into place only when complete.

    Parameters
    ----------
    result : AnalysisResult
    out : str or Path
        The output folder: absent, empty, or (with ``force``) a folder ctbundle wrote.
    force : bool
        Replace such a folder.
    run : dict, optional
        The volume's path and the options, for ``summary.json``'s ``"run"``.
    input_warnings, input_flags : sequence of str
        What reading the volume and checking the options found (:attr:`ctbundle.Volume.warnings`);
        they join the summary's own, first.
    finish : callable, optional
        ``finish(folder)`` draws into the temporary folder before it is moved into place (figures,
        renderings, report: see :func:`write_folder`).
    extra : dict, optional
        More file names and their writers (the labels).

    Returns
    -------
    Path
        The folder, holding ``summary.json``, ``filaments.csv``, ``tracks.csv`` (with ``s_mm, r_mm,
        phi_deg, region``), ``cross_sections.csv``, ``quality.csv``, ``slices.csv``,
        ``worst_slice.npz``, ``profiles.csv`` and ``contacts.csv`` (see :data:`ctbundle.TABLES`).

    Examples
    --------
    >>> import json, tempfile, pathlib, ctbundle as cb
    >>> vol, truth = cb.make_phantom(n_filaments=2, theta_deg=720, voxel_size_mm=0.5, rng=1)
    >>> result = cb.analyze_volume(vol, truth.voxel_size_mm, n_filaments=2, diameter_mm=2.5)
    >>> out = cb.write_results(result, pathlib.Path(tempfile.mkdtemp()) / "res")
    >>> json.loads((out / "summary.json").read_text())["n_filaments"]
    2
    """
    b = result.bundle
    summary = result.summary()
    summary["warnings"] = list(input_warnings) + summary["warnings"]
    summary["flags"] = list(dict.fromkeys(list(input_flags) + summary["flags"]))
    if run is not None:
        summary["run"] = run
    return write_folder(out, {
        "cross_sections.csv": lambda p: result.tracking.cross_sections.to_csv(p, index=False, float_format="%.4f"),
        "tracks.csv": lambda p: b.tracks.to_csv(p, index=False, float_format="%.4f"),
        "quality.csv": lambda p: result.tracking.quality.to_csv(p, index=False, float_format="%.4f"),
        "slices.csv": lambda p: result.tracking.slices.to_csv(p, index=False, float_format="%.4f"),
        "profiles.csv": lambda p: b.profiles.to_csv(p, index=False, float_format="%.4f"),
        "contacts.csv": lambda p: b.contacts.to_csv(p, index=False, float_format="%.4f"),
        "filaments.csv": lambda p: result.filaments_table().to_csv(p, index=False, float_format="%.4f"),
        **_worst_slice_writer(result.tracking),
        **(extra or {}),
        "summary.json": lambda p: p.write_text(_json.dumps(summary, indent=2) + "\n"),
    }, force, finish)
