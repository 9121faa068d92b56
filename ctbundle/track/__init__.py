"""Track every filament through z: one loop that splits merged blobs with what tracking knows.

Inside a tight bundle there is often no intensity valley between touching
filaments and a merged blob's distance transform has one maximum for several
filaments, so detecting centres from scratch in each slice fails. ctbundle uses
the positions predicted from the slices already tracked as markers instead:

1. **Start** (:mod:`~ctbundle.track._start`) in the cleanest slice near an end of the volume, where every blob
   is one isolated oblique section (or, failing that, the slice with the fewest
   merged blobs, split by area and k-means, and flagged).
2. **Predict** (:mod:`~ctbundle.track._tracker`) each filament's centre in the next slice by straight-line fits
   over its last ten centres, of radius and azimuth about the bundle's centre
   (inside the bundle every filament turns about the axis at nearly one rate)
   or of x and y (a fan-out), whichever fits better; where neither fits (a
   fan-out bending into the helix) only the last four; a filament without
   history turns with the median rate of the others (the common rotation).
3. **Assign** (:mod:`~ctbundle.track._tracker`) predicted filaments to the slice's blobs by one global
   assignment (``scipy.optimize.linear_sum_assignment``) whose cost is the
   distance from a prediction to a blob, with as many slots per blob as its
   area holds sections plus penalised spare slots, half as many again (a
   dense bundle packs its sections tighter than their expected areas).
4. **Measure** (:mod:`~ctbundle.track._sections`) an isolated blob by its intensity-weighted centroid. Split a
   blob that holds several filaments by Lloyd iterations of an elliptical
   Voronoi partition of its pixels, started from the predictions, each
   filament's metric being the oblique section its motion implies (semi-minor
   d/2, semi-major (d/2)/cos(tilt) along the direction of motion); then refine
   the centres, and the sections' shapes, by fitting the blurred union of those
   sections to the pixel occupancies of the blob and of its halo below the
   threshold (:func:`~ctbundle.track._sections._fit_union`). Each section is the cut of a tube about a
   locally parabolic centreline, so a helical filament's section is curved along
   the circle it turns on (the curvature comes from the turning rate of step 2);
   fitted centres are kept 0.7 d apart. That fit stays exact where long oblique
   sections overlap (a partition is biased there by pixels, up to 3 pixels in
   the fan-outs), and it corrects the shape the motion implies where a filament
   bends, which a fit of the last slices' motion gives late.
5. **Gap closing** (:mod:`~ctbundle.track._quality`): a filament that is missed (no blob, or a cell too small or
   too far from its prediction) keeps its prediction and is bridged by linear
   interpolation between its detections, flagged ``interpolated``. A blob no
   filament claimed that looks like one section goes to a filament not found in
   that slice (:meth:`~ctbundle.track._tracker._Tracker._unexplained`), so a filament whose prediction
   drifted is found again.
6. **Ambiguous stretches** (:mod:`~ctbundle.track._repair`): pairs of long, nearly parallel sections merged side
   by side (:func:`~ctbundle.track._repair._parallel_pairs`) are flagged ``identities_uncertain``
   and, after the loop, checked against the straight fan-outs beyond them; an
   exchange of the two identities there is undone (:func:`~ctbundle.track._repair._repair_swaps`). Tracks
   whose detected centres come closer than the fit allows (:func:`~ctbundle.track._repair._crowded_runs`)
   raise the same flag.
7. **Centreline** (:mod:`~ctbundle.track._sections`): a curved filament's section is off-centre
   (up to 2.6 px on a sharply bending fan-out), so every centre is moved onto the centreline by
   the curvature its measurement did not assume, taken from the track
   (:func:`~ctbundle.track._sections._centreline_correction`).
8. **Say when unsure** (:mod:`~ctbundle.track._quality`): every slice is compared with the model of its tracked
   sections (:meth:`~ctbundle.track._tracker._Tracker._residual`: ``slices``, flag ``model_residual``),
   and each track's ends are classified (:func:`~ctbundle.track._quality.track_ends`: ``volume``,
   ``clamp``, ``left_field_of_view`` or ``lost``), its detections counted over
   every slice where it must be (flags ``filaments_lost``, ``tracks_incomplete``).

A dense packing of many fibres (a composite's ply, a crop inside a packing) is another scene,
tracked by :mod:`ctbundle.track` (detection along the fibres, then linking); :func:`track_volume`
hands a volume to it where its ``mode`` says so (see there).

The loop runs from the start slice to both ends; slices that show clamps (a
blob far larger than any bundle section) end the pass and are reported. The
per-slice segmentation it consumes is computed in parallel
(:func:`ctbundle.segment.iter_segmented`); the loop itself is sequential, so
the result does not depend on the number of workers. :func:`track_volume`
(:mod:`~ctbundle.track._volume`) checks its inputs, runs these stages in order and packages the
:class:`TrackingResult` (:mod:`~ctbundle.track._result`).
"""


from .._shared.columns import CROSS_SECTION_COLUMNS, TRACK_COLUMNS
from ._packing import detect_centres, fibre_direction, link_centres, plan_packing, track_packing
from ._result import TrackingResult
from ._volume import MIN_SLICES, track_volume

__all__ = ["TrackingResult", "track_volume", "CROSS_SECTION_COLUMNS", "TRACK_COLUMNS", "MIN_SLICES", "track_packing",
           "plan_packing", "detect_centres", "link_centres", "fibre_direction"]
