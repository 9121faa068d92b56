"""ctbundle: from X-ray CT volumes of twisted filament bundles to the paper's numbers.

Conventions, written once:

- Volumes are ``(z, y, x)`` arrays; z is the scanner's slice axis, close to the
  twist axis. Voxel sizes are ``(dz, dy, dx)`` in mm.
- Tables are pandas DataFrames; positions are in voxels in columns ``z, y, x``
  (z the slice index); physical quantities carry their unit in the column name
  (``r_mm``, ``phi_deg``, ``length_mm``, ``twist_rate_rad_per_mm``).
- Physics parameters use the paper's symbols (``R_0``, ``L_B``, ``theta_c``,
  ``Omega_B``) and cite the equation they implement.
- Randomness only through an ``rng`` argument (int seed or numpy Generator).
"""

__version__ = "0.1.0"

# the public surface, in the order of the work: read -> track -> measure -> compare -> write -> view;
# every name loads its module on first use, so that ``import ctbundle`` loads neither numpy's heavier
# companions (pandas, scipy) nor the stages (__init__.pyi lists the names for IDEs and type checkers)
_LAZY = {
    "Volume": "io", "read_volume": "io", "write_volume": "io",
    "PhantomParams": "phantoms", "PhantomTruth": "phantoms", "make_phantom": "phantoms",
    "track_volume": "track", "TrackingResult": "track",
    "measure_bundle": "measure", "BundleMeasurement": "measure", "BundleRegion": "measure",
    "analyze_volume": "analyze", "AnalysisResult": "analyze", "IncompleteTrackingError": "analyze",
    "IncompleteTracking": "analyze",
    "write_results": "analyze", "write_tracking": "analyze",
    "ModelParams": "model", "model_table": "model",
    "compare_with_model": "model", "ModelComparison": "model",
    "run_series": "series", "read_manifest": "series", "draw_series": "series",
    "read_radiogram": "radiogram", "measure_radiogram": "radiogram",
    "write_labels": "segment", "iter_labels": "segment",
    "load_results": "report", "render_results": "report",
    "results_layers": "napari",
    "make_tube_phantom": "phantoms",
    "simulate": "simulation", "read_simulation": "simulation",
    "TABLES": "_shared.columns", "FLAGS": "_shared.flags",
    "score_tracks": "validation", "run_validation": "validation",
}

__all__ = list(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value  # once found, an ordinary attribute
        return value
    raise AttributeError(f"module 'ctbundle' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
