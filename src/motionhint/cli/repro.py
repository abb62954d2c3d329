"""``motionhint repro [--jobs N] [--force] [TARGET ...]``: the DVC pipeline with up to N stages at once
(motionhint.repro)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = ("Bring the pipeline up to date as `dvc repro` does, with up to N independent stages running "
                     "at once (each one a `dvc repro --single-item` of its own: DVC skips, hashes and locks it as "
                     "usual). Each stage's output goes to .dvc/tmp/repro/<stage>.log; a failed stage's last lines "
                     "are printed and no further stage starts.")
    p.add_argument("targets", nargs="*", metavar="TARGET",
                   help="stages (or a foreach group's name) to bring up to date with everything upstream "
                        "(default: the whole pipeline)")
    p.add_argument("-j", "--jobs", type=int, default=1,
                   help="stages at once (default 1; 2 uses both cores of a laptop, where most stages are "
                        "start-up bound)")
    p.add_argument("-f", "--force", action="store_true", help="run every stage even when it is up to date")
    p.add_argument("--cwd", default=".", help="project folder (default: the current one)")
    p.add_argument("--no-server", dest="server", action="store_false",
                   help="stages log to the SQLite store directly (default: through a private MLflow server on "
                        "127.0.0.1 over the same store while this runs, which saves each stage 3-5 CPU-s of "
                        "MLflow client; the runs are the same)")
    p.add_argument("--json", metavar="FILE", help="also write each stage's wall time, peak memory and exit code")


def run(args: argparse.Namespace) -> int:
    from motionhint.fileio import write_json
    from motionhint.repro.runner import run_stages

    root = Path(args.cwd).resolve()
    if not (root / "dvc.yaml").is_file():
        print(f"error: {root}: no dvc.yaml here (use --cwd)", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    ended = [0]

    def report(kind: str, stage: str, outcome) -> None:
        if kind == "start":
            print(f"[{time.perf_counter() - t0:7.1f} s] start   {stage}", flush=True)
            return
        ended[0] += 1
        what = "failed" if outcome.rc else ("up to date" if outcome.skipped else "done")
        print(f"[{time.perf_counter() - t0:7.1f} s] {what:<7} {stage} ({outcome.wall_s:.1f} s"
              + (f", exit {outcome.rc}" if outcome.rc else "") + ")", flush=True)

    outcomes = run_stages(root, jobs=args.jobs, targets=args.targets, force=args.force, on_event=report,
                          tracking_server=args.server)
    total = time.perf_counter() - t0
    bad = [o for o in outcomes if o.rc]
    for o in bad:
        text = Path(o.log).read_text(encoding="utf-8", errors="replace").splitlines()
        print(f"\n--- {o.stage} (exit {o.rc}); the last lines of {o.log}:", file=sys.stderr)
        print("\n".join(text[-40:]), file=sys.stderr)
    ran = sum(1 for o in outcomes if o.rc == 0 and not o.skipped)
    fresh = sum(1 for o in outcomes if o.skipped)
    print(f"{ran} stage(s) ran, {fresh} up to date, {len(bad)} failed, in {total / 60:.2f} min "
          f"with {args.jobs} job(s)")
    if args.json:
        write_json(args.json, {"jobs": args.jobs, "total_wall_s": round(total, 1),
                               "stages": [o.to_dict() for o in outcomes]})
    return 1 if bad else 0
