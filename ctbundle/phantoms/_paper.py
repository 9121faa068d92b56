"""Synthetic CT volumes of twisted filament bundles, with their ground truth.

A phantom is a generator, in the sense of PoreSpy's ``generators``: a function
that returns an image and, here, the truth it was made from, so that every
measurement ctbundle makes can be checked against known values.

:func:`make_phantom` builds the paper's geometry (:mod:`ctbundle.phantoms`),
places it in the scanner frame (optional tilt of the twist axis against z, and
an offset from the image centre), renders every slice and degrades it like a
CT scan (the scanner model the generators share, :mod:`ctbundle.phantoms._scanner`):

1. each filament is a tube of diameter ``d`` about its centreline: a voxel's
   occupancy is a one-voxel ramp of its 3D distance to the centreline, so each
   slice shows the true section (an ellipse of semi-axes ``d/2`` and
   ``(d/2)/cos(tilt)`` where the filament is straight, curved along the circle
   it turns on where it is helical); the occupancies of touching filaments add
   (clipped at 1), so a tight bundle shows no seam between its sections;
2. optional clamps: a bright disc slab beyond each clamp plane;
3. blur with a Gaussian point-spread function (``psf_sigma_mm``);
4. either Gaussian noise at a contrast-to-noise ratio ``cnr`` plus ring
   artefacts, or (``fbp=True``) a simulated acquisition: forward projection of
   each slice (Radon transform), detector noise and per-detector offsets, and
   filtered back-projection, which gives real streaks, rings and noise texture;
5. quantisation to the output dtype.

The truth holds the centre of every filament in every slice in the table
schema that tracking produces (``filament, z, y, x`` in voxels, z the slice
index) and, per filament, the true ``r``, ``phi``, ``alpha``, ``Omega_B``, ``L_B``
and the bundle ends. The same ``rng`` seed gives the same bytes.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import pandas as pd

from .._shared import strict_json as _json
from . import _geometry as geometry
from . import _scanner as scanner
from .._shared.findings import issue
from ._separation import closest_surfaces
from ..io import parse_voxel_size

__all__ = ["PhantomParams", "PhantomTruth", "make_phantom", "benchmark_params", "REGION_NAMES"]

REGION_NAMES = {0: "fanout_low", 1: "bundle", 2: "fanout_high", 3: "hyperboloid"}


@dataclass(frozen=True)
class PhantomParams:
    """Parameters of a phantom, in mm and degrees.

    Geometry
    --------
    n_filaments : number of filaments n.
    theta_deg : applied twist theta.
    diameter_mm : filament diameter d (2.5 mm: the paper's stretched silicone).
    clamp_radius_mm : clamp radius R_0 (20 mm: the paper's X-ray apparatus).
    filament_length_mm : filament length L_0 between the clamps (110 mm).
    length_mm : end-to-end distance L; default from L_0 (see
        :func:`ctbundle.phantoms.resolve_geometry`).
    bundle_length_mm : bundle length L_B; default from the paper's equilibrium
        condition (bundle and fan-out inclinations equal).
    max_inclination_deg : instead of L_0, the outermost filament's inclination in
        the bundle, from which L_B and L follow (see
        :func:`ctbundle.phantoms.resolve_geometry`); ignored when L or L_B is given.
    theta_c_deg : contact angle theta_c; default the exact contact angle of the
        straight filaments.
    packing : ``"auto"`` (ring for n <= 4, else disordered), ``"ring"`` or
        ``"disordered"`` (a seeded compact packing of non-overlapping sections).
    migration_amplitude_mm, migration_wavelength_mm : slow radial migration in
        the bundle, ``r_i(s) = r_i + A sin(2 pi s / lambda + phase_i)`` (the
        amplitude is capped at 0.8 r_i so that no filament crosses the axis).
    fanout_bend_mm : each fan-out pushed aside, as by its neighbours, by up to this much at its middle
        (:func:`ctbundle.phantoms.bend_fanouts`): curved fan-outs, whose mean local inclination
        differs from a straight line's.
    compression : soft contacts, as a fraction of d (0 to 0.15): the bundle packed as if the filaments
        were that much thinner and rendered at d, so that neighbours press up to ``compression * d``
        into each other and the seam between them vanishes (the silicone flattens).

    Scanner frame
    -------------
    tilt_deg, tilt_azimuth_deg : tilt of the twist axis against the scanner z
        axis, towards the image-plane direction at ``tilt_azimuth_deg`` from +x
        towards +y.
    offset_mm : (y, x) offset of the twist axis from the image centre.
    voxel_size_mm : one number or (dz, dy, dx).
    fov_mm : (low, high) range along the twist axis covered by the volume,
        relative to the bundle centre; default clamp to clamp (with the clamp
        slabs when ``clamp_thickness_mm > 0``).
    max_view_mm : with the default ``fov_mm``, cover at most this far along the
        axis on either side of the bundle centre (a long bundle seen as a scan
        of limited height sees it).
    shape_yx : image size; default just large enough for the filaments in view.
    roi_margin_mm : a scan of the bundle's middle (a region of interest): the image is the square of
        half-width R_max + d/2 + this margin about the axis (the fan-outs leave it within a few slices),
        and the default ``fov_mm`` the middle 80% of L_B. None: not a region of interest.
    crop_fraction : with the default image size, shrink both half-widths by this factor (the
        fan-outs leave the image: a tight crop).
    clamp_thickness_mm : thickness of the clamp discs shown beyond each clamp
        plane (0: none).

    Degradation
    -----------
    psf_sigma_mm : Gaussian blur; None for no blur.
    cnr : contrast-to-noise ratio (filament minus background over the noise
        standard deviation); None for no noise.
    ring_amplitude : standard deviation of the ring artefacts as a fraction of
        the contrast (0: none).
    fbp : simulate the acquisition with Radon transform and filtered
        back-projection instead of adding noise in the image.
    n_angles : projections for ``fbp`` (default: about pi/2 times the image width).
    dtype : ``"uint8"``, ``"uint16"`` or ``"float32"``; background and filament
        levels are 35% and 65% of the integer range (0 and 1 for float32).
    """

    n_filaments: int = 16
    theta_deg: float = 720.0
    diameter_mm: float = 2.5
    clamp_radius_mm: float = 20.0
    filament_length_mm: float = 110.0
    length_mm: float | None = None
    bundle_length_mm: float | None = None
    max_inclination_deg: float | None = None
    theta_c_deg: float | None = None
    packing: str = "auto"
    migration_amplitude_mm: float = 0.0
    migration_wavelength_mm: float = 20.0
    fanout_bend_mm: float = 0.0
    compression: float = 0.0
    tilt_deg: float = 0.0
    tilt_azimuth_deg: float = 0.0
    offset_mm: tuple[float, float] = (0.0, 0.0)
    voxel_size_mm: float | tuple[float, float, float] = 0.23
    fov_mm: tuple[float, float] | None = None
    max_view_mm: float | None = None
    shape_yx: tuple[int, int] | None = None
    roi_margin_mm: float | None = None
    crop_fraction: float | None = None
    clamp_thickness_mm: float = 0.0
    psf_sigma_mm: float | None = 0.1
    cnr: float | None = 8.0
    ring_amplitude: float = 0.0
    fbp: bool = False
    n_angles: int | None = None
    dtype: str = "uint8"

    def __post_init__(self):
        def check(name, ok, what):
            if not ok:
                raise ValueError(f"{name} must be {what}, got {getattr(self, name)!r}")

        check("n_filaments", isinstance(self.n_filaments, (int, np.integer)) and self.n_filaments >= 2,
              "an integer >= 2")
        check("theta_deg", np.isfinite(self.theta_deg) and self.theta_deg >= 0, "a twist angle >= 0 degrees")
        for name in ("diameter_mm", "clamp_radius_mm", "filament_length_mm", "migration_wavelength_mm"):
            check(name, np.isfinite(getattr(self, name)) and getattr(self, name) > 0, "positive")
        for name in ("length_mm", "bundle_length_mm"):
            value = getattr(self, name)
            check(name, value is None or (np.isfinite(value) and value > 0), "positive or None")
        check("max_inclination_deg", self.max_inclination_deg is None or 0 < self.max_inclination_deg < 85,
              "None or between 0 and 85 degrees")
        check("migration_amplitude_mm", self.migration_amplitude_mm >= 0, ">= 0")
        check("compression", np.isfinite(self.compression) and 0 <= self.compression <= 0.15, "0 to 0.15 (of d)")
        roi_ok = self.roi_margin_mm is None or (np.isfinite(self.roi_margin_mm) and 0 <= self.roi_margin_mm <= 100)
        check("roi_margin_mm", roi_ok, "None or 0 to 100 mm")
        check("fanout_bend_mm", np.isfinite(self.fanout_bend_mm) and 0 <= self.fanout_bend_mm <= 10, "0 to 10 mm")
        check("tilt_deg", 0 <= abs(self.tilt_deg) < 45, "between -45 and 45 degrees")
        check("clamp_thickness_mm", self.clamp_thickness_mm >= 0, ">= 0")
        check("cnr", self.cnr is None or self.cnr > 0, "positive or None")
        check("psf_sigma_mm", self.psf_sigma_mm is None or 0 <= self.psf_sigma_mm <= 10.0, "None or 0 to 10 mm")
        check("ring_amplitude", self.ring_amplitude >= 0, ">= 0")
        check("dtype", self.dtype in ("uint8", "uint16", "float32"), "'uint8', 'uint16' or 'float32'")
        check("packing", self.packing in ("auto", "ring", "disordered"), "'auto', 'ring' or 'disordered'")
        check("offset_mm", len(self.offset_mm) == 2, "two numbers (y, x)")
        if self.fov_mm is not None:
            check("fov_mm", len(self.fov_mm) == 2 and self.fov_mm[0] < self.fov_mm[1], "(low, high) with low < high")
        check("max_view_mm", self.max_view_mm is None or self.max_view_mm > 0, "None or positive")
        check("crop_fraction", self.crop_fraction is None or 0.2 <= self.crop_fraction <= 1.0, "None or in [0.2, 1]")
        parse_voxel_size(self.voxel_size_mm, name="voxel_size_mm")

    @property
    def voxel_size(self) -> tuple[float, float, float]:
        return parse_voxel_size(self.voxel_size_mm, name="voxel_size_mm")


def benchmark_params(**overrides) -> PhantomParams:
    """The tracking benchmark phantom: n = 16, 720 deg, about 530 x 350 x 350 voxels.

    Clamp to clamp (L = 105 mm, elastic filaments contract less than the
    inextensible default) with 2.5 mm clamp discs at both ends, 0.21 mm voxels
    (d is 12 voxels), a 2 deg axis tilt and slow migration (0.25 mm over 20 mm).
    """
    base = PhantomParams(n_filaments=16, theta_deg=720.0, length_mm=105.0, voxel_size_mm=0.21,
                         clamp_thickness_mm=2.5, shape_yx=(350, 350), tilt_deg=2.0, tilt_azimuth_deg=30.0,
                         migration_amplitude_mm=0.25, migration_wavelength_mm=20.0, cnr=8.0)
    return replace(base, **overrides)


@dataclass(frozen=True)
class PhantomTruth:
    """Ground truth of a phantom.

    Attributes
    ----------
    params : PhantomParams
    shape, voxel_size_mm : the volume's shape (z, y, x) and voxel size (dz, dy, dx).
    bundled : whether the filaments form a bundle (theta > theta_c).
    theta_c_deg, length_mm, bundle_length_mm, twist_rate_rad_per_mm :
        theta_c, L, L_B and Omega_B = (theta - theta_c) / L_B (L_B and Omega_B are
        0 before contact).
    axis_point_vox : (z, y, x) of the bundle centre on the twist axis, in voxels.
    axis_direction : unit direction (dz, dy, dx) of the twist axis in physical
        space, pointing towards +z.
    bundle_z_vox : slice coordinates (z) where the twist axis crosses the two
        bundle ends (None before contact).
    R_g_mm, R_min_mm, R_max_mm : radius of gyration, smallest and largest
        filament radius at the bundle centre (s = 0).
    min_separation_mm : shortest distance between two filament axes in the
        bundle (d where neighbours just touch; less where they are pressed).
    fanout_gap_mm : closest approach of two filaments' surfaces anywhere in
        the image, fan-outs included (negative where they overlap by that much:
        the junctions and the migration leave up to about 0.5 mm for d = 2.5 mm;
        NaN where no two come within 2 d).
    clamp_slices : ranges (first, last) of slices that show any part of a clamp.
    centres : DataFrame, one row per filament and slice in which its centre lies
        inside the image: ``filament, z, y, x`` (voxels), ``s_mm`` (position
        along the twist axis from the bundle centre), ``r_mm`` (distance from the
        axis), ``inclination_deg`` (angle of the tangent to the twist axis: phi
        in the bundle, alpha in the fan-outs), ``tilt_deg`` (angle of the tangent
        to the scanner z axis, which sets the ellipse of the cross-section),
        ``tz, ty, tx`` (unit tangent, physical space) and ``region``.
    filaments : DataFrame, one row per filament: ``filament``, ``r_mm`` and
        ``phi_deg`` at the bundle centre (before contact: closest approach and
        inclination), ``r_low_mm``/``r_high_mm`` where it leaves the helix at
        each end (``exit_low_mm``/``exit_high_mm``, the s where it does: inner
        filaments leave a little beyond the bundle ends), ``alpha_low_deg`` /
        ``alpha_high_deg`` the mean inclinations of its fan-outs past the
        rounded junction (exact for a straight fan-out; fan-outs that would
        overlap are bent around each other: :func:`geometry.separate_fanouts`),
        ``clamp_angle_low_deg``/``clamp_angle_high_deg``, ``twist_deg`` (its
        total turn about the axis between the clamps), the migration amplitude
        and phase.
    """

    params: PhantomParams
    shape: tuple[int, int, int]
    voxel_size_mm: tuple[float, float, float]
    bundled: bool
    theta_c_deg: float
    length_mm: float
    bundle_length_mm: float
    twist_rate_rad_per_mm: float
    axis_point_vox: tuple[float, float, float]
    axis_direction: tuple[float, float, float]
    tilt_deg: float
    bundle_z_vox: tuple[float, float] | None
    R_g_mm: float
    R_min_mm: float
    R_max_mm: float
    min_separation_mm: float
    packing: str
    centres: pd.DataFrame = field(repr=False)
    filaments: pd.DataFrame = field(repr=False)
    clamp_slices: tuple = ()
    warnings: tuple[str, ...] = ()
    fanout_gap_mm: float = float("nan")

    def describe(self) -> list[tuple[str, str]]:
        """The truth as (label, text) lines: the geometry, then the bundle or the hyperboloid
        (``ctbundle phantom`` prints them)."""
        lines = [("geometry", f"n={self.params.n_filaments} theta={self.params.theta_deg:g} deg "
                              f"theta_c={self.theta_c_deg:.1f} deg L={self.length_mm:.2f} mm")]
        if self.bundled:
            lines.append(("bundle", f"{self.packing}: L_B={self.bundle_length_mm:.2f} mm "
                                    f"Omega_B={self.twist_rate_rad_per_mm:.4f} rad/mm R_g={self.R_g_mm:.3f} mm "
                                    f"R_min={self.R_min_mm:.3f} mm R_max={self.R_max_mm:.3f} mm"))
        else:
            lines.append(("hyperboloid", f"before contact: closest approach {self.R_g_mm:.3f} mm, "
                                         f"alpha_f={self.filaments.phi_deg.iloc[0]:.2f} deg"))
        return lines

    def centres_outside_clamps(self) -> pd.DataFrame:
        """True centres in the slices that show no clamp: what tracking is scored against."""
        keep = np.ones(len(self.centres), bool)
        for z0, z1 in self.clamp_slices:
            keep &= ~self.centres.z.between(z0, z1).to_numpy()
        return self.centres[keep]

    def summary(self) -> dict:
        """Everything but the per-slice centres, as plain JSON-ready values."""
        return truth_summary(self)

    def save(self, volume_path) -> tuple[Path, Path]:
        """Write ``<stem>.truth.json`` (summary and per filament) and ``<stem>.truth.csv`` (centres)."""
        return save_truth(self, volume_path)

    @classmethod
    def load(cls, volume_path) -> "PhantomTruth":
        """Read the truth saved beside a phantom volume by :meth:`save`."""
        volume_path = Path(volume_path)
        stem = volume_path.with_suffix("")
        json_path = stem.with_name(stem.name + ".truth.json")
        csv_path = stem.with_name(stem.name + ".truth.csv")
        for p in (json_path, csv_path):
            if not p.exists():
                raise ValueError(f"{p}: no phantom truth beside {volume_path}")
        data = json.loads(json_path.read_text())
        params = data.pop("params")
        for key in ("offset_mm", "fov_mm", "shape_yx", "voxel_size_mm"):
            if isinstance(params.get(key), list):
                params[key] = tuple(params[key])
        filaments = pd.DataFrame(data.pop("filaments"))
        data["clamp_slices"] = tuple(tuple(r) for r in data.get("clamp_slices", ()))
        for key in ("shape", "voxel_size_mm", "axis_point_vox", "axis_direction", "bundle_z_vox", "warnings"):
            if isinstance(data.get(key), list):
                data[key] = tuple(data[key])
        for key in ("min_separation_mm", "fanout_gap_mm"):
            if data.get(key) is None:  # NaN (no bundle, or an older truth) is stored as JSON null
                data[key] = float("nan")
        return cls(params=PhantomParams(**params), centres=pd.read_csv(csv_path), filaments=filaments, **data)


def truth_summary(truth) -> dict:
    """A truth dataclass (``params``, ``centres``, ``filaments`` and scalars) as plain JSON-ready values,
    without the per-slice centres (the generators' ``summary``)."""
    out = {}
    for f in fields(truth):
        if f.name in ("centres", "filaments"):
            continue
        value = getattr(truth, f.name)
        out[f.name] = asdict(value) if f.name == "params" else _plain(value)
    out["filaments"] = _plain(truth.filaments.to_dict(orient="records"))
    return out


def save_truth(truth, volume_path) -> tuple[Path, Path]:
    """Write ``<stem>.truth.json`` (``truth.summary()``) and ``<stem>.truth.csv`` (the centres) beside a volume."""
    stem = Path(volume_path).with_suffix("")
    json_path = stem.with_name(stem.name + ".truth.json")
    csv_path = stem.with_name(stem.name + ".truth.csv")
    json_path.write_text(_json.dumps(truth.summary(), indent=2) + "\n")
    truth.centres.to_csv(csv_path, index=False, float_format="%.4f")
    return json_path, csv_path


def _plain(value):
    """numpy scalars and arrays to plain Python for JSON."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# --------------------------------------------------------------------------- frame

def tilt_rotation(tilt: float, azimuth: float) -> np.ndarray:
    """Rotation (in (z, y, x) components) taking the z axis to the tilted twist axis."""
    axis = np.array([np.cos(tilt), np.sin(tilt) * np.sin(azimuth), np.sin(tilt) * np.cos(azimuth)])
    if tilt == 0:
        return np.eye(3)
    k = np.cross([1.0, 0.0, 0.0], axis)
    k /= np.linalg.norm(k)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R = np.eye(3) + np.sin(tilt) * K + (1 - np.cos(tilt)) * K @ K
    if not np.allclose(R @ [1.0, 0.0, 0.0], axis):  # cross product handedness in (z, y, x) order
        R = np.eye(3) - np.sin(tilt) * K + (1 - np.cos(tilt)) * K @ K
    return R


# a phantom is built in memory (several float32 working copies): beyond this it is refused before the work
MAX_PHANTOM_VOXELS = 2 * 1024**3


def _check_size(params: PhantomParams, fov, voxel_size) -> None:
    """Refuse a phantom too large to build, from its extent (clamp discs and view) before any sampling."""
    dz, dy, dx = voxel_size
    half = params.clamp_radius_mm + params.diameter_mm + max(abs(v) for v in params.offset_mm)
    crop = params.crop_fraction or 1.0
    nz, ny, nx = (fov[1] - fov[0]) / dz + 1, 2 * crop * half / dy + 1, 2 * crop * half / dx + 1
    if params.shape_yx is not None:
        ny, nx = params.shape_yx
    voxels = nz * ny * nx
    if voxels > MAX_PHANTOM_VOXELS:
        raise ValueError(f"a phantom of {nz:.0f} x {ny:.0f} x {nx:.0f} voxels ({voxels:.3g}, at voxel size "
                         f"{params.voxel_size_mm} mm) is beyond the {MAX_PHANTOM_VOXELS:.3g} ctbundle builds in "
                         f"memory; give a larger voxel size (--voxel-size) or a shorter view (--fov)")


def make_phantom(params: PhantomParams | None = None, *, rng=None, progress: bool = False,
                 **kwargs) -> tuple[np.ndarray, PhantomTruth]:
    """Generate a CT volume of n twisted filaments and its ground truth.

    Parameters
    ----------
    params : PhantomParams, optional
        All parameters; or give them as keyword arguments (``n_filaments=8,
        theta_deg=360, ...``), which override fields of ``params``.
    rng : int or numpy.random.Generator, optional
        Seed for the packing, migration phases, noise and rings. The same seed
        gives the same bytes.
    progress : bool
        Show a progress bar over slices (tqdm).

    Returns
    -------
    volume : ndarray, shape (z, y, x), dtype ``params.dtype``
    truth : PhantomTruth

    Examples
    --------
    >>> vol, truth = make_phantom(n_filaments=4, theta_deg=360, voxel_size_mm=0.5,
    ...                           fov_mm=(-5, 5), rng=1)
    >>> vol.shape[0] == len(truth.centres.z.unique())
    True
    """
    params = replace(params or PhantomParams(), **kwargs)
    rng = np.random.default_rng(rng)
    spacing = params.voxel_size
    found_warnings: list[str] = []

    # ---- the model's geometry, the field of view, the centrelines in view
    g = geometry.resolve_geometry(
        params.n_filaments, np.radians(params.theta_deg), d=params.diameter_mm, R_0=params.clamp_radius_mm,
        L_0=params.filament_length_mm, L=params.length_mm, L_B=params.bundle_length_mm,
        theta_c=None if params.theta_c_deg is None else np.radians(params.theta_c_deg),
        packing=params.packing, migration_amplitude=params.migration_amplitude_mm,
        migration_wavelength=params.migration_wavelength_mm,
        max_inclination=None if params.max_inclination_deg is None else np.radians(params.max_inclination_deg),
        compression=params.compression, rng=rng)
    fov = _field_of_view(params, g)
    _check_size(params, fov, spacing)
    lines, sep = _centrelines_in_view(params, g, fov, found_warnings, rng)

    # ---- the scanner's frame, the truth's centres, the rendered and degraded volume
    frame = _scanner_frame(params, lines, fov)
    centres = _truth_centres(params, g.n, lines, frame)
    volume, clamp_slices = _render(params, frame, g.L / 2.0, progress)
    ny, nx = frame.shape[1:]
    inside = (centres.y >= 0) & (centres.y <= ny - 1) & (centres.x >= 0) & (centres.x <= nx - 1)
    centres = centres[inside].reset_index(drop=True)
    volume = _degrade(volume, params, rng, found_warnings)

    truth = _make_truth(params, g, lines, centres, frame.shape, spacing, frame.origin, frame.axis_dir, sep,
                        found_warnings, clamp_slices)
    gap = closest_surfaces(list(zip(lines.points, lines.region)), np.full(g.n, params.diameter_mm), fov)
    truth = replace(truth, fanout_gap_mm=gap if np.isfinite(gap) else float("nan"))
    issue(found_warnings)
    return volume, truth


def _field_of_view(params: PhantomParams, g) -> tuple[float, float]:
    """The range along the twist axis the volume covers (mm from the bundle's centre): ``fov_mm``, the
    bundle's middle 80% for a region of interest, or clamp to clamp with the clamps' thickness (at most
    ``max_view_mm`` either way)."""
    if params.fov_mm is None and params.roi_margin_mm is not None:
        if not g.bundled:
            raise ValueError(f"roi_margin_mm (--roi) needs a bundle: theta = {params.theta_deg:g} deg is before "
                             f"contact (theta_c = {np.degrees(g.theta_c):.1f} deg)")
        return (-0.4 * g.L_B, 0.4 * g.L_B)
    half = g.L / 2.0
    fov = params.fov_mm if params.fov_mm is not None else (-half - params.clamp_thickness_mm,
                                                           half + params.clamp_thickness_mm)
    if params.fov_mm is None and params.max_view_mm is not None:
        fov = (max(fov[0], -params.max_view_mm), min(fov[1], params.max_view_mm))
    return fov


def _centrelines_in_view(params: PhantomParams, g, fov, found_warnings: list, rng):
    """The filaments' centrelines sampled at a quarter voxel over the field of view (and a margin), the
    fan-outs pushed aside by ``fanout_bend_mm`` and bent apart where they would overlap; and the closest
    approach of the axes in the bundle."""
    d = params.diameter_mm
    step = min(params.voxel_size) / 4.0
    # fan-outs bent apart where they would overlap in the image (a tilt moves its ends by R_0 sin(tilt))
    margin = d + params.clamp_radius_mm * np.sin(np.radians(params.tilt_deg))
    lines = geometry.bend_fanouts(geometry.sample_centrelines(g, step), g, params.fanout_bend_mm, rng)
    lines = geometry.separate_fanouts(lines, g, (fov[0] - margin, fov[1] + margin))
    sep = geometry.min_separation(lines, region=1) if g.bundled else float("nan")
    if g.bundled and sep < 0.7 * d:
        found_warnings.append(f"filament axes come within {sep:.2f} mm (d = {d} mm) in the bundle: "
                              f"sections overlap strongly; reduce the migration amplitude")
    return lines, sep


@dataclass(frozen=True)
class _Frame:
    """The scanner's frame: slice k lies at world z = k dz; ``world``, ``world_t`` each filament's
    centreline samples and tangents there (mm, (z, y, x)); ``origin`` the bundle centre."""

    R: np.ndarray
    axis_dir: np.ndarray
    shape: tuple[int, int, int]
    origin: np.ndarray
    world: list
    world_t: list


def _scanner_frame(params: PhantomParams, lines, fov) -> _Frame:
    """The tilted and offset centrelines in the scanner's frame, and the image size (``shape_yx``, or just
    large enough for the filaments in view, shrunk by ``crop_fraction``)."""
    dz, dy, dx = params.voxel_size
    d = params.diameter_mm
    R = tilt_rotation(np.radians(params.tilt_deg), np.radians(params.tilt_azimuth_deg))
    axis_dir = R @ np.array([1.0, 0.0, 0.0])
    nz = int(round((fov[1] - fov[0]) * axis_dir[0] / dz)) + 1
    world = [p @ R.T for p in lines.points]  # (s, y', x') -> tilted (z, y, x), origin at the bundle centre
    world_t = [t @ R.T for t in lines.tangents]
    z_origin = -fov[0] * axis_dir[0]  # world z of the bundle centre
    if params.shape_yx is not None:
        ny, nx = (int(v) for v in params.shape_yx)
    elif params.roi_margin_mm is not None:  # the bundle's outer radius, half a diameter and the margin
        outer = max(float(np.hypot(p[:, 1], p[:, 2])[r == 1].max()) for p, r in zip(lines.points, lines.region)
                    if (r == 1).any())
        # and the axis' excursion across the image over the view where it is tilted
        excursion = max(abs(fov[0]), abs(fov[1])) * np.sin(np.radians(params.tilt_deg))
        half = outer + d / 2 + params.roi_margin_mm + excursion
        ny = 2 * int(np.ceil((half + abs(params.offset_mm[0])) / dy)) + 1
        nx = 2 * int(np.ceil((half + abs(params.offset_mm[1])) / dx)) + 1
    else:
        z_lo, z_hi = -z_origin, (nz - 1) * dz - z_origin
        in_view = [w[(w[:, 0] >= z_lo - d) & (w[:, 0] <= z_hi + d)] for w in world]
        reach = np.concatenate([np.abs(w[:, 1:]) for w in in_view if len(w)] or [np.zeros((1, 2))])
        margin = d + 3 * min(dy, dx)
        if params.clamp_thickness_mm > 0:
            reach = np.vstack([reach, [params.clamp_radius_mm + d] * 2])
        half_y = reach[:, 0].max() + abs(params.offset_mm[0]) + margin
        half_x = reach[:, 1].max() + abs(params.offset_mm[1]) + margin
        if params.fbp:  # the scanner sees only the disc inscribed in the image: keep everything inside it
            half_y = half_x = np.hypot(reach[:, 0], reach[:, 1]).max() + np.hypot(*params.offset_mm) + margin
        crop = params.crop_fraction or 1.0
        ny = 2 * int(np.ceil(crop * half_y / dy)) + 1
        nx = 2 * int(np.ceil(crop * half_x / dx)) + 1
    centre_yx = np.array([(ny - 1) / 2 * dy + params.offset_mm[0], (nx - 1) / 2 * dx + params.offset_mm[1]])
    origin = np.array([z_origin, *centre_yx])
    world = [w + origin for w in world]
    return _Frame(R=R, axis_dir=axis_dir, shape=(nz, ny, nx), origin=origin, world=world, world_t=world_t)


def _truth_centres(params: PhantomParams, n: int, lines, frame: _Frame) -> pd.DataFrame:
    """Where each centreline crosses each slice plane: ``filament, z, y, x`` (voxels), ``s_mm, r_mm``,
    the inclination to the twist axis and the tilt to the scanner's z, the tangent, the region."""
    dz, dy, dx = params.voxel_size
    world, world_t = frame.world, frame.world_t
    nz = frame.shape[0]
    slice_z = np.arange(nz) * dz
    rows = []
    for i in range(n):
        w, t = world[i], world_t[i]
        if np.any(np.diff(w[:, 0]) <= 0):
            raise ValueError(f"filament {i} turns back along z (tilt {params.tilt_deg} deg plus inclination "
                             f"reach 90 deg); reduce the tilt or the twist")
        k = np.flatnonzero((slice_z >= w[0, 0]) & (slice_z <= w[-1, 0]))
        if len(k) == 0:
            continue
        zq = slice_z[k]
        cols = {name: np.interp(zq, w[:, 0], w[:, j]) for j, name in ((1, "y_mm"), (2, "x_mm"))}
        tan = np.column_stack([np.interp(zq, w[:, 0], t[:, j]) for j in range(3)])
        tan /= np.linalg.norm(tan, axis=1, keepdims=True)
        s_mm = np.interp(zq, w[:, 0], lines.points[i][:, 0])
        local_t = np.column_stack([np.interp(zq, w[:, 0], lines.tangents[i][:, j]) for j in range(3)])
        local_t /= np.linalg.norm(local_t, axis=1, keepdims=True)
        region = lines.region[i][np.clip(np.searchsorted(w[:, 0], zq), 0, len(w) - 1)]
        rows.append(pd.DataFrame({
            "filament": i, "z": k, "y": cols["y_mm"] / dy, "x": cols["x_mm"] / dx, "s_mm": s_mm,
            "r_mm": np.interp(zq, w[:, 0], lines.radius[i]),
            "inclination_deg": np.degrees(np.arccos(np.clip(local_t[:, 0], -1, 1))),
            "tilt_deg": np.degrees(np.arccos(np.clip(tan[:, 0], -1, 1))),
            "tz": tan[:, 0], "ty": tan[:, 1], "tx": tan[:, 2],
            "region": [REGION_NAMES[int(v)] for v in region],
        }))
    return pd.concat(rows, ignore_index=True) if rows else pd.DataFrame(
        columns=["filament", "z", "y", "x", "s_mm", "r_mm", "inclination_deg", "tilt_deg", "tz", "ty", "tx",
                 "region"])


def _render(params: PhantomParams, frame: _Frame, half_length_mm: float, progress: bool):
    """The noise-free volume: every filament a tube with partial-volume edges, continued into its clamps,
    and the clamps (with ``clamp_thickness_mm``); and the slices that show them."""
    d = params.diameter_mm
    volume = np.zeros(frame.shape, np.float32)
    clamp_level = 1.5
    # the filaments go on into their clamps: drawn ending at the clamp plane, an oblique section there was cut
    # short on one side for (d/2) tan(tilt) along z (1-3 px off in the slices beside the clamps at 63 deg)
    scanner.draw_tubes(volume, [_continued(w, t, 3.0 * d) for w, t in zip(frame.world, frame.world_t)], d,
                         params.voxel_size, progress=progress)
    clamp_slices = ()
    if params.clamp_thickness_mm > 0:
        clamp_slices = _render_clamps(volume, frame.R, frame.origin, half_length_mm, params.clamp_thickness_mm,
                                      params.clamp_radius_mm + d, params.voxel_size, clamp_level)
    return volume, clamp_slices


def _degrade(volume: np.ndarray, params: PhantomParams, rng, found_warnings: list) -> np.ndarray:
    """The scanner's blur, noise and rings (or a simulated acquisition and filtered back-projection),
    then the volume in ``params.dtype`` (:mod:`ctbundle.phantoms._scanner`)."""
    scanner.blur(volume, params.psf_sigma_mm, params.voxel_size)
    if params.fbp:
        scanner.simulate_acquisition(volume, cnr=params.cnr, ring_amplitude=params.ring_amplitude,
                                     n_angles=params.n_angles, rng=rng)
    else:
        scanner.add_noise_and_rings(volume, cnr=params.cnr, ring_amplitude=params.ring_amplitude, rng=rng)
    volume, clipped = scanner.quantise(volume, params.dtype)
    if clipped > 1e-4:
        found_warnings.append(f"{100 * clipped:.2f}% of voxels clipped to the {params.dtype} range; "
                              f"use dtype='float32' or a higher cnr")
    return volume


def _continued(points: np.ndarray, tangents: np.ndarray, length: float) -> np.ndarray:
    """A centreline's samples (z, y, x) continued straight along its end tangents by ``length`` (mm) at both
    ends, at the spacing of its samples."""
    step = float(np.median(np.linalg.norm(np.diff(points, axis=0), axis=1)))
    t = np.arange(1, int(np.ceil(length / step)) + 1)[:, None] * step
    low = points[0] - t[::-1] * tangents[0] / np.linalg.norm(tangents[0])
    high = points[-1] + t * tangents[-1] / np.linalg.norm(tangents[-1])
    return np.vstack([low, points, high])


def _render_clamps(volume, R, origin, half, thickness, radius, spacing, level) -> tuple:
    """Bright disc slabs beyond the clamp planes, s in +-[L/2, L/2 + thickness].

    Returns the ranges (first, last) of slices that show any part of a clamp.
    """
    dz, dy, dx = spacing
    nz, ny, nx = volume.shape
    yy, xx = np.meshgrid(np.arange(ny) * dy, np.arange(nx) * dx, indexing="ij")
    cos_t = R[0, 0]  # the axis's z component
    sin_t = np.sqrt(max(0.0, 1.0 - cos_t**2))
    inner = half * cos_t - radius * sin_t - dz  # slices closer to the centre than this miss both slabs
    shown = []
    for k in range(nz):
        if abs(k * dz - origin[0]) < inner:
            continue
        p = np.stack([np.full_like(yy, k * dz), yy, xx], axis=-1) - origin
        local = p @ R                                    # back to (s, y', x')
        s = np.abs(local[..., 0])
        disc = (s >= half) & (s <= half + thickness) & (np.hypot(local[..., 1], local[..., 2]) <= radius)
        if disc.any():
            np.maximum(volume[k], level * disc, out=volume[k])
            shown.append(k)
    return tuple((int(run[0]), int(run[-1])) for run in np.split(np.array(shown), np.flatnonzero(np.diff(shown) > 1) + 1)
                 if len(run))


def _fanout_inclination(points, inclination, region, code, exit_s, junction_mm) -> float:
    """The mean inclination of a fan-out (region ``code``) to the twist axis, past the rounded junction
    where it leaves the helix at ``s = exit_s`` (three bending lengths): the paper's alpha, "the average
    angle of inclination of the filaments in the fan out region"; for a straight fan-out its exact
    inclination."""
    beyond = (region == code) & (np.abs(points[:, 0]) >= abs(exit_s) + 3.0 * junction_mm)
    if not beyond.any():  # a fan-out shorter than its rounding: its clamp end
        beyond = np.flatnonzero(region == code)[[0 if code == 0 else -1]]
    return float(np.mean(inclination[beyond]))


def _make_truth(params, g, lines, centres, shape, spacing, origin, axis_dir, sep, found_warnings, clamp_slices):
    dz, dy, dx = spacing
    n = g.n
    if g.bundled:
        hb = g.L_B / 2.0
        exits = np.array([g.exits(i) for i in range(n)])
        r_low = np.array([g.radius(i, exits[i, 0]) for i in range(n)])
        r_high = np.array([g.radius(i, exits[i, 1]) for i in range(n)])
        alpha_low, alpha_high = (np.degrees([_fanout_inclination(p, inc, reg, code, exits[i, side], g.junction_mm)
                                             for i, (p, inc, reg) in enumerate(zip(lines.points, lines.inclination,
                                                                                   lines.region))])
                                 for side, code in ((0, 0), (1, 2)))
        r_mid = np.array([g.radius(i, 0.0) for i in range(n)])
        slope = np.array([g.radius_slope(i, 0.0) for i in range(n)])
        phi = np.degrees(np.arctan(np.hypot(g.omega_B * r_mid, slope)))
        ends = [origin[0] + s * axis_dir[0] for s in (-hb, hb)]
        bundle_z = tuple(float(e / dz) for e in ends)
    else:
        r_mid = r_low = r_high = g.r0
        exits = np.zeros((n, 2))
        alpha = np.degrees(np.arctan(2 * g.R_0 * np.sin(g.theta / 2) / g.L))
        alpha_low = alpha_high = phi = np.full(n, alpha)
        bundle_z = None
    filaments = pd.DataFrame({
        "filament": np.arange(n), "r_mm": r_mid, "phi_deg": phi,
        "r_low_mm": r_low, "r_high_mm": r_high, "alpha_low_deg": alpha_low, "alpha_high_deg": alpha_high,
        "exit_low_mm": exits[:, 0], "exit_high_mm": exits[:, 1],
        "clamp_angle_low_deg": np.degrees(lines.clamp_angle_low),
        "clamp_angle_high_deg": np.degrees(lines.clamp_angle_high),
        "twist_deg": np.degrees(lines.clamp_angle_high - lines.clamp_angle_low),
        "migration_amplitude_mm": g.migration_amplitude, "migration_phase_rad": g.migration_phase,
    })
    return PhantomTruth(
        params=params, shape=shape, voxel_size_mm=(dz, dy, dx), bundled=g.bundled,
        theta_c_deg=float(np.degrees(g.theta_c)), length_mm=g.L, bundle_length_mm=g.L_B,
        twist_rate_rad_per_mm=g.omega_B,
        axis_point_vox=(float(origin[0] / dz), float(origin[1] / dy), float(origin[2] / dx)),
        axis_direction=tuple(float(v) for v in axis_dir), tilt_deg=float(params.tilt_deg),
        bundle_z_vox=bundle_z, R_g_mm=float(np.sqrt(np.mean(r_mid**2))), R_min_mm=float(r_mid.min()),
        R_max_mm=float(r_mid.max()), min_separation_mm=sep, packing=g.packing, clamp_slices=clamp_slices,
        centres=centres, filaments=filaments, warnings=tuple(found_warnings))
