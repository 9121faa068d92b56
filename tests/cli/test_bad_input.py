"""What ctbundle promises about bad input, as a table of cases run through the command line.

A bad input gets one line naming the option or file (exit status 2, no traceback) before any work, or
a warning plus a flag in the results; inputs read as they are give the sample's own tracks. Each case runs
``ctbundle.cli.main`` in the test's process, as the command line would (its stdout, stderr and exit status,
numpy's default floating-point handling, the case's folder as the working directory); a few smoke cases run
in a child process under a time and memory limit (a hang or a runaway allocation fails them). Faults (kills,
locks, any value of an option): ``tests/cli/test_faults.py``.
"""

import functools
import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import tifffile

from common import N4, N16, imagej_stack, run, run_child, tiff_declaring_too_much, write_imagej

# (case, argv after the command, words the one error line must contain)
REFUSED = [
    ("diameter zero (hung for 300 s)", ["track", N4, "--filaments", "4", "--diameter", "0"], "--diameter 0.0"),
    ("diameter negative (frozen tracks, exit 0)", ["track", N4, "--filaments", "4", "--diameter", "-2"],
     "--diameter -2.0"),
    ("diameter NaN", ["track", N4, "--filaments", "4", "--diameter", "nan"], "--diameter nan: not a finite"),
    ("diameter wider than the image", ["track", N4, "--filaments", "4", "--diameter", "100"], "wider than the image"),
    ("sigma negative", ["track", N4, "--filaments", "4", "--sigma", "-1"], "--sigma -1.0"),
    ("sigma of millions of pixels (ran for minutes)", ["track", N4, "--filaments", "4", "--sigma", "346361856"],
     "--sigma 346361856.0"),
    ("diameter under two pixels", ["track", N4, "--filaments", "4", "--diameter", "1e-5"], "less than two pixels"),
    ("filaments beyond 10000", ["track", N4, "--filaments", "1000000000000"], "--filaments 1000000000000"),
    ("filaments zero", ["track", N4, "--filaments", "0"], "--filaments 0"),
    ("workers zero", ["track", N4, "--filaments", "4", "--workers", "0"], "--workers 0"),
    ("threshold infinite", ["track", N4, "--filaments", "4", "--threshold", "inf"], "--threshold inf"),
    ("theta NaN (NaN in summary.json)", ["analyze", N4, "--filaments", "4", "--theta", "nan", "--no-render"],
     "--theta nan"),
    ("theta negative", ["analyze", N4, "--filaments", "4", "--theta", "-720", "--no-render"], "--theta -720.0"),
    ("theta_c beyond 180", ["analyze", N4, "--filaments", "4", "--theta", "720", "--theta-c", "200", "--no-render"],
     "--theta-c 200.0"),
    ("clamp radius zero", ["analyze", N4, "--filaments", "4", "--clamp-radius", "0", "--no-render"],
     "--clamp-radius 0.0"),
    ("voxel size negative", ["track", N4, "--filaments", "4", "--voxel-size", "-0.2"], "voxel"),
    ("model theta range of 1e9 angles", ["model", "--filaments", "4", "--theta", "0:1e9:1"], "at most 100000"),
    ("model theta NaN", ["model", "--filaments", "4", "--theta", "nan"], "finite"),
    ("model Poisson ratio above 0.5", ["model", "--filaments", "4", "--poisson", "0.7"], "--poisson 0.7"),
    ("render size too small", ["analyze", N4, "--filaments", "4", "--size", "2", "2"], "--size 2"),
    ("radiogram diameter negative", ["radiogram", N4, "--filaments", "4", "--diameter", "-1"], "--diameter -1.0"),
    ("phantom crop fraction above 1", ["phantom", "-o", "p.tif", "--crop-fraction", "1.5"], "--crop-fraction 1.5"),
    ("simulate one filament", ["simulate", "--filaments", "1", "--theta", "0:90:30", "--out", "sim"], "--filaments 1"),
    ("simulate filaments wider than their spacing on the clamp",
     ["simulate", "--filaments", "16", "--theta", "0:90:30", "--out", "sim", "--clamp-radius", "5"], "--diameter 2.6"),
    ("simulate without a load (slack rods buckle)",
     ["simulate", "--filaments", "4", "--theta", "0:90:30", "--out", "sim", "--load", "0"], "--load 0"),
    ("simulate a load stretching the rods beyond their law",
     ["simulate", "--filaments", "4", "--theta", "0:90:30", "--out", "sim", "--load", "20"], "--load 20"),
    ("simulate too few elements", ["simulate", "--filaments", "4", "--theta", "90", "--out", "sim", "--elements", "3"],
     "--elements 3"),
    ("simulate theta negative", ["simulate", "--filaments", "4", "--theta", "-90", "--out", "sim"], "--theta"),
]



# --- the matrix: every case an adversarial user tried, with what must happen -------------------------------

def _n4_array():
    import ctbundle

    return np.asarray(ctbundle.read_volume(N4).data[:])


