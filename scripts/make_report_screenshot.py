"""The README's picture of report.html: the n = 16 sample analysed, the report opened in headless
Chromium (ctbundle/_browser.py), the top of the page saved as docs/report.png.

    python scripts/make_report_screenshot.py
"""

import io
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ctbundle.report import find_browser, open_page  # noqa: E402
from ctbundle.cli import main  # noqa: E402


def run() -> int:
    browser = find_browser()
    if browser is None:
        print("no Chromium: apt-get install chromium", file=sys.stderr)
        return 2
    from PIL import Image

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "n16"
        rc = main(["analyze", str(ROOT / "sample_volumes" / "n16_theta720.tif"), "--filaments", "16", "--theta",
                   "720", "--out", str(out), "--size", "800", "600"])
        if rc != 0:
            return rc
        seen = open_page(out / "report.html", browser, Path(tmp) / "profile", width=1100)
    print(f"report: {seen['images']} images, broken {seen['broken']}, errors {seen['errors']}, "
          f"height {seen['height']} px")
    page = Image.open(io.BytesIO(seen["screenshot"])).convert("RGB")
    page.crop((0, 0, page.width, min(page.height, 1500))).save(ROOT / "docs" / "report.png", optimize=True)
    print(f"wrote {ROOT / 'docs' / 'report.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(run())
