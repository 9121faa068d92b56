"""Radiograms (side views): reading them, the hyperboloid's waist before contact, L_B and R_B after,
on phantoms from both generators, and the command line."""

import json

import numpy as np
import pytest
import tifffile

from ctbundle.cli import main
from ctbundle.phantoms import PhantomParams, phantom_radiogram, straight_filament_radiogram
from ctbundle.radiogram import is_radiogram, measure_radiogram, project_volume, read_radiogram, write_radiogram


def _series_params(n, theta):
    """The validation series' phantoms (coarse: 0.3 mm voxels, d = 8 px)."""
    return PhantomParams(n_filaments=n, theta_deg=float(theta), voxel_size_mm=0.3, cnr=8.0, tilt_deg=1.0,
                         clamp_radius_mm=20.0, length_mm=None if theta <= 180 else 80.0)


class _SideViews(dict):
    """Voxel phantoms projected (ctbundle's generator), seeds as in the validation series, each made when a
    test first asks for it (the n = 16 ones only by the slow tests)."""

    def __missing__(self, key):
        n, theta = key
        self[key] = phantom_radiogram(_series_params(n, theta), rng=n * 10000 + theta)
        return self[key]


@pytest.fixture(scope="module")
def side_views():
    return _SideViews()


SIXTEEN = pytest.mark.slow  # n = 16 side views: several seconds each to make


def test_a_radiogram_round_trips_with_its_pixel_size(tmp_path):
    image = np.random.default_rng(0).normal(size=(40, 30)).astype(np.float32)
    path = write_radiogram(tmp_path / "side.tif", image, (0.2, 0.25))
    rad = read_radiogram(path)
    assert rad.pixel_size_mm == pytest.approx((0.2, 0.25)) and rad.pixel_size_source == "ImageJ metadata"
    np.testing.assert_array_equal(rad.data, image)
    assert is_radiogram(path)
    assert read_radiogram(path, pixel_size="0.1").pixel_size_mm == (0.1, 0.1)
    tifffile.imwrite(tmp_path / "stack.tif", np.zeros((5, 20, 20), np.uint8))
    assert not is_radiogram(tmp_path / "stack.tif")
    with pytest.raises(ValueError, match="stack.tif: has shape .*one 2D image"):
        read_radiogram(tmp_path / "stack.tif")
    np.save(tmp_path / "side.npy", image)
    with pytest.raises(ValueError, match=r"side.npy: no pixel size in the file; give pixel_size \(--pixel-size"):
        read_radiogram(tmp_path / "side.npy")
    with pytest.raises(ValueError, match="--pixel-size '-1'"):
        read_radiogram(tmp_path / "side.npy", pixel_size="-1")


def test_project_volume_gives_line_integrals():
    volume = np.zeros((4, 10, 6), np.float32)
    volume[:, 2:5, 3] = 1.0  # 3 voxels of 0.5 mm along y
    image, pixel = project_volume(volume, (1.0, 0.5, 0.25), axis=1, background=0.0)
    assert image.shape == (4, 6) and pixel == (1.0, 0.25)
    np.testing.assert_allclose(image[:, 3], 1.5)
    assert image[:, :3].max() == 0


@pytest.mark.parametrize("n, theta", [(4, 120), pytest.param(16, 60, marks=SIXTEEN)])
def test_the_hyperboloid_waist_from_a_phantom_side_view(side_views, n, theta):
    image, pixel, truth = side_views[(n, theta)]
    m = measure_radiogram(image, pixel, n_filaments=n, diameter_mm=2.5, clamp_radius_mm=20.0)
    assert m.regime == "hyperboloid" and not m.flags
    assert m.waist_mm == pytest.approx(truth["waist_mm"], rel=0.02)  # target 2 %; measured 0.1-0.7 %
    assert m.alpha_deg == pytest.approx(truth["alpha_f_deg"], abs=0.3)
    assert m.theta_deg == pytest.approx(theta, abs=2.0)
    assert m.length_mm == pytest.approx(truth["length_mm"], rel=0.02)
    assert m.tilt_deg == pytest.approx(1.0, abs=0.6)  # the phantom's tilt, partly out of the image plane


