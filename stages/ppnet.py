"""DVC stage ppnet@<variant>: train PPnet (the motion model) for one setup and score it against constant velocity.

Reads params.yaml (seed, dataset.root, dataset.test_sequences, ppnet.model, ppnet.train, ppnet.variants.<variant>),
the training poses (ground truth from dataset.root or data/trajectories/<source>/) and, for scale_range: auto,
metrics/pretrain/<system>.json. Writes models/ppnet/<variant>/ (ppnet.pth, ppnet.json),
metrics/ppnet/<variant>.json and reports/figures/ppnet_<variant>.png, each atomically.
"""

from __future__ import annotations

if __name__ == "__main__":    # `python stages/<x>.py`: stop at once where this python lacks the environment
    import os
    import runpy
    runpy.run_path(os.path.join(os.path.dirname(__file__), "_env.py"))

import argparse
import logging
from pathlib import Path

from motionhint.config import flatten, get_section, load_params, to_dict
from motionhint.errors import ParamsError
from motionhint.shared_params import shared_params
from motionhint.stage import stage_main, stage_process

log = logging.getLogger("motionhint.stages.ppnet")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", required=True, help="variant name under params ppnet.variants")
    ap.add_argument("--params", default="params.yaml", help="params file (default params.yaml)")
    ap.add_argument("--trajectories", default="data/trajectories", help="imported trajectories folder")
    ap.add_argument("--pretrain-metrics", default="metrics/pretrain", help="folder of <system>.json pretrain metrics")
    ap.add_argument("--models", default="models/ppnet", help="output folder of the models")
    ap.add_argument("--metrics", default="metrics/ppnet", help="output folder of the metrics")
    ap.add_argument("--figures", default="reports/figures", help="output folder of the figures")
    return ap.parse_args(argv)


def run(args: argparse.Namespace) -> int:
    from motionhint.fileio import atomic_dir, atomic_path, write_json
    from motionhint.ppnet.checkpoints import save_ppnet
    from motionhint.ppnet.params import parse_ppnet_params
    from motionhint.ppnet.variant import run_variant
    from motionhint.runtime import seed_everything
    from motionhint.tracking.runs import stage_run

    params = load_params(args.params)
    raw = get_section(params, "ppnet")
    variants = raw.get("variants") if isinstance(raw, dict) else None
    if isinstance(variants, dict) and args.variant in variants:   # only this variant is read (its stage's params)
        raw = {**raw, "variants": {args.variant: variants[args.variant]}}
    section = parse_ppnet_params(raw)
    if args.variant not in section.variants:
        raise ParamsError(f"ppnet.variants: no variant '{args.variant}' "
                          f"(known: {', '.join(sorted(section.variants))})", args.params)
    shared = shared_params(params, "seed", "dataset.root", "dataset.test_sequences")
    seed, root, tests = shared.seed, shared.dataset.root, list(shared.dataset.test_sequences)
    seed_everything(seed)
    logged = {"model": to_dict(section.model), "train": to_dict(section.train),
              "variant": to_dict(section.variants[args.variant])}
    with stage_run("ppnet", params=logged, tags={"variant": args.variant}, all_params=params,
                   dataset=root) as tracker:
        tracker.log_params({"seed": seed, "dataset.root": root, "dataset.test_sequences": tests})
        res = run_variant(args.variant, section, seed, root, tests, args.trajectories,
                          args.pretrain_metrics,
                          on_epoch=lambda epoch, m: tracker.log_metrics(m, step=epoch))
        model_dir = Path(args.models) / args.variant
        with atomic_dir(model_dir) as tmp:
            save_ppnet(tmp, res.model, res.info)
        tracker.tag_output(model_dir)
        metrics_path = Path(args.metrics) / f"{args.variant}.json"
        write_json(metrics_path, res.metrics)
        fig_path = Path(args.figures) / f"ppnet_{args.variant}.png"
        with atomic_path(fig_path) as tmp:
            res.figure.savefig(tmp, format="png")
        tracker.log_params({"scale_range_used": res.info["scale_range_used"]})
        numeric = {k: v for k, v in flatten(res.metrics).items()
                   if isinstance(v, (int, float)) and not isinstance(v, bool)}
        tracker.log_metrics({f"test.{k}": v for k, v in numeric.items()})
        tracker.log_artifact(model_dir, "model")
        tracker.log_artifact(metrics_path, "metrics")
        tracker.log_figure(res.figure, fig_path.name)
    m = res.metrics
    print(f"ppnet@{args.variant}: {m['train_windows']} training windows, best epoch {m['best_epoch']}, "
          f"scale range {m['scale_range_used']}")
    print(f"  next pose on {', '.join(tests)} (x{m['reference_scale']:.4g}): PPnet {m['trans_err_m']:.4f} m "
          f"{m['rot_err_deg']:.4f} deg | constant velocity {m['cv_trans_err_m']:.4f} m "
          f"{m['cv_rot_err_deg']:.4f} deg | pass rate {m['pass_rate']:.3f}")
    for w in res.skipped:
        log.info("  skipped: %s", w)
    return 0


def main(argv: list[str] | None = None) -> int:
    return stage_main(run, parse_args(argv))


if __name__ == "__main__":
    stage_process(main)
