"""Scans of the bundle's middle (regions of interest): tracking with and without the diameter.

    python scripts/validate_roi.py [--processes 2] [--out docs/validation_roi.csv] [--quick | --fine]

The 40 cases of ``ctbundle.validation.roi_cases`` (n = 4, 8, 16, 24, 32 at 720-1800 deg, CNR 8 and 4,
soft contacts of 0 or 5% of d, both generators, the image 1.25 mm wider than the bundle, the middle
80% of L_B, tilt 3 deg, migration 0.25 mm; d = 12 px), then four at d = 40 px (0.0625 mm voxels, the
paper generator, n = 8 and 16 at CNR 8 and 4, 12 mm of the bundle's middle). Each is tracked with
``--diameter 2.5`` and without it (the diameter learned from the fused sections, ctbundle.track._diameter);
per case: recall, RMS, switches, complete tracks, the CNR band's verdict, the learned diameter's error,
and how far the tracks without the diameter lie from those with it (the RMS, 99th percentile and
largest distance between the two runs' centres of one true filament in one slice). Prints the totals
against ctbundle's targets:
at CNR >= 6 recall >= 0.995, RMS <= 0.4 px at d = 12 px (<= 0.01 d at d = 40 px), at CNR 3-6
recall >= 0.98, RMS <= 0.6 px; 0 switches and every track complete; the learned diameter within 3%.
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
from scipy.optimize import linear_sum_assignment

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ctbundle.track import track_volume  # noqa: E402
from ctbundle.validation import BAND_TARGETS, PhantomCase, roi_cases, score_tracks  # noqa: E402


def fine_cases() -> list[PhantomCase]:
    """d = 40 px: 0.0625 mm voxels, 12 mm of the bundle's middle, the paper generator."""
    out = []
    for n, cnr in ((8, 8.0), (16, 8.0), (8, 4.0), (16, 4.0)):
        kw = dict(n_filaments=n, theta_deg=720.0, max_inclination_deg=50.0, cnr=cnr, compression=0.05,
                  roi_margin_mm=1.25, voxel_size_mm=0.0625, fov_mm=(-6.0, 6.0), tilt_deg=3.0,
                  tilt_azimuth_deg=35.0, migration_amplitude_mm=0.25)
        out.append(PhantomCase("paper", tuple(sorted(kw.items()))))
    return out


def rms_target(band: str, d_px: float) -> float:
    """The RMS target in pixels: the band's at d = 12 px; at d = 40 px 0.01 d (CNR >= 6) and the low band's
    share of d (0.05 d) at CNR 3-6."""
    if d_px <= 20:
        return BAND_TARGETS[band]["rms_px"]
    return 0.01 * d_px if band == "high" else BAND_TARGETS["low"]["rms_px"] / 12.0 * d_px


def _matched(tracks, truth_centres):
    """The tracked centre of each true filament in each slice: (filament, z) -> (y, x), filaments matched to
    the truth by the most shared slices within half a diameter."""
    out = {}
    for z, part in tracks.groupby("z"):
        true = truth_centres[truth_centres.z == z]
        if not len(true):
            continue
        cost = np.hypot(true.y.to_numpy()[:, None] - part.y.to_numpy()[None], true.x.to_numpy()[:, None]
                        - part.x.to_numpy()[None])
        rows, cols = linear_sum_assignment(cost)
        for i, j in zip(rows, cols):
            out[int(true.filament.iloc[i]), int(z)] = (float(part.y.iloc[j]), float(part.x.iloc[j]))
    return out


