"""The names of ``ctbundle`` (loaded on first use by ``__getattr__``), for IDEs and type checkers."""

from .io import Volume as Volume, read_volume as read_volume, write_volume as write_volume
from .phantoms import PhantomParams as PhantomParams, PhantomTruth as PhantomTruth, make_phantom as make_phantom
from .track import track_volume as track_volume, TrackingResult as TrackingResult
from .measure import (measure_bundle as measure_bundle, BundleMeasurement as BundleMeasurement, BundleRegion as BundleRegion)
from .analyze import (analyze_volume as analyze_volume, AnalysisResult as AnalysisResult, IncompleteTrackingError as IncompleteTrackingError, IncompleteTracking as IncompleteTracking, write_results as write_results, write_tracking as write_tracking)
from .model import ModelParams as ModelParams, model_table as model_table
from .model import compare_with_model as compare_with_model, ModelComparison as ModelComparison
from .series import run_series as run_series, read_manifest as read_manifest, draw_series as draw_series
from .radiogram import read_radiogram as read_radiogram, measure_radiogram as measure_radiogram
from .segment import write_labels as write_labels, iter_labels as iter_labels
from .report import load_results as load_results, render_results as render_results
from .napari import results_layers as results_layers
from .phantoms import make_tube_phantom as make_tube_phantom
from .simulation import simulate as simulate, read_simulation as read_simulation
from ._shared.columns import TABLES as TABLES
from ._shared.flags import FLAGS as FLAGS
from .validation import score_tracks as score_tracks, run_validation as run_validation

__version__: str
__all__: list[str]
