"""What ctbundle writes, as digests: to show that a change of structure changes no output.

    python scripts/snapshot_outputs.py OUT.json            # write the digests
    python scripts/snapshot_outputs.py OUT.json --compare  # compare with those written before (exit 1 on a change)

Digests (SHA-1) of: every CSV that ``ctbundle analyze --no-render`` writes for each shipped sample, and its
summary.json without ``run`` (the run record holds times and versions); a series of two scans and their side
views (series.csv and contact.csv without the ``seconds`` and ``path`` columns); the volumes and truth tables of
every generator at a fixed seed (the paper generator, the tube generator, the packing generator, a radiogram);
the degradations and frames each generator offers (FBP, rings, clamps, tilt, migration, soft contacts, cupping,
drift, regions of interest, crops), a radiogram built a second way and two radiograms measured; ``ctbundle
--help`` and each command's help. About two minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SAMPLES = {"n02_theta720": 2, "n04_theta720": 4, "n08_theta720": 8, "n16_theta720": 16, "n16_theta120": 16}
COMMANDS = ("info", "phantom", "track", "analyze", "render", "view", "radiogram", "series", "model", "validate")


def _sha(data: bytes) -> str:
    return hashlib.sha1(data).hexdigest()


def _cli(argv) -> tuple[int, str]:
    from ctbundle.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            rc = main([str(a) for a in argv])
        except SystemExit as exit_:
            rc = exit_.code
    return int(rc or 0), out.getvalue()


def _csv_without(path: Path, *columns: str) -> bytes:
    import pandas as pd

    table = pd.read_csv(path)
    return table.drop(columns=[c for c in table.columns if c in columns]).to_csv(index=False).encode()


def snapshot(work: Path) -> dict:
    digests = {}
    for name, n in SAMPLES.items():
        out = work / name
        rc, _ = _cli(["analyze", ROOT / "sample_volumes" / f"{name}.tif", "--filaments", n, "--no-render",
                      "--out", out])
        digests[f"{name}/rc"] = rc
        for path in sorted(out.glob("*.csv")):
            digests[f"{name}/{path.name}"] = _sha(path.read_bytes())
        summary = json.loads((out / "summary.json").read_text())
        summary.pop("run", None)
        digests[f"{name}/summary.json"] = _sha(json.dumps(summary, sort_keys=True).encode())

    from ctbundle.series import run_series
    from ctbundle.phantoms import make_phantom_series

    scans = work / "scans"
    manifest = make_phantom_series(scans, [(4, 120), (4, 720)], radiograms=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run_series(manifest, work / "series", workers=1)
    for name in ("series.csv", "contact.csv"):
        digests[f"series/{name}"] = _sha(_csv_without(work / "series" / name, "seconds", "path"))  # time, temp folder

    from ctbundle import make_phantom
    from ctbundle.phantoms import make_packing_phantom
    from ctbundle.phantoms import PhantomParams
    from ctbundle.phantoms import phantom_radiogram, straight_filament_radiogram
    from ctbundle.phantoms import make_tube_phantom

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        vol, truth = make_phantom(n_filaments=4, theta_deg=720.0, voxel_size_mm=0.4, rng=1)
        digests["phantom/paper"] = _sha(vol.tobytes() + truth.centres.to_csv().encode())
        vol, truth = make_tube_phantom(n_filaments=6, bundle_twist_deg=400.0, voxel_size_mm=0.4, rng=2)
        digests["phantom/tube"] = _sha(vol.tobytes() + truth.centres.to_csv().encode())
        vol, truth = make_packing_phantom(rng=3)
        digests["phantom/packing"] = _sha(np.asarray(vol).tobytes() + truth.to_csv().encode())  # a table
        image, pixel, side = phantom_radiogram(PhantomParams(n_filaments=4, theta_deg=720, voxel_size_mm=0.3), rng=0)
        digests["phantom/radiogram"] = _sha(np.asarray(image).tobytes() + repr(pixel).encode())
        # the degradations and frames each generator offers, one case each
        cases = {
            "paper_fbp_rings_clamps": dict(n_filaments=8, theta_deg=540.0, voxel_size_mm=0.5, fbp=True, ring_amplitude=0.2,
                                           clamp_thickness_mm=2.0, tilt_deg=4.0, offset_mm=(1.0, -2.0), n_angles=60),
            "paper_migration_soft": dict(n_filaments=6, theta_deg=900.0, voxel_size_mm=0.45, migration_amplitude_mm=0.3,
                                         compression=0.08, fanout_bend_mm=1.0, dtype="uint16", max_inclination_deg=40.0),
            "paper_roi": dict(n_filaments=5, theta_deg=720.0, voxel_size_mm=0.3, roi_margin_mm=1.0, ring_amplitude=0.1),
        }
        for name, kwargs in cases.items():
            vol, truth = make_phantom(rng=4, **kwargs)
            digests[f"phantom/{name}"] = _sha(vol.tobytes() + truth.centres.to_csv().encode()
                                              + truth.filaments.to_csv().encode())
        tubes = {
            "tube_degraded": dict(n_filaments=8, bundle_twist_deg=700.0, voxel_size_mm=0.4, cupping=0.2, drift=0.3,
                                  diameter_spread=0.05, compression=0.05, tilt_deg=3.0, tilt_azimuth_deg=30.0,
                                  migration_amplitude_mm=0.2, cnr=5.0),
            "tube_roi": dict(n_filaments=12, bundle_twist_deg=1100.0, voxel_size_mm=0.4, roi_margin_mm=1.0, cupping=0.1),
            "tube_cropped": dict(n_filaments=6, bundle_twist_deg=500.0, voxel_size_mm=0.5, crop_fraction=0.6,
                                 offset_mm=(0.5, 1.0)),
            "tube_fov": dict(n_filaments=12, bundle_twist_deg=200.0, voxel_size_mm=0.4, fov_radius_mm=4.0,
                             z_range_mm=(-8, 8)),
        }
        for name, kwargs in tubes.items():
            vol, truth = make_tube_phantom(rng=5, **kwargs)
            digests[f"phantom/{name}"] = _sha(vol.tobytes() + truth.centres.to_csv().encode()
                                              + repr((truth.radii_mm.tolist(), truth.min_separation_mm,
                                                      truth.fanout_gap_mm)).encode())
        vol, truth = make_packing_phantom(rng=6, psf_px=0.0, tilt_deg=10.0)
        digests["phantom/packing_sharp"] = _sha(np.asarray(vol).tobytes() + truth.to_csv().encode())
        image, pixel, side = straight_filament_radiogram(5, 120.0, tilt_deg=2.0, rng=7)
        digests["phantom/straight_radiogram"] = _sha(np.asarray(image).tobytes() + repr(side).encode())
        from ctbundle.radiogram import measure_radiogram

        for theta in (120.0, 720.0):
            image, pixel, _ = phantom_radiogram(PhantomParams(n_filaments=6, theta_deg=theta, voxel_size_mm=0.3), rng=8)
            m = measure_radiogram(image, pixel, n_filaments=6, diameter_mm=2.5, clamp_radius_mm=20.0)
            digests[f"radiogram/{theta:g}"] = _sha(json.dumps(m.summary(), sort_keys=True, default=str).encode()
                                                   + m.silhouette.to_csv().encode())

    digests["help"] = _sha(_cli(["--help"])[1].encode())
    for command in COMMANDS:
        digests[f"help/{command}"] = _sha(_cli([command, "--help"])[1].encode())
    return digests


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("path", type=Path, help="the digests' JSON file")
    parser.add_argument("--compare", action="store_true", help="compare with the digests in PATH")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as work:
        digests = snapshot(Path(work))
    if not args.compare:
        args.path.write_text(json.dumps(digests, indent=1) + "\n")
        print(f"{len(digests)} digests written to {args.path}")
        return 0
    before = json.loads(args.path.read_text())
    changed = sorted(k for k in set(before) | set(digests) if before.get(k) != digests.get(k))
    for key in changed:
        print(f"changed: {key}")
    print(f"{len(digests) - len(changed)} of {len(set(before) | set(digests))} outputs identical")
    return 1 if changed else 0


if __name__ == "__main__":
    sys.exit(main())
