"""The ``ctbundle`` command line.

Every subcommand turns user errors (``ValueError``, ``TypeError``, ``OSError``)
into one line on stderr and exit status 2; ``--debug`` shows the traceback
instead. Warnings are printed as one line each.
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np

from .. import pipeline
from .._shared.checks import FIGURE_SUFFIXES, check_output_file
from ..options import build_parser, model_overrides, resolve_progress

__all__ = ["main"]


# how long `series --scheduler ADDRESS` waits for the scheduler to answer before it says it cannot be reached
SCHEDULER_TIMEOUT = "10s"

def _cmd_info(args) -> int:
    _print_lines(pipeline.open_volume(args).describe())
    return 0


def _cmd_phantom(args) -> int:
    from ..phantoms import PhantomParams, make_phantom

    out = check_output_file("--output", args.output, (".tif", ".tiff"))
    if out.exists() and not args.force:
        raise ValueError(f"{out}: exists already; use --force to overwrite")
    if args.from_simulation:
        return _phantom_from_simulation(args, out)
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
        n_angles=args.angles, dtype=args.out_dtype or "uint8")
    start = time.perf_counter()
    volume, truth = make_phantom(params, rng=args.seed, progress=args.progress)
    return _write_phantom(out, volume, truth, time.perf_counter() - start, args.no_compress)


def _write_phantom(out: Path, volume, truth, elapsed: float, no_compress: bool) -> int:
    """The volume and its truth beside it (the volume removed again if the truth cannot be written), and
    what they are."""
    from ..io import write_volume

    write_volume(out, volume, truth.voxel_size_mm, compression=None if no_compress else "zlib")
    try:
        json_path, csv_path = truth.save(out)
    except BaseException:
        out.unlink(missing_ok=True)
        raise
    nz, ny, nx = truth.shape
    print(f"phantom      {out} (z={nz} y={ny} x={nx}, {truth.voxel_size_mm[0]:.4g} mm voxels, {elapsed:.1f} s)")
    print(f"truth        {json_path.name}, {csv_path.name}")
    _print_lines(truth.describe())
    return 0


# the phantom's geometry options and their defaults: with --from-simulation the geometry is the simulation's
PHANTOM_GEOMETRY = {"filaments": 16, "diameter": 2.5, "clamp_radius": 20.0, "filament_length": 110.0, "length": None,
                    "bundle_length": None, "theta_c": None, "packing": "auto", "migration_amplitude": 0.0,
                    "fanout_bend": 0.0, "compression": 0.0, "migration_wavelength": 20.0, "clamp_thickness": 0.0}


def _phantom_from_simulation(args, out: Path) -> int:
    """``phantom --from-simulation DIR --theta DEG``: a simulated state through the scanner model."""
    from ..phantoms import SimulatedPhantomParams, make_simulated_phantom
    from .._shared.checks import parse_voxel_size

    given = [name for name, default in PHANTOM_GEOMETRY.items() if getattr(args, name) != default]
    if given:
        raise ValueError(f"--{given[0].replace('_', '-')}: with --from-simulation the geometry is the simulation's; "
                         f"leave the geometry options out")
    if args.out_dtype not in (None, "uint16"):
        raise ValueError(f"--out-dtype {args.out_dtype}: a simulated state is written as uint16 only")
    voxel = parse_voxel_size(args.voxel_size, name="--voxel-size")
    if len(set(voxel)) != 1:
        raise ValueError(f"--voxel-size {args.voxel_size}: a simulated state is rendered in cubic voxels; give one "
                         f"number")
    params = SimulatedPhantomParams(
        voxel_size_mm=voxel[0], z_range_mm=None if args.fov is None else tuple(args.fov),
        crop_fraction=args.crop_fraction, roi_margin_mm=args.roi, tilt_deg=args.tilt,
        tilt_azimuth_deg=args.tilt_azimuth, offset_mm=tuple(args.offset_mm), psf_sigma_mm=args.psf_sigma,
        cnr=None if args.cnr == 0 else args.cnr, rings=args.rings, fbp=args.fbp, n_angles=args.angles)
    start = time.perf_counter()
    volume, truth = make_simulated_phantom(args.from_simulation, args.theta, params, rng=args.seed)
    return _write_phantom(out, volume, truth, time.perf_counter() - start, args.no_compress)


def _print_lines(lines) -> None:
    from .._shared.describe import as_text

    print(as_text(lines))


def _cmd_render(args) -> int:
    from ..io import read_volume
    from ..report import load_results

    pipeline.check_render_options(args)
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
        from ..report import require_display

        require_display()
    pipeline.report(Path(args.folder), args, volume=volume, parameters=saved.summary.get("run", {}).get("options"),
                    say=_say)
    if args.show:
        from ..report import show_tubes

        show_tubes(saved.tracks, tuple(saved.summary["voxel_size_mm"]), float(saved.summary["diameter_mm"]),
                   color_by=args.color_by)
    return 0


def _cmd_view(args) -> int:
    import os

    from ..napari import results_layers

    color_by = {"phi": "phi_deg", "r": "r_mm", "filament": "filament", None: None}[args.color_by]
    layers = results_layers(args.folder, volume=args.volume, color_by=color_by)  # a bad folder: one line, first
    try:
        import napari

        from ..napari import open_viewer  # needs a Qt binding
    except ImportError as exc:
        raise ValueError(f'ctbundle view needs napari and a Qt binding ({exc}): pip install "ctbundle[napari]"') \
            from None
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ValueError("ctbundle view needs a display (no DISPLAY or WAYLAND_DISPLAY); on a headless machine "
                         "run it under xvfb-run, or open the folder in napari on your desktop")

    open_viewer(args.folder, layers=layers)
    napari.run()
    return 0


def _cmd_validate(args) -> int:
    import pandas as pd

    from ..validation import grid_verdicts, run_validation, validation_grid

    if args.processes < 1:
        raise ValueError(f"--processes {args.processes}: give the number of processes to run the cases in (1 or more)")
    if args.out:
        check_output_file("--out", args.out, (".csv",))
    if args.packing is not None:
        return _validate_packings(args)
    if args.simulated:
        return _validate_simulated(args)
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
    from ..validation import BAND_TARGETS, random_cases, roi_cases, run_phantom_cases, tight_cases

    if args.random is not None and args.random < 1:
        raise ValueError(f"--random {args.random}: give the number of cases to draw (1 or more)")
    cases = tight_cases() if args.tight else roi_cases() if args.roi else \
        random_cases(args.random, seed=args.seed, soft_contacts=not args.no_soft_contacts)
    table = run_phantom_cases(cases, seed=args.seed, workers=args.workers, progress=args.progress,
                              processes=args.processes)
    cols = ["case", "generator", "n_filaments", "theta_deg", "bundle_twist_deg", "cnr", "tilt_deg",
            "migration_amplitude_mm", "crop_fraction", "compression", "recall", "rms_px", "switches", "complete",
            "meets", "flags"]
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


def _validate_simulated(args) -> int:
    """``validate --simulated DIR ...``: rendered simulation states against the simulation's own numbers."""
    from ..validation import BUNDLE_TARGETS, run_simulated_validation

    try:
        states = [float(v) for v in args.states.split(",")]
    except ValueError:
        raise ValueError(f"--states {args.states!r}: give twist angles in degrees separated by commas") from None
    table = run_simulated_validation(args.simulated, theta_deg=states, cnr=args.cnr or 8.0, seed=args.seed,
                                     workers=args.workers, progress=args.progress)
    cols = ["case", "n_filaments", "theta_deg", "recall", "rms_px", "switches", "complete", "meets", "R_g_err_rel",
            "R_min_err_rel", "R_max_err_rel", "phi_err_deg", "omega_err_rel", "L_B_err_rel", "tilt_err_deg",
            "bundle_meets", "R_err_rel_frame", "L_B_rel_frame", "tilt_deg_frame", "flags"]
    t = BUNDLE_TARGETS
    band = "high" if (args.cnr or 8.0) >= 6 else "low"
    met = int(table["bundle_meets"].fillna(False).sum()) if "bundle_meets" in table else 0
    bands = [f"tracks: {int(table.meets.sum())} of {len(table)} states meet the cnr {band} band's targets",
             f"bundle: {met} of {len(table)} meet R within {t['R_err_rel']:.0%}, phi within {t['phi_err_deg']:g} deg, "
             f"Omega_B within {t['omega_err_rel']:.0%}, L_B within {t['L_B_err_rel']:.0%} of the same measurement "
             f"on the exact centres (*_frame: that measurement against the simulation's own numbers)"]
    return _print_cases(table, cols, bands, args.out)


