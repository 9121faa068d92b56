"""The names of ``ctbundle`` (loaded on first use by ``__getattr__``), for IDEs and type checkers."""

from .io import Volume, read_volume, write_volume
from .phantom import PhantomParams, PhantomTruth, make_phantom
from .track import track_volume, TrackingResult
from .measure import measure_bundle, BundleMeasurement, BundleRegion
from .analyze import analyze_volume, AnalysisResult, IncompleteTracking, write_results, write_tracking
from .model import ModelParams, model_table
from .model_comparison import compare_with_model, ModelComparison
from .series import run_series, read_manifest, draw_series
from .radiogram import read_radiogram, measure_radiogram
from .labels import write_labels, iter_labels
from .report import load_results, render_results
from .viewer import results_layers
from .tube_phantom import make_tube_phantom
from .columns import TABLES
from .validate import score_tracks, run_validation

__version__: str
__all__: list[str]
