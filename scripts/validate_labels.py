"""Label volumes against phantom truth: the shipped samples and cases drawn at random from both generators.

For each phantom: track it (the true n and d = 2.5 mm), label it slice by slice
(:func:`ctbundle.segment.iter_labels`) and score the labels against the truth's sections
(:func:`ctbundle.validation.score_labels`): agreement inside the cores of sections apart from the others
(ctbundle's target: >= 0.97), near another section, over whole sections, and the fractions of the cores
left unexplained or background. Prints one row per phantom, then the summary, the labelling time
as a ratio to the tracking time of the same volume, and the peak memory (tracemalloc) of writing the
labels of the n = 4 sample repeated 1, 4 and 16 times along z (flat in nz: labelling streams).

    python scripts/validate_labels.py [--random K] [--seed S]
"""

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import ctbundle  # noqa: E402
from ctbundle.segment import iter_labels  # noqa: E402
from ctbundle.phantoms import PhantomTruth  # noqa: E402
from ctbundle.track import track_volume  # noqa: E402
from ctbundle.validation import random_cases, score_labels  # noqa: E402

TARGET_APART = 0.97


def _score(name, volume, truth, n):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        result = track_volume(volume, truth.voxel_size_mm, n_filaments=n, diameter_mm=2.5)
        t1 = time.perf_counter()
        labels = np.stack(list(iter_labels(volume, result.tracks, result.plan, truth.voxel_size_mm)))
        t2 = time.perf_counter()
    return {"phantom": name, "n": n, "shape": "x".join(map(str, volume.shape)),
            **score_labels(labels, truth), "flags": ",".join(result.flags), "label_s": t2 - t1,
            "ratio_to_tracking": (t2 - t1) / (t1 - t0)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--random", type=int, default=12, help="random cases (12)")
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args(argv)
    rows = []
    for path in sorted((ROOT / "sample_volumes").glob("n*.tif")):
        vol = ctbundle.read_volume(path)
        truth = PhantomTruth.load(path)
        n = int(json.loads(path.with_suffix(".truth.json").read_text())["params"]["n_filaments"])
        rows.append(_score(path.stem, vol.data, truth, n))
    for k, case in enumerate(random_cases(args.random, seed=args.seed)):
        try:
            volume, truth = case.make(np.random.default_rng(args.seed * 1000 + k))
        except ValueError:
            continue
        rows.append(_score(f"random {k} ({case.generator})", volume, truth, case.n_filaments))
    table = pd.DataFrame(rows)
    with pd.option_context("display.width", 220, "display.max_columns", 30):
        print(table.round(4).to_string(index=False))
    apart = table.apart.dropna()
    print(f"\napart (cores of sections touching no other): min {apart.min():.4f}, median {apart.median():.4f} "
          f"over {len(apart)} phantoms; target >= {TARGET_APART}: "
          f"{int((apart >= TARGET_APART).sum())} of {len(apart)} meet it")
    contact = table.contact.dropna()
    print(f"contact (cores near another section): min {contact.min():.4f}, median {contact.median():.4f}")
    print(f"whole sections (rims included): median {table['all'].median():.4f}; unexplained cores: max "
          f"{table.unexplained.max():.4f}")
    print(f"labelling time: median {table.ratio_to_tracking.median():.2f} x the tracking time of the same volume")
    _memory()
    return 0


def _memory():
    import tempfile
    import tracemalloc

    from ctbundle.io import SliceStack
    from ctbundle.segment import write_labels

    vol = ctbundle.read_volume(ROOT / "sample_volumes" / "n04_theta720.tif")
    data = np.asarray(vol.data[:])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = track_volume(data, vol.voxel_size_mm, n_filaments=4, diameter_mm=2.5)
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in ("zarr", "tif"):
            write_labels(Path(tmp) / f"warm.{fmt}", data, result.tracks, result.plan, vol.voxel_size_mm)
            for reps in (1, 4, 16):
                nz = data.shape[0] * reps
                stack = SliceStack(lambda k: data[k % data.shape[0]], nz, data.shape[1:], data.dtype)
                tracks = pd.concat([result.tracks.assign(z=result.tracks.z + r * data.shape[0]) for r in range(reps)],
                                   ignore_index=True)
                tracemalloc.start()
                write_labels(Path(tmp) / f"labels_{reps}.{fmt}", stack, tracks, result.plan, vol.voxel_size_mm)
                peak = tracemalloc.get_traced_memory()[1]
                tracemalloc.stop()
                print(f"memory: {fmt} labels of {nz} slices ({nz * data.shape[1] * data.shape[2] * 2 / 2**20:.1f} MiB "
                      f"of labels): peak {peak / 2**20:.1f} MiB allocated")


if __name__ == "__main__":
    sys.exit(main())
