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
def _pairs(pts, centres, slopes, a_mm, margin_mm, scale):
    """Pixel-major (pixel, section) pairs: the pixels within ``margin_mm`` of each section's ellipse
    (the ellipse grown by the margin along both axes); the section of each pair and pointers."""
    n_pix, m = pts.shape[0], centres.shape[0]
    sec = np.empty(n_pix * m, np.int64)
    ptr = np.zeros(n_pix + 1, np.int64)
    n = 0
    for p in range(n_pix):
        for i in range(m):
            dy = (pts[p, 0] - centres[i, 0]) * scale[0]
            dx = (pts[p, 1] - centres[i, 1]) * scale[1]
            sy, sx = slopes[i, 0], slopes[i, 1]
            s2 = sy * sy + sx * sx
            minor2 = (a_mm + margin_mm) ** 2
            major2 = (a_mm * math.sqrt(1.0 + s2) + margin_mm) ** 2
            along2 = (sy * dy + sx * dx) ** 2 / s2 if s2 > 1e-12 else 0.0
            if (dy * dy + dx * dx - along2) / minor2 + along2 / major2 <= 1.0:
                sec[n] = i
                n += 1
        ptr[p + 1] = n
    return sec[:n], ptr


@njit(cache=True, nogil=True)
def union_fit(pts, w, centres, slopes, a_mm, scale, edge_px, fit_shape, slope_weight, iterations):
    """Gauss-Newton fit of the blurred union of oblique sections; see ``track._fit_union``."""
    m = centres.shape[0]
    k = 4 if fit_shape else 2
    c = centres.copy()
    s = slopes.copy()
    s0 = slopes.copy()
    h = math.sqrt(scale[0] * scale[1])
    a2 = a_mm * a_mm
    root2e = math.sqrt(2.0) * edge_px
    norm_gauss = 1.0 / (math.sqrt(2.0 * math.pi) * edge_px)
    # pairs found once: room for the edge band and a pixel more (the centre moving, the section lengthening)
    sec, ptr = _pairs(pts, c, s, a_mm, (3.0 * edge_px + 1.0) * h, scale)
    jac = np.empty((m, 4))
    outside = np.empty(m)
    edge_sec = np.empty(m, np.int64)
    band = 3.0 * edge_px  # beyond 3 edge widths from an edge, erfc and its gradient are below 0.005
    for _ in range(iterations):
        A = np.zeros((k * m, k * m))
        g = np.zeros(k * m)
        for p in range(pts.shape[0]):
            start, stop = ptr[p], ptr[p + 1]
            if start == stop:
                continue
            empty = 1.0
            n_edge = 0  # pairs on the blurred edge of their section: the only ones with a gradient
            for q_ in range(start, stop):
                i = sec[q_]
                vy = (pts[p, 0] - c[i, 0]) * scale[0]
                vx = (pts[p, 1] - c[i, 1]) * scale[1]
                sy, sx = s[i, 0], s[i, 1]
                n = 1.0 + sy * sy + sx * sx
                dot = sy * vy + sx * vx
                q = math.sqrt(max((vy * vy + vx * vx - dot * dot / n) / a2, 1e-12))
                gy = (vy - dot * sy / n) / (a2 * q)
                gx = (vx - dot * sx / n) / (a2 * q)
                gnorm = max(math.hypot(gy, gx), 1e-12)
                sd = (q - 1.0) / gnorm / h
                if sd > band:  # far outside this section: E_i = 0, no gradient
                    continue
                if sd < -band:  # deep inside: the union is 1 here whatever the centres, no gradient
                    empty = 0.0
                    break
                out = min(max(1.0 - 0.5 * math.erfc(sd / root2e), 1e-9), 1.0)
                empty *= out
                j = n_edge
                n_edge += 1
                outside[j] = out
                edge_sec[j] = i
                factor = norm_gauss * math.exp(-0.5 * (sd / edge_px) ** 2) / (gnorm * h)
                jac[j, 0] = factor * gy * scale[0]
                jac[j, 1] = factor * gx * scale[1]
                if fit_shape:
                    dq = -dot / (a2 * n * q)
                    jac[j, 2] = -factor * dq * (vy - dot * sy / n)
                    jac[j, 3] = -factor * dq * (vx - dot * sx / n)
            if empty == 0.0 or n_edge == 0:
                continue
            resid = (1.0 - empty) - w[p]
            for j in range(n_edge):  # d E / d p_i carries the product of the other sections
                others = empty / outside[j]
                for col in range(k):
                    jac[j, col] *= others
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
