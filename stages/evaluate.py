"""DVC stages evaluate@<ablation> and evaluate_pretrain@<system>: KITTI odometry (and depth) metrics.

For every test sequence NN (params ``dataset.test_sequences``) this reads the predicted trajectory
``<model dir>/trajectories/NN.txt`` (KITTI format, written by the pretrain / finetune stages) and the
ground truth of the dataset (``dataset.root``), and evaluates it with the kitti-odom-eval semantics
(params ``evaluate``). Where ``<model dir>/depth/NN.npz`` exists (``depth``: float16 ``[N, H, W]`` predicted
depth at the network resolution, ``frames``: ``[N]`` frame indices) and the dataset has ground-truth depth
for those frames, the depth metrics are added (predictions resized bilinearly to the ground truth).

Outputs (each written atomically):
  metrics/eval/<name>.json       {"sequences": {"09": {...}, ...}, "mean": {...}, "pooled": {...}, ...}
  plots/eval/<name>/             trajectory_NN.csv (source, frame, x, z: aligned ground truth and prediction),
                                 trajectory_NN.png (x-z view), segment_errors.csv (errors per length)
Metrics and both outputs are also logged to MLflow (tag ``ablation=<name>``).

Several seeds: where the model folder holds ``seeds.json`` (finetune.seeds with more than one seed), every
seed's folder is evaluated (one MLflow run each, tag ``seed``). The record keeps the first seed's figures where a
single-seed record has them and adds ``seeds`` (each seed's ``sequences``, ``mean``, ``pooled``) and
``over_seeds`` (mean, sample std and count over the seeds, :func:`motionhint.reporting.over_seeds`), which the
reports show as mean +- std; the plots folder has the first seed's plots and a ``seed-<s>/`` folder for each other.
"""

from __future__ import annotations

if __name__ == "__main__":    # `python stages/<x>.py`: stop at once where this python lacks the environment
    import os
    import runpy
    runpy.run_path(os.path.join(os.path.dirname(__file__), "_env.py"))

import argparse
import io
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from motionhint.config import from_dict, load_params, require
from motionhint.errors import DatasetError, FormatError, MotionHintError
from motionhint.fileio import atomic_dir, write_json
from motionhint.shared_params import shared_params
from motionhint.stage import stage_main, stage_process


def _read_prediction(path: Path):
    from motionhint.trajectory import read_trajectory

    if not path.is_file():
        raise FormatError("predicted trajectory not found (the pretrain / finetune stage writes it)", path)
    traj = read_trajectory(path, "auto")
    if traj.frames is None:
        raise FormatError("predicted trajectory has timestamps but no frame indices (expected KITTI format)", path)
    return traj


def _load_depth_npz(path: Path) -> tuple[np.ndarray, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("depth", "frames") if k not in z.files]
            if missing:
                raise FormatError(f"missing array(s) {', '.join(missing)} (has {', '.join(z.files) or 'none'})", path)
            depth, frames = z["depth"], z["frames"]
    except (OSError, ValueError) as e:
        raise FormatError(f"cannot read the depth archive: {e}", path) from None
    if depth.ndim != 3:
        raise FormatError(f"'depth' must be [N, H, W], got shape {list(depth.shape)}", path)
    if frames.shape != (depth.shape[0],) or frames.dtype.kind not in "iu":
        raise FormatError(f"'frames' must be {depth.shape[0]} integers, got {frames.dtype} {list(frames.shape)}",
                          path)
    if len(np.unique(frames)) != len(frames):
        raise FormatError("'frames' lists a frame more than once", path)
    return depth, frames.astype(np.int64)


