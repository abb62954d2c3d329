"""DVC stage `figures`: the trajectory comparison of Fig. 1, the fine-tuning curves, the verdict over seeds, and
reports/README.md.

Reads params.yaml (report, dataset.root, dataset.test_sequences, evaluate.align, ppnet.variants), the baseline and
MotionHint (unpaired) rows' models/finetune/<row>/ (trajectories, history.json), and report.metrics_dir/<row>.json
and report.finetune_metrics_dir/<row>.json of every row of report.tables. Writes reports/figures/
fig1_trajectories.png, training_curves.png, forest_paired_changes.png, gain_vs_labels.png, reports/verdict.md,
reports/verdict.json and reports/README.md (what they show: motionhint.reporting.figures, .tables, .verdict);
the verdict's table and figures also go to the pipeline's MLflow parent run (verdict/...).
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
from motionhint.shared_params import shared_params
from motionhint.stage import stage_main, stage_process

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
    from motionhint.reporting.figures import verdict_page
    from motionhint.reporting.tables import (forest_panels, gain_points, load_finetune_records, load_seed_ates,
                                             record_roles, verdict_record)
    from motionhint.reporting.verdict import HIGHER, LOWER, SUM, comparisons
    from motionhint.tracking.runs import pipeline_id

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
    verdict_md = verdict_page(report.profile, seqs, align, pipeline_id(), comps)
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
    from motionhint.fileio import atomic_open
    from motionhint.kitti import KittiOdometry
    from motionhint.plots import save_figure, trajectory_comparison_figure, training_curves_figure
    from motionhint.reporting.figures import figure_captions, training_curves, trajectory_rows
    from motionhint.reporting.tables import reports_index
    from motionhint.tracking.runs import pipeline_id, stage_run

    params = load_params(args.params)
    shared = shared_params(params, "report.out", "report.tables", "report.profile", "report.metrics_dir",
                           "report.finetune_metrics_dir", "dataset.root", "dataset.test_sequences")
    report = shared.report
    out = Path(report.out)
    root, seqs = shared.dataset.root, list(shared.dataset.test_sequences)
    align = (params.get("evaluate") or {}).get("align", "7dof")
    ds = KittiOdometry(root)
    with stage_run("figures", params=params.get("report"), all_params=params) as tracker:
        rows = trajectory_rows(ds, Path(args.models), seqs, align, root)
        fig1 = save_figure(trajectory_comparison_figure(rows, f"Trajectories ({align} aligned)"),
                           out / "figures" / "fig1_trajectories.png", dpi=110)
        curves = training_curves(Path(args.models))
        fig2 = save_figure(training_curves_figure(curves, "MotionHint fine-tuning"),
                           out / "figures" / "training_curves.png", dpi=100)
        verdict_files = write_verdict(report, seqs, align, out, tracker)
        kind = "the embedded synthetic benchmark" if "synthetic" in str(root) else "KITTI odometry"
        figures = figure_captions((params.get("ppnet") or {}).get("variants", {}))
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
