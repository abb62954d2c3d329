"""SE(3) numerics: round trips, identities, Umeyama, torch agreement and gradients."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from motionhint import geometry as g
from motionhint.errors import MotionHintError


def random_axes(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.standard_normal((n, 3))
    return a / np.linalg.norm(a, axis=1, keepdims=True)


ANGLE_RANGES = {
    "generic": (0.0, np.pi - 1e-3),
    "tiny": (1e-12, 1e-5),
    "small": (1e-5, 1e-2),
    "near_pi": (np.pi - 1e-3, np.pi - 1e-10),
}


def rotvecs(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    """Random axes; angles log-uniform in [lo, hi] near 0, log-uniform in distance from pi near pi."""
    if lo > 0 and hi / lo > 100:
        ang = np.exp(rng.uniform(np.log(lo), np.log(hi), n))
    elif np.pi - hi > 0 and (np.pi - lo) / (np.pi - hi) > 100:
        ang = np.pi - np.exp(rng.uniform(np.log(np.pi - hi), np.log(np.pi - lo), n))
    else:
        ang = rng.uniform(lo, hi, n)
    return random_axes(rng, n) * ang[:, None]


# ---- SO(3) ------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", list(ANGLE_RANGES))
def test_axis_angle_round_trip(kind: str) -> None:
    rng = np.random.default_rng(1)
    r = rotvecs(rng, 500, *ANGLE_RANGES[kind])
    R = g.axis_angle_to_matrix(r)
    np.testing.assert_allclose(R, Rotation.from_rotvec(r).as_matrix(), atol=1e-14, rtol=0)
    assert g.orthonormality_error(R).max() < 1e-14
    np.testing.assert_allclose(g.matrix_to_axis_angle(R), r, atol=1e-9, rtol=0)
    np.testing.assert_allclose(g.rotation_angle(R), np.linalg.norm(r, axis=1), atol=1e-9, rtol=0)


def test_axis_angle_zero_and_exact_pi() -> None:
    assert np.array_equal(g.axis_angle_to_matrix(np.zeros(3)), np.eye(3))
    assert np.array_equal(g.matrix_to_axis_angle(np.eye(3)), np.zeros(3))
    rng = np.random.default_rng(2)
    r = random_axes(rng, 200) * np.pi
    R = g.axis_angle_to_matrix(r)
    back = g.matrix_to_axis_angle(R)
    # at exactly pi, r and -r are the same rotation
    np.testing.assert_allclose(np.abs(np.sum(back * r, axis=1)), np.pi ** 2, atol=1e-9)
    np.testing.assert_allclose(g.axis_angle_to_matrix(back), R, atol=1e-12)
    # the rotations about the coordinate axes (the symmetric part is diagonal, a classic failure case)
    for axis in np.eye(3):
        R = g.axis_angle_to_matrix(axis * np.pi)
        np.testing.assert_allclose(np.abs(g.matrix_to_axis_angle(R)), axis * np.pi, atol=1e-12)


def test_log_map_matches_scipy_on_random_rotations() -> None:
    rot = Rotation.random(1000, random_state=3)
    np.testing.assert_allclose(g.matrix_to_axis_angle(rot.as_matrix()), rot.as_rotvec(), atol=1e-12)


def test_hat_vee() -> None:
    rng = np.random.default_rng(4)
    w, u = rng.standard_normal((2, 50, 3))
    np.testing.assert_allclose(g.hat(w) @ u[..., None], np.cross(w, u)[..., None], atol=1e-14)
    np.testing.assert_allclose(g.vee(g.hat(w)), w, atol=0)


@pytest.mark.parametrize("kind", list(ANGLE_RANGES))
def test_quaternion_round_trips(kind: str) -> None:
    rng = np.random.default_rng(5)
    R = g.axis_angle_to_matrix(rotvecs(rng, 400, *ANGLE_RANGES[kind]))
    q = g.matrix_to_quat(R)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(g.quat_to_matrix(q), R, atol=1e-14)
    ref = Rotation.from_matrix(R).as_quat()                    # scipy is xyzw too
    ref[ref[:, 3] < 0] *= -1
    np.testing.assert_allclose(q, ref, atol=1e-12)


def test_quaternion_conventions() -> None:
    # 90 degrees about z: x -> y
    q = np.array([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    np.testing.assert_allclose(g.quat_to_matrix(q) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # scaled and negated quaternions give the same rotation; matrix_to_quat returns w >= 0
    rng = np.random.default_rng(6)
    qs = rng.standard_normal((100, 4))
    R = g.quat_to_matrix(qs)
    np.testing.assert_allclose(g.quat_to_matrix(-3.0 * qs), R, atol=1e-14)
    back = g.matrix_to_quat(R)
    unit = qs / np.linalg.norm(qs, axis=1, keepdims=True)
    unit[unit[:, 3] < 0] *= -1
    np.testing.assert_allclose(back, unit, atol=1e-13)
    with pytest.raises(ValueError, match="zero quaternion"):
        g.quat_to_matrix(np.zeros(4))


def test_project_to_so3() -> None:
    rng = np.random.default_rng(7)
    R = g.axis_angle_to_matrix(rotvecs(rng, 100, 0, np.pi))
    np.testing.assert_allclose(g.project_to_so3(R), R, atol=1e-14)
    noisy = np.round(R, 7)                                   # a 7-decimal file
    P = g.project_to_so3(noisy)
    assert g.orthonormality_error(P).max() < 1e-14
    np.testing.assert_allclose(np.linalg.det(P), 1.0, atol=1e-14)
    np.testing.assert_allclose(P, R, atol=1e-6)
    # a reflection is mapped to a proper rotation
    assert np.linalg.det(g.project_to_so3(np.diag([1.0, 1.0, -1.0]))) > 0


# ---- SE(3) ------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", list(ANGLE_RANGES))
def test_se3_vector_round_trip(kind: str) -> None:
    rng = np.random.default_rng(8)
    v = np.concatenate([rng.standard_normal((300, 3)) * 10, rotvecs(rng, 300, *ANGLE_RANGES[kind])], 1)
    T = g.vec_to_se3(v)
    assert T.shape == (300, 4, 4) and T.dtype == np.float64
    np.testing.assert_array_equal(T[:, 3], np.tile([0, 0, 0, 1.0], (300, 1)))
    np.testing.assert_array_equal(T[:, :3, 3], v[:, :3])       # the translation is stored as is
    np.testing.assert_allclose(g.se3_to_vec(T), v, atol=1e-9, rtol=0)
    np.testing.assert_allclose(g.se3_to_vec(T[:, :3, :]), v, atol=1e-9, rtol=0)


def test_batched_leading_dims() -> None:
    rng = np.random.default_rng(9)
    v = rng.standard_normal((2, 3, 5, 6))
    T = g.vec_to_se3(v)
    assert T.shape == (2, 3, 5, 4, 4)
    np.testing.assert_allclose(g.se3_to_vec(T), g.se3_to_vec(T.reshape(-1, 4, 4)).reshape(v.shape))
    assert g.vec_to_se3(v[0, 0, 0]).shape == (4, 4)
    rel = g.absolute_to_relative(T)
    assert rel.shape == (2, 3, 4, 4, 4)
    np.testing.assert_allclose(g.relative_to_absolute(rel, start=T[..., 0, :, :]), T, atol=1e-12)


def test_inverse_and_composition_identities() -> None:
    rng = np.random.default_rng(10)
    A, B, C = g.vec_to_se3(rng.standard_normal((3, 50, 6)) * [5, 5, 5, 1, 1, 1])
    eye = np.broadcast_to(np.eye(4), A.shape)
    np.testing.assert_allclose(g.compose(A, g.invert_se3(A)), eye, atol=1e-13)
    np.testing.assert_allclose(g.invert_se3(A), np.linalg.inv(A), atol=1e-12)
    np.testing.assert_allclose(g.invert_se3(g.invert_se3(A)), A, atol=1e-13)
    np.testing.assert_allclose(g.invert_se3(g.compose(A, B)), g.compose(g.invert_se3(B), g.invert_se3(A)),
                               atol=1e-12)
    np.testing.assert_allclose(g.compose(g.compose(A, B), C), g.compose(A, g.compose(B, C)), atol=1e-11)
    np.testing.assert_allclose(g.relative_pose(A, B), np.linalg.inv(A) @ B, atol=1e-12)
    np.testing.assert_allclose(g.compose(A, g.relative_pose(A, B)), B, atol=1e-12)


def test_absolute_relative_round_trip() -> None:
    rng = np.random.default_rng(11)
    G = g.vec_to_se3(rng.standard_normal((40, 6)))
    rel = g.absolute_to_relative(G)
    assert rel.shape == (39, 4, 4)
    # convention: rel_k = inv(G_{k-1}) G_k, i.e. G_k = G_{k-1} rel_k
    np.testing.assert_allclose(G[:-1] @ rel, G[1:], atol=1e-12)
    np.testing.assert_allclose(g.relative_to_absolute(rel, start=G[0]), G, atol=1e-11)
    chained = g.relative_to_absolute(rel)
    np.testing.assert_array_equal(chained[0], np.eye(4))
    np.testing.assert_allclose(chained, np.linalg.inv(G[0]) @ G, atol=1e-11)
    assert g.relative_to_absolute(np.zeros((0, 4, 4))).shape == (1, 4, 4)


def test_umeyama_recovers_a_known_similarity() -> None:
    rng = np.random.default_rng(12)
    src = rng.standard_normal((200, 3)) * [30, 2, 50]
    R = g.axis_angle_to_matrix(np.array([0.3, -1.2, 2.0]))
    t = np.array([4.0, -7.0, 12.5])
    s = 0.37
    dst = s * src @ R.T + t
    R_hat, t_hat, s_hat = g.umeyama(src, dst)
    np.testing.assert_allclose(R_hat, R, atol=1e-12)
    np.testing.assert_allclose(t_hat, t, atol=1e-10)
    assert s_hat == pytest.approx(s, abs=1e-12)
    # without scale: a rigid motion is recovered exactly, and the scale is 1
    R2, t2, s2 = g.umeyama(src, src @ R.T + t, with_scale=False)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-10)
    assert s2 == 1.0
    # with noise, the estimate minimises the residual: any perturbation of it is worse
    noisy = dst + 0.05 * rng.standard_normal(dst.shape)
    Rn, tn, sn = g.umeyama(src, noisy)

    def cost(Rx: np.ndarray, tx: np.ndarray, sx: float) -> float:
        return float(np.sum((noisy - (sx * src @ Rx.T + tx)) ** 2))

    best = cost(Rn, tn, sn)
    dR = g.axis_angle_to_matrix(np.array([1e-4, 0, 0]))
    assert best < cost(Rn @ dR, tn, sn)
    assert best < cost(Rn, tn + 1e-3, sn)
    assert best < cost(Rn, tn, sn * 1.001)


def test_umeyama_degenerate_inputs() -> None:
    line = np.outer(np.arange(10.0), [1.0, 2.0, 3.0])
    with pytest.raises(MotionHintError, match="umeyama"):
        g.umeyama(line, line)
    with pytest.raises(MotionHintError, match="at least 3"):
        g.umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        g.umeyama(np.zeros((5, 3)), np.zeros((4, 3)))
    bad = np.ones((5, 3))
    bad[2, 1] = np.nan
    with pytest.raises(MotionHintError, match="not finite"):
        g.umeyama(bad, np.ones((5, 3)))


def test_shape_errors() -> None:
    with pytest.raises(ValueError, match=r"\[\.\.\., 6\]"):
        g.vec_to_se3(np.zeros(5))
    with pytest.raises(ValueError, match="4, 4"):
        g.invert_se3(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="sequence"):
        g.absolute_to_relative(np.eye(4))


def test_import_does_not_load_torch() -> None:
    code = "import sys, motionhint.geometry, motionhint.trajectory, motionhint.kitti; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ---- torch ------------------------------------------------------------------------------------------------------

torch = pytest.importorskip("torch")


def _np(x: "torch.Tensor") -> np.ndarray:
    return x.detach().to(torch.float64).numpy()


@pytest.mark.parametrize("dtype,atol", [("float64", 1e-12), ("float32", 2e-6)])
@pytest.mark.parametrize("kind", list(ANGLE_RANGES))
def test_torch_matches_numpy(dtype: str, atol: float, kind: str) -> None:
    dt = getattr(torch, dtype)
    rng = np.random.default_rng(13)
    lo, hi = ANGLE_RANGES[kind]
    if dtype == "float32" and kind == "near_pi":
        hi = np.pi - 1e-3            # closer to pi the float32 input itself rounds onto the sign ambiguity
    v = np.concatenate([rng.standard_normal((200, 3)), rotvecs(rng, 200, lo, hi)], 1)
    T = g.vec_to_se3(v)
    Tt = g.vec_to_se3_torch(torch.tensor(v, dtype=dt))
    assert Tt.dtype == dt and Tt.shape == (200, 4, 4)
    np.testing.assert_allclose(_np(Tt), T, atol=atol)
    vt = g.se3_to_vec_torch(torch.tensor(T, dtype=dt))
    assert vt.dtype == dt
    np.testing.assert_allclose(_np(vt), v, atol=atol * (10 if kind in ("generic", "near_pi") else 1))
    np.testing.assert_allclose(_np(g.invert_se3_torch(torch.tensor(T, dtype=dt))), g.invert_se3(T), atol=atol * 10)
    np.testing.assert_allclose(_np(g.axis_angle_to_matrix_torch(torch.tensor(v[:, 3:], dtype=dt))), T[:, :3, :3],
                               atol=atol)


def test_hat_vee_torch_match_numpy() -> None:
    rng = np.random.default_rng(5)
    w = rng.standard_normal((7, 2, 3))
    M = rng.standard_normal((7, 2, 3, 3))          # not antisymmetric: vee reads the antisymmetric part
    np.testing.assert_array_equal(_np(g.hat_torch(torch.tensor(w))), g.hat(w))
    np.testing.assert_allclose(_np(g.vee_torch(torch.tensor(M))), g.vee(M), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(_np(g.vee_torch(g.hat_torch(torch.tensor(w)))), w)


def test_torch_exact_pi_and_batching() -> None:
    r = torch.tensor(random_axes(np.random.default_rng(14), 20) * np.pi)
    R = g.axis_angle_to_matrix_torch(r)
    back = g.matrix_to_axis_angle_torch(R)
    assert torch.allclose(g.axis_angle_to_matrix_torch(back), R, atol=1e-12)
    v = torch.randn(2, 3, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    T = g.vec_to_se3_torch(v)
    assert T.shape == (2, 3, 4, 4)
    assert torch.allclose(g.se3_to_vec_torch(T), v, atol=1e-12)
    assert torch.allclose(g.invert_se3_torch(T) @ T, torch.eye(4, dtype=torch.float64).expand(2, 3, 4, 4),
                          atol=1e-12)


def _rand(shape: tuple[int, ...], scale: float = 1.0, seed: int = 0) -> "torch.Tensor":
    gen = torch.Generator().manual_seed(seed)
    return (torch.randn(*shape, dtype=torch.float64, generator=gen) * scale).requires_grad_()


def test_gradcheck_vec_to_se3() -> None:
    assert torch.autograd.gradcheck(g.vec_to_se3_torch, (_rand((4, 6)),))
    assert torch.autograd.gradcheck(g.vec_to_se3_torch, (torch.zeros(2, 6, dtype=torch.float64, requires_grad=True),))
    tiny = _rand((4, 6), seed=1)
    with torch.no_grad():
        tiny[:, 3:] *= 1e-7
    assert torch.autograd.gradcheck(g.vec_to_se3_torch, (tiny,))


def test_gradcheck_log_map() -> None:
    # generic rotations away from pi, perturbed freely in R^{3x3} by gradcheck
    r = torch.tensor(rotvecs(np.random.default_rng(15), 6, 0.1, 2.0))
    R = g.axis_angle_to_matrix_torch(r).detach().requires_grad_()
    assert torch.autograd.gradcheck(g.matrix_to_axis_angle_torch, (R,))
    # the near-pi branch is differentiable too (away from exactly pi)
    r = torch.tensor(rotvecs(np.random.default_rng(16), 4, 2.5, 3.0))
    R = g.axis_angle_to_matrix_torch(r).detach().requires_grad_()
    assert torch.autograd.gradcheck(g.matrix_to_axis_angle_torch, (R,))
    # at and near the identity
    eye = torch.eye(3, dtype=torch.float64).repeat(2, 1, 1).requires_grad_()
    assert torch.autograd.gradcheck(g.matrix_to_axis_angle_torch, (eye,))
    r = torch.tensor(rotvecs(np.random.default_rng(17), 4, 1e-8, 1e-5))
    R = g.axis_angle_to_matrix_torch(r).detach().requires_grad_()
    assert torch.autograd.gradcheck(g.matrix_to_axis_angle_torch, (R,))
    # through the full round trip
    assert torch.autograd.gradcheck(lambda v: g.se3_to_vec_torch(g.vec_to_se3_torch(v)), (_rand((3, 6), seed=2),))


def test_gradients_at_zero_are_the_generators() -> None:
    for dt in (torch.float32, torch.float64):
        J = torch.autograd.functional.jacobian(g.axis_angle_to_matrix_torch, torch.zeros(3, dtype=dt))
        for i in range(3):
            e = np.zeros(3)
            e[i] = 1.0
            np.testing.assert_allclose(_np(J[..., i]), g.hat(e), atol=1e-7)
        # and the log map's Jacobian at the identity inverts it: d r / d R = 1/2 vee(dR - dR^T)
        Jl = torch.autograd.functional.jacobian(g.matrix_to_axis_angle_torch, torch.eye(3, dtype=dt))
        assert torch.isfinite(Jl).all()
        dR = torch.tensor(g.hat(np.array([0.3, -0.2, 0.5])), dtype=dt)
        np.testing.assert_allclose(_np(torch.einsum("iab,ab->i", Jl, dR)), [0.3, -0.2, 0.5], atol=1e-6)


def test_float32_gradients_are_finite_at_tiny_angles() -> None:
    v = torch.zeros(5, 6, dtype=torch.float32)
    v[1:, 3:] = torch.tensor([1e-12, 1e-6, 1e-3, 1e-1])[:, None]
    v.requires_grad_()
    loss = g.se3_to_vec_torch(g.vec_to_se3_torch(v)).square().sum()
    loss.backward()
    assert torch.isfinite(v.grad).all()
    np.testing.assert_allclose(_np(v.grad), 2 * _np(v), atol=1e-5)     # d/dv |f(v)|^2 with f = identity


def test_log_map_gradients_stay_finite_in_mixed_batches() -> None:
    """Each element takes one branch; the others must not leak NaN into the gradients."""
    r = np.concatenate([np.zeros((1, 3)), [[1e-9, 0, 0]], [[0.5, -0.3, 0.2]], [[0, 0, np.pi - 1e-4]],
                        random_axes(np.random.default_rng(18), 1) * np.pi])
    R = g.axis_angle_to_matrix_torch(torch.tensor(r)).detach().requires_grad_()
    g.matrix_to_axis_angle_torch(R).square().sum().backward()
    assert torch.isfinite(R.grad).all()
    junk = torch.randn(6, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3)).requires_grad_()
    g.matrix_to_axis_angle_torch(junk).sum().backward()
    assert torch.isfinite(junk.grad).all()
