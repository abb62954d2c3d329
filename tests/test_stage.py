"""motionhint.stage: the frame every stage script runs in (exit codes, MLflow status, the logger and its log file)."""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
from pathlib import Path

import pytest

from motionhint.errors import FormatError, MotionHintError
from motionhint.stage import LOGGER, stage_main

ROOT = Path(__file__).resolve().parents[1]


def _runs(uri: str) -> list[dict]:
    from motionhint.tracking.runs import stage_runs

    return [r for r in stage_runs(uri) if r["tags"].get("motionhint.kind") == "stage"]


@pytest.fixture
def store(tmp_path, monkeypatch):
    """A real sqlite MLflow store in a throw-away project folder (cwd)."""
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv("MOTIONHINT_TRACKING", "1")
    monkeypatch.setenv("DVC_EXP_NAME", "stage-main")
    monkeypatch.setenv("DVC_STAGE", "demo@x")
    return uri


def test_an_error_prints_its_message_exits_2_and_leaves_logging_as_it_was(monkeypatch, capsys):
    monkeypatch.setenv("MOTIONHINT_TRACKING", "0")
    logger = logging.getLogger(LOGGER)
    handlers, level = list(logger.handlers), logger.level

    def run(args):
        logging.getLogger("motionhint.somewhere").warning("half of %s", "it")
        raise FormatError("expected 12 numbers, got 11", "traj.txt", 3)

    rc = stage_main(run, argparse.Namespace(), hint=lambda: "(see README.md)")
    err = capsys.readouterr().err
    assert rc == 2
    assert err.splitlines() == ["warning: half of it", "error: traj.txt:3: expected 12 numbers, got 11",
                                "(see README.md)"]
    assert logger.handlers == handlers and logger.level == level


def test_exit_codes_of_an_interrupted_trainer_and_of_ctrl_c(monkeypatch, capsys):
    monkeypatch.setenv("MOTIONHINT_TRACKING", "0")

    class Stopped(MotionHintError):           # as motionhint.ssmvo.resume.TrainingInterrupted carries it
        exit_code = 130

    def stopped(args):
        raise Stopped("training stopped by SIGINT at epoch 1, step 2")

    def ctrl_c(args):
        raise KeyboardInterrupt

    assert stage_main(stopped, argparse.Namespace()) == 130
    assert "error: training stopped by SIGINT" in capsys.readouterr().err
    assert stage_main(ctrl_c, argparse.Namespace()) == 130
    assert capsys.readouterr().err == "error: interrupted (SIGINT)\n"
    assert stage_main(lambda args: None, argparse.Namespace()) == 0


def test_runs_end_failed_or_killed_and_carry_the_stage_log(store, tmp_path, capsys):
    from mlflow.tracking import MlflowClient

    from motionhint.tracking.runs import stage_run

    def failing(args):
        with stage_run("demo", params={"a": 1}) as run:
            logging.getLogger("motionhint.demo").info("step one done")
            run.log_metrics({"x": 1.0})
            raise MotionHintError("the input is bad", "in.txt")

    def interrupted(args):
        with stage_run("demo", params={"a": 2}):
            raise KeyboardInterrupt

    assert stage_main(failing, argparse.Namespace()) == 2
    assert stage_main(interrupted, argparse.Namespace()) == 130
    runs = sorted(_runs(store), key=lambda r: r["params"]["a"])
    assert [r["status"] for r in runs] == ["FAILED", "KILLED"]
    client = MlflowClient(tracking_uri=store)
    arts = [a.path for a in client.list_artifacts(runs[0]["run_id"], "logs")]
    assert arts == ["logs/demo@x.log"]
    local = client.download_artifacts(runs[0]["run_id"], "logs/demo@x.log", str(tmp_path))
    text = Path(local).read_text()
    assert "INFO motionhint.demo: step one done" in text
    assert "ERROR motionhint: in.txt: the input is bad" in text            # the error that ended the stage
    assert "step one done" in capsys.readouterr().err


def test_a_stage_script_runs_as_a_process_and_as_a_module(tmp_path):
    """``python stages/report.py`` (dvc.yaml) and ``stages.report`` (tests) are the same code."""
    import stages.report as report

    assert report.main.__module__ == "stages.report"
    out = subprocess.run([sys.executable, str(ROOT / "stages" / "report.py"), "--table", "t", "--params",
                          str(tmp_path / "none.yaml")], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                         env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT / "src"), "MOTIONHINT_TRACKING": "0"})
    assert out.returncode == 2 and out.stderr == f"error: {tmp_path / 'none.yaml'}: params file not found\n"
