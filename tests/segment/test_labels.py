"""Label volumes: every foreground voxel labelled by the tracked section that claims it, scored against
the phantom truth of both generators, streamed slice by slice, read back with their voxel size."""

import json

import numpy as np
import pytest

import ctbundle
from ctbundle.segment import UNEXPLAINED, iter_labels, write_labels
from ctbundle.phantoms import PhantomTruth
from ctbundle.track import track_volume
from ctbundle.validation import score_labels

from common import SAMPLES, quiet



def _labelled(volume, voxel_size_mm, n):
    result = quiet(track_volume, volume, voxel_size_mm, n_filaments=n, diameter_mm=2.5)  # its findings pinned
    return result, np.stack(list(iter_labels(volume, result.tracks, result.plan, voxel_size_mm)))


@pytest.mark.parametrize("name", ["n08_theta720", pytest.param("n16_theta720", marks=pytest.mark.slow)])
def test_labels_agree_with_the_truth_of_the_samples(name):
    path = SAMPLES / f"{name}.tif"
    vol, truth = ctbundle.read_volume(path), PhantomTruth.load(path)
    n = json.loads(path.with_suffix(".truth.json").read_text())["params"]["n_filaments"]
    _, labels = _labelled(vol.data, vol.voxel_size_mm, n)
    score = score_labels(labels, truth)
    assert score["apart"] >= 0.97           # ctbundle's target, where sections touch no other
    assert score["contact"] >= 0.90         # where they touch: the boundary between two is a fit
    assert score["unexplained"] <= 0.01 and score["background"] <= 0.01
    assert set(np.unique(labels)) <= {0, UNEXPLAINED, *range(1, n + 1)}


@pytest.mark.slow
def test_labels_agree_with_a_tube_phantom():
    """The second generator (tubes drawn by distance, drift and cupping): the same target."""
    from ctbundle.phantoms import make_tube_phantom

    volume, truth = make_tube_phantom(n_filaments=6, bundle_twist_deg=300, voxel_size_mm=0.25, cnr=6.0, drift=0.1,
                                      cupping=0.1, rng=5)
    _, labels = _labelled(volume, truth.voxel_size_mm, 6)
    score = score_labels(labels, truth)
    assert score["apart"] >= 0.97 and score["unexplained"] <= 0.01


class _OneSliceAtATime:
    """A volume that hands out single slices only, and counts them: labelling must stream."""

    def __init__(self, data):
        self.data, self.shape, self.dtype, self.reads = data, data.shape, data.dtype, 0

    def __getitem__(self, z):
        assert isinstance(z, (int, np.integer)), f"asked for {z!r}, not one slice"
        self.reads += 1
        return self.data[z]


@pytest.mark.parametrize("suffix", [".zarr", ".tif"])
def test_labels_are_streamed_and_read_back_with_their_voxel_size(tmp_path, suffix):
    vol = ctbundle.read_volume(SAMPLES / "n04_theta720.tif")
    data = np.asarray(vol.data[:])
    result, expected = _labelled(data, (0.3, 0.23, 0.23), 4)
    source = _OneSliceAtATime(data)
    path = write_labels(tmp_path / f"labels{suffix}", source, result.tracks, result.plan, (0.3, 0.23, 0.23))
    assert source.reads == data.shape[0]
    back = ctbundle.read_volume(path)
    assert back.voxel_size_mm == pytest.approx((0.3, 0.23, 0.23))
    assert back.dtype == np.uint16 and np.array_equal(np.asarray(back.data[:]), expected)


def test_the_command_line_writes_labels_beside_the_tables(tmp_path):
    from ctbundle.cli import main

    out = tmp_path / "res"
    assert main(["track", str(SAMPLES / "n04_theta720.tif"), "--filaments", "4", "--out", str(out), "--labels"]) == 0
    labels = ctbundle.read_volume(out / "labels.zarr")
    assert labels.shape == ctbundle.read_volume(SAMPLES / "n04_theta720.tif").shape
    assert set(np.unique(np.asarray(labels.data[100]))) <= {0, 1, 2, 3, 4, UNEXPLAINED}
