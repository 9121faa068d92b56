"""Readers round-trip every format with its voxel size; bad input gives one clear error."""

import numpy as np
import pytest
import tifffile
from hypothesis import given, settings
from hypothesis import strategies as st

from ctbundle.io import SliceStack, parse_voxel_size, read_volume, volume_percentiles, write_volume

from common import tiff_declaring_too_much


@pytest.fixture
def stack():
    rng = np.random.default_rng(3)
    return rng.integers(0, 60000, size=(6, 9, 11), dtype=np.uint16)


VS = (0.3, 0.2, 0.25)  # anisotropic on purpose: dz, dy, dx


@pytest.mark.parametrize("compression, access", [(None, "memory-mapped"), ("zlib", "lazy")])
def test_write_read_roundtrip(tmp_path, stack, compression, access):
    path = write_volume(tmp_path / "v.tif", stack, VS, compression=compression)
    vol = read_volume(path)
    assert vol.access == access
    assert vol.shape == stack.shape and vol.dtype == stack.dtype
    np.testing.assert_array_equal(np.asarray(vol.data[:]), stack)
    np.testing.assert_allclose(vol.voxel_size_mm, VS, rtol=1e-6)
    assert vol.voxel_size_source == "ImageJ metadata"
    np.testing.assert_allclose(vol.extent_mm, np.array(stack.shape) * VS)


def test_written_tiff_is_an_imagej_hyperstack(tmp_path, stack):
    path = write_volume(tmp_path / "v.tif", stack, VS, compression="zlib")
    with tifffile.TiffFile(path) as tif:
        assert tif.is_imagej
        ij = tif.imagej_metadata
        assert ij["unit"] == "mm" and ij["slices"] == stack.shape[0]
        assert ij["spacing"] == pytest.approx(VS[0])
        xres, yres = tif.pages[0].resolution
        assert 1 / xres == pytest.approx(VS[2]) and 1 / yres == pytest.approx(VS[1])


def test_write_converts_int16_losslessly_and_refuses_int64(tmp_path):
    data = np.arange(-30, 30, dtype=np.int16).reshape(3, 4, 5)
    vol = read_volume(write_volume(tmp_path / "i.tif", data, 1.0))
    assert vol.dtype == np.float32
    np.testing.assert_array_equal(np.asarray(vol.data), data)
    with pytest.raises(ValueError, match="losslessly"):
        write_volume(tmp_path / "j.tif", data.astype(np.int64), 1.0)
    assert not list(tmp_path.glob("*.tmp")), "no temporary file may be left behind"


def test_write_streams_from_a_slice_stack(tmp_path, stack):
    lazy = SliceStack(lambda k: stack[k], *stack.shape[:1], stack.shape[1:], stack.dtype)
    vol = read_volume(write_volume(tmp_path / "s.tif", lazy, VS))
    np.testing.assert_array_equal(np.asarray(vol.data), stack)


@pytest.mark.parametrize("unit, factor", [("micron", 1e-3), ("um", 1e-3), ("\\u00B5m", 1e-3), ("cm", 10.0),
                                          ("inch", 25.4), ("mm", 1.0)])
def test_imagej_units(tmp_path, stack, unit, factor):
    path = tmp_path / "u.tif"
    tifffile.imwrite(path, stack, imagej=True, resolution=(1 / 0.4, 1 / 0.5),
                     metadata={"spacing": 0.6, "unit": unit, "axes": "ZYX"})
    vol = read_volume(path)
    np.testing.assert_allclose(vol.voxel_size_mm, np.array([0.6, 0.5, 0.4]) * factor, rtol=1e-6)


@pytest.mark.parametrize("unit, per_mm", [("INCH", 1 / 25.4), ("CENTIMETER", 0.1)])
def test_resolution_tags_without_imagej(tmp_path, stack, unit, per_mm):
    path = tmp_path / "r.tif"
    pixels_per_unit = 1 / (0.05 * per_mm)  # 0.05 mm pixels
    tifffile.imwrite(path, stack, resolution=(pixels_per_unit, pixels_per_unit), resolutionunit=unit)
    with pytest.warns(UserWarning, match="no z spacing"):
        vol = read_volume(path)
    np.testing.assert_allclose(vol.voxel_size_mm, (0.05, 0.05, 0.05), rtol=1e-6)


