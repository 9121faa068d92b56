"""Renderings, meshes, centrelines, figures and the report, in the real headless renderer."""

import json
from html.parser import HTMLParser

import numpy as np
import pytest
import trimesh
from PIL import Image

from ctbundle.report import _render as render
from ctbundle.analyze import analyze_volume, write_results
from ctbundle.cli import main
from ctbundle.phantoms import make_phantom
from ctbundle.report import render_results

from common import quiet


@pytest.fixture(scope="module")
def analysed(tmp_path_factory):
    """A small 4-filament phantom, analysed and written like ctbundle analyze does."""
    volume, truth = quiet(make_phantom, n_filaments=4, theta_deg=540.0, voxel_size_mm=0.3, fov_mm=(-20.0, 20.0),
                          length_mm=70.0, cnr=8.0, rng=5)
    result = quiet(analyze_volume, volume, truth.voxel_size_mm, n_filaments=4, diameter_mm=2.5)
    out = tmp_path_factory.mktemp("analysis") / "res"
    write_results(result, out, run={"volume": "phantom", "options": {"filaments": 4}})
    return out, volume, truth, result


def _helix(n=200, radius=3.0, pitch=10.0, turns=2.0):
    t = np.linspace(0, 2 * np.pi * turns, n)
    return np.column_stack([radius * np.cos(t), radius * np.sin(t), pitch * t / (2 * np.pi)])


def test_tube_is_watertight_with_the_volume_of_a_cylinder():
    pts = _helix()
    mesh = render.tube_mesh(pts, 0.5, n_sides=24)
    assert mesh.is_watertight and mesh.is_winding_consistent
    length = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    # a 24-gon has 98.9% of the circle's area
    assert mesh.volume == pytest.approx(np.pi * 0.25 * length * 0.989, rel=0.01)
    np.testing.assert_allclose(mesh.bounds[0][:2], pts.min(axis=0)[:2] - 0.5, atol=0.05)
    # the end caps are perpendicular to the inclined path: they reach below its first point, by at most r
    assert -0.5 <= mesh.bounds[0][2] < 0.0
    with pytest.raises(ValueError, match="two points"):
        render.tube_mesh(pts[:1], 0.5)


@pytest.mark.parametrize("fmt", render.MESH_FORMATS)
def test_filament_meshes_reload_watertight_with_the_right_bounds(analysed, tmp_path, fmt):
    out, _, truth, result = analysed
    tracks = result.bundle.tracks
    meshes = render.filament_meshes(tracks, truth.voxel_size_mm, 2.5)
    assert len(meshes) == 4 and all(m.is_watertight and m.volume > 0 for m in meshes)
    path = render.export_mesh(meshes, tmp_path / f"f.{fmt}")
    back = trimesh.load(path, force="mesh")
    if fmt != "stl":   # STL stores loose triangles; trimesh merges their vertices on load
        assert len(back.faces) == sum(len(m.faces) for m in meshes)
    assert back.is_watertight and back.volume > 0
    assert back.volume == pytest.approx(sum(m.volume for m in meshes), rel=1e-3)
    dz, dy, dx = truth.voxel_size_mm
    centres = np.column_stack([tracks.x * dx, tracks.y * dy, tracks.z * dz])
    # the tubes reach a radius beyond the centres in the plane, and end at the first and last centres
    np.testing.assert_allclose(back.bounds[0][:2], centres.min(axis=0)[:2] - 1.25, atol=0.5)
    np.testing.assert_allclose(back.bounds[1][:2], centres.max(axis=0)[:2] + 1.25, atol=0.5)
    assert back.bounds[0][2] >= centres[:, 2].min() - 1.3 and back.bounds[1][2] <= centres[:, 2].max() + 1.3


def test_segmented_surface_is_closed_outward_and_holds_the_segmented_volume(analysed):
    out, volume, truth, result = analysed
    threshold = result.tracking.plan.threshold
    mesh = render.surface_mesh(volume, threshold, truth.voxel_size_mm, step=1)
    assert mesh.is_watertight and mesh.volume > 0
    voxels = (np.asarray(volume) >= threshold).sum() * np.prod(truth.voxel_size_mm)
    assert mesh.volume == pytest.approx(voxels, rel=0.1)
    # within the volume's extent in (x, y, z) mm, and half a voxel beyond where filaments leave it
    voxel = np.array(truth.voxel_size_mm[::-1])
    last = (np.array(volume.shape[::-1]) - 1) * voxel
    assert np.all(mesh.bounds[0] >= -voxel) and np.all(mesh.bounds[1] <= last + voxel)
    with pytest.raises(ValueError, match="no voxel"):
        render.surface_mesh(np.zeros((4, 5, 6)), 1.0, (1, 1, 1))


def test_centrelines_vtp_reads_back_through_vtk(analysed, tmp_path):
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    _, _, truth, result = analysed
    tracks = result.bundle.tracks
    poly = render.centrelines(tracks, truth.voxel_size_mm)
    path = tmp_path / "c.vtp"
    poly.save(str(path))
    reader = vtk.vtkXMLPolyDataReader()
    reader.SetFileName(str(path))
    reader.Update()
    data = reader.GetOutput()
    assert data.GetNumberOfPoints() == len(tracks) and data.GetNumberOfLines() == 4
    pd_ = data.GetPointData()
    for name in ("filament", "r_mm", "phi_deg", "interpolated"):
        assert pd_.GetArray(name) is not None, name
    order = tracks.sort_values(["filament", "z"])
    np.testing.assert_allclose(vtk_to_numpy(pd_.GetArray("phi_deg")), order.phi_deg, rtol=1e-6)
    np.testing.assert_array_equal(vtk_to_numpy(pd_.GetArray("filament")), order.filament)


