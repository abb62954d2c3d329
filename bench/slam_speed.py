"""Speed of the orbslam3 engine and of the vocabulary build (one CPU core's worth of work).

Renders a short drive (sequence 00, urban, at 192x640: the default's frames) into a temporary folder,
builds a vocabulary from its ORB descriptors (``--k``, ``--L``, every ``--frame-step``-th frame) and runs
monocular ORB-SLAM3 over it. Reports:

- ``vocabulary_build_s`` / ``vocabulary_descriptors`` / ``vocabulary_words``: the tree build alone (the
  extraction is ``vocabulary_extract_s``); ``--descriptors N`` also times a build from N descriptors drawn
  from them with replacement (the default profile builds from ~400k: ``build_s_at_N``);
- ``slam_fps``: frames per second of the run (loading the vocabulary excluded, ``slam_load_s``);
- ``tracked_share``, ``maps``: what the run tracked.

Needs pyorbslam3 (pip install ".[orbslam3]"). The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--L", type=int, default=6)
    ap.add_argument("--frame-step", type=int, default=2)
    ap.add_argument("--descriptors", type=int, default=400000)
    args = ap.parse_args()

    from motionhint.slam.orbslam3 import run_sequence
    from motionhint.slam.params import Orbslam3Params, OrbParams, VocabularyBuildParams
    from motionhint.slam.vocabulary import build_vocabulary
    from motionhint.slam.vocabulary_io import extract_descriptors, write_vocabulary
    from motionhint.synthetic.benchmark import render_benchmark
    from motionhint.synthetic.params import synthesize_params

    with tempfile.TemporaryDirectory(prefix="slam-speed-") as tmp:
        root = Path(tmp) / "synthetic"
        render_benchmark(synthesize_params({"out": str(root), "sequences": 1, "height": 192, "width": 640,
                                            "frames": args.frames, "min_length_m": {}, "depth": False}), seed=0,
                         out=root)
        p = Orbslam3Params(build=VocabularyBuildParams(dataset=str(root), sequences=["00"],
                                                       frame_step=args.frame_step, k=args.k, L=args.L))
        t0 = time.perf_counter()
        D, ids, _ = extract_descriptors(root, ["00"], args.frame_step, p, log=lambda s: None)
        t1 = time.perf_counter()
        voc = build_vocabulary(D, ids, k=args.k, L=args.L, seed=0)
        t2 = time.perf_counter()
        out: dict = {"vocabulary_extract_s": t1 - t0, "vocabulary_build_s": t2 - t1,
                     "vocabulary_descriptors": int(len(D)), "vocabulary_words": voc.n_words, "k": args.k, "L": args.L}
        if args.descriptors:
            rng = np.random.default_rng(0)
            pick = rng.integers(0, len(D), args.descriptors)
            # distinct descriptors: flip one random bit of each drawn copy
            Dn = D[pick].copy()
            bit = rng.integers(0, 256, args.descriptors)
            Dn[np.arange(args.descriptors), bit // 8] ^= (1 << (bit % 8)).astype(np.uint8)
            t3 = time.perf_counter()
            build_vocabulary(Dn, np.arange(args.descriptors) // 1000, k=args.k, L=args.L, seed=0)
            out[f"build_s_at_{args.descriptors}"] = time.perf_counter() - t3
        vp = Path(tmp) / "ORBvoc.txt"
        write_vocabulary(vp, voc)
        info = run_sequence(root / "sequences" / "00", Path(tmp) / "run", vp, OrbParams(), progress=False,
                            log=lambda s: None)
        out.update(slam_fps=info["frames_per_second"], slam_load_s=info["load_seconds"], frames=info["frames"],
                   tracked_share=info["tracked_share"], maps=info["maps"])
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
