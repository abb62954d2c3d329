"""The paired verdict of the 3-seed study from the per-seed numbers docs/performance.md records of it.

The study's run (commit aad9b8d, "The seed study" in docs/performance.md) is not kept in the repository; its
table lists, for every row, each seed's ATE on 09 / 10 (to 0.1 m) and label / prediction error ratio. This reads
that table, pairs every row with the same seed's baseline and constant-velocity hint row (motionhint.reporting.verdict, the
same code the report and figures stages use), and prints:

- the verdict table (Markdown, as reports/verdict.md shows it);
- the sample size each MonoDepth2 setup would need for a 95 % half-width of ``--target`` percentage points at
  the spread measured (t quantiles over n - 1 degrees of freedom);
- the gain against label accuracy: Pearson and Spearman correlation of every (row, seed) fine-tune's label /
  prediction error ratio with its paired ATE change, pooled and within each seed (the seed's mean removed).

``--figures DIR`` also writes the forest plot and the gain scatter there. ``--project DIR`` reads a finished run
instead (its params.yaml, metrics/eval/ and metrics/finetune/, as the figures stage does), e.g. the 5-seed study.
Usage: ``python bench/seed_study_verdict.py [--project DIR] [--figures DIR] [--target 10]``; prints one JSON object
on its last line.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

BASELINES = {"MonoDepth2 baseline": "monodepth2-baseline", "SC-Depth baseline": "scdepth-baseline"}
ROW_NAMES = {"+ PPnet (ground truth)": "ground_truth", "+ PPnet (paired)": "paired", "+ PPnet (unpaired)": "unpaired",
             "+ constant-velocity hint [addition]": "cv_hint", "w/o pose centralization": "no_centralization",
             "w/o scale augmentation": "no_scale_aug", "w/o uncertainty": "no_uncertainty",
             "w/o threshold": "no_threshold", "w/o PPnet (ground-truth labels)": "no_ppnet", "w/o MLRA": "no_mlra"}


def read_study(path: Path) -> tuple[dict, dict]:
    """``(seed_ates, records)`` of the seed study's table: ``{row: {seed: {seq: ATE}}}`` and the fine-tune
    records' label / prediction ratios ``{row: {"seeds": {seed: {"label_diagnostics": ...}}}}``."""
    text = path.read_text(encoding="utf-8")
    start = text.index("## The seed study")
    section = text[start:text.index("\n## ", start + 5)]
    seed_ates: dict = {}
    records: dict = {}
    system = None
    for n, line in enumerate(section.splitlines()):
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if not line.startswith("| ") or (cells[0] not in BASELINES and cells[0] not in ROW_NAMES):
            continue
        if cells[0] in BASELINES:
            key = BASELINES[cells[0]]
            system = key.split("-")[0]
        elif system is None:
            raise SystemExit(f"{path}: a row before its system's baseline: {line[:60]}")
        else:
            key = f"{system}-{ROW_NAMES[cells[0]]}"
        pairs = re.findall(r"([\d.]+) / ([\d.]+)", cells[1])
        if not pairs:
            raise SystemExit(f"{path}: no 'ATE 09 / 10' pairs in the row of {key}")
        seed_ates[key] = {str(i): {"09": float(a), "10": float(b)} for i, (a, b) in enumerate(pairs)}
        ratios = re.findall(r"\d+\.\d+", cells[7]) if len(cells) > 7 else []
        if ratios:
            records[key] = {"seeds": {str(i): {"label_diagnostics": {"labelled": {"label_to_pred_t": float(r)}}}
                                      for i, r in enumerate(ratios)}}
    return seed_ates, records


