"""The simulated apparatus against the paper's model: prints the numbers the README and the docs quote.

Runs (or goes on with: the sweeps are resumable) one quasi-static sweep per n into ``--out``: every 15 deg to
ten degrees before the exact straight-filament contact angle, every degree across it, every 5 deg to 300 deg
(the radial instability the paper reports near 194 deg for n = 16), then every 30 deg to ``--stop``. Then:

1. before contact, at ``--elements`` (80) and at ``--other-elements`` (40; a second sweep of the states before
   contact, every 15 deg to 2 deg before theta_c, into ``n<N>_e<K>``): the centrelines' distance from the hyperboloid's
   straight generators (/ R_0), and from the straight spans' beyond two bending lengths of the clamps; L
   against Eq. (5); the torque against Eq. (4) and against Eq. (4) with the clamps' bending layers and the
   filaments' own twist;
2. contact: theta_c where the surfaces meet, against the exact contact angle and Eq. (1);
3. the bundle at 720 deg: Eq. (2)'s fit tan(phi_i) = Omega r_i (R^2), Omega against (theta - theta_c) / L_B;
4. after contact: torque, R_B, R_g and R_min along theta (the radial instability);
5. cost: wall time per angle and for the sweep.

    python scripts/compare_simulation.py --filaments 2,4,8,16 --stop 1080 --out /tmp/ctbundle_sim
    python scripts/compare_simulation.py --filaments 4 --stop 360 --elements 40 --out /tmp/ctbundle_sim40

``--table CSV`` writes every state beside the model; ``--plot FILE`` draws L and torque against theta.
"""

from __future__ import annotations

import argparse
import math
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

import ctbundle as cb
from ctbundle.simulation import read_simulation
from ctbundle.simulation._compare import (beside_model, bending_length_mm, bundle_inclinations,
                                          generator_deviation, model_params)


def sweep_angles(params: cb.ModelParams, stop: float) -> np.ndarray:
    """The sweep's angles (see the module docstring)."""
    theta_c = math.degrees(params.theta_c())
    coarse = np.arange(0.0, theta_c - 10, 15.0)
    fine = np.arange(math.floor(theta_c) - 8, math.ceil(theta_c) + 9, 1.0)
    middle = np.arange(fine[-1] + 5, min(300.0, stop) + 0.1, 5.0)
    far = np.arange(330.0, stop + 0.1, 30.0)
    return np.unique(np.concatenate([coarse, fine, middle, far, [stop]]))


def run_other(n: int, args) -> Path:
    """The states before contact at ``--other-elements`` (how the resolution of the clamps' bending layers
    moves the comparison)."""
    params = cb.ModelParams.setup("bench", n, F_mu_N=0.0)
    out = Path(args.out) / f"n{n}_e{args.other_elements}"
    angles = np.arange(0.0, math.degrees(params.theta_c()) - 2, 15.0)
    start = time.perf_counter()
    cb.simulate(params, angles, out, elements=args.other_elements)
    print(f"n = {n:2d}: {len(angles)} states before contact at {args.other_elements} elements in {out}: "
          f"{time.perf_counter() - start:.0f} s this run")
    return out


def run(n: int, args) -> Path:
    params = cb.ModelParams.setup("bench", n, F_mu_N=0.0)
    out = Path(args.out) / f"n{n}"
    angles = sweep_angles(params, args.stop)
    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cb.simulate(params, angles, out, elements=args.elements, progress=args.progress)
    for w in caught:
        print(f"  n = {n}: {w.message}")
    print(f"n = {n:2d}: sweep of {len(angles)} angles to {args.stop:g} deg in {out}: "
          f"{time.perf_counter() - start:.0f} s this run")
    return out


def before_contact(n: int, sim, side) -> str:
    """Section 1's line for one sweep (its :func:`beside_model` table ``side``)."""
    p = model_params(sim)
    lb = bending_length_mm(p)
    pre = side[(side.theta_deg > 0) & (side.theta_deg <= side.attrs["theta_c_exact_deg"] - 2)]
    nodes = [sim.centrelines(t, allow_unconverged=True) for t in pre.theta_deg]
    dev = max(generator_deviation(x, p.R_0_mm) for x in nodes)
    inner = max(generator_deviation(x, p.R_0_mm, 2 * lb, lb) for x in nodes)
    return (f"  {n:2d}  {sim.meta['numerics']['elements']:8d}  {dev:10.4f}  {inner:18.4f}  "
            f"{pre.L_err_rel.abs().max():16.4f}  {pre.M_err_rel.min():+.3f} to {pre.M_err_rel.max():+.3f}     "
            f"{pre.M_clamped_err_rel.min():+.3f} to {pre.M_clamped_err_rel.max():+.3f}")


