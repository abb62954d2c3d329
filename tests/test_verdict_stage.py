"""The verdict over seeds as the figures stage writes it (reports/verdict.*, the two figures) and as the report
stage puts it under a table, from evaluation and fine-tune records of several seeds written here; and the
pipeline's MLflow parent run carrying the verdict table (slow: a real SQLite store in a subprocess)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
SEEDS = {"0": 1.0, "1": 1.4, "2": 0.7, "3": 1.1, "4": 0.9}     # each seed's common factor (its batch order)


def _m(ate):
    return {"t_err_pct": 10.0, "r_err_deg_per_100m": 3.0, "ate_m": ate, "rpe_m": 0.1, "rpe_deg": 0.1}


def write_project(root: Path, effect: dict[str, float]) -> dict:
    """params.yaml (the project's) and metrics/{eval,finetune}/<row>.json for every row of report.tables: each
    seed's ATE is the baseline's times the seed's factor times ``effect[row]`` (1 where absent)."""
    from motionhint.seeds import over_seeds

    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    (root / "params.yaml").write_text(yaml.safe_dump(params))
    (root / "dvc.yaml").write_text("stages: {}\n")
    rows = list(dict.fromkeys(r for t in params["report"]["tables"].values() for r in t))
    for d in ("metrics/eval", "metrics/finetune"):
        (root / d).mkdir(parents=True, exist_ok=True)
    for r in rows:
        e = effect.get(r, 1.0)
        seeds = {s: {"sequences": {"09": _m(60.0 * f * e), "10": _m(40.0 * f * e)}, "mean": {}, "pooled": {}}
                 for s, f in SEEDS.items()}
        (root / "metrics/eval" / f"{r}.json").write_text(json.dumps(
            {"name": r, "sequences": seeds["0"]["sequences"], "mean": {}, "seeds": seeds,
             "over_seeds": over_seeds(seeds)}))
        lab = None if "baseline" in r else {"labelled": {"label_to_pred_t": 0.8 + 0.1 * e}}
        block = params["ablations"][r]
        what = {"system": block["system"], "ppnet": block["ppnet"], "motion_loss": block.get("motion_loss", True),
                "label_source": block.get("label_source", "ppnet")}          # what the finetune stage records
        fs = {s: {"labelled_share": 0.0 if "baseline" in r else 0.8, "label_diagnostics": lab, "row": what}
              for s in SEEDS}
        (root / "metrics/finetune" / f"{r}.json").write_text(json.dumps({**fs["0"], "seeds": fs}))
    return params


EFFECT = {"monodepth2-unpaired": 0.8, "monodepth2-cv_hint": 0.9, "scdepth-paired": 1.1}


def test_verdict_files(tmp_path, monkeypatch):
    from stages.figures import write_verdict
    from motionhint.shared_params import shared_params
    from motionhint.tracking.runs import StageRun

    params = write_project(tmp_path, EFFECT)
    monkeypatch.chdir(tmp_path)
    report = shared_params(params, "report").report
    files = write_verdict(report, ["09", "10"], "7dof", Path("reports"), StageRun())
    assert [f.name for f in files] == ["verdict.md", "verdict.json", "forest_paired_changes.png",
                                       "gain_vs_labels.png"]
    rec = json.loads((tmp_path / "reports/verdict.json").read_text())
    by = {(c["sum"]["row"], c["sum"]["reference"]): c for c in rec["comparisons"]}
    # the same factor on every seed: the paired change is exact, its interval has no width
    unp = by[("monodepth2-unpaired", "monodepth2-baseline")]["sum"]
    assert unp["mean_pct"] == pytest.approx(-20.0) and unp["verdict"] == "lower" and unp["n"] == 5
    assert by[("scdepth-paired", "scdepth-baseline")]["10"]["verdict"] == "higher"
    vs_cv = by[("monodepth2-unpaired", "monodepth2-cv_hint")]["sum"]
    assert vs_cv["mean_pct"] == pytest.approx(100 * (0.8 - 0.9) / 0.9)
    assert by[("monodepth2-ground_truth", "monodepth2-cv_hint")]["sum"]["verdict"] == "higher"
    assert by[("monodepth2-paired", "monodepth2-baseline")]["sum"]["verdict"] == "not distinguishable"
    # the baseline comparisons first, MonoDepth2's before SC-Depth's, then the PPnet rows against the cv hint
    refs = [c["sum"]["reference"] for c in rec["comparisons"]]
    assert refs == sorted(refs, key=lambda r: ("cv_hint" in r, r.startswith("scdepth")))
    md = (tmp_path / "reports/verdict.md").read_text()
    assert "| MonoDepth2 + PPnet (Unpaired Pose) | MonoDepth2 (Baseline) | 5 |" in md and "**lower**" in md
    for f in files[2:]:
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a record from before the fine-tunes recorded their row: that row is compared with nothing
    rec_path = tmp_path / "metrics/finetune/monodepth2-cv_hint.json"
    rec_path.write_text(json.dumps({k: v for k, v in json.loads(rec_path.read_text()).items() if k != "row"}))
    write_verdict(report, ["09", "10"], "7dof", Path("reports"), StageRun())
    pairs = {(c["sum"]["row"], c["sum"]["reference"]) for c in
             json.loads((tmp_path / "reports/verdict.json").read_text())["comparisons"]}
    assert ("monodepth2-unpaired", "monodepth2-baseline") in pairs
    assert not any("monodepth2-cv_hint" in p for p in pairs)


def test_report_stage_carries_the_paired_block(tmp_path, monkeypatch):
    from stages import report as report_stage

    write_project(tmp_path, EFFECT)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MOTIONHINT_TRACKING", "0")
    assert report_stage.run(report_stage.parse_args(["--table", "table3"])) == 0
    md = (tmp_path / "reports/table3.md").read_text()
    assert "#### Paired change of the ATE over seeds (95 % Student-t interval)" in md
    assert "| MonoDepth2 + PPnet + MLRA | MonoDepth2 (Baseline) | 5 | -20.0 % [-20.0, -20.0]" in md
    assert "| MonoDepth2 + PPnet + MLRA | MonoDepth2 + constant-velocity hint (no PPnet) | 5 |" in md
    assert "tab:table3-paired" in (tmp_path / "reports/table3.tex").read_text()
    # one seed: no paired block (the records have no "seeds")
    for p in (tmp_path / "metrics/eval").iterdir():
        d = json.loads(p.read_text())
        p.write_text(json.dumps({"name": d["name"], "sequences": d["sequences"], "mean": {}}))
    assert report_stage.run(report_stage.parse_args(["--table", "table3"])) == 0
    assert "Paired change" not in (tmp_path / "reports/table3.md").read_text()


PARENT_SCRIPT = textwrap.dedent("""
    from pathlib import Path
    from motionhint.config import load_params
    from motionhint.shared_params import shared_params
    from motionhint.tracking.runs import stage_run
    from stages.figures import write_verdict
    params = load_params("params.yaml")
    with stage_run("figures", all_params=params) as tracker:
        write_verdict(shared_params(params, "report").report, ["09", "10"], "7dof", Path("reports"), tracker)
""")


@pytest.mark.slow
def test_parent_run_carries_the_verdict(tmp_path):
    from motionhint.tracking.runs import stage_runs

    write_project(tmp_path, EFFECT)
    env = {**os.environ, "MLFLOW_TRACKING_URI": "", "DVC_EXP_NAME": "verdict-run", "DVC_STAGE": "figures",
           "PYTHONPATH": f"{ROOT / 'src'}{os.pathsep}{ROOT}"}
    env.pop("DVC_ROOT", None)
    env.pop("MOTIONHINT_TRACKING", None)
    r = subprocess.run([sys.executable, "-c", PARENT_SCRIPT], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    runs = stage_runs(f"sqlite:///{tmp_path / 'mlflow.db'}")
    parent = next(x for x in runs if x["tags"].get("motionhint.kind") == "pipeline")
    m = parent["metrics"]
    assert m["verdict/monodepth2-unpaired/vs/monodepth2-baseline/sum/mean_pct"] == pytest.approx(-20.0)
    assert m["verdict/monodepth2-unpaired/vs/monodepth2-baseline/sum/verdict"] == -1.0
    assert m["verdict/monodepth2-paired/vs/monodepth2-baseline/sum/verdict"] == 0.0
    assert m["verdict/monodepth2-unpaired/vs/monodepth2-baseline/sum/n_seeds"] == 5
    from mlflow.tracking import MlflowClient

    arts = {a.path for a in MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}").list_artifacts(parent["run_id"],
                                                                                             "verdict")}
    assert arts == {"verdict/verdict.md", "verdict/verdict.json", "verdict/forest_paired_changes.png",
                    "verdict/gain_vs_labels.png"}
