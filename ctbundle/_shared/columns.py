"""Every table ctbundle writes, with its columns in order, in one place.

Positions are in voxels (``z, y, x``; z the slice index); physical quantities carry their unit in the
name (``r_mm``, ``phi_deg``). What each column means is written once, in the README's "Output files";
the modules that fill a table take its columns from here, and :data:`TABLES` maps each file to them.
"""

__all__ = ["CROSS_SECTION_COLUMNS", "TRACK_COLUMNS", "TRACK_SECTION_COLUMNS", "ANALYZE_TRACK_COLUMNS",
           "QUALITY_COLUMNS", "SLICE_COLUMNS", "SLICE_MEASURED", "FILAMENT_COLUMNS", "PROFILE_COLUMNS",
           "CONTACT_COLUMNS", "MIGRATION_COLUMNS", "SILHOUETTE_COLUMNS", "SERIES_COLUMNS", "SIMULATION_COLUMNS",
           "SIMULATED_NODE_COLUMNS", "TABLES"]

# cross_sections.csv: one row per measured section (track, analyze)
CROSS_SECTION_COLUMNS = ["z", "y", "x", "area", "intensity_area", "major", "minor", "orientation", "tilt_deg",
                         "tilt_direction_deg", "blob", "blob_filaments", "blob_area", "filament",
                         "centreline_shift_px"]
# tracks.csv: one row per filament and slice from its first to its last detection (track) ...
TRACK_COLUMNS = ["filament", "z", "y", "x", "interpolated"]
TRACK_SECTION_COLUMNS = TRACK_COLUMNS + ["area", "major", "minor", "tilt_deg"]  # where it was measured
# ... and, after analyze, where each lies against the twist axis
ANALYZE_TRACK_COLUMNS = TRACK_SECTION_COLUMNS + ["residual", "s_mm", "r_mm", "phi_deg", "region"]
# quality.csv: one row per filament
QUALITY_COLUMNS = ["filament", "z_first", "z_last", "n_slices", "n_detected", "fraction_detected", "longest_gap",
                   "largest_jump_px", "end_low", "end_high", "n_expected", "coverage", "residual_median",
                   "residual_max"]
# slices.csv: one row per tracked slice, how well the tracked sections explain it
SLICE_COLUMNS = ["z", "n_sections", "n_pixels", "residual", "unexplained", "unsupported", "blank", "poor_fit"]
# the columns the slice loop measures (blank and poor_fit are judged after it)
SLICE_MEASURED = SLICE_COLUMNS[:6]
# filaments.csv: one row per filament (analyze)
# (each ``<name>_err`` column is one standard deviation of the value before it, in its unit:
# ctbundle.measure._uncertainty)
FILAMENT_COLUMNS = ["filament", "r_mm", "r_err_mm", "phi_deg", "phi_err_deg", "phi_ellipse_deg", "alpha_deg",
                    "alpha_err_deg", "alpha_low_deg", "alpha_low_err_deg", "alpha_high_deg", "alpha_high_err_deg",
                    "mean_position", "mean_position_err", "rms_deviation", "rms_deviation_err", "intensity_per_mm",
                    "intensity_err_per_mm", "frequency_per_mm", "frequency_err_per_mm", "r_core_mm",
                    "r_entry_mm", "eq2_residual_deg", "phi_predicted_deg", "alpha_predicted_deg",
                    # each fan-out (low and high end): the straight line's inclination, the mean curvature, the
                    # region used along the axis, why it has no alpha, whether it was left out as an outlier
                    "alpha_low_line_deg", "alpha_high_line_deg", "fanout_low_curvature_per_mm",
                    "fanout_high_curvature_per_mm", "fanout_low_s_start_mm", "fanout_low_s_end_mm",
                    "fanout_high_s_start_mm", "fanout_high_s_end_mm", "alpha_low_reason", "alpha_high_reason",
                    "alpha_low_outlier", "alpha_high_outlier"]
