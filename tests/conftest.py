import os

import numpy as np
import pytest
from hypothesis import settings

# hypothesis: the ``ci`` profile (the default) runs each property test's own count of examples (common.examples);
# ``--hypothesis-profile dev`` at most 3 of each, for a quick run while working
settings.register_profile("ci", deadline=None)
settings.register_profile("dev", deadline=None, max_examples=3)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

# the command line's cases run in this process (tests/cli/test_bad_input.py): headless plotting and rendering, as the
# child processes get them
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")


@pytest.fixture(autouse=True)
def _raise_on_floating_point_errors():
    """trackpy's habit: silent NaNs and overflows surface as errors in the tests."""
    with np.errstate(all="raise", under="ignore"):
        yield

