"""Paper-style figures (matplotlib, Agg: no display needed).

Each function draws one figure from ctbundle's tables and writes it to a file
whose suffix picks the format (PNG, PDF, SVG); axis labels carry units.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_model", "plot_radii", "plot_bundle_radii", "plot_phi_r", "plot_phi_predicted", "plot_alpha",
           "plot_migration", "plot_contacts", "plot_axis_view", "plot_model_fit", "plot_worst_slice", "plot_all"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150, bbox_inches="tight")
    _pyplot().close(fig)
    return path


def plot_model(table, params, path) -> Path:
    """L/L_0, torque and the energy contributions against theta (a :func:`ctbundle.model.model_table`)."""
    plt = _pyplot()
    theta = table.theta_deg.to_numpy()
    theta_c = np.degrees(params.theta_c_energy())
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), constrained_layout=True)
    ax = axes[0]
    ax.plot(theta, table.L_over_L0, color="k")
    ax.set(xlabel="theta (deg)", ylabel="L / L_0", title=f"n = {params.n}: end-to-end length")
    ax = axes[1]
    ax.plot(theta, table.M_Nmm, color="k", label="dE_el/dtheta")
    ax.plot(theta, table.M_eq4_Nmm, color="C1", ls="--", label="Eq. (4)")
    ax.set(xlabel="theta (deg)", ylabel="torque M (N mm)", title="torque")
    ax.legend(frameon=False)
    ax = axes[2]
    for col, label in (("E_s_mJ", "stretching"), ("E_t_mJ", "twisting"), ("E_b_mJ", "bending"),
                       ("E_c_mJ", "contact"), ("E_el_mJ", "total")):
        ax.plot(theta, table[col], label=label, color="k" if col == "E_el_mJ" else None)
    ax.set(xlabel="theta (deg)", ylabel="energy (mJ)", title="elastic energy")
    ax.legend(frameon=False)
    for ax in axes:
        ax.axvline(theta_c, color="0.6", lw=0.8, ls=":")
    return _save(fig, path)


def plot_simulation(tables, path) -> Path:
    """Simulated sweeps beside the model (:func:`ctbundle.simulation.beside_model` tables, one per n): L/L_0
    with Eq. (5) and the energy model, the torque with Eq. (4) and the energy model, and L_B (as
    measure_bundle finds it, the contact extent, the energy model's), the simulated contact angles marked."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), constrained_layout=True)
    for k, side in enumerate(tables):
        n, colour, L_0 = int(side.n.iloc[0]) if "n" in side else None, f"C{k}", side.attrs["L_0_mm"]
        label = f"n = {n}" if n is not None else "simulation"
        axes[0].plot(side.theta_deg, side.L_mm / L_0, "o", ms=3, color=colour, label=label)
        axes[0].plot(side.theta_deg, side.L_eq5_mm / L_0, "-", color=colour, lw=1)
        axes[0].plot(side.theta_deg, side.L_energy_mm / L_0, ":", color=colour, lw=1)
        axes[1].plot(side.theta_deg, side.torque_Nmm, "o", ms=3, color=colour)
        axes[1].plot(side.theta_deg, side.M_eq4_Nmm, "-", color=colour, lw=1)
        axes[1].plot(side.theta_deg, side.M_energy_Nmm, ":", color=colour, lw=1)
        found = side.L_B_mm > 0  # where measure_bundle's definition finds a bundle
        axes[2].plot(side.theta_deg[found], side.L_B_mm[found], "o", ms=3, color=colour)
        axes[2].plot(side.theta_deg, side.contact_length_mm, "x", ms=3, color=colour, alpha=0.4)
        if "L_B_energy_mm" in side:
            axes[2].plot(side.theta_deg, side.L_B_energy_mm, ":", color=colour, lw=1)
        for ax in axes:
            ax.axvline(side.attrs["theta_c_sim_deg"], color=colour, lw=0.6, ls="--")
    axes[0].set(xlabel="theta (deg)", ylabel="L / L_0", title="points: simulated; -: Eq. (5); dots: energy model")
    axes[1].set(xlabel="theta (deg)", ylabel="torque (N mm)", title="-: Eq. (4); dots: energy model")
    axes[2].set(xlabel="theta (deg)", ylabel="L_B (mm)",
                title="L_B: points measured, x contact extent; dots: energy model")
    axes[0].legend(frameon=False)
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------------
# per-scan figures, from the tables of ctbundle analyze
# ---------------------------------------------------------------------------------------------------

def _shade_bundle(ax, summary, dz):
    b = summary.get("bundle")
    if b:
        ax.axvspan(b["z_start"] * dz, b["z_end"] * dz, color="0.92", zorder=0, label="bundle")


def _along_z(summary, height=3.6):
    """A figure with z (mm) along x and the bundle region shaded; (fig, ax, dz)."""
    plt = _pyplot()
    dz = summary["voxel_size_mm"][0]
    fig, ax = plt.subplots(figsize=(7, height), constrained_layout=True)
    _shade_bundle(ax, summary, dz)
    return fig, ax, dz


def _per_filament(ax, tracks, column, x="z", scale=1.0, rows=None, **kw):
    cmap = _pyplot().get_cmap("tab20")
    data = tracks if rows is None else tracks[rows]
    for k, (_, tr) in enumerate(data.groupby("filament")):
        ax.plot(tr[x] * scale, tr[column], lw=0.9, color=cmap(k % 20), **kw)


def plot_radii(tracks, summary, path) -> Path:
    """r_i(z) of every filament, the bundle region shaded."""
    fig, ax, dz = _along_z(summary, height=3.6)
    _per_filament(ax, tracks, "r_mm", scale=dz)
    ax.set(xlabel="z (mm)", ylabel="r_i (mm)", title="distance of each filament from the twist axis")
    return _save(fig, path)


def plot_bundle_radii(profiles, summary, path) -> Path:
    """R_g, R_min and R_max of every slice along z."""
    fig, ax, dz = _along_z(summary, height=3.6)
    z = profiles.z * dz
    for col, label, colour in (("R_max_mm", "R_max", "C3"), ("R_g_mm", "R_g", "k"), ("R_min_mm", "R_min", "C0")):
        ax.plot(z, profiles[col], label=label, color=colour, lw=1.2)
    ax.set(xlabel="z (mm)", ylabel="radius (mm)", title="bundle radii per slice")
    ax.legend(frameon=False)
    return _save(fig, path)


def plot_phi_r(filaments, summary, path) -> Path:
    """phi_i against r_i with the Eq. (2) line through the fitted Omega_B (and the predicted one)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.8, 4), constrained_layout=True)
    ax.plot(filaments.r_mm, filaments.phi_deg, "o", color="k", ms=5, label="central section")
    rmax = float(np.nanmax(filaments.r_mm)) * 1.1 if filaments.r_mm.notna().any() else 1.0
    r = np.linspace(0, rmax, 100)
    omega = summary.get("twist_rate_rad_per_mm")
    if omega:
        ax.plot(r, np.degrees(np.arctan(omega * r)), color="C0", label=f"Eq. (2), Omega_B = {omega:.3f} rad/mm")
    predicted = summary.get("predicted_twist_rate_rad_per_mm")
    if predicted:
        ax.plot(r, np.degrees(np.arctan(predicted * r)), color="C1", ls="--",
                label=f"(theta - theta_c)/L_B = {predicted:.3f} rad/mm")
    ax.set(xlabel="r_i (mm)", ylabel="phi_i (deg)", title="inclination in the bundle", xlim=(0, rmax), ylim=(0, None))
    ax.legend(frameon=False, fontsize=8)
    return _save(fig, path)


def plot_phi_predicted(filaments, summary, path) -> Path:
    """Measured against predicted phi_i with the unit-slope line.

    The prediction is Eq. (2) with (theta - theta_c)/L_B when theta was given, else with the fitted
    Omega_B (then the plot shows only how well one twist rate explains every filament).
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(4.4, 4.2), constrained_layout=True)
    if "phi_predicted_deg" in filaments and filaments.phi_predicted_deg.notna().any():
        predicted, label = filaments.phi_predicted_deg, "Eq. (2) with (theta - theta_c)/L_B"
    elif summary.get("twist_rate_rad_per_mm"):
        r = filaments.r_core_mm if "r_core_mm" in filaments else filaments.r_mm
        predicted = np.degrees(np.arctan(summary["twist_rate_rad_per_mm"] * r))
        label = "Eq. (2) with the fitted Omega_B"
    else:
        predicted, label = None, None
    if predicted is not None:
        ax.plot(predicted, filaments.phi_deg, "o", color="k", ms=5)
        lo = float(np.nanmin(np.r_[predicted, filaments.phi_deg])) - 2
        hi = float(np.nanmax(np.r_[predicted, filaments.phi_deg])) + 2
        ax.plot([lo, hi], [lo, hi], color="0.5", lw=0.8)
        ax.set(xlim=(lo, hi), ylim=(lo, hi))
    else:
        ax.text(0.5, 0.5, "no bundle: no Eq. (2)", ha="center", transform=ax.transAxes)
    ax.set(xlabel=f"predicted phi_i (deg)\n{label or ''}", ylabel="measured phi_i (deg)", title="Eq. (2)")
    return _save(fig, path)


