"""Building blocks of the SSM-VO systems: conv blocks, camera geometry, warping, SSIM, smoothness helpers.

Everything here is a pure tensor function (or a parameter-light ``nn.Module``); nothing reads files.

Shapes: images ``(B, C, H, W)``; depth / disparity ``(B, 1, H, W)``; intrinsics ``(B, 3, 3)``; rigid
transforms ``(B, 4, 4)``. Pixel ``(u, v)`` is column ``u``, row ``v``; pixel centres sit on integer
coordinates, and sampling grids are normalised with ``align_corners=True`` semantics (``u = 0`` maps to
-1, ``u = W - 1`` to +1), so a warp by the identity reproduces an image exactly.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from motionhint.geometry import axis_angle_to_matrix_torch

__all__ = [
    "Conv3x3", "ConvBlock", "upsample_nearest", "disp_to_depth", "pixel_grid", "backproject", "project",
    "sample", "inverse_warp", "transformation_from_parameters", "euler_to_matrix", "pose_vec_euler_to_matrix",
    "ssim_map", "SSIMReference", "box_mean3", "gradient_x", "gradient_y", "edge_aware_smoothness", "mean_normalise", "resize_area",
    "normalise_image", "IMAGE_MEAN", "IMAGE_STD",
]

# The image normalisation both systems apply before their ResNet encoders.
IMAGE_MEAN = 0.45
IMAGE_STD = 0.225


def normalise_image(x: torch.Tensor) -> torch.Tensor:
    """``(x - 0.45) / 0.225``: the input normalisation of both systems' encoders."""
    return (x - IMAGE_MEAN) / IMAGE_STD


# --------------------------------------------------------------------------------------------------------------
# conv blocks (parameter names follow the published decoders: ``conv`` inside ``Conv3x3``, ``conv`` in ``ConvBlock``)
# --------------------------------------------------------------------------------------------------------------

