"""The measured structure against the paper's model: theta_c, Omega_B, alpha_f and the torque.

:func:`compare_with_model` takes a :class:`~ctbundle.measure.BundleMeasurement` and the
apparatus (:class:`~ctbundle.model.ModelParams`) and forms, from the measured lengths and radii:

* ``theta_c``: Eq. (1) and the exact straight-filament contact, with the measured diameter.
* the twist rate: measured Omega_B (Eq. (2) fit) against ``(theta - theta_c) / L_B`` with the
  measured L_B (``theta_c_deg``, else the exact model value).
* alpha_f: the measured mean fan-out inclination against Eq. (9) at each filament's entry radius
  with the measured clamp distance L and L_B (after contact), or against
  ``arctan(2 R_0 sin(theta/2) / L)`` (before contact; L measured, else Eq. (5)).
* the torque: Eq. (12) and its tight-bundle form Eq. (13) from the measured entry radii, L and
  L_B, with the tension ``F_1 + F_mu / n`` per filament (the paper adds the sliders' friction);
  before contact Eq. (4). L needs the clamp radius (the fan-outs are extended to it).

Quantities that cannot be formed are None, and ``notes`` says why. Angles in degrees, torques in N mm.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from . import _elastic as model
from .._shared.describe import fmt as _fmt
from ._elastic import ModelParams

__all__ = ["ModelComparison", "TwistRateComparison", "TorqueEstimate", "compare_with_model", "MODEL_SKIPPED"]

MODEL_SKIPPED = "give --theta (the applied twist) to compare with the model, and --clamp-radius for alpha_f and torque"
THETA_C_FROM_MODEL = "model (exact contact of straight filaments)"


@dataclass(frozen=True)
class TwistRateComparison:
    """Omega_B measured (Eq. (2) fit; None where the fit failed) and predicted, (theta - theta_c) / L_B (None
    where the field of view cuts the bundle: L_B is then a lower bound)."""

    measured_rad_per_mm: float | None
    predicted_rad_per_mm: float | None
    ratio: float | None


@dataclass(frozen=True)
class TorqueEstimate:
    """The torque the model gives for the measured structure (N mm): after contact Eq. (12) and
    Eq. (13) (tight bundle) from the entry radii, before contact Eq. (4)."""

    clamp_distance_mm: float
    eq12: float | None = None
    eq13_tight: float | None = None
    eq4: float | None = None
    tension_per_filament_N: float | None = None
    sum_r_entry_mm: float | None = None

    def summary(self) -> dict:
        if self.eq4 is not None:
            return {"eq4": self.eq4, "clamp_distance_mm": self.clamp_distance_mm}
        return {"eq12": self.eq12, "eq13_tight": self.eq13_tight, "tension_per_filament_N": self.tension_per_filament_N,
                "clamp_distance_mm": self.clamp_distance_mm, "sum_r_entry_mm": self.sum_r_entry_mm}


@dataclass(frozen=True)
class ModelComparison:
    """The measured bundle against the model at the applied twist ``theta_deg`` (see the module docstring)."""

    parameters: ModelParams
    theta_deg: float
    theta_c_eq1_deg: float
    theta_c_exact_deg: float
    theta_c_used_deg: float
    theta_c_source: str
    regime_predicted: str
    regime_measured: str
    twist_rate: TwistRateComparison | None
    alpha_f_measured_deg: float | None
    alpha_f_predicted_deg: float | None
    torque: TorqueEstimate | None
    notes: tuple[str, ...] = ()

    def summary(self) -> dict:
        """The ``"model"`` entry of ``summary.json``."""
        return {"parameters": asdict(self.parameters), "theta_deg": self.theta_deg,
                "theta_c_eq1_deg": self.theta_c_eq1_deg, "theta_c_exact_deg": self.theta_c_exact_deg,
                "theta_c_used_deg": self.theta_c_used_deg, "regime_predicted": self.regime_predicted,
                "regime_measured": self.regime_measured,
                "twist_rate": None if self.twist_rate is None else asdict(self.twist_rate),
                "alpha_f_deg": {"measured": self.alpha_f_measured_deg, "predicted": self.alpha_f_predicted_deg},
                "torque_Nmm": None if self.torque is None else self.torque.summary(),
                "notes": list(self.notes), "theta_c_source": self.theta_c_source}

    def describe(self) -> list[tuple[str, str]]:
        """The comparison as (label, text) lines; the command line prints them."""
        lines = [f"theta = {self.theta_deg:g} deg; theta_c = {self.theta_c_eq1_deg:.1f} deg (Eq. 1), "
                 f"{self.theta_c_exact_deg:.1f} deg (exact); used {self.theta_c_used_deg:.1f} deg "
                 f"({self.theta_c_source})"]
        tw = self.twist_rate
        if tw is not None:
            lines.append(f"Omega_B measured {_fmt(tw.measured_rad_per_mm, '.4f')} rad/mm, predicted "
                         f"{_fmt(tw.predicted_rad_per_mm, '.4f')} (ratio {_fmt(tw.ratio, '.3f')})")
        lines.append(f"alpha_f measured {_fmt(self.alpha_f_measured_deg, '.2f', ' deg')}, predicted "
                     f"{_fmt(self.alpha_f_predicted_deg, '.2f', ' deg')}")
        tq = self.torque
        if tq is not None and tq.eq12 is not None:
            lines.append(f"torque from the measured radii {tq.eq12:.2f} N mm (Eq. 12), "
                         f"{tq.eq13_tight:.2f} N mm (Eq. 13, tight bundle)")
        elif tq is not None:
            lines.append(f"torque before contact {tq.eq4:.2f} N mm (Eq. 4)")
        lines += [f"note: {note}" for note in self.notes]
        return [("model" if k == 0 else "", line) for k, line in enumerate(lines)]


def compare_with_model(bundle, params: ModelParams, theta_deg: float, theta_c_deg: float | None = None,
                       *, theta_c_source: str | None = None) -> ModelComparison:
    """The measured structure against the model: theta_c, Omega_B, alpha_f and the torque.

    Parameters
    ----------
    bundle : BundleMeasurement
        From :func:`ctbundle.measure_bundle` (with the clamp radius, for L).
    params : ModelParams
        The apparatus; its diameter should be the measured one.
    theta_deg : float
        The applied twist.
    theta_c_deg : float, optional
        The contact angle; default the model's exact contact of straight filaments.
    theta_c_source : str, optional
        Where ``theta_c_deg`` came from, for the record (default ``"given"``, or the model's).

    Returns
    -------
    ModelComparison
        What cannot be formed is None, with the reason in ``notes``.

    Examples
    --------
    >>> import ctbundle as cb
    >>> vol, truth = cb.make_phantom(n_filaments=2, theta_deg=720, voxel_size_mm=0.5, rng=1)
    >>> m = cb.measure_bundle(truth.centres_outside_clamps(), truth.voxel_size_mm, 2.5, clamp_radius_mm=20.0)
    >>> params = cb.ModelParams.xray(2, R_0_mm=20.0, d_mm=2.5, L_0_mm=truth.params.filament_length_mm)
    >>> comparison = cb.compare_with_model(m, params, 720.0, truth.theta_c_deg)
    >>> round(comparison.twist_rate.ratio, 2), comparison.torque.eq12 > 0
    (1.0, True)
    """
    theta = math.radians(theta_deg)
    eq1, exact = math.degrees(params.theta_c(exact=False)), math.degrees(params.theta_c())
    if theta_c_source is None:
        theta_c_source = THETA_C_FROM_MODEL if theta_c_deg is None else "given"
    theta_c_deg = exact if theta_c_deg is None else float(theta_c_deg)
    notes = []
    regime_predicted = "bundle" if theta_deg > theta_c_deg else "hyperboloid"
    regime_measured = "hyperboloid" if bundle.region is None else "bundle"
    if regime_predicted != regime_measured:
        notes.append(f"the model predicts the {regime_predicted} regime at theta = {theta_deg:g} deg "
                     f"(theta_c = {theta_c_deg:.1f} deg) but the scan shows the {regime_measured}")
    L = bundle.length_mm
    fil = bundle.filaments
    twist = alpha = torque = None
    if bundle.region is not None:
        L_B = bundle.region.length_mm
        measured = bundle.twist_rate_rad_per_mm
        if bundle.region.cut_by_field_of_view:
            predicted = None
            notes.append(f"(theta - theta_c) / L_B needs the whole bundle, and the field of view cuts it (L_B >= "
                         f"{L_B:.1f} mm): Omega_B is measured, not predicted")
        else:
            predicted = math.radians(theta_deg - theta_c_deg) / L_B
        twist = TwistRateComparison(measured_rad_per_mm=measured, predicted_rad_per_mm=predicted,
                                    ratio=None if measured is None or not predicted else measured / predicted)
        r_entry = fil.r_entry_mm.to_numpy(float)
        if L is None and bundle.alpha_f_deg is None:
            notes.append("alpha_f and torque after contact need the clamp distance L, from the fan-outs extended "
                         "to the clamps, and no fan-out is in view")
        elif L is None:
            notes.append("alpha_f and torque after contact need the clamp distance L: give --clamp-radius so that "
                         "the fan-outs can be extended to the clamps")
        elif L <= L_B:
            notes.append(f"the measured clamp distance L = {L:.1f} mm is not longer than L_B = {L_B:.1f} mm")
        elif not np.isfinite(r_entry).all():
            notes.append("some filaments have no entry radius (not tracked at a bundle end): no torque")
        else:
            tension = params.F_1_N + params.F_mu_N / params.n
            alpha = float(np.degrees(model.fanout_inclination_bundle(r_entry, params.R_0_mm, L, L_B)).mean())
            torque = TorqueEstimate(eq12=model.torque_bundle(r_entry, tension, params.R_0_mm, L, L_B),
                                    eq13_tight=model.torque_bundle_tight(r_entry, tension, params.R_0_mm, L, L_B),
                                    tension_per_filament_N=tension, clamp_distance_mm=L,
                                    sum_r_entry_mm=float(r_entry.sum()))
    else:
        L_used = L if L is not None else model.hyperboloid_length(params.L_0_mm, params.R_0_mm, theta)
        alpha = math.degrees(math.atan(2 * params.R_0_mm * math.sin(theta / 2) / L_used))
        torque = TorqueEstimate(eq4=float(model.torque_hyperboloid(theta, params.load_N, params.R_0_mm,
                                                                   params.L_0_mm)),
                                clamp_distance_mm=float(L_used))
        if L is None:
            notes.append(f"before contact L is the hyperboloid's, Eq. (5), with L_0 = {params.L_0_mm:.1f} mm")
    return ModelComparison(parameters=params, theta_deg=float(theta_deg), theta_c_eq1_deg=eq1,
                           theta_c_exact_deg=exact, theta_c_used_deg=theta_c_deg, theta_c_source=theta_c_source,
                           regime_predicted=regime_predicted, regime_measured=regime_measured, twist_rate=twist,
                           alpha_f_measured_deg=bundle.alpha_f_deg, alpha_f_predicted_deg=alpha, torque=torque,
                           notes=tuple(notes))
