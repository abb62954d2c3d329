"""The ``finetune`` params section and one row of ``ablations`` (strict dataclasses)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

from motionhint.config import require
from motionhint.errors import ParamsError
from motionhint.finetune.mlra import MLRA

__all__ = ["AblationConfig", "FinetuneConfig", "TRAIN_DEFAULTS", "PAPER_THRESHOLD", "PAPER_THRESHOLD_PAIRED",
           "NO_PPNET"]

PAPER_THRESHOLD_PAIRED = 0.85
PAPER_THRESHOLD = 0.825
# ``ablations.<row>.ppnet`` of a row that loads no PPnet. dvc.yaml's finetune dep models/ppnet/${item.ppnet} is then
# models/ppnet/none, a git-tracked marker that no stage writes, so no PPnet's retraining reruns such a row
# (motionhint.ppnet.params reserves the name: no variant may be called so).
NO_PPNET = "none"


@dataclass
class AblationConfig:
    """``ablations.<name>``: one fine-tuned row of Tables I-III.

    ``motion_loss: false`` is the baseline (continued training with the original loss only). ``use_uncertainty:
    false`` sets the confidence ``c = 1``; ``use_threshold: false`` keeps every label, still weighted by ``c``.
    ``label_source: ground_truth`` is the paper's "w/o PPnet" row: ``p_t^m`` in Eqn 3 is replaced by the
    ground-truth pose of the target in the centred frame (metric, so its scale disagrees with the SSM-VO's);
    there is no uncertainty then (``c = 1``). ``label_source: constant_velocity`` (a row beyond the paper) labels
    the motion ``T-1 -> T`` with the previous predicted motion ``T-2 -> T-1`` from the same Pose Manager
    (:func:`~motionhint.finetune.pseudo_labels.constant_velocity_labels`), at the fixed confidence
    :data:`~motionhint.finetune.pseudo_labels.CV_CONFIDENCE` = 1 on every pair with a full window, so it isolates
    what PPnet adds over the simplest motion model. ``mlra: false`` sums both losses (``w1 = w2 = 1``).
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

    ``train`` holds the shared trainer's settings, the keys of :class:`motionhint.ssmvo.train_params.TrainConfig`
    as in ``pretrain.common.train``, over the fine-tuning defaults :data:`TRAIN_DEFAULTS` (one short epoch,
    batch 4, lr 1e-5); the seed is the top-level ``seed``. ``baseline_train`` overrides ``train`` key by key
    for the baseline rows (``motion_loss: false``): the paper's baseline is the published model trained on
    for ~80 epochs at the fine-tuning rate (the authors, MotionHint issue 1), longer than the rows' 20. The
    embedded default is sized so that the 14 fine-tunes fit the ~34-minute pipeline on two CPU cores (see
    params.yaml); the paper profile sets the authors' values (lr 1e-7, batch 12, 20 epochs, x0.1 at epoch 15, MLRA
    after 1250 samples).

    ``augment``: MonoDepth2's flips and colour jitter while fine-tuning; ``cache``: the dataset's frame cache
    (false, true, 'memory'). ``fill: forward`` fills the Pose Manager with a full forward pass of the
    pre-trained model over the training set, each prediction stored with its photometric loss (the authors'
    procedure); ``fill: pose`` runs only the pose network on consecutive frames and stores the motions with
    loss +inf (cheaper; any training sample then overwrites them). ``unlabelled``: what happens to a sample
    without a motion label: ``keep`` its original loss (rows then differ from the baseline only by the motion
    term) or ``skip`` it altogether (the paper: "If not, we skip this training sample"; the authors' script),
    see :class:`~motionhint.finetune.objective.MotionHint`. ``motion_convention``: how the pair t -> t+1's label
    and prediction are compared, ``project`` (as motions ``rel``, like the pair t-1 -> t) or ``authors`` (as the
    pose network's matrices ``rel^-1``, the authors' ``get_weak_supervision``;
    :func:`~motionhint.finetune.pseudo_labels.pair_errors_authors`). The fill itself is the DVC stage ``fill@<system>``
    (:class:`~motionhint.finetune.fill.FillConfig` reads ``fill`` and ``predict_batch``), shared by the rows of a
    system. ``predict_batch``: batch size of the fill pass and of the test-sequence inference; ``depth_stride``: the
    test-sequence depth maps are written for every ``depth_stride``-th frame (``frames`` in the archive says
    which). The trajectories always cover every frame. ``mlra_*``: MLRA's period in training samples (with
    ``unlabelled: skip`` the labelled samples, as the authors count), ``once`` (the paper's text: one
    equalising update) or ``periodic`` (the authors' scripts: the lambda rule every period after the
    equalising first one), lambda in epoch ``e`` = ``max(mlra_lambda + mlra_lambda_slope * e, mlra_lambda_end)``
    (``mlra_lambda_end`` null: no floor), ``mlra_normalise`` (rescale the weights to sum 1 after each update;
    the authors do not), and the starting weights.
    ``seeds``: the seeds every row is fine-tuned with (null: the top-level ``seed`` alone); with several, the
    first seed's outputs keep the single-seed layout and each further seed gets a sub-folder
    (:func:`motionhint.seeds.seed_folder`).
    """

    train: dict[str, Any] = field(default_factory=dict)
    baseline_train: dict[str, Any] = field(default_factory=dict)
    augment: bool = True
    cache: Any = "memory"
    fill: Literal["forward", "pose"] = "forward"
    unlabelled: Literal["keep", "skip"] = "keep"
    motion_convention: Literal["project", "authors"] = "project"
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
        """The shared trainer's :class:`~motionhint.ssmvo.train_params.TrainConfig`: ``train`` over
        :data:`TRAIN_DEFAULTS`, with ``seed``; for a baseline row (``baseline``) ``baseline_train`` over that."""
        from motionhint.config import from_dict
        from motionhint.ssmvo.train_params import TrainConfig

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
