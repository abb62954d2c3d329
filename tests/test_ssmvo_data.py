"""TripletDataset: sample enumeration, loading, deterministic augmentation, caches, errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from motionhint.errors import DatasetError
from motionhint.ssmvo import data as D
from motionhint.ssmvo.data import TripletDataset

H, W = 16, 48


def _native(root, seq, i):
    img = cv2.imread(str(root / "sequences" / seq / "image_2" / f"{i:06d}.png"), cv2.IMREAD_COLOR)
    img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(cv2.cvtColor(img, cv2.COLOR_BGR2RGB)).permute(2, 0, 1).float() / 255.0


@pytest.fixture
def root(tmp_kitti):
    return tmp_kitti(sequences={"00": 6, "03": 4}, size=(24, 80))


def test_samples_cover_every_frame_with_both_neighbours(root):
    ds = TripletDataset(root, ["00", "03"], H, W, augment=False)
    assert len(ds) == 4 + 2
    got = [(ds[i]["sequence"], ds[i]["frame"]) for i in range(len(ds))]
    assert got == [(0, 1), (0, 2), (0, 3), (0, 4), (3, 1), (3, 2)]
    wide = TripletDataset(root, ["00"], H, W, augment=False, frame_ids=(-2, 0, 1))
    assert [wide[i]["frame"] for i in range(len(wide))] == [2, 3, 4]


def test_item_content_matches_the_resized_frames(root):
    ds = TripletDataset(root, ["03"], H, W, augment=False)
    item = ds[1]                                         # sequence 03, target frame 2
    assert item["images"].shape == (3, 3, H, W) and item["images"].dtype == torch.float32
    for k, f in enumerate((1, 2, 3)):
        assert torch.equal(item["images"][k], _native(root, "03", f))
    assert torch.equal(item["images_aug"], item["images"])
    assert item["flip"] is False
    # K scaled from 80x24 to 48x16 (tmp_kitti's calibration: fx = 0.58 w, cx = 0.5 w, fy = 1.92 h, cy = 0.5 h)
    K = item["K"].double().numpy()
    np.testing.assert_allclose(K, [[0.58 * W, 0, 0.5 * W], [0, 1.92 * H, 0.5 * H], [0, 0, 1]], rtol=1e-6)
    np.testing.assert_allclose(item["K_inv"].double().numpy() @ K, np.eye(3), atol=1e-6)


def test_augmentation_is_a_function_of_seed_epoch_and_index(root):
    a = TripletDataset(root, ["00", "03"], H, W, augment=True, seed=5)
    b = TripletDataset(root, ["00", "03"], H, W, augment=True, seed=5)
    for i in range(len(a)):
        x, y = a[(2, i)], b[(2, i)]
        assert torch.equal(x["images_aug"], y["images_aug"]) and x["flip"] == y["flip"]
    a.set_epoch(2)
    assert torch.equal(a[3]["images_aug"], b[(2, 3)]["images_aug"])
    # another epoch or seed draws differently somewhere
    flips = {e: [a[(e, i)]["flip"] for i in range(len(a))] for e in range(6)}
    assert len({tuple(v) for v in flips.values()}) > 1
    c = TripletDataset(root, ["00", "03"], H, W, augment=True, seed=6)
    assert any(not torch.equal(a[(0, i)]["images_aug"], c[(0, i)]["images_aug"]) for i in range(len(a)))


def test_draw_rates_and_ranges():
    flips, jitters = 0, 0
    for i in range(2000):
        flip, jit = D.draw_augmentation(D.sample_generator(0, 0, i))
        flips += flip
        if jit is not None:
            jitters += 1
            assert 0.8 <= jit.brightness <= 1.2 and 0.8 <= jit.contrast <= 1.2 and 0.8 <= jit.saturation <= 1.2
            assert -0.1 <= jit.hue <= 0.1 and sorted(jit.order) == [0, 1, 2, 3]
    assert 0.45 < flips / 2000 < 0.55 and 0.45 < jitters / 2000 < 0.55


def test_flip_mirrors_images_and_cx(root):
    plain = TripletDataset(root, ["00", "03"], H, W, augment=False)
    aug = TripletDataset(root, ["00", "03"], H, W, augment=True, seed=1)
    seen_flip = seen_jitter = seen_plain = False
    for e in range(4):
        for i in range(len(aug)):
            x, ref = aug[(e, i)], plain[i]
            if x["flip"]:
                seen_flip = True
                assert torch.equal(x["images"], torch.flip(ref["images"], dims=[-1]))
                assert float(x["K"][0, 2]) == pytest.approx(W - 1 - float(ref["K"][0, 2]))
                np.testing.assert_allclose(x["K_inv"].double().numpy() @ x["K"].double().numpy(), np.eye(3),
                                           atol=1e-6)
            else:
                assert torch.equal(x["images"], ref["images"]) and torch.equal(x["K"], ref["K"])
            if torch.equal(x["images_aug"], x["images"]):
                seen_plain = True
            else:
                seen_jitter = True
                assert x["images_aug"].min() >= 0 and x["images_aug"].max() <= 1
    assert seen_flip and seen_jitter and seen_plain


def test_color_jitter_numerics():
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.random((2, 3, 5, 7))).float()
    ident = D.JitterParams(1.0, 1.0, 1.0, 0.0, (0, 1, 2, 3))
    assert torch.allclose(D.color_jitter(x, ident), x, atol=1e-6)
    # HSV round trip
    assert torch.allclose(D._hsv_to_rgb(D._rgb_to_hsv(x)), x, atol=1e-5)
    # a hue shift of 1/3 turns red into green, green into blue
    rgb = torch.tensor([[1.0, 0, 0], [0, 1.0, 0]]).T.reshape(3, 1, 2)
    out = D.color_jitter(rgb, D.JitterParams(1, 1, 1, 1 / 3, (3, 0, 1, 2)))
    assert torch.allclose(out.reshape(3, 2).T, torch.tensor([[0, 1.0, 0], [0, 0, 1.0]]), atol=1e-5)
    # saturation 0 gives the grey image, brightness scales and clips
    grey = D.color_jitter(x, D.JitterParams(1, 1, 0.0, 0, (2, 0, 1, 3)))
    assert torch.allclose(grey, D._gray(x).expand_as(x), atol=1e-6)
    bright = D.color_jitter(x, D.JitterParams(1.2, 1, 1, 0, (0, 1, 2, 3)))
    assert torch.allclose(bright, (x * 1.2).clamp(0, 1))
    # contrast keeps the grey mean of each image
    c = D.color_jitter(x * 0.5 + 0.25, D.JitterParams(1, 0.8, 1, 0, (1, 0, 2, 3)))
    assert torch.allclose(D._gray(c).mean(dim=(-3, -2, -1)), D._gray(x * 0.5 + 0.25).mean(dim=(-3, -2, -1)),
                          atol=1e-5)


def test_flip_intrinsics():
    K = np.array([[100.0, 0, 30], [0, 90, 8], [0, 0, 1]])
    F = D.flip_intrinsics(K, 64)
    assert F[0, 2] == 33 and F[0, 0] == 100 and F[1, 2] == 8
    np.testing.assert_array_equal(D.flip_intrinsics(F, 64), K)


@pytest.mark.parametrize("cache", [True, "memory"])
def test_caches_give_the_same_items(root, cache):
    ref = TripletDataset(root, ["00", "03"], H, W, augment=True, seed=3)
    ds = TripletDataset(root, ["00", "03"], H, W, augment=True, cache=cache, seed=3)
    for i in range(len(ds)):
        for key in ("images", "images_aug", "K", "K_inv"):
            assert torch.equal(ds[(1, i)][key], ref[(1, i)][key])


def test_batches_do_not_depend_on_worker_count(root):
    ds = TripletDataset(root, ["00", "03"], H, W, augment=True, seed=2)
    batches = [[(4, 0), (4, 5)], [(4, 2), (4, 1)], [(4, 3), (4, 4)]]

    def run(workers):
        dl = DataLoader(ds, batch_sampler=batches, num_workers=workers, worker_init_fn=D.worker_init)
        return list(dl)

    a, b = run(0), run(2)
    for x, y in zip(a, b):
        assert set(x) == {"images", "images_aug", "K", "K_inv", "sequence", "side", "frame", "flip"}
        for k in x:
            assert torch.equal(x[k], y[k])
    assert a[0]["images"].shape == (2, 3, 3, H, W) and a[0]["flip"].dtype == torch.bool


def test_missing_and_corrupt_images_name_the_file(root):
    victim = root / "sequences" / "03" / "image_2" / "000002.png"
    victim.write_bytes(b"not a png")
    ds = TripletDataset(root, ["03"], H, W, augment=False)
    with pytest.raises(DatasetError, match="000002.png"):
        ds[0]
    with pytest.raises(DatasetError, match="000002.png"):
        TripletDataset(root, ["03"], H, W, augment=False, cache="memory")
    victim.unlink()
    with pytest.raises(DatasetError, match="000002.png"):
        TripletDataset(root, ["03"], H, W, augment=False)


def test_bad_arguments(root):
    with pytest.raises(DatasetError, match="sequence 07 not found"):
        TripletDataset(root, ["07"], H, W, augment=False)
    with pytest.raises(DatasetError, match="frame_ids"):
        TripletDataset(root, ["00"], H, W, augment=False, frame_ids=(1, 0, -1))
    with pytest.raises(DatasetError, match="cache"):
        TripletDataset(root, ["00"], H, W, augment=False, cache="disk")
    with pytest.raises(DatasetError, match="neighbours"):
        TripletDataset(root, ["03"], H, W, augment=False, frame_ids=(-2, 0, 2))
