"""What the orbslam3 engine's sources keep: ORB-SLAM3 over every sequence of the paired and unpaired sources.

    python bench/slam_sources.py [--project DIR] [--relocalisation-frames N ...] [--pace P ...] [--repeats R]
                                 [--sources ...] [--parallel] [--ppnet VARIANT ...]

Runs the two sources of ``params.yaml`` (``trajectories.sources``, engine orbslam3) on the frames the project
has rendered (``dvc repro orb_vocabulary`` first: the frames and the vocabulary), once per
``--relocalisation-frames`` value (``none``: ORB-SLAM3's own 3 s) and repeat, into a temporary folder, and imports
each run exactly as the ``import_trajectories`` stage does. The same SLAM output is then imported a second time
as a user's files with the paper's exclude list (01, 08, 14, 21), so that the gate's two settings are compared
on one run. Per run it reports the share of frames tracked, in segments of at least 21 frames, and kept by the
gate (with and without the exclude list; and if the t_err limit dropped single segments rather than whole
sequences), the sequences' t_err, the maps, the losses of tracking, the frames spent ``RECENTLY_LOST`` and the relocalisations
(a tracked frame after ``RECENTLY_LOST`` in the same map). ORB-SLAM3 runs its mapping in threads: runs differ.

``--ppnet paired unpaired`` then trains those PPnet variants (``ppnet.variants.<v>`` of params.yaml, the project's
seed; ``scale_range: auto`` reads the project's ``metrics/pretrain``) on each run's trajectories and scores them
on the test sequences as the ``ppnet`` stage does, so that runs of the same frames can be compared down to the
motion model. ``--parallel`` runs the sources of one run side by side (paced, ORB-SLAM3 mostly waits for frames).

Needs pyorbslam3. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

PAPER_EXCLUDE = ["01", "08", "14", "21"]


def _share(report: dict, key: str) -> float:
    t = report["totals"]
    return round(t[key] / t["frames"], 4) if t["frames"] else 0.0


def _segments_frames(report: dict) -> int:
    """Frames in the importer's segments (of at least the window's length), kept by the gate or not."""
    return sum(sum(b - a + 1 for a, b in e.get("segments") or []) for e in report["sequences"].values())


def _segment_gate_frames(report: dict, max_t_err: float | None, min_coverage: float) -> int:
    """Frames kept if the t_err limit dropped single segments instead of whole sequences (what-if, same run)."""
    total = 0
    for e in report["sequences"].values():
        errs = e.get("errors") or {}
        gated = errs.get("ground_truth") == "ground_truth" and max_t_err is not None
        keep = 0
        for seg in errs.get("per_segment") or [{"frames": f} for f in e.get("segments") or []]:
            t = seg.get("t_err_pct")
            if gated and t is not None and t > max_t_err:
                continue
            keep += seg["frames"][1] - seg["frames"][0] + 1
        if e.get("frames") and keep / e["frames"] >= min_coverage:
            total += keep
    return total


def _run_source(s: dict, name: str) -> dict:
    """One source's SLAM run imported as the stage imports it, and again as a user's files with the exclude list."""
    from motionhint.importer.files import import_source
    from motionhint.importer.params import trajectories_params

    t0 = time.perf_counter()
    rep_engine = import_source(trajectories_params(s), name, log=lambda m: None)
    wall = time.perf_counter() - t0
    # the same SLAM output as a user's files, gated with the paper's exclude list
    u = copy.deepcopy(s)
    u["out"] = f"{s['out']}-user"
    u["quality"]["exclude"] = PAPER_EXCLUDE
    u["sources"] = {name: {**s["sources"][name], "path": f"{s['out']}/{name}/raw", "run": None}}
    rep_user = import_source(trajectories_params(u), name, log=lambda m: None)
    lost = losses = reloc = 0
    for seq in rep_engine["sequences"]:
        run = json.loads(Path(s["out"], name, "raw", seq, "run.json").read_text())
        lost += int(run["frames_per_state"].get("RECENTLY_LOST", 0))
        losses += int(run["losses"])
        reloc += int(run["relocalisations"])
    return {"source": name,
            "frames": rep_engine["totals"]["frames"],
            "tracked_share": _share(rep_engine, "frames_tracked"),
            "in_segments_share": round(_segments_frames(rep_engine) / rep_engine["totals"]["frames"], 4),
            "kept_share": _share(rep_engine, "frames_in_kept_segments"),
            "kept_share_paper_exclude": _share(rep_user, "frames_in_kept_segments"),
            "kept_share_if_gated_per_segment": round(_segment_gate_frames(
                rep_engine, s["quality"]["max_t_err_pct"], s["quality"]["min_coverage"])
                / rep_engine["totals"]["frames"], 4),
            "t_err_pct": {q: (e.get("errors") or {}).get("t_err_pct") for q, e in rep_engine["sequences"].items()},
            "dropped": rep_engine["dropped"],
            "maps": rep_engine["totals"]["maps"], "losses": losses, "relocalisations": reloc,
            "recently_lost_frames": lost,
            "wall_s": round(wall, 1)}


def _train_ppnet(params: dict, variant: str, trajectories: str) -> dict:
    """PPnet variant ``variant`` trained on the run's trajectories, scored as the ppnet stage scores it."""
    from motionhint.ppnet.params import parse_ppnet_params
    from motionhint.ppnet.variant import run_variant
    from motionhint.runtime import seed_everything

    seed = int(params["seed"])
    seed_everything(seed)
    t0 = time.perf_counter()
    res = run_variant(variant, parse_ppnet_params(params["ppnet"]), seed, params["dataset"]["root"],
                      list(params["dataset"]["test_sequences"]), trajectories, "metrics/pretrain", progress=False)
    m = res.metrics
    return {"ppnet": variant, "train_windows": m["train_windows"], "trans_err_m": m["trans_err_m"],
            "rot_err_deg": m["rot_err_deg"], "cv_trans_err_m": m["cv_trans_err_m"],
            "cv_rot_err_deg": m["cv_rot_err_deg"], "pass_rate": m["pass_rate"],
            "scale_range_used": m["scale_range_used"], "wall_s": round(time.perf_counter() - t0, 1)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--project", default=str(ROOT), help="project whose data/ holds the frames and vocabulary")
    ap.add_argument("--relocalisation-frames", nargs="+", default=["none"],
                    help="values of trajectories.orbslam3.relocalisation_frames to run ('none': ORB-SLAM3's 3 s)")
    ap.add_argument("--pace", nargs="+", default=["none"],
                    help="values of trajectories.orbslam3.pace ('none': as fast as it tracks; 1: the camera's rate)")
    ap.add_argument("--repeats", type=int, default=1, help="runs of each value (ORB-SLAM3 is nondeterministic)")
    ap.add_argument("--sources", nargs="+", default=["orbslam2_paired", "orbslam2_unpaired"])
    ap.add_argument("--ppnet", nargs="*", default=[], metavar="VARIANT",
                    help="PPnet variants to train on each run's trajectories (e.g. paired unpaired)")
    ap.add_argument("--parallel", action="store_true", help="run the sources of one run side by side")
    args = ap.parse_args()

    import yaml

    os.chdir(args.project)
    params = yaml.safe_load(Path("params.yaml").read_text())
    section = params["trajectories"]
    results, ppnets = [], []
    with tempfile.TemporaryDirectory(prefix="slam-sources-") as tmp:
        for value, pace_v in [(v, pv) for pv in args.pace for v in args.relocalisation_frames]:
            frames = None if value == "none" else int(value)
            pace = None if pace_v == "none" else float(pace_v)
            for rep in range(args.repeats):
                s = copy.deepcopy(section)
                s["out"] = f"{tmp}/{value}-{pace_v}-{rep}"
                s["orbslam3"]["relocalisation_frames"] = frames
                s["orbslam3"]["pace"] = pace
                s["orbslam3"]["progress"] = False
                s["quality"]["exclude"] = []
                s["quality"]["min_kept_sequences"] = 0
                if args.parallel and len(args.sources) > 1:
                    with ProcessPoolExecutor(len(args.sources), mp_context=get_context("spawn")) as pool:
                        rows = list(pool.map(_run_source, [s] * len(args.sources), args.sources))
                else:
                    rows = [_run_source(s, name) for name in args.sources]
                for row in rows:
                    row.update({"relocalisation_frames": frames, "pace": pace, "repeat": rep})
                    results.append(row)
                    print(json.dumps(row), flush=True)
                for variant in args.ppnet:
                    row = _train_ppnet(params, variant, s["out"])
                    row.update({"relocalisation_frames": frames, "pace": pace, "repeat": rep})
                    ppnets.append(row)
                    print(json.dumps(row), flush=True)
    print(json.dumps({"runs": results, "ppnets": ppnets}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