def plot_alpha(tracks, summary, path) -> Path:
    """The inclination of every filament along z in the fan-outs (before contact: along the whole path)."""
    fig, ax, dz = _along_z(summary, height=3.6)
    rows = tracks.region.isin(["fanout_low", "fanout_high", "hyperboloid"])
    cmap = _pyplot().get_cmap("tab20")
    for k, (_, tr) in enumerate(tracks[rows].groupby("filament")):
        for _, part in tr.groupby("region"):
            ax.plot(part.z * dz, part.phi_deg, lw=0.9, color=cmap(k % 20))
    if summary.get("alpha_f_deg") is not None:
        ax.axhline(summary["alpha_f_deg"], color="k", ls="--", lw=0.8,
                   label=f"alpha_f = {summary['alpha_f_deg']:.1f} deg")
        ax.legend(frameon=False)
    ax.set(xlabel="z (mm)", ylabel="inclination (deg)", title="fan-out inclination alpha_i")
    return _save(fig, path)


def plot_migration(tracks, profiles, summary, path) -> Path:
    """Migration Y_i = (r_i / R_B)^2 along z in the bundle (R_B: mean of the per-slice R_max there)."""
    fig, ax, dz = _along_z(summary, height=3.6)
    inside = tracks[tracks.region == "bundle"]
    if len(inside):
        R_B = float(profiles.R_max_mm[profiles.region == "bundle"].mean())
        inside = inside.assign(Y=(inside.r_mm / R_B) ** 2)
        _per_filament(ax, inside, "Y", scale=dz)
        ax.set(ylim=(0, None))
    else:
        ax.text(0.5, 0.5, "no bundle: no migration", ha="center", transform=ax.transAxes)
    ax.set(xlabel="z (mm)", ylabel="Y_i = (r_i / R_B)^2", title="migration in the bundle")
    return _save(fig, path)


