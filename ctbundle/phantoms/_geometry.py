"""The phantoms' forward model: centreline geometry of n twisted filaments, after the paper's model.

All lengths are in mm and angles in radians unless a name says ``_deg``. The
frame is the twist-axis frame: ``s`` runs along the twist axis with ``s = 0`` at
the middle of the bundle (the middle between the clamps), the clamps at
``s = -L/2`` and ``s = +L/2``; points are stored ``(s, y', x')``, in the same
order as the volume's ``(z, y, x)``.

Two regimes (sections "Experimental System" and "Bundle structure"):

* **Before contact** (``theta <= theta_c``) every filament is the straight line
  between its clamp points, rotated by ``theta`` against each other: the lines
  are generators of a hyperboloid of one sheet, with closest approach
  ``R_0 cos(theta/2)`` to the axis.
* **After contact** a helical bundle of length ``L_B`` sits in the middle. Inside
  it filament ``i`` turns about the axis at one twist rate
  ``Omega_B = (theta - theta_c) / L_B`` at radius ``r_i(s)``, so that
  ``tan(phi_i) = Omega_B r_i`` (Eq. (2)). Between the bundle ends and the clamps
  each filament is a straight fan-out segment from its clamp point to where it
  enters the bundle, bent smoothly around its neighbours where straight ones
  would cross (:func:`separate_fanouts`).

The clamp points are uniform on the clamp circle, as on the apparatus, and the
top ones are turned by ``theta``. A straight segment from a clamp point at
``R_0`` that enters the bundle tangentially (in projection) at radius ``r``
turns by ``arccos(r / R_0)`` about the axis and has projected length
``sqrt(R_0^2 - r^2)``, which gives the paper's fan-out inclination
``tan(alpha_i) = 2 sqrt(R_0^2 - r_i^2) / (L - L_B)`` (Eq. (9),
``eq:inclination_at_triangular_part``). With uniform clamps that can hold
exactly only for the ordered ring; in a disordered packing each filament's
entry azimuth is set by the packing, so the filaments are given the clamp
slots (and the packing the rotation) that bring every fan-out as close to
tangential as the packing allows. The phantom's truth records every fan-out's
mean inclination.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import optimize
from scipy.spatial import cKDTree

from ._separation import closest_surfaces, push_apart_helices, relax_fanouts
from ..model import helix_gap, contact_angle, hyperboloid_length

__all__ = [
    "hyperboloid_length",
    "contact_angle",
    "ring_radius",
    "compact_packing",
    "BundleGeometry",
    "resolve_geometry",
    "sample_centrelines",
    "separate_fanouts",
    "Centrelines",
    "min_separation",
]


class _RingTooTwisted(ValueError):
    """An ordered ring cannot twist this fast: neighbours one turn apart along the axis would collide."""


def ring_radius(n: int, d: float, omega: float) -> float:
    """Radius of an ordered ring of n helices of diameter d whose neighbours touch.

    Neighbouring helices (phase ``2 pi / n`` apart, twist rate ``omega``) are at
    shortest distance ``d``. For large ``n`` this approaches the paper's
    ``2 pi R = n d / cos(phi)``; for ``n = 2`` it is ``d / 2``.
    """
    delta = 2.0 * np.pi / n
    lo, hi = 1e-6, n * d
    if helix_gap(hi, delta, omega) < d:
        # neighbours one turn apart along the axis collide: the ring would have to be flatter
        raise _RingTooTwisted(f"no ring of {n} filaments of diameter {d} mm can twist at {omega:.3g} rad/mm; "
                              f"use the disordered packing")
    return float(optimize.brentq(lambda r: helix_gap(r, delta, omega) - d, lo, hi, xtol=1e-10))


def _required_separation(pos: np.ndarray, d: float, omega: float) -> np.ndarray:
    """Centre distance at which two oblique cross-sections touch, for every pair.

    The cross-section of a helix at radius r perpendicular to the axis is an
    ellipse with semi-axis d/2 along the radius and (d/2)/cos(phi) along the
    azimuth (tan(phi) = omega r). The separation is the sum of the two ellipse
    radii along the line joining the centres.
    """
    r = np.hypot(pos[:, 0], pos[:, 1])
    cos_phi = 1.0 / np.sqrt(1.0 + (omega * r) ** 2)
    a = d / 2.0
    b = a / cos_phi
    diff = pos[None, :, :] - pos[:, None, :]                       # (i, j, 2), j - i
    dist = np.hypot(diff[..., 0], diff[..., 1]) + 1e-12
    unit = diff / dist[..., None]
    radial = pos / np.maximum(r, 1e-12)[:, None]
    cos_beta = np.abs(np.einsum("ijk,ik->ij", unit, radial))      # angle to the radius of i
    sin_beta = np.sqrt(np.clip(1.0 - cos_beta**2, 0.0, 1.0))
    rho_i = a * b[:, None] / np.sqrt((b[:, None] * cos_beta) ** 2 + (a * sin_beta) ** 2)
    return rho_i + rho_i.T


def _push_apart(pos: np.ndarray, d: float, omega: float, tolerance: float) -> bool:
    """Move every overlapping pair apart by half their overlap each, in place; False if none overlaps."""
    need = _required_separation(pos, d, omega)
    diff = pos[None, :, :] - pos[:, None, :]
    dist = np.hypot(diff[..., 0], diff[..., 1])
    np.fill_diagonal(dist, np.inf)
    overlap = np.clip(need - dist, 0.0, None)
    if overlap.max() < tolerance:
        return False
    pos += ((overlap / (2.0 * dist))[..., None] * diff).sum(axis=0)  # j moves away from i
    return True


def compact_packing(n: int, d: float, omega: float, start: np.ndarray, *, n_iter: int = 400) -> np.ndarray:
    """A disordered, compact packing of n oblique filament cross-sections.

    Starting from positions ``start`` (shape (n, 2), mm), alternately pulls every
    filament towards the axis and pushes apart every pair whose oblique sections
    overlap in the slice or whose helices (twist rate ``omega``) come closer than
    ``d`` in 3D (two helices at different radii are closer somewhere along the
    axis than in any one slice: judged in the slice only, the packing let them
    pass through each other by up to 0.9 mm for d = 2.5 mm, n = 17-32), until
    the packing is jammed. Returns positions (y', x') in mm, centred on their
    mean so that the twist axis passes through the bundle's centroid.
    """
    pos = np.array(start, dtype=float)
    tolerance = 1e-4 * d
    need = np.full((n, n), float(d))

    def push_apart():
        moved = _push_apart(pos, d, omega, tolerance)
        if omega > 0:
            moved = push_apart_helices(pos, need, omega, 2.5 * d, 1e-3 * d) or moved
        return moved

    for it in range(n_iter):
        pos -= 0.02 * (1.0 - it / n_iter) * pos
        for _ in range(8):
            if not push_apart():
                break
        pos -= pos.mean(axis=0)
    for _ in range(200):  # final clean-up: no overlap left beyond a hair
        if not push_apart():
            break
    return pos - pos.mean(axis=0)


@dataclass(frozen=True)
class BundleGeometry:
    """Resolved geometry of one twisted configuration (mm, radians).

    ``r0`` and ``psi0`` are each filament's radius and azimuth at ``s = 0`` (the
    bundle centre, or the waist of the hyperboloid before contact);
    ``clamp_low`` the azimuth of its clamp point at ``s = -L/2`` (the one at
    ``s = +L/2`` is turned by ``theta``).
    """

    n: int
    d: float
    R_0: float
    L_0: float
    L: float
    theta: float
    theta_c: float
    bundled: bool
    L_B: float
    omega_B: float
    r0: np.ndarray
    psi0: np.ndarray
    migration_amplitude: np.ndarray
    migration_phase: np.ndarray
    migration_wavelength: float
    packing: str
    clamp_low: np.ndarray
    exit_low: np.ndarray | None = None
    exit_high: np.ndarray | None = None
    junction_mm: float = 0.0          # bending length where fan-outs meet the helix (0: a kink)

    def exits(self, i: int) -> tuple[float, float]:
        """Where filament i leaves the helix at each end, s_low < 0 < s_high (mm)."""
        lo = 0.0 if self.exit_low is None else float(self.exit_low[i])
        hi = 0.0 if self.exit_high is None else float(self.exit_high[i])
        return -(self.L_B / 2.0 + lo), self.L_B / 2.0 + hi

    def radius(self, i: int, s: np.ndarray) -> np.ndarray:
        """r_i(s) inside the bundle: r0 plus slow sinusoidal migration."""
        k = 2.0 * np.pi / self.migration_wavelength
        return self.r0[i] + self.migration_amplitude[i] * np.sin(k * s + self.migration_phase[i])

    def radius_slope(self, i: int, s: np.ndarray) -> np.ndarray:
        k = 2.0 * np.pi / self.migration_wavelength
        return self.migration_amplitude[i] * k * np.cos(k * s + self.migration_phase[i])


def resolve_geometry(n: int, theta: float, *, d: float, R_0: float, L_0: float, L: float | None = None,
                     L_B: float | None = None, theta_c: float | None = None, packing: str = "auto",
                     migration_amplitude: float = 0.0, migration_wavelength: float = 20.0,
                     max_inclination: float | None = None, compression: float = 0.0,
                     rng: np.random.Generator) -> BundleGeometry:
    """Fill in the geometry that the given parameters leave open.

    Defaults follow the paper: ``theta_c`` is the exact contact angle of the
    straight filaments (:func:`contact_angle`); before contact
    ``L = sqrt(L_0^2 - 4 R_0^2 sin^2(theta/2))`` (Eq. (5)); after contact the
    filaments keep their length, ``L_0^2 = L^2 + W^2`` with the projected length
    ``W = 2 sqrt(R_0^2 - R_B^2) + R_B (theta - theta_c)`` (Eqs. (20), (22) and (23)
    with the curvilinear length fixed at ``L_0``), and ``L_B = L R_B (theta - theta_c) / W``, the bundle length
    at which the bundle and fan-out inclinations agree (the equilibrium of
    Eq. (19), ``eq:normalforcebalance``, with ``delta L = 0``; Eq. (21)). ``R_B`` is the radius of gyration of the packing.

    With ``max_inclination`` (radians) the lengths follow from the outermost filament's inclination
    instead of from an inextensible ``L_0`` (the paper's filaments stretch, and twisted far an inextensible
    model runs out of length): ``L_B = (theta - theta_c) R_max / tan(max_inclination)``, and the fan-outs
    are as long as makes their inclination at ``R_B`` equal the bundle's there (the same equilibrium),
    ``L = L_B + 2 (R_0 - R_B) / (Omega R_B)``.

    ``packing="auto"`` is an ordered ring for n <= 4 and a disordered packing above, or where a ring
    twisted that hard would collide with itself one turn along the axis.

    ``compression`` (a fraction of d) packs the bundle as if the filaments were that much thinner: soft
    contacts, neighbours pressed up to ``compression * d`` into each other (the silicone flattens).
    """
    if theta_c is None:
        theta_c = contact_angle(n, d, R_0, L_0)
    if packing == "auto":
        args = dict(d=d, R_0=R_0, L_0=L_0, L=L, L_B=L_B, theta_c=theta_c, migration_amplitude=migration_amplitude,
                    compression=compression,
                    migration_wavelength=migration_wavelength, max_inclination=max_inclination, rng=rng)
        if n <= 4:
            try:
                return resolve_geometry(n, theta, packing="ring", **args)
            except _RingTooTwisted:
                pass
        return resolve_geometry(n, theta, packing="disordered", **args)
    if packing not in ("ring", "disordered"):
        raise ValueError(f"packing must be 'auto', 'ring' or 'disordered', got {packing!r}")
    zeros = np.zeros(n)

    if theta <= theta_c:
        L_res = hyperboloid_length(L_0, R_0, theta) if L is None else float(L)
        r0 = np.full(n, R_0 * np.cos(theta / 2.0))
        psi0 = 2.0 * np.pi * np.arange(n) / n + theta / 2.0
        return BundleGeometry(n, d, R_0, L_0, L_res, theta, theta_c, False, 0.0, 0.0, r0, psi0,
                              zeros, zeros, float(migration_wavelength), "hyperboloid", psi0 - theta / 2.0)

    dtheta = theta - theta_c
    r0, psi0, L_res, L_B_res = _settled_packing(n, d, d * (1.0 - compression), dtheta, packing, rng, R_0=R_0,
                                                L_0=L_0, L=L, L_B=L_B, max_inclination=max_inclination, theta=theta)
    amplitude = np.minimum(float(migration_amplitude), 0.8 * r0)
    phase = rng.uniform(0, 2 * np.pi, n) if migration_amplitude > 0 else zeros
    omega_B = float(dtheta / L_B_res)
    k = 2.0 * np.pi / float(migration_wavelength)
    hb = L_B_res / 2.0
    r_low = r0 + amplitude * np.sin(-k * hb + phase)
    r_high = r0 + amplitude * np.sin(k * hb + phase)
    rotation, clamp_low = _clamp_slots(psi0 - omega_B * hb, r_low, psi0 + omega_B * hb, r_high, theta, R_0)
    geo = BundleGeometry(n, d, R_0, L_0, L_res, theta, theta_c, True, float(L_B_res), omega_B,
                         r0, psi0 + rotation, amplitude, phase, float(migration_wavelength), packing, clamp_low,
                         junction_mm=0.5 * d)
    return _stagger_exits(geo)


def _settled_packing(n: int, d: float, d_contact: float, dtheta: float, packing: str, rng, *, R_0, L_0, L, L_B,
                     max_inclination, theta):
    """The bundle's packing (radii ``r0``, azimuths ``psi0`` at its centre) of filaments ``d_contact`` across
    (``d`` less the compression), and the lengths L and L_B (mm) that go with it: the packing depends
    weakly on the twist rate (through the oblique sections), the lengths on the packing's R_B, so the two
    are iterated to agreement."""
    start = pos = None
    if packing == "disordered":
        # the radial instability of the paper: start from the contact ring (of filaments d across), jittered,
        # and let it collapse; the filaments keep roughly the azimuthal order of their clamps, as on the apparatus
        ring = n * d / (2.0 * np.pi)
        rr = ring * (1.0 + 0.25 * rng.standard_normal(n))
        aa = 2.0 * np.pi * (np.arange(n) + 0.2 * rng.standard_normal(n)) / n
        start = np.column_stack([rr * np.sin(aa), rr * np.cos(aa)])
    omega = 0.0
    for _ in range(6):
        if packing == "ring":
            r0 = np.full(n, ring_radius(n, d_contact, omega))
            psi0 = 2.0 * np.pi * np.arange(n) / n
        else:  # the first packing from the random start, then short re-relaxations from the last one
            pos = compact_packing(n, d_contact, omega, start if pos is None else pos, n_iter=400 if pos is None else 60)
            r0 = np.hypot(pos[:, 0], pos[:, 1])
            psi0 = np.arctan2(pos[:, 0], pos[:, 1])
        L_res, L_B_res = _bundle_lengths(r0, dtheta, R_0=R_0, L_0=L_0, L=L, L_B=L_B, max_inclination=max_inclination,
                                         theta=theta)
        new_omega = dtheta / L_B_res
        if abs(new_omega - omega) < 1e-6 * new_omega:
            break
        omega = new_omega
    if not 0 < L_B_res < L_res:
        raise ValueError(f"bundle length L_B = {L_B_res:.3g} mm must lie between 0 and L = {L_res:.3g} mm")
    if np.any(r0 >= R_0):
        raise ValueError(f"the bundle (R_max = {r0.max():.3g} mm) does not fit inside the clamps (R_0 = {R_0} mm)")
    return r0, psi0, L_res, L_B_res


def _bundle_lengths(r0: np.ndarray, dtheta: float, *, R_0, L_0, L, L_B, max_inclination, theta) -> tuple[float, float]:
    """L and L_B (mm) of a bundle packed at radii ``r0`` (see :func:`resolve_geometry`): given, from the
    outermost filament's inclination, or from the filaments' length L_0 with the bundle's and fan-outs'
    inclinations equal."""
    R_B = float(np.sqrt(np.mean(r0**2)))
    W = 2.0 * np.sqrt(R_0**2 - R_B**2) + R_B * dtheta
    if max_inclination is not None and L is None and L_B is None:
        L_B_res = dtheta * float(r0.max()) / np.tan(max_inclination)
        return L_B_res + 2.0 * (R_0 - R_B) * L_B_res / (dtheta * R_B), L_B_res
    if L is None:
        if W >= L_0:
            raise ValueError(f"filaments of length L_0 = {L_0} mm are too short to be twisted by "
                             f"{np.degrees(theta):.0f} deg on clamps of radius {R_0} mm")
        L_res = float(np.sqrt(L_0**2 - W**2))
    else:
        L_res = float(L)
    return L_res, (L_res * R_B * dtheta / W if L_B is None else float(L_B))


def _stagger_exits(g: BundleGeometry, *, clearance: float = 0.9, step: float = 0.25,
                   max_rounds: int = 60) -> BundleGeometry:
    """Let inner filaments stay in the helix a little longer so that straight fan-outs do not collide.

    A straight segment from an inner filament to its clamp would cross the fan-outs of the outer
    filaments right at the bundle end. Real filaments wait until the outer ones have spread: here,
    for every pair of fan-outs closer than ``clearance * d`` the filament that enters deeper in
    the bundle keeps turning on its helix ``step`` mm further, until no pair is that close (or the
    fan-out would get shorter than half its length). The nominal bundle [-L_B/2, L_B/2] is
    where every filament is in the helix.
    """
    n = g.n
    exits = {0: np.zeros(n), 2: np.zeros(n)}
    limit = 0.5 * (g.L - g.L_B) / 2.0
    geo = g
    for _ in range(max_rounds):
        geo = replace(g, exit_low=exits[0].copy(), exit_high=exits[2].copy())
        lines = sample_centrelines(geo, 0.1)
        moved = False
        for region in (0, 2):
            pts = [p[(reg == region) | ((reg == 1) & (np.abs(p[:, 0]) > g.L_B / 2.0) &
                                        (np.sign(p[:, 0]) == (1 if region == 2 else -1)))]
                   for p, reg in zip(lines.points, lines.region)]
            trees = [cKDTree(q) for q in pts]
            r_exit = np.array([np.hypot(*q[np.argmin(np.abs(q[:, 0])), 1:]) for q in pts])
            for i in range(n):
                for j in range(i + 1, n):
                    if trees[i].query(pts[j], k=1, distance_upper_bound=clearance * g.d)[0].min() < np.inf:
                        inner = i if r_exit[i] < r_exit[j] else j
                        if exits[region][inner] + step <= limit:
                            exits[region][inner] += step
                            moved = True
        if not moved:
            break
    return geo


def _wrap(angle):
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def _clamp_slots(psi_low, r_low, psi_high, r_high, theta, R_0):
    """Rotate the packing and give each filament a uniform clamp slot so that fan-outs are nearly tangent.

    A tangent fan-out at the low end starts from azimuth ``psi_low - arccos(r_low / R_0)``; at the
    high end it ends at ``psi_high + arccos(r_high / R_0)``, which is the low clamp plus theta. The
    wanted low clamp angle is the mean of the two; the slots ``2 pi k / n`` are assigned (after
    rotating the packing by the best angle) by the least total squared deviation.
    Returns the rotation of the packing and each filament's low clamp angle.
    """
    from scipy.optimize import linear_sum_assignment

    n = len(psi_low)
    want_low = psi_low - np.arccos(r_low / R_0)
    want_high = psi_high + np.arccos(r_high / R_0) - theta
    want = want_low + 0.5 * _wrap(want_high - want_low)
    slots = 2.0 * np.pi * np.arange(n) / n
    best = None
    for rotation in np.linspace(0.0, 2.0 * np.pi / n, 90, endpoint=False):
        cost = _wrap((want + rotation)[:, None] - slots[None, :]) ** 2
        rows, cols = linear_sum_assignment(cost)
        total = cost[rows, cols].sum()
        if best is None or total < best[0] - 1e-12:
            best = (total, rotation, cols[np.argsort(rows)])
    _, rotation, assigned = best
    # the assigned slot, unwrapped next to the wanted angle, so that each fan-out turns the short way
    clamp = want + rotation + _wrap(slots[assigned] - (want + rotation))
    return rotation, clamp


@dataclass(frozen=True)
class Centrelines:
    """Densely sampled centrelines in the axis frame.

    ``points[i]`` (m, 3) are ``(s, y', x')`` in mm, ``tangents[i]`` unit tangents in
    the same order pointing towards +s, ``region[i]`` 0 (low fan-out), 1 (bundle),
    2 (high fan-out), or 3 (hyperboloid, before contact), ``radius[i]`` the distance
    from the axis in mm.
    """

    points: list[np.ndarray]
    tangents: list[np.ndarray]
    region: list[np.ndarray]
    radius: list[np.ndarray]
    clamp_angle_low: np.ndarray
    clamp_angle_high: np.ndarray

    @property
    def inclination(self) -> list[np.ndarray]:
        """Angle of each tangent to the twist axis (radians)."""
        return [np.arccos(np.clip(t[:, 0], -1.0, 1.0)) for t in self.tangents]


def sample_centrelines(g: BundleGeometry, step: float) -> Centrelines:
    """Sample every filament's centreline every ``step`` mm along the axis."""
    half = g.L / 2.0
    points, tangents, regions, radii = [], [], [], []
    clamp_low = np.empty(g.n)
    clamp_high = np.empty(g.n)
    for i in range(g.n):
        if not g.bundled:
            a_low = g.psi0[i] - g.theta / 2.0
            a_high = g.psi0[i] + g.theta / 2.0
            s = np.linspace(-half, half, max(2, int(np.ceil(g.L / step)) + 1))
            p_low = g.R_0 * np.array([np.sin(a_low), np.cos(a_low)])
            p_high = g.R_0 * np.array([np.sin(a_high), np.cos(a_high)])
            t = (s + half) / g.L
            yx = p_low[None, :] + t[:, None] * (p_high - p_low)[None, :]
            pts = np.column_stack([s, yx])
            tan = np.tile(np.array([g.L, *(p_high - p_low)]), (len(s), 1))
            region = np.full(len(s), 3, np.int8)
            clamp_low[i], clamp_high[i] = a_low, a_high
        else:
            s_lo, s_hi = g.exits(i)
            s_b = np.linspace(s_lo, s_hi, max(2, int(np.ceil((s_hi - s_lo) / step)) + 1))
            r = g.radius(i, s_b)
            dr = g.radius_slope(i, s_b)
            psi = g.psi0[i] + g.omega_B * s_b
            yx_b = np.column_stack([r * np.sin(psi), r * np.cos(psi)])
            # d/ds of (r sin psi, r cos psi)
            t_b = np.column_stack([np.ones_like(s_b),
                                   dr * np.sin(psi) + r * g.omega_B * np.cos(psi),
                                   dr * np.cos(psi) - r * g.omega_B * np.sin(psi)])
            parts_p, parts_t = [], []
            for end, sign, angle in ((0, -1.0, g.clamp_low[i]), (-1, 1.0, g.clamp_low[i] + g.theta)):
                hb = abs(s_b[end])
                fan = half - hb
                e_yx = yx_b[end]
                c_yx = g.R_0 * np.array([np.sin(angle), np.cos(angle)])
                m = max(2, int(np.ceil(fan / step)) + 1)
                u = np.linspace(0.0, 1.0, m)  # 0 at the bundle end, 1 at the clamp
                s_f = sign * (hb + u * fan)
                yx_f = e_yx[None, :] + u[:, None] * (c_yx - e_yx)[None, :]
                direction = np.array([fan, *(sign * (c_yx - e_yx))])  # towards +s
                parts_p.append(np.column_stack([s_f, yx_f]))
                parts_t.append(np.tile(direction, (m, 1)))
            clamp_low[i], clamp_high[i] = g.clamp_low[i], g.clamp_low[i] + g.theta
            low_p, high_p = parts_p
            low_t, high_t = parts_t
            # order along +s: low fan-out reversed (clamp -> bundle), bundle, high fan-out
            pts = np.concatenate([low_p[::-1][:-1], np.column_stack([s_b, yx_b]), high_p[1:]])
            tan = np.concatenate([low_t[:-1], t_b, high_t[1:]])
            region = np.concatenate([np.zeros(len(low_p) - 1, np.int8), np.ones(len(s_b), np.int8),
                                     np.full(len(high_p) - 1, 2, np.int8)])
            pts, tan = _round_junctions(pts, tan, (s_lo, s_hi), g.junction_mm)
        tan = tan / np.linalg.norm(tan, axis=1, keepdims=True)
        points.append(pts)
        tangents.append(tan)
        regions.append(region)
        radii.append(np.hypot(pts[:, 1], pts[:, 2]))
    return Centrelines(points, tangents, regions, radii, clamp_low, clamp_high)


