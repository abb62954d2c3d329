"""The params loader records the keys a process reads (MOTIONHINT_PARAMS_LOG), and the comparison of those keys with
a stage's declared params (tests/dag_closure.py) finds both kinds of mismatch. The whole DAG's stages are checked
against their records in tests/test_e2e.py (slow: it runs every stage on the smoke profile)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import yaml

from dag_closure import param_leaves, params_problems
from motionhint.config import PARAMS_LOG_ENV, flatten, from_dict, get_section, load_params

ROOT = Path(__file__).resolve().parents[1]


@dataclasses.dataclass
class _Section:
    a: int = 0
    b: list[int] = dataclasses.field(default_factory=list)
    c: dict = dataclasses.field(default_factory=dict)


def _run(tmp_path: Path, code: str, log: Path | None) -> list[dict]:
    env = {k: v for k, v in os.environ.items() if k != PARAMS_LOG_ENV}
    env["PYTHONPATH"] = str(ROOT / "src")
    if log is not None:
        env[PARAMS_LOG_ENV] = str(log)
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    return [json.loads(line) for line in log.read_text().splitlines()] if log is not None and log.exists() else []


def test_loader_records_values_read(tmp_path):
    (tmp_path / "params.yaml").write_text(yaml.safe_dump({
        "seed": 1, "unused": 2, "sec": {"a": 3, "b": [1, 2], "c": {}}, "deep": {"x": {"y": 1, "z": 2}},
        "tracking": {"uri": ""}, "other": {"k": 1}}))
    code = """
from motionhint.config import load_params, get_section, from_dict
from motionhint.tracking.runs import tracking_uri
import dataclasses, json
@dataclasses.dataclass
class S:
    a: int = 0
    b: list = dataclasses.field(default_factory=list)
    c: dict = dataclasses.field(default_factory=dict)
p = load_params()
assert p.get("seed") == 1 and p.get("missing", 5) == 5 and "other" in p
from_dict(S, get_section(p, "sec"), "sec")
merged = {**p["deep"]["x"]}                 # unpacking reads every value
tracking_uri(p)                             # MLflow's store: not a stage input, not recorded
list(p["other"])                            # listing keys reads no value
"""
    log = tmp_path / "keys.jsonl"
    (rec,) = _run(tmp_path, code, log)
    assert rec["keys"] == ["deep.x.y", "deep.x.z", "sec.a", "sec.b", "sec.c", "seed"]
    assert rec["argv"] == ["-c"] and rec["params"] == "params.yaml" and rec["cwd"] == str(tmp_path)
    assert _run(tmp_path, code, None) == []      # without the variable: nothing recorded, plain dicts


def test_recorded_params_behave_like_the_plain_ones(tmp_path, monkeypatch):
    (tmp_path / "params.yaml").write_text(yaml.safe_dump({"sec": {"a": 3, "b": [1], "c": {"d": 1}}, "s": 1}))
    plain = load_params(tmp_path / "params.yaml")
    monkeypatch.setenv(PARAMS_LOG_ENV, str(tmp_path / "log.jsonl"))
    rec = load_params(tmp_path / "params.yaml")
    assert rec == plain and isinstance(rec, dict)
    assert json.dumps(rec, sort_keys=True) == json.dumps(plain, sort_keys=True)
    assert flatten(rec) == flatten(plain) and dict(rec["sec"]) == plain["sec"]
    import copy
    import pickle

    assert copy.deepcopy(rec) == plain and pickle.loads(pickle.dumps(rec)) == plain
    assert from_dict(_Section, get_section(rec, "sec"), "sec") == from_dict(_Section, plain["sec"], "sec")


def test_params_comparison_finds_both_mismatches():
    params = {"dataset": {"root": "d", "train_sequences": ["00"], "test_sequences": ["09"]}, "seed": 0,
              "report": {"out": "r", "tables": {"t": ["a"]}}, "empty": {}}
    leaves = param_leaves(params)
    assert leaves == {"dataset.root", "dataset.train_sequences", "dataset.test_sequences", "seed", "report.out",
                      "report.tables.t", "empty"}
    assert params_problems("s", ["dataset", "seed", "empty"], leaves - {"report.out", "report.tables.t"}, params) == []
    assert params_problems("s", ["dataset"], {"dataset.root", "dataset.test_sequences", "seed"}, params) == [
        "s: reads seed, which its params do not declare",
        "s: declares dataset but never reads dataset.train_sequences"]
    assert params_problems("s", ["report.tables", "nope"], {"report.tables.t"}, params) == [
        "s: declares nope, which params.yaml does not have"]
