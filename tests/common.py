"""What the tests share: a call that pins ctbundle's findings, the small phantoms they track, and
assert helpers (after trackpy's ``CommonTrackingTests`` and ``assert_traj_equal``)."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import tifffile

from ctbundle import make_phantom
from ctbundle._shared.findings import CtbundleWarning
from ctbundle.track import track_volume
from ctbundle.validation import score_tracks

D_PX = 10.0                        # the small phantoms' diameter: 2.5 mm in 0.25 mm voxels
SMALL = dict(voxel_size_mm=0.25)

# warnings that third-party libraries raise about themselves (not ctbundle's business here)
_THEIRS = (DeprecationWarning, PendingDeprecationWarning, FutureWarning, ImportWarning, ResourceWarning)


def findings(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` and the findings it issued (the texts of its CtbundleWarnings).

    Every finding must also be in the result's ``warnings`` where the result has them (a finding said
    and not stored would be lost from the output files), and any other warning (a numpy
    RuntimeWarning, a UserWarning that is not a finding) fails the test.
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = fn(*args, **kwargs)
    ours = [str(w.message) for w in caught if issubclass(w.category, CtbundleWarning)]
    other = [f"{w.category.__name__}: {w.message}" for w in caught
             if not issubclass(w.category, (CtbundleWarning, *_THEIRS))]
    assert not other, f"{getattr(fn, '__name__', fn)} warned beyond its findings: {other}"
    stored = _stored_warnings(result)
    if stored is not None:
        assert set(ours) <= set(stored), f"findings issued but not stored: {sorted(set(ours) - set(stored))}"
    return result, ours


def quiet(fn, *args, **kwargs):
    """``fn(*args, **kwargs)``, its findings checked by :func:`findings` and not shown."""
    return findings(fn, *args, **kwargs)[0]


def _stored_warnings(result):
    for part in result if isinstance(result, tuple) else (result,):
        if hasattr(part, "warnings") and not callable(part.warnings):
            return list(part.warnings)
    return None


def track_phantom(n, theta, *, rng=0, **kw):
    """A small phantom (d = 10 voxels), its tracking (2 workers) and the score against its truth."""
    vol, truth = quiet(make_phantom, rng=rng, **{"n_filaments": n, "theta_deg": theta, **SMALL, **kw})
    result = quiet(track_volume, vol, truth.voxel_size_mm, n_filaments=n, diameter_mm=2.5, workers=2)
    return vol, truth, result, score_tracks(result.tracks, truth.centres_outside_clamps(), D_PX)


def assert_tracks_follow_truth(score, *, n=None, recall=0.99, rms_px=0.5, switches=0):
    """Every true filament followed: recall at least ``recall``, RMS error at most ``rms_px``, no more
    identity switches than ``switches``, and (with ``n``) all n tracks complete."""
    assert score["recall"] >= recall, f"recall {score['recall']:.4f} < {recall}"
    assert score["rms_px"] <= rms_px, f"RMS {score['rms_px']:.3f} px > {rms_px}"
    assert score["switches"] <= switches, f"{score['switches']} identity switches"
    if n is not None:
        assert score["complete"] == n, f"{score['complete']} of {n} tracks complete"


def tiff_declaring_too_much(path, compression="zlib"):
    """A BigTIFF of 4 tiny compressed pages whose headers declare 100000 x 100000 pixels each (a TIFF bomb)."""
    tifffile.imwrite(path, np.zeros((4, 64, 64), np.uint8), bigtiff=True, compression=compression, metadata=None,
                     photometric="minisblack")
    with tifffile.TiffFile(path, mode="r+b") as tif:
        for page in tif.pages:
            for tag in ("ImageWidth", "ImageLength", "RowsPerStrip"):
                page.tags[tag].overwrite(100000)
    return path


# --- the command line, run as a user runs it ---------------------------------------------------------------

REPO = Path(__file__).resolve().parents[1]  # tests/common.py: the repository above it
SAMPLES = REPO / "sample_volumes"
N4, N16 = SAMPLES / "n04_theta720.tif", SAMPLES / "n16_theta720.tif"

ENV = {**os.environ, "MPLBACKEND": "Agg", "VTK_DEFAULT_OPENGL_WINDOW": "vtkEGLRenderWindow"}


# a child may take this much address space: a value that makes ctbundle allocate without bound (a blur of
# 3e7 mm once took 12 GB) ends in a MemoryError, not in a machine out of memory
MEMORY_LIMIT = 8 * 2**30


def _limit_memory():
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def run_child(*argv, timeout=120, cwd=None):
    """``ctbundle argv`` in a child process under :data:`MEMORY_LIMIT`: (exit status, stdout, stderr)."""
    done = subprocess.run([sys.executable, "-m", "ctbundle", *map(str, argv)], capture_output=True, text=True,
                          timeout=timeout, env=ENV, cwd=cwd, preexec_fn=_limit_memory)
    return done.returncode, done.stdout, done.stderr


def run(*argv, timeout=120, cwd=None):
    """``ctbundle argv`` through ``ctbundle.cli.main`` in this process: (exit status, stdout, stderr), as a
    child process would give them (``timeout`` applies only to :func:`run_child`)."""
    import contextlib
    import io
    import warnings

    from ctbundle.cli import main

    stdout, stderr = io.StringIO(), io.StringIO()
    here = os.getcwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr), \
                np.errstate(all="warn", under="ignore"), warnings.catch_warnings():
            warnings.resetwarnings()  # as in a fresh interpreter: each warning once per place, none of these
            warnings.simplefilter("default")
            for quiet_by_default in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
                warnings.simplefilter("ignore", quiet_by_default)
            try:
                rc = main([str(a) for a in argv])
            except SystemExit as exit_:  # argparse's own refusals
                rc = exit_.code if isinstance(exit_.code, int) else 0 if exit_.code is None else 1
    finally:
        os.chdir(here)
    return int(rc or 0), stdout.getvalue(), stderr.getvalue()


def imagej_stack(path, spacing, shape=(40, 48, 48)):
    """A small ImageJ stack with ``spacing`` (mm) as its z spacing and 0.23 mm pixels."""
    data = np.zeros(shape, np.uint8)
    data[:, 20:28, 20:28] = 200
    tifffile.imwrite(path, data, imagej=True, resolution=(1 / 0.23, 1 / 0.23),
                     metadata={"spacing": spacing, "unit": "mm", "axes": "ZYX"})
    return path


def write_imagej(path, data, spacing=0.23, unit="mm"):
    """``data`` as an ImageJ z stack of cubic voxels ``spacing`` in ``unit``."""
    tifffile.imwrite(path, data, imagej=True, resolution=(1 / spacing, 1 / spacing),
                     metadata={"spacing": spacing, "unit": unit, "axes": "ZYX"})


def examples(n: int) -> int:
    """A property test's count of examples: ``n`` under the ``ci`` hypothesis profile (the default), fewer under
    ``dev`` (``python -m pytest --hypothesis-profile dev``), whose max_examples caps it."""
    from hypothesis import settings

    return min(n, settings.default.max_examples)
