"""Every flag ctbundle puts on its results, with what it means in one line.

A flag in ``summary.json``, ``tracking.json``, ``radiogram.json`` or ``series.csv`` qualifies a number
(the warnings beside it say how); the report explains each flag with the line here. A test keeps this
list complete: every flag the code raises is documented here.
"""

from __future__ import annotations

FLAGS = {
    # reading the volume and the options
    "slice_numbering_gap": "the slice files' numbers skip some: the z spacing across the gap is wrong",
    "slice_numbering_duplicate": "two slice files carry the same number: check the slice order",
    "z_spacing_assumed": "the file gives no z spacing: dz was taken equal to dx",
    "implausible_voxel_size": "the voxel size is outside what a CT scan of filaments uses: check the metadata",
    "voxel_size_doubtful": "the voxel size comes from a default resolution (72, 96, 150, 300 or 600 pixels per "
                           "inch): every length scales with the true one; give --voxel-size",
    "implausible_input": "an option's value is implausibly large for what it measures",
    # tracking
    "start_not_clean": "no slice near the ends shows every filament apart: the start splits merged sections, "
                       "so the identities there are less certain",
    "more_objects_at_start": "the start slice holds more sections than filaments: the least typical are left out",
    "fewer_filaments_at_start": "not every filament is isolated in the start slice: the others join where they "
                                "appear",
    "filament_count_uncertain": "the filament count was inferred and the slices near the ends disagree: give it",
    "filament_count_disagrees": "the count given differs from what most slices near the ends show",
    "diameter_disagrees": "the diameter given differs by more than 20% from what the fused sections' area makes "
                          "for the count given",
    "diameter_uncertain": "no isolated section gave the diameter and the fused sections' model could not confirm "
                          "it: give --diameter",
    "unexplained_blobs": "some slices hold blobs no filament explains (extra objects or specks), kept as "
                         "filament -1",
    "identities_uncertain": "two filaments' sections slid along each other or came closer than the fit allows: "
                            "their identities there rest on the motion's prediction",
    "filaments_lost": "a filament was detected in less than 95% of the slices where it must be",
    "filaments_missing": "some filaments were never found",
    "tracks_incomplete": "a track ends inside the image, away from a clamp and the volume's ends",
    "model_residual": "the tracked sections do not explain some runs of slices (see slices.csv)",
    "blank_slices": "some slices inside the tracks show nothing (a dropout: constant, or no section): passed "
                    "over, no track row there, measurements from the measured slices (see blank_slices)",
    # the bundle
    "no_bundle": "no bundle region: the filaments do not touch (the hyperboloid regime)",
    "bundle_too_short": "the filaments touch, but over less than two diameters: no bundle region, L_B is below "
                        "that",
    "bundle_cut_by_field_of_view": "the bundle reaches the end of the tracked slices: L_B is a lower bound",
    "migration_incomplete": "more than 2% of the bundle region's slices are blank: Ybar, D, I and F are those of "
                            "the measured part",
    "central_section_incomplete": "not every filament is tracked at the central cross-section",
    "poor_eq2_fit": "Omega_B of Eq. (2) has a standard error above 10% of its value",
    "fanout_outlier": "a fan-out's line misses the clamp ring the others reach: left out of alpha_f, its "
                      "spread and L",
    # error bars over half the tolerance (the 2-sigma interval wider than it; ctbundle.measure._uncertainty)
    "axis_uncertain": "the twist axis' direction is uncertain by more than half of 0.3 deg: every radius and "
                      "inclination about it carries that; or too few slices and filaments to refit it, when every "
                      "number measured about it is flagged as well",
    "radii_uncertain": "R_g, R_min or R_max is uncertain by more than 1% (half the 2% tolerance)",
    "twist_rate_uncertain": "Omega_B is uncertain by more than 1% (half the 2% tolerance)",
    "bundle_length_uncertain": "L_B is uncertain by more than 2.5% (half the 5% tolerance)",
    "alpha_uncertain": "alpha_f or a fan-out's alpha is uncertain by more than 0.5 deg (half the 1 deg tolerance): "
                       "the warnings name the fan-outs",
    "phi_uncertain": "a filament's phi is uncertain by more than 0.5 deg (half the 1 deg tolerance): the warnings "
                     "name the filaments",
    "migration_uncertain": "a filament's Ybar or D is uncertain by more than 0.01 (half the 0.02 tolerance): the "
                           "warnings name the filaments",
    # radiograms
    "noisy_edges": "the noise puts the silhouette's edges well below the filaments' peak",
    "cut_by_image_edge": "some rows of the silhouette run off the image's side and are not used",
    "waist_uncertain": "the radiogram's waist is uncertain by more than 1% (half the 2% tolerance)",
    "waist_not_measurable": "the waist cannot be told from the view angle with this few filaments",
    "at_contact": "the waist is within d/4 of where the ring closes: the filaments touch or nearly",
    "waist_at_image_end": "the waist lies at the image's end: the hyperboloid is fitted from one side",
    "waist_outside_clamps": "the waist is not inside the clamp radius",
    "no_bundle_region": "neither straight generators nor a bundle between two fan-outs explain the silhouette",
    "bundle_ends_uncertain": "L_B from the fan-outs' lines and from the silhouette's width disagree",
    "bundle_reaches_image_low": "the bundle runs to the image's low end: L_B is a lower bound",
    "bundle_reaches_image_high": "the bundle runs to the image's high end: L_B is a lower bound",
    # rendering
    "render_failed": "3D rendering failed: the report has no renderings",
}


def explain(flag: str) -> str:
    """The one-line meaning of ``flag`` (its name, if ctbundle does not know it)."""
    return FLAGS.get(flag, flag.replace("_", " "))