def separate_fanouts(lines: Centrelines, g: BundleGeometry, s_range) -> Centrelines:
    """The fan-outs bent smoothly around each other where straight ones would overlap.

    Straight fan-outs from a disordered packing cross each other near the bundle's ends even after
    :func:`_stagger_exits` (surfaces up to 1.3 mm into each other for d = 2.5 mm at n = 17-32):
    :func:`ctbundle.phantoms.relax_fanouts` bends them (no kink where they leave the helix; the
    clamp points stay in their uniform slots, as on the apparatus) until no two surfaces inside
    ``s_range`` (the image, mm along the axis) overlap, by the least change over the whole fan-out.
    Where no two surfaces overlap by more than 0.1 d every fan-out is left exactly straight. Tangents
    follow the bent paths.
    """
    lines_in = list(zip(lines.points, lines.region))
    if not g.bundled or closest_surfaces(lines_in, np.full(g.n, g.d), s_range) > -0.1 * g.d:
        # pressed by up to 0.1 d where the rounded junctions meet (ordered rings: 0.13-0.24 mm for d = 2.5 mm):
        # bending for that would tilt whole fan-outs away from Eq. (9) (0.34 deg for the ordered pair)
        return lines
    # bent from where the rounding of the junction begins: the rounding itself moves the path outwards,
    # towards the fan-out, and pressed neighbours there into each other by up to 0.6 mm (d = 2.5 mm)
    ends = np.array([[-lo, hi] for lo, hi in (g.exits(i) for i in range(g.n))])
    ends = np.maximum(ends - 3.0 * g.junction_mm, 0.0)
    moved = relax_fanouts(lines_in, np.full(g.n, g.d), s_range, g.L / 2.0, ends, slide=False, whole=True)
    points, tangents = [], []
    for (new, _), old, tan in zip(moved, lines.points, lines.tangents):
        disp = new[:, 1:] - old[:, 1:]
        points.append(new)
        if not disp.any():
            tangents.append(tan)
            continue
        t = tan / tan[:, :1]
        t[:, 1:] += np.gradient(disp, old[:, 0], axis=0)
        tangents.append(t / np.linalg.norm(t, axis=1, keepdims=True))
    return replace(lines, points=points, tangents=tangents, radius=[np.hypot(p[:, 1], p[:, 2]) for p in points])


