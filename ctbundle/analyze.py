"""The whole job: segment, track and measure a volume, and write the results.

>>> from ctbundle import read_volume
>>> from ctbundle.analyze import analyze_volume, write_results
>>> vol = read_volume("sample_volumes/n16_theta720.tif")
>>> result = analyze_volume(vol.data, vol.voxel_size_mm, n_filaments=16)   # doctest: +SKIP
>>> result.bundle.R_g_mm, result.bundle.twist_rate_rad_per_mm                # doctest: +SKIP
>>> write_results(result, "results/n16")                                     # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import glob
import math
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from . import _json
from . import model
from .columns import FILAMENT_COLUMNS
from .measure import BundleMeasurement, measure_bundle
from .model import ModelParams
from .track import TrackingResult, track_volume

__all__ = ["AnalysisResult", "IncompleteTracking", "analyze_volume", "compare_with_model", "write_results",
           "write_tracking", "check_output", "FILAMENT_COLUMNS"]


class IncompleteTracking(ValueError):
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
                         f"such tracks; give --allow-incomplete to measure it anyway")

# the per-filament table, filaments.csv

MODEL_SKIPPED = "give --theta (the applied twist) to compare with the model, and --clamp-radius for alpha_f and torque"


@dataclass(frozen=True)
class AnalysisResult:
    """Tracking and measurement of one volume; ``summary()`` gives the keys of ``summary.json``."""

    tracking: TrackingResult
    bundle: BundleMeasurement
    model: dict | None = None    # :func:`compare_with_model`, when the twist angle was given

    @property
    def warnings(self) -> tuple[str, ...]:
        return tuple(self.tracking.warnings) + tuple(self.bundle.warnings)

    @property
    def flags(self) -> tuple[str, ...]:
        return tuple(self.tracking.flags) + tuple(self.bundle.flags)

    def summary(self) -> dict:
        out = self.bundle.summary()
        out["model"] = self.model if self.model is not None else {"skipped": MODEL_SKIPPED}
        out["warnings"], out["flags"] = list(self.warnings), list(self.flags)
        sl = self.tracking.slices
        out["tracking"] = {"start_slice": int(self.tracking.start_slice),
                           "excluded_slices": [list(map(int, r)) for r in self.tracking.excluded],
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
                   clamp_radius_mm: float | None = None, setup: str = "xray", model_options: dict | None = None,
                   threshold: float | None = None, denoise: str = "gaussian", sigma_px: float = 1.0,
                   workers: int | None = None, progress: bool = False,
                   allow_incomplete: bool = False) -> AnalysisResult:
    """Segment, track (:func:`ctbundle.track.track_volume`), measure (:func:`ctbundle.measure.measure_bundle`)
    and, with ``theta_deg``, compare with the model (:func:`compare_with_model`).

    The model's apparatus is ``setup`` (:data:`ctbundle.model.SETUPS`; the paper's X-ray apparatus
    by default) with ``clamp_radius_mm`` and ``model_options`` (keyword arguments of
    :class:`ctbundle.model.ModelParams`) over it, ``n`` the tracked filaments and ``d`` the
    measured diameter. Without ``theta_c_deg`` the contact angle is the model's (exact contact
    of the straight filaments).

    Raises :class:`IncompleteTracking` when tracking lost filaments inside the image (flag
    ``tracks_incomplete``), unless ``allow_incomplete``: the bundle's length, radii and twist from
    tracks that stop early would read as measurements.
    """
    tracking = track_volume(volume, voxel_size_mm, n_filaments=n_filaments, diameter_mm=diameter_mm,
                            threshold=threshold, denoise=denoise, sigma_px=sigma_px, workers=workers,
                            progress=progress)
    if tracking.mode == "packing":
        raise ValueError("the volume is a dense packing of fibres, not a bundle between clamps (see the warnings); "
                         "analyze measures bundles: track its fibres with `ctbundle track`")
    if "tracks_incomplete" in tracking.flags and not allow_incomplete:
        raise IncompleteTracking(tracking)
    d_mm = diameter_mm if diameter_mm is not None else tracking.plan.diameter_px * (
        float(voxel_size_mm[1]) * float(voxel_size_mm[2])) ** 0.5
    params = theta_c_source = None
    if theta_deg is not None:
        options = dict(model_options or {})
        if clamp_radius_mm is not None:
            options["R_0_mm"] = float(clamp_radius_mm)
        options["d_mm"] = float(d_mm)
        params = ModelParams.setup(setup, max(int(tracking.tracks.filament.nunique()), 2), **options)
        theta_c_source = "given"
        if theta_c_deg is None:
            theta_c_deg, theta_c_source = math.degrees(params.theta_c()), "model (exact contact of straight filaments)"
    bundle = measure_bundle(tracking.tracks, voxel_size_mm, d_mm, cross_sections=tracking.cross_sections,
                            theta_deg=theta_deg, theta_c_deg=theta_c_deg, clamp_radius_mm=clamp_radius_mm)
    comparison = None
    if params is not None:
        comparison = compare_with_model(bundle, params, theta_deg, theta_c_deg)
        comparison["theta_c_source"] = theta_c_source
    return AnalysisResult(tracking=tracking, bundle=bundle, model=comparison)


def compare_with_model(bundle: BundleMeasurement, params: ModelParams, theta_deg: float,
                       theta_c_deg: float | None = None) -> dict:
    """The measured structure against the model: theta_c, Omega_B, alpha_f and the torque.

    * ``theta_c``: Eq. (1) and the exact straight-filament contact, with the measured diameter.
    * ``twist_rate``: measured Omega_B (Eq. (2) fit) against ``(theta - theta_c) / L_B`` with the
      measured L_B (``theta_c_deg``, else the exact model value).
    * ``alpha_f``: the measured mean fan-out inclination against Eq. (9) at each filament's entry
      radius with the measured clamp distance L and L_B (after contact), or against
      ``arctan(2 R_0 sin(theta/2) / L)`` (before contact; L measured, else Eq. (5)).
    * ``torque_Nmm``: Eq. (12) and its tight-bundle form Eq. (13) from the measured entry radii,
      L and L_B, with the tension ``F_1 + F_mu / n`` per filament (the paper adds the sliders'
      friction); before contact Eq. (4). L needs the clamp radius (the fan-outs are extended to it).

    Quantities that cannot be formed say why in ``notes``. Angles in degrees, torques in N mm.
    """
    theta = math.radians(theta_deg)
    eq1, exact = math.degrees(params.theta_c(exact=False)), math.degrees(params.theta_c())
    theta_c_deg = exact if theta_c_deg is None else float(theta_c_deg)
    notes = []
    out = {"parameters": asdict(params), "theta_deg": float(theta_deg),
           "theta_c_eq1_deg": eq1, "theta_c_exact_deg": exact, "theta_c_used_deg": theta_c_deg,
           "regime_predicted": "bundle" if theta_deg > theta_c_deg else "hyperboloid",
           "regime_measured": "hyperboloid" if bundle.bundle is None else "bundle"}
    if out["regime_predicted"] != out["regime_measured"]:
        notes.append(f"the model predicts the {out['regime_predicted']} regime at theta = {theta_deg:g} deg "
                     f"(theta_c = {theta_c_deg:.1f} deg) but the scan shows the {out['regime_measured']}")
    L = bundle.length_mm
    fil = bundle.filaments
    twist = alpha = torque = None
    if bundle.bundle is not None:
        L_B = bundle.bundle["length_mm"]
        predicted = math.radians(theta_deg - theta_c_deg) / L_B
        measured = bundle.twist_rate_rad_per_mm
        twist = {"measured_rad_per_mm": measured, "predicted_rad_per_mm": predicted,
                 "ratio": None if measured is None or predicted == 0 else measured / predicted}
        r_entry = fil.r_entry_mm.to_numpy(float)
        if L is None and bundle.alpha_f_deg is None:
            notes.append("alpha_f and torque after contact need the clamp distance L, from the fan-outs extended "
                         "to the clamps, and no fan-out is in view")
        elif L is None:
            notes.append("alpha_f and torque after contact need the clamp distance L: give --clamp-radius so that "
                         "the fan-outs can be extended to the clamps")
        elif L <= L_B:
            notes.append(f"the measured clamp distance L = {L:.1f} mm is not longer than L_B = {L_B:.1f} mm")
        elif not np.isfinite(r_entry).all():
            notes.append("some filaments have no entry radius (not tracked at a bundle end): no torque")
        else:
            tension = params.F_1_N + params.F_mu_N / params.n
            alpha = float(np.degrees(model.fanout_inclination_bundle(r_entry, params.R_0_mm, L, L_B)).mean())
            torque = {"eq12": model.torque_bundle(r_entry, tension, params.R_0_mm, L, L_B),
                      "eq13_tight": model.torque_bundle_tight(r_entry, tension, params.R_0_mm, L, L_B),
                      "tension_per_filament_N": tension, "clamp_distance_mm": L, "sum_r_entry_mm": float(r_entry.sum())}
    else:
        L_used = L if L is not None else model.hyperboloid_length(params.L_0_mm, params.R_0_mm, theta)
        alpha = math.degrees(math.atan(2 * params.R_0_mm * math.sin(theta / 2) / L_used))
        torque = {"eq4": float(model.torque_hyperboloid(theta, params.load_N, params.R_0_mm, params.L_0_mm)),
                  "clamp_distance_mm": float(L_used)}
        if L is None:
            notes.append(f"before contact L is the hyperboloid's, Eq. (5), with L_0 = {params.L_0_mm:.1f} mm")
    out["twist_rate"] = twist
    out["alpha_f_deg"] = {"measured": bundle.alpha_f_deg, "predicted": alpha}
    out["torque_Nmm"] = torque
    out["notes"] = notes
    return out


# every output folder ctbundle writes holds this file: ``--force`` replaces only such a folder (or an empty
# one), never a file or a folder of someone's other work
MARKER = ".ctbundle"


def check_output(out, force: bool = False) -> Path:
    """``out`` as a Path, if a run may write it: absent, an empty folder, or (with ``force``) a folder
    ctbundle wrote (it holds :data:`MARKER`); else a ValueError naming it and what to do."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: is a file, not an output folder; give another --out")
    if out.exists() and any(out.iterdir()):
        if not force:
            raise ValueError(f"{out}: exists and is not empty; use --force to overwrite")
        if not (out / MARKER).is_file():
            others = sorted(p.name for p in out.iterdir())
            raise ValueError(f"{out}: holds files ctbundle did not write ({', '.join(others[:3])}"
                             f"{', ...' if len(others) > 3 else ''}); --force replaces only ctbundle's own output "
                             f"folders: give another --out")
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