def seed_table(rows: list[str], roles: dict, seed_ates: dict, records: dict) -> str:
    """Markdown: each row's ATE 09 / 10 per seed, the summed ATE's mean +- sample std over the seeds, and the
    fine-tune records' labelled share and label / prediction error ratio per seed."""
    import statistics

    out = ["| row | ATE 09 / 10 (m) per seed | summed: mean +- std | labelled | label / pred. | SSM-VO t_rel |",
           "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        seeds = sorted(seed_ates[r], key=lambda x: (len(x), x))
        ates = [seed_ates[r][sd] for sd in seeds]
        cells = ", ".join(f"{a.get('09', float('nan')):.1f} / {a.get('10', float('nan')):.1f}" for a in ates)
        sums = [a["09"] + a["10"] for a in ates if a.get("09") is not None and a.get("10") is not None]
        spread = f"{statistics.mean(sums):.1f} +- {statistics.stdev(sums):.1f}" if len(sums) > 1 else ""
        rec = (records.get(r) or {}).get("seeds") or {}
        lab, ratio, trel = [], [], []
        for sd in seeds:
            d = (rec.get(sd) or {}).get("label_diagnostics") or {}
            if (rec.get(sd) or {}).get("labelled_share"):
                lab.append(f"{100 * rec[sd]['labelled_share']:.0f}")
            if (d.get("labelled") or {}).get("label_to_pred_t") is not None:
                ratio.append(f"{d['labelled']['label_to_pred_t']:.2f}")
            if (d.get("labelled") or {}).get("pred_t_rel") is not None:
                trel.append(f"{100 * d['labelled']['pred_t_rel']:.0f}")
        out.append(f"| {r} | {cells} | {spread} | {', '.join(lab) + ' %' if lab else ''} | {', '.join(ratio)} | "
                   f"{', '.join(trel) + ' %' if trel else ''} |")
    return "\n".join(out)


def seeds_needed(sd: float, target: float, limit: int = 1000) -> int | None:
    from scipy.stats import t

    for n in range(2, limit):
        if t.ppf(0.975, n - 1) * sd / math.sqrt(n) <= target:
            return n
    return None


def correlations(points: list[dict]) -> dict:
    from scipy.stats import pearsonr, spearmanr

    out = {}
    for system in sorted({p["system"] for p in points}):
        pts = [p for p in points if p["system"] == system]
        x, y = [p["ratio"] for p in pts], [p["change"] for p in pts]
        xw, yw = [], []
        for seed in sorted({p["seed"] for p in pts}):
            sel = [p for p in pts if p["seed"] == seed]
            mx, my = sum(p["ratio"] for p in sel) / len(sel), sum(p["change"] for p in sel) / len(sel)
            xw += [p["ratio"] - mx for p in sel]
            yw += [p["change"] - my for p in sel]
        better = [p["change"] for p in pts if p["ratio"] < 1.0]
        worse = [p["change"] for p in pts if p["ratio"] >= 1.0]
        out[system] = {
            "points": len(pts), "ratio_range": [min(x), max(x)],
            "pearson": float(pearsonr(x, y)[0]), "spearman": float(spearmanr(x, y)[0]),
            "within_seed_pearson": float(pearsonr(xw, yw)[0]), "within_seed_spearman": float(spearmanr(xw, yw)[0]),
            "labels_better": {"n": len(better), "mean_change_pct": sum(better) / len(better) if better else None},
            "labels_not_better": {"n": len(worse), "mean_change_pct": sum(worse) / len(worse) if worse else None}}
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--doc", default=str(REPO / "docs" / "performance.md"))
    ap.add_argument("--figures", default=None, help="folder to write the forest plot and the gain scatter into")
    ap.add_argument("--target", type=float, default=10.0, help="95 %% half-width asked, percentage points")
    ap.add_argument("--project", default=None,
                    help="read a finished run's records instead (its params.yaml, metrics/eval and metrics/finetune: "
                         "the files the figures stage reads), e.g. a copy kept by pipeline_profile.py --keep")
    ap.add_argument("--title", default="The 3-seed, 20-step study", help="the figures' title prefix")
    args = ap.parse_args()

    from motionhint.reporting.tables import (forest_panels, gain_points, load_finetune_records, load_seed_ates,
                                             record_roles, verdict_markdown, verdict_record)
    from motionhint.reporting.verdict import SUM, comparisons, row_roles

    if args.project:
        proj = Path(args.project)
        params = yaml.safe_load((proj / "params.yaml").read_text(encoding="utf-8"))
        rows = list(dict.fromkeys(r for t in params["report"]["tables"].values() for r in t))
        records = load_finetune_records(proj / params["report"]["finetune_metrics_dir"], rows)
        roles = record_roles(records, proj / params["report"]["finetune_metrics_dir"])
        rows = [r for r in rows if r in roles]
        seed_ates = load_seed_ates(proj / params["report"]["metrics_dir"], rows)
        rows = [r for r in rows if r in seed_ates]          # a row not evaluated yet (a run cut short) is left out
        source = str(proj)
        print(seed_table(rows, roles, seed_ates, records))
    else:
        params = yaml.safe_load((REPO / "params.yaml").read_text(encoding="utf-8"))
        roles = row_roles(params["ablations"])
        seed_ates, records = read_study(Path(args.doc))
        rows = list(dict.fromkeys(r for t in params["report"]["tables"].values() for r in t))
        source = (str(Path(args.doc).relative_to(REPO)) if Path(args.doc).resolve().is_relative_to(REPO)
                  else args.doc)
    comps = comparisons(rows, roles, seed_ates, ["09", "10"])
    order = {"monodepth2": 0, "scdepth": 1}
    comps.sort(key=lambda c: (roles[c[SUM].reference].kind != "baseline", order.get(roles[c[SUM].row].system, 2)))
    print(verdict_markdown(comps, ["09", "10"]))
    points = gain_points(comps, roles, records)
    if args.figures:
        from motionhint.plots import forest_figure, gain_scatter_figure, save_figure

        out = Path(args.figures)
        stem = "seed_study" if not args.project else "study"
        save_figure(forest_figure(forest_panels(comps, roles), f"{args.title}: paired change of the "
                                  "summed ATE (09 + 10), mean and 95 % Student-t interval"),
                    out / f"{stem}_forest.png", dpi=100)
        save_figure(gain_scatter_figure(points, f"{args.title}: gain against label accuracy"),
                    out / f"{stem}_gain.png", dpi=100)
    need = {}
    for c in comps:
        s = c[SUM]
        if roles[s.reference].kind == "baseline" and s.row.startswith("monodepth2-") and s.interval.sd is not None:
            need[s.row] = {"sd_pct": s.interval.sd, "half_width_pct": s.interval.half,
                           "seeds_for_target": seeds_needed(s.interval.sd, args.target)}
    print(json.dumps({"bench": "seed_study_verdict", "source": source,
                      "target_half_width_pct": args.target, "seeds_needed": need,
                      "gain_vs_label_ratio": correlations(points),
                      "verdict": verdict_record(comps, ["09", "10"])}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
