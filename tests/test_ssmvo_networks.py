"""SSM-VO networks (published key layouts, shapes) and the two systems (losses, conventions, training steps)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from motionhint import geometry
from motionhint.errors import ParamsError
from motionhint.config import from_dict
from motionhint.ssmvo import layers
from motionhint.ssmvo.networks import (
    DepthDecoder, DispResNet, PoseDecoder, PoseResNet, ResNet, ResnetEncoder, adapt_imagenet_state,
)
from motionhint.ssmvo.systems import (
    SYSTEMS, MonoDepth2System, SCDepthSystem, SystemConfig, SystemOutput, build_system,
)

from test_ssmvo_losses import render_plane


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


H, W, B = 64, 64, 2


def make_K(b: int = B, h: int = H, w: int = W) -> torch.Tensor:
    K = torch.tensor([[0.58 * w, 0, 0.5 * w], [0, 1.92 * h, 0.5 * h], [0, 0, 1.0]])
    return K.expand(b, 3, 3).clone()


def random_batch(seed: int = 0) -> dict[str, torch.Tensor]:
    """Frames of a textured plane seen by a moving camera (a different motion per sample), plus noise."""
    g = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    Kn = make_K(1)[0].double().numpy()
    images = []
    for _ in range(B):
        motion = geometry.vec_to_se3(np.array([0.1, 0.0, 0.5, 0.0, 0.02, 0.0]) * (1 + 0.3 * rng.standard_normal(6)))
        poses = (np.linalg.inv(motion), np.eye(4), motion)
        images.append(torch.stack([render_plane(G, Kn, H, W)[0] for G in poses]))
    images = (torch.stack(images) + 0.02 * torch.randn(B, 3, 3, H, W, generator=g)).clamp(0, 1)
    aug = (images * 1.1).clamp(0, 1)
    K = make_K()
    return {"images": images, "images_aug": aug, "K": K, "K_inv": torch.linalg.inv(K)}


# --------------------------------------------------------------------------------------------------------------
# ResNet-18 and the encoders
# --------------------------------------------------------------------------------------------------------------

def test_resnet18_has_torchvisions_layout():
    r = ResNet()
    sd = r.state_dict()
    assert sum(p.numel() for p in r.parameters()) == 11_689_512          # torchvision's resnet18
    for key, shape in [("conv1.weight", (64, 3, 7, 7)), ("bn1.running_var", (64,)),
                       ("layer1.0.conv1.weight", (64, 64, 3, 3)), ("layer1.1.bn2.bias", (64,)),
                       ("layer2.0.downsample.0.weight", (128, 64, 1, 1)), ("layer2.0.downsample.1.running_mean", (128,)),
                       ("layer4.1.conv2.weight", (512, 512, 3, 3)), ("fc.weight", (1000, 512)), ("fc.bias", (1000,))]:
        assert tuple(sd[key].shape) == shape, key
    assert "layer1.0.downsample.0.weight" not in sd
    assert len([k for k in sd if k.endswith("num_batches_tracked")]) == 20
    assert tuple(ResNet(6).conv1.weight.shape) == (64, 6, 7, 7)


def test_encoder_features_strides_channels_and_normalisation():
    torch.manual_seed(0)
    enc = ResnetEncoder(18, 1).eval()
    assert list(enc.state_dict())[0] == "encoder.conv1.weight"
    x = torch.rand(2, 3, H, 96)
    feats = enc(x)
    assert [tuple(f.shape) for f in feats] == [(2, 64, 32, 48), (2, 64, 16, 24), (2, 128, 8, 12),
                                               (2, 256, 4, 6), (2, 512, 2, 3)]
    raw = enc.encoder.features((x - 0.45) / 0.225)
    for a, b in zip(feats, raw):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="6 input channels"):
        ResnetEncoder(18, 2)(x)


def test_imagenet_state_for_a_pose_encoder_is_repeated_and_halved():
    torch.manual_seed(1)
    single = ResNet(3).eval()
    state = adapt_imagenet_state(single.state_dict(), 2)
    assert tuple(state["conv1.weight"].shape) == (64, 6, 7, 7)
    torch.testing.assert_close(state["conv1.weight"][:, :3], single.conv1.weight.detach() / 2)
    pose = ResNet(6).eval()
    pose.load_state_dict(state)
    x = torch.rand(1, 3, H, W)
    with torch.no_grad():       # two identical frames respond like one frame through the ImageNet net
        torch.testing.assert_close(pose.features(torch.cat([x, x], 1))[-1], single.features(x)[-1],
                                   atol=1e-5, rtol=1e-4)


# --------------------------------------------------------------------------------------------------------------
# decoders
# --------------------------------------------------------------------------------------------------------------

def test_depth_decoder_keys_follow_monodepth2():
    dec = DepthDecoder()
    sd = dec.state_dict()
    expect = [f"decoder.{i}.conv.conv.{p}" for i in range(10) for p in ("weight", "bias")]
    expect += [f"decoder.{i}.conv.{p}" for i in range(10, 14) for p in ("weight", "bias")]
    assert list(sd) == expect
    shapes = {k: tuple(v.shape) for k, v in sd.items() if k.endswith("weight")}
    assert shapes["decoder.0.conv.conv.weight"] == (256, 512, 3, 3)      # upconv(4, 0)
    assert shapes["decoder.1.conv.conv.weight"] == (256, 512, 3, 3)      # upconv(4, 1): 256 + 256 skip
    assert shapes["decoder.7.conv.conv.weight"] == (32, 96, 3, 3)        # upconv(1, 1): 32 + 64 skip
    assert shapes["decoder.9.conv.conv.weight"] == (16, 16, 3, 3)        # upconv(0, 1): no skip
    assert shapes["decoder.10.conv.weight"] == (1, 16, 3, 3)             # dispconv scale 0
    assert shapes["decoder.13.conv.weight"] == (1, 128, 3, 3)            # dispconv scale 3


def test_depth_decoder_outputs_and_heads():
    torch.manual_seed(2)
    enc = ResnetEncoder().eval()
    feats = enc(torch.rand(1, 3, H, 96))
    md = DepthDecoder().eval()
    out = md(feats)
    assert sorted(out) == [0, 1, 2, 3]
    for s, d in out.items():
        assert tuple(d.shape) == (1, 1, H // 2 ** s, 96 // 2 ** s)
        assert float(d.detach().min()) > 0 and float(d.detach().max()) < 1
    assert sorted(md(feats, [1])) == [1]
    sc = DepthDecoder(disp_scale=10, disp_offset=0.01).eval()
    sc.load_state_dict(md.state_dict())
    torch.testing.assert_close(sc(feats, [0])[0], 10 * out[0] + 0.01)
    with pytest.raises(ValueError):
        md(feats, [4])


def test_pose_decoder_keys_and_output_scale():
    dec = PoseDecoder(num_frames_to_predict_for=2)
    shapes = {k: tuple(v.shape) for k, v in dec.state_dict().items()}
    assert shapes == {"net.0.weight": (256, 512, 1, 1), "net.0.bias": (256,),
                      "net.1.weight": (256, 256, 3, 3), "net.1.bias": (256,),
                      "net.2.weight": (256, 256, 3, 3), "net.2.bias": (256,),
                      "net.3.weight": (12, 256, 1, 1), "net.3.bias": (12,)}
    with torch.no_grad():
        dec.net[3].weight.zero_()
        dec.net[3].bias.copy_(torch.arange(12.0))
    out = dec([[torch.rand(3, 512, 2, 3)]])
    assert tuple(out.shape) == (3, 2, 6)
    torch.testing.assert_close(out, 0.01 * torch.arange(12.0).reshape(1, 2, 6).expand(3, 2, 6))


def test_scdepth_network_layouts():
    d = DispResNet().state_dict()
    p = PoseResNet().state_dict()
    assert "encoder.encoder.conv1.weight" in d and "decoder.decoder.13.conv.weight" in d
    assert tuple(p["encoder.encoder.conv1.weight"].shape) == (64, 6, 7, 7)
    assert tuple(p["decoder.net.3.weight"].shape) == (6, 256, 1, 1)
    assert {k.split(".")[0] for k in d} == {"encoder", "decoder"}
    out = PoseResNet().eval()(torch.rand(2, 3, H, W), torch.rand(2, 3, H, W))
    assert tuple(out.shape) == (2, 6)


# --------------------------------------------------------------------------------------------------------------
# pose parameterisations
# --------------------------------------------------------------------------------------------------------------

def test_monodepth2_transform_and_its_inverse():
    g = torch.Generator().manual_seed(3)
    r = 0.2 * torch.randn(4, 3, generator=g, dtype=torch.float64)
    t = torch.randn(4, 3, generator=g, dtype=torch.float64)
    M = layers.transformation_from_parameters(r, t)
    Minv = layers.transformation_from_parameters(r, t, invert=True)
    torch.testing.assert_close(M @ Minv, torch.eye(4, dtype=torch.float64).expand(4, 4, 4))
    torch.testing.assert_close(M[:, :3, 3], t)                         # M = T(t) R(r)
    rel = MonoDepth2System.relative_from_raw(torch.cat([r, t], 1))
    expect = geometry.se3_to_vec(np.linalg.inv(M.numpy()))
    np.testing.assert_allclose(rel.numpy(), expect, atol=1e-12)


def test_scdepth_euler_convention():
    a = torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64)
    R = layers.euler_to_matrix(a)[0].numpy()

    def rot(axis, ang):
        v = np.zeros(3)
        v[axis] = ang
        return geometry.axis_angle_to_matrix(v)

    np.testing.assert_allclose(R, rot(0, 0.1) @ rot(1, -0.2) @ rot(2, 0.3), atol=1e-12)
    M = layers.pose_vec_euler_to_matrix(torch.tensor([[1.0, 2.0, 3.0, 0.1, -0.2, 0.3]], dtype=torch.float64))
    np.testing.assert_allclose(M[0, :3, 3].numpy(), [1, 2, 3])
    np.testing.assert_allclose(M[0, :3, :3].numpy(), R)


# --------------------------------------------------------------------------------------------------------------
# systems
# --------------------------------------------------------------------------------------------------------------

def test_system_config_is_strict_and_resolves_published_defaults():
    md = SystemConfig().resolved("monodepth2")
    sc = SystemConfig().resolved("scdepth")
    assert (md.scales, md.smoothness_weight, md.padding_mode, md.normalize_loss_images) == ([0, 1, 2, 3], 1e-3,
                                                                                            "border", False)
    assert (sc.scales, sc.smoothness_weight, sc.padding_mode, sc.normalize_loss_images) == ([0], 0.1, "zeros", True)
    assert sc.geometry_weight == 0.5 and sc.photometric_weight == 1.0
    cfg = from_dict(SystemConfig, {"scales": [0, 2], "smoothness_weight": 0.01}, "pretrain.monodepth2.model")
    assert cfg.resolved("monodepth2").scales == [0, 2]
    with pytest.raises(ParamsError, match="unknown key 'scale'"):
        from_dict(SystemConfig, {"scale": [0]}, "pretrain.monodepth2.model")
    with pytest.raises(ParamsError, match="multiple of 32"):
        from_dict(SystemConfig, {"height": 100}, "pretrain.monodepth2.model")
    with pytest.raises(ParamsError, match="within 0..3"):
        from_dict(SystemConfig, {"scales": [0, 5]}, "m")
    with pytest.raises(ParamsError, match="min_depth"):
        from_dict(SystemConfig, {"min_depth": 10.0, "max_depth": 1.0}, "m")
    with pytest.raises(ParamsError, match="unknown system"):
        build_system("sfmlearner", SystemConfig())
    assert set(SYSTEMS) == {"monodepth2", "scdepth"}


@pytest.fixture(scope="module")
def systems():
    torch.manual_seed(0)
    return {"monodepth2": build_system("monodepth2", SystemConfig(height=H, width=W)),
            "scdepth": build_system("scdepth", SystemConfig(height=H, width=W))}


@pytest.mark.parametrize("name", ["monodepth2", "scdepth"])
def test_one_training_step(systems, name):
    system = systems[name]
    system.train()
    batch = random_batch(1)
    watched = [k for k in system.state_dict() if k.endswith("conv1.weight") and "layer" not in k]
    before = {k: system.state_dict()[k].clone() for k in watched}
    opt = torch.optim.Adam(system.parameters(), lr=1e-4)
    opt.zero_grad()
    out = system(batch)
    assert isinstance(out, SystemOutput)
    assert out.loss.dim() == 0 and bool(torch.isfinite(out.loss)) and float(out.loss.detach()) > 0
    out.loss.backward()
    no_grad = sorted(n for n, p in system.named_parameters() if p.grad is None)
    if name == "monodepth2":
        expect = ["encoder.encoder.fc.bias", "encoder.encoder.fc.weight",
                  "pose_encoder.encoder.fc.bias", "pose_encoder.encoder.fc.weight"]
    else:        # scale 0 only: the heads of scales 1-3 are not evaluated (as in SC-SfMLearner's training)
        expect = sorted(["dispnet.encoder.encoder.fc.bias", "dispnet.encoder.encoder.fc.weight",
                         "posenet.encoder.encoder.fc.bias", "posenet.encoder.encoder.fc.weight"]
                        + [f"dispnet.decoder.decoder.{i}.conv.{p}" for i in (11, 12, 13) for p in ("weight", "bias")])
    assert no_grad == expect
    for n, p in system.named_parameters():
        if p.grad is not None:
            assert bool(torch.isfinite(p.grad).all()), n
            assert float(p.grad.abs().sum()) > 0, n
    opt.step()
    after = system.state_dict()
    assert all(not torch.equal(before[k], after[k]) for k in watched)   # both encoders' first layers moved
    # outputs
    assert out.rel_prev.shape == out.rel_next.shape == (B, 6) and out.rel_prev.requires_grad
    assert out.sample_loss.shape == (B,) and not out.sample_loss.requires_grad
    assert out.sample_losses.requires_grad
    assert out.source_weights.shape == (B, 2)
    torch.testing.assert_close(out.source_weights.sum(1), torch.ones(B))
    assert out.disp.shape == (B, 1, H, W) and not out.disp.requires_grad
    total = sum(v for k, v in out.terms.items() if k in ("photometric", "smoothness", "geometry"))
    torch.testing.assert_close(total, out.loss.detach())
    if name == "monodepth2":
        torch.testing.assert_close(out.sample_loss.mean(), out.loss.detach())
    assert all(not v.requires_grad and v.dim() == 0 for v in out.terms.values())


@pytest.mark.parametrize("name", ["monodepth2", "scdepth"])
def test_predict_relative_agrees_with_forward_in_eval_mode(systems, name):
    system = systems[name].eval()
    batch = random_batch(2)
    with torch.no_grad():
        out = system(batch)
    aug = batch["images_aug"]
    torch.testing.assert_close(system.predict_relative(aug[:, 0], aug[:, 1]), out.rel_prev)
    torch.testing.assert_close(system.predict_relative(aug[:, 1], aug[:, 2]), out.rel_next)
    depth = system.predict_depth(aug[:, 1])
    assert depth.shape == (B, 1, H, W) and bool((depth > 0).all())
    if name == "monodepth2":
        torch.testing.assert_close(depth, layers.disp_to_depth(out.disp, 0.1, 100.0)[1])
    else:
        torch.testing.assert_close(depth, 1.0 / out.disp)


def test_forward_is_deterministic(systems):
    system = systems["monodepth2"].eval()
    batch = random_batch(3)
    with torch.no_grad():
        a = system(batch)
        b = system(batch)
    assert torch.equal(a.loss, b.loss) and torch.equal(a.rel_prev, b.rel_prev)
    assert torch.equal(a.source_weights, b.source_weights)


def test_pose_batch_gives_the_same_numbers_in_eval_mode(systems):
    batch = random_batch(4)
    for name, system in systems.items():
        system.eval()
        with torch.no_grad():
            a = system(batch)
            system.cfg = dataclasses.replace(system.cfg, pose_batch=True, depth_batch=True)
            try:
                b = system(batch)
            finally:
                system.cfg = dataclasses.replace(system.cfg, pose_batch=False, depth_batch=False)
        torch.testing.assert_close(a.loss, b.loss, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(a.rel_next, b.rel_next, atol=1e-6, rtol=1e-5)


def _constant_heads_monodepth2(system: MonoDepth2System, depth: float, raw: np.ndarray) -> None:
    """Make the networks output a constant depth and a constant pose ``raw = [axisangle, t]``."""
    cfg = system.cfg
    min_disp, max_disp = 1 / cfg.max_depth, 1 / cfg.min_depth
    sig = (1 / depth - min_disp) / (max_disp - min_disp)
    with torch.no_grad():
        for s in range(4):
            head = system.depth.decoder[10 + s].conv
            head.weight.zero_()
            head.bias.fill_(float(np.log(sig / (1 - sig))))
        system.pose.net[3].weight.zero_()
        bias = np.zeros(12)
        bias[:6] = raw / 0.01
        system.pose.net[3].bias.copy_(torch.tensor(bias, dtype=torch.float32))


def test_monodepth2_warps_with_the_documented_pose_convention():
    """A fronto-parallel plane seen by a camera moving at constant velocity: the loss is ~0 exactly when the
    pose head outputs M = inv(rel) (M maps points of the earlier frame into the later one)."""
    h, w = 64, 96
    depth = 5.0
    motion = np.array([0.05, -0.02, 0.4, 0.0, 0.01, 0.0])              # pose of frame k+1 in frame k
    rel = geometry.vec_to_se3(motion)
    K = make_K(1, h, w)[0].numpy().astype(np.float64)
    frames = [render_plane(G, K, h, w, normal=(0, 0, 1), offset=depth)[0]
              for G in (np.linalg.inv(rel), np.eye(4), rel)]          # t-1, t, t+1 (G_t = identity)
    batch = {"images": torch.stack(frames)[None], "K": make_K(1, h, w)}
    torch.manual_seed(0)
    system = MonoDepth2System(SystemConfig(height=h, width=w, use_automask=False)).eval()

    def loss_for(M: np.ndarray) -> tuple[float, SystemOutput]:
        r = geometry.matrix_to_axis_angle(M[:3, :3])
        _constant_heads_monodepth2(system, depth, np.concatenate([r, M[:3, 3]]))
        with torch.no_grad():
            out = system(batch)
        return float(out.terms["photometric"]), out

    good, out = loss_for(np.linalg.inv(rel))
    bad, _ = loss_for(rel)
    assert good < 0.02 and bad > 3 * good
    np.testing.assert_allclose(out.rel_prev[0].numpy(), motion, atol=1e-5)
    np.testing.assert_allclose(out.rel_next[0].numpy(), motion, atol=1e-5)
    torch.testing.assert_close(system.predict_depth(batch["images"][:, 1]),
                               torch.full((1, 1, h, w), depth), atol=1e-3, rtol=1e-4)


def test_scdepth_relative_pose_is_the_inverse_of_the_network_transform():
    torch.manual_seed(0)
    system = SCDepthSystem(SystemConfig(height=H, width=W)).eval()
    vec = np.array([0.1, -0.05, 0.6, 0.01, 0.03, -0.02])                  # [t, euler]
    with torch.no_grad():
        system.posenet.decoder.net[3].weight.zero_()
        system.posenet.decoder.net[3].bias.copy_(torch.tensor(vec / 0.01, dtype=torch.float32))
    x = torch.rand(1, 3, H, W)
    rel = system.predict_relative(x, x)[0].double().numpy()
    M = layers.pose_vec_euler_to_matrix(torch.tensor(vec[None]))[0].numpy()
    np.testing.assert_allclose(rel, geometry.se3_to_vec(np.linalg.inv(M)), atol=1e-5)


def test_static_scene_is_fully_automasked(systems):
    """Three identical frames: every pixel's minimum comes from an un-warped source (MonoDepth2) and no
    pixel survives SC-Depth's static mask, whatever the networks predict."""
    g = torch.Generator().manual_seed(5)
    frame = torch.rand(1, 1, 3, H, W, generator=g)
    batch = {"images": frame.expand(1, 3, 3, H, W).contiguous(), "K": make_K(1)}
    md, sc = systems["monodepth2"].eval(), systems["scdepth"].eval()
    heads = [md.pose.net[3], sc.posenet.decoder.net[3]]
    saved = [{k: v.clone() for k, v in h.state_dict().items()} for h in heads]
    try:
        with torch.no_grad():
            for h in heads:                      # identity motion: zero pose outputs
                for p in h.parameters():
                    p.zero_()
            out_md = md(batch)
            out_sc = sc(batch)
    finally:
        for h, st in zip(heads, saved):
            h.load_state_dict(st)
    torch.testing.assert_close(out_md.rel_prev, torch.zeros(1, 6))
    assert float(out_md.terms["automasked"]) == 1.0
    assert float(out_sc.terms["valid_fraction"]) == 0.0
    assert float(out_sc.terms["photometric"]) == 0.0