def _image_stats(path):
    img = np.asarray(Image.open(path).convert("RGB")).astype(int)
    chroma = img.max(axis=2) - img.min(axis=2)
    return img, chroma


@pytest.mark.parametrize("color_by", ["phi", "r", "filament"])
def test_rendering_has_the_size_and_the_filament_colours(analysed, tmp_path, color_by):
    _, _, truth, result = analysed
    path = render.render_tubes(result.bundle.tracks, truth.voxel_size_mm, 2.5, tmp_path / "t.png", size=(400, 300),
                               color_by=color_by)
    img, chroma = _image_stats(path)
    assert img.shape == (300, 400, 3)
    assert img.std() > 10                     # not blank, not uniform
    assert (chroma > 60).mean() > 0.02        # coloured tubes, not only a grey background


def test_slab_and_turntable(analysed, tmp_path):
    _, _, truth, result = analysed
    b = result.bundle
    path = render.render_slab(b.tracks, truth.voxel_size_mm, 2.5, b.axis_direction, tmp_path / "s.png",
                              size=(320, 320))
    img, chroma = _image_stats(path)
    assert img.shape == (320, 320, 3) and (chroma > 60).mean() > 0.02
    gif = render.turntable(b.tracks, truth.voxel_size_mm, 2.5, tmp_path / "t.gif", frames=6, size=(200, 150))
    frames = Image.open(gif)
    assert frames.n_frames == 6 and frames.size == (200, 150)
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        with pytest.raises(ValueError, match="pip install imageio-ffmpeg"):
            render.turntable(b.tracks, truth.voxel_size_mm, 2.5, tmp_path / "t.mp4")


class _Collect(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tags, self.images, self.ids, self.text = [], [], [], []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        self.tags.append(tag)
        if tag == "img":
            self.images.append(attrs.get("src", ""))
        if "id" in attrs:
            self.ids.append(attrs["id"])

    def handle_data(self, data):
        self.text.append(data)


def test_report_embeds_every_figure_and_rendering(analysed):
    out, volume, _, _ = analysed
    done = render_results(out, volume=volume, size=(400, 300), parameters={"volume": "phantom"})
    parser = _Collect()
    parser.feed((out / "report.html").read_text())
    names = list(done["figures"]) + list(done["renders"])
    assert len(done["figures"]) == 10 and {"model_fit.png", "worst_slice.png"} <= set(done["figures"])
    assert {"tubes.png", "slab.png"} <= set(done["renders"])
    assert sorted(parser.ids) == sorted(names)
    assert len(parser.images) == len(names) and all(s.startswith("data:image/png;base64,") for s in parser.images)
    text = " ".join(parser.text)
    assert "Omega_B" in text and "Filaments" in text and "model comparison" in text
    for name in done["figures"]:
        assert (out / "figures" / name).stat().st_size > 5000
    assert (out / "centrelines.vtp").exists() and (out / "meshes" / "surface.stl").exists()
    assert "table" in parser.tags and "html" in parser.tags


def test_render_command_redraws_and_refuses_what_is_not_an_analysis(analysed, tmp_path, capsys, monkeypatch):
    out, _, _, _ = analysed
    monkeypatch.delenv("DISPLAY", raising=False)
    assert main(["render", str(out), "--show"]) == 2          # no window without a display, said before any work
    assert "needs a display" in capsys.readouterr().err
    (out / "report.html").unlink(missing_ok=True)   # the report test may or may not have run first
    assert main(["render", str(out), "--no-render"]) == 0
    assert (out / "report.html").exists() and "report.html" in capsys.readouterr().out
    assert main(["analyze", str(tmp_path / "v.npy"), "--filaments", "4", "--out", str(tmp_path / "o"),
                 "--highlight", "0,7"]) == 2                 # refused before any work
    assert "numbered 0-3" in capsys.readouterr().err and not (tmp_path / "o").exists()
    assert main(["render", str(tmp_path / "none")]) == 2
    assert "not a folder" in capsys.readouterr().err
    track_only = tmp_path / "tr"
    track_only.mkdir()
    for name in ("tracks.csv", "filaments.csv", "profiles.csv"):
        (track_only / name).write_text("filament,z,y,x\n0,0,1,1\n")
    (track_only / "summary.json").write_text(json.dumps({"voxel_size_mm": [1, 1, 1]}))
    assert main(["render", str(track_only)]) == 2
    err = capsys.readouterr().err
    assert "s_mm" in err and len(err.strip().splitlines()) == 1


def test_axis_view_draws_a_chosen_set_and_refuses_unknown_filaments(analysed, tmp_path):
    from ctbundle.report import _figures as figures
    from ctbundle.report import load_results

    out, _, _, _ = analysed
    saved = load_results(out)
    path = figures.plot_axis_view(saved.tracks, saved.summary, tmp_path / "a.png", highlight=[0, 2])
    img, chroma = _image_stats(path)
    assert img.std() > 10 and (chroma > 60).any()
    with pytest.raises(ValueError, match="numbered 0-3"):
        figures.plot_axis_view(saved.tracks, saved.summary, tmp_path / "b.png", highlight=[7])
