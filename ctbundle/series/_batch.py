"""A series of scans over theta and n: one ``ctbundle analyze`` (or ``radiogram``) per scan, on Dask, one table.

The paper's findings are about how the structure changes with the applied twist theta and with n
(R_g, R_min and R_max against theta, phi_i against r_i, alpha_f and phi_f against theta, L_B and R_B).
:func:`run_series` takes a manifest of scans, analyses each one exactly as ``ctbundle analyze``
does (the same command, in a Dask worker) into ``DIR/scans/<label>/``, and gathers the scalars of
every scan's ``summary.json`` (a radiogram's ``radiogram.json``) into ``DIR/series.csv`` and the contact angle and radial instability
per n into ``DIR/contact.csv`` (:func:`contact_from_series`); :func:`draw_series` draws the sweep figures
and ``DIR/series.html`` from the saved table and per-scan results.

The manifest is a CSV with one row per scan: ``path, filaments, theta_deg`` and optionally
``voxel_size_mm, clamp_radius_mm, label`` (default: the volume's file name without its extension),
``kind`` (``ct`` or ``radiogram``; default: a file holding one 2D image is a radiogram) and any
option of ``ctbundle analyze`` as a column (its name without the leading dashes, inner
dashes as ``-`` or ``_``: ``diameter``, ``threshold``, ``theta_c``, ``no_render``, ...; flags take
true/false). Relative paths are relative to the manifest. Every row is checked
before any work starts (the file opens, the options parse), and a bad row is named by its line.
A radiogram row (a side image, :mod:`ctbundle.radiogram`) is measured as ``ctbundle radiogram``
does: its ``voxel_size_mm`` is the pixel size, it needs a ``diameter`` (mm), and the analyze-only
columns do not apply to it; its row in the table has ``source = radiogram`` and the side view's
L_B, R_B, L and hyperboloid waist.

A scan whose results are present and whose input (the volume's files, their sizes and modification
times, and its options) is unchanged is not analysed again (``DIR/inputs/<label>.json`` records the input
of the results in ``DIR/scans/<label>/``), so an interrupted series resumes where it stopped. A
scan that fails is in the table with its status and error, never dropped. The per-scan results do
not depend on the scheduling: tracking gives identical results for any number of threads.

>>> from ctbundle.series import run_series                      # doctest: +SKIP
>>> table = run_series("scans.csv", "series_out", workers=2)    # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import pandas as pd

from .._shared import strict_json as _json
from .._shared.columns import SERIES_COLUMNS
from ..options import parse

__all__ = ["read_manifest", "run_series", "series_table", "draw_series", "packing_state", "contact_from_series",
           "SERIES_COLUMNS"]

# manifest columns with a meaning of their own (the others are analyze options)
REQUIRED = ("path", "filaments", "theta_deg")
OPTIONAL = ("voxel_size_mm", "clamp_radius_mm", "label", "kind")
# the file each command writes last-but-whole: its presence means the scan's results are there
RESULT_FILE = {"analyze": "summary.json", "radiogram": "radiogram.json"}
# analyze options a series sets itself, or takes from the columns above
RESERVED = {"out", "force", "workers", "progress", "volume", "func", "command", "debug", "theta", "filaments",
            "voxel_size", "clamp_radius"}



def _option_columns(command: str = "analyze") -> dict:
    """The options of ``ctbundle <command>`` a manifest column may set: dest -> (option string, takes a value,
    nargs), from the options' own definitions (:func:`ctbundle.options.option_columns`)."""
    from ..options import option_columns

    return {dest: spec for dest, spec in option_columns(command).items() if dest not in RESERVED}


class ManifestError(ValueError):
    """A manifest row (named by its line) that cannot be analysed."""


def _truthy(text: str, where: str) -> bool:
    value = str(text).strip().lower()
    if value in ("1", "true", "yes", "y"):
        return True
    if value in ("", "0", "false", "no", "n", "nan"):
        return False
    raise ManifestError(f"{where}: {text!r} is not true or false")


