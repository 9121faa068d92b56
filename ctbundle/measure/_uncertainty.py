"""Error bars: one standard deviation beside every number :func:`~ctbundle.measure.measure_bundle` reports.

Each error is ``sqrt(sum_k (c_k f_k)^2)`` over the terms ``f_k`` that limit its number (:data:`TERMS`), every
term in the number's own unit:

* ``axis``: the twist axis' own uncertainty carried through. The axis is refitted with each of eight runs of
  consecutive slices left out in turn (a delete-a-block jackknife, :func:`~ctbundle.measure._axis.axis_replicates`:
  neighbouring slices' errors are correlated; groups of filaments in turn where the bundle is too short to split);
  every radius, inclination, migration statistic and Omega_B is measured again about each refitted axis, and the
  term is the jackknife's standard error of the number.
* ``noise``: the tracked centres' scatter (:func:`track_noise_mm`, from the second differences of each path)
  carried through the fit that makes the number: a straight line's slope over the fan-out's rows, the
  tangent's cubic over its window, a mean over the rows within d/2 of the central cross-section.
* ``short``: a fan-out seen over a short stretch (d over its length along the axis, in deg: its junction's
  bend and its ends weigh more); ``bend``: the difference between the fan-out's mean local inclination and
  its straight line's (a curved fan-out), ``turn`` the angle its tangent turns through along it (deg), ``choice``
  how far its alpha moves when its tangents are taken the other way (one parabola or local cubics); ``ends``:
  how much the number moves when the bundle region's ends move in by d/2 (migration statistics, whose rows
  near the ends rise into the fan-outs); ``fit``: Omega_B's least-squares standard error (the filaments' scatter
  about Eq. (2)); ``exits``: the scatter of the fan-outs' exits that make a bundle end, ``junction`` R_max over
  tan(alpha_f) (the stretch along the axis over which the outer filaments leave the bundle, within which its
  end is a matter of definition: on phantoms |L_B - truth| grew with it, correlation 0.45-0.6 for both
  generators), ``diameter`` d (where an end lies within the junction's bend is uncertain by a
  fraction of a diameter, whatever the bundle's length).
* ``model``: how poorly the tracked sections explain the slices where the number is measured: the median over
  its rows of the tracking's model residual (``tracks.residual``, in noise units, about 1 where the sections
  explain the data) less 1, at least 0 (times the voxel size for radii and the axis' point, in mm); on phantoms
  the fifth of filaments with the largest residual carried errors three times the others'.
* ``wobble``: the RMS of a filament's r or phi over the rows within d of the central cross-section about their
  straight line in s (errors correlated over a few slices, as where touching sections are split, which the
  white noise from second differences misses).
* ``inner``: d / (r + d) for a filament's phi: near the axis the path turns on a small circle, where the
  centres' errors weigh more (on phantoms the inner fifth of the filaments missed their phi by over 2 sigma
  three times as often as the outer).
* ``identity``: the share of the rows a number uses where the tracking's identities are uncertain (the
  tracking's ``uncertain_identities``); ``regime``: 1 where the filaments touch but no bundle region is found
  (just past contact), so that neither the helix' axis nor the hyperboloid's fits, else 0 (both times the
  number for radii and Omega_B, whose errors are relative).
* ``margin``: for the mean number of touching pairs per cross-section, the pairs per slice whose distance lies
  within 2 sqrt(2) times the centres' noise of the contact limit (:func:`contact_terms`: those a tracking error
  turns from touching to apart or back).
* a radiogram's waist and L_B (:func:`ctbundle.radiogram._side_view.radiogram_error_terms`): ``fit`` the
  generators' fit's standard error, ``pixel`` the pixel size, ``one_side`` the waist where it lies at the image's
  end, ``readings`` how far the fan-outs' lines put L_B from the half-width's hinges, ``radius`` R_B.
* ``floor``: what remains, proportional to the number (radii, Omega_B, L_B) or a constant (angles, migration).

The coefficients ``c_k`` (:data:`COEFFICIENTS`) are calibrated on phantoms whose truth is known: fitted on one
set of cases and checked on another (``scripts/validate_uncertainty.py``; the coverage table is
docs/validation_uncertainty.csv). A number whose error reaches beyond half its tolerance (:data:`TOLERANCES`:
its 2-sigma interval wider than the tolerance) is flagged (``alpha_uncertain``, ``phi_uncertain``, ...).
Measured on the held-out set (2026-12-21, 302 phantoms): 63-78% of the values within 1 err and 88-97% within
2 err, per number; short of a normal's 68% and 95% at 2 err for the axis' point, I and F (88-89%), at 1 err for
L_B (63%), and over it at 1 err where the errors are heavy-tailed (r, R_min, R_max, alpha, Ybar: 75-78%); the
contacts 74% and 93%; a radiogram's waist 78% and 98%, its L_B 66% and 85% (291 side views) (the README's "Error
bars against phantom truth").
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy.signal import savgol_coeffs

from ._axis import radial_offsets, replicate_spread
from ._contacts import contact_margin
from ._inclination import azimuthal_tan, inclination_deg, second_difference_noise, tangent_window, twist_rate
from ._migration import intensity_window, migration_statistics
from ._radial import at_central_section, central_radii

# the terms each number's error is made of (see the module docstring)
TERMS = {
    "tilt_deg": ("axis", "model", "identity", "regime", "floor"),
    "axis_point_mm": ("axis", "model", "identity", "regime", "floor"),
    "R_g_mm": ("axis", "noise", "wobble", "model", "identity", "regime", "floor"),
    "R_min_mm": ("axis", "noise", "wobble", "model", "identity", "regime", "floor"),
    "R_max_mm": ("axis", "noise", "wobble", "model", "identity", "regime", "floor"),
    "r_mm": ("axis", "noise", "wobble", "model", "identity", "regime", "floor"),
    "twist_rate_rad_per_mm": ("axis", "fit", "model", "identity", "floor"),
    "L_B_mm": ("exits", "junction", "diameter", "floor"),
    "phi_deg": ("axis", "noise", "wobble", "inner", "model", "identity", "regime", "floor"),
    "alpha_end_deg": ("axis", "noise", "short", "bend", "turn", "choice", "model", "identity", "regime", "floor"),
    "alpha_f_deg": ("axis", "each", "regime", "floor"),
    "mean_position": ("axis", "ends", "noise", "model", "identity", "floor"),
    "rms_deviation": ("axis", "ends", "noise", "model", "identity", "floor"),
    "intensity_per_mm": ("axis", "ends", "noise", "model", "identity", "floor"),
    "frequency_per_mm": ("axis", "ends", "noise", "model", "identity", "floor"),
    "contacts_per_section": ("margin", "identity", "floor"),
    # a radiogram's (ctbundle.radiogram._side_view.radiogram_error_terms)
    "waist_mm": ("fit", "pixel", "one_side", "floor"),
    "radiogram_L_B_mm": ("readings", "radius", "pixel", "floor"),
}

# c_k of each term, fitted on the calibration set (scripts/validate_uncertainty.py fit, 2026-12-21, on the 197 of
# its 204 cases whose tracking did not fail); 0 where the fit found the term does not matter (below 1e-4)
COEFFICIENTS = {
    "tilt_deg": {"axis": 1.04, "model": 0.00374, "identity": 0.00568, "regime": 2.7, "floor": 0.000238},
    "axis_point_mm": {"axis": 1.53, "model": 0.00803, "identity": 0, "regime": 0.892, "floor": 0},
    "R_g_mm": {"axis": 6.01, "noise": 3.78, "wobble": 0.559, "model": 0.113, "identity": 0, "regime": 0.0031,
               "floor": 0},
    "R_min_mm": {"axis": 0.129, "noise": 0, "wobble": 0.852, "model": 0.18, "identity": 0.348, "regime": 0.442,
                 "floor": 0},
    "R_max_mm": {"axis": 2.54, "noise": 1.85, "wobble": 0, "model": 0.0653, "identity": 0.474, "regime": 0.5,
                 "floor": 0},
    "r_mm": {"axis": 1.18, "noise": 1.41, "wobble": 0.739, "model": 0.117, "identity": 0.5, "regime": 0.144,
             "floor": 0},
    "twist_rate_rad_per_mm": {"axis": 0, "fit": 1.4, "model": 0, "identity": 0.00482, "floor": 0},
    "L_B_mm": {"exits": 1.57, "junction": 0.24, "diameter": 0, "floor": 0.000514},
    "phi_deg": {"axis": 0.662, "noise": 0.0092, "wobble": 1.06, "inner": 0.004, "model": 0.0527, "identity": 10.0,
                "regime": 0.58, "floor": 0},
    "alpha_end_deg": {"axis": 0.623, "noise": 3.09, "short": 0.362, "bend": 0.106, "turn": 0, "choice": 0.558,
                      "model": 0, "identity": 4.28, "regime": 0.914, "floor": 0},
    "alpha_f_deg": {"axis": 0, "each": 0.243, "regime": 3.76, "floor": 0.0771},
    "mean_position": {"axis": 0.989, "ends": 0.683, "noise": 0.624, "model": 0.00768, "identity": 0,
                      "floor": 0.00101},
    "rms_deviation": {"axis": 0, "ends": 2.64, "noise": 0.814, "model": 0.00189, "identity": 10.0, "floor": 0.000841},
    "intensity_per_mm": {"axis": 1.59, "ends": 36.4, "noise": 1.19, "model": 0.0634, "identity": 0.5,
                         "floor": 0.0749},
    "frequency_per_mm": {"axis": 4.75, "ends": 0.449, "noise": 0.632, "model": 0, "identity": 0.5, "floor": 0.0168},
    # fitted on the same set's 182 bundles (2026-12-21): where no pair lies near the limit the count is exact by
    # its rule (22 of them, every one without error), so no floor
    "contacts_per_section": {"margin": 0.191, "identity": 0, "floor": 0},
    # a radiogram's: fitted on scripts/validate_radiograms.py --cases 100 --seed 11 (2026-12-21; 99 waists, 96 L_B)
    "waist_mm": {"fit": 4.44, "pixel": 0.273, "one_side": 0.19, "floor": 0},
    "radiogram_L_B_mm": {"readings": 0.0532, "radius": 0.281, "pixel": 2.64, "floor": 0},
}

# the migration statistics (ctbundle.measure._migration), each with its error bar
MIGRATION_NUMBERS = ("mean_position", "rms_deviation", "intensity_per_mm", "frequency_per_mm")

# the tolerances ctbundle states for each number (README, "How accuracy was validated"): angles 1 deg, radii and
# Omega_B 2% (relative), L_B 5% (relative), migration 0.02, the axis' tilt 0.3 deg; ``relative`` ones are fractions
TOLERANCES = {"tilt_deg": (0.3, False), "R_g_mm": (0.02, True), "R_min_mm": (0.02, True), "R_max_mm": (0.02, True),
              "r_mm": (0.02, True), "twist_rate_rad_per_mm": (0.02, True), "L_B_mm": (0.05, True),
              "phi_deg": (1.0, False), "alpha_end_deg": (1.0, False), "alpha_f_deg": (1.0, False),
              "mean_position": (0.02, False), "rms_deviation": (0.02, False),
              # a radiogram's (README, "Side images"): the waist 2%, L_B 5%
              "waist_mm": (0.02, True), "radiogram_L_B_mm": (0.05, True)}


def too_wide(quantity: str, err: float, value: float = 0.0) -> bool:
    """The flag's rule: a number's 2-sigma interval wider than its tolerance (:data:`TOLERANCES`; a relative one
    times ``value``); False where either is not finite."""
    tol, relative = TOLERANCES[quantity]
    limit = tol * abs(value) if relative else tol
    return bool(np.isfinite(err) and np.isfinite(limit) and 2.0 * err > limit)


def track_noise_mm(tr: pd.DataFrame, spacing) -> float:
    """The tracked centres' scatter from slice to slice (mm): the median over filaments and over y and x of the
    noise their second differences show (:func:`~ctbundle.measure._inclination.second_difference_noise`)."""
    dz, dy, dx = spacing
    values = []
    for _, g in tr.groupby("filament"):
        z = g.z.to_numpy()
        ok = (z[2:] - z[:-2]) == 2
        for col, scale in (("y", dy), ("x", dx)):
            v = g[col].to_numpy() * scale
            second = (v[2:] - 2 * v[1:-1] + v[:-2])[ok]
            if len(second) >= 5:
                values.append(second_difference_noise(second))
    return float(np.median(values)) if values else np.nan


def contact_band_mm(sigma_mm: float) -> float:
    """How far a tracking error moves a pair's distance: 2 sqrt(2) times the centres' noise ``sigma_mm`` (two
    centres, each with :func:`track_noise_mm`'s), 0 where the noise is unknown."""
    return 2.0 * math.sqrt(2.0) * sigma_mm if np.isfinite(sigma_mm) else 0.0


def contact_terms(near, slices, limit_mm, band_mm, mean, doubtful, bundle_rows) -> pd.DataFrame:
    """The terms of the mean number of touching pairs per cross-section (over the bundle's ``slices``): ``margin``
    the pairs per slice within ``band_mm`` of the contact limit (:func:`~ctbundle.measure._contacts.contact_margin`),
    ``identity`` the share of the bundle's rows whose identity is uncertain times the mean, ``floor`` the mean.
    NaN where there is no bundle region (no mean)."""
    if not len(slices):
        return pd.DataFrame(dict.fromkeys(TERMS["contacts_per_section"], np.nan), index=pd.Index([0]))
    doubtful = np.asarray(doubtful, bool)
    share = float(doubtful[bundle_rows].mean()) if np.any(bundle_rows) else 0.0
    return pd.DataFrame({"margin": contact_margin(near, slices, limit_mm, band_mm), "identity": share * mean,
                         "floor": mean}, index=pd.Index([0]))


def error_terms(tr, tangents, pos_mm, point, direction, replicates, region, fil, d, spacing, sigma, omega, omega_se,
                fanout_lines, doubtful=None, touching_only: bool = False) -> dict[str, pd.DataFrame]:
    """Each reported number's error terms: ``{quantity: DataFrame}``, one row per value (indexed by filament,
    by (filament, end) for ``alpha_end_deg``, a single row 0 for the bundle's numbers), one column per term of
    :data:`TERMS`. ``tr`` holds the measured ``s_mm`` (from the central cross-section, where ``point`` lies),
    ``r_mm``, ``phi_deg`` and ``region``; ``tangents`` its rows' unit tangents and ``pos_mm`` its centres (mm);
    ``replicates`` the axis' jackknife refits; ``sigma`` the centres' noise (mm, :func:`track_noise_mm`);
    ``fil`` the filaments table (with its fan-outs and migration); ``fanout_lines`` each fan-out's straight line,
    ``{(filament, end): (point, direction)}``; ``doubtful`` which rows lie where their identity is uncertain;
    ``touching_only`` whether the filaments touch with no bundle region found."""
    dz = spacing[0]
    ids = np.sort(tr.filament.unique())
    fil_i = fil.set_index("filament").reindex(ids)
    fanouts = [k for k in fanout_lines if np.isfinite(fil_i[f"alpha_{k[1]}_deg"].get(k[0], np.nan))]
    used = np.array([not bool(fil_i[f"alpha_{e}_outlier"].get(f, False)) for f, e in fanouts], bool)
    setting = _Setting(tr, tangents, pos_mm, region, d, dz, ids, [fanout_lines[k][1] for k in fanouts], used)
    spread, direction_spread, point_spread = _axis_spreads(setting, np.asarray(point, float), replicates)
    one = pd.Index([0])
    nan_ids = np.full(len(ids), np.nan)
    doubtful = np.zeros(len(tr), bool) if doubtful is None else np.asarray(doubtful, bool)
    regime = 1.0 if touching_only else 0.0
    used_rows = (tr.region == "bundle").to_numpy() if region is not None else np.ones(len(tr), bool)
    share_all = float(doubtful[used_rows].mean()) if used_rows.any() else 0.0
    out = {"tilt_deg": pd.DataFrame({"axis": direction_spread, "identity": share_all, "regime": regime,
                                     "floor": 1.0}, index=one),
           "axis_point_mm": pd.DataFrame({"axis": point_spread, "identity": share_all, "regime": regime,
                                          "floor": 1.0}, index=one)}
    central_rows = (tr.s_mm.abs() <= d).to_numpy()
    fid = tr.filament.to_numpy()
    share_central = _share(doubtful, central_rows, fid, ids)
    excess = _excess_residual(tr)
    dx = float(spacing[2])
    model_central = _median_of(excess, central_rows, fid, ids)
    model_all = float(np.median(excess[used_rows])) if used_rows.any() else 0.0
    out["tilt_deg"]["model"] = model_all
    out["axis_point_mm"]["model"] = model_all * dx
    # radii: a mean over the rows within d/2 of the central cross-section
    near = tr[tr.s_mm.abs() <= d / 2].groupby("filament").size().reindex(ids).to_numpy(float)
    r_noise = sigma / np.sqrt(np.maximum(np.nan_to_num(near), 1.0))
    r = fil_i.r_mm.to_numpy(float)
    wobble = _wobble(tr, ("r_mm", "phi_deg"), d, ids)
    out["r_mm"] = pd.DataFrame({"axis": spread.get("r_mm", nan_ids), "noise": r_noise, "wobble": wobble["r_mm"],
                                "model": model_central * dx,
                                "identity": share_central * r, "regime": regime * r, "floor": r}, index=ids)
    ok = np.isfinite(r)
    radii = central_radii(pd.DataFrame({"r_mm": r[ok]}))
    values = {"R_g_mm": radii.R_g_mm, "R_min_mm": radii.R_min_mm, "R_max_mm": radii.R_max_mm}
    at = {"R_min_mm": int(np.argmin(r[ok])), "R_max_mm": int(np.argmax(r[ok]))} if ok.any() else {}

    def of_radius(key, v, error=False):
        """A radius' share of a per-filament term: its filament's for R_min and R_max; for R_g the mean, or for
        an error the error of a mean (the RMS over the square root of the filaments' number)."""
        v = np.asarray(v, float)[ok]
        if not len(v):
            return np.nan
        if key != "R_g_mm":
            return float(v[at[key]])
        return float(np.sqrt(np.mean(v**2) / len(v))) if error else float(np.mean(v))

    for key, value in values.items():
        out[key] = pd.DataFrame({"axis": spread.get(key, np.nan), "noise": of_radius(key, r_noise, error=True),
                                 "wobble": of_radius(key, wobble["r_mm"], error=True),
                                 "model": of_radius(key, model_central) * dx,
                                 "identity": of_radius(key, share_central) * value,
                                 "regime": regime * value, "floor": value}, index=one)
    # phi: the tangent's cubic over its window; its slope's noise is sigma sqrt(sum c_k^2) / dz per component
    window = tangent_window(d, dz) | 1
    slope_noise = sigma * float(np.sqrt((savgol_coeffs(window, 3, deriv=1, use="dot") ** 2).sum())) / dz
    phi = fil_i.phi_deg.to_numpy(float)
    out["phi_deg"] = pd.DataFrame({"axis": spread.get("phi_deg", nan_ids),
                                   "noise": np.degrees(slope_noise * np.cos(np.radians(phi)) ** 2),
                                   "wobble": wobble["phi_deg"],
                                   "inner": d / (np.nan_to_num(r, nan=0.0) + d), "model": model_central,
                                   "identity": share_central, "regime": regime, "floor": 1.0}, index=ids)
    out["twist_rate_rad_per_mm"] = pd.DataFrame(
        {"axis": spread.get("omega", np.nan), "fit": np.nan if omega_se is None else omega_se,
         "model": (float(np.median(excess[setting.core])) if setting.core is not None and setting.core.any() else 0.0)
         * (np.nan if omega is None else abs(omega)),
         "identity": (float(doubtful[setting.core].mean()) if setting.core is not None and setting.core.any() else 0.0)
         * (np.nan if omega is None else abs(omega)),
         "floor": np.nan if omega is None else abs(omega)}, index=one)
    # a bundle cut by the field of view has a lower bound for L_B, not a value with an error bar
    whole = region is not None and not region.cut_by_field_of_view
    alphas = np.array([float(fil_i[f"alpha_{e}_deg"][f]) for f, e in fanouts], float)[used] if fanouts else []
    junction = (float(radii.R_max_mm) / math.tan(math.radians(max(float(np.mean(alphas)), 5.0)))
                if whole and len(alphas) and np.isfinite(radii.R_max_mm) else np.nan)
    out["L_B_mm"] = pd.DataFrame({"exits": region.length_se_mm if whole else np.nan, "junction": junction,
                                  "diameter": d if whole else np.nan,
                                  "floor": region.length_mm if whole else np.nan}, index=one)
    out["alpha_end_deg"] = _alpha_terms(fil_i, fanouts, spread.get("alpha_deg"), sigma, d, dz, tr, doubtful, regime,
                                        excess)
    out["alpha_f_deg"] = pd.DataFrame({"axis": spread.get("alpha_f_deg", np.nan), "each": np.nan, "regime": regime,
                                       "floor": 1.0}, index=one)
    bundle_rows = (tr.region == "bundle").to_numpy()
    out.update(_migration_terms(setting, fil_i, sigma, spread, _share(doubtful, bundle_rows, fid, ids),
                                _median_of(excess, bundle_rows, fid, ids)))
    return out


def combine(terms: dict[str, pd.DataFrame], coefficients=None) -> dict[str, pd.Series]:
    """The errors from their terms: ``sqrt(sum_k (c_k f_k)^2)`` per value (a NaN term counts as 0; every term NaN
    gives NaN). ``alpha_f_deg``'s ``each`` term is the rms of the fan-outs' own errors (those alpha_f averages)
    over the square root of their number, formed here from ``alpha_end_deg``'s."""
    coefficients = COEFFICIENTS if coefficients is None else coefficients
    out = {}
    for q in terms:
        table = terms[q]
        if q == "alpha_f_deg" and "alpha_end_deg" in out:
            each = out["alpha_end_deg"][terms["alpha_end_deg"]["used"].to_numpy(bool)].dropna()
            table = table.assign(each=float(np.sqrt(np.mean(each**2) / len(each))) if len(each) else np.nan)
        c = coefficients[q]
        parts = np.column_stack([(c.get(t, 0.0) * table[t].to_numpy(float)) ** 2 for t in TERMS[q]])
        total = np.sqrt(np.nansum(parts, axis=1))
        total[~np.isfinite(parts).any(axis=1)] = np.nan
        out[q] = pd.Series(total, index=table.index)
    return out


class _Setting:
    """What is measured again about each refitted axis: the rows, their tangents and centres, the bundle's core
    and region, and the fan-outs' straight lines (``used``: those alpha_f averages)."""

    def __init__(self, tr, tangents, pos_mm, region, d, dz, ids, fanout_dirs, used):
        self.tr, self.tangents, self.pos_mm, self.region, self.d, self.dz = tr, tangents, pos_mm, region, d, dz
        self.ids, self.fanout_dirs, self.used = ids, np.asarray(fanout_dirs, float).reshape(-1, 3), used
        self.fid = tr.filament.to_numpy()
        self.core = None
        self.s_range = None
        if region is not None:
            half = 0.25 * (region.s_end_mm - region.s_start_mm)
            self.core = ((tr.region == "bundle") & (tr.s_mm.abs() <= half)).to_numpy()
            self.s_range = (region.s_start_mm, region.s_end_mm)

    def numbers(self, centre, u) -> dict:
        """Every number the axis moves, measured about the axis through ``centre`` along ``u`` (the central
        section's radii and phi as :func:`~ctbundle.measure._radial.at_central_section` takes them)."""
        s, r, radial = radial_offsets(self.pos_mm, centre, u)
        phi = inclination_deg(self.tangents, u)
        frame = pd.DataFrame({"filament": self.fid, "s_mm": s, "r_mm": r, "phi_deg": phi})
        at_c = at_central_section(frame, self.d)
        radii = central_radii(at_c)
        at_c = at_c.reindex(self.ids)
        out = {"r_mm": at_c.r_mm.to_numpy(float), "phi_deg": at_c.phi_deg.to_numpy(float),
               "R_g_mm": radii.R_g_mm, "R_min_mm": radii.R_min_mm, "R_max_mm": radii.R_max_mm}
        if self.core is not None and self.core.any():
            t = azimuthal_tan(self.tangents[self.core], radial[self.core], u)
            g = frame[self.core].assign(t=t).groupby("filament")
            omega, _ = twist_rate(g.r_mm.mean(), g.t.mean())
            out["omega"] = np.nan if omega is None else omega
        if len(self.fanout_dirs):
            # a fan-out's alpha moves with the axis as its line's angle to it does
            angles = np.degrees(np.arccos(np.clip(np.abs(self.fanout_dirs @ u), 0.0, 1.0)))
            out["alpha_deg"] = angles
            out["alpha_f_deg"] = float(angles[self.used].mean()) if self.used.any() else np.nan
        if self.region is not None:
            out.update(self.migration(s, r))
        return out

    def migration(self, s, r, s_range=None) -> dict:
        """Ybar, D, I and F of each filament over the bundle region (``s_range``: its ends, the region's by
        default)."""
        frame = self.tr[["filament", "z", "region"]].assign(s_mm=s, r_mm=r)
        mig = migration_statistics(frame, self.d, self.dz, self.s_range if s_range is None else s_range)
        mig = mig.set_index("filament").reindex(self.ids)
        return {key: mig[key].to_numpy(float) for key in MIGRATION_NUMBERS}


def _axis_spreads(setting: _Setting, centre, replicates) -> tuple[dict, float, float]:
    """The jackknife standard error of every number the axis moves; and of the axis itself, per direction
    across it: its direction (deg; the tilt's error bar, which a tilt near 0 cannot show as a spread of
    tilts) and its point at the central cross-section (mm)."""
    numbers, points, directions = [], [], []
    for p, u in replicates:
        c = p + float((centre - p) @ u) * u  # the central cross-section's point on the refitted axis
        numbers.append(setting.numbers(c, u))
        points.append(c)
        directions.append(u)
    if len(numbers) < 3:
        return {}, np.nan, np.nan
    spread = {k: replicate_spread(np.array([n[k] for n in numbers], float)) for k in numbers[0]}
    per_direction = [float(np.linalg.norm(replicate_spread(np.array(v))) / math.sqrt(2)) for v in (directions, points)]
    return spread, math.degrees(per_direction[0]), per_direction[1]


def _wobble(tr, columns, d, ids) -> dict[str, np.ndarray]:
    """Per filament (``ids``) and column, the RMS of the rows within d of the central cross-section about their
    straight line in s: how much the number wanders over the slices next to those it is measured on (a
    correlated error that the second differences' white noise does not show; on phantoms the sixth of phi values
    with the largest such wobble held most of the misses beyond 1 deg). NaN with fewer than 5 rows."""
    near = tr[tr.s_mm.abs() <= d]
    out = {c: np.full(len(ids), np.nan) for c in columns}
    where = {f: k for k, f in enumerate(ids)}
    for f, g in near.groupby("filament"):
        s = g.s_mm.to_numpy(float)
        for c in columns:
            v = g[c].to_numpy(float)
            ok = np.isfinite(v)
            if ok.sum() >= 5 and np.ptp(s[ok]) > 0:
                fit = np.polyval(np.polyfit(s[ok], v[ok], 1), s[ok])
                out[c][where[f]] = float(np.sqrt(np.mean((v[ok] - fit) ** 2)))
    return out


def _excess_residual(tr) -> np.ndarray:
    """Each row's model residual beyond 1 (the noise), at least 0; 0 where the tracks carry none."""
    if "residual" not in tr:
        return np.zeros(len(tr))
    return np.nan_to_num(np.clip(tr.residual.to_numpy(float) - 1.0, 0.0, None))


def _median_of(values, rows, fid, ids) -> np.ndarray:
    """Per filament (``ids``), the median of ``values`` over its ``rows`` (a mask); 0 without rows."""
    frame = pd.DataFrame({"f": fid[rows], "v": values[rows]})
    return frame.groupby("f").v.median().reindex(ids).fillna(0.0).to_numpy(float)


def _share(flag_rows, rows, fid, ids) -> np.ndarray:
    """Per filament (``ids``), the share of its ``rows`` (a mask) where ``flag_rows`` holds (0 without rows)."""
    frame = pd.DataFrame({"f": fid[rows], "v": flag_rows[rows].astype(float)})
    return frame.groupby("f").v.mean().reindex(ids).fillna(0.0).to_numpy(float)


def _alpha_terms(fil_i, fanouts, axis_spread, sigma, d, dz, tr, doubtful, regime, excess) -> pd.DataFrame:
    """The terms of each fan-out's alpha, indexed by (filament, end), with ``used`` (not an outlier)."""
    rows = []
    fid, s = tr.filament.to_numpy(), tr.s_mm.to_numpy()
    for k, (f, end) in enumerate(fanouts):
        alpha = float(fil_i[f"alpha_{end}_deg"][f])
        lo, hi = float(fil_i[f"fanout_{end}_s_start_mm"][f]), float(fil_i[f"fanout_{end}_s_end_mm"][f])
        length = hi - lo
        region_rows = (fid == f) & (s >= lo) & (s <= hi)
        n = max(int(round(length / dz)) + 1, 3)  # rows along the region (one per slice)
        # a straight line's slope over n rows dz apart: sigma sqrt(12 / (n (n^2 - 1))) / dz per component
        slope = sigma * math.sqrt(12.0 / (n * (n * n - 1))) / dz
        rows.append({"filament": int(f), "end": end,
                     "axis": np.nan if axis_spread is None else float(axis_spread[k]),
                     "noise": math.degrees(slope * math.cos(math.radians(alpha)) ** 2),
                     "short": d / max(length, dz),
                     "bend": abs(alpha - float(fil_i[f"alpha_{end}_line_deg"][f])),
                     "turn": math.degrees(float(fil_i[f"fanout_{end}_curvature_per_mm"][f]) * length
                                          / max(math.cos(math.radians(alpha)), 0.1)),
                     "choice": abs(alpha - float(fil_i[f"alpha_{end}_other_fit_deg"][f])),
                     "model": float(np.median(excess[region_rows])) if region_rows.any() else 0.0,
                     "identity": float(doubtful[region_rows].mean()) if region_rows.any() else 0.0,
                     "regime": regime, "floor": 1.0, "used": not bool(fil_i[f"alpha_{end}_outlier"][f])})
    columns = ["filament", "end", "axis", "noise", "short", "bend", "turn", "choice", "model", "identity", "regime",
               "floor", "used"]
    return pd.DataFrame(rows, columns=columns).set_index(["filament", "end"])


def _migration_terms(setting: _Setting, fil_i, sigma, spread, identity, model) -> dict[str, pd.DataFrame]:
    """The terms of Ybar, D, I and F: the axis, the region's ends moved in by d/2, and the centres' noise (through
    R_B, the mean of each slice's largest radius, through Y's scatter about its mean, and through the smoothed
    derivative that makes I)."""
    ids = setting.ids
    nan = np.full(len(ids), np.nan)
    columns = ("axis", "ends", "noise", "model", "identity", "floor")
    if setting.region is None or "mean_position" not in fil_i:
        return {key: pd.DataFrame({c: nan for c in columns}, index=ids) for key in MIGRATION_NUMBERS}
    tr, h = setting.tr, 0.5 * setting.d
    lo, hi = setting.s_range
    moved = setting.migration(tr.s_mm.to_numpy(), tr.r_mm.to_numpy(), (lo + h, hi - h))
    value = {key: fil_i[key].to_numpy(float) for key in MIGRATION_NUMBERS}
    ybar, D, intensity = value["mean_position"], value["rms_deviation"], value["intensity_per_mm"]
    inside = tr[tr.region == "bundle"]
    R_B = float(inside.groupby("z").r_mm.max().mean()) if len(inside) else np.nan
    # Y = (r / R_B)^2: a centre's noise sigma moves Y by 2 sqrt(Y) sigma / R_B, and R_B (a mean of maxima) by sigma
    sigma_Y = 2.0 * np.sqrt(np.clip(ybar, 0, None)) * sigma / R_B
    # noise adds in quadrature to a spread (D) or a derivative's RMS (I): sqrt(v^2 + n^2) - v, at most n
    def added(v, n):
        return np.minimum(n, n**2 / np.maximum(2 * v, 1e-9))
    window = intensity_window(setting.d, setting.dz)
    derivative = sigma_Y * float(np.sqrt((savgol_coeffs(window, 2, deriv=1, use="dot") ** 2).sum())) / setting.dz
    noise = {"mean_position": 2.0 * ybar * sigma / R_B, "rms_deviation": added(D, sigma_Y),
             "intensity_per_mm": added(intensity, derivative)}
    # F = I / (2 sqrt(3) D): its relative error from theirs
    with np.errstate(divide="ignore", invalid="ignore"):
        noise["frequency_per_mm"] = value["frequency_per_mm"] * np.hypot(noise["intensity_per_mm"] / intensity,
                                                                         noise["rms_deviation"] / D)
    relative = ("intensity_per_mm", "frequency_per_mm")  # per mm, their terms scale with the number
    out = {}
    for key in MIGRATION_NUMBERS:
        scale = np.abs(value[key]) if key in relative else 1.0
        out[key] = pd.DataFrame({"axis": spread.get(key, nan), "ends": np.abs(moved[key] - value[key]),
                                 "noise": noise[key], "model": model * scale, "identity": identity * scale,
                                 "floor": scale * np.ones(len(ids))}, index=ids)
    return out
