"""Time phantom generation for the 16-filament benchmark volume (about 530 x 350 x 350 voxels).

    python scripts/bench_phantom.py [--fbp-slices N]

Prints the time of each stage and, as a ratio in the same process, the cost
against one baseline pass over the same volume (a 3D Gaussian filter, the
floor any phantom with a point-spread function pays).
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import numpy as np
from scipy import ndimage

from ctbundle.phantoms import benchmark_params, make_phantom


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fbp-slices", type=int, default=20,
                        help="slices to time with the simulated acquisition (the full volume takes minutes)")
    args = parser.parse_args(argv)
    params = benchmark_params()

    start = time.perf_counter()
    volume, truth = make_phantom(params, rng=0)
    t_phantom = time.perf_counter() - start
    print(f"phantom    shape {volume.shape} ({volume.size / 1e6:.0f} Mvoxel), n={params.n_filaments}, "
          f"theta={params.theta_deg:g} deg: {t_phantom:.1f} s")

    start = time.perf_counter()
    ndimage.gaussian_filter(volume.astype(np.float32), 1.0)
    t_base = time.perf_counter() - start
    print(f"baseline   one 3D Gaussian filter of the same volume: {t_base:.1f} s")
    print(f"ratio      phantom / baseline = {t_phantom / t_base:.1f}")

    del volume
    tracemalloc.start()
    make_phantom(params, rng=0)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    print(f"memory     peak {peak / 2**20:.0f} MiB while generating ({truth.shape[0]} slices: a float32 working "
          f"volume plus the output)")

    if args.fbp_slices:
        half = args.fbp_slices * params.voxel_size[0] / 2
        start = time.perf_counter()
        slab, _ = make_phantom(params, rng=0, fov_mm=(-half, half), fbp=True, clamp_thickness_mm=0.0)
        t_fbp = (time.perf_counter() - start) / slab.shape[0]
        print(f"fbp        simulated acquisition: {t_fbp:.2f} s per slice "
              f"(about {t_fbp * truth.shape[0] / 60:.0f} min for the whole volume)")


if __name__ == "__main__":
    main()