def run_case(item) -> dict:
    k, case = item
    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    volume, truth = case.make(k)
    t1 = time.perf_counter()
    d_px = 2.5 / truth.voxel_size_mm[1]
    true = truth.centres_outside_clamps()
    row = {"case": k, "generator": case.generator, "n_filaments": case.n_filaments, "cnr": case.cnr,
           "compression": dict(case.kwargs)["compression"], "d_px": d_px, "shape": "x".join(map(str, volume.shape)),
           "phantom_s": t1 - t0}
    runs = {}
    for label, diameter in (("given", 2.5), ("learned", None)):
        t = time.perf_counter()
        try:
            result = track_volume(volume, truth.voxel_size_mm, n_filaments=case.n_filaments, diameter_mm=diameter)
        except ValueError as exc:
            row[f"{label}_flags"] = f"error: {exc}"
            continue
        score = score_tracks(result.tracks, true, d_px)
        band = "high" if case.cnr >= 6 else "low"
        target = BAND_TARGETS[band]
        rms_limit = rms_target(band, d_px)
        meets = (score["recall"] >= target["recall"] and score["rms_px"] <= rms_limit and score["switches"] == 0
                 and score["complete"] >= score["n_true_filaments"])
        row.update({f"{label}_{key}": score[key] for key in ("recall", "rms_px", "switches", "complete")})
        row[f"{label}_meets"] = bool(meets)
        row[f"{label}_flags"] = ",".join(result.flags)
        row[f"{label}_s"] = time.perf_counter() - t
        if label == "learned":
            row["diameter_err_rel"] = result.plan.diameter_px / d_px - 1.0
        runs[label] = _matched(result.tracks[~result.tracks.interpolated], true)
    if len(runs) == 2:
        shared = sorted(set(runs["given"]) & set(runs["learned"]))
        apart = np.array([np.hypot(runs["given"][key][0] - runs["learned"][key][0],
                                   runs["given"][key][1] - runs["learned"][key][1]) for key in shared])
        if len(apart):
            row["apart_rms_px"] = float(np.sqrt(np.mean(apart**2)))
            row["apart_p99_px"] = float(np.percentile(apart, 99))
            row["apart_max_px"] = float(apart.max())
        row["tracks_shared"] = len(shared) / max(len(runs["given"]), 1)
    return row


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="every fourth case of the d = 12 px grid, no d = 40 px")
    parser.add_argument("--fine", action="store_true", help="the d = 40 px cases alone")
    parser.add_argument("--out", help="write the table as CSV")
    args = parser.parse_args(argv)
    cases = roi_cases()
    items = list(enumerate(cases))
    if args.quick:
        items = items[::4]
    elif args.fine:
        items = [(len(cases) + j, c) for j, c in enumerate(fine_cases())]
    else:
        items += [(len(cases) + j, c) for j, c in enumerate(fine_cases())]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.processes) as pool:
        table = pd.DataFrame(list(pool.map(run_case, items)))
    cols = ["case", "generator", "n_filaments", "cnr", "compression", "d_px", "given_recall", "given_rms_px",
            "given_switches", "given_complete", "learned_rms_px", "learned_switches", "learned_complete",
            "diameter_err_rel", "apart_rms_px", "apart_p99_px", "apart_max_px", "tracks_shared", "given_s",
            "learned_s", "learned_flags"]
    with pd.option_context("display.width", 260, "display.max_rows", 200, "display.max_colwidth", 40):
        print(table[[c for c in cols if c in table]].round(4).to_string(index=False))
    for label in ("given", "learned"):
        for band, part in (("cnr >= 6", table[table.cnr >= 6]), ("cnr 3-6", table[table.cnr < 6])):
            print(f"{label:<8} diameter, {band}: {int(part[f'{label}_meets'].sum())} of {len(part)} cases meet "
                  f"their targets")
    err = table.diameter_err_rel.abs()
    print(f"learned diameter: worst {100 * err.max():.2f}% (target 3%), median {100 * err.median():.2f}%, "
          f"within 3% in {int((err <= 0.03).sum())} of {len(err)}")
    print(f"tracks without the diameter against with it: RMS of the centres' distance at most "
          f"{table.apart_rms_px.max():.3f} px (median {table.apart_rms_px.median():.3f}), 99th percentile at most "
          f"{table.apart_p99_px.max():.3f} px, largest {table.apart_max_px.max():.3f} px; shared slices "
          f"{100 * table.tracks_shared.min():.1f}% at least")
    print(f"time {time.perf_counter() - t0:.0f} s ({args.processes} processes)")
    if args.out:
        table.to_csv(args.out, index=False, float_format="%.5f")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
