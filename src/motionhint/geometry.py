"""SE(3) numerics: pure functions, no I/O.

Conventions (see docs/architecture.md):

* A pose is a 4x4 float64 camera-to-world matrix; 3x4 matrices are accepted where noted.
* A relative pose of frames k-1 -> k is ``rel_k = inv(G_{k-1}) @ G_k``.
* A 6-vector is ``[tx, ty, tz, rx, ry, rz]``: the translation column of the matrix, then the rotation as
  an axis-angle vector (``T = [R(r) | t]``; this is *not* the SE(3) exponential of a twist).
* Quaternions are ``(x, y, z, w)``.

The numpy functions work in float64 and broadcast over any leading dimensions. The ``*_torch``
functions are differentiable batched counterparts (float32 or float64, any leading dimensions);
torch is imported inside them, so importing this module stays cheap for the many callers that never
touch torch (importing torch costs about two seconds on the reference machine).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from motionhint.errors import MotionHintError

if TYPE_CHECKING:  # pragma: no cover
    import torch

__all__ = [
    "hat", "vee", "axis_angle_to_matrix", "matrix_to_axis_angle", "rotation_angle",
    "quat_to_matrix", "matrix_to_quat", "vec_to_se3", "se3_to_vec", "to_homogeneous",
    "make_se3", "invert_se3", "compose", "relative_pose", "absolute_to_relative",
    "relative_to_absolute", "umeyama", "project_to_so3", "orthonormality_error",
    "vec_to_se3_torch", "se3_to_vec_torch", "axis_angle_to_matrix_torch",
    "matrix_to_axis_angle_torch", "invert_se3_torch", "hat_torch", "vee_torch",
]

# Below this squared angle the closed forms are replaced by their Taylor series.
_SMALL_SQ_F64 = 1e-8
_SMALL_SQ_F32 = 1e-4
# Above this angle the log map reads the axis from the symmetric part of R (stable near pi).
_NEAR_PI_COS = -0.7


def _as_f64(x: Any) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def _check_last(x: np.ndarray, shape: tuple[int, ...], name: str) -> None:
    if x.ndim < len(shape) or x.shape[x.ndim - len(shape):] != shape:
        raise ValueError(f"{name}: expected shape [..., {', '.join(map(str, shape))}], got {list(x.shape)}")


# --------------------------------------------------------------------------------------------------------------
# SO(3)
# --------------------------------------------------------------------------------------------------------------

def hat(w: Any) -> np.ndarray:
    """Skew-symmetric matrices ``[w]_x`` of vectors ``w[..., 3]`` -> ``[..., 3, 3]``."""
    w = _as_f64(w)
    _check_last(w, (3,), "hat")
    z = np.zeros(w.shape[:-1])
    x, y, zz = w[..., 0], w[..., 1], w[..., 2]
    return np.stack([
        np.stack([z, -zz, y], -1),
        np.stack([zz, z, -x], -1),
        np.stack([-y, x, z], -1),
    ], -2)


def vee(M: Any) -> np.ndarray:
    """The vector of the antisymmetric part of ``M[..., 3, 3]``: ``vee(hat(w)) == w``."""
    M = _as_f64(M)
    _check_last(M, (3, 3), "vee")
    return 0.5 * np.stack([M[..., 2, 1] - M[..., 1, 2],
                           M[..., 0, 2] - M[..., 2, 0],
                           M[..., 1, 0] - M[..., 0, 1]], -1)


def axis_angle_to_matrix(r: Any) -> np.ndarray:
    """Rodrigues' formula: axis-angle vectors ``r[..., 3]`` -> rotation matrices ``[..., 3, 3]``."""
    r = _as_f64(r)
    _check_last(r, (3,), "axis_angle_to_matrix")
    th2 = np.sum(r * r, axis=-1)
    small = th2 < _SMALL_SQ_F64
    th = np.sqrt(np.where(small, 1.0, th2))
    # A = sin(t)/t, B = (1 - cos(t))/t^2 = 2 sin^2(t/2) / t^2 (no cancellation)
    a = np.where(small, 1.0 - th2 / 6.0 + th2 * th2 / 120.0, np.sin(th) / th)
    b = np.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, 2.0 * (np.sin(0.5 * th) / th) ** 2)
    K = hat(r)
    K2 = K @ K
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * K2


