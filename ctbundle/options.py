"""The options of every command: one definition that the command line, series and the napari widget read.

:func:`build_parser` is the ``ctbundle`` command line's parser; :func:`command_parser` one command's alone,
:func:`parse` reads a command's arguments into its options (a ValueError naming the bad one, never an exit),
and :func:`option_columns` lists the options a series manifest may set as columns, from the definitions
themselves: each option the builders below add is recorded (its name, the flag, whether it takes a value,
how many) as it is added.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys

__all__ = ["build_parser", "command_parser", "parse", "option_columns", "resolve_progress", "model_overrides"]


class _Options:
    """A parser or argument group that records each option added to it in ``defined``: dest -> (the flag,
    whether it takes a value, nargs)."""

    def __init__(self, target, defined: dict):
        self.target, self.defined = target, defined

    def add_argument(self, *flags, **kwargs):
        action = self.target.add_argument(*flags, **kwargs)
        if flags[0].startswith("-"):
            takes_value = kwargs.get("action") not in ("store_true", "store_false", "version")
            self.defined[action.dest] = (flags[-1], takes_value, kwargs.get("nargs"))
        return action

    def add_argument_group(self, *args, **kwargs):
        return _Options(self.target.add_argument_group(*args, **kwargs), self.defined)

    def add_mutually_exclusive_group(self, *args, **kwargs):
        return _Options(self.target.add_mutually_exclusive_group(*args, **kwargs), self.defined)


def _recorded(defined: dict | None):
    """A parent parser (no help of its own) that records its options in ``defined``, and the parser itself."""
    parser = argparse.ArgumentParser(add_help=False)
    return _Options(parser, {} if defined is None else defined), parser


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line, as ctbundle's own (argparse prints the usage first)."""

    def error(self, message):
        self.exit(2, f"ctbundle: error: {self.prog}: {message} (see {self.prog} --help)\n")



def _volume_options(defined: dict | None = None) -> argparse.ArgumentParser:
    """Options shared by every command that opens a volume."""
    p, parser = _recorded(defined)
    p.add_argument("volume", help="TIFF file, folder or glob of slice TIFFs, .npy, raw file or Zarr store")
    p.add_argument("--voxel-size", metavar="MM",
                   help="voxel size in mm: one number, or dz,dy,dx; overrides the file's metadata")
    raw = p.add_argument_group("raw binary files")
    raw.add_argument("--shape", nargs=3, type=int, metavar=("Z", "Y", "X"), help="shape of a raw file")
    raw.add_argument("--dtype", help="sample type of a raw file, e.g. uint16 or float32")
    raw.add_argument("--byteorder", choices=("little", "big"), default="little", help="byte order of a raw file")
    raw.add_argument("--offset", type=int, default=0, metavar="BYTES", help="header bytes to skip in a raw file")
    p.add_argument("--key", help="array inside a Zarr group")
    return parser



def _progress_options(p, what: str = "") -> None:
    """``--progress`` and ``--quiet``: a progress bar is shown by default when stderr is a terminal."""
    p.add_argument("--progress", action="store_true", default=None,
                   help=f"show a progress bar{' ' + what if what else ''} (the default on a terminal)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")



def resolve_progress(args) -> None:
    """``args.progress``: asked for, or by default on a terminal, unless ``--quiet``."""
    if hasattr(args, "progress"):
        args.progress = not getattr(args, "quiet", False) and (bool(args.progress) or sys.stderr.isatty())



