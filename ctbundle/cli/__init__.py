"""The ``ctbundle`` command line: each command parses its options and calls the library (:mod:`ctbundle.pipeline`)."""

from ._main import main, COMMANDS

__all__ = ["main", "COMMANDS"]
