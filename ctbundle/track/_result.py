"""TrackingResult: the cross-sections, tracks and quality tables of one tracked volume."""

from __future__ import annotations

from dataclasses import dataclass, field

import pandas as pd

from .._shared.columns import SLICE_COLUMNS
from ..segment import SegmentationPlan

@dataclass(frozen=True)
class TrackingResult:
    """Cross-sections and tracks of one volume (voxel units).

    cross_sections : one row per measured section: ``z, y, x`` (where the filament's centreline
        crosses the slice: the section's intensity-weighted centroid, or the centre of its fitted
        model in a merged blob, moved by ``centreline_shift_px`` where the centreline curves, see
        :func:`~ctbundle.track._sections._centreline_correction`), ``area`` (pixels),
        ``intensity_area`` (sum of occupancy weights, the partial-volume area), ``major, minor,
        orientation`` (ellipse
        by regionprops' definitions), ``tilt_deg`` = arccos(minor/major) and
        ``tilt_direction_deg``, ``blob`` (label of the connected blob in its
        slice), ``blob_filaments`` (how many filaments that blob held),
        ``blob_area``, ``filament`` (-1 for a blob no filament explains), ``centreline_shift_px``.
    tracks : one row per filament and slice from its first to its last detection:
        ``filament, z, y, x, interpolated`` and the section's ``area, major,
        minor, tilt_deg`` where it was measured.
    quality : one row per filament: ``z_first, z_last, n_slices, n_detected,
        fraction_detected`` (of its own slices), ``longest_gap, largest_jump_px``
        (largest in-plane step between neighbouring slices), ``end_low, end_high``
        (why the track ends: ``volume``, ``clamp``, ``left_field_of_view`` or
        ``lost``), ``n_expected`` (slices where it must exist: out to the tracked
        range where an end is ``lost``) and ``coverage = n_detected / n_expected``.
    start_slice : where tracking started; ``excluded`` : ranges of slices left
        out (clamps), as (first, last) inclusive; ``blank`` : ranges of slices that
        hold nothing (constant, or no section where filaments are tracked on both
        sides: a dropout, a reconstruction's padded ends), passed over; the tracks
        hold no row there.
    slices : one row per tracked slice: ``z, n_sections`` (filaments modelled there),
        ``n_pixels`` (blob and halo pixels compared), ``residual`` (RMS of the data less the
        model of the tracked sections, in units of the noise: about 1 where the sections explain
        the slice), ``unexplained`` (how many sections' worth of filament pixels no tracked
        section covers), ``unsupported`` (tracked sections with less than half their area on
        filament), ``poor_fit`` (the slice counts towards the flag ``model_residual``).
        ``tracks`` carries the residual per filament and slice (``residual``, over the pixels its
        section dominates) and ``quality`` its median and maximum.
    worst_slice : the slice with the largest residual, as compared: ``z``, ``yx`` (pixels, (P, 2)),
        ``data`` and ``model`` (occupancies at those pixels) and ``noise`` (occupancy units); None
        when nothing was compared.
    scan_kind : what the volume shows, recognised from the data: ``"whole sample"`` (the filaments'
        ends in view: fan-outs, clamps), ``"cropped"`` (tracks leave through the image's sides),
        ``"region of interest"`` (no slice near the ends shows the filaments apart and the bundle
        turns as one pattern: a scan of its middle), or ``"dense packing"`` (the packing tracker's).
    mode : ``"bundle"`` (n filaments followed from clamp to clamp) or ``"packing"`` (the fibres of a
        dense packing detected and linked, :mod:`ctbundle.track`).
    uncertain_identities : ``(filament, filament, z_first, z_last)`` of every run of slices where two tracks'
        identities rest on the motion's prediction (the runs the flag ``identities_uncertain`` names: long
        parallel sections merged side by side, or centres closer than the fit allows); the measurement's
        error bars count them (:mod:`ctbundle.measure._uncertainty`).
    """

    cross_sections: pd.DataFrame
    tracks: pd.DataFrame
    quality: pd.DataFrame
    n_filaments: int
    start_slice: int
    excluded: tuple[tuple[int, int], ...]
    plan: SegmentationPlan
    blank: tuple[tuple[int, int], ...] = ()
    warnings: tuple[str, ...] = ()
    flags: tuple[str, ...] = ()
    slices: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=SLICE_COLUMNS))
    worst_slice: dict | None = None
    mode: str = "bundle"
    uncertain_identities: tuple[tuple[int, int, int, int], ...] = ()
    scan_kind: str = "whole sample"

    def describe(self, source: str = "the volume", n_slices: int | None = None,
                 elapsed_s: float | None = None) -> list[tuple[str, str]]:
        """The run as (label, text) lines: what was tracked, from where, how completely, how well the
        tracked sections explain the slices, and the tracks lost; the command line prints them.
        ``source``, ``n_slices`` and ``elapsed_s`` name the volume, its size and the time taken."""
        q = self.quality
        size = f" in {n_slices} slices" if n_slices is not None else ""
        took = f"{elapsed_s:.1f} s" if elapsed_s is not None else ""
        if self.mode == "packing":
            how = "; ".join(part for part in (took, "detected along the fibres and linked") if part)
            lines = [("tracked", f"{len(q)} fibres of a dense packing{size} of {source} ({how})"),
                     ("packing", f"threshold {self.plan.threshold:.4g} (along the fibres); "
                                 f"diameter {self.plan.diameter_px:.2f} px")]
        else:
            lines = [("tracked", f"{len(q)} filaments{size} of {source}" + (f" ({took})" if took else "")),
                     ("scan", self.scan_kind),
                     ("start slice", f"{self.start_slice}; threshold {self.plan.threshold:.4g}; "
                                     f"diameter {self.plan.diameter_px:.2f} px")]
        lines += [("left out", f"slices {z0}-{z1} (clamp)") for z0, z1 in self.excluded]
        lines += [("left out", f"slices {z0}-{z1} (blank: nothing measured)" if z1 > z0 else
                   f"slice {z0} (blank: nothing measured)") for z0, z1 in self.blank]
        if len(q):
            missing = max(0, (self.n_filaments - len(q))) * int(q.n_expected.max())
            things = "fibres" if self.mode == "packing" else "filaments"
            lines.append(("detected", f"{100 * q.n_detected.sum() / max(q.n_expected.sum() + missing, 1):.1f}% of "
                                      f"the slices where the {self.n_filaments} {things} must be (worst "
                                      f"{things[:-1]} {100 * q.coverage.min():.1f}%), longest gap "
                                      f"{q.longest_gap.max()} slices, largest jump {q.largest_jump_px.max():.2f} px"))
            sl = self.slices
            if len(sl):
                lines.append(("model fit", f"residual {sl.residual.median():.2f} noise deviations (median over "
                                           f"slices, worst {sl.residual.max():.2f}); {int(sl.poor_fit.sum())} "
                                           f"slices not explained by the tracks"))
            ends = q[(q.end_low == "lost") | (q.end_high == "lost")]
            if len(ends):
                lines.append(("lost", f"{len(ends)} track(s) end inside the image: " + ", ".join(
                    f"{int(r.filament)} ({int(r.z_first)}-{int(r.z_last)})" for r in ends.itertuples())))
        return lines
