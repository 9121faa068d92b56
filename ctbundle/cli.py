"""The ``ctbundle`` command line.

Every subcommand turns user errors (``ValueError``, ``TypeError``, ``OSError``)
into one line on stderr and exit status 2; ``--debug`` shows the traceback
instead. Warnings are printed as one line each.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from ._validation import FIGURE_SUFFIXES, check_output_file

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line, as ctbundle's own (argparse prints the usage first)."""

    def error(self, message):
        self.exit(2, f"ctbundle: error: {self.prog}: {message} (see {self.prog} --help)\n")


def _volume_options() -> argparse.ArgumentParser:
    """Options shared by every command that opens a volume."""
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("volume", help="TIFF file, folder or glob of slice TIFFs, .npy, raw file or Zarr store")
    p.add_argument("--voxel-size", metavar="MM",
                   help="voxel size in mm: one number, or dz,dy,dx; overrides the file's metadata")
    raw = p.add_argument_group("raw binary files")
    raw.add_argument("--shape", nargs=3, type=int, metavar=("Z", "Y", "X"), help="shape of a raw file")
    raw.add_argument("--dtype", help="sample type of a raw file, e.g. uint16 or float32")
    raw.add_argument("--byteorder", choices=("little", "big"), default="little", help="byte order of a raw file")
    raw.add_argument("--offset", type=int, default=0, metavar="BYTES", help="header bytes to skip in a raw file")
    p.add_argument("--key", help="array inside a Zarr group")
    return p