def rotation_angle(R: Any) -> np.ndarray:
    """Rotation angles in radians, in [0, pi], of ``R[..., 3, 3]`` (atan2 form, accurate at 0 and pi)."""
    R = _as_f64(R)
    _check_last(R, (3, 3), "rotation_angle")
    s = np.linalg.norm(vee(R), axis=-1)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(s, c)


def matrix_to_axis_angle(R: Any) -> np.ndarray:
    """Log map: rotation matrices ``[..., 3, 3]`` -> axis-angle vectors ``[..., 3]`` with angle in [0, pi].

    Near zero the vector comes from the antisymmetric part (series for ``t / sin t``); near pi the axis
    comes from the symmetric part ``(R + R^T)/2 = cos t I + (1 - cos t) a a^T`` (column of the largest
    diagonal entry), with its sign taken from the antisymmetric part. At exactly pi either sign is valid.
    """
    R = _as_f64(R)
    _check_last(R, (3, 3), "matrix_to_axis_angle")
    w = vee(R)                                   # sin(t) * axis
    s2 = np.sum(w * w, axis=-1)
    s = np.sqrt(s2)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    th = np.arctan2(s, c)
    # ordinary branch: r = w * t / sin(t)
    small = (s2 < _SMALL_SQ_F64) & (c > 0)
    factor = np.where(small, 1.0 + s2 / 6.0 + 3.0 * s2 * s2 / 40.0, th / np.where(small | (s == 0), 1.0, s))
    r = w * factor[..., None]
    # near-pi branch
    near_pi = c < _NEAR_PI_COS
    if np.any(near_pi):
        Rp = R[near_pi]
        cp = np.clip(c[near_pi], -1.0, 1.0)
        S = 0.5 * (Rp + np.swapaxes(Rp, -1, -2))
        aa = (S - cp[:, None, None] * np.eye(3)) / (1.0 - cp)[:, None, None]   # a a^T
        diag = np.diagonal(aa, axis1=-2, axis2=-1)
        i = np.argmax(diag, axis=-1)
        idx = np.arange(len(i))
        axis = aa[idx, :, i] / np.sqrt(np.maximum(diag[idx, i], 1e-300))[:, None]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        sign = np.where(np.sum(axis * w[near_pi], axis=-1) < 0, -1.0, 1.0)
        r[near_pi] = axis * (sign * th[near_pi])[:, None]
    return r


