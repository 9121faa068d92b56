"""The simulation's cost: time per step for n = 2, 4, 8, 16 rods, against the same rods without contact.

    python scripts/bench_simulation.py [--elements 80] [--steps 1000] [--sweeps /tmp/ctbundle_sim]

Prints, per n, the wall time per integration step (the clamps, the load, the damping and the contact kernel
included) and its ratio to a baseline run in the same process: the same rods and clamps with the contact
kernel skipped (PyElastica's own share). With ``--sweeps DIR`` (the folders of scripts/compare_simulation.py)
it also prints each sweep's steps and the time they take at the measured rate: the cost of that sweep on an
otherwise idle machine.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import pandas as pd

import ctbundle as cb
from ctbundle.simulation import _rods
from ctbundle.simulation._sweep import _rod_setup


def per_step(n: int, elements: int, steps: int, contact: bool) -> float:
    apparatus = _rods.Apparatus(_rod_setup(cb.ModelParams.setup("bench", n, F_mu_N=0.0), elements))
    original = _rods._apply_contacts
    if not contact:
        _rods._apply_contacts = lambda apparatus, out: None
    try:
        apparatus.run(50)  # compiled and warm
        start = time.perf_counter()
        apparatus.run(steps)
        return (time.perf_counter() - start) / steps
    finally:
        _rods._apply_contacts = original


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--elements", type=int, default=80)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--sweeps", help="the sweeps' folders (n<N>/ each)")
    args = ap.parse_args()
    print(f"{'n':>3} {'ms/step':>8} {'no contact':>11} {'ratio':>6}")
    rates = {}
    for n in (2, 4, 8, 16):
        with_contact = per_step(n, args.elements, args.steps, True)
        without = per_step(n, args.elements, args.steps, False)
        rates[n] = with_contact
        print(f"{n:3d} {1e3 * with_contact:8.2f} {1e3 * without:11.2f} {with_contact / without:6.2f}")
    if args.sweeps:
        for n, rate in rates.items():
            path = Path(args.sweeps) / f"n{n}" / "simulation.csv"
            if not path.is_file():
                continue
            t = pd.read_csv(path)
            print(f"n = {n:2d}: {len(t)} angles to {t.theta_deg.max():g} deg, {int(t.steps.sum())} steps: "
                  f"{t.steps.sum() * rate / 60:.1f} min at {1e3 * rate:.2f} ms per step "
                  f"({int((~t.equilibrium).sum())} states held the full 10 s: "
                  f"{t.steps[~t.equilibrium].sum() * rate / 60:.1f} min of it)")


if __name__ == "__main__":
    main()
