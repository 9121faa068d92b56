"""A second phantom generator: tubes rendered from their 3D distance field, packed by 3D contact.

:mod:`ctbundle.phantoms` builds the paper's geometry (uniform clamps, staggered
exits, a packing collapsed from the contact ring, the clamps in the image, ring
artefacts or a simulated acquisition). A tracker validated only there can learn
that generator's habits. This module makes the same kind of scene another way,
so that the two can check each other (the 3D separation of helices and fan-outs,
:mod:`ctbundle.phantoms`, is shared):

* **Packing**: the filaments are helices about one axis with one twist rate
  ``Omega``; two helices at radii ``r_i, r_j`` and azimuths ``psi_i, psi_j``
  are closest at ``D^2 = min_t (r_i^2 + r_j^2 - 2 r_i r_j cos(psi_j - psi_i +
  Omega t) + t^2)``. The packing pulls every filament towards the axis and
  pushes apart every pair with ``D`` below the mean of their diameters, until
  it is jammed: a tight bundle, every filament touching its neighbours in 3D.
* **Fan-outs**: at each bundle end every filament leaves along the projection
  of its helix's tangent towards the point where that line reaches the clamp
  radius ``R_0`` at the clamp plane (clamp points where tangency puts them, not
  uniform, but moved apart where two would be closer than 1.2 d), the kink
  rounded over one diameter. Straight lines from a jammed bundle pass through
  each other, so the fan-outs are then bent smoothly around each other (a few
  sine modes per fan-out, zero with zero slope at the bundle's end, and a slide
  of the clamp point along the clamp circle) until their surfaces no longer
  overlap: ``tan(alpha_i) = sqrt(R_0^2 - r_i^2) / ((L - L_B)/2)`` holds on
  average, not along each fan-out.
* **Rendering and scanning** through the scanner model both generators share
  (:mod:`ctbundle.phantoms._scanner`): a voxel's occupancy a one-voxel ramp of
  its 3D distance to the centreline, the occupancies of all filaments added
  (clipped at 1); a 3D Gaussian point-spread function; beam-hardening cupping
  (the filament signal dips towards the middle of the bundle), a drift of the
  contrast and of the background along z, Gaussian noise at a
  contrast-to-noise ratio, ``uint16`` quantisation.
* **Degradation of the scene**: a spread of diameters, an in-plane field of
  view that cuts the fan-outs (``fov_radius_mm``: the image is the square of
  that half-width about the axis).

The truth is the centre of every filament in every slice where its centreline
crosses the slice plane inside the image (``filament, z, y, x`` in voxels),
with the region (``fanout_low``, ``bundle``, ``fanout_high``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd

from . import _scanner as scanner
from ._separation import closest_surfaces, helix_gaps, push_apart_helices, relax_fanouts
from ._paper import tilt_rotation  # the scanner frame: the same for both generators

__all__ = ["TubePhantomParams", "TubeTruth", "make_tube_phantom", "tight_packing"]


@dataclass(frozen=True)
class TubePhantomParams:
    """Parameters of a tube phantom (mm, degrees).

    n_filaments, diameter_mm, diameter_spread : n filaments of diameter d, each
        scaled by ``1 + spread * N(0, 1)`` (clipped to +-2.5 spread).
    bundle_twist_deg : how far each filament turns about the axis inside the bundle,
        ``Omega L_B`` (the applied twist theta minus theta_c and the fan-outs' turns).
    length_mm, bundle_length_mm, clamp_radius_mm : L (clamp to clamp), L_B, R_0. By default L_B is
        the length over which the twist gives the outermost filaments about ``max_inclination_deg``
        (``Omega R = tan(phi)`` with R the radius of a compact disc of n sections, 0.54 d sqrt(n)),
        and L = max(80 mm, L_B / 0.6): a bundle that grows with the twist, as the paper's do,
        instead of helices steeper than a rope's.
    migration_amplitude_mm, migration_wavelength_mm : ``r_i(s) = r_i + A sin(2 pi s / lambda + phase_i)``.
    tilt_deg, tilt_azimuth_deg, offset_mm : tilt of the axis against z (towards the in-plane
        direction at the azimuth, from +x towards +y) and (y, x) offset of the axis from the image centre.
    voxel_size_mm : cubic voxels.
    z_range_mm : (low, high) along the axis from the bundle centre; default the clamps less 1 mm, at
        most 60 mm either side (a scan's field of view: long bundles are cut).
    fov_radius_mm : half-width of the square image about the axis; default all filaments in view.
    crop_fraction : with the default field of view, shrink its half-width by this factor (fan-outs
        and, below about 0.5, the bundle leave the image).
    psf_sigma_mm, cnr, cupping, drift : blur; contrast-to-noise ratio; fractional dip of the filament
        signal at the bundle's middle; relative change of the contrast from the first slice to the last
        (the background drifts by a tenth of the contrast times the same fraction).
    compression : soft contacts, as a fraction of d (0 to 0.15): the bundle is packed (and its fan-outs
        kept apart) as if each tube were thinner by this much and rendered at its diameter, so that
        neighbours press up to ``compression * d`` into each other; their occupancies add and clip at
        one, so the seam between pressed neighbours vanishes, as it does where silicone flattens.
    roi_margin_mm : a scan of the bundle's middle (a region of interest): the image's half-width is the
        bundle's outer radius (the largest r_i plus the migration and d/2) plus this margin, plus the
        tilted axis' excursion, and the default ``z_range_mm`` the middle 80% of L_B.
    """

    n_filaments: int = 16
    diameter_mm: float = 2.5
    diameter_spread: float = 0.0
    bundle_twist_deg: float = 720.0
    length_mm: float | None = None
    bundle_length_mm: float | None = None
    max_inclination_deg: float = 50.0
    clamp_radius_mm: float = 20.0
    migration_amplitude_mm: float = 0.0
    migration_wavelength_mm: float = 20.0
    tilt_deg: float = 0.0
    tilt_azimuth_deg: float = 0.0
    offset_mm: tuple[float, float] = (0.0, 0.0)
    voxel_size_mm: float = 0.21
    z_range_mm: tuple[float, float] | None = None
    fov_radius_mm: float | None = None
    crop_fraction: float | None = None
    psf_sigma_mm: float = 0.1
    cnr: float | None = 8.0
    cupping: float = 0.0
    drift: float = 0.0
    compression: float = 0.0
    roi_margin_mm: float | None = None

    def __post_init__(self):
        if not (isinstance(self.n_filaments, (int, np.integer)) and self.n_filaments >= 2):
            raise ValueError(f"n_filaments must be an integer >= 2, got {self.n_filaments!r}")
        for name in ("diameter_mm", "length_mm", "bundle_length_mm", "clamp_radius_mm", "voxel_size_mm",
                     "migration_wavelength_mm", "bundle_twist_deg"):
            if getattr(self, name) is not None and not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        if self.crop_fraction is not None and not 0.2 <= self.crop_fraction <= 1.0:
            raise ValueError(f"crop_fraction must be None or in [0.2, 1], got {self.crop_fraction!r}")
        if not 5 <= self.max_inclination_deg <= 75:
            raise ValueError(f"max_inclination_deg must lie in [5, 75], got {self.max_inclination_deg!r}")
        if self.length_mm is not None and self.bundle_length_mm is not None and \
                not self.bundle_length_mm < self.length_mm:
            raise ValueError(f"bundle_length_mm ({self.bundle_length_mm}) must be below length_mm ({self.length_mm})")
        if self.roi_margin_mm is not None and not 0 <= self.roi_margin_mm <= 100:
            raise ValueError(f"roi_margin_mm must be None or 0 to 100 mm, got {self.roi_margin_mm!r}")
        if not 0 <= self.compression <= 0.15:
            raise ValueError(f"compression must lie in [0, 0.15] (a fraction of d), got {self.compression!r}")
        if not 0 <= self.cupping < 1 or not 0 <= self.diameter_spread < 0.2:
            raise ValueError(f"cupping must lie in [0, 1) and diameter_spread in [0, 0.2), got {self.cupping!r} "
                             f"and {self.diameter_spread!r}")

    def resolved(self) -> "TubePhantomParams":
        """These parameters with L_B and L filled in (see the class docstring)."""
        LB = self.bundle_length_mm
        if LB is None:
            omega = math.tan(math.radians(self.max_inclination_deg)) / (0.54 * self.diameter_mm
                                                                         * math.sqrt(self.n_filaments))
            LB = math.radians(self.bundle_twist_deg) / omega
        L = self.length_mm if self.length_mm is not None else max(80.0, LB / 0.6)
        return replace(self, bundle_length_mm=float(LB), length_mm=float(L))


@dataclass(frozen=True)
class TubeTruth:
    """What a tube phantom was made from: centres per slice (voxels) and the bundle's parameters.

    ``min_separation_mm`` is the packing's closest approach of two filaments' surfaces in the helix,
    ``fanout_gap_mm`` the same anywhere in the image (negative where two overlap by that much). On the
    tight and random validation sets (2026-12-16, d = 2.5 mm) it is -0.31 mm at worst without
    migration (surfaces pressed into each other just past the bundle's ends, where the helix does not
    move) and down to -0.58 mm with it (the migration, up to 0.3 mm, moves neighbours' radii
    independently); straight fan-outs had reached -2.4 mm.
    """

    params: TubePhantomParams
    shape: tuple[int, int, int]
    voxel_size_mm: tuple[float, float, float]
    diameters_mm: np.ndarray
    radii_mm: np.ndarray
    twist_rate_rad_per_mm: float
    bundle_z_vox: tuple[float, float]
    min_separation_mm: float
    centres: pd.DataFrame = field(repr=False)
    fanout_gap_mm: float = float("nan")
    clamp_slices: tuple = ()

    def centres_outside_clamps(self) -> pd.DataFrame:
        """Every true centre (a tube phantom shows no clamps): what tracking is scored against."""
        return self.centres


def tight_packing(diameters, omega, rng, *, n_iter=1500):
    """Jammed positions (y, x) in mm of helices of these diameters turning at ``omega`` rad/mm about (0, 0).

    Pull towards the axis, push apart every pair closer in 3D than the mean of their diameters
    (each pair's push acts at its closest approach, carried back to the slice by the rotation
    ``omega t``), repeat until no pair overlaps by more than 0.1% of d and the pull no longer
    gains room.
    """
    d = np.asarray(diameters, float)
    n = len(d)
    need = 0.5 * (d[:, None] + d[None, :])
    radius = 0.6 * math.sqrt(n) * d.mean()
    a = rng.uniform(0, 2 * np.pi, n)
    rr = radius * np.sqrt(rng.uniform(0, 1, n))
    pos = np.column_stack([rr * np.sin(a), rr * np.cos(a)])
    reach = 2.5 * d.max()
    tolerance = 1e-3 * d.mean()
    for it in range(n_iter):
        pull = 0.01 * max(0.0, 1.0 - it / (0.8 * n_iter))
        pos *= 1.0 - pull
        for _ in range(10):
            if not push_apart_helices(pos, need, omega, reach, tolerance):
                break
        pos -= pos.mean(axis=0)
    gap, _, _ = helix_gaps(pos, need, omega, reach)
    return pos, float(gap.min())


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _spread_on_circle(angles, min_gap):
    """Angles moved apart (least change, in order around the circle) until neighbours are ``min_gap`` apart."""
    order = np.argsort(angles)
    a = np.unwrap(angles[order])
    for _ in range(500):
        gaps = np.diff(np.r_[a, a[0] + 2 * np.pi])
        short = gaps < min_gap
        if not short.any():
            break
        for j in np.flatnonzero(short):  # push the two ends of each short gap apart by half the shortfall
            push = 0.5 * (min_gap - gaps[j]) + 1e-6
            a[j] -= push
            a[(j + 1) % len(a)] += push
    out = np.empty_like(angles)
    out[order] = a
    return out


def _centrelines(p: TubePhantomParams, pos, omega, amp, phase, ds):
    """Straight fan-outs: centreline samples (s, y', x') per filament in the axis frame, and their
    region codes.

    Filament i leaves the helix at ``s = -+L_B/2`` along the projection of its tangent, towards the
    clamp point where that line meets the clamp radius; clamp points closer than 1.2 diameters across
    their inclined lines are moved apart along the clamp circle (holes in a clamp cannot overlap),
    which turns those fan-outs slightly away from the tangent.
    """
    L, LB, R0 = p.length_mm, p.bundle_length_mm, p.clamp_radius_mm
    n = len(pos)
    hb = LB / 2
    k = 2 * np.pi / p.migration_wavelength_mm
    s = np.arange(-L / 2, L / 2 + ds / 2, ds)
    width = p.diameter_mm  # the kink at each bundle end is rounded over this length of s
    r0, psi0 = np.hypot(pos[:, 0], pos[:, 1]), np.arctan2(pos[:, 0], pos[:, 1])

    def helix(q):
        r = r0[:, None] + amp[:, None] * np.sin(k * q + phase[:, None])
        a = psi0[:, None] + omega * q
        return np.stack([r * np.sin(a), r * np.cos(a)], axis=-1)  # (n, len(q), 2)

    ends = {}
    for end in (-1, 1):
        e = helix(np.array([end * hb]))[:, 0]
        h = 1e-4
        tan = (helix(np.array([end * hb + h]))[:, 0] - helix(np.array([end * hb - h]))[:, 0]) * end
        u = tan / np.maximum(np.hypot(tan[:, 0], tan[:, 1]), 1e-12)[:, None]
        eu = (e * u).sum(axis=1)
        t_clamp = -eu + np.sqrt(eu * eu - (e * e).sum(axis=1) + R0 * R0)
        clamp = e + t_clamp[:, None] * u
        # neighbours at the clamp must be 1.2 d apart across their (inclined) lines, not only along the circle
        incline = np.hypot(*(clamp - e).T) / (L / 2 - hb)
        gap = min(1.2 * p.diameter_mm * math.sqrt(1 + incline.max() ** 2) / R0, 0.95 * 2 * np.pi / n)
        angle = _spread_on_circle(np.arctan2(clamp[:, 0], clamp[:, 1]), gap)
        ends[end] = (e, R0 * np.column_stack([np.sin(angle), np.cos(angle)]))

    out = []
    for i, yx in enumerate(helix(s)):
        region = np.ones(len(s), np.int8)
        for end, code in ((-1, 0), (1, 2)):
            e, clamp = ends[end][0][i], ends[end][1][i]
            beyond = end * s - hb
            line = e + np.clip(beyond / (L / 2 - hb), 0.0, None)[:, None] * (clamp - e)
            blend = _smoothstep((beyond + width / 2) / width)[:, None]  # 0 inside, 1 a half-width past
            near = beyond > -width / 2
            yx[near] = (1 - blend[near]) * yx[near] + blend[near] * line[near]
            region[beyond > 0] = code
        out.append((np.column_stack([s, yx]), region))
    return out


def _scanner_frame(p: TubePhantomParams, lines, outer_mm: np.ndarray, diam: np.ndarray, z_range):
    """The axis' rotation into the scanner (``tilt_deg`` towards ``tilt_azimuth_deg``), the volume's shape
    and the bundle centre's position (z, y, x) in mm: slice k at z = k h, the bundle centre at the middle
    of ``z_range``. The image is the square of half-width ``fov_radius_mm``, or the bundle's outer radius
    ``outer_mm`` plus ``roi_margin_mm`` (a region of interest), or just wide enough for every filament in
    view (times ``crop_fraction``), plus the tilted axis' excursion."""
    h, (z_lo, z_hi) = p.voxel_size_mm, z_range
    R = tilt_rotation(math.radians(p.tilt_deg), math.radians(p.tilt_azimuth_deg))
    nz = int(round((z_hi - z_lo) * R[0, 0] / h)) + 1
    if p.fov_radius_mm is not None:
        half = p.fov_radius_mm
    elif p.roi_margin_mm is not None:
        half = float(outer_mm.max()) + p.roi_margin_mm + max(abs(z_lo), abs(z_hi)) * math.sin(math.radians(p.tilt_deg))
    else:
        reach = max(np.abs(c[(c[:, 0] >= z_lo) & (c[:, 0] <= z_hi), 1:]).max() for c, _ in lines)
        half = reach + (z_hi - z_lo) / 2 * math.sin(math.radians(p.tilt_deg)) + diam.max() + 3 * h
        half *= p.crop_fraction or 1.0
    ny = nx = 2 * int(math.ceil((half + max(abs(p.offset_mm[0]), abs(p.offset_mm[1]))) / h)) + 1
    origin = np.array([-z_lo * R[0, 0], (ny - 1) / 2 * h + p.offset_mm[0], (nx - 1) / 2 * h + p.offset_mm[1]])
    return R, (nz, ny, nx), origin


def _truth_centres(world: list, regions: list, shape, h: float,
                   names=("fanout_low", "bundle", "fanout_high")) -> pd.DataFrame:
    """Every filament's centre (``filament, z, y, x`` in voxels, and its region) in every slice its
    centreline crosses inside the image: the centreline ``world`` (z, y, x in mm) interpolated at the
    slice's z; ``regions`` codes each centreline point's region, an index into ``names``."""
    nz, ny, nx = shape
    rows = []
    zk = np.arange(nz) * h
    for i, (w, region) in enumerate(zip(world, regions)):
        # the pieces of the centreline inside the image's slices along which z rises: a fan-out beyond the
        # image is free to swing far (relax_fanouts keeps only what is seen) and may come back into it (a case
        # of 11 filaments at 1334 deg, tilted 4 deg, had two fan-outs swung 20-500 mm that turned back at the
        # first slice, and their centres went missing); a slice crossed twice keeps its first crossing
        near = (w[:, 0] >= 0.0) & (w[:, 0] <= (nz - 1) * h)
        rising = np.r_[np.diff(w[:, 0]) > 0, False]
        keep = near & rising
        cuts = np.flatnonzero(np.diff(keep.astype(np.int8))) + 1
        for run in np.split(np.arange(len(w)), cuts):
            if not keep[run[0]]:
                continue
            # with the points either side, if z rises to them (the first and last slices)
            if run[-1] + 1 < len(w):
                run = np.r_[run, run[-1] + 1]
            if run[0] > 0 and w[run[0] - 1, 0] < w[run[0], 0]:
                run = np.r_[run[0] - 1, run]
            wr, rr = w[run], region[run]
            inside = (zk >= wr[0, 0]) & (zk <= wr[-1, 0])
            zq = zk[inside]
            y = np.interp(zq, wr[:, 0], wr[:, 1]) / h
            x = np.interp(zq, wr[:, 0], wr[:, 2]) / h
            reg = rr[np.clip(np.searchsorted(wr[:, 0], zq), 0, len(wr) - 1)]
            rows.append(pd.DataFrame({"filament": i, "z": np.flatnonzero(inside), "y": y, "x": x,
                                      "region": np.array(names)[reg]}))
    centres = pd.concat(rows, ignore_index=True).drop_duplicates(["filament", "z"]).sort_values(["filament", "z"])
    centres = centres[(centres.y >= 0) & (centres.y <= ny - 1) & (centres.x >= 0) & (centres.x <= nx - 1)]
    return centres.reset_index(drop=True)


def make_tube_phantom(params: TubePhantomParams | None = None, *, rng=None, **kwargs):
    """A CT volume of n tubes in a tight twisted bundle, and its truth (see the module docstring).

    Parameters
    ----------
    params : TubePhantomParams, optional
        All parameters; or give them as keyword arguments, which override fields of ``params``.
    rng : int or numpy.random.Generator, optional
        Seed: the same seed gives the same bytes.

    Returns
    -------
    volume : ndarray (z, y, x) of uint16
        Background level 10000, filaments 30000 before cupping and drift.
    truth : TubeTruth
        The centres (``filament, z, y, x`` in voxels) and the bundle's geometry.

    Examples
    --------
    >>> import ctbundle as cb
    >>> vol, truth = cb.make_tube_phantom(n_filaments=4, bundle_twist_deg=400.0, voxel_size_mm=0.4, cnr=None, rng=2)
    >>> vol.dtype.name, int(truth.centres.groupby("z").size().max())
    ('uint16', 4)
    """
    p = replace(params or TubePhantomParams(), **kwargs).resolved()
    rng = np.random.default_rng(rng)
    n, h = p.n_filaments, p.voxel_size_mm
    spacing = (h, h, h)
    # ---- the packing: diameters, twist rate, jammed positions, migration
    diam = p.diameter_mm * (1 + p.diameter_spread * np.clip(rng.standard_normal(n), -2.5, 2.5))
    omega = math.radians(p.bundle_twist_deg) / p.bundle_length_mm
    # soft contacts: packed as if each tube were thinner by the compression, rendered at its diameter,
    # so that neighbours press up to compression * d into each other and the seam between them vanishes
    contact = diam * (1 - p.compression)
    pos, gap = tight_packing(contact, omega, rng)
    if p.compression:  # the surfaces' closest approach at the tubes' own diameters (negative: pressed)
        gap = float(helix_gaps(pos, 0.5 * (diam[:, None] + diam[None, :]), omega, 2.5 * diam.max())[0].min())
    radii = np.hypot(pos[:, 0], pos[:, 1])
    amp = np.minimum(p.migration_amplitude_mm, 0.8 * radii)
    phase = rng.uniform(0, 2 * np.pi, n)

    # ---- the centrelines (fan-outs bent apart) in the axis frame, then in the scanner's
    view = min(p.length_mm / 2 - 1, 60.0) if p.roi_margin_mm is None else 0.4 * p.bundle_length_mm
    z_lo, z_hi = p.z_range_mm if p.z_range_mm is not None else (-view, view)
    hb = np.full((n, 2), p.bundle_length_mm / 2)
    lines = relax_fanouts(_centrelines(p, pos, omega, amp, phase, ds=0.03), contact, (z_lo, z_hi), p.length_mm / 2, hb)
    R, shape, origin = _scanner_frame(p, lines, radii + amp + diam / 2, diam, (z_lo, z_hi))
    world = [(c @ R.T) + origin for c, _ in lines]
    nz, ny, nx = shape

    # ---- the truth's centres, the rendered and scanned volume
    centres = _truth_centres(world, [region for _, region in lines], shape, h)
    volume = np.zeros(shape, np.float32)
    scanner.draw_tubes(volume, world, diam, spacing)
    scanner.blur(volume, p.psf_sigma_mm, spacing)
    axis_yx = np.array([origin[1] + R[1, 0] * (np.arange(nz) * h - origin[0]) / R[0, 0],
                        origin[2] + R[2, 0] * (np.arange(nz) * h - origin[0]) / R[0, 0]]).T / h
    out = scanner.scan_uint16(volume, cupping=p.cupping, drift=p.drift, cnr=p.cnr, axis_yx=axis_yx,
                              signal_radius_px=(radii.max() + diam.max()) / h, rng=rng)
    ends = [(origin[0] + R[0, 0] * e) / h for e in (-p.bundle_length_mm / 2, p.bundle_length_mm / 2)]
    truth = TubeTruth(params=p, shape=out.shape, voxel_size_mm=(h, h, h), diameters_mm=diam, radii_mm=radii,
                      twist_rate_rad_per_mm=omega, bundle_z_vox=(float(ends[0]), float(ends[1])),
                      min_separation_mm=float(gap), centres=centres,
                      fanout_gap_mm=closest_surfaces(lines, diam, (z_lo, z_hi)))
    return out, truth
