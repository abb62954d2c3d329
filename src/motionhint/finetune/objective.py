"""The fine-tuning objective: :class:`MotionHint`, the loss hook and step callback for the shared trainer."""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from motionhint.finetune.diagnostics import LabelDiagnostics
from motionhint.finetune.mlra import MLRA
from motionhint.finetune.options import AblationConfig
from motionhint.finetune.pose_manager import PoseManager
from motionhint.finetune.pseudo_labels import (CV_CONFIDENCE, combine_sources, confidence_from_uncertainty,
                                              constant_velocity_labels, ground_truth_labels, gt_target_in_centre,
                                              label_gate, pair_errors, pair_errors_authors)
from motionhint.finetune.vectors import MIRROR, WINDOW, as_numpy

__all__ = ["MotionHint", "LOG_KEYS"]

# per-step logs: the two losses, their weighted values and weights, the share of samples with a motion loss
# (at least one of their two pairs labelled), the share and count of labelled pairs, the pairs with a valid
# 20-frame window, their mean confidence, and the motion term's share of the weighted total
LOG_KEYS = ("loss_origin", "loss_motion", "weighted_origin", "weighted_motion", "w_origin", "w_motion",
            "labelled_share", "labelled_pair_share", "labelled_pairs", "valid_pairs", "mean_confidence",
            "motion_loss_share")


