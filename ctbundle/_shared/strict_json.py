"""Strict JSON out: every file ctbundle writes parses with any JSON parser.

``json.dumps`` writes ``NaN`` and ``Infinity`` for non-finite floats, which strict parsers (and
JavaScript's ``JSON.parse``) reject. Here they become ``null`` (the field's documentation says what a
missing value means), numpy scalars and arrays become plain numbers and lists, and anything else
that is not JSON is an error rather than a silent ``str()``.
"""

from __future__ import annotations

import json
import math

import numpy as np

__all__ = ["plain", "dumps"]


def plain(value):
    """``value`` with NaN/inf as None, numpy types as Python ones, tuples as lists (recursively)."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return [plain(v) for v in value.tolist()]
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return value


def dumps(value, **kwargs) -> str:
    """``json.dumps`` of :func:`plain` ``(value)``, refusing NaN (``allow_nan=False``)."""
    return json.dumps(plain(value), allow_nan=False, **kwargs)
