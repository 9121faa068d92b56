"""The sweep figures of a series (as the paper draws them) and ``series.html``, from saved results only.

Each figure has one colour per n and its units on the axes: R_g, R_min and R_max against theta
(Fig. "rbundle"); phi_i against r_i for every scan with the lines of Eq. (2) (Fig.
"x_ray_inclination" a); measured against Eq. (2) phi_i for all scans with the unit line (b);
alpha_f and phi_f against theta with their ranges shaded (Fig. "alpha"); L, L_B and R_B/d against
theta (Fig. 3) with the energy model's curves; the hyperboloid's waist before contact against
R_0 cos(theta/2) (Fig. 2a). CT scans are filled markers joined by lines, radiograms (side views)
open markers. Scans without a bundle (before contact) have no L_B, Omega_B or phi and are left out
of those panels, not drawn as zero.
"""

from __future__ import annotations

import base64
import html
import math
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

import numpy as np
import pandas as pd

FIGURES = {"radii_vs_theta.png": "R_g, R_min and R_max at the central section against theta",
           "phi_vs_r.png": "phi_i against r_i, with Eq. (2): tan(phi_i) = (theta - theta_c) r_i / L_B",
           "phi_vs_eq2.png": "measured phi_i against Eq. (2), every scan",
           "alpha_phi_vs_theta.png": "alpha_f and phi_f against theta (shaded: their ranges)",
           "lengths_vs_theta.png": "L, L_B and R_B / d against theta (filled: CT, open: radiograms; thin lines: "
                                   "the energy model with each n's model parameters, its R_B being the helix "
                                   "radius it is given, not the outer surface a side view sees)",
           "envelope_vs_theta.png": "before contact: the hyperboloid's waist against R_0 cos(theta/2) "
                                    "(filled: R_g of CT scans, open: radiograms)"}


def _colours(ns):
    import matplotlib

    cmap = matplotlib.colormaps["viridis"]
    ns = sorted(set(int(n) for n in ns))
    return {n: cmap(0.1 + 0.8 * k / max(len(ns) - 1, 1)) for k, n in enumerate(ns)}


def _filaments(out: Path, label: str) -> pd.DataFrame | None:
    path = out / "scans" / label / "filaments.csv"
    return pd.read_csv(path) if path.is_file() else None


@dataclass
class _Series:
    """What every sweep figure reads: the folder, the table, its finished CT scans (``done``), radiograms
    (``sides``) and bundles, one colour per n, the energy model's curves and each bundle's filaments.csv."""

    out: Path
    table: pd.DataFrame
    done: pd.DataFrame
    sides: pd.DataFrame
    bundled: pd.DataFrame
    colours: dict
    models: dict
    fils: dict
    ns: list

    def panels(self):
        """One panel per n."""
        import matplotlib.pyplot as plt

        return plt.subplots(1, max(len(self.ns), 1), figsize=(4 * max(len(self.ns), 1), 3.6), squeeze=False)


def _series(out: Path) -> _Series:
    table = pd.read_csv(out / "series.csv")
    if "source" not in table:  # a table written before radiograms joined the series
        table["source"] = "ct"
        table["regime"] = np.where(table.L_B_mm.notna(), "bundle", "hyperboloid")
    finished = table[table.status == "done"].sort_values(["n", "theta_deg"])
    done, sides = finished[finished.source != "radiogram"], finished[finished.source == "radiogram"]
    bundled = done[done.L_B_mm.notna()]  # phi_i and phi_f belong to a bundle (after contact)
    return _Series(out=out, table=table, done=done, sides=sides, bundled=bundled, colours=_colours(table.n),
                   models=_model_curves(out, done),
                   fils={label: _filaments(out, label) for label in bundled.label},  # each read once
                   ns=sorted(done.n.unique()))


