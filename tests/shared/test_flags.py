"""Every flag ctbundle raises is explained in ctbundle._shared.flags (the report shows each with its line)."""

import re
from pathlib import Path

import ctbundle
from ctbundle._shared.flags import FLAGS, explain

SOURCE = Path(ctbundle.__file__).parent


def _raised() -> set:
    flags = {"bundle_reaches_image_low", "bundle_reaches_image_high"}   # radiogram.py: f"bundle_reaches_image_{side}"
    for path in SOURCE.rglob("*.py"):
        text = path.read_text()
        flags |= set(re.findall(r'flags\.append\("([a-z0-9_]+)"\)', text))
        flags |= set(re.findall(r'found\.add\(.*?,\s*"([a-z]+_[a-z_]+)"\)', text, re.S))   # io.py's findings
        flags |= set(re.findall(r'\["([a-z]+_[a-z_]+)"\] if args\.implausible', text))       # cli.py
        flags |= set(re.findall(r'_add_to_summary\([^,]+, [^,]+, "([a-z_]+)"\)', text))     # cli.py
        for names in re.findall(r'UNCERTAINTY_FLAGS = \(([^)]*)\)', text):                   # measure/_bundle.py
            flags |= set(re.findall(r'"([a-z_]+)"', names))
    return flags


def test_every_flag_raised_is_explained():
    raised = _raised()
    assert len(raised) >= 33 and {"fanout_outlier", "implausible_input", "render_failed", "z_spacing_assumed"} <= raised
    assert raised - set(FLAGS) == set(), "flags raised but not explained in ctbundle/flags.py"
    assert set(FLAGS) - raised == set(), "flags explained but never raised"


def test_an_unknown_flag_reads_as_words():
    assert explain("fanout_outlier").startswith("a fan-out's line misses")
    assert explain("some_new_flag") == "some new flag"
