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


def pytest_collection_modifyitems(config, items):
    """One worker per test file (their module fixtures run once), but the adversarial table's cases spread over
    every worker (pytest-xdist's ``--dist loadgroup``): that file alone is a third of the suite."""
    for item in items:
        if item.path.name != "test_bad_input.py":
            item.add_marker(pytest.mark.xdist_group(item.path.stem))
