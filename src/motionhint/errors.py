"""Errors that users see: each names the file (and line, where one applies) and what is wrong."""

from __future__ import annotations

from pathlib import Path


class MotionHintError(Exception):
    """A user-facing error. The CLI prints ``error: <message>`` and exits with status 2."""

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        self.reason = message
        where = ""
        if self.path is not None:
            where = self.path if line is None else f"{self.path}:{line}"
            where += ": "
        super().__init__(where + message)


class ParamsError(MotionHintError):
    """A bad value in params.yaml (unknown key, wrong type, impossible value)."""


class FormatError(MotionHintError):
    """A malformed input file (trajectory, calib, times, checkpoint...)."""


class DatasetError(MotionHintError):
    """A dataset that is missing files or has inconsistent content."""


class CheckpointError(MotionHintError):
    """A checkpoint that cannot be loaded (wrong keys, wrong shapes, truncated)."""
