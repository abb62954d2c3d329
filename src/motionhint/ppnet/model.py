"""The PPnet network: :class:`PPNet`, its two recipe switches, its state-dict layout and its loss.

Model
    One LSTM layer (input 6, hidden 8, batch-first) reads the 20 input poses; its whole output sequence
    (20 x 8 = 160 numbers) is flattened and fed to two parallel linear heads 160 -> 6 without activation:
    ``fn_mean`` (the next pose as a 6-vector) and ``fn_variance`` (its per-dimension log-variance). The
    parameter names (``lstm.*``, ``fn_mean.*``, ``fn_variance.*``) and shapes are those of the authors'
    released state dicts, which therefore load with :func:`~motionhint.ppnet.checkpoints.load_ppnet`.

Recipe switches (``ppnet.model``)
    ``input_norm: step`` divides each window's translations by its own mean step length and scales the
    prediction back (variance by its square), so that one PPnet serves poses of any scale exactly alike;
    ``residual: constant_velocity`` makes the heads a correction of the constant-velocity pose, added to its
    6-vector in the window's reference frame, and ``residual: constant_velocity_local`` one composed on its
    right, in the frame of the predicted camera itself (a change of speed is then one number, whatever the
    heading); ``features: steps`` feeds the LSTM the window's frame-to-frame motions instead of its poses.
    All keep the parameters of the paper's form (``none`` / ``poses``, the released weights' form);
    ``ppnet.json`` records them and
    :func:`~motionhint.ppnet.checkpoints.load_ppnet` rebuilds the same form, so phase 3
    (:func:`~motionhint.ppnet.labels.pseudo_label`) applies them unchanged. With ``input_norm: step`` scale
    augmentation changes nothing but rounding.

Loss (paper eq. 2)
    ``gamma * sum_j logvar_j + (sum_j (y_j - mean_j)^2 / exp(logvar_j))^k`` averaged over the batch,
    ``gamma = 0.1``, ``k = 0.5``.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from motionhint import geometry as geo

__all__ = ["POSE_DIM", "INPUT_NORMS", "RESIDUALS", "FEATURES", "STEP_FLOOR", "PPNet", "window_scale",
    "constant_velocity_torch", "step_features", "state_dict_shapes", "STATE_DICT_KEYS", "ppnet_loss"]

POSE_DIM = 6
INPUT_NORMS = ("none", "step")
RESIDUALS = ("none", "constant_velocity", "constant_velocity_local")
FEATURES = ("poses", "steps")
STEP_FLOOR = 1e-9          # a window whose mean step is below this (a standing camera) is divided by it instead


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
      units of ``s`` when normalised) to the constant-velocity prediction ``T_cv = T_last @ inv(T_prev) @
      T_last`` of the window; an untrained head (near zero) starts at constant velocity.
    * ``residual="constant_velocity_local"``: the prediction is ``T_cv @ D``, ``D = [R(r) | t]`` from the
      heads' 6-vector ``[t, r]``: a correction in the frame of the constant-velocity camera (forward, left,
      up of the vehicle), so the same braking or steering is the same correction whichever way the window
      points. Zero heads give ``T_cv`` as well.
    * ``features="steps"``: the LSTM reads, at input ``k``, the motion ``inv(T_{k-1}) @ T_k`` (translation
      in units of ``s`` when normalised, rotation as ``vee`` of its skew part, ``sin(angle) * axis``) and
      zeros at ``k = 0``, instead of the pose ``T_k`` itself. With ``constant_velocity_local`` the
      prediction is then the same pose whatever the window's reference frame (centralization changes
      only rounding).
    """

    def __init__(self, seq_len: int = 20, hidden: int = 8, layers: int = 1, input_norm: str = "none",
                 residual: str = "none", features: str = "poses"):
        super().__init__()
        if seq_len < 1 or hidden < 1 or layers < 1:
            raise ValueError(f"PPNet: seq_len, hidden, layers must be positive, got {seq_len}, {hidden}, {layers}")
        if input_norm not in INPUT_NORMS or residual not in RESIDUALS or features not in FEATURES:
            raise ValueError(f"PPNet: input_norm must be one of {INPUT_NORMS}, residual one of {RESIDUALS} and "
                             f"features one of {FEATURES}, got {input_norm!r}, {residual!r}, {features!r}")
        if residual != "none" and seq_len < 2:
            raise ValueError("PPNet: a constant-velocity residual needs at least 2 input poses")
        self.seq_len = int(seq_len)
        self.hidden = int(hidden)
        self.layers = int(layers)
        self.input_norm = str(input_norm)
        self.residual = str(residual)
        self.features = str(features)
        self.lstm = nn.LSTM(POSE_DIM, self.hidden, self.layers, batch_first=True)
        self.fn_mean = nn.Linear(self.seq_len * self.hidden, POSE_DIM)
        self.fn_variance = nn.Linear(self.seq_len * self.hidden, POSE_DIM)

    def forward(self, x: torch.Tensor, steps: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``steps``: this batch's :meth:`lstm_inputs` when already computed (training caches them)."""
        if x.ndim != 3 or x.shape[1] != self.seq_len or x.shape[2] != POSE_DIM:
            raise ValueError(f"PPNet: expected input [B, {self.seq_len}, {POSE_DIM}], got {list(x.shape)}")
        s = None
        if self.input_norm == "step":
            s = window_scale(x)
            x = torch.cat([x[..., :3] / s[:, None, None], x[..., 3:]], -1)
        R = None
        if self.features == "steps" and steps is None:
            R = geo.axis_angle_to_matrix_torch(x[..., 3:])
            steps = step_features(x, R)
        out, _ = self.lstm(x if self.features == "poses" else steps)
        flat = out.reshape(out.shape[0], self.seq_len * self.hidden)
        mean, logvar = self.fn_mean(flat), self.fn_variance(flat)
        if self.residual == "constant_velocity":
            mean = mean + constant_velocity_torch(x)
        elif self.residual == "constant_velocity_local":
            R2 = geo.axis_angle_to_matrix_torch(x[:, -2:, 3:]) if R is None else R[:, -2:]
            mean = _compose_local(x, R2, mean)
        if s is not None:
            mean = torch.cat([mean[:, :3] * s[:, None], mean[:, 3:]], -1)
            logvar = torch.cat([logvar[:, :3] + 2.0 * torch.log(s)[:, None], logvar[:, 3:]], -1)
        return mean, logvar

    def lstm_inputs(self, x: torch.Tensor) -> torch.Tensor | None:
        """What the LSTM reads for windows ``x`` when ``features="steps"`` (else None): ``forward(x, steps=...)``
        then skips computing them. With ``input_norm="step"`` they do not change with the windows' scale."""
        if self.features != "steps":
            return None
        if self.input_norm == "step":
            x = torch.cat([x[..., :3] / window_scale(x)[:, None, None], x[..., 3:]], -1)
        return step_features(x)

    def config(self) -> dict[str, Any]:
        return {"seq_len": self.seq_len, "hidden": self.hidden, "layers": self.layers,
                "input_norm": self.input_norm, "residual": self.residual, "features": self.features}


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
    R, t = _constant_velocity_pose(x, geo.axis_angle_to_matrix_torch(x[:, -1, 3:]),
                                   geo.axis_angle_to_matrix_torch(x[:, -2, 3:]))
    return torch.cat([t[..., 0], geo.matrix_to_axis_angle_torch(R)], -1)


def _constant_velocity_pose(x: torch.Tensor, R_l: torch.Tensor, R_p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(R[B, 3, 3], t[B, 3, 1])`` of ``T_last @ inv(T_prev) @ T_last``; ``R_l``, ``R_p``: the last two rotations."""
    t_l, t_p = x[:, -1, :3, None], x[:, -2, :3, None]
    R_rel = R_p.transpose(-1, -2) @ R_l
    t_rel = R_p.transpose(-1, -2) @ (t_l - t_p)
    return R_l @ R_rel, R_l @ t_rel + t_l


def step_features(x: torch.Tensor, R: torch.Tensor | None = None) -> torch.Tensor:
    """``[B, L, 6]``: zeros, then for ``k >= 1`` the motion ``inv(T_{k-1}) @ T_k`` of windows ``x[B, L, 6]``.

    Translation ``R_{k-1}^T (t_k - t_{k-1})``; rotation ``vee`` of the skew part of ``R_{k-1}^T R_k``
    (``sin(angle) * axis``: the axis-angle to third order at a frame's few degrees, and no log map). ``R``:
    the rotation matrices of ``x`` when already computed. The motions do not depend on the reference frame.
    """
    if R is None:
        R = geo.axis_angle_to_matrix_torch(x[..., 3:])
    Rp = R[:, :-1].transpose(-1, -2)
    t = (Rp @ (x[:, 1:, :3] - x[:, :-1, :3])[..., None])[..., 0]
    w = geo.vee_torch(Rp @ R[:, 1:])
    first = torch.zeros_like(x[:, :1])
    return torch.cat([first, torch.cat([t, w], -1)], 1)


def _compose_local(x: torch.Tensor, R: torch.Tensor, corr: torch.Tensor) -> torch.Tensor:
    """The 6-vector of ``T_cv @ [R(r) | t]`` for windows ``x`` (``R``: the rotations of their last two poses)
    and corrections ``[t, r]``."""
    R_cv, t_cv = _constant_velocity_pose(x, R[:, -1], R[:, -2])
    R_out = R_cv @ geo.axis_angle_to_matrix_torch(corr[:, 3:])
    t_out = R_cv @ corr[:, :3, None] + t_cv
    return torch.cat([t_out[..., 0], geo.matrix_to_axis_angle_torch(R_out)], -1)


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
