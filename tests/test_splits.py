"""MonoDepth2 split files and ``dataset.intrinsics``: the strict reader, the paper profile's training set on a
small KITTI-layout fixture (both cameras, the held-out frames, one Pose Manager store per sequence and side, the
holes and the windows over them), MonoDepth2's fixed K against calib.txt, and the authors' own split."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from motionhint.errors import DatasetError
from motionhint.finetune.pose_manager import PoseManager
from motionhint.splits import SplitFormatError, monodepth2_intrinsics, read_split_file

ROOT = Path(__file__).resolve().parents[1]
SPLITS = ROOT.parent / "shared" / "splits" / "odom"
S = 64                                   # image size of the fixture (height = width, the systems' minimum)
FRAMES = {"00": 34, "01": 8}
# the fixture's split: per (sequence, side) the target frames it lists, and what its val_files.txt holds out
TRAIN = {(0, 2): sorted(set(range(1, 33)) - {8, 9, 27}), (0, 3): sorted(set(range(1, 33)) - {4}),
         (1, 2): list(range(1, 7)), (1, 3): [2, 3, 6]}
VAL = {(0, 2): [8, 9, 27], (0, 3): [4], (1, 3): [1, 4, 5]}
# entries (pairs k-1 -> k) that no listed sample writes: k-1 and k both unlisted
HOLES = {(0, 2): [9], (0, 3): [], (1, 2): [], (1, 3): [1, 5]}


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def write_split(path: Path, samples: dict, seed: int = 0) -> Path:
    """MonoDepth2's format, in a shuffled order as MonoDepth2's files are."""
    lines = [f"{seq} {f} {'l' if side == 2 else 'r'}" for (seq, side), frames in samples.items() for f in frames]
    order = np.random.default_rng(seed).permutation(len(lines))
    path.write_text("\n".join(lines[i] for i in order) + "\n")
    return path


def calib_with(K2: np.ndarray, K3: np.ndarray) -> dict:
    """A calib.txt whose cameras 2 and 3 have the matrices K2 and K3 (3x3), camera 3 0.54 m to the right."""
    calib = {}
    for i, (K, baseline) in enumerate(((K2, 0.0), (K2, -0.54), (K2, 0.06), (K3, -0.48))):
        P = np.zeros((3, 4))
        P[:, :3] = K
        P[0, 3] = K[0, 0] * baseline
        calib[f"P{i}"] = P
    calib["Tr"] = np.hstack([np.eye(3), np.zeros((3, 1))])
    return calib


K2 = np.array([[37.0, 0.0, 30.5], [0.0, 118.0, 33.0], [0.0, 0.0, 1.0]])
K3 = np.array([[37.0, 0.0, 31.5], [0.0, 118.0, 33.0], [0.0, 0.0, 1.0]])


@pytest.fixture
def fixture_kitti(tmp_kitti, tmp_path):
    """A stereo KITTI-layout root (00: 34 frames, 01: 8) whose calib.txt is not MonoDepth2's K, and the split."""
    from motionhint.kitti import write_calib

    root = tmp_kitti(FRAMES, size=(S, S), stereo=True)
    for name in FRAMES:
        write_calib(root / "sequences" / name / "calib.txt", calib_with(K2, K3))
    train = write_split(tmp_path / "train_files.txt", TRAIN)
    val = write_split(tmp_path / "val_files.txt", VAL, seed=1)
    return root, train, val


def paper_dataset_section(tmp_path: Path, root: Path, split: Path):
    """The paper profile's ``dataset`` section, with the fixture's root and split in place of the user's."""
    from motionhint.config import load_params
    from motionhint.profiles import apply_profile
    from motionhint.shared_params import shared_params

    target = tmp_path / "params.yaml"
    apply_profile(ROOT, "paper", ROOT / "params.yaml", target)
    params = load_params(target)
    assert params["dataset"]["split_file"] and params["dataset"]["intrinsics"]   # the profile sets both
    params["dataset"]["root"] = str(root)
    params["dataset"]["split_file"] = str(split)
    params["dataset"]["train_sequences"] = sorted(FRAMES)
    return shared_params(params, "dataset").dataset


