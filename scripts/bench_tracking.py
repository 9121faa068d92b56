"""Speed and accuracy of segmentation + tracking on the 16-filament benchmark phantom.

    python scripts/bench_tracking.py [--workers N] [--tight]

In one process, on the tracking benchmark phantom (n = 16, 720 deg,
about 530 x 350 x 350 voxels, 2 deg tilt, slow migration, clamps), times

  (a) the floor any per-slice segmentation pays: a plain pass of Gaussian
      filter + threshold + label + centroid over every whole slice, and
  (b) ctbundle's segmentation + tracking (``track_volume``),

and prints the ratio b/a (target: b/a <= 2), the accuracy of (b) against the
phantom's truth, and the peak memory of (b) beyond the volume itself. It also times
(c) ``analyze`` without rendering, i.e. (b) plus every bundle measurement
(``measure_bundle``), and prints c/b (target: c/b <= 1.2).

``--tight`` times a tight bundle of the same size instead (target: b/a <= 3): the tube
generator's n = 16 turned by 940 deg inside the bundle (1080 deg applied), every filament touching
its neighbours in 3D, 524 x 351 x 351 voxels at 0.21 mm, CNR 8, a 2 deg tilt and 0.25 mm migration
(no clamps: c is not timed there).

``--roi`` times a scan of a tight bundle's middle (target: b/a <= 3): the tube generator's n = 16
turned by 940 deg, soft contacts pressed 5% of d into each other, the image 1.25 mm wider than the
bundle and the middle 80% of L_B long (no slice shows a filament apart), d = 12 px at 0.21 mm, CNR 8,
tilt 2 deg, migration 0.25 mm. ``--roi-fine`` the same kind of scan at a physicist's resolution (target:
at most 60 s on 2 cores and 2 GB of peak memory for about 150 Mvoxel): the paper generator's n = 24 at
1260 deg, d = 40 px at 0.0625 mm; its peak resident memory is read from the process (ru_maxrss) after the
tracking alone, in a fresh process.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc
import warnings

import numpy as np
from scipy import ndimage

from ctbundle.measure import measure_bundle
from ctbundle.phantoms import benchmark_params, make_phantom
from ctbundle.track import track_volume
from ctbundle.phantoms import make_tube_phantom
from ctbundle.validation import score_tracks


def baseline_pass(volume, threshold: float, sigma_px: float = 1.0) -> int:
    """Gaussian + threshold + label + centroid of every slice: returns the number of blobs found."""
    found = 0
    for k in range(volume.shape[0]):
        smooth = ndimage.gaussian_filter(np.asarray(volume[k], np.float32), sigma_px)
        labels, n = ndimage.label(smooth > threshold)
        if n:
            ndimage.center_of_mass(smooth, labels, range(1, n + 1))
        found += n
    return found


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=None, help="threads for the segmentation (all cores)")
    parser.add_argument("--repeat", type=int, default=3, help="timed runs of each; the best counts (3)")
    parser.add_argument("--tight", action="store_true", help="a tight 1080 deg bundle of the same size instead")
    parser.add_argument("--roi", action="store_true", help="a scan of a tight bundle's middle, d = 12 px")
    parser.add_argument("--roi-fine", action="store_true", help="a scan of a bundle's middle at d = 40 px")
    parser.add_argument("--track-file", nargs=2, metavar=("VOLUME", "TRUTH_CSV"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.track_file:
        return track_file(*args.track_file, args.workers)
    if args.tight:
        return tight(args)
    if args.roi:
        return roi(args)
    if args.roi_fine:
        return roi_fine(args)
    params = benchmark_params()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the migration presses some filaments together: known, and intended
        volume, truth = make_phantom(params, rng=0)
    print(f"phantom    {volume.shape} voxels, n={params.n_filaments}, theta={params.theta_deg:g} deg, "
          f"tilt {params.tilt_deg:g} deg, migration {params.migration_amplitude_mm:g} mm")

    # best of three runs each: single timings on this machine scatter by +-20%
    t_track, t_base, result = timed(volume, truth.voxel_size_mm, params.n_filaments, args.repeat, args.workers)

    t_measure = np.inf
    for _ in range(args.repeat):
        start = time.perf_counter()
        measure_bundle(result.tracks, truth.voxel_size_mm, params.diameter_mm, cross_sections=result.cross_sections,
                       theta_deg=params.theta_deg, theta_c_deg=truth.theta_c_deg,
                       clamp_radius_mm=params.clamp_radius_mm)
        t_measure = min(t_measure, time.perf_counter() - start)

    print_times(t_base, t_track, args.repeat, target=2)
    print(f"(c)        analyze = (b) + bundle measurements ({t_measure:.2f} s): c/b = "
          f"{(t_track + t_measure) / t_track:.2f}  (target <= 1.2)")
    d_px = params.diameter_mm / truth.voxel_size_mm[1]
    score = score_tracks(result.tracks, truth.centres_outside_clamps(), d_px)
    print(f"accuracy   recall {score['recall']:.4f}, RMS {score['rms_px']:.3f} px, purity {score['purity']:.4f}, "
          f"switches {score['switches']}, complete {score['complete']}/{params.n_filaments}; "
          f"clamp slices left out: {result.excluded}")

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tracemalloc.start()
        track_volume(volume, truth.voxel_size_mm, n_filaments=params.n_filaments, diameter_mm=params.diameter_mm,
                     workers=args.workers)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    print(f"memory     peak {peak / 2**20:.0f} MiB allocated by tracking (the volume itself: "
          f"{volume.nbytes / 2**20:.0f} MiB)")


def timed(volume, voxel_size_mm, n, repeat, workers):
    """Best of ``repeat`` runs of (b) tracking and (a) the baseline pass: (t_track, t_base, result)."""
    t_track, t_base = np.inf, np.inf
    for _ in range(repeat):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            start = time.perf_counter()
            result = track_volume(volume, voxel_size_mm, n_filaments=n, diameter_mm=2.5, workers=workers)
            t_track = min(t_track, time.perf_counter() - start)
        start = time.perf_counter()
        baseline_pass(volume, result.plan.threshold)
        t_base = min(t_base, time.perf_counter() - start)
    return t_track, t_base, result


def print_times(t_base, t_track, repeat, *, target) -> None:
    print(f"(a)        gaussian + threshold + label + centroid, every whole slice: {t_base:.2f} s "
          f"(best of {repeat})")
    print(f"(b)        ctbundle segmentation + tracking: {t_track:.2f} s (best of {repeat})")
    print(f"ratio      b/a = {t_track / t_base:.2f}  (target <= {target})")


def tight(args) -> None:
    _tube_bench(args, "tight bundle", "tilt 2 deg, migration 0.25 mm", z_range_mm=(-55.0, 55.0), fov_radius_mm=36.75)


def roi(args) -> None:
    _tube_bench(args, "scan of a tight bundle's middle", "soft contacts 5% of d, tilt 2 deg, migration 0.25 mm",
                compression=0.05, roi_margin_mm=1.25)


def _tube_bench(args, what, how, **view) -> None:
    """The tube generator's n = 16 turned by 940 deg inside the bundle, in the view ``view``: (a), (b), b/a
    (target 3) and the accuracy."""
    volume, truth = make_tube_phantom(n_filaments=16, bundle_twist_deg=940.0, cnr=8.0, tilt_deg=2.0, tilt_azimuth_deg=30.0,
                                      migration_amplitude_mm=0.25, rng=0, **view)
    print(f"phantom    {what} {volume.shape} voxels, n=16, 940 deg inside the bundle, {how}")
    t_track, t_base, result = timed(volume, truth.voxel_size_mm, 16, args.repeat, args.workers)
    print_times(t_base, t_track, args.repeat, target=3)
    score = score_tracks(result.tracks, truth.centres, 2.5 / truth.voxel_size_mm[1])
    print(f"accuracy   recall {score['recall']:.4f}, RMS {score['rms_px']:.3f} px, purity {score['purity']:.4f}, "
          f"switches {score['switches']}, complete {score['complete']}/16; scan {result.scan_kind}; "
          f"flags {', '.join(result.flags) or 'none'}")


def roi_fine(args) -> None:
    from ctbundle.io import write_volume

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        volume, truth = make_phantom(n_filaments=24, theta_deg=1260.0, max_inclination_deg=50.0, cnr=8.0,
                                     compression=0.05, roi_margin_mm=1.25, voxel_size_mm=0.0625, tilt_deg=2.0,
                                     tilt_azimuth_deg=30.0, migration_amplitude_mm=0.25, rng=0)
    print(f"phantom    scan of a bundle's middle at d = 40 px: {volume.shape} voxels "
          f"({volume.size / 1e6:.0f} Mvoxel), n=24, 1260 deg, soft contacts 5% of d")
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        path = write_volume(f"{folder}/roi_fine.tif", volume, truth.voxel_size_mm)  # uncompressed: memory-mapped
        truth.centres.to_csv(f"{folder}/truth.csv", index=False)
        del volume
        # tracked in a fresh process, so that its peak resident memory is the tracking's (the volume mapped)
        workers = [] if args.workers is None else ["--workers", str(args.workers)]
        subprocess.run([sys.executable, __file__, "--track-file", str(path), f"{folder}/truth.csv", *workers],
                       check=True)


def track_file(path, truth_csv, workers) -> None:
    """Track a memory-mapped volume of n = 24 at d = 40 px and print the time, the peak resident memory and the
    accuracy (``--roi-fine``'s child process)."""
    import resource

    import pandas as pd

    from ctbundle.io import read_volume

    volume = read_volume(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        start = time.perf_counter()
        result = track_volume(volume.data, volume.voxel_size_mm, n_filaments=24, diameter_mm=2.5, workers=workers)
        elapsed = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # kB -> GiB
    score = score_tracks(result.tracks, pd.read_csv(truth_csv), 2.5 / volume.voxel_size_mm[1])
    print(f"(b)        tracking {elapsed:.1f} s (target <= 60 s), peak resident memory {peak:.2f} GiB "
          f"(target <= 2 GB)")
    print(f"accuracy   recall {score['recall']:.4f}, RMS {score['rms_px']:.3f} px (target <= 0.4 px = 0.01 d), "
          f"switches {score['switches']}, complete {score['complete']}/24; scan {result.scan_kind}; "
          f"flags {', '.join(result.flags) or 'none'}")


if __name__ == "__main__":
    main()
