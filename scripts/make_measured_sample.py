"""Cut the measured sample ``sample_volumes/measured/qim3d_fibres_ply.tif`` from its public source.

    python scripts/make_measured_sample.py [--out sample_volumes/measured]

The source is ``qim3d/examples/fibers_150x150x150.tif`` in the wheel of qim3d 1.5.3 on PyPI (MIT
licence; the QIM Center, Technical University of Denmark): an X-ray CT volume of a fibre composite,
150 x 150 x 150 voxels, uint8, without a voxel size. It holds three plies: fibres nearly along z in
rows y 0-27, along x in rows 32-100, and about 40 deg from z beyond; the structure tensor's
direction per band of 4 rows says so (slope along x below 0.07 px per slice up to row 27, -0.45 at
rows 32-35). The sample is the ply along z, rows 0-27 of every slice, values unchanged, written as
an ImageJ stack (z, y, x) without a voxel size. The script downloads the wheel with pip (about
12 MB) into a temporary folder.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import tifffile

SOURCE = "qim3d==1.5.3"
MEMBER = "qim3d/examples/fibers_150x150x150.tif"
ROWS = slice(0, 28)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=Path(__file__).resolve().parents[1] / "sample_volumes" / "measured",
                        type=Path)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, "-m", "pip", "download", SOURCE, "--no-deps", "--only-binary", ":all:",
                        "-d", tmp, "-q"], check=True)
        wheel = next(Path(tmp).glob("qim3d-*.whl"))
        with zipfile.ZipFile(wheel) as zf, zf.open(MEMBER) as fh:
            volume = tifffile.imread(fh)
    crop = volume[:, ROWS, :]
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "qim3d_fibres_ply.tif"
    tifffile.imwrite(path, crop, imagej=True, metadata={"axes": "ZYX"}, compression="zlib")
    print(f"wrote {path}: shape {crop.shape}, {crop.dtype}, {path.stat().st_size / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
