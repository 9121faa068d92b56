"""Measure the bundle from tracked filament paths: the paper's structural quantities.

From a tracks table (``filament, z, y, x`` in voxels, one row per filament and slice, as
:func:`ctbundle.track_volume` gives it) :func:`measure_bundle` derives, in this order, each in the
module named after it:

1. **Twist axis** (:mod:`~ctbundle.measure._axis`): the line about which every filament turns at
   one rate in a bundle, the line through the mean centres at common axial positions before
   contact; its point, direction and tilt against the scanner z axis. Every radius is the distance
   of a centre from that line and every axial position ``s_mm`` its projection on it, so a tilted
   scan measures the same as an aligned one.
2. **Bundle region** (:mod:`~ctbundle.measure._region`): where R_max(s) stays at the bundle's
   radius, its ends from where the fan-outs leave the helix; L_B between them. None before contact.
3. **Radial statistics** (:mod:`~ctbundle.measure._radial`) at the central cross-section (the
   middle of the bundle region): R_g = sqrt(mean r_i^2), R_min, R_max; and the same per slice
   (``profiles``).
4. **Inclination** phi_i (:mod:`~ctbundle.measure._inclination`) from the path's tangent, and
   independently from the cross-section's ellipse; **Eq. (2)**: Omega_B from
   tan(phi_i) = Omega_B r_i with its standard error, and with theta and theta_c the predicted
   (theta - theta_c) / L_B.
5. **Fan-outs** (:mod:`~ctbundle.measure._fanout`): each fan-out's inclination alpha_i, alpha_f
   their mean; with the clamp radius R_0 the clamp planes, L and Eq. (9).
6. **Migration** (:mod:`~ctbundle.measure._migration`, Hearle, Gupta and Merchant 1965): Ybar_i,
   D_i, I_i, F_i over the bundle region.
7. **Contacts** (:mod:`~ctbundle.measure._contacts`): the touching pairs in each slice and their
   number per cross-section (the paper had to assume n_c = 1, 4, 12, 22 for n = 2, 4, 8, 16).
8. **Error bars** (:mod:`~ctbundle.measure._uncertainty`): one standard deviation beside every number of
   1-7 (and, through :func:`combine_errors`, of a radiogram's waist and L_B), from the terms that limit it (the
   axis' jackknife carried through, the centres' noise, the tracking's residual and uncertain identities, ...),
   calibrated on phantoms; flags where one exceeds half its tolerance.

:mod:`~ctbundle.measure._bundle` checks the tracks, calls these in order and packages the
:class:`BundleMeasurement`. Units: positions in voxels (``z, y, x``), physical quantities in mm,
degrees or rad/mm, named so.
"""

from ._bundle import BundleMeasurement, bundle_axis_and_region, measure_bundle
from ._migration import migration_statistics
from ._region import BundleRegion
from ._uncertainty import TERMS as ERROR_TERMS, combine as combine_errors, too_wide

__all__ = ["BundleMeasurement", "BundleRegion", "measure_bundle", "bundle_axis_and_region", "migration_statistics",
           "ERROR_TERMS", "combine_errors", "too_wide"]
