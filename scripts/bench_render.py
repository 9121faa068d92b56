"""Time the report of the shipped 16-filament sample against its analysis, and draw the README's rendering.

    python scripts/bench_render.py [--readme]

Runs ``analyze_volume`` on ``sample_volumes/n16_theta720.tif`` (the baseline), writes the results
to a temporary folder and times ``render_results`` there: figures, renderings (tubes with the
segmented surface, central slab), centrelines.vtp, meshes and report.html, then the same with a
36-frame GIF turntable. Prints each part's seconds and the ratio of the report to the analysis.
With ``--readme`` it also writes docs/sample_render.png (tubes and slab side by side).
"""

import argparse
import sys
import tempfile
import time
import warnings
from pathlib import Path

from PIL import Image

from ctbundle import read_volume
from ctbundle.report import _render as render
from ctbundle.analyze import analyze_volume, write_results
from ctbundle.report import render_results

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--readme", action="store_true", help="write docs/sample_render.png")
    args = parser.parse_args(argv)
    vol = read_volume(ROOT / "sample_volumes" / "n16_theta720.tif")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        analyze_volume(vol.data, vol.voxel_size_mm, n_filaments=16)        # numba compilation, caches
        start = time.perf_counter()
        result = analyze_volume(vol.data, vol.voxel_size_mm, n_filaments=16, theta_deg=720, clamp_radius_mm=20)
        analysis = time.perf_counter() - start
    with tempfile.TemporaryDirectory() as tmp:
        out = write_results(result, Path(tmp) / "n16")
        render_results(out, volume=vol.data, size=(400, 300))               # VTK/EGL start-up, fonts
        start = time.perf_counter()
        done = render_results(out, volume=vol.data)
        total = time.perf_counter() - start
        start = time.perf_counter()
        render_results(out, volume=vol.data, turntable="gif")
        with_gif = time.perf_counter() - start
        sizes = {f.name: f.stat().st_size for f in map(Path, done["files"])}
        if args.readme:
            tubes = Image.open(out / "renders" / "tubes.png").convert("RGB")
            slab = Image.open(out / "renders" / "slab.png").convert("RGB")
            tubes = tubes.crop((250, 40, 1200, 900))
            slab = slab.resize((tubes.height, tubes.height))
            canvas = Image.new("RGB", (tubes.width + slab.width, tubes.height), "white")
            canvas.paste(tubes, (0, 0))
            canvas.paste(slab, (tubes.width, 0))
            canvas.thumbnail((1400, 1400))
            canvas.save(ROOT / "docs" / "sample_render.png", optimize=True)
            print(f"wrote {ROOT / 'docs' / 'sample_render.png'}")
    print(f"analysis (baseline)   {analysis:6.2f} s")
    for part, seconds in done["seconds"].items():
        print(f"{part:<21} {seconds:6.2f} s")
    print(f"report in all         {total:6.2f} s  (report / analysis = {total / analysis:.2f})")
    print(f"with a GIF turntable  {with_gif:6.2f} s  (report / analysis = {with_gif / analysis:.2f})")
    print("files                 " + ", ".join(f"{k} {v / 2**20:.1f} MiB" for k, v in sizes.items()))
    faces = sum(len(m.faces) for m in render.filament_meshes(result.bundle.tracks, vol.voxel_size_mm,
                                                              result.bundle.diameter_mm))
    print(f"tube meshes           {faces} triangles for {result.bundle.n_filaments} filaments")
    return 0


if __name__ == "__main__":
    sys.exit(main())
