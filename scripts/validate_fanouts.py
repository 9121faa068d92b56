"""Accuracy of the fan-out inclinations alpha against phantom truth, and the outlier flag.

    python scripts/validate_fanouts.py [--cases 24] [--seed 2026] [--out docs/validation_fanouts.csv] [--fanouts F.csv]

Each fan-out's alpha (the mean local inclination over its region in view, ctbundle.measure._fanout) is
compared with the true filament's mean inclination to the true axis over the same slices: the paper
generator's own tangents (``inclination_deg``), or, for the tube generator (a phantom built a second
way), the inclination of its true centreline from finite differences of its centres. Cases: the five
shipped samples, then cases drawn from wide ranges of both generators (ctbundle.validation.draw_case:
n 2-32, theta 90-1800 deg, CNR 3-12, tilt 0-5 deg, migration, crops of 0.6-1.0), the paper's with
fan-outs pushed aside by 0-2.5 mm (curved: fanout_bend_mm) and, in a third of them, a field of view
that cuts the fan-outs. Prints per case: fan-outs measured, the largest and median error of alpha and
of the straight line's inclination, the error of alpha_f, the outliers flagged, and the unflagged
errors above 3 deg (silent misses); then the totals against ctbundle's targets (alpha within 1 deg of
the truth's mean inclination over the same region; no unflagged outlier).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ctbundle import PhantomTruth, analyze_volume, read_volume  # noqa: E402
from ctbundle.phantoms import tilt_rotation  # noqa: E402
from ctbundle.validation import draw_case, truth_fanout_alphas  # noqa: E402

SAMPLES = [("n02_theta720", 2), ("n04_theta720", 4), ("n08_theta720", 8), ("n16_theta120", 16), ("n16_theta720", 16)]


def _with_inclination(truth, kwargs):
    """The tube generator's true centres with ``inclination_deg``: the centreline's tangent (finite
    differences of the centres, mm) against the true axis."""
    if "inclination_deg" in truth.centres:
        return truth.centres
    dz, dy, dx = truth.voxel_size_mm
    axis = tilt_rotation(np.radians(kwargs.get("tilt_deg", 0.0)), np.radians(kwargs.get("tilt_azimuth_deg", 0.0))) \
        @ np.array([1.0, 0.0, 0.0])
    parts = []
    for _, g in truth.centres.sort_values(["filament", "z"]).groupby("filament"):
        p = np.column_stack([g.z * dz, g.y * dy, g.x * dx]).astype(float)
        t = np.gradient(p, axis=0)
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        parts.append(g.assign(inclination_deg=np.degrees(np.arccos(np.clip(np.abs(t @ axis), 0, 1)))))
    return pd.concat(parts)


def _line_errors(m, truth, table):
    """The straight line's inclination against the same truth, per fan-out."""
    fil = m.filaments.set_index("filament")
    return np.array([fil[f"alpha_{r.end}_line_deg"][r.filament] - r.true_deg for r in table.itertuples()])


def score(name, volume, voxel, n, truth, kwargs=None):
    """One case: its row of the table, and every fan-out scored (its error, the rows and length it was measured
    over, whether the case's tracking flagged identities_uncertain), None where nothing was measured."""
    truth = replace(truth, centres=_with_inclination(truth, kwargs or {}))
    start = time.perf_counter()
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        try:
            result = analyze_volume(volume, voxel, n_filaments=n, diameter_mm=2.5, allow_incomplete=True)
        except ValueError as exc:  # no bundle to measure (a packing, too few slices): said, not scored
            return dict(case=name, n=n, error=str(exc)[:60]), None
    m = result.bundle
    tc = truth.centres[truth.centres.z == m.central_z]
    mc = m.tracks[m.tracks.z == m.central_z]
    if not len(tc) or not len(mc):
        return dict(case=name, n=n, error="no truth at the central slice"), None
    dist = np.hypot(mc.y.to_numpy()[:, None] - tc.y.to_numpy()[None], mc.x.to_numpy()[:, None] - tc.x.to_numpy()[None])
    rows, cols = linear_sum_assignment(dist)
    ok = dist[rows, cols] < 5.0
    table = truth_fanout_alphas(m, truth, dict(zip(mc.filament.to_numpy()[rows[ok]], tc.filament.to_numpy()[cols[ok]])))
    table = table[np.isfinite(table.true_deg)]
    err = (table.alpha_deg - table.true_deg).abs()
    line = np.abs(_line_errors(m, truth, table))
    used = table[~table.outlier]
    alpha_f_err = used.alpha_deg.mean() - used.true_deg.mean() if len(used) else np.nan
    fanouts = table.assign(case=name, error_deg=table.alpha_deg - table.true_deg,
                           identities_uncertain="identities_uncertain" in result.tracking.flags)
    return dict(case=name, n=n, fanouts=len(table), of=2 * n, missing=sum(m.alpha_f_missing.values()),
                alpha_err_max=err.max() if len(err) else np.nan, alpha_err_median=err.median() if len(err) else np.nan,
                line_err_max=line.max() if len(line) else np.nan,
                alpha_f_err=abs(alpha_f_err),
                outliers=int(table.outlier.sum()), silent=int(((err > 3.0) & ~table.outlier).sum()),
                false_flags=int((table.outlier & (err <= 3.0)).sum()),
                curvature_max=np.nanmax(m.filaments[["fanout_low_curvature_per_mm", "fanout_high_curvature_per_mm"]]
                                        .to_numpy()) if len(table) else np.nan,
                seconds=time.perf_counter() - start, error=""), fanouts


