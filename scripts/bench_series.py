"""Speed and accuracy of a series: the paper's sweep on phantoms, on Dask against one scan after another.

    python scripts/bench_series.py [--cache DIR] [--workers N] [--no-radiograms]

Generates (once, into the cache folder; default ``~/.cache/ctbundle/series_phantoms``) the validation
series of ``ctbundle.phantoms.make_phantom_series`` (n = 4 and 16; theta = 60, 120, 180, 240, 360, 720,
1080 deg; 0.3 mm voxels, d = 8 voxels, CNR 8, 1 deg tilt; and each one's radiogram, SNR 20), then in
one process times

  (a) every scan analysed one after the other as ``ctbundle analyze`` (or ``ctbundle radiogram``) does,
      with the series' own options, and
  (b) ``run_series`` on a local Dask cluster of ``--workers`` processes (default 2),

and prints b/a (target <= 0.6 on 2 cores); then the series table against each phantom's truth (R_g,
L_B, Omega_B, the ring or disordered state), the contact angle from the series against the
phantoms' own theta_c, and the radiograms' waist, L_B and R_B against the truth (targets: waist 2 %,
L_B 5 % where not flagged bundle_too_short).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from ctbundle.cli import main as ctbundle
from ctbundle.phantoms import PhantomTruth
from ctbundle.series import read_manifest, run_series
from ctbundle.phantoms import make_phantom_series


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", default=str(Path.home() / ".cache" / "ctbundle" / "series_phantoms"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=2, help="timed runs of each, interleaved; the best counts (2)")
    parser.add_argument("--no-radiograms", action="store_true", help="the CT scans only")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    manifest = make_phantom_series(args.cache, radiograms=not args.no_radiograms)
    print(f"phantoms   {args.cache} ({time.perf_counter() - start:.0f} s, generated once)")
    scans = read_manifest(manifest)
    # this machine's speed drifts by tens of per cent between minutes: (a) and (b) alternate, best of each
    t_one, t_series = [], []
    for k in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            start = time.perf_counter()
            for row in scans.itertuples():
                with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                    rc = ctbundle([row.command, row.path, *row.argv, "--out", str(tmp / "one" / row.label)])
                assert rc == 0, row.label
            t_one.append(time.perf_counter() - start)
            start = time.perf_counter()
            table = run_series(manifest, tmp / "series", workers=args.workers)
            t_series.append(time.perf_counter() - start)
            contact = pd.read_csv(tmp / "series" / "contact.csv")
    print(f"(a)        {len(scans)} scans one after the other: {min(t_one):.1f} s (runs: "
          f"{', '.join(f'{t:.1f}' for t in t_one)})")
    print(f"(b)        the series on {args.workers} Dask workers: {min(t_series):.1f} s (runs: "
          f"{', '.join(f'{t:.1f}' for t in t_series)})")
    print(f"ratio      b/a = {min(t_series) / min(t_one):.2f}  (target <= 0.6; per pair "
          f"{', '.join(f'{b / a:.2f}' for a, b in zip(t_one, t_series))})")

    rows, sides = [], []
    for row in table[table.source == "radiogram"].itertuples():
        truth = json.loads((Path(args.cache) / Path(row.path).name.replace(".tif", ".json")).read_text())
        nan = float("nan")
        short = "bundle_too_short" in str(row.flags)
        sides.append({"label": row.label, "regime": row.regime, "flags": row.flags if isinstance(row.flags, str) else "",
                      "waist_err": row.waist_mm / truth["waist_mm"] - 1 if truth["waist_mm"] is not None else nan,
                      "L_B_err": row.L_B_mm / truth["bundle_length_mm"] - 1 if truth["bundled"] else nan,
                      "R_B_err": row.R_B_mm / truth["bundle_radius_mm"] - 1 if truth["bundled"] else nan,
                      "alpha_err_deg": row.alpha_f_deg - truth["alpha_f_deg"] if not truth["bundled"] else nan,
                      "bundled": truth["bundled"], "short": short})
    for row in table[table.source != "radiogram"].itertuples():
        truth = PhantomTruth.load(Path(args.cache) / f"{row.label}.tif")
        state = "disordered" if truth.packing == "disordered" else "ring"
        rows.append({"label": row.label, "status": row.status, "R_g_err": row.R_g_mm / truth.R_g_mm - 1,
                     "L_B_err": (row.L_B_mm / truth.bundle_length_mm - 1) if truth.bundled else np.nan,
                     "omega_err": (row.omega_rad_per_mm / truth.twist_rate_rad_per_mm - 1) if truth.bundled
                     else np.nan, "touching": row.contact_slices > 0, "bundled": truth.bundled,
                     "state": row.packing_state, "state_truth": state, "theta_c_truth": truth.theta_c_deg})
    acc = pd.DataFrame(rows)
    with pd.option_context("display.width", 200):
        print(acc.round(4).to_string(index=False))
    print(f"R_g        worst {acc.R_g_err.abs().max():.4f} (target 0.02); L_B worst {acc.L_B_err.abs().max():.4f} "
          f"(0.05); Omega_B worst {acc.omega_err.abs().max():.4f} (0.02)")
    print(f"states     {int((acc.state == acc.state_truth).sum())} of {len(acc)} right; touching where the phantom "
          f"is past contact in {int((acc.touching == acc.bundled).sum())} of {len(acc)}")
    side = pd.DataFrame(sides)
    if len(side):
        with pd.option_context("display.width", 200):
            print(side.round(4).to_string(index=False))
        unflagged = side[side.bundled & ~side.short & (side.regime == "bundle")]
        print(f"radiograms waist worst {side.waist_err.abs().max():.4f} (target 0.02); L_B worst where not "
              f"flagged short {unflagged.L_B_err.abs().max():.4f} (0.05, {len(unflagged)} scans; flagged short: "
              f"{int(side.short.sum())}); R_B worst {side.R_B_err.abs().max():.4f}; generators' inclination "
              f"worst {side.alpha_err_deg.abs().max():.2f} deg")
    for c in contact.itertuples():
        true = acc[acc.label.str.startswith(f"n{c.n}_")].theta_c_truth.iloc[0]
        print(f"n = {c.n:<3}    theta_c from {c.scans_before_contact} scans before contact: {c.theta_c_deg:.2f} "
              f"+- {c.theta_c_err_deg:.2f} deg (scatter alone {c.theta_c_se_deg:.2f}), ring closing "
              f"{c.theta_c_ring_deg:.1f} deg (phantoms: {true:.2f}); "
              f"contact between {c.no_contact_last_deg:g} and {c.contact_first_deg:g} deg; ring up to "
              f"{c.ring_last_deg:g} deg, disordered from {c.disordered_first_deg:g} deg")


if __name__ == "__main__":
    main()
