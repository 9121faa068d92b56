"""measure_bundle: the structure of the bundle from tracked paths, stage by stage.

Each quantity is computed in the module named after it (see :mod:`ctbundle.measure`); this
module checks the tracks, calls the stages in order and packages their results.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd

from .. import model
from .._shared.describe import fmt, pm
from .._shared.findings import issue
from ._axis import axis_and_region, radial_offsets
from ._contacts import CONTACT_TOLERANCE, contacts_per_slice, touching_pairs
from ._fanout import (OUTLIER_MARGIN_MM, OUTLIER_SLACK, alpha_statistics, clamp_length, entry_radius, fanout_alphas,
                     fanout_outliers, missing_alphas, predicted_alpha_deg)
from ._inclination import (EQ2_RELATIVE_SE, azimuthal_tan, ellipse_estimates, handedness, inclination_deg,
                          path_tangents, tangent_window, twist_rate)
from ._migration import migration_statistics
from ._radial import at_central_section, central_radii, central_section, measured_centre, radial_profiles
from ._region import BundleRegion, region_labels
from ._uncertainty import combine, contact_band_mm, contact_terms, error_terms, too_wide, track_noise_mm

__all__ = ["BundleMeasurement", "measure_bundle", "bundle_axis_and_region"]


@dataclass(frozen=True)
class BundleMeasurement:
    """The bundle's structure measured from tracked paths (see the module docstring for the methods).

    axis_point_vox : (z, y, x) point of the twist axis at the central cross-section.
    axis_direction : unit direction (dz, dy, dx) in physical space, dz > 0.
    tilt_deg : angle of the axis to the scanner z axis.
    region : the :class:`~ctbundle.measure._region.BundleRegion` (ends, L_B), or None (no bundle).
    central_z : slice of the central cross-section.
    R_g_mm, R_min_mm, R_max_mm : at the central cross-section.
    twist_rate_rad_per_mm, twist_rate_se_rad_per_mm : Omega_B of Eq. (2) and its standard error.
    handedness : the twist's hand, ``"right"`` or ``"left"`` (:func:`~ctbundle.measure._inclination.handedness`:
        in the volume's frame x = column, y = row, z = slice; a volume stored mirrored, or with its slices in
        reverse order, shows the other hand), None where the filaments disagree.
    predicted_twist_rate_rad_per_mm : (theta - theta_c) / L_B when theta and theta_c are given.
    errors : the error bars of the bundle's numbers (one standard deviation, in each number's unit, calibrated on
        phantoms: :mod:`~ctbundle.measure._uncertainty`), keyed by :data:`SCALAR_ERRORS`; the filaments' in
        ``filaments`` (``r_err_mm``, ``phi_err_deg``, ``alpha_<end>_err_deg``, ``alpha_err_deg``,
        ``mean_position_err``, ``rms_deviation_err``, ``intensity_err_per_mm``, ``frequency_err_per_mm``);
        ``error_terms`` what each is made of (a table per quantity,
        one column per term of :data:`~ctbundle.measure._uncertainty.TERMS`).
    alpha_f_deg, alpha_f_spread_deg : mean and standard deviation of the fan-outs' inclinations (each the
        mean local inclination over its region in view), outliers left out; ``alpha_f_count`` how many
        fan-outs that is, ``alpha_f_missing`` how many had none, by reason, ``fanout_outliers`` the ones
        left out (filament, end, alpha, the others' median, the radius at which its line crosses the
        clamp plane and the ring's radius there).
    length_mm : clamp-to-clamp distance L from the fan-outs (with the clamp radius), else None.
    contacts_mean_per_section : mean number of touching pairs per cross-section in the bundle.
    tracks : the input tracks with ``s_mm, r_mm, phi_deg, region`` added.
    filaments : one row per filament (see ``FILAMENT_COLUMNS`` in the README).
    profiles : one row per slice: ``z, s_mm, n, R_g_mm, R_min_mm, R_max_mm, contacts, region``.
    contacts : one row per touching pair and slice: ``z, filament_a, filament_b, distance_mm``.
    """

    n_filaments: int
    voxel_size_mm: tuple[float, float, float]
    diameter_mm: float
    axis_point_vox: tuple[float, float, float]
    axis_direction: tuple[float, float, float]
    tilt_deg: float
    region: BundleRegion | None
    central_z: int
    R_g_mm: float
    R_min_mm: float
    R_max_mm: float
    twist_rate_rad_per_mm: float | None
    twist_rate_se_rad_per_mm: float | None
    predicted_twist_rate_rad_per_mm: float | None
    alpha_f_deg: float | None
    alpha_f_spread_deg: float | None
    length_mm: float | None
    contacts_mean_per_section: float
    tracks: pd.DataFrame = field(repr=False)
    filaments: pd.DataFrame = field(repr=False)
    profiles: pd.DataFrame = field(repr=False)
    contacts: pd.DataFrame = field(repr=False)
    warnings: tuple[str, ...] = ()
    flags: tuple[str, ...] = ()
    alpha_f_count: int = 0
    alpha_f_missing: dict = field(default_factory=dict)
    fanout_outliers: tuple[dict, ...] = ()
    handedness: str | None = None
    errors: dict = field(default_factory=dict)
    error_terms: dict = field(default_factory=dict, repr=False)

    def error(self, name: str) -> float:
        """The error bar (one standard deviation, the number's unit) of one of the bundle's numbers,
        :data:`SCALAR_ERRORS` (``"tilt_deg"``, ``"R_g_mm"``, ...); NaN where it has none."""
        return float(self.errors.get(name, np.nan))

    def summary(self) -> dict:
        """The JSON summary: the keys of ``summary.json``."""
        def num(v):
            return None if v is None or not np.isfinite(v) else float(v)

        fil = []
        for r in self.filaments.itertuples():
            fil.append({"filament": int(r.filament), "r_mm": num(r.r_mm), "r_err_mm": num(r.r_err_mm),
                        "phi_deg": num(r.phi_deg), "phi_err_deg": num(r.phi_err_deg),
                        "phi_ellipse_deg": num(r.phi_ellipse_deg), "alpha_deg": num(r.alpha_deg),
                        "alpha_err_deg": num(r.alpha_err_deg),
                        "alpha_low_deg": num(r.alpha_low_deg), "alpha_low_err_deg": num(r.alpha_low_err_deg),
                        "alpha_high_deg": num(r.alpha_high_deg), "alpha_high_err_deg": num(r.alpha_high_err_deg),
                        "alpha_low_reason": r.alpha_low_reason or None,
                        "alpha_high_reason": r.alpha_high_reason or None,
                        "migration": {"mean_position": num(r.mean_position),
                                      "mean_position_err": num(r.mean_position_err),
                                      "rms_deviation": num(r.rms_deviation),
                                      "rms_deviation_err": num(r.rms_deviation_err),
                                      "intensity_per_mm": num(r.intensity_per_mm),
                                      "intensity_err_per_mm": num(r.intensity_err_per_mm),
                                      "frequency_per_mm": num(r.frequency_per_mm),
                                      "frequency_err_per_mm": num(r.frequency_err_per_mm)}})
        return {
            "n_filaments": int(self.n_filaments),
            "voxel_size_mm": [float(v) for v in self.voxel_size_mm],
            "diameter_mm": float(self.diameter_mm),
            "axis": {"point_vox": [float(v) for v in self.axis_point_vox],
                     "point_err_mm": num(self.error("axis_point_mm")),
                     "direction": [float(v) for v in self.axis_direction], "tilt_deg": float(self.tilt_deg),
                     "tilt_err_deg": num(self.error("tilt_deg"))},
            "bundle": None if self.region is None else {**self.region.summary(),
                                                        "length_err_mm": num(self.error("L_B_mm"))},
            "central": {"z": int(self.central_z), "R_g_mm": num(self.R_g_mm), "R_g_err_mm": num(self.error("R_g_mm")),
                        "R_min_mm": num(self.R_min_mm), "R_min_err_mm": num(self.error("R_min_mm")),
                        "R_max_mm": num(self.R_max_mm), "R_max_err_mm": num(self.error("R_max_mm"))},
            "twist_rate_rad_per_mm": num(self.twist_rate_rad_per_mm),
            "twist_rate_err_rad_per_mm": num(self.error("twist_rate_rad_per_mm")),
            "twist_rate_se_rad_per_mm": num(self.twist_rate_se_rad_per_mm),
            "twist_handedness": self.handedness,
            "predicted_twist_rate_rad_per_mm": num(self.predicted_twist_rate_rad_per_mm),
            "alpha_f_deg": num(self.alpha_f_deg), "alpha_f_err_deg": num(self.error("alpha_f_deg")),
            "alpha_f_spread_deg": num(self.alpha_f_spread_deg),
            "alpha_f_count": int(self.alpha_f_count), "fanouts": 2 * int(self.n_filaments),
            "alpha_f_missing": dict(self.alpha_f_missing),
            "fanout_outliers": [dict(o) for o in self.fanout_outliers],
            "length_mm": num(self.length_mm),
            "filaments": fil,
            "contacts": {"mean_per_section": num(self.contacts_mean_per_section),
                         "mean_per_section_err": num(self.error("contacts_per_section"))},
            "warnings": list(self.warnings), "flags": list(self.flags),
        }

    def describe(self) -> list[tuple[str, str]]:
        """The measurement as (label, text) lines: axis, bundle region, central radii, Eq. (2), fan-outs,
        migration and contacts; the command line prints them."""
        lines = [("twist axis", f"tilt {pm(self.tilt_deg, self.error('tilt_deg'), ' deg', '.2f')}, through (z, y, x) = "
                                f"({', '.join(f'{v:.1f}' for v in self.axis_point_vox)}) vox; "
                                + (f"{self.handedness}-handed twist" if self.handedness else
                                   "handedness undecided (the filaments disagree)"))]
        if self.region is None:
            lines.append(("bundle", "none: the filaments do not touch (hyperboloid regime)"))
        else:
            cut = self.region.cut_by_field_of_view
            lines.append(("bundle", f"slices {self.region.z_start}-{self.region.z_end}, "
                                    f"L_B {'>=' if cut else '='} "
                                    f"{pm(self.region.length_mm, self.error('L_B_mm'), ' mm', '.2f')}"
                                    + (" (the bundle is cut by the field of view)" if cut else "")))
        lines.append(("central", f"slice {self.central_z}: "
                                 + ", ".join(f"{k[:-3]} = {pm(getattr(self, k), self.error(k), ' mm')}"
                                             for k in ("R_g_mm", "R_min_mm", "R_max_mm"))))
        if self.twist_rate_rad_per_mm is not None:
            # the error bar is the calibrated one; the fit's standard error (the filaments' scatter about one twist
            # rate) is one of its terms, said beside it
            line = (f"Omega_B = {pm(self.twist_rate_rad_per_mm, self.error('twist_rate_rad_per_mm'), ' rad/mm', '.4f')}"
                    f" (the fit's standard error alone {self.twist_rate_se_rad_per_mm:.4f}: the filaments' scatter "
                    f"about Eq. (2))")
            if self.predicted_twist_rate_rad_per_mm is not None:
                line += f" (predicted (theta - theta_c)/L_B = {self.predicted_twist_rate_rad_per_mm:.4f})"
            lines.append(("Eq. (2)", line))
        lines.append(("fan-outs", f"alpha_f = {pm(self.alpha_f_deg, self.error('alpha_f_deg'), ' deg', '.2f')} "
                                  f"(spread {fmt(self.alpha_f_spread_deg, '.2f', ' deg')}) over "
                                  f"{self.alpha_f_count} of {2 * self.n_filaments} fan-outs"
                                  + (f", L = {self.length_mm:.2f} mm" if self.length_mm is not None else "")))
        missing = ", ".join(f"{k} {v}" for k, v in self.alpha_f_missing.items())
        if missing or self.fanout_outliers:
            lines.append(("", "; ".join(part for part in (
                f"none measured: {missing}" if missing else "",
                "left out as outliers: " + ", ".join(f"filament {o['filament']} {o['end']}"
                                                      for o in self.fanout_outliers)
                if self.fanout_outliers else "") if part)))
        fil = self.filaments
        if "rms_deviation" in fil and fil.rms_deviation.notna().any():
            lines.append(("migration", f"mean Ybar {fil.mean_position.mean():.3f}, "
                                       f"mean D {fil.rms_deviation.mean():.3f}, "
                                       f"mean I {fil.intensity_per_mm.mean():.4f} /mm"))
        lines.append(("contacts", f"{pm(self.contacts_mean_per_section, self.error('contacts_per_section'), '', '.1f')}"
                                  f" touching pairs per cross-section (bundle mean)"))
        return lines


def bundle_axis_and_region(tracks: pd.DataFrame, voxel_size_mm, diameter_mm: float, *,
                           contact_tolerance: float = CONTACT_TOLERANCE):
    """The twist axis and the bundle region as :func:`measure_bundle` finds them, and nothing else.

    No error bars, per-filament numbers or findings: for exact centrelines (a simulated state's), where
    the axis' jackknife that makes most of :func:`measure_bundle`'s time tells nothing. Returns ``point``
    (mm, (z, y, x), the axis' point the region's ``s_start_mm, s_end_mm`` are measured from), ``direction``
    (unit, dz > 0) and the :class:`~ctbundle.measure._region.BundleRegion` (None where there is no bundle).
    """
    tr, spacing, d = _checked(tracks, voxel_size_mm, diameter_mm)
    pos = np.column_stack([tr.z * spacing[0], tr.y * spacing[1], tr.x * spacing[2]]).astype(float)
    near = touching_pairs(tr, spacing, d, contact_tolerance)
    contacts = near[near.distance_mm <= (1 + contact_tolerance) * d]
    per_slice = contacts_per_slice(contacts, np.unique(tr.z.to_numpy().astype(int)))
    point, direction, region, _ = axis_and_region(tr, pos, d, per_slice, replicates=False)
    return point, direction, region


def measure_bundle(tracks: pd.DataFrame, voxel_size_mm, diameter_mm: float, *, cross_sections=None,
                   theta_deg: float | None = None, theta_c_deg: float | None = None,
                   clamp_radius_mm: float | None = None, contact_tolerance: float = CONTACT_TOLERANCE,
                   quality: pd.DataFrame | None = None, uncertain_identities=()) -> BundleMeasurement:
    """Measure twist axis, bundle region, radii, inclinations, Eq. (2), fan-outs, migration and contacts.

    Parameters
    ----------
    tracks : DataFrame
        ``filament, z, y, x`` (voxels), one row per filament and slice (gaps closed), and optionally
        ``tilt_deg``; the ``tracks`` of :func:`ctbundle.track_volume`.
    voxel_size_mm : (dz, dy, dx)
    diameter_mm : float
        Filament diameter d.
    cross_sections : DataFrame, optional
        The cross-section table (for the ellipse's tilt direction, ``phi_ellipse_deg``).
    theta_deg, theta_c_deg : float, optional
        Applied twist and contact angle, for the Eq. (2) prediction (both needed) and, before
        contact, the fan-out prediction (theta).
    clamp_radius_mm : float, optional
        R_0, for L and the Eq. (9) comparison.
    contact_tolerance : float
        Axes within (1 + tolerance) d touch.
    quality : DataFrame, optional
        The tracking's ``quality`` table (``filament, end_low, end_high``): why each track ends, for the
        reason a fan-out has no inclination (``cut_by_image_edge``, ``fanout_out_of_view``).
    uncertain_identities : sequence of (filament, filament, z_first, z_last), optional
        The runs of slices where the tracking's identities are uncertain (the tracking's
        ``uncertain_identities``): the numbers measured over them carry it in their error bars.

    Returns
    -------
    BundleMeasurement
        What could not be measured is None or NaN there, with a warning (also issued, a
        :class:`~ctbundle._shared.findings.CtbundleWarning`) and a flag saying why.

    Examples
    --------
    Two filaments wound about each other at 0.1 rad/mm, 1 mm from the axis, in 0.1 mm voxels; the
    helix fills the whole volume, so its region is cut by the field of view, and the result says so:

    >>> import numpy as np, pandas as pd
    >>> z = np.arange(200)
    >>> paths = [pd.DataFrame({"filament": k, "z": z, "y": 50 + 10 * np.cos(0.01 * z + np.pi * k),
    ...                        "x": 50 + 10 * np.sin(0.01 * z + np.pi * k)}) for k in (0, 1)]
    >>> m = measure_bundle(pd.concat(paths), (0.1, 0.1, 0.1), diameter_mm=2.0)
    >>> round(m.R_g_mm, 3), round(m.twist_rate_rad_per_mm, 3), m.flags
    (1.0, 0.1, ('bundle_cut_by_field_of_view',))
    """
    tr, spacing, d = _checked(tracks, voxel_size_mm, diameter_mm)
    dz, dy, dx = spacing
    ids = np.sort(tr.filament.unique())
    pos = np.column_stack([tr.z * dz, tr.y * dy, tr.x * dx]).astype(float)
    z_all = np.unique(tr.z.to_numpy().astype(int))

    # -- contacts: they do not depend on the axis (the pairs just beyond the limit are kept for its error bar)
    sigma = track_noise_mm(tr, spacing)  # the centres' noise, for the contacts' and every other error bar
    limit_mm, band_mm = (1 + contact_tolerance) * d, contact_band_mm(sigma)
    near = touching_pairs(tr, spacing, d, contact_tolerance, margin_mm=band_mm)
    contacts = near[near.distance_mm <= limit_mm].reset_index(drop=True)
    per_slice_contacts = contacts_per_slice(contacts, z_all)

    # -- axis and bundle region, refined together; then every position from the central cross-section
    point, direction, region, replicates = axis_and_region(tr, pos, d, per_slice_contacts)
    tangents = path_tangents(tr, spacing, d, direction)
    tr["s_mm"], tr["r_mm"], radial = radial_offsets(pos, point, direction)
    point, region, central_z, moved_note = _centred(tr, point, direction, region, d, dz, z_all)
    tilt_deg = math.degrees(math.acos(min(1.0, abs(direction[0]))))
    tr["phi_deg"] = inclination_deg(tangents, direction)
    tr["region"] = region_labels(tr, region)

    # -- per slice, then per filament: central r and phi, ellipse estimate, fan-outs, Eq. (2), migration
    profiles = radial_profiles(tr, per_slice_contacts)
    prof_in = profiles[profiles.region == "bundle"] if region is not None else profiles.iloc[0:0]
    contacts_mean = float(prof_in.contacts.mean()) if len(prof_in) else 0.0
    at_c = at_central_section(tr, d)
    ellipse = ellipse_estimates(tr, tangents, direction, central_z, cross_sections)
    fil, lines = _filament_table(tr, ids, region, at_c, ellipse, direction, point, spacing, d, profiles,
                                 clamp_radius_mm, _track_ends(quality), azimuthal_tan(tangents, radial, direction))
    omega, omega_se, omega_pred = _twist_rates(fil, region, theta_deg, theta_c_deg)
    fil = fil.merge(migration_statistics(
        tr, d, dz, None if region is None else (region.s_start_mm, region.s_end_mm)), on="filament", how="left")
    fil, outliers, length_mm = _fanouts(fil, lines, point, direction, region, clamp_radius_mm, theta_deg)
    alpha_f, alpha_spread, alpha_count = alpha_statistics(fil, {(o[0], o[1]) for o in outliers})

    doubtful = _doubtful_rows(tr, uncertain_identities)
    touching_only = region is None and bool((per_slice_contacts > 0).any())
    terms = error_terms(tr, tangents, pos, point, direction, replicates, region, fil, d, spacing, sigma, omega,
                        omega_se, lines, doubtful, touching_only)
    terms["contacts_per_section"] = contact_terms(near, prof_in.z.to_numpy(), limit_mm, band_mm, contacts_mean,
                                                  doubtful, (tr.region == "bundle").to_numpy())
    errors = combine(terms)
    fil = _with_errors(fil, errors)
    hand = handedness(tr, pos, point, direction, d)
    found, flags = _findings(omega, omega_se, region, per_slice_contacts, d, len(at_c), len(ids), central_z)
    _gap_and_outlier_findings(found, flags, moved_note, _unmeasured_share(z_all, region), fil, outliers)
    radii = central_radii(at_c)
    values = {"tilt_deg": tilt_deg, "R_g_mm": radii.R_g_mm, "R_min_mm": radii.R_min_mm, "R_max_mm": radii.R_max_mm,
              "twist_rate_rad_per_mm": omega, "L_B_mm": None if region is None else region.length_mm,
              "alpha_f_deg": alpha_f}
    _uncertain_findings(found, flags, errors, values, fil)
    if not replicates:
        # every number measured about the axis is then uncertain beyond its error bar: a pair of filaments at
        # 360 deg whose axis was 3 deg off had both fan-outs' alpha 3.2 deg off with error bars of 0.03-0.1 deg
        for flag in AXIS_DEPENDENT_FLAGS:
            if flag not in flags:
                flags.append(flag)
        found.append("too few slices and filaments to refit the twist axis without a part of them: its uncertainty, "
                     "and what it adds to every radius, inclination and migration statistic, is not in their error "
                     "bars (all flagged)")
    issue(found)
    return BundleMeasurement(
        n_filaments=len(ids), voxel_size_mm=spacing, diameter_mm=d,
        axis_point_vox=(float(point[0] / dz), float(point[1] / dy), float(point[2] / dx)),
        axis_direction=tuple(float(v) for v in direction), tilt_deg=tilt_deg, region=region, central_z=central_z,
        R_g_mm=radii.R_g_mm, R_min_mm=radii.R_min_mm, R_max_mm=radii.R_max_mm,
        twist_rate_rad_per_mm=omega, twist_rate_se_rad_per_mm=omega_se,
        predicted_twist_rate_rad_per_mm=omega_pred, alpha_f_deg=alpha_f, alpha_f_spread_deg=alpha_spread,
        length_mm=length_mm, contacts_mean_per_section=contacts_mean, tracks=tr, filaments=fil,
        profiles=profiles, contacts=contacts, warnings=tuple(found), flags=tuple(flags), alpha_f_count=alpha_count,
        alpha_f_missing=missing_alphas(fil), handedness=hand,
        fanout_outliers=tuple({"filament": f, "end": e, "alpha_deg": a, "others_median_deg": m,
                               "radius_at_clamp_mm": r_k, "clamp_ring_mm": ring} for f, e, a, m, r_k, ring in outliers),
        errors={key: _scalar(errors[key]) for key in SCALAR_ERRORS}, error_terms=terms)


def _centred(tr: pd.DataFrame, point, direction, region, d: float, dz: float, z_all):
    """Every position measured from the central cross-section: ``tr.s_mm`` shifted, the axis point moved
    there, the region's ends with it. The central section lies where every filament is measured within
    d/2 of it and half the tangents' window beyond (blank slices at the middle move it to the nearest such
    slice, said in the returned note). Returns ``point, region, central_z, note`` (note None where it did
    not move)."""
    s_mid, point, central_z = central_section(tr.s_mm, point, direction, region, dz, (z_all.min(), z_all.max()))
    margin = tangent_window(d, dz) // 2 + int(math.ceil(0.5 * d / dz))
    moved = measured_centre(tr.s_mm, tr.z, tr.filament, s_mid, central_z, d, margin) - s_mid
    note = None
    if moved:
        old_z = central_z
        s_mid, point = s_mid + moved, point + moved * direction
        central_z = int(np.clip(round(point[0] / dz), z_all.min(), z_all.max()))
        note = (f"the bundle's middle (slice {old_z}) lies in or near slices left out of tracking (blank): "
                f"the central cross-section is taken at slice {central_z}, the nearest where every filament "
                f"is measured, with the slices its inclination is fitted over ({moved:+.2f} mm along the axis)")
    tr["s_mm"] = tr.s_mm - s_mid
    if region is not None:
        region = replace(region, s_start_mm=region.s_start_mm - s_mid, s_end_mm=region.s_end_mm - s_mid)
    return point, region, central_z, note


def _twist_rates(fil: pd.DataFrame, region, theta_deg, theta_c_deg):
    """Omega_B fitted to Eq. (2) over the filaments' core (with each one's residual) and, given theta and
    theta_c and a whole bundle, the rate Eq. (2) predicts (with each filament's predicted phi). Returns
    ``omega, omega_se, omega_predicted`` (None where not measured)."""
    omega = omega_se = omega_pred = None
    if region is None:
        return omega, omega_se, omega_pred
    omega, omega_se = twist_rate(fil.r_core_mm, fil.tan_phi_core)
    if omega is not None:
        fil["eq2_residual_deg"] = np.degrees(np.arctan(fil.tan_phi_core) - np.arctan(omega * fil.r_core_mm))
    if theta_deg is not None and theta_c_deg is not None and not region.cut_by_field_of_view:
        # (theta - theta_c) / L_B needs the whole L_B: a bundle cut by the field of view gives a lower bound
        omega_pred = math.radians(theta_deg - theta_c_deg) / region.length_mm
        fil["phi_predicted_deg"] = np.degrees(model.bundle_inclination(
            math.radians(theta_deg), math.radians(theta_c_deg), region.length_mm, fil.r_core_mm))
    return omega, omega_se, omega_pred


def _fanouts(fil: pd.DataFrame, lines, point, direction, region, clamp_radius_mm, theta_deg):
    """The fan-outs' outliers (lines that miss the clamp ring the others reach: left out of alpha_f, its
    spread and L), L from the clamps and Eq. (9) / the hyperboloid's prediction of alpha, and each
    filament's alpha over its ends that are not outliers. Returns ``fil, outliers, length_mm``."""
    for col in ("r_core_mm", "r_entry_mm", "tan_phi_core", "s_clamp_low_mm", "s_clamp_high_mm"):
        if col not in fil:
            fil[col] = np.nan
    outliers = fanout_outliers(fil, lines, point, direction, clamp_radius_mm)
    length_mm = clamp_length(fil, outliers) if clamp_radius_mm is not None else None
    if length_mm is not None:
        predicted = predicted_alpha_deg(fil, region, length_mm, clamp_radius_mm, theta_deg)
        if predicted is not None:
            fil["alpha_predicted_deg"] = predicted
    left_out = {(o[0], o[1]) for o in outliers}  # (filament, end)
    for end in ("low", "high"):
        fil[f"alpha_{end}_outlier"] = [(int(f), end) in left_out for f in fil.filament]
    kept = fil[["alpha_low_deg", "alpha_high_deg"]].where(~fil[["alpha_low_outlier", "alpha_high_outlier"]].to_numpy())
    fil["alpha_deg"] = kept.mean(axis=1, skipna=True)
    return fil, outliers, length_mm


def _gap_and_outlier_findings(found: list, flags: list, moved_note, gap: float, fil: pd.DataFrame, outliers) -> None:
    """The findings of a moved central section (first), of a bundle region with more than ``MIGRATION_GAP``
    of its slices unmeasured (``migration_incomplete``) and of each fan-out outlier, added to ``found`` and
    ``flags``."""
    if moved_note:
        found.insert(0, moved_note)
    if gap > MIGRATION_GAP and fil.rms_deviation.notna().any():
        flags.append("migration_incomplete")
        found.append(f"{100 * gap:.0f}% of the bundle region's slices are not measured (blank): the migration "
                     f"statistics (Ybar, D, I, F) are those of the measured part, and a filament's path through "
                     f"the gap is unknown")
    for fid, end, alpha, near, r_k, ring in outliers:
        if "fanout_outlier" not in flags:
            flags.append("fanout_outlier")
        found.append(f"filament {fid}, {end} end: its fan-out ({alpha:.2f} deg; the others' median {near:.2f} deg) "
                     f"passes {r_k:.1f} mm from the axis at the clamp plane, where the others reach the ring at "
                     f"{ring:.1f} mm (more than the {OUTLIER_MARGIN_MM:g} mm, plus {OUTLIER_SLACK:g} of the "
                     f"distance to that plane, allowed): left out of alpha_f, its spread and L")


# the bundle's numbers that carry an error bar (BundleMeasurement.errors), named as the quantities of TOLERANCES
SCALAR_ERRORS = ("tilt_deg", "axis_point_mm", "R_g_mm", "R_min_mm", "R_max_mm", "twist_rate_rad_per_mm", "L_B_mm",
                 "alpha_f_deg", "contacts_per_section")
# the filaments table's error columns and the quantity each is the error of
FILAMENT_ERRORS = {"r_err_mm": "r_mm", "phi_err_deg": "phi_deg", "mean_position_err": "mean_position",
                   "rms_deviation_err": "rms_deviation", "intensity_err_per_mm": "intensity_per_mm",
                   "frequency_err_per_mm": "frequency_per_mm"}


def _doubtful_rows(tr: pd.DataFrame, uncertain_identities) -> np.ndarray:
    """Which rows of ``tr`` lie in a run of slices where their filament's identity is uncertain."""
    doubtful = np.zeros(len(tr), bool)
    fid, z = tr.filament.to_numpy(), tr.z.to_numpy()
    for a, b, z0, z1 in uncertain_identities:
        doubtful |= np.isin(fid, (a, b)) & (z >= z0) & (z <= z1)
    return doubtful


def _scalar(series) -> float:
    value = float(series.iloc[0]) if len(series) else math.nan
    return value if np.isfinite(value) else math.nan


def _with_errors(fil: pd.DataFrame, errors: dict) -> pd.DataFrame:
    """The filaments table with each value's error bar: ``r_err_mm``, ``phi_err_deg``, ``alpha_low_err_deg``,
    ``alpha_high_err_deg``, ``alpha_err_deg`` (of the mean of the ends that are not outliers),
    ``mean_position_err``, ``rms_deviation_err``, ``intensity_err_per_mm``, ``frequency_err_per_mm``."""
    fil = fil.copy()
    ids = fil.filament.to_numpy()
    for column, quantity in FILAMENT_ERRORS.items():
        fil[column] = errors[quantity].reindex(ids).to_numpy(float)
    alpha = errors["alpha_end_deg"]
    for end in ("low", "high"):
        fil[f"alpha_{end}_err_deg"] = [float(alpha.get((int(f), end), np.nan)) for f in ids]
    kept = fil[["alpha_low_err_deg", "alpha_high_err_deg"]].where(
        ~fil[["alpha_low_outlier", "alpha_high_outlier"]].to_numpy())
    count = kept.notna().sum(axis=1)
    fil["alpha_err_deg"] = np.where(count > 0, np.sqrt((kept**2).sum(axis=1)) / count.clip(lower=1), np.nan)
    return fil


# the flags of error bars over half their tolerance (_uncertain_findings)
UNCERTAINTY_FLAGS = ("axis_uncertain", "radii_uncertain", "twist_rate_uncertain", "bundle_length_uncertain",
                     "alpha_uncertain", "phi_uncertain", "migration_uncertain")
# the flags of the numbers measured about the twist axis, all raised where the axis' own uncertainty is unknown
AXIS_DEPENDENT_FLAGS = ("axis_uncertain", "radii_uncertain", "twist_rate_uncertain", "alpha_uncertain",
                        "phi_uncertain", "migration_uncertain")


def _uncertain_findings(found: list, flags: list, errors: dict, values: dict, fil: pd.DataFrame) -> None:
    """The numbers whose 2-sigma interval is wider than their tolerance (their error above half of it), flagged and
    named: ``axis_uncertain`` (the tilt), ``radii_uncertain`` (R_g, R_min, R_max), ``twist_rate_uncertain``,
    ``bundle_length_uncertain``, ``alpha_uncertain`` (alpha_f and each fan-out), ``phi_uncertain`` and
    ``migration_uncertain`` (each filament's). ``values``: the bundle's numbers, keyed as ``errors``."""
    def say(flag, text):
        if flag not in flags:
            flags.append(flag)
        found.append(text + " (one standard deviation; over half ctbundle's tolerance, see the README)")

    names = {"tilt_deg": ("axis_uncertain", "the twist axis' tilt", "deg"),
             "R_g_mm": ("radii_uncertain", "R_g", "mm"), "R_min_mm": ("radii_uncertain", "R_min", "mm"),
             "R_max_mm": ("radii_uncertain", "R_max", "mm"),
             "twist_rate_rad_per_mm": ("twist_rate_uncertain", "Omega_B", "rad/mm"),
             "L_B_mm": ("bundle_length_uncertain", "L_B", "mm"), "alpha_f_deg": ("alpha_uncertain", "alpha_f", "deg")}
    for quantity, (flag, label, unit) in names.items():
        err, value = _scalar(errors[quantity]), values.get(quantity)
        if value is not None and too_wide(quantity, err, value):
            say(flag, f"{label} = {value:.4g} {unit} is uncertain by {err:.2g} {unit}")
    per_filament = (("phi_deg", "phi_err_deg", "phi_uncertain", "phi", "deg"),
                    ("alpha_end_deg", "alpha_low_err_deg", "alpha_uncertain", "alpha at the low end", "deg"),
                    ("alpha_end_deg", "alpha_high_err_deg", "alpha_uncertain", "alpha at the high end", "deg"),
                    ("mean_position", "mean_position_err", "migration_uncertain", "Ybar", ""),
                    ("rms_deviation", "rms_deviation_err", "migration_uncertain", "D", ""))
    for quantity, column, flag, label, unit in per_filament:
        wide = [(int(f), e) for f, e in zip(fil.filament, fil[column]) if too_wide(quantity, e, 0.0)]
        if wide:
            each = ", ".join(f"{f} (+- {e:.2g}{' ' + unit if unit else ''})" for f, e in wide)
            say(flag, f"{label} of filament{'s' if len(wide) > 1 else ''} {each} is uncertain")


# the share of the bundle region's slices that may be unmeasured before the migration statistics are flagged: a
# gap of 1-2% moved Ybar and D by up to 0.006, of 7-12% by 0.02-0.05, against the truth over the whole region
# (scripts/validate_dropout.py, 2026-12-21; the tolerance is 0.02)
MIGRATION_GAP = 0.02


def _unmeasured_share(z_all, region) -> float:
    """The share of the slices of the bundle region without any track row (blank slices passed over)."""
    if region is None:
        return 0.0
    span = np.arange(region.z_start, region.z_end + 1)
    return float(np.mean(~np.isin(span, z_all))) if len(span) else 0.0


def _checked(tracks, voxel_size_mm, diameter_mm) -> tuple[pd.DataFrame, tuple[float, float, float], float]:
    """The tracks sorted by filament and z (a copy), the voxel size and the diameter, checked."""
    from .._shared.checks import RULES, check_number, check_table
    from ..io import parse_voxel_size

    if tracks is None or not len(tracks):
        raise ValueError("no tracks to measure")
    check_table("tracks", tracks, ("filament", "z", "y", "x"), "the tracks of ctbundle.track_volume (tracks.csv)")
    spacing = parse_voxel_size(voxel_size_mm, name="voxel_size_mm")
    d = check_number("diameter_mm", diameter_mm, RULES["diameter"], warn=False)
    tr = tracks.sort_values(["filament", "z"]).reset_index(drop=True).copy()
    n = tr.filament.nunique()
    if n < 2:
        raise ValueError(f"the tracks hold {n} filament(s): a bundle needs at least two")
    complete_slices = int((tr.groupby("z").size() == n).sum())
    if complete_slices < 5:
        raise ValueError(f"only {complete_slices} slices show all {n} filaments: too few to measure a bundle")
    return tr, spacing, d


def _filament_table(tr, ids, region, at_c, ellipse, direction, point, spacing, d, profiles, clamp_radius_mm,
                    track_ends, tan_twist) -> tuple[pd.DataFrame, dict]:
    """One row per filament: r and phi at the central cross-section, the ellipse's phi, in a bundle the
    mean r and the mean tangent of the path's turn about the axis (``tan_twist``, per row of ``tr``:
    :func:`~ctbundle.measure._inclination.azimuthal_tan`) over its central half (``r_core_mm``,
    ``tan_phi_core``: for Eq. (2)) and the entry radius, and the fan-outs."""
    rows, lines = [], {}
    core = None
    if region is not None:
        half = 0.25 * (region.s_end_mm - region.s_start_mm)
        core = ((tr.region == "bundle") & (tr.s_mm.abs() <= half)).to_numpy()
    fid_rows, r_rows = tr.filament.to_numpy(), tr.r_mm.to_numpy()
    for fid in ids:
        ft = tr[tr.filament == fid]
        row = {"filament": int(fid), "r_mm": float(at_c.r_mm.get(fid, np.nan)),
               "phi_deg": float(at_c.phi_deg.get(fid, np.nan)), "phi_ellipse_deg": ellipse.get(fid, np.nan)}
        if core is not None:
            fc = core & (fid_rows == fid)
            row["r_core_mm"] = float(r_rows[fc].mean()) if fc.any() else np.nan
            row["tan_phi_core"] = float(np.nanmean(tan_twist[fc])) if fc.any() else np.nan
            row["r_entry_mm"] = entry_radius(ft, region, d)
        fanouts, fitted = fanout_alphas(ft, region, direction, point, spacing, d, profiles, clamp_radius_mm,
                                        track_ends.get(int(fid)))
        row.update(fanouts)
        lines.update({(int(fid), end): line for end, line in fitted.items()})
        rows.append(row)
    return pd.DataFrame(rows), lines


def _track_ends(quality) -> dict:
    """{filament: {"low": why its track ends at low z, "high": ...}} from a tracking's quality table."""
    if quality is None or not {"filament", "end_low", "end_high"} <= set(quality.columns):
        return {}
    return {int(r.filament): {"low": r.end_low, "high": r.end_high} for r in quality.itertuples()}


def _findings(omega, omega_se, region, per_slice_contacts, d, n_central, n, central_z) -> tuple[list[str], list[str]]:
    """The warnings and flags of a measurement: what it could not measure, or measured poorly."""
    found: list[str] = []
    flags: list[str] = []
    if omega is not None and omega_se > EQ2_RELATIVE_SE * abs(omega):
        flags.append("poor_eq2_fit")
        found.append(f"Eq. (2) fits poorly: Omega_B = {omega:.4f} rad/mm with a fit standard error of {omega_se:.4f} "
                     f"(more than {100 * EQ2_RELATIVE_SE:.0f}% of it): the filaments do not share one twist rate")
    if region is None:
        flags.append("no_bundle")
        touching = int((per_slice_contacts > 0).sum())
        if touching:
            # past contact, but the filaments touch over too short a stretch for a bundle region: say so, not
            # "before contact" (series phantoms just past contact, 2026-12-16: true L_B 0.9-6.6 mm)
            flags.append("bundle_too_short")
            found.append(f"filaments touch in {touching} slices, but no region where they are wrapped together "
                         f"is longer than 2 d = {2 * d:.1f} mm along the axis (just past contact): no bundle "
                         f"region is measured, and L_B is below that")
        else:
            found.append("no two filaments touch in the central third of the tracked slices: no bundle region "
                         "(the hyperboloid regime, before contact)")
    elif region.cut_by_field_of_view:
        flags.append("bundle_cut_by_field_of_view")
        found.append(f"the bundle region reaches the end of the tracked slices ({region.z_start}-"
                     f"{region.z_end}): L_B = {region.length_mm:.2f} mm is only a lower bound, the central "
                     f"cross-section is the middle of what is seen, and the model's (theta - theta_c) / L_B is not "
                     f"predicted (the measured Omega_B needs no L_B)")
    if n_central < n:
        flags.append("central_section_incomplete")
        found.append(f"only {n_central} of {n} filaments are tracked at the central cross-section "
                     f"(slice {central_z})")
    return found, flags
