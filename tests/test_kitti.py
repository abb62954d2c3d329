"""KITTI odometry layout: a tiny dataset written in tmp_path, plus the real times.txt and poses."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import tiny_calib, tiny_image, tiny_poses
from motionhint import kitti
from motionhint.errors import DatasetError, FormatError, MotionHintError
from motionhint.kitti import DatasetFormatError, KittiOdometry, KittiSequence


def test_tiny_dataset_reads(tmp_kitti) -> None:
    root = tmp_kitti({"00": 5, "01": 3, "11": 4}, size=(8, 24))
    (root / "sequences" / "README").write_text("not a sequence")
    (root / "sequences" / "tmp").mkdir()
    ds = KittiOdometry(root)
    assert ds.sequences() == ["00", "01", "11"]
    seq = ds.sequence("00")
    assert seq.name == "00" and seq.path == root / "sequences" / "00"
    assert seq.num_frames == 5
    assert ds.sequence(11).num_frames == 4
    assert seq.image_path(3) == root / "sequences" / "00" / "image_2" / "000003.png"
    img = seq.load_image(2)
    assert img.shape == (8, 24, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(img, tiny_image(2, 8, 24, seed=0))       # RGB order, lossless PNG
    assert seq.image_size == (8, 24)
    np.testing.assert_allclose(seq.times, 0.1 * np.arange(5), rtol=1e-6)
    calib = seq.calib
    assert sorted(calib) == ["P0", "P1", "P2", "P3", "Tr"]
    for k, v in tiny_calib(8, 24).items():
        np.testing.assert_allclose(calib[k], v, rtol=1e-12, atol=1e-15)
    gt = ds.ground_truth("00")
    np.testing.assert_allclose(gt.poses, tiny_poses(5, seed=0), atol=1e-15)
    assert ds.ground_truth("11") is None                    # no poses for 11-21
    assert ds.pose_path(1) == root / "poses" / "01.txt"


def test_intrinsics_scaling(tmp_kitti) -> None:
    seq = KittiOdometry(tmp_kitti({"00": 2}, size=(8, 24))).sequence("00")
    P2 = seq.calib["P2"]
    K = seq.intrinsics()
    np.testing.assert_array_equal(K, P2[:, :3])
    K2 = seq.intrinsics(16, 96)                             # twice the height, four times the width
    np.testing.assert_allclose(K2, [[4 * K[0, 0], 0, 4 * K[0, 2]], [0, 2 * K[1, 1], 2 * K[1, 2]], [0, 0, 1]])
    np.testing.assert_allclose(seq.intrinsics(width=12), [[K[0, 0] / 2, 0, K[0, 2] / 2], K[1], K[2]])
    # a KITTI-sized P2 scaled to MonoDepth2's 640x192 gives its familiar normalised intrinsics (~0.58, ~1.92)
    Kk = np.array([[718.856, 0, 607.1928], [0, 718.856, 185.2157], [0, 0, 1]])
    Ks = kitti.scale_intrinsics(Kk, (376, 1241), 192, 640)
    assert Ks[0, 0] / 640 == pytest.approx(0.579, abs=1e-3)
    assert Ks[1, 1] / 192 == pytest.approx(1.912, abs=1e-3)
    with pytest.raises(ValueError, match="positive"):
        kitti.scale_intrinsics(Kk, (376, 1241), 0, 640)


def test_jpg_images_and_other_cameras(tmp_kitti) -> None:
    root = tmp_kitti({"03": 3}, size=(16, 32), ext=".jpg")
    seq = KittiOdometry(root).sequence("03")
    assert seq.image_path(0).suffix == ".jpg"
    assert seq.image_size == (16, 32)
    img = seq.load_image(1)
    assert img.shape == (16, 32, 3) and img.dtype == np.uint8
    # grey camera 0 images load as 3 identical channels
    grey = np.arange(16 * 32, dtype=np.uint8).reshape(16, 32)
    for i in range(3):
        kitti.write_image(seq.path / "image_0" / f"{i:06d}.png", grey)
    g0 = seq.load_image(2, side=0)
    assert g0.shape == (16, 32, 3)
    np.testing.assert_array_equal(g0[..., 0], grey)
    np.testing.assert_array_equal(g0[..., 2], grey)
    with pytest.raises(DatasetError, match="image folder not found") as exc:
        seq.image_path(0, side=3)
    assert exc.value.path == str(seq.path / "image_3")


def test_depth(tmp_kitti) -> None:
    root = tmp_kitti({"00": 2, "01": 2}, depth=True)
    seq = KittiOdometry(root).sequence("00")
    assert seq.depth_path(1) == seq.path / "depth_2" / "000001.png"
    d = seq.load_depth(1)
    assert d.dtype == np.float32 and d.shape == (8, 24)
    ref = 1.0 + 0.01 * np.arange(8 * 24).reshape(8, 24) + 0.1
    ref[0, 0] = 0.0
    np.testing.assert_allclose(d, np.round(ref * 1000) / 1000, atol=1e-6)
    assert d[0, 0] == 0.0
    shutil.rmtree(seq.path / "depth_2")
    assert seq.depth_path(0) is None and seq.load_depth(0) is None
    # millimetre rounding, invalid values and the uint16 range
    p = root / "d.png"
    kitti.write_depth(p, np.array([[0.0012, -1.0, np.nan, 70.0, 65.535, 5.0]]))
    raw = __import__("cv2").imread(str(p), -1)
    assert raw.dtype == np.uint16 and raw.tolist() == [[1, 0, 0, 0, 65535, 5000]]
    # a depth image of the wrong type is refused with its path
    other = KittiOdometry(root).sequence("01")
    kitti.write_image(other.path / "depth_2" / "000000.png", tiny_image(0, 8, 24))
    with pytest.raises(DatasetFormatError, match="uint16") as exc:
        other.load_depth(0)
    assert exc.value.path == str(other.path / "depth_2" / "000000.png")


def test_times_and_calib_writers(tmp_path: Path) -> None:
    p = tmp_path / "times.txt"
    kitti.write_times(p, [0.0, 0.1037359, 0.2073381, 123.456789])
    assert p.read_text().splitlines() == ["0.000000e+00", "1.037359e-01", "2.073381e-01", "1.234568e+02"]
    np.testing.assert_allclose(kitti.read_times(p), [0.0, 0.1037359, 0.2073381, 123.4568], rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="increase strictly"):
        kitti.write_times(p, [1.0, 1.0000001])           # equal at %e precision
    assert p.read_text().startswith("0.000000e+00")       # untouched
    c = tmp_path / "calib.txt"
    calib = tiny_calib(376, 1241)
    kitti.write_calib(c, calib)
    lines = c.read_text().splitlines()
    assert [ln.split(":")[0] for ln in lines] == ["P0", "P1", "P2", "P3", "Tr"]
    assert lines[0].split()[1] == f"{calib['P0'][0, 0]:.12e}"
    back = kitti.read_calib(c)
    for k in calib:
        np.testing.assert_allclose(back[k], calib[k], rtol=1e-12)
    with pytest.raises(ValueError, match="missing"):
        kitti.write_calib(c, {"P0": calib["P0"]})
    with pytest.raises(ValueError, match="12 finite numbers"):
        kitti.write_calib(c, {**calib, "Tr": np.zeros(11)})


KITTI_CALIB_00 = """P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03
P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03
Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 -7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01
"""


def test_kitti_calib_layout(tmp_path: Path) -> None:
    c = tmp_path / "calib.txt"
    c.write_text(KITTI_CALIB_00)
    calib = kitti.read_calib(c)
    assert calib["P2"][0, 3] == pytest.approx(45.38225)
    assert calib["P1"][0, 3] / calib["P1"][0, 0] == pytest.approx(-0.5371657, abs=1e-6)   # stereo baseline
    assert calib["Tr"].shape == (3, 4)


def test_real_times_round_trip(shared_data: Path, tmp_path: Path) -> None:
    src = shared_data / "kitti_odometry" / "times_00.txt"
    t = kitti.read_times(src)
    assert t.shape == (4541,) and t[0] == 0.0 and np.all(np.diff(t) > 0)
    out = tmp_path / "times.txt"
    kitti.write_times(out, t)
    assert out.read_text() == src.read_text()              # KITTI's own format, byte for byte


def test_real_ground_truth_in_a_dataset(shared_data: Path, tmp_kitti) -> None:
    root = tmp_kitti({"04": 3}, gt=())
    (root / "poses").mkdir()
    shutil.copy(shared_data / "kitti_odometry" / "poses" / "04.txt", root / "poses" / "04.txt")
    with pytest.raises(DatasetError, match="271 poses for 3 images") as exc:
        KittiOdometry(root).ground_truth("04")
    assert exc.value.path == str(root / "poses" / "04.txt")
    shutil.rmtree(root / "sequences" / "04")
    assert len(KittiOdometry(root).ground_truth("04")) == 271   # poses without images are fine


# ---- validation ------------------------------------------------------------------------------------------------

def test_missing_root_and_sequences(tmp_path: Path, tmp_kitti) -> None:
    with pytest.raises(DatasetError, match="dataset root not found"):
        KittiOdometry(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="missing 'sequences' folder") as exc:
        KittiOdometry(tmp_path / "empty")
    assert exc.value.path == str(tmp_path / "empty")
    ds = KittiOdometry(tmp_kitti({"00": 2}))
    with pytest.raises(DatasetError, match=r"sequence 05 not found \(present: 00\)"):
        ds.sequence("05")
    with pytest.raises(DatasetError, match="sequence folder not found"):
        KittiSequence(tmp_path / "nope")


def test_missing_calib_and_times(tmp_kitti) -> None:
    root = tmp_kitti({"00": 2, "01": 2})
    (root / "sequences" / "00" / "calib.txt").unlink()
    with pytest.raises(DatasetError, match="calibration file not found") as exc:
        KittiOdometry(root).sequence("00")
    assert exc.value.path == str(root / "sequences" / "00" / "calib.txt")
    (root / "sequences" / "01" / "times.txt").unlink()
    with pytest.raises(DatasetError, match="timestamps file not found"):
        KittiOdometry(root).sequence("01")
    seq = KittiOdometry(root).sequence("01", validate=False)   # deferred checks
    assert seq.num_frames == 2
    with pytest.raises(DatasetError, match="timestamps file not found"):
        _ = seq.times


@pytest.mark.parametrize("bad,line,msg", [
    ("P2 7 0 0 0 0 7 0 0 0 0 1 0", 3, r"expected 'KEY: 12 numbers'"),
    ("P2: 7 0 0 0 0 7 0 0 0 0 1", 3, r"P2: expected 12 numbers, got 11"),
    ("P2: 7 0 0 0 0 7 0 x 0 0 1 0", 3, r"P2: not a number: 'x'"),
    ("P2: 7 0 0 0 0 7 0 nan 0 0 1 0", 3, r"P2: non-finite"),
    ("R0_rect: 1 0 0 0 1 0 0 0 1", 3, r"unknown calibration key 'R0_rect'"),
    ("P1: 7 0 0 0 0 7 0 0 0 0 1 0", 3, r"duplicate calibration key 'P1'"),
])
def test_malformed_calib(tmp_kitti, bad: str, line: int, msg: str) -> None:
    root = tmp_kitti({"00": 2})
    c = root / "sequences" / "00" / "calib.txt"
    lines = c.read_text().splitlines()
    lines[2] = bad
    c.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=msg) as exc:
        KittiOdometry(root).sequence("00")
    assert isinstance(exc.value, FormatError)
    assert exc.value.path == str(c) and exc.value.line == line
    assert str(exc.value).startswith(f"{c}:{line}: ")


def test_calib_missing_key(tmp_path: Path) -> None:
    c = tmp_path / "calib.txt"
    c.write_text("\n".join(KITTI_CALIB_00.splitlines()[:4]) + "\n")
    with pytest.raises(DatasetFormatError, match="missing calibration key"):
        kitti.read_calib(c)
    c.write_text(KITTI_CALIB_00.replace("P2: 7.188560000000e+02", "P2: -7.188560000000e+02"))
    with pytest.raises(DatasetFormatError, match="not a camera projection matrix"):
        kitti.read_calib(c)


@pytest.mark.parametrize("content,line,msg", [
    ("0.0\n0.1\n0.1\n", 3, r"timestamp 0\.1 is not after the previous one \(0\.1 on line 2\)"),
    ("0.0\nabc\n0.2\n", 2, r"not a number: 'abc'"),
    ("0.0 1.0\n", 1, r"expected 1 number, got 2"),
    ("0.0\ninf\n", 2, r"non-finite"),
])
def test_malformed_times(tmp_path: Path, content: str, line: int, msg: str) -> None:
    p = tmp_path / "times.txt"
    p.write_text(content)
    with pytest.raises(DatasetFormatError, match=msg) as exc:
        kitti.read_times(p)
    assert exc.value.line == line and exc.value.path == str(p)
    p.write_text("\n")
    with pytest.raises(DatasetFormatError, match="empty"):
        kitti.read_times(p)


def test_times_count_mismatch(tmp_kitti) -> None:
    root = tmp_kitti({"00": 4})
    kitti.write_times(root / "sequences" / "00" / "times.txt", [0.0, 0.1, 0.2])
    with pytest.raises(DatasetError, match="3 timestamps for 4 images in image_2") as exc:
        KittiOdometry(root).sequence("00")
    assert exc.value.path == str(root / "sequences" / "00" / "times.txt")


def test_image_missing_in_the_middle(tmp_kitti) -> None:
    root = tmp_kitti({"00": 5})
    img = root / "sequences" / "00" / "image_2"
    (img / "000002.png").unlink()
    with pytest.raises(DatasetError, match=r"image missing in the middle of the sequence: frames 0\.\.4 expected, "
                                           r"4 found") as exc:
        KittiOdometry(root).sequence("00")
    assert exc.value.path == str(img / "000002.png")
    for f in img.iterdir():
        f.unlink()
    with pytest.raises(DatasetError, match="no images"):
        KittiOdometry(root).sequence("00")


def test_duplicate_and_unreadable_images(tmp_kitti) -> None:
    root = tmp_kitti({"00": 3})
    img = root / "sequences" / "00" / "image_2"
    kitti.write_image(img / "000001.jpg", tiny_image(1, 8, 24))
    with pytest.raises(DatasetError, match="frame 000001 exists both as"):
        KittiOdometry(root).sequence("00")
    (img / "000001.jpg").unlink()
    (img / "000001.png").write_bytes(b"not a png")
    seq = KittiOdometry(root).sequence("00")
    with pytest.raises(DatasetError, match="cannot read image") as exc:
        seq.load_image(1)
    assert exc.value.path == str(img / "000001.png")
    with pytest.raises(DatasetError, match=r"frame 3 out of range \(0\.\.2\)"):
        seq.image_path(3)
    assert isinstance(exc.value, MotionHintError)


def test_writers_are_atomic(tmp_path: Path) -> None:
    target = tmp_path / "img.png"
    with pytest.raises(ValueError):
        kitti.write_image(target, np.zeros((4, 4, 3), dtype=np.float32))
    assert not target.exists()
    kitti.write_image(target, np.zeros((4, 4, 3), dtype=np.uint8))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["img.png"]
