"""Tracking against real MLflow stores: a SQLite file, a real server on 127.0.0.1, an unreachable and a locked store;
and the REST client a stage uses against a server, compared with MLflow's own client on the same server."""

import json
import os
import sqlite3
import subprocess
import sys
import textwrap
import time

import pytest

from mlflow_server import mlflow_server
from motionhint.tracking.clients import MlflowClientBackend, RestClient, RestError, open_client, uses_rest
from motionhint.tracking.runs import stage_runs

SCRIPT = textwrap.dedent("""
    from motionhint.tracking.runs import stage_run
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_real_server_receives_runs(project, server):
    # the module's server (one start-up, ~45 s under load, instead of two); this run's own pipeline id picks
    # its runs out of the others the module's tests send there
    r = _run(project, {"MLFLOW_TRACKING_URI": server, "DVC_STAGE": "ppnet@unpaired", "DVC_EXP_NAME": "real-server"})
    assert r.returncode == 0, r.stderr
    runs = [x for x in stage_runs(server) if x["tags"].get("motionhint.pipeline_id") == "real-server"]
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


@pytest.mark.slow
def test_locked_store_warns_and_finishes(project):
    db = project / "mlflow.db"
    # create the store first (in this process: the schema a stage run would create), then hold an exclusive
    # lock while the stage runs
    stage_runs(f"sqlite:///{db}")
    assert db.is_file()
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


# --------------------------------------------------------------------------------------------------------------
# MLflow's conventions, against a real server: tags, datasets, statuses, images, batches, DVC hashes
# --------------------------------------------------------------------------------------------------------------

STAGE_SCRIPT = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    import numpy as np
    from motionhint.fileio import atomic_dir
    from motionhint.tracking.runs import stage_run

    mode = sys.argv[1]
    with stage_run("train", params={"lr": 0.1}, dataset="data/ds") as run:
        for epoch in range(1200):                       # a per-epoch curve (PPnet trains 1200 epochs)
            run.log_metrics({"epoch": {"loss": 1.0 / (epoch + 1)}}, step=epoch)
        for step in range(3):
            run.log_image(np.full((8, 8, 3), 40 * step, np.uint8), "disparity", step=step)
        with atomic_dir("out/model") as tmp:
            (tmp / "weights.bin").write_bytes(bytes(range(256)) * 4)
            (tmp / "sub").mkdir()
            (tmp / "sub" / "info.json").write_text('{"a": 1}')
            if mode == "fail":
                raise RuntimeError("the stage failed")
            if mode == "wait":
                Path("started").touch()
                time.sleep(120)
        run.tag_output("out/model")
""")


def _git(cwd, *args):
    subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True,
                   env={**os.environ, "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
                        "GIT_COMMITTER_EMAIL": "t@t"})


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with mlflow_server(tmp_path_factory.mktemp("server")) as url:
        yield url


@pytest.fixture
def dvc_project(tmp_path):
    """A real git + DVC project: a dataset folder, a stage script, a dvc.yaml stage with it as a dep."""
    proj = tmp_path / "proj"
    (proj / "stages").mkdir(parents=True)
    (proj / "stages" / "train.py").write_text(STAGE_SCRIPT)
    ds = proj / "data" / "ds"
    (ds / "sequences" / "00").mkdir(parents=True)
    for i in range(3):
        (ds / "sequences" / "00" / f"{i:06d}.png").write_bytes(bytes([i]) * (100 + i))
    (ds / "calib.txt").write_text("P0: 1 0 0\n")
    (proj / "params.yaml").write_text("seed: 0\n")
    (proj / "dvc.yaml").write_text(textwrap.dedent("""
        stages:
          train:
            cmd: python stages/train.py ok
            deps: [stages/train.py, data/ds]
            outs: [out/model]
    """))
    (proj / ".gitignore").write_text("mlflow.db\nmlartifacts/\n")
    _git(proj, "init", "-q")
    subprocess.run([sys.executable, "-m", "dvc", "init", "-q"], cwd=proj, check=True, capture_output=True)
    _git(proj, "add", "-A")
    _git(proj, "commit", "-qm", "project")
    return proj


