"""Label diagnostics: the pseudo labels' error against the SSM-VO's own predictions, both against the
ground truth."""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from motionhint.finetune.vectors import as_numpy

__all__ = ["LabelDiagnostics", "ground_truth_steps", "rotation_errors_deg", "diagnostics_from_sums",
           "DIAG_FIELDS", "DIAG_SUBSETS"]

# streamed sums per (subset, sequence): pair count; dot products of the step translations p (prediction),
# l (label), g (ground truth); sum and sum of squares of the rotation errors of the prediction and the label (deg)
DIAG_FIELDS = ("n", "pp", "pg", "gg", "ll", "lg", "lp", "rp", "rp2", "rl", "rl2")
DIAG_SUBSETS = ("labelled", "valid")


def ground_truth_steps(gt_poses: Any, targets: Any) -> np.ndarray:
    """The true motions ``target-1 -> target``, ``se(inv(G_{T-1}) @ G_T)`` ``[B, 6]`` float64 (``gt_poses[N, 4,
    4]`` camera-to-world, the Pose Manager's convention)."""
    from motionhint import geometry

    G = as_numpy(gt_poses, np.float64)
    t = as_numpy(targets, np.int64).reshape(-1)
    if np.any(t < 1) or np.any(t >= len(G)):
        raise ValueError(f"ground_truth_steps: targets must be in [1, {len(G) - 1}]")
    return geometry.se3_to_vec(geometry.invert_se3(G[t - 1]) @ G[t])


def rotation_errors_deg(a: Any, b: Any) -> np.ndarray:
    """Geodesic angle in degrees between the rotations of 6-vectors ``a[B, 6]`` and ``b[B, 6]``,
    ``angle(R_a^T R_b)`` (scale-free)."""
    from motionhint import geometry

    Ra = geometry.axis_angle_to_matrix(as_numpy(a, np.float64)[:, 3:])
    Rb = geometry.axis_angle_to_matrix(as_numpy(b, np.float64)[:, 3:])
    return np.degrees(geometry.rotation_angle(np.swapaxes(Ra, -1, -2) @ Rb))


def diagnostics_from_sums(per_sequence: Mapping[int, np.ndarray]) -> dict[str, Any]:
    """The label-vs-prediction figures of one subset of pairs from its per-sequence sums (:data:`DIAG_FIELDS`).

    Scale alignment: the SSM-VO's steps are in its own scale, so each sequence ``q`` gets the least-squares
    scale of the *predicted* step translations onto the ground-truth ones, ``s_q = sum p.g / sum p.p`` over
    that sequence's pairs, and the same ``s_q`` is applied to the labels (they are meant to be in the
    prediction's scale: the motion loss compares them unscaled). Translation errors are root mean squares over
    all pairs: ``pred_t_rmse_m = sqrt(sum_q sum_i |s_q p_i - g_i|^2 / N)`` and ``label_t_rmse_m`` with ``l_i``
    in place of ``p_i``; ``label_t_rmse_own_scale_m`` fits the label's own scale instead (``sum l.g / sum l.l``:
    a label right in shape but wrong in scale, like the ground-truth row's metric labels, is small there only);
    ``*_t_rel`` divide by the root mean square true step. Rotation errors are the geodesic angles of
    ``R_x^T R_g`` (mean and root mean square, degrees; no scale). ``label_to_pred_t`` / ``label_to_pred_r`` are
    the label's RMSE over the prediction's: below 1 the label is more accurate than the prediction it pulls
    on. ``label_pred_t_rms`` is the unscaled RMS distance of label and prediction translations (what the motion
    loss sees, in the SSM-VO's units). The errors come from streamed sums (``|s p - g|^2 = s^2 p.p - 2 s p.g +
    g.g``), which resolve an error down to about ``1e-8`` times the step length.
    """
    keys = sorted(per_sequence)
    tot = np.zeros(len(DIAG_FIELDS))
    err_p = err_l = err_own = 0.0
    seqs: dict[str, Any] = {}
    f = {k: i for i, k in enumerate(DIAG_FIELDS)}
    for q in keys:
        v = np.asarray(per_sequence[q], dtype=np.float64)
        tot += v
        pp, pg, gg, ll, lg = v[f["pp"]], v[f["pg"]], v[f["gg"]], v[f["ll"]], v[f["lg"]]
        sc = pg / pp if pp > 0 else 0.0
        err_p += max(gg - 2.0 * sc * pg + sc * sc * pp, 0.0)
        err_l += max(gg - 2.0 * sc * lg + sc * sc * ll, 0.0)
        err_own += max(gg - (lg * lg / ll if ll > 0 else 0.0), 0.0)
        seqs[f"{q:02d}"] = {"pairs": int(v[f["n"]]), "scale": float(sc)}
    n = int(tot[f["n"]])
    if n == 0:
        return {"pairs": 0}

    def ratio(a: float, b: float) -> float | None:
        return a / b if b > 0 else None

    g_rms = math.sqrt(tot[f["gg"]] / n)
    p_t, l_t = math.sqrt(err_p / n), math.sqrt(err_l / n)
    p_r2, l_r2 = math.sqrt(tot[f["rp2"]] / n), math.sqrt(tot[f["rl2"]] / n)
    return {"pairs": n, "pred_t_rmse_m": p_t, "label_t_rmse_m": l_t,
            "label_t_rmse_own_scale_m": math.sqrt(err_own / n), "gt_step_rms_m": g_rms,
            "pred_t_rel": ratio(p_t, g_rms), "label_t_rel": ratio(l_t, g_rms),
            "pred_r_mean_deg": tot[f["rp"]] / n, "pred_r_rmse_deg": p_r2,
            "label_r_mean_deg": tot[f["rl"]] / n, "label_r_rmse_deg": l_r2,
            "label_to_pred_t": ratio(l_t, p_t), "label_to_pred_r": ratio(l_r2, p_r2),
            "label_pred_t_rms": math.sqrt(max(tot[f["ll"]] - 2.0 * tot[f["lp"]] + tot[f["pp"]], 0.0) / n),
            "sequences": seqs}


