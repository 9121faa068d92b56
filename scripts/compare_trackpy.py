"""ctbundle against trackpy on the same phantoms: accuracy and time side by side.

    pip install trackpy        # a benchmark-only dependency
    python scripts/compare_trackpy.py [--quick]

trackpy is the general-purpose tracker of the field: ``locate`` in every slice
(``batch``), then ``link`` through z. It is run with two settings: its
defaults for the filament size, and tuned (feature separation of half a
diameter, a longer memory and a search range that covers the fastest motion in
the bundle). ctbundle runs with ``n_filaments`` and ``diameter_mm`` given. Both
are scored by :func:`ctbundle.validation.score_tracks` against the phantom's
truth, in the same process; the time ratio is trackpy / ctbundle.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import pandas as pd

from ctbundle.phantoms import benchmark_params, make_phantom
from ctbundle.track import track_volume
from ctbundle.validation import score_tracks


def run_trackpy(volume, d_px: float, *, tuned: bool):
    import trackpy as tp

    tp.quiet()
    diameter = int(np.ceil(d_px)) | 1  # trackpy wants an odd integer
    kwargs = dict(diameter=diameter, invert=False)
    if tuned:
        kwargs.update(separation=max(3, int(d_px / 2)), minmass=0.5 * np.pi * (d_px / 2) ** 2 * 20)
    start = time.perf_counter()
    features = tp.batch(np.asarray(volume, np.float32), processes=1, **kwargs)
    features = features.rename(columns={"frame": "z"})
    search = 0.5 * d_px if tuned else 0.3 * d_px
    linked = tp.link(features.rename(columns={"z": "frame"}), search, memory=5 if tuned else 3,
                     adaptive_stop=1.0 if tuned else None)
    elapsed = time.perf_counter() - start
    tracks = linked.rename(columns={"frame": "z", "particle": "filament"})[["filament", "z", "y", "x"]]
    tracks["interpolated"] = False
    return tracks, elapsed


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a 120-slice part of the benchmark phantom")
    args = parser.parse_args(argv)
    params = benchmark_params(fov_mm=(-42.0, -17.0)) if args.quick else benchmark_params()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        volume, truth = make_phantom(params, rng=0)
    d_px = params.diameter_mm / truth.voxel_size_mm[1]
    centres = truth.centres_outside_clamps()
    print(f"phantom    {volume.shape} voxels, n={params.n_filaments}, theta={params.theta_deg:g} deg, "
          f"d = {d_px:.1f} voxels")
    rows = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        start = time.perf_counter()
        result = track_volume(volume, truth.voxel_size_mm, n_filaments=params.n_filaments,
                              diameter_mm=params.diameter_mm)
        t_ct = time.perf_counter() - start
    rows.append({"method": "ctbundle", "time_s": t_ct, **score_tracks(result.tracks, centres, d_px)})
    for tuned in (False, True):
        try:
            tracks, elapsed = run_trackpy(volume, d_px, tuned=tuned)
            score = score_tracks(tracks, centres, d_px)
        except Exception as exc:  # trackpy's linker can give up on dense subnets: that is a result too
            print(f"trackpy ({'tuned' if tuned else 'defaults'}) failed: {exc}")
            continue
        rows.append({"method": f"trackpy ({'tuned' if tuned else 'defaults'})", "time_s": elapsed, **score})
    table = pd.DataFrame(rows).drop(columns=["n_true_filaments"])
    table["time_vs_ctbundle"] = table.time_s / t_ct
    with pd.option_context("display.width", 200):
        print(table.round(3).to_string(index=False))


if __name__ == "__main__":
    main()
