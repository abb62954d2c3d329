"""DVC stage finetune@<ablation>: MotionHint phase 3 (or the baseline's continued training) for one table row.

Reads params.yaml (seed, device, num_threads, dataset, finetune, ablations.<ablation>), the pre-trained system
models/pretrain/<system>/ and the PPnet models/ppnet/<ppnet>/ (its ppnet.json says whether it centralizes).
Fills the Pose Manager with one pass of the pre-trained system, fine-tunes with the shared trainer (motion loss
+ MLRA as its loss hook, the Pose Manager update as its step callback), predicts the test sequences and writes
models/finetune/<ablation>/ atomically: the native checkpoint (+ system.json, train_history.json),
trajectories/NN.txt (KITTI, every frame), depth/NN.npz ("depth" float16 [N, H, W], "frames"),
history.json (per-step curves, MLRA weights and events) and summary.json.

Resume state lives outside the DVC output, in models/.resume/finetune-<ablation>-<hash>/ (the hash covers the
row, the finetune settings, the dataset, the seed and the pre-trained model's files); an interrupted run
(SIGTERM) resumes from it (unless the library's source changed since: the trainer then starts afresh), a
finished one deletes it. With finetune.fill_cache the Pose Manager
fill, which depends only on the pre-trained model, the training frames and the fill settings, is kept in
models/.cache/finetune-fill/<system>-<hash of exactly those>.npz and shared by the rows of that system.
"""

from __future__ import annotations

try:                                     # the interpreter that DVC ran must be the project's environment
    import motionhint  # noqa: F401
except ModuleNotFoundError:
    raise SystemExit(f"error: {__import__('sys').executable} cannot import motionhint: activate the project's "
                     "environment first (`. .venv/bin/activate`, see README.md), then `dvc checkout` restores the "
                     "outputs DVC removed before running this stage") from None

import argparse
import shutil
import sys
from pathlib import Path

from motionhint.config import from_dict, get_section, load_params, params_hash, to_dict
from motionhint.errors import MotionHintError, ParamsError


def _dataset(params: dict, path: str) -> tuple[str, list[str], list[str]]:
    ds = params.get("dataset")
    if not isinstance(ds, dict):
        raise ParamsError("dataset: missing section", path)
    root = ds.get("root")
    train, test = ds.get("train_sequences"), ds.get("test_sequences")
    if not isinstance(root, str) or not root:
        raise ParamsError(f"dataset.root: expected a path, got {root!r}", path)
    for key, v in (("train_sequences", train), ("test_sequences", test)):
        if not isinstance(v, list) or not v or not all(isinstance(s, str) for s in v):
            raise ParamsError(f"dataset.{key}: expected a list of sequence names, got {v!r}", path)
    return root, list(train), list(test)