def _stage_env(url):
    env = {**os.environ, "MLFLOW_TRACKING_URI": url,
           "PATH": f"{os.path.dirname(sys.executable)}:{os.environ.get('PATH', '')}"}
    for k in ("DVC_ROOT", "DVC_STAGE", "DVC_EXP_NAME"):
        env.pop(k, None)
    return env


def _client(url):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=url)


def _runs_of(url, pid_prefix=None):
    return [r for r in stage_runs(url) if pid_prefix is None or r["tags"].get("motionhint.pipeline_id") == pid_prefix]


@pytest.mark.slow
def test_dvc_repro_run_has_mlflow_tags_dataset_and_output_hash_of_dvc_lock(dvc_project, server):
    import yaml

    env = _stage_env(server)
    r = subprocess.run([sys.executable, "-m", "dvc", "repro", "-q"], cwd=dvc_project, env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    lock = yaml.safe_load((dvc_project / "dvc.lock").read_text())["stages"]["train"]
    dep_md5 = next(d["md5"] for d in lock["deps"] if d["path"] == "data/ds")
    out_md5 = next(o["md5"] for o in lock["outs"] if o["path"] == "out/model")
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=dvc_project, capture_output=True,
                            text=True).stdout.strip()

    client = _client(server)
    st = next(x for x in stage_runs(server) if x["tags"].get("motionhint.kind") == "stage"
              and x["tags"].get("motionhint.pipeline_id", "").startswith(commit[:8]))
    t = st["tags"]
    assert st["name"] == "train" and t["mlflow.runName"] == "train"      # DVC_STAGE names the run
    assert t["mlflow.source.name"] == "stages/train.py" and t["mlflow.source.type"] == "LOCAL"
    assert t["mlflow.source.git.commit"] == commit and t["mlflow.user"]
    # the dataset column: the DVC hash of the dataset root, the value dvc.lock records for the dep
    run = client.get_run(st["run_id"])
    (inp,) = run.inputs.dataset_inputs
    assert inp.dataset.name == "data/ds" and inp.dataset.digest == dep_md5
    assert {(x.key, x.value) for x in inp.tags} == {("mlflow.data.context", "training")}
    # the output: its folder and the hash dvc.lock gives it
    assert t["motionhint.output.path"] == "out/model" and t["motionhint.output.dvc_md5"] == out_md5
    assert t["motionhint.output.nfiles"] == "2"
    # per-epoch curve: all 1200 points, sent in batches; images with steps (the UI's slider)
    hist = client.get_metric_history(st["run_id"], "epoch/loss")
    assert [m.step for m in hist] == list(range(1200)) and hist[-1].value == pytest.approx(1 / 1200)
    images = [a.path for a in client.list_artifacts(st["run_id"], "images")]
    assert sorted({p.split("+")[0] + "+" + p.split("+")[2] for p in images if p.endswith(".png")}) == \
        [f"images/disparity+{k}" for k in range(3)]
    parent = client.get_run(t["mlflow.parentRunId"])
    assert parent.info.status == "FINISHED" and st["status"] == "FINISHED"
    assert parent.data.tags["mlflow.source.name"] == "dvc repro"
    assert parent.data.tags["mlflow.source.git.commit"] == commit


