"""Volumes that are not what ctbundle expects are named as what they are, not as a tracking failure: the
filaments darker than their surroundings, or running along x or y. The shipped n = 4 sample, changed."""

from __future__ import annotations


import numpy as np
import pytest

import ctbundle as cb
from ctbundle.segment import plan_segmentation

from common import SAMPLES

SAMPLE = SAMPLES / "n04_theta720.tif"
VOXEL = (0.23, 0.23, 0.23)


@pytest.fixture(scope="module")
def sample():
    return np.asarray(cb.read_volume(SAMPLE).data[:])


def test_inverted_contrast_is_named(sample):
    with pytest.raises(ValueError, match=r"darker than their surroundings \(inverted contrast.*Edit > Invert"):
        plan_segmentation(255 - sample, VOXEL, n_filaments=4)
    with pytest.raises(ValueError, match="inverted contrast"):  # without the count too: not taken for a packing
        cb.track_volume(255 - sample, VOXEL)


@pytest.mark.parametrize("axis, order", [("x", (2, 1, 0)), ("y", (1, 0, 2))])
def test_filaments_along_x_or_y_are_named(sample, axis, order):
    lying = np.ascontiguousarray(sample.transpose(order))
    with pytest.raises(ValueError, match=rf"the filaments run along {axis}, not z.*transpose{re_tuple(order)}"):
        cb.track_volume(lying, VOXEL, n_filaments=4)


def re_tuple(order):
    return "\\(" + ", ".join(map(str, order)) + "\\)"


def test_the_sample_as_shipped_passes_both_checks(sample):
    plan = plan_segmentation(sample, VOXEL, n_filaments=4)
    assert plan.foreground > plan.background
