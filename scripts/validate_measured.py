"""What can be checked without truth on the measured sample volume (a fibre composite's z ply).

    python scripts/validate_measured.py [VOLUME]

Tracks ``sample_volumes/measured/qim3d_fibres_ply.tif`` (or VOLUME) with defaults, as
``ctbundle track`` does, and prints: the mode chosen, the fibres per slice, the learned diameter;
the fibres whose straight-line fit stays a diameter inside the image from the first slice to the
last, and how many of them one track follows from end to end; the tracks that end inside the image
(``lost``); the steps between slices (percentiles, in pixels and diameters); the model residual per
slice in noise units (about 1 where the tracked sections explain the voxels) and the slices that
raise ``model_residual``; the flags and the time.
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np

from ctbundle.io import read_volume
from ctbundle.track import track_volume
from ctbundle.validation import fibres_staying_inside

SAMPLE = Path(__file__).resolve().parents[1] / "sample_volumes" / "measured" / "qim3d_fibres_ply.tif"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("volume", nargs="?", default=SAMPLE)
    args = parser.parse_args(argv)
    vol = read_volume(args.volume, voxel_size=0.001)
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = track_volume(vol.data, vol.voxel_size_mm)
    elapsed = time.perf_counter() - t0
    q = result.quality.set_index("filament")
    d = result.plan.diameter_px
    inside = fibres_staying_inside(result.tracks, vol.shape, d)
    whole = [f for f in inside if q.end_low[f] == "volume" and q.end_high[f] == "volume"]
    lost = q[(q.end_low == "lost") | (q.end_high == "lost")]
    steps = result.tracks.groupby("filament")[["y", "x"]].diff().dropna()
    step = np.hypot(steps.y, steps.x)
    s = result.slices
    print(f"volume       {args.volume} {vol.shape}; mode {result.mode}; {elapsed:.1f} s")
    print(f"fibres       {len(q)} tracks, {s.n_sections.median():.0f} per slice (median); diameter {d:.2f} px")
    print(f"end to end   {len(whole)} of {len(inside)} fibres that stay a diameter inside the image "
          f"({100 * len(whole) / max(len(inside), 1):.1f}%)" + (f"; not: {sorted(set(inside) - set(whole))}"
                                                               if len(whole) < len(inside) else ""))
    print(f"lost         {len(lost)} of {len(q)} tracks end inside the image"
          + (": " + ", ".join(f"{f} ({int(r.z_first)}-{int(r.z_last)})" for f, r in lost.iterrows()) if len(lost)
             else ""))
    p50, p99, top = np.percentile(step, [50, 99, 100])
    print(f"steps        median {p50:.3f} px, 99th percentile {p99:.3f} px ({p99 / d:.3f} d), largest {top:.2f} px "
          f"({top / d:.2f} d)")
    print(f"residual     median {s.residual.median():.2f}, largest {s.residual.max():.2f} noise deviations; "
          f"{int(s.poor_fit.sum())} slices raise model_residual")
    print(f"flags        {', '.join(result.flags) or 'none'}")
    for w in caught:
        print(f"  warning: {w.message}")


if __name__ == "__main__":
    main()