@pytest.mark.parametrize("bigtiff", [False, True])
def test_ome_tiff_physical_size(tmp_path, stack, bigtiff):
    path = tmp_path / "o.ome.tif"
    tifffile.imwrite(path, stack, ome=True, bigtiff=bigtiff,
                     metadata={"axes": "ZYX", "PhysicalSizeX": 250.0, "PhysicalSizeY": 200.0,
                               "PhysicalSizeZ": 300000.0, "PhysicalSizeZUnit": "nm"})
    vol = read_volume(path)
    np.testing.assert_allclose(vol.voxel_size_mm, VS, rtol=1e-6)  # X, Y default unit: micrometres
    np.testing.assert_array_equal(np.asarray(vol.data[:]), stack)


def test_bigtiff_roundtrip_is_memory_mapped(tmp_path, stack):
    path = tmp_path / "b.tif"
    tifffile.imwrite(path, stack, bigtiff=True)
    vol = read_volume(path, voxel_size=0.1)
    assert vol.memmapped and vol.voxel_size_source == "argument"
    np.testing.assert_array_equal(np.asarray(vol.data), stack)


def test_argument_overrides_metadata(tmp_path, stack):
    path = write_volume(tmp_path / "v.tif", stack, VS)
    assert read_volume(path, voxel_size="0.5,0.4,0.3").voxel_size_mm == (0.5, 0.4, 0.3)
    assert read_volume(path, voxel_size=0.7).voxel_size_mm == (0.7, 0.7, 0.7)


def test_no_voxel_size_names_the_option(tmp_path, stack):
    path = tmp_path / "plain.tif"
    tifffile.imwrite(path, stack)
    with pytest.raises(ValueError, match="--voxel-size"):
        read_volume(path)


def _write_slices(folder, stack, numbers, name="slice_{}.tif"):
    folder.mkdir()
    for k, num in zip(range(stack.shape[0]), numbers):
        tifffile.imwrite(folder / name.format(num), stack[k], imagej=True, resolution=(5.0, 5.0),
                         metadata={"unit": "mm", "spacing": 0.2})


def test_slice_folder_in_natural_order(tmp_path):
    data = np.arange(12, dtype=np.uint8)[:, None, None] * np.ones((12, 4, 5), np.uint8)
    _write_slices(tmp_path / "s", data, range(1, 13))  # slice_1 ... slice_12: lexical order would put 10 after 1
    vol = read_volume(tmp_path / "s")
    assert vol.format == "tiff-stack" and vol.access == "lazy"
    np.testing.assert_array_equal(np.asarray(vol.data)[:, 0, 0], np.arange(12))
    np.testing.assert_allclose(vol.voxel_size_mm, (0.2, 0.2, 0.2))
    # a glob pattern gives the same stack
    vol2 = read_volume(str(tmp_path / "s" / "slice_*.tif"))
    np.testing.assert_array_equal(np.asarray(vol2.data), np.asarray(vol.data))
    assert vol.data[3:5].shape == (2, 4, 5) and vol.data[-1, 0, 0] == 11


def test_slice_folder_gap_warns(tmp_path, stack):
    _write_slices(tmp_path / "g", stack, [1, 2, 3, 6, 7, 8])
    with pytest.warns(UserWarning, match=r"gap in the slice numbering \(3->6; 2 slice"):
        vol = read_volume(tmp_path / "g")
    assert len(vol.warnings) == 1


def test_slice_folder_errors(tmp_path, stack):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="holds no .tif"):
        read_volume(tmp_path / "empty")
    _write_slices(tmp_path / "mixed", stack, range(6))
    tifffile.imwrite(tmp_path / "mixed" / "slice_6.tif", np.zeros((9, 12), np.uint16))
    with pytest.raises(ValueError, match=r"slice_6.tif: slice of shape \(9, 12\) differs"):
        read_volume(tmp_path / "mixed")
    with pytest.raises(ValueError, match="matches no TIFF"):
        read_volume(str(tmp_path / "nothing_*.tif"))