# --------------------------------------------------------------------------------------------------------------
# the reader
# --------------------------------------------------------------------------------------------------------------

def test_reader_keeps_the_file_order_and_both_sides(tmp_path):
    sp = read_split_file(write_split(tmp_path / "s.txt", TRAIN))
    assert len(sp) == sum(len(v) for v in TRAIN.values())
    assert sp.counts() == {"l": len(TRAIN[0, 2]) + len(TRAIN[1, 2]), "r": len(TRAIN[0, 3]) + len(TRAIN[1, 3])}
    assert sp.stores() == sorted(TRAIN)
    lines = (tmp_path / "s.txt").read_text().splitlines()
    first = lines[0].split()
    assert (sp.sequence[0], sp.frame[0], sp.side[0]) == (int(first[0]), int(first[1]), {"l": 2, "r": 3}[first[2]])
    assert sp.line.tolist() == list(range(1, len(lines) + 1))
    # the digest follows the bytes
    (tmp_path / "t.txt").write_text("\n".join(lines[::-1]) + "\n")
    assert read_split_file(tmp_path / "t.txt").digest != sp.digest


@pytest.mark.parametrize("text, line, what", [
    ("0 5 l\n0 6\n", 2, "3 fields"),
    ("0 5 l\n\n0 6 l\n", 2, "empty line"),
    ("0 5 l\n0 6 x\n", 2, "side 'x'"),
    ("0 5 l\n0 -6 l\n", 2, "frame '-6'"),
    ("0 5 l\n0 6.0 l\n", 2, "frame '6.0'"),
    ("00a 5 l\n", 1, "folder '00a'"),
    ("0 5 l\n0 6 r\n0 5 l\n", 3, "listed twice (first on line 1)"),
    ("0 5 l 7\n", 1, "4 fields"),
])
def test_reader_names_file_and_line_of_a_bad_line(tmp_path, text, line, what):
    p = tmp_path / "train_files.txt"
    p.write_text(text)
    with pytest.raises(SplitFormatError) as e:
        read_split_file(p)
    assert e.value.path == str(p) and e.value.line == line and what in e.value.reason
    assert str(e.value).startswith(f"{p}:{line}: ")


def test_reader_refuses_an_empty_or_missing_file(tmp_path):
    (tmp_path / "empty.txt").write_text("")
    with pytest.raises(SplitFormatError, match="no samples"):
        read_split_file(tmp_path / "empty.txt")
    with pytest.raises(DatasetError, match="split file not found"):
        read_split_file(tmp_path / "absent.txt")


# --------------------------------------------------------------------------------------------------------------
# the paper profile's training set
# --------------------------------------------------------------------------------------------------------------

def _expected_filled(side_key) -> np.ndarray:
    n = FRAMES[f"{side_key[0]:02d}"]
    t = np.asarray(TRAIN[side_key])
    filled = np.zeros(n, bool)
    filled[t] = True
    filled[t + 1] = True
    filled[0] = False                     # entry 0 is unused
    return filled


