"""The frame of every DVC stage script: exit codes, the ``motionhint`` logger, the stage's log in MLflow.

A stage script is ``parse_args(argv)`` plus ``run(args) -> int`` (the work, inside
:func:`motionhint.tracking.runs.stage_run`), and

    def main(argv=None) -> int:
        return stage_main(run, parse_args(argv))

    if __name__ == "__main__":
        stage_process(main, short=True)

:func:`stage_main` runs ``run`` and turns what it raises into the exit code DVC sees:

- a :class:`~motionhint.errors.MotionHintError` -> ``error: <message>`` on stderr and exit 2 (or the error's own
  ``exit_code``: a trainer stopped by SIGTERM / SIGINT after saving its resume state exits 143 / 130);
- Ctrl-C outside training (KeyboardInterrupt) -> ``error: interrupted (SIGINT)`` and exit 130;
- SIGTERM outside training: :class:`motionhint.tracking.runs.StageKilled` (a SystemExit, exit 143) passes through.

In every case the stage's MLflow run has already ended FINISHED / FAILED / KILLED (``stage_run`` does that, and
the parent run follows), and the atomic outputs the block was writing are gone, since the exception unwound
through them before it got here.

While ``run`` runs, the ``motionhint`` logger (every library module logs under it, ``logging.getLogger(__name__)``)
writes INFO and above to stderr, warnings as ``warning: ...`` and errors as ``error: ...`` (the same lines the
stages printed before), and, when tracking is on, to a log file that is attached to every MLflow run the stage
opened (artifact ``logs/<stage>.log``, the error that ended the stage included) once the stage is over.

This module imports the standard library only: a stage's start-up stays where bench/stage_startup.py measured it.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import gc
import json
import logging
import os
import sys
from pathlib import Path
from typing import Callable, Iterator, NoReturn

from motionhint.errors import MotionHintError

LOGGER = "motionhint"
LOG_ARTIFACT_DIR = "logs"
_FILE_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"

_active = 0          # stage_main calls running in this process (evaluate runs its further seeds through main)

# Set to a file path, every stage process appends one JSON line to it at exit: {"stage": $DVC_STAGE, "argv": [...],
# "cwd": ..., "reads": [absolute paths of the files it opened for reading and the folders it listed]}.
# tests/test_e2e.py compares them with the data deps each dvc.yaml stage declares. Readers that bypass Python's
# open (OpenCV's imread) announce their files with the audit event ``motionhint.read`` (motionhint.kitti).
READS_LOG_ENV = "MOTIONHINT_READS_LOG"
READ_EVENT = "motionhint.read"


class _StderrFormatter(logging.Formatter):
    """``warning: ...`` / ``error: ...`` / the message as it is (INFO): what the stages have always printed. The
    library's messages carry their prefix themselves (so that they read the same through Python's last-resort
    handler, motionhint.logs): a prefix is added only where the message has none."""

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        if record.levelno >= logging.ERROR and not text.startswith("error:"):
            return f"error: {text}"
        if logging.WARNING <= record.levelno < logging.ERROR and not text.startswith("warning:"):
            return f"warning: {text}"
        return text


def _tracking_on() -> bool:
    return os.environ.get("MOTIONHINT_TRACKING", "1") not in ("0", "off", "false")


def _stage_name() -> str:
    """``DVC_STAGE`` (``evaluate@monodepth2-baseline``), else the script's name (``evaluate``)."""
    name = os.environ.get("DVC_STAGE") or Path(sys.argv[0] if sys.argv and sys.argv[0] else "stage").stem
    return "".join(c if c.isalnum() or c in "@-_." else "_" for c in name) or "stage"


@contextlib.contextmanager
def stage_logging() -> Iterator[Path | None]:
    """Configure the ``motionhint`` logger for one stage; yields the log file (None when tracking is off).

    Handlers, level and the temporary log folder are removed again at the end, so that a stage called in-process
    (tests) leaves the interpreter's logging as it found it. A nested call (a stage run from a stage) adds nothing.
    """
    global _active
    if _active:
        _active += 1
        try:
            yield None
        finally:
            _active -= 1
        return
    logger = logging.getLogger(LOGGER)
    level = logger.level
    stderr = logging.StreamHandler(sys.stderr)          # the current stderr (a test's capture included)
    stderr.setFormatter(_StderrFormatter("%(message)s"))
    handlers: list[logging.Handler] = [stderr]
    folder = log_file = None
    if _tracking_on():
        import tempfile

        folder = Path(tempfile.mkdtemp(prefix="motionhint-stage-log-"))
        log_file = folder / f"{_stage_name()}.log"
        fh = logging.FileHandler(log_file, encoding="utf-8", delay=True)
        fh.setFormatter(logging.Formatter(_FILE_FORMAT))
        handlers.append(fh)
    logger.setLevel(logging.INFO)
    # the stage's handlers replace any installed before (motionhint.logs.configure, by the motionhint command
    # called in the same process), so that every message is written once, in the stage's format
    previous = list(logger.handlers)
    logger.handlers[:] = handlers
    _active = 1
    try:
        yield log_file
    finally:
        _active = 0
        logger.handlers[:] = previous
        for h in handlers:
            h.close()
        logger.setLevel(level)
        if folder is not None:
            import shutil

            shutil.rmtree(folder, ignore_errors=True)


