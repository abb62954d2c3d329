"""The two SSM-VO systems behind one interface, as the trainer and the MotionHint fine-tuner drive them.

``build_system(name, cfg)`` returns a :class:`System` (an ``nn.Module``):

* ``forward(batch) -> SystemOutput`` - the system's own self-supervised loss ``L_origin`` on a batch of
  three-frame snippets ``[t-1, t, t+1]``, plus the predicted motions t-1 -> t and t -> t+1.
* ``predict_depth(images) -> (B, 1, H, W)`` depth of single frames; ``predict_relative(a, b) -> (B, 6)``
  the motion of frame ``b`` in frame ``a`` (no gradients; call them in eval mode).
* ``save(out_dir)`` / ``load(in_dir, cfg=None)`` - the system's native checkpoint layout (see
  :mod:`motionhint.ssmvo.checkpoints`) plus ``system.json`` holding the :class:`SystemConfig`.

Batch (``forward``):
    ``images``      ``(B, 3, 3, H, W)`` float in [0, 1], frames ``[t-1, t, t+1]`` - what the losses compare;
    ``images_aug``  optional, same shape - colour-augmented copies, what the networks see;
    ``K``           ``(B, 3, 3)`` (or ``(B, 4, 4)``) intrinsics at ``(H, W)``; ``K_inv`` optional.
``H`` and ``W`` must be multiples of 32.

Motions are project 6-vectors ``[t, axis-angle]`` of ``rel = inv(G_a) @ G_b`` (docs/architecture.md). Both
pose networks predict, for the ordered pair ``(a, b)``, the transform ``M`` that maps points of frame ``a``
into frame ``b`` (MonoDepth2: ``M = T(t) R(axisangle)``; SC-Depth: ``M = [R_euler | t]``), so
``rel = inv(M)``.

Per-sample losses: ``SystemOutput.sample_loss`` is each sample's own ``L_origin`` (its photometric,
smoothness and - for SC-Depth - geometry terms computed over that sample alone); MotionHint's Pose Manager
compares these values. For MonoDepth2 ``loss == sample_losses.mean()`` exactly; SC-Depth pools its masked
means over the batch (as SC-SfMLearner), so there the two agree only when every sample has as many valid
pixels.

Source weights (``SystemOutput.source_weights``, rows sum to 1), what the fine-tuner weights the two motion
errors with: MonoDepth2 - per sample, the fraction of pixels (over all loss scales) whose per-pixel minimum
came from source t-1 / t+1, an auto-masked pixel counting for the source whose un-warped image won (as
MotionHint gives every pixel the motion error of its chosen source); SC-Depth - the share of valid pixels
of the two warps between t and t-1 (both directions) against those between t and t+1 (0.5 each when no
pixel is valid).

Terms (``SystemOutput.terms``): ``photometric``, ``smoothness`` (and SC-Depth's ``geometry``) are the
weighted terms, summing to ``loss``; ``automasked`` (MonoDepth2) is the fraction of auto-masked pixels,
``valid_fraction`` (SC-Depth) the fraction of valid pixels over the four warps.

MonoDepth2's auto-masking noise is replaced by a deterministic tie-breaking tolerance (see
:mod:`motionhint.ssmvo.losses`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import torch
import torch.nn.functional as F
from torch import nn

from motionhint.config import from_dict, require, to_dict
from motionhint.errors import CheckpointError, FormatError, ParamsError
from motionhint.fileio import read_json, write_json
from motionhint.geometry import axis_angle_to_matrix_torch, invert_se3_torch, se3_to_vec_torch
from motionhint.ssmvo import checkpoints as ckpt
from motionhint.ssmvo.layers import (
    SSIMReference, disp_to_depth, inverse_warp, normalise_image, pose_vec_euler_to_matrix, resize_area,
    transformation_from_parameters,
)
from motionhint.ssmvo.losses import (
    masked_mean_from_sums, masked_sums, min_reprojection, photometric_error, scdepth_pair_maps, smoothness,
    source_shares,
)
from motionhint.ssmvo.networks import DepthDecoder, DispResNet, PoseDecoder, PoseResNet, ResnetEncoder

__all__ = [
    "SystemConfig", "SystemOutput", "System", "MonoDepth2System", "SCDepthSystem", "SYSTEMS",
    "SYSTEM_DEFAULTS", "build_system", "load_system", "detect_system", "SYSTEM_JSON",
]

SYSTEM_JSON = "system.json"

# Values of the ``None`` keys of SystemConfig, per system (the published settings).
SYSTEM_DEFAULTS: dict[str, dict[str, Any]] = {
    "monodepth2": {"scales": [0, 1, 2, 3], "smoothness_weight": 1e-3, "padding_mode": "border",
                   "normalize_loss_images": False},
    "scdepth": {"scales": [0], "smoothness_weight": 0.1, "padding_mode": "zeros",
                "normalize_loss_images": True},
}


@dataclass
class SystemConfig:
    """``pretrain.<system>.model`` in params.yaml. Keys left ``null`` take the system's published value.

    num_layers             ResNet depth (only 18).
    height, width          training resolution, recorded in the checkpoint (MonoDepth2's encoder.pth);
                           multiples of 32, at least 64 (the stride-32 features must be 2 pixels wide).
    scales                 decoder scales that enter the loss (null: MonoDepth2 [0, 1, 2, 3], SC-Depth [0]).
                           Every scale's disparity is upsampled to full resolution for the warp.
    min_depth, max_depth   MonoDepth2's ``disp_to_depth`` range (0.1, 100).
    ssim_weight            a in ``a * SSIM + (1 - a) * L1`` (0.85); ``use_ssim: false`` keeps L1 only.
    photometric_weight     weight of the photometric term (1).
    smoothness_weight      null: MonoDepth2 1e-3 (divided by 2^scale), SC-Depth 0.1.
    geometry_weight        SC-Depth's geometry-consistency weight (0.5, SC-SfMLearner's release).
    use_automask           MonoDepth2 auto-masking / SC-Depth's static-pixel mask (both on).
    automask_tolerance     MonoDepth2: deterministic tie-breaking margin in favour of the identity (1e-5,
                           the scale of the published noise).
    use_dynamic_mask       SC-Depth: weight the photometric map by ``1 - D_diff`` (on).
    padding_mode           warping padding (null: MonoDepth2 "border", SC-Depth "zeros").
    normalize_loss_images  compute the losses on ``(x - 0.45) / 0.225`` images as SC-Depth does (null:
                           MonoDepth2 false, SC-Depth true).
    min_valid_pixels       SC-Depth: a pair's masked mean is 0 unless more than this many (pixel x channel)
                           entries are valid over the batch (SC-SfMLearner: 10000 at 832x256; 0 here).
    pose_batch             run the pose-network passes of a batch as one call (faster; in training mode
                           batch-norm statistics then span all pairs, unlike the published trainers).
    depth_batch            SC-Depth: run the three depth passes as one call (same remark).
    imagenet_weights       path to a torchvision-format ResNet-18 ImageNet state dict to initialise the
                           encoders ("" = random initialisation; nothing is downloaded).
    """

    num_layers: int = 18
    height: int = 192
    width: int = 640
    scales: list[int] | None = None
    min_depth: float = 0.1
    max_depth: float = 100.0
    ssim_weight: float = 0.85
    use_ssim: bool = True
    photometric_weight: float = 1.0
    smoothness_weight: float | None = None
    geometry_weight: float = 0.5
    use_automask: bool = True
    automask_tolerance: float = 1e-5
    use_dynamic_mask: bool = True
    padding_mode: Literal["zeros", "border"] | None = None
    normalize_loss_images: bool | None = None
    min_valid_pixels: int = 0
    pose_batch: bool = False
    depth_batch: bool = False
    imagenet_weights: str = ""

    def validate(self, where: str = "model") -> None:
        require(self.num_layers == 18, f"{where}.num_layers", f"only 18 is implemented, got {self.num_layers}")
        for k in ("height", "width"):
            v = getattr(self, k)
            require(v >= 64 and v % 32 == 0, f"{where}.{k}", f"must be a multiple of 32 and at least 64, got {v}")
        if self.scales is not None:
            require(len(self.scales) > 0, f"{where}.scales", "must not be empty")
            require(len(set(self.scales)) == len(self.scales), f"{where}.scales", "must not repeat a scale")
            require(all(0 <= s <= 3 for s in self.scales), f"{where}.scales",
                    f"scales must be within 0..3, got {self.scales}")
        require(0 < self.min_depth < self.max_depth, f"{where}.min_depth",
                f"need 0 < min_depth < max_depth, got {self.min_depth}, {self.max_depth}")
        require(0.0 <= self.ssim_weight <= 1.0, f"{where}.ssim_weight", f"must be in [0, 1], got {self.ssim_weight}")
        for k in ("photometric_weight", "smoothness_weight", "geometry_weight", "automask_tolerance"):
            v = getattr(self, k)
            require(v is None or v >= 0, f"{where}.{k}", f"must be >= 0, got {v}")
        require(self.min_valid_pixels >= 0, f"{where}.min_valid_pixels", "must be >= 0")

    def resolved(self, system: str) -> "SystemConfig":
        """A copy with the ``None`` keys set to ``system``'s published values."""
        if system not in SYSTEM_DEFAULTS:
            raise ParamsError(f"unknown system '{system}' (known: {', '.join(sorted(SYSTEM_DEFAULTS))})",
                              "params.yaml")
        values = {k: v for k, v in SYSTEM_DEFAULTS[system].items() if getattr(self, k) is None}
        out = dataclasses.replace(self, **{k: list(v) if isinstance(v, list) else v for k, v in values.items()})
        out.scales = sorted(out.scales)
        out.validate()
        return out