def read_manifest(path) -> pd.DataFrame:
    """The manifest's rows, checked (see the module docstring for its columns).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    DataFrame
        ``label, path`` (absolute), ``argv`` (the analyze arguments after the volume), ``line`` (in
        the file, the header being line 1), ``n``, ``theta_deg``, ``command``.

    Raises
    ------
    ManifestError
        (a ValueError) naming the file and line of the first bad row: a missing column or value, a
        theta or n that is not a number, an unknown option column, a volume that does not exist or
        cannot be opened, two rows with one label.

    Examples
    --------
    >>> import tempfile, pathlib, ctbundle as cb
    >>> tmp = pathlib.Path(tempfile.mkdtemp())
    >>> vol, truth = cb.make_phantom(n_filaments=2, theta_deg=720, voxel_size_mm=0.5, rng=1)
    >>> _ = cb.write_volume(tmp / "n2.tif", vol, truth.voxel_size_mm)
    >>> _ = (tmp / "scans.csv").write_text("path,filaments,theta_deg,diameter\\nn2.tif,2,720,2.5\\n")
    >>> row = cb.read_manifest(tmp / "scans.csv").iloc[0]
    >>> str(row.label), int(row.n), float(row.theta_deg), row.argv[:2]
    ('n2', 2, 720.0, ['--filaments', '2'])
    """
    path = Path(path)
    rows, header = _manifest_rows(path)
    options = _option_columns()
    columns = _option_headers(header, options, path)
    out, labels = [], {}
    for i, raw in enumerate(rows, start=2):
        scan = _manifest_scan(raw, f"{path}: line {i}", path, columns, options)
        if scan["label"] in labels:
            raise ManifestError(f"{path}: line {i}: label {scan['label']!r} is already used on line "
                                f"{labels[scan['label']]} (give each scan its own label)")
        labels[scan["label"]] = i
        out.append({**scan, "line": i})
    return pd.DataFrame(out, columns=["label", "path", "command", "argv", "line", "n", "theta_deg"])


def _manifest_rows(path: Path) -> tuple[list[dict], list[str]]:
    """The manifest's rows and its header (stripped), the required columns checked."""
    if not path.is_file():
        raise ManifestError(f"{path}: no such manifest file")
    try:
        with open(path, newline="") as handle:
            rows = list(csv.DictReader(handle))
            header = [] if not rows else list(rows[0].keys())
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ManifestError(f"{path}: is not a CSV text file ({exc})") from None
    if not rows:
        raise ManifestError(f"{path}: the manifest has no scans (a header line and one row per scan: "
                            f"{', '.join(REQUIRED)})")
    header = [h.strip() for h in header]
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise ManifestError(f"{path}: line 1: missing column(s) {', '.join(missing)} (needed: "
                            f"{', '.join(REQUIRED)})")
    return rows, header


def _option_headers(header: list[str], options: dict, path: Path) -> dict:
    """The header's option columns: column -> option name (an unknown column refused)."""
    known = set(REQUIRED) | set(OPTIONAL)
    columns = {}
    for h in header:
        key = h.replace("-", "_")
        if key in known:
            continue
        if key not in options:
            raise ManifestError(f"{path}: line 1: column {h!r} is neither a manifest column "
                                f"({', '.join(sorted(known))}) nor an option of ctbundle analyze")
        columns[h] = key
    return columns


def _manifest_scan(raw: dict, where: str, path: Path, columns: dict, options: dict) -> dict:
    """One manifest row checked as its command will run it: ``label, path, command, argv, n, theta_deg``."""
    from ..io import read_volume

    row = {k.strip(): (v.strip() if isinstance(v, str) else "") for k, v in raw.items() if k is not None}
    for c in REQUIRED:
        if not row.get(c):
            raise ManifestError(f"{where}: no {c}")
    try:
        theta = float(row["theta_deg"])
        n = int(row["filaments"])
    except ValueError:
        raise ManifestError(f"{where}: theta_deg {row['theta_deg']!r} and filaments {row['filaments']!r} "
                            f"must be numbers") from None
    if not math.isfinite(theta) or theta < 0:
        raise ManifestError(f"{where}: theta_deg must be a finite angle >= 0, got {row['theta_deg']}")
    if n < 1:
        raise ManifestError(f"{where}: filaments must be at least 1, got {n}")
    volume = Path(row["path"])
    volume = volume if volume.is_absolute() else (path.parent / volume)
    kind = (row.get("kind") or "").lower()
    if kind not in ("", "ct", "radiogram"):
        raise ManifestError(f"{where}: kind {row['kind']!r}: give ct or radiogram (or leave it empty)")
    if not kind:
        from ..radiogram import is_radiogram

        kind = "radiogram" if is_radiogram(volume) else "ct"
    if kind == "radiogram":
        command, argv = "radiogram", _radiogram_argv(row, n, theta, columns, where)
    else:
        command, argv = "analyze", _analyze_argv(row, n, theta, columns, options, where)
    try:
        from .._shared.checks import check_options

        if command == "analyze":
            args = parse("analyze", [str(volume), *argv, "--out", "unused"])
            check_options(args)  # the numbers of the row, as the command line checks its own
            read_volume(volume, voxel_size=args.voxel_size, shape=args.shape, dtype=args.dtype,
                        byteorder=args.byteorder, offset=args.offset, key=args.key)  # it opens
        else:
            from ..radiogram import read_radiogram

            args = parse("radiogram", [str(volume), *argv, "--out", "unused"])
            check_options(args)
            read_radiogram(volume, pixel_size=args.pixel_size)
    except (ValueError, TypeError, OSError) as exc:
        raise ManifestError(f"{where}: {exc}") from None
    label = row.get("label") or volume.stem
    if any(c in label for c in "/\\") or label in (".", ".."):
        raise ManifestError(f"{where}: label {label!r} must be usable as a folder name")
    return {"label": label, "path": str(volume.resolve()), "command": command, "argv": argv, "n": n,
            "theta_deg": theta}


