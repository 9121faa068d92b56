"""Keeping filaments out of each other in 3D: shared by both phantom generators.

A phantom whose filaments pass through each other is no test of a tracker: no scan shows it, and the
tracker's rule that two sections never overlap would be wrong there. Two places need care:

* **In the bundle** the filaments are helices about one axis at one twist rate ``Omega``. Two helices at
  radii ``r_i, r_j`` and azimuths ``psi_i, psi_j`` are closest at ``D^2 = min_t (r_i^2 + r_j^2 - 2 r_i r_j
  cos(psi_j - psi_i + Omega t) + t^2)`` (:func:`helix_distance`), which is less than their distance in
  any one slice; :func:`push_apart_helices` moves every pair closer than the mean of their diameters
  apart at its closest approach.
* **In the fan-outs** straight lines from a jammed bundle to the clamps cross: the inner filaments' lines
  pass through the outer ones'. :func:`relax_fanouts` bends each fan-out smoothly around its neighbours
  (a few sine modes, zero with zero slope where it leaves the helix, and, where clamp points may move, a
  slide of its clamp point along the clamp circle) by the least change that separates the surfaces.

Everything is in mm, in the axis frame ``(s, y', x')`` of :mod:`ctbundle.phantoms`.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import minimize
from scipy.spatial import cKDTree


def helix_distance(r_i, psi_i, r_j, psi_j, omega, reach):
    """Closest 3D distance between pairs of helices (one twist rate), and the axial offset t where it is."""
    t = np.linspace(-reach, reach, 161)
    shape = np.broadcast(r_i, r_j).shape
    dpsi = (psi_j - psi_i)[..., None] + omega * t
    d2 = r_i[..., None] ** 2 + r_j[..., None] ** 2 - 2 * r_i[..., None] * r_j[..., None] * np.cos(dpsi) + t**2
    k = np.argmin(d2, axis=-1)
    # refine the grid minimum by a parabola through its neighbours
    k = np.clip(k, 1, len(t) - 2)
    idx = np.indices(shape)
    lo, mid, hi = (d2[(*idx, k + o)] for o in (-1, 0, 1))
    denom = lo - 2 * mid + hi
    shift = np.where(denom > 0, 0.5 * (lo - hi) / np.where(denom > 0, denom, 1.0), 0.0)
    best = t[k] + np.clip(shift, -1, 1) * (t[1] - t[0])
    dpsi = (psi_j - psi_i) + omega * best
    d2 = r_i**2 + r_j**2 - 2 * r_i * r_j * np.cos(dpsi) + best**2
    return np.sqrt(np.maximum(d2, 0.0)), best


def helix_gaps(pos, need, omega, reach):
    """Every pair's closest 3D distance minus ``need`` (n, n) for helices at ``pos`` (y, x) in slice s = 0,
    with the pairs (i < j) and the axial offsets of their closest approach."""
    iu = np.triu_indices(len(pos), 1)
    r = np.hypot(pos[:, 0], pos[:, 1])
    psi = np.arctan2(pos[:, 0], pos[:, 1])
    D, t = helix_distance(r[iu[0]], psi[iu[0]], r[iu[1]], psi[iu[1]], omega, reach)
    return D - need[iu], iu, t


def push_apart_helices(pos, need, omega, reach, tolerance) -> bool:
    """Move every pair of helices that overlap by more than ``tolerance`` apart by half the overlap each,
    in place (each pair's push acts at its closest approach, carried back to the slice s = 0 by the
    rotation ``omega t``); False if none overlaps."""
    gap, iu, t = helix_gaps(pos, need, omega, reach)
    hit = -gap > tolerance
    if not hit.any():
        return False
    for i, j, o, tt in zip(iu[0][hit], iu[1][hit], -gap[hit], t[hit]):
        # j's point at its closest approach, seen in slice s = 0 of i: rotate it back by omega t
        c, s = math.cos(omega * tt), math.sin(omega * tt)
        qj = np.array([c * pos[j, 0] + s * pos[j, 1], -s * pos[j, 0] + c * pos[j, 1]])
        sep = pos[i] - qj
        norm = max(math.hypot(*sep), 1e-9)
        push = 0.5 * (o + 1e-4) * sep / norm
        pos[i] += push
        pos[j] -= np.array([c * push[0] - s * push[1], s * push[0] + c * push[1]])  # rotated back
    return True


def bend(u, tangent, coef, slide):
    """In-plane displacement (y, x) of fan-out samples at fraction ``u`` of the way from the bundle's
    end (u <= 0: in the helix, not moved) to the clamp: ``sum_k coef_k u sin(k pi u)``, zero with zero
    slope at the bundle's end (no kink) and zero at the clamp, plus ``slide u^2`` along the clamp
    circle's ``tangent`` (the clamp point moves along the circle). Returns the modes, the slide's
    direction and the displacement, each per sample."""
    uc = np.clip(u, 0.0, 1.0)
    k = np.arange(1, coef.shape[-1] + 1)
    modes = np.where((u > 0)[:, None], uc[:, None] * np.sin(np.pi * k * uc[:, None]), 0.0)
    ramp = np.where(u > 0, uc**2, 0.0)[:, None] * tangent
    return modes, ramp, np.einsum("pk,pck->pc", modes, coef) + ramp * slide[:, None]


def _subsample(c, spacing):
    """Every how many samples a centreline ``c`` is about ``spacing`` mm along s."""
    return max(1, int(round(spacing / max(float(np.median(np.diff(c[:, 0]))), 1e-12))))


def relax_fanouts(lines, diam, s_range, half_length, bundle_ends, *, slide=True, whole=False, n_modes=6,
                  spacing=0.5, clearance=0.04, stay=0.01, max_iter=300):
    """Fan-outs bent smoothly around each other until no two surfaces overlap.

    ``lines`` are (points (m, 3) as (s, y', x') increasing in s, region) per filament; filament i's
    fan-outs begin at ``s = -bundle_ends[i, 0]`` and ``s = +bundle_ends[i, 1]`` and end at the clamps,
    ``s = -+half_length``. Each fan-out is bent in plane by :func:`bend` (``n_modes`` smooth modes and,
    with ``slide``, a slide of its clamp point along the clamp circle); the coefficients minimise, by
    L-BFGS, the squared overlaps of surfaces closer than their mean diameter plus ``clearance`` d
    (centrelines sampled every ``spacing`` mm, pairs from a k-d tree) over the part inside ``s_range``
    (the image: clamps crowded by 24 or more filaments touch outside it), plus ``stay`` times the
    squared displacements (the least change that separates them) over the same part, or with ``whole``
    over the whole fan-out (a fan-out seen only near the bundle is otherwise free to swing beyond the
    image), and a small bending penalty (k^4). The helix does not move, so overlaps just past the
    bundle's ends remain (up to 0.12 d measured) and so do those of the migration inside the bundle (up
    to about twice its amplitude). Returns new (points, region).
    """
    L2 = half_length
    n = len(lines)
    out = [(c.copy(), region) for c, region in lines]
    bend_cost = 1e-4 * np.arange(1, n_modes + 1, dtype=float) ** 4
    need = 0.5 * (diam[:, None] + diam[None, :]) + clearance * diam.mean()
    nm = n * 2 * n_modes
    for end, column in ((-1, 0), (1, 1)):
        hb = np.asarray(bundle_ends, float)[:, column]
        clamps = np.array([c[np.argmax(end * c[:, 0]), 1:] for c, _ in lines])
        tangent = np.column_stack([clamps[:, 1], -clamps[:, 0]]) / np.hypot(*clamps.T)[:, None]
        # samples from two diameters inside the bundle to where the image ends (or to the clamp)
        in_view = [(c[:, 0] >= s_range[0]) & (c[:, 0] <= s_range[1]) for c, _ in lines]
        sel = [np.flatnonzero((end * c[:, 0] >= hb[i] - 2 * diam.max()) & (True if whole else view))
               [::_subsample(c, spacing)] for i, ((c, _), view) in enumerate(zip(lines, in_view))]
        owner = np.concatenate([np.full(len(q), i) for i, q in enumerate(sel)])
        base = np.vstack([c[q] for (c, _), q in zip(lines, sel)])
        seen = np.flatnonzero(np.concatenate([v[q] for v, q in zip(in_view, sel)]))
        u = (end * base[:, 0] - hb[owner]) / (L2 - hb[owner])
        if not (u[seen] > 0).any():
            continue  # this end's fan-outs are outside the image
        worst = [np.inf]

        def energy(x):
            coef, shift = x[:nm].reshape(n, 2, n_modes), x[nm:]
            modes, ramp, disp = bend(u, tangent[owner], coef[owner], shift[owner])
            pts = base.copy()
            pts[:, 1:] += disp
            a, b = seen[cKDTree(pts[seen]).query_pairs(float(need.max()), output_type="ndarray").T]
            sep = pts[a] - pts[b]
            dist = np.linalg.norm(sep, axis=1)
            over = need[owner[a], owner[b]] - dist
            hit = (owner[a] != owner[b]) & (over > 0) & ((u[a] > 0) | (u[b] > 0))
            a, b, sep, dist, over = a[hit], b[hit], sep[hit], dist[hit], over[hit]
            worst[0] = over.max(initial=0.0)
            push = (-2 * over / np.maximum(dist, 1e-9))[:, None] * sep[:, 1:]  # d(over^2)/d(y, x of a)
            force = np.zeros((len(pts), 2))
            np.add.at(force, a, push)
            np.add.at(force, b, -push)
            force += 2 * stay * disp
            g_coef = 2 * bend_cost * coef
            np.add.at(g_coef, owner, force[:, :, None] * modes[:, None, :])
            g_slide = np.bincount(owner, (force * ramp).sum(axis=1), minlength=n) if slide else np.zeros(n)
            cost = (bend_cost * coef**2).sum() + (over**2).sum() + stay * (disp**2).sum()
            return float(cost), np.r_[g_coef.ravel(), g_slide]

        def stop_when_apart(intermediate_result):
            if worst[0] < clearance * diam.mean():  # no two surfaces overlap any more
                raise StopIteration

        x = minimize(energy, np.zeros(nm + n), jac=True, method="L-BFGS-B", callback=stop_when_apart,
                     options=dict(maxiter=max_iter)).x
        coef, shift = x[:nm].reshape(n, 2, n_modes), x[nm:]
        for i, (c, _) in enumerate(out):
            m = len(c)
            c[:, 1:] += bend((end * c[:, 0] - hb[i]) / (L2 - hb[i]), np.broadcast_to(tangent[i], (m, 2)),
                             np.broadcast_to(coef[i], (m, 2, n_modes)), np.full(m, shift[i]))[2]
    return out


def closest_surfaces(lines, diam, s_range, spacing=0.25) -> float:
    """Closest approach of two filaments' surfaces in ``s_range`` along the axis (mm, negative where they
    overlap), from their centrelines (``lines`` as in :func:`relax_fanouts`) sampled every ``spacing`` mm."""
    kept = [c[::_subsample(c, spacing)] for c, _ in lines]
    kept = [c[(c[:, 0] >= s_range[0]) & (c[:, 0] <= s_range[1])] for c in kept]
    pts = np.vstack(kept)
    owner = np.concatenate([np.full(len(c), i) for i, c in enumerate(kept)])
    pairs = cKDTree(pts).query_pairs(2.0 * float(diam.max()), output_type="ndarray")
    pairs = pairs[owner[pairs[:, 0]] != owner[pairs[:, 1]]]
    if not len(pairs):
        return float("inf")
    dist = np.linalg.norm(pts[pairs[:, 0]] - pts[pairs[:, 1]], axis=1)
    return float(np.min(dist - 0.5 * (diam[owner[pairs[:, 0]]] + diam[owner[pairs[:, 1]]])))
