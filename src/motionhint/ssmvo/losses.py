"""Loss terms of MonoDepth2 and SC-Depth, each a pure tensor function (no state, no randomness, no I/O).

MonoDepth2
    * :func:`photometric_error` - ``a * (1 - SSIM) / 2 + (1 - a) * L1`` averaged over channels, ``a = 0.85``.
    * :func:`min_reprojection` - the per-pixel minimum over sources, with auto-masking: the un-warped
      sources' errors compete in the same minimum, and a pixel that an un-warped source explains as well
      as the warps is masked. MonoDepth2 breaks ties with Gaussian noise of scale 1e-5 added to the
      identity errors; here the tie-breaking is deterministic: the identity errors are lowered by a fixed
      tolerance (1e-5) for the *choice* only, so a pixel whose warped error is not clearly (by more than
      the tolerance) below the identity error counts as static and is masked, while the loss value is
      taken from the unshifted errors. Same numbers on every run, and static frames under an identity
      motion are masked entirely, which is what auto-masking is for.
    * :func:`source_shares` - per sample, the share of pixels whose minimum came from each source.
    * :func:`smoothness` - edge-aware smoothness of the mean-normalised disparity (per sample).

SC-Depth
    * :func:`depth_inconsistency` - ``D_diff = |D_warped - D_interp| / (D_warped + D_interp)``.
    * :func:`scdepth_pair_maps` - photometric map weighted by the self-discovered mask ``1 - D_diff``,
      the geometry map and the valid mask of one (target, source) direction.
    * :func:`masked_mean` - batch-pooled and per-sample masked means.
"""

from __future__ import annotations

import torch

from motionhint.ssmvo.layers import SSIMReference, edge_aware_smoothness, mean_normalise, ssim_map

__all__ = [
    "ssim", "photometric_error", "min_reprojection", "source_shares", "smoothness",
    "depth_inconsistency", "scdepth_pair_maps", "masked_mean", "masked_mean_per_sample", "masked_sums",
    "masked_mean_from_sums",
]

ssim = ssim_map
"""``ssim(x, y)``: per-pixel, per-channel SSIM dissimilarity ``(1 - SSIM) / 2`` in [0, 1] (3x3, reflection)."""


def photometric_error(pred: torch.Tensor, target: torch.Tensor, ssim_weight: float = 0.85,
                      use_ssim: bool = True, target_ssim: SSIMReference | None = None) -> torch.Tensor:
    """MonoDepth2's reprojection error ``(B, 1, H, W)``: SSIM and L1 terms, each averaged over channels.

    ``target_ssim``: ``SSIMReference(target)``, built once when one target is compared with many images.
    """
    l1 = (target - pred).abs().mean(1, keepdim=True)
    if not use_ssim:
        return l1
    dissimilarity = ssim_map(pred, target) if target_ssim is None else target_ssim(pred)
    return ssim_weight * dissimilarity.mean(1, keepdim=True) + (1.0 - ssim_weight) * l1