def _analyze_argv(row: dict, n: int, theta: float, columns: dict, options: dict, where: str) -> list:
    """The arguments of ``ctbundle analyze`` after the volume, from a manifest row."""
    argv = ["--filaments", str(n), "--theta", repr(theta),
            *_column_options(row, voxel_size_mm="--voxel-size", clamp_radius_mm="--clamp-radius")]
    for h, key in columns.items():
        value = row.get(h, "")
        option, takes_value, nargs = options[key]
        if not takes_value:
            if _truthy(value, f"{where}: column {h}"):
                argv.append(option)
        elif value:
            argv += [option, *(value.split() if nargs not in (None, "?") else [value])]
    return argv


def _radiogram_argv(row: dict, n: int, theta: float, columns: dict, where: str) -> list:
    """The arguments of ``ctbundle radiogram`` after the image, from a manifest row (the analyze-only
    columns do not apply to a side image)."""
    diameter = next((row.get(h) for h, key in columns.items() if key == "diameter" and row.get(h)), None)
    if not diameter:
        raise ManifestError(f"{where}: a radiogram needs the filaments' diameter: give it in a diameter column (mm)")
    return ["--filaments", str(n), "--theta", repr(theta), "--diameter", diameter,
            *_column_options(row, voxel_size_mm="--pixel-size", clamp_radius_mm="--clamp-radius")]


def _column_options(row: dict, **flags) -> list:
    """``[flag, value]`` for each manifest column of ``flags`` (column -> option) that the row fills."""
    return [part for column, flag in flags.items() if row.get(column) for part in (flag, row[column])]


def _fingerprint(row) -> dict:
    """What decides a scan's results, as saved in ``inputs/<label>.json``: the volume's files ([name, size,
    modification time]) and the options."""
    p = Path(row["path"])
    files = sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p]
    stats = [[str(q.relative_to(p)) if p.is_dir() else q.name, q.stat().st_size, q.stat().st_mtime_ns]
             for q in files]
    return {"path": row["path"], "files": stats, "command": row["command"], "argv": list(row["argv"])}


def _write_csv(table: pd.DataFrame, path: Path) -> None:
    """``table`` to ``path``, written beside it and moved into place (never half written)."""
    tmp = path.with_name(path.name + ".part")
    table.to_csv(tmp, index=False, float_format="%.6g")
    os.replace(tmp, path)


def _run_scan(command: str, path: str, argv: list, out: str, log: str, threads: int) -> dict:
    """Run ``command`` (analyze or radiogram) on one scan through :func:`ctbundle.pipeline.run`, in a worker:
    its exit status, time and last error line. What the run says goes into the scan's log ``log`` (its
    warnings are in its results); nothing touches the process's streams, so scans in threads of one worker
    keep their logs apart."""
    from ..pipeline import run_argv

    start = time.perf_counter()
    lines: list[str] = []
    extra = ["--workers", str(threads)] if command == "analyze" else []

    def say(text: str, error: bool = False) -> None:
        lines.append(text)

    try:
        rc = run_argv(command, [path, *argv, "--out", out, "--force", *extra], say)
    except Exception as exc:  # an unexpected failure is one scan's error, not the series'
        rc = 3
        lines.append(f"ctbundle: error: {type(exc).__name__}: {exc}")
    text = "\n".join(lines) + "\n"
    Path(log).write_text(text)
    errors = [line for line in lines if line.startswith("ctbundle: error") or
              line.startswith("ctbundle: tracking is incomplete")]
    return {"rc": int(rc), "seconds": time.perf_counter() - start, "error": errors[-1] if errors else ""}


