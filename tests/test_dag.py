"""The DAG's wiring: dvc.yaml and params.yaml agree; every stage script answers --help; the CLI lists commands."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


def _env():
    return {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}"}


def test_report_slots_match_params_tables():
    dvc = yaml.safe_load((ROOT / "dvc.yaml").read_text())
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    slots = dvc["stages"]["report"]["foreach"]
    tables = params["report"]["tables"]
    assert set(slots) == set(tables)
    for name, rows in tables.items():
        listed = [slots[name][f"v{i}"] for i in range(1, len(slots[name]) + 1)]
        # the slots are the table's rows, padded by repeating the last one
        assert listed[: len(rows)] == rows
        assert all(v == rows[-1] for v in listed[len(rows):])
        for r in rows:
            assert r in params["ablations"], f"table {name} row {r} is not an ablation"


def test_ablations_name_existing_systems_and_ppnets():
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    for name, ab in params["ablations"].items():
        assert name.startswith(ab["system"] + "-")
        assert ab["system"] in ("monodepth2", "scdepth")
        assert ab["ppnet"] in params["ppnet"]["variants"] or ab["ppnet"] == "none", name   # none: uses no PPnet


def test_stage_list_expands():
    out = subprocess.run([sys.executable, "-m", "dvc", "stage", "list"], cwd=ROOT, capture_output=True,
                         text=True, env=_env())
    assert out.returncode == 0, out.stderr
    names = {line.split()[0] for line in out.stdout.splitlines() if line.strip()}
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    for ab in params["ablations"]:
        assert f"finetune@{ab}" in names and f"evaluate@{ab}" in names
    for v in params["ppnet"]["variants"]:
        assert f"ppnet@{v}" in names
    assert {"synthesize", "pretrain@monodepth2", "pretrain@scdepth", "fill@monodepth2", "fill@scdepth",
            "report@table1", "report@table2", "report@table3", "figures"} <= names


def test_fine_tunes_depend_on_their_systems_fill():
    """The Pose Manager fill is stage fill@<system>; every fine-tune of a system depends on its output."""
    dvc = yaml.safe_load((ROOT / "dvc.yaml").read_text())
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    fill = dvc["stages"]["fill"]
    assert fill["foreach"] == ["monodepth2", "scdepth"]
    assert fill["do"]["outs"] == ["models/fill/${item}"]
    assert {"stages/fill.py", "src/motionhint/finetune/fill.py", "models/pretrain/${item}",
            "${dataset.root}"} <= set(fill["do"]["deps"])
    assert {"finetune.fill", "finetune.predict_batch", "dataset.train_sequences", "device"} <= \
        set(fill["do"]["params"])
    assert "models/fill/${item.system}" in dvc["stages"]["finetune"]["do"]["deps"]
    assert "fill_cache" not in params["finetune"]


def test_every_stage_script_has_help():
    for script in sorted((ROOT / "stages").glob("[!_]*.py")):          # not stages/__init__.py, stages/_env.py
        out = subprocess.run([sys.executable, str(script), "--help"], cwd=ROOT, capture_output=True, text=True,
                             env=_env(), timeout=120)
        assert out.returncode == 0, f"{script.name}: {out.stderr[-2000:]}"
        assert "usage" in out.stdout.lower()


def test_cli_help_lists_commands():
    out = subprocess.run([sys.executable, "-m", "motionhint", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for cmd in ("synthesize", "import-trajectories", "evaluate", "profile", "ui"):
        assert cmd in out.stdout


@pytest.mark.slow
def test_fill_stage_runs_under_dvc_and_its_run_names_the_locked_output(tmp_path, tmp_kitti):
    """`dvc repro -s fill@monodepth2` in a copy of the project (a tiny dataset, an untrained pre-trained model):
    the stage's command, params and outs resolve, and its MLflow run carries the output hash dvc.lock records
    and the dataset hash dvc.lock records for the dep."""
    import shutil

    import torch

    from motionhint.ssmvo.systems import SystemConfig, build_system
    from motionhint.tracking.runs import stage_runs

    proj = tmp_path / "proj"
    proj.mkdir()
    for name in ("dvc.yaml", ".gitignore"):
        shutil.copy2(ROOT / name, proj / name)
    for name in ("stages", "src"):
        shutil.copytree(ROOT / name, proj / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    data = tmp_kitti({"00": 24, "01": 12}, size=(64, 64), root=proj / "data" / "tiny")
    params["dataset"].update(root="data/tiny", train_sequences=["00", "01"], test_sequences=["01"])
    params["device"] = "cpu"
    params["finetune"]["fill"] = "pose"
    (proj / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    torch.manual_seed(0)
    build_system("monodepth2", SystemConfig(height=64, width=64)).save(proj / "models" / "pretrain" / "monodepth2")
    env = {**_env(), "MLFLOW_TRACKING_URI": "", "OMP_NUM_THREADS": "1", "PYTHONPATH": str(proj / "src")}
    for k in ("DVC_ROOT", "DVC_STAGE", "DVC_EXP_NAME", "MOTIONHINT_TRACKING"):
        env.pop(k, None)
    for cmd in (["git", "init", "-q"], [sys.executable, "-m", "dvc", "init", "-q"]):
        subprocess.run(cmd, cwd=proj, check=True, capture_output=True, env=env)
    r = subprocess.run([sys.executable, "-m", "dvc", "repro", "-s", "fill@monodepth2"], cwd=proj,
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    out = proj / "models" / "fill" / "monodepth2"
    assert sorted(p.name for p in out.iterdir()) == ["fill.json", "pose_manager.npz"]
    lock = yaml.safe_load((proj / "dvc.lock").read_text())["stages"]["fill@monodepth2"]
    assert set(lock["params"]["params.yaml"]) == {"device", "num_threads", "dataset.root", "dataset.train_sequences",
                                                   "dataset.split_file", "dataset.intrinsics", "finetune.fill",
                                                   "finetune.predict_batch"}
    runs = stage_runs(f"sqlite:///{proj / 'mlflow.db'}")
    (run,) = [x for x in runs if x["tags"].get("motionhint.kind") == "stage"]
    assert run["name"] == "fill@monodepth2" and run["status"] == "FINISHED"
    from mlflow.tracking import MlflowClient          # the stage's log rides with its run (motionhint.stage)

    log = MlflowClient(f"sqlite:///{proj / 'mlflow.db'}").download_artifacts(run["run_id"], "logs/fill@monodepth2.log",
                                                                             str(tmp_path))
    assert "INFO motionhint.stages.fill: fill@monodepth2: " in Path(log).read_text()
    assert run["tags"]["mlflow.source.name"] == "stages/fill.py"
    assert run["tags"]["motionhint.output.dvc_md5"] == lock["outs"][0]["md5"]
    dep = next(d for d in lock["deps"] if d["path"] == "data/tiny")
    assert run["tags"]["motionhint.dataset.dvc_md5"] == dep["md5"]
    assert run["metrics"]["fill/filled_fraction"] == 1.0
    assert data.is_dir()
def test_ppnet_variants_depend_on_the_imports_their_setup_names():
    """A swap of one trajectory source reruns only the PPnets that train on it (dvc.yaml's t1/t2 slots)."""
    from dvc.repo import Repo

    dvc = yaml.safe_load((ROOT / "dvc.yaml").read_text())
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    assert set(dvc["stages"]["ppnet"]["foreach"]) == set(params["ppnet"]["variants"])
    sources = set(params["trajectories"]["sources"])
    with Repo(str(ROOT)) as repo:
        stages = {s.name: s for s in repo.index.stages}
        for v, spec in params["ppnet"]["variants"].items():
            deps = {str(d.def_path) for d in stages[f"ppnet@{v}"].deps}
            named = {e["source"] for e in spec["setup"]} - {"ground_truth"}
            assert {d for d in deps if d.startswith("data/trajectories")} == {f"data/trajectories/{s}" for s in named}, v
            assert named <= sources
            assert params["dataset"]["root"] in deps          # the test sequences' poses (and the ground-truth setup)
        for name, st in stages.items():        # nothing else reads the imports' folder as a whole
            assert "data/trajectories" not in {str(d.def_path) for d in st.deps}, name


def test_stage_scripts_say_when_the_environment_is_missing():
    """A stage run by an interpreter without the project's environment stops at once with what to do."""
    for script in sorted((ROOT / "stages").glob("[!_]*.py")):
        # -I -S: no site-packages and no PYTHONPATH, i.e. a python that has not got the environment
        out = subprocess.run([sys.executable, "-I", "-S", str(script), "--help"], cwd=ROOT, capture_output=True,
                             text=True, timeout=60)
        assert out.returncode != 0, script.name
        assert "cannot import motionhint: activate the project's environment first (`. .venv/bin/activate`" in \
            out.stderr and "Traceback" not in out.stderr, f"{script.name}: {out.stderr[-1500:]}"


def test_readme_blocks_are_found():
    """The blocks tests/test_e2e.py runs: the activation first, the DVC commands, no placeholder, no make."""
    from readme_blocks import readme_blocks

    blocks = readme_blocks((ROOT / "README.md").read_text())
    assert blocks[0][1].strip().startswith(". .venv/bin/activate")   # the environment first
    text = "\n".join(code for _, code in blocks)
    assert "dvc repro report@table2" in text and "dvc exp run" in text and "dvc metrics diff" in text
    assert not re.search(r"^\s*make ", text, re.M) and "/path/to/" not in text
