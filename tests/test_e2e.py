"""The whole DAG under test (smoke profile), in a fresh git + DVC copy of the project.

Marked slow: CI runs it; `make test-fast` skips it.
"""

from __future__ import annotations

import filecmp
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from mlflow_server import mlflow_server
from motionhint.tracking import stage_runs

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _env(extra=None):
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}",
           "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@example.com", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@example.com", "PYTHONHASHSEED": "0"}
    env.pop("DVC_ROOT", None)
    env.pop("MLFLOW_TRACKING_URI", None)
    env.update(extra or {})
    return env


def sh(cmd, cwd, env=None, check=True, timeout=1800):
    r = subprocess.run(cmd, cwd=cwd, env=env or _env(), capture_output=True, text=True, timeout=timeout,
                       shell=isinstance(cmd, str))
    if check and r.returncode != 0:
        raise AssertionError(f"{cmd} failed ({r.returncode}):\nSTDOUT:\n{r.stdout[-6000:]}\nSTDERR:\n{r.stderr[-6000:]}")
    return r


def make_copy(dest: Path) -> Path:
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split("\n")
    for f in filter(None, files):
        src = ROOT / f
        if src.is_file():
            (dest / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / f)
    sh(["git", "init", "-q"], dest)
    sh([sys.executable, "-m", "motionhint", "profile", "smoke"], dest)
    sh(["git", "add", "-A"], dest)
    sh(["git", "commit", "-qm", "smoke copy"], dest)
    return dest


def stage_names(cwd: Path) -> list[str]:
    out = sh([sys.executable, "-m", "dvc", "stage", "list", "--names-only"], cwd).stdout
    return [line.strip() for line in out.splitlines() if line.strip()]


def changed_stages(cwd: Path) -> set[str]:
    out = sh([sys.executable, "-m", "dvc", "status", "--json"], cwd).stdout
    return set(json.loads(out or "{}"))


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    proj = make_copy(tmp_path_factory.mktemp("e2e") / "proj")
    work = tmp_path_factory.mktemp("mlflow")
    with mlflow_server(work) as url:
        r = sh([sys.executable, "-m", "dvc", "repro"], proj, env=_env({"MLFLOW_TRACKING_URI": url}))
        runs = stage_runs(url)
    # a snapshot of the results of the first run, before later tests change the workspace
    snap = tmp_path_factory.mktemp("snapshot")
    shutil.copytree(proj / "metrics", snap / "metrics")
    shutil.copytree(proj / "reports", snap / "reports")
    return proj, r, runs, snap


def test_every_table_and_figure_has_numbers(smoke):
    proj, _, _, _ = smoke
    params = yaml.safe_load((proj / "params.yaml").read_text())
    for name, rows in params["report"]["tables"].items():
        md = (proj / "reports" / f"{name}.md").read_text()
        ours = md.split("#### This pipeline")[1].split("####")[0]
        body = [line for line in ours.splitlines() if line.startswith("|")][2:]
        assert len(body) == len(rows)
        for line in body:
            cells = [c.strip() for c in line.strip("|").split("|")][2:8]
            for c in cells:
                assert re.fullmatch(r"(\*\*|<u>)?-?\d+\.\d+(\*\*|</u>)?", c), f"{name}: cell {c!r} in {line}"
        assert (proj / "reports" / f"{name}.tex").read_text().count("\\textbf") >= 6
    for fig in ("synthetic_preview.png", "fig1_trajectories.png", "training_curves.png", "ppnet_unpaired.png"):
        assert (proj / "reports" / "figures" / fig).stat().st_size > 1000, fig
    assert "table1" in (proj / "reports" / "README.md").read_text()


