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

from .io import Volume, read_volume, write_volume
from .phantom import PhantomParams, PhantomTruth, make_phantom

__all__ = ["Volume", "read_volume", "write_volume", "PhantomParams", "PhantomTruth", "make_phantom"]
__version__ = "0.1.0"
