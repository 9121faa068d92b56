"""Faults and any value: a killed run leaves no result that looks complete and the next cleans up; a second run
into a running one's folder is refused; output folders get the umask's permissions; summary.json is strict JSON;
any value thrown at a number option, a model option, a phantom or radiogram option or a TIFF's calibration
keeps the promise (one line and exit status 2, or a complete result); the tables do not depend on the worker
count. Run through ``ctbundle.cli.main`` in the test's process (:func:`common.run`), the kill and lock cases in
a child process (:func:`common.run_child`).
"""

import json
import os
import re
import signal
import stat
import struct
import subprocess
import sys
import time
import numpy as np
import pytest
import tifffile

from common import ENV, N4, N16, examples, imagej_stack, run

@pytest.mark.parametrize("spacing", [-0.23, 0.0, float("nan"), 1e9])
def test_a_file_voxel_size_that_is_not_a_length_is_refused_naming_the_file(tmp_path, spacing):
    path = imagej_stack(tmp_path / "bad.tif", spacing)
    rc, _, stderr = run("track", path, "--filaments", "1", "--out", tmp_path / "out")
    assert rc == 2 and "bad.tif" in stderr and "--voxel-size" in stderr
    assert "not a positive length" in stderr or "outside what any scanner makes" in stderr
    assert len(stderr.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


@pytest.mark.slow
def test_a_gap_in_the_slice_numbering_reaches_summary_json(tmp_path):
    """Slices 90-94 missing from a folder: the warning and a flag are in the results, not only on screen."""
    import ctbundle

    vol = ctbundle.read_volume(N4)
    folder = tmp_path / "slices"
    folder.mkdir()
    for k in range(vol.shape[0]):
        if not 90 <= k <= 94:
            tifffile.imwrite(folder / f"slice_{k:04d}.tif", np.asarray(vol.data[k]))
    out = tmp_path / "out"
    rc, _, stderr = run("analyze", folder, "--filaments", "4", "--voxel-size", "0.23", "--no-render", "--out", out)
    assert rc == 0 and "gap in the slice numbering" in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert "slice_numbering_gap" in summary["flags"]
    assert any("gap in the slice numbering" in w for w in summary["warnings"])


def test_a_nan_voxel_outside_the_sampled_slices_is_named(tmp_path):
    import ctbundle

    data = np.asarray(ctbundle.read_volume(N4).data[:], np.float32)
    data[137, 48, 48] = np.nan  # not among the slices the plan samples
    np.save(tmp_path / "nan.npy", data)
    rc, _, stderr = run("track", tmp_path / "nan.npy", "--voxel-size", "0.23", "--filaments", "4",
                        "--out", tmp_path / "out")
    assert rc == 2 and "slice 137 holds 1 NaN or infinite voxels" in stderr
    assert len(stderr.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


def test_render_on_a_corrupt_summary_names_the_file(tmp_path):
    out = tmp_path / "out"
    assert run("analyze", N4, "--filaments", "4", "--no-render", "--out", out)[0] == 0
    (out / "summary.json").write_text('{"n_filaments": 4,')
    rc, _, stderr = run("render", out, "--no-render")
    assert rc == 2 and "summary.json: not readable JSON" in stderr and len(stderr.strip().splitlines()) == 1


def test_a_filament_count_that_disagrees_with_the_volume_is_flagged():
    import ctbundle
    from ctbundle.track import track_volume

    vol = ctbundle.read_volume(N4)
    with pytest.warns(UserWarning, match="--filaments 1 given, but most of the 80 slices"):
        one = track_volume(vol.data, vol.voxel_size_mm, n_filaments=1)
    assert "filament_count_disagrees" in one.flags
    with pytest.warns(UserWarning, match="inferred 4 filaments"):
        four = track_volume(vol.data, vol.voxel_size_mm)
    assert "filament_count_uncertain" not in four.flags and "filament_count_disagrees" not in four.flags
    vol16 = ctbundle.read_volume(N16)
    with pytest.warns(UserWarning, match="give --filaments"):
        guessed = track_volume(vol16.data, vol16.voxel_size_mm)  # the tight n = 16 sample: a guess, said so
    assert "filament_count_uncertain" in guessed.flags


_XYZ = ["filament", "z", "y", "x"]


@pytest.mark.parametrize("call, words", [
    (lambda cb, pd, np: cb.track_volume(np.zeros((4, 4)), (1, 1, 1)), "give a 3D (z, y, x) volume"),
    (lambda cb, pd, np: cb.measure_bundle(pd.DataFrame({"q": [1]}), (1, 1, 1), 2.5), "tracks: no filament, z, y, x"),
    (lambda cb, pd, np: cb.measure_bundle(pd.DataFrame({c: [1.0] for c in _XYZ}), (1, 1), 2.5), "voxel_size_mm"),
    (lambda cb, pd, np: cb.iter_labels(np.zeros((4, 4, 4)), pd.DataFrame({"z": [1]}), None, (1, 1, 1)),
     "tracks: no filament, y, x"),
    (lambda cb, pd, np: cb.score_tracks(pd.DataFrame(columns=_XYZ), pd.DataFrame({"z": [1]}), 10),
     "truth_centres: no filament, y, x"),
    (lambda cb, pd, np: cb.score_tracks(pd.DataFrame(columns=_XYZ), pd.DataFrame(columns=_XYZ), -1),
     "diameter_px -1: out of range"),
], ids=["track 2D", "measure columns", "measure voxel size", "labels columns", "score truth", "score diameter"])
def test_the_python_api_checks_its_inputs_first(call, words):
    """The public functions refuse bad tables and arrays with a ValueError naming the argument (not an
    unpacking or KeyError from inside), before any work; iter_labels when called, not when iterated."""
    import numpy as np
    import pandas as pd

    import ctbundle as cb

    with pytest.raises(ValueError, match=re.escape(words)):
        call(cb, pd, np)


def test_summary_json_is_strict_json(tmp_path):
    out = tmp_path / "out"
    rc, _, _ = run("analyze", N4, "--filaments", "4", "--theta", "720", "--no-render", "--out", out)
    assert rc == 0
    text = (out / "summary.json").read_text()
    json.loads(text, parse_constant=lambda name: pytest.fail(f"summary.json holds {name}"))


def test_output_folders_get_the_umask_permissions(tmp_path):
    out = tmp_path / "out"
    env_umask = os.umask(0o022)
    try:
        rc, _, _ = run("analyze", N4, "--filaments", "4", "--no-render", "--out", out)
    finally:
        os.umask(env_umask)
    assert rc == 0
    assert stat.S_IMODE(out.stat().st_mode) == 0o755  # not the private 0700 of a temporary folder


def _start_analyze(out, *extra):
    return subprocess.Popen([sys.executable, "-m", "ctbundle", "analyze", str(N16), "--filaments", "16", "--out",
                             str(out), *extra], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV)


def _wait_for(condition, timeout=120.0):
    deadline = time.time() + timeout
    while time.time() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return False


@pytest.mark.slow
@pytest.mark.parametrize("phase", ["tracking", "tables", "report"])
def test_a_run_killed_at_any_point_leaves_no_result_and_the_next_run_cleans_up(tmp_path, phase):
    out = tmp_path / "res"
    proc = _start_analyze(out)
    partial = lambda: [p for p in tmp_path.glob("res.partial-*") if p.is_dir()]  # noqa: E731
    if phase == "tracking":
        assert _wait_for(lambda: (tmp_path / "res.lock").exists())
        time.sleep(1.0)
    elif phase == "tables":
        assert _wait_for(lambda: any((p / "cross_sections.csv").exists() for p in partial()))
    else:  # the figures being drawn from the written tables
        assert _wait_for(lambda: any((p / "figures").exists() for p in partial()))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not out.exists()  # complete or absent: never tables without their report
    rc, _, stderr = run("analyze", N16, "--filaments", "16", "--no-render", "--out", out)
    assert rc == 0, stderr
    assert (out / "report.html").is_file() and (out / "summary.json").is_file()
    assert not partial() and not (tmp_path / "res.lock").exists()  # the dead run's leftovers are gone


@pytest.mark.slow
def test_a_second_run_into_the_same_folder_is_refused_while_the_first_runs(tmp_path):
    out = tmp_path / "res"
    first = _start_analyze(out, "--no-render")
    try:
        assert _wait_for(lambda: (tmp_path / "res.lock").exists())
        rc, _, stderr = run("analyze", N16, "--filaments", "16", "--no-render", "--force", "--out", out)
        assert rc == 2 and "another ctbundle run" in stderr and str(out) in stderr
    finally:
        assert first.wait(timeout=300) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_filaments"] == 16 and (out / "report.html").is_file()


# property-based: any value thrown at a number option, or at a TIFF's calibration, keeps the promise
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                   st.integers(min_value=-10**12, max_value=10**12),
                   st.sampled_from(["", "abc", "1e309", "-0", "0x10", "1,2", "nan", "-inf"]))


def _kept_promise(rc, stderr, out, expected_files):
    assert "Traceback" not in stderr, stderr
    if rc == 2:
        lines = stderr.strip().splitlines()
        errors = [line for line in lines if line.startswith("ctbundle: error: ")]
        assert len(errors) == 1 and errors[0] == lines[-1], lines
        assert not out.exists()
    else:
        assert rc in (0, 1), (rc, stderr)
        assert all((out / name).is_file() for name in expected_files), sorted(p.name for p in out.iterdir())


@settings(max_examples=examples(15), suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(option=st.sampled_from(["--diameter", "--sigma", "--threshold", "--voxel-size", "--filaments", "--workers"]),
       value=VALUES)
def test_any_value_of_a_number_option_keeps_the_promise(tmp_path_factory, option, value):
    out = tmp_path_factory.mktemp("prop") / "out"
    counts = [] if option == "--filaments" else ["--filaments", "4"]
    rc, _, stderr = run("track", N4, "--out", out, *counts, f"{option}={value}", timeout=120)
    _kept_promise(rc, stderr, out, ["tracks.csv", "cross_sections.csv", "quality.csv", "slices.csv"])


@settings(max_examples=examples(12), suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(spacing=st.floats(allow_nan=True, allow_infinity=True, width=32),
       resolution=st.floats(min_value=-1e6, max_value=1e9, allow_nan=False))
def test_any_tiff_calibration_keeps_the_promise(tmp_path_factory, spacing, resolution):
    folder = tmp_path_factory.mktemp("tiffprop")
    data = np.zeros((12, 24, 24), np.uint8)
    data[:, 8:14, 8:14] = 200
    try:
        tifffile.imwrite(folder / "v.tif", data, imagej=True, resolution=(resolution, resolution),
                         metadata={"spacing": spacing, "unit": "mm", "axes": "ZYX"})
    except (ValueError, OverflowError, ZeroDivisionError, struct.error):
        return  # tifffile itself will not write such a file
    rc, stdout, stderr = run("info", folder / "v.tif", timeout=60)
    assert "Traceback" not in stderr and rc in (0, 2), (rc, stderr)
    if rc == 2:
        assert len(stderr.strip().splitlines()) == 1 and "v.tif" in stderr
    else:
        assert "voxel size" in stdout


MODEL_OPTIONS = ["--theta", "--theta-c", "--clamp-radius", "--filament-length", "--relaxed-diameter",
                 "--shear-modulus", "--poisson", "--load", "--friction", "--bundle-radius", "--contacts"]


@pytest.mark.slow
@settings(max_examples=examples(10), suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(option=st.sampled_from(MODEL_OPTIONS), value=VALUES)
def test_any_value_of_an_analyze_model_option_keeps_the_promise(tmp_path_factory, option, value):
    out = tmp_path_factory.mktemp("prop") / "out"
    theta = [] if option == "--theta" else ["--theta", "720"]
    rc, _, stderr = run("analyze", N4, "--filaments", "4", "--no-render", "--out", out, *theta, f"{option}={value}",
                        timeout=120)
    _kept_promise(rc, stderr, out, ["summary.json", "filaments.csv", "report.html"])


@settings(max_examples=examples(12), suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(option=st.sampled_from(["--filaments", *MODEL_OPTIONS[2:]]), value=VALUES)
def test_any_value_of_a_model_option_keeps_the_promise(tmp_path_factory, option, value):
    folder = tmp_path_factory.mktemp("model")
    counts = [] if option == "--filaments" else ["--filaments", "4"]
    rc, stdout, stderr = run("model", *counts, "--theta", "0:1800:100", f"{option}={value}", "--out",
                             folder / "t.csv", timeout=60)
    _kept_promise(rc, stderr, folder / "t.csv", [])
    assert rc == 2 or ((folder / "t.csv").is_file() and "theta_deg" in stdout)


PHANTOM_OPTIONS = ["--filaments", "--theta", "--diameter", "--clamp-radius", "--filament-length", "--length",
                   "--bundle-length", "--theta-c", "--migration-amplitude", "--migration-wavelength", "--tilt",
                   "--tilt-azimuth", "--clamp-thickness", "--crop-fraction", "--psf-sigma", "--cnr", "--rings",
                   "--seed"]


@settings(max_examples=examples(12), suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(option=st.sampled_from(PHANTOM_OPTIONS), value=VALUES)
def test_any_value_of_a_phantom_option_keeps_the_promise(tmp_path_factory, option, value):
    folder = tmp_path_factory.mktemp("phantom")
    rc, _, stderr = run("phantom", "-o", folder / "p.tif", "--filaments", "4", "--voxel-size", "0.5",
                        "--fov", "-4", "4", f"{option}={value}", timeout=120)
    assert "Traceback" not in stderr, stderr
    made = sorted(p.name for p in folder.iterdir())
    if rc == 2:
        assert stderr.strip().splitlines()[-1].startswith("ctbundle: error: ") and made == [], (stderr, made)
    else:
        assert rc == 0 and made == ["p.tif", "p.truth.csv", "p.truth.json"], (rc, stderr, made)


@pytest.fixture(scope="module")
def radiogram_file(tmp_path_factory):
    from ctbundle.phantoms import PhantomParams
    from ctbundle.phantoms import phantom_radiogram
    from ctbundle.radiogram import write_radiogram

    # a bundle seen in coarse pixels (0.5 mm): each run measures it in about a second, every stage of the bundle
    # regime taken
    image, pixel, _ = phantom_radiogram(PhantomParams(n_filaments=4, theta_deg=720, voxel_size_mm=0.5), rng=0)
    return write_radiogram(tmp_path_factory.mktemp("radiogram") / "side.tif", image, pixel)


@settings(max_examples=examples(10), suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(option=st.sampled_from(["--filaments", "--diameter", "--pixel-size", "--clamp-radius", "--theta"]),
       value=VALUES)
def test_any_value_of_a_radiogram_option_keeps_the_promise(tmp_path_factory, radiogram_file, option, value):
    out = tmp_path_factory.mktemp("prop") / "out"
    options = {"--filaments": "4", "--diameter": "2.5", option: value}
    rc, _, stderr = run("radiogram", radiogram_file, "--out", out, *(f"{k}={v}" for k, v in options.items()),
                        timeout=60)
    _kept_promise(rc, stderr, out, ["radiogram.json", "silhouette.csv"])


@pytest.mark.slow
def test_the_tables_do_not_depend_on_the_worker_count(tmp_path):
    """The tight n = 16 sample analysed with 1 and 8 threads: every table byte-identical."""
    tables = {}
    for workers in (1, 8):
        out = tmp_path / f"w{workers}"
        rc, _, stderr = run("analyze", N16, "--filaments", "16", "--no-render", "--workers", workers, "--out", out,
                            timeout=300)
        assert rc == 0, stderr
        tables[workers] = {p.name: p.read_bytes() for p in sorted(out.glob("*.csv"))}
    assert len(tables[1]) >= 7 and tables[1] == tables[8]
