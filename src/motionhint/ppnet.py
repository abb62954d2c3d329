"""PPnet: the motion model of MotionHint (phase 2).

PPnet predicts the next camera pose, and how uncertain that prediction is, from the 20 poses before it.

Model
    One LSTM layer (input 6, hidden 8, batch-first) reads the 20 input poses; its whole output sequence
    (20 x 8 = 160 numbers) is flattened and fed to two parallel linear heads 160 -> 6 without activation:
    ``fn_mean`` (the next pose as a 6-vector) and ``fn_variance`` (its per-dimension log-variance). The
    parameter names (``lstm.*``, ``fn_mean.*``, ``fn_variance.*``) and shapes are those of the authors'
    released state dicts, which therefore load with :func:`load_ppnet`.

Windows
    A training window is 21 consecutive frames of one trajectory segment (20 inputs and the target); windows
    never span two segments (a ground-truth sequence is one segment). Every pose of a window is re-expressed
    in the frame of a reference frame of the window, ``T_{ref<-f} = inv(G_ref) @ G_f``, and written as a
    6-vector ``[tx, ty, tz, rx, ry, rz]`` (axis-angle rotation); the target is expressed the same way.

    ``centralize`` (a variant's switch, and ``ppnet.json``'s) selects the reference frame:

    * ``middle`` (``true``): the middle input frame, index ``seq_len // 2`` (10), which becomes the identity
      (the paper's "pose centralization").
    * ``start`` (``false``, the paper's "w/o pose centralization"): the start of the trajectory, i.e. the poses
      as measured from the beginning of the drive, with all the drift accumulated since then. In PPnet
      training the reference is the first pose of the window's segment (a ground-truth sequence is one
      segment, so its frame 0); in phase 3 the Pose Manager chains every stored motion from frame 1 on to
      the window (``origin`` of :func:`window_inputs` / :func:`pseudo_label`).
    * ``first``: the first frame of the window (index 0), a bounded local re-basing like ``middle`` that
      only moves the origin to the window's end; what chaining a window's 19 motions from the identity gives.

Scale augmentation
    Each training window has all its translations (inputs and target) multiplied by one factor drawn
    uniformly from ``[lo, hi]``. Scaling commutes with the re-expression above, so it is applied to the
    6-vectors directly. The range is either given or ``auto``: with ``r_s = median_step_m(s) /
    train_median_step`` the ratio between the per-frame step that SSM-VO system ``s`` predicts on its
    training sequences (``metrics/pretrain/<s>.json``) and the median per-frame step of this variant's
    training poses, the range is ``[0.5 * min_s r_s, 2 * max_s r_s]``: it covers the scale of the poses that
    every system will feed PPnet in phase 3, with a factor-of-two margin on both sides.

Recipe switches (``ppnet.model``)
    ``input_norm: step`` divides each window's translations by its own mean step length and scales the
    prediction back (variance by its square), so that one PPnet serves poses of any scale exactly alike;
    ``residual: constant_velocity`` makes the heads a correction of the constant-velocity pose. Both keep the
    parameters of the paper's form (``none``, the released weights' form); ``ppnet.json`` records them and
    :func:`load_ppnet` rebuilds the same form, so phase 3 (:func:`pseudo_label`) applies them unchanged. With
    ``input_norm: step`` scale augmentation changes nothing but rounding. ``ppnet.train.lr_schedule: cosine``
    decays the learning rate to ``lr * lr_final``.

Loss (paper eq. 2)
    ``gamma * sum_j logvar_j + (sum_j (y_j - mean_j)^2 / exp(logvar_j))^k`` averaged over the batch,
    ``gamma = 0.1``, ``k = 0.5``.

Phase 3 helpers
    :func:`centralize_relative` turns the 19 relative motions before a target into the 20 input poses;
    :func:`pseudo_label` runs PPnet and returns the motion (target-1 -> target) it implies together with the
    uncertainty ``u = sum_j exp(logvar_j)``; :func:`confidence` is ``1000 ** (-1000 u)``.

Evaluation
    :func:`evaluate_windows` scores next-pose predictions on the ground-truth test windows (09, 10), expressed
    like the training windows, against a constant-velocity model (next motion = last motion): mean next-pose
    position error (``trans_err_m``, always in metres) and rotation error (``rot_err_deg``), Gaussian NLL, the
    pass rate (confidence above the threshold), the Spearman correlation between ``u`` and the error, and the
    mean error of the windows that pass and of those that do not. The top level is at the scale PPnet was
    trained at (:func:`reference_scale`); ``scales`` repeats the figures at other input scales (``x0_5``,
    ``x2`` relative to it, and at each SSM-VO system's own scale), which is where scale augmentation shows.

Numerics are pure functions; file reading (:func:`load_segments`, :func:`read_pretrain_metrics`),
checkpoints (:func:`save_ppnet`, :func:`load_ppnet`) and the figure (:func:`prediction_figure`) are at the edges.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Literal, Sequence

import numpy as np
import torch
from torch import nn

from motionhint import geometry as geo
from motionhint.config import require
from motionhint.errors import CheckpointError, DatasetError, FormatError, MotionHintError, ParamsError

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

__all__ = [
    "ModelParams", "TrainParams", "SetupEntry", "VariantParams", "PPnetParams", "parse_ppnet_params",
    "PPNet", "ppnet_loss", "centre_index", "centralize_relative", "window_inputs", "pseudo_label",
    "CENTRALIZE_MODES", "centralize_mode",
    "uncertainty", "confidence", "Segment", "WindowSet", "make_windows", "scale_windows", "split_windows",
    "median_step", "load_segments", "read_pretrain_metrics", "auto_scale_range", "resolve_scale_range",
    "system_scales", "reference_scale", "TrainResult", "train_ppnet", "predict", "evaluate_windows",
    "evaluate_ppnet", "save_ppnet", "load_ppnet", "read_ppnet_info", "prediction_figure", "VariantResult",
    "run_variant", "state_dict_shapes", "constant_velocity", "predicted_positions", "STATE_DICT_KEYS", "GROUND_TRUTH",
]

GROUND_TRUTH = "ground_truth"
POSE_DIM = 6
CONFIDENCE_BASE = 1000.0
CONFIDENCE_SLOPE = 1000.0
FORMAT_VERSION = "motionhint-ppnet-1"
INPUT_NORMS = ("none", "step")
RESIDUALS = ("none", "constant_velocity")
STEP_FLOOR = 1e-9          # a window whose mean step is below this (a standing camera) is divided by it instead
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


# ==============================================================================================================
# Params (params.yaml section ``ppnet``)
# ==============================================================================================================

@dataclass
class ModelParams:
    """``ppnet.model``: the network's shape (the authors' released weights: 20, 8, 1)."""

    seq_len: int = 20
    hidden: int = 8
    layers: int = 1
    input_norm: Literal["none", "step"] = "none"                 # "step": see PPNet (scale-invariant form)
    residual: Literal["none", "constant_velocity"] = "none"      # "constant_velocity": heads predict a correction

    def validate(self, where: str) -> None:
        require(self.seq_len >= 2, f"{where}.seq_len", f"must be at least 2, got {self.seq_len}")
        require(self.input_norm in INPUT_NORMS, f"{where}.input_norm",
                f"must be one of {', '.join(INPUT_NORMS)}, got {self.input_norm!r}")
        require(self.residual in RESIDUALS, f"{where}.residual",
                f"must be one of {', '.join(RESIDUALS)}, got {self.residual!r}")
        require(self.hidden >= 1, f"{where}.hidden", f"must be at least 1, got {self.hidden}")
        require(self.layers >= 1, f"{where}.layers", f"must be at least 1, got {self.layers}")


@dataclass
class TrainParams:
    """``ppnet.train``: optimisation, validation split and evaluation settings shared by every variant."""

    epochs: int = 60
    batch_size: int = 64
    lr: float = 1e-3
    lr_schedule: Literal["constant", "cosine"] = "constant"   # cosine: lr -> lr * lr_final over the epochs
    lr_final: float = 0.01                   # the cosine schedule's last-epoch factor
    mirror: bool = False                     # reflect a random half of the training windows left-right each epoch
    betas: tuple[float, float] = (0.9, 0.999)
    gamma: float = 0.1                       # weight of the log-variance term (eq. 2)
    k: float = 0.5                           # power of the residual term (eq. 2)
    val_every: int = 10                      # one block in val_every is validation
    val_block: int = 250                     # windows per validation block (contiguous)
    threshold: float = 0.825                 # confidence threshold of the pass rate
    eval_scales: list[float] = field(default_factory=lambda: [0.5, 2.0])
    auto_systems: list[str] = field(default_factory=lambda: ["monodepth2", "scdepth"])
    figure_sequence: str = "09"
    progress: bool = True                    # tqdm progress bar
    threads: int = 1                         # torch intra-op threads while training (0: the process's setting)

    def validate(self, where: str) -> None:
        require(self.epochs >= 1, f"{where}.epochs", f"must be at least 1, got {self.epochs}")
        require(self.batch_size >= 1, f"{where}.batch_size", f"must be at least 1, got {self.batch_size}")
        require(self.lr > 0, f"{where}.lr", f"must be positive, got {self.lr}")
        require(self.lr_schedule in ("constant", "cosine"), f"{where}.lr_schedule",
                f"must be constant or cosine, got {self.lr_schedule!r}")
        require(0 < self.lr_final <= 1, f"{where}.lr_final", f"must lie in (0, 1], got {self.lr_final}")
        require(all(0.0 <= b < 1.0 for b in self.betas), f"{where}.betas", f"must lie in [0, 1), got {self.betas}")
        require(self.gamma >= 0, f"{where}.gamma", f"must be >= 0, got {self.gamma}")
        require(self.k > 0, f"{where}.k", f"must be positive, got {self.k}")
        require(self.val_every >= 2, f"{where}.val_every", f"must be at least 2, got {self.val_every}")
        require(self.val_block >= 1, f"{where}.val_block", f"must be at least 1, got {self.val_block}")
        require(self.threads >= 0, f"{where}.threads", f"must be >= 0, got {self.threads}")
        require(0.0 < self.threshold < 1.0, f"{where}.threshold", f"must lie in (0, 1), got {self.threshold}")
        require(all(s > 0 for s in self.eval_scales), f"{where}.eval_scales",
                f"must be positive factors, got {self.eval_scales}")
        for i, s in enumerate(self.auto_systems):
            require(bool(_NAME_RE.match(s)), f"{where}.auto_systems[{i}]", f"not a valid system name: {s!r}")
        require(bool(_NAME_RE.match(self.figure_sequence)), f"{where}.figure_sequence",
                f"not a valid sequence name: {self.figure_sequence!r}")


@dataclass
class SetupEntry:
    """One source of training poses: ``ground_truth`` (``dataset.root`` poses) or an imported source."""

    source: str
    sequences: list[str]

    def validate(self, where: str) -> None:
        require(bool(_NAME_RE.match(self.source)), f"{where}.source", f"not a valid source name: {self.source!r}")
        require(len(self.sequences) > 0, f"{where}.sequences", "must list at least one sequence")
        for i, s in enumerate(self.sequences):
            require(bool(_NAME_RE.match(s)), f"{where}.sequences[{i}]", f"not a valid sequence name: {s!r}")
        require(len(set(self.sequences)) == len(self.sequences), f"{where}.sequences", "lists a sequence twice")


@dataclass
class VariantParams:
    """``ppnet.variants.<name>``: where the training poses come from and the two switches."""

    setup: list[SetupEntry]
    centralize: Any = True       # true (= middle) | false (= start) | middle | first | start
    scale_augmentation: bool = True
    scale_range: list[float] | Literal["auto"] = "auto"

    def validate(self, where: str) -> None:
        require(len(self.setup) > 0, f"{where}.setup", "must list at least one source")
        require(isinstance(self.centralize, bool) or self.centralize in CENTRALIZE_MODES, f"{where}.centralize",
                f"expected true or false, or one of {', '.join(CENTRALIZE_MODES)}; got {self.centralize!r}")
        if not isinstance(self.scale_range, str):
            require(len(self.scale_range) == 2, f"{where}.scale_range",
                    f"must be [lo, hi] or 'auto', got {self.scale_range}")
            lo, hi = self.scale_range
            require(0 < lo <= hi, f"{where}.scale_range", f"must satisfy 0 < lo <= hi, got {self.scale_range}")


@dataclass
class PPnetParams:
    model: ModelParams = field(default_factory=ModelParams)
    train: TrainParams = field(default_factory=TrainParams)
    variants: dict[str, VariantParams] = field(default_factory=dict)

    def validate(self, where: str) -> None:
        for name in self.variants:
            require(bool(_NAME_RE.match(name)), f"{where}.variants", f"not a valid variant name: {name!r}")


def parse_ppnet_params(section: Any, where: str = "ppnet") -> PPnetParams:
    """The ``ppnet`` section of params.yaml as :class:`PPnetParams` (strict: unknown keys are errors)."""
    from motionhint.config import from_dict

    return from_dict(PPnetParams, section, where)


# ==============================================================================================================
# The network
# ==============================================================================================================

class PPNet(nn.Module):
    """PPnet: ``forward(x[B, seq_len, 6]) -> (mean[B, 6], logvar[B, 6])``.

    One LSTM (input 6, ``hidden``, ``layers``, batch-first); its whole output sequence, flattened
    (``seq_len * hidden``), feeds two linear heads to 6 numbers: ``fn_mean`` and ``fn_variance`` (log-variance).

    Two switches change what the network sees and what its heads mean; both leave the parameters (names and
    shapes) as they are, and both off is the paper's form, the one the released state dicts were trained in:

    * ``input_norm="step"``: each window's translations are divided by its own scale ``s``, the mean length of
      the ``seq_len - 1`` steps between its input poses (floored at ``STEP_FLOOR``); the heads' translation is
      multiplied by ``s`` and their translation log-variances get ``+ 2 ln s``. Scaling a window's
      translations by ``f`` then scales the predicted translation by ``f`` and its variance by ``f^2``
      exactly, so one network serves every scale (metric ground truth, ORB-SLAM2 units, an SSM-VO's own
      scale) and its confidences mean the same at each.
    * ``residual="constant_velocity"``: the heads' mean is a correction added (as 6-vectors, translation in
      units of ``s`` when normalised) to the constant-velocity prediction ``T_last @ inv(T_prev) @ T_last``
      of the window; an untrained head (near zero) starts at constant velocity.
    """

    def __init__(self, seq_len: int = 20, hidden: int = 8, layers: int = 1, input_norm: str = "none",
                 residual: str = "none"):
        super().__init__()
        if seq_len < 1 or hidden < 1 or layers < 1:
            raise ValueError(f"PPNet: seq_len, hidden, layers must be positive, got {seq_len}, {hidden}, {layers}")
        if input_norm not in INPUT_NORMS or residual not in RESIDUALS:
            raise ValueError(f"PPNet: input_norm must be one of {INPUT_NORMS} and residual one of {RESIDUALS}, "
                             f"got {input_norm!r}, {residual!r}")
        if residual != "none" and seq_len < 2:
            raise ValueError("PPNet: a constant-velocity residual needs at least 2 input poses")
        self.seq_len = int(seq_len)
        self.hidden = int(hidden)
        self.layers = int(layers)
        self.input_norm = str(input_norm)
        self.residual = str(residual)
        self.lstm = nn.LSTM(POSE_DIM, self.hidden, self.layers, batch_first=True)
        self.fn_mean = nn.Linear(self.seq_len * self.hidden, POSE_DIM)
        self.fn_variance = nn.Linear(self.seq_len * self.hidden, POSE_DIM)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if x.ndim != 3 or x.shape[1] != self.seq_len or x.shape[2] != POSE_DIM:
            raise ValueError(f"PPNet: expected input [B, {self.seq_len}, {POSE_DIM}], got {list(x.shape)}")
        s = None
        if self.input_norm == "step":
            s = window_scale(x)
            x = torch.cat([x[..., :3] / s[:, None, None], x[..., 3:]], -1)
        out, _ = self.lstm(x)
        flat = out.reshape(out.shape[0], self.seq_len * self.hidden)
        mean, logvar = self.fn_mean(flat), self.fn_variance(flat)
        if self.residual == "constant_velocity":
            mean = mean + constant_velocity_torch(x)
        if s is not None:
            mean = torch.cat([mean[:, :3] * s[:, None], mean[:, 3:]], -1)
            logvar = torch.cat([logvar[:, :3] + 2.0 * torch.log(s)[:, None], logvar[:, 3:]], -1)
        return mean, logvar

    def config(self) -> dict[str, Any]:
        return {"seq_len": self.seq_len, "hidden": self.hidden, "layers": self.layers,
                "input_norm": self.input_norm, "residual": self.residual}


def window_scale(x: torch.Tensor) -> torch.Tensor:
    """``s[B]``: the mean distance between consecutive input positions of each window ``x[B, L, 6]``.

    The distance between the positions of ``T_{ref<-k}`` and ``T_{ref<-k+1}`` is the length of the step
    ``k -> k+1`` whatever the reference frame, so ``s`` is the window's mean step length (floored at
    ``STEP_FLOOR``), and it scales with the translations.
    """
    steps = torch.linalg.vector_norm(x[:, 1:, :3] - x[:, :-1, :3], dim=-1)
    return steps.mean(-1).clamp_min(STEP_FLOOR)


def constant_velocity_torch(x: torch.Tensor) -> torch.Tensor:
    """The 6-vector of ``T_last @ inv(T_prev) @ T_last`` for windows ``x[B, L, 6]`` (any reference frame)."""
    R_l = geo.axis_angle_to_matrix_torch(x[:, -1, 3:])
    R_p = geo.axis_angle_to_matrix_torch(x[:, -2, 3:])
    t_l, t_p = x[:, -1, :3, None], x[:, -2, :3, None]
    R_rel = R_p.transpose(-1, -2) @ R_l
    t_rel = R_p.transpose(-1, -2) @ (t_l - t_p)
    R = R_l @ R_rel
    t = R_l @ t_rel + t_l
    return torch.cat([t[..., 0], geo.matrix_to_axis_angle_torch(R)], -1)


def state_dict_shapes(seq_len: int = 20, hidden: int = 8, layers: int = 1) -> dict[str, tuple[int, ...]]:
    """The exact state-dict keys and shapes of a PPNet of this configuration."""
    shapes: dict[str, tuple[int, ...]] = {}
    for layer in range(layers):
        inp = POSE_DIM if layer == 0 else hidden
        shapes[f"lstm.weight_ih_l{layer}"] = (4 * hidden, inp)
        shapes[f"lstm.weight_hh_l{layer}"] = (4 * hidden, hidden)
        shapes[f"lstm.bias_ih_l{layer}"] = (4 * hidden,)
        shapes[f"lstm.bias_hh_l{layer}"] = (4 * hidden,)
    for head in ("fn_mean", "fn_variance"):
        shapes[f"{head}.weight"] = (POSE_DIM, seq_len * hidden)
        shapes[f"{head}.bias"] = (POSE_DIM,)
    return shapes


STATE_DICT_KEYS = tuple(state_dict_shapes())


def ppnet_loss(mean: torch.Tensor, logvar: torch.Tensor, target: torch.Tensor,
               gamma: float = 0.1, k: float = 0.5) -> torch.Tensor:
    """Paper eq. 2, averaged over the batch: ``gamma * sum logvar + (sum (y - mean)^2 / exp(logvar))^k``.

    A tiny constant (1e-12) inside the power keeps the gradient finite at a zero residual.
    """
    resid = ((target - mean) ** 2 * torch.exp(-logvar)).sum(-1)
    return (gamma * logvar.sum(-1) + (resid + 1e-12) ** k).mean()


# ==============================================================================================================
# Phase-3 geometry: relative motions -> window poses, pseudo labels, confidence
# ==============================================================================================================

CENTRALIZE_MODES = ("middle", "first", "start")


def centralize_mode(value: Any) -> str:
    """The reference-frame mode of a ``centralize`` setting: ``true`` -> ``middle``, ``false`` -> ``start``
    (the paper's "without pose centralization"), or one of :data:`CENTRALIZE_MODES` as it is."""
    if isinstance(value, bool):
        return "middle" if value else "start"
    if isinstance(value, str) and value in CENTRALIZE_MODES:
        return value
    raise ValueError(f"centralize must be true or false, or one of {', '.join(CENTRALIZE_MODES)}; got {value!r}")


def centre_index(seq_len: int, centralize: Any) -> int:
    """Index of the window frame the chained poses start from: the middle input frame (``seq_len // 2``) or
    the first one (``first``, and ``start``, whose poses are then re-based on the trajectory's start)."""
    return seq_len // 2 if centralize_mode(centralize) == "middle" else 0


def _cumprod_torch(M: torch.Tensor) -> torch.Tensor:
    """Left-to-right cumulative matrix products along dim -3: ``out_k = M_0 @ M_1 @ ... @ M_k``.

    A Hillis-Steele scan: ``ceil(log2 n)`` batched products instead of ``n`` sequential ones.
    """
    n = M.shape[-3]
    d = 1
    while d < n:
        M = torch.cat([M[..., :d, :, :], M[..., :-d, :, :] @ M[..., d:, :, :]], -3)
        d *= 2
    return M


def _chain_torch(rel: torch.Tensor, centre: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotations ``[..., n+1, 3, 3]`` and translations ``[..., n+1, 3]`` of ``T_{centre<-frame}``.

    Walking out from the centre: ``T_{c<-f} = rel_{c+1} @ ... @ rel_f`` after it and
    ``T_{c<-f} = inv(rel_c) @ ... @ inv(rel_{f+1})`` before it (both as cumulative products).
    """
    n = rel.shape[-2]
    lead = rel.shape[:-2]
    R_rel = geo.axis_angle_to_matrix_torch(rel[..., 3:])
    t_rel = rel[..., :3, None]
    fwd_n, bwd_n = n - centre, centre
    m = max(fwd_n, bwd_n)
    # forward factors rel_{c+1..n} and backward factors inv(rel_c), inv(rel_{c-1}), ..., inv(rel_1)
    Rf, tf = R_rel[..., centre:, :, :], t_rel[..., centre:, :, :]
    Rb = R_rel[..., :centre, :, :].flip(-3).transpose(-1, -2)
    tb = -(Rb @ t_rel[..., :centre, :, :].flip(-3))

    def homog(R: torch.Tensor, t: torch.Tensor, count: int) -> torch.Tensor:
        top = torch.cat([R, t], -1)
        bottom = torch.zeros(top.shape[:-2] + (1, 4), dtype=rel.dtype, device=rel.device)
        bottom[..., 0, 3] = 1.0
        T = torch.cat([top, bottom], -2)
        if count < m:
            pad = torch.eye(4, dtype=rel.dtype, device=rel.device).expand(lead + (m - count, 4, 4))
            T = torch.cat([T, pad], -3)
        return T

    both = _cumprod_torch(torch.stack([homog(Rf, tf, fwd_n), homog(Rb, tb, bwd_n)], 0))
    fwd, bwd = both[0, ..., :fwd_n, :, :], both[1, ..., :bwd_n, :, :].flip(-3)
    centre_T = torch.eye(4, dtype=rel.dtype, device=rel.device).expand(lead + (1, 4, 4))
    T = torch.cat([bwd, centre_T, fwd], -3)
    return T[..., :3, :3], T[..., :3, 3]


def _chain_numpy(rel: np.ndarray, centre: int) -> tuple[np.ndarray, np.ndarray]:
    R_rel = geo.axis_angle_to_matrix(rel[..., 3:])
    t_rel = rel[..., :3]
    n = rel.shape[-2]
    R = np.empty(rel.shape[:-2] + (n + 1, 3, 3))
    t = np.empty(rel.shape[:-2] + (n + 1, 3))
    R[..., centre, :, :] = np.eye(3)
    t[..., centre, :] = 0.0
    for f in range(centre + 1, n + 1):
        R[..., f, :, :] = R[..., f - 1, :, :] @ R_rel[..., f - 1, :, :]
        t[..., f, :] = t[..., f - 1, :] + np.einsum("...ij,...j->...i", R[..., f - 1, :, :], t_rel[..., f - 1, :])
    for f in range(centre - 1, -1, -1):
        R[..., f, :, :] = R[..., f + 1, :, :] @ np.swapaxes(R_rel[..., f, :, :], -1, -2)
        t[..., f, :] = t[..., f + 1, :] - np.einsum("...ij,...j->...i", R[..., f, :, :], t_rel[..., f, :])
    return R, t


def _check_rel(rel: Any, name: str) -> None:
    shape = tuple(rel.shape)
    if len(shape) < 2 or shape[-1] != POSE_DIM or shape[-2] < 1:
        raise ValueError(f"{name}: expected relative motions [..., n, 6], got {list(shape)}")


def _from_origin(R: Any, t: Any, origin: Any) -> tuple[Any, Any]:
    """``origin[..., 4, 4] @ (R, t)`` for every frame: window poses re-based on the trajectory's start."""
    if hasattr(R, "detach"):
        o = torch.as_tensor(origin, dtype=R.dtype, device=R.device)
        Ro, to = o[..., None, :3, :3], o[..., None, :3, 3]
        return Ro @ R, to + (Ro @ t[..., None])[..., 0]
    o = np.asarray(origin, dtype=np.float64)
    Ro, to = o[..., None, :3, :3], o[..., None, :3, 3]
    return Ro @ R, to + np.einsum("...ij,...j->...i", Ro, t)


def window_inputs(rel: Any, centralize: Any = True, origin: Any = None) -> Any:
    """The ``n + 1`` window poses (6-vectors) from ``n`` relative motions ``rel[..., n, 6]``.

    ``rel[..., k-1, :] = vec(inv(G_{k-1}) @ G_k)`` for the frames ``0..n`` before the target. ``middle``
    (``true``): the poses are ``T_{c<-f}`` with ``c = (n + 1) // 2`` (10 for 19 motions); ``first``: relative
    to the window's first frame; ``start`` (``false``): ``origin[..., 4, 4] @ T_{0<-f}``, with ``origin`` the
    pose of the window's first frame relative to the trajectory's start (None: the window starts there).
    torch tensors (differentiable) or numpy arrays (float64) in, same kind out.
    """
    _check_rel(rel, "window_inputs")
    n = rel.shape[-2]
    mode = centralize_mode(centralize)
    centre = centre_index(n + 1, mode)
    if isinstance(rel, np.ndarray) or not hasattr(rel, "detach"):
        rel = np.asarray(rel, dtype=np.float64)
        R, t = _chain_numpy(rel, centre)
        if mode == "start" and origin is not None:
            R, t = _from_origin(R, t, origin)
        return np.concatenate([t, geo.matrix_to_axis_angle(R)], -1)
    R, t = _chain_torch(rel, centre)
    if mode == "start" and origin is not None:
        R, t = _from_origin(R, t, origin)
    return torch.cat([t, geo.matrix_to_axis_angle_torch(R)], -1)


def centralize_relative(rel: Any) -> Any:
    """``rel[B, 19, 6]`` (torch or numpy) -> centred poses ``[B, 20, 6]``: 6-vectors of ``T_{centre<-frame}``.

    ``rel_k = vec(inv(G_{k-1}) @ G_k)`` are the motions between the 20 frames before the target (project
    convention); the centre is index 10, whose pose is the identity (a zero vector).
    """
    return window_inputs(rel, centralize=True)


def uncertainty(logvar: Any) -> Any:
    """``u = sum_j exp(logvar_j)`` over the last axis (torch or numpy)."""
    if hasattr(logvar, "detach"):
        return logvar.exp().sum(-1)
    return np.exp(np.asarray(logvar, dtype=np.float64)).sum(-1)


def confidence(u: Any) -> Any:
    """``1000 ** (-1000 * u)``, computed as ``exp(-1000 * ln(1000) * u)`` (torch, numpy or a float)."""
    c = CONFIDENCE_SLOPE * math.log(CONFIDENCE_BASE)
    if hasattr(u, "detach"):
        return (-c * u).exp()
    if isinstance(u, (float, int)):
        return math.exp(-c * float(u))
    return np.exp(-c * np.asarray(u, dtype=np.float64))


def pseudo_label(model: Any, rel: torch.Tensor, centralize: Any = True,
                 origin: Any = None) -> tuple[torch.Tensor, torch.Tensor]:
    """PPnet's pseudo label for the motion (target-1 -> target) and its uncertainty.

    ``rel[B, seq_len - 1, 6]`` are the relative motions (project convention) between the ``seq_len`` frames
    before the target. The window poses are built as in training (:func:`window_inputs`; ``origin[B, 4, 4]``
    for ``start``: the pose of the window's first frame relative to the trajectory's start), PPnet
    predicts the target's pose ``SE(mean) = T_{c<-t}``, and the label is
    ``vec(inv(T_{c<-t-1}) @ SE(mean)) = vec(T_{t-1<-t})``, i.e. in the same convention as ``rel``.
    Returns ``(label[B, 6], u[B])`` with ``u = sum_j exp(logvar_j)``, in ``rel``'s dtype. Differentiable in
    ``rel`` and in the model's parameters (wrap in ``torch.no_grad()`` for a frozen PPnet).
    """
    _check_rel(rel, "pseudo_label")
    n = rel.shape[-2]
    seq_len = getattr(model, "seq_len", n + 1)
    if n + 1 != seq_len:
        raise ValueError(f"pseudo_label: the model reads {seq_len} poses, so it needs {seq_len - 1} relative "
                         f"motions, got {n}")
    mode = centralize_mode(centralize)
    centre = centre_index(n + 1, mode)
    R, t = _chain_torch(rel, centre)
    if mode == "start" and origin is not None:
        R, t = _from_origin(R, t, origin)
    poses = torch.cat([t, geo.matrix_to_axis_angle_torch(R)], -1)
    p = next(model.parameters())
    mean, logvar = model(poses.to(dtype=p.dtype, device=p.device))
    mean = mean.to(dtype=rel.dtype, device=rel.device)
    logvar = logvar.to(dtype=rel.dtype, device=rel.device)
    R_prev, t_prev = R[..., -1, :, :], t[..., -1, :]
    R_mean = geo.axis_angle_to_matrix_torch(mean[..., 3:])
    R_prev_t = R_prev.transpose(-1, -2)
    R_label = R_prev_t @ R_mean
    t_label = (R_prev_t @ (mean[..., :3] - t_prev)[..., None])[..., 0]
    label = torch.cat([t_label, geo.matrix_to_axis_angle_torch(R_label)], -1)
    return label, uncertainty(logvar)


# ==============================================================================================================
# Windows
# ==============================================================================================================

@dataclass
class Segment:
    """A run of consecutive frames of one trajectory: ``poses[n, 4, 4]`` (camera-to-world) from ``first_frame``."""

    name: str              # e.g. "ground_truth/09" or "orbslam2_unpaired/11#2"
    sequence: str
    poses: np.ndarray
    first_frame: int = 0


@dataclass
class WindowSet:
    """Windows as network-ready 6-vectors (float64), with where each came from.

    ``inputs[W, L, 6]`` and ``targets[W, 6]`` are poses in the window's reference frame (see the module
    docstring); ``refs[W, 4, 4]`` is that frame's camera-to-world pose; ``group[W]`` indexes ``names`` and
    ``sequences``; ``start[W]`` is the frame index of each window's first frame.
    """

    inputs: np.ndarray
    targets: np.ndarray
    refs: np.ndarray
    group: np.ndarray
    start: np.ndarray
    names: list[str]
    sequences: list[str]
    centralize: Any            # the variant's setting (true / false / a mode of CENTRALIZE_MODES)

    def __len__(self) -> int:
        return int(self.inputs.shape[0])

    @property
    def seq_len(self) -> int:
        return int(self.inputs.shape[1])

    def subset(self, idx: Any) -> "WindowSet":
        idx = np.asarray(idx)
        return dataclasses.replace(self, inputs=self.inputs[idx], targets=self.targets[idx], refs=self.refs[idx],
                                   group=self.group[idx], start=self.start[idx])

    def sequence_of(self) -> np.ndarray:
        """The sequence name of every window."""
        return np.asarray(self.sequences, dtype=object)[self.group] if len(self) else np.zeros(0, dtype=object)


def _windows_of(poses: np.ndarray, seq_len: int, centre: int,
                from_start: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = poses.shape[0]
    starts = np.arange(n - seq_len)
    ref = np.broadcast_to(poses[0], (len(starts), 4, 4)).copy() if from_start else poses[starts + centre]
    idx = starts[:, None] + np.arange(seq_len + 1)[None, :]
    P = geo.invert_se3(ref)[:, None] @ poses[idx]
    v = geo.se3_to_vec(P)
    return v[:, :seq_len], v[:, seq_len], ref


def make_windows(segments: Sequence[Segment], seq_len: int = 20, centralize: Any = True) -> WindowSet:
    """Every window of ``seq_len + 1`` consecutive frames inside each segment (none across segments); for
    ``start`` (``centralize: false``) every pose relative to the segment's first pose."""
    centre = centre_index(seq_len, centralize)
    from_start = centralize_mode(centralize) == "start"
    ins, tgs, refs, grp, st = [], [], [], [], []
    for g, seg in enumerate(segments):
        poses = np.asarray(seg.poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ValueError(f"make_windows: segment {seg.name}: expected poses [n, 4, 4], got {list(poses.shape)}")
        if poses.shape[0] <= seq_len:
            continue
        x, y, r = _windows_of(poses, seq_len, centre, from_start)
        ins.append(x)
        tgs.append(y)
        refs.append(r)
        grp.append(np.full(len(x), g, dtype=np.int64))
        st.append(seg.first_frame + np.arange(len(x), dtype=np.int64))
    if ins:
        cat = np.concatenate
        return WindowSet(cat(ins), cat(tgs), cat(refs), cat(grp), cat(st), [s.name for s in segments],
                         [s.sequence for s in segments], centralize)
    return WindowSet(np.zeros((0, seq_len, POSE_DIM)), np.zeros((0, POSE_DIM)), np.zeros((0, 4, 4)),
                     np.zeros(0, np.int64), np.zeros(0, np.int64), [s.name for s in segments],
                     [s.sequence for s in segments], centralize)


def scale_windows(ws: WindowSet, factor: float | np.ndarray) -> WindowSet:
    """The same windows with every translation multiplied by ``factor`` (a scalar or one per window)."""
    f = np.asarray(factor, dtype=np.float64)
    if f.ndim not in (0, 1) or (f.ndim == 1 and len(f) != len(ws)):
        raise ValueError(f"scale_windows: expected a scalar or {len(ws)} factors, got shape {list(f.shape)}")
    inputs = ws.inputs.copy()
    targets = ws.targets.copy()
    if f.ndim == 0:
        inputs[..., :3] *= f
        targets[..., :3] *= f
    else:
        inputs[..., :3] *= f[:, None, None]
        targets[..., :3] *= f[:, None]
    return dataclasses.replace(ws, inputs=inputs, targets=targets)


def split_windows(ws: WindowSet, val_every: int = 10, val_block: int = 250) -> tuple[np.ndarray, np.ndarray]:
    """A deterministic train/validation split by contiguous blocks: ``(train_idx, val_idx)``.

    The windows, in their fixed order, are cut into ``max(val_every, W // val_block)`` contiguous blocks; block
    ``i`` is validation when ``i % val_every == val_every // 2``. Training windows that share a frame with a
    validation window of the same segment are dropped, so no frame is seen by both sets.
    """
    W = len(ws)
    n_blocks = max(val_every, W // max(val_block, 1))
    block = (np.arange(W) * n_blocks) // max(W, 1)
    val = block % val_every == val_every // 2
    if W == 0 or not val.any():
        raise DatasetError(f"only {W} training windows: too few for a validation split "
                           f"(need at least {val_every})")
    L = ws.seq_len
    keep = ~val
    for g in np.unique(ws.group[val]):
        in_g = np.flatnonzero(ws.group == g)
        vs = np.sort(ws.start[in_g][val[in_g]])
        s = ws.start[in_g]
        # training window [s, s+L] shares a frame with validation window [v, v+L] when |s - v| <= L
        overlap = np.searchsorted(vs, s + L, side="right") > np.searchsorted(vs, s - L, side="left")
        keep[in_g[overlap]] = False
    train_idx = np.flatnonzero(keep)
    if len(train_idx) == 0:
        raise DatasetError(f"only {W} windows: nothing left for training after the validation split")
    return train_idx, np.flatnonzero(val)


def median_step(segments: Sequence[Segment]) -> float:
    """Median translation per frame step over all segments (the scale of a set of trajectories)."""
    steps = [np.linalg.norm(geo.absolute_to_relative(np.asarray(s.poses))[:, :3, 3], axis=-1)
             for s in segments if len(s.poses) >= 2]
    if not steps:
        raise DatasetError("no frame steps to measure the scale of")
    return float(np.median(np.concatenate(steps)))


# ==============================================================================================================
# Reading training poses (I/O edge)
# ==============================================================================================================

def _ground_truth_segments(dataset_root: Path, sequences: Sequence[str], skipped: list[str]) -> list[Segment]:
    """Ground-truth poses of ``sequences``: ``KittiOdometry(root).ground_truth(NN)``.

    A root with ``poses/`` but no ``sequences/`` (poses only, e.g. the KITTI ground-truth download) is
    enough for PPnet: its ``poses/NN.txt`` are read directly.
    """
    from motionhint.kitti import KittiOdometry
    from motionhint.trajectory import read_trajectory

    poses_only = (dataset_root / "poses").is_dir() and not (dataset_root / "sequences").is_dir()
    kitti = None if poses_only else KittiOdometry(dataset_root)
    out = []
    for seq in sequences:
        if kitti is not None:
            traj = kitti.ground_truth(seq)
        else:
            path = dataset_root / "poses" / f"{seq}.txt"
            traj = read_trajectory(path, "kitti") if path.is_file() else None
        if traj is None:
            msg = f"{GROUND_TRUTH}/{seq}: no ground-truth poses under {dataset_root}; sequence skipped"
            warnings.warn(msg, stacklevel=3)
            skipped.append(msg)
            continue
        out.append(Segment(f"{GROUND_TRUTH}/{seq}", seq, np.asarray(traj.poses, dtype=np.float64), 0))
    return out


def _read_segments_json(path: Path) -> dict[str, list[tuple[int, int]]]:
    from motionhint.fileio import read_json

    data = read_json(path)
    if not isinstance(data, dict):
        raise FormatError("expected a mapping of sequence -> [[first, last], ...]", path)
    out: dict[str, list[tuple[int, int]]] = {}
    for seq, spans in data.items():
        if not isinstance(spans, list):
            raise FormatError(f"sequence {seq!r}: expected a list of [first, last] pairs", path)
        pairs = []
        for i, span in enumerate(spans):
            ok = (isinstance(span, list) and len(span) == 2
                  and all(isinstance(v, int) and not isinstance(v, bool) for v in span) and 0 <= span[0] <= span[1])
            if not ok:
                raise FormatError(f"sequence {seq!r}, segment {i}: expected [first, last] with "
                                  f"0 <= first <= last, got {span!r}", path)
            pairs.append((span[0], span[1]))
        pairs.sort()
        for (a0, a1), (b0, b1) in zip(pairs, pairs[1:]):
            if b0 <= a1:
                raise FormatError(f"sequence {seq!r}: segments [{a0}, {a1}] and [{b0}, {b1}] overlap", path)
        out[str(seq)] = pairs
    return out


def _imported_segments(root: Path, source: str, sequences: Sequence[str], skipped: list[str]) -> list[Segment]:
    from motionhint.trajectory import read_trajectory

    src = root / source
    seg_path = src / "segments.json"
    if not src.is_dir():
        raise DatasetError(f"no imported trajectories for source '{source}' (run the import stage)", src)
    spans = _read_segments_json(seg_path)
    out = []
    for seq in sequences:
        path = src / f"{seq}.txt"
        if seq not in spans or not path.exists():
            why = "not in segments.json" if seq not in spans else f"{path.name} missing"
            msg = f"{source}/{seq}: {why} (dropped by the quality gate?); sequence skipped"
            warnings.warn(msg, stacklevel=3)
            skipped.append(msg)
            continue
        traj = read_trajectory(path, fmt="kitti-indexed")
        frames = np.asarray(traj.frames, dtype=np.int64)
        poses = np.asarray(traj.poses, dtype=np.float64)
        index = {int(f): i for i, f in enumerate(frames)}
        for k, (first, last) in enumerate(spans[seq]):
            rows = [index.get(f) for f in range(first, last + 1)]
            missing = [f for f, r in zip(range(first, last + 1), rows) if r is None]
            if missing:
                raise DatasetError(f"segment [{first}, {last}] of sequence {seq} (segments.json) lacks frame "
                                   f"{missing[0]}" + (f" and {len(missing) - 1} more" if len(missing) > 1 else ""),
                                   path)
            out.append(Segment(f"{source}/{seq}#{k}", seq, poses[np.asarray(rows)], first))
    return out


def load_segments(setup: Sequence[SetupEntry], dataset_root: str | Path,
                  trajectories_root: str | Path = "data/trajectories") -> tuple[list[Segment], list[str]]:
    """The training segments of a variant's setup, and the messages of the sequences skipped.

    ``ground_truth`` reads ``KittiOdometry(dataset_root).ground_truth(NN)`` (a whole sequence is one
    segment); any other source reads ``<trajectories_root>/<source>/NN.txt`` (kitti-indexed) cut into the
    inclusive frame ranges of ``segments.json``. Sequences missing from a source are skipped with a warning.
    """
    skipped: list[str] = []
    segments: list[Segment] = []
    for entry in setup:
        if entry.source == GROUND_TRUTH:
            segments += _ground_truth_segments(Path(dataset_root), entry.sequences, skipped)
        else:
            segments += _imported_segments(Path(trajectories_root), entry.source, entry.sequences, skipped)
    return segments, skipped


# ==============================================================================================================
# Scale ranges
# ==============================================================================================================

def read_pretrain_metrics(directory: str | Path, systems: Sequence[str], required: bool = True) -> dict[str, dict]:
    """``{system: {"median_step_m": ..., "gt_median_step_m": ...}}`` from ``<directory>/<system>.json``.

    Missing files are errors when ``required``, else left out.
    """
    from motionhint.fileio import read_json

    out = {}
    for s in systems:
        path = Path(directory) / f"{s}.json"
        if not path.exists():
            if required:
                raise DatasetError("pre-training metrics not found (needed by scale_range: auto; run the "
                                   "pretrain stage)", path)
            continue
        data = read_json(path)
        entry = {}
        for key in ("median_step_m", "gt_median_step_m"):
            v = data.get(key) if isinstance(data, dict) else None
            if key == "gt_median_step_m" and v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise FormatError(f"'{key}' must be a positive number, got {v!r}", path)
            entry[key] = float(v)
        out[s] = entry
    return out


def auto_scale_range(system_steps: dict[str, float], train_step: float) -> tuple[float, float]:
    """``[0.5 * min_s r_s, 2 * max_s r_s]`` with ``r_s = system_steps[s] / train_step``."""
    if not system_steps:
        raise ParamsError("scale_range auto: no SSM-VO system to measure the scale of", "params.yaml")
    if not (train_step > 0 and math.isfinite(train_step)):
        raise DatasetError(f"scale_range auto: the training poses have no measurable step ({train_step})")
    ratios = [v / train_step for v in system_steps.values()]
    return 0.5 * min(ratios), 2.0 * max(ratios)


def resolve_scale_range(variant: VariantParams, train_step: float,
                        pretrain: dict[str, dict] | None) -> tuple[float, float] | None:
    """The scale range a variant trains with: None without scale augmentation, given, or ``auto``."""
    if not variant.scale_augmentation:
        return None
    if variant.scale_range == "auto":
        if not pretrain:
            raise ParamsError("scale_range auto needs the pre-training metrics (metrics/pretrain/*.json)",
                              "params.yaml")
        return auto_scale_range({s: m["median_step_m"] for s, m in pretrain.items()}, train_step)
    lo, hi = variant.scale_range
    return float(lo), float(hi)


def system_scales(pretrain: dict[str, dict] | None) -> dict[str, float]:
    """Per SSM-VO system, its scale relative to metric ground truth: ``median_step_m / gt_median_step_m``."""
    out = {}
    for s, m in (pretrain or {}).items():
        if "gt_median_step_m" in m:
            out[s] = m["median_step_m"] / m["gt_median_step_m"]
    return out


def reference_scale(train_step: float, test_step: float, scale_range: tuple[float, float] | None,
                    metric_training: bool) -> float:
    """The factor that brings metric ground-truth test windows to the scale PPnet was trained at.

    The training poses have median step ``train_step`` (metres when ``metric_training``, i.e. every source is
    ground truth; otherwise SLAM units, and the test windows are first brought to ``train_step`` by the ratio
    of median steps). Scale augmentation then centres the training scale on the geometric mean of its range.
    Test errors at this factor measure PPnet where it was trained; the other factors (``eval_scales`` times
    this one, and each SSM-VO system's own scale) show how it fares away from it.
    """
    base = 1.0 if metric_training else train_step / test_step
    if scale_range is not None:
        base *= math.sqrt(scale_range[0] * scale_range[1])
    return base


# ==============================================================================================================
# Training
# ==============================================================================================================

@dataclass
class TrainResult:
    model: Any                      # PPNet with the best-on-validation weights
    history: list[dict[str, float]]
    best_epoch: int
    best_val_loss: float
    seconds: float


def _tensor(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))


def _batched_loss(model: Any, x: torch.Tensor, y: torch.Tensor, gamma: float, k: float,
                  batch: int = 8192) -> float:
    total, n = 0.0, x.shape[0]
    with torch.no_grad():
        for i in range(0, n, batch):
            m, lv = model(x[i:i + batch])
            total += float(ppnet_loss(m, lv, y[i:i + batch], gamma, k)) * min(batch, n - i)
    return total / max(n, 1)


_MIRROR = (-1.0, 1.0, 1.0, 1.0, -1.0, -1.0)


def mirror_windows(x: torch.Tensor, y: torch.Tensor, which: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Windows ``which`` reflected left-right: every pose ``T`` becomes ``M T M`` with ``M = diag(-1, 1, 1)``.

    In 6-vectors: ``tx -> -tx`` and the rotation vector ``r -> (rx, -ry, -rz)`` (``M exp([r]) M =
    exp([det(M) M r])``): the same drive with left and right turns swapped, a window as plausible as the first.
    """
    m = torch.tensor(_MIRROR, dtype=x.dtype)
    f = torch.where(which[:, None], m[None, :], torch.ones_like(m)[None, :])
    return x * f[:, None, :], y * f


def epoch_lr(train_params: TrainParams, epoch: int) -> float:
    """The learning rate of epoch ``epoch`` (1-based): ``lr``, or a cosine from ``lr`` to ``lr * lr_final``."""
    tp = train_params
    if tp.lr_schedule == "constant" or tp.epochs == 1:
        return tp.lr
    w = 0.5 * (1.0 + math.cos(math.pi * (epoch - 1) / (tp.epochs - 1)))
    return tp.lr * (tp.lr_final + (1.0 - tp.lr_final) * w)


def train_ppnet(train: WindowSet, val: WindowSet, model_params: ModelParams, train_params: TrainParams,
                scale_range: tuple[float, float] | None, seed: int = 0, progress: bool | None = None,
                on_epoch: Callable[[int, dict[str, float]], None] | None = None) -> TrainResult:
    """Train PPnet with Adam on eq. 2; return the weights of the epoch with the lowest validation loss.

    Every training window gets a fresh scale factor (uniform in ``scale_range``) each epoch; the validation
    windows get one factor each, drawn once. The initial weights come from ``torch.manual_seed(seed)``, the
    data order and the factors from a generator seeded with ``seed``: same seed, same weights (on CPU, bit
    for bit). ``on_epoch(epoch, {"train_loss", "val_loss"})`` is called after each epoch (1-based). Training
    runs on ``train_params.threads`` intra-op threads.
    """
    from motionhint.runtime import torch_threads

    with torch_threads(train_params.threads):
        return _train_ppnet(train, val, model_params, train_params, scale_range, seed, progress, on_epoch)


def _train_ppnet(train: WindowSet, val: WindowSet, model_params: ModelParams, train_params: TrainParams,
                 scale_range: tuple[float, float] | None, seed: int = 0, progress: bool | None = None,
                 on_epoch: Callable[[int, dict[str, float]], None] | None = None) -> TrainResult:
    if len(train) == 0 or len(val) == 0:
        raise DatasetError(f"PPnet training needs windows: got {len(train)} training and {len(val)} validation")
    if train.seq_len != model_params.seq_len:
        raise ValueError(f"train_ppnet: windows have {train.seq_len} inputs, the model reads {model_params.seq_len}")
    tp = train_params
    progress = tp.progress if progress is None else progress
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = PPNet(model_params.seq_len, model_params.hidden, model_params.layers, model_params.input_norm,
                      model_params.residual)
    gen = torch.Generator().manual_seed(int(seed))
    val_gen = torch.Generator().manual_seed(int(seed) + 1)
    X, Y = _tensor(train.inputs), _tensor(train.targets)
    Xv, Yv = _tensor(val.inputs), _tensor(val.targets)
    if scale_range is not None:
        lo, hi = scale_range
        fv = lo + (hi - lo) * torch.rand(len(val), generator=val_gen, dtype=torch.float64)
        fv = fv.to(torch.float32)
        Xv = Xv.clone()
        Yv = Yv.clone()
        Xv[..., :3] *= fv[:, None, None]
        Yv[:, :3] *= fv[:, None]
    opt = torch.optim.Adam(model.parameters(), lr=tp.lr, betas=tuple(tp.betas))
    n = len(train)
    best = (math.inf, 0, copy.deepcopy(model.state_dict()))
    history = []
    t0 = time.perf_counter()
    from tqdm import tqdm

    bar = tqdm(range(1, tp.epochs + 1), desc="ppnet", unit="epoch", disable=not progress, leave=False)
    for epoch in bar:
        model.train()
        for group in opt.param_groups:
            group["lr"] = epoch_lr(tp, epoch)
        order = torch.randperm(n, generator=gen)
        if scale_range is not None:
            f = (lo + (hi - lo) * torch.rand(n, generator=gen, dtype=torch.float64)).to(torch.float32)
        if tp.mirror:
            flip = torch.rand(n, generator=gen) < 0.5
        total = 0.0
        for i in range(0, n, tp.batch_size):
            idx = order[i:i + tp.batch_size]
            x, y = X[idx], Y[idx]
            if tp.mirror:
                x, y = mirror_windows(x, y, flip[idx])
            if scale_range is not None:
                fb = f[idx]
                x = torch.cat([x[..., :3] * fb[:, None, None], x[..., 3:]], -1)
                y = torch.cat([y[:, :3] * fb[:, None], y[:, 3:]], -1)
            mean, logvar = model(x)
            loss = ppnet_loss(mean, logvar, y, tp.gamma, tp.k)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        model.eval()
        train_loss = total / n
        val_loss = _batched_loss(model, Xv, Yv, tp.gamma, tp.k)
        if not math.isfinite(train_loss):
            raise MotionHintError(f"PPnet training diverged at epoch {epoch} (loss {train_loss})")
        rec = {"train_loss": train_loss, "val_loss": val_loss}
        history.append({"epoch": epoch, **rec})
        if val_loss < best[0]:
            best = (val_loss, epoch, copy.deepcopy(model.state_dict()))
        bar.set_postfix(train=f"{train_loss:.4f}", val=f"{val_loss:.4f}", best=best[1])
        if on_epoch is not None:
            on_epoch(epoch, rec)
    bar.close()
    model.load_state_dict(best[2])
    model.eval()
    return TrainResult(model, history, best[1], best[0], time.perf_counter() - t0)


# ==============================================================================================================
# Evaluation
# ==============================================================================================================

def predict(model: Any, inputs: np.ndarray, batch: int = 8192) -> tuple[np.ndarray, np.ndarray]:
    """``(mean[W, 6], logvar[W, 6])`` of PPnet on ``inputs[W, L, 6]`` (float64 out, no gradients)."""
    means, logvars = [], []
    model.eval()
    with torch.no_grad():
        for i in range(0, len(inputs), batch):
            m, lv = model(_tensor(inputs[i:i + batch]))
            means.append(m.double().numpy())
            logvars.append(lv.double().numpy())
    if not means:
        return np.zeros((0, POSE_DIM)), np.zeros((0, POSE_DIM))
    return np.concatenate(means), np.concatenate(logvars)


def _pose_errors(pred: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position distance and rotation angle (degrees) between 4x4 poses in the same frame."""
    dt = np.linalg.norm(pred[..., :3, 3] - true[..., :3, 3], axis=-1)
    dR = np.swapaxes(true[..., :3, :3], -1, -2) @ pred[..., :3, :3]
    return dt, np.degrees(geo.rotation_angle(dR))


def constant_velocity(inputs: np.ndarray) -> np.ndarray:
    """The constant-velocity prediction ``T_{ref<-t} = T_{ref<-t-1} @ rel_{t-1}`` (4x4) of each window."""
    last = geo.vec_to_se3(inputs[:, -1])
    prev = geo.vec_to_se3(inputs[:, -2])
    return last @ (geo.invert_se3(prev) @ last)


def _spearman(a: np.ndarray, b: np.ndarray) -> float | None:
    from scipy.stats import spearmanr

    if len(a) < 3 or np.all(a == a[0]) or np.all(b == b[0]):
        return None
    r = spearmanr(a, b).statistic
    return None if not np.isfinite(r) else float(r)


def _mean_or_none(x: np.ndarray) -> float | None:
    return float(np.mean(x)) if len(x) else None


def evaluate_windows(model: Any, ws: WindowSet, factor: float = 1.0, threshold: float = 0.825,
                     gamma: float = 0.1, k: float = 0.5) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Next-pose errors of PPnet and of the constant-velocity model on ``ws`` scaled by ``factor``.

    Translation errors are divided by ``factor`` (reported in the units of ``ws``, metres for ground truth).
    Returns the summary and the per-window arrays (``trans_err``, ``rot_err``, ``cv_trans_err``,
    ``cv_rot_err``, ``u``, ``kept``, ``mean``).
    """
    if len(ws) == 0:
        raise DatasetError("no test windows to evaluate PPnet on")
    sw = scale_windows(ws, factor)
    mean, logvar = predict(model, sw.inputs)
    true = geo.vec_to_se3(sw.targets)
    te, re = _pose_errors(geo.vec_to_se3(mean), true)
    cte, cre = _pose_errors(constant_velocity(sw.inputs), true)
    te, cte = te / factor, cte / factor
    u = np.exp(logvar).sum(-1)
    kept = confidence(u) > threshold
    var = np.exp(logvar)
    sq = (sw.targets - mean) ** 2
    nll = 0.5 * (logvar + sq / var + math.log(2 * math.pi)).sum(-1)
    loss = gamma * logvar.sum(-1) + (np.sum(sq / var, -1) + 1e-12) ** k
    summary = {
        "factor": float(factor),
        "trans_err_m": float(np.mean(te)),
        "rot_err_deg": float(np.mean(re)),
        "trans_err_median_m": float(np.median(te)),
        "rot_err_median_deg": float(np.median(re)),
        "cv_trans_err_m": float(np.mean(cte)),
        "cv_rot_err_deg": float(np.mean(cre)),
        "cv_trans_err_median_m": float(np.median(cte)),
        "cv_rot_err_median_deg": float(np.median(cre)),
        "nll": float(np.mean(nll)),
        "loss": float(np.mean(loss)),
        "mean_uncertainty": float(np.mean(u)),
        "median_uncertainty": float(np.median(u)),
        "pass_rate": float(np.mean(kept)),
        "spearman_u_trans_err": _spearman(u, te),
        "spearman_u_rot_err": _spearman(u, re),
        "kept_trans_err_m": _mean_or_none(te[kept]),
        "rejected_trans_err_m": _mean_or_none(te[~kept]),
        "kept_rot_err_deg": _mean_or_none(re[kept]),
        "rejected_rot_err_deg": _mean_or_none(re[~kept]),
        "windows": len(ws),
    }
    arrays = {"trans_err": te, "rot_err": re, "cv_trans_err": cte, "cv_rot_err": cre, "u": u, "kept": kept,
              "mean": mean}
    return _finite(summary), arrays


def _finite(d: dict[str, Any]) -> dict[str, Any]:
    """NaN/inf (e.g. an overflowing NLL) become None, so that the metrics stay valid JSON."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def _scale_key(f: float) -> str:
    return "x" + f"{f:g}".replace(".", "_")


def evaluate_ppnet(model: Any, test: WindowSet, reference: float, train_params: TrainParams,
                   sys_scales: dict[str, float] | None = None) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The metrics of a trained PPnet on metric ground-truth test windows.

    The top level is at ``reference`` (see :func:`reference_scale`), with per-sequence figures; ``scales`` holds
    the same figures at ``reference * eval_scales`` (keys ``x0_5``, ``x2``) and at each SSM-VO system's scale
    relative to metric ground truth (keys = system names). Translation errors are always in metres.
    """
    tp = train_params
    top, arrays = evaluate_windows(model, test, reference, tp.threshold, tp.gamma, tp.k)
    seqs = test.sequence_of()
    per_seq = {}
    for s in sorted(set(seqs.tolist())):
        m = seqs == s
        per_seq[s] = {
            "windows": int(m.sum()),
            "trans_err_m": float(np.mean(arrays["trans_err"][m])),
            "rot_err_deg": float(np.mean(arrays["rot_err"][m])),
            "cv_trans_err_m": float(np.mean(arrays["cv_trans_err"][m])),
            "cv_rot_err_deg": float(np.mean(arrays["cv_rot_err"][m])),
            "pass_rate": float(np.mean(arrays["kept"][m])),
        }
    scales: dict[str, Any] = {}
    for f in tp.eval_scales:
        scales[_scale_key(f)], _ = evaluate_windows(model, test, reference * f, tp.threshold, tp.gamma, tp.k)
        scales[_scale_key(f)]["relative_factor"] = float(f)
    for name, f in (sys_scales or {}).items():
        scales[name], _ = evaluate_windows(model, test, f, tp.threshold, tp.gamma, tp.k)
        scales[name]["relative_factor"] = float(f / reference)
    top["per_sequence"] = per_seq
    top["scales"] = scales
    top["reference_scale"] = float(reference)
    top["threshold"] = tp.threshold
    top["trans_err_vs_cv"] = top["trans_err_m"] / top["cv_trans_err_m"] if top["cv_trans_err_m"] else None
    return top, arrays


# ==============================================================================================================
# Checkpoints (I/O edge)
# ==============================================================================================================

def save_ppnet(directory: str | Path, model: Any, info: dict[str, Any]) -> None:
    """Write ``<directory>/ppnet.pth`` (a plain state dict) and ``<directory>/ppnet.json`` (its config).

    ``info`` should hold at least ``centralize`` and ``scale_range_used``; the model's shape is added.
    """
    from motionhint.fileio import atomic_path, write_json

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().clone().contiguous() for k, v in model.state_dict().items()}
    with atomic_path(directory / "ppnet.pth") as tmp:
        torch.save(state, tmp)
    meta = {"format": FORMAT_VERSION, **model.config(), "centre_index": centre_index(
        model.seq_len, info.get("centralize", True)), **info}
    write_json(directory / "ppnet.json", meta)


def _infer_config(state: dict[str, Any], path: Path) -> dict[str, int]:
    w = state.get("lstm.weight_hh_l0")
    fm = state.get("fn_mean.weight")
    if w is None or fm is None or w.ndim != 2 or fm.ndim != 2 or w.shape[1] == 0:
        raise CheckpointError("not a PPnet state dict (needs lstm.weight_hh_l0 and fn_mean.weight)", path)
    hidden = int(w.shape[1])
    layers = len([k for k in state if re.fullmatch(r"lstm\.weight_ih_l\d+", k)])
    if fm.shape[1] % hidden:
        raise CheckpointError(f"fn_mean.weight has {fm.shape[1]} inputs, not a multiple of the hidden size "
                              f"{hidden}", path)
    return {"seq_len": int(fm.shape[1]) // hidden, "hidden": hidden, "layers": max(layers, 1)}


def read_ppnet_info(path: str | Path) -> dict[str, Any]:
    """The ``ppnet.json`` beside a checkpoint (``path`` is the folder or the ``.pth``); {} when absent."""
    from motionhint.fileio import read_json

    path = Path(path)
    meta = (path if path.is_dir() else path.parent) / "ppnet.json"
    if not meta.exists():
        return {}
    info = read_json(meta)
    if not isinstance(info, dict):
        raise FormatError("expected a JSON object", meta)
    return info


def load_ppnet(path: str | Path) -> Any:
    """Load a PPNet from ``ppnet.pth`` (or the folder holding it); ``weights_only`` loading.

    The shape comes from ``ppnet.json`` when present, else from the tensors (so the authors' released state
    dicts load; a ``module.`` prefix from DataParallel is accepted). Wrong keys, wrong shapes, a truncated
    or non-checkpoint file raise :class:`CheckpointError` naming the file.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "ppnet.pth"
    if not path.exists():
        raise CheckpointError("PPnet checkpoint not found", path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, pickle garbage, unsafe objects...
        raise CheckpointError(f"cannot read the checkpoint ({type(e).__name__}: {str(e).splitlines()[0][:200]})",
                              path) from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError("expected a state dict of tensors", path)
    if state and all(k.startswith("module.") for k in state):
        state = {k[len("module."):]: v for k, v in state.items()}
    info = read_ppnet_info(path)
    cfg = {k: int(info[k]) for k in ("seq_len", "hidden", "layers") if k in info} or _infer_config(state, path)
    form = {}
    for key, allowed in (("input_norm", INPUT_NORMS), ("residual", RESIDUALS)):
        if key in info:          # absent (the released weights, older checkpoints): the paper's form
            if info[key] not in allowed:
                raise CheckpointError(f"ppnet.json: {key} must be one of {', '.join(allowed)}, got {info[key]!r}",
                                      path)
            form[key] = str(info[key])
    expected = state_dict_shapes(**cfg)
    missing = [k for k in expected if k not in state]
    extra = [k for k in state if k not in expected]
    if missing or extra:
        parts = []
        if missing:
            parts.append("missing " + ", ".join(missing))
        if extra:
            parts.append("unexpected " + ", ".join(extra))
        raise CheckpointError("wrong keys for a PPnet: " + "; ".join(parts), path)
    for k, shape in expected.items():
        if tuple(state[k].shape) != shape:
            raise CheckpointError(f"{k}: shape {list(state[k].shape)}, expected {list(shape)} "
                                  f"(seq_len {cfg['seq_len']}, hidden {cfg['hidden']})", path)
        if not torch.isfinite(state[k]).all():
            raise CheckpointError(f"{k}: non-finite weights", path)
    model = PPNet(**cfg, **form)
    model.load_state_dict({k: v.float() for k, v in state.items()})
    model.eval()
    return model


# ==============================================================================================================
# The figure (like the paper's Fig. 4)
# ==============================================================================================================

def predicted_positions(ws: WindowSet, mean: np.ndarray, factor: float) -> np.ndarray:
    """World positions ``[W, 3]`` of PPnet's next-pose predictions made on windows scaled by ``factor``."""
    t_ref = mean[:, :3] / factor
    return np.einsum("wij,wj->wi", ws.refs[:, :3, :3], t_ref) + ws.refs[:, :3, 3]


def prediction_figure(gt_positions: np.ndarray, pred_positions: np.ndarray, u: np.ndarray,
                      title: str = "") -> "Figure":
    """GT path (black, top view x-z) with predicted next positions coloured by uncertainty (redder = larger)."""
    from matplotlib.colors import LogNorm, Normalize
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 6.0), dpi=120)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(gt_positions[:, 0], gt_positions[:, 2], color="black", lw=0.6, label="ground truth", zorder=3)
    u = np.asarray(u, dtype=np.float64)
    pos = u[u > 0]
    norm = LogNorm(vmin=pos.min(), vmax=max(pos.max(), pos.min() * 1.0001)) if len(pos) == len(u) and len(u) \
        else Normalize()
    order = np.argsort(u)       # the most uncertain points on top
    sc = ax.scatter(pred_positions[order, 0], pred_positions[order, 2], c=u[order], cmap="RdYlBu_r", norm=norm,
                    s=5, linewidths=0, zorder=2, label="PPnet next position")
    fig.colorbar(sc, ax=ax, label="uncertainty u = sum exp(logvar)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


# ==============================================================================================================
# A whole variant: read, train, evaluate (what the stage runs)
# ==============================================================================================================

@dataclass
class VariantResult:
    model: Any
    info: dict[str, Any]             # what ppnet.json holds
    metrics: dict[str, Any]          # what metrics/ppnet/<variant>.json holds
    figure: Any                      # matplotlib Figure
    history: list[dict[str, float]]
    skipped: list[str]


def run_variant(name: str, params: PPnetParams, seed: int, dataset_root: str | Path,
                test_sequences: Sequence[str], trajectories_root: str | Path = "data/trajectories",
                pretrain_dir: str | Path = "metrics/pretrain", progress: bool | None = None,
                on_epoch: Callable[[int, dict[str, float]], None] | None = None) -> VariantResult:
    """Train and evaluate PPnet variant ``name``; nothing is written (the caller writes the results)."""
    if name not in params.variants:
        raise ParamsError(f"ppnet.variants: no variant '{name}' (known: {', '.join(sorted(params.variants))})",
                          "params.yaml")
    variant = params.variants[name]
    mp, tp = params.model, params.train
    segments, skipped = load_segments(variant.setup, dataset_root, trajectories_root)
    windows = make_windows(segments, mp.seq_len, variant.centralize)
    if len(windows) == 0:
        srcs = ", ".join(f"{e.source}: {' '.join(e.sequences)}" for e in variant.setup)
        raise DatasetError(f"ppnet variant '{name}': no training windows of {mp.seq_len + 1} consecutive frames "
                           f"in {srcs}" + (f" ({len(skipped)} sequences skipped)" if skipped else ""))
    train_step = median_step(segments)
    need_pretrain = variant.scale_augmentation and variant.scale_range == "auto"
    pretrain = read_pretrain_metrics(pretrain_dir, tp.auto_systems, required=need_pretrain)
    scale_range = resolve_scale_range(variant, train_step, pretrain)
    train_idx, val_idx = split_windows(windows, tp.val_every, tp.val_block)
    result = train_ppnet(windows.subset(train_idx), windows.subset(val_idx), mp, tp, scale_range, seed,
                         progress, on_epoch)

    test_segments, test_skipped = load_segments([SetupEntry(GROUND_TRUTH, list(test_sequences))], dataset_root)
    skipped += test_skipped
    test = make_windows(test_segments, mp.seq_len, variant.centralize)
    if len(test) == 0:
        raise DatasetError(f"no ground-truth test windows in sequences {', '.join(test_sequences)} under "
                           f"{dataset_root}")
    test_step = median_step(test_segments)
    metric = all(e.source == GROUND_TRUTH for e in variant.setup)
    ref = reference_scale(train_step, test_step, scale_range, metric)
    metrics, arrays = evaluate_ppnet(result.model, test, ref, tp, system_scales(pretrain))

    fig_seq = tp.figure_sequence
    seg_ids = [i for i, s in enumerate(test.sequences) if s == fig_seq]
    if not seg_ids:
        raise ParamsError(f"ppnet.train.figure_sequence: '{fig_seq}' is not among the test sequences with "
                          f"ground truth ({', '.join(test.sequences)})", "params.yaml")
    mask = np.isin(test.group, seg_ids)
    gt_pos = test_segments[seg_ids[0]].poses[:, :3, 3]
    pred_pos = predicted_positions(test.subset(np.flatnonzero(mask)), arrays["mean"][mask], ref)
    figure = prediction_figure(
        gt_pos, pred_pos, arrays["u"][mask],
        f"PPnet '{name}', sequence {fig_seq} (inputs x{ref:.3g})\nmean next-position error "
        f"{np.mean(arrays['trans_err'][mask]):.3f} m, constant velocity {np.mean(arrays['cv_trans_err'][mask]):.3f} m")

    info = {
        "variant": name,
        "centralize": variant.centralize,
        "centralize_mode": centralize_mode(variant.centralize),
        "scale_augmentation": variant.scale_augmentation,
        "scale_range_used": None if scale_range is None else list(scale_range),
        "threshold": tp.threshold,
        "train_median_step": train_step,
        "best_epoch": result.best_epoch,
        "input": "6-vectors [tx,ty,tz,rx,ry,rz] of T_{ref<-frame}; ref = index centre_index of the window",
    }
    metrics.update({
        "variant": name,
        "centralize": variant.centralize,
        "scale_augmentation": variant.scale_augmentation,
        "input_norm": mp.input_norm,
        "residual": mp.residual,
        "scale_range": variant.scale_range if isinstance(variant.scale_range, str) else list(variant.scale_range),
        "scale_range_used": info["scale_range_used"],
        "system_scales": system_scales(pretrain),
        "train_windows": int(len(train_idx)),
        "val_windows": int(len(val_idx)),
        "train_median_step": train_step,
        "test_median_step_m": test_step,
        "best_epoch": result.best_epoch,
        "best_val_loss": result.best_val_loss,
        "epochs": tp.epochs,
        "train_seconds": result.seconds,
        "skipped": skipped,
    })
    return VariantResult(result.model, info, metrics, figure, result.history, skipped)
