"""What the figures stage draws from and writes beside the figures: the rows of the trajectory comparison (Fig. 1),
the fine-tuning curves, the verdict page (reports/verdict.md) and the captions of reports/README.md.

Fig. 1 and the curves show, per system, the rows ``<system>-baseline`` and ``<system>-unpaired`` (MotionHint,
unpaired), the rows dvc.yaml declares as the stage's deps; the verdict covers every row of ``report.tables``
(:mod:`motionhint.reporting.verdict`, rendered by :func:`motionhint.reporting.tables.verdict_markdown`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from motionhint.errors import MotionHintError
from motionhint.reporting.tables import SYSTEM_NAMES

__all__ = ["FIG1_VARIANTS", "trajectory_rows", "training_curves", "verdict_page", "figure_captions"]

FIG1_VARIANTS = (("baseline", "baseline"), ("unpaired", "MotionHint (unpaired)"))


def trajectory_rows(ds: Any, models: Path, seqs: Sequence[str], align: str, root: str) -> list[dict[str, Any]]:
    """Fig. 1's rows: per system, the first test sequence's ground truth and each :data:`FIG1_VARIANTS` row's
    aligned positions and position errors (``models``: the fine-tuned models' folder)."""
    from motionhint.evaluation.odometry import evaluate_odometry
    from motionhint.trajectory import read_trajectory

    rows = []
    for system, label in SYSTEM_NAMES.items():
        for seq in seqs[:1]:
            gt = ds.ground_truth(seq)
            if gt is None:
                raise MotionHintError(f"no ground truth for sequence {seq}", Path(root) / "poses")
            row = {"name": f"{label}, sequence {seq}", "preds": {}, "errors": {}}
            for variant, vlabel in FIG1_VARIANTS:
                path = Path(models) / f"{system}-{variant}" / "trajectories" / f"{seq}.txt"
                res = evaluate_odometry(gt, read_trajectory(path, "kitti"), align=align)
                row["gt"] = res.gt[:, :3, 3]
                row["preds"][vlabel] = res.pred[:, :3, 3]
                row["errors"][vlabel] = np.linalg.norm(res.pred[:, :3, 3] - res.gt[:, :3, 3], axis=1)
            rows.append(row)
    return rows


def training_curves(models: Path) -> dict[str, Any]:
    """``{row: history.json}`` of the :data:`FIG1_VARIANTS` rows of every system that have one."""
    curves = {}
    for system in SYSTEM_NAMES:
        for variant, _ in FIG1_VARIANTS:
            hist = Path(models) / f"{system}-{variant}" / "history.json"
            if hist.exists():
                curves[hist.parent.name] = json.loads(hist.read_text())
    if not curves:
        raise MotionHintError("no fine-tuning history found", models)
    return curves


def verdict_page(profile: str, seqs: Sequence[str], align: str, pipeline: str, comps: Sequence[Any]) -> str:
    """The text of reports/verdict.md: what was compared, links to the figures and verdict.json, the table."""
    from motionhint.reporting.tables import verdict_markdown

    return "\n".join([
        "# The verdict over fine-tuning seeds", "",
        f"Profile '{profile}', test sequences {', '.join(seqs)}, alignment {align}, pipeline run "
        f"{pipeline}. Every row of the tables against the same seed's baseline, and every PPnet row "
        "against the same seed's constant-velocity hint row. Figures: "
        "[forest plot](figures/forest_paired_changes.png), "
        "[gain against label accuracy](figures/gain_vs_labels.png); every seed's numbers: "
        "[verdict.json](verdict.json).", "",
        verdict_markdown(comps, seqs, heading="##") or "No row has an evaluation to compare.\n"])


def figure_captions(ppnet_variants: Sequence[str]) -> dict[str, str]:
    """``{path under reports/: caption}`` of every figure reports/README.md lists."""
    figures = {
        "figures/fig1_trajectories.png": "Fig. 1: ground truth, baseline and MotionHint (unpaired), "
                                         "and their error-coloured paths, per system",
        "figures/training_curves.png": "fine-tuning curves of the baseline and MotionHint (unpaired) rows "
                                       "(losses, MLRA weight, share of samples with a motion loss)",
        "figures/forest_paired_changes.png": "the verdict over seeds: each row's mean paired change of the "
                                             "summed ATE with its 95 % interval (verdict.md, verdict.json)",
        "figures/gain_vs_labels.png": "every (row, seed) fine-tune's label / prediction error ratio against "
                                      "its paired ATE change",
        "figures/synthetic_preview.png": "the synthetic benchmark: frames, depth, all trajectories",
    }
    for v in sorted(ppnet_variants):
        figures[f"figures/ppnet_{v}.png"] = f"Fig. 4: PPnet ({v}) predictions coloured by uncertainty"
    return figures