MIGRATION_COLUMNS = ["filament", "mean_position", "rms_deviation", "intensity_per_mm", "frequency_per_mm"]
# profiles.csv: one row per slice (analyze)
PROFILE_COLUMNS = ["z", "s_mm", "n", "R_g_mm", "R_min_mm", "R_max_mm", "contacts", "region"]
# contacts.csv: one row per touching pair and slice (analyze)
CONTACT_COLUMNS = ["z", "filament_a", "filament_b", "distance_mm"]
# silhouette.csv: one row per image row of a radiogram
SILHOUETTE_COLUMNS = ["z", "left_px", "right_px", "centre_px", "half_width_mm", "left_cut", "right_cut",
                      "model_left_px", "model_right_px"]
# series.csv: one row per scan of a series
SERIES_COLUMNS = ["label", "source", "n", "theta_deg", "status", "error", "seconds", "regime", "tilt_deg",
                  "tilt_err_deg", "L_B_mm", "L_B_err_mm", "L_mm", "waist_mm", "waist_err_mm", "theta_waist_deg",
                  "R_g_mm", "R_g_err_mm", "R_min_mm", "R_min_err_mm", "R_max_mm", "R_max_err_mm", "R_B_mm",
                  "diameter_mm", "omega_rad_per_mm", "omega_err_rad_per_mm",
                  "omega_se_rad_per_mm", "omega_predicted_rad_per_mm", "alpha_f_deg", "alpha_f_err_deg",
                  "alpha_f_spread_deg",
                  "phi_mean_deg", "phi_mean_err_deg", "phi_min_deg", "phi_max_deg", "contacts_per_section",
                  "contacts_err_per_section", "contact_slices",
                  "migration_mean_position", "migration_mean_position_err", "migration_rms_deviation",
                  "migration_rms_deviation_err", "migration_intensity_per_mm", "migration_intensity_err_per_mm",
                  "packing_state", "inner_filaments", "flags", "path"]

# simulation.csv: one row per twist angle of a simulation (ctbundle simulate); lengths in mm, torques in N mm,
# energies in mJ, the residuals of the state at rest in N and J
SIMULATION_COLUMNS = ["theta_deg", "equilibrium", "torque_Nmm", "torque_sliding_Nmm", "L_mm", "L_B_mm",
                      "contact_length_mm", "R_B_mm", "R_g_mm", "R_min_mm", "R_max_mm", "contacts", "contact_pairs",
                      "min_gap_mm", "spline_gap_mm", "turns_back", "diameter_mm",
                      "E_stretch_mJ", "E_bend_mJ", "E_twist_mJ", "kinetic_J", "residual_force_N",
                      "clamp_residual_N", "steps", "wall_s"]
# centrelines/theta_<deg>.csv: one row per rod and node of a simulated state, in mm in the apparatus' frame
SIMULATED_NODE_COLUMNS = ["filament", "node", "z_mm", "y_mm", "x_mm", "diameter_mm", "r_mm", "s_mm"]

# each file and its columns (track's tracks.csv has TRACK_SECTION_COLUMNS + residual; analyze's adds the rest)
TABLES = {
    "cross_sections.csv": CROSS_SECTION_COLUMNS,
    "tracks.csv": ANALYZE_TRACK_COLUMNS,
    "quality.csv": QUALITY_COLUMNS,
    "slices.csv": SLICE_COLUMNS,
    "filaments.csv": FILAMENT_COLUMNS,
    "profiles.csv": PROFILE_COLUMNS,
    "contacts.csv": CONTACT_COLUMNS,
    "silhouette.csv": SILHOUETTE_COLUMNS,
    "series.csv": SERIES_COLUMNS,
    "simulation.csv": SIMULATION_COLUMNS,
    "centrelines/theta_<deg>.csv": SIMULATED_NODE_COLUMNS,
}
