"""Side images: the bundle's silhouette in a radiogram, the hyperboloid before contact, L_B and R_B after.

The paper measures the clamp distance L, the bundle length L_B, the bundle radius R_B and the
hyperboloid's envelope from side images, which cost far less than a CT scan. A radiogram here is a
2D image ``(z, x)``: rows along the twist axis (as the slices of a volume), columns across it, with
its pixel size ``(dz, dx)`` in mm. The filaments may be brighter than the background (a projection
of attenuation) or darker (a transmission image, a back-lit photograph): the polarity is read from
the image.

:func:`measure_radiogram` finds the silhouette, the outer edges of the filaments in every row (where
the signal crosses half the peak of one filament seen alone), and then

* **before contact**, fits the n straight generators of a hyperboloid to both edges: every filament
  is the same straight line turned by 2 pi / n about the axis, passing the axis at the waist radius
  R_w with a horizontal slope k (mm across per mm along). The projection of n discrete filaments is
  not the hyperbola ``sqrt(R_w^2 + k^2 z^2)`` itself but the outermost of n rotated lines, which for
  n = 4 lies up to 30 % inside it; the fit models exactly that. From R_w and k: the fan-out
  inclination ``atan(k)`` (the paper's alpha_f before contact), and with the clamp radius R_0 the
  twist ``theta = 2 acos(R_w / R_0)`` and the clamp distance ``L = 2 sqrt(R_0^2 - R_w^2) / k``;
* **after contact**, where the silhouette has a waist of nearly constant width between two fan-outs,
  the bundle region by a hinge fit of the half-width (flat in the bundle, rising linearly in each
  fan-out): L_B between the two hinges along the axis, and R_B, the outer surface of the outermost
  filaments, from the widest rows of the bundle (the outer filaments turn, and a side view sees
  each at its full distance from the axis once per turn).

Which of the two applies is decided by the fit: the silhouette is a hyperboloid's when the
generators explain both edges to within ``HYPERBOLOID_RMS_D`` filament diameters (RMS; where a
bundle has formed they leave more); ``regime`` says which, and every number that could not be measured is NaN
with a flag saying why. :func:`project_volume` makes a radiogram from a CT volume (line integrals
along one axis) (:func:`ctbundle.phantoms.phantom_radiogram` makes one from a phantom, with the truth).

Measured on the validation series (2026-12-16, n = 4 and 16, 0.3 mm pixels, SNR 20): see
``scripts/bench_series.py`` and the README's "Series of scans".
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import ndimage, optimize

from .._shared import strict_json as _json
from .._shared.describe import pm
from .._shared.findings import Findings, issue
from .._shared.columns import SILHOUETTE_COLUMNS
from ..measure import ERROR_TERMS, combine_errors, too_wide

__all__ = ["Radiogram", "RadiogramMeasurement", "read_radiogram", "write_radiogram", "is_radiogram",
           "project_volume", "measure_radiogram", "write_radiogram_results", "SILHOUETTE_COLUMNS",
           "RADIOGRAM_UNCERTAINTY_FLAGS",
           "HYPERBOLOID_RMS_D"]

# the edge is where the signal first rises to EDGE_FRACTION of the lower filament peaks or to
# EDGE_NOISE noise deviations, whichever is more: a filament's profile across the view is a
# semi-ellipse, sqrt(1 - (x/e)^2) for a projected half-width e, so at a level c of its peak the edge
# lies e (1 - sqrt(1 - c^2)) inside its surface (0.5 % of e at c = 0.1, 4.6 % at c = 0.3). The rows
# are first averaged along z over SMOOTH_ROWS_PX (a Gaussian), which lowers the noise but, the edges
# being inclined, blurs them outwards. Measured on both phantom generators (2026-12-16, SNR 20, 0.3 mm
# pixels, 10 hyperboloids): no smoothing and 6 deviations put the waist 0.3-0.9 % inside, 1.5 px and
# 6 deviations 0.1-1.3 % outside, 0.7 px and 5 deviations 0.04-0.7 % outside (kept); 4 deviations
# unsmoothed let noise through. The models below put the edge on the surface.
EDGE_FRACTION = 0.1
EDGE_NOISE = 5.0
SMOOTH_ROWS_PX = 0.7
# straight generators explain a hyperboloid's edges to the noise (0.10-0.23 px, 0.04-0.09 d, on the
# validation series); a bundle's flat waist between fan-outs leaves 0.13 d (a bundle of 2.6 d just
# after contact) to 1.3 d
HYPERBOLOID_RMS_D = 0.1
# the two readings of the bundle's ends (the half-width's hinges and the fan-outs' lines) agree to
# this fraction of L_B where both hold; beyond it L_B is flagged. Measured 2026-12-16 on 29 bundles of
# both series and random phantoms: every L_B more than 5 % off but two (5.5 %, 8.4 %) disagree by more
# than 5 %, and 8 of the 19 within 5 % do too (false alarms, mostly the lines' fit failing)
ENDS_AGREE = 0.05
# what the waist's and L_B's error bars raise where they are over half their tolerance (2% and 5%)
RADIOGRAM_UNCERTAINTY_FLAGS = ("waist_uncertain", "bundle_length_uncertain")



@dataclass(frozen=True)
class Radiogram:
    """A 2D side image: ``data`` (z, x), ``pixel_size_mm`` (dz, dx), where it came from."""

    data: np.ndarray
    pixel_size_mm: tuple[float, float]
    path: str = ""
    pixel_size_source: str = ""


def _pixel_size(value, name: str) -> tuple[float, float]:
    """``(dz, dx)`` in mm from one number, a pair, or text ``"0.2"`` / ``"0.2,0.25"``."""
    given = value
    try:
        parts = value.replace(",", " ").split() if isinstance(value, str) else np.atleast_1d(value).tolist()
        sizes = [float(v) for v in parts]
    except (TypeError, ValueError):
        sizes = []
    if len(sizes) == 1:
        sizes = sizes * 2
    if len(sizes) != 2 or not all(math.isfinite(v) and v > 0 for v in sizes):
        raise ValueError(f"{name} {given!r}: give the pixel size in mm, one positive number or dz,dx")
    return sizes[0], sizes[1]


def is_radiogram(path) -> bool:
    """Whether ``path`` holds one 2D image (a single-page TIFF or a 2D ``.npy``) rather than a volume."""
    path = Path(path)
    if not path.is_file():
        return False
    if path.suffix.lower() == ".npy":
        try:
            return np.load(path, mmap_mode="r").ndim == 2
        except (ValueError, OSError):
            return False
    if path.suffix.lower() in (".tif", ".tiff"):
        import tifffile

        try:
            with tifffile.TiffFile(path) as tif:
                return bool(tif.series) and sum(s > 1 for s in tif.series[0].shape) == 2 and \
                    "S" not in tif.series[0].axes
        except Exception:  # an unreadable file is not a radiogram; read_volume will name its problem
            return False
    return False


def read_radiogram(path, *, pixel_size=None) -> Radiogram:
    """Open a radiogram: a 2D TIFF (pixel size from its ImageJ, OME or resolution tags) or ``.npy``.

    Parameters
    ----------
    path : str or Path
        The image; its rows must run along the twist axis.
    pixel_size : float or (dz, dx), optional
        In mm; overrides the file's, and is required for ``.npy`` and for TIFFs without a calibration.

    Returns
    -------
    Radiogram
        ``data`` (z, x), ``pixel_size_mm``, ``pixel_size_source``, ``path``. A ValueError names the
        file and the problem.

    Examples
    --------
    >>> import tempfile, pathlib, ctbundle as cb
    >>> from ctbundle.phantoms import phantom_radiogram
    >>> from ctbundle.radiogram import write_radiogram
    >>> image, pixel, truth = phantom_radiogram(cb.PhantomParams(n_filaments=4, theta_deg=720, voxel_size_mm=0.5),
    ...                                         rng=1)
    >>> rad = cb.read_radiogram(write_radiogram(pathlib.Path(tempfile.mkdtemp()) / "side.tif", image, pixel))
    >>> rad.data.shape == image.shape, rad.pixel_size_mm
    (True, (0.5, 0.5))
    """
    from ..io import open_tiff, tiff_errors, tiff_series, tiff_voxel_size

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such radiogram file")
    source = "given"
    if path.suffix.lower() == ".npy":
        try:
            data = np.load(path, mmap_mode="r")
        except (ValueError, OSError) as exc:
            raise ValueError(f"{path}: is not a readable .npy file ({exc})") from None
        size = None
    else:
        with open_tiff(path) as tif, tiff_errors(path):
            series, shape = tiff_series(tif, path)
            data = series.asarray().reshape(shape)
            size, source = tiff_voxel_size(tif, path, Findings())  # a 2D image has no z spacing to miss
            size = None if size is None else (size[1], size[2])  # (dy, dx) of one page: rows, columns
            source = source.replace(" (dz assumed equal to dx)", "")
    if data.ndim != 2:
        raise ValueError(f"{path}: has shape {tuple(data.shape)}; a radiogram is one 2D image (z, x)")
    if min(data.shape) < 8:
        raise ValueError(f"{path}: {tuple(data.shape)} is too small for a radiogram (8 pixels or more each way)")
    if pixel_size is not None:
        size, source = _pixel_size(pixel_size, "--pixel-size"), "given"
    if size is None:
        raise ValueError(f"{path}: no pixel size in the file; give pixel_size (--pixel-size MM)")
    size = _pixel_size(size, f"{path}: pixel size")
    image = np.asarray(data, dtype=np.float32)
    if not np.all(np.isfinite(image)):
        raise ValueError(f"{path}: holds {int(np.count_nonzero(~np.isfinite(image)))} NaN or infinite pixels")
    return Radiogram(image, size, str(path), source)


def write_radiogram(path, image, pixel_size_mm) -> Path:
    """``image`` (z, x) as a float32 ImageJ TIFF with its pixel size in mm (read back by
    :func:`read_radiogram`, Fiji shows the calibration)."""
    import tifffile

    dz, dx = _pixel_size(pixel_size_mm, "pixel_size_mm")
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    tifffile.imwrite(tmp, np.asarray(image, np.float32), imagej=True, resolution=(1.0 / dx, 1.0 / dz),
                     metadata={"unit": "mm", "axes": "YX"})
    os.replace(tmp, path)
    return path


def project_volume(volume, voxel_size_mm, *, axis: int = 1, background: float | None = None):
    """A radiogram of a CT volume: line integrals of ``volume - background`` along ``axis`` (1: y, the
    view along y shows (z, x); 2: x), times the voxel size along it. Read slice by slice (memory flat
    in nz). ``background`` defaults to the volume's median (most voxels of a scan are background).
    Returns ``(image, (dz, d_across))``."""
    from ..io import volume_percentiles

    if axis not in (1, 2):
        raise ValueError(f"axis {axis}: project along y (1) or x (2); rows stay along z")
    dz, dy, dx = (float(v) for v in voxel_size_mm)
    if background is None:
        background = volume_percentiles(volume, (50,))[50]
    step = dy if axis == 1 else dx
    image = np.empty((volume.shape[0], volume.shape[3 - axis]), np.float32)
    for k in range(volume.shape[0]):
        plane = np.asarray(volume[k], np.float32) - np.float32(background)
        image[k] = plane.sum(axis=axis - 1) * step
    return image, (dz, dx if axis == 1 else dy)


@dataclass(frozen=True)
class RadiogramMeasurement:
    """What a radiogram shows (mm and degrees; NaN where not measured, with a flag saying why).

    regime : ``"hyperboloid"`` (straight generators explain the edges), ``"bundle"`` or ``"unclear"``.
    silhouette : one row per image row, :data:`SILHOUETTE_COLUMNS` (pixels; NaN where no edge).
    polarity : +1 filaments brighter than the background, -1 darker.
    filament_peak, noise : the lower (20th percentile) of the outermost filaments' peaks and the
        background noise (image units); ``edge_level`` the signal at which the edges are taken.
    diameter_mm : the filament diameter (given).
    tilt_deg : the axis' tilt against the image rows (in the image plane).
    waist_mm, waist_se_mm : the hyperboloid's waist (the filament axes' closest approach, R_0 cos(theta/2))
        and its standard error from the fit's scatter (statistical only: the edge's own offset, from the
        image's blur, is not in it; +0.004 to +0.07 mm at 0.3 mm pixels on the validation series).
    slope, alpha_deg : the generators' slope k and inclination atan(k) to the axis (alpha_f before contact).
    theta_deg, length_mm : twist from the waist and clamp distance, given the clamp radius.
    hyperboloid_rms_px : RMS of the generators' fit to both edges.
    bundle_length_mm, bundle_radius_mm : L_B and R_B (the outer surface) after contact.
    bundle_length_lines_mm : L_B read a second way, from the fan-outs' straight filaments; where it
        disagrees with ``bundle_length_mm`` by more than ``ENDS_AGREE``, the flag ``bundle_ends_uncertain``.
    bundle_rows : (first, last) image row of the bundle region.
    waist_err_mm, bundle_length_err_mm : the waist's and L_B's error bars (one standard deviation, calibrated
        on phantoms like the volumes' (:mod:`ctbundle.measure._uncertainty`, quantities ``waist_mm`` and
        ``radiogram_L_B_mm``); NaN where the number is not measured or L_B is a lower bound).
    error_terms : their terms (:func:`radiogram_error_terms`).
    flags, warnings : what limits the numbers above.
    """

    regime: str
    silhouette: pd.DataFrame
    pixel_size_mm: tuple[float, float]
    n_filaments: int
    polarity: int
    filament_peak: float
    noise: float
    diameter_mm: float
    edge_level: float
    tilt_deg: float
    waist_mm: float = float("nan")
    waist_se_mm: float = float("nan")
    slope: float = float("nan")
    alpha_deg: float = float("nan")
    theta_deg: float = float("nan")
    length_mm: float = float("nan")
    hyperboloid_rms_px: float = float("nan")
    bundle_length_mm: float = float("nan")
    bundle_length_lines_mm: float = float("nan")
    bundle_radius_mm: float = float("nan")
    bundle_rows: tuple = ()
    waist_err_mm: float = float("nan")
    bundle_length_err_mm: float = float("nan")
    error_terms: dict = field(default_factory=dict, repr=False)
    flags: list = field(default_factory=list)
    warnings: list = field(default_factory=list)

    def summary(self) -> dict:
        """The scalars as a JSON-ready dict (NaN as null)."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("silhouette", "error_terms")}
        out.update(pixel_size_mm=list(self.pixel_size_mm), bundle_rows=list(self.bundle_rows))
        return _json.plain(out)

    @property
    def bundle_open(self) -> bool:
        """Whether the bundle runs to an end of the image (its L_B a lower bound)."""
        return _reaches_image_end(self.flags)

    def describe(self, clamp_radius_mm: float | None = None) -> list[tuple[str, str]]:
        """The measurement as (label, text) lines: the silhouette, then the hyperboloid or the bundle
        (``clamp_radius_mm``: the R_0 that theta and L were computed with); the command line prints them."""
        sil = self.silhouette
        lines = [("silhouette", f"edges in {int(sil.left_px.notna().sum())} (left) and "
                                f"{int(sil.right_px.notna().sum())} (right) of {len(sil)} rows; axis tilt "
                                f"{self.tilt_deg:.2f} deg in the image")]
        if self.regime == "hyperboloid" and not np.isfinite(self.waist_mm):
            lines.append(("hyperboloid", f"straight filaments (fit RMS {self.hyperboloid_rms_px:.2f} px); the waist "
                                         f"is not measurable from one view of {self.n_filaments}"))
        elif self.regime == "hyperboloid":
            line = (f"waist {pm(self.waist_mm, self.waist_err_mm, ' mm')} (the fit's scatter alone "
                    f"{self.waist_se_mm:.3f} mm), generators at "
                    f"{self.alpha_deg:.2f} deg to the axis (fit RMS {self.hyperboloid_rms_px:.2f} px)")
            if np.isfinite(self.theta_deg) and clamp_radius_mm is not None:
                line += (f"; with R_0 = {clamp_radius_mm:g} mm: theta = {self.theta_deg:.1f} deg, "
                         f"L = {self.length_mm:.2f} mm")
            lines.append(("hyperboloid", line))
        elif self.regime == "bundle":
            lines.append(("bundle", f"rows {self.bundle_rows[0]}-{self.bundle_rows[1]}, L_B "
                                    f"{'>= ' if self.bundle_open else '= '}"
                                    f"{pm(self.bundle_length_mm, self.bundle_length_err_mm, ' mm', '.2f')}, "
                                    f"R_B = {self.bundle_radius_mm:.3f} mm "
                                    f"(R_B/d = {self.bundle_radius_mm / self.diameter_mm:.2f})"))
        else:
            lines.append(("regime", "unclear: neither a hyperboloid nor a bundle between two fan-outs"))
        return lines


