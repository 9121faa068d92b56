"""Read and write CT volumes as ``(z, y, x)`` arrays with their voxel size in mm.

Every reader returns a :class:`Volume`: the data (memory-mapped where the format
allows, read slice by slice on demand where it does not) and the voxel size
``(dz, dy, dx)`` in millimetres. Nothing is loaded before it is indexed, so a
volume of billions of voxels can be opened and streamed one slice at a time.

Formats
-------
- multi-page TIFF and BigTIFF, with ImageJ (``spacing``, ``unit`` and X/Y
  resolution) or OME (``PhysicalSize*``) voxel sizes, or TIFF resolution tags;
- a folder, or a glob pattern, of one TIFF per slice in natural order
  (``slice_2`` before ``slice_10``);
- NumPy ``.npy``;
- raw binary with an explicit shape, dtype and byte order;
- Zarr arrays and OME-Zarr groups, when ``zarr`` is installed.

A voxel size given by the caller always overrides the file's metadata.
"""

from __future__ import annotations

import contextlib
import glob
import logging
import math
import os
import re
import struct
import tempfile
import threading
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

import numpy as np

from .._shared.findings import Findings, issue
from .._shared.checks import PLAUSIBLE_VOXEL_MM, POSSIBLE_VOXEL_MM, parse_voxel_size

__all__ = [
    "Volume",
    "SliceStack",
    "read_volume",
    "write_volume",
    "parse_voxel_size",
    "volume_percentiles",
]

TIFF_SUFFIXES = (".tif", ".tiff")
RAW_SUFFIXES = (".raw", ".bin", ".vol", ".dat", ".img")

# Length units found in ImageJ, OME and Zarr metadata, in millimetres.
_UNIT_MM = {
    "mm": 1.0, "millimeter": 1.0, "millimetre": 1.0,
    "um": 1e-3, "µm": 1e-3, "μm": 1e-3, "\\u00b5m": 1e-3, "micron": 1e-3,
    "microns": 1e-3, "micrometer": 1e-3, "micrometre": 1e-3,
    "nm": 1e-6, "nanometer": 1e-6, "nanometre": 1e-6,
    "cm": 10.0, "centimeter": 10.0, "centimetre": 10.0,
    "m": 1000.0, "meter": 1000.0, "metre": 1000.0,
    "in": 25.4, "inch": 25.4, "inches": 25.4,
}

VOXEL_SIZE_HINT = "pass the voxel size with --voxel-size MM (or voxel_size= in Python)"


@dataclass(frozen=True)
class Volume:
    """A CT volume and what is known about it.

    Attributes
    ----------
    data : array-like, shape (z, y, x)
        ``numpy.memmap``, :class:`SliceStack` (read on demand), Zarr array or
        in-memory ``ndarray``. Index it (``data[k]``) to read slice ``k``.
    voxel_size_mm : tuple of float
        ``(dz, dy, dx)`` in millimetres.
    path : Path
        The file, folder or pattern the volume was read from.
    format : str
        ``"tiff"``, ``"tiff-stack"``, ``"npy"``, ``"raw"``, ``"zarr"`` or ``"array"``.
    access : str
        ``"memory-mapped"``, ``"lazy"`` (decoded slice by slice when indexed) or
        ``"in memory"``.
    voxel_size_source : str
        Where the voxel size came from (``"argument"``, ``"ImageJ metadata"``, ...).
    warnings : tuple of str
        What looked suspicious while reading (already issued as warnings).
    flags : tuple of str
        The flags those warnings put on results (``slice_numbering_gap``, ``slice_numbering_duplicate``,
        ``z_spacing_assumed``, ``implausible_voxel_size``); ``ctbundle analyze`` adds them to summary.json.
    """

    data: Any
    voxel_size_mm: tuple[float, float, float]
    path: Path
    format: str
    access: str
    voxel_size_source: str
    warnings: tuple[str, ...] = field(default=())
    flags: tuple[str, ...] = field(default=())

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(s) for s in self.data.shape)  # type: ignore[return-value]

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(self.data.dtype)

    @property
    def memmapped(self) -> bool:
        return self.access == "memory-mapped"

    @property
    def extent_mm(self) -> tuple[float, float, float]:
        """Physical size ``(z, y, x)`` in mm: number of voxels times voxel size."""
        return tuple(n * s for n, s in zip(self.shape, self.voxel_size_mm))  # type: ignore[return-value]

    def describe(self) -> list[tuple[str, str]]:
        """The volume as (label, text) lines: file, format, access, shape, voxel size, extent and the
        intensity percentiles of a subsample (``ctbundle info`` prints them)."""
        dz, dy, dx = self.voxel_size_mm
        ez, ey, ex = self.extent_mm
        nbytes = int(np.prod(self.shape)) * self.dtype.itemsize
        pct = volume_percentiles(self.data)
        return [
            ("volume", str(self.path)),
            ("format", self.format),
            ("access", f"{self.access} (memory-mapped: {'yes' if self.memmapped else 'no'})"),
            ("shape", f"z={self.shape[0]} y={self.shape[1]} x={self.shape[2]} ({nbytes / 2**20:.1f} MiB)"),
            ("dtype", str(self.dtype)),
            ("voxel size", f"dz={dz:.6g} dy={dy:.6g} dx={dx:.6g} mm (from {self.voxel_size_source})"),
            ("extent", f"z={ez:.4g} y={ey:.4g} x={ex:.4g} mm"),
            ("intensity", "  ".join(f"p{q:g}={v:.6g}" for q, v in pct.items()) + " (subsampled)"),
        ]


