"""DVC stage report@<table>: rebuild one of the paper's tables (Markdown + LaTeX) from the evaluation metrics.

Reads params.yaml (report, dataset.root, dataset.test_sequences, evaluate.align), report.metrics_dir/<row>.json
and report.finetune_metrics_dir/<row>.json of the table's rows. Writes report.out/<table>.md and <table>.tex
(what they show: motionhint.reporting.tables; the paired verdict over seeds: motionhint.reporting.verdict); the
stage's MLflow run logs the table's numbers and the paired changes as metrics.
"""

from __future__ import annotations

if __name__ == "__main__":    # `python stages/<x>.py`: stop at once where this python lacks the environment
    import os
    import runpy
    runpy.run_path(os.path.join(os.path.dirname(__file__), "_env.py"))

import argparse
import dataclasses
from pathlib import Path

from motionhint.config import load_params
from motionhint.errors import MotionHintError
from motionhint.shared_params import shared_params
from motionhint.stage import stage_main, stage_process


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--table", required=True, help="table name under params report.tables (table1, table2, table3)")
    ap.add_argument("--params", default="params.yaml")
    return ap.parse_args(argv)


def run(args: argparse.Namespace) -> int:
    from motionhint.fileio import atomic_open
    from motionhint.reporting.tables import (build_table, diagnostics_markdown, load_finetune_records, load_seed_ates,
                                             load_table_inputs, record_roles, several_seeds, to_latex, to_markdown,
                                             verdict_latex, verdict_markdown)
    from motionhint.reporting.verdict import SUM, comparisons
    from motionhint.tracking.runs import stage_run

    params = load_params(args.params)
    shared = shared_params(params, "report", "dataset.root", "dataset.test_sequences")
    cfg = shared.report
    if args.table not in cfg.tables:
        raise MotionHintError(f"unknown table '{args.table}' (params report.tables has "
                              f"{', '.join(sorted(cfg.tables))})", args.params)
    rows = cfg.tables[args.table]
    seqs, root = list(shared.dataset.test_sequences), shared.dataset.root
    kind = "the embedded synthetic benchmark" if "synthetic" in str(root) else "KITTI odometry"
    note = (f"Data: {kind} ({root}), test sequences {', '.join(seqs)}; profile '{cfg.profile}'; "
            f"alignment {(params.get('evaluate') or {}).get('align', '7dof')}.")
    with stage_run("report", params=dataclasses.asdict(cfg), tags={"table": args.table},
                   all_params=params) as tracker:
        measured = load_table_inputs(Path(cfg.metrics_dir), rows)
        table = build_table(args.table, rows, measured, seqs)
        records = load_finetune_records(Path(cfg.finetune_metrics_dir), rows)
        diag = diagnostics_markdown(table, records)
        roles = record_roles(records, Path(cfg.finetune_metrics_dir))
        seed_ates = load_seed_ates(Path(cfg.metrics_dir), rows)
        comps = comparisons(rows, roles, seed_ates, seqs) if several_seeds(seed_ates) else []
        labels = {r.key: r.label for r in table.rows}
        paired = verdict_markdown(comps, seqs, labels)
        out = Path(cfg.out)
        md = to_markdown(table, note) + ("\n" + paired if paired else "") + ("\n" + diag if diag else "")
        tex = to_latex(table, note) + ("\n" + verdict_latex(comps, seqs, args.table, labels) if comps else "")
        for suffix, text in ((".md", md), (".tex", tex)):
            with atomic_open(out / f"{args.table}{suffix}", "w", encoding="utf-8") as fh:
                fh.write(text)
            tracker.log_artifact(out / f"{args.table}{suffix}", "reports")
        # one batch: a log_metrics call per value was one sqlite transaction each (48 for table3, ~2 s of
        # the stage's 10 s on the loaded 2-core machine); with several seeds the std sits beside the mean
        names = ("t_err_pct", "r_err_deg_per_100m", "ate_m")
        tracker.log_metrics({**{f"{r.key}.{s}.{m}": v for r in table.rows for s in seqs
                            for m, v in zip(names, r.values.get(s) or []) if v is not None},
                         **{f"{r.key}.{s}.{m}_std": v for r in table.rows for s in seqs
                            for m, v in zip(names, r.std.get(s) or []) if v is not None},
                         **{f"paired.{c[SUM].row}.vs.{c[SUM].reference}.{q}.{k}": v for c in comps
                            for q in (SUM, *seqs) for k, v in (("mean_pct", c[q].interval.mean),
                                                               ("lo_pct", c[q].interval.lo),
                                                               ("hi_pct", c[q].interval.hi))
                            if v is not None}})

        print(md)
    return 0


def main(argv: list[str] | None = None) -> int:
    return stage_main(run, parse_args(argv))


if __name__ == "__main__":
    stage_process(main, short=True)      # a short process (motionhint.stage.stage_process)
