"""The command line: the main jobs work, and bad input is one line on stderr with exit status 2."""

import subprocess
import sys

import numpy as np
import pytest
import tifffile

from ctbundle import PhantomTruth, read_volume
from ctbundle.cli import main

from common import SAMPLES



def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_phantom_writes_volume_and_truth(tmp_path, capsys):
    out = tmp_path / "p.tif"
    code, text, err = _run(capsys, "phantom", "--filaments", 4, "--theta", 540, "--voxel-size", 0.4,
                           "--fov", -5, 5, "--seed", 3, "-o", out)
    assert code == 0, err
    assert "L_B=" in text and "Omega_B=" in text
    vol = read_volume(out)
    truth = PhantomTruth.load(out)
    assert vol.shape == truth.shape and vol.voxel_size_mm == pytest.approx((0.4, 0.4, 0.4))
    assert truth.params.n_filaments == 4 and truth.params.theta_deg == 540
    # refuses to overwrite without --force
    code, _, err = _run(capsys, "phantom", "--filaments", 4, "-o", out)
    assert code == 2 and "--force" in err


def test_info_on_a_shipped_sample(capsys):
    code, text, err = _run(capsys, "info", SAMPLES / "n04_theta720.tif")
    assert code == 0, err
    assert "shape        z=201" in text
    assert "voxel size   dz=0.23 dy=0.23 dx=0.23 mm (from ImageJ metadata)" in text
    assert "memory-mapped: no" in text and "p50=" in text


def test_info_memory_mapped_npy(tmp_path, capsys):
    np.save(tmp_path / "v.npy", np.zeros((4, 5, 6), np.float32))
    code, text, _ = _run(capsys, "info", tmp_path / "v.npy", "--voxel-size", "0.1,0.2,0.2")
    assert code == 0 and "memory-mapped: yes" in text and "extent       z=0.4 y=1 x=1.2 mm" in text


def _bad_inputs(tmp):
    (tmp / "fake.tif").write_text("not a tiff")
    (tmp / "empty").mkdir()
    (tmp / "short.raw").write_bytes(b"\0" * 100)
    np.save(tmp / "plain.npy", np.zeros((3, 4, 5)))
    tifffile.imwrite(tmp / "flat.tif", np.zeros((8, 8), np.uint8))
    return [
        ([tmp / "missing.tif"], "missing.tif: no such file"),
        ([tmp / "fake.tif"], "fake.tif: is not a readable TIFF"),
        ([tmp / "empty"], "holds no .tif"),
        ([tmp / "short.raw", "--shape", 2, 3, 4, "--dtype", "uint16", "--voxel-size", 1], "short.raw: holds 100 bytes"),
        ([tmp / "plain.npy"], "--voxel-size"),
        ([tmp / "flat.tif", "--voxel-size", 1], "2D image"),
        ([tmp / "plain.npy", "--voxel-size", "-1"], "--voxel-size '-1': must be positive"),
    ]


def test_bad_input_is_one_line_and_status_2(tmp_path, capsys):
    for argv, message in _bad_inputs(tmp_path):
        code, out, err = _run(capsys, "info", *argv)
        assert code == 2, argv
        assert message in err, (argv, err)
        assert err.count("\n") == 1 and "Traceback" not in err and err.startswith("ctbundle: error: ")


def test_bad_phantom_parameters(tmp_path, capsys):
    code, _, err = _run(capsys, "phantom", "--filaments", 1, "-o", tmp_path / "x.tif")
    assert code == 2 and "n_filaments must be" in err
    code, _, err = _run(capsys, "phantom", "-o", tmp_path / "x.npy")
    assert code == 2 and "ending in .tif" in err
    assert not list(tmp_path.iterdir()), "a failed run leaves nothing behind"


def test_console_entry_point_runs_as_module(tmp_path):
    result = subprocess.run([sys.executable, "-m", "ctbundle", "info", str(tmp_path / "nope.tif")],
                            capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stderr.strip() == f"ctbundle: error: {tmp_path / 'nope.tif'}: no such file or folder"


def test_debug_shows_the_traceback(tmp_path):
    result = subprocess.run([sys.executable, "-m", "ctbundle", "--debug", "info", str(tmp_path / "nope.tif")],
                            capture_output=True, text=True)
    assert result.returncode != 0 and "Traceback" in result.stderr


def test_validate_names_bad_case_numbers(capsys):
    code, _, err = _run(capsys, "validate", "--cases", "999")
    assert code == 2 and "--cases '999'" in err


def test_progress_bars_are_on_by_default_on_a_terminal_only(monkeypatch):
    from ctbundle.options import build_parser, resolve_progress

    def parsed(*extra, tty):
        monkeypatch.setattr(sys.stderr, "isatty", lambda: tty)
        args = build_parser().parse_args(["track", "v.tif", "--out", "o", *extra])
        resolve_progress(args)
        return args.progress

    assert parsed(tty=True) is True and parsed(tty=False) is False
    assert parsed("--progress", tty=False) is True and parsed("--quiet", tty=True) is False
    assert parsed("--progress", "--quiet", tty=True) is False


def test_a_full_disk_names_the_output_and_leaves_nothing_half_written(tmp_path, capsys, monkeypatch):
    import errno

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np, "savez_compressed", full)  # the disk fills as worst_slice.npz is written
    out = tmp_path / "res"
    code, _, err = _run(capsys, "track", SAMPLES / "n04_theta720.tif", "--filaments", 4, "--out", out)
    assert code == 2
    assert err.strip().splitlines()[-1] == (f"ctbundle: error: no space left on device while writing {out}: free "
                                            f"space there or choose another --out")
    assert not out.exists() and not list(tmp_path.glob("res.partial-*"))
