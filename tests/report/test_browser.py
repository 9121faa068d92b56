"""The HTML pages ctbundle writes, opened in a real browser (headless Chromium, found by ctbundle.report.find_browser):
every image and video loads, nothing is logged as an error, and the page's screenshot is not blank."""

import html
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest

from ctbundle.report import find_browser, open_page
from ctbundle.cli import main
from ctbundle._shared.flags import explain

from common import SAMPLES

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
    assert seen["page_width"] <= seen["viewport_width"], "the page overflows to the right"
    _not_blank(seen["screenshot"])
    return seen


@pytest.mark.slow
def test_the_report_reads_well_in_a_browser(tmp_path):
    out = tmp_path / "res"
    assert main(["analyze", str(SAMPLES / "n04_theta720.tif"), "--filaments", "4", "--theta", "720", "--out",
                 str(out), "--size", "600", "450", "--turntable", "gif"]) == 0
    seen = assert_reads_well(out / "report.html", tmp_path, min_images=10)
    assert seen["title"] == "ctbundle report: res"
    page = (out / "report.html").read_text()
    # the physicist's settings, not the command line's internals; units, and every flag explained
    for internal in ("byteorder", "mesh_format", "progress", "<th>size</th>", "<th>force</th>"):
        assert internal not in page, internal
    assert "clamp radius R_0" in page and "applied twist theta" in page and "n/a mm" not in page
    assert re.search(r"over \d of 8 fan-outs", page)
    for flag in json.loads((out / "summary.json").read_text())["flags"]:
        assert html.escape(explain(flag)) in page, flag
    (out / "report.png").write_bytes(seen["screenshot"])
