"""The paper's helical and elastogeometric model, as plain vectorised functions.

Sections "Experimental System", "Applied Axial Torque" and "Energy Analysis" of
the paper. Symbols follow it; units are mm, N, MPa (= N/mm^2), so torques are in
N mm and energies in N mm = mJ; angles are in radians unless a name says
``_deg``. Every function cites its equation; where the printed formula and its
derivation (or its dimensions) disagree, the function implements the derivation
and its docstring says what differs.

>>> import numpy as np
>>> from ctbundle import model
>>> p = model.ModelParams.xray(16)
>>> round(np.degrees(model.contact_angle_eq1(p.n, p.d_mm, p.R_0_mm, p.L_0_mm)))
139
>>> table = model.model_table(p, np.radians(range(0, 1801, 10)))   # doctest: +SKIP

Three groups:

* the apparatus: pre-stretch under the axial load, the stretched length
  ``L_0`` and the Poisson-thinned diameter ``d``; the contact angle of Eq. (1);
* the hyperboloid before contact and the torques (Eqs. (3)-(13)), and the
  bundle inclinations of Eq. (2);
* the energy model (Eqs. (14)-(32)): the stretching, twisting, bending and Hertz
  contact energies of a representative filament, the equilibrium end-to-end
  length at constant load and the torque as the derivative of the energy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import optimize

__all__ = ["ModelParams", "SETUPS", "torque_at_contact", "prestretch", "prestretch_neo_hookean", "thinned_diameter",
           "contact_angle_eq1", "contact_angle", "hyperboloid_length", "closest_approach", "fanout_inclination",
           "fanout_inclination_bundle", "torque_hyperboloid", "torque_peak", "torque_bundle",
           "torque_bundle_tight", "bundle_inclination", "phi_bound_paper", "phi_bound_pair", "contact_number",
           "energies", "equilibrium_length", "energy_torque", "model_table"]

# numpy's, kept as names of this module for scripts that wrote model.degrees(...); not part of its API
degrees, radians = np.degrees, np.radians

# the two apparatus of the paper: the optical one (section "Experimental System") and the scaled-down
# one that fits the CT scanner (section "X-ray tomography")
SETUPS = {"bench": {"R_0_mm": 25.0, "L_f_mm": 162.0}, "xray": {"R_0_mm": 20.0, "L_f_mm": 110.0}}

# the bundle radii R_B and the contact numbers n_c the paper uses for its energy figures (Fig. energy,
# Eq. (27)); other n need them given
PAPER_BUNDLE_RADIUS_MM = {2: 1.1, 4: 1.2, 8: 3.0, 16: 5.0}
PAPER_CONTACTS = {2: 1.0, 4: 4.0, 8: 12.0, 16: 22.0}


# ---------------------------------------------------------------------------------------------------
# the apparatus
# ---------------------------------------------------------------------------------------------------

def prestretch(F_1, L_f, d_0, mu, nu):
    """Elongation ``Delta L = 2 F L_f / (n pi mu (1 + nu) d_0^2)`` under the load ``F = n F_1`` (mm).

    Section "Experimental System": linear elasticity with Young's modulus
    ``E = 2 mu (1 + nu)`` and the undeformed section ``pi d_0^2 / 4``. With the
    paper's values (F_1 = 0.735 N, L_f = 162 mm, d_0 = 2.60 mm, mu = 1.43 MPa,
    nu = 0.5) it gives 5.23 mm, not the 5.5 mm the paper quotes: the neo-Hookean
    law the energy model uses stiffens less, ``F_1 = mu A_0 (lambda - 1/lambda^2)``
    gives 5.40 mm (:func:`prestretch_neo_hookean`), and mu = 1.43 +- 0.1 MPa
    spans 5.0-5.8 mm.

    Examples
    --------
    >>> round(prestretch(0.735, 162.0, 2.60, 1.43, 0.5), 2)
    5.23
    """
    return 2.0 * F_1 * L_f / (math.pi * mu * (1.0 + nu) * d_0**2)


def prestretch_neo_hookean(F_1, L_f, d_0, mu):
    """Elongation (mm) of an incompressible neo-Hookean filament under ``F_1``: ``F_1 / A_0 = mu (lambda - lambda^-2)``.

    The uniaxial nominal stress of the stretching energy ``E_s`` (Eq. (24)); the
    energy model's equilibrium at ``theta = 0`` is this length.

    Examples
    --------
    >>> round(prestretch_neo_hookean(0.735, 162.0, 2.60, 1.43), 2)
    5.4
    """
    s = F_1 / (mu * math.pi * d_0**2 / 4.0)
    lam = optimize.brentq(lambda x: x - x**-2 - s, 1.0, 10.0 + s, xtol=1e-14)
    return (lam - 1.0) * L_f


def thinned_diameter(d_0, nu, delta_L, L_f):
    """Diameter after the pre-stretch, ``d = d_0 (1 - nu Delta L / L_f)`` (mm; section "Experimental System").

    2.56 mm with the paper's values (the paper rounds to 2.5 mm); the incompressible
    exact ``d_0 / sqrt(lambda)`` agrees to 0.01 mm.

    Examples
    --------
    >>> round(thinned_diameter(2.60, 0.5, 5.40, 162.0), 2)
    2.56
    """
    return d_0 * (1.0 - nu * delta_L / L_f)


@dataclass(frozen=True)
class ModelParams:
    """The apparatus and filaments, in mm, N and MPa (defaults: the paper's optical apparatus).

    n : number of filaments.
    d_0_mm : relaxed filament diameter d_0 (2.60 mm).
    mu_MPa : shear modulus mu (1.43 MPa).
    nu : Poisson ratio (0.5).
    R_0_mm : clamp radius R_0 (25 mm; 20 mm on the X-ray apparatus).
    L_f_mm : relaxed filament length between the clamps L_f (162 mm; 110 mm on the X-ray apparatus).
    F_1_N : load per filament F_1 (0.735 N); the axial load is F = n F_1.
    F_mu_N : friction of the sliders F_mu (about 1 N), added to the load while twisting (the paper's
        torque figure).
    R_B_mm : bundle radius of the energy model; default the paper's value for n = 2, 4, 8, 16.
    n_c : contacts per cross-section of the energy model; default the paper's value for those n.
    d_mm, L_0_mm : diameter and clamp distance after the pre-stretch; default from the linear
        pre-stretch (:func:`prestretch`, :func:`thinned_diameter`). Give them when they are measured.
    """

    n: int = 16
    d_0_mm: float = 2.60
    mu_MPa: float = 1.43
    nu: float = 0.5
    R_0_mm: float = 25.0
    L_f_mm: float = 162.0
    F_1_N: float = 0.735
    F_mu_N: float = 1.0
    R_B_mm: float | None = None
    n_c: float | None = None
    d_mm: float | None = None
    L_0_mm: float | None = None

    def __post_init__(self):
        if int(self.n) != self.n or self.n < 2:
            raise ValueError(f"n must be a whole number of filaments >= 2, got {self.n}")
        for name in ("d_0_mm", "mu_MPa", "R_0_mm", "L_f_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("F_1_N", "F_mu_N"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 <= self.nu <= 0.5:
            raise ValueError(f"nu must lie in [0, 0.5], got {self.nu}")
        if self.d_mm is None:
            object.__setattr__(self, "d_mm", thinned_diameter(self.d_0_mm, self.nu, self.delta_L_mm, self.L_f_mm))
        if self.L_0_mm is None:
            object.__setattr__(self, "L_0_mm", self.L_f_mm + self.delta_L_mm)
        if self.n_c is not None and not self.n_c >= 0:
            raise ValueError(f"n_c must be >= 0 contacts per cross-section, got {self.n_c}")
        for name in ("d_mm", "L_0_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.R_B_mm is not None and not 0 < self.R_B_mm < self.R_0_mm:
            raise ValueError(f"R_B_mm must lie between 0 and R_0 = {self.R_0_mm} mm, got {self.R_B_mm}")

    @classmethod
    def setup(cls, name: str, n: int, **kw) -> ModelParams:
        """The parameters of one of :data:`SETUPS` ("bench": R_0 = 25, L_f = 162; "xray": 20 and 110)."""
        if name not in SETUPS:
            raise ValueError(f"setup must be one of {', '.join(SETUPS)}, got {name!r}")
        return cls(n=n, **{**SETUPS[name], **kw})

    @classmethod
    def xray(cls, n: int, **kw) -> ModelParams:
        return cls.setup("xray", n, **kw)

    @property
    def delta_L_mm(self) -> float:
        """Pre-stretch Delta L of the paper's (linear) formula, mm."""
        return prestretch(self.F_1_N, self.L_f_mm, self.d_0_mm, self.mu_MPa, self.nu)

    @property
    def a_0_mm(self) -> float:
        """Relaxed filament radius d_0 / 2."""
        return self.d_0_mm / 2.0

    @property
    def volume_mm3(self) -> float:
        """Volume V = pi d_0^2 L_f / 4 of one filament."""
        return math.pi * self.d_0_mm**2 / 4.0 * self.L_f_mm

    @property
    def load_N(self) -> float:
        """Axial load while twisting: n F_1 + F_mu."""
        return self.n * self.F_1_N + self.F_mu_N

    def bundle_radius(self) -> float:
        if self.R_B_mm is not None:
            return float(self.R_B_mm)
        if self.n not in PAPER_BUNDLE_RADIUS_MM:
            raise ValueError(f"the paper gives R_B for n = 2, 4, 8, 16 only; give R_B_mm (--bundle-radius) "
                             f"for n = {self.n}")
        return PAPER_BUNDLE_RADIUS_MM[self.n]

    def contacts(self) -> float:
        return float(self.n_c) if self.n_c is not None else contact_number(self.n)

    def theta_c(self, exact: bool = True) -> float:
        """Contact angle (radians): the exact straight-filament one, or Eq. (1) with ``exact=False``."""
        f = contact_angle if exact else contact_angle_eq1
        return f(self.n, self.d_mm, self.R_0_mm, self.L_0_mm)

    def theta_c_energy(self) -> float:
        """The energy model's contact angle ``2 arccos(R_B / R_0)``, where the hyperboloid's waist is R_B."""
        return 2.0 * math.acos(self.bundle_radius() / self.R_0_mm)


def contact_number(n: int) -> float:
    """Contacts per cross-section n_c of the energy model (Eq. (27)): the paper's 1, 4, 12, 22 for n = 2, 4, 8, 16.

    Another n needs ``n_c`` given: the paper counted them on its tomograms (ctbundle's
    ``contacts_mean_per_section`` measures it).

    Examples
    --------
    >>> contact_number(8)
    12.0
    """
    if n not in PAPER_CONTACTS:
        raise ValueError(f"the paper gives n_c for n = 2, 4, 8, 16 only; give n_c (--contacts) for n = {n}")
    return PAPER_CONTACTS[n]


def contact_angle_eq1(n, d, R_0, L_0):
    """Contact angle theta_c of Eq. (1) (``eq:thetac``), radians.

    ``cos(theta_c / 2) = R_c / R_0``: for ``n > 2`` the ring of contacts has
    ``2 pi R_c = n d / cos(alpha_f)`` with ``sin(alpha_f) = 2 R_0 / L_0``. For
    ``n = 2`` the paper prints ``R_c = d / (2 pi)``; two straight filaments
    through ``+-P`` at the waist are closest there (``P`` is perpendicular to
    both), so they touch when ``2 R_0 cos(theta/2) = d``: ``R_c = d / 2``, which
    is used here. :func:`contact_angle` solves the same condition exactly.

    Parameters
    ----------
    n : int
        Number of filaments (2 or more).
    d : float
        Filament diameter, mm.
    R_0, L_0 : float
        Clamp radius and filament length, mm.

    Returns
    -------
    float
        theta_c, radians; a ValueError if the filaments do not fit on the clamps.

    Examples
    --------
    >>> round(math.degrees(contact_angle_eq1(16, 2.5, 20.0, 110.0)), 1)
    140.0
    """
    if n < 2:
        raise ValueError(f"n must be at least 2 filaments, got {n}")
    if n == 2:
        c = d / (2.0 * R_0)
    else:
        s = 2.0 * R_0 / L_0
        if s >= 1:
            raise ValueError(f"L_0 = {L_0} mm is shorter than the clamp diameter {2 * R_0} mm; give a longer "
                             f"filament length (--filament-length) or a smaller clamp radius (--clamp-radius)")
        c = n * d / (2.0 * math.pi * R_0 * math.sqrt(1.0 - s * s))
    if c >= 1:
        raise ValueError(f"{n} filaments of diameter {d} mm do not fit on clamps of radius {R_0} mm; give a larger "
                         f"clamp radius (--clamp-radius), fewer filaments or a smaller diameter")
    return 2.0 * math.acos(c)


def torque_at_contact(p) -> tuple[float, float]:
    """``(theta_c, M)``: the exact contact angle of straight filaments (radians) and the torque there,
    Eq. (6) (Eq. (4) at theta_c, N mm), for the apparatus ``p`` (:class:`ModelParams`)."""
    theta_c = p.theta_c()
    return theta_c, float(torque_hyperboloid(theta_c, p.load_N, p.R_0_mm, p.L_0_mm))


def hyperboloid_length(L_0, R_0, theta):
    """End-to-end length ``L = sqrt(L_0^2 - 4 R_0^2 sin^2(theta/2))`` of straight filaments (Eq. (5), mm).

    Inextensible filaments of length ``L_0`` between clamps of radius ``R_0`` twisted by ``theta``
    (radians, scalar or array) before contact.

    Parameters
    ----------
    L_0 : float
        Filament length between the clamps, mm.
    R_0 : float
        Clamp radius, mm.
    theta : float or array
        Applied twist, radians.

    Returns
    -------
    float or ndarray
        L in mm; a ValueError where the filaments cannot span the clamps (``L^2 <= 0``).

    Examples
    --------
    >>> round(hyperboloid_length(110.0, 20.0, math.radians(90)), 2)
    106.3
    """
    value = L_0**2 - 4.0 * R_0**2 * np.sin(np.asarray(theta, float) / 2.0) ** 2
    if np.any(value <= 0):
        raise ValueError(f"filaments of length {L_0} mm cannot span clamps of radius {R_0} mm "
                         f"twisted by {np.degrees(np.max(theta)):.1f} deg; give a longer filament length "
                         f"(--filament-length) or a smaller clamp radius (--clamp-radius)")
    out = np.sqrt(value)
    return float(out) if out.ndim == 0 else out


def closest_approach(R_0, theta):
    """Waist of the hyperboloid, ``R_0 cos(theta/2)`` (mm): the filaments' closest approach to the axis.

    Parameters
    ----------
    R_0 : float
        Clamp radius, mm.
    theta : float or array
        Applied twist, radians.

    Returns
    -------
    float or ndarray
        The waist radius, mm.

    Examples
    --------
    >>> round(float(closest_approach(20.0, math.radians(120))), 6)
    10.0
    """
    return R_0 * np.cos(np.asarray(theta, float) / 2.0)


def fanout_inclination(L_0, R_0, theta):
    """Inclination before contact, ``alpha_f = arctan(2 R_0 sin(theta/2) / L)`` (radians; section "Fan out region").

    Parameters
    ----------
    L_0, R_0 : float
        Filament length and clamp radius, mm.
    theta : float or array
        Applied twist, radians.

    Returns
    -------
    float or ndarray
        alpha_f, radians.

    Examples
    --------
    >>> round(math.degrees(fanout_inclination(110.0, 20.0, math.radians(90))), 2)
    14.9
    """
    theta = np.asarray(theta, float)
    return np.arctan2(2.0 * R_0 * np.sin(theta / 2.0), hyperboloid_length(L_0, R_0, theta))


def fanout_inclination_bundle(r, R_0, L, L_B):
    """Inclination (radians) of a fan-out entering the bundle at radius r (Eq. (9)).

    ``alpha_i = arctan(2 sqrt(R_0^2 - r^2) / (L - L_B))``: a straight segment from the clamp at R_0
    that meets the bundle tangentially, in projection, at radius r.

    Parameters
    ----------
    r : float or array
        Radius at which the filament enters the bundle, mm.
    R_0 : float
        Clamp radius, mm.
    L, L_B : float
        Clamp distance and bundle length, mm (``L > L_B``).

    Returns
    -------
    float or ndarray
        alpha_i, radians.

    Examples
    --------
    >>> round(math.degrees(fanout_inclination_bundle(3.0, 20.0, 80.0, 40.0)), 2)
    44.67
    """
    if np.any(np.asarray(L - L_B) <= 0):
        raise ValueError(f"the bundle (L_B = {L_B} mm) must be shorter than the clamp distance L = {L} mm")
    return np.arctan(2.0 * np.sqrt(np.maximum(R_0**2 - np.asarray(r, float) ** 2, 0.0)) / (L - L_B))


def _generator_distance(theta: float, n: int, R_0: float, L_0: float) -> float:
    """Shortest distance between two neighbouring straight filaments (hyperboloid generators), mm."""
    L = hyperboloid_length(L_0, R_0, theta)
    delta = 2.0 * np.pi / n
    p0 = np.array([-L / 2, 0.0, R_0])
    q0 = np.array([L / 2, R_0 * np.sin(theta), R_0 * np.cos(theta)])
    p1 = np.array([-L / 2, R_0 * np.sin(delta), R_0 * np.cos(delta)])
    q1 = np.array([L / 2, R_0 * np.sin(delta + theta), R_0 * np.cos(delta + theta)])
    u, v = q0 - p0, q1 - p1
    w = p0 - p1
    # closest points of the two segments: solve the 2x2 normal equations, clip to [0, 1]
    a, b, c, dd, e = u @ u, u @ v, v @ v, u @ w, v @ w
    den = a * c - b * b
    s = np.clip((b * e - c * dd) / den, 0, 1) if den > 1e-12 else 0.5
    t = np.clip((a * e - b * dd) / den, 0, 1) if den > 1e-12 else 0.5
    return float(np.linalg.norm(w + s * u - t * v))


def contact_angle(n, d, R_0, L_0):
    """Twist angle theta_c (radians) at which neighbouring straight filaments first touch, solved exactly.

    The shortest distance between neighbouring filament axes on the hyperboloid
    (with ``L`` from Eq. (5)) equals the diameter ``d``. Eq. (1) approximates the
    same condition (:func:`contact_angle_eq1`); for ``n = 2`` they agree exactly,
    for the X-ray apparatus with n = 16 within 1 degree.

    Parameters
    ----------
    n : int
        Number of filaments (2 or more).
    d : float
        Filament diameter, mm.
    R_0, L_0 : float
        Clamp radius and filament length, mm.

    Returns
    -------
    float
        theta_c, radians.

    Examples
    --------
    >>> round(math.degrees(contact_angle(16, 2.5, 20.0, 110.0)), 1)
    140.2
    """
    if n < 2:
        raise ValueError(f"n must be at least 2 filaments, got {n}")
    if _generator_distance(1e-6, n, R_0, L_0) <= d:
        raise ValueError(f"{n} filaments of diameter {d} mm do not fit on clamps of radius {R_0} mm; give a larger "
                         f"clamp radius (--clamp-radius), fewer filaments or a smaller diameter")
    upper = min(np.pi, 2.0 * np.arcsin(min(1.0, L_0 / (2.0 * R_0))) - 1e-9)
    if _generator_distance(upper, n, R_0, L_0) > d:
        raise ValueError(f"{n} filaments of diameter {d} mm on clamps of radius {R_0} mm never touch")
    return float(optimize.brentq(lambda t: _generator_distance(t, n, R_0, L_0) - d, 1e-6, upper, xtol=1e-10))


# ---------------------------------------------------------------------------------------------------
# torque and inclinations
# ---------------------------------------------------------------------------------------------------

def torque_hyperboloid(theta, load, R_0, L_0):
    """Torque before contact, ``M = (n F_1 + F_mu) R_0^2 sin(theta) / L`` (Eq. (4), ``eq:torbc``), N mm.

    ``load`` is ``n F_1 + F_mu`` (N); ``L`` from Eq. (5). From Eq. (3) with equal
    tensions ``T = (F_1 + F_mu / n) / cos(alpha)``: zero at 0 and 180 degrees, its
    peak near 90 degrees for ``L_0 >> R_0`` (:func:`torque_peak`). Eq. (6), the
    torque at contact, is this at ``theta_c``.

    Parameters
    ----------
    theta : float or array
        Applied twist, radians.
    load : float
        ``n F_1 + F_mu``, N.
    R_0, L_0 : float
        Clamp radius and filament length, mm.

    Returns
    -------
    float or ndarray
        M, N mm.

    Examples
    --------
    >>> round(float(torque_hyperboloid(math.radians(90), 16 * 0.735 + 1.0, 20.0, 110.0)), 2)
    48.01
    """
    theta = np.asarray(theta, float)
    return load * R_0**2 * np.sin(theta) / hyperboloid_length(L_0, R_0, theta)


def torque_peak(load, R_0, L_0):
    """(theta, M) of the peak of Eq. (4) on 0 < theta < 180 degrees (radians, N mm).

    Parameters
    ----------
    load : float
        ``n F_1 + F_mu``, N.
    R_0, L_0 : float
        Clamp radius and filament length, mm.

    Returns
    -------
    (float, float)
        The twist at the peak (radians) and the peak torque (N mm).

    Examples
    --------
    >>> theta, M = torque_peak(16 * 0.735 + 1.0, 20.0, 110.0)
    >>> round(math.degrees(theta), 1), round(M, 2)
    (92.0, 48.04)
    """
    res = optimize.minimize_scalar(lambda t: -torque_hyperboloid(t, load, R_0, L_0), bounds=(0.0, math.pi),
                                   method="bounded", options={"xatol": 1e-10})
    return float(res.x), float(-res.fun)


def torque_bundle(r, F_1, R_0, L, L_B):
    """Torque after contact, ``M = F_1 sum_i r_i tan(alpha_i)`` with Eq. (9)'s alpha_i (Eqs. (11)-(12)), N mm.

    ``= 2 F_1 / (L - L_B) sum_i r_i sqrt(R_0^2 - r_i^2)``, ``r`` the radii (mm) at which
    the filaments enter the bundle, equal tensions ``F_1 / cos(alpha_i)``; give
    ``F_1 + F_mu / n`` to include the sliders' friction as the paper's figure does.

    Parameters
    ----------
    r : array
        Entry radii of the filaments, mm.
    F_1 : float
        Load per filament, N.
    R_0, L, L_B : float
        Clamp radius, clamp distance and bundle length, mm.

    Returns
    -------
    float
        M, N mm.

    Examples
    --------
    >>> round(torque_bundle([3.0, 3.0, 3.0, 3.0], 0.735, 20.0, 80.0, 40.0), 3)
    8.72
    """
    r = np.asarray(r, float)
    return float(F_1 * np.sum(r * np.tan(fanout_inclination_bundle(r, R_0, L, L_B))))


def torque_bundle_tight(r, F_1, R_0, L, L_B):
    """Tight-bundle torque ``M = 2 R_0 F_1 sum_i r_i / (L - L_B)`` for ``r_i << R_0`` (Eq. (13)), N mm.

    Parameters
    ----------
    r : array
        Entry radii of the filaments, mm.
    F_1 : float
        Load per filament, N.
    R_0, L, L_B : float
        Clamp radius, clamp distance and bundle length, mm.

    Returns
    -------
    float
        M, N mm.

    Examples
    --------
    >>> round(torque_bundle_tight([3.0, 3.0, 3.0, 3.0], 0.735, 20.0, 80.0, 40.0), 3)
    8.82
    """
    if L - L_B <= 0:
        raise ValueError(f"the bundle (L_B = {L_B} mm) must be shorter than the clamp distance L = {L} mm")
    return float(2.0 * R_0 * F_1 * np.sum(np.asarray(r, float)) / (L - L_B))


def bundle_inclination(theta, theta_c, L_B, r):
    """Inclination phi_i of a filament at radius r in the bundle: ``tan(phi_i) = (theta - theta_c) r / L_B`` (Eq. (2)).

    ``Omega_B = (theta - theta_c) / L_B`` is the bundle's twist rate (rad/mm); radians in and out.

    Parameters
    ----------
    theta, theta_c : float
        Applied twist and contact angle, radians.
    L_B : float
        Bundle length, mm.
    r : float or array
        Distance from the twist axis, mm.

    Returns
    -------
    float or ndarray
        phi_i, radians.

    Examples
    --------
    >>> round(float(math.degrees(bundle_inclination(math.radians(720), math.radians(140), 40.0, 3.0))), 2)
    37.21
    """
    return np.arctan((theta - theta_c) * np.asarray(r, float) / L_B)


def phi_bound_paper(n, r, d):
    """The paper's bound on phi in the bundle, reconstructed: ``tan(phi) = 2 pi r / (n d)`` (radians).

    The paper states "for n = 2, r_i = d/2, phi_f can be at most 57.5 deg" without
    a derivation. ``tan(57.5 deg) = 1.570 = pi / 2`` is what one gets by requiring
    the helix pitch ``2 pi / Omega`` to hold the n filaments stacked along the
    axis (``2 pi / Omega >= n d``) with ``tan(phi) = Omega r``. That stacking
    ignores the filaments' inclination; :func:`phi_bound_pair` gives the exact
    bound for the pair.

    Examples
    --------
    >>> round(math.degrees(phi_bound_paper(2, 1.25, 2.5)), 1)
    57.5
    """
    return np.arctan(2.0 * np.pi * np.asarray(r, float) / (n * d))


def phi_bound_pair(r, d):
    """Largest inclination of two touching helices of radius r (phase pi apart), filament diameter d (radians).

    The centre-line distance between points ``Delta s`` apart along the axis is
    ``D^2 = 2 r^2 (1 + cos(Omega Delta s)) + Delta s^2``; the contact in the
    cross-section (``Delta s = 0``, ``D = 2 r``) is the closest approach only while
    ``d^2 D^2 / d Delta s^2 >= 0``, i.e. ``Omega r <= 1``. For ``r = d/2`` the pair
    can twist up to ``phi = 45 deg`` (not the paper's 57.5 deg) before the
    filaments must move apart, ``r > d/2``. Beyond ``r > d/2`` (filaments not
    touching in the cross-section) the bound is where the minimum distance over
    ``Delta s`` reaches ``d``.

    Examples
    --------
    >>> round(math.degrees(phi_bound_pair(1.25, 2.5)), 1)
    45.0
    """
    if r < d / 2.0 - 1e-12:
        raise ValueError(f"two filaments of diameter {d} mm cannot lie at r = {r} mm < d/2 from the axis")
    if abs(r - d / 2.0) < 1e-9 * d:
        return math.pi / 4.0

    def gap(omega):
        return helix_gap(r, math.pi, omega) - d

    hi = 1.0 / r
    while gap(hi) > 0:
        hi *= 2.0
    return math.atan(optimize.brentq(gap, 1e-9, hi, xtol=1e-12) * r)


def helix_gap(r: float, delta: float, omega: float) -> float:
    """Shortest distance between two helices of radius r, twist rate omega, phase delta apart (mm)."""
    if omega <= 0:
        return 2.0 * r * np.sin(delta / 2.0)

    def dist2(s):
        return 2.0 * r * r * (1.0 - np.cos(omega * s + delta)) + s * s

    res = optimize.minimize_scalar(dist2, bounds=(-delta / omega, 0.0), method="bounded",
                                   options={"xatol": 1e-9})
    return float(np.sqrt(min(res.fun, dist2(0.0))))


# ---------------------------------------------------------------------------------------------------
# the elastogeometric energy model
# ---------------------------------------------------------------------------------------------------

def _projected_length(p: ModelParams, theta):
    """Projected curvilinear length W (Eqs. (22)-(23)) and the twist of the bundle Delta theta >= 0."""
    theta = np.asarray(theta, float)
    R_0, R_B = p.R_0_mm, p.bundle_radius()
    theta_c = p.theta_c_energy()
    dtheta = np.maximum(theta - theta_c, 0.0)
    W = np.where(theta <= theta_c, 2.0 * R_0 * np.sin(np.minimum(theta, theta_c) / 2.0),
                 2.0 * math.sqrt(R_0**2 - R_B**2) + R_B * dtheta)
    return W, dtheta


def energies(p: ModelParams, theta, L) -> pd.DataFrame:
    """The elastic energies of n filaments twisted by ``theta`` with end-to-end length ``L`` (Eqs. (14)-(30)).

    Geometry (``delta L = 0``, bundle and fan-out inclinations equal, Eqs. (20)-(23)):
    curvilinear length ``cL = sqrt(L^2 + W^2)``, stretch ``lambda = cL / L_f``, bundle
    length along the filament ``cL_B = cL R_B Delta theta / W``, curvature
    ``kappa = (W / cL)^2 / R_B``. Before contact ``W = 2 R_0 sin(theta/2)``; after it
    ``W = 2 sqrt(R_0^2 - R_B^2) + R_B Delta theta`` with ``Delta theta = theta - theta_c``.

    Differences from the printed formulas (each checked against its derivation):

    * ``theta_c`` here is ``2 arccos(R_B / R_0)``, where the hyperboloid's waist
      equals the bundle radius: the two fan-outs of Eq. (23) then turn by exactly
      ``theta_c`` and W, L and the energies are continuous at contact. With
      Eq. (1)'s theta_c, W jumps there (by 0.9 mm for n = 16 on the bench).
    * Twisting, Eq. (25): ``E_t = n/4 mu V (a_0 theta / L_f)^2 / lambda`` with the
      filament radius ``a_0 = d_0 / 2`` where the paper prints R_0. The
      neo-Hookean energy of a stretched, twisted cylinder is ``mu/2 psi^2 lambda``
      times the polar moment ``pi a_0^4 / 2`` per unit reference length, with
      ``psi = theta / (lambda L_f)``: exactly this. With the clamp radius the
      twisting torque would be (R_0 / a_0)^2 = 370 times larger and dwarf Eq. (4).
    * Bending, Eq. (26): ``E_b = 3n/8 mu V (a_0^2 / L_f) kappa^2 cL_B / lambda``: the
      rod's ``E I kappa^2 cL_B / 2`` with ``E = 3 mu`` and ``I = pi a_0^4 / 4``. The
      first printed form, ``3n/2 mu V (R_0/L_f)^2 kappa^2 cL_B / lambda``, has the
      dimensions of a force and four times the coefficient; the paper's second
      form (Eq. (30)) has 3n/8 and the right dimensions but ``(W/L)^3`` where the
      substitution gives ``(W/cL)^3``. The ``1/lambda`` is kept as printed.
    * Contact, Eqs. (27)-(29): ``E_c = n_c T^2 kappa^2 cL_B / (2 pi mu)`` with the
      tension ``T = mu A_0 (lambda - lambda^-2)`` of the stretching energy alone
      (``T = (1/L_f) dE/dlambda`` would make Eq. (29) implicit).

    Returns a table with ``W_mm, curvilinear_mm, lambda, bundle_curvilinear_mm,
    kappa_per_mm, tension_N, E_s_mJ, E_t_mJ, E_b_mJ, E_c_mJ, E_el_mJ`` (N mm = mJ).
    """
    theta, L = np.broadcast_arrays(np.atleast_1d(np.asarray(theta, float)), np.atleast_1d(np.asarray(L, float)))
    return pd.DataFrame(_energy_terms(p, theta, L))


def _energy_terms(p: ModelParams, theta, L) -> dict:
    W, dtheta = _projected_length(p, theta)
    cL = np.hypot(L, W)
    n, mu, V, a0, Lf = p.n, p.mu_MPa, p.volume_mm3, p.a_0_mm, p.L_f_mm
    R_B = p.bundle_radius()
    lam = cL / Lf
    cL_B = cL * R_B * dtheta / np.maximum(W, 1e-300)
    kappa = np.where(dtheta > 0, (W / cL) ** 2 / R_B, 0.0)
    tension = mu * math.pi * a0**2 * (lam - lam**-2)
    E_s = 0.5 * n * mu * V * (lam**2 + 2.0 / lam - 3.0)
    E_t = 0.25 * n * mu * V * (a0 * theta / Lf) ** 2 / lam
    E_b = 3.0 * n / 8.0 * mu * V * (a0**2 / Lf) * kappa**2 * cL_B / lam
    E_c = p.contacts() / (2.0 * math.pi * mu) * tension**2 * kappa**2 * cL_B
    return {"W_mm": W, "curvilinear_mm": cL, "lambda": lam, "bundle_curvilinear_mm": cL_B,
            "kappa_per_mm": kappa, "tension_N": tension, "E_s_mJ": E_s, "E_t_mJ": E_t,
            "E_b_mJ": E_b, "E_c_mJ": E_c, "E_el_mJ": E_s + E_t + E_b + E_c}


def _total_energy(p: ModelParams, theta, L):
    return float(_energy_terms(p, theta, L)["E_el_mJ"])


def _force(p: ModelParams, theta, L):
    """dE_el/dL at fixed theta (N), by a central difference in L."""
    h = 1e-6 * L
    return (_total_energy(p, theta, L + h) - _total_energy(p, theta, L - h)) / (2.0 * h)


def equilibrium_length(p: ModelParams, theta, load: float | None = None):
    """End-to-end length L (mm) at which ``dE_el/dL = F`` at each theta (radians): force balance at constant load.

    ``load`` defaults to ``p.load_N`` (n F_1 + F_mu). Scalar in, scalar out.

    Parameters
    ----------
    p : ModelParams
        The apparatus and filaments.
    theta : float or array
        Applied twist, radians.
    load : float, optional
        The force F (N); default ``p.load_N``.

    Returns
    -------
    float or ndarray
        L, mm.

    Examples
    --------
    >>> round(float(equilibrium_length(ModelParams.xray(16), math.radians(720))), 1)
    76.4
    """
    F = p.load_N if load is None else float(load)
    thetas = np.atleast_1d(np.asarray(theta, float))
    out = np.empty(len(thetas))
    for k, t in enumerate(thetas):
        W, _ = _projected_length(p, t)
        # dE/dL grows with L; the filament is slack (lambda < 1) below L = sqrt(L_f^2 - W^2)
        lo = 1e-3 * p.L_f_mm
        hi = 2.0 * p.L_f_mm
        while _force(p, t, hi) < F:
            hi *= 2.0
        out[k] = optimize.brentq(lambda L, t=t: _force(p, t, L) - F, lo, hi, xtol=1e-9 * p.L_f_mm)
    return float(out[0]) if np.ndim(theta) == 0 else out


def energy_torque(p: ModelParams, theta, L):
    """Torque ``M = dE_el/dtheta`` at fixed L (Eq. (16)), N mm, by a central difference (one-sided at theta_c).

    Examples
    --------
    >>> p = ModelParams.xray(16)
    >>> L = equilibrium_length(p, math.radians(720))
    >>> round(float(energy_torque(p, math.radians(720), L)), 1)
    102.7
    """
    thetas, Ls = np.broadcast_arrays(np.atleast_1d(np.asarray(theta, float)), np.atleast_1d(np.asarray(L, float)))
    h = 1e-6
    theta_c = p.theta_c_energy()
    out = np.empty(len(thetas))
    for k, (t, L_) in enumerate(zip(thetas, Ls)):
        lo, hi = t - h, t + h
        if lo < theta_c < hi:  # W has a kink at contact: the derivative from below (the hyperboloid)
            lo, hi = t - 2 * h, t
        out[k] = (_total_energy(p, hi, L_) - _total_energy(p, lo, L_)) / (hi - lo)
    return float(out[0]) if np.ndim(theta) == 0 else out


def model_table(p: ModelParams, theta) -> pd.DataFrame:
    """The model along theta: equilibrium length, contraction, torques and energies.

    Parameters
    ----------
    p : ModelParams
        The apparatus and the filaments.
    theta : float or array of float
        Applied twist in radians (>= 0).

    Returns
    -------
    DataFrame
        One row per theta: ``theta_deg``, ``regime`` (hyperboloid / bundle, at the energy model's
        contact angle), ``L_mm``, ``L_over_L0``, ``epsilon_L`` (``1 - L/L_0`` with L_0 the model's
        own length at theta = 0 under the same load, Eq. (32)), ``lambda``, ``M_Nmm``
        (dE_el/dtheta at the equilibrium L), ``M_eq4_Nmm`` (Eq. (4) with the hyperboloid L, before
        contact), the energies ``E_s_mJ, E_t_mJ, E_b_mJ, E_c_mJ, E_el_mJ`` and the geometry
        ``W_mm, bundle_curvilinear_mm, kappa_per_mm``.

    Examples
    --------
    >>> table = model_table(ModelParams.xray(16), radians([0, 360, 720]))
    >>> table.regime.tolist(), table.L_mm.round(1).tolist()
    (['hyperboloid', 'bundle', 'bundle'], [114.0, 99.6, 76.4])
    """
    theta = np.atleast_1d(np.asarray(theta, float))
    if np.any(theta < 0):
        raise ValueError("theta must be >= 0")
    L = equilibrium_length(p, theta)
    L0 = equilibrium_length(p, 0.0)
    e = energies(p, theta, L)
    theta_c = p.theta_c_energy()
    before = theta <= theta_c
    M_eq4 = np.full(len(theta), np.nan)
    if before.any():
        M_eq4[before] = torque_hyperboloid(theta[before], p.load_N, p.R_0_mm, p.L_0_mm)
    table = pd.DataFrame({"theta_deg": np.degrees(theta), "regime": np.where(before, "hyperboloid", "bundle"),
                          "L_mm": L, "L_over_L0": L / L0, "epsilon_L": 1.0 - L / L0, "lambda": e["lambda"],
                          "M_Nmm": energy_torque(p, theta, L), "M_eq4_Nmm": M_eq4})
    for col in ("E_s_mJ", "E_t_mJ", "E_b_mJ", "E_c_mJ", "E_el_mJ", "W_mm", "bundle_curvilinear_mm", "kappa_per_mm"):
        table[col] = e[col].to_numpy()
    return table
