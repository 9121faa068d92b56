"""Paper-style figures (matplotlib, Agg: no display needed).

Each function draws one figure from ctbundle's tables and writes it to a file
whose suffix picks the format (PNG, PDF, SVG); axis labels carry units.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_model"]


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
