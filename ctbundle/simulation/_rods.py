"""The apparatus as Cosserat rods (PyElastica): n filaments between two clamps, one turned, one sliding.

Units inside this module are SI (m, kg, s, N): PyElastica has none of its own, and its contact
tolerances are written for metres. Everything leaving it is converted to mm, N mm and mJ.

* **Rods**: straight Cosserat rods (bend, twist, stretch, shear) of ``elements`` elements, relaxed
  length L_f and diameter d_0, Young's modulus ``E = 2 mu (1 + nu)`` and shear modulus mu (the
  paper's linear pre-stretch, Delta L = F_1 L_f / (E A), is the rods' own). PyElastica keeps each
  element's volume, so the rods thin as nu = 0.5 rubber does whatever ``nu`` is given.
* **Clamps**: filament k is held at azimuth ``2 pi k / n`` on circles of radius R_0, position and
  material frame both, at the two ends. The clamp at z = 0 is turned about the axis through
  ``theta``; the other keeps its azimuths and slides along the axis under the axial load ``n F_1 +
  F_mu`` as one rigid body (the filaments' end nodes share one z and one axial velocity: the
  averaging is exactly a rigid clamp of their summed mass, since every end node has the same mass).
* **Contact** between every pair of filaments: a penalty force ``k gamma`` along the shortest line
  between two elements' centreline segments, ``gamma`` their surfaces' overlap (its stiffness rising
  smoothly from 0 over the first 5 um), with a damping of the approach velocity, applied at the
  closest points (split onto the segment's two nodes), the surfaces those of the pre-stretched
  filaments; no friction (the paper found a lubricant left the bundle unchanged). All pairs in one
  numba kernel, elements rejected first by their distance along the axis.
* **Dynamics as a relaxation**: only the equilibria are wanted, and they do not depend on the mass,
  so the density is scaled up (``DENSITY_SCALE``) for a stable step of 3e-4 s at 40 elements. A
  uniform viscous damping (about critical for the filaments' slowest vibration) keeps the motion
  quasi-static while the clamp turns and brings the rods to rest while it holds;
  :meth:`Apparatus.equilibrium` says how far a state is from rest (kinetic energy, the largest
  residual force on a free node and on the sliding clamp).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

__all__ = ["Apparatus", "RodSetup", "DENSITY_SCALE"]

# the silicone's density (kg/m^3) and the factor it is scaled by: equilibria do not depend on the mass
DENSITY_KG_M3 = 1100.0
DENSITY_SCALE = 400.0
# the step at 40 elements (s): 4e-4 s was stable and 7e-4 s was not (n = 2, 90 deg, 2026-12-21), so 3e-4 keeps
# a margin; finer elements need it shorter in proportion (axial and shear waves across an element), coarser
# ones cannot have it longer (an element's shear against its rotation, sqrt(G A / rho I) = 2800 rad/s, does
# not depend on its length: 7.5e-4 s at 16 elements diverged)
TIME_STEP_40 = 3e-4
# uniform damping rate (1/s) of velocities and angular velocities: about critical for the slowest mode, the
# filaments' transverse vibration under the load (omega = pi sqrt(T / rho A) / L, 11 rad/s at the scaled density)
DAMPING_PER_S = 22.0
# contact stiffness (N/m per element pair) and damping (N s/m): a pressed pair overlaps by F / k, about
# 10 um at the forces of a twisted bundle of 16 (0.1 N per element)
CONTACT_K_N_PER_M = 1e4
CONTACT_NU_N_S_PER_M = 1.0
# the overlap over which the contact force's stiffness rises from 0 to k (a C1 onset), m
CONTACT_ONSET_M = 5e-6


@dataclass(frozen=True)
class RodSetup:
    """The apparatus in SI units, as the rods see it (built by :func:`ctbundle.simulate`)."""

    n: int
    R_0: float          # clamp radius, m
    L_f: float          # relaxed filament length, m
    d_0: float          # relaxed diameter, m
    E: float            # Young's modulus, Pa
    G: float            # shear modulus, Pa
    load: float         # axial load on the sliding clamp, N (n F_1 + F_mu)
    elements: int


def _import_elastica():
    try:
        import elastica
    except ImportError as exc:  # pragma: no cover - a dependency of ctbundle
        raise ValueError(f"ctbundle simulate needs PyElastica ({exc}): pip install 'pyelastica>=1.0,<1.1'") from None
    return elastica


def _turn(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Apparatus:
    """The rods, the clamps and the integrator of one simulated experiment.

    ``theta`` (radians) is the turned clamp's angle: set it, then :meth:`run` steps; the constraints
    read it at every step. :meth:`state` and :meth:`restore` copy the rods' full state (positions,
    frames, velocities) for a checkpoint.
    """

    def __init__(self, setup: RodSetup):
        ea = _import_elastica()
        self.setup = setup
        n, K = setup.n, setup.elements
        self.dt = TIME_STEP_40 * min(1.0, 40.0 / K)
        self.theta = 0.0
        self.time = 0.0
        self._frames = None
        self._forces_at = None  # the time of the state the forces of _forces_now were computed for
        # the uniform viscous damping rate of velocities and angular velocities (the clamps' constraint applies it
        # to every rod once their rates are set)
        self.damping_per_s = DAMPING_PER_S

        class _System(ea.BaseSystemCollection, ea.Constraints, ea.Forcing, ea.CallBacks):
            pass

        self.sim = _System()
        self.rods = []
        area = math.pi * setup.d_0**2 / 4
        stretch = 1.0 + setup.load / setup.n / (setup.E * area)  # start from the pre-stretched length
        for k in range(n):
            phi = 2 * math.pi * k / n
            start = np.array([setup.R_0 * math.cos(phi), setup.R_0 * math.sin(phi), 0.0])
            rod = ea.CosseratRod.straight_rod(
                K, start, np.array([0.0, 0.0, 1.0]), np.array([math.cos(phi), math.sin(phi), 0.0]), setup.L_f,
                setup.d_0 / 2, DENSITY_KG_M3 * DENSITY_SCALE, youngs_modulus=setup.E, shear_modulus=setup.G)
            rod.position_collection[2] *= stretch
            self.sim.append(rod)
            self.rods.append(rod)
        self.azimuths = 2 * np.pi * np.arange(n) / n
        for k, rod in enumerate(self.rods):
            self.sim.constrain(rod).using(_Clamps, apparatus=self, index=k)
        # the axial load on the sliding clamp, shared by its n end nodes; all contacts from the first rod's
        # forcing (it runs once per step, after the internal forces and before the velocities are updated)
        end_force = np.array([0.0, 0.0, setup.load / n])
        for rod in self.rods:
            self.sim.add_forcing_to(rod).using(_EndLoad, force=end_force)
        self.sim.add_forcing_to(self.rods[0]).using(_Contacts, apparatus=self)
        self.sim.finalize()
        self.stepper = ea.PositionVerlet()
        self.contact_force = np.zeros((n, 3, K + 1))
        # the filaments' surfaces for contact: a constant radius, the pre-stretched one (PyElastica's own radius
        # follows each element's stretch, and a contact force through it does work the penalty potential does not
        # account for: with it a bundle of eight at 570 deg kept a kinetic energy of 1e-6 J and residual forces of
        # 0.5 N under damping that should have stopped it; with the radius held, the same state comes to rest at
        # 1e-12 N in 2.5 s, 2026-12-22)
        self.contact_radius = np.full((n, K), setup.d_0 / 2 / math.sqrt(stretch))

    # -- the constraints read these ------------------------------------------------------------------
    def clamp_frames(self):
        """Per rod: the turned clamp's node position and frame, from ``theta`` (computed once per theta: every
        rod's constraint asks)."""
        if self._frames is None or self._frames[0] != self.theta:
            R = _turn(self.theta)
            a = self.azimuths + self.theta
            pos = np.column_stack([self.setup.R_0 * np.cos(a), self.setup.R_0 * np.sin(a), np.zeros(len(a))])
            self._frames = (self.theta, pos, R)
        return self._frames[1], self._frames[2]

    # -- stepping -------------------------------------------------------------------------------------
    def run(self, steps: int, theta_to: float | None = None) -> None:
        """``steps`` steps; with ``theta_to`` the turned clamp moves there linearly over them."""
        theta_from = self.theta
        for i in range(steps):
            if theta_to is not None:
                self.theta = theta_from + (theta_to - theta_from) * (i + 1) / steps
            self.time = float(self.stepper.step(self.sim, self.time, self.dt))

    def kinetic(self) -> float:
        """The rods' kinetic energy (translational and rotational, J, at the scaled density)."""
        return float(sum(rod.compute_translational_energy() + rod.compute_rotational_energy() for rod in self.rods))

    def positions(self) -> np.ndarray:
        """Centreline nodes, (n, K + 1, 3) as (x, y, z) in m."""
        return np.stack([rod.position_collection.T.copy() for rod in self.rods])

    # -- equilibrium ----------------------------------------------------------------------------------
    def _forces_now(self):
        """Internal forces and torques at the current state, and the contact forces (the integrator's
        own arrays are mid-step values); once per state (the rest checks and both clamps' torques read them)."""
        if self._forces_at == self.time:
            return
        self._forces_at = self.time
        for rod in self.rods:
            rod.compute_internal_forces_and_torques(self.time)
        self.contact_force[:] = 0.0
        _apply_contacts(self, self.contact_force)

    def equilibrium(self) -> dict:
        """How far the current state is from rest: kinetic energy (translational and rotational, J, at
        the unscaled density), the largest residual force on a free node (N), the sliding clamp's
        residual axial force (N) and the largest residual couple on a free element (N m)."""
        self._forces_now()
        kinetic = self.kinetic()
        free, couple, clamp_z = 0.0, 0.0, self.setup.load
        for k, rod in enumerate(self.rods):
            total = rod.internal_forces + self.contact_force[k]
            free = max(free, float(np.abs(total[:, 1:-1]).max()))
            clamp_z += float(total[2, -1])
            couple = max(couple, float(np.abs(rod.internal_torques[:, 1:-1]).max()))
        if not (np.isfinite(kinetic) and np.isfinite(free) and np.isfinite(clamp_z)):
            raise FloatingPointError("the rods' state is no longer finite (the integration diverged)")
        return {"kinetic_J": float(kinetic) / DENSITY_SCALE, "residual_force_N": free,
                "clamp_residual_N": abs(clamp_z), "residual_couple_Nm": couple}

    def torque(self, end: int = 0) -> float:
        """The torque (N m) about the axis that a clamp applies to the filaments, at rest: the moment
        of the forces and couples it holds their end nodes and elements with (``end`` 0: the turned
        clamp, -1: the sliding one, which at rest holds the opposite torque)."""
        self._forces_now()
        M = 0.0
        for k, rod in enumerate(self.rods):
            f = -(rod.internal_forces[:, end] + self.contact_force[k][:, end])
            p = rod.position_collection[:, end]
            couple = rod.director_collection[..., end].T @ (-rod.internal_torques[:, end])
            M += p[0] * f[1] - p[1] * f[0] + couple[2]
        return float(M)

    def energies(self) -> dict:
        """Elastic energies (J): stretch and shear, bending, twist (the bending and twist stiffness'
        parts of the curvature energy)."""
        stretch = bend = twist = 0.0
        for rod in self.rods:
            stretch += float(rod.compute_shear_energy())
            dk = rod.kappa - rod.rest_kappa
            B = np.einsum("iik->ik", rod.bend_matrix)   # diagonal: EI, EI, GJ
            terms = 0.5 * B * dk**2 * rod.rest_voronoi_lengths
            bend += float(terms[:2].sum())
            twist += float(terms[2].sum())
        return {"stretch_J": stretch, "bend_J": bend, "twist_J": twist}

    # -- checkpoints ----------------------------------------------------------------------------------
    FIELDS = ("position_collection", "director_collection", "velocity_collection", "omega_collection")

    def state(self) -> dict:
        out = {name: np.stack([getattr(rod, name).copy() for rod in self.rods]) for name in self.FIELDS}
        out["theta"] = np.array(self.theta)
        out["time"] = np.array(self.time)
        return out

    def restore(self, saved) -> None:
        for name in self.FIELDS:
            for k, rod in enumerate(self.rods):
                getattr(rod, name)[...] = saved[name][k]
        self.theta = float(saved["theta"])
        self.time = float(saved["time"])
        self._forces_at = None


