"""The REST client against MLflow's own client on one real server: the same stage, logged through each, records
the same run (tags, params, metric histories, dataset input, artifacts byte for byte, statuses)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from mlflow_server import mlflow_server
from motionhint.tracking_clients import MlflowClientBackend, RestClient, RestError, open_client, uses_rest

STAGE = textwrap.dedent("""
    import sys
    import numpy as np
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from motionhint.tracking import stage_run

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


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with mlflow_server(tmp_path_factory.mktemp("server")) as url:
        yield url


@pytest.fixture
def project(tmp_path):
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


def _log(project, url, pipeline, client_env):
    env = {"PATH": __import__("os").environ["PATH"], "HOME": str(project), "MLFLOW_TRACKING_URI": url,
           "DVC_EXP_NAME": pipeline, "DVC_STAGE": "evaluate@monodepth2-baseline", "USER": "tester",
           "PYTHONPATH": __import__("os").environ.get("PYTHONPATH", ""), **client_env}
    r = subprocess.run([sys.executable, "-c", STAGE], cwd=project, env=env, capture_output=True, text=True,
                       timeout=300)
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


def test_rest_client_records_what_mlflows_client_records(project, server, tmp_path):
    out_rest = _log(project, server, "via-rest", {})
    out_mlflow = _log(project, server, "via-mlflow", {"MOTIONHINT_MLFLOW_CLIENT": "mlflow"})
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
    assert ref["dataset"][2:] == ("local", json.dumps({"uri": (project / "data" / "ds").resolve().as_uri()}),
                                  [("mlflow.data.context", "evaluation")])
    assert sorted(ref["contents"]) == ["metrics/metrics.json", "plots/09/xy.svg", "plots/index.txt",
                                       "preview.png", "summary/info.json", "summary/info.yaml", "trajectory.png"]
    assert ref["contents"]["summary/info.json"] == json.dumps({"b": [1, 2], "a": "x"}, indent=2).encode()
    assert ref["image_series"] == ["images/disparity+0+png", "images/disparity+0+webp",
                                   "images/disparity+1+png", "images/disparity+1+webp"]
    assert ref["tags"]["motionhint.plots.path"] == "out/plots" and ref["tags"]["mlflow.user"] == "tester"
    assert "motionhint.setup" not in ref["tags"] and ref["tags"]["motionhint.system"] == "monodepth2"


def test_rest_client_names_what_the_server_refused(server):
    c = RestClient(server)
    assert c.experiment_id("no-such-experiment-here") is None
    with pytest.raises(RestError, match="RESOURCE_DOES_NOT_EXIST|INVALID_PARAMETER_VALUE") as e:
        c.set_tag("0" * 32, "k", "v")
    assert "runs/set-tag" in str(e.value)
    with pytest.raises(RestError, match="UNREACHABLE"):
        RestClient("http://127.0.0.1:9").experiment_id("x")


def test_the_client_is_chosen_by_the_uri(monkeypatch, tmp_path):
    assert uses_rest("http://127.0.0.1:5000") and uses_rest("https://mlflow.example.org/prefix")
    assert not uses_rest(f"sqlite:///{tmp_path}/m.db") and not uses_rest("databricks")
    monkeypatch.setenv("MOTIONHINT_MLFLOW_CLIENT", "mlflow")
    assert not uses_rest("http://127.0.0.1:5000")
    assert isinstance(open_client(f"sqlite:///{tmp_path}/m.db"), MlflowClientBackend)


def test_a_stage_that_logs_to_a_server_does_not_import_mlflow(project, server):
    code = ("import sys\nfrom motionhint.tracking import stage_run\n"
            "with stage_run('report', params={'a': 1}) as run:\n    run.log_metrics({'x': 1.0})\n"
            "    run.log_artifact('out/metrics.json')\nprint(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('mlflow', 'sqlalchemy', 'pandas')))")
    r = subprocess.run([sys.executable, "-c", code], cwd=project, capture_output=True, text=True, timeout=120,
                       env={**__import__("os").environ, "MLFLOW_TRACKING_URI": server, "DVC_EXP_NAME": "light"})
    assert r.returncode == 0 and "warning" not in r.stderr.lower(), r.stderr
    assert r.stdout.strip().splitlines()[-1] == "[]", r.stdout
