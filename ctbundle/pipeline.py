"""A volume (or a radiogram) analysed into an output folder: the workflow the command line, series and the
napari widget share.

:func:`run` takes a command (``track``, ``analyze``, ``radiogram``) and its options, as
:func:`ctbundle.options.parse` reads them, and does what ``ctbundle <command>`` does: checks the output
folder and locks it, reads the input, tracks and measures, writes tables, figures, renderings and report
into a temporary folder moved into place at the end, and says what it did, line by line, through ``say``
(the command line prints them; a series writes them into the scan's log; the napari widget shows the last).
:func:`error_line` turns what a run raises into the one line and exit status the command line gives, for
any caller. Nothing here touches the process's standard streams or parses a command line.
"""

from __future__ import annotations

import contextlib
import json
import time
import warnings
from pathlib import Path
from typing import Callable

__all__ = ["run", "run_argv", "run_track", "run_analyze", "run_radiogram", "report", "error_line", "USER_ERRORS",
           "check_render_options", "open_volume"]

Say = Callable[..., None]  # say(line) for what a run did; say(line, error=True) for the line that says it failed


def _quiet(text: str, error: bool = False) -> None:
    """The default ``say``: nothing."""


def run(args, say: Say = _quiet) -> int:
    """``ctbundle <args.command>`` (track, analyze or radiogram) with the options ``args``: the exit status
    (0 done, 1 done with the tracking only, see :func:`run_analyze`). Raises what the run raises (see
    :func:`error_line`)."""
    commands = {"track": run_track, "analyze": run_analyze, "radiogram": run_radiogram}
    if args.command not in commands:
        raise ValueError(f"command {args.command!r}: give one of {', '.join(commands)}")
    if not hasattr(args, "implausible"):
        from ._shared.checks import check_options

        args.implausible = check_options(args)  # every number, before any work
    return commands[args.command](args, say)


def run_argv(command: str, argv, say: Say = _quiet) -> int:
    """``ctbundle <command> argv`` (the input first) through :func:`run`, without a progress bar, for callers
    that are not the command line (series workers, the napari widget): a user error (:data:`USER_ERRORS`)
    becomes its one line, said with ``error=True``, and its exit status, as the command line gives them."""
    from .options import parse

    argv = [str(a) for a in argv]
    try:
        args = parse(command, argv)
        if hasattr(args, "progress"):
            args.progress = False  # the caller shows its own progress
        return run(args, say)
    except USER_ERRORS as exc:
        rc, line = error_line(exc, argv[argv.index("--out") + 1] if "--out" in argv[:-1] else None)
        say(line, error=True)
        return rc


def open_volume(args):
    """The volume ``args.volume``, read with the options' voxel size and raw-file layout."""
    from .io import read_volume

    return read_volume(args.volume, voxel_size=args.voxel_size, shape=args.shape, dtype=args.dtype,
                       byteorder=args.byteorder, offset=args.offset, key=args.key)


def _say_lines(say: Say, lines) -> None:
    from ._shared.describe import as_text

    say(as_text(lines))


def _labels_writer(args, vol, tracking) -> dict:
    """``{"labels.zarr": writer}`` (or ``labels.tif``) when ``--labels`` was given, for the output folder."""
    if not args.labels:
        return {}
    from .segment import write_labels

    def write(path):
        write_labels(path, vol.data, tracking.tracks, tracking.plan, vol.voxel_size_mm, progress=args.progress)

    return {f"labels.{args.labels_format}": write}


def _tracking_kwargs(args) -> dict:
    """The keyword arguments of ``track_volume`` from the tracking options."""
    return dict(n_filaments=args.filaments, diameter_mm=args.diameter, threshold=args.threshold,
                denoise=args.denoise, sigma_px=args.sigma, workers=args.workers, progress=args.progress)


def _tracking_summary(say: Say, result, vol, elapsed) -> None:
    _say_lines(say, result.describe(source=str(vol.path), n_slices=vol.shape[0], elapsed_s=elapsed))


@contextlib.contextmanager
def about(path):
    """What the tracking or the measurement finds wrong with a volume (or a radiogram), said of its file."""
    from .analyze import IncompleteTrackingError

    try:
        yield
    except ValueError as exc:
        if isinstance(exc, IncompleteTrackingError) or str(path) in str(exc):
            raise
        raise ValueError(f"{path}: {exc}") from None


def _run_record(args, vol) -> dict:
    """The volume and the options of a run, for its JSON summary."""
    skip = ("func", "debug", "volume", "implausible")
    options = {k: v for k, v in vars(args).items() if k not in skip and v is not None}
    return {"volume": str(vol.path), "options": options}


