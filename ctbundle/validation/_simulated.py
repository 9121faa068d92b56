"""Rendered simulation states, tracked and measured, scored against the simulation's own numbers.

A case is one state at rest of a folder :func:`ctbundle.simulate` wrote, rendered by
:func:`ctbundle.phantoms.make_simulated_phantom` (d about 12 voxels, the contrast-to-noise ratio given),
tracked as a scan is (:func:`ctbundle.track_volume` with the diameter given) and measured
(:func:`ctbundle.measure_bundle`). The scores are those of the other generators where they apply:
the tracks' recall, RMS error, switches and complete tracks against the truth's centres (judged by
:data:`BAND_TARGETS`), and the bundle's numbers (:func:`score_simulated`, judged by
:data:`BUNDLE_TARGETS`) against the same measurement made on the truth's exact centres
(:func:`reference_measurement`): the simulated bundle in ctbundle's definitions, with what the
rendered field of view shows. A simulated bundle is not the apparatus-centred helix the other
generators draw (it lies off the apparatus' axis at large twist), so its radii from the apparatus'
axis differ from those of a fitted axis by more than a measurement's tolerance; the scores give that
difference too (``*_frame``), measured apart from the scan's errors.
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import pandas as pd

from ._benchmarks import (BAND_TARGETS, BUNDLE_TARGETS, FAILURE_FLAGS, _tracks_meet, central_slice_errors,
                          radius_errors, score_tracks)

__all__ = ["simulated_cases", "score_simulated", "reference_measurement", "run_simulated_validation",
           "SIMULATED_THETAS"]

# the states the validation takes by default: a bundle a turn, two and three turns past the start
SIMULATED_THETAS = (360.0, 720.0, 1080.0)


def simulated_cases(folders, theta_deg=SIMULATED_THETAS) -> list[tuple[str, float]]:
    """(folder, theta) of every state at rest among ``theta_deg`` in the simulation folders, but those in
    which a filament runs back along the axis (``turns_back``: one centre per slice is not its truth; a
    warning names them); a ValueError naming a folder that holds no simulation or none of the angles."""
    from ..simulation import read_simulation

    cases = []
    for folder in folders:
        table = read_simulation(folder).table
        states = {float(t): table[np.isclose(table.theta_deg, t)] for t in theta_deg}
        states = {t: rows.iloc[0] for t, rows in states.items() if len(rows)}
        at_rest = [t for t, row in states.items() if bool(row.equilibrium)]
        if "turns_back" in table:
            back = [t for t in at_rest if bool(states[t].turns_back)]
            if back:
                warnings.warn(f"--simulated {folder}: at {', '.join(f'{t:g}' for t in back)} deg a filament runs "
                              f"back along the axis (a slice crosses it twice): not scored", stacklevel=2)
            at_rest = [t for t in at_rest if t not in back]
        if not at_rest:
            raise ValueError(f"--simulated {folder}: no state at rest (crossing every slice once) at "
                             f"{', '.join(f'{t:g}' for t in theta_deg)} "
                             f"deg; simulate those angles first (ctbundle simulate --theta ...)")
        cases += [(str(folder), t) for t in at_rest]
    return cases


def reference_measurement(truth):
    """:func:`ctbundle.measure_bundle` on a simulated phantom's exact centres: the simulation's bundle in
    ctbundle's definitions (the twist axis fitted to the filaments, L_B from the fan-outs' exits, Omega_B
    fitted to Eq. (2)), what a measurement of the rendered scan is scored against."""
    from ..measure import measure_bundle

    exact = truth.centres[["filament", "z", "y", "x"]]
    return measure_bundle(exact, truth.voxel_size_mm, truth.diameter_mm, theta_deg=truth.theta_deg)


def score_simulated(measurement, truth, reference=None) -> dict:
    """Errors of a :class:`ctbundle.measure.BundleMeasurement` of a rendered simulation state.

    Against ``reference`` (:func:`reference_measurement`, computed when not given): R_g, R_min, R_max,
    L_B, Omega_B and the tilt, and each filament's phi (filaments matched by position in the measured
    central slice). The simulated bundle lies off the apparatus' axis at large twist, so its radii from
    the apparatus' axis (the truth's ``r_mm``) and those from a fitted axis differ by more than a
    measurement's tolerance; both are given: ``*_frame`` the reference's differences from the
    simulation's (R in the central slice from the apparatus' axis, the tilt, and L_B against the
    simulation's own, the same definition on the whole centrelines rather than those in view)."""
    m, t = measurement, truth
    ref = reference_measurement(t) if reference is None else reference
    _, to_true = central_slice_errors(m, t.centres)
    out = radius_errors(m, ref.R_g_mm, ref.R_min_mm, ref.R_max_mm)
    fil, ref_fil = m.filaments.set_index("filament"), ref.filaments.set_index("filament")
    out["phi_err_deg"] = float(max(abs(fil.phi_deg[k] - ref_fil.phi_deg[v]) for k, v in to_true.items()))
    out["tilt_err_deg"] = abs(m.tilt_deg - ref.tilt_deg)
    if ref.region is not None and m.region is not None:
        out["L_B_err_rel"] = abs(m.region.length_mm - ref.region.length_mm) / ref.region.length_mm
        out["L_B_cut"] = bool(m.region.cut_by_field_of_view)
        out["omega_err_rel"] = (abs(m.twist_rate_rad_per_mm - ref.twist_rate_rad_per_mm) / ref.twist_rate_rad_per_mm
                                if m.twist_rate_rad_per_mm is not None and ref.twist_rate_rad_per_mm else np.nan)
    else:
        out["L_B_err_rel"] = out["omega_err_rel"] = np.nan
        out["L_B_cut"] = False
    out["bundle_found"] = m.region is not None
    out["reference_bundled"] = ref.region is not None
    # the reference against the simulation's frame: how far ctbundle's definitions sit from the apparatus'
    ref_frame, _ = central_slice_errors(ref, t.centres)
    out["R_err_rel_frame"] = ref_frame["R_err_rel"]
    out["tilt_deg_frame"] = abs(ref.tilt_deg - t.tilt_deg)
    out["L_B_ref_mm"] = ref.region.length_mm if ref.region is not None else np.nan
    out["L_B_rel_frame"] = (ref.region.length_mm / t.bundle_length_mm - 1.0
                            if ref.region is not None and t.bundled else np.nan)
    return out


