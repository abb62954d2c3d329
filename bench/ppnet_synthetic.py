"""PPnet's forms on the embedded synthetic benchmark: the ground-truth setup, trained and tested on the drives.

Drives every sequence of params.yaml's ``synthesize`` section (no rendering: the exact ground-truth poses of
the vehicle), trains the ground-truth setup on 00-08 with params.yaml's ``ppnet`` section once for each
``--features`` form, the epoch with the lowest validation loss kept, and tests it on every 21-frame window of
09 and 10 against constant velocity. Scale augmentation is off (with ``input_norm: step`` it changes only
rounding). What the default profile's ``ppnet@ground_truth`` would report, without the other stages.

    python bench/ppnet_synthetic.py                         # steps and poses, the params' epochs
    python bench/ppnet_synthetic.py --features steps --epochs 100

The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TRAIN_SEQUENCES = [f"{i:02d}" for i in range(9)]
TEST_SEQUENCES = ["09", "10"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", default=str(REPO / "params.yaml"), help="params.yaml (synthesize, ppnet, seed)")
    ap.add_argument("--features", nargs="+", default=["steps", "poses"], choices=["steps", "poses"],
                    help="the ppnet.model.features forms to train (default: both)")
    ap.add_argument("--epochs", type=int, default=None, help="training epochs (default: the params')")
    ap.add_argument("--seed", type=int, default=None, help="default: the params' seed")
    args = ap.parse_args(argv)

    import dataclasses

    import numpy as np
    import torch

    from motionhint.config import load_params
    from motionhint.ppnet.evaluate import evaluate_windows
    from motionhint.ppnet.params import parse_ppnet_params
    from motionhint.ppnet.train import train_ppnet
    from motionhint.ppnet.windows import Segment, make_windows, split_windows
    from motionhint.synthetic.benchmark import plan_sequence, sequence_plans
    from motionhint.synthetic.motion import kitti_poses
    from motionhint.synthetic.params import synthesize_params

    full = load_params(Path(args.params))
    seed = int(full.get("seed", 0)) if args.seed is None else args.seed
    sp = synthesize_params(full.get("synthesize") or {})
    segs = {}
    for plan in sequence_plans(sp):
        if plan.name in TRAIN_SEQUENCES or plan.name in TEST_SEQUENCES:
            segs[plan.name] = Segment(f"ground_truth/{plan.name}", plan.name,
                                      kitti_poses(plan_sequence(plan, sp, seed)[1].cam_to_map))
    pp = parse_ppnet_params(full.get("ppnet") or {})
    tp = dataclasses.replace(pp.train, progress=False, threads=1,
                             epochs=pp.train.epochs if args.epochs is None else args.epochs)
    torch.set_num_threads(1)
    result: dict = {"seed": seed, "epochs": tp.epochs, "forms": {}}
    for features in args.features:
        mp = dataclasses.replace(pp.model, features=features)
        ws = make_windows([segs[n] for n in TRAIN_SEQUENCES if n in segs], mp.seq_len, True)
        tr, va = split_windows(ws, tp.val_every, tp.val_block)
        cpu0 = time.process_time()
        res = train_ppnet(ws.subset(tr), ws.subset(va), mp, tp, None, seed)
        cpu = time.process_time() - cpu0
        test = make_windows([segs[n] for n in TEST_SEQUENCES], mp.seq_len, True)
        seqs = test.sequence_of()
        _, a = evaluate_windows(res.model, test, 1.0)
        entry = {"model": dataclasses.asdict(mp), "train_windows": int(len(tr)), "val_windows": int(len(va)),
                 "best_epoch": res.best_epoch, "train_cpu_s": round(cpu, 1)}
        for s in TEST_SEQUENCES:
            m = seqs == s
            entry[s] = {"trans_err_m": float(np.mean(a["trans_err"][m])),
                        "cv_trans_err_m": float(np.mean(a["cv_trans_err"][m])), "windows": int(m.sum())}
        result["forms"][features] = entry
        print(f"features {features}: " + ", ".join(
            f"{s} {entry[s]['trans_err_m']:.5f} m (CV {entry[s]['cv_trans_err_m']:.5f})" for s in TEST_SEQUENCES)
            + f"; {cpu:.0f} CPU-s", flush=True)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