def test_paper_training_set_has_the_split_samples_both_sides_and_its_holes(fixture_kitti, tmp_path):
    from motionhint.finetune.fill import FillConfig, make_fill
    from motionhint.ssmvo.data import training_dataset
    from motionhint.ssmvo.systems import SystemConfig, build_system

    root, train, val = fixture_kitti
    section = paper_dataset_section(tmp_path, root, train)
    ds = training_dataset(section, "monodepth2", S, S, augment=True, cache=True, seed=0)
    # the sample count, both sides, the file's samples and nothing else
    assert len(ds) == sum(len(v) for v in TRAIN.values()) == 69
    assert ds.sides == [2, 3] and ds.stores == sorted(TRAIN)
    got = {(ds.stores[si][0], ds.stores[si][1], int(t)) for si, t in ds.samples}
    assert got == {(k[0], k[1], f) for k, frames in TRAIN.items() for f in frames}
    held_out = {(k[0], k[1], f) for k, frames in VAL.items() for f in frames}
    assert not got & held_out                                   # val_files.txt is not trained on
    # an item reads the camera of its side
    from motionhint.ssmvo.data import load_image_resized

    i = next(j for j, (si, t) in enumerate(ds.samples) if ds.stores[si] == (0, 3) and t == 10)
    item = ds[(0, i)]
    assert item["side"] == 3 and item["sequence"] == 0 and item["frame"] == 10
    img3 = load_image_resized(root / "sequences" / "00" / "image_3" / "000010.png", S, S)
    img2 = load_image_resized(root / "sequences" / "00" / "image_2" / "000010.png", S, S)
    centre = (item["images"][1] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    expect = img3[:, ::-1] if item["flip"] else img3
    np.testing.assert_array_equal(centre, expect)
    assert not np.array_equal(img2, img3)
    # one Pose Manager store per (sequence, side), as long as its sequence
    pm = PoseManager.for_dataset(ds)
    assert pm.keys() == sorted(TRAIN)
    assert [pm.num_frames(s, c) for s, c in pm.keys()] == [34, 34, 8, 8]
    # a fill (the pose network over the entries the samples write; test_forward_fill_leaves_the_same_holes runs
    # the paper profile's full forward pass): the unlisted frames leave holes
    torch.manual_seed(0)
    system = build_system("monodepth2", SystemConfig(height=S, width=S))
    stats = make_fill(pm, system, ds, FillConfig("pose", 16), "cpu")
    assert stats["entries_written"] == sum(int(_expected_filled(k).sum()) for k in TRAIN)
    for key in TRAIN:
        np.testing.assert_array_equal(pm.filled(*key), _expected_filled(key), err_msg=str(key))
        holes = np.flatnonzero(~pm.filled(*key)[1:]) + 1
        assert holes.tolist() == HOLES[key], key
    # a window crossing the hole at entry 9 of (00, l) gets no label; the same frames on the right camera do
    from test_finetune import confident_ppnet

    from motionhint.finetune.mlra import MLRA
    from motionhint.finetune.objective import MotionHint
    from motionhint.finetune.options import AblationConfig

    mh = MotionHint(AblationConfig(system="monodepth2", ppnet="unpaired"), pm, MLRA(samples=1000),
                    ppnet=confident_ppnet(), unlabelled="skip")
    targets = np.array([24, 28, 29, 33, 24, 28])
    _, _, valid = mh.labels(np.zeros(6, np.int64), targets, np.array([2, 2, 2, 2, 3, 3]))
    assert valid.tolist() == [False, False, True, True, True, True]
    # and so through the loss hook on a real batch: (00, l, 24) has no label, (00, r, 24) and (00, l, 30) do
    import copy

    plain = copy.copy(ds)                 # the same frames without augmentation
    plain.augment = False
    rows = [next(j for j, (si, t) in enumerate(ds.samples) if ds.stores[si] == key and t == f)
            for key, f in (((0, 2), 24), ((0, 3), 24), ((0, 2), 30))]
    items = [plain[r] for r in rows]
    batch = {k: torch.stack([it[k] for it in items]) for k in ("images", "images_aug", "K", "K_inv")}
    for k in ("sequence", "side", "frame", "flip"):
        batch[k] = torch.tensor([it[k] for it in items])
    out = system(batch)
    total, logs = mh.loss_hook(batch, out, 0)
    assert torch.is_tensor(total)
    assert logs["labelled_pairs"] == 4 and logs["labelled_share"] == pytest.approx(2 / 3)
    # the step callback writes each sample's predictions into its own side's store
    before = {k: pm.losses(*k) for k in TRAIN}
    out.sample_loss = torch.zeros_like(out.sample_loss)        # lower than every stored loss
    mh.step_callback(batch, out, 0)
    changed = {k: np.flatnonzero(pm.losses(*k) != before[k]).tolist() for k in TRAIN}
    assert changed == {(0, 2): [24, 25, 30, 31], (0, 3): [24, 25], (1, 2): [], (1, 3): []}


@pytest.mark.slow
def test_forward_fill_leaves_the_same_holes(fixture_kitti, tmp_path):
    """The authors' fill, a forward pass of the model over the training samples (both cameras, each written into
    its side's store with its loss), writes exactly the entries the samples cover."""
    from motionhint.finetune.fill import FillConfig, make_fill
    from motionhint.ssmvo.data import training_dataset
    from motionhint.ssmvo.systems import SystemConfig, build_system

    root, train, _ = fixture_kitti
    ds = training_dataset(paper_dataset_section(tmp_path, root, train), "monodepth2", S, S, augment=True,
                          cache=True)
    torch.manual_seed(0)
    system = build_system("monodepth2", SystemConfig(height=S, width=S))
    pm = PoseManager.for_dataset(ds)
    stats = make_fill(pm, system, ds, FillConfig("forward", 16), "cpu")
    assert stats["entries_written"] >= sum(int(_expected_filled(k).sum()) for k in TRAIN)
    for key in TRAIN:
        np.testing.assert_array_equal(pm.filled(*key), _expected_filled(key), err_msg=str(key))
        assert (np.flatnonzero(~pm.filled(*key)[1:]) + 1).tolist() == HOLES[key], key
        assert np.isfinite(pm.losses(*key)[pm.filled(*key)]).all()


def test_intrinsics_monodepth2_for_monodepth2_and_calib_for_scdepth(fixture_kitti, tmp_path):
    from motionhint.ssmvo.data import training_dataset

    root, train, _ = fixture_kitti
    section = paper_dataset_section(tmp_path, root, train)
    md2 = training_dataset(section, "monodepth2", S, 2 * S, augment=False)
    sc = training_dataset(section, "scdepth", S, 2 * S, augment=False)
    fixed = np.array([[0.58 * 2 * S, 0, 0.5 * 2 * S], [0, 1.92 * S, 0.5 * S], [0, 0, 1]])
    np.testing.assert_allclose(monodepth2_intrinsics(S, 2 * S), fixed)
    scale = np.diag([2.0, 1.0, 1.0])                         # native 64x64 -> 64x128
    for si, (_, side) in enumerate(md2.stores):
        np.testing.assert_allclose(md2.intrinsics(si), fixed)   # every sequence, both cameras
        np.testing.assert_allclose(sc.intrinsics(si), scale @ (K2 if side == 2 else K3))
    # an item's K is the store's (cx mirrored on a flipped sample, as for calib.txt)
    item = md2[int(np.flatnonzero(md2.samples[:, 0] == 1)[0])]
    np.testing.assert_allclose(item["K"].numpy(), fixed, rtol=1e-6)
    # the default: each sequence's calib.txt, camera 2 only, every frame
    from motionhint.ssmvo.data import TripletDataset

    default = TripletDataset(root, ["00", "01"], S, 2 * S, augment=False)
    assert default.stores == [(0, 2), (1, 2)] and default.split is None
    assert len(default) == (34 - 2) + (8 - 2)
    np.testing.assert_allclose(default.intrinsics(0), scale @ K2)


def test_split_samples_must_fit_the_training_sequences(fixture_kitti, tmp_path):
    from motionhint.ssmvo.data import TripletDataset

    root, _, _ = fixture_kitti
    bad = tmp_path / "bad.txt"
    bad.write_text("0 5 l\n0 0 r\n")
    with pytest.raises(DatasetError, match=r"frame 0 of sequence 00 \(r, image_3\) lacks its neighbours") as e:
        TripletDataset(root, ["00"], S, S, augment=False, split_file=bad)
    assert e.value.path == str(bad) and e.value.line == 2
    bad.write_text("0 5 l\n0 33 l\n")
    with pytest.raises(DatasetError, match="frames 0..33") as e:
        TripletDataset(root, ["00"], S, S, augment=False, split_file=bad)
    assert e.value.line == 2
    bad.write_text("0 5 l\n1 5 l\n")
    with pytest.raises(DatasetError, match=r"sequence 01, which is not one of the training sequences") as e:
        TripletDataset(root, ["00"], S, S, augment=False, split_file=bad)
    assert e.value.line == 2
    bad.write_text("0 5 l\n")
    with pytest.raises(DatasetError, match="no sample of training sequence"):
        TripletDataset(root, ["00", "01"], S, S, augment=False, split_file=bad)
    with pytest.raises(DatasetError, match="intrinsics must be one of"):
        TripletDataset(root, ["00"], S, S, augment=False, intrinsics="fixed")


def test_dataset_params_check_the_new_keys():
    from motionhint.errors import ParamsError
    from motionhint.shared_params import INTRINSICS_MODES, shared_params
    from motionhint.splits import INTRINSICS, intrinsics_mode

    assert INTRINSICS_MODES == INTRINSICS
    keys = ("dataset.split_file", "dataset.intrinsics")
    ok = shared_params({"dataset": {"split_file": "s.txt", "intrinsics": {"monodepth2": "monodepth2"}}}, *keys)
    assert intrinsics_mode(ok.dataset.intrinsics, "monodepth2") == "monodepth2"
    assert intrinsics_mode(ok.dataset.intrinsics, "scdepth") == "calib"
    assert intrinsics_mode(None, "monodepth2") == "calib" and intrinsics_mode("monodepth2", "scdepth") == "monodepth2"
    with pytest.raises(ParamsError, match=r"dataset\.intrinsics\.scdepth: must be one of calib, monodepth2"):
        shared_params({"dataset": {"intrinsics": {"scdepth": "fixed"}}}, *keys)
    with pytest.raises(ParamsError, match=r"dataset\.intrinsics: unknown system"):
        shared_params({"dataset": {"intrinsics": {"sfm": "calib"}}}, *keys)
    with pytest.raises(ParamsError, match=r"dataset\.intrinsics: must be one of"):
        shared_params({"dataset": {"intrinsics": "kitti"}}, *keys)


# --------------------------------------------------------------------------------------------------------------
# the authors' split (../shared/splits/odom, MonoDepth2's, as the MotionHint repository ships it)
# --------------------------------------------------------------------------------------------------------------

KITTI_FRAMES = {0: 4541, 1: 1101, 2: 4661, 3: 801, 4: 271, 5: 2761, 6: 1101, 7: 1101, 8: 4071}


@pytest.fixture(scope="module")
def authors_split():
    if not (SPLITS / "train_files.txt").is_file():
        pytest.skip(f"MonoDepth2's odometry split not found at {SPLITS} (a fresh clone has no ../shared)")
    return read_split_file(SPLITS / "train_files.txt"), read_split_file(SPLITS / "val_files.txt")


def test_the_authors_split_counts_holes_and_windows(authors_split):
    """The numbers docs/paper-profile.md gives for the paper profile's samples, through the Pose Manager."""
    train, val = authors_split
    assert len(train) == 36671 and train.counts() == {"l": 18281, "r": 18390}
    assert len(val) == 4075 and train.stores() == [(s, c) for s in range(9) for c in (2, 3)]
    a = set(zip(train.sequence.tolist(), train.frame.tolist(), train.side.tolist()))
    b = set(zip(val.sequence.tolist(), val.frame.tolist(), val.side.tolist()))
    assert not a & b
    # every sample has its neighbours in the sequence
    n = np.array([KITTI_FRAMES[int(s)] for s in train.sequence])
    assert train.frame.min() >= 1 and (train.frame + 1 < n).all()
    # what a fill over these samples leaves: every sample writes its two entries
    pm = PoseManager({(s, c): KITTI_FRAMES[s] for s, c in train.stores()})
    v = np.zeros((len(train), 6), np.float32)
    pm.update(train.sequence, train.frame, v, v, np.ones(len(train), np.float32), side=train.side)
    holes = sum(int((~pm.filled(*k)[1:]).sum()) for k in pm.keys())
    assert holes == 445                        # of 40,800 entries (each store's 1..N-1)
    seqs = np.concatenate([train.sequence, train.sequence])
    targets = np.concatenate([train.frame, train.frame + 1])
    _, valid = pm.windows(seqs, targets, side=np.concatenate([train.side, train.side]))
    assert int(valid.sum()) == 61091 and len(valid) == 73342           # 83.3 % of the pairs can be labelled
    # the authors' own test (use_weak_supervised): frame f >= 20 and entries f-19..f all written
    filled = {k: pm.filled(*k) for k in pm.keys()}
    ok = []
    for s, f, c in zip(train.sequence.tolist(), train.frame.tolist(), train.side.tolist()):
        if f >= 20:
            ok.append(bool(filled[s, c][f - 19: f + 1].all()))
    assert len(ok) == 36376 and len(ok) - sum(ok) == 5983               # 16.4 % can never be labelled
