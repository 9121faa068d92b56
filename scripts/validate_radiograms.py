"""Radiograms against their truth, on cases drawn at random from wide ranges, from both generators.

    python scripts/validate_radiograms.py [--cases K] [--seed S] [--out table.csv]

(1) K side views of straight filaments before contact built the second way
(``ctbundle.phantoms.straight_filament_radiogram``: exact line integrals, no voxels): n 2-16, R_0
12-30 mm, L 60-150 mm, d 1.5-3.5 mm, pixels of d/12 to d/5, tilts up to 3 deg, any phase, SNR 8-40,
theta up to where the waist is a diameter outside the ring's contact radius;
(2) K side views of ctbundle's voxel phantoms (``ctbundle.phantoms.phantom_radiogram``): n 2-16,
theta 30-1440 deg, pixels of d/10 to d/6, tilts up to 3 deg, migration up to 0.3 mm, SNR 10-40.

Prints per case the error of the waist (target 2 %) or L_B (target 5 %) and the flags, and counts
the silent misses: a number outside its target with no flag saying why; and the coverage of their error
bars (``waist_err_mm``, ``bundle_length_err_mm``): the share within 1 and 2 err of the truth (a normal: 68%
and 95%). ``--values`` writes each scored value with its error terms in the table format of
``scripts/validate_uncertainty.py``, whose ``fit --values`` fits their coefficients (seed 11 calibrates,
2026 checks).
"""

from __future__ import annotations

import argparse
import math
import time
import warnings

import numpy as np
import pandas as pd

from ctbundle.phantoms import PhantomParams
from ctbundle.phantoms import phantom_radiogram, straight_filament_radiogram
from ctbundle.radiogram import RADIOGRAM_UNCERTAINTY_FLAGS, measure_radiogram
from validate_uncertainty import coverage_table  # the same counting of the error bars' coverage

WAIST_TARGET, LENGTH_TARGET = 0.02, 0.05
# the flags an error bar raises (its 2 err over the target)
UNCERTAIN_FLAGS = set(RADIOGRAM_UNCERTAINTY_FLAGS)
# flags that say a number is uncertain (a silent miss is a miss without one of them or of UNCERTAIN_FLAGS)
WARNING_FLAGS = {"bundle_too_short", "bundle_ends_uncertain", "waist_not_measurable", "at_contact", "noisy_edges", "cut_by_image_edge", "waist_at_image_end",
                 "bundle_reaches_image_low", "bundle_reaches_image_high", "no_bundle_region"}


def straight_case(rng) -> dict:
    n = int(rng.integers(2, 17))
    d = float(rng.uniform(1.5, 3.5))
    R0 = float(rng.uniform(12, 30))
    ring = d / (2 * math.sin(math.pi / n))
    top = 2 * math.degrees(math.acos(min((ring + d) / R0, 1.0)))
    return dict(n=n, theta_deg=float(rng.uniform(10, top)), clamp_radius_mm=R0, length_mm=float(rng.uniform(60, 150)),
                diameter_mm=d, pixel_mm=d / float(rng.uniform(5, 12)), tilt_deg=float(rng.uniform(-3, 3)),
                phase_deg=float(rng.uniform(0, 360)), snr=float(rng.uniform(8, 40)))


def phantom_case(rng) -> dict:
    d = 2.5
    return dict(n=int(rng.integers(2, 17)), theta_deg=float(rng.uniform(30, 1440)), pixel_mm=d / float(rng.uniform(6, 10)),
                tilt_deg=float(rng.uniform(0, 3)), migration_mm=float(rng.uniform(0, 0.3)), snr=float(rng.uniform(10, 40)))


def score(m, truth) -> dict:
    flags = set(m.flags)
    if not truth["bundled"]:
        measured, true, sd, target = m.waist_mm, truth["waist_mm"], m.waist_err_mm, WAIST_TARGET
        quantity, key = "waist", "waist_mm"
    else:
        measured, true, sd, target = m.bundle_length_mm, truth["bundle_length_mm"], m.bundle_length_err_mm, LENGTH_TARGET
        quantity, key = "L_B", "radiogram_L_B_mm"
    err = measured / true - 1 if np.isfinite(measured) and true > 0 else np.nan
    meets = bool(np.isfinite(err) and abs(err) <= target)
    terms = m.error_terms[key].iloc[0]
    return {"quantity": quantity, "regime": m.regime, "error": err, "meets": meets,
            "flagged": bool(flags & (WARNING_FLAGS | UNCERTAIN_FLAGS)), "flags": ",".join(m.flags),
            "measured_mm": measured, "truth_mm": true, "err_mm": sd, "z": (measured - true) / sd,
            **{f"t_{t}": float(v) for t, v in terms.items()}, "_key": key}


