"""The paper's elastogeometric model (hyperboloid, contact, torque, energy) and its comparison with a measured
bundle."""

from ._comparison import (
    ModelComparison,
    TwistRateComparison,
    TorqueEstimate,
    compare_with_model,
    MODEL_SKIPPED,
    THETA_C_FROM_MODEL,
)
from ._elastic import (
    ModelParams,
    SETUPS,
    torque_at_contact,
    prestretch,
    prestretch_neo_hookean,
    thinned_diameter,
    contact_angle_eq1,
    contact_angle,
    hyperboloid_length,
    closest_approach,
    fanout_inclination,
    fanout_inclination_bundle,
    torque_hyperboloid,
    torque_peak,
    torque_bundle,
    torque_bundle_tight,
    bundle_inclination,
    phi_bound_paper,
    phi_bound_pair,
    contact_number,
    energies,
    equilibrium_length,
    energy_torque,
    model_table,
    PAPER_BUNDLE_RADIUS_MM,
    PAPER_CONTACTS,
    helix_gap,
)

__all__ = ["ModelComparison", "TwistRateComparison", "TorqueEstimate", "compare_with_model", "MODEL_SKIPPED",
           "ModelParams", "SETUPS", "torque_at_contact", "prestretch", "prestretch_neo_hookean", "thinned_diameter",
           "contact_angle_eq1", "contact_angle", "hyperboloid_length", "closest_approach", "fanout_inclination",
           "fanout_inclination_bundle", "torque_hyperboloid", "torque_peak", "torque_bundle", "torque_bundle_tight",
           "bundle_inclination", "phi_bound_paper", "phi_bound_pair", "contact_number", "energies",
           "equilibrium_length", "energy_torque", "model_table", "THETA_C_FROM_MODEL", "PAPER_BUNDLE_RADIUS_MM",
           "PAPER_CONTACTS", "helix_gap"]