def plot_contacts(profiles, summary, path) -> Path:
    """Touching pairs per cross-section along z."""
    fig, ax, dz = _along_z(summary, height=3.2)
    ax.plot(profiles.z * dz, profiles.contacts, color="k", lw=1)
    ax.set(xlabel="z (mm)", ylabel="contacts per section", title="touching pairs", ylim=(0, None))
    return _save(fig, path)


def plot_model_fit(slices, summary, path) -> Path:
    """How well the tracked sections explain each slice (``slices.csv``): the residual in noise units
    along z, with the slices that raise ``model_residual`` marked, and the uncovered filament."""
    fig, ax, dz = _along_z(summary, height=3.4)
    z = slices.z * dz
    ax.plot(z, slices.residual, color="k", lw=1, label="residual (noise deviations)")
    poor = slices[slices.poor_fit.astype(bool)]
    if len(poor):
        ax.plot(poor.z * dz, poor.residual, "o", color="C3", ms=3, label="not explained (model_residual)")
    ax.axhline(1.0, color="0.5", lw=0.8, ls=":")
    ax.set(xlabel="z (mm)", ylabel="RMS residual / noise", title="model of the tracked sections against the data",
           ylim=(0, max(3.0, float(slices.residual.max()) * 1.05)))
    twin = ax.twinx()
    twin.plot(z, slices.unexplained, color="C0", lw=0.8, alpha=0.8)
    twin.set_ylabel("filament uncovered (sections)", color="C0")
    twin.set_ylim(0, max(2.0, float(slices.unexplained.max()) * 1.1))
    ax.legend(frameon=False, loc="upper left", fontsize=8)
    return _save(fig, path)