def _tracking_options(defined: dict | None = None) -> argparse.ArgumentParser:
    """Options of the commands that track (track, analyze)."""
    p, parser = _recorded(defined)
    p.add_argument("--filaments", type=int, metavar="N", help="number of filaments (default: inferred)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--diameter", type=float, metavar="MM", help="filament diameter (default: learned)")
    p.add_argument("--threshold", type=float, help="intensity threshold (default: Otsu near the filaments)")
    p.add_argument("--denoise", choices=("gaussian", "median", "none"), default="gaussian")
    p.add_argument("--sigma", type=float, default=1.0, metavar="PX", help="denoising sigma in pixels (1)")
    p.add_argument("--workers", type=int, help="threads for the per-slice segmentation (default: all cores)")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty output folder")
    _progress_options(p)
    p.add_argument("--labels", action="store_true",
                   help="also write the instance labels: every foreground voxel gets its filament's id + 1")
    p.add_argument("--labels-format", choices=("zarr", "tif"), default="zarr",
                   help="labels.zarr (OME-Zarr, default) or labels.tif (ImageJ stack)")
    return parser



def id_list(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give filament numbers separated by commas, e.g. 0,5,11") from None



def _render_options(parser) -> None:
    g = parser.add_argument_group("report and rendering")
    g.add_argument("--no-render", action="store_true", help="skip the 3D part (renderings, meshes, .vtp)")
    g.add_argument("--size", type=int, nargs=2, default=(1200, 900), metavar=("W", "H"),
                   help="size of the tube rendering in pixels (1200 900)")
    g.add_argument("--color-by", choices=("phi", "r", "filament"), default="phi", help="tube colours (phi)")
    g.add_argument("--turntable", choices=("gif", "mp4"), help="also a turntable animation (mp4 needs imageio-ffmpeg)")
    g.add_argument("--mesh-format", choices=("stl", "ply", "obj", "glb"), default="stl",
                   help="format of meshes/filaments.* and meshes/surface.* (stl)")
    g.add_argument("--highlight", metavar="I,J,...", type=id_list,
                   help="filaments drawn in colour in the view along the axis (default: innermost, median, outermost)")



def model_overrides(args) -> dict:
    """The ModelParams fields given by the model options (the others come from --setup)."""
    given = {"R_0_mm": args.clamp_radius, "L_f_mm": args.filament_length, "d_0_mm": args.relaxed_diameter,
             "mu_MPa": args.shear_modulus, "nu": args.poisson, "F_1_N": args.load, "F_mu_N": args.friction,
             "R_B_mm": args.bundle_radius, "n_c": args.contacts}
    return {k: v for k, v in given.items() if v is not None}



def _model_options(parser, *, setup_default="xray") -> None:
    """The apparatus and material options shared by ``model`` and ``analyze``."""
    g = parser.add_argument_group("model parameters (defaults: the paper's; mm, N, MPa)")
    g.add_argument("--setup", choices=("bench", "xray"), default=setup_default,
                   help=f"apparatus: bench (R_0 = 25, L_f = 162) or xray (R_0 = 20, L_f = 110); ({setup_default})")
    g.add_argument("--clamp-radius", type=float, metavar="MM", help="clamp radius R_0 (from --setup)")
    g.add_argument("--filament-length", type=float, metavar="MM", help="relaxed filament length L_f (from --setup)")
    g.add_argument("--relaxed-diameter", type=float, metavar="MM", help="relaxed filament diameter d_0 (2.60)")
    g.add_argument("--shear-modulus", type=float, metavar="MPA", help="shear modulus mu (1.43)")
    g.add_argument("--poisson", type=float, metavar="NU", help="Poisson ratio (0.5)")
    g.add_argument("--load", type=float, metavar="N", help="load per filament F_1 (0.735)")
    g.add_argument("--friction", type=float, metavar="N", help="slider friction F_mu added while twisting (1)")
    g.add_argument("--bundle-radius", type=float, metavar="MM",
                   help="bundle radius R_B of the energy model (the paper's for n = 2, 4, 8, 16)")
    g.add_argument("--contacts", type=float, metavar="N_C",
                   help="contacts per cross-section n_c of the energy model (the paper's for n = 2, 4, 8, 16)")



def _phantom_parser(sub) -> None:
    p = sub.add_parser("phantom", help="generate a synthetic CT volume of twisted filaments with its truth",
                       description="Generate a phantom volume from the paper's geometry and write it as TIFF, "
                                   "with its ground truth beside it (<name>.truth.json, <name>.truth.csv).")
    p.add_argument("-o", "--output", required=True, metavar="OUT.tif", help="output TIFF")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.add_argument("--from-simulation", metavar="DIR",
                   help="render the state at --theta of a `ctbundle simulate` folder instead of drawing the paper's "
                        "geometry: the geometry comes from the simulation (leave its options out), the scanner "
                        "frame and degradation from the options below; a uint16 volume")
    g = p.add_argument_group("geometry (mm, degrees)")
    g.add_argument("--filaments", type=int, default=16, metavar="N", help="number of filaments n (16)")
    g.add_argument("--theta", type=float, default=720.0, metavar="DEG", help="applied twist theta (720)")
    g.add_argument("--diameter", type=float, default=2.5, metavar="MM", help="filament diameter d (2.5)")
    g.add_argument("--clamp-radius", type=float, default=20.0, metavar="MM", help="clamp radius R_0 (20)")
    g.add_argument("--filament-length", type=float, default=110.0, metavar="MM",
                   help="filament length L_0 between clamps (110)")
    g.add_argument("--length", type=float, metavar="MM", help="end-to-end length L (default: from L_0)")
    g.add_argument("--bundle-length", type=float, metavar="MM",
                   help="bundle length L_B (default: where bundle and fan-out inclinations agree)")
    g.add_argument("--theta-c", type=float, metavar="DEG", help="contact angle (default: exact geometric value)")
    g.add_argument("--packing", choices=("auto", "ring", "disordered"), default="auto",
                   help="bundle cross-section: ring for n <= 4 by default, else disordered")
    g.add_argument("--migration-amplitude", type=float, default=0.0, metavar="MM", help="radial migration (0)")
    g.add_argument("--fanout-bend", type=float, default=0.0, metavar="MM",
                   help="push each fan-out aside by up to MM at its middle: curved fan-outs (0)")
    g.add_argument("--compression", type=float, default=0.0, metavar="FRAC",
                   help="soft contacts: neighbours pressed up to FRAC of d into each other, the seam hidden (0)")
    g.add_argument("--migration-wavelength", type=float, default=20.0, metavar="MM",
                   help="wavelength of the migration along the axis (20)")
    s = p.add_argument_group("scanner frame")
    s.add_argument("--tilt", type=float, default=0.0, metavar="DEG", help="tilt of the twist axis against z")
    s.add_argument("--tilt-azimuth", type=float, default=0.0, metavar="DEG", help="direction of the tilt from +x")
    s.add_argument("--offset-mm", type=float, nargs=2, default=(0.0, 0.0), metavar=("Y", "X"),
                   help="offset of the twist axis from the image centre")
    s.add_argument("--voxel-size", default="0.23", metavar="MM", help="voxel size: one number or dz,dy,dx (0.23)")
    s.add_argument("--fov", type=float, nargs=2, metavar=("LOW", "HIGH"),
                   help="range along the axis in view, mm from the bundle centre (default: clamp to clamp)")
    s.add_argument("--roi", type=float, metavar="MM",
                   help="a scan of the bundle's middle: the image the bundle's outer radius plus d/2 plus MM about "
                        "the axis, the middle 80%% of L_B along it (default: not a region of interest)")
    s.add_argument("--clamp-thickness", type=float, default=0.0, metavar="MM",
                   help="show clamp discs this thick beyond each clamp plane (0: none)")
    s.add_argument("--crop-fraction", type=float, metavar="F",
                   help="shrink the image's half-widths by F (0.2-1): the fan-outs leave the image")
    d = p.add_argument_group("degradation")
    d.add_argument("--psf-sigma", type=float, default=0.1, metavar="MM", help="Gaussian blur (0.1; 0 for none)")
    d.add_argument("--cnr", type=float, default=8.0, help="contrast-to-noise ratio (8; 0 for no noise)")
    d.add_argument("--rings", type=float, default=0.0, metavar="FRAC",
                   help="ring artefacts, std as a fraction of the contrast (0)")
    d.add_argument("--fbp", action="store_true", help="simulate projections and filtered back-projection")
    d.add_argument("--angles", type=int, metavar="N", help="projections for --fbp")
    o = p.add_argument_group("output")
    o.add_argument("--out-dtype", choices=("uint8", "uint16", "float32"),
                   help="(uint8; uint16 with --from-simulation, the only one it writes)")
    o.add_argument("--no-compress", action="store_true", help="write uncompressed (memory-mappable) TIFF")
    o.add_argument("--seed", type=int, default=0, help="random seed (0); the same seed gives the same bytes")
    _progress_options(o)



def _track_parser(make, defined: dict | None = None):
    """The options of ``ctbundle track``: the volume's and the tracking's; ``make`` makes the parser (a
    subcommand's, or :func:`command_parser`'s own), ``defined`` records them."""
    defined = {} if defined is None else defined
    parser = make("track", parents=[_volume_options(defined), _tracking_options(defined)],
                  help="segment every slice and track every filament",
                  description="Segment every slice, split touching filaments, and track each filament "
                              "through z. Writes DIR/cross_sections.csv, DIR/tracks.csv, DIR/quality.csv, "
                              "DIR/slices.csv.")
    p = _Options(parser, defined)
    p.add_argument("--mode", choices=("auto", "bundle", "packing"), default="auto",
                   help="bundle: n filaments from clamp to clamp; packing: the fibres of a dense packing, "
                        "detected along the fibres and linked; auto (default) takes a packing where the "
                        "volume's median lies inside the fibres")
    return parser


def _analyze_parser(make, defined: dict | None = None):
    """The options of ``ctbundle analyze``: the volume's, the tracking's, the model's and the report's."""
    defined = {} if defined is None else defined
    parser = make("analyze", parents=[_volume_options(defined), _tracking_options(defined)],
                  help="track every filament and measure the bundle: the whole job",
                  description="Segment, track and measure: twist axis and tilt, bundle region and L_B, "
                              "R_g, R_min, R_max, inclinations and Eq. (2), fan-out inclinations, migration "
                              "and contacts. Writes DIR/summary.json, filaments.csv, tracks.csv, "
                              "cross_sections.csv, quality.csv, slices.csv, profiles.csv, contacts.csv.")
    p = _Options(parser, defined)
    p.add_argument("--allow-incomplete", action="store_true",
                   help="measure the bundle even when tracks end inside the image (flag tracks_incomplete); "
                        "without it analyze writes only the tracking tables and exits with status 1")
    cmp_ = p.add_argument_group("model comparison (optional)")
    cmp_.add_argument("--theta", type=float, metavar="DEG", help="applied twist theta: compare with the model")
    cmp_.add_argument("--theta-c", type=float, metavar="DEG", help="contact angle theta_c (default: the model's)")
    _model_options(p, setup_default="xray")
    _render_options(p)
    return parser


def _radiogram_parser(make, defined: dict | None = None):
    """The options of ``ctbundle radiogram``: the side image's."""
    defined = {} if defined is None else defined
    parser = make("radiogram", help="a side image: the hyperboloid before contact, L_B and R_B after",
                  description="Find the silhouette of the filaments in a radiogram (a 2D projection, rows "
                              "along the twist axis) and fit the hyperboloid's straight generators before "
                              "contact (waist, inclination, and with --clamp-radius theta and L) or the bundle "
                              "between its fan-outs after (L_B, R_B). Writes DIR/radiogram.json, "
                              "DIR/silhouette.csv and DIR/radiogram.png.")
    p = _Options(parser, defined)
    p.add_argument("radiogram", help="2D TIFF (pixel size from its ImageJ, OME or resolution tags) or .npy")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--filaments", type=int, required=True, metavar="N", help="number of filaments")
    p.add_argument("--diameter", type=float, required=True, metavar="MM", help="filament diameter")
    p.add_argument("--pixel-size", metavar="MM", help="pixel size in mm: one number or dz,dx; overrides the file's")
    p.add_argument("--clamp-radius", type=float, metavar="MM", help="clamp radius R_0: theta and L before contact")
    p.add_argument("--theta", type=float, metavar="DEG", help="applied twist, recorded with the results")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty output folder")
    return parser


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="ctbundle", description="Analyse X-ray CT volumes of twisted filament bundles.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    from . import __version__

    parser.add_argument("--version", action="version", version=f"ctbundle {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=_Parser)
    sub.add_parser("info", parents=[_volume_options()], help="describe a volume: shape, voxel size, intensities",
                   description="Print shape, dtype, voxel size, physical extent, intensity percentiles and "
                               "whether the volume is memory-mapped.")
    _phantom_parser(sub)

    _track_parser(sub.add_parser)
    _analyze_parser(sub.add_parser)

    ren = sub.add_parser("render", help="figures, renderings, meshes and report.html from saved analyze results",
                         description="Redraw the figures, the renderings, centrelines.vtp, the meshes and "
                                     "report.html of an analysis folder without re-running the analysis.")
    ren.add_argument("folder", metavar="DIR", help="output folder of ctbundle analyze")
    ren.add_argument("--volume", help="the scanned volume, for the segmented surface (default: the one analysed)")
    ren.add_argument("--no-surface", action="store_true", help="no segmented surface")
    ren.add_argument("--show", action="store_true", help="also open an interactive window (needs a display)")
    _render_options(ren)

    view = sub.add_parser("view", help="open napari on a results folder: volume, tracks, sections, labels",
                          description="Open napari with the layers of a track or analyze results folder: the "
                                      "volume, the label volume, the tracked sections (with their table's "
                                      "columns), the tracks (a trail per slice) and the flagged slices. Needs "
                                      "napari (pip install \"ctbundle[napari]\") and a display.")
    view.add_argument("folder", metavar="DIR", help="output folder of ctbundle track or analyze")
    view.add_argument("--volume", help="the scanned volume (default: the one the results name)")
    view.add_argument("--color-by", choices=("phi", "r", "filament"),
                      help="colour the tracks by inclination, radius (analyze results) or id (default: phi after "
                           "analyze, id after track)")

    _radiogram_parser(sub.add_parser)

    ser = sub.add_parser("series", help="analyse a series of scans in parallel (Dask): one table, the sweep figures",
                         description="Analyse every scan of MANIFEST (a CSV: path, filaments, theta_deg, optionally "
                                     "voxel_size_mm, clamp_radius_mm, label, kind (ct or radiogram) and any analyze "
                                     "option as a column) as `ctbundle analyze` (a radiogram: `ctbundle radiogram`) "
                                     "does, into DIR/scans/<label>/, in parallel on a local Dask "
                                     "cluster or an existing one; write DIR/series.csv, DIR/contact.csv, DIR/figures/ "
                                     "and DIR/series.html. Scans whose results and inputs are unchanged are not redone.")
    ser.add_argument("manifest", nargs="?", help="the manifest CSV (not with --redraw)")
    ser.add_argument("--out", required=True, metavar="DIR", help="series folder")
    where = ser.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, metavar="N", help="local worker processes (default: one per core)")
    where.add_argument("--scheduler", metavar="ADDRESS", help="submit to an existing Dask cluster, tcp://host:8786")
    ser.add_argument("--force", action="store_true", help="analyse every scan again")
    ser.add_argument("--redraw", action="store_true", help="only redraw the figures and series.html of DIR")
    _progress_options(ser, "over scans")

    mod = sub.add_parser("model", help="the paper's model along theta: length, torque, energies, theta_c",
                         description="Print (and with --out write, with --plot draw) the elastogeometric model "
                                     "along theta: equilibrium length L/L_0, contraction, torque (energy "
                                     "derivative and Eq. 4) and the stretching, twisting, bending and contact "
                                     "energies, with the pre-stretch and the contact angle theta_c.")
    mod.add_argument("--filaments", type=int, metavar="N", help="number of filaments n (not with --simulation)")
    mod.add_argument("--simulation", metavar="DIR",
                     help="a `ctbundle simulate` folder: its L, torque, theta_c and L_B beside the model (Eq. (5), "
                          "Eq. (4), Eq. (4) with the clamps' bending layers, the exact contact angle and Eq. (1), "
                          "the energy model) at its apparatus and its own pre-stretched length")
    mod.add_argument("--theta", default="0:1800:10", metavar="START:STOP:STEP",
                     help="twist angles in degrees, STOP included, or a list A,B,C (0:1800:10)")
    mod.add_argument("--out", metavar="CSV", help="write the whole table")
    mod.add_argument("--plot", metavar="FILE", help="draw L/L_0, torque and energies against theta (PNG, PDF, SVG)")
    _model_options(mod, setup_default="bench")

    sim = sub.add_parser("simulate", help="twist n Cosserat rods between the clamps (PyElastica): one state per angle",
                         description="Simulate the apparatus: n elastic rods clamped on circles of radius R_0, one "
                                     "clamp turned quasi-statically through the angles asked for while the other "
                                     "slides along the axis under the load, with contact between every pair. Each "
                                     "state is held until at rest and written to DIR (simulation.csv: theta, "
                                     "torque, L, L_B, R_B, R_g, contacts, energies; centrelines/theta_<deg>.csv; a "
                                     "checkpoint: running again goes on where it stopped).")
    sim.add_argument("--filaments", type=int, required=True, metavar="N", help="number of filaments n")
    sim.add_argument("--theta", required=True, metavar="START:STOP:STEP",
                     help="twist angles in degrees, STOP included, or a list A,B,C")
    sim.add_argument("--out", required=True, metavar="DIR", help="simulation folder")
    g = sim.add_argument_group("apparatus (defaults: the paper's optical apparatus; mm, N, MPa)")
    g.add_argument("--setup", choices=("bench", "xray"), default="bench",
                   help="apparatus: bench (R_0 = 25, L_f = 162) or xray (R_0 = 20, L_f = 110); (bench)")
    g.add_argument("--clamp-radius", type=float, metavar="MM", help="clamp radius R_0 (from --setup)")
    g.add_argument("--filament-length", type=float, metavar="MM", help="relaxed filament length L_f (from --setup)")
    g.add_argument("--diameter", type=float, metavar="MM", help="relaxed filament diameter d_0 (2.60)")
    g.add_argument("--shear-modulus", type=float, metavar="MPA", help="shear modulus mu (1.43)")
    g.add_argument("--poisson", type=float, metavar="NU", help="Poisson ratio, sets E = 2 mu (1 + nu) (0.5)")
    g.add_argument("--load", type=float, metavar="N", help="load per filament F_1 (0.735)")
    g.add_argument("--friction", type=float, default=0.0, metavar="N",
                   help="slider friction F_mu added to the load n F_1, as the model adds it (0: a simulation has "
                        "no sliders)")
    n = sim.add_argument_group("numerics")
    n.add_argument("--elements", type=int, default=80, metavar="K",
                   help="elements per filament (80: 2 mm, 0.8 d, at L_f = 162 mm)")
    n.add_argument("--turn-rate", type=float, default=45.0, metavar="DEG_PER_S",
                   help="how fast the clamp turns in simulated time (45; the states at rest do not depend on it)")
    _progress_options(sim, "over angles")

    val = sub.add_parser("validate", help="track phantoms over a grid and score them against their truth",
                         description="Generate phantoms over the validation grid (n, theta, contrast-to-noise, "
                                     "tilt, migration, rings), track them, and print recall, RMS error, identity "
                                     "purity, switches and complete tracks per case.")
    val.add_argument("--quick", action="store_true", help="12 representative cases instead of all 256")
    val.add_argument("--cases", metavar="I,J,...", help="rerun these cases of the whole grid (numbers as in "
                                                        "the 'case' column), with the same phantoms")
    val.add_argument("--random", type=int, metavar="K", help="K cases drawn at random from wide ranges of every "
                     "parameter, from both phantom generators (see ctbundle.validation.RANDOM_RANGES)")
    val.add_argument("--no-soft-contacts", action="store_true", help="with --random: draw neither soft contacts "
                     "nor scans of the bundle's middle (the random set before 2026-12-21)")
    val.add_argument("--tight", action="store_true", help="the tight-bundle set (n = 8, 16, 24 at 720-1800 deg)")
    val.add_argument("--roi", action="store_true", help="scans of the bundle's middle: n = 4-32 at 720-1800 deg, "
                     "the image just wider than the bundle, soft contacts 0 or 5%% of d")
    val.add_argument("--simulated", nargs="+", metavar="DIR", help="render the states at rest of these `ctbundle "
                     "simulate` folders (at --states), track and measure them, and score them against the "
                     "simulation's own numbers")
    val.add_argument("--states", default="360,720,1080", metavar="A,B,...",
                     help="with --simulated: the twist angles of the states to take (360,720,1080)")
    val.add_argument("--cnr", type=float, default=8.0, help="with --simulated: the scans' contrast-to-noise ratio (8)")
    val.add_argument("--packing", type=int, metavar="K", help="K dense fibre packings drawn at random (see "
                     "ctbundle.validation.PACKING_RANGES), tracked as a packing")
    val.add_argument("--out", metavar="CSV", help="write the table")
    val.add_argument("--seed", type=int, default=0)
    val.add_argument("--workers", type=int)
    val.add_argument("--processes", type=int, default=1, metavar="N",
                     help="run the phantom cases in N processes (the same table; not for --packing)")
    _progress_options(val)
    return parser


def _standalone(name, help=None, **kwargs):
    """The parser of one command alone (``ctbundle <name>``), as :func:`build_parser` makes it a subcommand."""
    return _Parser(prog=f"ctbundle {name}", **kwargs)


_BUILDERS = {"track": _track_parser, "analyze": _analyze_parser, "radiogram": _radiogram_parser}


def command_parser(command: str, defined: dict | None = None) -> argparse.ArgumentParser:
    """The parser of ``ctbundle <command>`` alone (track, analyze or radiogram); ``defined`` receives its
    options' definitions (see :func:`option_columns`)."""
    if command not in _BUILDERS:
        raise ValueError(f"command {command!r}: give one of {', '.join(_BUILDERS)}")
    return _BUILDERS[command](_standalone, defined)


def option_columns(command: str = "analyze") -> dict:
    """The options of ``ctbundle <command>``: dest -> (the flag, whether it takes a value, nargs), as defined."""
    defined: dict = {}
    command_parser(command, defined)
    return dict(defined)


def parse(command: str, argv) -> argparse.Namespace:
    """``argv`` (the volume first) read as ``ctbundle <command>`` reads it, the progress bar resolved: a
    ValueError with argparse's message instead of an exit."""
    parser = command_parser(command)

    def error(message):
        raise ValueError(message)

    parser.error = error
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            args = parser.parse_args([str(a) for a in argv])
    except SystemExit:  # --help or --version among the arguments
        raise ValueError("the options ask for help, not an analysis") from None
    args.command = command
    resolve_progress(args)
    return args