def quat_to_matrix(q: Any) -> np.ndarray:
    """Quaternions ``(x, y, z, w)`` ``[..., 4]`` (normalised first) -> rotation matrices ``[..., 3, 3]``."""
    q = _as_f64(q)
    _check_last(q, (4,), "quat_to_matrix")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0):
        raise ValueError("quat_to_matrix: zero quaternion")
    x, y, z, w = np.moveaxis(q / n, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quat(R: Any) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` -> unit quaternions ``(x, y, z, w)`` with ``w >= 0``.

    Shepperd's method: of the four algebraically equivalent formulas, the one dividing by the largest
    of ``|w|, |x|, |y|, |z|`` is used.
    """
    R = _as_f64(R)
    _check_last(R, (3, 3), "matrix_to_quat")
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # 4*q_i^2 candidates (w, x, y, z)
    cand = np.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    k = np.argmax(cand, axis=-1)
    d = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-300))  # = 2|q_k|
    s21, s02, s10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    a01, a02, a12 = R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]
    h, inv = 0.5 * d, 0.5 / d                                   # |q_k| and 1 / (4 |q_k|)
    q_w = np.stack([s21 * inv, s02 * inv, s10 * inv, h], -1)
    q_x = np.stack([h, a01 * inv, a02 * inv, s21 * inv], -1)
    q_y = np.stack([a01 * inv, h, a12 * inv, s02 * inv], -1)
    q_z = np.stack([a02 * inv, a12 * inv, h, s10 * inv], -1)
    allq = np.stack([q_w, q_x, q_y, q_z], -2)                       # [..., 4 (case), 4 (xyzw)]
    q = np.take_along_axis(allq, k[..., None, None], -2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def project_to_so3(R: Any) -> np.ndarray:
    """Nearest rotation matrices (Frobenius norm) of ``R[..., 3, 3]``, via the SVD."""
    R = _as_f64(R)
    _check_last(R, (3, 3), "project_to_so3")
    U, _, Vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    D = np.ones(R.shape[:-2] + (3,))
    D[..., 2] = d
    return (U * D[..., None, :]) @ Vt


def orthonormality_error(R: Any) -> np.ndarray:
    """``max |R^T R - I|`` per matrix ``[..., 3, 3]`` (0 for an exact rotation)."""
    R = _as_f64(R)
    _check_last(R, (3, 3), "orthonormality_error")
    E = np.swapaxes(R, -1, -2) @ R - np.eye(3)
    return np.max(np.abs(E), axis=(-2, -1))


# --------------------------------------------------------------------------------------------------------------
# SE(3)
# --------------------------------------------------------------------------------------------------------------

def make_se3(R: Any, t: Any) -> np.ndarray:
    """Assemble ``[..., 4, 4]`` poses from rotations ``[..., 3, 3]`` and translations ``[..., 3]``."""
    R = _as_f64(R)
    t = _as_f64(t)
    _check_last(R, (3, 3), "make_se3 R")
    _check_last(t, (3,), "make_se3 t")
    lead = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(lead + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def to_homogeneous(P: Any) -> np.ndarray:
    """``[..., 3, 4]`` (or ``[..., 4, 4]``, returned as a float64 copy) -> ``[..., 4, 4]``."""
    P = _as_f64(P)
    if P.ndim >= 2 and P.shape[-2:] == (4, 4):
        return P.copy()
    _check_last(P, (3, 4), "to_homogeneous")
    return make_se3(P[..., :3, :3], P[..., :3, 3])


def vec_to_se3(v: Any) -> np.ndarray:
    """6-vectors ``[tx, ty, tz, rx, ry, rz]`` ``[..., 6]`` -> poses ``[..., 4, 4]``."""
    v = _as_f64(v)
    _check_last(v, (6,), "vec_to_se3")
    return make_se3(axis_angle_to_matrix(v[..., 3:]), v[..., :3])


def se3_to_vec(T: Any) -> np.ndarray:
    """Poses ``[..., 4, 4]`` (or ``[..., 3, 4]``) -> 6-vectors ``[..., 6]``."""
    T = _as_f64(T)
    if not (T.ndim >= 2 and T.shape[-2:] in ((4, 4), (3, 4))):
        raise ValueError(f"se3_to_vec: expected shape [..., 4, 4] or [..., 3, 4], got {list(T.shape)}")
    return np.concatenate([T[..., :3, 3], matrix_to_axis_angle(T[..., :3, :3])], -1)


def invert_se3(T: Any) -> np.ndarray:
    """Inverse of rigid transforms ``[..., 4, 4]`` (``[R^T | -R^T t]``)."""
    T = _as_f64(T)
    _check_last(T, (4, 4), "invert_se3")
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_se3(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def compose(a: Any, b: Any) -> np.ndarray:
    """``a @ b`` for poses ``[..., 4, 4]`` (broadcasting)."""
    a = _as_f64(a)
    b = _as_f64(b)
    _check_last(a, (4, 4), "compose a")
    _check_last(b, (4, 4), "compose b")
    return a @ b


def relative_pose(Ta: Any, Tb: Any) -> np.ndarray:
    """``inv(Ta) @ Tb``: the pose of b expressed in the frame of a."""
    return invert_se3(Ta) @ _as_f64(Tb)


def absolute_to_relative(G: Any) -> np.ndarray:
    """Absolute poses ``[..., N, 4, 4]`` -> motions ``[..., N-1, 4, 4]``, ``rel_k = inv(G_{k-1}) @ G_k``."""
    G = _as_f64(G)
    _check_last(G, (4, 4), "absolute_to_relative")
    if G.ndim < 3:
        raise ValueError("absolute_to_relative: expected a sequence of poses [..., N, 4, 4]")
    return invert_se3(G[..., :-1, :, :]) @ G[..., 1:, :, :]


def relative_to_absolute(rel: Any, start: Any = None) -> np.ndarray:
    """Chain motions ``[..., M, 4, 4]`` into ``M + 1`` absolute poses: ``G_0 = start``, ``G_k = G_{k-1} @ rel_k``.

    ``start`` defaults to the identity; it may be a single pose or one per leading batch element.
    """
    rel = _as_f64(rel)
    _check_last(rel, (4, 4), "relative_to_absolute")
    if rel.ndim < 3:
        raise ValueError("relative_to_absolute: expected a sequence of motions [..., M, 4, 4]")
    lead = rel.shape[:-3]
    m = rel.shape[-3]
    out = np.empty(lead + (m + 1, 4, 4))
    g = np.broadcast_to(np.eye(4) if start is None else _as_f64(start), lead + (4, 4)).copy()
    out[..., 0, :, :] = g
    for k in range(m):
        g = g @ rel[..., k, :, :]
        out[..., k + 1, :, :] = g
    return out


def umeyama(src: Any, dst: Any, with_scale: bool = True) -> tuple[np.ndarray, np.ndarray, float]:
    """Similarity ``(R, t, s)`` minimising ``sum ||dst_i - (s R src_i + t)||^2`` (Umeyama 1991).

    ``src`` and ``dst`` are ``[N, 3]`` point sets in correspondence. Computed by evo's
    ``umeyama_alignment`` (which takes ``3 x N`` arrays). ``s`` is 1 when ``with_scale`` is False.
    Degenerate configurations (fewer than 3 points, collinear points) raise MotionHintError.
    """
    from evo.core.geometry import GeometryException, umeyama_alignment

    src = _as_f64(src)
    dst = _as_f64(dst)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"umeyama: expected two [N, 3] arrays, got {list(src.shape)} and {list(dst.shape)}")
    if src.shape[0] < 3:
        raise MotionHintError(f"umeyama: need at least 3 corresponding points, got {src.shape[0]}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise MotionHintError("umeyama: points are not finite")
    # evo's rank test uses an absolute epsilon; test the cross-covariance rank relative to its scale
    cov = (dst - dst.mean(0)).T @ (src - src.mean(0)) / src.shape[0]
    sv = np.linalg.svd(cov, compute_uv=False)
    if not sv[0] > 0 or sv[1] <= 1e-10 * sv[0]:
        raise MotionHintError("umeyama: degenerate point configuration (points coincide or are collinear)")
    try:
        R, t, s = umeyama_alignment(src.T, dst.T, with_scale)
    except GeometryException as e:
        raise MotionHintError(f"umeyama: {e}") from None
    return np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64), float(s)


# --------------------------------------------------------------------------------------------------------------
# torch (differentiable, batched over leading dims, float32 or float64)
# --------------------------------------------------------------------------------------------------------------

def _small_sq(dtype: Any) -> float:
    import torch

    return _SMALL_SQ_F64 if dtype == torch.float64 else _SMALL_SQ_F32


def hat_torch(w: "torch.Tensor") -> "torch.Tensor":
    """:func:`hat` for tensors (differentiable, any dtype and device)."""
    import torch

    z = torch.zeros_like(w[..., 0])
    x, y, zz = w[..., 0], w[..., 1], w[..., 2]
    return torch.stack([
        torch.stack([z, -zz, y], -1),
        torch.stack([zz, z, -x], -1),
        torch.stack([-y, x, z], -1),
    ], -2)


def vee_torch(M: "torch.Tensor") -> "torch.Tensor":
    """:func:`vee` for tensors: the vector of the antisymmetric part of ``M[..., 3, 3]`` (differentiable)."""
    import torch

    return 0.5 * torch.stack([M[..., 2, 1] - M[..., 1, 2],
                              M[..., 0, 2] - M[..., 2, 0],
                              M[..., 1, 0] - M[..., 0, 1]], -1)


def axis_angle_to_matrix_torch(r: "torch.Tensor") -> "torch.Tensor":
    """Differentiable Rodrigues' formula ``r[..., 3]`` -> ``[..., 3, 3]``; exact gradients at ``r = 0``."""
    import torch

    if r.shape[-1:] != (3,):
        raise ValueError(f"axis_angle_to_matrix_torch: expected shape [..., 3], got {list(r.shape)}")
    th2 = (r * r).sum(-1)
    small = th2 < _small_sq(r.dtype)
    th = torch.sqrt(torch.where(small, torch.ones_like(th2), th2))
    a = torch.where(small, 1.0 - th2 / 6.0 + th2 * th2 / 120.0, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, 2.0 * (torch.sin(0.5 * th) / th) ** 2)
    K = hat_torch(r)
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def matrix_to_axis_angle_torch(R: "torch.Tensor") -> "torch.Tensor":
    """Differentiable log map ``[..., 3, 3]`` -> ``[..., 3]`` (angle in [0, pi]).

    Smooth at the identity (series for ``t / sin t``). Near pi the axis comes from the symmetric part,
    as in :func:`matrix_to_axis_angle`; the map is not differentiable at exactly pi (the sign flips).
    """
    import torch

    if R.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_axis_angle_torch: expected shape [..., 3, 3], got {list(R.shape)}")
    w = vee_torch(R)
    s2 = (w * w).sum(-1)
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    small = (s2 < _small_sq(R.dtype)) & (c > 0)
    zero = s2 == 0
    s = torch.sqrt(torch.where(small | zero, torch.ones_like(s2), s2))
    th = torch.atan2(torch.where(small | zero, torch.zeros_like(s), s), c)
    factor = torch.where(small, 1.0 + s2 / 6.0 + 3.0 * s2 * s2 / 40.0, th / s)
    r = w * factor[..., None]
    # near-pi branch, computed for every element (no host synchronisation) and selected with where();
    # its inputs are clamped so that the unselected elements stay finite in the forward and backward pass
    near_pi = c < _NEAR_PI_COS
    cp = torch.clamp(c, -1.0, _NEAR_PI_COS)
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    S = 0.5 * (R + R.transpose(-1, -2))
    aa = (S - cp[..., None, None] * eye) / (1.0 - cp)[..., None, None]      # a a^T where near pi
    diag = torch.diagonal(aa, dim1=-2, dim2=-1)
    i = torch.argmax(diag, dim=-1)
    col = torch.gather(aa, -1, i[..., None, None].expand(aa.shape[:-1] + (1,)))[..., 0]
    dii = torch.gather(diag, -1, i[..., None])[..., 0]
    axis = col / torch.sqrt(torch.clamp(dii, min=1e-30))[..., None]
    axis = axis / torch.clamp(torch.linalg.vector_norm(axis, dim=-1, keepdim=True), min=1e-30)
    sign = torch.where((axis * w).sum(-1) < 0, -torch.ones_like(c), torch.ones_like(c))
    r_pi = axis * (sign * th)[..., None]                      # th = atan2(s, c) wherever c < 0
    r = torch.where(near_pi[..., None], r_pi, r)
    return r


def vec_to_se3_torch(v: "torch.Tensor") -> "torch.Tensor":
    """Differentiable ``[..., 6]`` -> ``[..., 4, 4]`` (``[R(r) | t]``)."""
    import torch

    if v.shape[-1:] != (6,):
        raise ValueError(f"vec_to_se3_torch: expected shape [..., 6], got {list(v.shape)}")
    R = axis_angle_to_matrix_torch(v[..., 3:])
    top = torch.cat([R, v[..., :3, None]], -1)
    bottom = torch.zeros(v.shape[:-1] + (1, 4), dtype=v.dtype, device=v.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


def se3_to_vec_torch(T: "torch.Tensor") -> "torch.Tensor":
    """Differentiable ``[..., 4, 4]`` (or ``[..., 3, 4]``) -> ``[..., 6]``."""
    import torch

    if T.shape[-2:] not in ((4, 4), (3, 4)):
        raise ValueError(f"se3_to_vec_torch: expected shape [..., 4, 4] or [..., 3, 4], got {list(T.shape)}")
    return torch.cat([T[..., :3, 3], matrix_to_axis_angle_torch(T[..., :3, :3])], -1)


def invert_se3_torch(T: "torch.Tensor") -> "torch.Tensor":
    """Differentiable inverse of rigid transforms ``[..., 4, 4]``."""
    import torch

    if T.shape[-2:] != (4, 4):
        raise ValueError(f"invert_se3_torch: expected shape [..., 4, 4], got {list(T.shape)}")
    Rt = T[..., :3, :3].transpose(-1, -2)
    t = -(Rt @ T[..., :3, 3:4])
    top = torch.cat([Rt, t], -1)
    return torch.cat([top, T[..., 3:4, :]], -2)