def _background(image: np.ndarray) -> tuple[float, float, int]:
    """Background level, noise and polarity, from the outer columns (5 % each side, 3 or more)."""
    m = max(3, image.shape[1] // 20)
    edge = np.concatenate([image[:, :m].ravel(), image[:, -m:].ravel()])
    bg = float(np.median(edge))
    noise = float(1.4826 * np.median(np.abs(edge - bg)))
    hi = float(np.percentile(image, 99.5)) - bg
    lo = bg - float(np.percentile(image, 0.5))
    return bg, noise, (1 if hi >= lo else -1)


def _first_crossing(row: np.ndarray, level: float) -> float:
    """Sub-pixel position where ``row`` first reaches ``level`` from index 0; NaN if never, -1 if at 0."""
    above = np.flatnonzero(row >= level)
    if not len(above):
        return float("nan")
    j = int(above[0])
    if j == 0:
        return -1.0
    return j - 1 + (level - row[j - 1]) / (row[j] - row[j - 1])


def _first_peak(row: np.ndarray, start: float) -> tuple[float, float]:
    """Position and value of the first local maximum of ``row`` inward of ``start``."""
    j = max(int(math.ceil(start)), 0)
    while j + 1 < len(row) and row[j + 1] >= row[j]:
        j += 1
    return float(j), float(row[j])


def _edges(signal: np.ndarray, level: float):
    """Left and right edges of every row (sub-pixel; NaN where the row never reaches ``level``) and
    whether each edge is cut by the image's side (the row already above ``level`` there)."""
    nz, nx = signal.shape
    left = np.full(nz, np.nan)
    right = np.full(nz, np.nan)
    for k in range(nz):
        left[k] = _first_crossing(signal[k], level)
        r = _first_crossing(signal[k, ::-1], level)
        right[k] = r if not np.isfinite(r) or r < 0 else nx - 1 - r
    left_cut, right_cut = left == -1.0, right == -1.0
    left[left_cut], right[right_cut] = np.nan, np.nan
    return left, right, left_cut, right_cut


def _first_peaks(signal: np.ndarray, coarse: float) -> np.ndarray:
    """Per row and side, the value of the outermost filament's peak: the first local maximum inward
    of where the row first rises to ``coarse``."""
    values = []
    for row in signal:
        for side in (row, row[::-1]):
            start = _first_crossing(side, coarse)
            if np.isfinite(start) and start >= 0:
                values.append(_first_peak(side, start)[1])
    return np.asarray(values)


def measure_radiogram(radiogram: Radiogram | np.ndarray, pixel_size_mm=None, *, n_filaments: int,
                      diameter_mm: float, clamp_radius_mm: float | None = None) -> RadiogramMeasurement:
    """The silhouette of a radiogram and what it shows: the hyperboloid before contact, L_B and R_B after.

    Parameters
    ----------
    radiogram : Radiogram or 2D array (z, x)
        With a plain array, give ``pixel_size_mm``.
    pixel_size_mm : float or (dz, dx), optional
    n_filaments : int
    diameter_mm : float
        The filaments' diameter (it sets where a filament's axis lies inside its edge; a side view
        of merged filaments cannot tell it).
    clamp_radius_mm : float, optional
        R_0, for theta and L from the hyperboloid.

    Returns
    -------
    RadiogramMeasurement
        The regime, the silhouette, the waist or L_B and R_B (mm; see the module docstring), with
        the warnings (also issued) and flags.

    Examples
    --------
    >>> import ctbundle as cb
    >>> from ctbundle.phantoms import phantom_radiogram
    >>> image, pixel, truth = phantom_radiogram(cb.PhantomParams(n_filaments=4, theta_deg=720, voxel_size_mm=0.5),
    ...                                         rng=1)
    >>> m = cb.measure_radiogram(image, pixel, n_filaments=4, diameter_mm=2.5)
    >>> m.regime, abs(m.bundle_length_mm / truth["bundle_length_mm"] - 1) < 0.1, m.flags
    ('bundle', True, ['bundle_ends_uncertain', 'bundle_length_uncertain'])
    >>> print(f"{m.bundle_length_mm:.1f} +- {m.bundle_length_err_mm:.1f} mm")  # 0.5 mm pixels: over half of 5%
    30.0 +- 1.7 mm
    """
    image, (dz, dx) = _image_and_pixel(radiogram, pixel_size_mm)
    n = int(n_filaments)
    if not (diameter_mm is not None and math.isfinite(diameter_mm) and diameter_mm > 0):
        raise ValueError(f"diameter {diameter_mm}: give the filaments' diameter in mm (> 0)")
    if n < 1:
        raise ValueError(f"n_filaments {n_filaments}: give the number of filaments (1 or more)")
    flags, found = [], []
    signal, levels = _signal_and_edge_level(image, flags, found)
    left, right, left_cut, right_cut = _edges(signal, levels["edge_level"])
    both = np.isfinite(left) & np.isfinite(right)
    if np.count_nonzero(both) < 10:
        raise ValueError("fewer than 10 rows show both edges of the silhouette; is the radiogram cropped "
                         "through the filaments, or are its rows across the twist axis?")
    if left_cut.any() or right_cut.any():
        found.append(f"{int(np.count_nonzero(left_cut | right_cut))} rows run off the image's side: their "
                     f"edges are not used")
        flags.append("cut_by_image_edge")
    z = np.arange(image.shape[0], dtype=float)
    centre = 0.5 * (left + right)
    fit = _robust_line(z[both], centre[both])
    tilt = math.atan(fit[0] * dx / dz)
    half = 0.5 * (right - left) * dx * math.cos(tilt)
    silhouette = pd.DataFrame({"z": z.astype(int), "left_px": left, "right_px": right, "centre_px": centre,
                               "half_width_mm": half, "left_cut": left_cut, "right_cut": right_cut,
                               "model_left_px": np.nan, "model_right_px": np.nan})
    result = dict(silhouette=silhouette, pixel_size_mm=(dz, dx), n_filaments=n, diameter_mm=float(diameter_mm),
                  tilt_deg=math.degrees(tilt), **levels)

    a = 0.5 * float(diameter_mm)
    gen = _fit_generators(z, left, right, both, n, a, dz, dx, fit)
    result["hyperboloid_rms_px"] = gen["rms_px"]
    if gen["rms_px"] * dx <= HYPERBOLOID_RMS_D * diameter_mm:
        silhouette["model_left_px"], silhouette["model_right_px"] = gen["model_left"], gen["model_right"]
        updates, more_flags, more_found = _measure_hyperboloid(gen, n, float(diameter_mm), clamp_radius_mm)
    else:
        updates, more_flags, more_found = _measure_bundle(z, left, right, half, both, centre, fit, n, a, dz, dx, tilt,
                                                          gen["rms_px"])
    result.update(updates)
    flags += more_flags
    found += more_found
    terms = radiogram_error_terms(result, flags)
    errors = combine_errors(terms)
    result.update(waist_err_mm=float(errors["waist_mm"].iloc[0]),
                  bundle_length_err_mm=float(errors["radiogram_L_B_mm"].iloc[0]), error_terms=terms)
    for quantity, key, flag, name in zip(("waist_mm", "radiogram_L_B_mm"), ("waist_mm", "bundle_length_mm"),
                                         RADIOGRAM_UNCERTAINTY_FLAGS, ("the waist", "L_B")):
        value, err = result.get(key, np.nan), float(errors[quantity].iloc[0])
        if too_wide(quantity, err, value):
            flags.append(flag)
            found.append(f"{name}'s error bar {err:.2f} mm is more than half its tolerance")
    issue(found)
    return RadiogramMeasurement(flags=flags, warnings=found, **result)


def radiogram_error_terms(result: dict, flags) -> dict[str, pd.DataFrame]:
    """The terms of the waist's and L_B's error bars (:data:`ctbundle.measure.ERROR_TERMS`), each in mm:
    the waist's ``fit`` (the generators' fit's standard error), ``pixel`` (dx: the blurred edge's offset is a
    fraction of a pixel), ``one_side`` (the waist where it lies at the image's end, fitted from one side: on
    phantoms 3-26% off where the others were within 2%) and ``floor`` (the waist); L_B's ``readings`` (how far
    the fan-outs' lines put it from the half-width's hinges), ``radius`` (R_B: the fan-outs leave the bundle over
    about R_B / tan(alpha_f) along the axis, where the end is a matter of definition), ``pixel`` (dz) and
    ``floor`` (L_B). NaN where the number is not measured, or L_B is a lower bound (the bundle reaches the
    image's end)."""
    dz, dx = result["pixel_size_mm"]
    nan = float("nan")
    waist_terms = dict.fromkeys(ERROR_TERMS["waist_mm"], nan)
    waist = result.get("waist_mm", nan)
    if result.get("regime") == "hyperboloid" and np.isfinite(waist):
        waist_terms.update(fit=result.get("waist_se_mm", nan), pixel=dx,
                           one_side=waist if "waist_at_image_end" in flags else 0.0, floor=waist)
    length_terms = dict.fromkeys(ERROR_TERMS["radiogram_L_B_mm"], nan)
    length, lines = result.get("bundle_length_mm", nan), result.get("bundle_length_lines_mm", nan)
    if result.get("regime") == "bundle" and np.isfinite(length) and length > 0 and not _reaches_image_end(flags):
        length_terms.update(readings=abs(lines - length) if np.isfinite(lines) else 0.0,
                            radius=result.get("bundle_radius_mm", nan), pixel=dz, floor=length)
    one = pd.Index([0])
    return {"waist_mm": pd.DataFrame(waist_terms, index=one),
            "radiogram_L_B_mm": pd.DataFrame(length_terms, index=one)}


def _reaches_image_end(flags) -> bool:
    """Whether the flags say the bundle runs to an end of the image (``bundle_reaches_image_low`` or ``_high``)."""
    return any(f.startswith("bundle_reaches_image_") for f in flags)


def _image_and_pixel(radiogram, pixel_size_mm):
    """The image (z, x) as float32 and its pixel size (dz, dx) in mm, from a Radiogram or a plain array."""
    if isinstance(radiogram, Radiogram):
        image, pixel = radiogram.data, radiogram.pixel_size_mm
    else:
        if pixel_size_mm is None:
            raise ValueError("give pixel_size_mm with a plain array")
        image, pixel = np.asarray(radiogram, np.float32), _pixel_size(pixel_size_mm, "pixel_size_mm")
    if image.ndim != 2:
        raise ValueError(f"a radiogram is one 2D image (z, x), got shape {image.shape}")
    return image, pixel


def _signal_and_edge_level(image: np.ndarray, flags: list, found: list):
    """The filaments' signal (background subtracted, bright, smoothed along z) and the level at which the
    silhouette's edges are taken: ``EDGE_FRACTION`` of the filaments' peak (looked for inward of where a
    row is surely inside one), at least ``EDGE_NOISE`` times the rows' noise (flag ``noisy_edges`` where
    the noise puts the edges far inside the surface). Returns the signal and the levels the measurement
    reports (``polarity, filament_peak, noise, edge_level``)."""
    bg, noise, polarity = _background(image)
    signal = polarity * (image.astype(np.float32) - bg)
    if SMOOTH_ROWS_PX:
        signal = ndimage.gaussian_filter1d(signal, SMOOTH_ROWS_PX, axis=0)
    noise_rows = noise / math.sqrt(2.0 * math.sqrt(math.pi) * SMOOTH_ROWS_PX) if SMOOTH_ROWS_PX else noise
    coarse = max(6.0 * noise_rows, 0.05 * float(np.percentile(signal, 99.9)))
    peaks = _first_peaks(signal, coarse)
    if len(peaks) < 10:
        raise ValueError("the radiogram shows no filaments: no row rises above the background noise")
    peak = float(np.percentile(peaks, 20))
    level = max(EDGE_FRACTION * peak, EDGE_NOISE * noise_rows)
    if level > 0.3 * peak:
        found.append(f"the noise puts the edges at {level / peak:.2f} of the filaments' peak: they lie up to "
                     f"{100 * (1 - math.sqrt(1 - min(level / peak, 1) ** 2)):.0f}% of a radius inside the surface")
        flags.append("noisy_edges")
    return signal, dict(polarity=polarity, filament_peak=peak, noise=noise, edge_level=level)


def _measure_hyperboloid(gen: dict, n: int, diameter_mm: float, clamp_radius_mm):
    """Before contact: the waist, the generators' slope and alpha, and with R_0 theta and L, from the
    generators fitted to the silhouette (``gen``, :func:`_fit_generators`). Returns the updates, flags and
    warnings."""
    flags, found = [], []
    R_w, k = gen["waist_mm"], gen["slope"]
    # the generators' own axis (for odd n the edges' midline is not the axis)
    updates = dict(regime="hyperboloid", waist_mm=R_w, waist_se_mm=gen["waist_se_mm"], slope=k,
                   alpha_deg=math.degrees(math.atan(k)), bundle_length_mm=0.0,
                   tilt_deg=math.degrees(math.atan(gen["axis_slope"])))
    if n < 3:
        # two lines symmetric about the axis show only R_w cos(psi) and k sin(psi) from one side
        updates.update(waist_mm=float("nan"), waist_se_mm=float("nan"), slope=float("nan"), alpha_deg=float("nan"))
        flags.append("waist_not_measurable")
        found.append(f"{n} filament(s) seen from one side do not tell the waist from the view angle: the "
                     f"waist needs a second view at another angle (or n >= 3)")
        R_w = float("nan")
    ring = diameter_mm / (2.0 * math.sin(math.pi / n)) if n >= 2 else 0.0
    if R_w <= ring + 0.25 * diameter_mm:  # False for NaN
        flags.append("at_contact")
        found.append(f"the waist {R_w:.2f} mm is within d/4 of where the ring of {n} closes ({ring:.2f} mm): "
                     f"the filaments touch or nearly, a bundle may have begun")
    if gen["at_image_end"]:
        flags.append("waist_at_image_end")
        found.append("the waist lies at the image's end: the hyperboloid is fitted from one side only")
    if clamp_radius_mm is not None and math.isfinite(R_w):
        R0 = float(clamp_radius_mm)
        if R_w < R0:
            updates.update(theta_deg=math.degrees(2.0 * math.acos(R_w / R0)),
                           length_mm=2.0 * math.sqrt(R0**2 - R_w**2) / k)
        else:
            found.append(f"the waist {R_w:.2f} mm is not inside the clamp radius {R0:g} mm")
            flags.append("waist_outside_clamps")
    return updates, flags, found


def _measure_bundle(z, left, right, half, both, centre, fit, n, a, dz, dx, tilt, generators_rms_px):
    """After contact: the bundle region (:func:`_bundle_region`), L_B read twice, R_B, and the flags.
    Returns (the measurement's fields, flags, warnings)."""
    flags, found = [], []
    bundle = _bundle_region(z, half, both, a, dz / math.cos(tilt))
    if bundle is None:
        flags.append("no_bundle_region")
        found.append(f"neither straight generators (RMS {generators_rms_px:.1f} px) nor a bundle between two "
                     f"fan-outs explain the silhouette")
        return {"regime": "unclear"}, flags, found
    # a second reading of the ends, from the fan-outs' straight filaments (a hyperboloid of n lines
    # tangent to the bundle, :func:`_fanout_end_lines`); where it disagrees with the first, the
    # ends are uncertain
    core = (z >= bundle["core"][0]) & (z <= bundle["core"][1]) & both
    line = _robust_line(z[core], centre[core]) if core.sum() >= 3 else fit
    axis = (line[1] * dx, line[0] * dx / dz)
    ends = []
    for side, zs, k, c in ((-1, bundle["ends"][0], bundle["slopes"][0], bundle["levels"][0]),
                           (+1, bundle["ends"][1], bundle["slopes"][1], bundle["levels"][1])):
        # fan-out rows from past the rounded junction: the half-width a radius above the bundle's
        beyond = np.flatnonzero(both & (side * (z - zs) > 0) & (half > c + a))
        start = (z[beyond].max() if side < 0 else z[beyond].min()) if len(beyond) else zs
        ze = _fanout_end_lines(z, left, right, n, a, max(c - a, 0.1 * a), dz, dx, axis, side, start, k / dz)
        ends.append(ze)
    lines_length = (ends[1] - ends[0]) * dz / math.cos(tilt)
    if not abs(lines_length / bundle["length_mm"] - 1.0) <= ENDS_AGREE:
        flags.append("bundle_ends_uncertain")
        found.append(f"the bundle's ends read from the fan-outs' lines give L_B = {lines_length:.1f} mm against "
                     f"{bundle['length_mm']:.1f} mm from the silhouette's width: L_B is uncertain by that much")
    for side in bundle["open"]:
        flags.append(f"bundle_reaches_image_{side}")
        found.append(f"the bundle runs to the image's {side} end: L_B is a lower bound")
    if bundle["length_mm"] < 2.0 * bundle["radius_mm"]:
        # a side view finds each end to about a bundle radius (the fan-outs rise slowly from it, and the
        # filament leaving need not be at the silhouette): 8-32 % off on the validation series' bundles
        # shorter than their diameter, within 4 % on the longer ones
        flags.append("bundle_too_short")
        found.append(f"the bundle region is {bundle['length_mm']:.1f} mm, shorter than its diameter "
                     f"{2 * bundle['radius_mm']:.1f} mm: its L_B is uncertain to about a radius")
    fields_ = {"regime": "bundle", "bundle_length_mm": bundle["length_mm"], "bundle_length_lines_mm": lines_length,
               "bundle_radius_mm": bundle["radius_mm"], "bundle_rows": bundle["rows"]}
    return fields_, flags, found


def _robust_line(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Slope and intercept of y(x), refitted without points beyond 3 MADs of the first fit."""
    p = np.polyfit(x, y, 1)
    res = y - np.polyval(p, x)
    mad = 1.4826 * np.median(np.abs(res - np.median(res))) + 1e-9
    keep = np.abs(res) < 3 * mad + 0.5
    return np.polyfit(x[keep], y[keep], 1) if keep.sum() >= 3 else p


def _generator_edges(params, zmm, n, a):
    """Left and right silhouette edges (mm across, relative to the fit's origin) of n straight generators."""
    x0, tx, R_w, k, z_w, psi0 = params
    psi = psi0 + 2.0 * np.pi * np.arange(n) / n
    s = zmm[:, None] - z_w
    u = R_w * np.cos(psi)[None, :] - k * s * np.sin(psi)[None, :]
    # a tube inclined by atan(k) cut along z is an ellipse; its extent across the view
    e = a * np.sqrt(1.0 + (k * np.sin(psi)) ** 2)[None, :]
    centre = x0 + tx * zmm
    return centre + (u - e).min(axis=1), centre + (u + e).max(axis=1)


def _fit_generators(z, left, right, both, n, a, dz, dx, line) -> dict:
    """Least-squares fit of n straight generators to the silhouette's edges (pixels in, mm inside)."""
    rows = np.isfinite(left) | np.isfinite(right)
    zmm = z[rows] * dz
    lm, rm = left[rows] * dx, right[rows] * dx
    has_l, has_r = np.isfinite(lm), np.isfinite(rm)
    half = 0.5 * (right - left) * dx
    hb = half[both]
    k0 = int(np.argmin(ndimage.uniform_filter1d(hb, 5)))
    z_w0 = z[both][k0] * dz
    R_w0 = max(hb[k0] - a, 0.1 * a)
    # the hyperbola through the half-widths gives the slope to start from
    far = np.abs(z[both] * dz - z_w0)
    rr = np.clip(hb - a, 0, None) ** 2 - R_w0**2
    k_start = math.sqrt(max(float(np.sum(rr * far**2) / max(np.sum(far**4), 1e-9)), 1e-4))
    x0 = line[1] * dx
    tx = line[0] * dx / dz

    def residual(p):
        lo, hi = _generator_edges(p, zmm, n, a)
        return np.concatenate([(lo - lm)[has_l], (hi - rm)[has_r]]) / dx

    best = _best_over_phases(residual, [x0, tx, R_w0, k_start, z_w0, 0.0], n,
                             ([-np.inf, -np.inf, 0.0, 0.0, -np.inf, -np.inf], [np.inf, np.inf, np.inf, 10.0, np.inf, np.inf]),
                             max_nfev=400)
    if best is None:
        return {"rms_px": float("inf")}
    res = best.fun
    rms = float(np.sqrt(np.mean(res**2)))
    se = float("nan")
    try:
        cov = np.linalg.pinv(best.jac.T @ best.jac) * (rms**2)
        se = float(math.sqrt(max(cov[2, 2], 0.0))) * dx  # residuals in px: scale the waist (mm) by dx
    except np.linalg.LinAlgError:
        pass
    lo, hi = _generator_edges(best.x, z * dz, n, a)
    z_w = best.x[4] / dz
    return {"rms_px": rms, "waist_mm": float(best.x[2]), "waist_se_mm": se, "slope": float(best.x[3]),
            "axis_slope": float(best.x[1]),
            "model_left": lo / dx, "model_right": hi / dx,
            "at_image_end": bool(z_w < z[both].min() + 2 or z_w > z[both].max() - 2)}


def _fanout_end(z: np.ndarray, w: np.ndarray, c: float, side: int) -> tuple[float, float]:
    """Where a fan-out leaves the bundle, on ``side`` (-1: towards low z, +1: high z).

    The paper's fan-outs are straight lines tangent to the bundle's surface where they leave it
    (their horizontal run from the bundle to the clamps is sqrt(R_0^2 - R_B^2)): together they form a
    hyperboloid whose waist is the bundle's end, so the half-width rises as
    ``sqrt(c^2 + k^2 (z - z_e)^2)`` beyond ``z_e``, slowly at first (a straight line through the far
    part of the fan-out meets the bundle's width several rows beyond its end). Inside the bundle the
    half-width turns with the outer filaments below its upper envelope ``c``: only rows above ``c``
    count there. Returns ``(z_e, k)`` (k in mm of half-width per row) by least squares over ``z_e``
    (quarter rows) and ``k``."""
    best = (float("inf"), float(z[0] if side < 0 else z[-1]), 0.0)
    for ze in np.arange(z.min(), z.max() + 0.25, 0.25):
        t = np.clip(side * (z - ze), 0, None)
        out = t > 0
        if out.sum() < 3:
            continue
        tt = t[out] ** 2
        k2 = max(float(tt @ (w[out] ** 2 - c**2)) / float(tt @ tt), 0.0)
        model = np.sqrt(c**2 + k2 * t**2)
        res = np.where(out, w - model, np.clip(w - c, 0, None))
        cost = float(res @ res)
        if cost < best[0]:
            best = (cost, float(ze), math.sqrt(k2))
    return best[1], best[2]


def _bundle_region(z, half, both, a, dz_axis) -> dict | None:
    """The bundle between its two fan-outs (:func:`_fanout_end` on each side of its waist), and its
    radius: the largest half-width in the bundle two radii in from each end (the rows are smoothed
    along z, so one noisy row does not set it)."""
    zz, w = z[both], half[both]
    lo, hi = np.percentile(w, 5), np.percentile(w, 95)
    if hi - lo < a:
        return None  # no fan-out rises above the waist: not a bundle between two fan-outs
    # the fan-outs' lower half (the model is the fan-out's start; far out the filaments spread apart)
    keep = w <= lo + 0.5 * (hi - lo)
    zz, w = zz[keep], w[keep]
    narrow = w <= lo + a
    mid = float(np.median(zz[narrow]))
    c = float(np.percentile(w[narrow], 95))
    z1, z2, k1, k2 = float(zz.min()), float(zz.max()), 0.0, 0.0
    c_low = c_high = c
    margin, window = 2.0 * a / dz_axis, 8.0 * a / dz_axis  # a diameter in, four diameters long
    for _ in range(4):
        below, above = zz <= mid, zz >= mid
        if below.sum() < 3 or above.sum() < 3:
            return None
        z1, k1 = _fanout_end(zz[below], w[below], c_low, -1)
        z2, k2 = _fanout_end(zz[above], w[above], c_high, +1)
        core = (zz >= z1 + margin) & (zz <= z2 - margin)
        if core.sum() < 3:
            core = (zz >= z1) & (zz <= z2)
        if core.sum() < 3:
            return None
        c = float(np.max(w[core]))
        # each fan-out rises from the bundle's width near its own end (the outer filaments' radius
        # changes along the bundle as they migrate)
        near_low = core & (zz <= z1 + margin + window)
        near_high = core & (zz >= z2 - margin - window)
        c_low = float(np.max(w[near_low])) if near_low.any() else c
        c_high = float(np.max(w[near_high])) if near_high.any() else c
        mid = 0.5 * (z1 + z2)
    opened = [name for name, k, ze, end in (("low", k1, z1, zz.min()), ("high", k2, z2, zz.max()))
              if k <= 0.0 or abs(ze - end) < 1.0]
    return {"length_mm": (z2 - z1) * dz_axis, "radius_mm": c, "rows": (int(round(z1)), int(round(z2))),
            "open": opened, "ends": (z1, z2), "slopes": (k1, k2), "levels": (c_low, c_high),
            "core": (float(zz[core].min()), float(zz[core].max()))}


def _fanout_end_lines(z, left, right, n, a, R_w, dz, dx, axis, side: int, z_start: float, slope: float):
    """Where one fan-out leaves the bundle, from its straight filaments.

    The paper's fan-outs are straight lines tangent to the bundle where they leave it: the n lines of
    one fan-out are the generators of a hyperboloid whose waist, of radius R_w (the outer filaments'
    radius), is the bundle's end. Fitted (:func:`_generator_edges`) to the edges of the rows beyond
    ``z_start`` (on ``side``: -1 low z, +1 high z), with the axis (``axis``: x0 mm, slope) and R_w
    fixed, free the slope k, the waist's height and the phase: a discrete fan-out (n = 2 to 5: lines
    that cross in view) is modelled as it is, not as a smooth envelope. Returns ``z_w``, the end in
    rows (NaN where too few rows or no fit)."""
    rows = (side * (z - z_start) > 0) & (np.isfinite(left) | np.isfinite(right))
    if rows.sum() < 6:
        return float("nan")
    zmm = z[rows] * dz
    lm, rm = left[rows] * dx, right[rows] * dx
    has_l, has_r = np.isfinite(lm), np.isfinite(rm)
    x0, tx = axis

    def residual(p):
        lo, hi = _generator_edges((x0, tx, R_w, p[0], p[1], p[2]), zmm, n, a)
        return np.concatenate([(lo - lm)[has_l], (hi - rm)[has_r]]) / dx

    best = _best_over_phases(residual, [max(slope, 0.05), z_start * dz, 0.0], n,
                             ([1e-3, -np.inf, -np.inf], [10.0, np.inf, np.inf]), max_nfev=300)
    if best is None:
        return float("nan")
    return float(best.x[1] / dz)


def _best_over_phases(residual, start: list, n: int, bounds, *, max_nfev: int):
    """``scipy.optimize.least_squares`` (soft L1, 0.5 px) from 12 phases of the n generators (the last
    parameter of ``start``) over one period 2 pi / n; the solution of least cost, None if none ran."""
    best = None
    for psi0 in np.linspace(0.0, 2.0 * np.pi / max(n, 1), 12, endpoint=False):
        try:
            sol = optimize.least_squares(residual, [*start[:-1], psi0], loss="soft_l1", f_scale=0.5, bounds=bounds,
                                         max_nfev=max_nfev)
        except ValueError:
            continue
        if best is None or sol.cost < best.cost:
            best = sol
    return best


def write_radiogram_results(measurement: RadiogramMeasurement, out, *, force: bool = False, inputs: dict | None = None,
                  image: np.ndarray | None = None) -> Path:
    """``radiogram.json`` (:meth:`RadiogramMeasurement.summary` and ``inputs``), ``silhouette.csv`` and,
    with ``image``, ``radiogram.png`` (the image with its edges and the fitted model) into the folder
    ``out``, written beside it and moved into place whole."""
    from ..analyze import write_folder

    def summary(path):
        path.write_text(_json.dumps({**measurement.summary(), "inputs": inputs or {}}, indent=1) + "\n")

    writers = {"radiogram.json": summary,
               "silhouette.csv": lambda path: measurement.silhouette.to_csv(path, index=False, float_format="%.4f")}
    if image is not None:
        writers["radiogram.png"] = lambda path: _draw(measurement, image, path)
    return write_folder(out, writers, force)


def _draw(m: RadiogramMeasurement, image: np.ndarray, path: Path) -> None:
    """The radiogram with its edges (and the generators' fit or the bundle's ends), beside the half-width."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dz, dx = m.pixel_size_mm
    s = m.silhouette
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(9, 6), gridspec_kw={"width_ratios": [1.2, 1]})
    extent = (-0.5 * dx, (image.shape[1] - 0.5) * dx, (image.shape[0] - 0.5) * dz, -0.5 * dz)
    ax.imshow(image, cmap="gray", extent=extent, aspect="equal")
    zmm = s.z * dz
    ax.plot(s.left_px * dx, zmm, "c", lw=0.8, label="edges")
    ax.plot(s.right_px * dx, zmm, "c", lw=0.8)
    if s.model_left_px.notna().any():
        ax.plot(s.model_left_px * dx, zmm, "m--", lw=0.8, label=f"{m.n_filaments} straight generators")
        ax.plot(s.model_right_px * dx, zmm, "m--", lw=0.8)
    for row in m.bundle_rows:
        ax.axhline(row * dz, color="y", lw=0.8)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    ax.legend(loc="lower right", fontsize=7)
    bx.plot(s.half_width_mm, zmm, "k", lw=1)
    for row in m.bundle_rows:
        bx.axhline(row * dz, color="y", lw=0.8)
    if np.isfinite(m.bundle_radius_mm):
        bx.axvline(m.bundle_radius_mm, color="y", lw=0.8, ls=":")
    bx.invert_yaxis()
    bx.set_xlabel("half-width of the silhouette (mm)")
    title = {"hyperboloid": f"hyperboloid: waist {m.waist_mm:.2f} mm, alpha {m.alpha_deg:.1f} deg",
             "bundle": f"bundle: L_B {m.bundle_length_mm:.1f} mm, R_B {m.bundle_radius_mm:.2f} mm"}.get(m.regime, m.regime)
    fig.suptitle(title + (f"  [{', '.join(m.flags)}]" if m.flags else ""), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