def _validate_packings(args) -> int:
    """``validate --packing K``: dense fibre packings drawn at random, judged by their CNR band."""
    from ..validation import PACKING_TARGETS, run_packing_cases

    if args.packing < 1:
        raise ValueError(f"--packing {args.packing}: give the number of cases to draw (1 or more)")
    table = run_packing_cases(args.packing, seed=args.seed, progress=args.progress)
    cols = ["case", "shape", "diameter_px", "diameter_found_px", "cnr", "tilt_deg", "gap", "recall", "rms_px",
            "switches", "n_inside", "inside", "residual", "meets", "flags"]
    bands = _band_lines(table, PACKING_TARGETS, 3, {"high": ">= 3", "low": "2-3"},
                        "{inside:.0%} of the fibres inside followed end to end")
    return _print_cases(table, cols, bands, args.out)


def _cmd_series(args) -> int:
    from ..series import draw_series, run_series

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

        client = Client(args.scheduler, timeout=SCHEDULER_TIMEOUT)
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


def _cmd_model(args) -> int:
    from .. import model

    if args.out:
        check_output_file("--out", args.out, (".csv",))
    if args.plot:
        check_output_file("--plot", args.plot, FIGURE_SUFFIXES)
    if args.simulation:
        return _model_beside_simulation(args)
    if args.filaments is None:
        raise ValueError("--filaments: give the number of filaments n (or --simulation DIR)")
    p = model.ModelParams.setup(args.setup, args.filaments, **model_overrides(args))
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
        from ..report import plot_model

        plot_model(table, p, args.plot)
        print(f"wrote        {args.plot}")
    return 0