def values_table(table: pd.DataFrame) -> pd.DataFrame:
    """The scored values in scripts/validate_uncertainty.py's table format (``quantity, key, measured, truth, err,
    flagged, t_<term>..., case, tracking_failed``), for its ``fit``."""
    ok = table[np.isfinite(table.get("measured_mm", pd.Series(dtype=float)))].copy()
    out = pd.DataFrame({"quantity": ok["_key"], "key": "0", "measured": ok.measured_mm, "truth": ok.truth_mm,
                        "err": ok.err_mm, "flagged": ok.flagged, "case": ok.generator + "-" + ok.case.astype(str),
                        "tracking_failed": False})
    return pd.concat([out, ok[[c for c in ok if c.startswith("t_")]]], axis=1)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=20, help="cases per generator (20)")
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--out", help="write the table (CSV)")
    parser.add_argument("--values", help="write the scored values with their error terms (CSV, for "
                                         "validate_uncertainty.py fit)")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    rows = []
    start = time.perf_counter()
    for k in range(args.cases):
        c = straight_case(rng)
        image, pixel, truth = straight_filament_radiogram(
            c["n"], c["theta_deg"], clamp_radius_mm=c["clamp_radius_mm"], length_mm=c["length_mm"],
            diameter_mm=c["diameter_mm"], pixel_mm=c["pixel_mm"], tilt_deg=c["tilt_deg"], phase_deg=c["phase_deg"],
            snr=c["snr"], rng=k)
        try:
            m = measure_radiogram(image, pixel, n_filaments=c["n"], diameter_mm=c["diameter_mm"],
                                  clamp_radius_mm=c["clamp_radius_mm"])
            rows.append({"generator": "straight", "case": k, **c, **score(m, truth)})
        except ValueError as exc:
            rows.append({"generator": "straight", "case": k, **c, "error": np.nan, "meets": False, "flagged": True,
                         "flags": f"refused: {exc}"})
    for k in range(args.cases):
        c = phantom_case(rng)
        params = PhantomParams(n_filaments=c["n"], theta_deg=c["theta_deg"], voxel_size_mm=c["pixel_mm"],
                               tilt_deg=c["tilt_deg"], migration_amplitude_mm=c["migration_mm"],
                               length_mm=None if c["theta_deg"] <= 180 else 80.0)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                image, pixel, truth = phantom_radiogram(params, rng=k, snr=c["snr"])
        except ValueError as exc:  # a geometry the phantom cannot build (drawn out of its range)
            print(f"phantom case {k}: not built ({exc})")
            continue
        try:
            m = measure_radiogram(image, pixel, n_filaments=c["n"], diameter_mm=2.5, clamp_radius_mm=20.0)
            rows.append({"generator": "voxel", "case": k, **c, **score(m, truth)})
        except ValueError as exc:
            rows.append({"generator": "voxel", "case": k, **c, "error": np.nan, "meets": False, "flagged": True,
                         "flags": f"refused: {exc}"})
    table = pd.DataFrame(rows)
    with pd.option_context("display.width", 220, "display.max_columns", 30):
        print(table.drop(columns=[c for c in table if c.startswith("t_") or c == "_key"]).round(3)
              .to_string(index=False))
    for gen, g in table.groupby("generator"):
        silent = g[~g.meets & ~g.flagged]
        print(f"{gen:<9} {int(g.meets.sum())} of {len(g)} within target; flagged {int(g.flagged.sum())}; "
              f"silent misses {len(silent)}" + (f" (cases {', '.join(str(c) for c in silent.case)})" if len(silent) else ""))
        for q, h in g.groupby("quantity"):
            ok = h[~h.flagged]
            print(f"          {q}: unflagged {len(ok)}, |error| median {ok.error.abs().median():.4f}, "
                  f"max {ok.error.abs().max():.4f}")
    values = values_table(table)
    for c in coverage_table(values).itertuples():
        print(f"{c.quantity:<17} error bars: {c.values} values, {c.within_1_err:.0%} within 1 err, "
              f"{c.within_2_err:.0%} within 2 err, median err {c.median_err:.3f} mm")
    print(f"time       {time.perf_counter() - start:.0f} s")
    if args.out:
        table.drop(columns="_key", errors="ignore").to_csv(args.out, index=False)
    if args.values:
        values.to_csv(args.values, index=False)


if __name__ == "__main__":
    main()
