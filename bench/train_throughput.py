"""Training throughput of the SSM-VO systems (samples/s, steady state, data loading included) and peak memory.

For each system and image size it renders a short synthetic sequence (motionhint.synthetic; random-texture
PNGs when the renderer is unavailable), then, in a fresh process,

- trains with the project's trainer (batch 8, 2 loader workers by default) and times the steps after the
  warm-up ones (``samples_per_s``: what a stage sees, PNG decoding, resizing, augmentation included);
- times bare forward + backward + Adam steps on one fixed batch (``bare_samples_per_s``);
- reports the peak resident memory of the training process and of its loader workers.

The figures are compared with the reference figures of the authors' MonoDepth2 trainer measured on a
machine of this kind (``REFERENCE``). The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# MonoDepth2's own trainer, torch on 2 CPU cores, batch 8, 2 workers (docs: reference-facts.md, section 6)
REFERENCE = {
    "192x640": {"samples_per_s": 0.63, "bare_samples_per_s": 0.9},
    "96x320": {"samples_per_s": 2.36, "bare_samples_per_s": 3.9},
}
REPO = Path(__file__).resolve().parents[1]


def _size(text: str) -> tuple[int, int]:
    h, w = text.lower().split("x")
    return int(h), int(w)


def _default_size() -> str | None:
    try:
        import yaml

        common = (yaml.safe_load((REPO / "params.yaml").read_text()) or {}).get("pretrain", {}).get("common", {})
        return f"{int(common['height'])}x{int(common['width'])}"
    except Exception:  # noqa: BLE001 - the bench also runs without a params file
        return None


def make_frames(root: Path, height: int, width: int, frames: int) -> str:
    """A one-sequence dataset in KITTI layout under ``root``; returns how the frames were made."""
    try:
        from motionhint.synthetic.benchmark import render_benchmark
        from motionhint.synthetic.params import SynthesizeParams

        p = SynthesizeParams(sequences=1, frames=frames, height=height, width=width, depth=False,
                             min_length_m={}, min_frames=20)
        render_benchmark(p, 0, out=root)
        return "motionhint.synthetic"
    except ImportError:
        import cv2
        import numpy as np

        from motionhint import kitti

        seq = root / "sequences" / "00"
        rng = np.random.default_rng(0)
        big = cv2.resize(rng.random((height // 8 + 2, (width + 4 * frames) // 8 + 2, 3)).astype(np.float32),
                         None, fx=8, fy=8, interpolation=cv2.INTER_CUBIC)
        for i in range(frames):
            img = (np.clip(big[:height, 4 * i: 4 * i + width], 0, 1) * 255).astype(np.uint8)
            kitti.write_image(seq / "image_2" / f"{i:06d}.png", img)
        K = np.array([[0.58 * width, 0, 0.5 * width], [0, 1.92 * height, 0.5 * height], [0, 0, 1]])
        P = np.hstack([K, np.zeros((3, 1))])
        kitti.write_calib(seq / "calib.txt", {"P0": P, "P1": P, "P2": P, "P3": P, "Tr": P})
        kitti.write_times(seq / "times.txt", 0.1 * np.arange(frames))
        return "random texture"


def run_one(args: argparse.Namespace) -> dict:
    """One system at one size, in this process."""
    import torch

    from motionhint.runtime import configure_threads, seed_everything
    from motionhint.ssmvo.data import TripletDataset
    from motionhint.ssmvo.systems import SystemConfig, build_system
    from motionhint.ssmvo.trainer import TrainConfig, train

    configure_threads(args.threads)
    h, w = _size(args.one[1])
    name = args.one[0]
    steps = args.warmup + args.steps
    frames = steps * args.batch + 2
    with tempfile.TemporaryDirectory(prefix="motionhint-bench-") as tmp:
        root = Path(tmp) / "data"
        source = make_frames(root, h, w, frames)
        seed_everything(0)
        system = build_system(name, SystemConfig(height=h, width=w))
        ds = TripletDataset(root, ["00"], h, w, augment=True, cache=False, seed=0)
        cfg = TrainConfig(epochs=1, batch_size=args.batch, lr=1e-4, num_workers=args.workers,
                          max_steps_per_epoch=steps, log_every=10 ** 6, disp_image_every=0, seed=0)
        stamps: list[float] = []
        t0 = time.perf_counter()
        train(system, ds, cfg, out_dir=None, resume_dir=None, device="cpu", progress=False,
              step_callback=lambda b, o, s: stamps.append(time.perf_counter()))
        total = time.perf_counter() - t0
        # the timed steps: from the end of the last warm-up step to the end of the last step
        sps = args.batch * args.steps / (stamps[-1] - stamps[args.warmup - 1])
        train_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        workers_rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0

        # bare forward + backward + Adam on one fixed batch
        system.train()
        opt = torch.optim.Adam([p for p in system.parameters() if p.requires_grad], lr=1e-4)
        batch = torch.utils.data.default_collate([ds[i] for i in range(args.batch)])
        times = []
        for _ in range(args.bare_steps + 1):
            t = time.perf_counter()
            out = system(batch)
            opt.zero_grad(set_to_none=True)
            out.loss.backward()
            opt.step()
            times.append(time.perf_counter() - t)
        bare = args.batch * args.bare_steps / sum(times[1:])
    key = f"{h}x{w}"
    ref = REFERENCE.get(key) if name == "monodepth2" else None
    return {
        "system": name, "height": h, "width": w, "batch": args.batch, "workers": args.workers,
        "threads": torch.get_num_threads(), "frames": source, "warmup_steps": args.warmup, "steps": args.steps,
        "samples_per_s": sps, "bare_samples_per_s": bare, "total_train_s": total,
        "peak_rss_mb": train_rss, "peak_worker_rss_mb": workers_rss,
        "reference": ref,
        "vs_reference": ({"samples_per_s": sps / ref["samples_per_s"],
                          "bare_samples_per_s": bare / ref["bare_samples_per_s"]} if ref else None),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--systems", default="monodepth2,scdepth")
    p.add_argument("--sizes", default=None,
                   help="HxW list (default: 192x640, 96x320 and pretrain.common's size from params.yaml)")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--warmup", type=int, default=1, help="steps not timed (worker start-up, allocator warm-up)")
    p.add_argument("--steps", type=int, default=3, help="timed training steps")
    p.add_argument("--bare-steps", type=int, default=2, help="timed bare forward+backward steps")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    p.add_argument("--quick", action="store_true", help="monodepth2 only, at the default size only")
    p.add_argument("--one", nargs=2, metavar=("SYSTEM", "HxW"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.warmup < 1 or args.steps < 1 or args.bare_steps < 1:
        p.error("--warmup, --steps and --bare-steps must be >= 1")

    if args.one:
        print(json.dumps(run_one(args)))
        return 0

    default = _default_size()
    sizes = args.sizes.split(",") if args.sizes else ["192x640", "96x320"] + ([default] if default else [])
    systems = args.systems.split(",")
    if args.quick:
        systems, sizes = ["monodepth2"], [default or "96x320"]
    sizes = list(dict.fromkeys(sizes))
    results = []
    for name in systems:
        for size in sizes:
            cmd = [sys.executable, __file__, "--one", name, size, "--batch", str(args.batch), "--workers",
                   str(args.workers), "--warmup", str(args.warmup), "--steps", str(args.steps), "--bare-steps",
                   str(args.bare_steps), "--threads", str(args.threads)]
            proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "MOTIONHINT_TRACKING": "0"})
            if proc.returncode != 0:
                print(proc.stderr[-3000:], file=sys.stderr)
                raise SystemExit(f"bench failed for {name} at {size}")
            r = json.loads(proc.stdout.strip().splitlines()[-1])
            results.append(r)
            vs = r["vs_reference"]
            print(f"{name:10s} {size:>8s}: {r['samples_per_s']:6.2f} samples/s (bare {r['bare_samples_per_s']:5.2f})"
                  f"  peak {r['peak_rss_mb']:6.0f} MB (+ workers {r['peak_worker_rss_mb']:5.0f} MB)"
                  + (f"  vs reference x{vs['samples_per_s']:.2f} (bare x{vs['bare_samples_per_s']:.2f})" if vs else ""),
                  file=sys.stderr, flush=True)
    print(json.dumps({"bench": "train_throughput", "default_size": default, "reference": REFERENCE,
                      "cpu_count": os.cpu_count(), "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
                      "load_average": os.getloadavg(), "results": results}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
