"""Training throughput of the SSM-VO systems (samples/s, steady state, data loading included) and peak memory.

For each system and image size it renders a short synthetic sequence (motionhint.synthetic; random-texture
PNGs when the renderer is unavailable), then, in a fresh process,

- trains with the project's trainer (batch 8, 2 loader workers by default) and times the steps after the
  warm-up ones (``samples_per_s``: what a stage sees, PNG decoding, resizing, augmentation included);
- times bare forward + backward + Adam steps on one fixed batch (``bare_samples_per_s``);
- reports the peak resident memory of the training process and of its loader workers;
- with ``--bare``, times the project's full training step (``system(batch)``, backward, Adam) against a plain
  PyTorch reference loop over freshly built networks of the same shapes (project code: the network
  definitions only) on the same fixed batch, in the same process, the two alternating step by step
  (``--bare-rounds`` pairs; medians), and reports the ratio ``full / reference``.

The reference's minimal photometric loss keeps what the networks' outputs must feed and nothing else:
MonoDepth2 - the depth decoder's four scales, each disparity upsampled (bilinear) to full resolution, both
sources warped into the target (border padding), the mean L1 error; SC-Depth - the three frames' scale-0
disparities and the four pose passes, the four warps (zero padding), the mean L1 error. No SSIM, no
auto-masking or minimum reprojection, no smoothness, no geometry consistency, no bookkeeping: the gap
between the two is what the project's losses cost on top of the networks.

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


# --------------------------------------------------------------------------------------------------------------
# the plain PyTorch reference (network definitions from the project, everything else written out here)
# --------------------------------------------------------------------------------------------------------------

def _rodrigues(r):
    import torch

    theta = r.norm(dim=1, keepdim=True).clamp(min=1e-12)
    k = r / theta
    kx, ky, kz = k[:, 0], k[:, 1], k[:, 2]
    zero = torch.zeros_like(kx)
    Kx = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], 1).reshape(-1, 3, 3)
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    eye = torch.eye(3, dtype=r.dtype).expand_as(Kx)
    return eye + s * Kx + (1 - c) * (Kx @ Kx)


def _euler(a):
    import torch

    def rot(angle, i, j):
        c, s = torch.cos(angle), torch.sin(angle)
        R = torch.eye(3, dtype=a.dtype).repeat(a.shape[0], 1, 1)
        R[:, i, i], R[:, i, j], R[:, j, i], R[:, j, j] = c, -s, s, c
        return R
    return rot(a[:, 0], 1, 2) @ rot(a[:, 1], 2, 0) @ rot(a[:, 2], 0, 1)


def _warp_l1(src, tgt, depth, R, t, K, K_inv, padding):
    """Mean L1 error of ``src`` warped into ``tgt`` by ``depth`` and ``x_src = R x_tgt + t``."""
    import torch
    import torch.nn.functional as F

    b, _, h, w = src.shape
    v, u = torch.meshgrid(torch.arange(h, dtype=src.dtype), torch.arange(w, dtype=src.dtype), indexing="ij")
    pix = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(h * w, dtype=src.dtype)])
    cam = (K_inv @ pix) * depth.reshape(b, 1, -1)
    p = K @ (R @ cam + t.unsqueeze(-1))
    uv = p[:, :2] / p[:, 2:3].clamp(min=1e-3)
    grid = torch.stack([uv[:, 0] / (w - 1) * 2 - 1, uv[:, 1] / (h - 1) * 2 - 1], -1).reshape(b, h, w, 2)
    warped = F.grid_sample(src, grid, mode="bilinear", padding_mode=padding, align_corners=True)
    return (warped - tgt).abs().mean()


class BareReference:
    """A plain training loop over networks of the system's shapes, with the minimal photometric loss."""

    def __init__(self, name: str, lr: float = 1e-4):
        import torch

        from motionhint.ssmvo import networks as nets

        self.name = name
        if name == "monodepth2":
            self.mods = {"enc": nets.ResnetEncoder(18, 1), "pose_enc": nets.ResnetEncoder(18, 2)}
            self.mods["dec"] = nets.DepthDecoder(nets.ENCODER_CHANNELS)
            self.mods["pose"] = nets.PoseDecoder(nets.ENCODER_CHANNELS, 1, 2)
        else:
            self.mods = {"disp": nets.DispResNet(18), "pose": nets.PoseResNet(18)}
        params = [p for m in self.mods.values() for p in m.train().parameters()]
        self.opt = torch.optim.Adam(params, lr=lr)

    def loss(self, batch):
        import torch
        import torch.nn.functional as F

        m = self.mods
        images, K = batch["images"], batch["K"][:, :3, :3]
        K_inv = torch.linalg.inv(K)
        b, _, _, h, w = images.shape
        total = images.new_zeros(())
        if self.name == "monodepth2":
            disps = m["dec"](m["enc"](images[:, 1]), [0, 1, 2, 3])
            motions = []
            for a, c in ((0, 1), (1, 2)):
                raw = m["pose"]([m["pose_enc"](torch.cat([images[:, a], images[:, c]], 1))])[:, 0]
                R, t = _rodrigues(raw[:, :3]), raw[:, 3:]
                if a == 0:                      # source t-1: the inverse of its pair's transform
                    R, t = R.transpose(1, 2), -(R.transpose(1, 2) @ t.unsqueeze(-1)).squeeze(-1)
                motions.append((a if a == 0 else c, R, t))
            for s in range(4):
                d = F.interpolate(disps[s], (h, w), mode="bilinear", align_corners=False) if s else disps[s]
                depth = 1.0 / (0.01 + 9.99 * d)
                for src, R, t in motions:
                    total = total + _warp_l1(images[:, src], images[:, 1], depth, R, t, K, K_inv, "border")
        else:
            depth = {i: 1.0 / m["disp"](images[:, i], [0])[0] for i in (1, 0, 2)}
            for a, c in ((1, 0), (1, 2), (0, 1), (2, 1)):
                vec = m["pose"](images[:, a], images[:, c])
                total = total + _warp_l1(images[:, c], images[:, a], depth[a], _euler(vec[:, 3:]), vec[:, :3],
                                         K, K_inv, "zeros")
        return total

    def step(self, batch) -> float:
        loss = self.loss(batch)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        return float(loss.detach())