def _cmd_simulate(args) -> int:
    from .. import model
    from ..simulation import simulate

    if args.filaments < 2:
        raise ValueError(f"--filaments {args.filaments}: a bundle needs 2 filaments or more")
    given = {"R_0_mm": args.clamp_radius, "L_f_mm": args.filament_length, "d_0_mm": args.diameter,
             "mu_MPa": args.shear_modulus, "nu": args.poisson, "F_1_N": args.load, "F_mu_N": args.friction}
    params = model.ModelParams.setup(args.setup, args.filaments, **{k: v for k, v in given.items() if v is not None})
    theta_deg = _theta_range(args.theta)
    start = time.perf_counter()
    table = simulate(params, theta_deg, args.out, elements=args.elements, turn_rate_deg_per_s=args.turn_rate,
                     progress=args.progress)
    cols = ["theta_deg", "equilibrium", "torque_Nmm", "L_mm", "L_B_mm", "R_B_mm", "R_g_mm", "contacts", "min_gap_mm",
            "wall_s"]
    import pandas as pd

    with pd.option_context("display.width", 200, "display.max_rows", 10000):
        print(table[cols].round(4).to_string(index=False))
    rest = int(table.equilibrium.sum())
    print(f"simulated    {len(table)} states ({rest} at rest) of n = {params.n} in {time.perf_counter() - start:.1f} s")
    print(f"wrote        {args.out}/simulation.csv, simulation.json, centrelines/, checkpoint.npz")
    return 0 if rest == len(table) else 1


