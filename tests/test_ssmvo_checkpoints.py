"""SSM-VO checkpoint formats: exact published layouts, round trips, and the errors of bad files."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from motionhint.errors import CheckpointError
from motionhint.ssmvo import checkpoints as ckpt
from motionhint.ssmvo.networks import PoseDecoder, ResNet
from motionhint.ssmvo.systems import (
    MonoDepth2System, SCDepthSystem, SystemConfig, build_system, detect_system, load_system,
)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


H, W = 64, 96


def _perturb_bn(system: torch.nn.Module) -> None:
    """Give the batch-norm buffers non-default values, so that a round trip has to carry them."""
    g = torch.Generator().manual_seed(7)
    for name, buf in system.named_buffers():
        if name.endswith("running_mean"):
            buf.copy_(0.1 * torch.randn(buf.shape, generator=g))
        elif name.endswith("num_batches_tracked"):
            buf.fill_(5)


@pytest.fixture(scope="module")
def md_dir(tmp_path_factory) -> tuple[Path, MonoDepth2System]:
    torch.manual_seed(0)
    system = build_system("monodepth2", SystemConfig(height=H, width=W, smoothness_weight=2e-3))
    _perturb_bn(system)
    out = tmp_path_factory.mktemp("md") / "model"
    system.save(out, epoch=3)
    return out, system


@pytest.fixture(scope="module")
def sc_dir(tmp_path_factory) -> tuple[Path, SCDepthSystem]:
    torch.manual_seed(1)
    system = build_system("scdepth", SystemConfig(height=H, width=W))
    _perturb_bn(system)
    out = tmp_path_factory.mktemp("sc") / "model"
    system.save(out, epoch=4)
    return out, system


def _same_state(a: torch.nn.Module, b: torch.nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb)
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


# --------------------------------------------------------------------------------------------------------------
# MonoDepth2
# --------------------------------------------------------------------------------------------------------------

def test_monodepth2_files_have_the_published_keys(md_dir):
    d, _ = md_dir
    assert sorted(p.name for p in d.iterdir()) == sorted(ckpt.MONODEPTH2_FILES + ("system.json",))
    enc = torch.load(d / "encoder.pth", weights_only=True)
    assert (enc["height"], enc["width"], enc["use_stereo"]) == (H, W, False)
    assert tuple(enc["encoder.conv1.weight"].shape) == (64, 3, 7, 7)
    assert "encoder.layer2.0.downsample.1.running_var" in enc and "encoder.fc.weight" in enc
    assert all(k.startswith("encoder.") for k in enc if k not in ckpt.ENCODER_META_KEYS)
    depth = torch.load(d / "depth.pth", weights_only=True)
    assert sorted(depth) == sorted([f"decoder.{i}.conv.conv.{p}" for i in range(10) for p in ("weight", "bias")]
                                   + [f"decoder.{i}.conv.{p}" for i in range(10, 14) for p in ("weight", "bias")])
    pose_enc = torch.load(d / "pose_encoder.pth", weights_only=True)
    assert tuple(pose_enc["encoder.conv1.weight"].shape) == (64, 6, 7, 7)
    pose = torch.load(d / "pose.pth", weights_only=True)
    assert {k: tuple(v.shape) for k, v in pose.items()} == {
        "net.0.weight": (256, 512, 1, 1), "net.0.bias": (256,), "net.1.weight": (256, 256, 3, 3),
        "net.1.bias": (256,), "net.2.weight": (256, 256, 3, 3), "net.2.bias": (256,),
        "net.3.weight": (12, 256, 1, 1), "net.3.bias": (12,)}
    info = json.loads((d / "system.json").read_text())
    assert info["system"] == "monodepth2" and info["epoch"] == 3
    assert info["config"]["smoothness_weight"] == 2e-3


def test_monodepth2_round_trip(md_dir):
    d, system = md_dir
    loaded = MonoDepth2System.load(d)
    _same_state(system, loaded)
    assert loaded.cfg == system.cfg and loaded.epoch == 3
    x = torch.rand(1, 3, H, W)
    system.eval(), loaded.eval()
    assert torch.equal(system.predict_depth(x), loaded.predict_depth(x))
    assert torch.equal(system.predict_relative(x, x.flip(3)), loaded.predict_relative(x, x.flip(3)))


def test_monodepth2_published_folder_without_system_json(md_dir, tmp_path):
    d, system = md_dir
    pub = tmp_path / "mono_odom"
    pub.mkdir()
    for name in ckpt.MONODEPTH2_FILES:
        shutil.copy(d / name, pub / name)
    # older files lack the batch-norm counters: still loadable
    enc = torch.load(pub / "encoder.pth", weights_only=True)
    torch.save({k: v for k, v in enc.items() if not k.endswith("num_batches_tracked")}, pub / "encoder.pth")
    assert detect_system(pub) == "monodepth2"
    loaded = load_system(pub)
    assert isinstance(loaded, MonoDepth2System)
    assert (loaded.cfg.height, loaded.cfg.width) == (H, W)      # from encoder.pth
    assert loaded.cfg.smoothness_weight == 1e-3                  # no system.json: the published defaults
    sd = loaded.state_dict()
    for k, v in system.state_dict().items():
        if not (k.startswith("encoder.") and k.endswith("num_batches_tracked")):
            assert torch.equal(sd[k], v), k
    with pytest.raises(CheckpointError, match="not 'scdepth'"):
        load_system(pub, "scdepth")


# --------------------------------------------------------------------------------------------------------------
# SC-Depth
# --------------------------------------------------------------------------------------------------------------

def test_scdepth_files_have_the_release_layout(sc_dir):
    d, _ = sc_dir
    assert sorted(p.name for p in d.iterdir()) == sorted(
        ["dispnet_model_best.pth.tar", "exp_pose_model_best.pth.tar", "system.json"])
    disp = torch.load(d / "dispnet_model_best.pth.tar", weights_only=True)
    assert sorted(disp) == ["epoch", "state_dict"] and disp["epoch"] == 4
    sd = disp["state_dict"]
    assert tuple(sd["encoder.encoder.conv1.weight"].shape) == (64, 3, 7, 7)
    assert tuple(sd["decoder.decoder.0.conv.conv.weight"].shape) == (256, 512, 3, 3)
    assert tuple(sd["decoder.decoder.10.conv.weight"].shape) == (1, 16, 3, 3)
    assert {k.split(".")[0] for k in sd} == {"encoder", "decoder"}
    pose = torch.load(d / "exp_pose_model_best.pth.tar", weights_only=True)["state_dict"]
    assert tuple(pose["encoder.encoder.conv1.weight"].shape) == (64, 6, 7, 7)
    assert tuple(pose["decoder.net.0.weight"].shape) == (256, 512, 1, 1)
    assert tuple(pose["decoder.net.3.weight"].shape) == (6, 256, 1, 1)


def test_scdepth_round_trip_and_checkpoint_names(sc_dir, tmp_path):
    d, system = sc_dir
    loaded = SCDepthSystem.load(d)
    _same_state(system, loaded)
    assert loaded.epoch == 4 and loaded.cfg == system.cfg
    # the release's last-epoch names, no system.json
    alt = tmp_path / "sc"
    alt.mkdir()
    shutil.copy(d / "dispnet_model_best.pth.tar", alt / "dispnet_checkpoint.pth.tar")
    shutil.copy(d / "exp_pose_model_best.pth.tar", alt / "exp_pose_checkpoint.pth.tar")
    assert detect_system(alt) == "scdepth"
    again = load_system(alt, "scdepth")
    _same_state(system, again)
    x = torch.rand(2, 3, H, W)
    system.eval(), again.eval()
    assert torch.equal(system.predict_relative(x, x.flip(0)), again.predict_relative(x, x.flip(0)))
    (alt / "exp_pose_checkpoint.pth.tar").unlink()
    with pytest.raises(CheckpointError, match="exp_pose_model_best.pth.tar or exp_pose_checkpoint.pth.tar"):
        SCDepthSystem.load(alt)


def test_loading_the_wrong_system_is_refused(md_dir, sc_dir):
    with pytest.raises(CheckpointError, match="holds a 'monodepth2' model"):
        SCDepthSystem.load(md_dir[0])
    with pytest.raises(CheckpointError, match="holds a 'scdepth' model"):
        MonoDepth2System.load(sc_dir[0])


# --------------------------------------------------------------------------------------------------------------
# bad files (small modules: the checks are the same for every network)
# --------------------------------------------------------------------------------------------------------------

@pytest.fixture
def pose_file(tmp_path) -> tuple[Path, PoseDecoder]:
    torch.manual_seed(2)
    dec = PoseDecoder()
    path = tmp_path / "pose.pth"
    ckpt.save_state(path, dec.state_dict())
    return path, dec


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="not found") as e:
        ckpt.load_state(PoseDecoder(), tmp_path / "pose.pth")
    assert e.value.path == str(tmp_path / "pose.pth")
    with pytest.raises(CheckpointError, match="folder not found"):
        MonoDepth2System.load(tmp_path / "nothing")
    with pytest.raises(CheckpointError, match="no MonoDepth2"):
        detect_system(tmp_path)


def test_truncated_and_corrupt_files(pose_file):
    path, dec = pose_file
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="cannot read checkpoint") as e:
        ckpt.load_state(dec, path)
    assert str(path) in str(e.value)
    path.write_bytes(b"\x00not a checkpoint at all" * 10)
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        ckpt.load_state(dec, path)


def test_arbitrary_pickles_are_refused(tmp_path):
    path = tmp_path / "evil.pth"
    torch.save({"net.0.weight": torch.zeros(1), "obj": Path("x")}, path)   # a non-weights object
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        ckpt.read_checkpoint(path)


def test_missing_unexpected_keys_and_shapes(pose_file):
    path, dec = pose_file
    good = dict(dec.state_dict())
    bad = dict(good)
    del bad["net.1.weight"], bad["net.3.bias"]
    bad["net.4.weight"] = torch.zeros(3)
    ckpt.save_state(path, bad)
    with pytest.raises(CheckpointError) as e:
        ckpt.load_state(dec, path)
    msg = str(e.value)
    assert str(path) in msg
    assert "missing keys: net.1.weight, net.3.bias" in msg and "unexpected keys: net.4.weight" in msg
    bad = dict(good)
    bad["net.3.weight"] = torch.zeros(6, 256, 1, 1)
    ckpt.save_state(path, bad)
    with pytest.raises(CheckpointError, match=r"shape mismatch for 'net.3.weight': expected \[12, 256, 1, 1\], "
                                              r"got \[6, 256, 1, 1\]"):
        ckpt.load_state(dec, path)
    bad = dict(good)
    bad["net.0.bias"] = 3
    ckpt.save_state(path, bad)
    with pytest.raises(CheckpointError, match="'net.0.bias': expected a tensor"):
        ckpt.load_state(dec, path)
    ckpt.save_state(path, [1, 2, 3])
    with pytest.raises(CheckpointError, match="expected a state dict"):
        ckpt.load_state(dec, path)


def test_many_missing_keys_are_summarised(tmp_path):
    path = tmp_path / "encoder.pth"
    ckpt.save_state(path, {"height": 192})
    with pytest.raises(CheckpointError, match=r"missing keys: .* \(\d+ in all\)"):
        ckpt.load_state(ResNet(), path, ignore=ckpt.ENCODER_META_KEYS)


def test_a_bad_file_in_a_model_folder_is_named(md_dir, tmp_path):
    d, _ = md_dir
    bad = tmp_path / "model"
    shutil.copytree(d, bad)
    pose = torch.load(bad / "pose.pth", weights_only=True)
    pose["net.3.weight"] = pose["net.3.weight"][:6]
    torch.save(pose, bad / "pose.pth")
    with pytest.raises(CheckpointError, match="shape mismatch for 'net.3.weight'") as e:
        MonoDepth2System.load(bad)
    assert e.value.path == str(bad / "pose.pth")
    (bad / "system.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="invalid JSON") as e:
        MonoDepth2System.load(bad)
    assert e.value.path == str(bad / "system.json")


def test_imagenet_initialisation_from_a_torchvision_file(tmp_path):
    torch.manual_seed(3)
    src = ResNet(3)
    path = tmp_path / "resnet18-imagenet.pth"
    torch.save(src.state_dict(), path)
    system = build_system("monodepth2", SystemConfig(height=H, width=W, imagenet_weights=str(path)))
    assert torch.equal(system.encoder.encoder.layer3[1].conv2.weight, src.layer3[1].conv2.weight)
    torch.testing.assert_close(system.pose_encoder.encoder.conv1.weight[:, 3:], src.conv1.weight / 2)
    torch.save({"conv1.weight": torch.zeros(64, 3, 7, 7)}, path)
    with pytest.raises(CheckpointError, match="missing keys") as e:
        ckpt.load_imagenet_weights(ResNet(6), path)
    assert e.value.path == str(path)