def _radii_vs_theta(s: _Series):
    """R_g, R_min, R_max against theta."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for n, g in s.done.groupby("n"):
        c = s.colours[n]
        ax.plot(g.theta_deg, g.R_g_mm, "o-", color=c, label=f"n = {n}: R_g")
        ax.fill_between(g.theta_deg, g.R_min_mm, g.R_max_mm, color=c, alpha=0.2, lw=0)
        ax.plot(g.theta_deg, g.R_max_mm, "^", color=c, ms=4)
        ax.plot(g.theta_deg, g.R_min_mm, "v", color=c, ms=4)
    ax.set(xlabel="theta (deg)", ylabel="radius (mm)", title="R_g (line), R_max (^), R_min (v)")
    ax.legend(fontsize=7)
    return fig


def _phi_vs_r(s: _Series):
    """phi_i against r_i, with Eq. (2)."""
    import matplotlib

    fig, axes = s.panels()
    cmap = matplotlib.colormaps["plasma"]
    thetas = s.done.theta_deg.to_numpy(float)
    span = (thetas.min(), thetas.max()) if len(thetas) else (0.0, 1.0)
    for ax, n in zip(axes[0], s.ns):
        for scan in s.bundled[s.bundled.n == n].itertuples():
            fil = s.fils[scan.label]
            if fil is None or not fil.phi_deg.notna().any():
                continue
            c = cmap(0.85 * (scan.theta_deg - span[0]) / max(span[1] - span[0], 1e-9))
            ax.plot(fil.r_mm, fil.phi_deg, "o", color=c, ms=4, label=f"{scan.theta_deg:g} deg")
            omega = scan.omega_predicted_rad_per_mm if np.isfinite(scan.omega_predicted_rad_per_mm) else \
                scan.omega_rad_per_mm
            if np.isfinite(omega):
                r = np.linspace(0, max(fil.r_mm.max(), 1e-3) * 1.05, 50)
                ax.plot(r, np.degrees(np.arctan(omega * r)), ":", color=c)
        ax.set(xlabel="r_i (mm)", ylabel="phi_i (deg)", title=f"n = {n}")
        ax.legend(fontsize=7)
    return fig


def _phi_vs_eq2(s: _Series):
    """Measured phi_i against Eq. (2), every scan."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    top = 1.0
    for scan in s.bundled.itertuples():
        fil = s.fils[scan.label]
        if fil is None or "phi_predicted_deg" not in fil or not fil.phi_predicted_deg.notna().any():
            continue
        ax.plot(fil.phi_predicted_deg, fil.phi_deg, "o", ms=3, color=s.colours[scan.n])
        top = max(top, float(np.nanmax(fil[["phi_deg", "phi_predicted_deg"]].to_numpy())))
    ax.plot([0, top], [0, top], "k--", lw=1)
    for n, c in s.colours.items():
        ax.plot([], [], "o", color=c, label=f"n = {n}")
    ax.set(xlabel="phi_i from Eq. (2) (deg)", ylabel="measured phi_i (deg)")
    ax.legend(fontsize=7)
    return fig


def _alpha_phi_vs_theta(s: _Series):
    """alpha_f and phi_f against theta, their ranges shaded."""
    fig, axes = s.panels()
    for ax, n in zip(axes[0], s.ns):
        g = s.done[s.done.n == n]
        ax.plot(g.theta_deg, g.alpha_f_deg, "s-", color="tab:blue", label="alpha_f")
        ax.fill_between(g.theta_deg, g.alpha_f_deg - g.alpha_f_spread_deg, g.alpha_f_deg + g.alpha_f_spread_deg,
                        color="tab:blue", alpha=0.2, lw=0)
        b = s.bundled[s.bundled.n == n]
        ax.plot(b.theta_deg, b.phi_mean_deg, "o-", color="m", label="phi_f")
        ax.fill_between(b.theta_deg, b.phi_min_deg, b.phi_max_deg, color="m", alpha=0.2, lw=0)
        ax.set(xlabel="theta (deg)", ylabel="inclination (deg)", title=f"n = {n}")
        ax.legend(fontsize=7)
    return fig


def _lengths_vs_theta(s: _Series):
    """L, L_B and R_B / d against theta (Fig. 3), with the energy model."""
    import matplotlib.pyplot as plt

    fig, (a0, a1, a2) = plt.subplots(1, 3, figsize=(13, 3.6))
    for n in sorted(set(s.done.n) | set(s.sides.n)):
        c, g, side = s.colours[n], s.done[s.done.n == n], s.sides[s.sides.n == n]
        a0.plot(g.theta_deg, g.L_mm, "o-", color=c, label=f"n = {n}")
        a1.plot(g.theta_deg, g.L_B_mm, "o-", color=c, label=f"n = {n}")
        a2.plot(g.theta_deg, g.R_B_mm / g.diameter_mm, "o-", color=c, label=f"n = {n}")
        a0.plot(side.theta_deg, side.L_mm, "o", mfc="none", color=c)
        a1.plot(side.theta_deg, side.L_B_mm.where(side.L_B_mm > 0), "o", mfc="none", color=c)
        a2.plot(side.theta_deg, side.R_B_mm / side.diameter_mm, "o", mfc="none", color=c)
        if n in s.models:
            m = s.models[n]
            a0.plot(m.theta_deg, m.L_mm, "-", color=c, lw=0.8, alpha=0.6)
            a1.plot(m.theta_deg, m.L_B_mm, "-", color=c, lw=0.8, alpha=0.6)
            a2.plot(m.theta_deg, m.R_B_over_d, "--", color=c, lw=0.8, alpha=0.6)
    a0.set(xlabel="theta (deg)", ylabel="L (mm)")
    a1.set(xlabel="theta (deg)", ylabel="L_B (mm)")
    a2.set(xlabel="theta (deg)", ylabel="R_B / d", title="dashed: the energy model's helix radius (a parameter)")
    a2.title.set_fontsize(8)
    a0.plot([], [], "k-", lw=0.8, alpha=0.6, label="energy model")
    a0.plot([], [], "ko", mfc="none", label="radiogram")
    a0.legend(fontsize=7)
    return fig