class SliceStack:
    """A read-only ``(z, y, x)`` array whose slices are decoded only when indexed.

    Used for compressed TIFFs and folders of slice files, which cannot be
    memory-mapped. ``stack[k]`` decodes slice ``k``; ``stack[a:b]`` decodes
    ``b - a`` slices; ``np.asarray(stack)`` decodes everything.
    """

    def __init__(self, read_slice: Callable[[int], np.ndarray], n_slices: int,
                 shape_yx: tuple[int, int], dtype: np.dtype, describe: str = ""):
        self._read_slice = read_slice
        self.shape = (int(n_slices), int(shape_yx[0]), int(shape_yx[1]))
        self.dtype = np.dtype(dtype)
        self.ndim = 3
        self._describe = describe

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return f"SliceStack(shape={self.shape}, dtype={self.dtype}{', ' + self._describe if self._describe else ''})"

    def _slice(self, k: int) -> np.ndarray:
        image = np.asarray(self._read_slice(k))
        if image.shape != self.shape[1:]:
            raise ValueError(f"slice {k} has shape {image.shape}, expected {self.shape[1:]} "
                             f"({self._describe})")
        return image.astype(self.dtype, copy=False)

    def __getitem__(self, key):
        if not isinstance(key, tuple):
            key = (key,)
        zkey, rest = key[0], key[1:]
        if isinstance(zkey, (int, np.integer)):
            k = int(zkey)
            if k < 0:
                k += self.shape[0]
            if not 0 <= k < self.shape[0]:
                raise IndexError(f"slice index {zkey} out of range for {self.shape[0]} slices")
            return self._slice(k)[rest] if rest else self._slice(k)
        indices = np.arange(self.shape[0])[zkey]
        out = np.empty((len(indices),) + self.shape[1:], self.dtype)
        for i, k in enumerate(indices):
            out[i] = self._slice(int(k))
        return out[(slice(None),) + rest] if rest else out

    def __array__(self, dtype=None, copy=None):
        out = self[:]
        return out if dtype is None else out.astype(dtype)


# --------------------------------------------------------------------------- voxel size

def _unit_to_mm(unit: str | None) -> float | None:
    if unit is None:
        return None
    key = str(unit).strip().lower()
    return _UNIT_MM.get(key, _UNIT_MM.get(key.replace("\u00b5", "µ")))


# --------------------------------------------------------------------------- public API

@dataclass(frozen=True)
class _RawLayout:
    """How a raw binary file lays out its samples (the options ``--shape``, ``--dtype``, ...)."""

    shape: Sequence[int] | None
    dtype: object
    byteorder: str
    offset: int


def _slice_files(folder: Path) -> list[Path]:
    """The TIFF slice files of a folder, in natural order (``slice_2`` before ``slice_10``)."""
    files = sorted((f for f in folder.iterdir() if f.suffix.lower() in TIFF_SUFFIXES and f.is_file()),
                   key=lambda f: _natural_key(f.name))
    if not files:
        raise ValueError(f"{folder}: the folder holds no .tif/.tiff slice files")
    return files


# the readers, in the order a path is tried: (format, whether it applies, read it -> (data, voxel size from the
# metadata or None, where that came from, how the data are accessed))
_READERS = (
    ("zarr", lambda p, layout: _is_zarr(p), lambda p, layout, key, found: _read_zarr(p, key)),
    ("tiff-stack", lambda p, layout: p.is_dir(),
     lambda p, layout, key, found: _read_tiff_files(_slice_files(p), str(p), found)),
    ("tiff", lambda p, layout: p.suffix.lower() in TIFF_SUFFIXES, lambda p, layout, key, found: _read_tiff(p, found)),
    ("npy", lambda p, layout: p.suffix.lower() == ".npy", lambda p, layout, key, found: _read_npy(p)),
    ("raw", lambda p, layout: p.suffix.lower() in RAW_SUFFIXES or layout.shape is not None,
     lambda p, layout, key, found: _read_raw(p, layout.shape, layout.dtype, layout.byteorder, layout.offset)),
)


