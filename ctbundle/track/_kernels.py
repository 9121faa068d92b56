"""Compiled inner loops of the tracker (numba): the union-of-sections fit and the Voronoi partition.

They run once per merged blob and slice, over every pixel and every section near
it; in NumPy their temporaries cost more than the arithmetic. The maths is
documented where they are called, in :mod:`ctbundle.track`; these functions only
loop. ``cache=True`` keeps the compiled code next to this file, so only the
first run after an install pays the compilation (a few seconds); ``nogil=True``
lets the segmentation threads run while the tracker is in a kernel.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _tube_point(vy, vx, sy, sx, ky, kx):
    """The point of a section's centreline nearest a pixel, and the pixel's offset from it.

    Near its slice a filament's centreline is the parabola ``t -> (t, s t + k t^2 / 2)`` (z, then
    the in-plane offset from the section's centre, mm) with slope ``s`` and in-plane curvature ``k``
    (second derivative of the centre along z). For a pixel at in-plane offset ``v`` (mm) this
    finds t minimising the 3D distance (two Newton steps from the straight line's answer) and
    returns ``t`` and the offset ``(P - Q(t))`` split into its z part ``-t`` and in-plane part.
    """
    t = (vy * sy + vx * sx) / (1.0 + sy * sy + sx * sx)
    for _ in range(2):
        ty, tx = sy + ky * t, sx + kx * t                    # in-plane tangent at t
        dy, dx = vy - sy * t - 0.5 * ky * t * t, vx - sx * t - 0.5 * kx * t * t
        f1 = t - (dy * ty + dx * tx)                         # d/dt of half the squared distance
        f2 = 1.0 + ty * ty + tx * tx - (dy * ky + dx * kx)
        if f2 <= 1e-9:
            break
        t -= f1 / f2
    return t, vy - sy * t - 0.5 * ky * t * t, vx - sx * t - 0.5 * kx * t * t


@njit(cache=True, nogil=True)
def _inplane_bounds(slopes, curvatures, reach_mm):
    """Squared in-plane radius (mm^2) beyond which no pixel lies within ``reach_mm`` (3D) of a section's
    centreline: such a pixel's nearest centreline point has ``|t| <= reach``, so its offset from the
    centre is at most ``(|s| + 1) reach + |k| reach^2 / 2``. A cheap test before the Newton steps."""
    m = slopes.shape[0]
    out = np.empty(m)
    for i in range(m):
        r = (math.hypot(slopes[i, 0], slopes[i, 1]) + 1.0) * reach_mm \
            + 0.5 * math.hypot(curvatures[i, 0], curvatures[i, 1]) * reach_mm * reach_mm
        out[i] = r * r
    return out


@njit(cache=True, nogil=True)
def _pairs(pts, centres, slopes, curvatures, a_mm, margin_mm, scale):
    """Pixel-major (pixel, section) pairs: the pixels within ``margin_mm`` (3D) of each section's tube;
    the section of each pair and pointers."""
    n_pix, m = pts.shape[0], centres.shape[0]
    sec = np.empty(n_pix * m, np.int64)
    ptr = np.zeros(n_pix + 1, np.int64)
    n = 0
    reach2 = (a_mm + margin_mm) ** 2
    bound2 = _inplane_bounds(slopes, curvatures, a_mm + margin_mm)
    for p in range(n_pix):
        for i in range(m):
            vy, vx = (pts[p, 0] - centres[i, 0]) * scale[0], (pts[p, 1] - centres[i, 1]) * scale[1]
            if vy * vy + vx * vx > bound2[i]:
                continue
            t, dy, dx = _tube_point(vy, vx, slopes[i, 0], slopes[i, 1], curvatures[i, 0], curvatures[i, 1])
            if t * t + dy * dy + dx * dx <= reach2:
                sec[n] = i
                n += 1
        ptr[p + 1] = n
    return sec[:n], ptr


@njit(cache=True, nogil=True)
def union_fit(pts, w, centres, slopes, curvatures, a_mm, scale, edge_px, fit_shape, slope_weight, iterations,
              min_sep_px, sep_weight):
    """Gauss-Newton fit of the blurred union of tube sections; see ``ctbundle.track._sections._fit_union``."""
    m = centres.shape[0]
    k = 4 if fit_shape else 2
    c = centres.copy()
    s = slopes.copy()
    s0 = slopes.copy()
    h = math.sqrt(scale[0] * scale[1])
    root2e = math.sqrt(2.0) * edge_px
    norm_gauss = 1.0 / (math.sqrt(2.0 * math.pi) * edge_px)
    # pairs found once: room for the edge band and a pixel more (the centre moving, the section lengthening)
    sec, ptr = _pairs(pts, c, s, curvatures, a_mm, (3.0 * edge_px + 1.0) * h, scale)
    jac = np.empty((m, 4))
    edge_sec = np.empty(m, np.int64)
    band = 3.0 * edge_px  # beyond 3 edge widths from an edge, erfc and its gradient are below 0.005
    for _ in range(iterations):
        A = np.zeros((k * m, k * m))
        g = np.zeros(k * m)
        for p in range(pts.shape[0]):
            start, stop = ptr[p], ptr[p + 1]
            if start == stop:
                continue
            total = 0.0
            n_edge = 0  # pairs on the blurred edge of their section: the only ones with a gradient
            for q_ in range(start, stop):
                i = sec[q_]
                t, dy, dx = _tube_point((pts[p, 0] - c[i, 0]) * scale[0], (pts[p, 1] - c[i, 1]) * scale[1],
                                        s[i, 0], s[i, 1], curvatures[i, 0], curvatures[i, 1])
                dist = math.sqrt(t * t + dy * dy + dx * dx)
                inplane = max(math.hypot(dy, dx), 1e-12)
                # signed distance from the section's edge in the slice (pixels): the 3D distance from the
                # tube's surface over the in-plane part of its gradient, (P - Q)_yx / |P - Q|
                sd = (dist - a_mm) * dist / inplane / h
                if sd > band:  # far outside this section: E_i = 0, no gradient
                    continue
                if sd < -band:  # deep inside: the union is 1 here whatever the centres, no gradient
                    total = 1.0
                    break
                total += 0.5 * math.erfc(sd / root2e)
                j = n_edge
                n_edge += 1
                edge_sec[j] = i
                # d E / d sd times d sd / d (centre, slope): moving the centre by dc moves the nearest
                # centreline point by dc, and the slope by ds moves it by t ds (envelope theorem)
                factor = norm_gauss * math.exp(-0.5 * (sd / edge_px) ** 2) / h
                uy, ux = dy / inplane, dx / inplane
                jac[j, 0] = factor * uy * scale[0]
                jac[j, 1] = factor * ux * scale[1]
                if fit_shape:
                    jac[j, 2] = factor * uy * t
                    jac[j, 3] = factor * ux * t
            if total >= 1.0 or n_edge == 0:  # clipped (filament throughout): no gradient
                continue
            resid = total - w[p]
            for ja in range(n_edge):  # J^T J: the lower triangle here, mirrored after the pixels
                ia = edge_sec[ja]
                for ca in range(k):
                    ra = k * ia + ca
                    va = jac[ja, ca]
                    g[ra] += va * resid
                    for jb in range(n_edge):
                        rb0 = k * edge_sec[jb]
                        for cb in range(k):
                            if rb0 + cb <= ra:
                                A[ra, rb0 + cb] += va * jac[jb, cb]
        for r in range(k * m):
            for r2 in range(r):
                A[r2, r] = A[r, r2]
            A[r, r] += 1e-6
        # two filaments cannot overlap: a residual sqrt(sep_weight) (min_sep - distance) for every pair
        # of centres closer than min_sep_px (pixels)
        for i in range(m):
            for j in range(i + 1, m):
                ey, ex = c[i, 0] - c[j, 0], c[i, 1] - c[j, 1]
                dist = math.hypot(ey, ex)
                if dist >= min_sep_px or dist < 1e-9:
                    continue
                resid = sep_weight * (min_sep_px - dist)
                uy, ux = ey / dist, ex / dist  # d(min_sep - dist)/d c_i = -u, d/d c_j = +u
                for a_, sa in ((i, -1.0), (j, 1.0)):
                    for b_, sb in ((i, -1.0), (j, 1.0)):
                        A[k * a_, k * b_] += sep_weight * sa * sb * uy * uy
                        A[k * a_, k * b_ + 1] += sep_weight * sa * sb * uy * ux
                        A[k * a_ + 1, k * b_] += sep_weight * sa * sb * ux * uy
                        A[k * a_ + 1, k * b_ + 1] += sep_weight * sa * sb * ux * ux
                    g[k * a_] += sa * uy * resid
                    g[k * a_ + 1] += sa * ux * resid
        if fit_shape:
            for i in range(m):
                for d in range(2):
                    r = k * i + 2 + d
                    A[r, r] += slope_weight
                    g[r] += slope_weight * (s[i, d] - s0[i, d])
        step = -np.linalg.solve(A, g)
        moved = 0.0
        for i in range(m):
            dy, dx = step[k * i], step[k * i + 1]
            norm = math.hypot(dy, dx)
            if norm > 1.0:  # trust region: at most a pixel per step
                dy, dx = dy / norm, dx / norm
            c[i, 0] += dy
            c[i, 1] += dx
            moved = max(moved, norm)
            if fit_shape:
                ey, ex = step[k * i + 2], step[k * i + 3]
                snorm = math.hypot(ey, ex)
                if snorm > 0.3:
                    ey, ex = ey * 0.3 / snorm, ex * 0.3 / snorm
                s[i, 0] += ey
                s[i, 1] += ex
                moved = max(moved, 10.0 * snorm)
        if moved < 0.01:
            break
    return c, s


@njit(cache=True, nogil=True)
def union_occupancy(pts, data, centres, slopes, curvatures, a_mm, scale, edge_px):
    """The model of ``union_fit`` at pixels: the blurred occupancies of the tube sections added, clipped at 1,
    the section with the largest ``E_i`` at each pixel (-1 where every ``E_i`` is below 0.02), and for
    each section the sum over the pixels of ``E_i`` times the data clipped to [0, 1] (its area where
    the data show filament)."""
    n_pix, m = pts.shape[0], centres.shape[0]
    mass = np.zeros(m)
    h = math.sqrt(scale[0] * scale[1])
    root2e = math.sqrt(2.0) * edge_px
    model = np.zeros(n_pix)
    owner = np.full(n_pix, -1, np.int64)
    reach2 = (a_mm + 4.0 * edge_px * h) ** 2
    bound2 = _inplane_bounds(slopes, curvatures, a_mm + 4.0 * edge_px * h)
    for p in range(n_pix):
        total = 0.0
        best = 0.02
        for i in range(m):
            vy, vx = (pts[p, 0] - centres[i, 0]) * scale[0], (pts[p, 1] - centres[i, 1]) * scale[1]
            if vy * vy + vx * vx > bound2[i]:
                continue
            t, dy, dx = _tube_point(vy, vx, slopes[i, 0], slopes[i, 1], curvatures[i, 0], curvatures[i, 1])
            d2 = t * t + dy * dy + dx * dx
            if d2 > reach2:
                continue
            dist = math.sqrt(d2)
            sd = (dist - a_mm) * dist / max(math.hypot(dy, dx), 1e-12) / h
            e = 0.5 * math.erfc(sd / root2e)
            total += e
            mass[i] += e * min(max(data[p], 0.0), 1.0)
            if e > best:
                best, owner[p] = e, i
        model[p] = min(total, 1.0)
    return model, owner, mass


@njit(cache=True, nogil=True)
def nearest_section(pts, centres, metrics, scale, q_max):
    """Index of the section nearest each pixel in its own metric, or -1 beyond ``q_max``."""
    n_pix, m = pts.shape[0], centres.shape[0]
    label = np.full(n_pix, -1, np.int64)
    q_max2 = q_max * q_max
    for p in range(n_pix):
        best, best_q = -1, np.inf
        for i in range(m):
            dy = (pts[p, 0] - centres[i, 0]) * scale[0]
            dx = (pts[p, 1] - centres[i, 1]) * scale[1]
            q2 = metrics[i, 0, 0] * dy * dy + 2.0 * metrics[i, 0, 1] * dy * dx + metrics[i, 1, 1] * dx * dx
            if q2 < best_q:
                best, best_q = i, q2
        if best_q <= q_max2:
            label[p] = best
    return label


@njit(cache=True, nogil=True)
def lloyd(pts, w, centres, metrics, scale, q_max, iterations):
    """Lloyd iterations of the elliptical Voronoi partition: final centres and each pixel's section."""
    m = centres.shape[0]
    c = centres.copy()
    label = nearest_section(pts, c, metrics, scale, q_max)
    for _ in range(iterations):
        mass = np.zeros(m)
        sy = np.zeros(m)
        sx = np.zeros(m)
        for p in range(pts.shape[0]):
            i = label[p]
            if i >= 0:
                mass[i] += w[p]
                sy[i] += w[p] * pts[p, 0]
                sx[i] += w[p] * pts[p, 1]
        shift = 0.0
        for i in range(m):
            if mass[i] > 0:
                ny, nx = sy[i] / mass[i], sx[i] / mass[i]
                shift = max(shift, abs(ny - c[i, 0]), abs(nx - c[i, 1]))
                c[i, 0], c[i, 1] = ny, nx
        label = nearest_section(pts, c, metrics, scale, q_max)
        if shift < 0.01:
            break
    return c, label


@njit(cache=True, nogil=True)
def distance_to_blobs(coords, labels, n_blobs, points):
    """Distance (pixels) from every point (m, 2) to the nearest pixel of every blob: (m, n_blobs)."""
    m = points.shape[0]
    d2 = np.full((m, n_blobs), np.inf)
    for p in range(coords.shape[0]):
        b = labels[p]
        for i in range(m):
            dy = coords[p, 0] - points[i, 0]
            dx = coords[p, 1] - points[i, 1]
            v = dy * dy + dx * dx
            if v < d2[i, b]:
                d2[i, b] = v
    return np.sqrt(d2)