def evaluate_depth(npz: Path, sequence: Any, depth_cfg: Any) -> dict[str, Any] | None:
    """Depth metrics of one sequence's predictions, or None when the dataset has no depth for them."""
    from motionhint.evaluation import aggregate_depth_metrics, depth_image_metrics, resize_depth

    depth, frames = _load_depth_npz(npz)
    n = sequence.num_frames
    bad = frames[(frames < 0) | (frames >= n)]
    if bad.size:
        raise FormatError(f"frame {int(bad[0])} is outside the sequence (0..{n - 1})", npz)
    rows = []
    for pred, f in zip(depth, frames.tolist()):
        gt = sequence.load_depth(f)
        if gt is None:
            continue
        p = resize_depth(pred.astype(np.float32), gt.shape)
        try:
            r = depth_image_metrics(p, gt, depth_cfg.min_depth, depth_cfg.max_depth, depth_cfg.median_scaling)
        except MotionHintError as e:
            raise FormatError(f"frame {f}: {e.reason}", npz) from None
        if r is not None:
            rows.append(r)
    if not rows:
        return None
    return aggregate_depth_metrics(rows)


def _csv(rows: list[list[Any]], header: list[str]) -> str:
    buf = io.StringIO()
    buf.write(",".join(header) + "\n")
    for r in rows:
        buf.write(",".join(v if isinstance(v, str) else (f"{v:.6f}" if isinstance(v, float) else str(v))
                           for v in r) + "\n")
    return buf.getvalue()


def trajectory_csv(result: Any) -> str:
    """``source,frame,x,z`` rows of the aligned ground truth (``gt``), then the prediction (``pred``)."""
    rows: list[list[Any]] = []
    for source, poses in (("gt", result.gt), ("pred", result.pred)):
        for f, T in zip(result.frames.tolist(), poses):
            rows.append([source, int(f), float(T[0, 3]), float(T[2, 3])])
    return _csv(rows, ["source", "frame", "x", "z"])


def segment_errors_csv(per_sequence: dict[str, dict[str, Any]]) -> str:
    """``length,t_err_pct,r_err_deg_per_100m,n_segments,sequence`` for every length that has segments."""
    rows: list[list[Any]] = []
    for seq, summary in per_sequence.items():
        for key, v in summary["per_length"].items():
            if v["n_segments"]:
                rows.append([key, v["t_err_pct"], v["r_err_deg_per_100m"], v["n_segments"], seq])
    return _csv(rows, ["length", "t_err_pct", "r_err_deg_per_100m", "n_segments", "sequence"])