def bend_fanouts(lines: Centrelines, g: BundleGeometry, amplitude_mm: float, rng) -> Centrelines:
    """The fan-outs pushed aside, as by their neighbours: each bent sideways (along the azimuth at its
    middle) by ``amplitude_mm * sin(pi u)``, ``u`` running from 0 where it leaves the bundle (past the
    rounded junction) to 1 at the clamp, to a side drawn from ``rng`` per fan-out; exits and clamp points
    stay where they were. A bend of 1 mm over a 40 mm fan-out curves it by up to 0.006 /mm, and its mean
    local inclination differs from that of the line through its visible part by up to about 1 deg.
    Tangents follow the bent paths. Nothing changes (and ``rng`` is not drawn from) for a zero
    amplitude or before contact."""
    if not amplitude_mm or not g.bundled:
        return lines
    points, tangents = [], []
    for i, (pts, tan, reg) in enumerate(zip(lines.points, lines.tangents, lines.region)):
        pts, disp = pts.copy(), np.zeros((len(pts), 2))
        lo, hi = g.exits(i)
        for code, start, end in ((0, lo - 3.0 * g.junction_mm, -g.L / 2.0), (2, hi + 3.0 * g.junction_mm, g.L / 2.0)):
            sel = (reg == code) & ((pts[:, 0] - start) * (end - start) >= 0)
            if not sel.any() or start == end:
                continue
            u = np.clip((pts[sel, 0] - start) / (end - start), 0.0, 1.0)
            mid = pts[sel][np.argmin(np.abs(u - 0.5)), 1:]
            side = np.array([-mid[1], mid[0]]) / max(float(np.hypot(*mid)), 1e-12)
            disp[sel] = (rng.choice([-1.0, 1.0]) * amplitude_mm * np.sin(np.pi * u))[:, None] * side
        pts[:, 1:] += disp
        t = tan / tan[:, :1]
        t[:, 1:] += np.gradient(disp, pts[:, 0], axis=0)
        points.append(pts)
        tangents.append(t / np.linalg.norm(t, axis=1, keepdims=True))
    return replace(lines, points=points, tangents=tangents, radius=[np.hypot(p[:, 1], p[:, 2]) for p in points])


