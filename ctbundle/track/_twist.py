"""The bundle's common rotation, read from the image: where the start slice shows no section apart.

Inside a helical bundle every filament turns about one axis at nearly one rate Omega, so the
slice's pattern turns rigidly from one slice to the next (migration changes it slowly). Read from
the occupancy of a few slices around a start slice, the axis and the signed rate give each
section's shape before any section is found: a helix at (y, x) moves in-plane with the slope
``(dy/dz, dx/dz) = Omega (x - x_a, -(y - y_a))`` (mm per mm of z), so its section is an ellipse of
semi-minor d/2 across the radius and semi-major (d/2) sqrt(1 + (Omega r)^2) along the azimuth
(:func:`helix_slopes`). A fused slice of n sections (a scan of the bundle's middle, soft contacts
hiding every seam) is then split with the shapes the twist implies
(:func:`ctbundle.track._start._split_blob`), instead of round sections and their cells' moments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..segment import SliceBlobs

_ANGLES = 720            # azimuthal samples of the polar resampling (0.5 degree)
_LAGS = 4                # lags (in units of ``lag_slices``) whose rotations the rate is fitted to


@dataclass(frozen=True)
class CommonRotation:
    """The twist read from the image: axis (y, x) in pixels, signed rate in rad per mm of z.

    ``agreement`` is the weighted correlation of the slices rotated onto each other at the fitted
    rate (1 for a pattern that turns rigidly); ``residual_rad`` the scatter of the lags' rotations
    about the fitted line.
    """

    axis_yx_px: tuple[float, float]
    omega_rad_per_mm: float
    agreement: float
    residual_rad: float


def occupancy_image(blobs: SliceBlobs, shape_yx) -> np.ndarray:
    """The slice's foreground occupancy (0 outside its blobs) as an image."""
    image = np.zeros(shape_yx, np.float32)
    image[blobs.coords[:, 0], blobs.coords[:, 1]] = blobs.weights
    return image


def helix_slopes(centres_px, rotation: CommonRotation, spacing_yx) -> np.ndarray:
    """In-plane slopes (m, 2), mm per mm of z, of helices through these centres (pixels)."""
    c = np.asarray(centres_px, float)
    dy_mm = (c[:, 0] - rotation.axis_yx_px[0]) * spacing_yx[0]
    dx_mm = (c[:, 1] - rotation.axis_yx_px[1]) * spacing_yx[1]
    w = rotation.omega_rad_per_mm
    return np.column_stack([w * dx_mm, -w * dy_mm])


def section_worth(blobs: SliceBlobs, rotation: CommonRotation, spacing_yx) -> np.ndarray:
    """Each foreground pixel's share of a round section's pixel: 1 / sqrt(1 + (Omega r)^2), r (mm) from the
    slice's occupancy centroid (the axis, where the slice holds the whole bundle), since a helix's section
    at r is sqrt(1 + (Omega r)^2) times a round one's area."""
    w = np.clip(blobs.weights.astype(float), 1e-6, None)
    centre = np.average(blobs.coords, axis=0, weights=w)
    dy_mm, dx_mm = (blobs.coords[:, 0] - centre[0]) * spacing_yx[0], (blobs.coords[:, 1] - centre[1]) * spacing_yx[1]
    return 1.0 / np.sqrt(1.0 + (rotation.omega_rad_per_mm * np.hypot(dy_mm, dx_mm)) ** 2)


def _polar(image, centre, radii, angles) -> np.ndarray:
    yy = centre[0] + radii[:, None] * np.sin(angles)[None]
    xx = centre[1] + radii[:, None] * np.cos(angles)[None]
    return ndimage.map_coordinates(image, [yy, xx], order=1, mode="constant", cval=0.0)


def _rotation_between(a: np.ndarray, b: np.ndarray, radii, angles) -> tuple[float, float]:
    """The angle by which polar image ``b`` is ``a`` turned (radians, towards +psi), and the weighted
    correlation there: the circular cross-correlation along psi, summed over radii weighted by r."""
    a0 = a - a.mean(axis=1, keepdims=True)
    b0 = b - b.mean(axis=1, keepdims=True)
    spectrum = (np.conj(np.fft.rfft(a0, axis=1)) * np.fft.rfft(b0, axis=1) * radii[:, None]).sum(axis=0)
    corr = np.fft.irfft(spectrum, n=len(angles))
    norm = math.sqrt(float((radii[:, None] * a0**2).sum() * (radii[:, None] * b0**2).sum())) or 1.0
    # a bundle turns by less than a quarter turn over a few slices: the peaks further out are a symmetric
    # pattern's aliases (a double helix correlates as well at theta + pi, and read so its rate came out
    # 10 times too slow, 2026-12-21)
    step = 2 * math.pi / len(angles)
    offsets = (np.arange(len(angles)) * step + math.pi) % (2 * math.pi) - math.pi
    k = int(np.argmax(np.where(np.abs(offsets) < 0.5 * math.pi, corr, -np.inf)))
    left, mid, right = corr[k - 1], corr[k], corr[(k + 1) % len(corr)]
    curve = left - 2 * mid + right
    frac = 0.5 * (left - right) / curve if curve < 0 else 0.0
    angle = (k + frac) * step
    return (angle + math.pi) % (2 * math.pi) - math.pi, float(mid / norm)


def common_rotation(slices: list[SliceBlobs], shape_yx, spacing, *, lag_slices: int = 1) -> CommonRotation | None:
    """The axis and signed twist rate of the pattern that the slices show, or None where it does not turn
    rigidly (too few slices, or no consistent rotation).

    The axis is the occupancy-weighted centroid of the slices (a bundle in full view in the slice); the
    rate the slope (through the origin) of the rotations between slices one to four ``lag_slices`` apart,
    each from the circular cross-correlation of the polar-resampled occupancies about the axis, weighted
    by that correlation.
    """
    slices = sorted((b for b in slices if b.n_blobs and not b.clamp), key=lambda b: b.z)
    if len(slices) < 3:
        return None
    images = {b.z: occupancy_image(b, shape_yx) for b in slices}
    total = sum(images.values())
    mass = float(total.sum())
    if mass <= 0:
        return None
    yy, xx = np.indices(shape_yx)
    centre = (float((total * yy).sum() / mass), float((total * xx).sum() / mass))
    reach = math.sqrt(float((total > 0.5 * len(images)).sum()) / math.pi) + 2.0
    radii = np.arange(1.0, max(reach * 1.3, 4.0), 1.0)
    angles = np.arange(_ANGLES) * 2 * math.pi / _ANGLES
    polar = {z: _polar(image, centre, radii, angles) for z, image in images.items()}
    zs = np.array(sorted(polar))
    dz = float(spacing[0])
    lags, turns, scores = [], [], []
    for z in zs:
        for lag in range(1, _LAGS + 1):
            other = z + lag * lag_slices
            if other in polar:
                angle, score = _rotation_between(polar[z], polar[other], radii, angles)
                lags.append(lag * lag_slices * dz)
                turns.append(angle)
                scores.append(score)
    if len(lags) < 3:
        return None
    lags, turns, scores = map(np.asarray, (lags, turns, scores))
    weights = np.clip(scores, 0.0, None)
    if weights.sum() <= 0:
        return None
    omega = float((weights * lags * turns).sum() / (weights * lags**2).sum())  # a line through the origin
    residual = float(np.sqrt((weights * (turns - omega * lags) ** 2).sum() / weights.sum()))
    agreement = float(np.average(scores, weights=weights))
    return CommonRotation(axis_yx_px=centre, omega_rad_per_mm=omega, agreement=agreement, residual_rad=residual)
