"""Instance labels: every foreground voxel gets the id of the filament whose tracked section claims it.

A tracked section is the oblique cut of slice z through a cylinder of the filament's diameter along
its tracked path (``tracks.csv``): centred on the track, semi-minor axis the radius, semi-major axis
``radius * sqrt(1 + |s|^2)`` along the path's slope ``s = (dy/dz, dx/dz)`` (physical units; the
sections the tracker fits). A foreground pixel (the tracker's own segmentation of the slice,
:func:`ctbundle.segment.segment_slice`) belongs to the section in whose ellipse it lies deepest,
measured in units of that ellipse (``q = 1`` on its rim), if that is at most :data:`REACH` (a blurred
edge and a fitted centre reach a little beyond the rim); foreground no section reaches is
:data:`UNEXPLAINED`, background 0. Label ``i + 1`` is filament ``i`` of ``tracks.csv``.

The volume is labelled slice by slice and written as it goes (memory flat in nz): an OME-Zarr
(``labels.zarr``: one array ``0`` of uint16, chunks of 16 slices, the voxel size in the multiscales
metadata and in ``voxel_size_mm``) or an ImageJ TIFF stack (``labels.tif``, spacing in mm), both read
back by :func:`ctbundle.read_volume` with their voxel size.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

from ._slices import SegmentationPlan, segment_slice

__all__ = ["UNEXPLAINED", "REACH", "track_sections", "slice_labels", "iter_labels", "write_labels",
           "LABEL_FORMATS"]

UNEXPLAINED = 65535   # foreground that no tracked section claims (a speck, a clamp, a lost filament)
REACH = 1.3           # how far beyond its rim (in units of the ellipse) a section claims foreground
_NEAREST = 4          # sections compared for each pixel (the nearest centres)
LABEL_FORMATS = ("zarr", "tif")


def track_sections(tracks: pd.DataFrame, voxel_size_mm) -> pd.DataFrame:
    """The tracked sections, one row per filament and slice: ``z, filament, y, x`` (voxels) and the
    path's slope ``slope_y, slope_x`` (mm per mm along z), from ``tracks.csv``."""
    dz, dy, dx = (float(v) for v in voxel_size_mm)
    parts = []
    for _, t in tracks.sort_values(["filament", "z"]).groupby("filament"):
        z = t.z.to_numpy(float)
        one = t[["z", "filament", "y", "x"]].copy()
        if len(t) > 1:
            one["slope_y"] = np.gradient(t.y.to_numpy(float), z) * dy / dz
            one["slope_x"] = np.gradient(t.x.to_numpy(float), z) * dx / dz
        else:
            one["slope_y"] = one["slope_x"] = 0.0
        parts.append(one)
    columns = ["z", "filament", "y", "x", "slope_y", "slope_x"]
    return pd.concat(parts, ignore_index=True)[columns] if parts else pd.DataFrame(columns=columns)


def slice_labels(coords: np.ndarray, sections: pd.DataFrame, radius_mm: float, spacing_yx, shape_yx) -> np.ndarray:
    """The label image (uint16, ``shape_yx``) of one slice: foreground pixels ``coords`` (P, 2; y, x)
    assigned to ``sections`` (rows of :func:`track_sections` for this slice); pixels ``spacing_yx`` mm."""
    out = np.zeros(shape_yx, np.uint16)
    if len(coords) == 0:
        return out
    if len(sections) == 0:
        out[coords[:, 0], coords[:, 1]] = UNEXPLAINED
        return out
    scale = np.asarray(spacing_yx, float)
    centres = sections[["y", "x"]].to_numpy(float) * scale
    slope = sections[["slope_y", "slope_x"]].to_numpy(float)
    norm = np.hypot(slope[:, 0], slope[:, 1])
    u = np.where(norm[:, None] > 1e-9, slope / np.maximum(norm, 1e-9)[:, None], [1.0, 0.0])
    v = np.column_stack([u[:, 1], -u[:, 0]])
    a, b = radius_mm * np.sqrt(1.0 + norm**2), np.full(len(sections), radius_mm)
    points = coords * scale
    k = min(_NEAREST, len(sections))
    _, near = cKDTree(centres).query(points, k=k)
    near = near.reshape(len(coords), k)
    rel = points[:, None, :] - centres[near]                      # (P, k, 2) mm
    q = ((np.einsum("pkj,pkj->pk", rel, u[near]) / a[near]) ** 2
         + (np.einsum("pkj,pkj->pk", rel, v[near]) / b[near]) ** 2)
    best = np.argmin(q, axis=1)
    rows = np.arange(len(coords))
    ids = sections.filament.to_numpy(int)[near[rows, best]] + 1
    out[coords[:, 0], coords[:, 1]] = np.where(q[rows, best] <= REACH**2, ids, UNEXPLAINED).astype(np.uint16)
    return out


