"""The HTML pages ctbundle writes, opened in a real browser (headless Chromium, see tests/chromium.py):
every image and video loads, nothing is logged as an error, and the page's screenshot is not blank."""

import io
from pathlib import Path

import numpy as np
import pytest

from ctbundle._browser import find_browser, open_page
from ctbundle.cli import main

SAMPLES = Path(__file__).resolve().parents[1] / "sample_volumes"
BROWSER = find_browser()
pytestmark = pytest.mark.skipif(BROWSER is None, reason="no Chromium (Debian: apt-get install chromium)")


def _not_blank(png: bytes) -> np.ndarray:
    from PIL import Image

    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(float)
    assert image.shape[0] > 900 and image.std() > 20  # a long page, and something drawn on it
    return image


def assert_reads_well(page: Path, tmp_path: Path, min_images: int = 1) -> dict:
    seen = open_page(page, BROWSER, tmp_path / "profile")
    assert seen["images"] >= min_images and seen["broken"] == [], seen["broken"]
    assert seen["silent"] == [] and seen["errors"] == [], (seen["silent"], seen["errors"])
    _not_blank(seen["screenshot"])
    return seen


def test_the_report_reads_well_in_a_browser(tmp_path):
    out = tmp_path / "res"
    assert main(["analyze", str(SAMPLES / "n04_theta720.tif"), "--filaments", "4", "--theta", "720", "--out",
                 str(out), "--size", "600", "450", "--turntable", "gif"]) == 0
    seen = assert_reads_well(out / "report.html", tmp_path, min_images=10)
    assert seen["title"] == "ctbundle report: res"
    (out / "report.png").write_bytes(seen["screenshot"])
