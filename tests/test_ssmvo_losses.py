"""SSM-VO loss terms and warping: known warps of a rendered plane, auto-masking, consistency, smoothness."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from motionhint import geometry
from motionhint.ssmvo import layers, losses


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


H, W = 64, 96


def intrinsics(h: int = H, w: int = W) -> np.ndarray:
    return np.array([[0.58 * w, 0, 0.5 * w], [0, 1.92 * h, 0.5 * h], [0, 0, 1.0]])


def render_plane(G: np.ndarray, K: np.ndarray, h: int, w: int, normal=(0.0, -0.25, 1.0),
                 offset: float = 6.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Ray-trace the textured plane ``n . P = offset`` (world frame) seen by a camera at pose ``G``.

    Returns the image ``(3, h, w)`` in [0, 1] and the camera-frame depth ``(1, h, w)`` (float32).
    The texture is smooth (periods of many pixels), so bilinear resampling is nearly exact.
    """
    n = np.asarray(normal, dtype=np.float64)
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T                # camera frame, z = 1
    d = rays @ G[:3, :3].T
    o = G[:3, 3]
    s = (offset - n @ o) / (d @ n)                                                   # ray parameter = depth
    P = o + s[..., None] * d
    x, y = P[..., 0], P[..., 1]
    img = np.stack([
        0.5 + 0.25 * np.sin(2 * np.pi * x / 2.3) * np.cos(2 * np.pi * y / 0.9),
        0.5 + 0.2 * np.cos(2 * np.pi * (x + y) / 1.7),
        0.45 + 0.3 * np.sin(2 * np.pi * x / 3.1 + 1.0) * np.sin(2 * np.pi * y / 1.3),
    ], 0)
    return torch.tensor(img, dtype=torch.float32), torch.tensor(s[None], dtype=torch.float32)


def scene(motion=(0.05, 0.01, 0.3, 0.004, 0.02, -0.003)):
    """Target at the origin, a source at ``rel`` (pose of the source in the target frame)."""
    K = intrinsics()
    rel = geometry.vec_to_se3(np.asarray(motion, dtype=np.float64))
    tgt, tgt_depth = render_plane(np.eye(4), K, H, W)
    src, src_depth = render_plane(rel, K, H, W)
    return K, rel, tgt, tgt_depth, src, src_depth


def warp(src, tgt_depth, T_tgt_to_src, K, padding="border", extra=None, min_z=None):
    Kt = torch.tensor(K, dtype=torch.float32)[None]
    T = torch.tensor(T_tgt_to_src, dtype=torch.float32)[None]
    return layers.inverse_warp(src[None], tgt_depth[None], T, Kt, torch.linalg.inv(Kt), padding,
                               min_z=min_z, extra=None if extra is None else extra[None])


def interior(mask: torch.Tensor, border: int = 2) -> torch.Tensor:
    m = mask.clone()
    m[..., :border, :] = 0
    m[..., -border:, :] = 0
    m[..., :, :border] = 0
    m[..., :, -border:] = 0
    return m


# --------------------------------------------------------------------------------------------------------------
# SSIM and the photometric error
# --------------------------------------------------------------------------------------------------------------

def test_ssim_is_zero_for_identical_images_and_bounded():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 16, 20, generator=g)
    y = torch.rand(2, 3, 16, 20, generator=g)
    assert torch.all(losses.ssim(x, x) < 1e-6)
    d = losses.ssim(x, y)
    assert d.shape == x.shape
    assert float(d.min()) >= 0 and float(d.max()) <= 1
    assert float(d.mean()) > 0.2
    torch.testing.assert_close(d, losses.ssim(y, x))


def test_ssim_matches_a_direct_evaluation_at_one_pixel():
    g = torch.Generator().manual_seed(1)
    x = torch.rand(1, 1, 6, 7, generator=g, dtype=torch.float64)
    y = torch.rand(1, 1, 6, 7, generator=g, dtype=torch.float64)
    i, j = 3, 4                                            # interior pixel: a plain 3x3 window
    a = x[0, 0, i - 1:i + 2, j - 1:j + 2].reshape(-1)
    b = y[0, 0, i - 1:i + 2, j - 1:j + 2].reshape(-1)
    mx, my = a.mean(), b.mean()
    vx, vy = (a * a).mean() - mx ** 2, (b * b).mean() - my ** 2
    cxy = (a * b).mean() - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx ** 2 + my ** 2 + c1) * (vx + vy + c2))
    assert float(losses.ssim(x, y)[0, 0, i, j]) == pytest.approx(float((1 - s) / 2), abs=1e-12)
    # corner pixel: the window is reflection-padded (row/column 1 mirrored in place of -1)
    xp = torch.nn.functional.pad(x, (1, 1, 1, 1), mode="reflect")
    assert float(xp[0, 0, 0, 0]) == float(x[0, 0, 1, 1])