def run_series(manifest, out, *, client=None, workers: int | None = None, force: bool = False,
               progress: bool = False) -> pd.DataFrame:
    """Analyse every scan of ``manifest`` into ``out/scans/<label>/`` and return the series table.

    Parameters
    ----------
    manifest : str or Path
        The CSV of scans (see the module docstring), checked first by :func:`read_manifest`.
    out : str or Path
        The series folder: ``scans/<label>/``, ``series.csv`` (see :data:`SERIES_COLUMNS`) and
        ``contact.csv``; figures and ``series.html`` come from :func:`draw_series`.
    client : dask.distributed.Client, optional
        To submit to (its workers must be able to read the volumes' paths); by default a local
        cluster of ``workers`` processes (default: one per core) is started and closed. In a script,
        call this under ``if __name__ == "__main__":``: Dask starts worker processes that import the
        main module.
    force : bool
        Analyse every scan again (else a scan whose results and input are unchanged is kept).
    progress : bool

    Returns
    -------
    DataFrame
        The series table, one row per scan (a failed scan with its status and error).

    Examples
    --------
    >>> import tempfile, pathlib, ctbundle as cb
    >>> tmp = pathlib.Path(tempfile.mkdtemp())
    >>> for theta in (360, 720):
    ...     vol, truth = cb.make_phantom(n_filaments=2, theta_deg=theta, voxel_size_mm=0.5, rng=1)
    ...     _ = cb.write_volume(tmp / f"n2_{theta}.tif", vol, truth.voxel_size_mm)
    >>> _ = (tmp / "scans.csv").write_text("path,filaments,theta_deg,diameter,no_render\\n"
    ...                                    "n2_360.tif,2,360,2.5,true\\nn2_720.tif,2,720,2.5,true\\n")
    >>> table = cb.run_series(tmp / "scans.csv", tmp / "series", workers=2)
    >>> print(table[["label", "status", "n", "theta_deg"]].to_string(index=False))
     label status  n  theta_deg
    n2_360   done  2      360.0
    n2_720   done  2      720.0
    >>> figures = cb.draw_series(tmp / "series")
    >>> (tmp / "series" / "series.html").is_file()
    True
    """
    from ..analyze import output_lock

    scans = read_manifest(manifest)
    out = Path(out)
    with output_lock(out):  # a second series into ``out`` is refused while this one lives (one would delete
        return _run_series(scans, out, client, workers, force, progress)  # the other's scans as stale)


