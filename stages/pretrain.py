"""Stage pretrain@<system>: phase 1, self-supervised pre-training of MonoDepth2 or SC-Depth.

Reads params.yaml (``seed``, ``device``, ``num_threads``, ``dataset``, ``pretrain.common``,
``pretrain.<system>``), trains on ``dataset.train_sequences`` and writes

- ``models/pretrain/<system>/``: the system's native checkpoint files, ``train_history.json``,
  ``trajectories/NN.txt`` (KITTI format, every frame) and ``depth/NN.npz`` (``depth`` float16 [N, H, W],
  ``frames``) of the test sequences;
- ``metrics/pretrain/<system>.json``: final losses, throughput, the median predicted step on the training
  sequences (``median_step_m``) beside the ground truth's (``gt_median_step_m``), depth metrics of the test
  sequences where the dataset has depth.

With ``pretrain.<system>.init_from`` the system starts from that published checkpoint folder and trains
``pretrain.common.init_epochs`` epochs when that is set (the paper profile: 0, so the stage only converts the
published weights to the native layout, unchanged, and evaluates them; ``imported: true`` in the metrics).

The resume state lives in ``models/.resume/pretrain-<system>/`` (outside DVC's outputs, which DVC deletes
before a run) and is removed after success; a run stopped by SIGTERM resumes from it. Under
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

import numpy as np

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
    from motionhint.fileio import atomic_dir, atomic_open, write_json
    from motionhint.kitti import KittiOdometry
    from motionhint.runtime import configure_threads, resolve_device, seed_everything
    from motionhint.shared_params import shared_params
    from motionhint.ssmvo import inference
    from motionhint.ssmvo.data import training_dataset
    from motionhint.ssmvo.systems import SYSTEMS, build_system
    from motionhint.ssmvo.distributed import dist_info
    from motionhint.ssmvo.train_params import load_pretrain_settings
    from motionhint.ssmvo.trainer import train
    from motionhint.tracking.runs import stage_run
    from motionhint.trajectory import write_trajectory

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
            # test sequences: every frame's pose and depth
            depth_metrics = {}
            for seq_name in test_seqs:
                seq = kitti.sequence(seq_name)
                traj = inference.predict_trajectory(system, seq, st.height, st.width, st.inference_batch_size,
                                                    device)
                write_trajectory(tmp / "trajectories" / f"{seq_name}.txt", traj, "kitti")
                depth = inference.predict_depth_sequence(system, seq, st.height, st.width,
                                                         st.inference_batch_size, device)
                (tmp / "depth").mkdir(exist_ok=True)
                with atomic_open(tmp / "depth" / f"{seq_name}.npz", "wb") as fh:
                    np.savez_compressed(fh, depth=depth, frames=np.arange(len(depth), dtype=np.int64))
                m = inference.sequence_depth_metrics(depth, seq)
                if m is not None:
                    depth_metrics[seq_name] = m
            scale = inference.step_scale(system, kitti, train_seqs, st.height, st.width, st.step_stride,
                                         st.inference_batch_size, device)

        tracker.tag_output(out_dir)
        epochs = history["epochs"]
        timed = [e for e in epochs if e.get("samples_per_s")]
        seconds = sum(e["seconds"] for e in timed)
        samples = sum(e["samples_per_s"] * e["seconds"] for e in timed)
        final = history.get("final", {})
        metrics = {
            "system": name,
            "height": st.height,
            "width": st.width,
            "epochs": st.train.epochs,
            "steps": history.get("global_step", 0),
            "train_samples": len(dataset),
            "batch_size": st.train.batch_size,
            "world_size": info.world_size,
            "final_loss": final.get("loss"),
            "final_terms": {k: v for k, v in final.items()
                            if k not in ("epoch", "lr", "steps", "loss", "seconds", "samples_per_s",
                                         "skipped_batches")},
            "first_epoch_loss": epochs[0]["loss"] if epochs else None,
            "throughput_samples_per_s": (samples / seconds) if seconds > 0 else None,
            "train_seconds": train_s,
            "init_from": st.init_from or None,
            "imported": bool(st.init_from) and history.get("global_step", 0) == 0,
            **scale,
        }
        if depth_metrics:
            keys = [k for k in next(iter(depth_metrics.values())) if k != "n_images"]
            metrics["depth"] = {"per_sequence": depth_metrics,
                                "mean": {k: float(np.mean([m[k] for m in depth_metrics.values()])) for k in keys}}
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