def _blob_stack(shape=(40, 48, 48), dtype=np.uint8):
    data = np.zeros(shape, dtype)
    data[:, 20:28, 20:28] = 200
    return data


def _write_slices(folder, images, names=None):
    folder.mkdir()
    for k, image in enumerate(images):
        tifffile.imwrite(folder / (names[k] if names else f"slice_{k:04d}.tif"), image)


def _n4_with(change):
    """The n = 4 sample with ``change(volume)`` applied in place."""
    volume = _n4_array().copy()
    change(volume)
    return volume


def _zarr_group(path, arrays):
    import zarr

    group = zarr.open_group(str(path), mode="w")
    for name, data in arrays.items():
        group.create_array(name, shape=data.shape, dtype=data.dtype)[...] = data


# the bad inputs, each made in the case's own folder by name ("@name" in a case's argv)
INPUTS = {
    "empty.tif": lambda p: p.write_bytes(b""),
    "text.tif": lambda p: p.write_text("not an image\n" * 20),
    "cut_half.tif": lambda p: p.write_bytes(N4.read_bytes()[: N4.stat().st_size // 2]),
    "cut_end.tif": lambda p: p.write_bytes(N4.read_bytes()[:-100]),
    "flat.tif": lambda p: tifffile.imwrite(p, _blob_stack()[0]),
    "rgb.tif": lambda p: tifffile.imwrite(p, np.zeros((6, 32, 32, 3), np.uint8), photometric="rgb"),
    "channels.tif": lambda p: tifffile.imwrite(p, np.zeros((6, 3, 32, 32), np.uint8), imagej=True,
                                               metadata={"axes": "ZCYX"}),
    "zeros.tif": lambda p: write_imagej(p, np.zeros((40, 48, 48), np.uint8)),
    "constant.tif": lambda p: write_imagej(p, np.full((40, 48, 48), 90, np.uint8)),
    "noise.tif": lambda p: write_imagej(p, np.random.default_rng(1).integers(0, 255, (40, 48, 48), np.uint8)),
    "two_slices.tif": lambda p: write_imagej(p, _blob_stack((2, 48, 48))),
    "pixel_unit.tif": lambda p: write_imagej(p, _blob_stack(), 1.0, "pixel"),
    "micron.tif": lambda p: write_imagej(p, _n4_array(), 230, "micron"),
    "inch.tif": lambda p: write_imagej(p, _blob_stack(), 40, "inch"),
    "huge_spacing.tif": lambda p: imagej_stack(p, 1e9),
    "zero_spacing.tif": lambda p: imagej_stack(p, 0.0),
    "vol.png": lambda p: p.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(64)),
    "dir.tif": lambda p: p.mkdir(),
    "empty_dir": lambda p: p.mkdir(),
    "mixed_shapes": lambda p: _write_slices(p, [np.zeros((32, 32), np.uint8)] * 3 + [np.zeros((30, 32), np.uint8)]),
    "corrupt_slice": lambda p: (_write_slices(p, [np.zeros((32, 32), np.uint8)] * 4),
                                (p / "slice_0002.tif").write_bytes(b"garbage")),
    "stack_in_folder": lambda p: (_write_slices(p, [np.zeros((32, 32), np.uint8)] * 3),
                                  tifffile.imwrite(p / "slice_0003.tif", np.zeros((3, 32, 32), np.uint8))),
    "no_spacing_slices": lambda p: _write_slices(p, list(_n4_array())),
    "duplicate_numbers": lambda p: _write_slices(p, list(_n4_array()[:60]),  # slice 29 twice: 29 and 029
                                                 [f"slice_{k:04d}.tif" for k in range(30)] + ["slice_029.tif"]
                                                 + [f"slice_{k:04d}.tif" for k in range(31, 60)]),
    "nan_first.npy": lambda p: np.save(p, np.where(np.arange(40)[:, None, None] == 0, np.nan,
                                                   _blob_stack().astype(np.float32))),
    "inf.npy": lambda p: np.save(p, np.where(np.arange(40)[:, None, None] == 20, np.inf,
                                             _blob_stack().astype(np.float32))),
    "complex.npy": lambda p: np.save(p, _blob_stack().astype(np.complex64)),
    "bool.npy": lambda p: np.save(p, _n4_array() > 120),
    "object.npy": lambda p: np.save(p, np.empty((4, 4, 4), object), allow_pickle=True),
    "structured.npy": lambda p: np.save(p, np.zeros((4, 4, 4), [("a", "f4"), ("b", "i2")])),
    "flat.npy": lambda p: np.save(p, np.zeros((32, 32), np.uint8)),
    "four_d.npy": lambda p: np.save(p, np.zeros((2, 4, 32, 32), np.uint8)),
    "zero_size.npy": lambda p: np.save(p, np.zeros((0, 32, 32), np.uint8)),
    "cut.npy": lambda p: (np.save(p, _blob_stack()), p.write_bytes(p.read_bytes()[:5000])),
    "text.npy": lambda p: p.write_text("1 2 3\n"),
    "vol.raw": lambda p: _blob_stack().tofile(p),
    "vol.zarr": lambda p: _zarr_group(p, {"a": _blob_stack(), "b": _blob_stack()}),
    "flat.zarr": lambda p: _zarr_group(p, {"a": np.zeros((32, 32), np.uint8)}),
    "manifest_empty.csv": lambda p: p.write_text(""),
    "manifest_no_path.csv": lambda p: p.write_text("label,filaments,theta_deg\nx,4,720\n"),
    "manifest_missing_file.csv": lambda p: p.write_text("path,filaments,theta_deg\nnope.tif,4,720\n"),
    "manifest_bad_diameter.csv": lambda p: p.write_text(f"path,filaments,theta_deg,diameter\n{N4},4,720,-1\n"),
    "manifest_bad_theta.csv": lambda p: p.write_text(f"path,filaments,theta_deg\n{N4},4,nan\n"),
    "manifest_duplicate.csv": lambda p: p.write_text(f"label,path,filaments,theta_deg\na,{N4},4,720\n"
                                                     f"a,{N4},4,720\n"),
    "manifest_binary.csv": lambda p: p.write_bytes(bytes(range(256)) * 4),
    "manifest_unknown_column.csv": lambda p: p.write_text(f"path,filaments,theta_deg,diamter\n{N4},4,720,2.5\n"),
    "radiogram_constant.tif": lambda p: tifffile.imwrite(p, np.full((200, 120), 50, np.uint8)),
    # the round of 2026-12-20: a detector dropout, a reconstruction's padding, the wrong contrast or axis, a
    # placeholder resolution, a header that declares more than the file holds
    "dropout9.tif": lambda p: write_imagej(p, _n4_with(lambda v: v.__setitem__(slice(96, 105), np.median(v)))),
    "padded.tif": lambda p: write_imagej(p, _n4_with(lambda v: (v.__setitem__(slice(0, 6), 0),
                                                           v.__setitem__(slice(-6, None), 0)))),
    "inverted.tif": lambda p: write_imagej(p, 255 - _n4_array()),
    "along_x.tif": lambda p: write_imagej(p, np.ascontiguousarray(_n4_array().transpose(2, 1, 0))),
    "dpi72.tif": lambda p: tifffile.imwrite(p, _n4_array(), resolution=(72, 72), resolutionunit="INCH",
                                            metadata=None, photometric="minisblack"),
    "declares_10GB.tif": tiff_declaring_too_much,
    # inputs of that round which ctbundle reads as they are
    "float_negative.tif": lambda p: write_imagej(p, _n4_array().astype(np.float32) * 0.01 - 0.3),
    "int16.npy": lambda p: np.save(p, _n4_array().astype(np.int16) - 1000),
    "big_endian.npy": lambda p: np.save(p, _n4_array().astype(">u2")),
    "z_flipped.tif": lambda p: write_imagej(p, _n4_array()[::-1].copy()),
    "n4 <b>&amp;.tif": lambda p: write_imagej(p, _n4_array()),
    "n4_θ720_ünï.tif": lambda p: write_imagej(p, _n4_array()),
    "slices_and_a_symlink_loop": lambda p: (_write_slices(p, list(_n4_array()[:60])),
                                            (p / "slice_0060.tif").symlink_to("slice_0060.tif")),
    "results_of_track": lambda p: p.mkdir() or (p / "tracks.csv").write_text("z,filament\n"),
    "some_file.txt": lambda p: p.write_text("keep me\n"),
    "user_folder": lambda p: p.mkdir() or (p / "thesis.tex").write_text("years of work\n"),
    "own_output": lambda p: p.mkdir() or (p / ".ctbundle").write_text("written by ctbundle\n") or (
        p / "tracks.csv").write_text("z,filament\n"),
}

T, A = ["track", N4, "--filaments", "4"], ["analyze", N4, "--filaments", "4", "--no-render"]


@dataclass(frozen=True)
class Case:
    """``ctbundle argv`` and what must follow: exit status ``rc``; ``words`` in the one error line (rc 2)
    or on stderr; ``flags`` in the results' JSON summary; ``made`` the files the run must write."""

    name: str
    argv: list
    words: str = ""
    rc: int = 2
    flags: tuple = ()
    made: tuple = ()
    after_work: bool = False  # refused only after looking at the data: warnings may come first
    same_tracks: bool = False  # tracks.csv the n = 4 sample's own (the same voxels, read another way)


def R(name, argv, words):  # refused in one line, nothing written
    return Case(name, argv, words)


MATRIX = [
    # numbers given on the command line (the first 22: values an adversarial trial found to hang, freeze or mislead)
    *[R(*c) for c in REFUSED],
    R("diameter infinite", [*T, "--diameter", "inf"], "--diameter inf: not a finite"),
    R("diameter not a number", [*T, "--diameter", "2.5mm"], "--diameter"),
    R("filaments negative", ["track", N4, "--filaments", "-3"], "--filaments -3"),
    R("filaments fractional", ["track", N4, "--filaments", "2.5"], "--filaments"),
    R("filaments a word", ["track", N4, "--filaments", "four"], "--filaments"),
    R("workers negative", [*T, "--workers", "-1"], "--workers -1"),
    R("workers beyond 1024", [*T, "--workers", "100000"], "--workers 100000"),
    R("threshold NaN", [*T, "--threshold", "nan"], "--threshold nan"),
    R("sigma NaN", [*T, "--sigma", "nan"], "--sigma nan"),
    R("sigma infinite", [*T, "--sigma", "inf"], "--sigma inf"),
    R("voxel size zero", [*T, "--voxel-size", "0"], "--voxel-size"),
    R("voxel size NaN", [*T, "--voxel-size", "nan"], "--voxel-size"),
    R("voxel size infinite", [*T, "--voxel-size", "inf"], "--voxel-size"),
    R("voxel size of two numbers", [*T, "--voxel-size", "0.2,0.2"], "--voxel-size"),
    R("voxel size of words", [*T, "--voxel-size", "a,b,c"], "--voxel-size"),
    R("voxel size of a kilometre", [*T, "--voxel-size", "1e6"], "--voxel-size"),
    R("denoise method unknown", [*T, "--denoise", "wiener"], "--denoise"),
    R("mode unknown", [*T, "--mode", "fast"], "--mode"),
    R("option unknown", [*T, "--diamter", "2.5"], "--diamter"),
    R("theta infinite", [*A, "--theta", "inf"], "--theta inf"),
    R("theta_c zero", [*A, "--theta", "720", "--theta-c", "0"], "--theta-c 0.0"),
    R("theta_c NaN", [*A, "--theta", "720", "--theta-c", "nan"], "--theta-c nan"),
    R("setup unknown", [*A, "--setup", "lab"], "--setup"),
    R("clamp radius negative", [*A, "--clamp-radius", "-5"], "--clamp-radius -5.0"),
    R("filament length zero", [*A, "--filament-length", "0"], "--filament-length 0.0"),
    R("shear modulus zero", [*A, "--shear-modulus", "0"], "--shear-modulus 0.0"),
    R("Poisson ratio negative", [*A, "--poisson", "-0.1"], "--poisson -0.1"),
    R("load negative", [*A, "--load", "-1"], "--load -1.0"),
    R("friction NaN", [*A, "--friction", "nan"], "--friction nan"),
    R("contacts zero", [*A, "--contacts", "0"], "--contacts 0.0"),
    R("bundle radius negative", [*A, "--bundle-radius", "-1"], "--bundle-radius -1.0"),
    R("render size beyond 8192", ["analyze", N4, "--filaments", "4", "--size", "100000", "900"], "--size 100000"),
    R("highlight a word", ["analyze", N4, "--filaments", "4", "--highlight", "a,b"], "--highlight"),
    R("highlight a filament that is not there", ["analyze", N4, "--filaments", "4", "--highlight", "2,99"],
      "--highlight"),
    R("colour scheme unknown", ["analyze", N4, "--filaments", "4", "--color-by", "rainbow"], "--color-by"),
    R("mesh format unknown", ["analyze", N4, "--filaments", "4", "--mesh-format", "dwg"], "--mesh-format"),
    R("model filaments zero", ["model", "--filaments", "0"], "--filaments 0"),
    R("model theta range backwards", ["model", "--filaments", "4", "--theta", "100:0:10"], "--theta"),
    R("model theta step zero", ["model", "--filaments", "4", "--theta", "0:100:0"], "--theta"),
    R("model theta negative", ["model", "--filaments", "4", "--theta", "-10"], "--theta"),
    R("model theta of words", ["model", "--filaments", "4", "--theta", "a:b:c"], "--theta"),
    R("model clamp radius zero", ["model", "--filaments", "4", "--clamp-radius", "0"], "--clamp-radius 0.0"),
    R("model filaments too short to reach", ["model", "--filaments", "4", "--filament-length", "1"],
      "--filament-length"),
    R("model table into a missing folder", ["model", "--filaments", "4", "--out", "no/such/dir/t.csv"], "t.csv"),
    R("model plot of an unknown format", ["model", "--filaments", "4", "--plot", "p.xyz"], "p.xyz"),
    R("phantom filaments zero", ["phantom", "-o", "p.tif", "--filaments", "0"], "--filaments 0"),
    R("phantom theta NaN", ["phantom", "-o", "p.tif", "--theta", "nan"], "--theta nan"),
    R("phantom diameter zero", ["phantom", "-o", "p.tif", "--diameter", "0"], "--diameter 0.0"),
    R("phantom voxel size zero", ["phantom", "-o", "p.tif", "--voxel-size", "0"], "--voxel-size"),
    R("phantom of a trillion voxels", ["phantom", "-o", "p.tif", "--voxel-size", "0.001"], "voxel"),
    R("phantom filaments that cannot fit the clamp", ["phantom", "-o", "p.tif", "--filaments", "16",
                                                       "--clamp-radius", "2"], "--clamp-radius"),
    R("phantom field of view backwards", ["phantom", "-o", "p.tif", "--fov", "10", "-10"], "--fov"),
    R("phantom tilt of 95 degrees", ["phantom", "-o", "p.tif", "--tilt", "95"], "--tilt 95.0"),
    R("phantom one projection", ["phantom", "-o", "p.tif", "--fbp", "--angles", "1"], "--angles 1"),
    R("phantom noise negative", ["phantom", "-o", "p.tif", "--cnr", "-1"], "--cnr -1.0"),
    R("phantom output not a TIFF", ["phantom", "-o", "p.png"], "p.png"),
    R("phantom output in a missing folder", ["phantom", "-o", "no/such/p.tif"], "no/such"),
    R("radiogram pixel size zero", ["radiogram", "@radiogram_constant.tif", "--filaments", "4", "--diameter", "2.5",
                                    "--pixel-size", "0"], "--pixel-size"),
    R("radiogram pixel size NaN", ["radiogram", "@radiogram_constant.tif", "--filaments", "4", "--diameter", "2.5",
                                   "--pixel-size", "nan"], "--pixel-size"),
    R("radiogram filaments zero", ["radiogram", "@radiogram_constant.tif", "--filaments", "0", "--diameter", "2.5"],
      "--filaments 0"),
    R("radiogram theta NaN", ["radiogram", "@radiogram_constant.tif", "--filaments", "4", "--diameter", "2.5",
                              "--theta", "nan"], "--theta nan"),
    R("radiogram without a diameter", ["radiogram", "@radiogram_constant.tif", "--filaments", "4"], "--diameter"),
    R("validate random zero", ["validate", "--random", "0"], "--random 0"),
    R("validate processes zero", ["validate", "--quick", "--processes", "0"], "--processes 0"),
    R("validate a case that is not in the grid", ["validate", "--cases", "9999"], "--cases"),
    R("validate cases of words", ["validate", "--cases", "a,b"], "--cases"),
    R("series workers zero", ["series", "@manifest_bad_theta.csv", "--workers", "0"], "--workers 0"),
    R("series scheduler unreachable", ["series", "@manifest_bad_theta.csv", "--scheduler", "tcp://127.0.0.1:9"],
      "127.0.0.1:9"),
    R("no command", [], "COMMAND"),
    R("command unknown", ["trak", N4], "trak"),
    # files
    R("volume missing", ["track", "nope.tif", "--filaments", "4"], "nope.tif: no such file"),
    R("volume empty file", ["track", "@empty.tif", "--filaments", "4"], "empty.tif"),
    R("volume text named .tif", ["track", "@text.tif", "--filaments", "4"], "text.tif"),
    R("TIFF cut at half (wrong page count)", ["track", "@cut_half.tif", "--filaments", "4"],
      "cut_half.tif: is truncated: it holds 100 whole images of the 201"),
    R("TIFF cut near its end", ["track", "@cut_end.tif", "--filaments", "4"], "cut_end.tif: is truncated"),
    R("TIFF of one 2D image", ["track", "@flat.tif", "--filaments", "4", "--voxel-size", "0.23"], "2D image"),
    R("TIFF of RGB slices", ["track", "@rgb.tif", "--filaments", "4", "--voxel-size", "0.23"], "RGB"),
    R("TIFF of three channels", ["track", "@channels.tif", "--filaments", "4", "--voxel-size", "0.23"], "channels"),
    R("TIFF of two slices", ["track", "@two_slices.tif", "--filaments", "1"], "two_slices.tif"),
    R("TIFF in pixel units", ["track", "@pixel_unit.tif", "--filaments", "1"], "--voxel-size"),
    R("TIFF of 40-inch voxels", ["track", "@inch.tif", "--filaments", "1"], "inch.tif"),
    R("TIFF of spacing 1e9 mm", ["track", "@huge_spacing.tif", "--filaments", "1"], "huge_spacing.tif"),
    R("TIFF of spacing zero", ["track", "@zero_spacing.tif", "--filaments", "1"], "zero_spacing.tif"),
    R("volume of unknown format", ["track", "@vol.png", "--filaments", "4"], "vol.png: unknown volume format"),
    R("folder named .tif without slices", ["track", "@dir.tif", "--filaments", "4"], "dir.tif"),
    R("folder without slices", ["track", "@empty_dir", "--filaments", "4"], "empty_dir"),
    R("folder of slices of two shapes", ["track", "@mixed_shapes", "--filaments", "4", "--voxel-size", "0.23"],
      "differs"),
    R("folder with a corrupt slice", ["track", "@corrupt_slice", "--filaments", "4", "--voxel-size", "0.23"],
      "slice_0002.tif"),
    R("folder with a stack among its slices", ["track", "@stack_in_folder", "--filaments", "4",
                                               "--voxel-size", "0.23"], "slice_0003.tif"),
    R("folder without a voxel size", ["track", "@no_spacing_slices", "--filaments", "4"], "--voxel-size"),
    R("glob matching nothing", ["track", "nothing/*.tif", "--filaments", "4"], "matches no TIFF"),
    R("NaN in the first slice", ["track", "@nan_first.npy", "--filaments", "1", "--voxel-size", "0.23"], "NaN"),
    R("infinity in a slice", ["track", "@inf.npy", "--filaments", "1", "--voxel-size", "0.23"], "infinite"),
    R("complex samples", ["track", "@complex.npy", "--filaments", "1", "--voxel-size", "0.23"], "complex.npy"),
    R("object array", ["track", "@object.npy", "--filaments", "1", "--voxel-size", "0.23"], "object.npy"),
    R("structured array", ["track", "@structured.npy", "--filaments", "1", "--voxel-size", "0.23"], "structured"),
    R("npy of one 2D image", ["track", "@flat.npy", "--filaments", "1", "--voxel-size", "0.23"], "flat.npy"),
    R("npy of four dimensions", ["track", "@four_d.npy", "--filaments", "1", "--voxel-size", "0.23"], "four_d.npy"),
    R("npy without slices", ["track", "@zero_size.npy", "--filaments", "1", "--voxel-size", "0.23"], "empty"),
    R("npy cut short", ["track", "@cut.npy", "--filaments", "1", "--voxel-size", "0.23"], "cut.npy"),
    R("npy of text", ["track", "@text.npy", "--filaments", "1", "--voxel-size", "0.23"], "text.npy"),
    R("raw without its shape", ["track", "@vol.raw", "--filaments", "1", "--voxel-size", "0.23"], "vol.raw"),
    R("raw of the wrong size", ["track", "@vol.raw", "--filaments", "1", "--voxel-size", "0.23", "--shape", "40",
                                "48", "49", "--dtype", "uint8"], "bytes"),
    R("raw of an unknown sample type", ["track", "@vol.raw", "--filaments", "1", "--voxel-size", "0.23", "--shape",
                                        "40", "48", "48", "--dtype", "uint7"], "uint7"),
    R("raw header beyond the file", ["track", "@vol.raw", "--filaments", "1", "--voxel-size", "0.23", "--shape", "40",
                                     "48", "48", "--dtype", "uint8", "--offset", "99999999"], "vol.raw"),
    R("raw shape of zero", ["track", "@vol.raw", "--filaments", "1", "--voxel-size", "0.23", "--shape", "0", "48",
                            "48", "--dtype", "uint8"], "--shape 0"),
    R("raw offset negative", ["track", "@vol.raw", "--filaments", "1", "--voxel-size", "0.23", "--shape", "40", "48",
                              "48", "--dtype", "uint8", "--offset", "-1"], "--offset -1"),
    R("Zarr group of two arrays without --key", ["track", "@vol.zarr", "--filaments", "1", "--voxel-size", "0.23"],
      "--key"),
    R("Zarr key not in the group", ["track", "@vol.zarr", "--filaments", "1", "--voxel-size", "0.23", "--key", "c"],
      "'c'"),
    R("Zarr of a 2D array", ["track", "@flat.zarr", "--filaments", "1", "--voxel-size", "0.23"], "flat.zarr"),
    R("Zarr store missing", ["track", "nope.zarr", "--filaments", "1", "--voxel-size", "0.23"], "nope.zarr"),
    R("radiogram of a 3D volume", ["radiogram", N4, "--filaments", "4", "--diameter", "2.5"], "n04_theta720.tif"),
    R("radiogram of a blank image", ["radiogram", "@radiogram_constant.tif", "--filaments", "4", "--diameter", "2.5",
                                     "--pixel-size", "0.1"], "radiogram_constant.tif"),
    R("render of a missing folder", ["render", "nope"], "nope"),
    R("render of a folder without summary.json", ["render", "@results_of_track"], "summary.json"),
    R("info of a missing file", ["info", "nope.tif"], "nope.tif"),
    R("series manifest missing", ["series", "nope.csv"], "nope.csv"),
    R("series manifest empty", ["series", "@manifest_empty.csv"], "manifest_empty.csv"),
    R("series manifest without a path column", ["series", "@manifest_no_path.csv"], "path"),
    R("series manifest naming a missing scan", ["series", "@manifest_missing_file.csv"], "nope.tif"),
    R("series manifest row with diameter -1", ["series", "@manifest_bad_diameter.csv"], "diameter"),
    R("series manifest row with theta NaN", ["series", "@manifest_bad_theta.csv"], "theta"),
    R("series manifest with a label twice", ["series", "@manifest_duplicate.csv"], "label 'a' is already used"),
    R("series manifest of binary bytes", ["series", "@manifest_binary.csv"], "manifest_binary.csv"),
    R("series manifest column misspelt", ["series", "@manifest_unknown_column.csv"], "diamter"),
    R("series redraw of a folder without a series", ["series", "--redraw", "--out", "@empty_dir"], "series.csv"),
    # outputs
    R("output is an existing file", [*T, "--out", "@some_file.txt"], "some_file.txt"),
    R("output is an existing file, forced", [*T, "--out", "@some_file.txt", "--force"], "some_file.txt"),
    R("output is the volume itself, forced", ["track", "@micron.tif", "--filaments", "4", "--out", "@micron.tif",
                                             "--force"], "micron.tif"),
    R("output is a folder ctbundle did not write, forced", [*T, "--out", "@user_folder", "--force"], "user_folder"),
    R("output not empty", [*T, "--out", "@user_folder"], "--force"),
    R("output where nothing can be written", [*T, "--out", "/proc/res"], "/proc/res"),
    R("output name empty", [*T, "--out", ""], "--out"),
    R("phantom over an existing file", ["phantom", "-o", "@some_file.txt"], "some_file.txt"),
]

# accepted, but the results say what was doubtful
MATRIX += [
    R("analyze of one filament", ["analyze", N4, "--filaments", "1"], "--filaments 1: a bundle needs"),
    Case("voxel size in microns", ["analyze", "@micron.tif", "--filaments", "4", "--no-render"], "", 0, (),
         ("summary.json", "report.html")),
    Case("slices named with a duplicate number", ["analyze", "@duplicate_numbers", "--filaments", "4",
                                                 "--voxel-size", "0.23", "--no-render", "--allow-incomplete"],
         "slice", 0, ("slice_numbering_duplicate",), ("summary.json",)),
    R("an all-black volume", ["track", "@zeros.tif"], "zeros.tif"),
    R("a constant volume", ["track", "@constant.tif"], "constant.tif"),
    Case("a volume of noise", ["analyze", "@noise.tif", "--no-render"], "noise.tif", after_work=True),
    Case("--force over ctbundle's own output", [*T, "--out", "@own_output", "--force"], "", 0, (),
         ("tracking.json", "tracks.csv", ".ctbundle")),
    Case("track of four filaments told there is one", ["track", N4, "--filaments", "1"], "--filaments 1 given", 0,
         ("filament_count_disagrees",), ("tracking.json", "tracks.csv")),
    Case("track of the tight n = 16 sample, count inferred", ["track", N16], "give --filaments", 0,
         ("filament_count_uncertain",), ("tracking.json", "tracks.csv")),
    Case("implausible voxel size", [*A, "--voxel-size", "50", "--allow-incomplete"], "implausible for a CT scan",
         0, ("implausible_voxel_size",), ("summary.json",)),
    Case("implausible twist", [*A, "--theta", "1e9"], "--theta 1000000000.0 is implausibly large", 0,
         ("implausible_input",), ("summary.json",)),
    Case("a boolean volume", ["analyze", "@bool.npy", "--filaments", "4", "--voxel-size", "0.23", "--no-render"],
         "", 0, (), ("summary.json",)),
    Case("a dropout slab in the bundle", ["analyze", "@dropout9.tif", "--filaments", "4", "--no-render"],
         "slices 96-104 show nothing", 0, ("blank_slices",), ("summary.json",)),
    Case("zero-padded ends", ["analyze", "@padded.tif", "--filaments", "4", "--no-render"], "padded ends", 0, (),
         ("summary.json",)),
    R("inverted contrast", ["analyze", "@inverted.tif", "--filaments", "4", "--no-render"], "inverted contrast"),
    R("filaments along x", ["analyze", "@along_x.tif", "--filaments", "4", "--no-render"],
      "the filaments run along x, not z"),
    Case("a 72 dpi placeholder resolution", ["analyze", "@dpi72.tif", "--filaments", "4", "--no-render"],
         "72 pixels per inch", 0, ("voxel_size_doubtful",), ("summary.json",)),
    R("a header declaring 10 GB per slice", ["track", "@declares_10GB.tif", "--voxel-size", "0.1"],
      "declares 4 x 100000 x 100000 pixels"),
    # inputs read as they are: the voxels of the n = 4 sample in another type, order, name or folder, tracked
    # (the analysis after reading is the same code) and, where the voxels are the sample's up to a linear map,
    # to the sample's very tracks; a unicode name analysed through to the report (markup in a name: below)
    *[Case(name, ["track", f"@{file}", "--filaments", "4", *extra], "", 0, (), ("tracks.csv", "tracking.json"),
           same_tracks=same)
      for name, file, extra, same in [
          ("a float reconstruction with values below zero", "float_negative.tif", [], True),
          ("an int16 volume", "int16.npy", ["--voxel-size", "0.23"], True),
          ("a big-endian volume", "big_endian.npy", ["--voxel-size", "0.23"], True),
          ("a volume with its slices in reverse order", "z_flipped.tif", [], False),
          ("markup in the file name", "n4 <b>&amp;.tif", [], True),
          ("a slice folder with a symlink loop", "slices_and_a_symlink_loop", ["--voxel-size", "0.23"], False)]],
    Case("a unicode file name", ["analyze", "@n4_θ720_ünï.tif", "--filaments", "4", "--no-render"], "", 0, (),
         ("summary.json", "report.html")),
]

# a few cases as the command line really runs them, in a child process under the memory limit
CHILD = ("diameter zero (hung for 300 s)", "a header declaring 10 GB per slice", "a dropout slab in the bundle",
         "an all-black volume")
CHILD_SLOW = ("a dropout slab in the bundle",)  # a whole analysis in a cold interpreter: about 7 s


OUT_OPTION = {"track", "analyze", "radiogram", "series"}


def _tree(folder):
    """Every path under ``folder`` with its bytes' digest (None for a folder)."""
    import hashlib

    def digest(p):
        if p.is_symlink() and not p.exists():  # a dangling or looping link: its target's name is its content
            return "-> " + os.readlink(p)
        return None if p.is_dir() else hashlib.sha1(p.read_bytes()).hexdigest()

    return {p.relative_to(folder): digest(p) for p in sorted(folder.rglob("*"))}


def _argv(case, folder):
    argv = []
    for token in map(str, case.argv):
        if token.startswith("@"):
            path = folder / token[1:]
            if not path.exists():
                INPUTS[token[1:]](path)
            token = str(path)
        argv.append(token)
    if argv and argv[0] in OUT_OPTION and "--out" not in argv:
        argv += ["--out", str(folder / "out")]
    return argv


@functools.lru_cache(maxsize=1)
def _sample_tracks():
    """tracks.csv of ``ctbundle track`` on the n = 4 sample as shipped."""
    with tempfile.TemporaryDirectory() as folder:
        rc, _, stderr = run("track", N4, "--filaments", "4", "--out", Path(folder) / "out")
        assert rc == 0, stderr
        return pd.read_csv(Path(folder) / "out" / "tracks.csv")


@pytest.mark.parametrize("case, child", [(c, False) for c in MATRIX] +
                         [pytest.param(c, True, marks=pytest.mark.slow) if c.name in CHILD_SLOW else (c, True)
                          for c in MATRIX if c.name in CHILD],
                         ids=[c.name for c in MATRIX] + [f"{name} (child process)" for name in CHILD])
def test_the_matrix(tmp_path, case, child, monkeypatch):
    monkeypatch.setattr("ctbundle.cli._main.SCHEDULER_TIMEOUT", "2s")  # an unreachable scheduler refused sooner
    argv = _argv(case, tmp_path)
    before = _tree(tmp_path)
    start = time.perf_counter()
    rc, stdout, stderr = (run_child if child else run)(*argv, cwd=tmp_path, timeout=120)
    lines = stderr.strip().splitlines()
    assert "Traceback" not in stderr, stderr
    assert rc == case.rc, (rc, stdout[-2000:], stderr[-2000:])
    after = _tree(tmp_path)
    out = Path(argv[argv.index("--out") + 1]) if "--out" in argv else tmp_path / "out"
    kept = {p: h for p, h in before.items() if not (tmp_path / p).is_relative_to(out)}
    assert {p: h for p, h in after.items() if p in kept} == kept  # inputs never modified
    if rc == 2:
        errors = [line for line in lines if line.startswith("ctbundle: error: ")]
        assert len(errors) == 1 and errors[0] == lines[-1] and case.words in errors[0], lines
        if not case.after_work:
            assert len(lines) == 1, lines
            assert time.perf_counter() - start < 30  # refused at once, not after the work
        assert after == before, sorted(set(after) - set(before))  # refused: nothing written, nothing left
        return
    assert case.words in stderr, stderr
    for name in case.made:
        assert (out / name).is_file(), sorted(p.name for p in out.iterdir())
    if case.same_tracks:
        pd.testing.assert_frame_equal(pd.read_csv(out / "tracks.csv"), _sample_tracks(), check_exact=False, atol=1e-3)
    if case.flags:
        summary = out / ("summary.json" if argv[0] == "analyze" else "tracking.json")
        flags = json.loads(summary.read_text())["flags"]
        assert set(case.flags) <= set(flags), flags


def test_markup_in_a_file_name_is_escaped_in_the_report(tmp_path):
    """A file named ``n4 <b>&amp;.tif`` appears in report.html as text, never as markup or an entity."""
    import html

    path = tmp_path / "n4 <b>&amp;.tif"
    INPUTS[path.name](path)
    rc, _, stderr = run("analyze", path, "--filaments", "4", "--no-render", "--out", tmp_path / "out")
    assert rc == 0, stderr
    page = (tmp_path / "out" / "report.html").read_text()
    assert "<b>&amp;" not in page and html.escape("<b>&amp;") in page
