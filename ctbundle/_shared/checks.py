"""Every number that enters ctbundle from a user, checked in one place.

A value outside its physical range (a diameter <= 0, a NaN, a negative count) is refused with one
line naming the option (or the file's field) and the value, before any work starts; a value that is
legal but implausible (a voxel size of a metre, a twist of a hundred turns) passes with a warning,
and the results carry a flag. The command line checks every option it parsed with
:func:`check_options`; the library's public functions check their own arguments with
:func:`check_number`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from .findings import issue

__all__ = ["check_number", "check_options", "check_output_file", "implausible", "Rule", "RULES",
           "PLAUSIBLE_VOXEL_MM", "POSSIBLE_VOXEL_MM", "FIGURE_SUFFIXES"]

# a voxel of a CT scan of mm-sized filaments: 0.1 um to 10 mm; outside, the metadata are likely wrong
PLAUSIBLE_VOXEL_MM = (1e-4, 10.0)
# and no scanner makes voxels outside 1 nm to 1 m: refused (the arithmetic on them overflows)
POSSIBLE_VOXEL_MM = (1e-6, 1e3)


@dataclass(frozen=True)
class Rule:
    """What a number must be: ``low``/``high`` bounds (``open_low``: strictly above ``low``), a whole
    number (``integer``), and the range beyond which it is implausible (warned, not refused)."""

    low: float | None = None
    high: float | None = None
    open_low: bool = False
    integer: bool = False
    plausible_high: float | None = None
    what: str = ""


# lengths from a nanometre to 100 m: beyond, the model's arithmetic overflows (a clamp radius of 1e300 mm)
POSITIVE_MM = Rule(low=1e-6, high=1e5, plausible_high=1000.0, what="a length in mm, 1e-6 to 1e5")
RULES = {
    "filaments": Rule(low=1, high=10000, integer=True, plausible_high=1000, what="a number of filaments, 1 to 10000"),
    "diameter": POSITIVE_MM,
    "clamp_radius": POSITIVE_MM,
    "filament_length": POSITIVE_MM,
    "relaxed_diameter": POSITIVE_MM,
    "bundle_radius": POSITIVE_MM,
    "length": POSITIVE_MM,
    "bundle_length": POSITIVE_MM,
    "migration_wavelength": POSITIVE_MM,
    "migration_amplitude": Rule(low=0.0, high=1e5, what="an amplitude in mm, 0 to 1e5"),
    "fanout_bend": Rule(low=0.0, high=10.0, what="a bend in mm, 0 to 10"),
    "compression": Rule(low=0.0, high=0.15, what="a fraction of d, 0 to 0.15"),
    "roi": Rule(low=0.0, high=100.0, what="a margin in mm, 0 to 100"),
    "clamp_thickness": Rule(low=0.0, high=1e5, what="a thickness in mm, 0 to 1e5"),
    # a blur wider than a phantom is pointless, and scipy's kernel for a sigma of 3e7 mm took 12 GB
    "psf_sigma": Rule(low=0.0, high=10.0, plausible_high=1.0, what="a blur in mm, 0 to 10"),
    # a Gaussian of hundreds of pixels takes minutes per slice: refused, not run
    "sigma": Rule(low=0.0, high=50.0, plausible_high=10.0, what="a smoothing radius in pixels, 0 to 50"),
    "threshold": Rule(what="a finite intensity"),
    "theta": Rule(low=0.0, plausible_high=36000.0, what="a twist angle in degrees >= 0 (up to 100 turns is usual)"),
    "theta_c": Rule(low=0.0, high=180.0, open_low=True,
                    what="a contact angle in degrees, above 0 and at most 180 (straight filaments cross the axis "
                         "at 180)"),
    "tilt": Rule(low=-89.0, high=89.0, what="a tilt in degrees between -89 and 89"),
    "tilt_azimuth": Rule(what="an angle in degrees"),
    "cnr": Rule(low=0.0, high=1e6, what="a contrast-to-noise ratio, 0 to 1e6"),
    "rings": Rule(low=0.0, high=100.0, what="a fraction, 0 to 100"),
    "crop_fraction": Rule(low=0.0, high=1.0, open_low=True, what="a fraction in (0, 1]"),
    "shear_modulus": Rule(low=0.0, high=1e6, open_low=True, what="a modulus in MPa, above 0 and at most 1e6"),
    "poisson": Rule(low=0.0, high=0.5, what="a Poisson ratio between 0 and 0.5"),
    "load": Rule(low=0.0, high=1e6, what="a load in N, 0 to 1e6"),
    "friction": Rule(low=0.0, high=1e6, what="a force in N, 0 to 1e6"),
    "contacts": Rule(low=0.0, high=1000.0, open_low=True, what="a number of contacts, above 0 and at most 1000"),
    "elements": Rule(low=10, high=400, integer=True, what="a number of elements per filament, 10 to 400"),
    "turn_rate": Rule(low=0.0, high=3600.0, open_low=True, what="a turn rate in degrees per second, above 0 and "
                      "at most 3600"),
    "workers": Rule(low=1, high=1024, integer=True, what="a number of threads, 1 to 1024"),
    "processes": Rule(low=1, high=1024, integer=True, what="a number of processes, 1 to 1024"),
    "angles": Rule(low=2, integer=True, what="a number of projections >= 2"),
    "random": Rule(low=1, integer=True, what="a number of cases >= 1"),
    "packing": Rule(low=1, integer=True, what="a number of cases >= 1"),
    "offset": Rule(low=0, integer=True, what="a number of bytes >= 0"),
    "seed": Rule(low=0, integer=True, what="a seed >= 0"),
    "size": Rule(low=16, high=8192, integer=True, what="an image size in pixels, 16 to 8192"),
    "shape": Rule(low=1, integer=True, what="a number of voxels >= 1"),
}


def check_number(name: str, value, rule: Rule | None = None, *, warn: bool = True, **bounds) -> float:
    """``value`` as a number if it obeys ``rule`` (or the keyword ``bounds`` of a :class:`Rule`), else a
    ValueError naming ``name`` (an option such as ``--diameter`` or a file's field) and the value.
    Beyond the rule's plausible range it warns, unless ``warn`` is false (the command line has warned)."""
    rule = rule or Rule(**bounds)
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} {value!r}: not a number; give {rule.what or 'a number'}") from None
    if not math.isfinite(number):
        raise ValueError(f"{name} {value}: not a finite number; give {rule.what or 'a finite number'}")
    if rule.integer and number != int(number):
        raise ValueError(f"{name} {value}: give {rule.what or 'a whole number'}")
    below = rule.low is not None and (number <= rule.low if rule.open_low else number < rule.low)
    above = rule.high is not None and number > rule.high
    if below or above:
        raise ValueError(f"{name} {value}: out of range; give {rule.what}")
    if warn and implausible(number, rule):
        issue([f"{name} {value} is implausibly large for {rule.what}"], stacklevel=4)
    return number


