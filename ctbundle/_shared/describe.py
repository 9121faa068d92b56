"""Text for the ``describe()`` methods of the results: (label, text) lines, a value or ``n/a``."""

from __future__ import annotations


def fmt(value, spec: str = ".3f", unit: str = "") -> str:
    """``value`` formatted with ``spec`` and ``unit``, or ``n/a`` where it is None or NaN."""
    return "n/a" if value is None or value != value else f"{value:{spec}}{unit}"


def as_text(lines) -> str:
    """(label, text) lines as the command line prints them: the label in a column of 12."""
    return "\n".join(f"{label:<12} {text}" for label, text in lines)