def full_step(system, opt, batch) -> float:
    """The project's training step as the trainer runs it (loss, its terms read out, backward, Adam)."""
    out = system(batch)
    opt.zero_grad(set_to_none=True)
    out.loss.backward()
    opt.step()
    _ = [float(v) for v in out.terms.values()]
    return float(out.loss.detach())


def side_by_side(name: str, system, batch, rounds: int) -> dict:
    """Alternate reference and full steps on one batch (the order flipping every round), after one warm-up pair.

    Each step is timed by the wall clock and by the process's CPU time (all threads). On a machine shared
    with other jobs the wall time of a step also counts the time the process waited for a core; its CPU
    time does not, so the CPU-time ratio is the one that carries over (``full_vs_reference``).
    """
    import statistics

    import torch

    torch.manual_seed(0)
    ref = BareReference(name)
    system.train()
    opt = torch.optim.Adam([p for p in system.parameters() if p.requires_grad], lr=1e-4)
    wall: dict[str, list[float]] = {"ref": [], "full": []}
    cpu: dict[str, list[float]] = {"ref": [], "full": []}
    for i in range(rounds + 1):
        order = (("ref", ref.step), ("full", lambda b: full_step(system, opt, b)))
        for label, fn in (order if i % 2 == 0 else order[::-1]):
            t, c = time.perf_counter(), time.process_time()
            fn(batch)
            dt, dc = time.perf_counter() - t, time.process_time() - c
            if i:
                wall[label].append(dt)
                cpu[label].append(dc)
    b = batch["images"].shape[0]
    med = {k: {label: statistics.median(v) for label, v in d.items()} for k, d in (("wall", wall), ("cpu", cpu))}
    return {"rounds": rounds,
            "full_vs_reference": med["cpu"]["ref"] / med["cpu"]["full"],
            "full_vs_reference_wall": med["wall"]["ref"] / med["wall"]["full"],
            "reference_samples_per_cpu_s": b / med["cpu"]["ref"], "full_samples_per_cpu_s": b / med["cpu"]["full"],
            "reference_samples_per_s": b / med["wall"]["ref"], "full_samples_per_s": b / med["wall"]["full"],
            "per_round_cpu_ratio": [r / f for r, f in zip(cpu["ref"], cpu["full"])],
            "reference_step_cpu_s": cpu["ref"], "full_step_cpu_s": cpu["full"],
            "reference_step_s": wall["ref"], "full_step_s": wall["full"]}


