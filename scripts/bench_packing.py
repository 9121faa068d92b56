"""Speed, memory and accuracy of the packing tracker (``ctbundle.track``) on a large fibre packing.

    python scripts/bench_packing.py [--size Z Y X] [--repeat R]

In one process, on a packing phantom (default 300 x 256 x 256 voxels, d = 6 voxels, CNR 3,
tilted 6 deg, about 1100 fibres per slice), times

  (a) a floor any detection along the fibres pays: one 3D Gaussian filter of the whole volume
      with the detection filter's sigmas (``scipy.ndimage.gaussian_filter``), and
  (b) ``track_packing`` with defaults (diameter learned),

and prints b/a, the peak memory of (b) beyond the volume (tracemalloc) and its accuracy against
the truth (``ctbundle.validation.score_packing``).
"""

from __future__ import annotations

import argparse
import time
import tracemalloc
import warnings

from scipy import ndimage

from ctbundle.track import track_packing
from ctbundle.track._packing import _smoothing
from ctbundle.phantoms import make_packing_phantom
from ctbundle.validation import score_packing


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, nargs=3, default=(300, 256, 256), metavar=("Z", "Y", "X"))
    parser.add_argument("--repeat", type=int, default=2, help="timed runs of each; the best counts (2)")
    args = parser.parse_args(argv)
    d = 6.0
    t0 = time.perf_counter()
    volume, truth = make_packing_phantom(rng=2026, shape=tuple(args.size), diameter_px=d, cnr=3.0, tilt_deg=6.0)
    print(f"phantom      {volume.shape}, {truth.filament.nunique()} fibres, "
          f"{truth.groupby('z').size().mean():.0f} per slice ({time.perf_counter() - t0:.1f} s)")
    sz, sxy = _smoothing(d)
    base = []
    for _ in range(args.repeat):
        t = time.perf_counter()
        ndimage.gaussian_filter(volume, (sz, sxy, sxy), truncate=3.0)
        base.append(time.perf_counter() - t)
    runs = []
    for k in range(args.repeat):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if k == 0:
                tracemalloc.start()
            t = time.perf_counter()
            result = track_packing(volume, (1.0, 1.0, 1.0))
            runs.append(time.perf_counter() - t)
            if k == 0:
                _, peak = tracemalloc.get_traced_memory()
                tracemalloc.stop()
    a, b = min(base), min(runs)
    print(f"(a) 3D Gaussian of the volume   {a:.2f} s")
    print(f"(b) track_packing               {b:.2f} s (the first run {runs[0]:.2f} s, traced)")
    print(f"b/a          {b / a:.2f}")
    print(f"memory       {peak / 2**20:.0f} MiB at peak beyond the {volume.nbytes / 2**20:.0f} MiB volume")
    s = score_packing(result.tracks, truth, volume.shape, d)
    print(f"accuracy     recall {s['recall']:.4f}, RMS {s['rms_px']:.3f} px, {s['switches']} switches, "
          f"{s['inside']:.3f} of {s['n_inside']} fibres inside followed end to end; diameter "
          f"{result.plan.diameter_px:.2f} px; residual {result.slices.residual.median():.2f}; flags "
          f"{', '.join(result.flags) or 'none'}")


if __name__ == "__main__":
    main()