@pytest.mark.parametrize("n, theta, tilt, phase", [(3, 90, 0.0, 10.0), (7, 140, -2.0, 40.0), (12, 100, 3.0, 3.0)])
def test_the_waist_from_straight_tubes_built_a_second_way(n, theta, tilt, phase):
    """Exact line integrals through straight tubes (no voxels), other n, tilts and phases."""
    image, pixel, truth = straight_filament_radiogram(n, theta, tilt_deg=tilt, phase_deg=phase, rng=1)
    m = measure_radiogram(image, pixel, n_filaments=n, diameter_mm=2.5, clamp_radius_mm=20.0)
    assert m.regime == "hyperboloid"
    assert m.waist_mm == pytest.approx(truth["waist_mm"], rel=0.02)
    assert m.alpha_deg == pytest.approx(truth["alpha_f_deg"], abs=0.3)
    assert m.tilt_deg == pytest.approx(tilt, abs=0.3)  # from the generators, right for odd n too


def test_two_filaments_seen_from_one_side_give_no_waist():
    """Two lines symmetric about the axis show R_w cos(psi) only: NaN and a flag, not a number."""
    image, pixel, truth = straight_filament_radiogram(2, 90, phase_deg=30, rng=3)
    m = measure_radiogram(image, pixel, n_filaments=2, diameter_mm=2.5, clamp_radius_mm=20.0)
    assert m.regime == "hyperboloid" and "waist_not_measurable" in m.flags
    assert np.isnan(m.waist_mm) and np.isnan(m.theta_deg) and np.isnan(m.length_mm)


def test_a_transmission_image_gives_the_same_waist():
    image, pixel, truth = straight_filament_radiogram(5, 120, rng=2)
    bright = measure_radiogram(image, pixel, n_filaments=5, diameter_mm=2.5)
    dark = measure_radiogram(np.exp(-0.2 * image) * 1000.0, pixel, n_filaments=5, diameter_mm=2.5)
    assert bright.polarity == 1 and dark.polarity == -1
    assert dark.waist_mm == pytest.approx(bright.waist_mm, rel=0.01)


@pytest.mark.parametrize("n, theta", [(4, 720), pytest.param(16, 720, marks=SIXTEEN)])
def test_the_bundle_length_and_radius_from_a_phantom_side_view(side_views, n, theta):
    image, pixel, truth = side_views[(n, theta)]
    m = measure_radiogram(image, pixel, n_filaments=n, diameter_mm=2.5)
    assert m.regime == "bundle" and "bundle_too_short" not in m.flags
    assert m.bundle_length_mm == pytest.approx(truth["bundle_length_mm"], rel=0.05)  # measured 0.9 %, 3.5 %
    # R_B as a side view sees it: the outer filaments at their widest; a disordered n = 16 shell is not
    # always at the silhouette (measured -3 %)
    assert m.bundle_radius_mm == pytest.approx(truth["bundle_radius_mm"], rel=0.06)
    assert np.isnan(m.waist_mm)


@pytest.mark.slow
def test_a_bundle_shorter_than_its_diameter_is_flagged(side_views):
    image, pixel, truth = side_views[(16, 240)]
    m = measure_radiogram(image, pixel, n_filaments=16, diameter_mm=2.5)
    assert m.regime == "bundle" and "bundle_too_short" in m.flags
    assert m.bundle_length_mm < 2 * m.bundle_radius_mm


def test_a_blank_image_is_refused():
    noise = np.random.default_rng(0).normal(size=(60, 40)).astype(np.float32)
    with pytest.raises(ValueError, match="no filaments|both edges"):
        measure_radiogram(noise, (0.3, 0.3), n_filaments=4, diameter_mm=2.5)


def test_radiogram_command(tmp_path, side_views, capsys):
    image, pixel, truth = side_views[(4, 120)]
    path = write_radiogram(tmp_path / "n4.tif", image, pixel)
    out = tmp_path / "res"
    assert main(["radiogram", str(path), "--out", str(out), "--filaments", "4", "--diameter", "2.5",
                 "--clamp-radius", "20", "--theta", "120"]) == 0
    printed = capsys.readouterr().out
    assert "hyperboloid  waist" in printed and "theta = " in printed
    summary = json.loads((out / "radiogram.json").read_text())
    assert summary["regime"] == "hyperboloid" and summary["inputs"]["theta_deg"] == 120
    assert abs(summary["waist_mm"] / truth["waist_mm"] - 1) < 0.02
    assert (out / "radiogram.png").stat().st_size > 10000 and (out / "silhouette.csv").is_file()
    # bad input: one line, exit status 2, nothing written
    assert main(["radiogram", str(path), "--out", str(tmp_path / "bad"), "--filaments", "4",
                 "--diameter", "-1"]) == 2
    assert "--diameter -1.0: out of range; give a length in mm, 1e-6 to 1e5" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    assert main(["radiogram", str(tmp_path / "none.tif"), "--out", str(tmp_path / "bad"), "--filaments", "4",
                 "--diameter", "2.5"]) == 2
    assert "none.tif: no such radiogram file" in capsys.readouterr().err