def test_photometric_error_is_the_published_mix():
    g = torch.Generator().manual_seed(2)
    x = torch.rand(2, 3, 12, 16, generator=g)
    y = torch.rand(2, 3, 12, 16, generator=g)
    e = losses.photometric_error(x, y)
    expect = 0.85 * losses.ssim(x, y).mean(1, keepdim=True) + 0.15 * (x - y).abs().mean(1, keepdim=True)
    torch.testing.assert_close(e, expect)
    assert e.shape == (2, 1, 12, 16)
    torch.testing.assert_close(losses.photometric_error(x, y, use_ssim=False), (x - y).abs().mean(1, keepdim=True))
    assert float(losses.photometric_error(x, x).abs().max()) < 1e-6


# --------------------------------------------------------------------------------------------------------------
# known warps
# --------------------------------------------------------------------------------------------------------------

def test_identity_warp_reproduces_the_image_exactly():
    g = torch.Generator().manual_seed(3)
    img = torch.rand(2, 3, H, W, generator=g)
    depth = 1.0 + 10 * torch.rand(2, 1, H, W, generator=g)
    K = torch.tensor(intrinsics(), dtype=torch.float32).expand(2, 3, 3)
    T = torch.eye(4).expand(2, 4, 4)
    for mode in ("border", "zeros"):
        warped, inside, z, _ = layers.inverse_warp(img, depth, T, K, torch.linalg.inv(K), mode)
        torch.testing.assert_close(warped, img, atol=2e-5, rtol=0)
        torch.testing.assert_close(z, depth, atol=1e-4, rtol=1e-5)
        assert bool(inside.bool().all())


def test_known_warp_of_a_plane_has_near_zero_photometric_error():
    K, rel, tgt, tgt_depth, src, src_depth = scene()
    T_true = np.linalg.inv(rel)                           # maps target-frame points into the source frame
    warped, inside, _, _ = warp(src, tgt_depth, T_true, K)
    mask = interior(inside)
    assert float(mask.mean()) > 0.6                      # most of the view is shared
    err = losses.photometric_error(warped, tgt[None])
    good = float((err * mask).sum() / mask.sum())
    identity = float((losses.photometric_error(src[None], tgt[None]) * mask).sum() / mask.sum())
    # the wrong convention (the motion instead of its inverse) and a wrong depth both fail
    wrong_T, _, _, _ = warp(src, tgt_depth, rel, K)
    wrong = float((losses.photometric_error(wrong_T, tgt[None]) * mask).sum() / mask.sum())
    wrong_d, _, _, _ = warp(src, 0.5 * tgt_depth, T_true, K)
    wrong_depth = float((losses.photometric_error(wrong_d, tgt[None]) * mask).sum() / mask.sum())
    assert good < 2e-3
    assert identity > 20 * good and wrong > 20 * good and wrong_depth > 20 * good


def test_geometry_consistency_is_zero_for_consistent_depths():
    K, rel, tgt, tgt_depth, src, src_depth = scene()
    _, inside, computed, projected = warp(src, tgt_depth, np.linalg.inv(rel), K, "zeros",
                                          extra=src_depth, min_z=1e-3)
    mask = interior(inside)
    diff = losses.depth_inconsistency(computed, projected)
    assert float((diff * mask).sum() / mask.sum()) < 1e-3
    # a source depth map that disagrees (scaled) is inconsistent by (1.5 - 1) / (1.5 + 1) = 0.2
    _, _, computed, projected = warp(src, tgt_depth, np.linalg.inv(rel), K, "zeros",
                                     extra=1.5 * src_depth, min_z=1e-3)
    diff = losses.depth_inconsistency(computed, projected)
    assert float((diff * mask).sum() / mask.sum()) == pytest.approx(0.2, abs=5e-3)


def test_depth_inconsistency_values():
    a = torch.tensor([1.0, 2.0, 3.0, 5.0]).reshape(1, 1, 2, 2)
    b = torch.tensor([1.0, 1.0, 9.0, 0.0]).reshape(1, 1, 2, 2)
    d = losses.depth_inconsistency(a, b).reshape(-1).tolist()
    assert d == pytest.approx([0.0, 1 / 3, 0.5, 1.0])
    torch.testing.assert_close(losses.depth_inconsistency(a, b), losses.depth_inconsistency(b, a))


