"""The slice loop: predict, assign, measure or split, miss (stages 2-5 of the tracker).

:class:`_Tracker` holds the filaments of one run and steps through the slices: it predicts each
filament's centre from its history (:meth:`_Tracker._predict`, :meth:`_Tracker._fits`), assigns the
predictions to the slice's blobs in one global assignment (:meth:`_Tracker._assign`), measures or
splits each blob (:meth:`_Tracker._measure`, with :mod:`ctbundle.track._sections`), keeps the
prediction of a filament it misses (:meth:`_Tracker._miss`), gives an unclaimed blob to a missed
filament (:meth:`_Tracker._unexplained`), notes pairs of long parallel sections whose identities
rest on the prediction (:func:`~ctbundle.track._repair._parallel_pairs`) and compares the slice with the model of
its tracked sections (:meth:`_Tracker._residual`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from . import _kernels
from ..segment import SegmentationPlan, SliceBlobs
from ._repair import _parallel_pairs
from ._sections import (_MIN_SEPARATION, _cell_row, _cell_rows, _centroid, _fit_union, _inside_fraction, linear_fit,
                       _measured_metric, _metrics_of, _partition, _single_like, _slopes_of)
from ._twist import helix_slopes

_HISTORY = 10         # detected centres used for the prediction fit
_OWN_HISTORY = _HISTORY  # with a common rotation, a filament's own fit predicts it from this many centres on
_KINK_RESIDUAL_PX = 0.5  # RMS misfit of the history beyond which the motion changed (a kink)




@dataclass
class _Filament:
    id: int
    zs: list = field(default_factory=list)       # detected centres, in tracking order
    ys: list = field(default_factory=list)
    xs: list = field(default_factory=list)
    last: tuple = (0, 0.0, 0.0)                  # (z, y, x) last predicted or detected
    shape: np.ndarray | None = None               # metric (mm^-2) of the last measured section
    missing: int = 0
    active: bool = True

    def add(self, z, y, x, shape=None):
        self.zs.append(z)
        self.ys.append(y)
        self.xs.append(x)
        self.last = (z, y, x)
        self.missing = 0
        if shape is not None:
            self.shape = shape


class _Tracker:
    """State of one tracking run: the filaments, their rows, and the slice loop."""

    def __init__(self, plan: SegmentationPlan, spacing, shape_yx, n_filaments):
        self.plan = plan
        self.spacing = spacing
        self.spacing_yx = spacing[1:]
        self.shape_yx = shape_yx
        self.d_px = plan.diameter_px
        self.d_mm = plan.diameter_px * math.sqrt(spacing[1] * spacing[2])
        # edge width of a section in the segmented image: the denoising blur, at least half a pixel
        self.edge_px = max(0.5, plan.sigma_px if plan.denoise == "gaussian" else 0.5)
        self.n_target = n_filaments
        self.filaments: list[_Filament] = []
        self.rows: list[dict] = []
        self.centres: list[tuple[int, np.ndarray]] = []   # bundle centre per tracked slice, in order
        self.centre_of: dict[int, np.ndarray] = {}
        self.unexplained_slices = 0
        self.ambiguous: list[tuple[int, int, int]] = []   # (z, filament, filament): see _parallel_pairs
        self.slice_slopes: dict[int, np.ndarray] = {}       # filament -> slope of its section in this slice
        self.slice_quality: list[dict] = []                 # see _residual
        self.filament_residual: dict[tuple[int, int], float] = {}
        self.worst_slice: dict | None = None                # see TrackingResult.worst_slice
        self.foreign_area = np.inf
        # the bundle's common rotation where the start was read from it (track.twist): it predicts the
        # filaments' first steps and their sections' shapes until each has a history of its own
        self.rotation = None
        # slices passed over as blank so far (sorted): a history across them is a helix seen on both sides of a
        # gap, which the turning about the centre predicts (see _polar_share)
        self.blank_z = np.zeros(0, np.int64)

    # -- one slice -------------------------------------------------------------------------------
    def step(self, blobs: SliceBlobs):
        """Predict, assign, measure and record every active filament in one slice."""
        z = blobs.z
        active = [f for f in self.filaments if f.active]
        preds, metrics, curvatures = self._predict(active, z)
        owner = self._assign(blobs, preds, metrics)
        self.slice_slopes = {}
        for b in sorted(set(owner.values())):
            self._measure(blobs, b, [k for k, bb in owner.items() if bb == b], active, preds, metrics, curvatures)
        for k, f in enumerate(active):
            if k not in owner:
                self._miss(f, z, preds[k])
        foreign = self._unexplained(blobs, set(owner.values()))
        self._residual(blobs, active, metrics, curvatures, foreign)
        self._record_centre(z)

    def _residual(self, blobs: SliceBlobs, active, metrics, curvatures, foreign=()):
        """How well the sections tracked in this slice explain its pixels, in units of the noise.

        The model is the fitted union of every filament's section where it is this slice (measured,
        or predicted where it was missed; the fitted or predicted slope, the curvature of its
        turning), compared with the denoised occupancies of every blob's pixels and of their halo:
        ``sqrt(mean((data - model)^2)) / noise``, about 1 where the model explains the data, large
        where a filament was lost, doubled or put on the wrong pixels. Per filament over the
        pixels its section dominates. Recorded in ``slice_quality`` and ``filament_residual``. The
        pixels of ``foreign`` blobs (objects no filament explains, reported apart) are left out.
        """
        z = blobs.z
        index = {f.id: k for k, f in enumerate(active)}
        predicted = _slopes_of(metrics, self.d_mm / 2) if len(metrics) else np.zeros((0, 2))
        ids, centres, slopes, curves = [], [], [], []
        for f in self.filaments:
            if not f.zs or f.last[0] != z or not (f.active or f.missing == 0):
                continue
            k = index.get(f.id)
            ids.append(f.id)
            centres.append(f.last[1:])
            if f.id in self.slice_slopes:
                slopes.append(self.slice_slopes[f.id])
            elif k is not None:
                slopes.append(predicted[k])
            elif f.shape is not None:  # found in this slice: the shape of its pixels
                slopes.append(_slopes_of(f.shape[None], self.d_mm / 2)[0])
            else:
                slopes.append(np.zeros(2))
            curves.append(curvatures[k] if k is not None else np.zeros(2))
        hc, hw = (blobs.halo_coords, blobs.halo_weights) if blobs.halo_coords is not None else (
            np.zeros((0, 2), np.int32), np.zeros(0, np.float32))
        pts = np.vstack([blobs.coords, hc]).astype(np.float64)
        data = np.concatenate([blobs.levels, hw]).astype(np.float64)
        if len(foreign):
            keep = ~np.isin(np.concatenate([blobs.labels, blobs.halo_labels]), np.asarray(foreign))
            pts, data = pts[keep], data[keep]
        if not len(pts):
            return
        slopes = np.array(slopes, np.float64).reshape(-1, 2)
        if ids:
            model, own, mass = _kernels.union_occupancy(pts, data, np.array(centres, np.float64), slopes,
                                                        np.array(curves, np.float64), self.d_mm / 2,
                                                        np.asarray(self.spacing_yx, np.float64), self.edge_px)
        else:
            model, own, mass = np.zeros(len(pts)), np.full(len(pts), -1), np.zeros(0)
        sq = (data - model) ** 2
        noise = self.plan.noise if self.plan.noise > 0 else 1.0
        single = math.pi * self.d_px**2 / 4
        # sections' worth of plain filament that no tracked section covers, and tracked sections of which
        # less than half the area (pi a^2 / cos(tilt)) lies on filament
        area = single * np.sqrt(1.0 + (slopes**2).sum(axis=1))
        if ids:  # of a section that leaves the image only the part inside can lie on filament
            area = area * _inside_fraction(np.array(centres, np.float64), slopes, self.d_px / 2, self.spacing_yx,
                                           self.plan.roi)
        residual = float(np.sqrt(sq.mean()) / noise)
        if self.worst_slice is None or residual > self.worst_slice["residual"]:
            self.worst_slice = {"z": int(z), "yx": pts.astype(np.int32), "data": data.astype(np.float32),
                                "model": np.asarray(model, np.float32), "noise": float(noise), "residual": residual}
        self.slice_quality.append({
            "z": int(z), "n_sections": len(ids), "n_pixels": len(pts),
            "residual": residual,
            "unexplained": float(np.count_nonzero((data > 0.5) & (model < 0.25)) / single),
            "unsupported": int(np.count_nonzero(mass < 0.5 * area)) if ids else 0})
        if ids:
            total = np.bincount(own[own >= 0], sq[own >= 0], len(ids))
            count = np.bincount(own[own >= 0], minlength=len(ids))
            for j, fid in enumerate(ids):
                if count[j]:
                    self.filament_residual[(fid, int(z))] = float(np.sqrt(total[j] / count[j]) / noise)

    def _predict(self, active, z):
        """Predicted centres (m, 2) and section metrics (m, 2, 2) of the active filaments at slice z."""
        centre, centre_velocity = self._centre_at(z)
        fits = self._fits(active, z, centre)
        rates = [fit[3] for fit in fits if fit is not None and fit[2] > self.d_px]
        common_rate = float(np.median(rates)) if rates else 0.0
        preds, metrics, curvatures, velocities = [], [], [], []
        round_section = np.eye(2) / (self.d_mm / 2) ** 2
        for f, fit in zip(active, fits):
            if self.rotation is not None and len(f.zs) < _OWN_HISTORY:
                p, v = self._turned(f, z)
            elif fit is None:  # no history: turn with the others about the centre
                zl, yl, xl = f.last
                rel = np.array([yl, xl]) - centre
                step_angle = common_rate * (z - zl)
                c, s_ = math.cos(step_angle), math.sin(step_angle)
                p = centre + np.array([c * rel[0] + s_ * rel[1], -s_ * rel[0] + c * rel[1]])
                v = None if not rates else centre_velocity + common_rate * np.array([rel[1], -rel[0]])
            else:
                p, v = fit[0], fit[1]
            preds.append(p)
            velocities.append(v)
            metrics.append(f.shape if f.shape is not None else round_section)
            # a filament turning about the centre at rate w (rad per mm of z) curves towards it by w^2 rel
            rate = fit[3] / self.spacing[0] if fit is not None else 0.0
            curvatures.append(rate**2 * (centre - p) * np.asarray(self.spacing_yx))
        metrics = np.array(metrics).reshape(-1, 2, 2)
        moving = [k for k, v in enumerate(velocities) if v is not None]
        if moving:  # the oblique section each motion implies (slope in mm per mm of z)
            dz, dy, dx = self.spacing
            slopes = np.array([velocities[k] for k in moving], float) * np.array([dy / dz, dx / dz])
            metrics[moving] = _metrics_of(slopes, self.d_mm / 2)
        return np.array(preds).reshape(-1, 2), metrics, np.array(curvatures).reshape(-1, 2)

    def _measure(self, blobs: SliceBlobs, b: int, members: list, active, preds, metrics, curvatures):
        """Measure the filaments ``members`` (indices into ``active``) assigned to blob ``b``."""
        z = blobs.z
        coords, weights = blobs.blob(b)
        area_b = len(coords)
        expected = self._expected_areas(metrics[members])
        if area_b > self.foreign_area:
            # larger than every filament together: a clamp reaching into the slice, not a section
            for k in members:
                self._miss(active[k], z, preds[k])
            return
        slopes = _slopes_of(metrics[members], self.d_mm / 2)
        if len(members) == 1 and area_b <= 1.5 * expected[0] and not self._cut_by_edge(coords):
            member = np.ones((1, area_b), bool)
            rows = [_cell_row(z, coords, weights, self.spacing_yx, b, 1, area_b, active[members[0]].id)]
            row = rows[0]
            if 0.8 * self.d_px <= row["minor"] <= 1.25 * self.d_px and np.isfinite(row["tilt_deg"]):
                # an isolated section shows its own shape: the model residual takes it, not the motion's,
                # which lags where a fan-out straightens into its clamp
                direction = math.radians(row["tilt_direction_deg"])
                slopes = math.tan(math.radians(row["tilt_deg"])) * np.array([[math.sin(direction),
                                                                              math.cos(direction)]])
        else:
            centres, member = _partition(coords, weights, preds[members], metrics[members], self.spacing_yx)
            hc, hw = blobs.halo(b)
            refined, fitted_slopes = _fit_union(np.vstack([coords, hc]), np.concatenate([weights, hw]), centres,
                                                slopes, self.d_mm / 2, self.spacing_yx, self.edge_px,
                                                curvatures=curvatures[members],
                                                min_separation_px=_MIN_SEPARATION * self.d_px)
            _, member = _partition(coords, weights, refined, metrics[members], self.spacing_yx, iterations=0)
            rows = _cell_rows(z, coords, weights, member, self.spacing_yx, b, area_b,
                              [active[k].id for k in members])
            for row, (y, x), (ky, kx) in zip(rows, refined, curvatures[members]):
                row["y"], row["x"] = float(y), float(x)  # the centre of the fitted section, not of the cell
                row["_ky"], row["_kx"] = float(ky), float(kx)  # the curvature that fit assumed
            self.ambiguous += _parallel_pairs(z, [active[k].id for k in members], refined, fitted_slopes,
                                              self.d_px)
            slopes = fitted_slopes
        for j, (k, row, exp) in enumerate(zip(members, rows, expected)):
            f = active[k]
            jump = math.hypot(row["y"] - preds[k][0], row["x"] - preds[k][1])
            if row["area"] < 3 or row["intensity_area"] < 0.35 * exp or jump > 0.5 * self.d_px:
                self._miss(f, z, preds[k])
                continue
            # the measured shape only matters until the motion gives the section's shape
            # (a fused start's cells do not show it: there the common rotation gives it)
            shape = _measured_metric(coords[member[j]], self.spacing_yx) if len(f.zs) < 3 and \
                self.rotation is None else None
            f.add(z, row["y"], row["x"], shape)
            self.rows.append(row)
            self.slice_slopes[f.id] = slopes[j]

    def _turned(self, f: _Filament, z):
        """Filament ``f``'s last centre turned to slice z about the common rotation's axis, and its velocity
        there (pixels per slice): the prediction of a helix."""
        dz, dy, dx = self.spacing
        zl, yl, xl = f.last
        axis = np.asarray(self.rotation.axis_yx_px, float)
        rel = np.array([(yl - axis[0]) * dy, (xl - axis[1]) * dx])
        angle = self.rotation.omega_rad_per_mm * (z - zl) * dz
        c, s_ = math.cos(angle), math.sin(angle)
        rel = np.array([c * rel[0] + s_ * rel[1], -s_ * rel[0] + c * rel[1]])
        p = axis + rel / np.array([dy, dx])
        slope = helix_slopes(p[None], self.rotation, self.spacing_yx)[0]  # mm per mm of z
        return p, slope * np.array([dz / dy, dz / dx])

    def _cut_by_edge(self, coords) -> bool:
        """The blob reaches the edge of the segmented region (the image's, or the region of interest's):
        its centroid would be pulled inside, and the model fit, which sees only the pixels there are,
        is not (paper phantoms cropped to 0.7 of the field, 2026-12-16: RMS 0.7-1.2 px within a
        diameter of the edge by centroid)."""
        y0, y1, x0, x1 = self.plan.roi
        lo, hi = coords.min(axis=0), coords.max(axis=0)
        return bool(lo[0] <= y0 or lo[1] <= x0 or hi[0] >= y1 - 1 or hi[1] >= x1 - 1)

    def _centre_at(self, z):
        """Bundle centre (y, x) extrapolated to slice z from the last centres, and its velocity per slice."""
        known = self.centres[-_HISTORY:]
        if not known:
            return np.zeros(2), np.zeros(2)
        zs = np.array([k[0] for k in known], float)
        cs = np.array([k[1] for k in known])
        if len(known) < 3:
            return cs[-1], np.zeros(2)
        coef = linear_fit(zs - z, cs)
        return coef[0], coef[1]

    def _record_centre(self, z):
        """The centre of slice z: the mean of every active filament's latest centre."""
        pts = [(f.last[1], f.last[2]) for f in self.filaments if f.active]
        if pts:
            centre = np.mean(pts, axis=0)
            self.centres.append((z, centre))
            self.centre_of[int(z)] = centre

    def _fits(self, active, z, centre):
        """:meth:`_polar_fit` for every active filament, in one batch for those with a full history."""
        full = [k for k, f in enumerate(active) if len(f.zs) >= _HISTORY]
        in_batch = set(full)
        fits = [None if k in in_batch else self._polar_fit(f, z, centre) for k, f in enumerate(active)]
        if not full:
            return fits
        W = _HISTORY
        zs = np.array([active[k].zs[-W:] for k in full], float)                      # (m, W)
        pts = np.stack([np.column_stack([active[k].ys[-W:], active[k].xs[-W:]]) for k in full])
        cs = np.array([[self.centre_of.get(int(q), centre) for q in row] for row in zs])
        _, centre_velocity = self._centre_at(z)
        t = zs - z
        tm = t.mean(axis=1, keepdims=True)
        dt = t - tm
        denom = np.maximum((dt * dt).sum(axis=1), 1e-12)

        def lines(values):  # batched straight lines over axis 1: intercept at t = 0 and slope
            vm = values.mean(axis=1)
            slope = np.einsum("mw,mwc->mc", dt, values - vm[:, None, :]) / denom[:, None]
            return vm - slope * tm, slope

        a, b = lines(pts)
        line_sse = ((a[:, None, :] + t[..., None] * b[:, None, :] - pts) ** 2).sum(axis=(1, 2))
        rel = pts - cs
        r = np.hypot(rel[..., 0], rel[..., 1])
        psi = np.unwrap(np.arctan2(rel[..., 0], rel[..., 1]), axis=1)
        (r0, p0), (r1, p1) = (v.T for v in lines(np.stack([r, psi], axis=2)))
        rr, pp = r0[:, None] + r1[:, None] * t, p0[:, None] + p1[:, None] * t
        polar_sse = ((cs + np.stack([rr * np.sin(pp), rr * np.cos(pp)], axis=2) - pts) ** 2).sum(axis=(1, 2))
        use_polar = (polar_sse < line_sse) & (r.min(axis=1) > self._polar_share(zs[:, 0], z) * self.d_px)
        for j, k in enumerate(full):
            sse = polar_sse[j] if use_polar[j] else line_sse[j]
            if sse / W > _KINK_RESIDUAL_PX**2:
                fits[k] = self._polar_fit(active[k], z, centre, window=4)
            elif use_polar[j]:
                u_r = np.array([math.sin(p0[j]), math.cos(p0[j])])
                u_psi = np.array([math.cos(p0[j]), -math.sin(p0[j])])
                fits[k] = (centre + r0[j] * u_r, centre_velocity + r1[j] * u_r + r0[j] * p1[j] * u_psi,
                           r0[j], p1[j])
            else:
                fits[k] = (a[j], b[j], float(np.hypot(*(a[j] - centre))), 0.0)
        return fits

    def _polar_share(self, first_z, z) -> np.ndarray:
        """The radius (share of d) beyond which a history is fitted as turning about the centre, per history
        starting at ``first_z``: half a diameter (nearer the axis the azimuth is ill-defined), a quarter where
        blank slices lie between the history and z: across such a gap a straight line misses the helix by
        most of a diameter where a tight pair turns (n = 2 at 720 deg, 15 blank slices, 2026-12-21)."""
        first_z = np.asarray(first_z)
        if not len(self.blank_z):
            return np.full(len(first_z), 0.5)
        lo, hi = np.minimum(first_z, z), np.maximum(first_z, z)
        across = np.searchsorted(self.blank_z, hi) > np.searchsorted(self.blank_z, lo, side="right")
        return np.where(across, 0.25, 0.5)

    def _polar_fit(self, f: _Filament, z, centre, window: int = _HISTORY):
        """Predicted centre, velocity (px/slice), radius and turning rate at z, or None without history.

        The filament's last detections are fitted by straight lines in z, of radius and azimuth
        about the bundle centre (a helix in the bundle) or of x and y (a fan-out), whichever fits
        them better; near the axis, where the azimuth is ill-defined, always x and y. Where
        neither fits (the kink where a fan-out meets the helix), only the last four centres are
        used, which lie on one side of the kink sooner.
        """
        n = len(f.zs)
        if n < 2:
            return None
        zs = np.asarray(f.zs[-window:], float)
        pts = np.column_stack([f.ys[-window:], f.xs[-window:]])
        cs = np.array([self.centre_of.get(int(k), centre) for k in zs])
        rel = pts - cs
        r = np.hypot(rel[:, 0], rel[:, 1])
        t = zs - z
        _, centre_velocity = self._centre_at(z)
        coef = linear_fit(t, pts)
        line = (coef[0], coef[1], float(np.hypot(*(coef[0] - centre))), 0.0)
        line_sse = float(np.sum((coef[0] + t[:, None] * coef[1] - pts) ** 2))
        best, best_sse = line, line_sse
        if len(zs) >= 3 and r.min() > float(self._polar_share(zs[:1], z)[0]) * self.d_px:
            psi = np.unwrap(np.arctan2(rel[:, 0], rel[:, 1]))
            (r0, r1), (p0, p1) = linear_fit(t, np.column_stack([r, psi])).T
            rr, pp = r0 + r1 * t, p0 + p1 * t
            polar_sse = float(np.sum((cs + np.column_stack([rr * np.sin(pp), rr * np.cos(pp)]) - pts) ** 2))
            if polar_sse < line_sse:
                u_r = np.array([math.sin(p0), math.cos(p0)])
                u_psi = np.array([math.cos(p0), -math.sin(p0)])
                best = (centre + r0 * u_r, centre_velocity + r1 * u_r + r0 * p1 * u_psi, r0, p1)
                best_sse = polar_sse
        if window > 4 and len(zs) > 4 and best_sse / len(zs) > _KINK_RESIDUAL_PX**2:
            return self._polar_fit(f, z, centre, window=4)
        return best

    def _expected_areas(self, metrics):
        """Areas (pixels) of the sections x^T M x <= 1 of metrics (m, 2, 2): pi a b in mm^2, converted."""
        det = metrics[:, 0, 0] * metrics[:, 1, 1] - metrics[:, 0, 1] * metrics[:, 1, 0]
        return math.pi / np.sqrt(det) / (self.spacing[1] * self.spacing[2])

    def _assign(self, blobs: SliceBlobs, preds, metrics) -> dict:
        """Filament index -> blob index, by one global assignment with capacities."""
        if blobs.n_blobs == 0 or len(preds) == 0:
            return {}
        gate, spare_cost, big = 0.6 * self.d_px, 0.25 * self.d_px, 1e6
        to_blob = _kernels.distance_to_blobs(blobs.coords, blobs.labels, blobs.n_blobs,
                                             np.ascontiguousarray(preds, np.float64))
        typical = float(np.median(self._expected_areas(metrics)))
        capacity = np.maximum(1, np.round(blobs.areas / typical)).astype(int)
        # one column per slot of every blob within the gate: its capacity, plus penalised spares. A
        # dense bundle packs sections tighter than their expected areas (and the median expected area
        # is an oblique fan-out's where filaments enter the bundle), so its area undercounts them:
        # half as many spares again as its capacity, at least two.
        near = np.flatnonzero(to_blob.min(axis=0) <= gate)
        if not len(near):
            return {}
        # and never fewer slots than predictions within the gate: a blob's area must not drop a filament
        n_near = (to_blob[:, near] <= gate).sum(axis=0)
        slots = np.maximum(capacity[near] + np.maximum(2, (capacity[near] + 1) // 2), n_near)
        columns = np.repeat(near, slots)
        rank = np.arange(len(columns)) - np.repeat(np.cumsum(slots) - slots, slots)  # slot number in its blob
        cost = to_blob[:, columns] + np.where(rank >= np.repeat(capacity[near], slots), spare_cost, 0.0)
        cost[cost > gate + spare_cost] = big
        rows, cols = linear_sum_assignment(cost)
        return {int(r): int(columns[c]) for r, c in zip(rows, cols) if cost[r, c] < big}

    def _miss(self, f: _Filament, z, pred):
        f.last = (z, float(pred[0]), float(pred[1]))
        f.missing += 1
        ny, nx = self.shape_yx
        outside = not (-0.5 * self.d_px <= pred[0] <= ny - 1 + 0.5 * self.d_px
                       and -0.5 * self.d_px <= pred[1] <= nx - 1 + 0.5 * self.d_px)
        if outside or f.missing > 4 * self.d_px:
            f.active = False

    def _unexplained(self, blobs: SliceBlobs, seen):
        """Blobs no filament claimed: a missing filament found again, a filament entering, or an extra object.

        A blob that looks like one section goes to a filament not measured in this slice (missing
        for a while, or lost), by one assignment on the distance from where that filament is
        expected (its prediction, or its last centre when lost) with a gate of 4 d: with N
        filaments known, a section nobody claims next to a filament nobody found is that filament,
        even after its prediction drifted. Else, while fewer than N are known, a new filament.
        Returns the blobs left unexplained that are larger than two sections (a clamp reaching into
        the slice, another object: reported as ``unexplained_blobs``, and left out of the residual).
        """
        spare = [b for b in range(blobs.n_blobs) if b not in seen]
        if not spare:
            return []
        # the tip of a section leaving (or entering) the image, too small to measure, is not an extra object
        if any(blobs.areas[b] >= 0.5 * self.plan.single_area_px or not self._cut_by_edge(blobs.blob(b)[0])
               for b in spare):
            self.unexplained_slices += 1
        singles = [b for b in spare if _single_like(blobs.blob(b)[0], self.d_px, self.spacing_yx)]
        centres = {b: _centroid(*blobs.blob(b)) for b in singles}
        wanting = [f for f in self.filaments if f.zs and (not f.active or f.missing > 0)]
        claimed = {}
        if singles and wanting:
            gate = 4.0 * self.d_px
            cost = np.array([[math.hypot(f.last[1] - centres[b][0], f.last[2] - centres[b][1]) for b in singles]
                             for f in wanting])
            for i, j in zip(*linear_sum_assignment(np.where(cost <= gate, cost, 1e6))):
                if cost[i, j] <= gate:
                    claimed[singles[j]] = wanting[i]
        for b in spare:
            coords, weights = blobs.blob(b)
            fid = -1
            if b in claimed:
                f = claimed[b]
                f.active = True
                f.add(blobs.z, *centres[b], _measured_metric(coords, self.spacing_yx))
                fid = f.id
            elif b in centres and len(self.filaments) < self.n_target:
                fid = self.new_filament(coords, weights, blobs.z).id
            self.rows.append(_cell_row(blobs.z, coords, weights, self.spacing_yx, b, int(fid >= 0),
                                       len(coords), fid))
        return [b for b in spare if b not in claimed and b not in centres and
                blobs.areas[b] > 2.0 * self.plan.single_area_px]

    def new_filament(self, coords, weights, z) -> _Filament:
        f = _Filament(id=len(self.filaments))
        f.add(z, *_centroid(coords, weights), _measured_metric(coords, self.spacing_yx))
        self.filaments.append(f)
        return f
