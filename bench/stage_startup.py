"""Start-up of the stages that train nothing: report, figures, evaluate (and evaluate_pretrain, the same
script), import_trajectories; optionally DVC's own overhead per stage.

What it measures. Every stage runs for real, as a fresh process, in a throw-away project (a git + DVC repository
under a temporary folder: this tree's dvc.yaml, params.yaml, stages/ and src/, a small KITTI-layout dataset of
the test sequences 09/10 with ground truth, predicted trajectories and fine-tuning histories of the models the
stages read, TUM keyframes for an import source) and logs to a real MLflow store (sqlite in that project). The
interpreter runs a short driver that runs the stage script exactly as ``python stages/<x>.py ...`` does (runpy, as
``__main__``) and timestamps, around the real ``motionhint.tracking.runs.stage_run`` and changing nothing it calls:

* ``python_s``          process spawned -> first line of the driver (the interpreter's own start);
* ``prep_s``            -> ``stage_run(...)`` called: the script's imports, argparse, params parsed and checked,
                           inputs opened;
* ``tracking_open_s``   -> its block entered: MLflow imported, store opened, parent and stage runs created, params
                           logged;
* ``work_s``            -> the block left: the stage's work (with what it imports inside, e.g. matplotlib, evo) and
                           its MLflow logging calls;
* ``tracking_close_s``  -> ``stage_run`` returned (the runs' end status);
* ``exit_s``            -> the process ended (the rest of ``main`` and the interpreter's shutdown).

``startup_s`` = spawn -> the first line of the stage's work (python + prep + tracking_open); ``startup_untracked_s``
the same without MLflow's part (python + prep); ``total_s`` the whole process, ``cpu_s`` its user + system CPU
seconds (less sensitive than wall time to other jobs on the machine), ``peak_rss_gb`` its peak resident memory.
``plain_total_s`` is the stage run as DVC runs it (``python stages/<x>.py ...``, no driver): the driver costs
nothing measurable. ``--tracking-off`` adds the stage with ``MOTIONHINT_TRACKING=0`` (what MLflow costs). Each
figure is the median of ``--repeat`` runs after one warm-up run (which also compiles the bytecode). ``--dvc`` adds,
per stage, ``dvc repro --single-item <stage>`` of the up-to-date stage (DVC's own start, dvc.yaml and params
parsing, dependency hashing: what DVC costs before it decides to run nothing) and with ``--force`` (DVC plus the
stage; ``dvc_adds_s`` = that minus ``plain_total_s``). The ``--importtime`` stage (default report) also runs under
``python -X importtime``; its ten most expensive top-level imports (cumulative) go into the JSON. ``--tree DIR``
measures another tree (e.g. ``git archive <commit>`` unpacked) for a before / after comparison side by side;
``--server`` logs to a real MLflow tracking server over HTTP instead of the sqlite file.

Usage: ``python bench/stage_startup.py [--repeat N] [--stages report,...] [--dvc] [--tracking-off] [--tree DIR]``;
prints one JSON object on its last line. On a machine shared with other jobs every figure is inflated: compare
runs made side by side.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
N_FRAMES = {"09": 420, "10": 330}      # about 1 m per frame: segments of 100-400 m on both test sequences
ROWS = ("baseline", "unpaired")

DRIVER = r"""
import time
t_first = time.time()
import contextlib, json, os, runpy, sys
marks = {"first_line": t_first}
import motionhint.tracking.runs as _tracking
_stage_run = _tracking.stage_run

@contextlib.contextmanager
def _timed_stage_run(*args, **kwargs):
    marks["open"] = time.time()
    try:
        with _stage_run(*args, **kwargs) as run:
            marks["work_start"] = time.time()
            try:
                yield run
            finally:
                marks["work_end"] = time.time()
    finally:
        marks["closed"] = time.time()

_tracking.stage_run = _timed_stage_run
script = sys.argv[1]
sys.argv = sys.argv[1:]
sys.path[0] = os.path.dirname(os.path.abspath(script))
try:
    runpy.run_path(script, run_name="__main__")
finally:
    with open(os.environ["STAGE_STARTUP_MARKS"], "w") as fh:
        json.dump(marks, fh)
