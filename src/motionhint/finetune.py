"""MotionHint phase 3: the Pose Manager, pseudo labels, the motion loss and MLRA.

The fine-tuning loss is ``L = w1 * L_origin + w2 * L_motion`` (paper, "Combining Losses"). The Pose Manager,
the labels, the motion loss and MLRA are numerics without file I/O. :func:`run_finetune` puts them together with
the shared SSM-VO trainer on already-loaded objects; :func:`write_predictions`, :func:`ground_truth_poses` and
:func:`folder_digest` are the file edges that ``stages/finetune.py`` uses.

Conventions
-----------
* **Motions are compared in the project convention.** The Pose Manager stores ``rel_k = inv(G_{k-1}) @ G_k``
  as ``[t, axis-angle]`` 6-vectors (docs/architecture.md), PPnet consumes and produces that convention, and the
  systems report their predictions ``rel_prev`` (t-1 -> t) and ``rel_next`` (t -> t+1) in it, so the label and
  the prediction are compared without any conversion. The authors' MonoDepth2 code compares the pose network's
  own matrices ``M`` (``cam_T_cam``), i.e. ``inv(rel)`` for the +1 source and ``rel`` for the -1 source. The
  rotation part of the error is the same in both conventions (the axis-angle of an inverse is the negated
  vector); the translation parts differ only by the rotation of the translation (``-R^T t``), a second-order
  difference for the few-degree rotations between consecutive frames. One convention for both sources keeps
  the two errors comparable and the code free of per-system special cases.
* **Flipped samples** (``batch["flip"]``): a horizontally mirrored image pair sees the mirrored motion
  ``S rel S`` with ``S = diag(-1, 1, 1)``, whose 6-vector is ``[-tx, ty, tz, rx, -ry, -rz]`` (:func:`mirror`).
  There is one store per (sequence, camera side); a flipped sample's predictions are mirrored back before they
  are stored, and its pseudo labels (computed from the unflipped store) are mirrored into the flipped frame
  before they are compared with its predictions. Mirroring is an isometry of the 6-vectors, so the error is
  the same as comparing in the unflipped frame. (The authors' code stores flipped predictions unmirrored.)
* **Per-pixel combination.** In MonoDepth2 every pixel takes the motion error of the source frame that its
  minimum reprojection chose (identity-reprojection winners included: they too belong to one source), and the
  result is averaged over pixels and scales like the photometric loss. The motion error of a source is one
  number per sample, so that pixel average equals exactly ``sum_s share_s * err_s`` with ``share_s`` the
  fraction of pixels that chose source ``s`` -- the systems' ``source_weights``. SC-Depth has no per-pixel
  minimum: the photometric losses of both pairs (each warped both ways) are averaged over their valid pixels,
  so every valid pixel of a pair carries that pair's motion; the natural equivalent is to weight each pair's
  motion error by its share of the valid pixels, which is what SC-Depth's ``source_weights`` report.
* **Samples without a label** (no valid 20-frame window, or a confidence at or below the threshold) get no
  motion loss. ``finetune.unlabelled: keep`` keeps their original loss: ``L_origin`` is the system's batch loss
  and ``L_motion`` the batch mean of the per-sample motion losses (0 for the unlabelled ones), so every row
  differs from the baseline only by the motion term. ``skip`` follows the paper ("we skip this training
  sample") and the authors' script: both terms are means over the labelled samples only, and a batch without
  any labelled sample takes no optimizer step at all (counted as a skipped batch).
* **Window validity.** The label for target ``T`` needs the 19 motions of frames ``T-20 .. T-1`` (entries
  ``T-19 .. T-1``), all filled; entry 0 never exists (no motion into frame 0), so ``T >= 20``. The two pairs of
  a sample at frame ``f`` (targets ``f`` and ``f + 1``) are gated separately.
* **MLRA normalisation.** With ``mlra_normalise`` (the default profile) the weights are rescaled to sum to 1
  after each re-balancing (they start at ``(0.5, 0.5)``, so they stay a convex combination); the authors' code
  (the paper profile) leaves them as the rules give them. Only the ratio ``w2 / w1`` shapes an Adam update (Adam
  is invariant to a common scale of the loss, up to its epsilon), so the normalisation mainly fixes the scale in
  which the losses are logged. MLRA's period (``once``: one equalising update; ``periodic``: the authors'
  clipped lambda rule after it, lambda per epoch) counts the samples that have a motion loss with ``skip``
  (the authors' counter), every sample with ``keep``. MLRA's statistics are the mean losses over the last ``mlra_samples`` training samples, each loss
  averaged over the samples it exists for: with ``unlabelled: keep`` the motion loss over the labelled samples
  only (what the authors' ``skip`` training sees), so that rare labels do not get a weight inflated by the
  unlabelled samples' zeros (measured: 2.5 % labelled samples left the photometric loss a weight of 0.01).
* **Pose Manager fill.** ``forward`` (the authors'): a full forward pass of the pre-trained system over the
  un-augmented training set in eval mode, written with the same lower-loss rule as training. ``pose``: the
  pose network over every consecutive pair, stored with loss +inf (any training sample then replaces it).
* **PPnet runs on the CPU** whatever the training device: it is tiny, and the window chaining and LSTM would
  cost more in kernel launches on a GPU than in arithmetic on the CPU.
* **Multi-process training** (``torchrun``): every rank fills its own Pose Manager from the same pre-trained
  model, and after every step each rank applies every rank's predictions in rank order (one ``all_gather``),
  which is the order of the global batch, so the copies stay identical and equal to a single process's over
  the same global batches. One ``all_reduce`` per step gives every rank's MLRA the global batch's loss sums
  and counts; with ``skip`` the slices' terms are scaled so that DDP's gradient average is that of the global
  batch's labelled samples, and a global batch without any label is skipped everywhere. Batch-norm statistics
  are per rank (as in any DDP run without synchronised batch norm).
* **Label diagnostics** (:class:`LabelDiagnostics`): every step's labelled (and full-window) pairs are compared,
  label and prediction alike, with the true motion after a per-sequence least-squares scale fitted on the
  predictions; the sums stream over the whole fine-tune and land in the summary (``label_diagnostics``).
  Under ``torchrun`` each rank's diagnostics cover its own slice of the batches.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence

import numpy as np

from motionhint.config import require
from motionhint.errors import DatasetError, FormatError, ParamsError
from motionhint.seeds import SEEDS_FILE, read_seed_folders, seed_folder, write_seed_index  # noqa: F401

__all__ = [
    "AblationConfig", "FinetuneConfig", "TRAIN_DEFAULTS", "MIRROR", "mirror", "PoseManager", "WINDOW", "CENTRE",
    "centred_last_pose", "ground_truth_labels", "constant_velocity_labels", "CV_CONFIDENCE", "gt_target_in_centre",
    "confidence_from_uncertainty", "label_gate", "pair_errors", "combine_sources", "MLRA", "equalise_weights",
    "lambda_update", "lambda_at", "NO_PPNET",
    "normalise_weights", "MotionHint", "LOG_KEYS", "FinetuneResult", "run_finetune", "fill_pose_manager",
    "write_predictions", "ground_truth_poses", "folder_digest", "save_pose_manager", "load_pose_manager",
    "FillConfig", "FILL_FILE", "FILL_INFO", "make_fill", "fill_identity", "write_fill", "read_fill",
    "LabelDiagnostics", "ground_truth_steps", "rotation_errors_deg", "DIAG_FIELDS",
    "diagnostics_from_sums", "SEEDS_FILE", "seed_folder", "read_seed_folders", "write_seed_index",
]

WINDOW = 20          # poses PPnet sees
CENTRE = 10          # index of the centred frame in the window
MIRROR = np.array([-1.0, 1.0, 1.0, 1.0, -1.0, -1.0], dtype=np.float32)

PAPER_THRESHOLD_PAIRED = 0.85
PAPER_THRESHOLD = 0.825
CV_CONFIDENCE = 1.0  # the constant-velocity hint's fixed confidence: every full-window pair passes any threshold < 1
# ``ablations.<row>.ppnet`` of a row that loads no PPnet. dvc.yaml's finetune dep models/ppnet/${item.ppnet} is then
# models/ppnet/none, a git-tracked marker that no stage writes, so no PPnet's retraining reruns such a row
# (motionhint.ppnet.params reserves the name: no variant may be called so).
NO_PPNET = "none"


# --------------------------------------------------------------------------------------------------------------
# params
# --------------------------------------------------------------------------------------------------------------

@dataclass
class AblationConfig:
    """``ablations.<name>``: one fine-tuned row of Tables I-III.

    ``motion_loss: false`` is the baseline (continued training with the original loss only). ``use_uncertainty:
    false`` sets the confidence ``c = 1``; ``use_threshold: false`` keeps every label, still weighted by ``c``.
    ``label_source: ground_truth`` is the paper's "w/o PPnet" row: ``p_t^m`` in Eqn 3 is replaced by the
    ground-truth pose of the target in the centred frame (metric, so its scale disagrees with the SSM-VO's);
    there is no uncertainty then (``c = 1``). ``label_source: constant_velocity`` (a row beyond the paper) labels
    the motion ``T-1 -> T`` with the previous predicted motion ``T-2 -> T-1`` from the same Pose Manager
    (:func:`constant_velocity_labels`), at the fixed confidence :data:`CV_CONFIDENCE` = 1 on every pair with a
    full window, so it isolates what PPnet adds over the simplest motion model.
    ``mlra: false`` sums both losses (``w1 = w2 = 1``).
    ``threshold`` on the confidence: 0.825 for the ground-truth and unpaired setups, 0.85 for the paired one.
    ``ppnet``: the variant whose labels the row uses (the fine-tune's dvc.yaml dep ``models/ppnet/<ppnet>``), and
    :data:`NO_PPNET` exactly where it uses none (the baselines, ``label_source`` ground_truth or
    constant_velocity): a row that names a PPnet it does not load would rerun whenever that PPnet is retrained,
    and a row that loads one must depend on it, so either mismatch is an error.
    """

    system: Literal["monodepth2", "scdepth"]
    ppnet: str
    motion_loss: bool = True
    use_uncertainty: bool = True
    use_threshold: bool = True
    label_source: Literal["ppnet", "ground_truth", "constant_velocity"] = "ppnet"
    mlra: bool = True
    threshold: float = PAPER_THRESHOLD

    @property
    def uses_ppnet(self) -> bool:
        """Whether the fine-tune loads models/ppnet/<ppnet> (its labels come from PPnet)."""
        return self.motion_loss and self.label_source == "ppnet"

    def validate(self, where: str) -> None:
        require(bool(self.ppnet), f"{where}.ppnet", f"must name a PPnet variant, or '{NO_PPNET}'")
        if self.uses_ppnet:
            require(self.ppnet != NO_PPNET, f"{where}.ppnet",
                    f"'{NO_PPNET}', but the row's labels come from PPnet (label_source: ppnet): name the variant "
                    "it uses (ppnet.variants), whose output models/ppnet/<variant> is then its dvc.yaml dep")
        else:
            why = "motion_loss: false" if not self.motion_loss else f"label_source: {self.label_source}"
            require(self.ppnet == NO_PPNET, f"{where}.ppnet",
                    f"'{self.ppnet}', but the row loads no PPnet ({why}): set it to '{NO_PPNET}' (dvc.yaml's dep "
                    f"models/ppnet/{self.ppnet} would rerun the row whenever that PPnet is retrained, which cannot "
                    "change it)")
        require(0.0 <= self.threshold < 1.0, f"{where}.threshold", f"must be in [0, 1), got {self.threshold}")


# The trainer settings a fine-tune starts from; ``finetune.train`` overrides them key by key (the trainer's own
# defaults are those of pre-training).
TRAIN_DEFAULTS: dict[str, Any] = {"epochs": 1, "batch_size": 4, "lr": 1e-5, "lr_milestones": [], "num_workers": 0,
                                  "log_every": 1, "disp_image_every": 0}


@dataclass
class FinetuneConfig:
    """``finetune:`` shared by every row (same optimiser, length, learning rate and seed for all of them).

    ``train`` holds the shared trainer's settings, the keys of :class:`motionhint.ssmvo.trainer.TrainConfig`
    as in ``pretrain.common.train``, over the fine-tuning defaults :data:`TRAIN_DEFAULTS` (one short epoch,
    batch 4, lr 1e-5); the seed is the top-level ``seed``. ``baseline_train`` overrides ``train`` key by key
    for the baseline rows (``motion_loss: false``): the paper's baseline is the published model trained on
    for ~80 epochs at the fine-tuning rate (the authors, MotionHint issue 1), longer than the rows' 20. The embedded default is
    sized so that the 14 fine-tunes fit the ~34-minute pipeline on two CPU cores (see params.yaml); the paper
    profile sets the authors' values (lr 1e-7, batch 12, 20 epochs, x0.1 at epoch 15, MLRA after 1250
    samples).

    ``augment``: MonoDepth2's flips and colour jitter while fine-tuning; ``cache``: the dataset's frame cache
    (false, true, 'memory'). ``fill: forward`` fills the Pose Manager with a full forward pass of the
    pre-trained model over the training set, each prediction stored with its photometric loss (the authors'
    procedure); ``fill: pose`` runs only the pose network on consecutive frames and stores the motions with
    loss +inf (cheaper; any training sample then overwrites them). ``unlabelled``: what happens to a sample
    without a motion label: ``keep`` its original loss (rows then differ from the baseline only by the motion
    term) or ``skip`` it altogether (the paper: "If not, we skip this training sample"; the authors' script),
    see :class:`MotionHint`. The fill itself is the DVC stage ``fill@<system>`` (:class:`FillConfig` reads
    ``fill`` and ``predict_batch``), shared by the rows of a system.
    ``predict_batch``: batch size of the fill pass and of the test-sequence inference; ``depth_stride``: the
    test-sequence depth maps are written for every ``depth_stride``-th frame (``frames`` in the archive says
    which). The trajectories always cover every frame. ``mlra_*``: MLRA's period in training samples (with
    ``unlabelled: skip`` the labelled samples, as the authors count), ``once`` (the paper's text: one
    equalising update) or ``periodic`` (the authors' scripts: the lambda rule every period after the
    equalising first one), lambda in epoch ``e`` = ``max(mlra_lambda + mlra_lambda_slope * e, mlra_lambda_end)``
    (``mlra_lambda_end`` null: no floor), ``mlra_normalise`` (rescale the weights to sum 1 after each update;
    the authors do not), and the starting weights.
    ``seeds``: the seeds every row is fine-tuned with (null: the top-level ``seed`` alone); with several, the
    first seed's outputs keep the single-seed layout and each further seed gets a sub-folder (:func:`seed_folder`).
    """

    train: dict[str, Any] = field(default_factory=dict)
    baseline_train: dict[str, Any] = field(default_factory=dict)
    augment: bool = True
    cache: Any = "memory"
    fill: Literal["forward", "pose"] = "forward"
    unlabelled: Literal["keep", "skip"] = "keep"
    predict_batch: int = 8
    depth_stride: int = 1
    mlra_samples: int = 1250
    mlra_mode: Literal["once", "periodic"] = "once"
    mlra_lambda: float = 1.0
    mlra_lambda_slope: float = 0.0
    mlra_lambda_end: float | None = None
    mlra_normalise: bool = True
    mlra_initial: list[float] = field(default_factory=lambda: [0.5, 0.5])
    seeds: list[int] | None = None

    def validate(self, where: str) -> None:
        if self.seeds is not None:
            require(len(self.seeds) >= 1, f"{where}.seeds", "must list at least one seed (or be null)")
            require(len(set(self.seeds)) == len(self.seeds), f"{where}.seeds", f"seeds must differ, got {self.seeds}")
            require(all(s >= 0 for s in self.seeds), f"{where}.seeds", f"seeds must be >= 0, got {self.seeds}")
        for key in ("train", "baseline_train"):
            if "seed" in getattr(self, key):
                raise ParamsError(f"{where}.{key}.seed: every fine-tune uses the top-level seed; set that instead",
                                  "params.yaml")
        require(self.train_config(0, where).epochs >= 1, f"{where}.train.epochs", "must be >= 1")
        require(self.train_config(0, where, baseline=True).epochs >= 1, f"{where}.baseline_train.epochs",
                "must be >= 1")
        require(self.cache in (False, True, "memory"), f"{where}.cache", "must be false, true or 'memory'")
        require(self.predict_batch >= 1, f"{where}.predict_batch", "must be >= 1")
        require(self.depth_stride >= 1, f"{where}.depth_stride", "must be >= 1")
        require(self.mlra_samples >= 1, f"{where}.mlra_samples", "must be >= 1")
        for key in ("mlra_lambda", "mlra_lambda_slope", "mlra_lambda_end"):
            v = getattr(self, key)
            require(v is None or math.isfinite(v), f"{where}.{key}", f"must be a finite number, got {v}")
        require(len(self.mlra_initial) == 2 and all(w > 0 for w in self.mlra_initial),
                f"{where}.mlra_initial", "must be two positive weights")

    def seed_list(self, default_seed: int) -> list[int]:
        """The seeds of every row's fine-tunes: ``seeds``, or the top-level seed alone."""
        return [int(default_seed)] if self.seeds is None else [int(v) for v in self.seeds]

    def train_config(self, seed: int, where: str = "finetune", baseline: bool = False) -> Any:
        """The shared trainer's :class:`~motionhint.ssmvo.trainer.TrainConfig`: ``train`` over
        :data:`TRAIN_DEFAULTS`, with ``seed``; for a baseline row (``baseline``) ``baseline_train`` over that."""
        from motionhint.config import from_dict
        from motionhint.ssmvo.trainer import TrainConfig

        over = {**self.train, **self.baseline_train} if baseline else self.train
        return from_dict(TrainConfig, {**TRAIN_DEFAULTS, **over, "seed": int(seed)},
                         f"{where}.{'baseline_train' if baseline and self.baseline_train else 'train'}")

    def resolved(self, seed: int, baseline: bool = False) -> dict[str, Any]:
        """These settings as plain data, ``train`` resolved for a MotionHint row or, with ``baseline``, a
        baseline row (what runs are logged and hashed with)."""
        from motionhint.config import to_dict

        return {**to_dict(self), "train": to_dict(self.train_config(seed, baseline=baseline))}

    def make_mlra(self, ablation: AblationConfig) -> MLRA:
        return MLRA(samples=self.mlra_samples, mode=self.mlra_mode, lam=self.mlra_lambda,
                    initial=self.mlra_initial, enabled=ablation.mlra and ablation.motion_loss,
                    lam_slope=self.mlra_lambda_slope, lam_end=self.mlra_lambda_end, normalise=self.mlra_normalise)


@dataclass
class FillConfig:
    """The Pose Manager fill's settings (stage ``fill@<system>``): ``finetune.fill`` and
    ``finetune.predict_batch``, with :class:`FinetuneConfig`'s meanings and defaults. The fill kind is shared by
    every row; rows without a motion loss (the baselines) do not read the fill."""

    fill: Literal["forward", "pose"] = "forward"
    predict_batch: int = 8

    @classmethod
    def from_finetune(cls, section: Any, where: str = "finetune") -> "FillConfig":
        """Read only the fill's two keys from the ``finetune`` section (the other keys are not the fill's)."""
        from motionhint.config import from_dict

        if section is not None and not isinstance(section, dict):
            raise ParamsError(f"{where}: expected a mapping, got {section!r}", "params.yaml")
        if isinstance(section, dict) and "fill_cache" in section:
            raise ParamsError(f"{where}.fill_cache: removed; the Pose Manager fill is the DVC stage fill@<system> "
                              f"(models/fill/<system>/), shared by the rows of that system", "params.yaml")
        picked = {k: section[k] for k in ("fill", "predict_batch") if isinstance(section, dict) and k in section}
        return from_dict(cls, picked, where)

    def validate(self, where: str) -> None:
        require(self.predict_batch >= 1, f"{where}.predict_batch", "must be >= 1")


# --------------------------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------------------------

def mirror(v: Any) -> Any:
    """The 6-vector of the horizontally mirrored motion, ``[-tx, ty, tz, rx, -ry, -rz]`` (numpy or torch)."""
    if isinstance(v, np.ndarray):
        return v * MIRROR.astype(v.dtype, copy=False)
    import torch

    if isinstance(v, torch.Tensor):
        return v * torch.as_tensor(MIRROR, dtype=v.dtype, device=v.device)
    return np.asarray(v, dtype=np.float64) * MIRROR.astype(np.float64)


def _as_numpy(x: Any, dtype: Any = None) -> np.ndarray:
    try:
        import torch

        if isinstance(x, torch.Tensor):
            x = x.detach().cpu().numpy()
    except ImportError:  # pragma: no cover
        pass
    a = np.asarray(x)
    return a.astype(dtype, copy=False) if dtype is not None else a


# --------------------------------------------------------------------------------------------------------------
# the Pose Manager
# --------------------------------------------------------------------------------------------------------------

class PoseManager:
    """The relative poses the SSM-VO predicted for the training frames, one store per (sequence, camera side).

    Entry ``k`` of a store holds ``rel_k`` (frames k-1 -> k, float32 6-vector), the loss of the sample that
    produced it (``+inf`` until then) and whether it has been written at all. Memory is ``N * (6 + 1) * 4 + N``
    bytes for a sequence of ``N`` frames.
    """

    def __init__(self, frames_per_store: Mapping[tuple[int, int], int]):
        self._rel: dict[tuple[int, int], np.ndarray] = {}
        self._loss: dict[tuple[int, int], np.ndarray] = {}
        self._filled: dict[tuple[int, int], np.ndarray] = {}
        for key, n in sorted(frames_per_store.items()):
            seq, side = int(key[0]), int(key[1])
            n = int(n)
            if n < 1:
                raise ValueError(f"PoseManager: store {key} needs at least one frame, got {n}")
            self._rel[(seq, side)] = np.zeros((n, 6), dtype=np.float32)
            self._loss[(seq, side)] = np.full(n, np.inf, dtype=np.float32)
            self._filled[(seq, side)] = np.zeros(n, dtype=bool)

    @classmethod
    def for_dataset(cls, dataset: Any) -> "PoseManager":
        """One store for each sequence of a :class:`motionhint.ssmvo.data.TripletDataset` (its camera side)."""
        from motionhint.kitti import KittiOdometry

        kitti = KittiOdometry(dataset.root)
        side = int(getattr(dataset, "side", 2))
        sizes = {}
        for name, number in zip(dataset.sequences, dataset.sequence_numbers):
            sizes[(int(number), side)] = kitti.sequence(name, validate=False).num_frames
        return cls(sizes)

    # -- inspection ------------------------------------------------------------------------------------------------
    def keys(self) -> list[tuple[int, int]]:
        return list(self._rel)

    def _key(self, seq: int, side: int) -> tuple[int, int]:
        key = (int(seq), int(side))
        if key not in self._rel:
            raise KeyError(f"PoseManager has no store for sequence {key[0]:02d}, side {key[1]} "
                           f"(stores: {sorted(self._rel)})")
        return key

    def num_frames(self, seq: int, side: int = 2) -> int:
        return int(self._rel[self._key(seq, side)].shape[0])

    def motions(self, seq: int, side: int = 2) -> np.ndarray:
        """A copy of the store's ``[N, 6]`` motions (entry 0 unused)."""
        return self._rel[self._key(seq, side)].copy()

    def losses(self, seq: int, side: int = 2) -> np.ndarray:
        return self._loss[self._key(seq, side)].copy()

    def filled(self, seq: int, side: int = 2) -> np.ndarray:
        return self._filled[self._key(seq, side)].copy()

    @property
    def nbytes(self) -> int:
        return int(sum(self._rel[k].nbytes + self._loss[k].nbytes + self._filled[k].nbytes for k in self._rel))

    def filled_fraction(self) -> float:
        """Share of the entries that can be filled (1..N-1 of each store) that are."""
        total = sum(max(len(f) - 1, 0) for f in self._filled.values())
        done = sum(int(f[1:].sum()) for f in self._filled.values())
        return done / total if total else 0.0

    # -- writing ---------------------------------------------------------------------------------------------------
    def set_motions(self, seq: int, motions: Any, losses: Any = None, side: int = 2) -> None:
        """Overwrite entries ``1..N-1`` with ``motions[N-1, 6]`` (losses default to +inf)."""
        key = self._key(seq, side)
        n = self._rel[key].shape[0]
        m = _as_numpy(motions, np.float32)
        if m.shape != (n - 1, 6):
            raise ValueError(f"PoseManager.set_motions: expected [{n - 1}, 6] for sequence {seq:02d}, "
                             f"got {list(m.shape)}")
        if not np.all(np.isfinite(m)):
            raise ValueError(f"PoseManager.set_motions: non-finite motions for sequence {seq:02d}")
        self._rel[key][1:] = m
        self._loss[key][1:] = np.inf if losses is None else _as_numpy(losses, np.float32)
        self._filled[key][1:] = True

    def update(self, seqs: Any, frames: Any, rel_prev: Any, rel_next: Any, sample_loss: Any,
               flips: Any = None, side: int = 2) -> int:
        """Store a batch's predictions where they beat the stored ones; returns the number of entries written.

        Sample ``i`` at frame ``f`` predicted ``rel_prev[i]`` (f-1 -> f, entry f) and ``rel_next[i]`` (f -> f+1,
        entry f+1) with loss ``sample_loss[i]``; each is written only where that loss is strictly lower than the
        entry's. Samples are taken in batch order (an exact tie keeps the earlier one). Flipped samples' motions
        are mirrored back first. Non-finite predictions or losses are never stored.
        """
        seqs = _as_numpy(seqs, np.int64).reshape(-1)
        frames = _as_numpy(frames, np.int64).reshape(-1)
        prev = _as_numpy(rel_prev, np.float32).reshape(-1, 6)
        nxt = _as_numpy(rel_next, np.float32).reshape(-1, 6)
        loss = _as_numpy(sample_loss, np.float32).reshape(-1)
        b = len(frames)
        if not (len(seqs) == len(prev) == len(nxt) == len(loss) == b):
            raise ValueError(f"PoseManager.update: batch sizes differ ({len(seqs)}, {b}, {len(prev)}, "
                             f"{len(nxt)}, {len(loss)})")
        if flips is not None:
            fl = _as_numpy(flips, bool).reshape(-1)
            if len(fl) != b:
                raise ValueError(f"PoseManager.update: {len(fl)} flip flags for {b} samples")
            if fl.any():
                prev = np.where(fl[:, None], prev * MIRROR, prev)
                nxt = np.where(fl[:, None], nxt * MIRROR, nxt)
        written = 0
        for i in range(b):
            key = self._key(seqs[i], side)
            rel, stored, filled = self._rel[key], self._loss[key], self._filled[key]
            n = rel.shape[0]
            li = loss[i]
            if not np.isfinite(li):
                continue
            f = int(frames[i])
            for entry, value in ((f, prev[i]), (f + 1, nxt[i])):
                if 1 <= entry < n and li < stored[entry] and np.all(np.isfinite(value)):
                    rel[entry] = value
                    stored[entry] = li
                    filled[entry] = True
                    written += 1
        return written

    # -- reading ---------------------------------------------------------------------------------------------------
    def windows(self, seqs: Any, targets: Any, side: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """The 19 motions before each target, ``rel[B, 19, 6]`` float32 (entries ``T-19 .. T-1``), and a mask
        ``valid[B]``: the target exists, ``T >= 20`` and all 19 entries are filled (invalid rows are zeros)."""
        seqs = _as_numpy(seqs, np.int64).reshape(-1)
        targets = _as_numpy(targets, np.int64).reshape(-1)
        if len(seqs) != len(targets):
            raise ValueError(f"PoseManager.windows: {len(seqs)} sequences for {len(targets)} targets")
        b = len(targets)
        out = np.zeros((b, WINDOW - 1, 6), dtype=np.float32)
        valid = np.zeros(b, dtype=bool)
        offs = np.arange(-(WINDOW - 1), 0)
        for i in range(b):
            key = self._key(seqs[i], side)
            t = int(targets[i])
            if t < WINDOW or t >= self._rel[key].shape[0]:
                continue
            idx = t + offs
            if self._filled[key][idx].all():
                out[i] = self._rel[key][idx]
                valid[i] = True
        return out, valid

    def start_poses(self, seqs: Any, frames: Any, side: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """The pose of each frame ``f`` relative to its sequence's frame 0, chained from the stored motions
        ``rel_1 @ ... @ rel_f`` (``[B, 4, 4]`` float64), and whether entries ``1..f`` are all filled (else the
        identity). The "w/o pose centralization" inputs: PPnet sees the poses measured from the start."""
        from motionhint import geometry

        seqs = _as_numpy(seqs, np.int64).reshape(-1)
        frames = _as_numpy(frames, np.int64).reshape(-1)
        out = np.broadcast_to(np.eye(4), (len(frames), 4, 4)).copy()
        valid = np.zeros(len(frames), dtype=bool)
        for seq in np.unique(seqs):
            key = self._key(seq, side)
            rows = np.flatnonzero(seqs == seq)
            n = self._rel[key].shape[0]
            f = frames[rows]
            inside = (f >= 0) & (f < n)
            # filled_upto[k]: entries 1..k all filled (k = 0: nothing needed)
            filled = self._filled[key].copy()
            filled[0] = True
            ok_prefix = np.cumprod(filled).astype(bool)
            top = int(f[inside].max()) if inside.any() else 0
            chain = np.broadcast_to(np.eye(4), (top + 1, 4, 4)).copy()
            if top >= 1:
                chain[1:] = _cumprod_se3(geometry.vec_to_se3(self._rel[key][1:top + 1].astype(np.float64)))
            for r, fr, ins in zip(rows, f, inside):
                if ins and ok_prefix[fr]:
                    out[r] = chain[fr]
                    valid[r] = True
        return out, valid

    # -- the initial pass ------------------------------------------------------------------------------------------
    def fill(self, system: Any, dataset: Any, batch_size: int, device: Any = "cpu",
             num_workers: int = 0) -> dict[str, Any]:
        """One pass of the (pre-trained) system over ``dataset`` in eval mode without gradients.

        Every sample's full forward pass is written with :meth:`update`, so its photometric loss decides, as
        during training (the authors' procedure). Use an un-augmented dataset.
        :func:`fill_pose_manager` offers the cheaper pose-network-only pass.
        """
        import torch
        from torch.utils.data import DataLoader

        side = int(getattr(dataset, "side", 2))
        was_training = system.training
        system.eval()
        t0 = time.perf_counter()
        written = 0
        try:
            with torch.no_grad():
                loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers)
                for batch in loader:
                    batch = _to_device(batch, device)
                    out = system(batch)
                    written += self.update(batch["sequence"], batch["frame"], out.rel_prev, out.rel_next,
                                           out.sample_loss, batch.get("flip"), side=side)
        finally:
            system.train(was_training)
        return {"mode": "forward", "entries_written": int(written), "filled_fraction": self.filled_fraction(),
                "seconds": time.perf_counter() - t0}

    # -- state -----------------------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        out = {}
        for (seq, side) in self._rel:
            out[f"{seq}_{side}_rel"] = self._rel[(seq, side)].copy()
            out[f"{seq}_{side}_loss"] = self._loss[(seq, side)].copy()
            out[f"{seq}_{side}_filled"] = self._filled[(seq, side)].copy()
        return out

    def load_state_dict(self, state: Mapping[str, Any], source: str | Path | None = None) -> None:
        for key in self._rel:
            name = f"{key[0]}_{key[1]}"
            try:
                rel = np.asarray(state[f"{name}_rel"], dtype=np.float32)
                loss = np.asarray(state[f"{name}_loss"], dtype=np.float32)
                filled = np.asarray(state[f"{name}_filled"], dtype=bool)
            except KeyError as e:
                raise FormatError(f"Pose Manager state lacks {e.args[0]}", source) from None
            if rel.shape != self._rel[key].shape or loss.shape != self._loss[key].shape \
                    or filled.shape != self._filled[key].shape:
                raise FormatError(f"Pose Manager state of store {name} has the wrong size "
                                  f"({list(rel.shape)} for {list(self._rel[key].shape)})", source)
            self._rel[key][...] = rel
            self._loss[key][...] = loss
            self._filled[key][...] = filled


def _world_size() -> int:
    """The number of processes of the running ``torch.distributed`` group (1 without one)."""
    try:
        import torch.distributed as dist
    except ImportError:  # pragma: no cover
        return 1
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def _cumprod_se3(M: np.ndarray) -> np.ndarray:
    """Left-to-right cumulative products ``M_0 @ ... @ M_k`` of ``M[n, 4, 4]`` (a log-depth scan)."""
    M = np.array(M, dtype=np.float64)
    d = 1
    while d < len(M):
        M[d:] = M[:-d] @ M[d:]
        d *= 2
    return M


def _to_device(batch: Mapping[str, Any], device: Any) -> dict[str, Any]:
    import torch

    return {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


# --------------------------------------------------------------------------------------------------------------
# pseudo labels from the ground truth (the "w/o PPnet" row)
# --------------------------------------------------------------------------------------------------------------

def centred_last_pose(rel_window: Any) -> np.ndarray:
    """The pose of the window's last frame in the centred frame, ``T_{centre<-19}`` ``[B, 4, 4]`` float64.

    ``rel_window[B, 19, 6]``: motion ``j`` goes from window frame ``j`` to ``j + 1``; the centre is frame 10, so
    the last frame's pose is the product of motions 10..18.
    """
    from motionhint import geometry

    rel = _as_numpy(rel_window, np.float64)
    if rel.ndim != 3 or rel.shape[1:] != (WINDOW - 1, 6):
        raise ValueError(f"centred_last_pose: expected [B, {WINDOW - 1}, 6], got {list(rel.shape)}")
    T = geometry.vec_to_se3(rel[:, CENTRE:])                   # [B, 9, 4, 4]
    out = np.broadcast_to(np.eye(4), (rel.shape[0], 4, 4)).copy()
    for j in range(T.shape[1]):
        out = out @ T[:, j]
    return out


def gt_target_in_centre(gt_poses: Any, targets: Any) -> np.ndarray:
    """The ground-truth pose of each target ``T`` in the centred frame of its window,
    ``inv(G_{T-10}) @ G_T`` ``[B, 4, 4]`` (``gt_poses[N, 4, 4]`` camera-to-world, ``T >= 10``)."""
    from motionhint import geometry

    G = _as_numpy(gt_poses, np.float64)
    t = _as_numpy(targets, np.int64).reshape(-1)
    if np.any(t < WINDOW - CENTRE) or np.any(t >= len(G)):
        raise ValueError(f"gt_target_in_centre: targets must be in [{WINDOW - CENTRE}, {len(G) - 1}]")
    return geometry.invert_se3(G[t - (WINDOW - CENTRE)]) @ G[t]


def ground_truth_labels(rel_window: Any, target_in_centre: Any) -> np.ndarray:
    """Eqn 3 with ``p_t^m`` replaced by the ground truth: ``se(inv(T'_{t-1}) @ T^g_t)`` ``[B, 6]`` float64.

    ``T'_{t-1}`` is the pose of the frame before the target in the centred frame, chained from the SSM-VO's own
    predicted motions (:func:`centred_last_pose`); ``T^g_t`` is the target's ground-truth pose in the centred
    frame (:func:`gt_target_in_centre`). The two are in different scales (the SSM-VO's vs metres): the paper's
    point about why this row harms the system.
    """
    from motionhint import geometry

    prev = centred_last_pose(rel_window)
    tgt = _as_numpy(target_in_centre, np.float64)
    if tgt.shape != prev.shape:
        raise ValueError(f"ground_truth_labels: {list(tgt.shape)} target poses for {len(prev)} windows")
    return geometry.se3_to_vec(geometry.invert_se3(prev) @ tgt)


def constant_velocity_labels(rel_window: Any) -> np.ndarray:
    """The constant-velocity hint: the label of the motion ``T-1 -> T`` is the previous motion ``T-2 -> T-1``,
    the last of the window's 19 stored motions (``rel_window[B, 19, 6]``, entries ``T-19 .. T-1``), ``[B, 6]``
    float64. Only the last entry is read; the full window is still required so that exactly the pairs a PPnet
    could label get one."""
    rel = _as_numpy(rel_window, np.float64)
    if rel.ndim != 3 or rel.shape[1:] != (WINDOW - 1, 6):
        raise ValueError(f"constant_velocity_labels: expected [B, {WINDOW - 1}, 6], got {list(rel.shape)}")
    return rel[:, -1].copy()


# --------------------------------------------------------------------------------------------------------------
# the motion loss (torch)
# --------------------------------------------------------------------------------------------------------------

def confidence_from_uncertainty(u: Any, use_uncertainty: bool = True) -> Any:
    """``c = 1000 ** (-1000 u)`` (:func:`motionhint.ppnet.labels.confidence`), or 1 where uncertainties are not used."""
    import torch

    from motionhint.ppnet.labels import confidence

    u = torch.as_tensor(u, dtype=torch.float32)
    return confidence(u) if use_uncertainty else torch.ones_like(u)


def label_gate(confidence: Any, valid: Any, threshold: float, use_threshold: bool = True) -> Any:
    """Which labels are used: a valid window and, with the threshold on, ``c > threshold``."""
    import torch

    valid = torch.as_tensor(valid, dtype=torch.bool)
    if not use_threshold:
        return valid.clone()
    return valid & (torch.as_tensor(confidence) > threshold)


def pair_errors(label: Any, pred: Any, confidence: Any, gate: Any) -> Any:
    """Per-pair motion error ``c * || label - pred ||_2`` over the 6-vector, 0 where ``gate`` is False.

    ``label`` is constant (no gradient); the gradient flows into ``pred``. Ungated rows take no part in the
    norm, so they contribute neither value nor gradient.
    """
    import torch

    gate = torch.as_tensor(gate, dtype=torch.bool, device=pred.device)
    label = torch.as_tensor(label, dtype=pred.dtype, device=pred.device)
    c = torch.as_tensor(confidence, dtype=pred.dtype, device=pred.device)
    diff = torch.where(gate[:, None], label - pred, torch.zeros_like(pred))
    return torch.where(gate, c * torch.linalg.vector_norm(diff, dim=-1), torch.zeros_like(c))


def combine_sources(err_prev: Any, err_next: Any, source_weights: Any) -> Any:
    """Per-sample motion loss ``sw[:, 0] * err_prev + sw[:, 1] * err_next`` (see the module doc)."""
    import torch

    sw = torch.as_tensor(source_weights, dtype=err_prev.dtype, device=err_prev.device).detach()
    if sw.ndim != 2 or sw.shape[1] != 2 or sw.shape[0] != err_prev.shape[0]:
        raise ValueError(f"combine_sources: expected source weights [{err_prev.shape[0]}, 2], got {list(sw.shape)}")
    return sw[:, 0] * err_prev + sw[:, 1] * err_next


# --------------------------------------------------------------------------------------------------------------
# MLRA: multi-loss rebalancing
# --------------------------------------------------------------------------------------------------------------

def normalise_weights(w: Any) -> np.ndarray:
    """Rescale weights to sum to 1."""
    w = np.asarray(w, dtype=np.float64)
    return w / w.sum()


def equalise_weights(weights: Any, means: Any, normalise: bool = True) -> np.ndarray:
    """The first MLRA update: ``w_i <- (sum_j w_j L_j) * w_i / L_i``, normalised to sum 1 when ``normalise``
    (the authors' ``multilossmanager.py`` does not normalise).

    With equal starting weights every weighted loss ``w_i * L_i`` is then the same.
    """
    w = np.asarray(weights, dtype=np.float64)
    L = np.asarray(means, dtype=np.float64)
    total = float(np.sum(w * L))
    new = total * w / L
    return normalise_weights(new) if normalise else new


def lambda_update(weights: Any, means: Any, prev_means: Any, prev_total: float, lam: float,
                  normalise: bool = True) -> np.ndarray:
    """A periodic MLRA update: ``w_i <- w_i * clip(1 + lam * ((T / T_prev) * (L_i_prev / L_i) - 1), 0.5, 2)``,
    normalised to sum 1 when ``normalise``; ``T = sum_j w_j L_j`` with the weights before the update,
    ``T_prev`` the same sum with the weights set by the previous update and that period's means."""
    w = np.asarray(weights, dtype=np.float64)
    L = np.asarray(means, dtype=np.float64)
    Lp = np.asarray(prev_means, dtype=np.float64)
    total = float(np.sum(w * L))
    factor = np.clip(1.0 + lam * ((total / prev_total) * (Lp / L) - 1.0), 0.5, 2.0)
    return normalise_weights(w * factor) if normalise else w * factor


def lambda_at(epoch: int, start: float, slope: float = 0.0, end: float | None = None) -> float:
    """MLRA's lambda in ``epoch`` (0-based): ``max(start + slope * epoch, end)`` (no floor when ``end`` is None);
    the authors' scripts run ``start 1, slope -1, end -2``, i.e. 1, 0, -1, then -2 from the fourth epoch."""
    lam = float(start) + float(slope) * int(epoch)
    return lam if end is None else max(lam, float(end))


class MLRA:
    """Multi-Loss Rebalancing (Lee et al., ECCV 2020) as MotionHint uses it.

    ``observe(losses, n, epoch)`` records one batch's mean losses for ``n`` samples; once ``samples`` samples
    have been seen since the last update, the weights change: the first time by :func:`equalise_weights`, later
    (``mode="periodic"``) by :func:`lambda_update` with the lambda of the current epoch (:func:`lambda_at`:
    ``max(lam + lam_slope * epoch, lam_end)``). ``normalise=False`` leaves the weights as the rules give them
    (the authors' ``multilossmanager.py``); with ``True`` they are rescaled to sum 1 after every update.
    ``enabled=False`` keeps ``fixed`` weights forever. An update is skipped (and recorded as such) when a mean
    loss is not positive and finite: a loss that never occurred cannot be balanced.
    """

    def __init__(self, samples: int = 1250, mode: str = "once", lam: float = 1.0,
                 initial: Sequence[float] = (0.5, 0.5), enabled: bool = True,
                 fixed: Sequence[float] = (1.0, 1.0), lam_slope: float = 0.0, lam_end: float | None = None,
                 normalise: bool = True):
        if mode not in ("once", "periodic"):
            raise ValueError(f"MLRA: mode must be 'once' or 'periodic', got {mode!r}")
        if samples < 1:
            raise ValueError("MLRA: samples must be >= 1")
        self.samples = int(samples)
        self.mode = mode
        self.lam = float(lam)
        self.lam_slope = float(lam_slope)
        self.lam_end = None if lam_end is None else float(lam_end)
        self.normalise = bool(normalise)
        self.enabled = bool(enabled)
        self.weights = np.asarray(initial if enabled else fixed, dtype=np.float64).copy()
        self.n = len(self.weights)
        self._sum = np.zeros(self.n)
        self._counts = np.zeros(self.n, dtype=np.int64)   # samples behind each loss's sum
        self._count = 0                                   # samples of the period
        self._seen = 0
        self.updates = 0
        self.prev_means: np.ndarray | None = None
        self.prev_total: float | None = None
        self.history: list[dict[str, Any]] = []

    def observe(self, losses: Sequence[float], n: int | Sequence[int] = 1, epoch: int = 0) -> bool:
        """Record a batch's mean losses; returns True when the weights changed.

        ``n``: the number of samples each mean is over, one count for all or one per loss (a loss defined on
        only some samples, like the motion loss, is averaged over those). The period counts the samples of
        the first loss. ``epoch`` (0-based) selects the lambda of a periodic update.
        """
        losses = np.asarray(losses, dtype=np.float64)
        if losses.shape != (self.n,):
            raise ValueError(f"MLRA.observe: expected {self.n} losses, got {list(losses.shape)}")
        counts = np.broadcast_to(np.asarray(n, dtype=np.int64), (self.n,))
        self._seen += int(counts[0])
        if not self.enabled:
            return False
        self._sum += np.where(counts > 0, losses, 0.0) * counts
        self._counts += counts
        self._count += int(counts[0])
        if self._count < self.samples:
            return False
        if self.mode == "once" and self.updates > 0:
            self._reset()
            return False
        with np.errstate(invalid="ignore", divide="ignore"):
            means = np.where(self._counts > 0, self._sum / np.maximum(self._counts, 1), np.nan)
        self._reset()
        lam = lambda_at(epoch, self.lam, self.lam_slope, self.lam_end)
        event: dict[str, Any] = {"samples_seen": self._seen, "epoch": int(epoch), "lambda": lam,
                                 "means": [float(v) if math.isfinite(v) else None for v in means],
                                 "before": self.weights.tolist()}
        if not np.all(np.isfinite(means)) or np.any(means <= 0):
            event.update(after=self.weights.tolist(), skipped="a loss did not occur in the period or is not positive")
            self.history.append(event)
            return False
        if self.updates == 0:
            new = equalise_weights(self.weights, means, self.normalise)
        elif self.prev_total is not None and self.prev_total > 0 and self.prev_means is not None:
            new = lambda_update(self.weights, means, self.prev_means, self.prev_total, lam, self.normalise)
        else:  # pragma: no cover - prev_total is positive after a successful update
            new = self.weights.copy()
        self.weights = new
        self.prev_means = means
        self.prev_total = float(np.sum(new * means))
        self.updates += 1
        event["after"] = new.tolist()
        self.history.append(event)
        return True

    def _reset(self) -> None:
        self._sum[:] = 0.0
        self._counts[:] = 0
        self._count = 0

    def state_dict(self) -> dict[str, Any]:
        return {"weights": self.weights.tolist(), "sum": self._sum.tolist(), "count": self._count,
                "counts": self._counts.tolist(),
                "seen": self._seen, "updates": self.updates,
                "prev_means": None if self.prev_means is None else self.prev_means.tolist(),
                "prev_total": self.prev_total, "history": list(self.history)}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.weights = np.asarray(state["weights"], dtype=np.float64)
        self._sum = np.asarray(state["sum"], dtype=np.float64)
        self._count = int(state["count"])
        self._counts = np.asarray(state.get("counts", [self._count] * self.n), dtype=np.int64)
        self._seen = int(state["seen"])
        self.updates = int(state["updates"])
        self.prev_means = None if state["prev_means"] is None else np.asarray(state["prev_means"], np.float64)
        self.prev_total = state["prev_total"]
        self.history = list(state["history"])


# --------------------------------------------------------------------------------------------------------------
# diagnostics: the pseudo labels' error against the SSM-VO's own predictions, both against the ground truth
# --------------------------------------------------------------------------------------------------------------

# streamed sums per (subset, sequence): pair count; dot products of the step translations p (prediction),
# l (label), g (ground truth); sum and sum of squares of the rotation errors of the prediction and the label (deg)
DIAG_FIELDS = ("n", "pp", "pg", "gg", "ll", "lg", "lp", "rp", "rp2", "rl", "rl2")
DIAG_SUBSETS = ("labelled", "valid")


def ground_truth_steps(gt_poses: Any, targets: Any) -> np.ndarray:
    """The true motions ``target-1 -> target``, ``se(inv(G_{T-1}) @ G_T)`` ``[B, 6]`` float64 (``gt_poses[N, 4,
    4]`` camera-to-world, the Pose Manager's convention)."""
    from motionhint import geometry

    G = _as_numpy(gt_poses, np.float64)
    t = _as_numpy(targets, np.int64).reshape(-1)
    if np.any(t < 1) or np.any(t >= len(G)):
        raise ValueError(f"ground_truth_steps: targets must be in [1, {len(G) - 1}]")
    return geometry.se3_to_vec(geometry.invert_se3(G[t - 1]) @ G[t])


def rotation_errors_deg(a: Any, b: Any) -> np.ndarray:
    """Geodesic angle in degrees between the rotations of 6-vectors ``a[B, 6]`` and ``b[B, 6]``,
    ``angle(R_a^T R_b)`` (scale-free)."""
    from motionhint import geometry

    Ra = geometry.axis_angle_to_matrix(_as_numpy(a, np.float64)[:, 3:])
    Rb = geometry.axis_angle_to_matrix(_as_numpy(b, np.float64)[:, 3:])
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
        seqs = _as_numpy(seqs, np.int64).reshape(-1)
        lab, prd, tru = (_as_numpy(x, np.float64).reshape(-1, 6) for x in (label, pred, gt))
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
        seqs = _as_numpy(seqs, np.int64).reshape(-1)
        targets = _as_numpy(targets, np.int64).reshape(-1)
        valid = _as_numpy(valid, bool).reshape(-1)
        gate = _as_numpy(gate, bool).reshape(-1) & valid
        has_gt = np.array([int(q) in self.steps and 1 <= t <= len(self.steps[int(q)])
                           for q, t in zip(seqs, targets)], dtype=bool)
        self.without_gt += int((valid & ~has_gt).sum())
        use = valid & has_gt
        if not use.any():
            return
        idx = np.flatnonzero(use)
        gt = np.stack([self.steps[int(seqs[i])][targets[i] - 1] for i in idx])
        lab = _as_numpy(label, np.float64).reshape(-1, 6)[idx]
        prd = _as_numpy(pred, np.float64).reshape(-1, 6)[idx]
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


# --------------------------------------------------------------------------------------------------------------
# the fine-tuning objective: loss hook + step callback for the shared trainer
# --------------------------------------------------------------------------------------------------------------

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

    ``unlabelled="keep"``: ``L_origin = output.loss`` over the whole batch and ``L_motion`` the batch mean of
    the per-sample motion losses (0 for unlabelled samples); MLRA counts every sample. ``"skip"``: both terms
    are means over the labelled samples only (``output.sample_losses``, the differentiable per-sample original
    loss; a fully labelled batch uses ``output.loss`` itself) and MLRA counts only those; for a batch without
    any label the hook returns ``None``, so the shared trainer skips it altogether (no ``zero_grad``, no
    backward, no optimizer step: Adam's moments stay where they are), as the authors' script does; the Pose
    Manager still takes its predictions, and ``history["skipped"]`` / ``summary()["skipped_batches"]`` count it.
    """

    def __init__(self, ablation: AblationConfig, pose_manager: PoseManager | None, mlra: MLRA,
                 ppnet: Any = None, centralize: Any = True, gt_poses: Mapping[int, np.ndarray] | None = None,
                 side: int = 2, unlabelled: str = "keep", steps_per_epoch: int | None = None):
        if unlabelled not in ("keep", "skip"):
            raise ValueError(f"MotionHint: unlabelled must be 'keep' or 'skip', got {unlabelled!r}")
        self.unlabelled = unlabelled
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
    def labels(self, seqs: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(label[B, 6], confidence[B], valid[B])`` for the motions ``target-1 -> target`` (unflipped frame).

        Invalid rows have a zero label and confidence 0.
        """
        import torch

        assert self.pm is not None
        rel, valid = self.pm.windows(seqs, targets, side=self.side)
        origin = None
        if self.ablation.label_source == "ppnet" and self.centralize == "start":
            # "w/o pose centralization": the window's poses measured from the sequence start, chained by the
            # Pose Manager from frame 1 on (the window's first frame is T - 20)
            origin, known = self.pm.start_poses(seqs, np.asarray(targets) - WINDOW, side=self.side)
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

        seqs = _as_numpy(batch["sequence"], np.int64).reshape(-1)
        frames = _as_numpy(batch["frame"], np.int64).reshape(-1)
        flips = _as_numpy(batch["flip"], bool).reshape(-1) if "flip" in batch else np.zeros(b, bool)
        # both pairs of every sample in one PPnet call: targets f (pair f-1 -> f) and f + 1 (pair f -> f+1)
        label, conf, valid = self.labels(np.concatenate([seqs, seqs]), np.concatenate([frames, frames + 1]))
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
        err_next = pair_errors(label_t[b:], output.rel_next, conf_t[b:], gate_t[b:])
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
        if self.unlabelled == "keep" or n_lab == b:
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
        both = torch.cat([output.rel_prev.detach().double().cpu(), output.rel_next.detach().double().cpu(),
                          output.sample_loss.detach().reshape(b, 1).double().cpu(),
                          batch["sequence"].detach().reshape(b, 1).double().cpu(),
                          batch["frame"].detach().reshape(b, 1).double().cpu(), flips.reshape(b, 1)], 1)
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
                       a[:, 15] > 0.5, side=self.side)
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
            self.pm.load_state_dict({k: _as_numpy(v) for k, v in state["pose_manager"].items()})
        self.mlra.load_state_dict(state["mlra"])
        self.history = {k: list(v) for k, v in state["history"].items()}
        if self.diagnostics is not None and state.get("diagnostics"):
            self.diagnostics.load_state_dict(state["diagnostics"])


# --------------------------------------------------------------------------------------------------------------
# one fine-tune, from loaded objects (the stage adds the file edges)
# --------------------------------------------------------------------------------------------------------------

@dataclass
class FinetuneResult:
    history: dict[str, Any]          # per-step curves of the objective (MotionHint.history) + MLRA events
    summary: dict[str, Any]          # means, final MLRA weights, fill statistics, timings
    train_history: dict[str, Any]    # what the shared trainer returned


def run_finetune(system: Any, dataset: Any, ablation: AblationConfig, cfg: FinetuneConfig, seed: int, *,
                 ppnet: Any = None, centralize: Any = True, gt_poses: Mapping[int, np.ndarray] | None = None,
                 out_dir: str | Path | None = None, resume_dir: str | Path | None = None, device: Any = "cpu",
                 tracker: Any = None, progress: bool = True, fill_dir: str | Path | None = None,
                 fill_expect: Mapping[str, Any] | None = None) -> FinetuneResult:
    """Fine-tune a loaded (pre-trained) ``system`` on ``dataset`` as row ``ablation`` prescribes.

    The Pose Manager is filled by one pass of the system before training (not for the baseline), then the
    shared trainer runs with :class:`MotionHint` as loss hook, step callback and resumable extra state.
    ``out_dir`` receives what the trainer writes (the native checkpoint and ``train_history.json``).
    ``fill_dir``: the output of stage ``fill@<system>`` (:func:`write_fill`), read with :func:`read_fill`, which
    checks it against ``fill_expect`` (:func:`fill_identity`); without it (tests, notebooks) the Pose Manager is
    filled here by :func:`make_fill`. The stages always pass the folder: DVC knows when it is stale.
    """
    import torch

    from motionhint.runtime import seed_everything
    from motionhint.ssmvo.trainer import train

    device = torch.device(device) if not isinstance(device, torch.device) else device
    t0 = time.perf_counter()
    side = int(getattr(dataset, "side", 2))
    pm = PoseManager.for_dataset(dataset) if ablation.motion_loss else None
    fill_stats: dict[str, Any] | None = None
    system.to(device)
    if pm is not None:
        seed_everything(seed)
        if fill_dir is not None:
            fill_stats = read_fill(fill_dir, pm, fill_expect)
        else:
            fill_stats = make_fill(pm, system, dataset, FillConfig(cfg.fill, cfg.predict_batch), device)
    if ppnet is not None:
        ppnet.cpu()          # tiny: on the CPU it costs less than the kernel launches it would need on a GPU
    train_cfg = cfg.train_config(seed, baseline=not ablation.motion_loss)
    from motionhint.ssmvo.trainer import EpochBatchSampler, dist_info

    info = dist_info()
    steps_per_epoch = EpochBatchSampler(len(dataset), train_cfg.batch_size, seed, info.world_size, info.rank,
                                        train_cfg.max_steps_per_epoch).steps_per_epoch
    mh = MotionHint(ablation, pm, cfg.make_mlra(ablation),
                    ppnet=ppnet if ablation.label_source == "ppnet" else None, centralize=centralize,
                    gt_poses=gt_poses, side=side, unlabelled=cfg.unlabelled, steps_per_epoch=steps_per_epoch)
    t1 = time.perf_counter()
    train_history = train(system, dataset, train_cfg, out_dir=out_dir, resume_dir=resume_dir,
                          device=device, tracker=tracker, loss_hook=mh.loss_hook, step_callback=mh.step_callback,
                          progress=progress, extra_state=mh)
    t2 = time.perf_counter()
    history = {k: list(v) for k, v in mh.history.items()}
    history["mlra_events"] = list(mh.mlra.history)
    summary = mh.summary()
    summary.update(fill=fill_stats, fill_seconds=t1 - t0, train_seconds=t2 - t1,
                   global_step=int(train_history.get("global_step", 0)),
                   samples_per_step=train_cfg.batch_size, unlabelled=cfg.unlabelled)
    return FinetuneResult(history=history, summary=summary, train_history=train_history)


def fill_pose_manager(pm: PoseManager, system: Any, dataset: Any, batch_size: int, device: Any,
                      mode: str = "forward") -> dict[str, Any]:
    """:meth:`PoseManager.fill`; ``mode="pose"`` reads the frames through :mod:`motionhint.ssmvo.inference`."""
    if mode == "forward":
        return pm.fill(system, dataset, batch_size, device)
    if mode != "pose":
        raise ValueError(f"fill_pose_manager: unknown mode {mode!r}")
    from motionhint.kitti import KittiOdometry
    from motionhint.ssmvo.inference import predict_relative_pairs

    t0 = time.perf_counter()
    kitti = KittiOdometry(dataset.root)
    side = int(getattr(dataset, "side", 2))
    written = 0
    for name, number in zip(dataset.sequences, dataset.sequence_numbers):
        seq = kitti.sequence(name, validate=False)
        n = pm.num_frames(number, side)
        rel = predict_relative_pairs(system, seq, range(n - 1), dataset.height, dataset.width, batch_size,
                                     device, side=side)
        pm.set_motions(number, rel, side=side)
        written += n - 1
    return {"mode": mode, "entries_written": written, "filled_fraction": pm.filled_fraction(),
            "seconds": time.perf_counter() - t0}


def save_pose_manager(pm: PoseManager, path: str | Path, stats: Mapping[str, Any]) -> None:
    """Write the Pose Manager's arrays and the fill statistics to ``path`` (``.npz``, atomically)."""
    import json

    from motionhint.fileio import atomic_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, __stats__=np.asarray(json.dumps(dict(stats))), **pm.state_dict())


def load_pose_manager(pm: PoseManager, path: str | Path) -> dict[str, Any]:
    """Fill ``pm`` from a file of :func:`save_pose_manager`; returns the statistics of the original fill."""
    import json

    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            state = {k: z[k] for k in z.files if k != "__stats__"}
            stats = json.loads(str(z["__stats__"])) if "__stats__" in z.files else {}
    except (OSError, ValueError, KeyError) as e:
        raise FormatError(f"cannot read the Pose Manager fill ({e}); delete it to fill afresh", path) from None
    pm.load_state_dict(state, source=path)
    return {**stats, "read_from": str(path)}


FILL_FILE = "pose_manager.npz"      # the filled Pose Manager (save_pose_manager), in models/fill/<system>/
FILL_INFO = "fill.json"             # what it was filled from (fill_identity) and the fill's statistics


def make_fill(pm: PoseManager, system: Any, dataset: Any, cfg: FillConfig, device: Any) -> dict[str, Any]:
    """Fill ``pm`` with one pass of the (pre-trained) ``system`` over ``dataset``'s frames without augmentation;
    returns the fill's statistics. No random draw is involved (eval mode, no augmentation): the same model,
    frames and settings give the same arrays whatever the seed (tests/test_finetune.py checks it)."""
    import copy

    import torch

    device = torch.device(device) if not isinstance(device, torch.device) else device
    system.to(device)
    plain = copy.copy(dataset)            # the same frames (and frame cache), without augmentation
    plain.augment = False
    return fill_pose_manager(pm, system, plain, cfg.predict_batch, device, cfg.fill)


def fill_identity(system: str, dataset: Any, cfg: FillConfig, device: Any, pretrain_digest: str) -> dict[str, Any]:
    """What a fill depends on, as recorded in ``fill.json`` and checked by :func:`read_fill`: the system and
    its pre-trained files (:func:`folder_digest`), the training sequences and image size, the fill settings and
    the device type (a CUDA fill differs from a CPU one in the last bits). The seed is not part of it (see
    :func:`make_fill`)."""
    dev = getattr(device, "type", None) or str(device).split(":")[0]
    return {"system": str(system), "dataset_root": str(dataset.root), "sequences": list(dataset.sequences),
            "side": int(getattr(dataset, "side", 2)), "height": int(dataset.height), "width": int(dataset.width),
            "fill": cfg.fill, "predict_batch": int(cfg.predict_batch), "device": dev,
            "pretrain_digest": str(pretrain_digest)}


def write_fill(out_dir: str | Path, pm: PoseManager, stats: Mapping[str, Any], identity: Mapping[str, Any]) -> None:
    """``<out_dir>/pose_manager.npz`` and ``<out_dir>/fill.json`` (``identity`` + ``stats``); the caller makes
    ``out_dir`` atomic (the stage writes into :func:`motionhint.fileio.atomic_dir`)."""
    from motionhint.fileio import write_json

    out = Path(out_dir)
    save_pose_manager(pm, out / FILL_FILE, stats)
    write_json(out / FILL_INFO, {"identity": dict(identity), "stats": dict(stats)})


def read_fill(fill_dir: str | Path, pm: PoseManager, expect: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Load a fill of :func:`write_fill` into ``pm``; ``expect`` (:func:`fill_identity`) must match what the fill
    was made from, key by key, else a FormatError names the differing keys and the stage to rerun."""
    from motionhint.fileio import read_json

    fill_dir = Path(fill_dir)
    info_path = fill_dir / FILL_INFO
    rerun = f"run `dvc repro fill@{(expect or {}).get('system', '<system>')}`"
    if not info_path.is_file() or not (fill_dir / FILL_FILE).is_file():
        raise FormatError(f"no Pose Manager fill here ({FILL_INFO} and {FILL_FILE} expected); {rerun}", fill_dir)
    info = read_json(info_path)
    if not isinstance(info, dict) or not isinstance(info.get("identity"), dict):
        raise FormatError("not a Pose Manager fill description (no 'identity' mapping)", info_path)
    have = info["identity"]
    if expect is not None:
        diff = [k for k in sorted(expect) if have.get(k) != expect[k]]
        if diff:
            shown = "; ".join(f"{k}: fill {have.get(k)!r}, now {expect[k]!r}" for k in diff)
            raise FormatError(f"the Pose Manager fill was made from other inputs ({shown}); {rerun}", info_path)
    return load_pose_manager(pm, fill_dir / FILL_FILE)


def write_predictions(system: Any, dataset_root: str | Path, sequences: Sequence[str], out_dir: str | Path,
                      height: int, width: int, batch_size: int, device: Any, depth_stride: int = 1) -> dict[str, Any]:
    """``<out_dir>/trajectories/NN.txt`` (KITTI, every frame) and ``<out_dir>/depth/NN.npz`` (``depth``
    float16 ``[M, H, W]`` of the frames ``0, stride, 2 stride, ...`` listed in ``frames``) of each test
    sequence; returns the frame counts and median steps."""
    from motionhint.fileio import atomic_path
    from motionhint.kitti import KittiOdometry
    from motionhint.ssmvo.inference import median_step, predict_depth_sequence, predict_trajectory
    from motionhint.trajectory import write_trajectory

    kitti = KittiOdometry(dataset_root)
    out = Path(out_dir)
    info: dict[str, Any] = {}
    for name in sequences:
        seq = kitti.sequence(name)
        traj = predict_trajectory(system, seq, height, width, batch_size, device)
        write_trajectory(out / "trajectories" / f"{seq.name}.txt", traj, "kitti")
        frames = np.arange(0, len(traj), int(depth_stride), dtype=np.int64)
        depth = predict_depth_sequence(system, seq, height, width, batch_size, device, frames=frames.tolist())
        target = out / "depth" / f"{seq.name}.npz"
        target.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(target) as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, depth=depth, frames=frames)
        info[seq.name] = {"frames": len(traj), "median_step": median_step(traj)}
    return info


def ground_truth_poses(dataset_root: str | Path, sequences: Sequence[str],
                       required: bool = True) -> dict[int, np.ndarray]:
    """``{sequence number: [N, 4, 4]}`` ground truth of the training sequences (the "w/o PPnet" labels; with
    ``required=False`` those that have it, for the label diagnostics)."""
    from motionhint.kitti import KittiOdometry

    kitti = KittiOdometry(dataset_root)
    out = {}
    for name in sequences:
        traj = kitti.ground_truth(name)
        if traj is None and not required:
            continue
        if traj is None:
            raise DatasetError(f"label_source 'ground_truth' needs the ground truth of training sequence {name}",
                               kitti.pose_path(name))
        out[int(name)] = traj.poses
    return out


def folder_digest(path: str | Path) -> str:
    """A short hash of every file's name and bytes under ``path`` (a model folder), in sorted order."""
    import hashlib

    h = hashlib.sha256()
    root = Path(path)
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        h.update(str(p.relative_to(root)).encode())
        h.update(b"\0")
        with open(p, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()[:12]
