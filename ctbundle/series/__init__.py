"""Series of scans over theta and n (the paper's sweep figures), in parallel on Dask, resumable."""

from ._batch import (
    read_manifest,
    run_series,
    series_table,
    draw_series,
    packing_state,
    contact_from_series,
    SERIES_COLUMNS,
    REQUIRED,
    OPTIONAL,
    RESULT_FILE,
    RESERVED,
    ManifestError,
)
from ._figures import FIGURES, DRAW, draw_all

__all__ = ["read_manifest", "run_series", "series_table", "draw_series", "packing_state", "contact_from_series",
           "SERIES_COLUMNS", "FIGURES", "DRAW", "draw_all", "REQUIRED", "OPTIONAL", "RESULT_FILE", "RESERVED",
           "ManifestError"]