def check_volume_3d(volume) -> None:
    """A ValueError unless ``volume`` has a 3D (z, y, x) shape (the arrays given to the Python API; files
    are checked more closely when read, :func:`ctbundle.io.read_volume`)."""
    if len(getattr(volume, "shape", ())) != 3:
        raise ValueError(f"volume: shape {getattr(volume, 'shape', '?')}; give a 3D (z, y, x) volume")


def check_table(name: str, table, columns, hint: str) -> None:
    """A ValueError naming ``name`` and the ``columns`` it lacks (``hint``: where such a table comes
    from), unless ``table`` is a non-empty DataFrame that has them all."""
    if table is None or not hasattr(table, "columns"):
        raise ValueError(f"{name}: not a table; give {hint}")
    missing = [c for c in columns if c not in table.columns]
    if missing:
        raise ValueError(f"{name}: no {', '.join(missing)} column(s); give {hint}")


def implausible(number: float, rule: Rule) -> bool:
    return rule.plausible_high is not None and number > rule.plausible_high


def check_options(args) -> list[str]:
    """Check every number option parsed into the argparse namespace ``args`` against :data:`RULES`, and
    the options made of numbers (``--voxel-size``, ``--fov``, ``--offset-mm``) and a ``--out`` name;
    returns the warnings about implausible values (also issued), for the results to carry."""
    notes = []
    for dest, rule in RULES.items():
        value = getattr(args, dest, None)
        if value is None or isinstance(value, (str, bool)):
            continue  # not given, or a text option parsed by its command (model --theta START:STOP:STEP)
        name = f"--{dest.replace('_', '-')}"
        for v in (value if isinstance(value, (list, tuple)) else [value]):
            check_number(name, v, rule)
            if implausible(float(v), rule):
                notes.append(f"{name} {v} is implausibly large for {rule.what}")
    voxel_size = getattr(args, "voxel_size", None)
    if isinstance(voxel_size, str):
        parse_voxel_size(voxel_size, name="--voxel-size")
    if getattr(args, "out", None) == "":
        raise ValueError("--out '': give the name of the output")
    fov = getattr(args, "fov", None)
    if fov is not None and not fov[0] < fov[1]:  # also refuses NaN
        raise ValueError(f"--fov {fov[0]:g} {fov[1]:g}: give LOW < HIGH (mm along the axis from the bundle's centre)")
    for v in getattr(args, "offset_mm", None) or ():
        check_number("--offset-mm", v)
    return notes