def _input_notes(args, vol) -> dict:
    """What reading the volume and checking the options found, for the results (``input_warnings``,
    ``input_flags`` of :func:`ctbundle.analyze.write_results`)."""
    return {"input_warnings": list(vol.warnings) + list(args.implausible),
            "input_flags": list(vol.flags) + (["implausible_input"] if args.implausible else [])}


def run_track(args, say: Say = _quiet) -> int:
    """``ctbundle track``: the tracking tables of ``args.volume`` in ``args.out``."""
    from .analyze import check_output, output_lock, write_tracking
    from .track import track_volume

    out = check_output(args.out, args.force)  # before the work, not after
    with output_lock(out):
        vol = open_volume(args)
        start = time.perf_counter()
        with about(vol.path):
            result = track_volume(vol.data, vol.voxel_size_mm, mode=args.mode, **_tracking_kwargs(args))
        elapsed = time.perf_counter() - start
        inputs = _input_notes(args, vol)
        write_tracking(result, out, force=args.force, run=_run_record(args, vol), voxel_size_mm=vol.voxel_size_mm,
                       extra=_labels_writer(args, vol, result), **inputs)
    _tracking_summary(say, result, vol, elapsed)
    flags = list(dict.fromkeys(inputs["input_flags"] + list(result.flags)))
    if flags:
        say(f"flags        {', '.join(flags)}")
    say(f"wrote        {out}/tracking.json, cross_sections.csv, tracks.csv, quality.csv, slices.csv, "
        f"worst_slice.npz{', labels.' + args.labels_format if args.labels else ''}")
    return 0


def run_analyze(args, say: Say = _quiet) -> int:
    """``ctbundle analyze``: the whole job on ``args.volume`` into ``args.out``. Returns 1 where the tracking
    is incomplete (without ``--allow-incomplete``): the tracking tables are written, and the line saying why
    goes to ``say(..., error=True)``."""
    from .analyze import check_output, output_lock

    if args.filaments is not None and args.filaments < 2:
        raise ValueError(f"--filaments {args.filaments}: a bundle needs at least two filaments "
                         f"(`ctbundle track` follows a single one)")
    out = check_output(args.out, args.force)  # before the work, not after
    check_render_options(args)
    with output_lock(out):
        return _analyze(args, out, say)


def _analyze(args, out: Path, say: Say) -> int:
    from .analyze import IncompleteTrackingError, analyze_volume, write_results, write_tracking
    from .options import model_overrides

    vol = open_volume(args)
    start = time.perf_counter()
    try:
        with about(vol.path):
            result = analyze_volume(vol.data, vol.voxel_size_mm, theta_deg=args.theta, theta_c_deg=args.theta_c,
                                    clamp_radius_mm=args.clamp_radius, setup=args.setup,
                                    model_options=model_overrides(args), allow_incomplete=args.allow_incomplete,
                                    **_tracking_kwargs(args))
    except IncompleteTrackingError as exc:  # the tracks are still worth looking at: written as `track` writes them
        write_tracking(exc.tracking, out, force=args.force, run=_run_record(args, vol),
                       voxel_size_mm=vol.voxel_size_mm, **_input_notes(args, vol))
        _tracking_summary(say, exc.tracking, vol, time.perf_counter() - start)
        say(f"wrote        {out}/tracking.json, cross_sections.csv, tracks.csv, quality.csv, slices.csv, "
            f"worst_slice.npz (tracking only)")
        say(f"ctbundle: {exc}", error=True)
        return 1
    elapsed = time.perf_counter() - start
    run_record = _run_record(args, vol)
    _tracking_summary(say, result.tracking, vol, elapsed)
    _say_lines(say, result.bundle.describe())
    _say_comparison(say, result.model)
    inputs = _input_notes(args, vol)
    flags = list(dict.fromkeys(inputs["input_flags"] + list(result.flags)))
    if flags:
        say(f"flags        {', '.join(flags)}")

    def finish(folder):  # figures, renderings and report drawn in the temporary folder, before it moves into place
        fallbacks = report(folder, args, volume=vol.data, parameters={"volume": str(vol.path), **run_record["options"]},
                           name=out.name, say=say)
        if fallbacks:
            _add_to_summary(folder / "summary.json", fallbacks, "render_failed")

    write_results(result, out, force=args.force, run=run_record, finish=finish,
                  extra=_labels_writer(args, vol, result.tracking), **inputs)
    say(f"wrote        {out}/summary.json, filaments.csv, tracks.csv, cross_sections.csv, quality.csv, "
        f"slices.csv, worst_slice.npz, profiles.csv, contacts.csv, figures, renderings and report.html")
    return 0


