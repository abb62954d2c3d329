"""DVC stage fill@<system>: the Pose Manager fill shared by the motion-loss fine-tunes of one system.

Reads params.yaml (``device``, ``num_threads``, ``dataset.root``, ``dataset.train_sequences``,
``dataset.split_file``, ``dataset.intrinsics``, ``finetune.fill``, ``finetune.predict_batch``; no ``seed``) and the
pre-trained system models/pretrain/<system>/; writes models/fill/<system>/ atomically (what it holds and why it
reads no seed: motionhint.finetune.fill).
"""

from __future__ import annotations

if __name__ == "__main__":    # `python stages/<x>.py`: stop at once where this python lacks the environment
    import os
    import runpy
    runpy.run_path(os.path.join(os.path.dirname(__file__), "_env.py"))

import argparse
import logging
import time
from pathlib import Path

from motionhint.stage import stage_main, stage_process

log = logging.getLogger("motionhint.stages.fill")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--system", required=True, choices=["monodepth2", "scdepth"], help="which SSM-VO system")
    p.add_argument("--params", default="params.yaml", help="params file (default params.yaml)")
    p.add_argument("--pretrain", default="models/pretrain", help="folder of the pre-trained systems")
    p.add_argument("--out", default="models/fill", help="output folder (one sub-folder per system)")
    return p.parse_args(argv)


def run(args: argparse.Namespace) -> int:
    from motionhint.config import load_params, to_dict
    from motionhint.fileio import atomic_dir
    from motionhint.finetune.fill import FILL_INFO, FillConfig, fill_identity, folder_digest, make_fill, write_fill
    from motionhint.finetune.pose_manager import PoseManager
    from motionhint.runtime import configure_threads, resolve_device, seed_everything
    from motionhint.shared_params import shared_params
    from motionhint.ssmvo.data import training_dataset
    from motionhint.ssmvo.systems import load_system
    from motionhint.tracking.runs import stage_run

    params = load_params(args.params)
    cfg = FillConfig.from_finetune(params.get("finetune"), "finetune")
    shared = shared_params(params, "device", "num_threads", "dataset.root", "dataset.train_sequences",
                           "dataset.split_file", "dataset.intrinsics")
    root, train_seqs = shared.dataset.root, list(shared.dataset.train_sequences)
    configure_threads(shared.num_threads)
    device = resolve_device(shared.device)

    pre_dir = Path(args.pretrain) / args.system
    system = load_system(pre_dir, args.system)
    # frames decoded once and kept while the pass runs (the pose fill reads the sequences directly)
    dataset = training_dataset(shared.dataset, args.system, system.cfg.height, system.cfg.width, augment=False,
                               cache=True)
    identity = fill_identity(args.system, dataset, cfg, device, folder_digest(pre_dir))
    out_dir = Path(args.out) / args.system
    section = {"fill": to_dict(cfg), "dataset": {"root": root, "train_sequences": train_seqs,
                                                 "split_file": shared.dataset.split_file,
                                                 "intrinsics": shared.dataset.intrinsics}}
    with stage_run("fill", params=section, tags={"system": args.system}, all_params=params, dataset=root) as tracker:
        seed_everything(0)                   # deterministic kernels; the fill itself draws nothing
        pm = PoseManager.for_dataset(dataset)
        t0 = time.perf_counter()
        stats = make_fill(pm, system, dataset, cfg, device)
        with atomic_dir(out_dir) as tmp:
            write_fill(tmp, pm, stats, identity)
        tracker.tag_output(out_dir)
        tracker.log_metrics({"fill": {"seconds": time.perf_counter() - t0, "entries_written": stats["entries_written"],
                                  "filled_fraction": stats["filled_fraction"], "pose_manager_mb": pm.nbytes / 2**20}})
        tracker.log_artifact(out_dir / FILL_INFO, "fill")
    log.info("fill@%s: %s fill of %d entries (%.3f of the Pose Manager) in %.1f s, %s", args.system, cfg.fill,
             stats["entries_written"], stats["filled_fraction"], stats["seconds"], out_dir)
    return 0


def main(argv: list[str] | None = None) -> int:
    return stage_main(run, parse_args(argv))


if __name__ == "__main__":
    stage_process(main)
