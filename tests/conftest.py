import os

import numpy as np
import pytest

# the command line's cases run in this process (tests/test_bad_input.py): headless plotting and rendering, as the
# child processes get them
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")


@pytest.fixture(autouse=True)
def _raise_on_floating_point_errors():
    """trackpy's habit: silent NaNs and overflows surface as errors in the tests."""
    with np.errstate(all="raise", under="ignore"):
        yield