def _envelope_vs_theta(s: _Series):
    """The hyperboloid's waist before contact (Fig. 2a); None without a scan before contact."""
    import matplotlib.pyplot as plt

    before = s.done[s.done.regime == "hyperboloid"]
    side_before = s.sides[s.sides.regime == "hyperboloid"]
    if not (len(before) or len(side_before)):
        return None
    # the fits run_series wrote beside the table (series.contact_from_series)
    contact = s.out / "contact.csv"
    fits = pd.read_csv(contact).set_index("n") if len(before) and contact.is_file() else pd.DataFrame()
    fig, ax = plt.subplots(figsize=(6, 4))
    for n in sorted(set(before.n) | set(side_before.n)):
        c, g, side = s.colours[n], before[before.n == n], side_before[side_before.n == n]
        ax.plot(g.theta_deg, g.R_g_mm, "o", color=c, label=f"n = {n}: CT")
        ax.plot(side.theta_deg, side.waist_mm, "s", mfc="none", color=c, label=f"n = {n}: radiogram")
        R0 = fits.R0_fit_mm.get(n, np.nan) if len(fits) else np.nan
        if not np.isfinite(R0):
            R0 = _clamp_radius(s.out, side.label)
        if np.isfinite(R0):
            theta = np.linspace(0.0, 180.0, 100)
            ax.plot(theta, R0 * np.cos(np.radians(theta) / 2), "-", color=c, lw=0.8,
                    label=f"R_0 cos(theta/2), R_0 = {R0:.2f} mm")
    ax.set(xlabel="theta (deg)", ylabel="waist radius (mm)", title="the hyperboloid before contact")
    ax.legend(fontsize=7)
    return fig


# each figure of FIGURES, by file name: the function that draws it from the series (None: nothing to draw)
DRAW = {"radii_vs_theta.png": _radii_vs_theta, "phi_vs_r.png": _phi_vs_r, "phi_vs_eq2.png": _phi_vs_eq2,
        "alpha_phi_vs_theta.png": _alpha_phi_vs_theta, "lengths_vs_theta.png": _lengths_vs_theta,
        "envelope_vs_theta.png": _envelope_vs_theta}


def draw_all(out: Path) -> list[Path]:
    """Every figure of :data:`FIGURES` (drawn by :data:`DRAW`) into ``out/figures/``, and ``out/series.html``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = _series(out)
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    written = []
    for name, draw in DRAW.items():
        fig = draw(series)
        if fig is None:
            continue
        path = fig_dir / name
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        written.append(path)
    page = out / "series.html"
    page.write_text(_html(series.table, fig_dir, out))
    written.append(page)
    return written


def _fmt(value) -> str:
    """A table cell: numbers to 4 significant digits, missing values empty."""
    if isinstance(value, (float, np.floating)):
        return "" if not math.isfinite(value) else f"{value:.4g}"
    return html.escape(str(value))


def _model_curves(out: Path, done: pd.DataFrame) -> dict:
    """Per n, the energy model along theta (:func:`ctbundle.model.model_table`) with the model parameters
    of that n's first CT scan (its summary.json): ``theta_deg, L_mm, L_B_mm`` (the bundle's projected
    length, ``cL_B L / cL``: the helix and the fan-outs share one inclination, Eq. (24)) and
    ``R_B_over_d``; empty where a scan has none."""
    import json

    from ..model import ModelParams, model_table

    curves = {}
    for n, g in done.groupby("n"):
        for label in g.label:
            path = out / "scans" / label / "summary.json"
            params = (json.loads(path.read_text()).get("model") or {}).get("parameters") if path.is_file() else None
            if params:
                break
        else:
            continue
        try:
            p = ModelParams(**params)
            theta = np.radians(np.linspace(0.0, max(float(g.theta_deg.max()), 1.0), 120))
            t = model_table(p, theta)
        except (ValueError, TypeError, ArithmeticError):
            continue
        after = t.regime == "bundle"
        L_B = np.where(after, t.bundle_curvilinear_mm * t.L_mm / np.hypot(t.L_mm, t.W_mm), np.nan)
        curves[int(n)] = pd.DataFrame({"theta_deg": t.theta_deg, "L_mm": t.L_mm, "L_B_mm": L_B,
                                       "R_B_over_d": np.where(after, p.bundle_radius() / p.d_mm, np.nan)})
    return curves


def _clamp_radius(out: Path, labels) -> float:
    """The clamp radius recorded with a radiogram's results, NaN if none."""
    import json

    for label in labels:
        path = out / "scans" / label / "radiogram.json"
        if path.is_file():
            value = (json.loads(path.read_text()).get("inputs") or {}).get("clamp_radius_mm")
            if value:
                return float(value)
    return float("nan")