@pytest.mark.slow
def test_metrics_are_sent_in_batches_with_one_separator(project, server, monkeypatch):
    from motionhint.tracking.runs import stage_run

    monkeypatch.chdir(project)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", server)
    monkeypatch.setenv("DVC_EXP_NAME", "batches")
    calls = []
    with stage_run("ppnet", params={"a": 1}) as run:
        real = run.client.log_batch

        def counting(*args, **kwargs):
            calls.append(len(kwargs.get("metrics") or []))
            return real(*args, **kwargs)

        run.client.log_batch = counting
        for epoch in range(1500):
            run.log_metrics({"train": {"loss": 1.0 / (epoch + 1)}, "val.loss": 2.0}, step=epoch)
        run.log_metrics({"09": {"t_err_pct": 1.5, "per_length": {"100": {"r_err": 0.1}}}})
    metric_calls = [n for n in calls if n]
    assert sum(metric_calls) == 3002 and len(metric_calls) <= 5, metric_calls     # not one request a point
    assert max(metric_calls) <= 1000
    m = _client(server).get_run(run.run_id).data.metrics
    assert set(m) == {"train/loss", "val/loss", "09/t_err_pct", "09/per_length/100/r_err"}


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["fail", "sigterm", "sigint"])
def test_failed_or_killed_stage_ends_its_parent_so(project, server, mode):
    """A failing stage ends FAILED, one stopped by SIGTERM or SIGINT KILLED; the parent follows; the atomic
    output of the stage is not left half-written; SIGTERM exits 143."""
    import signal

    script = project / "stages" / "train.py"
    script.parent.mkdir(exist_ok=True)
    script.write_text(STAGE_SCRIPT)
    (project / "data" / "ds").mkdir(parents=True)
    (project / "data" / "ds" / "f.txt").write_text("x")
    env = {**_stage_env(server), "DVC_EXP_NAME": f"exp-{mode}", "DVC_STAGE": "train"}
    # SIGINT back to its default in the child: a test run started in the background (`pytest ... &`) inherits
    # SIGINT ignored, and Python then never raises KeyboardInterrupt
    proc = subprocess.Popen([sys.executable, str(script), "fail" if mode == "fail" else "wait"], cwd=project,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        if mode != "fail":
            deadline = time.time() + 120
            while not (project / "started").exists():
                assert proc.poll() is None and time.time() < deadline, proc.communicate()[1][-2000:]
                time.sleep(0.1)
            proc.send_signal(signal.SIGTERM if mode == "sigterm" else signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    if mode == "fail":
        assert proc.returncode == 1 and "the stage failed" in err
    elif mode == "sigterm":
        assert proc.returncode == 143, err[-2000:]
    else:
        assert proc.returncode != 0 and "KeyboardInterrupt" in err
    assert not (project / "out").exists() or not any((project / "out").iterdir())    # nothing half-written
    runs = [x for x in stage_runs(server) if x["tags"].get("motionhint.pipeline_id") == f"exp-{mode}"]
    (st,) = [x for x in runs if x["tags"]["motionhint.kind"] == "stage"]
    (parent,) = [x for x in runs if x["tags"]["motionhint.kind"] == "pipeline"]
    want = "FAILED" if mode == "fail" else "KILLED"
    assert st["status"] == want and parent["status"] == want
    assert st["metrics"]["epoch/loss"] == pytest.approx(1 / 1200)          # what was logged before got there


@pytest.mark.slow
def test_trainer_interrupted_by_a_signal_ends_the_run_killed(project, server, monkeypatch):
    from motionhint.ssmvo.resume import TrainingInterrupted
    from motionhint.tracking.runs import stage_run

    monkeypatch.chdir(project)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", server)
    monkeypatch.setenv("DVC_EXP_NAME", "trainer-stopped")
    with pytest.raises(TrainingInterrupted):
        with stage_run("pretrain") as run:
            raise TrainingInterrupted("training stopped by SIGINT", signum=2)
    info = _client(server).get_run(run.run_id)
    assert info.info.status == "KILLED"
    assert _client(server).get_run(info.data.tags["mlflow.parentRunId"]).info.status == "KILLED"


@pytest.mark.slow
def test_dvc_hash_equals_what_dvc_add_records(tmp_path):
    """dvc_hash against real DVC on a folder with nested files, an empty file and a name that sorts oddly."""
    import yaml

    from motionhint.tracking.runs import dvc_hash

    _git(tmp_path, "init", "-q")
    subprocess.run([sys.executable, "-m", "dvc", "init", "-q"], cwd=tmp_path, check=True, capture_output=True)
    d = tmp_path / "folder"
    (d / "a" / "b").mkdir(parents=True)
    (d / "a" / "b" / "deep.bin").write_bytes(os.urandom(3000))
    (d / "a-b.txt").write_text("dash sorts before slash\n")
    (d / "empty").write_bytes(b"")
    (d / "Z.txt").write_text("capital\n")
    single = tmp_path / "single.txt"
    single.write_text("one file\n")
    for target in (d, single):
        r = subprocess.run([sys.executable, "-m", "dvc", "add", "-q", target.name], cwd=tmp_path,
                           capture_output=True, text=True, env=_stage_env(""))
        assert r.returncode == 0, r.stderr
        rec = yaml.safe_load((tmp_path / f"{target.name}.dvc").read_text())["outs"][0]
        mine = dvc_hash(target)
        assert mine["md5"] == rec["md5"] and mine["size"] == rec["size"]
        if target.is_dir():
            assert mine["nfiles"] == rec["nfiles"] == 4


def test_hash_cache_gives_dvcs_hash_and_rehashes_only_changed_files(tmp_path, monkeypatch):
    import motionhint.tracking.runs as tracking

    d = tmp_path / "data"
    (d / "s").mkdir(parents=True)
    for i in range(5):
        (d / "s" / f"{i}.bin").write_bytes(os.urandom(1000 + i))
    plain = tracking.dvc_hash(d)
    store = tmp_path / "cache" / "hashes.json"
    cache = tracking.HashCache(store)
    assert tracking.dvc_hash(d, cache) == plain
    cache.save()
    read = []
    real = tracking._file_md5
    monkeypatch.setattr(tracking, "_file_md5", lambda p: read.append(os.path.basename(p)) or real(p))
    again = tracking.HashCache(store)
    assert tracking.dvc_hash(d, again) == plain and read == []          # every file from the cache
    (d / "s" / "3.bin").write_bytes(os.urandom(1003))                   # same size, new bytes and mtime
    (d / "s" / "0.bin").unlink()
    changed = tracking.dvc_hash(d, again)
    assert read == ["3.bin"]
    monkeypatch.setattr(tracking, "_file_md5", real)
    assert changed == tracking.dvc_hash(d) != plain
    again.save()
    import json

    kept = json.loads(store.read_text())["files"]
    assert len(kept) == 4 and not any(k.endswith("0.bin") for k in kept)   # the deleted file's entry dropped
    store.write_text("not json")
    assert tracking.dvc_hash(d, tracking.HashCache(store)) == changed      # a broken cache is only a miss


# --------------------------------------------------------------------------------------------------------------
# The REST client against MLflow's own client on the real server: the same stage, logged through each, records
# the same run (tags, params, metric histories, dataset input, artifacts byte for byte, statuses)
# --------------------------------------------------------------------------------------------------------------

CLIENT_STAGE = textwrap.dedent("""
    import sys
    import numpy as np
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from motionhint.tracking.runs import stage_run

    with stage_run("evaluate", params={"eval": {"align": "7dof", "seqs": [9, 10]}, "seed": 3},
                   tags={"system": "monodepth2", "setup": None}, dataset="data/ds",
                   dataset_context="evaluation") as run:
        for step in range(5):
            run.log_metrics({"train": {"loss": 1.0 / (step + 1)}, "val.ate": 2.0 - step / 10}, step=step)
        run.log_metrics({"09": {"t_err_pct": 4.25}})
        run.log_artifact("out/metrics.json", "metrics")
        run.log_artifact("out/plots", "plots")
        run.log_dict({"b": [1, 2], "a": "x"}, "summary/info.json")
        run.log_dict({"b": [1, 2], "a": "x"}, "summary/info.yaml")
        fig, ax = plt.subplots(figsize=(2, 2), dpi=50)
        ax.plot([0, 1, 2], [1, 0, 1])
        run.log_figure(fig, "trajectory.png")
        run.log_image(np.arange(48, dtype=np.uint8).reshape(4, 4, 3), "preview")
        for step in range(2):
            run.log_image(np.full((6, 6, 3), 60 * step, np.uint8), "disparity", step=step)
        run.tag_output("out/plots", kind="plots")
        run.set_tags({"motionhint.note": "done"})
    print("client:", type(run.client).__name__, "mlflow imported:", "mlflow" in sys.modules)
""")


@pytest.fixture
def logging_project(tmp_path):
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    (tmp_path / "params.yaml").write_text("seed: 0\n")
    (tmp_path / "data" / "ds" / "sub").mkdir(parents=True)
    (tmp_path / "data" / "ds" / "a.txt").write_text("a")
    (tmp_path / "data" / "ds" / "sub" / "b.bin").write_bytes(bytes(range(50)))
    (tmp_path / "out" / "plots" / "09").mkdir(parents=True)
    (tmp_path / "out" / "metrics.json").write_text('{"ate": 1.5}')
    (tmp_path / "out" / "plots" / "09" / "xy.svg").write_text("<svg/>")
    (tmp_path / "out" / "plots" / "index.txt").write_text("09\n")
    return tmp_path


def _log(logging_project, url, pipeline, client_env):
    env = {"PATH": os.environ["PATH"], "HOME": str(logging_project), "MLFLOW_TRACKING_URI": url,
           "DVC_EXP_NAME": pipeline, "DVC_STAGE": "evaluate@monodepth2-baseline", "USER": "tester",
           "PYTHONPATH": os.environ.get("PYTHONPATH", ""), **client_env}
    r = subprocess.run([sys.executable, "-c", CLIENT_STAGE], cwd=logging_project, env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "warning" not in r.stderr.lower(), r.stderr
    return r.stdout


def _tree(client, run_id, path=None):
    out = []
    for a in client.list_artifacts(run_id, path):
        out += _tree(client, run_id, a.path) if a.is_dir else [a.path]
    return out


def _snapshot(url, pipeline, tmp):
    from mlflow.tracking import MlflowClient

    c = MlflowClient(url)
    exp = c.get_experiment_by_name("motionhint")
    runs = c.search_runs([exp.experiment_id], filter_string=f"tags.`motionhint.pipeline_id` = '{pipeline}'")
    (stage,) = [r for r in runs if r.data.tags["motionhint.kind"] == "stage"]
    (parent,) = [r for r in runs if r.data.tags["motionhint.kind"] == "pipeline"]
    rid = stage.info.run_id
    tags = {k: v for k, v in stage.data.tags.items() if k not in ("mlflow.parentRunId", "motionhint.pipeline_id")}
    files = sorted(_tree(c, rid))
    series = sorted(p.split("+")[0] + "+" + p.split("+")[2] + "+" + p.rsplit(".", 1)[1]
                    for p in files if p.startswith("images/"))
    plain = [p for p in files if not p.startswith("images/")]
    local = c.download_artifacts(rid, "", dst_path=str(tmp))
    contents = {p: open(f"{local}/{p}", "rb").read() for p in plain}
    history = {k: [(m.step, m.value) for m in c.get_metric_history(rid, k)] for k in stage.data.metrics}
    (inp,) = stage.inputs.dataset_inputs
    return {
        "status": (stage.info.status, parent.info.status), "name": stage.info.run_name,
        "user": stage.info.user_id, "ended": stage.info.end_time is not None and parent.info.end_time is not None,
        "parent_is_parent": stage.data.tags["mlflow.parentRunId"] == parent.info.run_id,
        "tags": tags, "params": stage.data.params, "history": history, "image_series": series,
        "contents": contents,
        "dataset": (inp.dataset.name, inp.dataset.digest, inp.dataset.source_type, inp.dataset.source,
                    sorted((t.key, t.value) for t in inp.tags)),
        "parent_tags": {k: v for k, v in parent.data.tags.items()
                        if k not in ("mlflow.runName", "motionhint.pipeline_id")},
    }


@pytest.mark.slow
def test_rest_client_records_what_mlflows_client_records(logging_project, server, tmp_path):
    out_rest = _log(logging_project, server, "via-rest", {})
    out_mlflow = _log(logging_project, server, "via-mlflow", {"MOTIONHINT_MLFLOW_CLIENT": "mlflow"})
    # the REST stage ran without MLflow in the process but for the image series (handed to MLflow's client)
    assert "client: RestClient" in out_rest and "client: MlflowClientBackend" in out_mlflow
    rest = _snapshot(server, "via-rest", tmp_path / "rest")
    ref = _snapshot(server, "via-mlflow", tmp_path / "mlflow")
    for key in ref:
        assert rest[key] == ref[key], key
    # and what they record is what the stage logged
    assert ref["status"] == ("FINISHED", "FINISHED") and ref["ended"] and ref["parent_is_parent"]
    assert ref["params"] == {"eval.align": "7dof", "eval.seqs": "[9, 10]", "seed": "3"}
    assert ref["history"]["train/loss"] == [(s, 1.0 / (s + 1)) for s in range(5)]
    assert ref["history"]["09/t_err_pct"] == [(0, 4.25)]
    uri = (logging_project / "data" / "ds").resolve().as_uri()
    assert ref["dataset"][2:] == ("local", json.dumps({"uri": uri}),
                                  [("mlflow.data.context", "evaluation")])
    assert sorted(ref["contents"]) == ["metrics/metrics.json", "plots/09/xy.svg", "plots/index.txt",
                                       "preview.png", "summary/info.json", "summary/info.yaml", "trajectory.png"]
    assert ref["contents"]["summary/info.json"] == json.dumps({"b": [1, 2], "a": "x"}, indent=2).encode()
    assert ref["image_series"] == ["images/disparity+0+png", "images/disparity+0+webp",
                                   "images/disparity+1+png", "images/disparity+1+webp"]
    assert ref["tags"]["motionhint.plots.path"] == "out/plots" and ref["tags"]["mlflow.user"] == "tester"
    assert "motionhint.setup" not in ref["tags"] and ref["tags"]["motionhint.system"] == "monodepth2"


@pytest.mark.slow
def test_rest_client_names_what_the_server_refused(server):
    c = RestClient(server)
    assert c.experiment_id("no-such-experiment-here") is None
    with pytest.raises(RestError, match="RESOURCE_DOES_NOT_EXIST|INVALID_PARAMETER_VALUE") as e:
        c.set_tag("0" * 32, "k", "v")
    assert "runs/set-tag" in str(e.value)
    with pytest.raises(RestError, match="UNREACHABLE"):
        RestClient("http://127.0.0.1:9").experiment_id("x")


@pytest.mark.slow
def test_the_client_is_chosen_by_the_uri(monkeypatch, tmp_path):
    assert uses_rest("http://127.0.0.1:5000") and uses_rest("https://mlflow.example.org/prefix")
    assert not uses_rest(f"sqlite:///{tmp_path}/m.db") and not uses_rest("databricks")
    monkeypatch.setenv("MOTIONHINT_MLFLOW_CLIENT", "mlflow")
    assert not uses_rest("http://127.0.0.1:5000")
    assert isinstance(open_client(f"sqlite:///{tmp_path}/m.db"), MlflowClientBackend)


@pytest.mark.slow
def test_a_stage_that_logs_to_a_server_does_not_import_mlflow(logging_project, server):
    code = ("import sys\nfrom motionhint.tracking.runs import stage_run\n"
            "with stage_run('report', params={'a': 1}) as run:\n    run.log_metrics({'x': 1.0})\n"
            "    run.log_artifact('out/metrics.json')\nprint(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('mlflow', 'sqlalchemy', 'pandas')))")
    r = subprocess.run([sys.executable, "-c", code], cwd=logging_project, capture_output=True, text=True,
                       timeout=120,
                       env={**os.environ, "MLFLOW_TRACKING_URI": server, "DVC_EXP_NAME": "light"})
    assert r.returncode == 0 and "warning" not in r.stderr.lower(), r.stderr
    assert r.stdout.strip().splitlines()[-1] == "[]", r.stdout
