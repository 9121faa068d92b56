"""One rule for what a stage finds on the way.

Every function that returns a result with ``warnings`` (reading a volume, a phantom, tracking,
measuring a bundle or a radiogram) stores each finding there, with the flag it puts on the
results in ``flags`` where it qualifies a number, and issues each finding once, at the end of the
call, as a :class:`CtbundleWarning` (a ``UserWarning``): a Python user sees it, a test pins it with
``pytest.warns(CtbundleWarning, match=...)``, and the command line prints it as
``ctbundle: warning: ...``.
"""

from __future__ import annotations

import warnings


class CtbundleWarning(UserWarning):
    """A finding of a ctbundle stage; the same text is in its result's ``warnings``."""


class Findings:
    """The messages and flags a stage collects: ``add(message, flag)``, then ``issue()``."""

    def __init__(self, messages=(), flags=()):
        self.messages: list[str] = list(messages)
        self.flags: list[str] = list(flags)

    def add(self, message: str, flag: str | None = None) -> None:
        self.messages.append(message)
        if flag is not None and flag not in self.flags:
            self.flags.append(flag)


def issue(messages, stacklevel: int = 3) -> None:
    """Issue each message as a :class:`CtbundleWarning`; ``stacklevel`` 3 names the caller of the
    public function that calls this."""
    for message in messages:
        warnings.warn(message, CtbundleWarning, stacklevel=stacklevel)