# what matplotlib writes, by suffix
FIGURE_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg", ".tif", ".tiff", ".eps", ".ps", ".webp")


def check_output_file(option: str, path, suffixes=None):
    """``path`` (an output file given as ``option``) as a Path, if it can be written: its folder exists, it is
    not a folder, and its suffix is one of ``suffixes``; else a ValueError naming the option and the path."""
    from pathlib import Path

    path = Path(path)
    if not path.parent.is_dir():
        raise ValueError(f"{option} {path}: the folder {path.parent} does not exist; create it first")
    if path.is_dir():
        raise ValueError(f"{option} {path}: is a folder; give a file name")
    if suffixes is not None and path.suffix.lower() not in suffixes:
        raise ValueError(f"{option} {path}: give a name ending in {', '.join(suffixes)}")
    return path


def parse_voxel_size(voxel_size, *, name: str = "voxel_size") -> tuple[float, float, float]:
    """Normalise a voxel size to ``(dz, dy, dx)`` in mm.

    Accepts a number (isotropic), three numbers ``(dz, dy, dx)``, or a string
    ``"0.2"`` / ``"0.3,0.2,0.2"`` as typed on the command line.
    """
    given = voxel_size.strip() if isinstance(voxel_size, str) else voxel_size
    if isinstance(voxel_size, str):
        parts = [p for p in re.split(r"[,\s]+", given) if p]
        try:
            voxel_size = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"{name} {given!r}: not a number or three numbers dz,dy,dx in mm") from None
    values = np.atleast_1d(np.asarray(voxel_size, dtype=float))
    if values.size == 1:
        values = np.repeat(values, 3)
    if values.shape != (3,):
        raise ValueError(f"{name} {given!r}: give one number or three numbers (dz, dy, dx) in mm")
    if not np.all(np.isfinite(values)) or np.any(values <= 0):
        raise ValueError(f"{name} {given!r}: must be positive and finite (mm)")
    low, high = POSSIBLE_VOXEL_MM
    if np.any(values < low) or np.any(values > high):
        raise ValueError(f"{name} {given!r}: no CT scan has voxels outside {low:g} to {high:g} mm; give the "
                         f"voxel size in mm")
    return tuple(float(v) for v in values)  # type: ignore[return-value]
