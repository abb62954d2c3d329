"""The losses and gradients of both systems on a fixed seeded batch, pinned to the figures of the reference code.

The training step was made faster (fused SSIM, shared warps, identity errors computed once, no gradients
where none are needed); these figures pin that it still computes the same numbers. ``PINNED`` holds what
the implementation before that work (commit 6f8d8f1) printed for ``pinned_case(name)`` on one thread:
``python -c "import test_ssmvo_pinned as t; t.print_pinned()"`` from ``tests/`` with that commit"s
``src`` on ``PYTHONPATH``. Tolerances: 1e-5 relative on the losses, 1e-4 relative on gradient norms
(float32 sums in another order).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from motionhint import geometry
from motionhint.ssmvo.systems import SystemConfig, build_system

from test_ssmvo_losses import render_plane

H, W, B = 64, 96, 3


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def pinned_batch(seed: int = 7) -> dict[str, torch.Tensor]:
    """Three-frame snippets of a textured plane under a different motion per sample, plus pixel noise."""
    g = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    K = torch.tensor([[0.58 * W, 0, 0.5 * W], [0, 1.92 * H, 0.5 * H], [0, 0, 1.0]])
    Kn = K.double().numpy()
    images = []
    for _ in range(B):
        base = np.array([0.05, 0.01, 0.4, 0.01, 0.03, -0.005])
        motion = geometry.vec_to_se3(base * (1 + 0.3 * rng.standard_normal(6)))
        poses = (np.linalg.inv(motion), np.eye(4), motion)
        images.append(torch.stack([render_plane(G, Kn, H, W)[0] for G in poses]))
    images = (torch.stack(images) + 0.03 * torch.randn(B, 3, 3, H, W, generator=g)).clamp(0, 1)
    aug = (images * 1.05 + 0.02).clamp(0, 1)
    Kb = K.expand(B, 3, 3).clone()
    return {"images": images, "images_aug": aug, "K": Kb, "K_inv": torch.linalg.inv(Kb)}


def pinned_case(name: str) -> dict[str, object]:
    """Loss, terms, per-sample figures and per-module gradient norms of one training-mode forward + backward."""
    torch.manual_seed(0)
    system = build_system(name, SystemConfig(height=H, width=W)).train()
    out = system(pinned_batch())
    out.loss.backward()
    grads = {}
    for child, module in system.named_children():
        g = [p.grad.reshape(-1) for p in module.parameters() if p.grad is not None]
        grads[child] = float(torch.cat(g).double().norm()) if g else 0.0
    return {
        "loss": float(out.loss.detach()),
        "terms": {k: float(v) for k, v in sorted(out.terms.items())},
        "sample_losses": [float(v) for v in out.sample_losses.detach()],
        "source_weights": [[float(v) for v in row] for row in out.source_weights],
        "rel_prev": [[float(v) for v in row] for row in out.rel_prev.detach()],
        "disp_mean": float(out.disp.double().mean()),
        "grad_norms": grads,
    }


def print_pinned() -> None:
    torch.set_num_threads(1)
    print(json.dumps({name: pinned_case(name) for name in ("monodepth2", "scdepth")}, indent=1))


PINNED: dict[str, dict[str, object]] = {
    "monodepth2": {
        "loss": 0.1851317435503006,
        "terms": {
            "automasked": 0.1967909187078476,
            "photometric": 0.18510125577449799,
            "smoothness": 3.0489463824778795e-05,
        },
        "sample_losses": [0.17844916880130768, 0.19924668967723846, 0.17769937217235565],
        "source_weights": [
            [0.4956461489200592, 0.5043538212776184],
            [0.4645589292049408, 0.5354411005973816],
            [0.5107828974723816, 0.4892171323299408],
        ],
        "rel_prev": [
            [-0.0006033451063558459, -0.0003251515154261142, 8.490936306770891e-05, 0.0005583320162259042, 0.0005415324703790247, 0.0007586932042613626],
            [-0.0005623869365081191, -0.00029119447572156787, 4.690216519520618e-05, 0.0005425366689451039, 0.0005040392279624939, 0.000853745557833463],
            [-0.0004901011125184596, -0.00027473404770717025, 6.365712033584714e-05, 0.0005259629688225687, 0.0004366144712548703, 0.0008320208289660513],
        ],
        "disp_mean": 0.5129713759443904,
        "grad_norms": {
            "encoder": 0.004160587284468721,
            "depth": 0.0241358677065644,
            "pose_encoder": 0.3399147303468914,
            "pose": 0.4269563620966348,
        },
    },
    "scdepth": {
        "loss": 1.7144159078598022,
        "terms": {
            "geometry": 0.01878805086016655,
            "photometric": 1.6909809112548828,
            "smoothness": 0.004646935034543276,
            "valid_fraction": 0.6270616054534912,
        },
        "sample_losses": [1.6699767112731934, 1.790083885192871, 1.693193793296814],
        "source_weights": [
            [0.49687036871910095, 0.5031296610832214],
            [0.4944398105144501, 0.5055602192878723],
            [0.5086967945098877, 0.4913032054901123],
        ],
        "rel_prev": [
            [0.0001061563307303004, -4.8676651204004884e-05, 0.0008636027341708541, -0.0002510594786144793, -0.0004757216665893793, -0.00022197978978510946],
            [9.033671813085675e-05, -8.618524589110166e-05, 0.0009586503729224205, -0.00021008544717915356, -0.0004417648015078157, -0.0002599539584480226],
            [7.377306610578671e-05, -0.00015367675223387778, 0.0009369202307425439, -0.00013777805725112557, -0.0004253792285453528, -0.00024312591995112598],
        ],
        "disp_mean": 5.139713988587674,
        "grad_norms": {
            "dispnet": 0.06291909292537362,
            "posenet": 1.3218418896924915,
        },
    },
}


def _close(got, want, rel: float, atol: float = 1e-8) -> None:
    np.testing.assert_allclose(np.asarray(got, dtype=np.float64), np.asarray(want, dtype=np.float64),
                               rtol=rel, atol=atol)


@pytest.mark.parametrize("name", ["monodepth2", "scdepth"])
def test_loss_and_gradients_match_the_reference_code(name):
    got, want = pinned_case(name), PINNED[name]
    _close(got["loss"], want["loss"], 1e-5)
    assert sorted(got["terms"]) == sorted(want["terms"])
    # the source weights and the auto-masked share count pixels (which source, or the identity, is the minimum):
    # where two reprojection errors nearly tie, another CPU's rounding may pick the other one (seen: one pixel of
    # 64x96 on an AMD EPYC, the loss equal to the last digit), so they are allowed two pixels of one scale
    pixels = 2.0 / (H * W * 4)
    for k in want["terms"]:
        _close(got["terms"][k], want["terms"][k], 0.0 if k == "automasked" else 1e-5,
               atol=pixels if k == "automasked" else 1e-9)
    _close(got["sample_losses"], want["sample_losses"], 1e-5)
    _close(got["source_weights"], want["source_weights"], 0.0, atol=pixels)
    _close(got["rel_prev"], want["rel_prev"], 1e-5)
    _close(got["disp_mean"], want["disp_mean"], 1e-6)
    assert sorted(got["grad_norms"]) == sorted(want["grad_norms"])
    for k in want["grad_norms"]:
        _close(got["grad_norms"][k], want["grad_norms"][k], 1e-4)


# --------------------------------------------------------------------------------------------------------------
# the hand-differentiated SSIM against the plain tensor-operation version
# --------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("case", ["random", "identical", "anti-correlated", "tiny"])
def test_ssim_reference_matches_autograd(case):
    from motionhint.ssmvo import layers

    g = torch.Generator().manual_seed(3)
    shape = (2, 3, 3, 4) if case == "tiny" else (2, 3, 17, 23)
    y = torch.rand(shape, generator=g)
    x = {"identical": y.clone(), "anti-correlated": 1 - y}.get(case, torch.rand(shape, generator=g))
    xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
    want = layers._ssim_autograd(xa, y)
    got = layers.SSIMReference(y)(xb)
    assert torch.equal(got, want)                             # the same operations in the same order
    assert torch.equal(layers.ssim_map(y, xb), want)          # symmetric, either argument differentiable
    w = torch.rand(shape, generator=g)
    ga, = torch.autograd.grad((want * w).sum(), xa)
    gb, = torch.autograd.grad((got * w).sum(), xb)
    # float32 sums in another order, and terms that cancel: both within 1e-3 of the largest entry of the
    # float64 gradient (plus 1e-5: at identical images the true gradient is 0, float32 leaves ~1e-6)
    x64 = x.double().requires_grad_()
    g64, = torch.autograd.grad((layers._ssim_autograd(x64, y.double()) * w.double()).sum(), x64)
    tol = 1e-3 * float(g64.abs().max()) + 1e-5
    assert float((ga.double() - g64).abs().max()) < tol
    assert float((gb.double() - g64).abs().max()) < tol
    with torch.no_grad():
        assert torch.equal(layers.SSIMReference(y)(x), want)


def test_ssim_reference_backward_is_the_derivative():
    from motionhint.ssmvo import layers

    g = torch.Generator().manual_seed(4)
    for shape in [(1, 2, 5, 9), (2, 1, 2, 4), (1, 1, 3, 3)]:
        y = torch.rand(shape, generator=g, dtype=torch.float64)
        x = torch.rand(shape, generator=g, dtype=torch.float64).requires_grad_()
        assert torch.autograd.gradcheck(layers.SSIMReference(y), (x,), eps=1e-6, atol=1e-6)


def test_ssim_reference_clamped_pixels_pass_no_gradient(monkeypatch):
    """Where the clamp bites, the gradient is zero there (as torch.clamp's), elsewhere unchanged."""
    from motionhint.ssmvo import layers

    g = torch.Generator().manual_seed(5)
    y = torch.rand(1, 1, 8, 8, generator=g)
    x = torch.rand(1, 1, 8, 8, generator=g)
    real = layers.SSIMReference.forward

    def shifted(self, xin):                   # push a corner of the maps beyond the clamp's bounds
        out = list(real(self, xin))
        ratio = out[7]
        ratio[..., :2, :2] = -1.5
        unclamped = (1 - ratio) / 2
        out[8] = (unclamped >= 0) & (unclamped <= 1)
        out[0] = unclamped.clamp(0, 1)
        return tuple(out)

    monkeypatch.setattr(layers.SSIMReference, "forward", shifted)
    xr = x.clone().requires_grad_()
    out = layers.SSIMReference(y)(xr)
    assert float(out.detach()[..., :2, :2].min()) == 1.0
    monkeypatch.setattr(layers.SSIMReference, "forward", real)
    mask = torch.ones(1, 1, 8, 8)
    mask[..., :2, :2] = 0
    (gx,) = torch.autograd.grad((out * 1.0).sum(), xr)
    xs = x.clone().requires_grad_()
    (gs,) = torch.autograd.grad((layers._ssim_autograd(xs, y) * mask).sum(), xs)
    torch.testing.assert_close(gx, gs, rtol=1e-4, atol=1e-6)
