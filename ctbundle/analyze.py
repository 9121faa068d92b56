"""The whole job: segment, track and measure a volume, and write the results.

>>> from ctbundle import read_volume
>>> from ctbundle.analyze import analyze_volume, write_results
>>> vol = read_volume("sample_volumes/n16_theta720.tif")
>>> result = analyze_volume(vol.data, vol.voxel_size_mm, n_filaments=16)   # doctest: +SKIP
>>> result.bundle.R_g_mm, result.bundle.twist_rate_rad_per_mm                # doctest: +SKIP
>>> write_results(result, "results/n16")                                     # doctest: +SKIP
"""

from __future__ import annotations

import json
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from .measure import BundleMeasurement, measure_bundle
from .track import TrackingResult, track_volume

__all__ = ["AnalysisResult", "analyze_volume", "write_results", "write_tracking", "check_output", "FILAMENT_COLUMNS"]

# the per-filament table, filaments.csv
FILAMENT_COLUMNS = ["filament", "r_mm", "phi_deg", "phi_ellipse_deg", "alpha_deg", "alpha_low_deg", "alpha_high_deg",
                    "mean_position", "rms_deviation", "intensity_per_mm", "frequency_per_mm", "r_core_mm",
                    "eq2_residual_deg", "phi_predicted_deg", "alpha_predicted_deg"]


@dataclass(frozen=True)
class AnalysisResult:
    """Tracking and measurement of one volume; ``summary()`` gives the keys of ``summary.json``."""

    tracking: TrackingResult
    bundle: BundleMeasurement

    @property
    def warnings(self) -> tuple[str, ...]:
        return tuple(self.tracking.warnings) + tuple(self.bundle.warnings)

    @property
    def flags(self) -> tuple[str, ...]:
        return tuple(self.tracking.flags) + tuple(self.bundle.flags)

    def summary(self) -> dict:
        out = self.bundle.summary()
        out["warnings"], out["flags"] = list(self.warnings), list(self.flags)
        out["tracking"] = {"start_slice": int(self.tracking.start_slice),
                           "excluded_slices": [list(map(int, r)) for r in self.tracking.excluded],
                           "threshold": float(self.tracking.plan.threshold),
                           "diameter_px": float(self.tracking.plan.diameter_px)}
        return out

    def filaments_table(self):
        table = self.bundle.filaments.copy()
        for col in FILAMENT_COLUMNS:
            if col not in table:
                table[col] = float("nan")
        return table[FILAMENT_COLUMNS]


def analyze_volume(volume, voxel_size_mm, *, n_filaments: int | None = None, diameter_mm: float | None = None,
                   theta_deg: float | None = None, theta_c_deg: float | None = None,
                   clamp_radius_mm: float | None = None, threshold: float | None = None, denoise: str = "gaussian",
                   sigma_px: float = 1.0, workers: int | None = None, progress: bool = False) -> AnalysisResult:
    """Segment, track (:func:`ctbundle.track.track_volume`) and measure (:func:`ctbundle.measure.measure_bundle`)."""
    tracking = track_volume(volume, voxel_size_mm, n_filaments=n_filaments, diameter_mm=diameter_mm,
                            threshold=threshold, denoise=denoise, sigma_px=sigma_px, workers=workers,
                            progress=progress)
    d_mm = diameter_mm if diameter_mm is not None else tracking.plan.diameter_px * (
        float(voxel_size_mm[1]) * float(voxel_size_mm[2])) ** 0.5
    bundle = measure_bundle(tracking.tracks, voxel_size_mm, d_mm, cross_sections=tracking.cross_sections,
                            theta_deg=theta_deg, theta_c_deg=theta_c_deg, clamp_radius_mm=clamp_radius_mm)
    return AnalysisResult(tracking=tracking, bundle=bundle)


def check_output(out, force: bool = False) -> Path:
    """``out`` as a Path; a ValueError if it exists and is not an empty folder, unless ``force``."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not force:
        raise ValueError(f"{out}: exists and is not empty; use --force to overwrite")
    return out


def _write_folder(out, writers: dict, force: bool) -> Path:
    """Write files into a temporary folder beside ``out``; move it into place only when all are written."""
    out = check_output(out, force)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=out.name + ".", dir=out.parent))
    try:
        for name, write in writers.items():
            write(tmp / name)
        if out.exists():
            shutil.rmtree(out) if out.is_dir() else out.unlink()
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def write_tracking(result: TrackingResult, out, *, force: bool = False) -> Path:
    """``cross_sections.csv``, ``tracks.csv``, ``quality.csv`` in ``out`` (written whole or not at all)."""
    return _write_folder(out, {
        "cross_sections.csv": lambda p: result.cross_sections.to_csv(p, index=False, float_format="%.4f"),
        "tracks.csv": lambda p: result.tracks.to_csv(p, index=False, float_format="%.4f"),
        "quality.csv": lambda p: result.quality.to_csv(p, index=False, float_format="%.4f"),
    }, force)


def write_results(result: AnalysisResult, out, *, force: bool = False) -> Path:
    """The analysis files in ``out``: ``summary.json``, ``filaments.csv``, ``tracks.csv`` (with ``s_mm, r_mm,
    phi_deg, region``), ``cross_sections.csv``, ``quality.csv``, ``profiles.csv``, ``contacts.csv``;
    written to a temporary folder and moved into place only when complete."""
    b = result.bundle
    return _write_folder(out, {
        "cross_sections.csv": lambda p: result.tracking.cross_sections.to_csv(p, index=False, float_format="%.4f"),
        "tracks.csv": lambda p: b.tracks.to_csv(p, index=False, float_format="%.4f"),
        "quality.csv": lambda p: result.tracking.quality.to_csv(p, index=False, float_format="%.4f"),
        "profiles.csv": lambda p: b.profiles.to_csv(p, index=False, float_format="%.4f"),
        "contacts.csv": lambda p: b.contacts.to_csv(p, index=False, float_format="%.4f"),
        "filaments.csv": lambda p: result.filaments_table().to_csv(p, index=False, float_format="%.4f"),
        "summary.json": lambda p: p.write_text(json.dumps(result.summary(), indent=2) + "\n"),
    }, force)
