"""3D views and geometry files of tracked filaments: pyvista renderings, trimesh meshes, VTK PolyData.

Everything is in the physical frame of the volume, in mm, with pyvista's and the
mesh formats' point order ``(x, y, z)``: ``x = x_vox dx``, ``y = y_vox dy``,
``z = z_vox dz`` (so z, the slice axis, is up).

* :func:`centrelines` -- the tracked paths as VTK PolyData lines with point data
  ``filament, r_mm, phi_deg, interpolated`` (write ``.vtp`` for ParaView).
* :func:`tube_mesh` / :func:`filament_meshes` -- tubes of the filament diameter
  about the (lightly smoothed) paths, built ring by ring with closed end caps:
  every body is watertight with outward normals by construction.
* :func:`surface_mesh` -- the segmented volume's surface by marching cubes on a
  zero-padded (so closed) and optionally downsampled volume, normals outward.
* :func:`render_tubes`, :func:`render_slab`, :func:`turntable` -- off-screen
  renderings (PNG, GIF, MP4 with imageio-ffmpeg); :func:`show_tubes` an
  interactive window where a display exists.

Headless machines need no display: when ``DISPLAY`` is unset, VTK is told to
use its EGL window (``VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow``) before it
is first imported, which skips the attempt to reach an X server.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

__all__ = ["centrelines", "tube_mesh", "filament_meshes", "surface_mesh", "export_mesh", "render_tubes",
           "render_slab", "turntable", "show_tubes", "MESH_FORMATS"]

MESH_FORMATS = ("stl", "ply", "obj", "glb")


def _pyvista():
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import pyvista as pv

    return pv


def _points_mm(track: pd.DataFrame, spacing) -> np.ndarray:
    """(x, y, z) in mm of a track's rows."""
    dz, dy, dx = spacing
    return np.column_stack([track.x.to_numpy(float) * dx, track.y.to_numpy(float) * dy,
                            track.z.to_numpy(float) * dz])


def centrelines(tracks: pd.DataFrame, spacing, *, smooth: bool = False):
    """The tracked paths as a pyvista PolyData of one polyline per filament, in mm.

    Point data: ``filament`` and, where the table has them, ``r_mm``, ``phi_deg`` and
    ``interpolated`` (0/1). ``.save("centrelines.vtp")`` writes it for ParaView. ``smooth``
    passes the positions through a 9-point quadratic Savitzky-Golay filter first (for drawing:
    a tenth of a pixel of tracking noise wrinkles a tube).
    """
    pv = _pyvista()
    points, lines = [], []
    arrays = {k: [] for k in ("filament", "r_mm", "phi_deg", "interpolated") if k in tracks}
    start = 0
    for _, tr in tracks.sort_values(["filament", "z"]).groupby("filament"):
        if len(tr) < 2:
            continue
        pts = _points_mm(tr, spacing)
        points.append(_smoothed(pts) if smooth else pts)
        lines.append(np.r_[len(tr), np.arange(start, start + len(tr))])
        start += len(tr)
        for k, values in arrays.items():
            values.append(tr[k].to_numpy().astype(np.uint8 if k == "interpolated" else
                                                  np.int32 if k == "filament" else float))
    if not points:
        raise ValueError("no track has two points: nothing to draw")
    poly = pv.PolyData(np.vstack(points), lines=np.concatenate(lines))
    for k, v in arrays.items():
        poly.point_data[k] = np.concatenate(v)
    return poly


def _smoothed(points: np.ndarray, window: int = 9) -> np.ndarray:
    """A quadratic Savitzky-Golay smoothing of a path (unchanged when shorter than the window)."""
    from scipy.signal import savgol_filter  # scipy.signal takes a second to load: only where a path is drawn

    return savgol_filter(points, window, 2, axis=0) if len(points) >= window else points


def _smooth_path(points: np.ndarray, step_mm: float) -> np.ndarray:
    """The path resampled every ``step_mm`` along its length after :func:`_smoothed`.

    Tracking noise (a tenth of a pixel) would otherwise wrinkle the tube surface.
    """
    points = _smoothed(points)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.r_[0.0, np.cumsum(seg)]
    if arc[-1] <= 0:
        raise ValueError("a path of zero length cannot be drawn as a tube")
    samples = np.linspace(0.0, arc[-1], max(2, int(np.ceil(arc[-1] / step_mm)) + 1))
    return np.column_stack([np.interp(samples, arc, points[:, k]) for k in range(3)])


