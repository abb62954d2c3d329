"""DVC stages evaluate@<ablation> and evaluate_pretrain@<system>: KITTI odometry (and depth) metrics.

Reads params.yaml (evaluate, dataset.root, dataset.test_sequences), the model folder's trajectories/NN.txt and
depth/NN.npz of every test sequence (and seeds.json with the seed folders of a several-seed row) and the
dataset's ground truth. Writes metrics/eval/<name>.json (motionhint.evaluation.records) and plots/eval/<name>/
(motionhint.evaluation.files), each atomically, and logs both to MLflow (tag ablation=<name>; one run per seed).
"""

from __future__ import annotations

if __name__ == "__main__":    # `python stages/<x>.py`: stop at once where this python lacks the environment
    import os
    import runpy
    runpy.run_path(os.path.join(os.path.dirname(__file__), "_env.py"))

import argparse
import shutil
import tempfile
from pathlib import Path
from typing import Any

from motionhint.stage import stage_main, stage_process


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model-dir", required=True, help="model folder holding trajectories/NN.txt (and depth/NN.npz)")
    ap.add_argument("--name", required=True, help="name of the outputs (metrics/eval/<name>.json, plots/eval/<name>/)")
    ap.add_argument("--params", default="params.yaml", help="params file (default: params.yaml)")
    # internal: one seed of a several-seed row, evaluated into a scratch place (see the module doc)
    for flag in ("--metrics-out", "--plots-out", "--seed-tag"):
        ap.add_argument(flag, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--one-seed", action="store_true", help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def run(args: argparse.Namespace) -> int:
    from motionhint.config import from_dict, load_params, require
    from motionhint.errors import DatasetError
    from motionhint.evaluation import records
    from motionhint.evaluation.files import evaluate_sequence, write_plots
    from motionhint.evaluation.params import EvaluateParams
    from motionhint.fileio import atomic_dir, write_json
    from motionhint.kitti import KittiOdometry
    from motionhint.shared_params import shared_params
    from motionhint.tracking.runs import stage_run

    params = load_params(args.params)
    cfg = from_dict(EvaluateParams, params.get("evaluate"), "evaluate")
    shared = shared_params(params, "dataset.root", "dataset.test_sequences")
    root, sequences = shared.dataset.root, list(shared.dataset.test_sequences)
    model_dir = Path(args.model_dir)
    if not model_dir.is_dir():
        raise DatasetError("model folder not found", model_dir)
    name = args.name
    require(bool(name) and "/" not in name and name not in (".", ".."), "--name",
            f"must be a plain file name, got {name!r}")
    system = ((params.get("ablations") or {}).get(name) or {}).get("system")
    if system is None and name.startswith("pretrain-"):
        system = name[len("pretrain-"):]
    dataset = KittiOdometry(root)
    seed_dirs, seed_records, scratch = _evaluate_other_seeds(args, model_dir)
    if seed_records is None:
        return 2
    seed_tag = args.seed_tag if args.seed_tag is not None else (seed_dirs[0][0] if seed_dirs else None)

    with stage_run("evaluate", params=cfg, tags={"ablation": name, "system": system, "seed": seed_tag},
                   all_params=params, dataset=root, dataset_context="evaluation") as tracker:
        results, summaries = {}, {}
        for seq in sequences:
            results[seq], summaries[seq] = evaluate_sequence(dataset, model_dir, seq, cfg, name)
        record = records.model_record(name, str(args.model_dir), cfg.align, summaries, list(results.values()))
        if seed_dirs:
            record = records.with_seeds(record, seed_dirs[0][0], seed_records)
        plots_dir = Path(args.plots_out) if args.plots_out else Path("plots") / "eval" / name
        with atomic_dir(plots_dir) as tmp:
            for seed in seed_records:
                shutil.copytree(Path(scratch.name) / f"plots-{seed}", tmp / f"seed-{seed}")
            write_plots(tmp, name, cfg.align, results, summaries)
        metrics_path = Path(args.metrics_out) if args.metrics_out else Path("metrics") / "eval" / f"{name}.json"
        write_json(metrics_path, record)
        tracker.log_metrics(records.logged_metrics(summaries, record))
        tracker.log_artifact(metrics_path, "metrics")
        tracker.log_artifact(plots_dir, "plots")
        for seq, s in summaries.items():
            print(records.sequence_line(name, seq, s))
        print(f"wrote {metrics_path} and {plots_dir}/")
    if scratch is not None:
        scratch.cleanup()
    return 0


def _evaluate_other_seeds(args: argparse.Namespace, model_dir: Path) -> tuple[list, dict | None, Any]:
    """Evaluate the seeds after the first of a several-seed row (``seeds.json``) into a scratch folder:
    ``(seed folders, {seed: record}, scratch)``; the records are None when one of them failed (its error is
    printed)."""
    from motionhint.fileio import read_json
    from motionhint.seeds import read_seed_folders

    seed_dirs = [] if args.one_seed else read_seed_folders(model_dir)
    if len(seed_dirs) < 2:
        return seed_dirs, {}, None
    scratch = tempfile.TemporaryDirectory(prefix="motionhint-eval-seeds-")
    records: dict[int, Any] = {}
    for seed, folder in seed_dirs[1:]:
        out = Path(scratch.name) / f"{seed}.json"
        rc = main(["--model-dir", str(folder), "--name", args.name, "--params", args.params, "--one-seed",
                   "--seed-tag", str(seed), "--metrics-out", str(out),
                   "--plots-out", str(Path(scratch.name) / f"plots-{seed}")])
        if rc != 0:
            scratch.cleanup()
            return seed_dirs, None, None
        records[seed] = read_json(out)
    return seed_dirs, records, scratch


def main(argv: list[str] | None = None) -> int:
    return stage_main(run, parse_args(argv))


if __name__ == "__main__":
    stage_process(main, short=True)
