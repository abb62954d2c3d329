"""What the evaluate stage records of one model: pure functions, no I/O (the files: motionhint.evaluation.files).

- :func:`model_record`: ``metrics/eval/<name>.json`` from the per-sequence summaries (``sequences``, ``mean`` with
  the depth mean where every sequence has depth, ``pooled``); :func:`with_seeds` adds ``seeds`` / ``over_seeds``.
- :func:`trajectory_csv`, :func:`segment_errors_csv`: the text of the plots' CSV files (``dvc plots``).
- :func:`depth_summary`: the depth metrics of one sequence from its predicted and ground-truth depth images.
- :func:`logged_metrics`: the nested metrics sent to MLflow; :func:`sequence_line`: the line printed per sequence.
"""

from __future__ import annotations

import io
from typing import Any, Iterable

import numpy as np

from motionhint.errors import MotionHintError

# the per-sequence figures a record keeps (the summary has per_length too, which only MLflow gets)
SEQUENCE_KEYS = ("t_err_pct", "r_err_deg_per_100m", "ate_m", "rpe_m", "rpe_deg", "n_segments", "n_frames",
                 "n_frames_gt", "scale")
DEPTH_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def fmt_num(v: Any) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def csv_text(rows: list[list[Any]], header: list[str]) -> str:
    """Comma-separated rows under ``header``; floats with 6 decimals, strings and integers as they are."""
    buf = io.StringIO()
    buf.write(",".join(header) + "\n")
    for r in rows:
        buf.write(",".join(v if isinstance(v, str) else (f"{v:.6f}" if isinstance(v, float) else str(v))
                           for v in r) + "\n")
    return buf.getvalue()


def trajectory_csv(result: Any) -> str:
    """``source,frame,x,z`` rows of the aligned ground truth (``gt``), then the prediction (``pred``)."""
    rows: list[list[Any]] = []
    for source, poses in (("gt", result.gt), ("pred", result.pred)):
        for f, T in zip(result.frames.tolist(), poses):
            rows.append([source, int(f), float(T[0, 3]), float(T[2, 3])])
    return csv_text(rows, ["source", "frame", "x", "z"])


def segment_errors_csv(per_sequence: dict[str, dict[str, Any]]) -> str:
    """``length,t_err_pct,r_err_deg_per_100m,n_segments,sequence`` for every length that has segments."""
    rows: list[list[Any]] = []
    for seq, summary in per_sequence.items():
        for key, v in summary["per_length"].items():
            if v["n_segments"]:
                rows.append([key, v["t_err_pct"], v["r_err_deg_per_100m"], v["n_segments"], seq])
    return csv_text(rows, ["length", "t_err_pct", "r_err_deg_per_100m", "n_segments", "sequence"])


def depth_summary(images: Iterable[tuple[int, np.ndarray, np.ndarray | None]], depth_cfg: Any) -> dict[str, Any] | None:
    """Depth metrics over ``(frame, predicted depth, ground-truth depth or None)`` of one sequence (predictions
    resized bilinearly to the ground truth), or None when no frame has ground truth. A bad frame raises a
    MotionHintError ``frame <f>: <reason>``."""
    from motionhint.evaluation.depth import aggregate_depth_metrics, depth_image_metrics, resize_depth

    rows = []
    for f, pred, gt in images:
        if gt is None:
            continue
        p = resize_depth(pred.astype(np.float32), gt.shape)
        try:
            r = depth_image_metrics(p, gt, depth_cfg.min_depth, depth_cfg.max_depth, depth_cfg.median_scaling)
        except MotionHintError as e:
            raise MotionHintError(f"frame {f}: {e.reason}") from None
        if r is not None:
            rows.append(r)
    if not rows:
        return None
    return aggregate_depth_metrics(rows)


def model_record(name: str, model_dir: str, align: str, summaries: dict[str, dict[str, Any]],
                 results: list[Any]) -> dict[str, Any]:
    """One model's ``metrics/eval/<name>.json`` from its sequences' summaries and odometry results."""
    from motionhint.evaluation.odometry import mean_of_sequences, pooled_summary

    record: dict[str, Any] = {
        "name": name,
        "model_dir": model_dir,
        "align": align,
        "sequences": {s: {k: v[k] for k in SEQUENCE_KEYS} | ({"depth": v["depth"]} if "depth" in v else {})
                      for s, v in summaries.items()},
        "mean": mean_of_sequences(list(summaries.values())),
    }
    if all("depth" in v for v in summaries.values()):
        record["mean"]["depth"] = {k: float(np.mean([v["depth"][k] for v in summaries.values()])) for k in DEPTH_KEYS}
    pooled = pooled_summary(results)
    record["pooled"] = {k: pooled[k] for k in ("t_err_pct", "r_err_deg_per_100m", "n_segments")}
    return record


def with_seeds(record: dict[str, Any], first_seed: int, others: dict[int, Any]) -> dict[str, Any]:
    """The first seed's record with ``seeds`` and ``over_seeds`` beside it."""
    from motionhint.seeds import over_seeds

    every = {int(first_seed): record, **{int(s): r for s, r in others.items()}}
    return {**record, "seeds": {str(s): {k: r[k] for k in ("sequences", "mean", "pooled")} for s, r in every.items()},
            "over_seeds": over_seeds(every)}


def logged_metrics(summaries: dict[str, dict[str, Any]], record: dict[str, Any]) -> dict[str, Any]:
    """The metrics of one evaluation for MLflow: every sequence's figures with their per-length errors and depth,
    the mean and the pooled figures."""
    flat: dict[str, Any] = {}
    for seq, s in summaries.items():
        flat[seq] = {k: s[k] for k in SEQUENCE_KEYS} | {"per_length": s["per_length"]}
        if "depth" in s:
            flat[seq]["depth"] = s["depth"]
    flat["mean"] = record["mean"]
    flat["pooled"] = record["pooled"]
    return flat


def trajectory_title(name: str, seq: str, align: str, s: dict[str, Any]) -> str:
    return (f"{name}, sequence {seq} ({align}): t_err {fmt_num(s['t_err_pct'])} %, "
            f"r_err {fmt_num(s['r_err_deg_per_100m'])} deg/100 m, ATE {fmt_num(s['ate_m'])} m")


def sequence_line(name: str, seq: str, s: dict[str, Any]) -> str:
    return (f"{name} {seq}: t_err {fmt_num(s['t_err_pct'])} %  r_err {fmt_num(s['r_err_deg_per_100m'])} deg/100m  "
            f"ATE {fmt_num(s['ate_m'])} m  RPE {fmt_num(s['rpe_m'])} m / {fmt_num(s['rpe_deg'])} deg  "
            f"({s['n_segments']} segments, {s['n_frames']} of {s['n_frames_gt']} frames)"
            + (f"  depth abs_rel {s['depth']['abs_rel']:.4f}" if "depth" in s else ""))