def _constraint_base():
    return _import_elastica().ConstraintBase


class _Clamps(_constraint_base()):
    """Filament ``index``'s two ends: the turned clamp's (node 0) from the apparatus' ``theta``, the
    sliding clamp's (the last node) at its azimuth and frame, sharing one z and one axial velocity."""

    def __init__(self, *, apparatus: Apparatus, index: int, **kw):
        super().__init__(**kw)
        rod = kw["_system"]
        self.apparatus, self.index = apparatus, index
        self.frame_0 = rod.director_collection[..., 0].copy()
        self.frame_1 = rod.director_collection[..., -1].copy()
        self.top_xy = rod.position_collection[:2, -1].copy()
        self.last = index == apparatus.setup.n - 1

    def constrain_values(self, system, time) -> None:
        pos, R = self.apparatus.clamp_frames()
        system.position_collection[:, 0] = pos[self.index]
        system.director_collection[..., 0] = self.frame_0 @ R.T  # rows are the material vectors
        system.position_collection[:2, -1] = self.top_xy
        system.director_collection[..., -1] = self.frame_1
        if self.last:  # every rod's end set: one z for the sliding clamp
            rods = self.apparatus.rods
            z = float(np.mean([r.position_collection[2, -1] for r in rods]))
            for r in rods:
                r.position_collection[2, -1] = z

    def constrain_rates(self, system, time) -> None:
        system.velocity_collection[:, 0] = 0.0
        system.omega_collection[:, 0] = 0.0
        system.velocity_collection[:2, -1] = 0.0
        system.omega_collection[:, -1] = 0.0
        if self.last:
            rods = self.apparatus.rods
            vz = float(np.mean([r.velocity_collection[2, -1] for r in rods]))
            factor = math.exp(-self.apparatus.damping_per_s * self.apparatus.dt)
            for r in rods:
                r.velocity_collection[2, -1] = vz
                r.velocity_collection *= factor
                r.omega_collection *= factor


