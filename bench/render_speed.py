"""Rendering speed of the synthetic benchmark's renderer (one CPU thread).

Renders the same drives (an urban street grid and a highway, the busiest and the simplest scenes) at
640x192 and at the default size of params.yaml (``synthesize.height`` x ``synthesize.width``, 320x96
without params.yaml), several times, and reports frames per second:

- ``fps_192x640`` / ``fps_default``: rendering only (ray casting, shading, blur, RGB and depth arrays),
  the median over the repeats; ``*_best`` the fastest repeat (the machine may be shared);
- ``fps_*_with_png``: rendering plus encoding the RGB and the depth PNG of every frame (what the stage
  does per frame, without the file system);
- ``fps_*_per_cpu_second``: rendering only, frames per second of CPU time of this process (the speed of
  one core that nobody else uses; on a shared machine the wall-clock figures are lower);
- ``fps_*_with_png_2workers``: rendering and PNG encoding in two worker processes (the stage with
  ``synthesize.workers: 2``), wall clock, best repeat.

The world building (road network, objects) is not timed. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))


def _default_size() -> tuple[int, int]:
    from motionhint.config import load_params
    from motionhint.synthetic.params import synthesize_params

    path = ROOT / "params.yaml"
    if path.exists():
        p = synthesize_params(load_params(path).get("synthesize"))
        return p.height, p.width
    p = synthesize_params({})
    return p.height, p.width


def _scenes(frames: int):
    from motionhint.synthetic.benchmark import SequencePlan, _trim, plan_sequence
    from motionhint.synthetic.params import synthesize_params
    from motionhint.synthetic.scene import build_scene

    p = synthesize_params({})
    out = []
    for name, character in (("00", "urban"), ("01", "highway")):
        plan = SequencePlan(name, character, frames, 0.0, frames)
        layout, drive, (rng_scene, _) = plan_sequence(plan, p, seed=0)
        scene = build_scene(_trim(layout, drive.route_progress, p.world.view_distance), rng_scene, p.world)
        # skip the standing start: time frames where the vehicle moves
        out.append((character, scene, drive.cam_to_map))
    return out, p


def measure(scenes, p, height: int, width: int, repeats: int) -> dict:
    from motionhint.synthetic.benchmark import _png, camera_offset, depth_png, intrinsics
    from motionhint.synthetic.render import Renderer

    K = intrinsics(height, width)
    render_fps, total_fps, cpu_fps = [], [], []
    for _ in range(repeats):
        t_render = t_png = c_render = 0.0
        n = 0
        for _, scene, poses in scenes:
            r = Renderer(scene, K, height, width, p.render)
            r.render(poses[0] @ camera_offset(2))          # warm-up
            for T in poses:
                ca = time.process_time()
                a = time.perf_counter()
                rgb, depth = r.render(T @ camera_offset(2))
                b = time.perf_counter()
                c_render += time.process_time() - ca
                _png(np.ascontiguousarray(rgb[..., ::-1]), p.png_compression)
                depth_png(depth, p.png_compression)
                t_render += b - a
                t_png += time.perf_counter() - b
                n += 1
        render_fps.append(n / t_render)
        total_fps.append(n / (t_render + t_png))
        cpu_fps.append(n / max(c_render, 1e-9))
    return {"median": statistics.median(render_fps), "best": max(render_fps),
            "with_png": statistics.median(total_fps), "cpu": statistics.median(cpu_fps),
            "runs": [round(v, 2) for v in render_fps]}


def measure_workers(scenes, p, height: int, width: int, workers: int) -> float:
    """Frames per second (wall clock) rendering and PNG-encoding in ``workers`` processes, as the stage
    does with ``synthesize.workers``."""
    from motionhint.synthetic import benchmark
    from motionhint.synthetic.render import Renderer

    K = benchmark.intrinsics(height, width)
    n = 0
    t = 0.0
    for _, scene, poses in scenes:
        r = Renderer(scene, K, height, width, p.render)
        r.render(poses[0])
        benchmark._JOB.update(renderers={2: r}, poses=poses, sides=[2], png=p.png_compression, depth=True)
        a = time.perf_counter()
        for _ in benchmark._frames(len(poses), workers):
            n += 1
        t += time.perf_counter() - a
        benchmark._JOB.clear()
    return n / t


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=40, help="frames per scene and repeat (default 40)")
    ap.add_argument("--repeats", type=int, default=3, help="repeats (default 3)")
    args = ap.parse_args(argv)
    load0 = os.getloadavg()
    scenes, p = _scenes(args.frames)
    dh, dw = _default_size()
    big = measure(scenes, p, 192, 640, args.repeats)
    small = measure(scenes, p, dh, dw, args.repeats)
    big2 = max(measure_workers(scenes, p, 192, 640, 2) for _ in range(args.repeats))
    small2 = max(measure_workers(scenes, p, dh, dw, 2) for _ in range(args.repeats))
    result = {
        "fps_192x640": round(big["median"], 2),
        "fps_192x640_best": round(big["best"], 2),
        "fps_192x640_with_png": round(big["with_png"], 2),
        "fps_192x640_per_cpu_second": round(big["cpu"], 2),
        "fps_192x640_with_png_2workers": round(big2, 2),
        "fps_default": round(small["median"], 2),
        "fps_default_best": round(small["best"], 2),
        "fps_default_with_png": round(small["with_png"], 2),
        "fps_default_per_cpu_second": round(small["cpu"], 2),
        "fps_default_with_png_2workers": round(small2, 2),
        "default_size": f"{dh}x{dw}",
        "runs_192x640": big["runs"],
        "runs_default": small["runs"],
        "frames_per_run": 2 * args.frames,
        "scenes": [s[0] for s in scenes],
        "processes": "1 (fps_*_2workers: 2 worker processes, synthesize.workers = 2; best repeat)",
        "load_average_before": [round(v, 2) for v in load0],
        "load_average_after": [round(v, 2) for v in os.getloadavg()],
        "note": "fps_* = rendering only, wall clock (median of the repeats); fps_*_with_png adds encoding the RGB "
                "and depth PNGs; fps_*_per_cpu_second = frames per second of this process's CPU time (what one "
                "unshared core gives); the machine's other load is in load_average_*",
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
