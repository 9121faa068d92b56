"""napari: the layers of a results folder built without any GUI, the plugin's readers and manifest,
`ctbundle view`'s refusals; and a real viewer on the same n = 16 results (the layers added, the 3D view
drawn, the dock widget running `track` in its worker thread). The real viewer needs napari with a Qt binding
and a display: pytest-xvfb starts a virtual X server when Xvfb is installed (Debian: xvfb and the libxcb
libraries, see .ci/run); Qt's offscreen platform has no OpenGL context for vispy. One module, so that both
read one analysis of the sample."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import ctbundle
from ctbundle.cli import main
from ctbundle.napari import results_layers

from common import SAMPLES

N16 = SAMPLES / "n16_theta720.tif"
gui = pytest.mark.skipif(
    not all(importlib.util.find_spec(m) for m in ("napari", "qtpy")) or
    not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")),
    reason="a real napari viewer needs napari, a Qt binding and a display (install Xvfb and pytest-xvfb, or run "
           "under xvfb-run)")


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """The n = 16 sample analysed, with labels (as `ctbundle analyze --labels` writes them)."""
    out = tmp_path_factory.mktemp("viewer") / "res"
    assert main(["analyze", str(N16), "--filaments", "16", "--out", str(out), "--no-render", "--labels"]) == 0
    return out


def _by_name(layers):
    return {kwargs["name"]: (data, kwargs, kind) for data, kwargs, kind in layers}


def test_the_layers_of_a_results_folder_match_its_tables(results):
    layers = _by_name(results_layers(results))
    assert list(layers) == ["n16_theta720.tif", "labels", "sections", "tracks"] + (
        ["flagged slices"] if "flagged slices" in layers else [])
    vol = ctbundle.read_volume(N16)
    summary = json.loads((results / "summary.json").read_text())
    scale = tuple(summary["voxel_size_mm"])
    for data, kwargs, kind in layers.values():
        assert kwargs["scale"] == pytest.approx(scale)  # every layer overlays the others in mm
    image, kw, kind = layers["n16_theta720.tif"]
    assert kind == "image" and image.shape == vol.shape and kw["contrast_limits"][0] < kw["contrast_limits"][1]
    assert np.array_equal(np.asarray(image[100]), np.asarray(vol.data[100]))  # lazily, slice by slice
    labels, _, kind = layers["labels"]
    assert kind == "labels" and labels.shape == vol.shape and labels.dtype == np.uint16
    tracks = pd.read_csv(results / "tracks.csv").sort_values(["filament", "z"], ignore_index=True)
    data, kw, kind = layers["tracks"]
    assert kind == "tracks" and data.shape == (len(tracks), 4)
    assert np.array_equal(data, tracks[["filament", "z", "y", "x"]].to_numpy(float))
    assert kw["color_by"] == "phi_deg" and kw["tail_length"] > 0
    assert np.allclose(kw["features"].phi_deg, tracks.phi_deg, equal_nan=True)
    assert _by_name(results_layers(results, color_by="r_mm"))["tracks"][1]["color_by"] == "r_mm"
    cross = pd.read_csv(results / "cross_sections.csv")
    data, kw, kind = layers["sections"]
    assert kind == "points" and np.array_equal(data, cross[["z", "y", "x"]].to_numpy(float))
    features = kw["features"]
    assert set(cross.columns) | {"residual", "poor_fit"} == set(features.columns)
    for column in cross.columns:  # the table's columns, row for row
        assert features[column].equals(cross[column]), column
    slices = pd.read_csv(results / "slices.csv").set_index("z")
    assert np.allclose(features.residual, slices.residual.loc[cross.z].to_numpy())


def test_flagged_slices_are_one_point_each():
    from ctbundle.napari import flagged_slices_layer

    slices = pd.DataFrame({"z": [3, 4, 5, 9], "residual": [1, 7, 8, 1.0], "poor_fit": [False, True, True, False]})
    data, kw, kind = flagged_slices_layer(slices, (12, 40, 50), (0.3, 0.2, 0.2))
    assert kind == "points" and data[:, 0].tolist() == [4, 5] and list(kw["features"].z) == [4, 5]
    assert flagged_slices_layer(slices.assign(poor_fit=False), (12, 40, 50), (1, 1, 1)) is None


def test_a_track_folder_gives_its_layers_too(tmp_path):
    out = tmp_path / "t"
    assert main(["track", str(SAMPLES / "n04_theta720.tif"), "--filaments", "4", "--out", str(out)]) == 0
    layers = _by_name(results_layers(out))
    assert {"n04_theta720.tif", "sections", "tracks"} <= set(layers)
    assert layers["tracks"][1]["color_by"] == "filament"  # no phi without analyze
    assert layers["tracks"][1]["scale"] == pytest.approx(ctbundle.read_volume(SAMPLES / "n04_theta720.tif")
                                                         .voxel_size_mm)


def test_the_plugin_readers_claim_only_what_they_can_read(results, tmp_path):
    from ctbundle.napari import get_results_reader, get_volume_reader

    assert get_results_reader(str(results)) is not None and get_results_reader(str(tmp_path)) is None
    layers = get_results_reader(str(results))(str(results))
    assert [kind for _, _, kind in layers][:2] == ["image", "labels"]
    (tmp_path / "notes.txt").write_text("hello")
    assert get_volume_reader(str(tmp_path / "notes.txt")) is None  # left to napari's other readers
    assert get_volume_reader(str(results)) is None
    ((data, kwargs, kind),) = get_volume_reader(str(N16))(str(N16))
    assert kind == "image" and kwargs["scale"] == pytest.approx((0.23, 0.23, 0.23)) and data.shape == (236, 161, 157)


def test_the_manifest_is_valid_and_names_functions_that_exist():
    import importlib

    npe2 = pytest.importorskip("npe2")
    manifest = npe2.PluginManifest.from_file(Path(ctbundle.__file__).parent / "napari" / "napari.yaml")
    for command in manifest.contributions.commands:
        module, name = command.python_name.split(":")
        assert callable(getattr(importlib.import_module(module), name)), command
    assert npe2.PluginManifest.from_distribution("ctbundle").name == "ctbundle"  # the entry point is installed


def _view(*argv, env=None):
    return subprocess.run([sys.executable, "-m", "ctbundle", "view", *map(str, argv)], capture_output=True, text=True,
                          timeout=120, env={**os.environ, **(env or {})})


def test_view_refuses_in_one_line(results, tmp_path):
    done = _view(tmp_path)
    assert done.returncode == 2 and "not a ctbundle results folder" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
    done = _view(results, env={"DISPLAY": "", "WAYLAND_DISPLAY": ""})
    assert done.returncode == 2 and "needs a display" in done.stderr and len(done.stderr.strip().splitlines()) == 1


def test_view_without_napari_names_the_extra(results, tmp_path):
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "napari.py").write_text("raise ImportError('No module named napari')\n")
    done = _view(results, env={"PYTHONPATH": str(fake)})
    assert done.returncode == 2 and 'pip install "ctbundle[napari]"' in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


@gui
def test_the_viewer_shows_the_results_in_3d(results, tmp_path):
    from ctbundle.napari import open_viewer

    viewer = open_viewer(results, show=True)
    try:
        assert [layer.name for layer in viewer.layers][:4] == ["n16_theta720.tif", "labels", "sections", "tracks"]
        viewer.dims.ndisplay = 3
        viewer.reset_view()
        shot = viewer.screenshot(canvas_only=True, flash=False)[..., :3]
        assert shot.std() > 10 and (shot.max(axis=2) > 40).mean() > 0.2  # drawn, not a blank canvas
        viewer.dims.ndisplay = 2
        viewer.dims.set_point(0, 100 * 0.23)  # slice 100, in mm
        flat = viewer.screenshot(canvas_only=True, flash=False)[..., :3]
        assert flat.std() > 10
    finally:
        viewer.close()


@gui
def test_the_dock_widget_tracks_the_open_volume(qtbot, tmp_path):
    import napari

    from ctbundle.napari import TrackWidget

    viewer = napari.Viewer(show=True)
    try:
        viewer.open(str(SAMPLES / "n04_theta720.tif"), plugin="ctbundle")
        widget = TrackWidget(viewer)
        qtbot.addWidget(widget)
        widget.filaments.setValue(4)
        widget.analyze.setChecked(False)
        widget.out.setText(str(tmp_path / "t"))
        widget.run()
        qtbot.waitUntil(lambda: widget.run_button.isEnabled(), timeout=120_000)
        assert widget.status.text().startswith("done"), widget.status.text()
        assert (tmp_path / "t" / "tracks.csv").is_file()
        assert {"tracks", "sections"} <= {layer.name for layer in viewer.layers}
    finally:
        viewer.close()