def tube_mesh(points: np.ndarray, radius: float, n_sides: int = 12):
    """A closed tube of ``radius`` about the polyline ``points`` (m, 3): a watertight trimesh.Trimesh.

    Rings of ``n_sides`` vertices in planes perpendicular to the path, their frame
    carried along by parallel transport (no twist), joined by quads split in two,
    and a fan of triangles to a centre point at each end. Faces are wound so that
    normals point outward (positive volume).
    """
    import trimesh

    pts = np.asarray(points, float)
    m = len(pts)
    if m < 2:
        raise ValueError("a tube needs at least two points")
    tangents = np.gradient(pts, axis=0)
    tangents /= np.maximum(np.linalg.norm(tangents, axis=1, keepdims=True), 1e-12)
    # a first normal perpendicular to the first tangent, then parallel transport
    t0 = tangents[0]
    helper = np.array([1.0, 0.0, 0.0]) if abs(t0[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    normal = np.cross(t0, helper)
    normal /= np.linalg.norm(normal)
    normals = np.empty_like(pts)
    for k in range(m):
        t = tangents[k]
        normal = normal - (normal @ t) * t
        normal /= max(np.linalg.norm(normal), 1e-12)
        normals[k] = normal
    binormals = np.cross(tangents, normals)
    angles = 2.0 * np.pi * np.arange(n_sides) / n_sides
    ring = (np.cos(angles)[None, :, None] * normals[:, None, :] + np.sin(angles)[None, :, None] * binormals[:, None, :])
    vertices = (pts[:, None, :] + radius * ring).reshape(-1, 3)
    k = np.arange(m - 1)[:, None]
    j = np.arange(n_sides)[None, :]
    a = k * n_sides + j
    b = k * n_sides + (j + 1) % n_sides
    c = a + n_sides
    e = b + n_sides
    # (normal, binormal, tangent) is right-handed, so a -> b -> c runs counter-clockwise seen from outside
    sides = np.concatenate([np.stack([a, b, e], -1).reshape(-1, 3), np.stack([a, e, c], -1).reshape(-1, 3)])
    first, last = len(vertices), len(vertices) + 1
    vertices = np.vstack([vertices, pts[0], pts[-1]])
    ring0 = np.arange(n_sides)
    ring1 = (m - 1) * n_sides + ring0
    cap0 = np.column_stack([np.full(n_sides, first), (ring0 + 1) % n_sides, ring0])
    cap1 = np.column_stack([np.full(n_sides, last), ring1, (m - 1) * n_sides + (ring0 + 1) % n_sides])
    mesh = trimesh.Trimesh(vertices, np.vstack([sides, cap0, cap1]), process=False)
    if mesh.volume < 0:  # a left-handed frame (cannot happen with the cross products above, but cheap to check)
        mesh.invert()
    return mesh


def filament_meshes(tracks: pd.DataFrame, spacing, diameter_mm: float, *, n_sides: int = 12,
                    step_mm: float | None = None) -> list:
    """One watertight tube mesh per filament (trimesh.Trimesh, mm), in filament order.

    The paths are smoothed and resampled every ``step_mm`` (default d/2): a 16-filament
    bundle then needs a few tens of thousands of triangles.
    """
    step = 0.5 * diameter_mm if step_mm is None else float(step_mm)
    meshes = []
    for _, tr in tracks.sort_values(["filament", "z"]).groupby("filament"):
        if len(tr) >= 2:
            meshes.append(tube_mesh(_smooth_path(_points_mm(tr, spacing), step), diameter_mm / 2.0, n_sides))
    if not meshes:
        raise ValueError("no track has two points: nothing to mesh")
    return meshes


def surface_mesh(volume, threshold: float, spacing, *, step: int = 2, max_voxels: int = 40_000_000):
    """The surface of ``volume >= threshold`` by marching cubes, in mm: a closed trimesh.Trimesh.

    The volume is read every ``step`` voxels (coarser when it would exceed ``max_voxels``) and padded
    with one layer below the threshold, so that filaments cut by the volume's faces still give closed
    surfaces. scikit-image's ``gradient_direction="descent"`` makes the normals point from bright to
    dark, outward for bright filaments; the volume is checked positive.
    """
    import trimesh
    from skimage import measure

    shape = np.array(volume.shape)
    while np.prod(np.ceil(shape / step)) > max_voxels:
        step += 1
    sub = np.asarray(volume[::step, ::step, ::step], dtype=np.float32)
    low = float(min(sub.min(), threshold) - 1.0)
    sub = np.pad(sub, 1, constant_values=low)
    if not (sub >= threshold).any():
        raise ValueError(f"no voxel reaches the threshold {threshold:g}: no surface")
    dz, dy, dx = (float(v) * step for v in spacing)
    verts, faces, _, _ = measure.marching_cubes(sub, level=float(threshold), spacing=(dz, dy, dx),
                                                gradient_direction="descent")
    verts -= np.array([dz, dy, dx])  # the padding layer
    mesh = trimesh.Trimesh(verts[:, ::-1], faces[:, ::-1], process=True)  # (z, y, x) -> (x, y, z): flip winding
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def export_mesh(meshes, path) -> Path:
    """Write a mesh (or a list, concatenated) to ``path``; the suffix picks the format (STL, PLY, OBJ, GLB)."""
    import trimesh

    path = Path(path)
    suffix = path.suffix.lower().lstrip(".")
    if suffix not in MESH_FORMATS:
        raise ValueError(f"{path}: mesh format must be one of {', '.join(MESH_FORMATS)}")
    mesh = trimesh.util.concatenate(list(meshes)) if isinstance(meshes, (list, tuple)) else meshes
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(path)
    return path


# ---------------------------------------------------------------------------------------------------
# renderings
# ---------------------------------------------------------------------------------------------------

_COLOUR_BY = {"phi": ("phi_deg", "phi (deg)", "viridis"), "r": ("r_mm", "r (mm)", "plasma"),
              "filament": ("filament", "filament", "tab20")}


def _tube_polydata(tracks, spacing, diameter_mm, color_by, n_sides):
    """Tubes as pyvista PolyData with the colouring scalar on their points."""
    scalar, _, _ = _COLOUR_BY[color_by]
    if scalar not in tracks:
        raise ValueError(f"colour by {color_by!r} needs the column {scalar!r} in the tracks (from ctbundle analyze)")
    lines = centrelines(tracks, spacing, smooth=True)
    lines.set_active_scalars(scalar)
    return lines.tube(radius=diameter_mm / 2.0, n_sides=n_sides, capping=True)


def _plotter(size):
    pv = _pyvista()
    pl = pv.Plotter(off_screen=True, window_size=[int(size[0]), int(size[1])])
    pl.set_background("white")
    return pl


def _add_tubes(pl, tube, color_by):
    scalar, title, cmap = _COLOUR_BY[color_by]
    values = np.asarray(tube.point_data[scalar], float)
    # the colour range of the central 98%: a few noisy tangents at the path ends would stretch it
    clim = None if color_by == "filament" or not np.isfinite(values).any() else np.nanpercentile(values, [1, 99])
    pl.add_mesh(tube, scalars=scalar, cmap=cmap, smooth_shading=True, clim=clim,
                scalar_bar_args={"title": title, "color": "black", "vertical": True, "position_x": 0.84,
                                 "position_y": 0.15, "width": 0.08, "height": 0.6},
                show_scalar_bar=color_by != "filament")


def _view(pl, elevation_deg=20.0):
    """A side view of the twist axis (z up), a little from above."""
    pl.view_vector((1.0, 0.6, np.tan(np.radians(elevation_deg))), viewup=(0.0, 0.0, 1.0))
    pl.reset_camera()


def render_tubes(tracks: pd.DataFrame, spacing, diameter_mm: float, path, *, size=(1200, 900),
                 color_by: str = "phi", surface=None, n_sides: int = 12) -> Path:
    """PNG of the tracked filaments as tubes of their diameter coloured by ``color_by`` (phi, r or filament).

    ``surface`` (a trimesh of the segmented volume, :func:`surface_mesh`) is drawn semi-transparent
    behind the tubes.
    """
    pv = _pyvista()
    pl = _plotter(size)
    if surface is not None:
        # depth peeling sorts the translucent surface from the tubes it wraps (no z-fighting speckle);
        # a light Taubin smoothing hides the voxel steps of marching cubes (for display only)
        pl.enable_depth_peeling()
        pl.add_mesh(pv.wrap(surface).smooth_taubin(n_iter=30), color="lightgrey", opacity=0.2,
                    smooth_shading=True)
    _add_tubes(pl, _tube_polydata(tracks, spacing, diameter_mm, color_by, n_sides), color_by)
    _view(pl)
    return _screenshot(pl, path)


def _screenshot(pl, path) -> Path:
    """Write the plotter's image to ``path`` (folders made as needed) and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pl.screenshot(str(path))
    pl.close()
    return path


def require_ffmpeg() -> None:
    """A ValueError that says how to get imageio-ffmpeg (needed for MP4) when it is not installed."""
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        raise ValueError("MP4 needs imageio-ffmpeg: pip install imageio-ffmpeg (or write a GIF)") from None


def require_display() -> None:
    """A ValueError unless a window can be opened (DISPLAY set, or Windows / macOS)."""
    if not os.environ.get("DISPLAY") and os.name == "posix" and not os.uname().sysname == "Darwin":
        raise ValueError("--show needs a display (DISPLAY is not set); the renderings are written off screen")


def show_tubes(tracks: pd.DataFrame, spacing, diameter_mm: float, *, color_by: str = "phi", n_sides: int = 12):
    """Open an interactive window with the tubes (needs a display; everything else renders off screen)."""
    require_display()
    pv = _pyvista()
    pl = pv.Plotter(window_size=[1200, 900])
    pl.set_background("white")
    _add_tubes(pl, _tube_polydata(tracks, spacing, diameter_mm, color_by, n_sides), color_by)
    _view(pl)
    pl.show()


def render_slab(tracks: pd.DataFrame, spacing, diameter_mm: float, axis_direction_zyx, path, *,
                thickness_mm: float = 5.0, size=(900, 900), n_sides: int = 16) -> Path:
    """PNG of the central bundle section (``|s_mm| <= thickness/2``) seen along the twist axis, coloured by phi.

    As the paper's figure of central sections at several twist angles: a few mm of the bundle,
    each filament a short tube coloured by its inclination.
    """
    if "s_mm" not in tracks:
        raise ValueError("the slab needs s_mm in the tracks (from ctbundle analyze)")
    slab = tracks[tracks.s_mm.abs() <= thickness_mm / 2.0]
    if slab.filament.nunique() == 0:
        raise ValueError(f"no tracked centre lies within {thickness_mm / 2:g} mm of the central cross-section")
    pl = _plotter(size)
    _add_tubes(pl, _tube_polydata(slab, spacing, diameter_mm, "phi", n_sides), "phi")
    dz, dy, dx = axis_direction_zyx
    pl.view_vector((-dx, -dy, -dz), viewup=(0.0, 1.0, 0.0))  # looking down the axis, from its high end
    pl.enable_parallel_projection()
    pl.reset_camera()
    return _screenshot(pl, path)


def turntable(tracks: pd.DataFrame, spacing, diameter_mm: float, path, *, frames: int = 36,
              size=(640, 480), color_by: str = "phi", n_sides: int = 10) -> Path:
    """A turntable of the tubes about the vertical axis: GIF, or MP4 when imageio-ffmpeg is installed.

    MP4 without imageio-ffmpeg is a ValueError that says ``pip install imageio-ffmpeg``.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"{path}: a turntable is a .gif or .mp4")
    if suffix == ".mp4":
        require_ffmpeg()
    pl = _plotter(size)
    _add_tubes(pl, _tube_polydata(tracks, spacing, diameter_mm, color_by, n_sides), color_by)
    _view(pl)
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        pl.open_gif(str(path), fps=12)
    else:
        pl.open_movie(str(path), framerate=12)
    for _ in range(frames):
        pl.camera.azimuth += 360.0 / frames
        pl.write_frame()
    pl.close()
    return path
