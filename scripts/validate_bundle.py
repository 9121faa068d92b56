"""Accuracy of the bundle measurements against phantom truth (ctbundle's measurement targets).

    python scripts/validate_bundle.py [--from-truth] [--out docs/validation_bundle.csv]

Generates the 13 phantoms of ``ctbundle.validation.bundle_cases`` (n = 2, 4, 8, 16; aligned, tilted
5 deg and off-centre, 3 deg at another twist; migration 0.25 mm; one hyperboloid), tracks them
(or, with ``--from-truth``, measures the exact centres, which isolates the measurement's own error),
measures the bundle and prints each error against its target, then the comparison with the model
(``ctbundle.validation.score_model_comparison``: Omega_B against (theta - theta_c)/L_B, the torque of
Eq. (12) against the truth's, alpha_f against Eq. (9)).
"""

from __future__ import annotations

import argparse

import pandas as pd

from ctbundle.validation import BUNDLE_TARGETS, run_bundle_validation


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--from-truth", action="store_true", help="measure the true centres instead of tracking")
    parser.add_argument("--out", help="write the table as CSV")
    args = parser.parse_args(argv)
    table = run_bundle_validation(from_truth=args.from_truth, progress=True)
    cols = ["case", "n_filaments", "theta_deg", "tilt_deg", "offset_mm", "migration", *BUNDLE_TARGETS, "contacts",
            "track_s", "measure_s"]
    with pd.option_context("display.width", 250, "display.max_columns", 30):
        print(table[cols].round(4).to_string(index=False))
    print("\nthe model comparison (the phantom's L_0, d and R_0 given to the model):")
    model_cols = ["case", "n_filaments", "theta_deg", "tilt_deg", "migration", "omega_model_ratio", "torque_err_rel",
                  "alpha_f_deg", "alpha_f_eq9_deg"]
    with pd.option_context("display.width", 250, "display.max_columns", 30):
        print(table[model_cols].round(4).to_string(index=False))
    for key, limit in BUNDLE_TARGETS.items():
        values = table[key].dropna()
        print(f"{key:<14} target <= {limit:<5g} worst {values.max():.4f}  met in {int((values <= limit).sum())} "
              f"of {len(values)} cases")
    print(f"measurement time: {table.measure_s.sum():.1f} s against {table.track_s.sum():.1f} s of tracking")
    if args.out:
        table.to_csv(args.out, index=False, float_format="%.5f")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