def report(folders: dict, args) -> None:
    tables, sims = [], {n: read_simulation(folder) for n, folder in folders.items()}
    print("\n1. before contact (states up to 2 deg before the exact contact angle)")
    print("   n  elements  dev/R_0: from the clamp points' lines, from the spans' (pivots l_b inside) beyond 2 l_b; "
          "max |L/Eq.5 - 1|; Eq.(4): torque/model - 1; with the clamps' layers and twist: - 1")
    for n, sim in sims.items():
        side = beside_model(sim)
        print(before_contact(n, sim, side))
        side.insert(0, "n", n)
        tables.append(side)
        other = Path(args.out) / f"n{n}_e{args.other_elements}"
        if (other / "simulation.csv").is_file():
            other_sim = read_simulation(other)
            print(before_contact(n, other_sim, beside_model(other_sim)))
    print("\n2. contact angle (deg)")
    print("   n  simulated  exact (straight filaments)  Eq.(1)  simulated/exact - 1")
    for side in tables:
        a = side.attrs
        print(f"  {int(side.n.iloc[0]):2d}  {a['theta_c_sim_deg']:9.2f}  {a['theta_c_exact_deg']:26.2f}  "
              f"{a['theta_c_eq1_deg']:6.2f}  {a['theta_c_sim_deg'] / a['theta_c_exact_deg'] - 1:+.4f}")
    print("\n3. the bundle: Eq. (2) tan(phi_i) = Omega r_i over the bundle's middle half")
    print("   n  theta  L_B_mm  R^2 (through 0, centred)  max|phi - Eq.2| deg  Omega fit  (theta - theta_c)/L_B  "
          "phi (deg)  r (mm)")
    for (n, sim), side in zip(sims.items(), tables):
        theta_c = side.attrs["theta_c_sim_deg"]
        for theta in (360.0, 720.0, 1080.0):
            row = sim.table[np.isclose(sim.table.theta_deg, theta)]
            if row.empty or not row.L_B_mm.iloc[0] > 0:
                continue
            nodes = sim.centrelines(theta, allow_unconverged=True)
            numbers = cb.simulation.state_numbers(nodes)
            fil, fit = bundle_inclinations(nodes, numbers["bundle_z_mm"])
            expected = math.radians(theta - theta_c) / numbers["L_B_mm"]
            flag = "" if bool(row.equilibrium.iloc[0]) else "  (not at rest)"
            print(f"  {n:2d}  {theta:5.0f}  {numbers['L_B_mm']:6.1f}  {fit['r2']:.3f}  {fit['r2_centred']:13.3f}  "
                  f"{fit['phi_residual_deg']:19.2f}  {fit['omega_rad_per_mm']:9.4f}  "
                  f"{expected:21.4f}  {fil.phi_deg.min():5.1f}-{fil.phi_deg.max():5.1f}  "
                  f"{fil.r_mm.min():5.2f}-{fil.r_mm.max():5.2f}{flag}")
    print("\n4. after contact: torque, R_B, R_g, R_min (every state from theta_c - 4 to 300 deg)")
    for side in tables:
        n = int(side.n.iloc[0])
        part = side[(side.theta_deg >= side.attrs["theta_c_exact_deg"] - 4) & (side.theta_deg <= 300)]
        cols = ["theta_deg", "equilibrium", "torque_Nmm", "L_mm", "L_B_mm", "R_B_mm", "R_g_mm", "contacts",
                "min_gap_mm"]
        print(f"  n = {n}")
        print(part[cols].round(3).to_string(index=False))
    print("\n5. cost (2 cores, PyElastica 1.0)")
    for n, sim in sims.items():
        t = sim.table
        print(f"  n = {n:2d}: {len(t)} angles to {t.theta_deg.max():g} deg, {t.wall_s.sum() / 60:.1f} min in all, "
              f"{t.wall_s.median():.1f} s per angle (median), {t.steps.sum()} steps, "
              f"{1e3 * t.wall_s.sum() / t.steps.sum():.2f} ms per step; {int((~t.equilibrium).sum())} not at rest")
    if args.table:
        pd.concat(tables).to_csv(args.table, index=False, float_format="%.6g")
        print(f"wrote {args.table}")
    if args.plot:
        from ctbundle.report import plot_simulation

        plot_simulation(tables, args.plot)
        print(f"wrote {args.plot}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--filaments", default="2,4,8,16", help="n, comma-separated")
    ap.add_argument("--stop", type=float, default=720.0, help="the sweep's last angle (deg)")
    ap.add_argument("--elements", type=int, default=80)
    ap.add_argument("--other-elements", type=int, default=40, help="elements of the second sweeps before contact")
    ap.add_argument("--out", default="/tmp/ctbundle_sim", help="the sweeps' folders (one per n; resumable)")
    ap.add_argument("--table", help="write every state beside the model (CSV)")
    ap.add_argument("--plot", help="draw L, torque and L_B against theta")
    ap.add_argument("--report-only", action="store_true", help="no simulating: report on the folders as they are")
    ap.add_argument("--progress", action="store_true")
    args = ap.parse_args()
    ns = [int(v) for v in args.filaments.split(",")]
    folders = {n: Path(args.out) / f"n{n}" for n in ns} if args.report_only else {n: run(n, args) for n in ns}
    if not args.report_only:
        for n in ns:
            run_other(n, args)
    report(folders, args)


if __name__ == "__main__":
    main()