def _run_series(scans, out, client, workers, force, progress) -> pd.DataFrame:
    """:func:`run_series` once its lock is held: the scans not yet done analysed, the tables written."""
    for sub in ("scans", "inputs", "logs"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    todo, prints = [], {}
    for row in scans.to_dict("records"):
        prints[row["label"]] = _fingerprint(row)
        saved = out / "inputs" / f"{row['label']}.json"
        done = (out / "scans" / row["label"] / RESULT_FILE[row["command"]]).is_file() and saved.is_file() and \
            json.loads(saved.read_text()) == prints[row["label"]]
        if force or not done:
            todo.append(row)

    def record(label, result):  # as each scan ends: a series killed later resumes with the scans left
        target = out / "inputs" / f"{label}.json"
        if result["rc"] == 0:
            part = target.with_name(target.name + ".part")
            part.write_text(_json.dumps(prints[label], indent=1) + "\n")
            os.replace(part, target)
        elif target.exists():
            target.unlink()

    status = {}
    if todo:
        # the largest scans first (bytes times filaments, roughly their cost), so that no long scan is left
        # to run alone at the end
        todo.sort(key=lambda row: -sum(f[1] for f in prints[row["label"]]["files"]) * row["n"])
        status = _run(todo, out, client, workers, progress, record)
    _remove_stale(out, scans.label)
    previous = _previous_status(out)
    previous.update(status)
    table = series_table(scans, out, previous)
    (out / "status.json").write_text(_json.dumps(previous, indent=1) + "\n")
    _write_csv(table, out / "series.csv")
    _write_csv(contact_from_series(table), out / "contact.csv")
    return table


def _remove_stale(out: Path, labels) -> None:
    """Temporary folders that analyze left in ``out/scans/`` when its worker was killed mid-write: only
    ``<label>.partial-<pid>.XXXXXXXX/`` of a process that is gone (analyze writes there and moves the folder
    into place when complete), matched by the label's exact name. A pattern made of the label would also
    match another scan's folder (``n04.*`` matched ``n04.v2``, and ``[ab]`` or ``*`` in a label match others)
    or a scan another series is writing."""
    from ..analyze import remove_stale_partials

    for label in labels:
        remove_stale_partials(out / "scans" / label)


def _previous_status(out: Path) -> dict:
    path = out / "status.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def _run(todo: list, out: Path, client, workers, progress, record) -> dict:
    """Submit the scans ``todo`` to Dask, in their order; returns label -> :func:`_run_scan`'s dict, each
    also given to ``record(label, result)`` as its scan ends."""
    import logging

    from dask.distributed import Client, LocalCluster, as_completed

    own = client is None
    if own:
        import dask

        n = workers or os.cpu_count() or 1
        # the workers' statistical profiler samples the running task's stack every 10 ms, which slows a
        # Python-heavy scan by several per cent; nothing here reads it. Dask's nanny starts workers with
        # MALLOC_TRIM_THRESHOLD_=65536, so that glibc hands freed memory back at once: a scan, which
        # allocates and frees slice-sized arrays all the time, then faults its pages in again and again
        # (measured 2026-12-16: 250 000 page faults and 1.3x the CPU time of the same scan in-process);
        # glibc's own default (128 KiB, adapting upwards) is kept instead
        with dask.config.set({"distributed.worker.profile.enabled": False,
                              "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                                   silence_logs=logging.ERROR)
        client = Client(cluster)
    try:
        n_workers = max(1, len(client.scheduler_info().get("workers", {})) or (workers or 1))
        threads = max(1, (os.cpu_count() or 1) // n_workers)
        futures = {}
        for row in todo:
            label = row["label"]
            future = client.submit(_run_scan, row["command"], row["path"], row["argv"], str(out / "scans" / label),
                                   str(out / "logs" / f"{label}.log"), threads, key=f"ctbundle-scan-{label}",
                                   pure=False, retries=1)
            futures[future] = label
        results = {}
        iterator = as_completed(futures, with_results=True, raise_errors=False)
        if progress:
            from tqdm import tqdm

            iterator = tqdm(iterator, total=len(futures), desc="series", unit="scan")
        for future, result in iterator:
            label = futures[future]
            if future.status == "error" or not isinstance(result, dict):
                result = {"rc": 3, "seconds": float("nan"),
                          "error": f"ctbundle: error: the worker failed: {future.exception()}"}
            results[label] = result
            record(label, result)
        return results
    finally:
        if own:
            client.close()
            cluster.close()


def packing_state(r_mm, diameter_mm: float) -> tuple[str, int]:
    """``("ring", 0)`` when every filament of a section lies on its outer shell, else ``("disordered", k)``
    with k filaments inside it: a filament is inside when its distance from the axis is more than half a
    diameter below the largest (the radial instability moves filaments off the ring by about d)."""
    r = np.asarray(r_mm, float)
    r = r[np.isfinite(r)]
    if not len(r):
        return "unknown", 0
    inner = int(np.count_nonzero(r < r.max() - 0.5 * diameter_mm))
    return ("ring" if inner == 0 else "disordered"), inner


def _scan_row(label, n, theta, command: str, summary: dict | None, result: dict | None) -> dict:
    """One row of the series table from a scan's saved results (``summary``: its summary.json or
    radiogram.json, None if absent) and its run status (``result``, None if not run now)."""
    row = dict.fromkeys(SERIES_COLUMNS, np.nan)
    row.update(label=label, source="radiogram" if command == "radiogram" else "ct", n=n, theta_deg=theta,
               status="missing", error="", flags="")
    if result is not None:
        row["seconds"] = result.get("seconds", np.nan)
        row["error"] = result.get("error", "")
        row["status"] = {0: "done", 1: "incomplete"}.get(result.get("rc"), "failed")
    if summary is None:
        return row
    if result is None or result.get("rc") == 0:
        row["status"] = "done"
    if command == "radiogram":
        row.update(_radiogram_scalars(summary))
    else:
        row.update(_ct_scalars(summary))
    return {k: (np.nan if v is None else v) for k, v in row.items()}


def _radiogram_scalars(summary: dict) -> dict:
    """A radiogram's row: the side view's regime, L_B and R_B after contact, the hyperboloid's waist,
    theta from it, L and the generators' inclination (alpha_f before contact) before."""
    return {"regime": summary.get("regime"), "tilt_deg": summary.get("tilt_deg"),
            "L_B_mm": summary.get("bundle_length_mm"), "L_B_err_mm": summary.get("bundle_length_err_mm"),
            "R_B_mm": summary.get("bundle_radius_mm"),
            "L_mm": summary.get("length_mm"), "waist_mm": summary.get("waist_mm"),
            "waist_err_mm": summary.get("waist_err_mm"),
            "theta_waist_deg": summary.get("theta_deg"), "alpha_f_deg": summary.get("alpha_deg"),
            "diameter_mm": summary.get("diameter_mm"), "flags": ",".join(summary.get("flags") or [])}


def _ct_scalars(summary: dict) -> dict:
    """A CT scan's row: the scalars of its summary.json, R_B, phi, migration and the packing state."""
    row = {}
    central, bundle = summary.get("central") or {}, summary.get("bundle") or {}
    fil = pd.DataFrame(summary.get("filaments") or [])
    d = summary.get("diameter_mm")
    flags = summary.get("flags") or []
    axis = summary.get("axis") or {}
    row.update(regime="bundle" if bundle else ("contact" if "bundle_too_short" in flags else "hyperboloid"),
               tilt_deg=axis.get("tilt_deg"), tilt_err_deg=axis.get("tilt_err_deg"), L_B_mm=bundle.get("length_mm"),
               L_B_err_mm=bundle.get("length_err_mm"), L_mm=summary.get("length_mm"),
               **{f"{k}{suffix}": central.get(f"{k}{suffix}") for k in ("R_g", "R_min", "R_max")
                  for suffix in ("_mm", "_err_mm")}, diameter_mm=d,
               omega_rad_per_mm=summary.get("twist_rate_rad_per_mm"),
               omega_err_rad_per_mm=summary.get("twist_rate_err_rad_per_mm"),
               omega_se_rad_per_mm=summary.get("twist_rate_se_rad_per_mm"),
               omega_predicted_rad_per_mm=summary.get("predicted_twist_rate_rad_per_mm"),
               alpha_f_deg=summary.get("alpha_f_deg"), alpha_f_err_deg=summary.get("alpha_f_err_deg"),
               alpha_f_spread_deg=summary.get("alpha_f_spread_deg"),
               contacts_per_section=(summary.get("contacts") or {}).get("mean_per_section"),
               contacts_err_per_section=(summary.get("contacts") or {}).get("mean_per_section_err"),
               flags=",".join(flags))
    if row["regime"] != "hyperboloid" and row["R_max_mm"] is not None and d is not None and \
            math.isfinite(row["R_max_mm"]):
        row["R_B_mm"] = row["R_max_mm"] + 0.5 * d  # the outer envelope, as a side image shows it
    if len(fil):
        # a mean over the filaments carries the mean of their error bars: their errors share the axis' and the
        # tracking's, so the error of a mean of independent ones (the rms over sqrt(n)) would be too small; this
        # is an upper bound, not calibrated as the filaments' own are
        if "phi_deg" in fil and fil.phi_deg.notna().any():
            row.update(phi_mean_deg=fil.phi_deg.mean(), phi_min_deg=fil.phi_deg.min(), phi_max_deg=fil.phi_deg.max(),
                       phi_mean_err_deg=pd.to_numeric(fil.get("phi_err_deg"), errors="coerce").mean())
        migration = pd.DataFrame([m if isinstance(m, dict) else {} for m in fil.get("migration", [])])
        for key, col in (("migration_mean_position", "mean_position"),
                         ("migration_mean_position_err", "mean_position_err"),
                         ("migration_rms_deviation", "rms_deviation"),
                         ("migration_rms_deviation_err", "rms_deviation_err"),
                         ("migration_intensity_per_mm", "intensity_per_mm"),
                         ("migration_intensity_err_per_mm", "intensity_err_per_mm")):
            if col in migration:
                row[key] = pd.to_numeric(migration[col], errors="coerce").mean()
        if "r_mm" in fil and d is not None:
            row["packing_state"], row["inner_filaments"] = packing_state(fil.r_mm, d)
    return row


# the measured diameter's relative error: on the validation series (2026-12-16, d = 8 voxels) it came out 1.2%
# small; where the diameter is given, the filaments' own tolerance is of that order too
DIAMETER_ERROR = 0.012


def _propagated(f, values, errors) -> float:
    """The error of ``f(*values)`` from independent ``errors`` of its arguments (first-order, each derivative by a
    forward step of 1e-4 of the value)."""
    value = f(*values)
    parts = []
    for k, (x, err) in enumerate(zip(values, errors)):
        moved = list(values)
        moved[k] = x + 1e-4 * x
        parts.append((f(*moved) - value) / (1e-4 * x) * err)
    return float(np.sqrt(np.sum(np.square(parts))))


def contact_from_series(table: pd.DataFrame) -> pd.DataFrame:
    """Contact and the radial instability, per n, from the scans of a series table.

    Before contact (scans where no two filaments touch in any slice, ``contact_slices == 0``) the
    filaments are straight generators of a hyperboloid: the radius of the central section (``R_g_mm``,
    every filament at one radius there) is its waist ``R_0 cos(theta/2)`` and the clamp distance
    ``L_mm`` is ``sqrt(L_0^2 - 4 R_0^2 sin^2(theta/2))`` (Eq. (5)). ``R0_fit_mm`` is R_0 by least
    squares over those scans, ``L0_fit_mm`` the mean L_0 they imply (with the clamp radius given,
    else NaN), each with its standard error from the scatter over two scans or more. Then:

    * ``theta_c_deg``: the exact contact of straight filaments (:func:`ctbundle.model.contact_angle`)
      with R0_fit, L0_fit and the scans' mean measured diameter, ``theta_c_se_deg`` propagated from
      the three standard errors (the scatter only: a bias of the measured diameter is not in it; on
      the validation series d came out 1.2% small at 8 voxels and theta_c 0.4 deg high for n = 16
      against an error bar of 0.04 deg). This is the contact the phantoms are built with.
      ``theta_c_err_deg``, its error bar, propagates instead the larger of each input's scatter and
      its own error: R_0's from the scans' calibrated ``R_g_err_mm`` (a weighted fit), the
      diameter's ``DIAMETER_ERROR`` (its accuracy on the validation series), L_0's scatter (L carries
      no error bar). It is propagated, not calibrated against truth as the scans' own error bars are:
      two validation series (n = 4 and 16) cannot tell its coverage.
    * ``theta_c_eq1_deg``: the paper's Eq. (1) with the same R0_fit, L0_fit and diameter, for comparison.
    * ``theta_c_ring_deg``: where the ring closes in the slice, ``2 R sin(pi/n) = d`` with
      R = R0_fit cos(theta/2) (ignores the filaments' inclination, which brings neighbours closer in
      3D than in the slice: 2.8 deg late for n = 16 on the validation series, 0.4 deg for n = 4).
    * ``no_contact_last_deg, contact_first_deg``: the scans that bracket the contact, model-free.
    * ``ring_last_deg, disordered_first_deg``: the largest theta whose central section is a ring
      (:func:`packing_state`) and the smallest beyond it that is disordered: the radial instability.
    """
    from .. import model

    rows = []
    done = table[(table.status == "done") & (table.source != "radiogram")]
    for n, g in done.groupby("n"):
        n = int(n)
        row = dict.fromkeys(["scans_before_contact", "R0_fit_mm", "R0_se_mm", "L0_fit_mm", "L0_se_mm",
                             "theta_c_deg", "theta_c_se_deg", "theta_c_err_deg", "theta_c_eq1_deg",
                             "theta_c_ring_deg", "no_contact_last_deg", "contact_first_deg", "ring_last_deg",
                             "disordered_first_deg"],
                            np.nan)
        row["n"] = n
        touching = g.contact_slices.fillna(0) > 0
        before = g[~touching & g.R_g_mm.notna()]
        row["scans_before_contact"] = len(before)
        if len(before):
            row["no_contact_last_deg"] = float(before.theta_deg.max())
        after = g[touching & (g.theta_deg > (before.theta_deg.max() if len(before) else -1.0))]
        if len(after):
            row["contact_first_deg"] = float(after.theta_deg.min())
        d = g.diameter_mm.to_numpy(float)
        d_mean, d_se = float(np.mean(d)), (float(np.std(d, ddof=1) / np.sqrt(len(d))) if len(d) > 1 else 0.0)
        if len(before) and n >= 2:
            half = np.radians(before.theta_deg.to_numpy(float)) / 2.0
            c, r = np.cos(half), before.R_g_mm.to_numpy(float)
            R0 = float(c @ r / (c @ c))
            R0_se = float(np.sqrt(np.sum((r - R0 * c) ** 2) / (len(r) - 1) / (c @ c))) if len(r) > 1 else np.nan
            row.update(R0_fit_mm=R0, R0_se_mm=R0_se)
            # R_0's error from the scans' own error bars: the weighted least squares' 1 / sqrt(sum c^2 / err^2)
            r_err = before.R_g_err_mm.to_numpy(float) if "R_g_err_mm" in before else np.full(len(r), np.nan)
            R0_err = float(1.0 / np.sqrt(np.sum(c**2 / r_err**2))) if np.all(r_err > 0) else np.nan
            ring = d_mean / (2.0 * math.sin(math.pi / n) * R0)
            if 0 < ring < 1:
                row["theta_c_ring_deg"] = math.degrees(2.0 * math.acos(ring))
            L = before.L_mm.to_numpy(float)
            if np.isfinite(L).all():
                L0s = np.sqrt(L**2 + 4.0 * R0**2 * np.sin(half) ** 2)
                L0 = float(L0s.mean())
                L0_se = float(np.std(L0s, ddof=1) / np.sqrt(len(L0s))) if len(L0s) > 1 else np.nan
                row.update(L0_fit_mm=L0, L0_se_mm=L0_se)

                def theta_c(dd, RR, LL):
                    return math.degrees(model.contact_angle(n, dd, RR, LL))

                try:
                    value = theta_c(d_mean, R0, L0)
                except ValueError:
                    value = np.nan
                row["theta_c_deg"] = value
                with contextlib.suppress(ValueError):
                    row["theta_c_eq1_deg"] = math.degrees(model.contact_angle_eq1(n, d_mean, R0, L0))
                if np.isfinite(value):
                    inputs = (d_mean, R0, L0)
                    if np.isfinite(R0_se) and np.isfinite(L0_se):
                        row["theta_c_se_deg"] = _propagated(theta_c, inputs, (d_se, R0_se, L0_se))
                    # NaN where one is unknown (L_0's scatter from a single scan)
                    row["theta_c_err_deg"] = _propagated(theta_c, inputs, (
                        np.fmax(d_se, DIAMETER_ERROR * d_mean), np.fmax(R0_se, R0_err), L0_se))
        states = g[g.packing_state.isin(["ring", "disordered"])].sort_values("theta_deg")
        rings = states[states.packing_state == "ring"]
        if len(rings):
            row["ring_last_deg"] = float(rings.theta_deg.max())
            later = states[(states.packing_state == "disordered") & (states.theta_deg > row["ring_last_deg"])]
            if len(later):
                row["disordered_first_deg"] = float(later.theta_deg.min())
        rows.append(row)
    columns = ["n", "scans_before_contact", "R0_fit_mm", "R0_se_mm", "L0_fit_mm", "L0_se_mm", "theta_c_deg",
               "theta_c_se_deg", "theta_c_err_deg", "theta_c_eq1_deg", "theta_c_ring_deg", "no_contact_last_deg",
               "contact_first_deg", "ring_last_deg", "disordered_first_deg"]
    return pd.DataFrame(rows, columns=columns)


def series_table(scans: pd.DataFrame, out, status: dict | None = None) -> pd.DataFrame:
    """The series table from the per-scan ``summary.json`` (CT) and ``radiogram.json`` files in
    ``out/scans/`` (one row per scan of the manifest, in its order), with each scan's run status where
    known."""
    out = Path(out)
    status = status or {}
    rows = []
    for scan in scans.to_dict("records"):
        folder = out / "scans" / scan["label"]
        saved = folder / RESULT_FILE[scan["command"]]
        summary = json.loads(saved.read_text()) if saved.is_file() else None
        row = _scan_row(scan["label"], scan["n"], scan["theta_deg"], scan["command"], summary,
                        status.get(scan["label"]))
        if summary is not None and scan["command"] == "analyze" and (folder / "contacts.csv").is_file():
            # slices where any two filaments touch, over the whole scan (a bundle shorter than 2 d is
            # reported as none, but its filaments touch: the scan is past contact)
            row["contact_slices"] = int(pd.read_csv(folder / "contacts.csv", usecols=["z"]).z.nunique())
        row["path"] = scan["path"]
        rows.append(row)
    return pd.DataFrame(rows, columns=SERIES_COLUMNS)


def draw_series(out) -> list[Path]:
    """The sweep figures of a series folder (from ``series.csv`` and the per-scan ``filaments.csv``) and
    ``series.html``.

    Parameters
    ----------
    out : str or Path
        A folder :func:`run_series` wrote.

    Returns
    -------
    list of Path
        The files written. See the example of :func:`run_series`.
    """
    from ._figures import draw_all

    return draw_all(Path(out))
