"""Side views (radiograms) of phantoms with their truth: one projected from a phantom's voxels, one built a
second way from exact line integrals through straight tubes."""

from __future__ import annotations

import math
import warnings
from dataclasses import replace

import numpy as np

from ..radiogram import project_volume
from ._paper import make_phantom

__all__ = ["phantom_radiogram", "straight_filament_radiogram"]


def phantom_radiogram(params, *, rng=None, snr: float = 20.0):
    """A side view of the phantom ``params`` (:class:`ctbundle.phantoms.PhantomParams`): the noise-free
    volume (the same geometry as ``make_phantom(params, rng=rng)``: the packing is drawn before the
    noise) projected along y, in mm of filament crossed (one filament seen alone: its diameter at
    its centre), with Gaussian noise of ``d / snr``. Returns ``(image, pixel_size_mm, truth)``, the
    truth a dict: ``waist_mm`` (closest approach of the filament axes before contact, else NaN),
    ``bundle_length_mm`` (L_B, 0 before contact), ``bundle_radius_mm`` (R_B = R_max + d/2 at the
    bundle centre, NaN before contact), ``length_mm`` (L), ``theta_deg``, ``alpha_f_deg``."""
    clean = replace(params, cnr=None, ring_amplitude=0.0, fbp=False, dtype="float32")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        volume, truth = make_phantom(clean, rng=rng)
    image, pixel = project_volume(volume, truth.voxel_size_mm, axis=1, background=0.0)
    generator = np.random.default_rng(rng)
    if snr:
        image = image + generator.normal(0.0, params.diameter_mm / snr, image.shape).astype(np.float32)
    d = params.diameter_mm
    facts = {"n_filaments": int(params.n_filaments), "theta_deg": float(params.theta_deg),
             "diameter_mm": float(d), "bundled": bool(truth.bundled), "length_mm": float(truth.length_mm),
             "waist_mm": float("nan") if truth.bundled else float(truth.R_min_mm),
             "bundle_length_mm": float(truth.bundle_length_mm),
             "bundle_radius_mm": float(truth.R_max_mm + d / 2) if truth.bundled else float("nan"),
             "alpha_f_deg": float(np.nanmean(truth.filaments[["alpha_low_deg", "alpha_high_deg"]].to_numpy()))
             if "alpha_low_deg" in truth.filaments else float("nan"), "snr": float(snr or 0.0)}
    return image, pixel, facts


def straight_filament_radiogram(n: int, theta_deg: float, *, clamp_radius_mm: float = 20.0,
                                length_mm: float = 100.0, diameter_mm: float = 2.5, pixel_mm: float = 0.3,
                                tilt_deg: float = 0.0, phase_deg: float = 0.0, snr: float | None = 20.0,
                                rng=None):
    """A radiogram of n straight filaments between two clamps (the hyperboloid before contact), built a
    second way: exact line integrals through each tube along the view (y), no voxels. Filament i runs
    from ``R_0 (cos psi_i, sin psi_i)`` at z = -L/2 to the same point turned by theta at z = +L/2,
    ``psi_i = phase + 2 pi i / n``; the twist axis is tilted by ``tilt_deg`` in the image plane.
    Rows cover the clamps' span, columns the hyperboloid with a margin of 2 d. Returns
    ``(image, (pixel, pixel), truth)`` with the truth's ``waist_mm`` (R_0 cos(theta/2)),
    ``alpha_f_deg`` (atan(2 R_0 sin(theta/2) / L)), ``length_mm`` and ``theta_deg``."""
    R0, L, a = float(clamp_radius_mm), float(length_mm), 0.5 * float(diameter_mm)
    theta, tilt = math.radians(theta_deg), math.radians(tilt_deg)
    half_x = R0 + 2.0 * diameter_mm + 0.5 * L * abs(math.tan(tilt))
    nz, nx = int(round(L / pixel_mm)) + 1, 2 * int(math.ceil(half_x / pixel_mm)) + 1
    z = (np.arange(nz) - (nz - 1) / 2) * pixel_mm
    x = (np.arange(nx) - (nx - 1) / 2) * pixel_mm
    Z, X = np.meshgrid(z, x, indexing="ij")
    # the scene in the axis' frame: the image point (z, x) at y = 0 is (z cos t + x sin t, x cos t - z sin t)
    # in it, and the view direction y is the same in both
    zs, xs = Z * math.cos(tilt) + X * math.sin(tilt), X * math.cos(tilt) - Z * math.sin(tilt)
    image = np.zeros((nz, nx))
    for i in range(n):
        psi = math.radians(phase_deg) + 2.0 * math.pi * i / n
        p0 = np.array([-L / 2, R0 * math.sin(psi), R0 * math.cos(psi)])  # (z, y, x)
        p1 = np.array([L / 2, R0 * math.sin(psi + theta), R0 * math.cos(psi + theta)])
        u = (p1 - p0) / np.linalg.norm(p1 - p0)
        # points (zs, y, xs) at distance <= a from the line: A y^2 + B y + C <= 0
        dz, dx = zs - p0[0], xs - p0[2]
        dy0 = -p0[1]
        along0 = dz * u[0] + dy0 * u[1] + dx * u[2]
        A = 1.0 - u[1] ** 2
        B = 2.0 * (dy0 - along0 * u[1])
        C = dz**2 + dy0**2 + dx**2 - along0**2 - a**2
        disc = np.clip(B**2 - 4 * A * C, 0.0, None)
        image += np.sqrt(disc) / A
    if snr:
        image = image + np.random.default_rng(rng).normal(0.0, diameter_mm / snr, image.shape)
    truth = {"n_filaments": n, "theta_deg": float(theta_deg), "length_mm": L, "diameter_mm": float(diameter_mm),
             "waist_mm": R0 * math.cos(theta / 2),
             "alpha_f_deg": math.degrees(math.atan(2 * R0 * math.sin(theta / 2) / L)),
             "bundled": False, "bundle_length_mm": 0.0, "bundle_radius_mm": float("nan")}
    return image.astype(np.float32), (pixel_mm, pixel_mm), truth
