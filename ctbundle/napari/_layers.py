"""What a results folder looks like in napari: the layers, as napari's layer-data tuples.

Every builder returns ``(data, kwargs, layer_type)`` tuples and imports nothing of napari, so the
layers are tested without a display (``tests/napari/test_napari.py``); the napari plugin
(:mod:`ctbundle.napari`) and ``ctbundle view`` hand them to a viewer. Axes are (z, y, x) in
voxels, and every layer carries ``scale = voxel_size_mm``, so that the volume, the tracks, the sections
and the labels overlay in mm.

- ``volume``: the scanned volume, read lazily (a memory map, a Zarr array, or a Dask array of slices
  read when shown), its contrast from a subsample.
- ``tracks``: a Tracks layer, one track per filament, z as napari's track time, so that a slice shows a
  trail of the last :data:`TAIL_SLICES` slices; coloured by phi (analyze results) or by filament id.
- ``sections``: a Points layer of the tracked cross-sections (``cross_sections.csv``), with the table's
  columns and the slice's model residual and ``poor_fit`` (``slices.csv``) as features, coloured by the
  residual.
- ``flagged slices``: a Points layer with one point per slice the model of the tracked sections does
  not explain (``slices.csv`` ``poor_fit``), at the middle of the image: napari's point navigation
  jumps between them.
- ``labels``: the label volume (``labels.zarr`` or ``labels.tif``) when the folder holds one.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

__all__ = ["results_layers", "volume_layer", "tracks_layer", "sections_layer", "flagged_slices_layer",
           "labels_layer", "is_results_folder", "TAIL_SLICES"]

TAIL_SLICES = 10  # the trail a slice shows of each track


def is_results_folder(path) -> bool:
    """``path`` is a folder written by ``ctbundle track`` or ``ctbundle analyze``."""
    path = Path(path)
    return path.is_dir() and (path / "tracks.csv").is_file() and (
        (path / "summary.json").is_file() or (path / "tracking.json").is_file())


def _summary(folder: Path) -> dict:
    for name in ("summary.json", "tracking.json"):
        if (folder / name).is_file():
            try:
                return json.loads((folder / name).read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise ValueError(f"{folder / name}: not readable JSON ({exc})") from None
    raise ValueError(f"{folder}: neither summary.json nor tracking.json; not a ctbundle results folder")


def _lazy(data):
    """A memory map or Zarr array as it is; a :class:`ctbundle.io.SliceStack` as a Dask array of slices."""
    from ..io import SliceStack

    if not isinstance(data, SliceStack):
        return data
    import dask
    import dask.array as da

    read = dask.delayed(data.__getitem__, pure=True)
    return da.stack([da.from_delayed(read(k), shape=data.shape[1:], dtype=data.dtype) for k in range(data.shape[0])])


def volume_layer(vol, name: str | None = None) -> tuple:
    """The volume (:class:`ctbundle.io.Volume`) as an Image layer, scaled, loaded lazily."""
    from ..io import volume_percentiles

    pct = volume_percentiles(vol.data)
    low, high = float(pct[0.1]), float(pct[99.9])
    return (_lazy(vol.data), {"name": name or vol.path.name, "scale": tuple(vol.voxel_size_mm),
                              "contrast_limits": (low, high if high > low else low + 1), "colormap": "gray",
                              "metadata": {"path": str(vol.path)}}, "image")


def tracks_layer(tracks: pd.DataFrame, voxel_size_mm, color_by: str | None = None) -> tuple:
    """``tracks.csv`` as a Tracks layer: ``(filament, z, y, x)`` rows, z as the track time."""
    tracks = tracks.sort_values(["filament", "z"], kind="stable", ignore_index=True)
    data = tracks[["filament", "z", "y", "x"]].to_numpy(float)
    features = tracks.drop(columns=["y", "x"]).reset_index(drop=True)
    color_by = color_by or ("phi_deg" if "phi_deg" in features else "filament")
    if color_by not in features:
        raise ValueError(f"color_by {color_by!r}: tracks.csv has no such column ({', '.join(features.columns)})")
    if features[color_by].dtype == object:
        color_by = "filament"
    return (data, {"name": "tracks", "scale": tuple(voxel_size_mm), "features": features, "color_by": color_by,
                   "colormap": "turbo", "tail_length": TAIL_SLICES, "head_length": 0, "tail_width": 3,
                   "blending": "translucent"}, "tracks")


def sections_layer(cross_sections: pd.DataFrame, slices: pd.DataFrame | None, voxel_size_mm,
                   diameter_px: float) -> tuple:
    """``cross_sections.csv`` as a Points layer, the table's columns (and the slice's ``residual`` and
    ``poor_fit``) as features, coloured by the residual."""
    sections = cross_sections.reset_index(drop=True)
    if slices is not None and len(slices):
        sections = sections.merge(slices[["z", "residual", "poor_fit"]], on="z", how="left")
    else:
        sections = sections.assign(residual=np.nan, poor_fit=False)
    data = sections[["z", "y", "x"]].to_numpy(float)
    residual = sections.residual.astype(float)
    high = float(np.nanmax(residual)) if residual.notna().any() else 1.0
    return (data, {"name": "sections", "scale": tuple(voxel_size_mm), "features": sections,
                   "size": float(diameter_px) * 0.35, "face_color": "residual", "face_colormap": "viridis",
                   "face_contrast_limits": (0.0, max(high, 1e-6)), "border_width": 0, "out_of_slice_display": False,
                   "visible": True}, "points")


def flagged_slices_layer(slices: pd.DataFrame, shape, voxel_size_mm) -> tuple | None:
    """One point per slice flagged ``poor_fit``, at the middle of the image (None if there is none)."""
    if slices is None or "poor_fit" not in slices or not slices.poor_fit.any():
        return None
    flagged = slices[slices.poor_fit.astype(bool)].reset_index(drop=True)
    ny, nx = shape[1:]
    data = np.column_stack([flagged.z, np.full(len(flagged), (ny - 1) / 2), np.full(len(flagged), (nx - 1) / 2)])
    return (data.astype(float), {"name": "flagged slices", "scale": tuple(voxel_size_mm), "features": flagged,
                                 "size": float(max(ny, nx)) / 4, "symbol": "square", "face_color": "transparent",
                                 "border_color": "red", "border_width": 0.05, "out_of_slice_display": False},
            "points")


def labels_layer(path) -> tuple:
    """A label volume (``labels.zarr`` or ``labels.tif``) as a Labels layer, scaled, lazily."""
    from ..io import read_volume

    vol = read_volume(path)
    return (_lazy(vol.data), {"name": "labels", "scale": tuple(vol.voxel_size_mm), "opacity": 0.5,
                              "metadata": {"path": str(path), "unexplained": 65535}}, "labels")


def results_layers(folder, volume=None, color_by: str | None = None) -> list[tuple]:
    """Every layer of a results folder, as napari layer-data tuples (see the module docstring).

    Parameters
    ----------
    folder : str or Path
        Written by ``ctbundle track`` or ``analyze``.
    volume : str or Path, optional
        The scanned volume's path, if not the one the results name (or a file beside them).
    color_by : str, optional
        The tracks' colour: a column of ``tracks.csv`` (default ``phi_deg`` after analyze, else the
        filament).

    Returns
    -------
    list of (data, kwargs, layer_type)
        ``viewer._add_layer_from_data(*layer)`` or ``napari.Viewer().add_<type>(data, **kwargs)``;
        napari itself is not needed to build them.

    Examples
    --------
    >>> import tempfile, pathlib, ctbundle as cb
    >>> vol, truth = cb.make_phantom(n_filaments=2, theta_deg=720, voxel_size_mm=0.5, rng=1)
    >>> result = cb.track_volume(vol, truth.voxel_size_mm, n_filaments=2)
    >>> out = cb.write_tracking(result, pathlib.Path(tempfile.mkdtemp()) / "tracks", voxel_size_mm=truth.voxel_size_mm)
    >>> [kind for _, _, kind in cb.results_layers(out)]
    ['points', 'tracks']
    """
    from ..io import read_volume

    folder = Path(folder)
    if not is_results_folder(folder):
        raise ValueError(f"{folder}: not a ctbundle results folder (no tracks.csv with summary.json or "
                         f"tracking.json); run ctbundle track or analyze with --out {folder}")
    summary = _summary(folder)
    if "voxel_size_mm" not in summary:
        raise ValueError(f"{folder}: its summary records no voxel size; write the tracks with "
                         f"write_tracking(..., voxel_size_mm=...) (the command line does)")
    voxel_size = tuple(summary["voxel_size_mm"])  # what the run used (the file's, or the one it was given)
    layers, vol = [], None
    path = volume or summary.get("run", {}).get("volume")
    if path is not None and Path(path).exists():
        vol = read_volume(path, voxel_size=voxel_size)
        layers.append(volume_layer(vol))
    elif volume is not None:
        raise ValueError(f"{volume}: no such volume")
    for name in ("labels.zarr", "labels.tif"):
        if (folder / name).exists():
            layers.append(labels_layer(folder / name))
            break
    tracks = pd.read_csv(folder / "tracks.csv")
    slices = pd.read_csv(folder / "slices.csv") if (folder / "slices.csv").is_file() else None
    diameter_px = summary.get("tracking", summary)["diameter_px"]  # summary.json keeps it under "tracking"
    if (folder / "cross_sections.csv").is_file():
        layers.append(sections_layer(pd.read_csv(folder / "cross_sections.csv"), slices, voxel_size, diameter_px))
    layers.append(tracks_layer(tracks, voxel_size, color_by))
    shape = vol.shape if vol is not None else (int(tracks.z.max()) + 1, int(tracks.y.max()) + 1,
                                               int(tracks.x.max()) + 1)
    flagged = flagged_slices_layer(slices, shape, voxel_size)
    if flagged is not None:
        layers.append(flagged)
    return layers
