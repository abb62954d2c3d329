"""DVC stage report@<table>: rebuild one of the paper's tables (Markdown + LaTeX) from the evaluation metrics."""

from __future__ import annotations

try:                                     # the interpreter that DVC ran must be the project's environment
    import motionhint  # noqa: F401
except ModuleNotFoundError:
    raise SystemExit(f"error: {__import__('sys').executable} cannot import motionhint: activate the project's "
                     "environment first (`. .venv/bin/activate`, see README.md), then `dvc checkout` restores the "
                     "outputs DVC removed before running this stage") from None

import argparse
import dataclasses
import gc
import sys
from pathlib import Path

from motionhint.config import from_dict, load_params, require
from motionhint.errors import MotionHintError


@dataclasses.dataclass
class ReportConfig:
    out: str = "reports"
    metrics_dir: str = "metrics/eval"
    profile: str = "default"
    tables: dict[str, list[str]] = dataclasses.field(default_factory=dict)

    def validate(self, where: str) -> None:
        require(bool(self.tables), f"{where}.tables", "at least one table is needed")
        for name, rows in self.tables.items():
            require(len(rows) >= 1, f"{where}.tables.{name}", "a table needs at least one row")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--table", required=True, help="table name under params report.tables (table1, table2, table3)")
    ap.add_argument("--params", default="params.yaml")
    args = ap.parse_args(argv)
    try:
        from motionhint.fileio import atomic_open
        from motionhint.reporting import build_table, load_table_inputs, to_latex, to_markdown
        from motionhint.tracking import stage_run

        params = load_params(args.params)
        cfg = from_dict(ReportConfig, params.get("report"), "report")
        if args.table not in cfg.tables:
            raise MotionHintError(f"unknown table '{args.table}' (params report.tables has "
                                  f"{', '.join(sorted(cfg.tables))})", args.params)
        rows = cfg.tables[args.table]
        seqs = list((params.get("dataset") or {}).get("test_sequences") or ["09", "10"])
        root = (params.get("dataset") or {}).get("root", "")
        kind = "the embedded synthetic benchmark" if "synthetic" in str(root) else "KITTI odometry"
        note = (f"Data: {kind} ({root}), test sequences {', '.join(seqs)}; profile '{cfg.profile}'; "
                f"alignment {(params.get('evaluate') or {}).get('align', '7dof')}.")
        with stage_run("report", params=dataclasses.asdict(cfg), tags={"table": args.table},
                       all_params=params) as run:
            measured = load_table_inputs(Path(cfg.metrics_dir), rows)
            table = build_table(args.table, rows, measured, seqs)
            out = Path(cfg.out)
            for suffix, text in ((".md", to_markdown(table, note)), (".tex", to_latex(table, note))):
                with atomic_open(out / f"{args.table}{suffix}", "w", encoding="utf-8") as fh:
                    fh.write(text)
                run.log_artifact(out / f"{args.table}{suffix}", "reports")
            # one batch: a log_metrics call per value was one sqlite transaction each (48 for table3, ~2 s of
            # the stage's 10 s on the loaded 2-core machine); with several seeds the std sits beside the mean
            names = ("t_err_pct", "r_err_deg_per_100m", "ate_m")
            run.log_metrics({**{f"{r.key}.{s}.{m}": v for r in table.rows for s in seqs
                                for m, v in zip(names, r.values.get(s) or []) if v is not None},
                             **{f"{r.key}.{s}.{m}_std": v for r in table.rows for s in seqs
                                for m, v in zip(names, r.std.get(s) or []) if v is not None}})
            print(to_markdown(table, note))
    except MotionHintError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    # a short process: no cyclic garbage collection (MLflow's and SQLAlchemy's imports build ~10^6 objects that
    # each full collection walks), and none of the heap at exit (see bench/stage_startup.py: CPU of the MLflow
    # part -45 %, interpreter exit 2 s -> 0.1 s on the loaded 2-core machine)
    gc.disable()
    rc = main()
    gc.freeze()
    raise SystemExit(rc)