class Conv3x3(nn.Module):
    """Reflection-padded 3x3 convolution (``pad`` then ``conv``)."""

    def __init__(self, in_channels: int, out_channels: int, reflect: bool = True):
        super().__init__()
        self.pad = nn.ReflectionPad2d(1) if reflect else nn.ZeroPad2d(1)
        self.conv = nn.Conv2d(int(in_channels), int(out_channels), 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(self.pad(x))


class ConvBlock(nn.Module):
    """``Conv3x3`` followed by ELU."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = Conv3x3(in_channels, out_channels)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.nonlin(self.conv(x))


def upsample_nearest(x: torch.Tensor) -> torch.Tensor:
    """Nearest-neighbour x2 upsampling."""
    return F.interpolate(x, scale_factor=2, mode="nearest")


# --------------------------------------------------------------------------------------------------------------
# depth
# --------------------------------------------------------------------------------------------------------------

def disp_to_depth(disp: torch.Tensor, min_depth: float, max_depth: float) -> tuple[torch.Tensor, torch.Tensor]:
    """MonoDepth2's mapping of a sigmoid output ``disp`` in [0, 1] to ``(scaled_disp, depth)``.

    ``scaled_disp`` spans ``[1 / max_depth, 1 / min_depth]`` linearly; ``depth = 1 / scaled_disp``.
    """
    if not 0 < min_depth < max_depth:
        raise ValueError(f"disp_to_depth: need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    scaled = min_disp + (max_disp - min_disp) * disp
    return scaled, 1.0 / scaled


def mean_normalise(disp: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """Divide each map by its own spatial mean (the normalisation before the smoothness term)."""
    return disp / (disp.mean(dim=(2, 3), keepdim=True) + eps)


def resize_area(img: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Area-averaging resize (identity when the size already matches)."""
    if tuple(img.shape[-2:]) == tuple(size):
        return img
    return F.interpolate(img, size=size, mode="area")


# --------------------------------------------------------------------------------------------------------------
# camera geometry
# --------------------------------------------------------------------------------------------------------------

def pixel_grid(height: int, width: int, device: torch.device | None = None,
               dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Homogeneous pixel coordinates ``(3, H * W)``: rows ``u``, ``v``, ``1`` in row-major pixel order."""
    v, u = torch.meshgrid(torch.arange(height, device=device, dtype=dtype),
                          torch.arange(width, device=device, dtype=dtype), indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(height * width, device=device, dtype=dtype)], 0)


def backproject(depth: torch.Tensor, K_inv: torch.Tensor) -> torch.Tensor:
    """Camera-frame points ``(B, 3, H * W)`` of every pixel of ``depth (B, 1, H, W)``: ``depth * K^-1 [u v 1]``."""
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"backproject: depth must be (B, 1, H, W), got {list(depth.shape)}")
    b, _, h, w = depth.shape
    pix = pixel_grid(h, w, depth.device, depth.dtype)
    rays = K_inv[:, :3, :3].to(depth.dtype) @ pix                                   # (B, 3, N)
    return rays * depth.reshape(b, 1, h * w)


def project(points: torch.Tensor, K: torch.Tensor, T: torch.Tensor, height: int, width: int,
            eps: float = 1e-7, min_z: float | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Project points ``(B, 3, N)`` (``N = H * W``) after the rigid transform ``T (B, 4, 4)`` with ``K``.

    Returns the sampling grid ``(B, H, W, 2)`` normalised to [-1, 1] (``align_corners=True``) and the
    depth ``z (B, 1, H, W)`` of the transformed points. ``min_z`` clamps ``z`` from below, both for the
    division and in the returned depth (SC-Depth clamps at 1e-3); otherwise ``eps`` is added to the
    divisor only (MonoDepth2).
    """
    b, _, n = points.shape
    if n != height * width:
        raise ValueError(f"project: {n} points for a {height}x{width} grid")
    cam = T[:, :3, :3] @ points + T[:, :3, 3:4]                                      # (B, 3, N)
    pix = K[:, :3, :3] @ cam
    z = pix[:, 2:3]                       # K's last row is [0 0 1]: the transformed points' depth
    zc = z.clamp(min=min_z) if min_z is not None else z + eps
    uv = pix[:, :2] / zc
    gx = uv[:, 0] / (width - 1) * 2.0 - 1.0
    gy = uv[:, 1] / (height - 1) * 2.0 - 1.0
    grid = torch.stack([gx, gy], -1).reshape(b, height, width, 2)
    depth = zc if min_z is not None else z
    return grid, depth.reshape(b, 1, height, width)


def sample(img: torch.Tensor, grid: torch.Tensor, padding_mode: str = "border") -> torch.Tensor:
    """Bilinear sampling of ``img`` at ``grid`` (``align_corners=True``, matching :func:`project`)."""
    return F.grid_sample(img, grid, mode="bilinear", padding_mode=padding_mode, align_corners=True)


_GRID_TOL = 1e-5


def inverse_warp(src: torch.Tensor, depth: torch.Tensor, T: torch.Tensor, K: torch.Tensor, K_inv: torch.Tensor,
                 padding_mode: str = "border", min_z: float | None = None,
                 extra: torch.Tensor | None = None, with_valid: bool = True,
                 ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor, torch.Tensor | None]:
    """Warp a source image into the target view.

    ``depth (B, 1, H, W)`` is the target's depth, ``T (B, 4, 4)`` maps target-frame points into the source
    frame. Returns ``(warped (B, C, H, W), valid (B, 1, H, W) float, z (B, 1, H, W), warped_extra)``:
    ``valid`` marks pixels whose sampling point lies inside the source image, ``z`` is the depth of the
    target's points in the source frame, and ``extra`` (e.g. the source's own depth map) is sampled at the
    same points. With ``padding_mode="zeros"`` points outside are moved far outside, so that they read
    exactly zero instead of a blend with the zero border (as SC-Depth does). ``with_valid=False`` (border
    padding only) skips the ``valid`` mask, returning ``None`` in its place.
    """
    b, _, h, w = depth.shape
    grid, z = project(backproject(depth, K_inv), K, T, h, w, min_z=min_z)
    inside = None
    if with_valid or padding_mode == "zeros":
        with torch.no_grad():
            # inside the source image, allowing for rounding at the border pixels' centres (+-1 exactly)
            inside = (grid.detach().abs() <= 1 + _GRID_TOL).all(-1)                  # (B, H, W)
    if padding_mode == "zeros":
        grid = torch.where(inside.unsqueeze(-1), grid, torch.full_like(grid, 2.0))
    warped = sample(src, grid, padding_mode)
    warped_extra = None if extra is None else sample(extra, grid, padding_mode)
    valid = inside.unsqueeze(1).to(depth.dtype) if with_valid else None
    return warped, valid, z, warped_extra


# --------------------------------------------------------------------------------------------------------------
# pose parameterisations of the two systems
# --------------------------------------------------------------------------------------------------------------

def transformation_from_parameters(axisangle: torch.Tensor, translation: torch.Tensor,
                                   invert: bool = False) -> torch.Tensor:
    """MonoDepth2's ``M = T(t) R(axisangle)`` (``(B, 3)`` each -> ``(B, 4, 4)``); ``invert``: ``M^-1``."""
    R = axis_angle_to_matrix_torch(axisangle)
    M = torch.zeros(axisangle.shape[0], 4, 4, dtype=axisangle.dtype, device=axisangle.device)
    M[:, 3, 3] = 1.0
    if invert:
        Rt = R.transpose(1, 2)
        M[:, :3, :3] = Rt
        M[:, :3, 3] = -(Rt @ translation.unsqueeze(-1)).squeeze(-1)
    else:
        M[:, :3, :3] = R
        M[:, :3, 3] = translation
    return M


def euler_to_matrix(angles: torch.Tensor) -> torch.Tensor:
    """SC-Depth's Euler convention: ``R = Rx(a_x) @ Ry(a_y) @ Rz(a_z)`` for ``angles (B, 3)``."""
    x, y, z = angles[:, 0], angles[:, 1], angles[:, 2]
    zero = torch.zeros_like(x)
    one = torch.ones_like(x)
    cz, sz = torch.cos(z), torch.sin(z)
    cy, sy = torch.cos(y), torch.sin(y)
    cx, sx = torch.cos(x), torch.sin(x)
    Rz = torch.stack([cz, -sz, zero, sz, cz, zero, zero, zero, one], 1).reshape(-1, 3, 3)
    Ry = torch.stack([cy, zero, sy, zero, one, zero, -sy, zero, cy], 1).reshape(-1, 3, 3)
    Rx = torch.stack([one, zero, zero, zero, cx, -sx, zero, sx, cx], 1).reshape(-1, 3, 3)
    return Rx @ Ry @ Rz


def pose_vec_euler_to_matrix(vec: torch.Tensor) -> torch.Tensor:
    """SC-Depth's pose vector ``[tx, ty, tz, ax, ay, az]`` (Euler angles) -> ``(B, 4, 4)``."""
    M = torch.zeros(vec.shape[0], 4, 4, dtype=vec.dtype, device=vec.device)
    M[:, :3, :3] = euler_to_matrix(vec[:, 3:])
    M[:, :3, 3] = vec[:, :3]
    M[:, 3, 3] = 1.0
    return M


# --------------------------------------------------------------------------------------------------------------
# image similarity and smoothness helpers
# --------------------------------------------------------------------------------------------------------------

_C1 = 0.01 ** 2
_C2 = 0.03 ** 2


def box_mean3(x: torch.Tensor) -> torch.Tensor:
    """3x3 mean without padding (``avg_pool2d(x, 3, 1)``), as two separable sums of shifted slices.

    Equal to the pooling up to rounding, and several times faster on the CPU, forward and backward.
    """
    h = x[..., :, :-2] + x[..., :, 1:-1]
    h += x[..., :, 2:]
    out = h[..., :-2, :] + h[..., 1:-1, :]
    out += h[..., 2:, :]
    return out.mul_(1.0 / 9.0)


def _sum3_transposed(g: torch.Tensor, dim: int) -> torch.Tensor:
    """The adjoint of a valid 3-tap sum along ``dim``: ``out[j] = g[j - 2] + g[j - 1] + g[j]`` (zero outside)."""
    n = g.shape[dim]
    shape = list(g.shape)
    shape[dim] = n + 2
    out = g.new_empty(shape)

    def o(a: int, b: int) -> torch.Tensor:
        return out.narrow(dim, a, b - a)

    def i(a: int, b: int) -> torch.Tensor:
        return g.narrow(dim, a, b - a)

    torch.add(i(0, n - 2), i(1, n - 1), out=o(2, n))
    o(2, n).add_(i(2, n))
    o(0, 1).copy_(i(0, 1))
    torch.add(i(0, 1), i(1, 2), out=o(1, 2))
    torch.add(i(n - 2, n - 1), i(n - 1, n), out=o(n, n + 1))
    o(n + 1, n + 2).copy_(i(n - 1, n))
    return out


def _box_mean3_transposed(g: torch.Tensor) -> torch.Tensor:
    """The adjoint of :func:`box_mean3`: ``(..., H, W)`` -> ``(..., H + 2, W + 2)`` (``H, W >= 2``).

    The same sums as ``box_mean3`` of the zero-padded ``g``, without the padding: at 96x320 (batch 16, 3
    channels, 2 threads) 3.4 ms of CPU against 13.6 ms for ``F.pad`` + ``box_mean3``.
    """
    return _sum3_transposed(_sum3_transposed(g, -1), -2).mul_(1.0 / 9.0)


def _reflection_pad1_backward(g: torch.Tensor) -> torch.Tensor:
    """The adjoint of ``F.pad(x, (1, 1, 1, 1), mode="reflect")``: ``(..., H + 2, W + 2)`` -> ``(..., H, W)``.

    The padded border row / column 0 is a copy of row / column 1, the last one of row / column ``H - 2``
    (``W - 2``); their gradients are added there. 4.4 ms of CPU for aten's kernel, about 1.5 ms here.
    """
    h, w = g.shape[-2] - 2, g.shape[-1] - 2
    if h < 3 or w < 3:
        return torch.ops.aten.reflection_pad2d_backward(g, g.new_empty(g.shape[:-2] + (h, w)), [1, 1, 1, 1])
    out = g[..., 1:-1, 1:-1].clone()
    out[..., :, 1] += g[..., 1:-1, 0]
    out[..., :, w - 2] += g[..., 1:-1, w + 1]
    out[..., 1, :] += g[..., 0, 1:-1]
    out[..., h - 2, :] += g[..., h + 1, 1:-1]
    out[..., 1, 1] += g[..., 0, 0]
    out[..., 1, w - 2] += g[..., 0, w + 1]
    out[..., h - 2, 1] += g[..., h + 1, 0]
    out[..., h - 2, w - 2] += g[..., h + 1, w + 1]
    return out


def _ssim_autograd(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """SSIM dissimilarity written as plain tensor operations (the case where both images need gradients)."""
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = box_mean3(x), box_mean3(y)
    sigma_x = box_mean3(x * x) - mu_x * mu_x
    sigma_y = box_mean3(y * y) - mu_y * mu_y
    sigma_xy = box_mean3(x * y) - mu_x * mu_y
    num = (2 * mu_x * mu_y + _C1) * (2 * sigma_xy + _C2)
    den = (mu_x * mu_x + mu_y * mu_y + _C1) * (sigma_x + sigma_y + _C2)
    return torch.clamp((1 - num / den) / 2, 0, 1)


class SSIMReference:
    """The SSIM statistics of a fixed image ``y`` (no gradient), reused against any number of images ``x``.

    ``ref(x)`` equals ``ssim_map(x, y)`` (the same operations in the same order: bitwise on one thread);
    when ``x`` needs gradients it runs as one autograd node with a hand-written backward: forward and
    backward of a (16, 3, 96, 320) map took 72-79 ms of CPU on 2 threads against 147-159 ms for the ~40
    tensor operations differentiated one by one (measured side by side on a loaded 2-core machine), and
    the zero-filled gradients of the shifted slices are never materialised. Build it once per target
    and call it for every warp of that target (MonoDepth2: the identity errors and all four scales).
    """

    def __init__(self, y: torch.Tensor):
        if y.dim() != 4:
            raise ValueError(f"SSIMReference: expected (B, C, H, W), got {list(y.shape)}")
        with torch.no_grad():
            self.yp = F.pad(y.detach(), (1, 1, 1, 1), mode="reflect")
            self.mu = box_mean3(self.yp)
            self.mu_sq = self.mu * self.mu
            self.sigma = box_mean3(self.yp * self.yp) - self.mu_sq
        self.shape = tuple(y.shape)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if tuple(x.shape) != self.shape:
            raise ValueError(f"SSIMReference: image {list(x.shape)} against a reference of {list(self.shape)}")
        if torch.is_grad_enabled() and x.requires_grad:
            return _SSIMAgainst.apply(x, self)
        with torch.no_grad():
            return self.forward(x)[0]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(dissimilarity, xp, mu_x, num1, num2, den1, den2, ratio, pass_mask)`` (no autograd).

        ``pass_mask``: where the clamp's input lies within [0, 1] (bounds included, as ``torch.clamp``
        passes gradients), ``None`` when that holds everywhere (then the clamp is skipped: one reduction
        instead of a clamp and three comparisons over the maps).
        """
        # in place wherever an intermediate is not needed again (fewer fresh pages to fault in)
        xp = F.pad(x, (1, 1, 1, 1), mode="reflect")
        mu_x = box_mean3(xp)
        mu_x_sq = mu_x * mu_x
        sigma_x = box_mean3(xp * xp).sub_(mu_x_sq)
        num2 = box_mean3(xp * self.yp).sub_(mu_x * self.mu).mul_(2).add_(_C2)       # 2 sigma_xy + C2
        num1 = (2 * mu_x).mul_(self.mu).add_(_C1)
        den1 = mu_x_sq.add_(self.mu_sq).add_(_C1)
        den2 = sigma_x.add_(self.sigma).add_(_C2)
        ratio = (num1 * num2).div_(den1 * den2)
        unclamped = (1 - ratio).div_(2)
        lo, hi = torch.aminmax(unclamped)
        if bool(lo >= 0) and bool(hi <= 1):
            return unclamped, xp, mu_x, num1, num2, den1, den2, ratio, None
        pass_mask = (unclamped >= 0) & (unclamped <= 1)
        return torch.clamp(unclamped, 0, 1), xp, mu_x, num1, num2, den1, den2, ratio, pass_mask


class _SSIMAgainst(torch.autograd.Function):
    """``SSIMReference(y)(x)`` differentiated by hand with respect to ``x``.

    With ``S = N1 N2 / (D1 D2)``, ``N1 = 2 mu_x mu_y + C1``, ``N2 = 2 s_xy + C2``, ``D1 = mu_x^2 + mu_y^2 + C1``,
    ``D2 = s_x + s_y + C2``, the output ``(1 - S) / 2`` and ``q = dL/dout / (D1 D2)`` (0 where clamped):
    ``dL/dmu_x = q (mu_y (N1 - N2) + mu_x S (D2 - D1))``, ``dL/dE[xx] = q S D1 / 2``, ``dL/dE[xy] = -q N1``;
    each goes back through the 3x3 mean (its adjoint), then ``dL/dxp = g_mu + 2 xp g_xx + yp g_xy`` and back
    through the reflection padding.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, ref: SSIMReference) -> torch.Tensor:  # type: ignore[override]
        out, xp, mu_x, num1, num2, den1, den2, ratio, pass_mask = ref.forward(x)
        ctx.ref = ref
        ctx.clamped = pass_mask is not None
        ctx.save_for_backward(xp, mu_x, num1, num2, den1, den2, ratio, *([pass_mask] if ctx.clamped else []))
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        xp, mu_x, num1, num2, den1, den2, ratio, *pass_mask = ctx.saved_tensors
        ref: SSIMReference = ctx.ref
        q = (grad * pass_mask[0] if ctx.clamped else grad).div(den1 * den2)
        qs = q * ratio
        g_mu = (num1 - num2).mul_(ref.mu).mul_(q)
        g_mu += (den2 - den1).mul_(mu_x).mul_(qs)
        gxp = _box_mean3_transposed(g_mu)
        del g_mu
        gxp.addcmul_(_box_mean3_transposed(qs.mul_(den1)), xp)            # 2 xp * box^T(q S D1 / 2)
        gxp.addcmul_(_box_mean3_transposed(q.mul_(num1)), ref.yp, value=-1.0)
        return _reflection_pad1_backward(gxp), None


def ssim_map(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel SSIM dissimilarity ``clamp((1 - SSIM) / 2, 0, 1)`` (3x3 mean, reflection padding).

    Same shape as the inputs (per channel); 0 where the 3x3 neighbourhoods agree. Symmetric in ``x`` and
    ``y`` (bitwise). When at most one of the two needs gradients (as in both systems' losses: a warped
    image against a fixed one) it runs through :class:`SSIMReference`.
    """
    grad = torch.is_grad_enabled()
    x_grad, y_grad = grad and x.requires_grad, grad and y.requires_grad
    if x_grad and y_grad:
        return _ssim_autograd(x, y)
    if y_grad:
        x, y = y, x
    return SSIMReference(y)(x)


def gradient_x(img: torch.Tensor) -> torch.Tensor:
    """Horizontal forward differences ``(B, C, H, W - 1)``."""
    return img[:, :, :, :-1] - img[:, :, :, 1:]


def gradient_y(img: torch.Tensor) -> torch.Tensor:
    """Vertical forward differences ``(B, C, H - 1, W)``."""
    return img[:, :, :-1, :] - img[:, :, 1:, :]


def edge_aware_smoothness(disp: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
    """Per-sample edge-aware smoothness ``(B,)``: ``mean|d_x disp| e^{-|d_x I|} + mean|d_y disp| e^{-|d_y I|}``.

    Image gradients are averaged over the colour channels. The batch mean of the result equals the
    published (batch-pooled) term, since every sample has the same number of pixels.
    """
    gdx = gradient_x(disp).abs()
    gdy = gradient_y(disp).abs()
    gix = gradient_x(img).abs().mean(1, keepdim=True)
    giy = gradient_y(img).abs().mean(1, keepdim=True)
    sx = (gdx * torch.exp(-gix)).mean(dim=(1, 2, 3))
    sy = (gdy * torch.exp(-giy)).mean(dim=(1, 2, 3))
    return sx + sy