def test_zeros_padding_reads_zero_outside_and_flags_it():
    img = torch.ones(1, 3, 8, 8)
    depth = torch.ones(1, 1, 8, 8)
    K = torch.tensor([[8.0, 0, 3.5], [0, 8.0, 3.5], [0, 0, 1]])[None]
    T = torch.eye(4)[None].clone()
    T[0, 0, 3] = 0.24                                     # shifts the view by 1.92 pixels
    warped, inside, _, _ = layers.inverse_warp(img, depth, T, K, torch.linalg.inv(K), "zeros")
    outside = ~inside.bool()
    assert int(outside.sum()) == 2 * 8                    # the last two columns
    assert float(warped[outside.expand_as(warped)].abs().max()) == 0.0
    assert float(warped[(~outside).expand_as(warped)].min()) == pytest.approx(1.0)


# --------------------------------------------------------------------------------------------------------------
# MonoDepth2: minimum reprojection and auto-masking
# --------------------------------------------------------------------------------------------------------------

def test_static_frames_under_identity_motion_are_exactly_what_automasking_removes():
    K, rel, tgt, tgt_depth, _, _ = scene()
    sources = torch.stack([tgt, tgt])                    # a camera standing still: both sources = target
    T = np.eye(4)
    warped = torch.cat([warp(s, tgt_depth, T, K)[0] for s in sources])
    reproj = losses.photometric_error(warped, tgt.expand(2, 3, H, W)).reshape(1, 2, H, W)
    identity = losses.photometric_error(sources, tgt.expand(2, 3, H, W)).reshape(1, 2, H, W)
    value, index = losses.min_reprojection(reproj, identity)
    assert bool((index < 2).all())                       # every pixel auto-masked
    assert float(value.abs().max()) < 1e-5
    # without auto-masking the same pixels would be optimised
    _, index = losses.min_reprojection(reproj)
    assert index.shape == (1, H, W)


def test_moving_camera_is_not_masked_and_the_better_source_wins():
    K, rel, tgt, tgt_depth, src, _ = scene()
    bad = torch.flip(src, dims=[2])                      # a source that explains nothing
    warped_good = warp(src, tgt_depth, np.linalg.inv(rel), K)[0]
    warped_bad = warp(bad, tgt_depth, np.linalg.inv(rel), K)[0]
    t2 = tgt.expand(2, 3, H, W)
    reproj = losses.photometric_error(torch.cat([warped_bad, warped_good]), t2).reshape(1, 2, H, W)
    identity = losses.photometric_error(torch.stack([bad, src]), t2).reshape(1, 2, H, W)
    value, index = losses.min_reprojection(reproj, identity)
    centre = index[0, 16:48, 24:72]
    assert float((centre == 3).float().mean()) > 0.95    # warped source 1 chosen
    shares = losses.source_shares(index, 2)
    assert shares.shape == (1, 2) and float(shares.sum()) == pytest.approx(1.0)
    assert float(shares[0, 1]) > 0.8


def test_min_reprojection_tie_breaking_and_values():
    reproj = torch.tensor([[[[0.2]], [[0.5]]], [[[0.3]], [[0.1]]]])        # (B=2, S=2, 1, 1)
    identity = torch.tensor([[[[0.2]], [[0.9]]], [[[0.4]], [[0.4]]]])
    value, index = losses.min_reprojection(reproj, identity, tolerance=1e-5)
    assert index.reshape(-1).tolist() == [0, 3]          # tie -> identity (masked); clear win -> warped 1
    assert value.reshape(-1).tolist() == pytest.approx([0.2, 0.1])
    # within the tolerance the identity still wins, but the value is the unshifted minimum
    reproj2 = identity - 5e-6
    value, index = losses.min_reprojection(reproj2, identity, tolerance=1e-5)
    assert bool((index < 2).all())
    torch.testing.assert_close(value, torch.gather(identity, 1, index.unsqueeze(1)).squeeze(1))
    # deterministic: the same inputs give the same numbers
    v2, i2 = losses.min_reprojection(reproj2, identity, tolerance=1e-5)
    assert torch.equal(v2, value) and torch.equal(i2, index)


def test_source_shares_counts_identity_winners_for_their_source():
    index = torch.tensor([[[0, 1], [2, 3]], [[3, 3], [3, 1]]])              # (B=2, 2, 2), S = 2
    shares = losses.source_shares(index, 2)
    torch.testing.assert_close(shares, torch.tensor([[0.5, 0.5], [0.0, 1.0]]))


# --------------------------------------------------------------------------------------------------------------
# smoothness
# --------------------------------------------------------------------------------------------------------------