def _remove_stale_partials(out: Path) -> None:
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
                                 f"finish or choose another --out") from None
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


def _write_folder(out, writers: dict, force: bool, finish=None) -> Path:
    """Write files into a temporary folder beside ``out`` (``<out>.partial-<pid>.XXXXXXXX``), then call
    ``finish(folder)`` (figures and report drawn from the files), and move it into place only when all is
    written: an output is complete or absent. Stale partial folders of dead runs are removed first; the
    folder gets the permissions the umask gives (a temporary folder is created private)."""
    from . import __version__

    out = check_output(out, force)
    out.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_partials(out)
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
    """What ``tracking.json`` holds: the count, where tracking started, what it left out, the plan's
    threshold and diameter, and the tracking's warnings and flags."""
    return {"n_filaments": int(result.n_filaments), "mode": result.mode, "start_slice": int(result.start_slice),
            "excluded_slices": [list(map(int, r)) for r in result.excluded],
            "threshold": float(result.plan.threshold), "diameter_px": float(result.plan.diameter_px),
            "warnings": list(result.warnings), "flags": list(result.flags)}


def write_tracking(result: TrackingResult, out, *, force: bool = False, run: dict | None = None,
                   input_warnings=(), input_flags=(), extra: dict | None = None, voxel_size_mm=None) -> Path:
    """``tracking.json`` (:func:`tracking_summary`, with ``run`` and what reading the volume found),
    ``cross_sections.csv``, ``tracks.csv``, ``quality.csv``, ``slices.csv`` and ``worst_slice.npz`` in
    ``out`` (written whole or not at all); ``extra`` maps more file names to their writers (the labels);
    ``voxel_size_mm`` (dz, dy, dx) goes into ``tracking.json`` when given."""
    summary = tracking_summary(result)
    if voxel_size_mm is not None:
        summary = {"voxel_size_mm": [float(v) for v in voxel_size_mm], **summary}
    summary["warnings"] = list(input_warnings) + summary["warnings"]
    summary["flags"] = list(dict.fromkeys(list(input_flags) + summary["flags"]))
    if run is not None:
        summary["run"] = run
    return _write_folder(out, {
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
    """The analysis files in ``out``: ``summary.json``, ``filaments.csv``, ``tracks.csv`` (with ``s_mm, r_mm,
    phi_deg, region``), ``cross_sections.csv``, ``quality.csv``, ``slices.csv``, ``worst_slice.npz``,
    ``profiles.csv``, ``contacts.csv``;
    written to a temporary folder and moved into place only when complete. ``run`` (for example the
    volume's path and the options) goes into ``summary.json`` under ``"run"``; ``input_warnings`` and
    ``input_flags`` (what reading the volume and checking the options found: :attr:`ctbundle.io.Volume.warnings`)
    join the summary's own, first. ``finish(folder)`` draws into the temporary folder before it is
    moved into place (figures, renderings, report: see :func:`_write_folder`); ``extra`` maps more
    file names to their writers (the labels)."""
    b = result.bundle
    summary = result.summary()
    summary["warnings"] = list(input_warnings) + summary["warnings"]
    summary["flags"] = list(dict.fromkeys(list(input_flags) + summary["flags"]))
    if run is not None:
        summary["run"] = run
    return _write_folder(out, {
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