def _progress_options(p, what: str = "") -> None:
    """``--progress`` and ``--quiet``: a progress bar is shown by default when stderr is a terminal."""
    p.add_argument("--progress", action="store_true", default=None,
                   help=f"show a progress bar{' ' + what if what else ''} (the default on a terminal)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _resolve_progress(args) -> None:
    """``args.progress``: asked for, or by default on a terminal, unless ``--quiet``."""
    if hasattr(args, "progress"):
        args.progress = not getattr(args, "quiet", False) and (bool(args.progress) or sys.stderr.isatty())


def _tracking_options() -> argparse.ArgumentParser:
    """Options of the commands that track (track, analyze)."""
    p = argparse.ArgumentParser(add_help=False)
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
    return p


def _labels_writer(args, vol, tracking) -> dict:
    """``{"labels.zarr": writer}`` (or ``labels.tif``) when ``--labels`` was given, for the output folder."""
    if not args.labels:
        return {}
    from .labels import write_labels

    def write(path):
        write_labels(path, vol.data, tracking.tracks, tracking.plan, vol.voxel_size_mm, progress=args.progress)

    return {f"labels.{args.labels_format}": write}


def _tracking_kwargs(args) -> dict:
    """The keyword arguments of ``track_volume`` from the options of :func:`_tracking_options`."""
    return dict(n_filaments=args.filaments, diameter_mm=args.diameter, threshold=args.threshold,
                denoise=args.denoise, sigma_px=args.sigma, workers=args.workers, progress=args.progress)


def _open(args):
    from .io import read_volume

    return read_volume(args.volume, voxel_size=args.voxel_size, shape=args.shape, dtype=args.dtype,
                       byteorder=args.byteorder, offset=args.offset, key=args.key)


def _cmd_info(args) -> int:
    _print_lines(_open(args).describe())
    return 0


def _cmd_phantom(args) -> int:
    from .io import write_volume
    from .phantom import PhantomParams, make_phantom

    out = check_output_file("--output", args.output, (".tif", ".tiff"))
    if out.exists() and not args.force:
        raise ValueError(f"{out}: exists already; use --force to overwrite")
    params = PhantomParams(
        n_filaments=args.filaments, theta_deg=args.theta, diameter_mm=args.diameter,
        clamp_radius_mm=args.clamp_radius, filament_length_mm=args.filament_length, length_mm=args.length,
        bundle_length_mm=args.bundle_length, theta_c_deg=args.theta_c, packing=args.packing,
        migration_amplitude_mm=args.migration_amplitude, migration_wavelength_mm=args.migration_wavelength,
        fanout_bend_mm=args.fanout_bend, compression=args.compression, roi_margin_mm=args.roi,
        tilt_deg=args.tilt, tilt_azimuth_deg=args.tilt_azimuth, offset_mm=tuple(args.offset_mm),
        voxel_size_mm=args.voxel_size, fov_mm=None if args.fov is None else tuple(args.fov),
        clamp_thickness_mm=args.clamp_thickness, crop_fraction=args.crop_fraction, psf_sigma_mm=args.psf_sigma or None,
        cnr=None if args.cnr == 0 else args.cnr, ring_amplitude=args.rings, fbp=args.fbp,
        n_angles=args.angles, dtype=args.out_dtype)
    start = time.perf_counter()
    volume, truth = make_phantom(params, rng=args.seed, progress=args.progress)
    elapsed = time.perf_counter() - start
    write_volume(out, volume, truth.voxel_size_mm, compression=None if args.no_compress else "zlib")
    try:
        json_path, csv_path = truth.save(out)
    except BaseException:
        out.unlink(missing_ok=True)
        raise
    nz, ny, nx = truth.shape
    print(f"phantom      {out} (z={nz} y={ny} x={nx}, {truth.voxel_size_mm[0]:.4g} mm voxels, "
          f"{elapsed:.1f} s)")
    print(f"truth        {json_path.name}, {csv_path.name}")
    _print_lines(truth.describe())
    return 0


def _print_lines(lines) -> None:
    from ._describe import as_text

    print(as_text(lines))


def _tracking_summary(result, vol, elapsed) -> None:
    _print_lines(result.describe(source=str(vol.path), n_slices=vol.shape[0], elapsed_s=elapsed))


@contextlib.contextmanager
def _about(path):
    """What the tracking or the measurement finds wrong with a volume (or a radiogram), said of its file."""
    from .analyze import IncompleteTracking

    try:
        yield
    except ValueError as exc:
        if isinstance(exc, IncompleteTracking) or str(path) in str(exc):
            raise
        raise ValueError(f"{path}: {exc}") from None


def _run_record(args, vol) -> dict:
    """The volume and the options of a run, for its JSON summary."""
    skip = ("func", "debug", "volume", "implausible")
    return {"volume": str(vol.path), "options": {k: v for k, v in vars(args).items() if k not in skip and v is not None}}


def _input_notes(args, vol) -> dict:
    """What reading the volume and checking the options found, for the results (``input_warnings``,
    ``input_flags`` of :func:`ctbundle.analyze.write_results`)."""
    return {"input_warnings": list(vol.warnings) + list(args.implausible),
            "input_flags": list(vol.flags) + (["implausible_input"] if args.implausible else [])}


def _cmd_track(args) -> int:
    from .analyze import check_output, output_lock, write_tracking
    from .track import track_volume

    out = check_output(args.out, args.force)  # before the work, not after
    with output_lock(out):
        vol = _open(args)
        start = time.perf_counter()
        with _about(vol.path):
            result = track_volume(vol.data, vol.voxel_size_mm, mode=args.mode, **_tracking_kwargs(args))
        elapsed = time.perf_counter() - start
        inputs = _input_notes(args, vol)
        write_tracking(result, out, force=args.force, run=_run_record(args, vol), voxel_size_mm=vol.voxel_size_mm,
                       extra=_labels_writer(args, vol, result), **inputs)
    _tracking_summary(result, vol, elapsed)
    flags = list(dict.fromkeys(inputs["input_flags"] + list(result.flags)))
    if flags:
        print(f"flags        {', '.join(flags)}")
    print(f"wrote        {out}/tracking.json, cross_sections.csv, tracks.csv, quality.csv, slices.csv, "
          f"worst_slice.npz{', labels.' + args.labels_format if args.labels else ''}")
    return 0


def _cmd_analyze(args) -> int:
    from .analyze import check_output, output_lock

    if args.filaments is not None and args.filaments < 2:
        raise ValueError(f"--filaments {args.filaments}: a bundle needs at least two filaments "
                         f"(`ctbundle track` follows a single one)")
    out = check_output(args.out, args.force)  # before the work, not after
    _check_render_options(args)
    with output_lock(out):
        return _analyze(args, out)


def _analyze(args, out: Path) -> int:
    from .analyze import IncompleteTracking, analyze_volume, write_results, write_tracking

    vol = _open(args)
    start = time.perf_counter()
    try:
        with _about(vol.path):
            result = analyze_volume(vol.data, vol.voxel_size_mm, theta_deg=args.theta, theta_c_deg=args.theta_c,
                                    clamp_radius_mm=args.clamp_radius, setup=args.setup,
                                    model_options=_model_overrides(args), allow_incomplete=args.allow_incomplete,
                                    **_tracking_kwargs(args))
    except IncompleteTracking as exc:  # the tracks are still worth looking at: written as `track` writes them
        write_tracking(exc.tracking, out, force=args.force, run=_run_record(args, vol),
                       voxel_size_mm=vol.voxel_size_mm, **_input_notes(args, vol))
        _tracking_summary(exc.tracking, vol, time.perf_counter() - start)
        print(f"wrote        {out}/tracking.json, cross_sections.csv, tracks.csv, quality.csv, slices.csv, "
              f"worst_slice.npz (tracking only)")
        print(f"ctbundle: {exc}", file=sys.stderr)
        return 1
    elapsed = time.perf_counter() - start
    run = _run_record(args, vol)
    _tracking_summary(result.tracking, vol, elapsed)
    _print_lines(result.bundle.describe())
    _print_comparison(result.model)
    inputs = _input_notes(args, vol)
    flags = list(dict.fromkeys(inputs["input_flags"] + list(result.flags)))
    if flags:
        print(f"flags        {', '.join(flags)}")

    def finish(folder):  # figures, renderings and report drawn in the temporary folder, before it moves into place
        fallbacks = _report(folder, args, volume=vol.data, parameters={"volume": str(vol.path), **run["options"]},
                            name=out.name)
        if fallbacks:
            _add_to_summary(folder / "summary.json", fallbacks, "render_failed")

    write_results(result, out, force=args.force, run=run, finish=finish,
                  extra=_labels_writer(args, vol, result.tracking), **inputs)
    print(f"wrote        {out}/summary.json, filaments.csv, tracks.csv, cross_sections.csv, quality.csv, "
          f"slices.csv, worst_slice.npz, profiles.csv, contacts.csv, figures, renderings and report.html")
    return 0


def _add_to_summary(path: Path, messages: list, flag: str) -> None:
    """``messages`` and ``flag`` added to the warnings and flags of ``summary.json`` at ``path``."""
    import json

    from . import _json

    summary = json.loads(path.read_text())
    summary["warnings"] = list(summary.get("warnings") or []) + list(messages)
    summary["flags"] = list(dict.fromkeys(list(summary.get("flags") or []) + [flag]))
    path.write_text(_json.dumps(summary, indent=2) + "\n")


def _cmd_radiogram(args) -> int:
    from .analyze import check_output, output_lock

    out = check_output(args.out, args.force)
    with output_lock(out):
        return _radiogram(args, out)


def _radiogram(args, out: Path) -> int:
    from .radiogram import measure_radiogram, read_radiogram, write_results

    rad = read_radiogram(args.radiogram, pixel_size=args.pixel_size)
    with _about(rad.path):  # what the image does not show: said of the file
        m = measure_radiogram(rad, n_filaments=args.filaments, diameter_mm=args.diameter,
                              clamp_radius_mm=args.clamp_radius)
    inputs = {"radiogram": rad.path, "pixel_size_mm": list(rad.pixel_size_mm),
              "pixel_size_source": rad.pixel_size_source, "theta_deg": args.theta,
              "clamp_radius_mm": args.clamp_radius}
    write_results(m, out, force=args.force, inputs=inputs, image=rad.data)
    dz, dx = rad.pixel_size_mm
    print(f"radiogram    {rad.path}: {rad.data.shape[0]} x {rad.data.shape[1]} px of {dz:g} x {dx:g} mm "
          f"({rad.pixel_size_source}); filaments {'brighter' if m.polarity > 0 else 'darker'} than the background")
    _print_lines(m.describe(clamp_radius_mm=args.clamp_radius))
    if m.flags:
        print(f"flags        {', '.join(m.flags)}")
    print(f"wrote        {out}/radiogram.json, silhouette.csv, radiogram.png")
    return 0


def _check_render_options(args) -> None:
    """Refuse render options that would fail only after the analysis."""
    if min(args.size) < 16:
        raise ValueError(f"--size {args.size[0]} {args.size[1]}: give the image width and height in pixels, >= 16")
    n = getattr(args, "filaments", None)
    if args.highlight and n and not all(0 <= k < n for k in args.highlight):
        raise ValueError(f"--highlight {','.join(map(str, args.highlight))}: with --filaments {n} the filaments "
                         f"are numbered 0-{n - 1}")
    if args.turntable == "mp4":
        from .render import require_ffmpeg

        require_ffmpeg()


def _report(out, args, *, volume, parameters, name: str | None = None) -> list[str]:
    """Figures, renderings, meshes and report.html in ``out``; the 3D part falls back to none if VTK fails.
    Returns the warnings of such a fallback (also issued)."""
    from .report import render_results

    start = time.perf_counter()
    kw = dict(volume=volume, size=tuple(args.size), turntable=args.turntable, mesh_format=args.mesh_format,
              color_by=args.color_by, highlight=args.highlight, parameters=parameters, name=name)
    fallbacks = []
    try:
        done = render_results(out, render_3d=not args.no_render, **kw)
    except (RuntimeError, OSError, ImportError) as exc:
        if args.no_render:
            raise
        fallbacks.append(f"3D rendering failed ({exc}); the report has no renderings")
        warnings.warn(fallbacks[-1], stacklevel=2)
        done = render_results(out, render_3d=False, **kw)
    made = [f"figures/ ({len(done['figures'])})"] + [f"renders/{n}" for n in done["renders"]]
    made += [str(Path(f).relative_to(out)) for f in done["files"]]
    print(f"report       {', '.join(made)} in {time.perf_counter() - start:.1f} s")
    return fallbacks


def _id_list(text: str) -> list[int]:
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
    g.add_argument("--highlight", metavar="I,J,...", type=_id_list,
                   help="filaments drawn in colour in the view along the axis (default: innermost, median, outermost)")


def _cmd_render(args) -> int:
    from .io import read_volume
    from .report import load_results

    _check_render_options(args)
    saved = load_results(args.folder)   # fails early, naming what is missing
    volume = None
    if not (args.no_surface or args.no_render):
        path = args.volume or saved.summary.get("run", {}).get("volume")
        if path and Path(path).exists():
            volume = read_volume(path, voxel_size=saved.summary["voxel_size_mm"]).data
        elif args.volume:
            raise ValueError(f"--volume {args.volume}: no such file or folder")
        else:
            print("surface      skipped: the scanned volume is not at hand (give --volume)")
    if args.show:
        from .render import require_display

        require_display()
    _report(Path(args.folder), args, volume=volume, parameters=saved.summary.get("run", {}).get("options"))
    if args.show:
        from .render import show_tubes

        show_tubes(saved.tracks, tuple(saved.summary["voxel_size_mm"]), float(saved.summary["diameter_mm"]),
                   color_by=args.color_by)
    return 0


def _cmd_view(args) -> int:
    import os

    from .viewer import results_layers

    color_by = {"phi": "phi_deg", "r": "r_mm", "filament": "filament", None: None}[args.color_by]
    layers = results_layers(args.folder, volume=args.volume, color_by=color_by)  # a bad folder: one line, first
    try:
        import napari

        from .napari_plugin import open_viewer  # needs a Qt binding
    except ImportError as exc:
        raise ValueError(f'ctbundle view needs napari and a Qt binding ({exc}): pip install "ctbundle[napari]"') \
            from None
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ValueError("ctbundle view needs a display (no DISPLAY or WAYLAND_DISPLAY); on a headless machine "
                         "run it under xvfb-run, or open the folder in napari on your desktop")

    open_viewer(args.folder, layers=layers)
    napari.run()
    return 0


def _print_comparison(comparison) -> None:
    from .model_comparison import MODEL_SKIPPED

    if comparison is None:
        print(f"model        skipped: {MODEL_SKIPPED}")
        return
    _print_lines(comparison.describe())


def _cmd_validate(args) -> int:
    import pandas as pd

    from .validate import grid_verdicts, run_validation, validation_grid

    if args.processes < 1:
        raise ValueError(f"--processes {args.processes}: give the number of processes to run the cases in (1 or more)")
    if args.out:
        check_output_file("--out", args.out, (".csv",))
    if args.packing is not None:
        return _validate_packings(args)
    if args.random is not None or args.tight or args.roi:
        return _validate_phantom_cases(args)
    indices = None
    if args.cases:
        grid = validation_grid()
        try:
            indices = [int(v) for v in args.cases.split(",")]
            cases = [grid[i] for i in indices]
        except (ValueError, IndexError):
            raise ValueError(f"--cases {args.cases!r}: give case numbers 0-{len(grid) - 1} of the whole grid, "
                             f"separated by commas") from None
    else:
        cases = validation_grid(quick=args.quick)
    table = run_validation(cases, seed=args.seed, workers=args.workers, progress=args.progress, indices=indices,
                           processes=args.processes)
    cols = ["case", "n_filaments", "theta_deg", "cnr", "tilt_deg", "migration", "rings", "recall", "rms_px", "purity",
            "switches", "complete", "flags"]
    with pd.option_context("display.width", 200, "display.max_rows", 1000, "display.max_colwidth", 40):
        print(table[[c for c in cols if c in table]].round(3).to_string(index=False))
    for line in grid_verdicts(table):
        print(line)
    if args.out:
        table.to_csv(args.out, index=False, float_format="%.4f")
        print(f"wrote        {args.out}")
    return 0


def _validate_phantom_cases(args) -> int:
    """``validate --random K`` / ``--tight`` / ``--roi``: cases from both generators, judged by their CNR band."""
    from .validate import BAND_TARGETS, random_cases, roi_cases, run_phantom_cases, tight_cases

    if args.random is not None and args.random < 1:
        raise ValueError(f"--random {args.random}: give the number of cases to draw (1 or more)")
    cases = tight_cases() if args.tight else roi_cases() if args.roi else \
        random_cases(args.random, seed=args.seed, soft_contacts=not args.no_soft_contacts)
    table = run_phantom_cases(cases, seed=args.seed, workers=args.workers, progress=args.progress,
                              processes=args.processes)
    cols = ["case", "generator", "n_filaments", "theta_deg", "twist_deg", "cnr", "tilt_deg", "migration_amplitude_mm",
            "crop_fraction", "compression", "recall", "rms_px", "switches", "complete", "meets", "flags"]
    bands = _band_lines(table, BAND_TARGETS, 6, {"high": ">= 6", "low": "3-6"}, "all tracks complete")
    return _print_cases(table, cols, bands, args.out)


def _band_lines(table, targets, split, labels, also) -> list[str]:
    """One line per contrast band of ``targets`` ("high": cnr >= ``split``, "low": below it): how many of
    its cases meet the band's targets, named by ``labels``; ``also`` (formatted with the target) ends the line."""
    lines = []
    for band, target in targets.items():
        part = table[(table.cnr >= split) == (band == "high")]
        if len(part):
            lines.append(f"cnr {labels[band]}: {int(part.meets.sum())} of {len(part)} cases meet recall >= "
                         f"{target['recall']}, RMS <= {target['rms_px']} px, 0 switches, {also.format(**target)}")
    return lines


def _print_cases(table, cols, bands, out) -> int:
    """A validation table (the columns ``cols``), one line per contrast band, the misses and whether each
    raised a failure flag; the table written to ``out`` when given."""
    import pandas as pd

    with pd.option_context("display.width", 250, "display.max_rows", 1000, "display.max_colwidth", 60):
        print(table[[c for c in cols if c in table]].round(3).to_string(index=False))
    for line in bands:
        print(line)
    missed = table[~table.meets.astype(bool)]
    silent = missed[~missed.flagged.astype(bool)]
    which = f" (cases {', '.join(str(int(c)) for c in silent.case)})" if len(silent) else ""
    print(f"missed       {len(missed)} of {len(table)}; {len(missed) - len(silent)} of them raised a failure flag, "
          f"{len(silent)} silently{which}")
    if out:
        table.to_csv(out, index=False, float_format="%.4f")
        print(f"wrote        {out}")
    return 0


def _validate_packings(args) -> int:
    """``validate --packing K``: dense fibre packings drawn at random, judged by their CNR band."""
    from .validate import PACKING_TARGETS, run_packing_cases

    if args.packing < 1:
        raise ValueError(f"--packing {args.packing}: give the number of cases to draw (1 or more)")
    table = run_packing_cases(args.packing, seed=args.seed, progress=args.progress)
    cols = ["case", "shape", "diameter_px", "diameter_found_px", "cnr", "tilt_deg", "gap", "recall", "rms_px",
            "switches", "n_inside", "inside", "residual", "meets", "flags"]
    bands = _band_lines(table, PACKING_TARGETS, 3, {"high": ">= 3", "low": "2-3"},
                        "{inside:.0%} of the fibres inside followed end to end")
    return _print_cases(table, cols, bands, args.out)


def _cmd_series(args) -> int:
    from .series import draw_series, run_series

    out = Path(args.out)
    if args.redraw:
        if args.manifest:
            raise ValueError("--redraw redraws DIR from its saved results: give no manifest")
        if not (out / "series.csv").is_file():
            raise ValueError(f"{out}: no series.csv here; run `ctbundle series MANIFEST --out {out}` first")
        written = draw_series(out)
        print(f"wrote        {', '.join(str(p.relative_to(out)) for p in written)} in {out}")
        return 0
    if not args.manifest:
        raise ValueError("give the manifest CSV (or --redraw DIR)")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers {args.workers}: give at least 1 worker")
    if out.exists() and any(out.iterdir()) and not (out / "scans").is_dir() and not args.force:
        raise ValueError(f"{out}: exists, is not empty and holds no series; choose another --out or use --force")
    client = None
    if args.scheduler:
        from dask.distributed import Client

        client = Client(args.scheduler, timeout="10s")
    start = time.perf_counter()
    try:
        table = run_series(args.manifest, out, client=client, workers=args.workers, force=args.force,
                           progress=args.progress)
    finally:
        if client is not None:
            client.close()
    written = draw_series(out)
    bad = table[table.status != "done"]
    print(f"series       {len(table) - len(bad)} of {len(table)} scans analysed in {time.perf_counter() - start:.1f} s "
          f"({out}/scans/)")
    for row in bad.itertuples():
        print(f"  {row.label}: {row.status}: {row.error or 'no results'} (log: {out}/logs/{row.label}.log)")
    print(f"wrote        {out}/series.csv, contact.csv, {', '.join(str(p.relative_to(out)) for p in written)}")
    return 1 if len(bad) else 0


def _theta_range(text: str) -> np.ndarray:
    """``START:STOP:STEP`` (STOP included) or ``A,B,C`` in degrees."""
    try:
        if ":" in text:
            start, stop, step = (float(v) for v in text.split(":"))
            if not all(np.isfinite([start, stop, step])) or step <= 0 or stop < start:
                raise ValueError
            if (stop - start) / step > 100_000:
                raise ValueError(f"--theta {text!r}: {int((stop - start) / step) + 1} angles; give at most 100000 "
                                 f"(a larger STEP)")
            values = np.arange(start, stop + step / 2, step)
        else:
            values = np.array([float(v) for v in text.split(",")])
    except ValueError as exc:
        if str(exc).startswith("--theta"):
            raise
        raise ValueError(f"--theta {text!r}: give START:STOP:STEP in degrees (STEP > 0), e.g. 0:1800:10, "
                         f"or a list such as 90,180,720") from None
    if not np.all(np.isfinite(values)) or np.any(values < 0):
        raise ValueError(f"--theta {text!r}: angles must be finite and >= 0 degrees")
    if np.any(values > 36000):
        raise ValueError(f"--theta {text!r}: angles beyond 36000 degrees (100 turns) are outside the model's range")
    return values


def _model_overrides(args) -> dict:
    """The ModelParams fields given by the model options (the others come from --setup)."""
    given = {"R_0_mm": args.clamp_radius, "L_f_mm": args.filament_length, "d_0_mm": args.relaxed_diameter,
             "mu_MPa": args.shear_modulus, "nu": args.poisson, "F_1_N": args.load, "F_mu_N": args.friction,
             "R_B_mm": args.bundle_radius, "n_c": args.contacts}
    return {k: v for k, v in given.items() if v is not None}


def _cmd_model(args) -> int:
    from . import model

    if args.out:
        check_output_file("--out", args.out, (".csv",))
    if args.plot:
        check_output_file("--plot", args.plot, FIGURE_SUFFIXES)
    p = model.ModelParams.setup(args.setup, args.filaments, **_model_overrides(args))
    theta_deg = _theta_range(args.theta)
    table = model.model_table(p, np.radians(theta_deg))
    peak_theta, peak_M = model.torque_peak(p.load_N, p.R_0_mm, p.L_0_mm)
    nh = model.prestretch_neo_hookean(p.F_1_N, p.L_f_mm, p.d_0_mm, p.mu_MPa)
    print(f"apparatus    {args.setup}: n = {p.n}, R_0 = {p.R_0_mm:g} mm, L_f = {p.L_f_mm:g} mm, d_0 = {p.d_0_mm:g} mm, "
          f"mu = {p.mu_MPa:g} MPa, nu = {p.nu:g}, F_1 = {p.F_1_N:g} N, F_mu = {p.F_mu_N:g} N")
    print(f"pre-stretch  Delta L = {p.delta_L_mm:.2f} mm (neo-Hookean {nh:.2f} mm), L_0 = {p.L_0_mm:.2f} mm, "
          f"d = {p.d_mm:.3f} mm")
    print(f"contact      theta_c = {np.degrees(p.theta_c(exact=False)):.1f} deg (Eq. 1), "
          f"{np.degrees(p.theta_c()):.1f} deg (exact, straight filaments), "
          f"{np.degrees(p.theta_c_energy()):.1f} deg (energy model, R_B = {p.bundle_radius():g} mm)")
    theta_c, at_contact = model.torque_at_contact(p)
    print(f"torque peak  {peak_M:.2f} N mm at {np.degrees(peak_theta):.1f} deg (Eq. 4); at contact "
          f"{at_contact:.2f} N mm (Eq. 6, theta_c = {np.degrees(theta_c):.1f} deg)")
    cols = ["theta_deg", "regime", "L_mm", "L_over_L0", "epsilon_L", "M_Nmm", "M_eq4_Nmm", "E_s_mJ", "E_t_mJ",
            "E_b_mJ", "E_c_mJ", "E_el_mJ"]
    import pandas as pd

    with pd.option_context("display.width", 200, "display.max_rows", 10000):
        print(table[cols].round(4).to_string(index=False))
    if args.out:
        table.to_csv(args.out, index=False, float_format="%.6g")
        print(f"wrote        {args.out}")
    if args.plot:
        from .figures import plot_model

        plot_model(table, p, args.plot)
        print(f"wrote        {args.plot}")
    return 0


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
    o.add_argument("--out-dtype", choices=("uint8", "uint16", "float32"), default="uint8", help="(uint8)")
    o.add_argument("--no-compress", action="store_true", help="write uncompressed (memory-mappable) TIFF")
    o.add_argument("--seed", type=int, default=0, help="random seed (0); the same seed gives the same bytes")
    _progress_options(o)
    p.set_defaults(func=_cmd_phantom)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="ctbundle", description="Analyse X-ray CT volumes of twisted filament bundles.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    from . import __version__

    parser.add_argument("--version", action="version", version=f"ctbundle {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=_Parser)
    info = sub.add_parser("info", parents=[_volume_options()], help="describe a volume: shape, voxel size, intensities",
                          description="Print shape, dtype, voxel size, physical extent, intensity percentiles and "
                                      "whether the volume is memory-mapped.")
    info.set_defaults(func=_cmd_info)
    _phantom_parser(sub)

    track = sub.add_parser("track", parents=[_volume_options(), _tracking_options()],
                           help="segment every slice and track every filament",
                           description="Segment every slice, split touching filaments, and track each filament "
                                       "through z. Writes DIR/cross_sections.csv, DIR/tracks.csv, DIR/quality.csv, "
                                       "DIR/slices.csv.")
    track.add_argument("--mode", choices=("auto", "bundle", "packing"), default="auto",
                       help="bundle: n filaments from clamp to clamp; packing: the fibres of a dense packing, "
                            "detected along the fibres and linked; auto (default) takes a packing where the "
                            "volume's median lies inside the fibres")
    track.set_defaults(func=_cmd_track)

    ana = sub.add_parser("analyze", parents=[_volume_options(), _tracking_options()],
                         help="track every filament and measure the bundle: the whole job",
                         description="Segment, track and measure: twist axis and tilt, bundle region and L_B, "
                                     "R_g, R_min, R_max, inclinations and Eq. (2), fan-out inclinations, migration "
                                     "and contacts. Writes DIR/summary.json, filaments.csv, tracks.csv, "
                                     "cross_sections.csv, quality.csv, slices.csv, profiles.csv, contacts.csv.")
    ana.add_argument("--allow-incomplete", action="store_true",
                     help="measure the bundle even when tracks end inside the image (flag tracks_incomplete); "
                          "without it analyze writes only the tracking tables and exits with status 1")
    cmp_ = ana.add_argument_group("model comparison (optional)")
    cmp_.add_argument("--theta", type=float, metavar="DEG", help="applied twist theta: compare with the model")
    cmp_.add_argument("--theta-c", type=float, metavar="DEG", help="contact angle theta_c (default: the model's)")
    _model_options(ana, setup_default="xray")
    _render_options(ana)
    ana.set_defaults(func=_cmd_analyze)

    ren = sub.add_parser("render", help="figures, renderings, meshes and report.html from saved analyze results",
                         description="Redraw the figures, the renderings, centrelines.vtp, the meshes and "
                                     "report.html of an analysis folder without re-running the analysis.")
    ren.add_argument("folder", metavar="DIR", help="output folder of ctbundle analyze")
    ren.add_argument("--volume", help="the scanned volume, for the segmented surface (default: the one analysed)")
    ren.add_argument("--no-surface", action="store_true", help="no segmented surface")
    ren.add_argument("--show", action="store_true", help="also open an interactive window (needs a display)")
    _render_options(ren)
    ren.set_defaults(func=_cmd_render)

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
    view.set_defaults(func=_cmd_view)

    rad = sub.add_parser("radiogram", help="a side image: the hyperboloid before contact, L_B and R_B after",
                         description="Find the silhouette of the filaments in a radiogram (a 2D projection, rows "
                                     "along the twist axis) and fit the hyperboloid's straight generators before "
                                     "contact (waist, inclination, and with --clamp-radius theta and L) or the bundle "
                                     "between its fan-outs after (L_B, R_B). Writes DIR/radiogram.json, "
                                     "DIR/silhouette.csv and DIR/radiogram.png.")
    rad.add_argument("radiogram", help="2D TIFF (pixel size from its ImageJ, OME or resolution tags) or .npy")
    rad.add_argument("--out", required=True, metavar="DIR", help="output folder")
    rad.add_argument("--filaments", type=int, required=True, metavar="N", help="number of filaments")
    rad.add_argument("--diameter", type=float, required=True, metavar="MM", help="filament diameter")
    rad.add_argument("--pixel-size", metavar="MM", help="pixel size in mm: one number or dz,dx; overrides the file's")
    rad.add_argument("--clamp-radius", type=float, metavar="MM", help="clamp radius R_0: theta and L before contact")
    rad.add_argument("--theta", type=float, metavar="DEG", help="applied twist, recorded with the results")
    rad.add_argument("--force", action="store_true", help="overwrite a non-empty output folder")
    rad.set_defaults(func=_cmd_radiogram)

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
    ser.set_defaults(func=_cmd_series)

    mod = sub.add_parser("model", help="the paper's model along theta: length, torque, energies, theta_c",
                         description="Print (and with --out write, with --plot draw) the elastogeometric model "
                                     "along theta: equilibrium length L/L_0, contraction, torque (energy "
                                     "derivative and Eq. 4) and the stretching, twisting, bending and contact "
                                     "energies, with the pre-stretch and the contact angle theta_c.")
    mod.add_argument("--filaments", type=int, required=True, metavar="N", help="number of filaments n")
    mod.add_argument("--theta", default="0:1800:10", metavar="START:STOP:STEP",
                     help="twist angles in degrees, STOP included, or a list A,B,C (0:1800:10)")
    mod.add_argument("--out", metavar="CSV", help="write the whole table")
    mod.add_argument("--plot", metavar="FILE", help="draw L/L_0, torque and energies against theta (PNG, PDF, SVG)")
    _model_options(mod, setup_default="bench")
    mod.set_defaults(func=_cmd_model)

    val = sub.add_parser("validate", help="track phantoms over a grid and score them against their truth",
                         description="Generate phantoms over the validation grid (n, theta, contrast-to-noise, "
                                     "tilt, migration, rings), track them, and print recall, RMS error, identity "
                                     "purity, switches and complete tracks per case.")
    val.add_argument("--quick", action="store_true", help="12 representative cases instead of all 256")
    val.add_argument("--cases", metavar="I,J,...", help="rerun these cases of the whole grid (numbers as in "
                                                        "the 'case' column), with the same phantoms")
    val.add_argument("--random", type=int, metavar="K", help="K cases drawn at random from wide ranges of every "
                     "parameter, from both phantom generators (see ctbundle.validate.RANDOM_RANGES)")
    val.add_argument("--no-soft-contacts", action="store_true", help="with --random: draw neither soft contacts "
                     "nor scans of the bundle's middle (the random set before 2026-12-21)")
    val.add_argument("--tight", action="store_true", help="the tight-bundle set (n = 8, 16, 24 at 720-1800 deg)")
    val.add_argument("--roi", action="store_true", help="scans of the bundle's middle: n = 4-32 at 720-1800 deg, "
                     "the image just wider than the bundle, soft contacts 0 or 5%% of d")
    val.add_argument("--packing", type=int, metavar="K", help="K dense fibre packings drawn at random (see "
                     "ctbundle.validate.PACKING_RANGES), tracked as a packing")
    val.add_argument("--out", metavar="CSV", help="write the table")
    val.add_argument("--seed", type=int, default=0)
    val.add_argument("--workers", type=int)
    val.add_argument("--processes", type=int, default=1, metavar="N",
                     help="run the phantom cases in N processes (the same table; not for --packing)")
    _progress_options(val)
    val.set_defaults(func=_cmd_validate)
    return parser


def _show_warning(message, category, filename, lineno, file=None, line=None):
    print(f"ctbundle: warning: {message}", file=sys.stderr)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _resolve_progress(args)
    if args.debug:
        from ._validation import check_options

        args.implausible = check_options(args)
        return args.func(args)
    previous = warnings.showwarning
    warnings.showwarning = _show_warning
    try:
        from ._validation import check_options

        args.implausible = check_options(args)  # every number, before any work
        return args.func(args)
    except BrokenPipeError:  # the reader of our output went away (`ctbundle info ... | head`): not an error
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except (ValueError, TypeError) as exc:
        print(f"ctbundle: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"ctbundle: error: {_os_error(exc, getattr(args, 'out', None))}", file=sys.stderr)
        return 2
    except ArithmeticError as exc:  # an overflow or a division by zero that no range check foresaw
        print(f"ctbundle: error: the arithmetic failed ({exc}); check the magnitudes of the options given",
              file=sys.stderr)
        return 2
    except MemoryError:
        print("ctbundle: error: out of memory; try fewer --workers, a crop of the volume, or a larger machine",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ctbundle: interrupted", file=sys.stderr)
        return 130
    finally:
        warnings.showwarning = previous


def _os_error(exc: OSError, out) -> str:
    """An OS error as one line that names where it struck: the path the system names, else the output being
    written (a full disk names no file: "[Errno 28] No space left on device" said nothing of where)."""
    import errno

    if exc.filename or not out:
        return str(exc)
    reason = exc.strerror or str(exc)
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return f"{reason.lower()} while writing {out}: free space there or choose another --out"
    return f"{reason} (while writing {out})"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
