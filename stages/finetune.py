"""DVC stage finetune@<ablation>: MotionHint phase 3 (or the baseline's continued training) for one table row.

Reads params.yaml (seed, device, num_threads, dataset, finetune, ablations.<ablation>), models/pretrain/<system>/,
models/ppnet/<ppnet>/ where the row's labels come from PPnet (else the marker models/ppnet/none) and, for a row
with a motion loss, models/fill/<system>/. Writes models/finetune/<ablation>/ and metrics/finetune/<ablation>.json
(what they hold, seeds and resume state: motionhint.finetune.records); one MLflow run per seed. Under torchrun
every rank trains its slice of each global batch and rank 0 writes everything.
"""

from __future__ import annotations

if __name__ == "__main__":    # `python stages/<x>.py`: stop at once where this python lacks the environment
    import os
    import runpy
    runpy.run_path(os.path.join(os.path.dirname(__file__), "_env.py"))

import argparse
import shutil
from pathlib import Path

from motionhint.config import from_dict, get_section, load_params, to_dict
from motionhint.errors import ParamsError
from motionhint.shared_params import shared_params
from motionhint.stage import stage_main, stage_process


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ablation", required=True, help="row name under params ablations")
    ap.add_argument("--params", default="params.yaml", help="params file (default params.yaml)")
    ap.add_argument("--pretrain", default="models/pretrain", help="folder of the pre-trained systems")
    ap.add_argument("--ppnet", default="models/ppnet", help="folder of the PPnet variants")
    ap.add_argument("--out", default="models/finetune", help="output folder (one sub-folder per row)")
    ap.add_argument("--metrics", default="metrics/finetune", help="folder of the per-row metrics files")
    ap.add_argument("--resume-root", default="models/.resume", help="where interrupted runs keep their state")
    ap.add_argument("--fill", default="models/fill", help="folder of the Pose Manager fills (one per system)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    return ap.parse_args(argv)


def run(args: argparse.Namespace) -> int:
    from motionhint.fileio import atomic_dir, write_json
    from motionhint.finetune.files import ground_truth_poses, write_predictions
    from motionhint.finetune.fill import FillConfig, fill_identity, folder_digest
    from motionhint.finetune.options import AblationConfig, FinetuneConfig
    from motionhint.finetune.records import finetune_metrics, resume_key, seeds_metrics, summary_lines
    from motionhint.finetune.run import run_finetune
    from motionhint.runtime import configure_threads, resolve_device
    from motionhint.seeds import seed_folder, write_seed_index

    params = load_params(args.params)
    ablations = params.get("ablations")
    if not isinstance(ablations, dict) or args.ablation not in ablations:
        known = ", ".join(sorted(ablations)) if isinstance(ablations, dict) else "none"
        raise ParamsError(f"ablations: no row '{args.ablation}' (known: {known})", args.params)
    row = from_dict(AblationConfig, get_section(params, f"ablations.{args.ablation}"),
                    f"ablations.{args.ablation}")
    cfg = from_dict(FinetuneConfig, params.get("finetune"), "finetune")
    shared = shared_params(params, "seed", "device", "num_threads", "dataset")
    seeds = cfg.seed_list(shared.seed)
    configure_threads(shared.num_threads)
    device = resolve_device(shared.device)
    root = shared.dataset.root
    train_seqs, test_seqs = list(shared.dataset.train_sequences), list(shared.dataset.test_sequences)

    import torch

    from motionhint.ssmvo.data import training_dataset
    from motionhint.ssmvo.systems import load_system
    from motionhint.tracking.runs import stage_run

    pre_dir = Path(args.pretrain) / row.system
    system = load_system(pre_dir, row.system)
    height, width = system.cfg.height, system.cfg.width
    ppnet_model, centralize = None, "middle"
    if row.uses_ppnet:
        from motionhint.ppnet.checkpoints import load_ppnet, read_ppnet_info
        from motionhint.ppnet.labels import centralize_mode

        ppnet_dir = Path(args.ppnet) / row.ppnet
        ppnet_model = load_ppnet(ppnet_dir)
        ppnet_info = read_ppnet_info(ppnet_dir)
        centralize = centralize_mode(ppnet_info.get("centralize_mode", ppnet_info.get("centralize", True)))
    # the ground-truth row needs every training sequence's poses; the others use those that exist for the
    # label diagnostics (labels and predictions against the ground truth)
    gt = (ground_truth_poses(root, train_seqs, required=row.label_source == "ground_truth")
          if row.motion_loss else None)
    pre_digest = folder_digest(pre_dir)
    fill_dir = Path(args.fill) / row.system
    tags = {"system": row.system, "ablation": args.ablation, "setup": row.ppnet,
            "label_source": row.label_source, "motion_loss": row.motion_loss}
    out_dir = Path(args.out) / args.ablation
    from motionhint.ssmvo.distributed import dist_info

    rank = dist_info()
    if rank.distributed and device.type == "cuda":
        device = torch.device("cuda", rank.local_rank % max(1, torch.cuda.device_count()))

    def prepare(index: int, seed: int):
        """One seed's system, data, resolved settings, resume folder and expected fill identity."""
        model = system if index == 0 else load_system(pre_dir, row.system)
        dataset = training_dataset(shared.dataset, row.system, height, width, augment=cfg.augment,
                                   cache=cfg.cache, seed=seed)
        settings = cfg.resolved(seed, baseline=not row.motion_loss)   # train resolved over the defaults
        key = resume_key(row, settings, dataset, root, train_seqs, seed, pre_digest, device)
        resume = Path(args.resume_root) / f"finetune-{args.ablation}-{key}"
        fill_expect = fill_identity(row.system, dataset, FillConfig(cfg.fill, cfg.predict_batch), device,
                                       pre_digest)
        return model, dataset, settings, resume, fill_expect

    if not rank.is_main:      # another rank of a torchrun launch: train its slices, write nothing
        for index, seed in enumerate(seeds):
            model, dataset, settings, resume, fill_expect = prepare(index, seed)
            run_finetune(model, dataset, row, cfg, seed, ppnet=ppnet_model, centralize=centralize,
                            gt_poses=gt, out_dir=None, resume_dir=resume, device=device, tracker=None,
                            progress=False, fill_dir=fill_dir, fill_expect=fill_expect)
        return 0
    records: dict[int, dict] = {}
    resumes: list[Path] = []
    # every seed runs from the same pre-trained model; the first keeps the single-seed layout, the others
    # write models/finetune/<ablation>/seed-<s>/ (motionhint.finetune.seed_folder), all in one atomic folder
    with atomic_dir(out_dir) as tmp:
        for index, seed in enumerate(seeds):
            system, dataset, settings, resume, fill_expect = prepare(index, seed)
            resumes.append(resume)
            sub = seed_folder(tmp, index, seed)
            sub.mkdir(parents=True, exist_ok=True)
            logged = {"finetune": settings, "ablation": to_dict(row)}
            with stage_run("finetune", params=logged, tags={**tags, "seed": seed}, all_params=params,
                           dataset=root) as tracker:
                tracker.log_params({"seed": seed, "seeds": seeds, "dataset.root": root,
                                "dataset.train_sequences": train_seqs, "height": height, "width": width,
                                "centralize": centralize})
                res = run_finetune(system, dataset, row, cfg, seed, ppnet=ppnet_model,
                                      centralize=centralize, gt_poses=gt, out_dir=sub, resume_dir=resume,
                                      device=device, tracker=tracker, progress=not args.no_progress,
                                      fill_dir=fill_dir, fill_expect=fill_expect)
                with torch.no_grad():
                    predicted = write_predictions(system, root, test_seqs, sub, height, width,
                                                     cfg.predict_batch, device, cfg.depth_stride)
                summary = {"ablation": args.ablation, "row": to_dict(row), "finetune": settings,
                           "seed": seed, "height": height, "width": width, "centralize": centralize,
                           "pretrain": str(pre_dir), "test_sequences": predicted, **res.summary}
                write_json(sub / "history.json", res.history)
                write_json(sub / "summary.json", summary)
                scalars = {k: v for k, v in res.summary.items()
                           if isinstance(v, (int, float)) and not isinstance(v, bool) and v is not None}
                tracker.log_metrics({f"finetune.{k}": v for k, v in scalars.items()})
                records[seed] = finetune_metrics(args.ablation, seed, res.summary, to_dict(row))
                if records[seed]["label_diagnostics"]:
                    tracker.log_metrics({"finetune.diag": {k: v for k, v in records[seed]["label_diagnostics"].items()
                                                       if isinstance(v, dict)}})
                for i, w in enumerate(res.summary["mlra_weights"]):
                    tracker.log_metrics({f"finetune.mlra_w{i + 1}": w})
                tracker.log_artifact(sub / "history.json", "finetune")
                tracker.log_artifact(sub / "summary.json", "finetune")
                # one seed: the folder is complete here (its hash is dvc.lock's); several: this seed's part
                final = seed_folder(out_dir, index, seed)
                tracker.tag_output(sub, kind="output" if len(seeds) == 1 else "seed_output", as_path=final)
            print("\n".join(summary_lines(args.ablation, seed if len(seeds) > 1 else None, res.summary)))
        write_seed_index(tmp, seeds)
    write_json(Path(args.metrics) / f"{args.ablation}.json", seeds_metrics(records))
    for resume in resumes:
        shutil.rmtree(resume, ignore_errors=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    return stage_main(run, parse_args(argv))      # a trainer stopped by a signal: its exit code (130 / 143)


if __name__ == "__main__":
    stage_process(main)