def iter_labels(volume, tracks: pd.DataFrame, plan: SegmentationPlan, voxel_size_mm, *, progress: bool = False):
    """The label image of every slice of ``volume``, in order (see the module docstring).

    Parameters
    ----------
    volume : array-like (z, y, x)
        Read one slice at a time.
    tracks : DataFrame
        ``filament, z, y, x`` (voxels): the tracks of :func:`ctbundle.track_volume`.
    plan : SegmentationPlan
        The segmentation the tracks were made with (``TrackingResult.plan``).
    voxel_size_mm : (dz, dy, dx)
    progress : bool

    Yields
    ------
    ndarray (y, x) of uint16
        0 background, the filament id + 1 for each tracked section, 65535 for filament no section
        claims.

    Examples
    --------
    >>> import numpy as np, ctbundle as cb
    >>> vol, truth = cb.make_phantom(n_filaments=2, theta_deg=720, voxel_size_mm=0.5, rng=1)
    >>> result = cb.track_volume(vol, truth.voxel_size_mm, n_filaments=2)
    >>> first = next(cb.iter_labels(vol, result.tracks, result.plan, truth.voxel_size_mm))
    >>> first.shape == vol.shape[1:], sorted(np.unique(first).tolist())
    (True, [0, 1, 2])
    """
    from .._shared.checks import check_table, check_volume_3d
    from ..io import parse_voxel_size

    check_volume_3d(volume)
    check_table("tracks", tracks, ("filament", "z", "y", "x"), "the tracks of ctbundle.track_volume (tracks.csv)")
    voxel_size_mm = parse_voxel_size(voxel_size_mm, name="voxel_size_mm")
    return _label_slices(volume, tracks, plan, voxel_size_mm, progress)  # checked now, labelled as iterated


def _label_slices(volume, tracks, plan, voxel_size_mm, progress):
    from tqdm.auto import tqdm

    nz, ny, nx = volume.shape
    spacing_yx = tuple(float(v) for v in voxel_size_mm[1:])
    radius_mm = 0.5 * float(plan.diameter_px) * min(spacing_yx)
    sections = track_sections(tracks, voxel_size_mm).sort_values("z", kind="stable", ignore_index=True)
    bounds = np.searchsorted(sections.z.to_numpy(), np.arange(nz + 1))  # slice z: rows bounds[z]:bounds[z + 1]
    for z in tqdm(range(nz), desc="labels", unit="slice", disable=not progress):
        blobs = segment_slice(np.asarray(volume[z]), z, plan)
        yield slice_labels(blobs.coords, sections.iloc[bounds[z]:bounds[z + 1]], radius_mm, spacing_yx, (ny, nx))


def write_labels(path, volume, tracks: pd.DataFrame, plan: SegmentationPlan, voxel_size_mm, *,
                 progress: bool = False) -> Path:
    """Label ``volume`` slice by slice into ``path``: an OME-Zarr if it ends in ``.zarr``, else an ImageJ
    TIFF stack.

    Parameters
    ----------
    path : str or Path
        ``.zarr`` (OME-Zarr 0.4, chunks of 16 slices) or ``.tif``.
    volume, tracks, plan, voxel_size_mm, progress
        As for :func:`iter_labels` (which gives the labels).

    Returns
    -------
    Path
        ``path``, holding uint16 labels (z, y, x) with the voxel size.

    Examples
    --------
    >>> import tempfile, pathlib, ctbundle as cb
    >>> vol, truth = cb.make_phantom(n_filaments=2, theta_deg=720, voxel_size_mm=0.5, rng=1)
    >>> result = cb.track_volume(vol, truth.voxel_size_mm, n_filaments=2)
    >>> path = cb.write_labels(pathlib.Path(tempfile.mkdtemp()) / "labels.tif", vol, result.tracks, result.plan,
    ...                        truth.voxel_size_mm)
    >>> cb.read_volume(path).shape == vol.shape
    True
    """
    path = Path(path)
    slices = iter_labels(volume, tracks, plan, voxel_size_mm, progress=progress)  # checks its inputs first
    dz, dy, dx = (float(v) for v in voxel_size_mm)
    if len(tracks) and int(tracks.filament.max()) + 1 >= UNEXPLAINED:
        raise ValueError(f"{tracks.filament.nunique()} filaments do not fit uint16 labels")
    nz, ny, nx = volume.shape
    if path.suffix == ".zarr":
        _write_ome_zarr(path, slices, (nz, ny, nx), (dz, dy, dx))
    else:
        import tifffile

        tifffile.imwrite(path, slices, shape=(nz, ny, nx), dtype=np.uint16, imagej=True,
                         resolution=(1.0 / dx, 1.0 / dy),
                         metadata={"spacing": dz, "unit": "mm", "axes": "ZYX"})
    return path


def _write_ome_zarr(path: Path, slices, shape, voxel_size_mm, chunk_z: int = 16) -> None:
    import zarr

    nz, ny, nx = shape
    group = zarr.open_group(str(path), mode="w", zarr_format=2)
    array = group.create_array("0", shape=shape, chunks=(min(chunk_z, nz), ny, nx), dtype=np.uint16,
                               fill_value=0)
    dz, dy, dx = voxel_size_mm
    group.attrs.update({
        "multiscales": [{
            "version": "0.4", "name": "labels",
            "axes": [{"name": ax, "type": "space", "unit": "millimeter"} for ax in "zyx"],
            "datasets": [{"path": "0", "coordinateTransformations": [{"type": "scale", "scale": [dz, dy, dx]}]}],
        }],
        "image-label": {"version": "0.4", "source": {"image": "../"}},
        "voxel_size_mm": [dz, dy, dx],
        "ctbundle": {"background": 0, "unexplained": UNEXPLAINED, "filament": "label - 1",
                     "reach": REACH},
    })
    block, start = [], 0
    for image in slices:  # whole chunks at a time: each chunk written once
        block.append(image)
        if len(block) == chunk_z:
            array[start:start + chunk_z] = np.stack(block)
            start, block = start + chunk_z, []
    if block:
        array[start:start + len(block)] = np.stack(block)

