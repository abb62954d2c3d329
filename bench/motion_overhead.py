"""Cost of a MotionHint fine-tuning step against a baseline step at the same settings.

    python bench/motion_overhead.py [--system monodepth2] [--height 96] [--width 320] [--batch 4] [--pairs 15]

One system, one optimizer and one fixed batch (targets at frame >= 20, so every sample has its 20-frame windows
and, with a confident PPnet, both pairs receive a motion loss: the most work MotionHint can add). Steps
alternate baseline / MotionHint; each step is forward, loss, backward and the Adam step, plus for MotionHint
the loss hook (two Pose Manager windows, PPnet on both pairs, motion loss, MLRA) and the Pose Manager update.
The data set is a tiny KITTI-layout sequence of random images written to a temporary folder (data loading is
the same for both and is excluded). Prints one JSON object on its last line: ``step_time_ratio`` (the
requirement: at most 1.05) is the median over the step pairs of MotionHint time / baseline time (adjacent steps
see the same machine state, so slow drifts of a shared machine cancel); the ratio of the median step times and
the time spent in MotionHint's own code (hook + Pose Manager update, timed inside the MotionHint steps) are
reported beside it. On a machine shared with other work, the step ratios carry a few per cent of noise either
way; ``motionhint_code_share`` (MotionHint's own time over a baseline step) is the direct measurement.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def write_sequence(root: Path, n: int, height: int, width: int, seed: int) -> None:
    """A KITTI-layout sequence 00 of ``n`` random frames (the content does not change the cost)."""
    from motionhint import kitti

    rng = np.random.default_rng(seed)
    seq = root / "sequences" / "00"
    for i in range(n):
        kitti.write_image(seq / "image_2" / f"{i:06d}.png", rng.integers(0, 256, (height, width, 3), dtype=np.uint8))
    fx, fy = 0.58 * width, 1.92 * height
    K = np.array([[fx, 0, 0.5 * width], [0, fy, 0.5 * height], [0, 0, 1.0]])
    P = np.zeros((3, 4))
    P[:, :3] = K
    kitti.write_calib(seq / "calib.txt", {"P0": P, "P1": P, "P2": P, "P3": P,
                                          "Tr": np.hstack([np.eye(3), np.zeros((3, 1))])})
    kitti.write_times(seq / "times.txt", 0.1 * np.arange(n))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--system", default="monodepth2", choices=["monodepth2", "scdepth"])
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--pairs", type=int, default=15, help="timed (baseline, MotionHint) step pairs")
    ap.add_argument("--warmup", type=int, default=2, help="untimed step pairs first")
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    import torch

    from motionhint.finetune.mlra import MLRA
    from motionhint.finetune.objective import MotionHint
    from motionhint.finetune.options import AblationConfig
    from motionhint.finetune.pose_manager import PoseManager
    from motionhint.ppnet.model import PPNet
    from motionhint.runtime import resolve_device, seed_everything
    from motionhint.ssmvo.data import TripletDataset
    from motionhint.ssmvo.systems import SystemConfig, build_system
    from motionhint.ssmvo.trainer import to_device

    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    seed_everything(args.seed)
    n_frames = 20 + args.batch + 2
    with tempfile.TemporaryDirectory(prefix="motionhint-overhead-") as tmp:
        root = Path(tmp)
        write_sequence(root, n_frames, args.height, args.width, args.seed)
        ds = TripletDataset(root, ["00"], args.height, args.width, augment=False)
        items = [ds[t - 1] for t in range(20, 20 + args.batch)]          # sample i is target frame i + 1
    batch = {k: torch.stack([it[k] for it in items]) for k in ("images", "images_aug", "K", "K_inv")}
    batch["sequence"] = torch.tensor([it["sequence"] for it in items])
    batch["frame"] = torch.tensor([it["frame"] for it in items])
    batch["flip"] = torch.tensor([i % 2 == 1 for i in range(len(items))])
    batch = to_device(batch, device)

    system = build_system(args.system, SystemConfig(height=args.height, width=args.width)).to(device)
    system.train()
    opt = torch.optim.Adam([p for p in system.parameters() if p.requires_grad], lr=1e-7)

    pm = PoseManager({(0, 2): n_frames})
    rng = np.random.default_rng(args.seed)
    rel = np.zeros((n_frames - 1, 6))
    rel[:, 2] = 1.0 + 0.05 * rng.standard_normal(n_frames - 1)
    rel[:, 3:] = 0.01 * rng.standard_normal((n_frames - 1, 3))
    pm.set_motions(0, rel, np.full(n_frames - 1, 10.0))
    ppnet = PPNet()
    with torch.no_grad():                      # a confident PPnet: every pair gets its motion loss
        ppnet.fn_variance.bias.fill_(-20.0)
    ppnet.to(device)
    row = AblationConfig(system=args.system, ppnet="unpaired")
    mh = MotionHint(row, pm, MLRA(samples=10 * args.batch), ppnet=ppnet)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    hook_seconds: list[float] = []

    def step(k: int, motionhint: bool) -> float:
        sync()
        t0 = time.perf_counter()
        out = system(batch)
        if motionhint:
            sync()
            h0 = time.perf_counter()
            total, _ = mh.loss_hook(batch, out, k)
            sync()
            h1 = time.perf_counter()
        else:
            total = out.loss
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        if motionhint:
            sync()
            h2 = time.perf_counter()
            mh.step_callback(batch, out, k)
            sync()
            hook_seconds.append((h1 - h0) + (time.perf_counter() - h2))
        sync()
        return time.perf_counter() - t0

    for k in range(args.warmup):
        step(k, False)
        step(k, True)
    hook_seconds.clear()
    base, moh = [], []
    for k in range(args.pairs):
        # alternate which one goes first, so neither always follows the other
        if k % 2 == 0:
            base.append(step(k, False))
            moh.append(step(k, True))
        else:
            moh.append(step(k, True))
            base.append(step(k, False))
    labelled = mh.history["labelled_pairs"][-1]
    b_med, m_med = statistics.median(base), statistics.median(moh)
    result = {
        "system": args.system, "height": args.height, "width": args.width, "batch": args.batch,
        "pairs": args.pairs, "device": str(device), "torch_threads": torch.get_num_threads(),
        "cpu": platform.processor() or platform.machine(),
        "baseline_step_s_median": b_med, "motionhint_step_s_median": m_med,
        "baseline_step_s_mean": statistics.fmean(base), "motionhint_step_s_mean": statistics.fmean(moh),
        "step_time_ratio": statistics.median(m / b for m, b in zip(moh, base)),
        "ratio_of_median_steps": m_med / b_med,
        "ratio_of_mean_steps": statistics.fmean(moh) / statistics.fmean(base),
        "ratio_of_fastest_steps": min(moh) / min(base),
        "motionhint_code_s_median": statistics.median(hook_seconds),
        "motionhint_code_share": statistics.median(hook_seconds) / b_med,
        "labelled_pairs_per_step": labelled, "pairs_per_step": 2 * args.batch,
        "requirement_max_ratio": 1.05,
    }
    result["passes"] = bool(result["step_time_ratio"] <= 1.05)
    print(f"baseline {b_med:.4f} s/step, MotionHint {m_med:.4f} s/step "
          f"(median pair ratio {result['step_time_ratio']:.4f}); "
          f"MotionHint's own code {result['motionhint_code_s_median'] * 1e3:.2f} ms/step "
          f"({100 * result['motionhint_code_share']:.2f}% of a baseline step)", file=sys.stderr)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
