"""Same seed, same machine, same numbers: the smoke DAG run again from scratch in a fresh copy.

The second run goes through ``motionhint repro --jobs 2`` (two stages at once, each its own ``dvc repro
--single-item``) and is compared with the session's reference run, the plain ``dvc repro`` of tests/test_e2e.py's
fixture (tests/e2e_project.py: under pytest-xdist the two files run on different workers, side by side; run alone,
this file makes the reference itself). Its stages log to the project's SQLite store, two at a time: each has
its finished MLflow run under one pipeline run. The complete project is then where one ablation's change is
shown to rerun only its branch: on this file's worker, while tests/test_e2e.py's runs the README, the source swaps
and the experiments on its own project. Marked slow: CI runs it; ``make test-fast`` skips it.
"""

from __future__ import annotations

import filecmp
import json
import re
import sys

import pytest
import yaml

from e2e_project import changed_stages, drop_timings, make_copy, reference_run, sh, stage_names

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def again(tmp_path_factory):
    """The smoke DAG from scratch through ``motionhint repro --jobs 2``: ``(project, its completed process)``."""
    proj = make_copy(tmp_path_factory.mktemp("e2e-again") / "proj")
    # tracking on, into the project's SQLite store (the default), which two stages at once write to
    r = sh([sys.executable, "-m", "motionhint", "repro", "--jobs", "2", "--json", str(proj.parent / "repro.json")],
           proj)
    return proj, r


def test_smoke_pipeline_is_bit_reproducible(again, tmp_path_factory):
    from motionhint.tracking.runs import stage_runs

    again, r = again
    record = json.loads((again.parent / "repro.json").read_text())
    names = stage_names(again)
    assert len(record["stages"]) == len(names), r.stdout[-3000:]
    assert all(s["rc"] == 0 and not s.get("skipped") for s in record["stages"]), record
    assert changed_stages(again) == set(), "motionhint repro left stages out of date"
    runs = stage_runs(f"sqlite:///{again / 'mlflow.db'}")
    finished = {x["tags"].get("motionhint.dvc_stage") for x in runs
                if x["tags"].get("motionhint.kind") == "stage" and x["status"] == "FINISHED"}
    assert set(names) <= finished, f"stages without a finished MLflow run: {sorted(set(names) - finished)}"
    assert len([x for x in runs if x["tags"].get("motionhint.kind") == "pipeline"]) == 1
    ref = reference_run(tmp_path_factory)
    metrics = sorted(p.relative_to(again) for p in (again / "metrics").rglob("*.json"))
    assert metrics
    assert metrics == sorted(p.relative_to(ref) for p in (ref / "metrics").rglob("*.json"))
    for rel in metrics:
        a, b = json.loads((ref / rel).read_text()), json.loads((again / rel).read_text())
        for d in (a, b):
            drop_timings(d)
        assert a == b, f"{rel} differs between two runs from scratch"
    for rel in ("reports/table1.md", "reports/table2.md", "reports/table3.md"):
        assert filecmp.cmp(ref / rel, again / rel, shallow=False), rel


def test_one_ablation_change_reruns_only_its_branch(again):
    proj, _ = again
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
    # the same change as an experiment: exactly its branch runs (fine-tune, evaluation, its table, and the figures
    # stage's verdict over every row)
    sh(["git", "add", "-A"], proj)
    sh(["git", "commit", "-qm", "smoke results", "--allow-empty"], proj)
    r = sh([sys.executable, "-m", "dvc", "exp", "run", "-n", "thr09", "-S",
            "ablations.monodepth2-no_mlra.threshold=0.9"], proj)
    ran = set(re.findall(r"Running stage '([^']+)'", r.stdout))
    assert "finetune@monodepth2-no_mlra" in ran
    assert ran <= {"finetune@monodepth2-no_mlra", "evaluate@monodepth2-no_mlra", "report@table3", "figures"}, ran
    show = sh([sys.executable, "-m", "dvc", "exp", "show", "--no-pager", "--csv"], proj).stdout
    assert "thr09" in show
