"""Figures, renderings, geometry files and ``report.html`` from the saved results of ``ctbundle analyze``.

:func:`render_results` reads an analysis folder (``summary.json``, ``tracks.csv``,
``filaments.csv``, ``profiles.csv``) and writes beside them:

* ``figures/*.png`` -- the paper-style plots of :mod:`ctbundle.report`;
* ``renders/tubes.png`` (tubes coloured by phi, with the segmented surface when the
  volume is at hand), ``renders/slab.png`` (the central section along the axis),
  optionally ``renders/turntable.gif`` / ``.mp4``;
* ``centrelines.vtp`` (ParaView), ``meshes/filaments.<fmt>`` and, with the volume,
  ``meshes/surface.<fmt>``;
* ``report.html`` -- one self-contained page (images embedded) with the run's
  parameters, the summary numbers, the per-filament table, every figure and
  rendering, and the warnings and flags.

``render_3d=False`` (``--no-render``) keeps the figures and the report and skips
the 3D part (renderings, meshes, ``.vtp``).
"""

from __future__ import annotations

import base64
import html
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd

from . import _figures as figures
from .._shared.describe import fmt, pm
from .._shared.flags import explain

__all__ = ["SavedResults", "load_results", "render_results", "write_report"]


@dataclass(frozen=True)
class SavedResults:
    """The tables of an analysis folder."""

    folder: Path
    summary: dict
    tracks: pd.DataFrame
    filaments: pd.DataFrame
    profiles: pd.DataFrame
    slices: pd.DataFrame | None = None   # slices.csv, where the folder has it
    worst: dict | None = None            # the arrays of worst_slice.npz, where the folder has it


