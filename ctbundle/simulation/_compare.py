"""A simulation beside the paper's model: the hyperboloid before contact, theta_c, Eq. (2) in the bundle.

* :func:`model_params` is the :class:`ctbundle.ModelParams` the model is compared at: the simulation's
  apparatus with its friction folded into the load per filament, and its own pre-stretched length and
  diameter at theta = 0 (PyElastica's stretch, ``F = E A (1 - 1 / e)``, is not the model's linear one:
  5.40 mm against 5.23 mm at the paper's load).
* :func:`generator_deviation`: how far each state's centrelines lie from the hyperboloid's straight
  generators (the lines joining each filament's clamp points), as a fraction of R_0; and from the
  generators of the straight spans, which pivot a bending length inside each clamp.
* :func:`clamped_torque`: Eq. (4) with the two terms it drops: the filaments leave the clamps straight
  and bend over ``l_b = sqrt(E I / T)``, so the straight spans pivot ``l_b`` inside each clamp (the
  torque is that of a hyperboloid of length ``L - 2 l_b``), and each filament is twisted about itself by
  theta (``G J theta / L_f`` each).
* :func:`contact_from_sweep`: theta_c where the closest approach of two surfaces falls to zero,
  extrapolated from the last states apart.
* :func:`bundle_inclinations`: each filament's radius r_i and inclination phi_i over the middle half
  of the bundle, and Eq. (2)'s fit ``tan(phi_i) = Omega r_i`` through the origin with its R^2.
* :func:`beside_model`: the table of the sweep beside the model (Eq. (5), Eq. (4), the clamped
  torque, Eq. (1) and the exact contact angle, the energy model's L and torque).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from ..model import ModelParams, contact_angle_eq1, hyperboloid_length, model_table, torque_hyperboloid

__all__ = ["model_params", "generator_deviation", "clamped_torque", "contact_from_sweep", "bundle_inclinations",
           "beside_model"]


def model_params(sim) -> ModelParams:
    """The model's parameters for a :class:`Simulation` (see the module docstring)."""
    p, t = sim.params, sim.table
    zero = t[np.isclose(t.theta_deg, 0.0)]
    if zero.empty:
        raise ValueError(f"{sim.folder}: the sweep has no state at 0 deg (its pre-stretched length); run it from 0")
    radius = p.R_B_mm if p.R_B_mm is not None else (None if p.n in (2, 4, 8, 16) else _bundle_radius(t))
    return ModelParams(n=p.n, d_0_mm=p.d_0_mm, mu_MPa=p.mu_MPa, nu=p.nu, R_0_mm=p.R_0_mm, L_f_mm=p.L_f_mm,
                       F_1_N=p.load_N / p.n, F_mu_N=0.0, R_B_mm=radius, L_0_mm=float(zero.L_mm.iloc[0]),
                       d_mm=float(zero.diameter_mm.iloc[0]))


def _bundle_radius(table: pd.DataFrame) -> float | None:
    after = table.R_B_mm.dropna()
    return float(after.median()) if len(after) else None


def bending_length_mm(p: ModelParams) -> float:
    """``sqrt(E I / F_1)``: over this length a filament under its load bends away from a clamp."""
    E = 2.0 * p.mu_MPa * (1.0 + p.nu)
    return math.sqrt(E * math.pi * p.d_0_mm**4 / 64.0 / p.F_1_N)


def clamped_torque(p: ModelParams, theta, L_mm):
    """Eq. (4) with the clamps' bending layers and the filaments' own twist (N mm; see the module
    docstring): ``n F_1 R_0^2 sin(theta) / (L - 2 l_b) + n G J theta / L_f`` at the clamp distance ``L_mm``."""
    theta = np.asarray(theta, float)
    GJ = p.mu_MPa * math.pi * p.d_0_mm**4 / 32.0
    span = np.asarray(L_mm, float) - 2.0 * bending_length_mm(p)
    return p.load_N * p.R_0_mm**2 * np.sin(theta) / span + p.n * GJ * theta / p.L_f_mm