def _meets_bundle(score: dict) -> bool:
    target = BUNDLE_TARGETS
    checks = [score["R_err_rel"] <= target["R_err_rel"], score["phi_err_deg"] <= target["phi_err_deg"]]
    for key in ("omega_err_rel", "L_B_err_rel"):
        if np.isfinite(score[key]):
            checks.append(score[key] <= target[key])
    return bool(all(checks))


def run_simulated_validation(folders, *, theta_deg=SIMULATED_THETAS, cnr: float = 8.0,
                             voxel_size_mm: float | None = None, seed: int = 0, workers: int | None = None,
                             progress: bool = False) -> pd.DataFrame:
    """Render, track, measure and score every state at rest among ``theta_deg`` in ``folders``.

    Parameters
    ----------
    folders : sequence of path
        Folders :func:`ctbundle.simulate` wrote.
    theta_deg : sequence of float
        The states to take (those at rest; 360, 720 and 1080 deg by default).
    cnr : float
        Contrast-to-noise ratio of the rendered scans.
    voxel_size_mm : float, optional
        Default: the filaments' diameter over 12 (the measurement targets' resolution).
    seed : int
        Case k is rendered with ``rng = seed + k``.
    workers : int, optional
        Threads of each tracking.
    progress : bool

    Returns
    -------
    DataFrame
        One row per state: its n and theta, the tracks' scores and ``meets`` (:data:`BAND_TARGETS`), the
        bundle's errors (:func:`score_simulated`) and ``bundle_meets`` (:data:`BUNDLE_TARGETS`), whether a
        miss raised a failure flag (``flagged``), the flags and the times.

    Examples
    --------
    >>> import ctbundle as cb
    >>> from ctbundle.validation import run_simulated_validation
    >>> _ = cb.simulate(cb.ModelParams(n=2, F_mu_N=0.0), [0, 120], "sim5", elements=16)
    >>> table = run_simulated_validation(["sim5"], theta_deg=[120], voxel_size_mm=0.4)
    >>> int(table.n_filaments.iloc[0]), bool(table.recall.iloc[0] > 0.95), int(table.switches.iloc[0])
    (2, True, 0)
    """
    from ..measure import measure_bundle
    from ..phantoms import make_simulated_phantom
    from ..simulation import read_simulation
    from ..track import track_volume

    cases = simulated_cases(folders, theta_deg)
    iterator = enumerate(cases)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, total=len(cases), desc="validating", unit="state")
    rows, sims = [], {folder: read_simulation(folder) for folder, _ in cases}
    for k, (folder, theta) in iterator:
        sim = sims[folder]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t0 = time.perf_counter()
            d = float(sim.table.diameter_mm[np.isclose(sim.table.theta_deg, theta)].iloc[0])
            volume, truth = make_simulated_phantom(sim, theta, voxel_size_mm=voxel_size_mm or d / 12, cnr=cnr,
                                                   rng=seed + k)
            t1 = time.perf_counter()
            row = {"case": k, "simulation": folder, "n_filaments": truth.n_filaments, "theta_deg": theta, "cnr": cnr,
                   "shape": "x".join(map(str, volume.shape)), "L_B_true_mm": truth.bundle_length_mm,
                   "eq2_r2": truth.eq2_r2}
            try:
                result = track_volume(volume, truth.voxel_size_mm, n_filaments=truth.n_filaments,
                                      diameter_mm=truth.diameter_mm, workers=workers)
            except ValueError as exc:
                rows.append({**row, "recall": 0.0, "meets": False, "flagged": True, "flags": f"error: {exc}"})
                continue
            t2 = time.perf_counter()
            d_px = truth.diameter_mm / truth.voxel_size_mm[1]
            score = score_tracks(result.tracks, truth.centres_outside_clamps(), d_px)
            measurement = measure_bundle(result.tracks, truth.voxel_size_mm, truth.diameter_mm,
                                         cross_sections=result.cross_sections, theta_deg=theta,
                                         clamp_radius_mm=sim.params.R_0_mm)
            t3 = time.perf_counter()
            reference = reference_measurement(truth)
        meets = _tracks_meet(score, BAND_TARGETS["high" if cnr >= 6 else "low"]) and \
            score["complete"] >= score["n_true_filaments"]
        bundle = score_simulated(measurement, truth, reference)
        flags = tuple(result.flags) + tuple(measurement.flags)
        rows.append({**row, **score, "meets": meets, **bundle, "bundle_meets": _meets_bundle(bundle),
                     "flagged": any(f in FAILURE_FLAGS for f in flags), "flags": ",".join(flags),
                     "phantom_s": t1 - t0, "track_s": t2 - t1, "measure_s": t3 - t2})
    return pd.DataFrame(rows)
