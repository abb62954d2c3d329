"""Stage pretrain@<system>: phase 1, self-supervised pre-training of MonoDepth2 or SC-Depth.

Reads params.yaml (``seed``, ``device``, ``num_threads``, ``dataset``, ``pretrain.common``, ``pretrain.<system>``)
and the dataset; trains on ``dataset.train_sequences`` and writes ``models/pretrain/<system>/`` and
``metrics/pretrain/<system>.json`` (what they hold: :mod:`motionhint.ssmvo.pretrain`). Under
``torchrun --nproc_per_node N stages/pretrain.py ...`` training is data-parallel and rank 0 writes everything.
"""

from __future__ import annotations

if __name__ == "__main__":    # `python stages/<x>.py`: stop at once where this python lacks the environment
    import os
    import runpy
    runpy.run_path(os.path.join(os.path.dirname(__file__), "_env.py"))

import argparse
import logging
import shutil
import time
from pathlib import Path

from motionhint.stage import stage_main, stage_process

log = logging.getLogger("motionhint.stages.pretrain")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--system", required=True, choices=["monodepth2", "scdepth"], help="which SSM-VO system")
    p.add_argument("--params", default="params.yaml", help="params file (default params.yaml)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p.parse_args(argv)


def run(args: argparse.Namespace) -> int:
    from motionhint.config import get_section, load_params
    from motionhint.fileio import atomic_dir, write_json
    from motionhint.kitti import KittiOdometry
    from motionhint.runtime import configure_threads, resolve_device, seed_everything
    from motionhint.shared_params import shared_params
    from motionhint.ssmvo import inference
    from motionhint.ssmvo.data import training_dataset
    from motionhint.ssmvo.distributed import dist_info
    from motionhint.ssmvo.pretrain import pretrain_metrics, write_test_predictions
    from motionhint.ssmvo.systems import SYSTEMS, build_system
    from motionhint.ssmvo.train_params import load_pretrain_settings
    from motionhint.ssmvo.trainer import train
    from motionhint.tracking.runs import stage_run

    params = load_params(args.params)
    name = args.system
    shared = shared_params(params, "seed", "device", "num_threads", "dataset")
    st = load_pretrain_settings(params, name)
    root = shared.dataset.root
    train_seqs, test_seqs = list(shared.dataset.train_sequences), list(shared.dataset.test_sequences)
    configure_threads(shared.num_threads)
    device = resolve_device(shared.device)
    info = dist_info()

    out_dir = Path("models") / "pretrain" / name
    metrics_path = Path("metrics") / "pretrain" / f"{name}.json"
    resume_dir = Path("models") / ".resume" / f"pretrain-{name}"

    seed_everything(st.train.seed)
    if st.init_from:
        system = SYSTEMS[name].load(st.init_from, st.model)
    else:
        system = build_system(name, st.model)
    dataset = training_dataset(shared.dataset, name, st.height, st.width, augment=st.augment, cache=st.cache,
                               seed=st.train.seed)
    kitti = KittiOdometry(root)
    section = {"common": get_section(params, "pretrain.common"), name: get_section(params, f"pretrain.{name}")}

    if not info.is_main:          # another rank of a torchrun launch: train, write nothing
        train(system, dataset, st.train, None, resume_dir, device, tracker=None, progress=False)
        return 0
    with stage_run("pretrain", params=section, tags={"system": name}, all_params=params, dataset=root) as tracker:
        t0 = time.perf_counter()
        with atomic_dir(out_dir) as tmp:
            history = train(system, dataset, st.train, tmp, resume_dir, device, tracker=tracker,
                            progress=not args.no_progress)
            train_s = time.perf_counter() - t0
            depth_metrics = write_test_predictions(system, kitti, test_seqs, tmp, st, device)
            scale = inference.step_scale(system, kitti, train_seqs, st.height, st.width, st.step_stride,
                                         st.inference_batch_size, device)

        tracker.tag_output(out_dir)
        metrics = pretrain_metrics(name, st, history, len(dataset), info.world_size, train_s, scale,
                                   depth_metrics)
        write_json(metrics_path, metrics)
        tracker.log_metrics({k: v for k, v in metrics.items() if isinstance(v, (int, float)) and v is not None
                             and not isinstance(v, bool)})
        if depth_metrics:
            tracker.log_metrics({f"depth_{k}": v for k, v in metrics["depth"]["mean"].items()})
        tracker.log_artifact(metrics_path)
        tracker.log_artifact(out_dir / "train_history.json")
        shutil.rmtree(resume_dir, ignore_errors=True)
        log.info("pretrain@%s: loss %s, median step %.4f (ground truth %s), %s", name, metrics["final_loss"],
                 metrics["median_step_m"], metrics["gt_median_step_m"], out_dir)
    return 0


def main(argv: list[str] | None = None) -> int:
    return stage_main(run, parse_args(argv))      # a trainer stopped by a signal: its exit code (130 / 143)


if __name__ == "__main__":
    stage_process(main)
