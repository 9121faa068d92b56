"""A side view (radiogram) of a bundle: its silhouette, the hyperboloid's waist before contact, L_B and R_B after."""

from ._side_view import (
    Radiogram,
    RadiogramMeasurement,
    read_radiogram,
    write_radiogram,
    is_radiogram,
    project_volume,
    measure_radiogram,
    write_radiogram_results,
    SILHOUETTE_COLUMNS,
    HYPERBOLOID_RMS_D,
    EDGE_FRACTION,
    EDGE_NOISE,
    SMOOTH_ROWS_PX,
    ENDS_AGREE,
    RADIOGRAM_UNCERTAINTY_FLAGS,
)

__all__ = ["Radiogram", "RadiogramMeasurement", "read_radiogram", "write_radiogram", "is_radiogram", "project_volume",
           "measure_radiogram", "write_radiogram_results", "SILHOUETTE_COLUMNS", "HYPERBOLOID_RMS_D", "EDGE_FRACTION",
           "EDGE_NOISE", "SMOOTH_ROWS_PX", "ENDS_AGREE", "RADIOGRAM_UNCERTAINTY_FLAGS"]
