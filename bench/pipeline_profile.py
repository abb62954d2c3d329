"""Run the pipeline from scratch, stage by stage, and record wall time and peak memory per stage.

    python bench/pipeline_profile.py [--profile default|smoke] [--jobs N] [--no-server] [--keep] [--resume DIR]

Works in a fresh copy of the project (a temporary git + DVC repository), so the workspace is untouched; writes
reports/pipeline_profile.json here and prints the figures as one JSON object on its last line.
Peak memory is the maximum resident set size of the stage's process tree (os.wait4's ru_maxrss).
``--resume DIR`` continues a copy kept by ``--keep`` after a failed stage: the workspace's files are copied in
again, the stages that succeeded before (read from ``--out``) are kept as recorded and the rest run;
``--rerun-from STAGE`` also runs that stage and every later one again (after a change to their code).
The stages run through ``motionhint.repro.runner.run_stages``, the runner of ``motionhint repro``: one at a time by
default, ``--jobs N`` up to N independent stages at once; each stage's wall time is its own process's, and the
total is the pipeline's elapsed time. As with ``motionhint repro``, the stages log to the copy's SQLite store
through a private MLflow server on 127.0.0.1 once it answers (``--no-server``: each stage opens the store itself).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", default="default", help="profile to run (default: the committed params.yaml)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary project copy")
    ap.add_argument("--out", default=str(ROOT / "reports" / "pipeline_profile.json"))
    ap.add_argument("--resume", metavar="DIR", help="continue the project copy DIR (kept by an earlier --keep run)")
    ap.add_argument("--jobs", type=int, default=1, help="stages at once (motionhint repro --jobs; default 1)")
    ap.add_argument("--no-server", dest="server", action="store_false",
                    help="stages log to the SQLite store directly, not through motionhint repro's MLflow server")
    ap.add_argument("--rerun-from", metavar="STAGE",
                    help="with --resume: run again from the first stage named STAGE (or STAGE@...) onwards")
    args = ap.parse_args()

    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}"}
    env.pop("DVC_ROOT", None)
    if args.resume:
        proj = Path(args.resume).resolve()
        tmp = proj.parent
        if not (proj / "dvc.yaml").is_file():
            ap.error(f"--resume {args.resume}: not a project copy (no dvc.yaml)")
        before = json.loads(Path(args.out).read_text()) if Path(args.out).is_file() else {}
        if before.get("profile", args.profile) != args.profile:
            ap.error(f"--resume: {args.out} records the {before['profile']!r} profile, not {args.profile!r}")
        done = [s for s in before.get("stages", []) if s.get("rc") == 0]
        recorded = {s["stage"]: s for s in done}
        if args.rerun_from:
            first = next((i for i, s in enumerate(done)
                          if s["stage"] == args.rerun_from or s["stage"].startswith(args.rerun_from + "@")), None)
            if first is None:
                ap.error(f"--rerun-from {args.rerun_from}: no such stage recorded in {args.out}")
            done = done[:first]
        elapsed_before = sum(float(s["wall_s"]) for s in done)   # the failed stage's time not counted
    else:
        tmp = Path(tempfile.mkdtemp(prefix="motionhint-profile-"))
        proj = tmp / "proj"
        done, recorded, elapsed_before = [], {}, 0.0
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split("\n")
    for f in filter(None, files):
        if (ROOT / f).is_file():
            (proj / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, proj / f)
    run = lambda *c: subprocess.run(list(c), cwd=proj, env=env, check=True, capture_output=True, text=True)
    if not args.resume:
        run("git", "init", "-q")
    if args.profile != "default":
        run(sys.executable, "-m", "motionhint", "profile", args.profile)
    run("git", "add", "-A")
    run("git", "-c", "user.name=bench", "-c", "user.email=bench@localhost", "commit", "-qm", "profile",
        "--allow-empty")
    if not args.resume:
        run(sys.executable, "-m", "motionhint", "tracking-init")
    names = [s for s in run(sys.executable, "-m", "dvc", "stage", "list", "--names-only").stdout.split() if s]

    from motionhint.repro.runner import run_stages

    stages = [s for s in done if s["stage"] in names]
    clock = {"start": time.perf_counter() - elapsed_before}
    partial = Path(args.out).with_suffix(".partial.json")

    def record(kind, name, outcome):
        if kind != "end":
            return
        if any(s["stage"] == name for s in stages):
            return                                  # recorded by the run this one resumes
        rec = outcome.to_dict()
        rec.pop("skipped", None)
        if outcome.rc == 0 and outcome.skipped and name in recorded:
            rec = {**recorded[name], "reused": True}        # unchanged since it was measured: keep that figure
            if args.jobs == 1:
                clock["start"] -= rec["wall_s"] - outcome.wall_s
        stages.append(rec)
        print(json.dumps(rec), file=sys.stderr, flush=True)
        partial.parent.mkdir(parents=True, exist_ok=True)
        partial.write_text(json.dumps({"profile": args.profile, "jobs": args.jobs, "stages": stages,
                                       "elapsed_s": round(time.perf_counter() - clock["start"], 1)}, indent=2) + "\n")
        if outcome.rc != 0:
            print(Path(outcome.log).read_text(errors="replace")[-4000:], file=sys.stderr)

    # one stage at a time or N at once, as `motionhint repro --jobs N`; no new stage starts after a failure
    run_stages(proj, jobs=args.jobs, env=env, on_event=record, tracking_server=args.server)
    t_all = clock["start"]
    total = time.perf_counter() - t_all
    result = {"profile": args.profile, "jobs": args.jobs, "tracking_server": args.server, "total_wall_s": round(total, 1),
              "total_wall_min": round(total / 60, 2),
              "peak_rss_mb": max((s["peak_rss_mb"] for s in stages), default=0.0),
              "stages_cpu_s": round(sum(s.get("cpu_s", 0.0) for s in stages), 1),
              "ok": all(s["rc"] == 0 for s in stages) and len(stages) == len(names),
              "resumed": bool(args.resume), "stages": stages, "cpu_count": os.cpu_count()}
    for t in ("table1", "table2", "table3"):
        p = proj / "reports" / f"{t}.md"
        if p.exists():
            result[f"{t}_md"] = p.read_text()
    out_path = Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(result, indent=2) + "\n")
    out_path.with_suffix(".partial.json").unlink(missing_ok=True)
    if not args.keep:
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        print(f"project copy kept at {proj}", file=sys.stderr)
    summary = {k: v for k, v in result.items() if not k.endswith("_md")}
    print(json.dumps(summary))
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
