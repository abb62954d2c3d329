"""DVC stage `figures`: the trajectory comparison of Fig. 1, the fine-tuning curves, the verdict over seeds, and
reports/README.md.

The verdict (motionhint.reporting.verdict): every row of ``report.tables`` against the same seed's baseline, and every
PPnet row against the same seed's constant-velocity hint row, paired over the fine-tuning seeds with a 95 %
Student-t interval (``report.metrics_dir``/<row>.json's ``seeds``; which row is which from each fine-tune record's
``row``).
It writes reports/verdict.md (the table), reports/verdict.json (every seed's change, the intervals and verdicts),
reports/figures/forest_paired_changes.png (each row's mean paired change with its interval) and
reports/figures/gain_vs_labels.png (every (row, seed) fine-tune's label / prediction error ratio, from
``report.finetune_metrics_dir``/<row>.json, against its ATE change), and records the table on the pipeline's
MLflow parent run (artifacts under verdict/, metrics verdict/<row>/vs/<reference>/...).
"""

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


def write_verdict(report, seqs: list[str], align: str, out: Path, tracker) -> list[Path]:
    """reports/verdict.md, verdict.json, figures/forest_paired_changes.png and figures/gain_vs_labels.png from
    the evaluation and fine-tune records of every row of ``report.tables``; the table and the figures also go to
    the MLflow parent run. Returns the files written."""
    from motionhint.fileio import atomic_open
    from motionhint.plots import forest_figure, gain_scatter_figure, save_figure
    from motionhint.reporting.tables import (forest_panels, gain_points, load_finetune_records, load_seed_ates,
                                             record_roles, verdict_markdown, verdict_record)
    from motionhint.tracking.runs import pipeline_id
    from motionhint.reporting.verdict import HIGHER, LOWER, SUM, comparisons

    # the verdict over seeds: paired changes, their intervals, the forest plot and the gain scatter
    table_rows = list(dict.fromkeys(r for rows in report.tables.values() for r in rows))
    records = load_finetune_records(Path(report.finetune_metrics_dir), table_rows)
    roles = record_roles(records, Path(report.finetune_metrics_dir))      # each record's row: what the row is
    all_rows = [r for r in table_rows if r in roles]
    comps = comparisons(all_rows, roles, load_seed_ates(Path(report.metrics_dir), all_rows), seqs)
    order = {sy: i for i, sy in enumerate(dict.fromkeys(roles[r].system for r in all_rows))}
    comps.sort(key=lambda c: (roles[c[SUM].reference].kind != "baseline", order[roles[c[SUM].row].system]))
    n_max = max((c[SUM].interval.n for c in comps), default=0)
    what = (f"over {n_max} seeds: mean and 95 % Student-t interval" if n_max > 1
            else "of one seed (no interval: run several seeds, finetune.seeds)")
    fig3 = save_figure(forest_figure(forest_panels(comps, roles),
                                     f"Paired change of the summed ATE ({', '.join(seqs)}) {what}"),
                       out / "figures" / "forest_paired_changes.png", dpi=110)
    fig4 = save_figure(gain_scatter_figure(gain_points(comps, roles, records)),
                       out / "figures" / "gain_vs_labels.png", dpi=110)
    verdict_md = "\n".join([
        "# The verdict over fine-tuning seeds", "",
        f"Profile '{report.profile}', test sequences {', '.join(seqs)}, alignment {align}, pipeline run "
        f"{pipeline_id()}. Every row of the tables against the same seed's baseline, and every PPnet row "
        "against the same seed's constant-velocity hint row. Figures: "
        "[forest plot](figures/forest_paired_changes.png), "
        "[gain against label accuracy](figures/gain_vs_labels.png); every seed's numbers: "
        "[verdict.json](verdict.json).", "",
        verdict_markdown(comps, seqs, heading="##") or "No row has an evaluation to compare.\n"])
    record = verdict_record(comps, seqs)
    with atomic_open(out / "verdict.md", "w", encoding="utf-8") as fh:
        fh.write(verdict_md)
    with atomic_open(out / "verdict.json", "w", encoding="utf-8") as fh:
        fh.write(json.dumps(record, indent=2) + "\n")
    parent = tracker.parent()          # the pipeline run carries the verdict table
    for p in (out / "verdict.md", out / "verdict.json", fig3, fig4):
        parent.log_artifact(p, "verdict")
    code = {LOWER: -1.0, HIGHER: 1.0}
    parent.log_metrics({f"verdict/{c[SUM].row}/vs/{c[SUM].reference}/{q}/{k}": v for c in comps
                        for q in (SUM, *seqs)
                        for k, v in (("mean_pct", c[q].interval.mean), ("lo_pct", c[q].interval.lo),
                                     ("hi_pct", c[q].interval.hi), ("n_seeds", c[q].interval.n),
                                     ("verdict", code.get(c[q].verdict, 0.0) if c[q].interval.lo is not None
                                      else None))
                        if v is not None})
    parent.flush()
    return [out / "verdict.md", out / "verdict.json", fig3, fig4]


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from motionhint.evaluation.odometry import evaluate_odometry
    from motionhint.fileio import atomic_open
    from motionhint.kitti import KittiOdometry
    from motionhint.plots import save_figure, trajectory_comparison_figure, training_curves_figure
    from motionhint.reporting.tables import reports_index
    from motionhint.tracking.runs import pipeline_id, stage_run
    from motionhint.trajectory import read_trajectory

    params = load_params(args.params)
    shared = shared_params(params, "report.out", "report.tables", "report.profile", "report.metrics_dir",
                           "report.finetune_metrics_dir", "dataset.root", "dataset.test_sequences")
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
        verdict_files = write_verdict(report, seqs, align, out, tracker)
        kind = "the embedded synthetic benchmark" if "synthetic" in str(root) else "KITTI odometry"
        figures = {
            "figures/fig1_trajectories.png": "Fig. 1: ground truth, baseline and MotionHint (unpaired), "
                                             "and their error-coloured paths, per system",
            "figures/training_curves.png": "fine-tuning curves of the baseline and MotionHint (unpaired) rows "
                                           "(losses, MLRA weight, share of samples with a motion loss)",
            "figures/forest_paired_changes.png": "the verdict over seeds: each row's mean paired change of the "
                                                 "summed ATE with its 95 % interval (verdict.md, verdict.json)",
            "figures/gain_vs_labels.png": "every (row, seed) fine-tune's label / prediction error ratio against "
                                          "its paired ATE change",
            "figures/synthetic_preview.png": "the synthetic benchmark: frames, depth, all trajectories",
        }
        for v in sorted((params.get("ppnet") or {}).get("variants", {})):
            figures[f"figures/ppnet_{v}.png"] = f"Fig. 4: PPnet ({v}) predictions coloured by uncertainty"
        text = reports_index(report.tables, figures, f"{kind} (`{root}`)", report.profile,
                             f"pipeline run {pipeline_id()}")
        with atomic_open(out / "README.md", "w", encoding="utf-8") as fh:
            fh.write(text)
        for p in (fig1, fig2, *verdict_files, out / "README.md"):
            tracker.log_artifact(p, "reports")
    return 0


def main(argv: list[str] | None = None) -> int:
    return stage_main(run, parse_args(argv))


if __name__ == "__main__":
    stage_process(main, short=True)