def test_mlflow_has_a_run_for_every_stage(smoke):
    proj, _, runs, _ = smoke
    names = set(stage_names(proj))
    logged = {r["tags"].get("motionhint.dvc_stage") for r in runs if r["tags"].get("motionhint.kind") == "stage"}
    assert names <= logged, f"stages without an MLflow run: {sorted(names - logged)}"
    parents = [r for r in runs if r["tags"].get("motionhint.kind") == "pipeline"]
    assert len(parents) == 1
    for r in runs:
        if r["tags"].get("motionhint.kind") == "stage":
            assert r["tags"]["mlflow.parentRunId"] == parents[0]["run_id"]
            assert r["tags"]["motionhint.git_commit"] != "unknown"
            assert len(r["tags"]["motionhint.params_hash"]) == 12
    ft = [r for r in runs if r["tags"].get("motionhint.stage") == "finetune"]
    assert {r["tags"]["motionhint.ablation"] for r in ft} == set(
        yaml.safe_load((proj / "params.yaml").read_text())["ablations"])
    ev = [r for r in runs if r["tags"].get("motionhint.stage") == "evaluate"]
    assert any(k.endswith("ate_m") for r in ev for k in r["metrics"])


def test_second_repro_runs_nothing(smoke):
    proj, _, _, _ = smoke
    r = sh([sys.executable, "-m", "dvc", "repro"], proj)
    assert "Running stage" not in r.stdout
    assert changed_stages(proj) == set()


def test_one_ablation_change_reruns_only_its_branch(smoke):
    proj, _, _, _ = smoke
    params_path = proj / "params.yaml"
    original = params_path.read_text()
    params = yaml.safe_load(original)
    params["ablations"]["monodepth2-no_mlra"]["threshold"] = 0.9
    params_path.write_text(json.dumps(params, indent=1))   # JSON is YAML; strings stay quoted
    try:
        assert changed_stages(proj) == {"finetune@monodepth2-no_mlra"}
        dry = sh([sys.executable, "-m", "dvc", "repro", "--dry"], proj).stdout
        assert set(re.findall(r"Running stage '([^']+)'", dry)) == {"finetune@monodepth2-no_mlra"}
    finally:
        params_path.write_text(original)
    assert changed_stages(proj) == set()
    # the same change as an experiment: exactly its branch runs (fine-tune, evaluation, its table)
    sh(["git", "add", "-A"], proj)
    sh(["git", "commit", "-qm", "smoke results", "--allow-empty"], proj)
    r = sh([sys.executable, "-m", "dvc", "exp", "run", "-n", "thr09", "-S",
            "ablations.monodepth2-no_mlra.threshold=0.9"], proj)
    ran = set(re.findall(r"Running stage '([^']+)'", r.stdout))
    assert "finetune@monodepth2-no_mlra" in ran
    assert ran <= {"finetune@monodepth2-no_mlra", "evaluate@monodepth2-no_mlra", "report@table3"}, ran
    show = sh([sys.executable, "-m", "dvc", "exp", "show", "--no-pager", "--csv"], proj).stdout
    assert "thr09" in show


def test_smoke_pipeline_is_bit_reproducible(smoke, tmp_path_factory):
    _, _, _, proj = smoke
    again = make_copy(tmp_path_factory.mktemp("e2e-again") / "proj")
    sh([sys.executable, "-m", "dvc", "repro"], again, env=_env({"MOTIONHINT_TRACKING": "0"}))
    metrics = sorted(p.relative_to(again) for p in (again / "metrics").rglob("*.json"))
    assert metrics
    for rel in metrics:
        a, b = json.loads((proj / rel).read_text()), json.loads((again / rel).read_text())
        for d in (a, b):
            _drop_timings(d)
        assert a == b, f"{rel} differs between two runs from scratch"
    for rel in ("reports/table1.md", "reports/table2.md", "reports/table3.md"):
        assert filecmp.cmp(proj / rel, again / rel, shallow=False), rel


def _drop_timings(d):
    """Wall-clock figures (seconds, samples/s) are measurements of the machine, not results."""
    if isinstance(d, dict):
        for k in list(d):
            if any(t in k for t in ("time", "seconds", "per_s", "throughput", "fps")):
                del d[k]
            else:
                _drop_timings(d[k])
    elif isinstance(d, list):
        for v in d:
            _drop_timings(v)