def _add_to_summary(path: Path, messages: list, flag: str) -> None:
    """``messages`` and ``flag`` added to the warnings and flags of ``summary.json`` at ``path``."""
    from ._shared import strict_json as _json

    summary = json.loads(path.read_text())
    summary["warnings"] = list(summary.get("warnings") or []) + list(messages)
    summary["flags"] = list(dict.fromkeys(list(summary.get("flags") or []) + [flag]))
    path.write_text(_json.dumps(summary, indent=2) + "\n")


def run_radiogram(args, say: Say = _quiet) -> int:
    """``ctbundle radiogram``: the side image ``args.radiogram`` measured into ``args.out``."""
    from .analyze import check_output, output_lock

    out = check_output(args.out, args.force)
    with output_lock(out):
        return _radiogram(args, out, say)


def _radiogram(args, out: Path, say: Say) -> int:
    from .radiogram import measure_radiogram, read_radiogram, write_radiogram_results

    rad = read_radiogram(args.radiogram, pixel_size=args.pixel_size)
    with about(rad.path):  # what the image does not show: said of the file
        m = measure_radiogram(rad, n_filaments=args.filaments, diameter_mm=args.diameter,
                              clamp_radius_mm=args.clamp_radius)
    inputs = {"radiogram": rad.path, "pixel_size_mm": list(rad.pixel_size_mm),
              "pixel_size_source": rad.pixel_size_source, "theta_deg": args.theta,
              "clamp_radius_mm": args.clamp_radius}
    write_radiogram_results(m, out, force=args.force, inputs=inputs, image=rad.data)
    dz, dx = rad.pixel_size_mm
    say(f"radiogram    {rad.path}: {rad.data.shape[0]} x {rad.data.shape[1]} px of {dz:g} x {dx:g} mm "
        f"({rad.pixel_size_source}); filaments {'brighter' if m.polarity > 0 else 'darker'} than the background")
    _say_lines(say, m.describe(clamp_radius_mm=args.clamp_radius))
    if m.flags:
        say(f"flags        {', '.join(m.flags)}")
    say(f"wrote        {out}/radiogram.json, silhouette.csv, radiogram.png")
    return 0


def check_render_options(args) -> None:
    """Refuse render options that would fail only after the analysis."""
    if min(args.size) < 16:
        raise ValueError(f"--size {args.size[0]} {args.size[1]}: give the image width and height in pixels, >= 16")
    n = getattr(args, "filaments", None)
    if args.highlight and n and not all(0 <= k < n for k in args.highlight):
        raise ValueError(f"--highlight {','.join(map(str, args.highlight))}: with --filaments {n} the filaments "
                         f"are numbered 0-{n - 1}")
    if args.turntable == "mp4":
        from .report import require_ffmpeg

        require_ffmpeg()


def report(out, args, *, volume, parameters, name: str | None = None, say: Say = _quiet) -> list[str]:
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
    say(f"report       {', '.join(made)} in {time.perf_counter() - start:.1f} s")
    return fallbacks


def _say_comparison(say: Say, comparison) -> None:
    from .model import MODEL_SKIPPED

    if comparison is None:
        say(f"model        skipped: {MODEL_SKIPPED}")
        return
    _say_lines(say, comparison.describe())


# what a run raises for bad input or a failing machine: one line and exit status 2 (error_line), never a traceback
USER_ERRORS = (ValueError, TypeError, OSError, ArithmeticError, MemoryError)


def error_line(exc: BaseException, out=None) -> tuple[int, str]:
    """The exit status and the one line (``ctbundle: error: ...``) the command line gives for what a run
    raised: user errors (``ValueError``, ``TypeError``, an OS error, an arithmetic failure no range check
    foresaw, memory) as 2, an interruption as 130; anything else is not a user error and is raised again."""
    if isinstance(exc, (ValueError, TypeError)):
        return 2, f"ctbundle: error: {exc}"
    if isinstance(exc, OSError):
        return 2, f"ctbundle: error: {_os_error(exc, out)}"
    if isinstance(exc, ArithmeticError):
        return 2, (f"ctbundle: error: the arithmetic failed ({exc}); check the magnitudes of the options "
                   f"given")
    if isinstance(exc, MemoryError):
        return 2, "ctbundle: error: out of memory; try fewer --workers, a crop of the volume, or a larger machine"
    if isinstance(exc, KeyboardInterrupt):
        return 130, "ctbundle: interrupted"
    raise exc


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
