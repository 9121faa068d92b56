"""A real napari viewer on the n = 16 results: the layers added, the 3D view drawn, the dock widget
running `track` in its worker thread. Needs napari with a Qt binding and a display: pytest-xvfb starts
a virtual X server when Xvfb is installed (Debian: xvfb and the libxcb libraries, see .ci/run); Qt's
offscreen platform has no OpenGL context for vispy."""

import os

import pytest

napari = pytest.importorskip("napari")
pytest.importorskip("qtpy")
if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
    pytest.skip("no display (install Xvfb and pytest-xvfb, or run under xvfb-run)", allow_module_level=True)

from ctbundle.cli import main  # noqa: E402
from ctbundle.napari import TrackWidget, open_viewer  # noqa: E402

from common import SAMPLES



@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = tmp_path_factory.mktemp("napari") / "res"
    assert main(["analyze", str(SAMPLES / "n16_theta720.tif"), "--filaments", "16", "--out", str(out),
                 "--no-render", "--labels"]) == 0
    return out


def test_the_viewer_shows_the_results_in_3d(results, tmp_path):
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


def test_the_dock_widget_tracks_the_open_volume(qtbot, tmp_path):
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
