"""Regenerate the phantom volumes shipped in ``sample_volumes/`` (and their README).

    python scripts/make_sample_volumes.py [--out sample_volumes] [--simulated-only]

The simulated sample (``simulated_n04/``, ``sim_n04_theta360.*``) comes from ``ctbundle.simulate``: four
Cosserat rods on the paper's optical apparatus twisted to 720 deg (about a minute on 2 cores), its state at
360 deg rendered by ``make_simulated_phantom``.

Every sample is reproducible from its seed: running this script again gives the
same bytes. The voxel size (0.23 mm) puts the 2.5 mm filaments at about 11
voxels across; each field of view covers the bundle and part of both fan-outs
(or the waist of the hyperboloid before contact), so every file stays a few MB.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ctbundle import ModelParams, PhantomParams, make_phantom, simulate, write_volume
from ctbundle.phantoms import make_simulated_phantom

BASE = PhantomParams(voxel_size_mm=0.23, psf_sigma_mm=0.1, cnr=8.0, dtype="uint8")

# name: (parameters, seed, what it is for)
SAMPLES = {
    "n02_theta720": (replace(BASE, n_filaments=2, theta_deg=720), 2, "ordered pair"),
    "n04_theta720": (replace(BASE, n_filaments=4, theta_deg=720, tilt_deg=1.0), 4, "ordered square ring, tilted axis"),
    "n08_theta720": (replace(BASE, n_filaments=8, theta_deg=720, migration_amplitude_mm=0.2,
                             tilt_deg=1.5, tilt_azimuth_deg=60), 8, "disordered, migrating, tilted"),
    "n16_theta720": (replace(BASE, n_filaments=16, theta_deg=720, migration_amplitude_mm=0.2,
                             tilt_deg=2.0, tilt_azimuth_deg=150, offset_mm=(0.8, -0.5), ring_amplitude=0.05),
                     16, "disordered, migrating, tilted, off-centre, ring artefacts"),
    "n16_theta120": (replace(BASE, n_filaments=16, theta_deg=120, fov_mm=(-15.0, 15.0)), 120,
                     "before contact: hyperboloid"),
}
FANOUT_IN_VIEW_MM = 8.0
# the simulated sample: n = 4 on the optical apparatus (no slider friction), 80 elements, every 30 deg to 720
SIMULATED = dict(params=ModelParams.setup("bench", 4, F_mu_N=0.0), theta_deg=np.arange(0.0, 721.0, 30.0),
                 elements=80, render_theta=360.0, seed=4)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=Path(__file__).resolve().parents[1] / "sample_volumes", type=Path)
    parser.add_argument("--simulated-only", action="store_true", help="only the simulated sample (and the README)")
    args = parser.parse_args(argv)
    args.out.mkdir(exist_ok=True)
    rows = []
    for name, (params, seed, purpose) in ({} if args.simulated_only else SAMPLES).items():
        start = time.perf_counter()
        if params.fov_mm is None:  # bundle plus the start of both fan-outs
            _, probe = make_phantom(params, rng=seed, fov_mm=(-0.5, 0.5), cnr=None, psf_sigma_mm=None)
            half = min(probe.bundle_length_mm / 2 + FANOUT_IN_VIEW_MM, probe.length_mm / 2)
            params = replace(params, fov_mm=(-half, half))
        volume, truth = make_phantom(params, rng=seed)
        path = write_volume(args.out / f"{name}.tif", volume, truth.voxel_size_mm, compression="zlib")
        truth.save(path)
        size_mb = path.stat().st_size / 1e6
        print(f"{name}: shape {truth.shape}, {size_mb:.1f} MB, {time.perf_counter() - start:.1f} s")
        rows.append((name, params, seed, purpose, truth, size_mb))
    if args.simulated_only:  # the README's table of the drawn samples from their truths
        from ctbundle.phantoms import PhantomTruth

        for name, (params, seed, purpose) in SAMPLES.items():
            path = args.out / f"{name}.tif"
            truth = PhantomTruth.load(path)
            rows.append((name, truth.params, seed, purpose, truth, path.stat().st_size / 1e6))
    simulated = _simulated_sample(args.out)
    (args.out / "README.md").write_text(_readme(rows) + "\n" + simulated)


def _simulated_sample(out: Path) -> str:
    """Simulate, render and describe the simulated sample (see the module docstring)."""
    start = time.perf_counter()
    folder = out / "simulated_n04"
    table = simulate(SIMULATED["params"], SIMULATED["theta_deg"], folder, elements=SIMULATED["elements"])
    theta = SIMULATED["render_theta"]
    _, probe = make_simulated_phantom(folder, theta, voxel_size_mm=0.5, cnr=None, psf_sigma_mm=None, rng=0)
    half = min(probe.bundle_length_mm / 2 + FANOUT_IN_VIEW_MM, probe.length_mm / 2 - 1)
    volume, truth = make_simulated_phantom(folder, theta, voxel_size_mm=0.23, z_range_mm=(-half, half),
                                           rng=SIMULATED["seed"])
    name = f"sim_n04_theta{theta:g}"
    path = write_volume(out / f"{name}.tif", volume, truth.voxel_size_mm, compression="zlib")
    truth.save(path)
    size_mb = path.stat().st_size / 1e6
    print(f"{name}: shape {truth.shape}, {size_mb:.1f} MB, {time.perf_counter() - start:.1f} s "
          f"(simulation and rendering)")
    row = table[table.theta_deg == theta].iloc[0]
    return "\n".join([
        "## A simulated sample",
        "",
        "`simulated_n04/` is a `ctbundle simulate` folder: four Cosserat rods (PyElastica) on the paper's optical",
        "apparatus (R_0 = 25 mm, L_f = 162 mm, d_0 = 2.6 mm, mu = 1.43 MPa, F_1 = 0.735 N, no slider friction),",
        f"{SIMULATED['elements']} elements each, twisted every 30 deg from 0 to 720 deg "
        f"({int(table.equilibrium.sum())} of {len(table)} states at rest;",
        "a state that is not would be flagged `equilibrium = False` in `simulation.csv` and refused by",
        "`phantom --from-simulation`):",
        "`simulation.csv` (theta, torque, L, L_B, R_B, R_g, contacts, energies), `centrelines/theta_<deg>.csv`",
        "(each rod's nodes in mm, the twist axis along z, the turned clamp at z = 0) and `checkpoint.npz`",
        "(`ctbundle simulate --filaments 4 --theta 0:1080:30 --out sample_volumes/simulated_n04` goes on from",
        "720 deg).",
        "",
        f"`{name}.tif` is its state at {theta:g} deg rendered as a CT volume (`ctbundle phantom",
        f"--from-simulation sample_volumes/simulated_n04 --theta {theta:g}`; 0.23 mm voxels, contrast-to-noise 8,",
        "uint16, the bundle plus 8 mm of each fan-out), with its truth beside it (`.truth.json`: the",
        "simulation's L_B, R_g, R_min, R_max, Eq. (2)'s twist rate; `.truth.csv`: every filament's centre",
        "in every slice, with `s_mm, r_mm, inclination_deg, region`).",
        "",
        "| file | n | theta (deg) | L (mm) | L_B (mm) | Omega_B (rad/mm) | R_g (mm) | torque (N mm) | shape (z, y, x) | MB | seed |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
        f"| `{name}.tif` | 4 | {theta:g} | {row.L_mm:.2f} | {truth.bundle_length_mm:.2f} | "
        f"{truth.twist_rate_rad_per_mm:.4f} | {truth.R_g_mm:.3f} | {row.torque_Nmm:.2f} | {truth.shape} | "
        f"{size_mb:.1f} | {SIMULATED['seed']} |",
        ""])


def _readme(rows) -> str:
    lines = [
        "# Sample volumes",
        "",
        "Synthetic CT volumes of twisted filament bundles made by `scripts/make_sample_volumes.py` with",
        "`ctbundle.make_phantom` (regenerate them with `python scripts/make_sample_volumes.py`; the same",
        "seeds give the same bytes). Each `NAME.tif` is a zlib-compressed ImageJ hyperstack with its voxel",
        "size in mm; `NAME.truth.json` holds the parameters and the true geometry (theta_c, L, L_B, Omega_B,",
        "R_g, per-filament r, phi, alpha), `NAME.truth.csv` the true centre of every filament in every slice",
        "(`filament, z, y, x` in voxels, and `s_mm, r_mm, inclination_deg, tilt_deg, tz, ty, tx, region`).",
        "",
        "Common to all: filament diameter d = 2.5 mm, clamp radius R_0 = 20 mm, filament length",
        "L_0 = 110 mm (the paper's X-ray apparatus), voxel size 0.23 mm (d is about 11 voxels), PSF sigma",
        "0.1 mm, contrast-to-noise ratio 8, uint8.",
        "",
        "| file | n | theta (deg) | theta_c (deg) | L (mm) | L_B (mm) | Omega_B (rad/mm) | R_g (mm) | tilt (deg) | migration (mm) | shape (z, y, x) | MB | seed | what |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, p, seed, purpose, t, size in rows:
        lines.append(
            f"| `{name}.tif` | {p.n_filaments} | {p.theta_deg:g} | {t.theta_c_deg:.1f} | {t.length_mm:.2f} | "
            f"{t.bundle_length_mm:.2f} | {t.twist_rate_rad_per_mm:.4f} | {t.R_g_mm:.3f} | {p.tilt_deg:g} | "
            f"{p.migration_amplitude_mm:g} | {t.shape} | {size:.1f} | {seed} | {purpose} |")
    lines += ["", "The field of view along the axis is the bundle plus 8 mm of each fan-out (the 120 deg volume:",
              "15 mm either side of the hyperboloid's waist). Ring artefacts in `n16_theta720` have a standard",
              "deviation of 5% of the contrast.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
