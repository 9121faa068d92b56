"""The experiment simulated: n Cosserat rods (PyElastica) twisted between the clamps, one equilibrium per angle.

:func:`simulate` runs a quasi-static sweep and writes a folder (``simulation.csv``, each state's
centrelines, a checkpoint to go on from); :func:`read_simulation` reads it back. The mechanics are in
:mod:`ctbundle.simulation._rods`, the numbers read from a state in :mod:`ctbundle.simulation._state`, the
comparison with the paper's model in :mod:`ctbundle.simulation._compare`; a state rendered as a CT volume
is :func:`ctbundle.phantoms.make_simulated_phantom`.
"""

from ._compare import beside_model, bending_length_mm, bundle_inclinations, clamped_torque, contact_from_sweep, \
    generator_deviation, model_params
from ._state import CONTACT_GAP, SPLINE_GAP, smooth_centrelines, state_numbers, state_table
from ._sweep import (
    EQUILIBRIUM_TOLERANCES,
    SIMULATION_COLUMNS,
    Simulation,
    check_apparatus,
    read_simulation,
    simulate,
)

__all__ = ["simulate", "read_simulation", "Simulation", "SIMULATION_COLUMNS", "EQUILIBRIUM_TOLERANCES",
           "check_apparatus", "state_table", "state_numbers", "smooth_centrelines", "CONTACT_GAP", "SPLINE_GAP",
           "beside_model", "bending_length_mm",
           "bundle_inclinations", "clamped_torque", "contact_from_sweep", "generator_deviation", "model_params"]
