"""motionhint.repro.dvc_command: DVC's command line with dvc.lock read by the safe loader writes the bytes DVC writes."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]

# every kind of value DVC records in a lock: hashes (one all digits, one that reads as a float, quoted by the
# dumper), sizes and file counts, params of every YAML type, empty and nested collections, odd strings
LOCK = {
    "schema": "2.0",
    "stages": {
        "synthesize": {
            "cmd": "python stages/synthesize.py --profile 'smoke: 2' # not a comment",
            "deps": [
                {"path": "stages/synthesize.py", "hash": "md5", "md5": "0c6f2d7a9b1e4f3a8d5c6b7a8e9f0a1b",
                 "size": 4096},
                {"path": "src/motionhint/ssmvo", "hash": "md5", "md5": "9a1b2c3d4e5f60718293a4b5c6d7e8f9.dir",
                 "size": 123456789, "nfiles": 17},
                {"path": "data/all digits", "hash": "md5", "md5": "12345678901234567890123456789012", "size": 0},
                {"path": "data/float-like", "hash": "md5", "md5": "1234e567", "size": 1},
            ],
            "params": {"params.yaml": {
                "seed": 0, "device": "auto", "finetune.train.lr": 1e-05, "threshold": 0.825, "scale": 3.0,
                "big": 12345678901234567890, "neg": -2.5e-12, "on": True, "off": False, "none": None,
                "empty_list": [], "empty_map": {}, "seqs": ["00", "01", "09", "10"], "octal": "0755",
                "nested": {"a": {"b": [1, 2.5, "x: y"]}, "unicode": "Δ ATE °/100m"}, "yes": "yes",
                "inf": float("inf"), "date": "2026-12-22"}},
            "outs": [{"path": "data/synthetic", "hash": "md5", "md5": "ffffffffffffffffffffffffffffffff.dir",
                      "size": 23000000, "nfiles": 3786}],
        },
        "report@table1": {"cmd": "python stages/report.py --table table1", "outs": [
            {"path": "reports/table1.md", "hash": "md5", "md5": "00000000000000000000000000000000", "size": 10}]},
    },
}


def _dvc_text(data) -> str:
    from dvc.utils.serialize._yaml import _dump

    buf = io.StringIO()
    _dump(data, buf)
    return buf.getvalue()


@pytest.fixture
def patched(monkeypatch):
    from dvc.utils.serialize import _yaml

    from motionhint.repro import dvc_command

    monkeypatch.setattr(_yaml, "parse_yaml_for_update", _yaml.parse_yaml_for_update)   # restored afterwards
    round_trip = _yaml.parse_yaml_for_update
    dvc_command.install()
    dvc_command.install()                                                                   # idempotent
    return _yaml, round_trip


def test_the_lock_read_either_way_dumps_to_the_same_bytes(patched):
    _yaml, round_trip = patched
    text = _dvc_text(LOCK)
    assert yaml.safe_load(text)["stages"]["synthesize"]["deps"][2]["md5"] == "12345678901234567890123456789012"
    rt = round_trip(text, "proj/dvc.lock")
    fast = _yaml.parse_yaml_for_update(text, "proj/dvc.lock")
    assert type(fast) is dict and type(rt) is not dict                 # the safe loader's plain mapping
    assert _dvc_text(fast) == _dvc_text(rt) == text
    # DVC's update of one stage (Lockfile.dump_stages) on either: the same file
    for data in (rt, fast):
        data["stages"].update({"report@table1": {"cmd": "python stages/report.py --table table1", "outs": []}})
    assert _dvc_text(fast) == _dvc_text(rt)


def test_only_dvc_lock_changes_loader(patched):
    _yaml, _ = patched
    text = "# a comment kept on update\nstages:\n  a:\n    cmd: echo 1  # inline\n"
    kept = _yaml.parse_yaml_for_update(text, Path("proj") / "dvc.yaml")
    assert type(kept) is not dict and _dvc_text(kept) == text           # dvc.yaml: round trip, comments kept
    assert type(_yaml.parse_yaml_for_update(text, "params.yaml")) is not dict
    assert type(_yaml.parse_yaml_for_update(text, Path("dvc.lock"))) is dict


def _project(base: Path) -> Path:
    base.mkdir()
    (base / "make.py").write_text("import sys, pathlib\n"
                                  "pathlib.Path(sys.argv[2]).write_text(pathlib.Path(sys.argv[1]).read_text() * 2)\n")
    (base / "in.txt").write_text("data\n")
    (base / "params.yaml").write_text("lr: 1.0e-05\nseqs: ['09', '10']\nname: 'x: y'\n")
    (base / "dvc.yaml").write_text(
        "# two stages\nstages:\n"
        "  a:\n    cmd: python make.py in.txt a.txt\n    deps: [make.py, in.txt]\n    params: [lr, seqs]\n"
        "    outs: [a.txt]\n"
        "  b:\n    cmd: python make.py a.txt b.txt\n    deps: [make.py, a.txt]\n    params: [name]\n"
        "    outs: [b.txt]\n")
    env = {**os.environ, "DVC_NO_ANALYTICS": "1"}
    for cmd in (["git", "init", "-q"], [sys.executable, "-m", "dvc", "init", "-q"]):
        subprocess.run(cmd, cwd=base, check=True, capture_output=True, env=env)
    return base


@pytest.mark.slow
def test_stages_run_through_it_write_the_lock_dvc_writes(tmp_path):
    """The same two-stage project run stage by stage through ``python -m dvc`` and ``python -m motionhint.repro.dvc_command``:
    byte-identical dvc.lock files, both up to date for plain DVC, dvc.yaml untouched."""
    env = {**os.environ, "DVC_NO_ANALYTICS": "1",
           "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")])}
    locks = []
    for tool in (["dvc"], ["motionhint.repro.dvc_command"]):
        proj = _project(tmp_path / tool[0])
        spec = (proj / "dvc.yaml").read_text()
        for stage in ("a", "b", "a"):                     # the second `a` rewrites a lock that has both stages
            r = subprocess.run([sys.executable, "-m", *tool, "repro", "--single-item", "-f", stage], cwd=proj,
                               capture_output=True, text=True, env=env)
            assert r.returncode == 0, r.stdout + r.stderr
        status = subprocess.run([sys.executable, "-m", "dvc", "status", "--json"], cwd=proj, capture_output=True,
                                text=True, env=env, check=True)
        assert status.stdout.strip() == "{}", status.stdout
        assert (proj / "dvc.yaml").read_text() == spec
        locks.append((proj / "dvc.lock").read_text())
    assert locks[0] == locks[1]
    assert "1e-05" in locks[0] and "x: y" in locks[0]
