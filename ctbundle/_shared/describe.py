"""Text for the ``describe()`` methods of the results: (label, text) lines, a value or ``n/a``."""

from __future__ import annotations

import math


def fmt(value, spec: str = ".3f", unit: str = "") -> str:
    """``value`` formatted with ``spec`` and ``unit``, or ``n/a`` where it is None or NaN."""
    return "n/a" if value is None or value != value else f"{value:{spec}}{unit}"


def pm(value, err, unit: str = "", spec: str = ".3f") -> str:
    """``value +- err unit``, both rounded to what the error bar can be trusted to: the error to one significant
    digit (two where that digit is 1), the value to the same decimal place; ``value`` with ``spec`` where there is
    no error bar (None or NaN), ``n/a`` where there is no value.

    >>> pm(48.5317, 0.43, " deg"), pm(0.26524, 0.0013, " rad/mm"), pm(1234.0, 37.0), pm(2.5, float("nan"), " mm")
    ('48.5 +- 0.4 deg', '0.2652 +- 0.0013 rad/mm', '1230 +- 40', '2.500 mm')
    """
    if value is None or value != value:
        return "n/a"
    if err is None or err != err or err <= 0 or err == float("inf"):
        return f"{value:{spec}}{unit}"
    exponent = math.floor(math.log10(err))
    decimals = -exponent + (1 if round(err / 10.0**exponent) == 1 else 0)
    if decimals > 0:
        return f"{value:.{decimals}f} +- {err:.{decimals}f}{unit}"
    step = 10.0 ** (-decimals)
    return f"{round(value / step) * step:.0f} +- {round(err / step) * step:.0f}{unit}"


def as_text(lines) -> str:
    """(label, text) lines as the command line prints them: the label in a column of 12."""
    return "\n".join(f"{label:<12} {text}" for label, text in lines)