def _read_any(text: str, layout: _RawLayout, key, found):
    """``(format, reader's result)`` for the path or glob pattern ``text``: the first of :data:`_READERS` that
    applies, or a glob's TIFF files as one stack."""
    if any(ch in text for ch in "*?[") and not Path(text).exists():
        files = sorted(glob.glob(text), key=_natural_key)
        files = [f for f in files if f.lower().endswith(TIFF_SUFFIXES)]
        if not files:
            raise ValueError(f"{text}: the pattern matches no TIFF files")
        return "tiff-stack", _read_tiff_files([Path(f) for f in files], text, found)
    p = Path(text)
    if not p.exists():
        raise ValueError(f"{p}: no such file or folder")
    for fmt, applies, read in _READERS:
        if applies(p, layout):
            return fmt, read(p, layout, key, found)
    raise ValueError(f"{p}: unknown volume format (expected .tif/.tiff, a folder of TIFFs, "
                     f".npy, .zarr, or raw with shape and dtype)")


def _voxel_size(text: str, override, meta_vs, source: str, found) -> tuple[tuple[float, float, float], str]:
    """The voxel size (the argument's, else the metadata's, checked) and where it came from; an implausible one
    joins ``found`` with its flag."""
    if override is not None:
        voxel_size_mm, source = override, "argument"
    elif meta_vs is not None:
        values = np.asarray(meta_vs, dtype=float)
        if not np.all(np.isfinite(values)) or np.any(values <= 0):
            raise ValueError(f"{text}: the {source} give a voxel size of {tuple(float(v) for v in values)} mm, "
                             f"not a positive length; {VOXEL_SIZE_HINT}")
        if np.any(values < POSSIBLE_VOXEL_MM[0]) or np.any(values > POSSIBLE_VOXEL_MM[1]):
            raise ValueError(f"{text}: the {source} give a voxel size of {tuple(float(v) for v in values)} mm, "
                             f"outside what any scanner makes ({POSSIBLE_VOXEL_MM[0]:g} to {POSSIBLE_VOXEL_MM[1]:g} "
                             f"mm); {VOXEL_SIZE_HINT}")
        voxel_size_mm = tuple(float(v) for v in values)
    else:
        raise ValueError(f"{text}: the file carries no voxel size; {VOXEL_SIZE_HINT}")
    low, high = PLAUSIBLE_VOXEL_MM
    if any(not low <= v <= high for v in voxel_size_mm):
        found.add(f"{text}: a voxel size of {voxel_size_mm} mm ({source}) is implausible for a CT scan "
                  f"of filaments ({low:g} to {high:g} mm): check the metadata or voxel_size (--voxel-size)",
                  "implausible_voxel_size")
    return voxel_size_mm, source


def read_volume(path, *, voxel_size=None, shape: Sequence[int] | None = None,
                dtype=None, byteorder: Literal["little", "big"] = "little", offset: int = 0,
                key: str | None = None) -> Volume:
    """Open a CT volume as a ``(z, y, x)`` array with its voxel size in mm.

    Parameters
    ----------
    path : str or Path
        A TIFF file, a folder of per-slice TIFFs, a glob pattern such as
        ``"scan/slice_*.tif"``, a ``.npy`` file, a raw binary file or a Zarr store.
    voxel_size : float or (dz, dy, dx), optional
        Voxel size in mm; overrides the file's metadata. Required for formats
        without metadata (``.npy``, raw) and for TIFFs without a calibration.
    shape : (z, y, x), optional
        Shape of a raw binary file (required for raw).
    dtype : numpy dtype, optional
        Sample type of a raw binary file (required for raw), e.g. ``"uint16"``.
    byteorder : {"little", "big"}
        Byte order of a raw binary file.
    offset : int
        Bytes to skip at the start of a raw file (a header).
    key : str, optional
        Name of the array inside a Zarr group with several arrays.

    Returns
    -------
    Volume
        ``volume.data`` is memory-mapped (uncompressed TIFF, npy, raw) or read
        slice by slice on demand (compressed TIFF, slice folders, Zarr).

    Raises
    ------
    ValueError
        With a one-line message naming the file and the problem: missing path,
        folder without TIFFs, a file that is not a TIFF, truncated data, slices of
        different shapes, 2D or RGB data, raw size mismatch, no voxel size.

    Examples
    --------
    >>> vol = read_volume("sample_volumes/n04_theta720.tif")    # doctest: +SKIP
    >>> vol.shape, vol.voxel_size_mm                            # doctest: +SKIP
    ((250, 96, 96), (0.23, 0.23, 0.23))
    """
    text = str(path)
    override = parse_voxel_size(voxel_size) if voxel_size is not None else None
    found = Findings()
    layout = _RawLayout(shape, dtype, byteorder, offset)
    fmt, (data, meta_vs, source, access) = _read_any(text, layout, key, found)
    data = _check_3d(data, text)
    voxel_size_mm, source = _voxel_size(text, override, meta_vs, source, found)
    issue(found.messages)
    return Volume(data=data, voxel_size_mm=voxel_size_mm, path=Path(text), format=fmt,
                  access=access, voxel_size_source=source, warnings=tuple(found.messages),
                  flags=tuple(found.flags))


