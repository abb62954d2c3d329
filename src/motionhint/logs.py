"""The library's messages: every module that reports anything logs to ``logging.getLogger(__name__)``, a child of
the ``motionhint`` logger; progress bars stay tqdm (on stderr).

Nothing here runs on import. An entry point (the ``motionhint`` command; a stage) calls :func:`configure` once,
which gives the ``motionhint`` logger one handler writing ``%(message)s`` to the current ``sys.stderr`` at INFO:
the epoch lines, resumptions and warnings read as they always did. Unconfigured (a notebook, a test, a script
that imports the library), Python's last-resort handler prints WARNING and above to stderr, message only, so
warnings still show while INFO stays silent. Warning messages start with ``warning:`` themselves, as errors
start with ``error:``.
"""

from __future__ import annotations

import logging
import sys

__all__ = ["PACKAGE", "configure"]

PACKAGE = "motionhint"


class _StderrHandler(logging.StreamHandler):
    """A stream handler on whatever ``sys.stderr`` is when a record is written (pytest's capture included)."""

    def __init__(self) -> None:
        super().__init__()

    @property  # type: ignore[override]
    def stream(self):  # noqa: D401
        return sys.stderr

    @stream.setter
    def stream(self, value) -> None:  # StreamHandler.__init__ assigns it; the property always reads sys.stderr
        pass


def configure(level: int = logging.INFO) -> logging.Handler:
    """Install (once) the stderr handler of the ``motionhint`` logger at ``level`` and return it; a second call
    only sets the level."""
    log = logging.getLogger(PACKAGE)
    handler = next((h for h in log.handlers if isinstance(h, _StderrHandler)), None)
    if handler is None:
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("%(message)s"))
        log.addHandler(handler)
    handler.setLevel(level)
    log.setLevel(level)
    return handler