def plot_worst_slice(worst, tracks, path) -> Path:
    """The slice the tracked sections explain worst (``worst_slice.npz``): the data's occupancies,
    the model of the tracked sections, and the residual in noise units, with the tracked centres."""
    plt = _pyplot()
    yx = np.asarray(worst["yx"])
    lo = yx.min(axis=0)
    shape = tuple(yx.max(axis=0) - lo + 1)
    images = []
    for values in (worst["data"], worst["model"], (worst["data"] - worst["model"]) / max(float(worst["noise"]), 1e-12)):
        image = np.full(shape, np.nan)
        image[yx[:, 0] - lo[0], yx[:, 1] - lo[1]] = values
        images.append(image)
    z = int(worst["z"])
    here = tracks[tracks.z == z]
    fig, axes = plt.subplots(1, 3, figsize=(12, 4.3), constrained_layout=True)
    extent = (lo[1] - 0.5, lo[1] + shape[1] - 0.5, lo[0] + shape[0] - 0.5, lo[0] - 0.5)
    titles = ("data (occupancy)", "model of the tracked sections", "residual / noise")
    for ax, image, title in zip(axes, images, titles):
        if title.startswith("residual"):
            shown = ax.imshow(image, cmap="RdBu_r", vmin=-5, vmax=5, extent=extent, interpolation="nearest")
        else:
            shown = ax.imshow(image, cmap="gray", vmin=0, vmax=1, extent=extent, interpolation="nearest")
        ax.plot(here.x, here.y, "+", color="C1", ms=6, mew=1)
        ax.set(title=title, xlabel="x (voxels)", ylabel="y (voxels)")
        fig.colorbar(shown, ax=ax, shrink=0.8)
    fig.suptitle(f"slice {z}: the tracked sections explain it worst (RMS residual "
                 f"{np.sqrt(np.nanmean(images[2] ** 2)):.1f} noise deviations); + tracked centres")
    return _save(fig, path)


