"""Same seed, same machine, same numbers: the smoke DAG run again from scratch in a fresh copy.

The second run goes through ``motionhint repro --jobs 2`` (two stages at once, each its own ``dvc repro
--single-item``) and is compared with the session's reference run, the plain ``dvc repro`` of tests/test_e2e.py's
fixture (tests/e2e_project.py: under pytest-xdist the two files run on different workers, side by side; run alone,
this file makes the reference itself). Its stages log to the project's SQLite store, two at a time: each has
its finished MLflow run under one pipeline run. Marked slow: CI runs it; ``make test-fast`` skips it.
"""

from __future__ import annotations

import filecmp
import json
import sys

import pytest

from e2e_project import changed_stages, drop_timings, make_copy, reference_run, sh, stage_names

pytestmark = pytest.mark.slow


def test_smoke_pipeline_is_bit_reproducible(tmp_path_factory):
    from motionhint.tracking import stage_runs

    again = make_copy(tmp_path_factory.mktemp("e2e-again") / "proj")
    # tracking on, into the project's SQLite store (the default), which two stages at once write to
    r = sh([sys.executable, "-m", "motionhint", "repro", "--jobs", "2", "--json", str(again.parent / "repro.json")],
           again)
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