def test_missing_and_fake_files(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        read_volume(tmp_path / "missing.tif")
    fake = tmp_path / "fake.tif"
    fake.write_text("this is not a TIFF")
    with pytest.raises(ValueError, match=r"fake.tif: is not a readable TIFF"):
        read_volume(fake)


@pytest.mark.parametrize("compression", [None, "zlib"])
def test_truncated_tiff(tmp_path, stack, compression):
    path = write_volume(tmp_path / "t.tif", stack, VS, compression=compression)
    data = path.read_bytes()
    cut = tmp_path / "cut.tif"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(ValueError, match=r"cut.tif: (is truncated|could not be read)"):
        read_volume(cut)


@pytest.mark.parametrize("imagej", [False, True])
def test_placeholder_resolution_is_flagged_doubtful(tmp_path, stack, imagej):
    """72 pixels per inch is what programs write without a pixel size: 0.353 mm, plausible for a scan, so only
    the resolution's value tells it; every length would scale with it."""
    path = tmp_path / "dpi.tif"
    if imagej:
        tifffile.imwrite(path, stack, imagej=True, resolution=(72, 72), metadata={"unit": "inch", "spacing": 1 / 72,
                                                                                  "axes": "ZYX"})
    else:
        tifffile.imwrite(path, stack, resolution=(72, 72), resolutionunit="INCH", metadata=None,
                         photometric="minisblack")
    with pytest.warns(UserWarning, match="72 pixels per inch.*doubtful; give --voxel-size"):
        volume = read_volume(path)
    assert "voxel_size_doubtful" in volume.flags
    assert volume.voxel_size_mm[1] == pytest.approx(25.4 / 72)
    tifffile.imwrite(tmp_path / "real.tif", stack, resolution=(1 / 0.023, 1 / 0.023), resolutionunit="CENTIMETER",
                     metadata=None, photometric="minisblack")
    assert "voxel_size_doubtful" not in read_volume(tmp_path / "real.tif").flags


def test_a_tiff_declaring_more_than_it_holds_is_refused_from_its_header(tmp_path, monkeypatch):
    """Nothing is allocated: deflate cannot decode 26 bytes into 10 GB; a codec without such a bound (zstd) is
    refused where one slice would not fit in the memory the process may use (``ulimit -v`` counts)."""
    with pytest.raises(ValueError, match=r"bomb.tif: declares 4 x 100000 x 100000 pixels of uint8 .* stored bytes"):
        read_volume(tiff_declaring_too_much(tmp_path / "bomb.tif", "zlib"), voxel_size=0.1)
    import ctbundle.io._volume

    monkeypatch.setattr(ctbundle.io._volume, "memory_limit_bytes", lambda: 12_000_000_000)
    with pytest.raises(ValueError, match=r"zbomb.tif: declares slices of 100000 x 100000 pixels of uint8 \(10 GB each\)"):
        read_volume(tiff_declaring_too_much(tmp_path / "zbomb.tif", "zstd"), voxel_size=0.1)


def test_2d_and_rgb_are_refused(tmp_path):
    tifffile.imwrite(tmp_path / "flat.tif", np.zeros((10, 12), np.uint8), resolution=(1, 1), resolutionunit="CENTIMETER")
    with pytest.raises(ValueError, match="2D image"):
        read_volume(tmp_path / "flat.tif", voxel_size=1)
    tifffile.imwrite(tmp_path / "rgb.tif", np.zeros((4, 10, 12, 3), np.uint8), photometric="rgb")
    with pytest.raises(ValueError, match="RGB"):
        read_volume(tmp_path / "rgb.tif", voxel_size=1)
    np.save(tmp_path / "flat.npy", np.zeros((5, 5)))
    with pytest.raises(ValueError, match="2D image"):
        read_volume(tmp_path / "flat.npy", voxel_size=1)


def test_npy(tmp_path, stack):
    np.save(tmp_path / "v.npy", stack)
    vol = read_volume(tmp_path / "v.npy", voxel_size=VS)
    assert vol.memmapped
    np.testing.assert_array_equal(vol.data, stack)
    with pytest.raises(ValueError, match="--voxel-size"):
        read_volume(tmp_path / "v.npy")


@pytest.mark.parametrize("byteorder", ["little", "big"])
def test_raw(tmp_path, stack, byteorder):
    path = tmp_path / "v.raw"
    header = b"H" * 16
    dt = stack.dtype.newbyteorder("<" if byteorder == "little" else ">")
    path.write_bytes(header + stack.astype(dt).tobytes())
    vol = read_volume(path, shape=stack.shape, dtype="uint16", byteorder=byteorder, offset=16, voxel_size=VS)
    assert vol.memmapped and vol.format == "raw"
    np.testing.assert_array_equal(vol.data, stack)
    with pytest.raises(ValueError, match=r"v.raw: holds .* bytes .* needs"):
        read_volume(path, shape=(6, 9, 12), dtype="uint16", offset=16, voxel_size=VS)
    with pytest.raises(ValueError, match="needs its shape and dtype"):
        read_volume(path, voxel_size=VS)


def test_zarr_array_and_ome_group(tmp_path, stack):
    zarr = pytest.importorskip("zarr")
    arr = zarr.create_array(store=str(tmp_path / "a.zarr"), shape=stack.shape, dtype=stack.dtype, chunks=(2, 9, 11))
    arr[:] = stack
    arr.attrs["voxel_size_mm"] = list(VS)
    vol = read_volume(tmp_path / "a.zarr")
    assert vol.format == "zarr" and vol.access == "lazy"
    np.testing.assert_array_equal(vol.data[:], stack)
    assert vol.voxel_size_mm == VS

    group = zarr.open_group(str(tmp_path / "ome.zarr"), mode="w")
    level = group.create_array("0", shape=(1, 1) + stack.shape, dtype=stack.dtype)
    level[:] = stack[None, None]
    group.attrs["multiscales"] = [{
        "axes": [{"name": "t", "type": "time"}, {"name": "c", "type": "channel"},
                 {"name": "z", "type": "space", "unit": "micrometer"},
                 {"name": "y", "type": "space", "unit": "micrometer"},
                 {"name": "x", "type": "space", "unit": "micrometer"}],
        "datasets": [{"path": "0", "coordinateTransformations": [{"type": "scale",
                                                                  "scale": [1, 1, 300, 200, 250]}]}]}]
    vol = read_volume(tmp_path / "ome.zarr")
    assert vol.shape == stack.shape
    np.testing.assert_allclose(vol.voxel_size_mm, VS)
    np.testing.assert_array_equal(np.asarray(vol.data), stack)


def test_parse_voxel_size():
    assert parse_voxel_size(0.2) == (0.2, 0.2, 0.2)
    assert parse_voxel_size("0.3 0.2 0.1") == (0.3, 0.2, 0.1)
    for bad in ("abc", -1, (1, 2), 0, "nan"):
        with pytest.raises(ValueError, match="voxel_size"):
            parse_voxel_size(bad)


def test_percentiles_subsample():
    data = np.broadcast_to(np.arange(100, dtype=float)[None, None, :], (50, 40, 100))
    pct = volume_percentiles(data, q=(50,))
    assert pct[50.0] == pytest.approx(49.5, abs=2)


@given(st.data())
@settings(max_examples=60, deadline=None)
def test_slice_stack_indexes_like_numpy(data):
    array = np.arange(5 * 3 * 4).reshape(5, 3, 4)
    stack = SliceStack(lambda k: array[k], 5, (3, 4), array.dtype)
    zkey = data.draw(st.one_of(st.integers(-5, 4), st.slices(5)))
    rest = data.draw(st.lists(st.one_of(st.integers(0, 2), st.slices(3)), max_size=1))
    key = (zkey, *rest)
    np.testing.assert_array_equal(stack[key], array[key])


def test_a_compressed_stack_closes_its_files_when_it_goes(tmp_path):
    """A compressed TIFF is read slice by slice through one handle per thread: every handle is closed when the
    volume is collected (no ResourceWarning, no file left open)."""
    import gc
    import warnings

    import tifffile

    import ctbundle

    path = tmp_path / "c.tif"
    tifffile.imwrite(path, np.zeros((5, 20, 20), np.uint8), compression="zlib", imagej=True, resolution=(5, 5),
                     metadata={"spacing": 0.2, "unit": "mm", "axes": "ZYX"})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        volume = ctbundle.read_volume(path)
        assert type(volume.data).__name__ == "SliceStack" and volume.data[2].shape == (20, 20)
        del volume
        gc.collect()
    assert not [w for w in caught if issubclass(w.category, ResourceWarning)]
