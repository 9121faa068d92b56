"""The scanner model the phantom generators share: what a CT scan does to an ideal volume of filaments.

A generator draws its scene and hands it to these stages, in this order:

1. :func:`draw_tubes`: every filament a tube about its densely sampled centreline, a voxel's
   occupancy a one-voxel ramp of its 3D distance to the centreline (so each slice shows the true
   oblique, curved section), the occupancies of touching filaments added and clipped at 1 (two
   touching sections fill the pixels along their contact and show no dark seam, as attenuation does);
2. :func:`blur`: a Gaussian point-spread function of ``sigma_mm``;
3. the scanner's artefacts and noise, in either of two ways:

   * in the image: beam-hardening cupping (:func:`cup`, the filament signal dipping towards the
     bundle's middle), a drift of the contrast and the background along z (:func:`drift_levels`), then
     Gaussian noise at a contrast-to-noise ratio and ring artefacts (:func:`add_noise_and_rings`);
   * through the acquisition: :func:`simulate_acquisition` (Radon transform of every slice, detector
     noise and per-detector offsets, filtered back-projection), which gives real streaks, rings and
     noise texture;
4. :func:`quantise`: the volume in the output dtype, background and filament at fixed fractions of
   the integer range.

The stages work in the units of the occupancy (background 0, filament 1), so that the contrast-to-noise
ratio means the same in every generator. The paper generator (:func:`ctbundle.phantoms.make_phantom`)
writes background and filaments at 35% and 65% of its integer dtype, the tube generator
(:func:`ctbundle.phantoms.make_tube_phantom`) at 10000 and 30000 in uint16 (:func:`scan_uint16`); each
keeps its own levels and its own order of random draws (a seed gives the same bytes).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

__all__ = ["draw_tubes", "blur", "cup", "drift_levels", "ring_image", "add_noise_and_rings", "simulate_acquisition",
           "quantise", "scan_uint16"]


def draw_tubes(volume: np.ndarray, world: list, diameters, spacing, *, progress: bool = False) -> None:
    """Draw every filament into ``volume`` (float32, z, y, x) as a tube about its centreline, in place.

    ``world`` holds each filament's centreline as densely sampled points, an (s, 3) array of (z, y, x)
    in mm (slice k at z = k dz); ``diameters`` one diameter (mm) for all or one per filament. A voxel's
    occupancy is a one-voxel ramp of its 3D distance to the nearest centreline point, so each slice shows
    the filament's true section: an ellipse where the filament is straight, and curved along the circle
    it turns on where it is helical (a section elongated 2:1 at radius r bends by about
    ``(d / cos(phi))^2 / (8 r)`` along its length; an ellipse about the local tangent misses that).
    The occupancies of the filaments add (clipped at 1 where migrating sections overlap), as attenuation
    does in a CT voxel: two touching sections fill the pixels along their contact (0.5 + 0.5) and show
    no dark seam, so a tight bundle is one bright region, as in a scan.
    """
    from scipy.spatial import cKDTree

    dz, dy, dx = spacing
    nz, ny, nx = volume.shape
    radii = np.broadcast_to(np.asarray(diameters, float) / 2.0, (len(world),))
    h = math.sqrt(dy * dx)  # width of the partial-volume ramp
    trees = [cKDTree(w) for w in world]
    slices = range(nz)
    if progress:
        from tqdm import tqdm

        slices = tqdm(slices, desc="rendering", unit="slice")
    for k in slices:
        image = volume[k]
        for w, tree, a in zip(world, trees, radii):
            reach = a + 2 * h
            near = np.abs(w[:, 0] - k * dz) <= reach
            if not near.any():
                continue
            box = w[near]
            y0, y1 = max(0, int((box[:, 1].min() - reach) / dy)), min(ny, int((box[:, 1].max() + reach) / dy) + 2)
            x0, x1 = max(0, int((box[:, 2].min() - reach) / dx)), min(nx, int((box[:, 2].max() + reach) / dx) + 2)
            if y0 >= y1 or x0 >= x1:
                continue
            yy, xx = np.mgrid[y0:y1, x0:x1]
            pts = np.column_stack([np.full(yy.size, k * dz), yy.ravel() * dy, xx.ravel() * dx])
            dist, _ = tree.query(pts, distance_upper_bound=a + h)
            occupancy = np.clip(0.5 - (np.minimum(dist, a + h) - a) / h, 0.0, 1.0)
            image[y0:y1, x0:x1] += occupancy.reshape(yy.shape).astype(np.float32)
        np.minimum(image, 1.0, out=image)


def blur(volume: np.ndarray, sigma_mm: float | None, spacing, *, mode: str = "nearest") -> None:
    """The scanner's point-spread function: a Gaussian of ``sigma_mm`` (each axis in its own voxels), in place;
    ``mode`` how the volume continues beyond its faces (scipy.ndimage's)."""
    if sigma_mm:
        ndimage.gaussian_filter(volume, [sigma_mm / s for s in spacing], output=volume, mode=mode)


def cup(image: np.ndarray, axis_yx, signal_radius_px: float, cupping: float, grid=None) -> np.ndarray:
    """Beam hardening: the filament signal of one slice dipping by the fraction ``cupping`` towards the
    bundle's axis ``axis_yx`` (pixels), zero dip beyond ``signal_radius_px``. ``grid``: the (yy, xx)
    pixel grid when the caller has it."""
    if not cupping:
        return image
    yy, xx = grid if grid is not None else np.mgrid[0:image.shape[0], 0:image.shape[1]]
    rho2 = ((yy - axis_yx[0]) ** 2 + (xx - axis_yx[1]) ** 2) / signal_radius_px**2
    return image * (1 - cupping * np.clip(1 - rho2, 0, 1))


def drift_levels(k: int, nz: int, drift: float) -> tuple[float, float]:
    """The drift of a scan along z at slice ``k`` of ``nz``: the background's offset and the contrast's
    gain, in units of the contrast (the contrast changes by the fraction ``drift`` from the first slice to
    the last, the background by a tenth of the contrast times the same fraction)."""
    frac = k / max(nz - 1, 1) - 0.5
    return 0.1 * drift * frac, 1 + drift * frac


def ring_image(shape_yx, rng) -> np.ndarray:
    """Concentric rings about the image centre (the scanner's rotation axis), unit std."""
    ny, nx = shape_yx
    rho = np.hypot(np.arange(ny)[:, None] - (ny - 1) / 2, np.arange(nx)[None, :] - (nx - 1) / 2)
    n_rings = max(3, int(rho.max() / 6))
    radii = rng.uniform(0, rho.max(), n_rings)
    amps = rng.normal(0, 1, n_rings)
    rings = np.zeros(shape_yx)
    for r, amp in zip(radii, amps):
        rings += amp * np.exp(-0.5 * ((rho - r) / 0.7) ** 2)
    std = rings.std()
    return (rings / std if std > 0 else rings).astype(np.float32)


def add_noise_and_rings(volume: np.ndarray, *, cnr: float | None, ring_amplitude: float, rng) -> None:
    """Rings of std ``ring_amplitude`` (of the contrast), then Gaussian noise of std ``1 / cnr``, in place."""
    if ring_amplitude > 0:
        volume += ring_amplitude * ring_image(volume.shape[1:], rng)[None]
    if cnr:
        sigma = np.float32(1.0 / cnr)
        for k in range(volume.shape[0]):
            volume[k] += sigma * rng.standard_normal(volume.shape[1:], dtype=np.float32)


def simulate_acquisition(volume: np.ndarray, *, cnr: float | None, ring_amplitude: float, n_angles: int | None,
                         rng) -> None:
    """Radon transform, detector noise (calibrated to std ``1 / cnr`` in the image) and per-detector offsets
    (rings of std ``ring_amplitude``), filtered back-projection, per slice, in place."""
    from skimage.transform import iradon, radon

    nz, ny, nx = volume.shape
    size = max(ny, nx)
    pad = ((0, size - ny), (0, size - nx))
    n_angles = n_angles or int(np.ceil(np.pi / 2 * size))
    angles = np.linspace(0.0, 180.0, n_angles, endpoint=False)

    def fbp(sinogram):
        return iradon(sinogram, theta=angles, filter_name="ramp", circle=True, output_size=size)

    n_det = radon(np.zeros((size, size)), theta=angles[:1], circle=True).shape[0]
    # FBP is linear: calibrate the sinogram noise that gives the requested image noise
    noise_gain = 0.0
    if cnr:
        probe = fbp(rng.standard_normal((n_det, n_angles)))
        core = probe[size // 4: 3 * size // 4, size // 4: 3 * size // 4]
        noise_gain = 1.0 / cnr / core.std()
    ring = np.zeros((size, size), np.float32)
    if ring_amplitude > 0:  # a fixed offset per detector pixel, the same in every projection
        offsets = np.repeat(rng.standard_normal((n_det, 1)), n_angles, axis=1)
        ring = fbp(offsets)
        inside = ring != 0
        ring = (ring_amplitude * ring / ring[inside].std()).astype(np.float32)
    disc = np.hypot(*np.meshgrid(np.arange(size) - (size - 1) / 2, np.arange(size) - (size - 1) / 2,
                                 indexing="ij")) <= (size - 1) / 2
    for k in range(nz):
        image = np.pad(volume[k], pad) * disc
        sinogram = radon(image, theta=angles, circle=True)
        if noise_gain:
            sinogram += noise_gain * rng.standard_normal(sinogram.shape)
        volume[k] = (fbp(sinogram) + ring)[:ny, :nx]


def quantise(volume: np.ndarray, dtype: str) -> tuple[np.ndarray, float]:
    """The volume in ``dtype``: background 0 and filament 1 at 35% and 65% of the integer range (float32 as
    it is). Returns the volume and the fraction of voxels clipped to the range."""
    if dtype == "float32":
        return volume, 0.0
    top = np.iinfo(dtype).max
    out = np.empty(volume.shape, dtype)
    clipped = 0
    for k in range(volume.shape[0]):
        scaled = (0.35 + 0.30 * volume[k]) * top + 0.5
        clipped += int(np.count_nonzero((scaled < 0) | (scaled > top)))
        out[k] = np.clip(scaled, 0, top)
    return out, clipped / volume.size


def scan_uint16(volume: np.ndarray, *, cupping: float, drift: float, cnr: float | None, axis_yx: np.ndarray,
                signal_radius_px: float, rng, background: float = 10000.0, contrast: float = 20000.0) -> np.ndarray:
    """The tube generator's scan of an occupancy volume, slice by slice: :func:`cup` (about ``axis_yx[k]``),
    :func:`drift_levels`, the levels ``background`` and ``background + contrast``, Gaussian noise of std
    ``contrast / cnr``, rounded into uint16."""
    nz = volume.shape[0]
    grid = np.mgrid[0:volume.shape[1], 0:volume.shape[2]]
    out = np.empty(volume.shape, np.uint16)
    for k in range(nz):
        offset, gain = drift_levels(k, nz, drift)
        signal = cup(volume[k], axis_yx[k], signal_radius_px, cupping, grid)
        image = background + offset * contrast + contrast * gain * signal
        if cnr:
            image = image + (contrast / cnr) * rng.standard_normal(image.shape)
        out[k] = np.clip(np.round(image), 0, 65535)
    return out