def test_source_weights_follow_the_sources(systems):
    """A still camera between t and t+1, a moving one between t-1 and t. MonoDepth2: every pixel's minimum is
    the (zero) identity error of source t+1, so its motion error is the one that counts. SC-Depth: no pixel of
    the t <-> t+1 pairs survives the static mask, so only the t-1 direction carries loss."""
    batch = random_batch(6)
    images = batch["images"].clone()
    images[:, 2] = images[:, 1]
    batch = {"images": images, "K": batch["K"]}
    for name, system in systems.items():
        system.eval()
        with torch.no_grad():
            out = system(batch)
        expect = [0.0, 1.0] if name == "monodepth2" else [1.0, 0.0]
        torch.testing.assert_close(out.source_weights, torch.tensor([expect] * B), msg=name)


class _KnownMotion(torch.nn.Module):
    """Stands in for SC-Depth's pose network in one test: for a pair of the known frames it returns the
    released convention's output, ``[t, euler]`` of the transform taking points of ``img1``'s frame into
    ``img2``'s frame (pure translations here, so the Euler part is zero)."""

    def __init__(self, frames: torch.Tensor, poses: list[np.ndarray], flip: bool = False):
        super().__init__()
        self.frames, self.poses, self.flip = frames, poses, flip

    def _which(self, img: torch.Tensor) -> int:
        return next(k for k in range(3) if torch.equal(img[0], self.frames[k]))

    def forward(self, img1: torch.Tensor, img2: torch.Tensor) -> torch.Tensor:
        a, b = self._which(img1), self._which(img2)
        M = np.linalg.inv(self.poses[b]) @ self.poses[a]                  # points of a -> frame b
        if self.flip:
            M = np.linalg.inv(M)
        return torch.tensor(np.concatenate([M[:3, 3], np.zeros(3)]), dtype=torch.float32)[None]