def test_smoothness_is_zero_on_constant_disparity_and_scale_free():
    g = torch.Generator().manual_seed(4)
    img = torch.rand(2, 3, 16, 24, generator=g)
    assert torch.all(losses.smoothness(torch.full((2, 1, 16, 24), 0.3), img) == 0)
    disp = torch.rand(2, 1, 16, 24, generator=g) + 0.1
    s = losses.smoothness(disp, img)
    assert s.shape == (2,) and bool((s > 0).all())
    torch.testing.assert_close(losses.smoothness(7.0 * disp, img), s)       # mean-normalised


def test_smoothness_is_edge_aware():
    disp = torch.ones(1, 1, 8, 8)
    disp[..., 4:] = 2.0                                  # a disparity step between columns 3 and 4
    flat = torch.full((1, 3, 8, 8), 0.5)
    edge = flat.clone()
    edge[..., 4:] = 1.0                                  # an image edge at the same place
    s_flat = float(losses.smoothness(disp, flat))
    s_edge = float(losses.smoothness(disp, edge))
    assert s_edge == pytest.approx(s_flat * math.exp(-0.5), rel=1e-5)
    # the value itself: |step| of the normalised disparity (mean 1.5) on 8 of 56 horizontal differences
    assert s_flat == pytest.approx((1.0 / 1.5) * 8 / 56, rel=1e-5)


def test_disp_to_depth_range():
    scaled, depth = layers.disp_to_depth(torch.tensor([0.0, 1.0, 0.5]), 0.1, 100.0)
    assert depth.tolist()[:2] == pytest.approx([100.0, 0.1])
    assert float(scaled[2]) == pytest.approx(0.5 * (10 + 0.01))
    with pytest.raises(ValueError):
        layers.disp_to_depth(torch.zeros(1), 1.0, 0.5)


# --------------------------------------------------------------------------------------------------------------
# SC-Depth
# --------------------------------------------------------------------------------------------------------------

def test_scdepth_pair_maps_masks_and_weights():
    K, rel, tgt, tgt_depth, src, src_depth = scene()
    warped, inside, computed, projected = warp(src, tgt_depth, np.linalg.inv(rel), K, "zeros",
                                               extra=src_depth, min_z=1e-3)
    photo, geo, valid = losses.scdepth_pair_maps(tgt[None], src[None], warped, inside, computed, projected)
    assert photo.shape == (1, 3, H, W) and geo.shape == valid.shape == (1, 1, H, W)
    # away from the image border and from the edge of the region seen by the source (where the 3x3 SSIM
    # window reads the zero padding)
    m = interior(-torch.nn.functional.max_pool2d(-valid, 3, 1, 1))
    assert float(m.mean()) > 0.5                          # the true warp beats the identity almost everywhere
    assert float(losses.masked_mean(photo, m)) < 5e-3
    assert float(losses.masked_mean(geo, m)) < 1e-3
    # static frames: the warp is no better than the un-warped source -> nothing valid
    warped_s, inside_s, c_s, p_s = warp(tgt, tgt_depth, np.eye(4), K, "zeros", extra=tgt_depth, min_z=1e-3)
    _, _, valid_s = losses.scdepth_pair_maps(tgt[None], tgt[None], warped_s, inside_s, c_s, p_s)
    assert float(valid_s.sum()) == 0.0
    # the self-discovered mask scales the photometric map by (1 - D_diff)
    wrong = 3.0 * projected
    p1, g1, _ = losses.scdepth_pair_maps(tgt[None], src[None], warped, inside, computed, wrong)
    p0, _, _ = losses.scdepth_pair_maps(tgt[None], src[None], warped, inside, computed, wrong,
                                        use_dynamic_mask=False)
    torch.testing.assert_close(p1, p0 * (1 - g1))
    assert float(g1[m.bool()].mean()) == pytest.approx(0.5, abs=0.01)


def test_masked_means():
    x = torch.arange(8.0).reshape(2, 1, 2, 2)
    mask = torch.tensor([[1.0, 0.0], [0.0, 1.0]]).expand(2, 1, 2, 2)
    assert float(losses.masked_mean(x, mask)) == pytest.approx((0 + 3 + 4 + 7) / 4)
    assert float(losses.masked_mean(x, mask, min_count=4)) == 0.0
    torch.testing.assert_close(losses.masked_mean_per_sample(x, mask), torch.tensor([1.5, 5.5]))
    empty = torch.zeros_like(mask)
    torch.testing.assert_close(losses.masked_mean_per_sample(x, empty), torch.zeros(2))


def test_box_mean_equals_average_pooling():
    g = torch.Generator().manual_seed(8)
    x = torch.rand(2, 3, 9, 11, generator=g, dtype=torch.float64)
    torch.testing.assert_close(layers.box_mean3(x), torch.nn.functional.avg_pool2d(x, 3, 1), atol=1e-12, rtol=0)
