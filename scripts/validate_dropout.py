"""Dropout slabs inside the bundle: measurements from the measured slices only.

    python scripts/validate_dropout.py [--processes 2] [--seed 2026] [--out docs/validation_dropout.csv]

Every bundled phantom of ``ctbundle.validation.bundle_cases`` (n = 2-16, aligned and tilted, migration), first
as made and then with one slab of 1, 3, 6, 10, 15 or 20 slices somewhere in its bundle region replaced by
what a detector dropout leaves: the background level (constant), zeros (constant, below the background) or
the background's noise alone (no section in it). Each is tracked with ``--filaments`` and ``--diameter``,
measured (``measure_bundle``) and scored against the truth (``ctbundle.validation.score_bundle``). Prints per
case the errors of R_g, R_max, phi, Ybar/D and L_B, whether the slab was recognised (``blank_slices``), and
the totals against ctbundle's tolerances (R_g and R_max 2%, phi 1 deg, migration 0.02, L_B 5%): a dropout
case counts as met where each number is within its tolerance or carries the flag that qualifies it
(``migration_incomplete`` for Ybar and D; ``blank_slices``, raised on every dropout, qualifies none: R_g,
R_max, phi and L_B must be within).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ctbundle.measure import measure_bundle  # noqa: E402
from ctbundle.phantoms import PhantomParams, make_phantom  # noqa: E402
from ctbundle.track import track_volume  # noqa: E402
from ctbundle.validation import bundle_cases, score_bundle  # noqa: E402

WIDTHS = (1, 3, 6, 10, 15, 20)
KINDS = ("background", "zeros", "noise")
TOLERANCES = {"R_g_err_rel": 0.02, "R_max_err_rel": 0.02, "phi_err_deg": 1.0, "migration_err": 0.02,
              "L_B_err_rel": 0.05}
QUALIFIED_BY = {"migration_err": "migration_incomplete"}  # the flag that says a number is not to be trusted


def _damaged(volume, kind, z0, width, rng):
    """``volume`` with slices z0 .. z0 + width - 1 replaced as a dropout of ``kind`` leaves them."""
    out = np.array(volume, dtype=np.float32)
    edge = np.concatenate([out[:, :4].ravel(), out[:, -4:].ravel()])  # the image's edge: background
    level, noise = float(np.median(edge)), float(np.std(edge))
    if kind == "background":
        out[z0:z0 + width] = level
    elif kind == "zeros":
        out[z0:z0 + width] = 0.0
    else:
        out[z0:z0 + width] = level + rng.normal(0.0, noise, out[z0:z0 + width].shape)
    return out


def _one(item):
    k, case, seed = item
    params = PhantomParams(voxel_size_mm=0.21, clamp_thickness_mm=2.0, cnr=8.0, tilt_azimuth_deg=35.0,
                           length_mm=80.0, **case)
    rng = np.random.default_rng(seed + k)
    rows = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        volume, truth = make_phantom(params, rng=seed + k)
        lo, hi = (int(np.ceil(v)) for v in truth.bundle_z_vox)
        slabs = [(None, 0)] + [(KINDS[j % 3], width) for j, width in enumerate(WIDTHS)]
        for kind, width in slabs:
            if kind is None:
                damaged, z0 = volume, -1
            else:
                z0 = int(rng.integers(lo, max(lo + 1, hi - width)))
                damaged = _damaged(volume, kind, z0, width, rng)
            t0 = time.perf_counter()
            try:
                result = track_volume(damaged, truth.voxel_size_mm, n_filaments=params.n_filaments,
                                      diameter_mm=params.diameter_mm, workers=1)
                m = measure_bundle(result.tracks, truth.voxel_size_mm, params.diameter_mm,
                                   cross_sections=result.cross_sections, quality=result.quality)
                score, flags, blank = score_bundle(m, truth), sorted(set(result.flags + m.flags)), result.blank
            except ValueError as error:
                score, flags, blank = {}, [f"refused: {error}"], ()
            rows.append({"case": k, "n_filaments": params.n_filaments, "theta_deg": params.theta_deg,
                         "tilt_deg": params.tilt_deg, "kind": kind or "none", "z0": z0, "width": width,
                         "bundle_z": f"{lo}-{hi}", **{key: score.get(key, np.nan) for key in TOLERANCES},
                         "recognised": ";".join(f"{a}-{b}" for a, b in blank), "flags": ",".join(flags),
                         "seconds": time.perf_counter() - t0})
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--out", type=Path, default=None, help="write the table as CSV")
    parser.add_argument("--scores", type=Path, default=None, help="score a table written before (no run)")
    args = parser.parse_args(argv)
    cases = [c for c in bundle_cases() if c["theta_deg"] > 180]
    items = [(k, case, args.seed) for k, case in enumerate(cases)]
    t0 = time.perf_counter()
    if args.scores is not None:
        table = pd.read_csv(args.scores, keep_default_na=False, na_values=[""])
    else:
        with ProcessPoolExecutor(args.processes) as pool:
            table = pd.DataFrame([row for rows in pool.map(_one, items) for row in rows])
    if args.out is not None:
        table.to_csv(args.out, index=False, float_format="%.5g")
    pd.set_option("display.width", 200)
    print(table.drop(columns=["flags"]).to_string(index=False, float_format=lambda v: f"{v:.4f}"))
    within = table.R_g_err_rel.notna().to_numpy().copy()
    met = within.copy()
    for key, tol in TOLERANCES.items():
        inside = ~(table[key] > tol).to_numpy()
        flagged = table["flags"].fillna("").str.contains(QUALIFIED_BY.get(key, "^$")).to_numpy() & (key in QUALIFIED_BY)
        within &= inside
        met &= inside | flagged
    table["within"], table["met"] = within, met
    drops = table[table.kind != "none"]
    recognised = (drops.recognised.fillna("") != "").mean()
    print(f"\nundamaged: {int(table[table.kind == 'none'].within.sum())}/{int((table.kind == 'none').sum())} within "
          f"every tolerance; dropouts: {int(drops.met.sum())}/{len(drops)} within or flagged "
          f"({int(drops.within.sum())} within every tolerance), slab recognised in {100 * recognised:.0f}%")
    for key, tol in TOLERANCES.items():
        flag = QUALIFIED_BY.get(key)
        unflagged = drops if flag is None else drops[~drops["flags"].fillna("").str.contains(flag)]
        print(f"  {key:14s} worst {drops[key].max():.4f} (tolerance {tol:g}), median {drops[key].median():.4f}"
              + (f"; worst without {flag}: {unflagged[key].max():.4f}" if flag else ""))
    for kind in KINDS:
        part = drops[drops.kind == kind]
        print(f"  {kind:10s} {int(part.met.sum())}/{len(part)}")
    print(f"{time.perf_counter() - t0:.0f} s in {args.processes} processes")
    return 0 if drops.met.all() else 1


if __name__ == "__main__":
    sys.exit(main())