"""


def drive(n: int, seed: int, scale: float = 1.0, drift: float = 0.0) -> np.ndarray:
    """A smooth forward drive of ``n`` poses (about ``scale`` m per frame, slow turns); ``drift`` bends it."""
    from motionhint import geometry as g

    rng = np.random.default_rng(seed)
    k = np.arange(n - 1)
    v = np.zeros((n - 1, 6))
    v[:, 2] = scale * (1.0 + 0.2 * np.sin(k / 40.0))
    v[:, 4] = 0.012 * np.sin(k / 70.0 + seed) + drift
    v[:, :3] += 0.01 * scale * rng.standard_normal((n - 1, 3))
    return g.relative_to_absolute(g.vec_to_se3(v))


def build_project(dst: Path, env: dict[str, str], tree: Path = REPO) -> dict[str, list[str]]:
    """The throw-away project; returns the stage commands to measure (name -> argv after ``python``)."""
    from motionhint import kitti
    from motionhint.trajectory import Trajectory, write_trajectory

    for name in ("dvc.yaml", "params.yaml"):
        shutil.copy2(tree / name, dst / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(tree / "stages", dst / "stages", ignore=ignore)
    shutil.copytree(tree / "src", dst / "src", ignore=ignore)
    params = yaml.safe_load((dst / "params.yaml").read_text())
    root = "data/bench_kitti"
    params["dataset"]["root"] = root
    params["dataset"]["test_sequences"] = sorted(N_FRAMES)
    params["trajectories"]["sources"]["bench_tum"] = {
        "path": "data/bench_slam", "pattern": "{seq}/KeyFrameTrajectory.txt", "format": "tum",
        "dataset": root, "sequences": sorted(N_FRAMES)}
    (dst / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))

    ds = dst / root
    for i, (seq, n) in enumerate(sorted(N_FRAMES.items())):
        gt = drive(n, seed=i)
        write_trajectory(ds / "poses" / f"{seq}.txt", Trajectory(gt), "kitti")
        kitti.write_times(ds / "sequences" / seq / "times.txt", 0.1 * np.arange(n))
        calib = {f"P{j}": np.array([[707.0, 0, 601.9, 0], [0, 707.0, 183.1, 0], [0, 0, 1, 0]]) for j in range(4)}
        calib["Tr"] = np.eye(4)[:3]
        kitti.write_calib(ds / "sequences" / seq / "calib.txt", calib)
        # the models' predictions: the same drive at an unknown scale with a heading drift (as a monocular VO)
        for j, system in enumerate(("monodepth2", "scdepth")):
            for r, row in enumerate(ROWS):
                pred = drive(n, seed=i, scale=0.3 + 0.1 * j, drift=0.0004 * (1 + j + 2 * r))
                d = dst / "models" / "finetune" / f"{system}-{row}"
                write_trajectory(d / "trajectories" / f"{seq}.txt",
                                 Trajectory(pred, frames=np.arange(n, dtype=np.int64)), "kitti")
        kf = np.arange(0, n, 3)
        slam = drive(n, seed=i, scale=0.5, drift=0.0003)[kf]
        write_trajectory(dst / "data" / "bench_slam" / seq / "KeyFrameTrajectory.txt",
                         Trajectory(slam, stamps=0.1 * kf), "tum")
    steps = list(range(0, 200, 10))
    for d in (dst / "models" / "finetune").iterdir():
        hist = {"step": steps, "loss_origin": [0.2 - 0.0004 * s for s in steps],
                "loss_motion": [0.05 - 0.0001 * s for s in steps], "w_motion": [0.5] * len(steps),
                "labelled_share": [0.8] * len(steps)}
        (d / "history.json").write_text(json.dumps(hist))

    run(["git", "init", "-q"], dst, env)
    run(["git", "-c", "user.name=bench", "-c", "user.email=bench@localhost", "add", "-A"], dst, env)
    run(["git", "-c", "user.name=bench", "-c", "user.email=bench@localhost", "commit", "-q", "-m", "bench"],
        dst, env)
    run([str(Path(sys.executable).parent / "dvc"), "init", "-q"], dst, env)
    run([str(Path(sys.executable).parent / "dvc"), "config", "core.analytics", "false"], dst, env)

    table = "table3"
    return {
        "evaluate": ["stages/evaluate.py", "--model-dir", "models/finetune/monodepth2-baseline",
                     "--name", "monodepth2-baseline"],
        "report": ["stages/report.py", "--table", table],
        "figures": ["stages/figures.py"],
        "import_trajectories": ["stages/import_trajectories.py", "--source", "bench_tum"],
    }


def run(cmd: list[str], cwd: Path, env: dict[str, str], usage: dict[str, float] | None = None) -> float:
    """Run ``cmd``; its wall seconds. ``usage`` receives its CPU seconds (user + system) and peak RSS (GB)."""
    t0 = time.time()
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        p = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=out, stderr=err, text=True)
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.time() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
        if p.returncode != 0:
            out.seek(0)
            err.seek(0)
            raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}) in {cwd}:\n{out.read()[-2000:]}\n"
                             f"{err.read()[-3000:]}")
    if usage is not None:
        usage["cpu_s"] = ru.ru_utime + ru.ru_stime
        usage["peak_rss_gb"] = ru.ru_maxrss / 1024 ** 2
    return wall


def fill_metrics(proj: Path) -> None:
    """metrics/eval/<row>.json of every report row: the evaluate stage's real output, one copy per row name."""
    params = yaml.safe_load((proj / "params.yaml").read_text())
    src = json.loads((proj / "metrics" / "eval" / "monodepth2-baseline.json").read_text())
    for rows in params["report"]["tables"].values():
        for row in rows:
            p = proj / "metrics" / "eval" / f"{row}.json"
            if not p.exists():
                p.write_text(json.dumps({**src, "name": row}))


