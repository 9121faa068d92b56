"""Synthetic CT volumes with exact truth: the paper's geometry, tight tubes, simulated states of the apparatus,
fibre packings, side views and series; the scanner model they share; what keeps filaments apart."""

from ._geometry import (
    hyperboloid_length,
    contact_angle,
    ring_radius,
    compact_packing,
    BundleGeometry,
    resolve_geometry,
    sample_centrelines,
    separate_fanouts,
    Centrelines,
    min_separation,
    bend_fanouts,
)
from ._packing import PackingPhantomParams, make_packing_phantom
from ._paper import (
    PhantomParams,
    PhantomTruth,
    make_phantom,
    benchmark_params,
    REGION_NAMES,
    tilt_rotation,
    MAX_PHANTOM_VOXELS,
)
from ._radiograms import phantom_radiogram, straight_filament_radiogram
from ._series import SERIES_SCANS, make_phantom_series
from ._scanner import (
    draw_tubes,
    blur,
    cup,
    drift_levels,
    ring_image,
    add_noise_and_rings,
    simulate_acquisition,
    quantise,
    scan_uint16,
)
from ._separation import helix_distance, helix_gaps, push_apart_helices, bend, relax_fanouts, closest_surfaces
from ._tube import TubePhantomParams, TubeTruth, make_tube_phantom, tight_packing
from ._simulated import SimulatedPhantomParams, SimulatedTruth, make_simulated_phantom

__all__ = ["hyperboloid_length", "contact_angle", "ring_radius", "compact_packing", "BundleGeometry",
           "resolve_geometry", "sample_centrelines", "separate_fanouts", "Centrelines", "min_separation",
           "PackingPhantomParams", "make_packing_phantom", "PhantomParams", "PhantomTruth", "make_phantom",
           "benchmark_params", "REGION_NAMES", "helix_distance", "helix_gaps", "push_apart_helices", "bend",
           "relax_fanouts", "closest_surfaces", "TubePhantomParams", "TubeTruth", "make_tube_phantom",
           "tight_packing", "draw_tubes", "blur", "cup", "drift_levels", "ring_image", "add_noise_and_rings",
           "simulate_acquisition", "quantise", "scan_uint16", "phantom_radiogram", "straight_filament_radiogram",
           "SERIES_SCANS", "make_phantom_series", "bend_fanouts", "tilt_rotation", "MAX_PHANTOM_VOXELS",
           "SimulatedPhantomParams", "SimulatedTruth", "make_simulated_phantom"]
