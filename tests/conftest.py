import numpy as np
import pytest


@pytest.fixture(autouse=True)
def _raise_on_floating_point_errors():
    """trackpy's habit: silent NaNs and overflows surface as errors in the tests."""
    with np.errstate(all="raise", under="ignore"):
        yield