def write_volume(path, volume, voxel_size, *, compression: Literal["zlib"] | None = None,
                 overwrite: bool = True) -> Path:
    """Write a ``(z, y, x)`` volume as an ImageJ hyperstack TIFF that Fiji opens to scale.

    Parameters
    ----------
    path : str or Path
        Output ``.tif`` file.
    volume : array-like, shape (z, y, x)
        Any array with ``shape``, ``dtype`` and slice indexing (a :class:`Volume`'s
        ``data``, a memmap, an ndarray). Written slice by slice, so a memory-mapped
        input is never loaded whole.
    voxel_size : float or (dz, dy, dx)
        Voxel size in mm, stored as ImageJ ``spacing`` and X/Y resolution with
        unit ``mm``.
    compression : {None, "zlib"}
        ``"zlib"`` (deflate) compresses losslessly; Fiji reads it natively.
    overwrite : bool
        If False, refuse to replace an existing file.

    Returns
    -------
    Path
        The file written.

    Notes
    -----
    ImageJ stores uint8, uint16 and float32. Other integer types are written as
    float32 when that is lossless (values below 2**24 in magnitude), bool as uint8;
    anything else is refused rather than silently rounded. The file is written
    to a temporary name and renamed when complete, so an interrupted write never
    leaves a file that looks whole.

    Examples
    --------
    >>> import tempfile, pathlib, numpy as np, ctbundle as cb
    >>> path = cb.write_volume(pathlib.Path(tempfile.mkdtemp()) / "v.tif", np.zeros((4, 8, 8), np.uint16),
    ...                        (0.2, 0.1, 0.1))
    >>> vol = cb.read_volume(path)
    >>> vol.shape, vol.voxel_size_mm
    ((4, 8, 8), (0.2, 0.1, 0.1))
    """
    import tifffile

    path = Path(path)
    dz, dy, dx = parse_voxel_size(voxel_size)
    if compression not in (None, "zlib", "none"):
        raise ValueError(f"compression must be None or 'zlib', got {compression!r}")
    compression = None if compression == "none" else compression
    if getattr(volume, "ndim", None) != 3:
        raise ValueError(f"volume must be a 3D (z, y, x) array, got shape {getattr(volume, 'shape', '?')}")
    if path.exists() and not overwrite:
        raise ValueError(f"{path}: exists already; choose another name or allow overwriting")
    if not path.parent.exists():
        raise ValueError(f"{path.parent}: output folder does not exist")
    dtype = _imagej_dtype(volume)
    nz = volume.shape[0]

    def pages():
        for k in range(nz):
            yield np.asarray(volume[k]).astype(dtype, copy=False)

    nbytes = int(np.prod(volume.shape)) * dtype.itemsize
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        if compression and nbytes > 3_900_000_000:
            # ImageJ's own format cannot hold compressed data beyond 4 GB: write an
            # OME BigTIFF, which Fiji opens (Bio-Formats) with the same scale.
            tifffile.imwrite(tmp, pages(), shape=volume.shape, dtype=dtype, bigtiff=True, ome=True,
                           compression=compression,
                           metadata={"axes": "ZYX", "PhysicalSizeZ": dz, "PhysicalSizeY": dy,
                                     "PhysicalSizeX": dx, "PhysicalSizeZUnit": "mm",
                                     "PhysicalSizeYUnit": "mm", "PhysicalSizeXUnit": "mm"})
        else:
            tifffile.imwrite(tmp, pages(), shape=volume.shape, dtype=dtype, imagej=True,
                           resolution=(1.0 / dx, 1.0 / dy), compression=compression,
                           metadata={"spacing": dz, "unit": "mm", "axes": "ZYX"})
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes the file private; give it the usual permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def volume_percentiles(data, q=(0.1, 1, 50, 99, 99.9), *, max_samples: int = 2_000_000) -> dict[float, float]:
    """Intensity percentiles from an evenly strided subsample of the volume.

    Reads at most about ``max_samples`` voxels from at most 64 slices, so it is
    cheap on a volume of any size.
    """
    nz, ny, nx = data.shape
    slices = np.unique(np.linspace(0, nz - 1, min(nz, 64)).round().astype(int))
    per_slice = max(1, max_samples // len(slices))
    step = max(1, int(math.sqrt(ny * nx / per_slice)))
    samples = np.concatenate([np.asarray(data[int(k)])[::step, ::step].ravel() for k in slices])
    values = np.percentile(samples.astype(np.float64), q)
    return {float(qi): float(v) for qi, v in zip(q, values)}


# --------------------------------------------------------------------------- helpers

def _natural_key(name: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", str(name))]


def _imagej_dtype(volume) -> np.dtype:
    dtype = np.dtype(volume.dtype)
    if dtype in (np.uint8, np.uint16, np.float32):
        return dtype
    if dtype == bool:
        return np.dtype(np.uint8)
    if dtype.kind == "f":
        return np.dtype(np.float32)
    if dtype.kind in "iu":
        info = np.iinfo(dtype)
        if max(abs(int(info.min)), int(info.max)) < 2**24:
            return np.dtype(np.float32)
        raise ValueError(f"volume dtype {dtype} cannot be stored losslessly in an ImageJ TIFF; "
                         f"cast it to uint16 or float32 first")
    raise ValueError(f"volume dtype {dtype} cannot be written as an ImageJ TIFF")


def _check_3d(data, name: str):
    shape = tuple(data.shape)
    if len(shape) == 2:
        raise ValueError(f"{name}: is a 2D image of shape {shape}; ctbundle needs a 3D (z, y, x) volume")
    if len(shape) == 4 and shape[-1] in (3, 4):
        raise ValueError(f"{name}: holds RGB(A) data of shape {shape}; convert it to a grayscale stack")
    if len(shape) != 3:
        raise ValueError(f"{name}: has {len(shape)} dimensions {shape}; ctbundle needs a 3D (z, y, x) volume")
    if min(shape) < 1:
        raise ValueError(f"{name}: is empty (shape {shape})")
    kind = np.dtype(data.dtype).kind
    if kind == "c":
        raise ValueError(f"{name}: holds complex samples ({data.dtype}); save the magnitude or the real part as a "
                         f"real-valued volume")
    if kind not in "biuf":
        raise ValueError(f"{name}: holds samples of type {data.dtype}; ctbundle needs numbers (integers or floats)")
    return data


def open_tiff(path: Path):
    import tifffile

    with tiff_errors(path):
        return tifffile.TiffFile(path)


class _Collect(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(record.getMessage())


@contextlib.contextmanager
def tiff_errors(path: Path, found: Findings | None = None):
    """Turn tifffile's and struct's complaints about a broken file into one line naming it; what tifffile
    logs on the way (an invalid page offset, odd metadata) is kept off the terminal and, if the file is
    read after all, joins ``found`` (named by the file)."""
    import tifffile

    log = logging.getLogger("tifffile")
    collect, propagate = _Collect(), log.propagate
    log.addHandler(collect)
    log.propagate = False
    try:
        yield
        if found is not None:
            for m in dict.fromkeys(collect.messages):
                found.add(f"{path}: tifffile: {m}")
    except tifffile.TiffFileError as exc:
        raise ValueError(f"{path}: is not a readable TIFF file ({exc})") from None
    except (OSError, EOFError, struct.error, IndexError, KeyError) as exc:
        raise ValueError(f"{path}: could not be read as TIFF, it may be truncated ({exc})") from None
    finally:
        log.removeHandler(collect)
        log.propagate = propagate


def tiff_series(tif, path: Path):
    """The first image series of a TIFF as (series, stack shape, is_rgb)."""
    if not tif.series:
        raise ValueError(f"{path}: the TIFF contains no image data")
    series = tif.series[0]
    axes, shape = series.axes, tuple(series.shape)
    if "S" in axes and shape[axes.index("S")] > 1:
        raise ValueError(f"{path}: holds RGB data (axes {axes}, shape {shape}); convert it to a grayscale stack")
    if "C" in axes and shape[axes.index("C")] > 1:
        if "Z" not in axes and "T" not in axes:  # tifffile.imwrite(imagej=True) of a 3D array without axes
            raise ValueError(f"{path}: its ImageJ header calls its {shape[axes.index('C')]} images channels, not "
                             f"z slices (axes {axes}); if they are slices, save it as a z stack (in Python: "
                             f"tifffile.imwrite(..., imagej=True, metadata={{'axes': 'ZYX'}}))")
        raise ValueError(f"{path}: holds {shape[axes.index('C')]} channels (axes {axes}); "
                         f"save one channel as a grayscale stack")
    kept = [(a, s) for a, s in zip(axes, shape) if s > 1 or a in "YX"]
    return series, tuple(s for _, s in kept)


def _check_tiff_complete(tif, series, path: Path) -> None:
    size = path.stat().st_size
    if series.dataoffset is not None:
        if series.dataoffset + series.nbytes > size:
            raise ValueError(f"{path}: is truncated: the image data need {series.dataoffset + series.nbytes} "
                             f"bytes but the file has {size}")
        return
    pages = list(series.pages)
    whole = 0  # pages before the first missing or cut one
    for page in pages:
        ends = [] if page is None else [o + c for o, c in zip(page.dataoffsets, page.databytecounts) if c]
        if page is None or (ends and max(ends) > size):
            break
        whole += 1
    announced = max(len(pages), int((tif.imagej_metadata or {}).get("images") or 0))
    if whole < announced:
        raise ValueError(f"{path}: is truncated: it holds {whole} whole images of the {announced} it announces "
                         f"(the file ends at {size} bytes); copy or export it again")


# the largest ratio of decoded to stored bytes each TIFF codec can reach (deflate's limit is 1032:1, LZW's
# 12-bit codes about 2700:1, PackBits 64:1): a page declaring more than that is not in the file
_CODEC_RATIO = {5: 3000.0, 8: 1100.0, 32946: 1100.0, 50013: 1100.0, 32773: 70.0}


def memory_limit_bytes() -> int:
    """The memory a process may use here: the physical memory, or the address-space limit (``ulimit -v``) if
    lower."""
    import resource

    limit = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    soft = resource.getrlimit(resource.RLIMIT_AS)[0]
    return int(min(limit, soft)) if soft not in (resource.RLIM_INFINITY, -1) and soft > 0 else int(limit)


def _check_tiff_declared(tif, series, shape, path: Path) -> None:
    """Refuse, from the header alone, a TIFF whose declared image the file cannot hold (more bytes than its
    codec can decode from what is stored) or whose one slice would not fit in memory: nothing is allocated."""
    page = tif.pages[0]
    itemsize = np.dtype(series.dtype).itemsize
    slice_bytes = int(np.prod(shape[-2:], dtype=np.int64)) * itemsize
    declared = " x ".join(map(str, shape))
    stored = sum(int(c) for c in (getattr(page, "databytecounts", None) or ()))
    ratio = _CODEC_RATIO.get(int(getattr(page, "compression", 1) or 1))
    if ratio is not None and stored and slice_bytes > ratio * stored:
        raise ValueError(f"{path}: declares {declared} pixels of {series.dtype} ({slice_bytes / 1e9:.3g} GB per "
                         f"slice), more than its {stored} stored bytes can decode to: the header is corrupt or "
                         f"forged; export the volume again")
    memory = memory_limit_bytes()
    if slice_bytes > memory // 2:
        raise ValueError(f"{path}: declares slices of {shape[-2]} x {shape[-1]} pixels of "
                         f"{series.dtype} ({slice_bytes / 1e9:.3g} GB each), more than half the memory this "
                         f"process may use ({memory / 1e9:.3g} GB); ctbundle reads one slice at a "
                         f"time: crop or bin the volume, or use a larger machine")


# resolutions in pixels per inch that image programs write by default (screen and print), not a scan's pixel size
_PLACEHOLDER_DPI = (72.0, 96.0, 150.0, 300.0, 600.0)


def _placeholder_resolution(path, xres, yres, unit_mm, found: Findings) -> None:
    """Flag ``voxel_size_doubtful`` where the resolution is one that programs write by default, in inches."""
    if unit_mm == 25.4 and round(xres, 6) == round(yres, 6) and round(xres, 6) in _PLACEHOLDER_DPI:
        dx = unit_mm / xres
        found.add(f"{path}: its resolution says {xres:g} pixels per inch, what programs write when they know no "
                  f"pixel size: the voxel size {dx:g} mm, and with it every length, area and rate ctbundle reports "
                  f"(all scale by the true size over {dx:g} mm), is doubtful; give --voxel-size",
                  "voxel_size_doubtful")


def tiff_voxel_size(tif, path: Path, found: Findings):
    """Voxel size (dz, dy, dx) in mm from OME, ImageJ or resolution tags, or None."""
    if tif.is_ome and tif.ome_metadata:
        vs = _ome_voxel_size(tif.ome_metadata)
        if vs is not None:
            return vs, "OME metadata"
    page = tif.pages[0]
    xres, yres = (float(v) for v in page.resolution)
    if tif.is_imagej:
        ij = tif.imagej_metadata or {}
        unit_mm = _unit_to_mm(ij.get("unit"))
        if unit_mm is None or xres <= 0 or yres <= 0:
            return None, ""
        dx, dy = unit_mm / xres, unit_mm / yres
        _placeholder_resolution(path, xres, yres, unit_mm, found)
        if "spacing" in ij:
            return (float(ij["spacing"]) * unit_mm, dy, dx), "ImageJ metadata"
        found.add(f"{path}: ImageJ metadata give no z spacing; assuming dz = dx = {dx:g} mm", "z_spacing_assumed")
        return (dx, dy, dx), "ImageJ metadata (dz assumed equal to dx)"
    unit_mm = {2: 25.4, 3: 10.0}.get(int(page.resolutionunit))
    if unit_mm is None or xres <= 0 or yres <= 0:
        return None, ""
    dx, dy = unit_mm / xres, unit_mm / yres
    _placeholder_resolution(path, xres, yres, unit_mm, found)
    found.add(f"{path}: TIFF resolution tags give no z spacing; assuming dz = dx = {dx:g} mm", "z_spacing_assumed")
    return (dx, dy, dx), "TIFF resolution tags (dz assumed equal to dx)"


def _ome_voxel_size(xml: str):
    import xml.etree.ElementTree as ET

    try:
        root = ET.fromstring(xml)
    except ET.ParseError:
        return None
    pixels = next((el for el in root.iter() if el.tag.endswith("Pixels")), None)
    if pixels is None:
        return None
    sizes = []
    for ax in "ZYX":
        value = pixels.get(f"PhysicalSize{ax}")
        if value is None:
            return None
        unit_mm = _unit_to_mm(pixels.get(f"PhysicalSize{ax}Unit", "µm"))
        if unit_mm is None:
            return None
        sizes.append(float(value) * unit_mm)
    return tuple(sizes)


def _read_tiff(path: Path, found: Findings):
    import tifffile

    with tiff_errors(path, found), open_tiff(path) as tif:
        series, shape = tiff_series(tif, path)
        _check_tiff_complete(tif, series, path)
        _check_tiff_declared(tif, series, shape, path)
        voxel_size, source = tiff_voxel_size(tif, path, found)
        if len(shape) != 3:
            return np.empty(shape, series.dtype), voxel_size, source, "in memory"
        if series.dataoffset is not None:
            try:
                data = tifffile.memmap(path, mode="r", series=0)
                return data.reshape(shape), voxel_size, source, "memory-mapped"
            except ValueError:
                pass  # not memory-mappable after all (odd byte order or layout): decode pages
        pages = list(series.pages)
        if len(pages) != shape[0]:
            raise ValueError(f"{path}: {len(pages)} pages for a stack of {shape[0]} slices; "
                             f"ctbundle reads stacks stored one slice per page")
        stack = SliceStack(_TiffPageReader(path), shape[0], shape[1:], series.dtype, describe=str(path))
        return stack, voxel_size, source, "lazy"


class _TiffPageReader:
    """Decode page k of a multi-page TIFF.

    Each thread opens its own file handle (a shared handle's seek-and-read races under threads);
    handles are reopened after pickling, and closed together when the reader is collected.
    """

    def __init__(self, path: Path):
        self.path = path
        self._open()

    def _open(self):
        self._local = threading.local()
        self._handles = []  # every thread's handle, closed when the reader goes
        weakref.finalize(self, _close_all, self._handles)

    def __getstate__(self):
        return {"path": self.path}

    def __setstate__(self, state):
        self.path = state["path"]
        self._open()

    def __call__(self, k: int) -> np.ndarray:
        tif = getattr(self._local, "tif", None)
        if tif is None:
            import tifffile

            tif = self._local.tif = tifffile.TiffFile(self.path)
            self._handles.append(tif)
        return tif.series[0].pages[k].asarray()


def _close_all(handles: list) -> None:
    for handle in handles:
        handle.close()


def _read_one_tiff_slice(path: Path) -> np.ndarray:
    import tifffile

    try:
        return tifffile.imread(path)
    except Exception as exc:  # a slice that fails late: name it
        raise ValueError(f"{path}: could not be decoded ({exc})") from None


def _read_tiff_files(files: list[Path], name: str, found: Findings):
    shapes = {}
    first_dtype = None
    voxel_size, source = None, ""
    for k, f in enumerate(files):
        with open_tiff(f) as tif, tiff_errors(f):
            series, shape = tiff_series(tif, f)
            if k == 0:
                first_dtype = series.dtype
                voxel_size, source = tiff_voxel_size(tif, f, found)
                if len(shape) != 2:
                    raise ValueError(f"{f}: a slice file must hold one 2D image, found shape {shape}")
            _check_tiff_complete(tif, series, f)
            if k == 0:
                _check_tiff_declared(tif, series, shape, f)
        shapes.setdefault(shape, f)
        if len(shapes) > 1:
            (s0, f0), (s1, f1) = list(shapes.items())[:2]
            raise ValueError(f"{f1}: slice of shape {s1} differs from {f0.name} of shape {s0}; "
                             f"all slices must have the same shape")
    _warn_numbering_gaps(files, name, found)
    if voxel_size is not None:
        source = f"{source} of {files[0].name}"
    stack = SliceStack(_FileSliceReader(files), len(files), next(iter(shapes)), first_dtype,
                       describe=f"{len(files)} files in {name}")
    return stack, voxel_size, source, "lazy"


class _FileSliceReader:
    def __init__(self, files: list[Path]):
        self.files = files

    def __call__(self, k: int) -> np.ndarray:
        return _read_one_tiff_slice(self.files[k])


def _warn_numbering_gaps(files: list[Path], name: str, found: Findings) -> None:
    numbers = []
    for f in files:
        digits = re.findall(r"\d+", f.stem)
        if not digits:
            return
        numbers.append(int(digits[-1]))
    numbers = np.array(numbers)
    if len(numbers) < 2:
        return
    steps = np.diff(numbers)
    if np.any(steps == 0):
        found.add(f"{name}: two slice files carry the same number; check the slice order", "slice_numbering_duplicate")
        return
    bad = np.flatnonzero(steps != 1)
    if bad.size:
        gaps = ", ".join(f"{numbers[i]}->{numbers[i + 1]}" for i in bad[:5])
        missing = int(np.sum(steps[bad] - 1))
        found.add(f"{name}: gap in the slice numbering ({gaps}; {missing} slice(s) missing); "
                  f"z spacing across the gap is wrong", "slice_numbering_gap")


def _read_npy(path: Path):
    try:
        data = np.load(path, mmap_mode="r", allow_pickle=False)
        access = "memory-mapped"
    except ValueError as exc:
        raise ValueError(f"{path}: is not a readable .npy array ({exc})") from None
    except OSError as exc:
        raise ValueError(f"{path}: could not be read as .npy, it may be truncated ({exc})") from None
    if data.dtype.fields is not None:
        raise ValueError(f"{path}: holds a structured array; ctbundle needs a plain 3D array")
    return data, None, "", access


def _read_raw(path: Path, shape, dtype, byteorder: str, offset: int):
    if shape is None or dtype is None:
        raise ValueError(f"{path}: a raw file needs its shape and dtype "
                         f"(--shape Z Y X --dtype uint16 [--byteorder little|big])")
    shape = tuple(int(s) for s in shape)
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"{path}: raw shape must be three positive sizes (z, y, x), got {shape}")
    orders = {"little": "<", "<": "<", "big": ">", ">": ">"}
    if byteorder not in orders:
        raise ValueError(f"byteorder must be 'little' or 'big', got {byteorder!r}")
    try:
        dt = np.dtype(dtype).newbyteorder(orders[byteorder])
    except TypeError:
        raise ValueError(f"{path}: unknown raw dtype {dtype!r}") from None
    expected = int(np.prod(shape)) * dt.itemsize
    size = path.stat().st_size - int(offset)
    if size != expected:
        raise ValueError(f"{path}: holds {size} bytes after the {offset}-byte header but shape {shape} of "
                         f"{np.dtype(dtype).name} needs {expected}; check --shape, --dtype and the header offset")
    data = np.memmap(path, dtype=dt, mode="r", shape=shape, offset=int(offset))
    return data, None, "", "memory-mapped"


def _is_zarr(path: Path) -> bool:
    if path.suffix.lower() == ".zarr":
        return True
    return path.is_dir() and any((path / m).exists() for m in (".zarray", ".zgroup", "zarr.json"))


def _read_zarr(path: Path, key: str | None):
    try:
        import zarr
    except ImportError:
        raise ValueError(f"{path}: reading Zarr needs the zarr package (pip install zarr)") from None
    try:
        node = zarr.open(str(path), mode="r")
    except Exception as exc:
        raise ValueError(f"{path}: is not a readable Zarr store ({exc})") from None
    attrs = dict(node.attrs)
    if hasattr(node, "shape"):  # an array
        return _squeeze_leading(node, path), _zarr_voxel_size(attrs, None), "Zarr attributes", "lazy"
    multiscales = attrs.get("multiscales") or attrs.get("ome", {}).get("multiscales")
    if key is None and multiscales:
        key = multiscales[0]["datasets"][0]["path"]
    if key is None:
        names = sorted(name for name, _ in node.arrays())
        if len(names) != 1:
            raise ValueError(f"{path}: the Zarr group holds {len(names)} arrays ({', '.join(names)}); "
                             f"name one with --key (key= in Python)")
        key = names[0]
    try:
        array = node[key]
    except KeyError:
        raise ValueError(f"{path}: the Zarr group has no array {key!r}") from None
    voxel_size = _zarr_voxel_size(dict(array.attrs), None) or _zarr_voxel_size(attrs, key)
    return _squeeze_leading(array, path), voxel_size, "Zarr attributes", "lazy"


def _squeeze_leading(array, path: Path):
    """OME-Zarr stores (t, c, z, y, x); view singleton leading axes as a (z, y, x) stack."""
    extra = array.ndim - 3
    if extra <= 0:
        return array
    if any(s != 1 for s in array.shape[:extra]):
        raise ValueError(f"{path}: Zarr array of shape {tuple(array.shape)} has more than one "
                         f"time point or channel; ctbundle needs a single (z, y, x) volume")
    lead = (0,) * extra
    return SliceStack(lambda k: array[lead + (k,)], array.shape[extra], tuple(array.shape[-2:]),
                      array.dtype, describe=str(path))


def _zarr_voxel_size(attrs: dict, key: str | None):
    if "voxel_size_mm" in attrs:
        return parse_voxel_size(attrs["voxel_size_mm"], name="Zarr attribute voxel_size_mm")
    multiscales = attrs.get("multiscales") or attrs.get("ome", {}).get("multiscales")
    if not multiscales:
        return None
    ms = multiscales[0]
    axes = ms.get("axes", [])
    datasets = ms.get("datasets", [])
    dataset = next((d for d in datasets if d.get("path") == key), datasets[0] if datasets else None)
    if dataset is None:
        return None
    scale = next((t["scale"] for t in dataset.get("coordinateTransformations", []) if t.get("type") == "scale"),
                 None)
    if scale is None or len(scale) != len(axes):
        return None
    sizes = {}
    for ax, s in zip(axes, scale):
        name = ax["name"] if isinstance(ax, dict) else str(ax)
        unit = ax.get("unit") if isinstance(ax, dict) else None
        unit_mm = _unit_to_mm(unit) if unit else None
        if name in ("z", "y", "x"):
            if unit_mm is None:
                return None
            sizes[name] = float(s) * unit_mm
    if set(sizes) != {"z", "y", "x"}:
        return None
    return sizes["z"], sizes["y"], sizes["x"]