def run_one(args: argparse.Namespace) -> dict:
    """One system at one size, in this process."""
    import torch

    from motionhint.runtime import configure_threads, seed_everything
    from motionhint.ssmvo.data import TripletDataset
    from motionhint.ssmvo.systems import SystemConfig, build_system
    from motionhint.ssmvo.train_params import TrainConfig
    from motionhint.ssmvo.trainer import train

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
        cache = {"false": False, "true": True, "memory": "memory"}[args.cache]
        t_ds = time.perf_counter()
        ds = TripletDataset(root, ["00"], h, w, augment=True, cache=cache, seed=0)
        cache_s = time.perf_counter() - t_ds      # cache "memory": every frame decoded and resized once, here
        cfg = TrainConfig(epochs=1, batch_size=args.batch, lr=1e-4, num_workers=args.workers,
                          max_steps_per_epoch=steps, log_every=10 ** 6, disp_image_every=0, seed=0)
        sps = total = train_rss = workers_rss = None
        if not args.skip_trainer:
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
            full_step(system, opt, batch)
            times.append(time.perf_counter() - t)
        bare = args.batch * args.bare_steps / sum(times[1:])
        reference = side_by_side(name, system, batch, args.bare_rounds) if args.bare else None
    key = f"{h}x{w}"
    ref = REFERENCE.get(key) if name == "monodepth2" else None
    return {
        "system": name, "height": h, "width": w, "batch": args.batch, "workers": args.workers,
        "cache": args.cache, "dataset_build_s": cache_s,
        "threads": torch.get_num_threads(), "load_average": os.getloadavg(), "frames": source, "warmup_steps": args.warmup, "steps": args.steps,
        "samples_per_s": sps, "bare_samples_per_s": bare, "total_train_s": total,
        "peak_rss_mb": train_rss, "peak_worker_rss_mb": workers_rss,
        "reference": ref,
        "vs_reference": ({"samples_per_s": sps / ref["samples_per_s"] if sps else None,
                          "bare_samples_per_s": bare / ref["bare_samples_per_s"]} if ref else None),
        "vs_plain_reference": reference,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--systems", default="monodepth2,scdepth")
    p.add_argument("--sizes", default=None,
                   help="HxW list (default: 192x640, 96x320 and pretrain.common's size from params.yaml)")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--cache", choices=("false", "true", "memory"), default="memory",
                   help="the dataset's frame cache (default memory, as pretrain.common.cache: every frame decoded "
                        "once, before training, its time reported as dataset_build_s; false: PNGs decoded for "
                        "every sample, as the authors' trainer does)")
    p.add_argument("--warmup", type=int, default=1, help="steps not timed (worker start-up, allocator warm-up)")
    p.add_argument("--steps", type=int, default=3, help="timed training steps")
    p.add_argument("--bare-steps", type=int, default=2, help="timed bare forward+backward steps")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    p.add_argument("--bare", action="store_true",
                   help="also time the full step against the plain PyTorch reference, alternating (see above)")
    p.add_argument("--bare-rounds", type=int, default=5, help="reference/full step pairs timed with --bare")
    p.add_argument("--skip-trainer", action="store_true", help="skip the trainer run (data loading included)")
    p.add_argument("--quick", action="store_true", help="monodepth2 only, at the default size only")
    p.add_argument("--one", nargs=2, metavar=("SYSTEM", "HxW"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.warmup < 1 or args.steps < 1 or args.bare_steps < 1 or args.bare_rounds < 1:
        p.error("--warmup, --steps, --bare-steps and --bare-rounds must be >= 1")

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
                   str(args.bare_steps), "--threads", str(args.threads), "--bare-rounds", str(args.bare_rounds),
                   "--cache", args.cache]
            cmd += (["--bare"] if args.bare else []) + (["--skip-trainer"] if args.skip_trainer else [])
            proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "MOTIONHINT_TRACKING": "0"})
            if proc.returncode != 0:
                print(proc.stderr[-3000:], file=sys.stderr)
                raise SystemExit(f"bench failed for {name} at {size}")
            r = json.loads(proc.stdout.strip().splitlines()[-1])
            results.append(r)
            vs, plain = r["vs_reference"], r["vs_plain_reference"]
            line = f"{name:10s} {size:>8s}: "
            if r["samples_per_s"] is not None:
                line += (f"{r['samples_per_s']:6.2f} samples/s  peak {r['peak_rss_mb']:6.0f} MB"
                         f" (+ workers {r['peak_worker_rss_mb']:5.0f} MB)  ")
            line += f"fixed batch {r['bare_samples_per_s']:5.2f} samples/s"
            if vs:
                line += (f"  vs the authors' x{vs['samples_per_s']:.2f}" if vs["samples_per_s"] else "  vs the authors'")
                line += f" (bare x{vs['bare_samples_per_s']:.2f})"
            if plain:
                line += (f"  full / plain reference: {100 * plain['full_vs_reference']:.0f} % by CPU time"
                         f" ({100 * plain['full_vs_reference_wall']:.0f} % by wall time)")
            print(line, file=sys.stderr, flush=True)
    print(json.dumps({"bench": "train_throughput", "default_size": default, "reference": REFERENCE,
                      "cpu_count": os.cpu_count(), "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
                      "load_average": os.getloadavg(), "results": results}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
