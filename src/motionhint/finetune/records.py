"""What a fine-tune row records (stage ``finetune@<ablation>``), pure: its metrics record, the record over seeds,
the lines it prints, and the key of its resume state.

The stage writes ``models/finetune/<ablation>/`` atomically: the native checkpoint (+ ``system.json``,
``train_history.json``), ``trajectories/NN.txt`` (KITTI, every frame) and ``depth/NN.npz``
(:func:`motionhint.finetune.files.write_predictions`), ``history.json`` (per-step curves, MLRA weights and events)
and ``summary.json``; and ``metrics/finetune/<ablation>.json`` (:func:`finetune_metrics`: the labelled share and
the label diagnostics of :class:`motionhint.finetune.diagnostics.LabelDiagnostics`, and ``row``: what the row is,
which the reports' paired verdicts read).

Seeds (``finetune.seeds``; null = the top-level seed): each seed is one fine-tune from the same pre-trained model,
with its own MLflow run (tag ``seed``). The first seed writes the single-seed layout; each further seed ``s``
writes the same files under ``seed-<s>/`` and ``seeds.json`` lists them (:mod:`motionhint.seeds`); the metrics file
is the first seed's record with ``seeds`` and ``over_seeds`` beside it (:func:`seeds_metrics`).

Resume state lives outside the DVC output, in ``models/.resume/finetune-<ablation>-<key>/`` (:func:`resume_key`);
an interrupted run (SIGTERM or SIGINT) resumes from it unless the library's source changed since
(:mod:`motionhint.ssmvo.resume`); the stage deletes the states of all seeds once every seed has finished.
"""

from __future__ import annotations

from typing import Any

from motionhint.config import params_hash, to_dict

__all__ = ["METRIC_KEYS", "ROW_KEYS", "finetune_metrics", "seeds_metrics", "summary_lines", "resume_key"]

# the summary's figures that metrics/finetune/<ablation>.json carries (DVC metrics; the rest is in summary.json)
METRIC_KEYS = ("global_step", "labelled_share", "labelled_pair_share", "mean_confidence", "loss_origin",
               "loss_motion", "motion_loss_share", "mlra_weights", "mlra_updates", "pose_manager_filled",
               "fill_seconds", "train_seconds", "skipped_batches")


# what the row is (the reports pair each row with its system's baseline and constant-velocity hint row by these)
ROW_KEYS = ("system", "ppnet", "motion_loss", "label_source")


def finetune_metrics(ablation: str, seed: int, summary: dict, row: dict | None = None) -> dict:
    """One fine-tune's metrics record: the labelled share and the label diagnostics beside the loss figures
    (the per-sequence scales of the diagnostics stay in summary.json), and ``row``: the row's :data:`ROW_KEYS`."""
    diag = summary.get("label_diagnostics")
    if diag:
        diag = {k: ({kk: vv for kk, vv in v.items() if kk != "sequences"} if isinstance(v, dict) else v)
                for k, v in diag.items()}
    out = {"ablation": ablation, "seed": seed, **{k: summary.get(k) for k in METRIC_KEYS},
           "label_diagnostics": diag}
    if row is not None:
        out["row"] = {k: row[k] for k in ROW_KEYS}
    return out


def seeds_metrics(records: dict[int, dict]) -> dict:
    """metrics/finetune/<ablation>.json: the first seed's record as it is (the single-seed file); with several
    seeds also ``seeds`` (each seed's record) and ``over_seeds`` (mean, std and count of every number)."""
    from motionhint.config import flatten
    from motionhint.seeds import seed_statistics

    first = next(iter(records.values()))
    if len(records) == 1:
        return first
    flat = {s: flatten({k: v for k, v in r.items() if k not in ("ablation", "seed", "row")})
            for s, r in records.items()}
    keys = [k for k, v in flatten(first).items() if k in flat[next(iter(flat))]
            and isinstance(v, (int, float)) and not isinstance(v, bool)]
    return {**first, "seeds": {str(s): r for s, r in records.items()},
            "over_seeds": {k: seed_statistics([f.get(k) for f in flat.values()]) for k in keys}}


def summary_lines(ablation: str, seed: int | None, s: dict) -> list[str]:
    """The lines the stage prints of one fine-tune's summary (``seed`` None: a single-seed row)."""
    name = f"finetune@{ablation}" + ("" if seed is None else f" (seed {seed})")
    share = s["labelled_share"]
    conf = s["mean_confidence"]
    lines = [f"{name}: {s['global_step']} steps, samples with a motion loss "
             f"{'-' if share is None else f'{share:.3f}'}, mean confidence "
             f"{'-' if conf is None else f'{conf:.3f}'}, MLRA weights "
             f"{', '.join(f'{w:.4g}' for w in s['mlra_weights'])} ({s['mlra_updates']} update(s)); "
             f"fill {s['fill_seconds']:.1f} s, training {s['train_seconds']:.1f} s"]
    lab = (s.get("label_diagnostics") or {}).get("labelled") or {}
    if lab.get("pairs"):
        lines.append(f"{name}: on {lab['pairs']} labelled pairs, after scale alignment: labels "
                     f"{lab['label_t_rmse_m']:.4g} m / {lab['label_r_rmse_deg']:.4g} deg, predictions "
                     f"{lab['pred_t_rmse_m']:.4g} m / {lab['pred_r_rmse_deg']:.4g} deg (RMSE against the "
                     "ground truth)")
    return lines


def resume_key(row: Any, settings: dict, dataset: Any, root: str, train_seqs: list[str], seed: int,
               pretrain_digest: str, device: Any) -> str:
    """The key of one seed's resume state: the row, the resolved fine-tune settings, the training data, the seed,
    the pre-trained model's files and the device type."""
    samples = [root, train_seqs]
    if dataset.split is not None or dataset.intrinsics_mode != "calib":   # the default keeps its key
        samples += [None if dataset.split is None else dataset.split.digest, dataset.intrinsics_mode]
    return params_hash({"row": to_dict(row), "finetune": settings, "dataset": samples,
                        "seed": seed, "pretrain": pretrain_digest, "device": device.type})