class _EndLoad(_import_elastica().NoForces):
    """A constant force on a rod's last node (its share of the load on the sliding clamp)."""

    def __init__(self, force: np.ndarray):
        super().__init__()
        self.force = np.asarray(force, float)

    def apply_forces(self, system, time=0.0) -> None:
        system.external_forces[:, -1] += self.force


class _Contacts(_import_elastica().NoForces):
    """Every pair's contact forces, added to every rod's external forces (attached to the first rod)."""

    def __init__(self, apparatus: Apparatus):
        super().__init__()
        self.apparatus = apparatus

    def apply_forces(self, system, time=0.0) -> None:
        a = self.apparatus
        a.contact_force[:] = 0.0
        _apply_contacts(a, a.contact_force)
        for k, rod in enumerate(a.rods):
            rod.external_forces += a.contact_force[k]


def _apply_contacts(apparatus: Apparatus, out: np.ndarray) -> None:
    rods = apparatus.rods
    pos = np.stack([r.position_collection for r in rods])
    vel = np.stack([r.velocity_collection for r in rods])
    contact_kernel(pos, vel, apparatus.contact_radius, CONTACT_K_N_PER_M, CONTACT_NU_N_S_PER_M, CONTACT_ONSET_M, out)


@numba.njit(cache=True)
def contact_kernel(pos, vel, radius, k, nu, delta, out):  # pragma: no cover - compiled
    n, _, m = pos.shape
    K = m - 1
    zmid = 0.5 * (pos[:, 2, 1:] + pos[:, 2, :-1])
    half = np.empty((n, K))
    for a in range(n):
        for i in range(K):
            dx = pos[a, 0, i + 1] - pos[a, 0, i]
            dy = pos[a, 1, i + 1] - pos[a, 1, i]
            dz = pos[a, 2, i + 1] - pos[a, 2, i]
            half[a, i] = 0.5 * math.sqrt(dx * dx + dy * dy + dz * dz)
    rmax = radius.max()
    hmax = half.max()
    reach = 2 * (hmax + rmax)
    rising = np.ones(n, np.bool_)  # rods whose element midpoints rise along z: their candidates found by bisection
    for a in range(n):
        for i in range(K - 1):
            if zmid[a, i + 1] <= zmid[a, i]:
                rising[a] = False
    for a in range(n):
        for b in range(a + 1, n):
            for i in range(K):
                j0, j1 = 0, K
                if rising[b]:
                    j0 = np.searchsorted(zmid[b], zmid[a, i] - reach)
                    j1 = np.searchsorted(zmid[b], zmid[a, i] + reach, side="right")
                for j in range(j0, j1):
                    if abs(zmid[a, i] - zmid[b, j]) > reach:
                        continue
                    # the closest points p0 + s u and q0 + t v of the two segments (clamped normal equations)
                    ux = pos[a, 0, i + 1] - pos[a, 0, i]
                    uy = pos[a, 1, i + 1] - pos[a, 1, i]
                    uz = pos[a, 2, i + 1] - pos[a, 2, i]
                    vx = pos[b, 0, j + 1] - pos[b, 0, j]
                    vy = pos[b, 1, j + 1] - pos[b, 1, j]
                    vz = pos[b, 2, j + 1] - pos[b, 2, j]
                    wx = pos[a, 0, i] - pos[b, 0, j]
                    wy = pos[a, 1, i] - pos[b, 1, j]
                    wz = pos[a, 2, i] - pos[b, 2, j]
                    uu = ux * ux + uy * uy + uz * uz
                    uv = ux * vx + uy * vy + uz * vz
                    vv = vx * vx + vy * vy + vz * vz
                    uw = ux * wx + uy * wy + uz * wz
                    vw = vx * wx + vy * wy + vz * wz
                    den = uu * vv - uv * uv
                    s = (uv * vw - vv * uw) / den if den > 1e-18 * uu * vv else 0.0
                    s = min(max(s, 0.0), 1.0)
                    t = (vw + s * uv) / vv
                    if t < 0.0 or t > 1.0:
                        t = min(max(t, 0.0), 1.0)
                        s = min(max((t * uv - uw) / uu, 0.0), 1.0)
                    dx = wx + s * ux - t * vx
                    dy = wy + s * uy - t * vy
                    dz = wz + s * uz - t * vz
                    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
                    gamma = radius[a, i] + radius[b, j] - dist
                    if gamma <= 0.0 or dist <= 0.0:
                        continue
                    nx, ny, nz = dx / dist, dy / dist, dz / dist
                    rv = 0.0  # the approach velocity along the normal
                    for c, nc in ((0, nx), (1, ny), (2, nz)):
                        va = (1 - s) * vel[a, c, i] + s * vel[a, c, i + 1]
                        vb = (1 - t) * vel[b, c, j] + t * vel[b, c, j + 1]
                        rv += (va - vb) * nc
                    # a C1 onset: k gamma^2 / (2 delta) below delta, k (gamma - delta / 2) beyond (a force jumping from
                    # 0 to k gamma as a pair touches made the integrator chatter: touching pairs flickered in and out
                    # of contact, and a state held 10 s kept a residual of 0.5% of the load, 2026-12-21); the
                    # damping of the approach ramps in with it
                    ramp = min(gamma / delta, 1.0)
                    spring = k * gamma * gamma / (2.0 * delta) if gamma < delta else k * (gamma - 0.5 * delta)
                    fn = spring - nu * ramp * rv
                    if fn <= 0.0:
                        continue
                    fx, fy, fz = fn * nx, fn * ny, fn * nz
                    out[a, 0, i] += (1 - s) * fx
                    out[a, 1, i] += (1 - s) * fy
                    out[a, 2, i] += (1 - s) * fz
                    out[a, 0, i + 1] += s * fx
                    out[a, 1, i + 1] += s * fy
                    out[a, 2, i + 1] += s * fz
                    out[b, 0, j] -= (1 - t) * fx
                    out[b, 1, j] -= (1 - t) * fy
                    out[b, 2, j] -= (1 - t) * fz
                    out[b, 0, j + 1] -= t * fx
                    out[b, 1, j + 1] -= t * fy
                    out[b, 2, j + 1] -= t * fz