def _runs_opened() -> int:
    """How many MLflow stage runs this process has opened (0 while motionhint.tracking is not even imported)."""
    tracking = sys.modules.get("motionhint.tracking.runs")
    return len(tracking.opened_runs()) if tracking is not None else 0


def _attach_log(log_file: Path | None, since: int) -> None:
    """The stage's log file as an artifact of every MLflow run opened since the ``since``-th (none: nothing to do,
    nothing imported)."""
    if log_file is None or not log_file.is_file() or _runs_opened() <= since:
        return
    from motionhint.tracking.runs import opened_runs

    for run in opened_runs()[since:]:
        run.log_artifact(log_file, LOG_ARTIFACT_DIR)


def stage_main(run: Callable[[argparse.Namespace], int | None], args: argparse.Namespace,
               hint: Callable[[], str] | None = None) -> int:
    """Run one stage, ``run(args)``, and return its exit code (see the module notes).

    ``hint``: a line printed after an error's message (e.g. where the README explains the input), built only when
    an error happens."""
    log = logging.getLogger(LOGGER)
    since = _runs_opened()
    with stage_logging() as log_file:
        try:
            try:
                return int(run(args) or 0)
            except MotionHintError as e:
                log.error("%s", e)
                if hint is not None:
                    log.info("%s", hint())
                return int(getattr(e, "exit_code", 2))
            except KeyboardInterrupt:
                log.error("interrupted (SIGINT)")
                return 130
        finally:
            _attach_log(log_file, since)


def record_reads(log: str) -> None:
    """Install an audit hook that collects what this process reads (see ``READS_LOG_ENV``); written at exit.
    A stage's child processes that read its inputs call it too (``run_sequence_isolated`` of the SLAM engine)."""
    reads: set[str] = set()
    write_flags = os.O_WRONLY | os.O_RDWR

    def hook(event: str, args: tuple) -> None:
        try:
            if event == "open":
                path, mode, flags = args
                if mode is not None and any(c in mode for c in "wax+"):
                    return
                if mode is None and flags is not None and flags & write_flags:
                    return
            elif event in ("os.listdir", "os.scandir", READ_EVENT):
                path = args[0] if args and args[0] is not None else "."
            else:
                return
            if not isinstance(path, int):
                reads.add(os.path.abspath(os.fsdecode(path)))
        except Exception:           # an audit hook that raises would fail the operation it watches
            pass

    def write() -> None:
        line = json.dumps({"stage": os.environ.get("DVC_STAGE"), "argv": sys.argv, "cwd": os.getcwd(),
                           "reads": sorted(reads)}) + "\n"
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        try:
            os.write(fd, line.encode())     # one write of an O_APPEND file: lines of processes do not mix
        finally:
            os.close(fd)

    atexit.register(write)
    sys.addaudithook(hook)


def stage_process(main: Callable[[], int], short: bool = False) -> NoReturn:
    """``if __name__ == "__main__":`` of a stage script: run ``main()`` and exit with its code.

    ``short``: a stage that trains nothing runs without cyclic garbage collection and freezes the heap before the
    interpreter exits (MLflow's and SQLAlchemy's imports build ~10^6 objects that every full collection walks;
    bench/stage_startup.py: CPU of the MLflow part -45 %, interpreter exit 2 s -> 0.1 s on the loaded 2-core
    machine).

    With ``MOTIONHINT_READS_LOG`` set, the process records the files it reads (``READS_LOG_ENV``)."""
    log = os.environ.get(READS_LOG_ENV)
    if log:
        record_reads(log)
    if short:
        gc.disable()
    rc = main()
    if short:
        gc.freeze()
    raise SystemExit(rc)