def _show(row: dict) -> None:
    print(", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()
                    if v not in (None, "")), flush=True)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=24, help="random cases after the samples (24)")
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--out", help="write the table as CSV")
    parser.add_argument("--fanouts", help="write every fan-out scored (its error, rows, length, and whether its "
                                          "case's tracking flagged identities_uncertain) as CSV")
    args = parser.parse_args(argv)
    rows, tables = [], []
    for name, n in SAMPLES:
        path = ROOT / "sample_volumes" / f"{name}.tif"
        vol = read_volume(path)
        row, scored = score(name, vol.data, vol.voxel_size_mm, n, PhantomTruth.load(path))
        rows.append(row)
        tables.append(scored)
        _show(rows[-1])
    rng = np.random.default_rng(args.seed)
    for k in range(args.cases):
        case = draw_case(rng)
        kwargs = dict(case.kwargs)
        if case.generator == "paper":
            kwargs["fanout_bend_mm"] = round(float(rng.uniform(0.0, 2.5)), 2)
            if rng.random() < 1 / 3:  # the scan ends inside a fan-out, or the image's side cuts them
                kwargs["max_view_mm"] = round(float(rng.uniform(25.0, 45.0)), 1)
        case = type(case)(case.generator, tuple(sorted(kwargs.items())))
        volume, truth = case.make(rng=args.seed + k)
        row, scored = score(f"{case.generator}-{k}", volume, truth.voxel_size_mm, case.n_filaments, truth, kwargs)
        rows.append(row)
        tables.append(scored)
        rows[-1].update({key: kwargs.get(key) for key in ("theta_deg", "bundle_twist_deg", "fanout_bend_mm", "crop_fraction",
                                                           "max_view_mm", "cnr")})
        _show(rows[-1])
    table = pd.DataFrame(rows)
    with pd.option_context("display.width", 250, "display.max_columns", 30):
        print(table.round(3).to_string(index=False))
    good = table[table.error == ""]
    errs = good.alpha_err_max.dropna()
    print(f"\nfan-outs scored: {int(good.fanouts.sum())} in {len(good)} cases ({len(table) - len(good)} not measured)")
    print(f"alpha within 1 deg of the truth's mean inclination over the same region: worst case {errs.max():.3f} deg, "
          f"met in {int((errs <= 1.0).sum())} of {len(errs)} cases; median fan-out error "
          f"{good.alpha_err_median.median():.3f} deg; the straight line's worst {good.line_err_max.max():.3f} deg")
    print(f"alpha_f error: worst {good.alpha_f_err.max():.3f} deg, median {good.alpha_f_err.median():.3f} deg")
    print(f"outliers flagged {int(good.outliers.sum())} (of them within 3 deg of the truth: "
          f"{int(good.false_flags.sum())}); "
          f"unflagged errors above 3 deg: {int(good.silent.sum())}")
    tables = [t for t in tables if t is not None]
    fanouts = pd.concat(tables, ignore_index=True) if tables else pd.DataFrame()
    if args.fanouts:
        fanouts.to_csv(args.fanouts, index=False)
        print(f"wrote {args.fanouts}")
    if len(fanouts):
        kept = fanouts[~fanouts.outlier]
        off = kept.error_deg.abs() > 1.0
        print(f"fan-outs (outliers aside) off by more than 1 deg: {int(off.sum())} of {len(kept)}; of them in cases "
              f"whose tracking flagged identities_uncertain: {int((off & kept.identities_uncertain).sum())}; "
              f"median error over fewer than 10 rows {kept.error_deg.abs()[kept.rows < 10].median():.2f} deg, over "
              f"10 or more {kept.error_deg.abs()[kept.rows >= 10].median():.2f} deg")
    if args.out:
        table.to_csv(args.out, index=False)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