def load_results(folder) -> SavedResults:
    """Read an analysis folder written by ``ctbundle analyze`` (a ValueError naming what is missing).

    Parameters
    ----------
    folder : str or Path

    Returns
    -------
    SavedResults
        ``summary`` (summary.json), ``tracks``, ``filaments``, ``profiles`` and, where present, the
        other tables.

    Examples
    --------
    >>> import tempfile, pathlib, ctbundle as cb
    >>> vol, truth = cb.make_phantom(n_filaments=2, theta_deg=720, voxel_size_mm=0.5, rng=1)
    >>> out = cb.write_results(cb.analyze_volume(vol, truth.voxel_size_mm, n_filaments=2, diameter_mm=2.5),
    ...                        pathlib.Path(tempfile.mkdtemp()) / "res")
    >>> saved = cb.load_results(out)
    >>> saved.summary["n_filaments"], len(saved.filaments)
    (2, 2)
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"{folder}: not a folder of ctbundle analyze results")
    needed = ("summary.json", "tracks.csv", "filaments.csv", "profiles.csv")
    missing = [name for name in needed if not (folder / name).is_file()]
    if missing:
        raise ValueError(f"{folder}: missing {', '.join(missing)}; run ctbundle analyze with --out {folder} first")
    try:
        summary = json.loads((folder / "summary.json").read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{folder / 'summary.json'}: not readable JSON ({exc}); run ctbundle analyze with "
                         f"--out {folder} again") from None
    tracks = pd.read_csv(folder / "tracks.csv")
    for col in ("s_mm", "r_mm", "phi_deg", "region"):
        if col not in tracks:
            raise ValueError(f"{folder / 'tracks.csv'}: no {col} column; it comes from ctbundle analyze, "
                             f"not ctbundle track")
    slices = pd.read_csv(folder / "slices.csv") if (folder / "slices.csv").is_file() else None
    worst = None
    if (folder / "worst_slice.npz").is_file():
        with np.load(folder / "worst_slice.npz") as npz:
            worst = {key: npz[key] for key in npz.files}
    return SavedResults(folder, summary, tracks, pd.read_csv(folder / "filaments.csv"),
                        pd.read_csv(folder / "profiles.csv"), slices, worst)


def render_results(folder, *, render_3d: bool = True, volume=None, size=(1200, 900),
                   turntable: Literal["gif", "mp4"] | None = None,
                   mesh_format: Literal["stl", "ply", "obj", "glb"] = "stl",
                   color_by: Literal["phi", "r", "filament"] = "phi", highlight=None,
                   parameters: dict | None = None, name: str | None = None) -> dict:
    """Figures, renderings, geometry files and ``report.html`` for an analysis folder.

    Parameters
    ----------
    folder : str or Path
        Written by :func:`ctbundle.write_results` (``ctbundle analyze``).
    render_3d : bool
        Draw the 3D renderings and meshes (pyvista, trimesh); else the figures and report only.
    volume : array-like (z, y, x), optional
        The scanned array (memory-mapped is fine): adds the segmented surface, at the threshold of
        ``summary.json``, to the tube rendering and the meshes.
    size : (width, height)
        Of the renderings, in pixels.
    turntable : {None, "gif", "mp4"}
        A turntable animation (MP4 needs imageio-ffmpeg).
    mesh_format : {"stl", "ply", "obj", "glb"}
    color_by : {"phi", "r", "filament"}
        What colours the tubes.
    highlight : sequence of int, optional
        Filament ids drawn in colour in the view along the axis.
    parameters : dict, optional
        Shown in the report (the command line's options).
    name : str, optional
        The results' name in the report's title (default the folder's; ``ctbundle analyze`` draws
        into its temporary folder and gives the final one's).

    Returns
    -------
    dict
        ``{"figures": {...}, "renders": {...}, "files": [...], "seconds": {...}}``.

    Examples
    --------
    >>> import tempfile, pathlib, ctbundle as cb
    >>> vol, truth = cb.make_phantom(n_filaments=2, theta_deg=720, voxel_size_mm=0.5, rng=1)
    >>> out = cb.write_results(cb.analyze_volume(vol, truth.voxel_size_mm, n_filaments=2, diameter_mm=2.5),
    ...                        pathlib.Path(tempfile.mkdtemp()) / "res")
    >>> done = cb.render_results(out, render_3d=False)
    >>> (out / "report.html").is_file(), len(done["figures"]) >= 5
    (True, True)
    """
    res = load_results(folder)
    folder = res.folder
    s = res.summary
    spacing = tuple(s["voxel_size_mm"])
    d_mm = float(s["diameter_mm"])
    timing = {}
    start = time.perf_counter()
    figs = figures.plot_all(res.tracks, res.filaments, res.profiles, s, folder / "figures", highlight=highlight,
                            slices=res.slices, worst=res.worst)
    timing["figures"] = time.perf_counter() - start
    renders, files, notes = {}, [], []
    if render_3d:
        from . import _render as render

        start = time.perf_counter()
        surface = None
        if volume is not None:
            surface = render.surface_mesh(volume, float(s["tracking"]["threshold"]), spacing)
        renders["tubes.png"] = (f"tracked filaments coloured by {color_by}"
                                + (", segmented surface behind" if surface is not None else ""),
                                render.render_tubes(res.tracks, spacing, d_mm, folder / "renders" / "tubes.png",
                                                    size=size, color_by=color_by, surface=surface))
        if s.get("bundle"):
            renders["slab.png"] = ("central 5 mm of the bundle seen along the twist axis, coloured by phi",
                                   render.render_slab(res.tracks, spacing, d_mm, s["axis"]["direction"],
                                                      folder / "renders" / "slab.png", size=(size[1], size[1])))
        else:
            notes.append("no bundle region: no central slab rendering")
        if turntable:
            renders[f"turntable.{turntable}"] = ("turntable", render.turntable(
                res.tracks, spacing, d_mm, folder / "renders" / f"turntable.{turntable}", color_by=color_by))
        timing["renders"] = time.perf_counter() - start
        start = time.perf_counter()
        render.centrelines(res.tracks, spacing).save(str(folder / "centrelines.vtp"))
        files.append(folder / "centrelines.vtp")
        files.append(render.export_mesh(render.filament_meshes(res.tracks, spacing, d_mm),
                                        folder / "meshes" / f"filaments.{mesh_format}"))
        if surface is not None:
            files.append(render.export_mesh(surface, folder / "meshes" / f"surface.{mesh_format}"))
        timing["meshes"] = time.perf_counter() - start
    start = time.perf_counter()
    files.append(write_report(res, figs, renders, folder / "report.html", parameters=parameters, name=name,
                              notes=notes + ([] if render_3d else ["3D rendering skipped (--no-render)"])))
    timing["report"] = time.perf_counter() - start
    return {"figures": figs, "renders": renders, "files": files, "seconds": timing}


def _img(path: Path) -> str:
    """The file embedded as a data URI: an image, or a video for an MP4 turntable."""
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    suffix = Path(path).suffix.lower()
    if suffix == ".mp4":
        return f'<video controls loop src="data:video/mp4;base64,{data}"></video>'
    mime = "image/gif" if suffix == ".gif" else "image/png"
    return f'<img src="data:{mime};base64,{data}" alt="{html.escape(Path(path).name)}">'


def _fmt(value, spec=".4g"):
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return format(value, spec)
    return html.escape(str(value))


def _q(value, unit: str = "", spec: str = ".3g") -> str:
    """A quantity with its unit, or ``n/a`` alone where it was not measured (never "n/a mm")."""
    return fmt(value, spec, f" {unit}" if unit else "")


# the options a physicist sets, in the order of the work, with their units; the command line's other options
# (reading details, output, progress, rendering) do not change a measured number and are not shown
_MODEL_OPTIONS = (("filament_length", "relaxed filament length L_f", "mm"),
                  ("relaxed_diameter", "relaxed diameter d_0", "mm"), ("shear_modulus", "shear modulus mu", "MPa"),
                  ("poisson", "Poisson ratio nu", ""), ("load", "load per filament F_1", "N"),
                  ("friction", "slider friction F_mu", "N"), ("bundle_radius", "bundle radius R_B (model)", "mm"),
                  ("contacts", "contacts n_c (model)", ""))


def _parameter_rows(parameters: dict, s: dict) -> list[tuple[str, str]]:
    """What was set for this result: the volume, its voxel size, the filaments, the twist and the clamps,
    the model's apparatus and the segmentation, each saying whether it was given or found."""
    p = dict(parameters or {})
    volume = p.get("volume") or (s.get("run") or {}).get("volume")
    given = "given" if p.get("voxel_size") else "from the file"
    rows = [("volume", html.escape(str(volume))) if volume else None,
            ("voxel size (dz, dy, dx)", ", ".join(f"{v:.4g}" for v in s["voxel_size_mm"]) + f" mm ({given})"),
            ("filaments n", f"{s['n_filaments']} ({'given' if p.get('filaments') else 'inferred from the volume'})"),
            ("diameter d", f"{s['diameter_mm']:.3f} mm ("
                           + ("given" if p.get("diameter") else "learned from isolated sections") + ")")]
    m = s.get("model") or {}
    rows.append(("applied twist theta", _q(p.get("theta"), "deg", "g") if p.get("theta") is not None
                 else "not given: no comparison with the model"))
    if p.get("theta_c") is not None:
        rows.append(("contact angle theta_c", f"{p['theta_c']:g} deg (given)"))
    elif m.get("theta_c_used_deg") is not None:
        rows.append(("contact angle theta_c", f"{m['theta_c_used_deg']:.1f} deg ({html.escape(m['theta_c_source'])})"))
    rows.append(("clamp radius R_0", _q(p.get("clamp_radius"), "mm", "g") if p.get("clamp_radius") is not None
                 else "not given: no clamp distance L, Eq. (9) or torque"))
    if p.get("theta") is not None:
        model = [f"{label} {p[key]:g}{' ' + unit if unit else ''}" for key, label, unit in _MODEL_OPTIONS
                 if p.get(key) is not None]
        rows.append(("model apparatus", html.escape(str(p.get("setup", "xray"))) + (": " + ", ".join(model)
                                                                                    if model else "")))
    threshold = (s.get("tracking") or {}).get("threshold")
    rows.append(("threshold", f"{p['threshold']:g} (given)" if p.get("threshold") is not None
                 else f"{_q(threshold, '', '.4g')} (automatic)"))
    rows.append(("denoising", f"{html.escape(str(p.get('denoise', 'gaussian')))}, sigma {p.get('sigma', 1.0):g} px"))
    if p.get("allow_incomplete"):
        rows.append(("incomplete tracks", "measured anyway (allow_incomplete)"))
    return [r for r in rows if r is not None]


def _alpha_text(s: dict) -> str:
    """alpha_f with its spread, over how many fan-outs, why the others have none, the outliers left out."""
    text = f"{pm(s.get('alpha_f_deg'), s.get('alpha_f_err_deg'), ' deg', '.2f')} " \
           f"(spread {_q(s.get('alpha_f_spread_deg'), 'deg', '.2f')})"
    if "alpha_f_count" in s:  # (results written before 2026-12-17 do not count them)
        text += f" over {s['alpha_f_count']} of {s.get('fanouts', 2 * s['n_filaments'])} fan-outs"
    missing = s.get("alpha_f_missing") or {}
    if missing:
        text += "; none measured: " + ", ".join(f"{v} {html.escape(k.replace('_', ' '))}" for k, v in missing.items())
    outliers = s.get("fanout_outliers") or []
    if outliers:
        text += "; left out as outliers: " + ", ".join(f"filament {o['filament']} {o['end']} end "
                                                        f"({o['alpha_deg']:.1f} deg)" for o in outliers)
    return text


def _summary_rows(s: dict) -> list[tuple[str, str]]:
    b = s.get("bundle")
    c = s["central"]
    # every number with its error bar (one standard deviation, calibrated on phantoms), both rounded to it
    rows = [("twist axis tilt", pm(s["axis"]["tilt_deg"], s["axis"].get("tilt_err_deg"), " deg", ".2f")),
            ("bundle", "none (hyperboloid regime)" if not b else
             f"slices {b['z_start']}-{b['z_end']}, L_B {'>=' if b.get('length_is_lower_bound') else '='} "
             f"{pm(b['length_mm'], b.get('length_err_mm'), ' mm', '.2f')}"
             + (" (the field of view cuts the bundle)" if b.get('length_is_lower_bound') else "")),
            ("central cross-section", f"slice {c['z']}: " + ", ".join(
                f"{k} = {pm(c[k + '_mm'], c.get(k + '_err_mm'), ' mm')}" for k in ("R_g", "R_min", "R_max"))),
            ("Omega_B (Eq. 2)", "n/a" if s.get("twist_rate_rad_per_mm") is None else
             f"{pm(s['twist_rate_rad_per_mm'], s.get('twist_rate_err_rad_per_mm'), ' rad/mm', '.4f')} (the fit's "
             f"standard error alone {s['twist_rate_se_rad_per_mm']:.4f}: the filaments' scatter about Eq. (2))"),
            ("twist handedness", {"right": "right-handed", "left": "left-handed"}.get(
                s.get("twist_handedness"), "undecided (the filaments disagree)") + " (frame x = column, y = row, "
                "z = slice)"),
            ("alpha_f", _alpha_text(s)),
            ("clamp distance L", _q(s.get("length_mm"), "mm", ".2f")),
            ("contacts per cross-section", pm((s.get("contacts") or {}).get("mean_per_section"),
                                              (s.get("contacts") or {}).get("mean_per_section_err"), "", ".1f"))]
    m = s.get("model") or {}
    if "skipped" in m:
        rows.append(("model comparison", html.escape(m["skipped"])))
    elif m:
        rows.append(("theta, theta_c", f"{m['theta_deg']:g} deg; {m['theta_c_eq1_deg']:.1f} deg (Eq. 1), "
                                       f"{m['theta_c_exact_deg']:.1f} deg (exact), "
                                       f"used {m['theta_c_used_deg']:.1f} deg"))
        if m.get("twist_rate"):
            tw = m["twist_rate"]
            rows.append(("Omega_B measured / predicted", f"{_q(tw['measured_rad_per_mm'], '', '.4f')} / "
                                                         f"{_q(tw['predicted_rad_per_mm'], '', '.4f')} rad/mm"))
        rows.append(("alpha_f measured / predicted", f"{_q(m['alpha_f_deg']['measured'], 'deg', '.2f')} / "
                                                     f"{_q(m['alpha_f_deg']['predicted'], 'deg', '.2f')}"))
        tq = m.get("torque_Nmm")
        if tq and "eq12" in tq:
            rows.append(("torque", f"{tq['eq12']:.2f} N mm (Eq. 12), {tq['eq13_tight']:.2f} N mm (Eq. 13, tight "
                                   f"bundle), tension {tq['tension_per_filament_N']:.3f} N per filament, "
                                   f"L = {tq['clamp_distance_mm']:.1f} mm"))
        elif tq:
            rows.append(("torque", f"{tq['eq4']:.2f} N mm before contact (Eq. 4), "
                                   f"L = {tq['clamp_distance_mm']:.1f} mm"))
        for note in m.get("notes", []):
            rows.append(("model note", html.escape(note)))
    return rows


# the filaments table up front: the columns a reader compares with the paper, rounded to what they can be trusted
# to (radii to 0.01 mm: the tracked centres' 0.03 mm; angles to 0.1 deg: the 1 deg targets; migration to 0.01)
_FILAMENT_SHOWN = (("filament", "filament", "{:.0f}"), ("r_mm", "r (mm)", "{:.2f}"), ("phi_deg", "phi (deg)", "{:.1f}"),
                   ("alpha_low", "alpha low end (deg)", None), ("alpha_high", "alpha high end (deg)", None),
                   ("alpha_predicted_deg", "Eq. (9) (deg)", "{:.1f}"), ("mean_position", "Ybar", "{:.2f}"),
                   ("rms_deviation", "D", "{:.3f}"))
# the error column beside a shown value (the cell reads "value +- err", rounded to the error bar)
_ERROR_OF = {"r_mm": "r_err_mm", "phi_deg": "phi_err_deg", "mean_position": "mean_position_err",
             "rms_deviation": "rms_deviation_err"}


def _alpha_cell(row, end: str) -> str:
    value, reason = row.get(f"alpha_{end}_deg"), row.get(f"alpha_{end}_reason")
    if value is None or not np.isfinite(value):
        return f"<span class=\"why\">{html.escape(str(reason or 'n/a').replace('_', ' '))}</span>"
    cell = pm(value, row.get(f"alpha_{end}_err_deg"), "", ".1f")
    if bool(row.get(f"alpha_{end}_outlier")):
        cell += " <span class=\"flag\">(outlier, left out)</span>"
    return cell


def _filament_table(filaments) -> str:
    """The short table (fits the page) and, folded, every column of filaments.csv (scrolling in its box)."""
    shown = [(key, label, spec) for key, label, spec in _FILAMENT_SHOWN   # empty columns left out
             if key in ("alpha_low", "alpha_high") or (key in filaments and filaments[key].notna().any())]
    head = "".join(f"<th>{label}</th>" for _, label, _ in shown)
    body = []
    for row in filaments.to_dict("records"):
        cells = []
        for key, _, spec in shown:
            if key in ("alpha_low", "alpha_high"):
                cells.append(_alpha_cell(row, key.split("_")[1]))
            elif key in row:
                v = row[key]
                missing = v is None or (isinstance(v, float) and not np.isfinite(v))
                err = row.get(_ERROR_OF.get(key, ""))
                cells.append("" if missing else pm(v, err, "", spec[2:-1]) if err is not None and np.isfinite(err)
                             else spec.format(v))
        body.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    full = filaments.to_html(index=False, float_format=lambda v: f"{v:.3f}", na_rep="", border=0)
    return (f"<table class=\"filaments\"><tr>{head}</tr>{''.join(body)}</table>"
            "<details><summary>every column of filaments.csv</summary>"
            f"<div class=\"scroll\">{full}</div></details>")


def write_report(res: SavedResults, figs: dict, renders: dict, path, *, parameters: dict | None = None,
                 notes=(), name: str | None = None) -> Path:
    """One self-contained HTML page: parameters, summary, per-filament table, figures, renderings, flags."""
    s = res.summary
    name = name or res.folder.name
    parts = ["<!DOCTYPE html>", "<html lang=\"en\"><head><meta charset=\"utf-8\">",
             f"<title>ctbundle report: {html.escape(name)}</title>",
             "<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto;color:#222}"
             "table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ccc;padding:2px 6px}"
             "img{max-width:100%;margin:0.5em 0}figure{margin:1em 0}.flag{color:#a00}.why{color:#777}"
             ".scroll{overflow-x:auto;max-width:100%}details{margin:0.5em 0}</style></head><body>",
             f"<h1>ctbundle report: {html.escape(name)}</h1>"]
    parts.append("<h2>Parameters</h2><table>")
    parts += [f"<tr><th>{k}</th><td>{v}</td></tr>" for k, v in _parameter_rows(parameters, s)]
    parts.append("</table>")
    parts.append("<h2>Summary</h2><table>")
    parts += [f"<tr><th>{html.escape(k)}</th><td>{v}</td></tr>" for k, v in _summary_rows(s)]
    parts.append("</table>")
    parts.append("<h2>Warnings and quality flags</h2>")
    flags, warnings = s.get("flags", []), s.get("warnings", [])
    if not flags and not warnings and not notes:
        parts.append("<p>none</p>")
    parts.append("<ul>" + "".join(f"<li class=\"flag\"><b>{html.escape(f)}</b>: {html.escape(explain(f))}</li>"
                                  for f in flags)
                 + "".join(f"<li>{html.escape(w)}</li>" for w in warnings)
                 + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>")
    parts.append("<h2>Filaments</h2>")
    parts.append(_filament_table(res.filaments))
    for title, items in (("Figures", figs), ("Renderings", renders)):
        if items:
            parts.append(f"<h2>{title}</h2>")
            for name, (caption, file) in items.items():
                parts.append(f"<figure id=\"{html.escape(name)}\">{_img(file)}"
                             f"<figcaption>{html.escape(caption)} ({html.escape(name)})</figcaption></figure>")
    parts.append("<p><small>written by ctbundle; images are embedded, and also in figures/ and renders/ "
                 "beside this file</small></p></body></html>")
    path = Path(path)
    tmp = path.with_suffix(".html.tmp")
    tmp.write_text("\n".join(parts), encoding="utf-8")
    tmp.replace(path)
    return path