def _round_junctions(pts, tan, junctions, width):
    """Bend the path smoothly where a straight fan-out meets the helix, as a stiff filament does.

    Within about 3 ``width`` (mm along the axis) of each junction the path is blended with its
    Gaussian-smoothed self (sigma = ``width``), and the tangents there are those of the blended
    path; elsewhere it is untouched, so Eq. (2) and the straight fan-outs hold exactly there.
    (Smoothing pulls the helix in by a few per cent next to the junction; the blend with a
    continued helix and line instead overshoots and brings neighbours closer, so this one is used.)
    """
    if width <= 0:
        return pts, tan
    from scipy.ndimage import gaussian_filter1d

    s = pts[:, 0]
    step = float(np.median(np.diff(s)))
    smooth = gaussian_filter1d(pts[:, 1:], width / step, axis=0, mode="nearest")
    weight = np.zeros(len(s))
    for s_j in junctions:
        weight = np.maximum(weight, np.exp(-0.5 * ((s - s_j) / width) ** 2))
    weight[weight < 0.011] = 0.0  # beyond 3 sigma: exactly the model path
    near = weight > 0
    if not near.any():
        return pts, tan
    out = pts.copy()
    out[:, 1:] += weight[:, None] * (smooth - pts[:, 1:])
    tangents = tan.copy()
    grad = np.gradient(out[:, 1:], s, axis=0)
    tangents[near] = np.column_stack([np.ones(near.sum()), grad[near]])
    return out, tangents


def min_separation(lines: Centrelines, region: int | None = 1) -> float:
    """Shortest distance (mm) between the centrelines of two different filaments.

    Restricted to one region (default 1, the bundle). Equal to ``d`` where
    neighbours just touch; less where the phantom lets them overlap (migration).
    """
    pts = [p if region is None else p[reg == region] for p, reg in zip(lines.points, lines.region)]
    best = np.inf
    for i in range(len(pts) - 1):
        if len(pts[i]) == 0:
            continue
        tree = cKDTree(pts[i])
        others = [q for q in pts[i + 1:] if len(q)]
        if others:
            best = min(best, float(tree.query(np.concatenate(others), k=1)[0].min()))
    return float(best)