def _model_beside_simulation(args) -> int:
    """``model --simulation DIR``: a simulated sweep beside the model (:func:`ctbundle.simulation.beside_model`)."""
    import pandas as pd

    from ..simulation import beside_model, read_simulation

    given = [f"--{k.replace('_', '-')}" for k, v in vars(args).items() if k in ("filaments", "clamp_radius",
             "filament_length", "relaxed_diameter", "shear_modulus", "poisson", "load", "friction",
             "bundle_radius", "contacts") and v is not None]
    if given:
        raise ValueError(f"{given[0]}: with --simulation the apparatus is the simulation's; leave it out")
    sim = read_simulation(args.simulation)
    side = beside_model(sim)
    a, p = side.attrs, sim.params
    print(f"simulation   {args.simulation}: n = {p.n}, R_0 = {p.R_0_mm:g} mm, L_f = {p.L_f_mm:g} mm, d_0 = "
          f"{p.d_0_mm:g} mm, load {p.load_N:g} N; L_0 = {a['L_0_mm']:.2f} mm, d = {a['d_mm']:.3f} mm at 0 deg")
    print(f"contact      theta_c = {a['theta_c_sim_deg']:.2f} deg simulated, {a['theta_c_exact_deg']:.2f} (exact, "
          f"straight filaments), {a['theta_c_eq1_deg']:.2f} (Eq. 1)")
    cols = ["theta_deg", "equilibrium", "L_mm", "L_eq5_mm", "L_energy_mm", "torque_Nmm", "M_eq4_Nmm",
            "M_clamped_Nmm", "M_energy_Nmm", "L_B_mm", "R_g_mm", "contacts"]
    with pd.option_context("display.width", 220, "display.max_rows", 10000):
        print(side[cols].round(3).to_string(index=False))
    if args.out:
        side.to_csv(args.out, index=False, float_format="%.6g")
        print(f"wrote        {args.out}")
    if args.plot:
        from ..report import plot_simulation

        plot_simulation([side.assign(n=p.n)], args.plot)
        print(f"wrote        {args.plot}")
    return 0


def _say(text: str, error: bool = False) -> None:
    """What a run says (:mod:`ctbundle.pipeline`), printed: its lines on stdout, the line of a failure on stderr."""
    print(text, file=sys.stderr if error else sys.stdout)


def _cmd_track(args) -> int:
    return pipeline.run_track(args, _say)


def _cmd_analyze(args) -> int:
    return pipeline.run_analyze(args, _say)


def _cmd_radiogram(args) -> int:
    return pipeline.run_radiogram(args, _say)


# each command's function, by the name the parser gives (ctbundle.options defines the options alone)
COMMANDS = {"info": _cmd_info, "phantom": _cmd_phantom, "track": _cmd_track, "analyze": _cmd_analyze,
            "render": _cmd_render, "view": _cmd_view, "radiogram": _cmd_radiogram, "series": _cmd_series,
            "model": _cmd_model, "validate": _cmd_validate, "simulate": _cmd_simulate}


def _show_warning(message, category, filename, lineno, file=None, line=None):
    print(f"ctbundle: warning: {message}", file=sys.stderr)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    resolve_progress(args)
    command = COMMANDS[args.command]
    if args.debug:
        from .._shared.checks import check_options

        args.implausible = check_options(args)
        return command(args)
    previous = warnings.showwarning
    warnings.showwarning = _show_warning
    try:
        from .._shared.checks import check_options

        args.implausible = check_options(args)  # every number, before any work
        return command(args)
    except BrokenPipeError:  # the reader of our output went away (`ctbundle info ... | head`): not an error
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except (*pipeline.USER_ERRORS, KeyboardInterrupt) as exc:
        rc, line = pipeline.error_line(exc, getattr(args, "out", None))
        print(line, file=sys.stderr)
        return rc
    finally:
        warnings.showwarning = previous


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