def _int(params: dict, key: str, default: int, path: str) -> int:
    v = params.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int):
        raise ParamsError(f"{key}: expected an integer, got {v!r}", path)
    return v


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ablation", required=True, help="row name under params ablations")
    ap.add_argument("--params", default="params.yaml", help="params file (default params.yaml)")
    ap.add_argument("--pretrain", default="models/pretrain", help="folder of the pre-trained systems")
    ap.add_argument("--ppnet", default="models/ppnet", help="folder of the PPnet variants")
    ap.add_argument("--out", default="models/finetune", help="output folder (one sub-folder per row)")
    ap.add_argument("--resume-root", default="models/.resume", help="where interrupted runs keep their state")
    ap.add_argument("--cache-root", default="models/.cache", help="where the shared Pose Manager fills are kept")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    try:
        from motionhint import finetune as ft
        from motionhint.fileio import atomic_dir, write_json
        from motionhint.runtime import configure_threads, resolve_device
        from motionhint.ssmvo.trainer import TrainingInterrupted

        params = load_params(args.params)
        ablations = params.get("ablations")
        if not isinstance(ablations, dict) or args.ablation not in ablations:
            known = ", ".join(sorted(ablations)) if isinstance(ablations, dict) else "none"
            raise ParamsError(f"ablations: no row '{args.ablation}' (known: {known})", args.params)
        row = from_dict(ft.AblationConfig, get_section(params, f"ablations.{args.ablation}"),
                        f"ablations.{args.ablation}")
        cfg = from_dict(ft.FinetuneConfig, params.get("finetune"), "finetune")
        seed = _int(params, "seed", 0, args.params)
        configure_threads(_int(params, "num_threads", 0, args.params))
        device = resolve_device(str(params.get("device", "auto")))
        root, train_seqs, test_seqs = _dataset(params, args.params)

        import torch

        from motionhint.ssmvo.data import TripletDataset
        from motionhint.ssmvo.systems import load_system
        from motionhint.tracking import stage_run

        pre_dir = Path(args.pretrain) / row.system
        system = load_system(pre_dir, row.system)
        height, width = system.cfg.height, system.cfg.width
        ppnet_model, centralize = None, True
        if row.motion_loss and row.label_source == "ppnet":
            from motionhint.ppnet import load_ppnet, read_ppnet_info

            ppnet_dir = Path(args.ppnet) / row.ppnet
            ppnet_model = load_ppnet(ppnet_dir)
            centralize = bool(read_ppnet_info(ppnet_dir).get("centralize", True))
        gt = (ft.ground_truth_poses(root, train_seqs)
              if row.motion_loss and row.label_source == "ground_truth" else None)
        dataset = TripletDataset(root, train_seqs, height, width, augment=cfg.augment, cache=cfg.cache, seed=seed)

        pre_digest = ft.folder_digest(pre_dir)
        settings = cfg.resolved(seed)         # train resolved over the fine-tuning defaults
        key = params_hash({"row": to_dict(row), "finetune": settings, "dataset": [root, train_seqs],
                           "seed": seed, "pretrain": pre_digest, "device": device.type})
        resume = Path(args.resume_root) / f"finetune-{args.ablation}-{key}"
        fill_cache = None
        if row.motion_loss and cfg.fill_cache:
            fill_key = params_hash({"pretrain": pre_digest, "frames": ft.dataset_digest(root, train_seqs),
                                    "sequences": train_seqs, "fill": cfg.fill, "batch": cfg.predict_batch,
                                    "size": [height, width], "seed": seed, "device": device.type})
            fill_cache = Path(args.cache_root) / "finetune-fill" / f"{row.system}-{fill_key}.npz"
        tags = {"system": row.system, "ablation": args.ablation, "setup": row.ppnet,
                "label_source": row.label_source, "motion_loss": row.motion_loss}
        logged = {"finetune": settings, "ablation": to_dict(row)}
        out_dir = Path(args.out) / args.ablation
        with stage_run("finetune", params=logged, tags=tags, all_params=params) as run:
            run.log_params({"seed": seed, "dataset.root": root, "dataset.train_sequences": train_seqs,
                            "height": height, "width": width, "centralize": centralize})
            with atomic_dir(out_dir) as tmp:
                res = ft.run_finetune(system, dataset, row, cfg, seed, ppnet=ppnet_model, centralize=centralize,
                                      gt_poses=gt, out_dir=tmp, resume_dir=resume, device=device, tracker=run,
                                      progress=not args.no_progress, fill_cache=fill_cache)
                with torch.no_grad():
                    predicted = ft.write_predictions(system, root, test_seqs, tmp, height, width,
                                                     cfg.predict_batch, device, cfg.depth_stride)
                summary = {"ablation": args.ablation, "row": to_dict(row), "finetune": settings,
                           "seed": seed, "height": height, "width": width, "centralize": centralize,
                           "pretrain": str(pre_dir), "test_sequences": predicted, **res.summary}
                write_json(tmp / "history.json", res.history)
                write_json(tmp / "summary.json", summary)
            shutil.rmtree(resume, ignore_errors=True)
            scalars = {k: v for k, v in res.summary.items()
                       if isinstance(v, (int, float)) and not isinstance(v, bool) and v is not None}
            run.log_metrics({f"finetune.{k}": v for k, v in scalars.items()})
            for i, w in enumerate(res.summary["mlra_weights"]):
                run.log_metrics({f"finetune.mlra_w{i + 1}": w})
            run.log_artifact(out_dir / "history.json", "finetune")
            run.log_artifact(out_dir / "summary.json", "finetune")
        s = res.summary
        share = s["labelled_share"]
        conf = s["mean_confidence"]
        print(f"finetune@{args.ablation}: {s['global_step']} steps, samples with a motion loss "
              f"{'-' if share is None else f'{share:.3f}'}, mean confidence "
              f"{'-' if conf is None else f'{conf:.3f}'}, MLRA weights "
              f"{', '.join(f'{w:.4g}' for w in s['mlra_weights'])} ({s['mlra_updates']} update(s)); "
              f"fill {s['fill_seconds']:.1f} s, training {s['train_seconds']:.1f} s")
    except TrainingInterrupted as e:
        print(f"error: {e}", file=sys.stderr)
        return e.exit_code
    except MotionHintError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
