"""A series of phantoms over n and theta, with their truth, side views and a manifest: the input of
``ctbundle series`` in the tests, the benchmarks and the sweep figures' validation."""

from __future__ import annotations

import warnings
from pathlib import Path

from .._shared import strict_json as _json
from ._paper import PhantomParams, make_phantom
from ._radiograms import phantom_radiogram

__all__ = ["SERIES_SCANS", "make_phantom_series"]


SERIES_SCANS = [(n, theta) for n in (4, 16) for theta in (60, 120, 180, 240, 360, 720, 1080)]


def make_phantom_series(folder, scans=SERIES_SCANS, *, voxel_size_mm: float = 0.3, cnr: float = 8.0,
                        tilt_deg: float = 1.0, clamp_radius_mm: float = 20.0, render: bool = False,
                        radiograms: bool = True, radiogram_snr: float = 20.0) -> Path:
    """A series of phantoms, one per (n, theta) of ``scans``, with their truth and a manifest, in ``folder``.

    Each scan ``n<n>_t<theta>.tif`` (ctbundle's paper generator, coarse voxels so that a series runs in
    minutes: d = 2.5 mm is 8 voxels at 0.3 mm) and its ``.truth.json`` / ``.truth.csv``; scans already
    there are kept (a cache). Before contact the whole hyperboloid is in view (clamp to clamp), after
    it 80 mm about the middle. With ``radiograms``, each scan's side view too
    (:func:`ctbundle.phantoms.phantom_radiogram`: the same geometry projected along y, noise
    d / ``radiogram_snr``), ``n<n>_t<theta>.radiogram.tif`` with its truth in ``.radiogram.json``,
    listed as the scan ``n<n>_t<theta>_side``. ``manifest.csv`` lists them with ``--theta``, the
    clamp radius, the radiograms' diameter (the phantoms' d) and, unless ``render``, ``no_render``.
    Returns the manifest's path.
    """
    from ..io import write_volume
    from ..radiogram import write_radiogram

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rows = ["path,filaments,theta_deg,clamp_radius_mm,no_render,label,kind,diameter"]
    no_render = "false" if render else "true"
    for n, theta in scans:
        name = f"n{n}_t{theta:g}"
        path = folder / f"{name}.tif"
        params = PhantomParams(n_filaments=n, theta_deg=float(theta), voxel_size_mm=voxel_size_mm, cnr=cnr,
                               tilt_deg=tilt_deg, clamp_radius_mm=clamp_radius_mm,
                               length_mm=None if theta <= 180 else 80.0)
        seed = n * 10000 + int(theta)
        if not (path.is_file() and (folder / f"{name}.truth.json").is_file()):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                volume, truth = make_phantom(params, rng=seed)
            write_volume(path, volume, truth.voxel_size_mm)
            truth.save(path)
        rows.append(f"{path.name},{n},{theta:g},{clamp_radius_mm:g},{no_render},{name},ct,")
        if radiograms:
            side = folder / f"{name}.radiogram.tif"
            facts = folder / f"{name}.radiogram.json"
            if not (side.is_file() and facts.is_file()):
                image, pixel, truth_side = phantom_radiogram(params, rng=seed, snr=radiogram_snr)
                write_radiogram(side, image, pixel)
                facts.write_text(_json.dumps(truth_side, indent=1) + "\n")
            rows.append(f"{side.name},{n},{theta:g},{clamp_radius_mm:g},{no_render},{name}_side,radiogram,"
                        f"{params.diameter_mm:g}")
    manifest = folder / "manifest.csv"
    manifest.write_text("\n".join(rows) + "\n")
    return manifest