class LabelDiagnostics:
    """Streams, over a whole fine-tune, how accurate the pseudo labels are compared with the SSM-VO's own
    predictions of the same pairs, both against the ground truth (:func:`diagnostics_from_sums`).

    Two subsets of pairs: ``labelled`` (the pairs that got a motion loss) and ``valid`` (every pair with a full
    window, labelled or not: what the labels would be without the threshold). Each training step adds its
    pairs with the predictions the step made (before its update), so a pair seen in several steps counts
    every time. Pairs of a sequence without ground truth are counted in ``pairs_without_ground_truth`` only.
    Memory is constant (sums per sequence), and the state survives a resume.
    """

    def __init__(self, gt_poses: Mapping[int, np.ndarray] | None):
        # the true motions of every sequence, once: steps[q][T - 1] is the motion T-1 -> T
        self.steps = {int(k): ground_truth_steps(v, np.arange(1, len(v))) for k, v in (gt_poses or {}).items()
                      if len(v) > 1}
        self.sums: dict[str, dict[int, np.ndarray]] = {s: {} for s in DIAG_SUBSETS}
        self.without_gt = 0

    def add(self, subset: str, seqs: Any, label: Any, pred: Any, gt: Any) -> None:
        """Add pairs ``label[B, 6]``, ``pred[B, 6]``, ``gt[B, 6]`` (one frame convention) of sequences
        ``seqs[B]`` to ``subset``."""
        seqs = as_numpy(seqs, np.int64).reshape(-1)
        lab, prd, tru = (as_numpy(x, np.float64).reshape(-1, 6) for x in (label, pred, gt))
        if not (len(seqs) == len(lab) == len(prd) == len(tru)):
            raise ValueError("LabelDiagnostics.add: the arrays differ in length")
        if len(seqs) == 0:
            return
        rp, rl = rotation_errors_deg(prd, tru), rotation_errors_deg(lab, tru)
        p, l, g = prd[:, :3], lab[:, :3], tru[:, :3]
        dots = np.stack([np.ones(len(seqs)), (p * p).sum(1), (p * g).sum(1), (g * g).sum(1), (l * l).sum(1),
                         (l * g).sum(1), (l * p).sum(1), rp, rp * rp, rl, rl * rl], 1)
        store = self.sums[subset]
        for q in np.unique(seqs):
            acc = store.setdefault(int(q), np.zeros(len(DIAG_FIELDS)))
            acc += dots[seqs == q].sum(0)

    def observe(self, seqs: Any, targets: Any, label: Any, pred: Any, valid: Any, gate: Any) -> None:
        """One step's pairs: targets ``targets[B]`` of sequences ``seqs[B]``, labels and predictions in the
        unflipped frame, ``valid`` (full window) and ``gate`` (labelled) masks."""
        seqs = as_numpy(seqs, np.int64).reshape(-1)
        targets = as_numpy(targets, np.int64).reshape(-1)
        valid = as_numpy(valid, bool).reshape(-1)
        gate = as_numpy(gate, bool).reshape(-1) & valid
        has_gt = np.array([int(q) in self.steps and 1 <= t <= len(self.steps[int(q)])
                           for q, t in zip(seqs, targets)], dtype=bool)
        self.without_gt += int((valid & ~has_gt).sum())
        use = valid & has_gt
        if not use.any():
            return
        idx = np.flatnonzero(use)
        gt = np.stack([self.steps[int(seqs[i])][targets[i] - 1] for i in idx])
        lab = as_numpy(label, np.float64).reshape(-1, 6)[idx]
        prd = as_numpy(pred, np.float64).reshape(-1, 6)[idx]
        self.add("valid", seqs[idx], lab, prd, gt)
        g = gate[idx]
        self.add("labelled", seqs[idx][g], lab[g], prd[g], gt[g])

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {s: diagnostics_from_sums(self.sums[s]) for s in DIAG_SUBSETS}
        out.update(pairs_without_ground_truth=self.without_gt,
                   scale_alignment="per-sequence least-squares scale of the predicted step translations")
        return out

    def state_dict(self) -> dict[str, Any]:
        return {"sums": {s: {str(q): v.tolist() for q, v in self.sums[s].items()} for s in DIAG_SUBSETS},
                "without_gt": self.without_gt}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.sums = {s: {int(q): np.asarray(v, dtype=np.float64) for q, v in (state["sums"].get(s) or {}).items()}
                     for s in DIAG_SUBSETS}
        self.without_gt = int(state["without_gt"])
