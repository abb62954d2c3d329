"""Tracking against real MLflow stores: a SQLite file, a real server on 127.0.0.1, an unreachable and a locked store."""

import os
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from mlflow_server import mlflow_server
from motionhint.tracking import stage_runs

SCRIPT = textwrap.dedent("""
    from motionhint.tracking import stage_run
    with stage_run("ppnet", params={"train": {"lr": 0.001, "epochs": 3}}, tags={"setup": "unpaired"}) as run:
        for step in range(3):
            run.log_metrics({"loss": 1.0 / (step + 1)}, step=step)
    print("stage finished")
""")


def _run(cwd, env_extra, timeout=120):
    env = {**os.environ, **env_extra}
    env.pop("DVC_ROOT", None)
    return subprocess.run([sys.executable, "-c", SCRIPT], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture
def project(tmp_path):
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    (tmp_path / "params.yaml").write_text("seed: 0\n")
    return tmp_path


def test_sqlite_store_parent_and_stage_runs(project):
    env = {"MLFLOW_TRACKING_URI": "", "DVC_EXP_NAME": "exp-one", "DVC_STAGE": "ppnet@unpaired"}
    r = _run(project, env)
    assert r.returncode == 0, r.stderr
    r = _run(project, {**env, "DVC_STAGE": "ppnet@paired"})
    assert r.returncode == 0, r.stderr
    runs = stage_runs(f"sqlite:///{project / 'mlflow.db'}")
    parents = [x for x in runs if x["tags"].get("motionhint.kind") == "pipeline"]
    stages = [x for x in runs if x["tags"].get("motionhint.kind") == "stage"]
    assert len(parents) == 1 and parents[0]["name"] == "exp-one"
    assert sorted(x["name"] for x in stages) == ["ppnet@paired", "ppnet@unpaired"]
    for s in stages:
        assert s["tags"]["mlflow.parentRunId"] == parents[0]["run_id"]
        assert s["tags"]["motionhint.setup"] == "unpaired"
        assert len(s["tags"]["motionhint.params_hash"]) == 12
        assert s["params"]["train.lr"] == "0.001"
        assert s["metrics"]["loss"] == pytest.approx(1 / 3)
        assert s["status"] == "FINISHED"


def test_real_server_receives_runs(project, tmp_path_factory):
    work = tmp_path_factory.mktemp("server")
    with mlflow_server(work) as url:
        r = _run(project, {"MLFLOW_TRACKING_URI": url, "DVC_STAGE": "ppnet@unpaired"})
        assert r.returncode == 0, r.stderr
        runs = stage_runs(url)
    names = {x["name"] for x in runs}
    assert "ppnet@unpaired" in names
    st = next(x for x in runs if x["name"] == "ppnet@unpaired")
    assert st["tags"]["motionhint.stage"] == "ppnet" and st["metrics"]["loss"] == pytest.approx(1 / 3)
    assert not (project / "mlflow.db").exists()


def test_unreachable_store_warns_and_finishes(project):
    t0 = time.time()
    r = _run(project, {"MLFLOW_TRACKING_URI": "http://127.0.0.1:9"})
    assert r.returncode == 0, r.stderr
    assert "stage finished" in r.stdout
    assert "warning: MLflow" in r.stderr
    assert time.time() - t0 < 90


def test_locked_store_warns_and_finishes(project):
    db = project / "mlflow.db"
    # create the store first, then hold an exclusive lock while the stage runs
    assert _run(project, {"MLFLOW_TRACKING_URI": ""}).returncode == 0
    con = sqlite3.connect(db, timeout=1, isolation_level=None)
    con.execute("BEGIN EXCLUSIVE")
    try:
        r = _run(project, {"MLFLOW_TRACKING_URI": ""}, timeout=300)
    finally:
        con.execute("ROLLBACK")
        con.close()
    assert r.returncode == 0, r.stderr
    assert "stage finished" in r.stdout
    assert "warning: MLflow" in r.stderr