class MotionHint:
    """MotionHint's fine-tuning objective for :func:`motionhint.ssmvo.trainer.train`.

    ``loss_hook(batch, output, step)`` returns ``w1 * L_origin + w2 * L_motion`` and its parts;
    ``step_callback(batch, output, step)`` writes the batch's predictions into the Pose Manager. The object is
    also the trainer's ``extra_state`` (Pose Manager, MLRA and the per-step history survive a resume).

    ``ppnet``: the frozen PPnet (labels from ``label_source="ppnet"``), run in eval mode without gradients;
    ``centralize``: the reference frame that PPnet was trained with (``ppnet.json``; true = ``middle``, false
    = ``start``: the window's poses measured from the sequence start, chained by the Pose Manager from frame 1
    on; ``first``: from the window's first frame, see :mod:`motionhint.ppnet.windows`). ``gt_poses``:
    ``{sequence number: [N, 4, 4] ground-truth poses}`` for ``label_source="ground_truth"``, and for the label
    diagnostics of every motion row (sequences without ground truth are left out of them).
    With ``ablation.motion_loss`` off (the baseline) the hook returns ``output.loss`` unchanged and only logs.
    ``steps_per_epoch``: the trainer's steps per epoch, so that MLRA knows the epoch of a step (its lambda
    schedule); None = every step is in epoch 0.

    ``motion_convention``: ``project`` compares both pairs' labels and predictions as motions ``rel``;
    ``authors`` compares the pair t -> t+1 as the inverse motions (the pose network's matrices, as the authors'
    trainer does; the pair t-1 -> t is the same in both).

    ``unlabelled="keep"``: ``L_origin = output.loss`` over the whole batch and ``L_motion`` the batch mean of
    the per-sample motion losses (0 for unlabelled samples); MLRA counts every sample. ``"skip"``: both terms
    are means over the labelled samples only (``output.sample_losses``, the differentiable per-sample original
    loss, for a fully labelled batch as for a partly labelled one: the authors' ``get_total_loss`` averages the
    labelled samples' own losses, and MLRA's statistics then hold one kind of value; for MonoDepth2 the
    batch-pooled ``output.loss`` is the same mean, for SC-Depth's pooled masked means it is not) and MLRA counts
    only those; for a batch without
    any label the hook returns ``None``, so the shared trainer skips it altogether (no ``zero_grad``, no
    backward, no optimizer step: Adam's moments stay where they are), as the authors' script does; the Pose
    Manager still takes its predictions, and ``history["skipped"]`` / ``summary()["skipped_batches"]`` count it.
    """

    def __init__(self, ablation: AblationConfig, pose_manager: PoseManager | None, mlra: MLRA,
                 ppnet: Any = None, centralize: Any = True, gt_poses: Mapping[int, np.ndarray] | None = None,
                 side: int = 2, unlabelled: str = "keep", steps_per_epoch: int | None = None,
                 motion_convention: str = "project"):
        if unlabelled not in ("keep", "skip"):
            raise ValueError(f"MotionHint: unlabelled must be 'keep' or 'skip', got {unlabelled!r}")
        if motion_convention not in ("project", "authors"):
            raise ValueError(f"MotionHint: motion_convention must be 'project' or 'authors', got {motion_convention!r}")
        self.unlabelled = unlabelled
        self.motion_convention = motion_convention
        self.steps_per_epoch = None if steps_per_epoch is None else max(1, int(steps_per_epoch))
        self.ablation = ablation
        self.pm = pose_manager
        self.mlra = mlra
        self.ppnet = ppnet
        from motionhint.ppnet.labels import centralize_mode

        self.centralize = centralize_mode(centralize)
        self.side = int(side)
        self.gt = {int(k): np.asarray(v, dtype=np.float64) for k, v in (gt_poses or {}).items()}
        if ablation.motion_loss:
            if pose_manager is None:
                raise ValueError("MotionHint: the motion loss needs a Pose Manager")
            if ablation.label_source == "ppnet" and ppnet is None:
                raise ValueError("MotionHint: label_source 'ppnet' needs a PPnet model")
            if ablation.label_source == "ground_truth":
                missing = [k for (k, _side) in pose_manager.keys() if k not in self.gt]
                if missing:
                    raise ValueError(f"MotionHint: no ground truth for sequences {missing}")
        if ppnet is not None:
            ppnet.eval()
            for p in ppnet.parameters():
                p.requires_grad_(False)
        self.history: dict[str, list[Any]] = {"step": [], "skipped": [], **{k: [] for k in LOG_KEYS}}
        # label-vs-prediction errors against the ground truth, where the training sequences have it
        self.diagnostics = LabelDiagnostics(self.gt) if ablation.motion_loss else None
        self._pending: tuple[np.ndarray, ...] | None = None
        # tensors of the latest collectives stay referenced (see the trainer: gloo threads and the GIL)
        import collections

        self._keep: collections.deque = collections.deque(maxlen=16)

    # -- labels ----------------------------------------------------------------------------------------------------
    def labels(self, seqs: np.ndarray, targets: np.ndarray,
               sides: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(label[B, 6], confidence[B], valid[B])`` for the motions ``target-1 -> target`` (unflipped frame).

        ``sides``: each row's camera (its Pose Manager store is ``(sequence, side)``); None: ``self.side``.
        Invalid rows have a zero label and confidence 0.
        """
        import torch

        assert self.pm is not None
        sides = self.side if sides is None else sides
        rel, valid = self.pm.windows(seqs, targets, side=sides)
        origin = None
        if self.ablation.label_source == "ppnet" and self.centralize == "start":
            # "w/o pose centralization": the window's poses measured from the sequence start, chained by the
            # Pose Manager from frame 1 on (the window's first frame is T - 20)
            origin, known = self.pm.start_poses(seqs, np.asarray(targets) - WINDOW, side=sides)
            valid = valid & known
        b = len(targets)
        label = np.zeros((b, 6), dtype=np.float32)
        conf = np.zeros(b, dtype=np.float32)
        if not valid.any():
            return label, conf, valid
        idx = np.flatnonzero(valid)
        if self.ablation.label_source == "ppnet":
            from motionhint.ppnet.labels import pseudo_label

            p = next(self.ppnet.parameters())
            with torch.no_grad():
                lab, u = pseudo_label(self.ppnet, torch.from_numpy(rel[idx]).to(p.device, p.dtype),
                                      centralize=self.centralize,
                                      origin=None if origin is None else torch.from_numpy(origin[idx]))
                c = confidence_from_uncertainty(u, self.ablation.use_uncertainty)
            label[idx] = lab.float().cpu().numpy()
            conf[idx] = c.float().cpu().numpy()
        elif self.ablation.label_source == "constant_velocity":
            label[idx] = constant_velocity_labels(rel[idx]).astype(np.float32)
            conf[idx] = CV_CONFIDENCE
        else:
            tgt = np.stack([gt_target_in_centre(self.gt[int(s)], [int(t)])[0]
                            for s, t in zip(seqs[idx], targets[idx])])
            label[idx] = ground_truth_labels(rel[idx], tgt).astype(np.float32)
            conf[idx] = 1.0
        return label, conf, valid

    # -- the trainer's hooks -----------------------------------------------------------------------------------------
    def loss_hook(self, batch: Mapping[str, Any], output: Any, step: int) -> tuple[Any, dict[str, float]]:
        import torch

        origin = output.loss
        b = int(output.rel_prev.shape[0])
        nan = float("nan")
        if not self.ablation.motion_loss:
            logs = {"loss_origin": float(origin.detach()), "loss_motion": 0.0,
                    "weighted_origin": float(origin.detach()), "weighted_motion": 0.0, "w_origin": 1.0,
                    "w_motion": 0.0, "labelled_share": 0.0, "labelled_pair_share": 0.0, "labelled_pairs": 0.0,
                    "valid_pairs": 0.0,
                    "mean_confidence": nan, "motion_loss_share": 0.0}
            self._record(step, logs)
            return origin, logs

        seqs = as_numpy(batch["sequence"], np.int64).reshape(-1)
        frames = as_numpy(batch["frame"], np.int64).reshape(-1)
        flips = as_numpy(batch["flip"], bool).reshape(-1) if "flip" in batch else np.zeros(b, bool)
        sides = (as_numpy(batch["side"], np.int64).reshape(-1) if "side" in batch
                 else np.full(b, self.side, dtype=np.int64))
        # both pairs of every sample in one PPnet call: targets f (pair f-1 -> f) and f + 1 (pair f -> f+1)
        label, conf, valid = self.labels(np.concatenate([seqs, seqs]), np.concatenate([frames, frames + 1]),
                                         np.concatenate([sides, sides]))
        label = np.where(np.concatenate([flips, flips])[:, None], label * MIRROR, label)
        # the gate is decided on the CPU; one transfer carries labels, confidences and gates to the device
        gate = label_gate(torch.from_numpy(conf), torch.from_numpy(valid), self.ablation.threshold,
                          self.ablation.use_threshold).numpy()
        self._pending = (seqs, frames, flips, label, valid, gate)     # for the diagnostics in step_callback
        pred = output.rel_prev
        packed = torch.from_numpy(np.concatenate([label, conf[:, None], gate[:, None]], 1).astype(np.float32))
        packed = packed.to(device=pred.device, dtype=pred.dtype)
        label_t, conf_t, gate_t = packed[:, :6], packed[:, 6], packed[:, 7] > 0.5
        err_prev = pair_errors(label_t[:b], output.rel_prev, conf_t[:b], gate_t[:b])
        # the pair t -> t+1: as motions (project) or as the pose network's matrices rel^-1 (the authors')
        next_errors = pair_errors_authors if self.motion_convention == "authors" else pair_errors
        err_next = next_errors(label_t[b:], output.rel_next, conf_t[b:], gate_t[b:])
        per_sample = combine_sources(err_prev, err_next, output.source_weights)
        has_label = gate[:b] | gate[b:]
        n_lab = int(has_label.sum())
        world = _world_size()
        if world > 1:
            return self._loss_distributed(output, origin, per_sample, has_label, gate, valid, conf, step, world)
        if self.unlabelled == "skip" and n_lab == 0:
            # no sample of the batch has a label: the trainer skips the batch (no optimizer step), as the
            # authors' script does; the Pose Manager still takes its predictions (step_callback)
            lo = float(origin.detach())
            logs = {"loss_origin": lo, "loss_motion": 0.0, "weighted_origin": 0.0, "weighted_motion": 0.0,
                    "w_origin": float(self.mlra.weights[0]), "w_motion": float(self.mlra.weights[1]),
                    "labelled_share": 0.0, "labelled_pair_share": 0.0, "labelled_pairs": 0.0,
                    "valid_pairs": float(valid.sum()),
                    "mean_confidence": float(conf[valid].mean()) if valid.any() else nan, "motion_loss_share": 0.0}
            self._record(step, logs, skipped=True)
            return None, logs
        if self.unlabelled == "keep":
            motion = per_sample.mean()
            counted = [b, n_lab]
        else:
            sample_losses = getattr(output, "sample_losses", None)
            if sample_losses is None:
                raise ValueError("MotionHint: unlabelled 'skip' needs SystemOutput.sample_losses")
            keep = torch.from_numpy(has_label).to(device=per_sample.device, dtype=per_sample.dtype)
            denom = float(max(n_lab, 1))
            origin = (sample_losses * keep).sum() / denom
            motion = (per_sample * keep).sum() / denom
            counted = [n_lab, n_lab]
        w = self.mlra.weights
        total = float(w[0]) * origin + float(w[1]) * motion

        lo, lm = (float(v) for v in torch.stack([origin.detach(), motion.detach()]).cpu())
        wo, wm = float(w[0]) * lo, float(w[1]) * lm
        logs = {"loss_origin": lo, "loss_motion": lm, "weighted_origin": wo, "weighted_motion": wm,
                "w_origin": float(w[0]), "w_motion": float(w[1]), "labelled_share": n_lab / b,
                "labelled_pair_share": float(gate.sum()) / (2 * b),
                "labelled_pairs": float(gate.sum()), "valid_pairs": float(valid.sum()),
                "mean_confidence": float(conf[valid].mean()) if valid.any() else nan,
                "motion_loss_share": wm / (wo + wm) if (wo + wm) > 0 else 0.0}
        self._record(step, logs)
        if self.ablation.mlra and counted[0] > 0:
            # MLRA sees the motion loss per labelled sample: the zeros of unlabelled ones would lower its mean and
            # inflate its weight in proportion (rare labels, a photometric weight near zero)
            epoch = step // self.steps_per_epoch if self.steps_per_epoch else 0
            self.mlra.observe([lo, lm * counted[0] / n_lab if n_lab else 0.0], counted, epoch=epoch)
        return total, logs

    def _loss_distributed(self, output: Any, origin: Any, per_sample: Any, has_label: np.ndarray, gate: np.ndarray,
                          valid: np.ndarray, conf: np.ndarray, step: int, world: int) -> tuple[Any, dict[str, float]]:
        """The objective of one rank's slice of a global batch under DDP (see the class notes).

        One all-reduce carries the sums and counts of the slice's losses: every rank's MLRA then observes the
        global batch's means (so the weights stay identical), and with ``skip`` the slice's terms are scaled so
        that DDP's average of the ranks' gradients is the gradient of the means over the global batch's
        labelled samples. A global batch without any label is skipped on every rank (the hook returns None).
        """
        import torch
        import torch.distributed as dist

        b = int(per_sample.shape[0])
        n_lab = int(has_label.sum())
        keep = torch.from_numpy(has_label).to(device=per_sample.device, dtype=per_sample.dtype)
        if self.unlabelled == "skip":
            sample_losses = getattr(output, "sample_losses", None)
            if sample_losses is None:
                raise ValueError("MotionHint: unlabelled 'skip' needs SystemOutput.sample_losses")
            sum_o, c0 = (sample_losses * keep).sum(), n_lab
        else:
            sum_o, c0 = origin * b, b
        sum_m = (per_sample * keep).sum()
        stats = torch.tensor([float(sum_o.detach()), float(sum_m.detach()), float(c0), float(n_lab)],
                             dtype=torch.float64)
        self._keep.append(stats)
        dist.all_reduce(stats)
        s_o, s_m, c_o, n_glob = (float(v) for v in stats)
        w = self.mlra.weights
        if self.unlabelled == "skip":
            if n_glob == 0:
                logs = self._logs(float(origin.detach()), 0.0, 0.0, 0.0, w, 0, b, gate, valid, conf)
                self._record(step, logs, skipped=True)
                return None, logs
            origin_t, motion_t = sum_o * (world / n_glob), sum_m * (world / n_glob)
        else:
            origin_t, motion_t = origin, per_sample.mean()
        total = float(w[0]) * origin_t + float(w[1]) * motion_t
        lo = float(sum_o.detach()) / max(c0, 1)
        lm = float(sum_m.detach()) / max(n_lab if self.unlabelled == "skip" else b, 1)
        logs = self._logs(lo, lm, float(w[0]) * lo, float(w[1]) * lm, w, n_lab, b, gate, valid, conf)
        self._record(step, logs)
        if self.ablation.mlra and c_o > 0:
            epoch = step // self.steps_per_epoch if self.steps_per_epoch else 0
            self.mlra.observe([s_o / c_o, s_m / n_glob if n_glob else 0.0], [int(c_o), int(n_glob)], epoch=epoch)
        return total, logs

    @staticmethod
    def _logs(lo: float, lm: float, wo: float, wm: float, w: Any, n_lab: int, b: int, gate: np.ndarray,
              valid: np.ndarray, conf: np.ndarray) -> dict[str, float]:
        return {"loss_origin": lo, "loss_motion": lm, "weighted_origin": wo, "weighted_motion": wm,
                "w_origin": float(w[0]), "w_motion": float(w[1]), "labelled_share": n_lab / b,
                "labelled_pair_share": float(gate.sum()) / (2 * b),
                "labelled_pairs": float(gate.sum()), "valid_pairs": float(valid.sum()),
                "mean_confidence": float(conf[valid].mean()) if valid.any() else float("nan"),
                "motion_loss_share": wm / (wo + wm) if (wo + wm) > 0 else 0.0}

    def step_callback(self, batch: Mapping[str, Any], output: Any, step: int) -> None:
        if not self.ablation.motion_loss or self.pm is None:
            return
        import torch

        b = output.rel_prev.shape[0]
        flips = batch.get("flip")
        flips = torch.zeros(b) if flips is None else flips.detach().reshape(b).to(torch.float64).cpu()
        sides = batch.get("side")
        sides = (torch.full((b,), float(self.side), dtype=torch.float64) if sides is None
                 else torch.as_tensor(sides).detach().reshape(b).to(torch.float64).cpu())
        both = torch.cat([output.rel_prev.detach().double().cpu(), output.rel_next.detach().double().cpu(),
                          output.sample_loss.detach().reshape(b, 1).double().cpu(),
                          batch["sequence"].detach().reshape(b, 1).double().cpu(),
                          batch["frame"].detach().reshape(b, 1).double().cpu(), flips.reshape(b, 1),
                          sides.reshape(b, 1)], 1)
        local = both.numpy()[:, :12]        # this rank's predictions, for its label diagnostics
        world = _world_size()
        if world > 1:
            # every rank applies every rank's predictions, in rank order (= the order of the global batch), so
            # the Pose Managers stay identical and equal to one process's over the same global batches
            import torch.distributed as dist

            parts = [torch.empty_like(both) for _ in range(world)]
            self._keep.append(both)
            self._keep.extend(parts)
            dist.all_gather(parts, both)
            both = torch.cat(parts, 0)
        a = both.numpy()
        self.pm.update(a[:, 13].astype(np.int64), a[:, 14].astype(np.int64), a[:, :6], a[:, 6:12], a[:, 12],
                       a[:, 15] > 0.5, side=a[:, 16].astype(np.int64))
        self._diagnose(local)

    def _diagnose(self, pred: np.ndarray) -> None:
        """Add the last loss hook's pairs to the diagnostics, with this step's predictions ``[B, 12]``
        (``rel_prev | rel_next``, already on the CPU for the Pose Manager), both unmirrored."""
        pending, self._pending = self._pending, None
        if self.diagnostics is None or pending is None:
            return
        seqs, frames, flips, label, valid, gate = pending
        if len(frames) != len(pred):
            return
        fl = np.concatenate([flips, flips])[:, None]
        p = np.concatenate([pred[:, :6], pred[:, 6:12]])
        self.diagnostics.observe(np.concatenate([seqs, seqs]), np.concatenate([frames, frames + 1]),
                                 np.where(fl, label * MIRROR, label), np.where(fl, p * MIRROR, p), valid, gate)

    def _record(self, step: int, logs: Mapping[str, float], skipped: bool = False) -> None:
        self.history["step"].append(int(step))
        self.history.setdefault("skipped", []).append(bool(skipped))
        for k in LOG_KEYS:
            v = float(logs[k])
            self.history[k].append(v if math.isfinite(v) else None)

    # -- summaries ---------------------------------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        def mean(key: str) -> float | None:
            vals = [v for v in self.history[key] if v is not None]
            return float(np.mean(vals)) if vals else None

        return {"steps": len(self.history["step"]), "skipped_batches": int(sum(self.history.get("skipped", []))),
                "labelled_share": mean("labelled_share"),
                "labelled_pair_share": mean("labelled_pair_share"),
                "mean_confidence": mean("mean_confidence"), "loss_origin": mean("loss_origin"),
                "loss_motion": mean("loss_motion"), "motion_loss_share": mean("motion_loss_share"),
                "mlra_weights": [float(v) for v in self.mlra.weights], "mlra_updates": self.mlra.updates,
                "mlra_events": list(self.mlra.history),
                "pose_manager_filled": None if self.pm is None else self.pm.filled_fraction(),
                "label_diagnostics": None if self.diagnostics is None else self.diagnostics.summary()}

    # -- extra_state for the trainer's checkpoint --------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        import torch

        pm = {} if self.pm is None else {k: torch.from_numpy(v) for k, v in self.pm.state_dict().items()}
        return {"pose_manager": pm, "mlra": self.mlra.state_dict(),
                "history": {k: list(v) for k, v in self.history.items()},
                "diagnostics": None if self.diagnostics is None else self.diagnostics.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if self.pm is not None and state.get("pose_manager"):
            self.pm.load_state_dict({k: as_numpy(v) for k, v in state["pose_manager"].items()})
        self.mlra.load_state_dict(state["mlra"])
        self.history = {k: list(v) for k, v in state["history"].items()}
        if self.diagnostics is not None and state.get("diagnostics"):
            self.diagnostics.load_state_dict(state["diagnostics"])



def _world_size() -> int:
    """The number of processes of the running ``torch.distributed`` group (1 without one)."""
    try:
        import torch.distributed as dist
    except ImportError:  # pragma: no cover
        return 1
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1
