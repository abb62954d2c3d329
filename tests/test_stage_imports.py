"""The stages that train nothing import only what they use (their start-up: bench/stage_startup.py).

Each check runs the real stage script as ``python stages/<x>.py ...`` does (runpy, as ``__main__``) in a fresh
interpreter and then lists ``sys.modules``: no timing, only which libraries were loaded. torch (about 3 s to import
on this machine) is for the stages that train; MLflow (with SQLAlchemy and pandas, about 3-5 s) only where
tracking is on; matplotlib, evo and scipy only where the stage plots or evaluates.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import tiny_poses
from motionhint.trajectory import Trajectory, write_trajectory

REPO = Path(__file__).resolve().parents[1]
TRAINING = ("torch", "torchvision", "cv2")
TRACKING = ("mlflow", "sqlalchemy", "alembic", "pandas")
PLOTTING = ("matplotlib", "PIL", "evo", "scipy")

PROBE = r"""
import json, os, runpy, sys
script = sys.argv[1]
sys.argv = sys.argv[1:]
sys.path[0] = os.path.dirname(os.path.abspath(script))
rc = 0
try:
    runpy.run_path(script, run_name="__main__")
except SystemExit as e:
    rc = e.code
print("MODULES " + json.dumps({"rc": rc, "modules": sorted({m.split(".")[0] for m in sys.modules})}))
"""


def probe(args: list[str], cwd: Path, tracking: bool = False) -> tuple[int, set[str], str]:
    """Run ``stages/<args[0]>`` with ``args[1:]``; its exit code, the top-level packages it imported, stderr."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "DVC_"))}
    env["PYTHONPATH"] = str(REPO / "src")
    env["MOTIONHINT_TRACKING"] = "1" if tracking else "0"
    if tracking:
        env["MLFLOW_TRACKING_URI"] = f"sqlite:///{cwd / 'mlflow.db'}"
    p = subprocess.run([sys.executable, "-c", PROBE, str(REPO / "stages" / args[0]), *args[1:]], cwd=cwd, env=env,
                       capture_output=True, text=True, timeout=600)
    line = [x for x in p.stdout.splitlines() if x.startswith("MODULES ")]
    assert line, f"no module list from {args}: rc {p.returncode}\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}"
    out = json.loads(line[-1][len("MODULES "):])
    return out["rc"], set(out["modules"]), p.stderr


@pytest.mark.parametrize("script", ["report.py", "figures.py", "evaluate.py", "import_trajectories.py"])
def test_help_imports_no_library_beyond_params(script, tmp_path):
    rc, mods, err = probe([script, "--help"], tmp_path)
    assert rc == 0, err
    assert not mods & {*TRAINING, *TRACKING, *PLOTTING}, sorted(mods & {*TRAINING, *TRACKING, *PLOTTING})
    assert "numpy" not in mods


def _metrics(tmp_path: Path, rows: list[str]) -> None:
    for i, row in enumerate(rows):
        seqs = {s: {"t_err_pct": 10.0 + i + j, "r_err_deg_per_100m": 3.0 + 0.1 * i, "ate_m": 40.0 - i}
                for j, s in enumerate(("09", "10"))}
        (tmp_path / "metrics" / "eval").mkdir(parents=True, exist_ok=True)
        (tmp_path / "metrics" / "eval" / f"{row}.json").write_text(json.dumps({"name": row, "sequences": seqs}))


@pytest.mark.slow
@pytest.mark.parametrize("tracking", [False, True], ids=["untracked", "mlflow"])
def test_report_run_imports_no_torch_nor_plotting(tmp_path, tracking):
    rows = ["monodepth2-baseline", "monodepth2-paired"]
    _metrics(tmp_path, rows)
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    (tmp_path / "params.yaml").write_text(yaml.safe_dump({
        "dataset": {"root": "data/synthetic", "test_sequences": ["09", "10"]},
        "report": {"out": "reports", "metrics_dir": "metrics/eval", "profile": "test", "tables": {"table1": rows}},
    }))
    rc, mods, err = probe(["report.py", "--table", "table1"], tmp_path, tracking=tracking)
    assert rc == 0, err
    assert (tmp_path / "reports" / "table1.md").is_file() and (tmp_path / "reports" / "table1.tex").is_file()
    assert not mods & {*TRAINING, "matplotlib", "evo"}, sorted(mods & {*TRAINING, "matplotlib", "evo"})
    if tracking:
        assert "mlflow" in mods and "warning: MLflow" not in err     # it really logged (failures only warn)
        from motionhint.tracking.runs import stage_runs

        runs = [r for r in stage_runs(f"sqlite:///{tmp_path / 'mlflow.db'}") if r["tags"].get(
            "motionhint.stage") == "report"]
        assert len(runs) == 1 and runs[0]["status"] == "FINISHED"
        # every row x sequence x metric of the table arrives
        assert len([k for k in runs[0]["metrics"] if k.startswith("monodepth2-")]) == 2 * 2 * 3
    else:
        assert not mods & set(TRACKING), sorted(mods & set(TRACKING))


def _models(tmp_path: Path, root: Path, frames: dict[str, int]) -> None:
    for system in ("monodepth2", "scdepth"):
        for k, row in enumerate(("baseline", "unpaired")):
            d = tmp_path / "models" / "finetune" / f"{system}-{row}"
            for i, (seq, n) in enumerate(sorted(frames.items())):
                P = tiny_poses(n, seed=i).copy()
                P[:, :3, 3] *= 0.4 + 0.1 * k
                write_trajectory(d / "trajectories" / f"{seq}.txt",
                                 Trajectory(P, frames=np.arange(n, dtype=np.int64)), "kitti")
            steps = list(range(0, 50, 10))
            (d / "history.json").write_text(json.dumps({"step": steps, "loss_origin": [0.2] * 5,
                                                        "loss_motion": [0.1] * 5, "w_motion": [0.5] * 5,
                                                        "labelled_share": [1.0] * 5}))


@pytest.mark.slow
def test_evaluate_and_figures_runs_import_no_torch_nor_mlflow(tmp_path, tmp_kitti):
    frames = {"09": 40, "10": 32}
    root = tmp_kitti(sequences=frames, size=(8, 24), gt=("09", "10"))
    _models(tmp_path, root, frames)
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    (tmp_path / "params.yaml").write_text(yaml.safe_dump({
        "dataset": {"root": str(root), "train_sequences": ["00"], "test_sequences": ["09", "10"]},
        "evaluate": {"align": "7dof", "segment_lengths": [2, 5, 10], "step_size": 1},
        "ablations": {"monodepth2-baseline": {"system": "monodepth2"}},
        "report": {"out": "reports", "profile": "test", "tables": {"table1": ["monodepth2-baseline"]}},
    }))
    rc, mods, err = probe(["evaluate.py", "--model-dir", "models/finetune/monodepth2-baseline",
                           "--name", "monodepth2-baseline"], tmp_path)
    assert rc == 0, err
    assert (tmp_path / "metrics" / "eval" / "monodepth2-baseline.json").is_file()
    assert not mods & {*TRAINING, *TRACKING}, sorted(mods & {*TRAINING, *TRACKING})
    assert {"evo", "matplotlib"} <= mods          # the metrics (evo's Umeyama and APE) and the trajectory plots

    rc, mods, err = probe(["figures.py"], tmp_path)
    assert rc == 0, err
    assert (tmp_path / "reports" / "figures" / "fig1_trajectories.png").is_file()
    assert not mods & {*TRAINING, *TRACKING}, sorted(mods & {*TRAINING, *TRACKING})
