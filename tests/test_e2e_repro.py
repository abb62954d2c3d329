"""Same seed, same machine, same numbers: the smoke DAG run again from scratch in a fresh copy.

The second run goes through ``motionhint repro --jobs 2`` (two stages at once, each its own ``dvc repro
--single-item``) and is compared with the session's reference run, the plain ``dvc repro`` of tests/test_e2e.py's
fixture (tests/e2e_project.py: under pytest-xdist the two files run on different workers, side by side; run alone,
this file makes the reference itself). Marked slow: CI runs it; ``make test-fast`` skips it.
"""

from __future__ import annotations

import filecmp
import json
import sys

import pytest

from e2e_project import changed_stages, drop_timings, env_for, make_copy, reference_run, sh, stage_names

pytestmark = pytest.mark.slow


def test_smoke_pipeline_is_bit_reproducible(tmp_path_factory):
    again = make_copy(tmp_path_factory.mktemp("e2e-again") / "proj")
    r = sh([sys.executable, "-m", "motionhint", "repro", "--jobs", "2", "--json", str(again.parent / "repro.json")],
           again, env=env_for({"MOTIONHINT_TRACKING": "0"}))
    record = json.loads((again.parent / "repro.json").read_text())
    assert len(record["stages"]) == len(stage_names(again)), r.stdout[-3000:]
    assert all(s["rc"] == 0 and not s.get("skipped") for s in record["stages"]), record
    assert changed_stages(again) == set(), "motionhint repro left stages out of date"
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