def timed_stage(proj: Path, argv: list[str], env: dict[str, str]) -> dict[str, float]:
    marks_path = proj / ".stage_marks.json"
    marks_path.unlink(missing_ok=True)
    usage: dict[str, float] = {}
    t0 = time.time()
    wall = run([sys.executable, "-c", DRIVER, *argv], proj, {**env, "STAGE_STARTUP_MARKS": str(marks_path)}, usage)
    t_end = t0 + wall
    m = json.loads(marks_path.read_text())
    return {"python_s": m["first_line"] - t0, "prep_s": m["open"] - m["first_line"],
            "tracking_open_s": m["work_start"] - m["open"], "work_s": m["work_end"] - m["work_start"],
            "tracking_close_s": m["closed"] - m["work_end"], "exit_s": t_end - m["closed"],
            "startup_s": m["work_start"] - t0, "startup_untracked_s": m["open"] - t0, "total_s": wall, **usage}


def top_imports(proj: Path, argv: list[str], env: dict[str, str], n: int = 10) -> list[dict[str, object]]:
    """The ``n`` most expensive top-level imports (cumulative microseconds -> seconds) of one real stage run."""
    p = subprocess.run([sys.executable, "-X", "importtime", *argv], cwd=proj, env=env, capture_output=True,
                       text=True)
    if p.returncode != 0:
        raise SystemExit(f"-X importtime {' '.join(argv)} failed:\n{p.stderr[-3000:]}")
    rows = []
    for line in p.stderr.splitlines():
        # "import time: <self us> | <cumulative us> | <name>", the name indented by two spaces per nesting level
        parts = line.split("|")
        if not line.startswith("import time:") or len(parts) != 3 or not parts[1].strip().isdigit():
            continue
        if len(parts[2]) - len(parts[2].lstrip(" ")) == 1:
            rows.append({"module": parts[2].strip(), "cumulative_s": int(parts[1]) / 1e6})
    rows.sort(key=lambda r: -r["cumulative_s"])
    return rows[:n]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=5, help="runs per stage after one warm-up run (default 5)")
    ap.add_argument("--stages", default="evaluate,report,figures,import_trajectories",
                    help="comma-separated, of: evaluate, report, figures, import_trajectories")
    ap.add_argument("--dvc", action="store_true", help="also time dvc repro --single-item (up to date, --force)")
    ap.add_argument("--importtime", default="report", help="the stage whose import-time top 10 is reported")
    ap.add_argument("--tracking-off", action="store_true",
                    help="also run each stage with MOTIONHINT_TRACKING=0 (no MLflow): what tracking costs")
    ap.add_argument("--server", action="store_true",
                    help="log to a real MLflow tracking server (HTTP, started here; tests/mlflow_server.py) instead "
                         "of the default sqlite store: the stage's client then imports no SQLAlchemy store")
    ap.add_argument("--tree", default=str(REPO),
                    help="the project tree whose dvc.yaml, params.yaml, stages/ and src/ are measured (default: "
                         "this one; e.g. an export of an older commit for a side-by-side comparison)")
    ap.add_argument("--keep", action="store_true", help="keep the throw-away project (its path is printed)")
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error("--repeat must be at least 1")

    tmp = Path(tempfile.mkdtemp(prefix="motionhint-startup-"))
    proj = tmp / "proj"
    proj.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "DVC_"))}
    env.update({"PYTHONPATH": str(proj / "src"), "PATH": f"{Path(sys.executable).parent}:{env.get('PATH', '')}",
                "MOTIONHINT_TRACKING": "1", "OMP_NUM_THREADS": "1"})
    server = contextlib.nullcontext(None)
    if args.server:
        sys.path.insert(0, str(REPO / "tests"))
        from mlflow_server import mlflow_server

        (tmp / "server").mkdir()
        server = mlflow_server(tmp / "server")
    try:
        url = server.__enter__()
        if url:
            env["MLFLOW_TRACKING_URI"] = url
        commands = build_project(proj, env, Path(args.tree).resolve())
        # the evaluate stage's output feeds the report stage; the first run also creates the MLflow store
        run([sys.executable, *commands["evaluate"]], proj, env)
        fill_metrics(proj)
        wanted = [s.strip() for s in args.stages.split(",") if s.strip()]
        unknown = sorted(set(wanted) - set(commands))
        if unknown:
            ap.error(f"--stages: unknown {', '.join(unknown)} (known: {', '.join(commands)})")
        stages: dict[str, dict[str, float]] = {}
        for name in wanted:
            argv = commands[name]
            timed_stage(proj, argv, env)                      # warm-up
            phases = [timed_stage(proj, argv, env) for _ in range(args.repeat)]
            plain = []
            for _ in range(args.repeat):
                u: dict[str, float] = {}
                plain.append((run([sys.executable, *argv], proj, env, u), u["cpu_s"]))
            fig = {k: round(statistics.median(p[k] for p in phases), 3) for k in phases[0]}
            fig["plain_total_s"] = round(statistics.median(w for w, _ in plain), 3)
            fig["plain_cpu_s"] = round(statistics.median(c for _, c in plain), 3)
            if args.tracking_off:
                off_env = {**env, "MOTIONHINT_TRACKING": "0"}
                off = []
                for _ in range(args.repeat):
                    u: dict[str, float] = {}
                    off.append((run([sys.executable, *argv], proj, off_env, u), u["cpu_s"]))
                fig["tracking_off_total_s"] = round(statistics.median(w for w, _ in off), 3)
                fig["tracking_off_cpu_s"] = round(statistics.median(c for _, c in off), 3)
            if args.dvc:
                dvc = str(Path(sys.executable).parent / "dvc")
                target = {"evaluate": "evaluate@monodepth2-baseline", "report": "report@table3",
                          "figures": "figures", "import_trajectories": "import_trajectories@bench_tum"}[name]
                run([dvc, "repro", "--single-item", target], proj, env)       # runs it, writes dvc.lock
                for key, extra in (("dvc_up_to_date", []), ("dvc_force", ["--force"])):
                    walls, cpus = [], []
                    for _ in range(args.repeat):
                        u: dict[str, float] = {}
                        walls.append(run([dvc, "repro", "--single-item", *extra, target], proj, env, u))
                        cpus.append(u["cpu_s"])
                    fig[f"{key}_s"] = round(statistics.median(walls), 3)
                    fig[f"{key}_cpu_s"] = round(statistics.median(cpus), 3)
                fig["dvc_adds_s"] = round(fig["dvc_force_s"] - fig["plain_total_s"], 3)
                fig["dvc_adds_cpu_s"] = round(fig["dvc_force_cpu_s"] - fig["plain_cpu_s"], 3)
            stages[name] = fig
            print(f"{name}: " + ", ".join(f"{k} {v}" for k, v in fig.items()), file=sys.stderr, flush=True)
        python_alone = statistics.median(run([sys.executable, "-c", "pass"], proj, env) for _ in range(args.repeat))
        imports = top_imports(proj, commands[args.importtime], env) if args.importtime in commands else []
        load = os.getloadavg()
    finally:
        server.__exit__(None, None, None)
        if args.keep:
            print(f"project kept at {proj}", file=sys.stderr)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps({"tree": str(Path(args.tree).resolve()), "store": "server" if args.server else "sqlite",
                      "repeat": args.repeat, "python_alone_s": round(python_alone, 3),
                      "load_average_1min": round(load[0], 2), "stages": stages,
                      f"importtime_top10_{args.importtime}": imports}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