def generator_deviation(nodes: pd.DataFrame, R_0_mm: float, margin_mm: float = 0.0, pivot_mm: float = 0.0) -> float:
    """The largest distance of a node from its filament's straight generator, as a fraction of R_0, over the
    nodes more than ``margin_mm`` from both clamps. The generator joins the filament's clamp points moved
    ``pivot_mm`` along the axis into the span: 0 for the model's hyperboloid, the bending length for the
    straight spans of filaments that leave the clamps along the axis (:func:`bending_length_mm`)."""
    worst = 0.0
    for _, g in nodes.groupby("filament"):
        p = g[["x_mm", "y_mm", "z_mm"]].to_numpy()
        a, b = p[0] + [0.0, 0.0, pivot_mm], p[-1] - [0.0, 0.0, pivot_mm]
        u = (b - a) / np.linalg.norm(b - a)
        rel = p - a
        off = np.linalg.norm(rel - (rel @ u)[:, None] * u, axis=1)
        inner = (p[:, 2] > p[0, 2] + margin_mm) & (p[:, 2] < p[-1, 2] - margin_mm)
        if inner.any():
            worst = max(worst, float(off[inner].max()))
    return worst / R_0_mm


def contact_from_sweep(table: pd.DataFrame) -> float:
    """theta_c (degrees): where the closest approach of two surfaces (``min_gap_mm``) reaches 0, extrapolated
    from the last states apart by a parabola through the last three (a line through two where only two
    are apart): in contact the gap stays at the penalty's overlap, so the first state in contact says
    only that theta_c lies before it (the result is capped there). NaN where the sweep never touches or
    has fewer than two states apart. Its error falls with the sweep's step near contact (about 0.1 deg
    for steps of 1 deg, 2026-12-21)."""
    t = table.sort_values("theta_deg")
    touching = (t.min_gap_mm <= 0).to_numpy()
    if not touching.any() or int(np.argmax(touching)) < 2:
        return math.nan
    k = int(np.argmax(touching))
    first_touch, last_apart = float(t.theta_deg.iloc[k]), float(t.theta_deg.iloc[k - 1])
    apart = t.iloc[max(0, k - 3):k]
    coefficients = np.polyfit(apart.theta_deg, apart.min_gap_mm, min(2, len(apart) - 1))
    roots = np.roots(coefficients)
    roots = roots[np.isreal(roots)].real
    roots = roots[(roots >= last_apart) & (roots <= first_touch)]
    return float(roots.min()) if len(roots) else first_touch


def bundle_inclinations(nodes: pd.DataFrame, bundle_z_mm: tuple[float, float]) -> tuple[pd.DataFrame, dict]:
    """Per filament, over the middle half of the bundle (``bundle_z_mm``, its ends): the mean radius
    ``r_mm`` and inclination ``phi_deg`` (the tangent's angle to the axis, from the centreline's
    nodes); and Eq. (2)'s least-squares twist rate ``tan(phi_i) = Omega r_i`` through the origin
    (``omega_rad_per_mm``), the fraction of the sum of squares of tan(phi_i) it explains (``r2``, the
    uncentred R^2 of a fit without intercept), the fraction of their spread about the mean it explains
    (``r2_centred``; NaN where the radii lie within 5% of each other: n = 2, a symmetric ring) and the largest
    ``|phi_i - atan(Omega r_i)|`` (``phi_residual_deg``)."""
    lo, hi = bundle_z_mm
    quarter = (hi - lo) / 4
    rows = []
    for f, g in nodes.groupby("filament"):
        p = g[["x_mm", "y_mm", "z_mm"]].to_numpy()
        mid = 0.5 * (p[1:] + p[:-1])
        seg = np.diff(p, axis=0)
        inside = (mid[:, 2] >= lo + quarter) & (mid[:, 2] <= hi - quarter)
        if not inside.any():
            continue
        lateral = np.hypot(seg[inside, 0], seg[inside, 1])
        phi = np.arctan2(lateral.sum(), seg[inside, 2].sum())  # over the whole middle: the mean slope
        r = float(np.hypot(mid[inside, 0], mid[inside, 1]).mean())
        rows.append({"filament": int(f), "r_mm": r, "phi_deg": math.degrees(phi)})
    table = pd.DataFrame(rows)
    if len(table) < 2:
        return table, {"omega_rad_per_mm": math.nan, "r2": math.nan, "r2_centred": math.nan,
                       "phi_residual_deg": math.nan}
    r, tan = table.r_mm.to_numpy(), np.tan(np.radians(table.phi_deg.to_numpy()))
    omega = float((r @ tan) / (r @ r))
    # R^2 of a fit through the origin is the uncentred one (the model has no intercept): filaments at one
    # radius (n = 2, a symmetric 4) leave no variance about the mean to explain
    residual = ((tan - omega * r) ** 2).sum()
    r2 = 1.0 - float(residual / (tan @ tan))
    # the centred R^2: how much of the spread of tan(phi_i) the radii explain (none to explain where they are
    # within 5% of each other)
    spread = ((tan - tan.mean()) ** 2).sum()
    r2_centred = 1.0 - float(residual / spread) if r.std() > 0.05 * r.mean() else math.nan
    worst = float(np.abs(table.phi_deg - np.degrees(np.arctan(omega * r))).max())
    return table, {"omega_rad_per_mm": omega, "r2": r2, "r2_centred": r2_centred, "phi_residual_deg": worst}


