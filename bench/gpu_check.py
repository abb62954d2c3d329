"""GPU check: the smoke profile's stages on CUDA, then the training throughput of both systems at 640x192.

    python bench/gpu_check.py [--device cuda] [--size 192x640] [--batch 12] [--steps 20] [--keep]

1. In a temporary project folder (params.yaml = the smoke profile with ``device: cuda``; MLflow off) it runs the
   stage scripts one after the other: ``synthesize``, ``import_trajectories`` (both ORB-SLAM2 sources),
   ``pretrain`` (MonoDepth2 and SC-Depth), ``ppnet`` (the unpaired variant) and one fine-tune
   (``monodepth2-unpaired``), recording each one's wall time and exit status. A failing stage stops the check
   (its last output lines are reported).
2. For each system it trains ``--warmup`` + ``--steps`` steps of ``--batch`` samples at ``--size`` (height x
   width) with the project's trainer on rendered frames held in memory (``--cache memory``; ``false`` decodes
   PNGs in the loader workers as the real-KITTI profile does) and reports the samples per second of the timed
   steps (the device synchronised after every step).

Without a CUDA device it says so on stderr, prints ``{"cuda": false, ...}`` and exits 0; nothing is run and no
figure is made up. ``--device cpu`` runs the same check on the CPU (a dry run of the code path; its figures
are CPU figures and are labelled so). The published MonoDepth2 trainer needs about 12 h for 20 epochs of
monocular training on one Titan Xp, about 18 samples/s (reference-facts). The last line of output is one JSON
object.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# the published MonoDepth2 trainer, 20 epochs of monocular KITTI training in ~12 h on one Titan Xp
REFERENCE_MONODEPTH2_TITAN_XP = 18.0
SMOKE_STAGES = [
    ("synthesize", ["stages/synthesize.py"]),
    ("import_trajectories@orbslam2_paired", ["stages/import_trajectories.py", "--source", "orbslam2_paired"]),
    ("import_trajectories@orbslam2_unpaired", ["stages/import_trajectories.py", "--source", "orbslam2_unpaired"]),
    ("pretrain@monodepth2", ["stages/pretrain.py", "--system", "monodepth2", "--no-progress"]),
    ("pretrain@scdepth", ["stages/pretrain.py", "--system", "scdepth", "--no-progress"]),
    ("ppnet@unpaired", ["stages/ppnet.py", "--variant", "unpaired"]),
    ("fill@monodepth2", ["stages/fill.py", "--system", "monodepth2"]),
    ("finetune@monodepth2-unpaired", ["stages/finetune.py", "--ablation", "monodepth2-unpaired", "--no-progress"]),
]


def _size(text: str) -> tuple[int, int]:
    h, w = text.lower().split("x")
    return int(h), int(w)


def smoke_project(proj: Path, device: str) -> None:
    """``proj/params.yaml``: the smoke profile over params.yaml, on ``device``."""
    import yaml

    from motionhint.profiles import apply_profile

    proj.mkdir(parents=True, exist_ok=True)
    target = proj / "params.yaml"
    apply_profile(REPO, "smoke", REPO / "params.yaml", target)
    params = yaml.safe_load(target.read_text(encoding="utf-8"))
    params["device"] = device
    target.write_text(yaml.safe_dump(params, sort_keys=False), encoding="utf-8")


def run_stages(proj: Path, env: dict[str, str]) -> tuple[list[dict], bool]:
    """Run the smoke stages in ``proj``; returns their records and whether all succeeded."""
    records = []
    for name, argv in SMOKE_STAGES:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, str(REPO / argv[0]), *argv[1:]], cwd=proj, env=env,
                              capture_output=True, text=True)
        rec = {"stage": name, "rc": proc.returncode, "seconds": round(time.perf_counter() - t0, 2)}
        records.append(rec)
        print(f"{name}: rc {proc.returncode}, {rec['seconds']:.1f} s", file=sys.stderr)
        if proc.returncode != 0:
            rec["tail"] = (proc.stdout + proc.stderr)[-2000:]
            return records, False
    metrics = proj / "metrics" / "pretrain"
    for rec in records:
        if rec["stage"].startswith("pretrain@"):
            m = json.loads((metrics / f"{rec['stage'].split('@')[1]}.json").read_text())
            rec["throughput_samples_per_s"] = m.get("throughput_samples_per_s")
    summary = proj / "models" / "finetune" / "monodepth2-unpaired" / "summary.json"
    if summary.is_file():
        s = json.loads(summary.read_text())
        records[-1].update(steps=s.get("global_step"), labelled_share=s.get("labelled_share"))
    return records, True


def throughput(name: str, device: str, height: int, width: int, batch: int, warmup: int, steps: int,
               workers: int, cache: str) -> dict:
    """Samples per second of ``steps`` training steps (after ``warmup``) of system ``name``."""
    import torch

    sys.path.insert(0, str(REPO / "bench"))
    from train_throughput import make_frames

    from motionhint.runtime import seed_everything
    from motionhint.ssmvo.data import TripletDataset
    from motionhint.ssmvo.systems import SystemConfig, build_system
    from motionhint.ssmvo.train_params import TrainConfig
    from motionhint.ssmvo.trainer import train

    total = warmup + steps
    frames = min(total * batch, 5 * batch) + 2            # epochs repeat the frames: rendering is not the point
    dev = torch.device(device)
    with tempfile.TemporaryDirectory(prefix="motionhint-gpu-check-") as tmp:
        root = Path(tmp) / "data"
        source = make_frames(root, height, width, frames)
        seed_everything(0)
        system = build_system(name, SystemConfig(height=height, width=width))
        ds = TripletDataset(root, ["00"], height, width, augment=True,
                            cache="memory" if cache == "memory" else False, seed=0)
        per_epoch = len(ds) // batch
        cfg = TrainConfig(epochs=math.ceil(total / per_epoch), batch_size=batch, lr=1e-4, num_workers=workers,
                          max_steps_per_epoch=None, lr_milestones=[], log_every=10 ** 6, disp_image_every=0,
                          seed=0)
        stamps: list[float] = []

        def stamp(batch_: dict, output: object, step: int) -> None:
            if dev.type == "cuda":
                torch.cuda.synchronize(dev)
            stamps.append(time.perf_counter())

        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats(dev)
        train(system, ds, cfg, out_dir=None, resume_dir=None, device=dev, progress=False, step_callback=stamp)
        timed = stamps[warmup - 1: total]                 # from the end of the last warm-up step
        sps = batch * (len(timed) - 1) / (timed[-1] - timed[0]) if len(timed) > 1 else None
        peak = torch.cuda.max_memory_allocated(dev) / 2 ** 20 if dev.type == "cuda" else None
    return {"system": name, "height": height, "width": width, "batch": batch, "warmup_steps": warmup,
            "timed_steps": len(timed) - 1, "samples_per_s": sps, "frames": source, "cache": cache,
            "workers": workers, "peak_gpu_memory_mb": peak}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cuda", help="cuda (default), cuda:N, or cpu for a dry run")
    ap.add_argument("--size", default="192x640", help="height x width of the throughput runs (default 192x640)")
    ap.add_argument("--batch", type=int, default=12)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--steps", type=int, default=20, help="timed steps per system")
    ap.add_argument("--workers", type=int, default=4, help="loader workers of the throughput runs")
    ap.add_argument("--cache", choices=["memory", "false"], default="memory")
    ap.add_argument("--systems", default="monodepth2,scdepth")
    ap.add_argument("--no-stages", action="store_true", help="skip the smoke stages (throughput only)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary project folder")
    args = ap.parse_args(argv)
    if args.warmup < 1 or args.steps < 1:
        ap.error("--warmup and --steps must be at least 1")

    import torch

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        reason = "no CUDA device is available to torch here"
        print(f"gpu_check: {reason}; nothing was run (on a machine with a GPU: python bench/gpu_check.py)",
              file=sys.stderr)
        print(json.dumps({"cuda": False, "ran": False, "reason": reason, "torch": torch.__version__}))
        return 0

    dev = torch.device(args.device)
    result: dict = {"cuda": dev.type == "cuda", "ran": True, "device": str(dev), "torch": torch.__version__,
                    "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu"}
    env = {**os.environ, "MOTIONHINT_TRACKING": "0", "PYTHONUNBUFFERED": "1",
           "PYTHONPATH": os.pathsep.join([str(REPO / "src"), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    ok = True
    if not args.no_stages:
        tmp = Path(tempfile.mkdtemp(prefix="motionhint-gpu-check-"))
        proj = tmp / "proj"
        smoke_project(proj, args.device)
        t0 = time.perf_counter()
        result["stages"], ok = run_stages(proj, env)
        result["stages_seconds"] = round(time.perf_counter() - t0, 2)
        if args.keep:
            result["project"] = str(proj)
        else:
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
    if ok:
        h, w = _size(args.size)
        result["throughput"] = {}
        for name in [s for s in args.systems.split(",") if s]:
            r = throughput(name, args.device, h, w, args.batch, args.warmup, args.steps, args.workers, args.cache)
            result["throughput"][name] = r
            print(f"{name} at {h}x{w}, batch {args.batch}: {r['samples_per_s']:.2f} samples/s", file=sys.stderr)
        md = result["throughput"].get("monodepth2", {})
        if dev.type == "cuda" and md.get("samples_per_s") and (h, w) == (192, 640):
            result["monodepth2_vs_titan_xp_reference"] = md["samples_per_s"] / REFERENCE_MONODEPTH2_TITAN_XP
    result["ok"] = ok
    print(json.dumps(result))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
