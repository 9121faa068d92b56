"""napari: the layers of a results folder (``_layers``: napari's layer-data tuples, no napari needed), the
readers, the viewer and the dock widget (``_widget``, named in ``napari.yaml``; its names load Qt, so they are
loaded on first use)."""

from ._layers import (
    TAIL_SLICES,
    flagged_slices_layer,
    is_results_folder,
    labels_layer,
    results_layers,
    sections_layer,
    tracks_layer,
    volume_layer,
)

_WIDGET = ("get_results_reader", "get_volume_reader", "open_viewer", "TrackWidget")

__all__ = ["results_layers", "volume_layer", "tracks_layer", "sections_layer", "flagged_slices_layer", "labels_layer",
           "is_results_folder", "TAIL_SLICES", *_WIDGET]


def __getattr__(name):
    if name in _WIDGET:
        from . import _widget

        return getattr(_widget, name)
    raise AttributeError(f"module 'ctbundle.napari' has no attribute {name!r}")
