"""A third phantom: a dense packing of many nearly parallel fibres, as in a fibre composite.

:mod:`ctbundle.phantoms` and :mod:`ctbundle.phantoms` draw n filaments between
two clamps. Measured volumes of touching fibres are often something else: a
tightly cropped piece of a dense packing with hundreds of fibres a few voxels
across, nearly parallel to z, entering and leaving through the sides of the
image, at a contrast of two or three noise deviations. This module draws such a
volume with its truth, to validate :func:`ctbundle.track.track_packing`:

* **Placement**: random sequential addition of fibre axes over an area wider
  than the image (so fibres cross its sides), each accepted only if it stays at
  least ``d (1 + gap)`` from every accepted fibre in every slice. A fibre's
  centre moves as ``p + t z + w sin(2 pi z / lambda + phase)``: a common tilt,
  a per-fibre tilt spread and a waviness.
* **Rendering**: each slice by supersampling (4 x 4 per pixel) the fibres'
  oblique sections (ellipses of semi-minor d/2 and semi-major (d/2)/cos(tilt)
  along the tilt), occupancies added and clipped at 1; then the shared
  scanner model's 3D Gaussian point-spread function
  (:mod:`ctbundle.phantoms._scanner`) and Gaussian noise at a contrast-to-noise
  ratio.

The truth is the centre of every fibre in every slice where it is inside the
image (``filament, z, y, x`` in voxels).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd
from . import _scanner as scanner

__all__ = ["PackingPhantomParams", "make_packing_phantom"]


@dataclass(frozen=True)
class PackingPhantomParams:
    """Parameters of a fibre-packing phantom (voxels, degrees).

    Lengths are in voxels (``_px``), where the other generators' are in mm: a piece of a composite is
    described by its fibres' size in the image (how many voxels across, the tracker's ``diameter_px``),
    and it has no clamps, twist or bundle whose physical size would matter.

    shape : (nz, ny, nx).
    diameter_px, diameter_spread : fibre diameter d, each scaled by ``1 + spread N(0, 1)``.
    gap : fibres are kept at least ``d (1 + gap)`` apart (centre to centre) in every slice; 0 makes
        them touch.
    fill_attempts : placement attempts per fibre the image could hold (more fill it denser).
    tilt_deg, tilt_azimuth_deg, tilt_spread_deg : the common inclination of the fibres to z and its
        azimuth in the (y, x) plane (from +x towards +y), and each fibre's deviation from it.
    wave_px, wave_period_px : amplitude and period (in slices) of each fibre's waviness (random phases
        and directions).
    cnr : contrast-to-noise ratio (fibre minus matrix level over the noise's deviation).
    psf_px : sigma of the Gaussian point-spread function.
    """

    shape: tuple[int, int, int] = (96, 64, 96)
    diameter_px: float = 6.0
    diameter_spread: float = 0.03
    gap: float = 0.02
    fill_attempts: int = 30
    tilt_deg: float = 6.0
    tilt_azimuth_deg: float = 20.0
    tilt_spread_deg: float = 0.7
    wave_px: float = 0.8
    wave_period_px: float = 120.0
    cnr: float = 3.0
    psf_px: float = 0.8


def _paths(p: PackingPhantomParams, rng):
    """Centres (F, nz, 2) (y, x) of the accepted fibres in every slice, and their diameters (F,)."""
    nz, ny, nx = p.shape
    z = np.arange(nz, dtype=float)
    az = math.radians(p.tilt_azimuth_deg)
    common = math.tan(math.radians(p.tilt_deg)) * np.array([math.sin(az), math.cos(az)])
    spread = math.tan(math.radians(p.tilt_spread_deg))
    # mid-slice positions from which a fibre can reach the image
    reach = 0.5 * (np.abs(common) + 3 * spread) * nz + p.wave_px + p.diameter_px
    lo, hi = -reach, np.array([ny, nx]) + reach
    capacity = int(np.prod(hi - lo) / p.diameter_px**2)
    check = z[:: max(1, int(p.diameter_px // 3))]     # slices where the clearance is checked
    mid = (nz - 1) / 2
    paths, diam, mids = [], [], np.zeros((0, 2))
    for _ in range(p.fill_attempts * capacity):
        d = p.diameter_px * float(np.clip(1 + p.diameter_spread * rng.standard_normal(), 0.9, 1.1))
        centre = rng.uniform(lo, hi)
        tilt = common + spread * rng.standard_normal(2)
        phase, angle = rng.uniform(0, 2 * math.pi, 2)
        direction = np.array([math.sin(angle), math.cos(angle)])

        def at(zz, centre=centre, tilt=tilt, phase=phase, direction=direction):
            wave = p.wave_px * np.sin(2 * math.pi * zz / p.wave_period_px + phase)
            return centre + tilt * (zz - mid)[:, None] + wave[:, None] * direction

        path = at(check)
        if len(mids):
            near = np.flatnonzero(np.hypot(*(mids - centre).T) < 2 * p.diameter_px + 4 * spread * nz + 4 * p.wave_px)
            clear = [np.min(np.hypot(*(paths[j][1] - path).T)) >= 0.5 * (d + diam[j]) * (1 + p.gap) for j in near]
            if not all(clear):
                continue
        paths.append((at, path))
        diam.append(d)
        mids = np.vstack([mids, centre])
    full = np.stack([at(z) for at, _ in paths]) if paths else np.zeros((0, nz, 2))
    return full, np.array(diam)


def _render_slice(centres, tilts, diam, shape_yx, sub=4):
    """Occupancy (ny, nx) of the oblique sections at ``centres`` (F, 2) with in-plane slopes
    ``tilts`` (F, 2, px per slice) and diameters ``diam``, by ``sub`` x ``sub`` supersampling."""
    ny, nx = shape_yx
    out = np.zeros((ny, nx))
    offsets = (np.arange(sub) + 0.5) / sub - 0.5
    for (cy, cx), s, d in zip(centres, tilts, diam):
        a = d / 2
        slope = float(np.hypot(*s))
        b = a * math.sqrt(1 + slope * slope)
        u = s / slope if slope > 1e-9 else np.array([1.0, 0.0])
        r = int(math.ceil(b)) + 1
        y0, y1 = max(0, int(cy) - r), min(ny, int(cy) + r + 2)
        x0, x1 = max(0, int(cx) - r), min(nx, int(cx) + r + 2)
        if y0 >= y1 or x0 >= x1:
            continue
        yy = np.arange(y0, y1)[:, None, None, None] + offsets[None, None, :, None] - cy
        xx = np.arange(x0, x1)[None, :, None, None] + offsets[None, None, None, :] - cx
        along = yy * u[0] + xx * u[1]
        across = -yy * u[1] + xx * u[0]
        inside = (along / b) ** 2 + (across / a) ** 2 <= 1.0
        out[y0:y1, x0:x1] += inside.mean(axis=(2, 3))
    return np.minimum(out, 1.0)


def make_packing_phantom(params: PackingPhantomParams | None = None, *, rng=None, **kwargs):
    """A volume of a dense fibre packing and its truth.

    Parameters
    ----------
    params : PackingPhantomParams, optional
    rng : int or numpy Generator, optional
    **kwargs : fields of :class:`PackingPhantomParams` replacing those of ``params``.

    Returns
    -------
    volume : float32 (z, y, x), the matrix at 0.2 and the fibres at 0.8 before noise.
    truth : DataFrame ``filament, z, y, x`` (voxels): every fibre in every slice where its centre
        is inside the image.
    """
    p = replace(params or PackingPhantomParams(), **kwargs)
    rng = np.random.default_rng(rng)
    nz, ny, nx = p.shape
    paths, diam = _paths(p, rng)
    slopes = np.gradient(paths, axis=1) if nz > 1 else np.zeros_like(paths)
    occupancy = np.stack([_render_slice(paths[:, k], slopes[:, k], diam, (ny, nx)) for k in range(nz)])
    # psf_px in voxels (a voxel is the unit); a piece cut from a larger packing continues as its mirror image
    scanner.blur(occupancy, p.psf_px, (1.0, 1.0, 1.0), mode="reflect")
    volume = 0.2 + 0.6 * occupancy
    volume += rng.normal(0.0, 0.6 / p.cnr, volume.shape)
    f, k = np.meshgrid(np.arange(len(paths)), np.arange(nz), indexing="ij")
    truth = pd.DataFrame({"filament": f.ravel(), "z": k.ravel(), "y": paths[:, :, 0].ravel(),
                          "x": paths[:, :, 1].ravel()})
    inside = (truth.y >= 0) & (truth.y <= ny - 1) & (truth.x >= 0) & (truth.x <= nx - 1)
    truth = truth[inside].reset_index(drop=True)
    truth["filament"] = pd.factorize(truth.filament, sort=True)[0]
    return volume.astype(np.float32), truth