def axis_frame(summary):
    """Origin (z, y, x mm) and orthonormal (u, v) of the plane perpendicular to the twist axis."""
    spacing = np.array(summary["voxel_size_mm"], float)
    point = np.array(summary["axis"]["point_vox"], float) * spacing
    w = np.array(summary["axis"]["direction"], float)
    w /= np.linalg.norm(w)
    helper = np.array([0.0, 0.0, 1.0]) if abs(w[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = helper - (helper @ w) * w
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    return point, u, v


def plot_axis_view(tracks, summary, path, highlight=None) -> Path:
    """Every filament's trajectory projected on the plane perpendicular to the twist axis.

    All filaments in light grey; ``highlight`` (filament ids; default the innermost, the median and
    the outermost at the central section, as the paper's three representative filaments) in colour.
    """
    plt = _pyplot()
    spacing = np.array(summary["voxel_size_mm"], float)
    point, u, v = axis_frame(summary)
    pos = tracks[["z", "y", "x"]].to_numpy(float) * spacing - point
    proj = np.column_stack([pos @ u, pos @ v])
    known = set(tracks.filament.unique().tolist())
    if highlight is not None and not set(highlight) <= known:
        raise ValueError(f"highlight (--highlight) {','.join(map(str, highlight))}: filaments are numbered "
                         f"{min(known)}-{max(known)}")
    if highlight is None:
        central = _central_radius(tracks)
        order = central.sort_values().index.to_numpy()
        highlight = [order[0], order[len(order) // 2], order[-1]] if len(order) >= 3 else list(order)
    fig, ax = plt.subplots(figsize=(5, 5), constrained_layout=True)
    ids = tracks.filament.to_numpy()
    for fid in np.unique(ids):
        sel = ids == fid
        if fid in highlight:
            continue
        ax.plot(proj[sel, 1], proj[sel, 0], color="0.8", lw=0.6)
    for k, fid in enumerate(highlight):
        sel = ids == fid
        ax.plot(proj[sel, 1], proj[sel, 0], color=f"C{k}", lw=1.2, label=f"filament {fid}")
    ax.plot(0, 0, "+", color="k")
    ax.set_aspect("equal")
    ax.set(xlabel="v (mm)", ylabel="u (mm)", title="trajectories seen along the twist axis")
    ax.legend(frameon=False, fontsize=8)
    return _save(fig, path)


def _central_radius(tracks):
    """Each filament's mean r within a diameter of the central cross-section (s = 0), else its mean r."""
    near = tracks[tracks.s_mm.abs() <= 1.0] if "s_mm" in tracks else tracks
    if not near.filament.nunique():
        near = tracks
    return near.groupby("filament").r_mm.mean()


def plot_all(tracks, filaments, profiles, summary, folder, *, highlight=None, slices=None, worst=None) -> dict:
    """Every per-scan figure into ``folder``: {file name: (caption, path)}.

    ``highlight``: the filaments drawn in colour in the view along the axis (default: innermost,
    median and outermost). ``slices``: the table of ``slices.csv``, for the model-fit figure;
    ``worst``: the arrays of ``worst_slice.npz``, for the figure of the worst-explained slice.
    """
    folder = Path(folder)
    figures = {
        "radii.png": ("r_i(z) of every filament", plot_radii(tracks, summary, folder / "radii.png")),
        "bundle_radii.png": ("R_g, R_min, R_max along z",
                             plot_bundle_radii(profiles, summary, folder / "bundle_radii.png")),
        "phi_r.png": ("phi_i against r_i and Eq. (2)", plot_phi_r(filaments, summary, folder / "phi_r.png")),
        "phi_predicted.png": ("measured against predicted phi_i",
                              plot_phi_predicted(filaments, summary, folder / "phi_predicted.png")),
        "alpha.png": ("fan-out inclination along z", plot_alpha(tracks, summary, folder / "alpha.png")),
        "migration.png": ("migration Y_i(z)", plot_migration(tracks, profiles, summary, folder / "migration.png")),
        "contacts.png": ("contacts per cross-section along z", plot_contacts(profiles, summary,
                                                                            folder / "contacts.png")),
        "axis_view.png": ("trajectories seen along the twist axis",
                          plot_axis_view(tracks, summary, folder / "axis_view.png", highlight=highlight)),
    }
    if slices is not None and len(slices):
        figures["model_fit.png"] = ("the tracked sections' model against the data, per slice",
                                    plot_model_fit(slices, summary, folder / "model_fit.png"))
    if worst is not None:
        figures["worst_slice.png"] = ("the slice the tracked sections explain worst, its model and residual",
                                      plot_worst_slice(worst, tracks, folder / "worst_slice.png"))
    return figures