def _html(table: pd.DataFrame, fig_dir: Path, out: Path) -> str:
    cols = ["label", "source", "n", "theta_deg", "status", "regime", "L_B_mm", "L_mm", "waist_mm", "R_g_mm",
            "R_min_mm", "R_max_mm", "R_B_mm",
            "omega_rad_per_mm", "omega_predicted_rad_per_mm", "alpha_f_deg", "phi_mean_deg", "packing_state",
            "flags", "error"]
    head = "".join(f"<th>{c}</th>" for c in cols)
    body = []
    for row in table.itertuples(index=False):
        cells = []
        for c in cols:
            value = getattr(row, c)
            text = _fmt(value)
            if c == "label":
                page = next((name for name in ("report.html", "radiogram.png")
                             if (out / "scans" / str(value) / name).is_file()), None)
                if page:
                    # a label is a folder name, not a URL: '#' or '?' in it would cut the link
                    text = f'<a href="scans/{html.escape(quote(str(value)))}/{page}">{text}</a>'
            cells.append(f"<td>{text}</td>")
        cls = "" if row.status == "done" else ' class="bad"'
        body.append(f"<tr{cls}>{''.join(cells)}</tr>")
    figures = []
    for name, caption in FIGURES.items():
        path = fig_dir / name
        if path.is_file():
            data = base64.b64encode(path.read_bytes()).decode()
            figures.append(f'<figure><img src="data:image/png;base64,{data}" alt="{html.escape(caption)}">'
                           f"<figcaption>{html.escape(caption)}</figcaption></figure>")
    n_done = int((table.status == "done").sum())
    contact = ""
    if (out / "contact.csv").is_file():
        c = pd.read_csv(out / "contact.csv")
        head_c = "".join(f"<th>{k}</th>" for k in c.columns)
        rows_c = "".join("<tr>" + "".join(f"<td>{_fmt(v)}</td>" for v in r) + "</tr>"
                         for r in c.itertuples(index=False))
        contact = ("<h2>Contact and the radial instability</h2><p>From the scans before contact (no two "
                   "filaments touching): the hyperboloid's R_0 and L_0 fitted to their waists and lengths, "
                   "theta_c the exact contact of straight filaments with them and the measured diameter (its "
                   "error bar from the fits' scatter only), theta_c_ring where the ring closes in the slice, "
                   "2 R sin(pi/n) = d; the scans that bracket contact; the ring gives way between ring_last_deg "
                   f"and disordered_first_deg.</p><div style=\"overflow-x:auto\"><table><tr>{head_c}</tr>{rows_c}"
                   "</table></div>")
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>ctbundle series</title>
<style>body{{font-family:sans-serif;margin:1.5em;max-width:1200px}} table{{border-collapse:collapse;font-size:12px}}
td,th{{border:1px solid #ccc;padding:2px 5px;text-align:right}} tr.bad{{background:#fde}}
figure{{display:inline-block;margin:0.5em}} img{{max-width:560px}}</style></head><body>
<h1>ctbundle series</h1>
<p>{n_done} of {len(table)} scans analysed; scans without a bundle (before contact) have no L_B, Omega_B or phi.
Radiograms (source radiogram) give the side view's L_B and R_B after contact, the hyperboloid's waist, theta
from it and L before. Each label links to the scan's own report (a radiogram's: its silhouette figure).</p>
<div style="overflow-x:auto"><table><tr>{head}</tr>{''.join(body)}</table></div>
{contact}
{''.join(figures)}
</body></html>
"""
