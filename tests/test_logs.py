"""The library's messages go through logging: warnings reach stderr without any configuration (Python's
last-resort handler), INFO once an entry point has called motionhint.logs.configure()."""

from __future__ import annotations

import logging
import subprocess
import sys

import pytest

from motionhint import logs


def test_warnings_show_unconfigured_and_info_only_once_configured():
    code = ("import logging\n"
            "log = logging.getLogger('motionhint.somewhere')\n"
            "log.warning('warning: shown without configuration')\n"
            "log.info('not shown without configuration')\n"
            "from motionhint import logs\n"
            "logs.configure(); logs.configure()\n"
            "log.info('epoch 1/1: shown once configured')\n"
            "print(len(logging.getLogger('motionhint').handlers))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stderr.splitlines() == ["warning: shown without configuration", "epoch 1/1: shown once configured"]
    assert r.stdout.strip() == "1"          # configure() twice installs one handler


def test_configured_handler_writes_to_the_current_stderr(capsys):
    log = logging.getLogger(logs.PACKAGE)
    before = list(log.handlers), log.level
    try:
        logs.configure()
        logging.getLogger("motionhint.trainer_like").info("resumed %s", "here")
        assert "resumed here" in capsys.readouterr().err
        logs.configure(logging.WARNING)
        logging.getLogger("motionhint.trainer_like").info("quiet")
        assert "quiet" not in capsys.readouterr().err
    finally:
        log.handlers[:] = before[0]
        log.setLevel(before[1])


@pytest.mark.slow
def test_the_command_shows_the_library_s_warnings(tmp_path):
    """`motionhint tracking-init` against an unusable store warns (tracking never fails a command)."""
    bad = tmp_path / "file"
    bad.write_text("not a folder")
    r = subprocess.run([sys.executable, "-m", "motionhint", "tracking-init", "--uri", f"sqlite:///{bad}/x/mlflow.db"],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "warning: could not initialise the MLflow store" in r.stderr
