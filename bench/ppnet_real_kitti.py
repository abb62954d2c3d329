"""PPnet on real KITTI: this project's recipe against the authors' released ground-truth PPnet.

Trains the ground-truth setup from scratch on the real ground-truth poses of KITTI 00-08
(``../shared/data/kitti_odometry/poses``) with the model and training settings of params.yaml's ``ppnet``
section (the default profile; ``--profile paper`` merges profiles/paper/ppnet.yaml over it), the epoch
with the lowest loss on the validation blocks of 00-08 (``split_windows``) kept; 09 and 10 are only tested.
Scale augmentation is off: the poses are metric, and a step-normalised PPnet (``ppnet.model.input_norm:
step``) is scale-invariant anyway.

On every 21-frame window of 09 and of 10 it then scores three predictors of the next pose: this project's
PPnet, the released ``ppnet_origin_gt.pth`` and constant velocity (repeat the last motion), each with the
window's translations multiplied by every factor of ``--scales`` (1 = metric; 1/70 is about the scale the
SSM-VO systems predict, the others are the released README's). Per scale: the mean next-position error (in
metres, i.e. divided by the factor again), the mean rotation error, and the share of windows whose confidence
``1000^(-1000 u)`` passes 0.825 and 0.85 (the paper's thresholds).

    python bench/ppnet_real_kitti.py                    # the default profile's recipe, --epochs epochs
    python bench/ppnet_real_kitti.py --threads 1 --epochs 10 --out reports/ppnet_real_kitti.json

Without ``../shared`` (a fresh clone) it says so and exits 0. The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
TRAIN_SEQUENCES = [f"{i:02d}" for i in range(9)]
TEST_SEQUENCES = ["09", "10"]
THRESHOLDS = (0.825, 0.85)
DEFAULT_SCALES = (1.0, 0.1, 1 / 30, 1 / 70, 0.01)


def _scale_key(f: float) -> str:
    if f == 1.0:
        return "metric"
    inv = 1.0 / f
    return f"1/{inv:.0f}" if abs(inv - round(inv)) < 1e-3 * inv else f"x{f:g}"


def _score(model, ws, seqs, factor: float) -> dict:
    """Per test sequence: errors of ``model`` (None: constant velocity only) at ``factor``, and pass rates."""
    import numpy as np

    from motionhint.ppnet.evaluate import evaluate_windows
    from motionhint.ppnet.labels import confidence

    _, a = evaluate_windows(model, ws, factor)
    conf = confidence(a["u"])
    out = {}
    for s in sorted(set(seqs.tolist())):
        m = seqs == s
        out[s] = {"trans_err_m": float(np.mean(a["trans_err"][m])), "rot_err_deg": float(np.mean(a["rot_err"][m])),
                  "cv_trans_err_m": float(np.mean(a["cv_trans_err"][m])),
                  "cv_rot_err_deg": float(np.mean(a["cv_rot_err"][m])),
                  **{f"pass_{t:g}": float(np.mean(conf[m] > t)) for t in THRESHOLDS}}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", default=str(SHARED), help="the reference material (default ../shared)")
    ap.add_argument("--params", default=str(REPO / "params.yaml"), help="params.yaml whose ppnet section to use")
    ap.add_argument("--profile", default=None, help="merge profiles/<name>/ppnet.yaml over it (e.g. paper)")
    ap.add_argument("--epochs", type=int, default=1000,
                    help="training epochs on real 00-08 (default 1000, 70k steps of 256 windows, 0.45-0.9 s of CPU "
                         "an epoch: 8-15 min on one core; 2000 epochs are no better on validation)")
    ap.add_argument("--batch-size", type=int, default=None,
                    help="windows per Adam step (default: the params' ppnet.train.batch_size)")
    ap.add_argument("--lr", type=float, default=None, help="peak learning rate (default: the params' ppnet.train.lr)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1; the tiny LSTM "
                                                          "is fastest on one)")
    ap.add_argument("--scales", type=float, nargs="+", default=list(DEFAULT_SCALES),
                    help="translation factors to test at (default: 1 0.1 1/30 1/70 0.01)")
    ap.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=None,
                    help="mirror augmentation on / off (default: the params' ppnet.train.mirror)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="also write the JSON object to this file")
    args = ap.parse_args(argv)

    shared = Path(args.shared)
    kitti = shared / "data" / "kitti_odometry"
    released = shared / "ppnet_authors" / "ppnet_origin_gt.pth"
    if not (kitti / "poses").is_dir():
        print(f"ppnet_real_kitti: skipped: no real KITTI poses at {kitti / 'poses'} (../shared is absent)")
        print(json.dumps({"skipped": f"no {kitti / 'poses'}"}))
        return 0

    import dataclasses

    import numpy as np
    import torch

    from motionhint.config import load_params
    from motionhint.ppnet.checkpoints import load_ppnet
    from motionhint.ppnet.data import GROUND_TRUTH, load_segments
    from motionhint.ppnet.params import SetupEntry, parse_ppnet_params
    from motionhint.ppnet.train import train_ppnet
    from motionhint.ppnet.windows import make_windows, split_windows
    from motionhint.profiles import deep_merge, profile_files

    full = load_params(Path(args.params))
    if args.profile:
        for f in profile_files(REPO, args.profile):
            deep_merge(full, load_params(f))
    params = parse_ppnet_params(full.get("ppnet", {}))
    epochs = args.epochs
    tp = dataclasses.replace(params.train, epochs=epochs, progress=False, threads=args.threads,
                             mirror=params.train.mirror if args.mirror is None else args.mirror,
                             batch_size=params.train.batch_size if args.batch_size is None else args.batch_size,
                             lr=params.train.lr if args.lr is None else args.lr)
    mp = params.model

    segs, _ = load_segments([SetupEntry(GROUND_TRUTH, TRAIN_SEQUENCES)], kitti)
    windows = make_windows(segs, mp.seq_len, True)
    train_idx, val_idx = split_windows(windows, tp.val_every, tp.val_block)
    cpu0 = time.process_time()
    res = train_ppnet(windows.subset(train_idx), windows.subset(val_idx), mp, tp, None, args.seed)
    cpu = time.process_time() - cpu0

    test_segs, _ = load_segments([SetupEntry(GROUND_TRUTH, TEST_SEQUENCES)], kitti)
    test = make_windows(test_segs, mp.seq_len, True)
    seqs = test.sequence_of()
    val = windows.subset(val_idx)
    vseq = np.full(len(val), "val", dtype=object)
    models = {"ours": res.model}
    if released.is_file():
        models["released_gt"] = load_ppnet(released)
    torch.set_num_threads(max(args.threads, 1))
    recipe = {"model": dataclasses.asdict(mp), "epochs": epochs, "batch_size": tp.batch_size, "lr": tp.lr,
              "lr_schedule": tp.lr_schedule, "lr_final": tp.lr_final, "mirror": tp.mirror,
              "profile": args.profile or "default", "seed": args.seed, "threads": args.threads}
    result: dict = {"recipe": recipe,
                    "train_windows": int(len(train_idx)), "val_windows": int(len(val_idx)),
                    "test_windows": {s: int(np.sum(seqs == s)) for s in TEST_SEQUENCES},
                    "best_epoch": res.best_epoch, "train_seconds": round(res.seconds, 1),
                    "seconds_per_epoch": round(res.seconds / epochs, 3),
                    "cpu_seconds_per_epoch": round(cpu / epochs, 3)}
    scales = {}
    for f in args.scales:
        entry: dict = {"factor": f}
        for name, model in models.items():
            sc = _score(model, test, seqs, f)
            entry[name] = {s: {k: v for k, v in sc[s].items() if not k.startswith("cv_")} for s in sc}
            entry["constant_velocity"] = {s: {"trans_err_m": sc[s]["cv_trans_err_m"],
                                              "rot_err_deg": sc[s]["cv_rot_err_deg"]} for s in sc}
        scales[_scale_key(f)] = entry
    result["scales"] = scales
    v = _score(res.model, val, vseq, 1.0)["val"]
    result["validation_metric"] = {"ours_trans_err_m": v["trans_err_m"], "cv_trans_err_m": v["cv_trans_err_m"]}
    metric = _score(res.model, test, seqs, 1.0)
    result["meets_released"] = {s: metric[s]["trans_err_m"] <= scales.get("metric", {}).get(
        "released_gt", {}).get(s, {}).get("trans_err_m", float("inf")) for s in TEST_SEQUENCES} \
        if "released_gt" in models and "metric" in scales else None
    result["beats_cv"] = {s: metric[s]["trans_err_m"] < metric[s]["cv_trans_err_m"] for s in TEST_SEQUENCES}
    line = json.dumps(result)
    if args.out:
        from motionhint.fileio import write_json

        write_json(Path(args.out), result)
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
