"""Track wide sections on binned slices: the same fit on a quarter of the pixels.

A section 40 pixels across holds some 1300 pixels, but the union fit's precision comes from its blurred
edge, which a 2 x 2 bin keeps: on a scan of a bundle's middle at d = 40 px (n = 24, 300 slices of
369 x 369, CNR 8) the centres' RMS error was 0.185 px tracked at full resolution and 0.183 px on 2 x 2
bins, at a third of the time (2026-12-21). So sections of at least ``2 * _BINNED_D_PX`` pixels are tracked
on ``b x b`` bins (b = floor(d / _BINNED_D_PX)), read one slice at a time, and the result is given back
in the volume's own voxels (:func:`unbinned`). Only y and x are binned: the tracks keep every slice.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ._result import TrackingResult

# a binned section is at least this wide (pixels; the tracker is validated from d = 12 px up): 2 x 2 bins
# from d = 32 px, 3 x 3 from 48
_BINNED_D_PX = 16.0


def bin_factor(diameter_px: float) -> int:
    """The in-plane bin for sections ``diameter_px`` across: 1 (none) below ``2 * _BINNED_D_PX``."""
    return max(1, int(diameter_px // _BINNED_D_PX))


class BinnedSlices:
    """A lazy view of a (z, y, x) volume whose slices are averaged over ``factor x factor`` pixels.

    Indexing with a slice number reads that one slice of the underlying (memory-mapped or lazy)
    volume and returns its binned float32 image; an odd edge row or column is a bin of the pixels
    there are (the slice is padded by repeating its edge).
    """

    def __init__(self, volume, factor: int):
        self.volume = volume
        self.factor = int(factor)
        nz, ny, nx = volume.shape
        self.shape = (nz, -(-ny // self.factor), -(-nx // self.factor))
        self.dtype = np.dtype(np.float32)
        self.ndim = 3

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, z):
        if not isinstance(z, (int, np.integer)):
            raise TypeError("BinnedSlices is read one slice at a time: index it with a slice number")
        b = self.factor
        image = np.asarray(self.volume[int(z)], np.float32)
        _, ny, nx = self.shape
        pad = ((0, ny * b - image.shape[0]), (0, nx * b - image.shape[1]))
        if any(p for _, p in pad):
            image = np.pad(image, pad, mode="edge")
        return image.reshape(ny, b, nx, b).mean(axis=(1, 3), dtype=np.float32)


def binned_spacing(spacing, factor: int) -> tuple[float, float, float]:
    """The voxel size (dz, dy, dx) of :class:`BinnedSlices` ``factor``."""
    return (spacing[0], spacing[1] * factor, spacing[2] * factor)


def to_voxels(position, factor: int):
    """A position (pixels) on bins of ``factor`` in the volume's voxels: the bin's centre, ``b y + (b - 1) / 2``."""
    return position * factor + 0.5 * (factor - 1)


def to_bins(position, factor: int):
    """The inverse of :func:`to_voxels`."""
    return (position - 0.5 * (factor - 1)) / factor


def unbinned(result: TrackingResult, factor: int, plan) -> TrackingResult:
    """``result`` of tracking :class:`BinnedSlices` ``factor`` in the volume's own voxels: positions at the
    bins' centres (:func:`to_voxels`), lengths times b, areas times b^2; ``plan`` is the volume's own
    segmentation plan (the one its labels are made with)."""
    b = float(factor)

    def scaled(table, positions=(), lengths=(), areas=()):
        table = table.copy()
        for name in positions:
            table[name] = to_voxels(table[name], b)
        for name in lengths:
            table[name] = table[name] * b
        for name in areas:
            table[name] = table[name] * factor**2  # integer counts stay integers
        return table

    cross = scaled(result.cross_sections, ("y", "x"), ("major", "minor", "centreline_shift_px"),
                   ("area", "intensity_area", "blob_area"))
    tracks = scaled(result.tracks, ("y", "x"), [c for c in ("major", "minor") if c in result.tracks],
                    [c for c in ("area",) if c in result.tracks])
    quality = scaled(result.quality, lengths=("largest_jump_px",))
    slices = scaled(result.slices, areas=("n_pixels",))
    worst = result.worst_slice
    if worst is not None:  # each compared pixel is a bin: its yx the bin's central voxel
        worst = {**worst, "yx": (worst["yx"] * factor + factor // 2).astype(np.int32), "bin_px": factor}
    return replace(result, cross_sections=cross, tracks=tracks, quality=quality, slices=slices, worst_slice=worst,
                   plan=plan)