_SEQ_KEYS = ("t_err_pct", "r_err_deg_per_100m", "ate_m", "rpe_m", "rpe_deg", "n_segments", "n_frames", "n_frames_gt",
             "scale")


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
    from motionhint.evaluation import EvaluateParams, evaluate_odometry, mean_of_sequences, pooled_summary
    from motionhint.kitti import KittiOdometry
    from motionhint.plots import save_figure, trajectory_figure
    from motionhint.tracking import stage_run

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
                   all_params=params, dataset=root, dataset_context="evaluation") as run:
        results, summaries = {}, {}
        for seq in sequences:
            pred_path = model_dir / "trajectories" / f"{seq}.txt"
            pred = _read_prediction(pred_path)
            gt = dataset.ground_truth(seq)
            if gt is None:
                raise DatasetError(f"no ground-truth poses for test sequence {seq}", dataset.pose_path(seq))
            try:
                res = evaluate_odometry(gt, pred, cfg.align, cfg.segment_lengths, cfg.step_size)
            except MotionHintError as e:
                raise MotionHintError(f"cannot evaluate against {dataset.pose_path(seq)}: {e}",
                                      pred_path) from None
            summary = res.summary()
            if res.partial:       # evaluated on the common frames, as kitti-odom-eval; never silently
                print(f"warning: {name} {seq}: {pred_path}: {res.coverage_note()}", file=sys.stderr)
            npz = model_dir / "depth" / f"{seq}.npz"
            if npz.is_file():
                d = evaluate_depth(npz, dataset.sequence(seq), cfg.depth)
                if d is not None:
                    summary["depth"] = d
            results[seq], summaries[seq] = res, summary

        record: dict[str, Any] = {
            "name": name,
            "model_dir": str(args.model_dir),
            "align": cfg.align,
            "sequences": {s: {k: v[k] for k in _SEQ_KEYS} | ({"depth": v["depth"]} if "depth" in v else {})
                          for s, v in summaries.items()},
            "mean": mean_of_sequences(list(summaries.values())),
        }
        if all("depth" in v for v in summaries.values()):
            record["mean"]["depth"] = {k: float(np.mean([v["depth"][k] for v in summaries.values()]))
                                       for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")}
        pooled = pooled_summary(list(results.values()))
        record["pooled"] = {k: pooled[k] for k in ("t_err_pct", "r_err_deg_per_100m", "n_segments")}

        if seed_dirs:
            record = _with_seeds(record, seed_dirs[0][0], seed_records)
        plots_dir = Path(args.plots_out) if args.plots_out else Path("plots") / "eval" / name
        with atomic_dir(plots_dir) as tmp:
            for seed in seed_records:
                shutil.copytree(Path(scratch.name) / f"plots-{seed}", tmp / f"seed-{seed}")
            for seq, res in results.items():
                (tmp / f"trajectory_{seq}.csv").write_text(trajectory_csv(res), encoding="utf-8")
                s = summaries[seq]
                title = (f"{name}, sequence {seq} ({cfg.align}): t_err {_num(s['t_err_pct'])} %, "
                         f"r_err {_num(s['r_err_deg_per_100m'])} deg/100 m, ATE {_num(s['ate_m'])} m")
                save_figure(trajectory_figure(res.gt, res.pred, title), tmp / f"trajectory_{seq}.png")
            (tmp / "segment_errors.csv").write_text(segment_errors_csv(summaries), encoding="utf-8")
        metrics_path = Path(args.metrics_out) if args.metrics_out else Path("metrics") / "eval" / f"{name}.json"
        write_json(metrics_path, record)

        flat: dict[str, Any] = {}
        for seq, s in summaries.items():
            flat[seq] = {k: s[k] for k in _SEQ_KEYS} | {"per_length": s["per_length"]}
            if "depth" in s:
                flat[seq]["depth"] = s["depth"]
        flat["mean"] = record["mean"]
        flat["pooled"] = record["pooled"]
        run.log_metrics(flat)
        run.log_artifact(metrics_path, "metrics")
        run.log_artifact(plots_dir, "plots")
        for seq, s in summaries.items():
            print(f"{name} {seq}: t_err {_num(s['t_err_pct'])} %  r_err {_num(s['r_err_deg_per_100m'])} deg/100m  "
                  f"ATE {_num(s['ate_m'])} m  RPE {_num(s['rpe_m'])} m / {_num(s['rpe_deg'])} deg  "
                  f"({s['n_segments']} segments, {s['n_frames']} of {s['n_frames_gt']} frames)"
                  + (f"  depth abs_rel {s['depth']['abs_rel']:.4f}" if "depth" in s else ""))
        print(f"wrote {metrics_path} and {plots_dir}/")
    if scratch is not None:
        scratch.cleanup()
    return 0


def main(argv: list[str] | None = None) -> int:
    return stage_main(run, parse_args(argv))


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


def _with_seeds(record: dict[str, Any], first_seed: int, others: dict[int, Any]) -> dict[str, Any]:
    """The first seed's record with ``seeds`` and ``over_seeds`` beside it."""
    from motionhint.seeds import over_seeds

    every = {int(first_seed): record, **{int(s): r for s, r in others.items()}}
    return {**record, "seeds": {str(s): {k: r[k] for k in ("sequences", "mean", "pooled")} for s, r in every.items()},
            "over_seeds": over_seeds(every)}


def _num(v: Any) -> str:
    return "n/a" if v is None else f"{v:.3f}"


if __name__ == "__main__":
    stage_process(main, short=True)