@dataclass
class SystemOutput:
    """What ``System.forward`` returns (see the module notes)."""

    loss: torch.Tensor                 # scalar L_origin of the batch (differentiable)
    terms: dict[str, torch.Tensor]     # detached scalars for logging; the weighted terms sum to ``loss``
    rel_prev: torch.Tensor             # (B, 6) motion t-1 -> t (pose of t in t-1), differentiable
    rel_next: torch.Tensor             # (B, 6) motion t -> t+1, differentiable
    sample_loss: torch.Tensor          # (B,) detached per-sample L_origin (the Pose Manager's judge)
    source_weights: torch.Tensor       # (B, 2) detached shares of the sources t-1 and t+1 (rows sum to 1)
    disp: torch.Tensor                 # (B, 1, H, W) detached scale-0 disparity of frame t
    sample_losses: torch.Tensor        # (B,) the same per-sample L_origin, differentiable


class System(nn.Module):
    """Common interface; see the module docstring."""

    name: ClassVar[str] = ""
    epoch: int = 0                     # epochs behind the weights (recorded by save, restored by load)

    def __init__(self, cfg: SystemConfig | None = None):
        super().__init__()
        self.cfg = (cfg or SystemConfig()).resolved(self.name)

    # -- interface ---------------------------------------------------------------------------------------------
    def forward(self, batch: dict[str, torch.Tensor]) -> SystemOutput:  # pragma: no cover - abstract
        raise NotImplementedError

    def predict_depth(self, images: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def predict_relative(self, img_a: torch.Tensor, img_b: torch.Tensor) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError

    def save_weights(self, out_dir: Path, epoch: int) -> list[Path]:  # pragma: no cover - abstract
        raise NotImplementedError

    def load_weights(self, in_dir: Path) -> dict[str, Any]:  # pragma: no cover - abstract
        raise NotImplementedError

    # -- files -------------------------------------------------------------------------------------------------
    def save(self, out_dir: str | Path, epoch: int = 0) -> list[Path]:
        """Write the native checkpoint files and ``system.json`` into ``out_dir`` (each file atomically)."""
        out = Path(out_dir)
        paths = self.save_weights(out, int(epoch))
        write_json(out / SYSTEM_JSON, {"system": self.name, "epoch": int(epoch), "config": to_dict(self.cfg)})
        return paths + [out / SYSTEM_JSON]

    @classmethod
    def load(cls, in_dir: str | Path, cfg: SystemConfig | None = None) -> "System":
        """Load a native checkpoint folder (``system.json`` optional: a published model folder works).

        Without ``cfg`` the folder's ``system.json`` (else the defaults) gives the configuration. The
        ImageNet path is never read on load; the resolution recorded in MonoDepth2's ``encoder.pth``
        overrides ``height``/``width``.
        """
        d = Path(in_dir)
        if not d.is_dir():
            raise CheckpointError("model folder not found", d)
        info = _read_system_json(d)
        if info is not None and info.get("system") not in (None, cls.name):
            raise CheckpointError(f"holds a '{info.get('system')}' model, not '{cls.name}'", d / SYSTEM_JSON)
        if cfg is None:
            cfg = SystemConfig() if info is None else _config_from_json(info, d / SYSTEM_JSON)
        system = cls(dataclasses.replace(cfg, imagenet_weights=""))
        meta = system.load_weights(d)
        if {"height", "width"} <= set(meta):
            system.cfg = dataclasses.replace(system.cfg, height=int(meta["height"]), width=int(meta["width"]))
        system.epoch = int(meta.get("epoch", info.get("epoch", 0) if info else 0))
        return system

    # -- helpers -----------------------------------------------------------------------------------------------
    def _maybe_imagenet(self, *resnets: nn.Module) -> None:
        if self.cfg.imagenet_weights:
            for r in resnets:
                ckpt.load_imagenet_weights(r, self.cfg.imagenet_weights)


def _read_system_json(d: Path) -> dict[str, Any] | None:
    p = d / SYSTEM_JSON
    if not p.exists():
        return None
    try:
        info = read_json(p)
    except FormatError as e:
        raise CheckpointError(e.reason, p, e.line) from None
    if not isinstance(info, dict):
        raise CheckpointError("expected a JSON object", p)
    return info


def _config_from_json(info: dict[str, Any], path: Path) -> SystemConfig:
    try:
        return from_dict(SystemConfig, info.get("config", {}), "config")
    except ParamsError as e:
        raise CheckpointError(f"bad configuration: {e.reason}", path) from None


def _unpack(batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    images = batch["images"]
    if images.dim() != 5 or images.shape[1] != 3 or images.shape[2] != 3:
        raise ValueError(f"batch['images'] must be (B, 3 frames, 3, H, W), got {list(images.shape)}")
    h, w = images.shape[-2:]
    if h % 32 or w % 32 or h < 64 or w < 64:
        raise ValueError(f"image size {h}x{w}: height and width must be multiples of 32 and at least 64")
    aug = batch.get("images_aug")
    if aug is None:
        aug = images
    elif aug.shape != images.shape:
        raise ValueError(f"batch['images_aug'] {list(aug.shape)} differs from batch['images'] {list(images.shape)}")
    K = batch["K"][:, :3, :3].to(images.dtype)
    K_inv = batch.get("K_inv")
    K_inv = torch.linalg.inv(K) if K_inv is None else K_inv[:, :3, :3].to(images.dtype)
    return images, aug, K, K_inv


def _rel_from_matrix(M: torch.Tensor) -> torch.Tensor:
    """Project 6-vector of ``inv(M)`` (``M`` maps points of frame a into frame b)."""
    return se3_to_vec_torch(invert_se3_torch(M))


# ==============================================================================================================
# MonoDepth2
# ==============================================================================================================

class MonoDepth2System(System):
    """MonoDepth2 (mono, separate ResNet-18 pose encoder over frame pairs)."""

    name = "monodepth2"

    def __init__(self, cfg: SystemConfig | None = None):
        super().__init__(cfg)
        self.encoder = ResnetEncoder(self.cfg.num_layers, 1)
        self.depth = DepthDecoder(self.encoder.num_ch_enc)
        self.pose_encoder = ResnetEncoder(self.cfg.num_layers, 2)
        self.pose = PoseDecoder(self.pose_encoder.num_ch_enc, num_input_features=1, num_frames_to_predict_for=2)
        self._maybe_imagenet(self.encoder.encoder, self.pose_encoder.encoder)

    # raw pose output: [axisangle, translation] of M (points of a -> b)
    def _pose_raw(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return self.pose([self.pose_encoder(torch.cat([a, b], 1))])[:, 0]

    @staticmethod
    def relative_from_raw(raw: torch.Tensor) -> torch.Tensor:
        """Project 6-vector of ``inv(T(t) R(r))`` = ``[-R^T t, -r]`` (exact, differentiable)."""
        r, t = raw[:, :3], raw[:, 3:]
        R = axis_angle_to_matrix_torch(r)
        return torch.cat([-(R.transpose(1, 2) @ t.unsqueeze(-1)).squeeze(-1), -r], 1)

    def forward(self, batch: dict[str, torch.Tensor]) -> SystemOutput:
        cfg = self.cfg
        images, aug, K, K_inv = _unpack(batch)
        b, _, _, h, w = images.shape
        feats = self.encoder(aug[:, 1])
        disps = self.depth(feats, sorted(set(cfg.scales) | {0}))

        if cfg.pose_batch:
            raw = self._pose_raw(torch.cat([aug[:, 0], aug[:, 1]]), torch.cat([aug[:, 1], aug[:, 2]]))
            raw_prev, raw_next = raw[:b], raw[b:]
        else:
            raw_prev = self._pose_raw(aug[:, 0], aug[:, 1])
            raw_next = self._pose_raw(aug[:, 1], aug[:, 2])
        # target -> source transforms: source t-1 needs inv(M_prev), source t+1 uses M_next
        T = torch.stack([transformation_from_parameters(raw_prev[:, :3], raw_prev[:, 3:], invert=True),
                         transformation_from_parameters(raw_next[:, :3], raw_next[:, 3:])], 1)

        L = normalise_image(images) if cfg.normalize_loss_images else images
        target = L[:, 1]
        sources = torch.stack([L[:, 0], L[:, 2]], 1).reshape(b * 2, 3, h, w)
        target2 = target.unsqueeze(1).expand(b, 2, 3, h, w).reshape(b * 2, 3, h, w)
        K2 = K.unsqueeze(1).expand(b, 2, 3, 3).reshape(b * 2, 3, 3)
        Kinv2 = K_inv.unsqueeze(1).expand(b, 2, 3, 3).reshape(b * 2, 3, 3)
        T2 = T.reshape(b * 2, 4, 4)
        # the target's SSIM statistics, shared by the identity errors and every scale's warps
        target_ssim = SSIMReference(target2) if cfg.use_ssim else None
        identity = None
        if cfg.use_automask:
            with torch.no_grad():               # images only: no gradient to carry
                identity = photometric_error(sources, target2, cfg.ssim_weight, cfg.use_ssim,
                                             target_ssim).reshape(b, 2, h, w)

        photo_sum = images.new_zeros(b)
        smooth_sum = images.new_zeros(b)
        shares = images.new_zeros(b, 2)
        masked = images.new_zeros(b)
        for s in cfg.scales:
            d = disps[s]
            up = d if s == 0 else F.interpolate(d, (h, w), mode="bilinear", align_corners=False)
            _, depth = disp_to_depth(up, cfg.min_depth, cfg.max_depth)
            depth2 = depth.unsqueeze(1).expand(b, 2, 1, h, w).reshape(b * 2, 1, h, w)
            warped, _, _, _ = inverse_warp(sources, depth2, T2, K2, Kinv2, cfg.padding_mode, with_valid=False)
            reproj = photometric_error(warped, target2, cfg.ssim_weight, cfg.use_ssim,
                                       target_ssim).reshape(b, 2, h, w)
            value, index = min_reprojection(reproj, identity, cfg.automask_tolerance)
            photo = value.mean(dim=(1, 2))
            smooth = cfg.smoothness_weight * smoothness(d, resize_area(target, tuple(d.shape[-2:]))) / (2 ** s)
            photo_sum = photo_sum + photo
            smooth_sum = smooth_sum + smooth
            with torch.no_grad():
                shares += source_shares(index, 2)
                if identity is not None:
                    masked += (index < 2).to(images.dtype).mean(dim=(1, 2))
        n = float(len(cfg.scales))
        photo_sum = cfg.photometric_weight * photo_sum / n
        smooth_sum = smooth_sum / n
        per_sample = photo_sum + smooth_sum
        loss = per_sample.mean()
        terms = {"photometric": photo_sum.mean().detach(), "smoothness": smooth_sum.mean().detach(),
                 "automasked": (masked / n).mean()}
        return SystemOutput(
            loss=loss, terms=terms,
            rel_prev=self.relative_from_raw(raw_prev), rel_next=self.relative_from_raw(raw_next),
            sample_loss=per_sample.detach(), source_weights=shares / n,
            disp=disps[0].detach(),
            sample_losses=per_sample)

    @torch.no_grad()
    def predict_depth(self, images: torch.Tensor) -> torch.Tensor:
        disp = self.depth(self.encoder(images), [0])[0]
        return disp_to_depth(disp, self.cfg.min_depth, self.cfg.max_depth)[1]

    @torch.no_grad()
    def predict_relative(self, img_a: torch.Tensor, img_b: torch.Tensor) -> torch.Tensor:
        return self.relative_from_raw(self._pose_raw(img_a, img_b))

    def save_weights(self, out_dir: Path, epoch: int) -> list[Path]:
        return ckpt.save_monodepth2(out_dir, self.encoder, self.depth, self.pose_encoder, self.pose,
                                    self.cfg.height, self.cfg.width, use_stereo=False)

    def load_weights(self, in_dir: Path) -> dict[str, Any]:
        return ckpt.load_monodepth2(in_dir, self.encoder, self.depth, self.pose_encoder, self.pose)


# ==============================================================================================================
# SC-Depth
# ==============================================================================================================

class SCDepthSystem(System):
    """SC-Depth (SC-SfMLearner release): DispResNet + PoseResNet, both directions of both pairs."""

    name = "scdepth"

    def __init__(self, cfg: SystemConfig | None = None):
        super().__init__(cfg)
        self.dispnet = DispResNet(self.cfg.num_layers)
        self.posenet = PoseResNet(self.cfg.num_layers)
        self._maybe_imagenet(self.dispnet.encoder.encoder, self.posenet.encoder.encoder)

    def forward(self, batch: dict[str, torch.Tensor]) -> SystemOutput:
        cfg = self.cfg
        images, aug, K, K_inv = _unpack(batch)
        b, _, _, h, w = images.shape
        order = (1, 0, 2)                       # the published order of passes: target, then the sources
        wanted = sorted(set(cfg.scales) | {0})  # scale 0 always: smoothness, logging
        if cfg.depth_batch:
            out = self.dispnet(torch.cat([aug[:, i] for i in order]), wanted)
            disps = {i: {s: out[s][k * b:(k + 1) * b] for s in wanted} for k, i in enumerate(order)}
        else:
            disps = {i: self.dispnet(aug[:, i], wanted) for i in order}

        # pairs (first, second): M maps points of `first` into `second`
        pairs = [(1, 0), (1, 2), (0, 1), (2, 1)]
        if cfg.pose_batch:
            vec = self.posenet(torch.cat([aug[:, i] for i, _ in pairs]), torch.cat([aug[:, j] for _, j in pairs]))
            vecs = {p: vec[k * b:(k + 1) * b] for k, p in enumerate(pairs)}
        else:
            vecs = {p: self.posenet(aug[:, p[0]], aug[:, p[1]]) for p in pairs}
        M = {p: pose_vec_euler_to_matrix(v) for p, v in vecs.items()}

        L = normalise_image(images) if cfg.normalize_loss_images else images
        # the four warps (target <- source), in the order of `pairs`: (t <- t-1), (t <- t+1), (t-1 <- t), (t+1 <- t)
        tgt_idx = [i for i, _ in pairs]
        src_idx = [j for _, j in pairs]
        tgt_img = torch.cat([L[:, i] for i in tgt_idx])
        src_img = torch.cat([L[:, j] for j in src_idx])
        T4 = torch.cat([M[p] for p in pairs])
        K4, Kinv4 = K.repeat(4, 1, 1), K_inv.repeat(4, 1, 1)

        photo_loss = images.new_zeros(())
        geo_loss = images.new_zeros(())
        photo_i = images.new_zeros(b)
        geo_i = images.new_zeros(b)
        counts = images.new_zeros(4, b)
        for s in cfg.scales:
            def depth_of(i: int) -> torch.Tensor:
                dep = 1.0 / disps[i][s]
                return dep if s == 0 else F.interpolate(dep, (h, w), mode="nearest")
            dep = {i: depth_of(i) for i in (0, 1, 2)}
            tgt_dep = torch.cat([dep[i] for i in tgt_idx])
            src_dep = torch.cat([dep[j] for j in src_idx])
            warped, inside, computed, projected = inverse_warp(
                src_img, tgt_dep, T4, K4, Kinv4, cfg.padding_mode, min_z=1e-3, extra=src_dep)
            photo, geo, valid = scdepth_pair_maps(
                tgt_img, src_img, warped, inside, computed, projected, cfg.ssim_weight, cfg.use_ssim,
                cfg.use_automask, cfg.use_dynamic_mask)
            # per-sample masked sums, once: each pair's batch-pooled mean and every sample's own mean follow
            p_tot, p_cnt = (t.reshape(4, b) for t in masked_sums(photo, valid))
            g_tot, g_cnt = (t.reshape(4, b) for t in masked_sums(geo, valid))
            photo_loss = photo_loss + masked_mean_from_sums(p_tot.sum(1), p_cnt.sum(1), cfg.min_valid_pixels).sum()
            geo_loss = geo_loss + masked_mean_from_sums(g_tot.sum(1), g_cnt.sum(1), cfg.min_valid_pixels).sum()
            photo_i = photo_i + masked_mean_from_sums(p_tot, p_cnt).sum(0)
            geo_i = geo_i + masked_mean_from_sums(g_tot, g_cnt).sum(0)
            counts += g_cnt.detach()

        # smoothness of the mean-normalised scale-0 *depth* of all three frames (as both SC-Depth releases)
        smooth_i = sum(smoothness(1.0 / disps[i][0], L[:, i]) for i in (1, 0, 2))
        wp, ws, wg = cfg.photometric_weight, cfg.smoothness_weight, cfg.geometry_weight
        loss = wp * photo_loss + ws * smooth_i.mean() + wg * geo_loss
        per_sample = wp * photo_i + ws * smooth_i + wg * geo_i
        with torch.no_grad():
            # pairs 0 and 2 relate t and t-1, pairs 1 and 3 relate t and t+1
            per_source = torch.stack([counts[0] + counts[2], counts[1] + counts[3]], 1)
            total = per_source.sum(1, keepdim=True)
            weights = torch.where(total > 0, per_source / total.clamp(min=1.0), torch.full_like(per_source, 0.5))
            valid_fraction = counts.sum() / (4 * b * h * w * len(cfg.scales))
        terms = {"photometric": (wp * photo_loss).detach(), "smoothness": (ws * smooth_i.mean()).detach(),
                 "geometry": (wg * geo_loss).detach(), "valid_fraction": valid_fraction}
        return SystemOutput(
            loss=loss, terms=terms,
            rel_prev=_rel_from_matrix(M[(0, 1)]), rel_next=_rel_from_matrix(M[(1, 2)]),
            sample_loss=per_sample.detach(), source_weights=weights, disp=disps[1][0].detach(),
            sample_losses=per_sample)

    @torch.no_grad()
    def predict_depth(self, images: torch.Tensor) -> torch.Tensor:
        return 1.0 / self.dispnet(images, [0])[0]

    @torch.no_grad()
    def predict_relative(self, img_a: torch.Tensor, img_b: torch.Tensor) -> torch.Tensor:
        return _rel_from_matrix(pose_vec_euler_to_matrix(self.posenet(img_a, img_b)))

    def save_weights(self, out_dir: Path, epoch: int) -> list[Path]:
        return ckpt.save_scdepth(out_dir, self.dispnet, self.posenet, epoch)

    def load_weights(self, in_dir: Path) -> dict[str, Any]:
        return ckpt.load_scdepth(in_dir, self.dispnet, self.posenet)


# ==============================================================================================================
# registry
# ==============================================================================================================

SYSTEMS: dict[str, type[System]] = {"monodepth2": MonoDepth2System, "scdepth": SCDepthSystem}


def build_system(name: str, cfg: SystemConfig | None = None) -> System:
    """A freshly initialised system (``cfg.imagenet_weights`` initialises the encoders when set)."""
    if name not in SYSTEMS:
        raise ParamsError(f"unknown system '{name}' (known: {', '.join(sorted(SYSTEMS))})", "params.yaml")
    return SYSTEMS[name](cfg)


def detect_system(in_dir: str | Path) -> str:
    """The system a checkpoint folder holds (``system.json``, else the native file names)."""
    d = Path(in_dir)
    if not d.is_dir():
        raise CheckpointError("model folder not found", d)
    info = _read_system_json(d)
    if info is not None and info.get("system") in SYSTEMS:
        return str(info["system"])
    if (d / ckpt.MONODEPTH2_FILES[0]).is_file():
        return "monodepth2"
    if any((d / n).is_file() for n in ckpt.SCDEPTH_DISP_FILES):
        return "scdepth"
    raise CheckpointError("no MonoDepth2 (encoder.pth ...) or SC-Depth (dispnet_*.pth.tar ...) checkpoint "
                          "in this folder", d)


def load_system(in_dir: str | Path, name: str | None = None, cfg: SystemConfig | None = None) -> System:
    """Load a checkpoint folder of either system (``name`` checked against the folder when given)."""
    found = detect_system(in_dir)
    if name is not None and name != found:
        raise CheckpointError(f"holds a '{found}' model, not '{name}'", in_dir)
    return SYSTEMS[found].load(in_dir, cfg)
