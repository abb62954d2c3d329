"""PPnet speed (and, with --real, quality) on the CPU.

Measures the forward time of PPnet on a batch of 12 windows (the fine-tuning batch), the time of a pseudo label
(centralization + forward + label geometry) for the same batch, and the training time of the ground-truth setup
on real KITTI 00-08 (the official ground-truth poses in ../shared/data/kitti_odometry/poses).

    python bench/ppnet_speed.py                 # timings; trains --epochs (3) epochs and extrapolates
    python bench/ppnet_speed.py --real          # full training (params.yaml ppnet.train.epochs) + test on 09-10:
                                                # PPnet vs constant velocity, next-pose errors

The ground-truth variant of params.yaml is used with its centralize switch; scale augmentation is off unless
--scale-range LO HI is given (the `auto` range needs the SSM-VO pre-training metrics, which a benchmark lacks).
The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_KITTI = REPO.parent / "shared" / "data" / "kitti_odometry"


def _time_call(fn, reps: int, blocks: int = 7) -> float:
    """Median over blocks of the mean time of one call, in milliseconds."""
    for _ in range(max(reps // 10, 5)):
        fn()
    per = []
    for _ in range(blocks):
        t = time.perf_counter()
        for _ in range(reps):
            fn()
        per.append((time.perf_counter() - t) / reps * 1e3)
    return statistics.median(per)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kitti", default=str(DEFAULT_KITTI), help="root with poses/00.txt ... 10.txt")
    ap.add_argument("--params", default=str(REPO / "params.yaml"))
    ap.add_argument("--real", action="store_true", help="full training and evaluation on 09-10")
    ap.add_argument("--epochs", type=int, default=None,
                    help="epochs to train (default: 3, or params' ppnet.train.epochs with --real)")
    ap.add_argument("--scale-range", type=float, nargs=2, metavar=("LO", "HI"), default=None,
                    help="train with scale augmentation in [LO, HI] (default: off)")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    ap.add_argument("--reps", type=int, default=500, help="calls per timing block")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    import dataclasses

    import torch

    from motionhint.config import load_params
    from motionhint.ppnet.data import GROUND_TRUTH
    from motionhint.ppnet.labels import pseudo_label
    from motionhint.ppnet.model import PPNet
    from motionhint.ppnet.params import SetupEntry, parse_ppnet_params
    from motionhint.ppnet.variant import run_variant

    torch.set_num_threads(args.threads)
    out: dict = {"threads": args.threads, "torch": torch.__version__}

    # ---- forward and pseudo-label timings -------------------------------------------------------------------
    torch.manual_seed(args.seed)
    model = PPNet().eval()
    x = torch.randn(12, 20, 6)
    rel = torch.randn(12, 19, 6) * torch.tensor([0.05, 0.01, 1.0, 0.002, 0.02, 0.002])
    with torch.no_grad():
        out["forward_ms_batch12"] = _time_call(lambda: model(x), args.reps)
        out["pseudo_label_ms_batch12"] = _time_call(lambda: pseudo_label(model, rel), max(args.reps // 5, 20))
    rel_g = rel.clone().requires_grad_(True)

    def with_grad():
        label, u = pseudo_label(model, rel_g)
        (label.sum() + u.sum()).backward()

    out["pseudo_label_fwd_bwd_ms_batch12"] = _time_call(with_grad, max(args.reps // 10, 10))

    # ---- training on real KITTI 00-08 -----------------------------------------------------------------------
    kitti = Path(args.kitti)
    if not (kitti / "poses" / "00.txt").is_file():
        out["training"] = f"skipped: no KITTI poses under {kitti}"
        print(json.dumps(out))
        return 0
    params = parse_ppnet_params(load_params(args.params)["ppnet"])
    gt = params.variants.get("ground_truth")
    if gt is None:
        print("error: params.yaml has no ppnet.variants.ground_truth", file=sys.stderr)
        return 2
    epochs = args.epochs or (params.train.epochs if args.real else 3)
    variant = dataclasses.replace(
        gt, setup=[SetupEntry(GROUND_TRUTH, [f"{i:02d}" for i in range(9)])],
        scale_augmentation=args.scale_range is not None,
        scale_range=list(args.scale_range) if args.scale_range else [1.0, 1.0])
    run_params = dataclasses.replace(params, train=dataclasses.replace(params.train, epochs=epochs, progress=False),
                                     variants={"ground_truth": variant})
    t0 = time.perf_counter()
    res = run_variant("ground_truth", run_params, args.seed, kitti, ["09", "10"], pretrain_dir=REPO / "_none",
                      progress=False)
    total = time.perf_counter() - t0
    m = res.metrics
    per_epoch = m["train_seconds"] / epochs
    out.update({
        "train_windows": m["train_windows"], "val_windows": m["val_windows"], "train_epochs": epochs,
        "batch_size": params.train.batch_size, "train_seconds_per_epoch": per_epoch,
        "train_minutes": m["train_seconds"] / 60.0, "run_minutes_total": total / 60.0,
        "train_minutes_at_params_epochs": per_epoch * params.train.epochs / 60.0,
        "centralize": variant.centralize, "scale_range_used": m["scale_range_used"],
        "best_epoch": m["best_epoch"], "best_val_loss": m["best_val_loss"],
    })
    if args.real:
        keys = ("trans_err_m", "rot_err_deg", "trans_err_median_m", "rot_err_median_deg", "cv_trans_err_m",
                "cv_rot_err_deg", "cv_trans_err_median_m", "cv_rot_err_median_deg", "nll", "pass_rate",
                "mean_uncertainty", "spearman_u_trans_err", "kept_trans_err_m", "rejected_trans_err_m")
        out["test_09_10"] = {k: m[k] for k in keys}
        out["test_per_sequence"] = m["per_sequence"]
        out["test_scales"] = {name: {k: s[k] for k in ("factor", "trans_err_m", "rot_err_deg", "cv_trans_err_m",
                                                       "pass_rate", "mean_uncertainty")}
                              for name, s in m["scales"].items()}
        print(f"KITTI 09+10 next pose ({m['windows']} windows): PPnet {m['trans_err_m']:.4f} m / "
              f"{m['rot_err_deg']:.4f} deg, constant velocity {m['cv_trans_err_m']:.4f} m / "
              f"{m['cv_rot_err_deg']:.4f} deg; pass rate {m['pass_rate']:.3f}", file=sys.stderr)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
