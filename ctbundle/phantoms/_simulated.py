"""A third phantom generator: a simulated state of the apparatus (:func:`ctbundle.simulate`) as a CT volume.

The other generators draw their geometry (helices packed by a rule, migration as a sine, contacts
relaxed by pushing); here it comes from the mechanics: the Cosserat rods' centrelines at rest at one
twist angle, which nobody drew. They are rendered through the scanner model the generators share
(:mod:`ctbundle.phantoms._scanner`): tubes of the rods' diameter (the pre-stretched one their contact
uses) about a cubic spline through its nodes, a Gaussian point-spread function, beam-hardening cupping
and a drift along z, then Gaussian noise and rings in the image or a simulated acquisition (Radon
transform, detector noise and offsets, filtered back-projection), ``uint16`` at background 10000 and
filaments 30000 (the tube generator's levels). The frame is the tube generator's: the bundle's centre
(the middle of the simulated bundle, or of the clamps before contact) at the middle of ``z_range_mm``,
the axis tilted by ``tilt_deg``, the image the square of ``fov_radius_mm`` or just wider than the
filaments in view (``roi_margin_mm``: just wider than the bundle).

The truth is the simulation's own: every filament's centre in every slice it crosses (``filament, z, y,
x`` in voxels, ``s_mm``, ``r_mm``, ``inclination_deg`` and ``region``), the bundle's ends and length
(as :func:`ctbundle.measure_bundle` finds them, :mod:`ctbundle.simulation._state`), R_g, R_min, R_max in
the central plane, and each filament's radius and inclination over the middle half of the bundle with
Eq. (2)'s twist rate fitted to them (:func:`ctbundle.simulation.bundle_inclinations`).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd

from . import _scanner as scanner
from ._paper import save_truth, truth_summary
from ._tube import _scanner_frame, _truth_centres

__all__ = ["SimulatedPhantomParams", "SimulatedTruth", "make_simulated_phantom"]

REGIONS = ("fanout_low", "bundle", "fanout_high", "hyperboloid")


@dataclass(frozen=True)
class SimulatedPhantomParams:
    """How a simulated state is scanned (mm, degrees); the names and meanings of
    :class:`ctbundle.phantoms.TubePhantomParams`' frame and degradation fields.

    voxel_size_mm : cubic voxels.
    z_range_mm : (low, high) along the axis from the bundle centre; default the clamps less 1 mm, at most
        60 mm either side (with ``roi_margin_mm``: the middle 80% of the bundle).
    fov_radius_mm, crop_fraction, roi_margin_mm : the image's half-width; a fraction of the default one;
        a scan of the bundle's middle, just wider than the bundle.
    tilt_deg, tilt_azimuth_deg, offset_mm : the axis against the scanner's z, and the (y, x) offset.
    psf_sigma_mm, cnr, cupping, drift : blur, contrast-to-noise ratio, beam-hardening dip, drift along z.
    rings : ring artefacts, std as a fraction of the contrast.
    fbp, n_angles : a simulated acquisition (Radon transform, noise in the projections, filtered
        back-projection) with that many projections (default pi / 2 times the image width).
    """

    voxel_size_mm: float = 0.25
    z_range_mm: tuple[float, float] | None = None
    fov_radius_mm: float | None = None
    crop_fraction: float | None = None
    roi_margin_mm: float | None = None
    tilt_deg: float = 0.0
    tilt_azimuth_deg: float = 0.0
    offset_mm: tuple[float, float] = (0.0, 0.0)
    psf_sigma_mm: float = 0.1
    cnr: float | None = 8.0
    cupping: float = 0.0
    drift: float = 0.0
    rings: float = 0.0
    fbp: bool = False
    n_angles: int | None = None

    def __post_init__(self):
        if not self.voxel_size_mm > 0:
            raise ValueError(f"--voxel-size {self.voxel_size_mm!r}: give a positive voxel size in mm")
        if self.crop_fraction is not None and not 0.2 <= self.crop_fraction <= 1.0:
            raise ValueError(f"--crop-fraction {self.crop_fraction!r}: give a fraction in [0.2, 1]")
        if not 0 <= self.cupping < 1:
            raise ValueError(f"cupping must lie in [0, 1), got {self.cupping!r}")


@dataclass(frozen=True)
class SimulatedTruth:
    """What a simulated phantom shows (see the module docstring); lengths in mm, positions in voxels."""

    params: SimulatedPhantomParams
    simulation: str
    theta_deg: float
    shape: tuple[int, int, int]
    voxel_size_mm: tuple[float, float, float]
    n_filaments: int
    diameter_mm: float
    bundled: bool
    length_mm: float
    bundle_length_mm: float
    bundle_z_vox: tuple[float, float] | None
    twist_rate_rad_per_mm: float
    eq2_r2: float
    R_g_mm: float
    R_min_mm: float
    R_max_mm: float
    tilt_deg: float
    axis_direction: tuple[float, float, float]
    axis_point_vox: tuple[float, float, float]
    torque_Nmm: float
    centres: pd.DataFrame = field(repr=False)
    filaments: pd.DataFrame = field(repr=False)

    def centres_outside_clamps(self) -> pd.DataFrame:
        """Every true centre (the clamps are not drawn): what tracking is scored against."""
        return self.centres

    def describe(self) -> list[tuple[str, str]]:
        lines = [("simulation", f"{self.simulation} at theta = {self.theta_deg:g} deg: n = {self.n_filaments}, "
                                f"L = {self.length_mm:.2f} mm, torque {self.torque_Nmm:.2f} N mm")]
        if self.bundled:
            lines.append(("bundle", f"L_B = {self.bundle_length_mm:.2f} mm, Omega_B = {self.twist_rate_rad_per_mm:.4f}"
                                    f" rad/mm (Eq. 2, R^2 = {self.eq2_r2:.3f}), R_g = {self.R_g_mm:.3f} mm, "
                                    f"R_min = {self.R_min_mm:.3f} mm, R_max = {self.R_max_mm:.3f} mm"))
        else:
            lines.append(("hyperboloid", f"before contact: waist R_g = {self.R_g_mm:.3f} mm"))
        return lines

    def summary(self) -> dict:
        """Everything but the per-slice centres, as plain JSON-ready values."""
        return truth_summary(self)

    def save(self, volume_path) -> tuple[Path, Path]:
        """Write ``<stem>.truth.json`` (summary and per filament) and ``<stem>.truth.csv`` (centres)."""
        return save_truth(self, volume_path)


def make_simulated_phantom(simulation, theta_deg: float, params: SimulatedPhantomParams | None = None, *,
                           rng=None, **kwargs):
    """A CT volume of a simulated state, and its truth (see the module docstring).

    Parameters
    ----------
    simulation : path or Simulation
        A folder :func:`ctbundle.simulate` wrote, or the :class:`ctbundle.simulation.Simulation` read from it.
    theta_deg : float
        The state's twist angle; it must be in the simulation and at rest.
    params : SimulatedPhantomParams, optional
        The frame and the scanner; or give its fields as keyword arguments (they override ``params``).
    rng : int or numpy.random.Generator, optional
        The noise's seed: the same seed gives the same bytes.

    Returns
    -------
    volume : ndarray (z, y, x) of uint16
    truth : SimulatedTruth

    Examples
    --------
    >>> import ctbundle as cb
    >>> from ctbundle.phantoms import make_simulated_phantom
    >>> _ = cb.simulate(cb.ModelParams(n=2, F_mu_N=0.0), [0, 90], "sim4", elements=16)
    >>> volume, truth = make_simulated_phantom("sim4", 90, voxel_size_mm=0.5, cnr=None, rng=1)
    >>> volume.dtype.name, int(truth.centres.groupby("z").size().max()), round(truth.R_g_mm, 1)
    ('uint16', 2, 17.7)
    """
    from ..simulation import bundle_inclinations, read_simulation, smooth_centrelines, state_numbers

    sim = read_simulation(simulation) if not hasattr(simulation, "centrelines") else simulation
    p = replace(params or SimulatedPhantomParams(), **kwargs)
    rng = np.random.default_rng(rng)
    nodes = sim.centrelines(theta_deg)
    row = sim.table[np.isclose(sim.table.theta_deg, theta_deg, atol=1e-6)].iloc[0]
    numbers = state_numbers(nodes)
    if numbers["turns_back"]:
        warnings.warn(f"theta = {theta_deg:g} deg: a filament runs back along the axis, so a slice crosses it "
                      f"twice; the truth keeps one centre per slice and is not exact there", stacklevel=2)
    n = int(nodes.filament.nunique())
    L = numbers["L_mm"]
    bundled = numbers["L_B_mm"] > 0
    centre = 0.5 * sum(numbers["bundle_z_mm"]) if bundled else L / 2
    diam = nodes.groupby("filament").diameter_mm.mean().to_numpy()
    h = p.voxel_size_mm

    # ---- the centrelines in the axis frame (s from the bundle's centre), with their regions
    lines = []
    for c in smooth_centrelines(nodes, ds=min(0.03, h / 4)):
        s = c[:, 0] - centre
        if bundled:
            lo, hi = (z - centre for z in numbers["bundle_z_mm"])
            region = np.where(s < lo, 0, np.where(s > hi, 2, 1)).astype(np.int8)
        else:
            region = np.full(len(s), 3, np.int8)
        lines.append((np.column_stack([s, c[:, 1], c[:, 2]]), region))
    if p.z_range_mm is not None:
        z_lo, z_hi = p.z_range_mm
    elif p.roi_margin_mm is not None and bundled:
        z_lo, z_hi = -0.4 * numbers["L_B_mm"], 0.4 * numbers["L_B_mm"]
    else:
        view = min(L / 2 - 1.0, 60.0)
        z_lo, z_hi = max(-view, -centre + 1.0), min(view, L - centre - 1.0)
    if not z_lo < z_hi:
        raise ValueError(f"z_range_mm {p.z_range_mm}: give LOW < HIGH (mm along the axis from the bundle's centre)")
    outer = np.array([np.hypot(c[:, 1], c[:, 2])[(c[:, 0] >= z_lo) & (c[:, 0] <= z_hi)].max() for c, _ in lines])
    R, shape, origin = _scanner_frame(p, lines, outer + diam / 2, diam, (z_lo, z_hi))
    world = [(c @ R.T) + origin for c, _ in lines]
    nz = shape[0]

    # ---- the truth's centres: position, distance from the axis, inclination, s
    centres = _truth_centres(world, [r for _, r in lines], shape, h, names=REGIONS)
    axis = R[:, 0]
    extra = []
    for f, g in centres.groupby("filament"):
        w = world[int(f)]
        zq = g.z.to_numpy() * h
        order = np.argsort(w[:, 0])
        pts = np.column_stack([zq, g.y.to_numpy() * h, g.x.to_numpy() * h]) - origin
        s = pts @ axis
        radial = pts - s[:, None] * axis
        tangent = np.gradient(w, axis=0)
        t = np.stack([np.interp(zq, w[order, 0], tangent[order, k]) for k in range(3)], axis=1)
        t /= np.linalg.norm(t, axis=1)[:, None]
        incl = np.degrees(np.arccos(np.clip(np.abs(t @ axis), 0, 1)))
        extra.append(pd.DataFrame({"s_mm": s, "r_mm": np.linalg.norm(radial, axis=1), "inclination_deg": incl},
                                  index=g.index))
    centres = centres.join(pd.concat(extra))

    # ---- rendering and scanning
    volume = np.zeros(shape, np.float32)
    scanner.draw_tubes(volume, world, diam, (h, h, h))
    scanner.blur(volume, p.psf_sigma_mm, (h, h, h))
    axis_yx = np.array([origin[1] + R[1, 0] * (np.arange(nz) * h - origin[0]) / R[0, 0],
                        origin[2] + R[2, 0] * (np.arange(nz) * h - origin[0]) / R[0, 0]]).T / h
    signal_radius = (outer.max() + diam.max()) / h
    grid = np.mgrid[0:shape[1], 0:shape[2]]
    for k in range(nz):
        offset, gain = scanner.drift_levels(k, nz, p.drift)
        volume[k] = offset + gain * scanner.cup(volume[k], axis_yx[k], signal_radius, p.cupping, grid)
    if p.fbp:
        scanner.simulate_acquisition(volume, cnr=p.cnr, ring_amplitude=p.rings, n_angles=p.n_angles, rng=rng)
    else:
        scanner.add_noise_and_rings(volume, cnr=p.cnr, ring_amplitude=p.rings, rng=rng)
    out = np.empty(shape, np.uint16)
    for k in range(nz):
        out[k] = np.clip(np.round(10000.0 + 20000.0 * volume[k]), 0, 65535)

    # ---- the bundle's numbers
    if bundled:
        fil, fit = bundle_inclinations(nodes, numbers["bundle_z_mm"])
        ends = tuple(float((origin[0] + R[0, 0] * (z - centre)) / h) for z in numbers["bundle_z_mm"])
    else:
        fil, fit, ends = pd.DataFrame(columns=["filament", "r_mm", "phi_deg"]), {"omega_rad_per_mm": 0.0,
                                                                               "r2": math.nan}, None
    # R_g, R_min, R_max where the axis crosses the bundle's centre (the middle of the clamps before contact)
    r_centre = np.array([math.hypot(np.interp(centre, g.z_mm, g.x_mm), np.interp(centre, g.z_mm, g.y_mm))
                         for _, g in nodes.groupby("filament")])
    truth = SimulatedTruth(
        params=p, simulation=str(sim.folder), theta_deg=float(theta_deg), shape=shape, voxel_size_mm=(h, h, h),
        n_filaments=n, diameter_mm=float(diam.mean()), bundled=bool(bundled), length_mm=float(L),
        bundle_length_mm=float(numbers["L_B_mm"]), bundle_z_vox=ends,
        twist_rate_rad_per_mm=float(fit["omega_rad_per_mm"]), eq2_r2=float(fit["r2"]),
        R_g_mm=float(np.sqrt(np.mean(r_centre**2))), R_min_mm=float(r_centre.min()), R_max_mm=float(r_centre.max()),
        tilt_deg=float(p.tilt_deg), axis_direction=tuple(float(v) for v in axis),
        axis_point_vox=tuple(float(v) for v in origin / h), torque_Nmm=float(row.torque_Nmm),
        centres=centres, filaments=fil)
    return out, truth