def test_scdepth_warps_with_the_released_pose_convention():
    h, w, depth = 64, 96, 5.0
    K = make_K(1, h, w)[0].double().numpy()
    poses = [geometry.vec_to_se3([-0.15, 0.03, 0, 0, 0, 0]), np.eye(4), geometry.vec_to_se3([0.15, -0.03, 0, 0, 0, 0])]
    frames = torch.stack([render_plane(G, K, h, w, normal=(0, 0, 1), offset=depth)[0] for G in poses])
    batch = {"images": frames[None], "K": make_K(1, h, w)}
    torch.manual_seed(0)
    system = SCDepthSystem(SystemConfig(height=h, width=w)).eval()
    with torch.no_grad():                        # constant depth: 10 * sigmoid(b) + 0.01 = 1 / depth
        head = system.dispnet.decoder.decoder[10].conv
        head.weight.zero_()
        sig = (1 / depth - 0.01) / 10
        head.bias.fill_(float(np.log(sig / (1 - sig))))
    real = system.posenet
    try:
        results = {}
        for flip in (False, True):
            system.posenet = _KnownMotion(frames, poses, flip)
            with torch.no_grad():
                results[flip] = system(batch)
    finally:
        system.posenet = real
    good, bad = results[False], results[True]
    assert float(good.terms["geometry"]) < 1e-4                       # consistent depths
    assert float(good.terms["photometric"]) < 0.1 * float(bad.terms["photometric"])
    np.testing.assert_allclose(good.rel_prev[0].numpy(), [0.15, -0.03, 0, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(good.rel_next[0].numpy(), [0.15, -0.03, 0, 0, 0, 0], atol=1e-6)


def test_bad_batches_are_refused(systems):
    system = systems["monodepth2"]
    K = make_K(1)
    with pytest.raises(ValueError, match=r"\(B, 3 frames, 3, H, W\)"):
        system({"images": torch.rand(1, 3, H, W), "K": K})
    with pytest.raises(ValueError, match="multiples of 32"):
        system({"images": torch.rand(1, 3, 3, 48, W), "K": K})
    with pytest.raises(ValueError, match="images_aug"):
        system({"images": torch.rand(1, 3, 3, H, W), "images_aug": torch.rand(1, 3, 3, H, 2 * W), "K": K})