def _first_min(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``torch.min(x, 1)`` over a short dimension 1 as a running elementwise minimum (ties: the first index).

    Gradients reach the chosen entries only, as with ``min``; several times faster on the CPU than a
    reduction over the strided dimension.
    """
    value = x[:, 0]
    index = torch.zeros(value.shape, dtype=torch.long, device=x.device)
    for k in range(1, x.shape[1]):
        better = x[:, k] < value
        value = torch.where(better, x[:, k], value)
        index = torch.where(better, k, index)
    return value, index


def min_reprojection(reprojection: torch.Tensor, identity: torch.Tensor | None = None,
                     tolerance: float = 1e-5) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel minimum over sources with optional auto-masking.

    ``reprojection``, ``identity``: ``(B, S, H, W)`` errors of the S warped / un-warped sources.
    Returns ``(value (B, H, W), index (B, H, W))``. With ``identity`` the candidates are
    ``[identity_0 .. identity_{S-1}, warped_0 .. warped_{S-1}]``: an index below S means the pixel is
    auto-masked (its value carries no gradient to the networks). The choice prefers identities by
    ``tolerance`` (deterministic tie-breaking, see the module notes); the value is unshifted.
    """
    if identity is None:
        return _first_min(reprojection)
    if identity.shape != reprojection.shape:
        raise ValueError(f"min_reprojection: identity {list(identity.shape)} and reprojection "
                         f"{list(reprojection.shape)} differ")
    # the argmin over [identity - tolerance, reprojection], ties to the first (an identity): the identity
    # wins where its shifted minimum is <= the warps' minimum
    warped_value, warped_index = _first_min(reprojection)
    identity = identity.detach()
    with torch.no_grad():
        id_shifted, id_index = _first_min(identity - tolerance)
        use_identity = id_shifted <= warped_value
        id_value = torch.gather(identity, 1, id_index.unsqueeze(1)).squeeze(1)
        index = torch.where(use_identity, id_index, warped_index + reprojection.shape[1])
    value = torch.where(use_identity, id_value, warped_value)
    return value, index


def source_shares(index: torch.Tensor, num_sources: int) -> torch.Tensor:
    """Per sample, the share of pixels whose minimum came from each source ``(B, S)`` (rows sum to 1).

    An auto-masked pixel counts for the source whose un-warped image won (index ``k`` and ``S + k`` both
    mean source ``k``), as in MotionHint's per-pixel choice of the motion error.
    """
    src = index % num_sources
    b = index.shape[0]
    onehot = torch.nn.functional.one_hot(src.reshape(b, -1), num_sources).to(torch.float32)
    return onehot.mean(1)


def smoothness(disp: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness ``(B,)`` of the mean-normalised ``disp`` guided by ``img`` (same size)."""
    if disp.shape[-2:] != img.shape[-2:]:
        raise ValueError(f"smoothness: disparity {list(disp.shape)} and image {list(img.shape)} sizes differ")
    return edge_aware_smoothness(mean_normalise(disp), img)


def depth_inconsistency(computed: torch.Tensor, projected: torch.Tensor) -> torch.Tensor:
    """SC-Depth's ``D_diff = |D_computed - D_projected| / (D_computed + D_projected)``, clamped to [0, 1].

    ``computed``: the target's depth transformed into the source frame; ``projected``: the source's own
    depth map sampled at the same points. Zero where the two depth maps agree.
    """
    return ((computed - projected).abs() / (computed + projected)).clamp(0, 1)


def scdepth_pair_maps(tgt: torch.Tensor, src: torch.Tensor, warped: torch.Tensor, inside: torch.Tensor,
                      computed_depth: torch.Tensor, projected_depth: torch.Tensor, ssim_weight: float = 0.85,
                      use_ssim: bool = True, use_automask: bool = True, use_dynamic_mask: bool = True,
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One direction of SC-Depth's pairwise loss, as maps.

    ``tgt``, ``src``: images ``(B, 3, H, W)``; ``warped``: ``src`` warped into the target view; ``inside``
    ``(B, 1, H, W)``: sampling point inside the source image. Returns ``(photo (B, 3, H, W),
    geometry (B, 1, H, W), valid (B, 1, H, W))``:

    * ``photo = (1 - a) * clamp(|tgt - warped|, 0, 1) + a * ssim`` (per channel), times ``1 - D_diff``
      when ``use_dynamic_mask`` (the self-discovered mask; not detached, as in SC-SfMLearner);
    * ``geometry = D_diff``;
    * ``valid = inside``, and with ``use_automask`` also ``mean_c clamp|tgt - warped| < mean_c |tgt - src|``
      (pixels that the un-warped source explains at least as well are dropped).
    """
    diff = (tgt - warped).abs().clamp(0, 1)
    geometry = depth_inconsistency(computed_depth, projected_depth)
    valid = inside
    if use_automask:
        identity = (tgt - src).abs().mean(1, keepdim=True)
        valid = valid * (diff.mean(1, keepdim=True) < identity).to(valid.dtype)
    photo = diff
    if use_ssim:
        photo = (1.0 - ssim_weight) * diff + ssim_weight * ssim_map(tgt, warped)
    if use_dynamic_mask:
        photo = photo * (1.0 - geometry)
    return photo, geometry, valid


def masked_mean(x: torch.Tensor, mask: torch.Tensor, min_count: float = 0.0) -> torch.Tensor:
    """Mean of ``x (N, C, H, W)`` over the pixels where ``mask (N, 1, H, W)`` is 1, pooled over everything.

    The mask is broadcast over the channels; the mean is 0 when at most ``min_count`` pixels are valid.
    """
    m = mask.expand_as(x)
    count = m.sum()
    total = (x * m).sum()
    return torch.where(count > min_count, total / count.clamp(min=1.0), torch.zeros_like(total))


def masked_mean_per_sample(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-sample masked means ``(N,)`` (0 for a sample with no valid pixel)."""
    m = mask.expand_as(x)
    count = m.sum(dim=(1, 2, 3))
    total = (x * m).sum(dim=(1, 2, 3))
    return torch.where(count > 0, total / count.clamp(min=1.0), torch.zeros_like(total))


def masked_sums(x: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample masked totals and counts ``(N,)`` each of ``x (N, C, H, W)`` under ``mask (N, 1, H, W)``.

    The count is that of the mask broadcast over the channels (exact: whole numbers). Pooled and
    per-sample masked means both follow from these (:func:`masked_mean_from_sums`), so the products
    and sums are formed once.
    """
    total = (x * mask).sum(dim=(1, 2, 3))
    count = mask.sum(dim=(1, 2, 3)) * x.shape[1]
    return total, count


def masked_mean_from_sums(total: torch.Tensor, count: torch.Tensor, min_count: float = 0.0) -> torch.Tensor:
    """``total / count`` where ``count > min_count``, else 0 (elementwise; a pooled mean from summed sums)."""
    return torch.where(count > min_count, total / count.clamp(min=1.0), torch.zeros_like(total))
