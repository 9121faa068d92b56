"""What ctbundle promises about bad input and faults, as a table of cases run through the command line.

A bad input gets one line naming the option or file (exit status 2, no traceback) before any work, or
a warning plus a flag in the results; a failed or killed run leaves no result that looks complete;
concurrent runs into one folder are refused; output folders get the umask's permissions; summary.json
is strict JSON. Each case runs in a child process under a time limit (a hang fails it).
"""

import json
import os
import signal
import stat
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import tifffile

SAMPLES = Path(__file__).resolve().parents[1] / "sample_volumes"
N4, N16 = SAMPLES / "n04_theta720.tif", SAMPLES / "n16_theta720.tif"


ENV = {**os.environ, "MPLBACKEND": "Agg", "VTK_DEFAULT_OPENGL_WINDOW": "vtkEGLRenderWindow"}


def run(*argv, timeout=120, cwd=None):
    """``ctbundle argv`` in a child process: (exit status, stdout, stderr)."""
    done = subprocess.run([sys.executable, "-m", "ctbundle", *map(str, argv)], capture_output=True, text=True,
                          timeout=timeout, env=ENV, cwd=cwd)
    return done.returncode, done.stdout, done.stderr


def imagej_stack(path, spacing, shape=(40, 48, 48)):
    """A small ImageJ stack with ``spacing`` (mm) as its z spacing and 0.23 mm pixels."""
    data = np.zeros(shape, np.uint8)
    data[:, 20:28, 20:28] = 200
    tifffile.imwrite(path, data, imagej=True, resolution=(1 / 0.23, 1 / 0.23),
                     metadata={"spacing": spacing, "unit": "mm", "axes": "ZYX"})
    return path


# (case, argv after the command, words the one error line must contain)
REFUSED = [
    ("diameter zero (hung for 300 s)", ["track", N4, "--filaments", "4", "--diameter", "0"], "--diameter 0.0"),
    ("diameter negative (frozen tracks, exit 0)", ["track", N4, "--filaments", "4", "--diameter", "-2"],
     "--diameter -2.0"),
    ("diameter NaN", ["track", N4, "--filaments", "4", "--diameter", "nan"], "--diameter nan: not a finite"),
    ("diameter wider than the image", ["track", N4, "--filaments", "4", "--diameter", "100"], "wider than the image"),
    ("sigma negative", ["track", N4, "--filaments", "4", "--sigma", "-1"], "--sigma -1.0"),
    ("sigma of millions of pixels (ran for minutes)", ["track", N4, "--filaments", "4", "--sigma", "346361856"],
     "--sigma 346361856.0"),
    ("diameter under two pixels", ["track", N4, "--filaments", "4", "--diameter", "1e-9"], "less than two pixels"),
    ("filaments beyond 10000", ["track", N4, "--filaments", "1000000000000"], "--filaments 1000000000000"),
    ("filaments zero", ["track", N4, "--filaments", "0"], "--filaments 0"),
    ("workers zero", ["track", N4, "--filaments", "4", "--workers", "0"], "--workers 0"),
    ("threshold infinite", ["track", N4, "--filaments", "4", "--threshold", "inf"], "--threshold inf"),
    ("theta NaN (NaN in summary.json)", ["analyze", N4, "--filaments", "4", "--theta", "nan", "--no-render"],
     "--theta nan"),
    ("theta negative", ["analyze", N4, "--filaments", "4", "--theta", "-720", "--no-render"], "--theta -720.0"),
    ("theta_c beyond 180", ["analyze", N4, "--filaments", "4", "--theta", "720", "--theta-c", "200", "--no-render"],
     "--theta-c 200.0"),
    ("clamp radius zero", ["analyze", N4, "--filaments", "4", "--clamp-radius", "0", "--no-render"],
     "--clamp-radius 0.0"),
    ("voxel size negative", ["track", N4, "--filaments", "4", "--voxel-size", "-0.2"], "voxel"),
    ("model theta range of 1e9 angles", ["model", "--filaments", "4", "--theta", "0:1e9:1"], "at most 100000"),
    ("model theta NaN", ["model", "--filaments", "4", "--theta", "nan"], "finite"),
    ("model Poisson ratio above 0.5", ["model", "--filaments", "4", "--poisson", "0.7"], "--poisson 0.7"),
    ("render size too small", ["analyze", N4, "--filaments", "4", "--size", "2", "2"], "--size 2"),
    ("radiogram diameter negative", ["radiogram", N4, "--filaments", "4", "--diameter", "-1"], "--diameter -1.0"),
    ("phantom crop fraction above 1", ["phantom", "-o", "p.tif", "--crop-fraction", "1.5"], "--crop-fraction 1.5"),
]


@pytest.mark.parametrize("case, argv, words", REFUSED, ids=[c[0] for c in REFUSED])
def test_a_bad_number_is_refused_in_one_line_before_any_work(tmp_path, case, argv, words):
    out = tmp_path / "out"
    extra = [] if argv[0] in ("model", "phantom") else ["--out", out]
    start = time.perf_counter()
    rc, stdout, stderr = run(*argv, *extra, cwd=tmp_path, timeout=60)
    lines = stderr.strip().splitlines()
    assert rc == 2, (case, stdout, stderr)
    assert len(lines) == 1 and lines[0].startswith("ctbundle: error: ") and words in lines[0], lines
    assert "Traceback" not in stderr and not out.exists() and not (tmp_path / "p.tif").exists()
    assert time.perf_counter() - start < 30  # refused at once, not after the work


@pytest.mark.parametrize("spacing", [-0.23, 0.0, float("nan"), 1e9])
def test_a_file_voxel_size_that_is_not_a_length_is_refused_naming_the_file(tmp_path, spacing):
    path = imagej_stack(tmp_path / "bad.tif", spacing)
    rc, _, stderr = run("track", path, "--filaments", "1", "--out", tmp_path / "out")
    assert rc == 2 and "bad.tif" in stderr and "--voxel-size" in stderr
    assert "not a positive length" in stderr or "outside what any scanner makes" in stderr
    assert len(stderr.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


def test_an_implausible_voxel_size_or_twist_is_warned_and_flagged(tmp_path):
    out = tmp_path / "out"
    rc, _, stderr = run("analyze", N4, "--filaments", "4", "--voxel-size", "50", "--theta", "1e9", "--no-render",
                        "--out", out, "--allow-incomplete")
    assert "implausible for a CT scan" in stderr and "--theta 1000000000.0 is implausibly large" in stderr
    if rc == 0:  # the analysis may also refuse such a scan; if it ran, its results say so
        summary = json.loads((out / "summary.json").read_text())
        assert {"implausible_voxel_size", "implausible_input"} <= set(summary["flags"])
        assert any("implausible" in w for w in summary["warnings"])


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


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(option=st.sampled_from(["--diameter", "--sigma", "--threshold", "--voxel-size", "--filaments", "--workers"]),
       value=VALUES)
def test_any_value_of_a_number_option_keeps_the_promise(tmp_path_factory, option, value):
    out = tmp_path_factory.mktemp("prop") / "out"
    counts = [] if option == "--filaments" else ["--filaments", "4"]
    rc, _, stderr = run("track", N4, "--out", out, *counts, f"{option}={value}", timeout=120)
    _kept_promise(rc, stderr, out, ["tracks.csv", "cross_sections.csv", "quality.csv", "slices.csv"])


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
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