def beside_model(sim) -> pd.DataFrame:
    """The sweep's L, torque, L_B and contact beside the model at the same angles (see the module
    docstring): ``L_eq5_mm`` (the hyperboloid, before contact), ``M_eq4_Nmm``, ``M_clamped_Nmm``, the
    energy model's ``L_energy_mm``, ``M_energy_Nmm`` and ``L_B_energy_mm`` (after contact), and the relative
    differences."""
    p = model_params(sim)
    t = sim.table.sort_values("theta_deg").reset_index(drop=True)
    theta = np.radians(t.theta_deg.to_numpy())
    theta_c = p.theta_c()
    before = theta < theta_c
    out = t[["theta_deg", "equilibrium", "L_mm", "torque_Nmm", "L_B_mm", "contact_length_mm", "R_B_mm", "R_g_mm",
             "contacts", "min_gap_mm"]].copy()
    out["L_eq5_mm"] = np.where(before, hyperboloid_length(p.L_0_mm, p.R_0_mm, np.where(before, theta, 0.0)), np.nan)
    out["M_eq4_Nmm"] = np.where(before, torque_hyperboloid(np.where(before, theta, 0.0), p.load_N, p.R_0_mm,
                                                           p.L_0_mm), np.nan)
    out["M_clamped_Nmm"] = np.where(before, clamped_torque(p, theta, t.L_mm.to_numpy()), np.nan)
    out["L_err_rel"] = out.L_mm / out.L_eq5_mm - 1
    out["M_err_rel"] = out.torque_Nmm / out.M_eq4_Nmm - 1
    out["M_clamped_err_rel"] = out.torque_Nmm / out.M_clamped_Nmm - 1
    try:
        energy = model_table(p, theta)
        out["L_energy_mm"], out["M_energy_Nmm"] = energy.L_mm.to_numpy(), energy.M_Nmm.to_numpy()
        # the model's bundle: a helix whose inclination is the fan-outs' (alpha_f = phi_f), so L_B / cL_B = L / cL
        L_e, W = energy.L_mm.to_numpy(), energy.W_mm.to_numpy()
        L_B = energy.bundle_curvilinear_mm.to_numpy() * L_e / np.hypot(L_e, W)
        out["L_B_energy_mm"] = np.where(before, np.nan, L_B)
    except ValueError:  # no bundle radius for this n
        out["L_energy_mm"] = out["M_energy_Nmm"] = out["L_B_energy_mm"] = np.nan
    out.attrs.update(theta_c_exact_deg=math.degrees(theta_c),
                     theta_c_eq1_deg=math.degrees(contact_angle_eq1(p.n, p.d_mm, p.R_0_mm, p.L_0_mm)),
                     theta_c_sim_deg=contact_from_sweep(t), L_0_mm=p.L_0_mm, d_mm=p.d_mm,
                     bending_length_mm=bending_length_mm(p))
    return out

