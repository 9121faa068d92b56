"""Phantom benchmarks: the validation grid, random, tight, region-of-interest and simulated cases, scored against
truth."""

from ._benchmarks import (
    score_tracks,
    run_validation,
    grid_verdicts,
    score_labels,
    truth_sections,
    truth_section_labels,
    validation_grid,
    ValidationCase,
    TARGETS,
    BAND_TARGETS,
    PhantomCase,
    draw_case,
    random_cases,
    tight_cases,
    roi_cases,
    run_phantom_cases,
    RANDOM_RANGES,
    PACKING_TARGETS,
    PACKING_RANGES,
    draw_packing_case,
    score_packing,
    run_packing_cases,
    fibres_staying_inside,
    truth_migration,
    score_bundle,
    truth_fanout_alphas,
    bundle_cases,
    truth_torque_Nmm,
    score_model_comparison,
    run_bundle_validation,
    FAILURE_FLAGS,
    BUNDLE_TARGETS,
)

__all__ = ["score_tracks", "run_validation", "grid_verdicts", "score_labels", "truth_sections",
           "truth_section_labels", "validation_grid", "ValidationCase", "TARGETS", "BAND_TARGETS", "PhantomCase",
           "draw_case", "random_cases", "tight_cases", "roi_cases", "run_phantom_cases", "RANDOM_RANGES",
           "PACKING_TARGETS", "PACKING_RANGES", "draw_packing_case", "score_packing", "run_packing_cases",
           "fibres_staying_inside", "truth_migration", "score_bundle", "truth_fanout_alphas", "bundle_cases",
           "truth_torque_Nmm", "score_model_comparison", "run_bundle_validation", "FAILURE_FLAGS", "BUNDLE_TARGETS",
           "simulated_cases", "score_simulated", "reference_measurement", "run_simulated_validation",
           "SIMULATED_THETAS"]

from ._simulated import (  # noqa: E402
    SIMULATED_THETAS, reference_measurement, run_simulated_validation, score_simulated, simulated_cases)
