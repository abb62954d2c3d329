"""DVC stage `figures`: the trajectory comparison of Fig. 1, the fine-tuning curves, and reports/README.md."""

from __future__ import annotations

if __name__ == "__main__":    # `python stages/<x>.py`: stop at once where this python lacks the environment
    import os
    import runpy
    runpy.run_path(os.path.join(os.path.dirname(__file__), "_env.py"))

import argparse
import json
from pathlib import Path

from motionhint.config import load_params
from motionhint.errors import MotionHintError
from motionhint.shared_params import shared_params
from motionhint.stage import stage_main, stage_process

SYSTEM_LABELS = {"monodepth2": "MonoDepth2", "scdepth": "SC-Depth"}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--models", default="models/finetune", help="folder of the fine-tuned models")
    return ap.parse_args(argv)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from motionhint.evaluation import evaluate_odometry
    from motionhint.fileio import atomic_open
    from motionhint.kitti import KittiOdometry
    from motionhint.plots import save_figure, trajectory_comparison_figure, training_curves_figure
    from motionhint.reporting import reports_index
    from motionhint.tracking import pipeline_id, stage_run
    from motionhint.trajectory import read_trajectory

    params = load_params(args.params)
    shared = shared_params(params, "report.out", "report.tables", "report.profile", "dataset.root",
                           "dataset.test_sequences")
    report = shared.report
    out = Path(report.out)
    root, seqs = shared.dataset.root, list(shared.dataset.test_sequences)
    align = (params.get("evaluate") or {}).get("align", "7dof")
    ds = KittiOdometry(root)
    with stage_run("figures", params=params.get("report"), all_params=params) as tracker:
        rows = []
        for system, label in SYSTEM_LABELS.items():
            for seq in seqs[:1]:
                gt = ds.ground_truth(seq)
                if gt is None:
                    raise MotionHintError(f"no ground truth for sequence {seq}", Path(root) / "poses")
                row = {"name": f"{label}, sequence {seq}", "preds": {}, "errors": {}}
                for variant, vlabel in (("baseline", "baseline"), ("unpaired", "MotionHint (unpaired)")):
                    path = Path(args.models) / f"{system}-{variant}" / "trajectories" / f"{seq}.txt"
                    res = evaluate_odometry(gt, read_trajectory(path, "kitti"), align=align)
                    row["gt"] = res.gt[:, :3, 3]
                    row["preds"][vlabel] = res.pred[:, :3, 3]
                    row["errors"][vlabel] = np.linalg.norm(res.pred[:, :3, 3] - res.gt[:, :3, 3], axis=1)
                rows.append(row)
        fig1 = save_figure(trajectory_comparison_figure(rows, f"Trajectories ({align} aligned)"),
                           out / "figures" / "fig1_trajectories.png", dpi=110)
        # the rows dvc.yaml declares as this stage's deps: baseline and MotionHint (unpaired) per system
        curves = {}
        for system in SYSTEM_LABELS:
            for variant in ("baseline", "unpaired"):
                hist = Path(args.models) / f"{system}-{variant}" / "history.json"
                if hist.exists():
                    curves[hist.parent.name] = json.loads(hist.read_text())
        if not curves:
            raise MotionHintError("no fine-tuning history found", args.models)
        fig2 = save_figure(training_curves_figure(curves, "MotionHint fine-tuning"),
                           out / "figures" / "training_curves.png", dpi=100)
        kind = "the embedded synthetic benchmark" if "synthetic" in str(root) else "KITTI odometry"
        figures = {
            "figures/fig1_trajectories.png": "Fig. 1: ground truth, baseline and MotionHint (unpaired), "
                                             "and their error-coloured paths, per system",
            "figures/training_curves.png": "fine-tuning curves of the baseline and MotionHint (unpaired) rows "
                                           "(losses, MLRA weight, share of samples with a motion loss)",
            "figures/synthetic_preview.png": "the synthetic benchmark: frames, depth, all trajectories",
        }
        for v in sorted((params.get("ppnet") or {}).get("variants", {})):
            figures[f"figures/ppnet_{v}.png"] = f"Fig. 4: PPnet ({v}) predictions coloured by uncertainty"
        text = reports_index(report.tables, figures, f"{kind} (`{root}`)", report.profile,
                             f"pipeline run {pipeline_id()}")
        with atomic_open(out / "README.md", "w", encoding="utf-8") as fh:
            fh.write(text)
        for p in (fig1, fig2, out / "README.md"):
            tracker.log_artifact(p, "reports")
    return 0


def main(argv: list[str] | None = None) -> int:
    return stage_main(run, parse_args(argv))


if __name__ == "__main__":
    stage_process(main, short=True)
