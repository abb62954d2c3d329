"""Trajectory type and the strict pose-file readers/writers, on real files and on malformed ones."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from motionhint import geometry as g
from motionhint.errors import FormatError, MotionHintError
from motionhint.trajectory import (FORMATS, ROTATION_TOL, Trajectory, detect_format, read_trajectory,
                                   write_trajectory)

KITTI_GT = [f"{i:02d}" for i in range(11)]
GT_LENGTHS = {"00": 4541, "01": 1101, "02": 4661, "03": 801, "04": 271, "05": 2761, "06": 1101, "07": 1101,
              "08": 4071, "09": 1591, "10": 1201}


def random_traj(n: int = 30, seed: int = 0, stamps: bool = True) -> Trajectory:
    rng = np.random.default_rng(seed)
    v = rng.standard_normal((n, 6)) * [20, 20, 20, 1, 1, 1]
    st = np.cumsum(rng.uniform(0.05, 0.15, n)) + 1000.0 if stamps else None
    return Trajectory(g.vec_to_se3(v), frames=np.arange(n) * 3 + 2, stamps=st)


# ---- the type ---------------------------------------------------------------------------------------------------

def test_trajectory_basics() -> None:
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, :3, 3] = [[0, 0, 0], [3, 4, 0], [3, 4, 12], [3, 4, 12]]
    tr = Trajectory(poses)
    assert len(tr) == 4 and tr.frames is None and tr.stamps is None
    np.testing.assert_array_equal(tr.positions, poses[:, :3, 3])
    assert tr.path_length() == 17.0
    np.testing.assert_array_equal(tr.cumulative_distances(), [0, 5, 17, 17])
    np.testing.assert_array_equal(tr.step_lengths(), [5, 12, 0])
    assert Trajectory(poses[:1]).path_length() == 0.0
    np.testing.assert_array_equal(Trajectory(poses[:1]).cumulative_distances(), [0.0])
    rel = tr.relative_poses()
    np.testing.assert_allclose(rel[0][:3, 3], [3, 4, 0])
    # 3x4 poses are completed
    tr34 = Trajectory(poses[:, :3, :])
    np.testing.assert_array_equal(tr34.poses, poses)


def test_subset_and_copy() -> None:
    tr = random_traj(10)
    a = tr.subset(np.arange(10) % 2 == 0)
    b = tr.subset([0, 2, 4, 6, 8])
    c = tr.subset(slice(0, None, 2))
    for t in (a, b, c):
        assert len(t) == 5
        np.testing.assert_array_equal(t.poses, tr.poses[::2])
        np.testing.assert_array_equal(t.frames, tr.frames[::2])
        np.testing.assert_array_equal(t.stamps, tr.stamps[::2])
    cp = tr.copy()
    cp.poses[0, 0, 3] += 1.0
    cp.frames[0] = -5
    assert tr.poses[0, 0, 3] != cp.poses[0, 0, 3] and tr.frames[0] == 2
    a.poses[0, 0, 3] += 1.0
    assert tr.poses[0, 0, 3] != a.poses[0, 0, 3]
    with pytest.raises(ValueError, match="mask"):
        tr.subset(np.ones(3, dtype=bool))


def test_trajectory_validation() -> None:
    with pytest.raises(ValueError, match=r"\[N, 4, 4\]"):
        Trajectory(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="frames"):
        Trajectory(np.tile(np.eye(4), (3, 1, 1)), frames=np.arange(2))
    with pytest.raises(ValueError, match="integers"):
        Trajectory(np.tile(np.eye(4), (2, 1, 1)), frames=np.array([0.0, 1.5]))
    with pytest.raises(ValueError, match="stamps"):
        Trajectory(np.tile(np.eye(4), (2, 1, 1)), stamps=np.zeros(3))
    bad = np.tile(np.eye(4), (2, 1, 1))
    bad[1, 0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        Trajectory(bad)
    tr = Trajectory(np.tile(np.eye(4), (2, 1, 1)), frames=np.array([0.0, 7.0]))
    assert tr.frames.dtype == np.int64 and tr.poses.dtype == np.float64


# ---- real files -------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("seq", KITTI_GT)
def test_real_kitti_ground_truth_reads(shared_data: Path, seq: str) -> None:
    path = shared_data / "kitti_odometry" / "poses" / f"{seq}.txt"
    assert detect_format(path) == "kitti"
    tr = read_trajectory(path)
    assert len(tr) == GT_LENGTHS[seq]
    np.testing.assert_array_equal(tr.frames, np.arange(len(tr)))
    assert tr.stamps is None
    # the values are exactly what an independent parser reads
    ref = np.loadtxt(path).reshape(-1, 3, 4)
    np.testing.assert_array_equal(tr.poses[:, :3, :], ref)
    np.testing.assert_array_equal(tr.poses[:, 3], np.tile([0, 0, 0, 1.0], (len(tr), 1)))
    np.testing.assert_allclose(tr.poses[0], np.eye(4), atol=1e-6)


def test_real_orbslam2_stereo_reads(shared_data: Path) -> None:
    path = shared_data / "orbslam2" / "KITTI_00_ORB_stereo.txt"
    tr = read_trajectory(path)
    assert len(tr) == 4541
    np.testing.assert_allclose(tr.poses[0], np.eye(4), atol=1e-6)
    # its rotations (float32, 9 digits) need the tolerance; they are well inside it
    err = g.orthonormality_error(tr.rotations)
    assert 1e-7 < err.max() < ROTATION_TOL / 5
    gt = read_trajectory(shared_data / "kitti_odometry" / "poses" / "00.txt")
    assert abs(tr.path_length() - gt.path_length()) / gt.path_length() < 0.01


@pytest.mark.parametrize("fmt", FORMATS)
def test_real_round_trip_every_format(shared_data: Path, tmp_path: Path, fmt: str) -> None:
    gt = read_trajectory(shared_data / "kitti_odometry" / "poses" / "00.txt")
    times = np.loadtxt(shared_data / "kitti_odometry" / "times_00.txt")
    # quaternion formats store exact rotations only: clean the 7-digit matrices first
    poses = gt.poses.copy()
    if fmt in ("tum", "euroc-ns"):
        poses[:, :3, :3] = g.project_to_so3(poses[:, :3, :3])
    stamps = times + (1.4e9 if fmt == "euroc-ns" else 0.0)
    frames = np.arange(len(gt)) if fmt == "kitti" else np.arange(len(gt)) * 2 + 5
    tr = Trajectory(poses, frames=frames, stamps=stamps)
    out = tmp_path / f"00.{fmt}.txt"
    write_trajectory(out, tr, fmt)
    assert detect_format(out) == fmt
    back = read_trajectory(out)
    assert len(back) == len(tr)
    if fmt in ("kitti", "kitti-indexed"):
        np.testing.assert_array_equal(back.poses, poses)
        np.testing.assert_array_equal(back.frames, frames)
    else:
        np.testing.assert_allclose(back.poses, poses, atol=1e-12, rtol=0)
        np.testing.assert_allclose(back.stamps, stamps, atol=1e-6 if fmt == "euroc-ns" else 0, rtol=0)


# ---- round trips and parsing details ---------------------------------------------------------------------------

@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip_random(tmp_path: Path, fmt: str) -> None:
    tr = random_traj(50, seed=3)
    if fmt == "kitti":
        tr = Trajectory(tr.poses, stamps=tr.stamps)
    out = tmp_path / "t.txt"
    write_trajectory(out, tr, fmt)
    back = read_trajectory(out, fmt)
    np.testing.assert_allclose(back.poses, tr.poses, atol=1e-12, rtol=0)
    if fmt == "kitti-indexed":
        np.testing.assert_array_equal(back.frames, tr.frames)
    if fmt == "tum":
        np.testing.assert_array_equal(back.stamps, tr.stamps)
    # writing is deterministic; matrix formats even survive a read-write cycle byte for byte
    first = out.read_bytes()
    write_trajectory(out, tr, fmt)
    assert out.read_bytes() == first
    if fmt in ("kitti", "kitti-indexed"):
        write_trajectory(out, back, fmt)
        assert out.read_bytes() == first


def test_tum_comments_and_blank_lines(tmp_path: Path) -> None:
    p = tmp_path / "KeyFrameTrajectory.txt"
    p.write_text("# timestamp tx ty tz qx qy qz qw\n\n"
                 "1.0 0 0 0 0 0 0 1\n"
                 "   \n"
                 "# a comment\n"
                 "1.1 1 2 3 0 0 0.7071068 0.7071068\n")
    assert detect_format(p) == "tum"
    tr = read_trajectory(p)
    assert len(tr) == 2 and tr.frames is None
    np.testing.assert_array_equal(tr.stamps, [1.0, 1.1])
    np.testing.assert_allclose(tr.poses[1, :3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-7)
    np.testing.assert_array_equal(tr.positions[1], [1, 2, 3])


def test_euroc_ns_comma_header(tmp_path: Path) -> None:
    p = tmp_path / "f_dataset.csv"
    p.write_text("#timestamp [ns],tx,ty,tz,qx,qy,qz,qw\n"
                 "1403636579763555584,0,0,0,0,0,0,1\n"
                 "1403636579813555456, 1.5, 0, 0, 0, 0, 0, 1\n")
    assert detect_format(p) == "euroc-ns"
    tr = read_trajectory(p)
    np.testing.assert_allclose(tr.stamps, [1403636579.763555584, 1403636579.813555456], rtol=0, atol=1e-6)
    assert tr.stamps[1] - tr.stamps[0] == pytest.approx(0.05, abs=1e-6)
    np.testing.assert_array_equal(tr.positions[1], [1.5, 0, 0])
    q = tmp_path / "space.txt"
    q.write_text("1403636579763555584 0 0 0 0 0 0 1\n")
    assert detect_format(q) == "euroc-ns"
    # a tum file with small timestamps is not mistaken for nanoseconds
    r = tmp_path / "tum.txt"
    r.write_text("1403636579.76 0 0 0 0 0 0 1\n")
    assert detect_format(r) == "tum"


def test_seven_decimal_files_are_accepted(tmp_path: Path) -> None:
    """Rotations printed with 7 significant digits, or quaternions with 7 decimals, pass the checks."""
    tr = random_traj(300, seed=4)
    P = tr.poses[:, :3, :].reshape(-1, 12)
    p = tmp_path / "sig7.txt"
    p.write_text("".join(" ".join(f"{x:.6e}" for x in row) + "\n" for row in P))
    assert len(read_trajectory(p, "kitti")) == 300
    p7 = tmp_path / "fixed7.txt"
    p7.write_text("".join(" ".join(f"{x:.7f}" for x in row) + "\n" for row in P))
    assert len(read_trajectory(p7, "kitti")) == 300
    q = g.matrix_to_quat(tr.rotations)
    t7 = tmp_path / "tum7.txt"
    t7.write_text("".join(f"{s:.6f} " + " ".join(f"{x:.7f}" for x in (*p, *qq)) + "\n"
                          for s, p, qq in zip(tr.stamps, tr.positions, q)))
    back = read_trajectory(t7)
    np.testing.assert_allclose(back.poses[:, :3, :3], tr.rotations, atol=1e-6)


# ---- malformed files --------------------------------------------------------------------------------------------

IDENT12 = "1 0 0 0 0 1 0 0 0 0 1 0"


def kitti_lines(n: int) -> list[str]:
    return [f"1 0 0 {i} 0 1 0 0 0 0 1 {2 * i}" for i in range(n)]


MALFORMED = [
    # (name, fmt, lines, line, message regex)
    ("short_line", "kitti", kitti_lines(2) + ["1 0 0 0 0 1 0 0 0 0 1"] + kitti_lines(1),
     3, r"expected 12 numbers, got 11"),
    ("long_line", "kitti", kitti_lines(1) + [IDENT12 + " 5"], 2, r"expected 12 numbers, got 13"),
    ("text", "kitti", kitti_lines(4) + ["1 0 0 0 0 1 abc 0 0 0 1 0"], 5, r"column 7: not a number: 'abc'"),
    ("underscore", "kitti", ["1 0 0 1_000 0 1 0 0 0 0 1 0"], 1, r"column 4: not a number: '1_000'"),
    ("nan", "kitti", kitti_lines(2) + ["1 0 0 nan 0 1 0 0 0 0 1 0"], 3, r"column 4: non-finite value 'nan'"),
    ("inf", "kitti", ["1 0 0 0 0 1 0 0 0 0 1 -inf"], 1, r"column 12: non-finite value '-inf'"),
    ("not_orthonormal", "kitti", kitti_lines(6) + ["1 0.001 0 0 0 1 0 0 0 0 1 0"], 7,
     r"rotation is not orthonormal \(max \|R\^T R - I\| = 0\.001 > 1e-05\)"),
    ("just_over_tol", "kitti", ["1.00003 0 0 0 0 1 0 0 0 0 1 0"], 1, r"not orthonormal"),
    ("reflection", "kitti", kitti_lines(1) + ["1 0 0 0 0 1 0 0 0 0 -1 0"], 2, r"reflection"),
    ("scaled", "kitti", ["2 0 0 0 0 2 0 0 0 0 2 0"], 1, r"not orthonormal"),
    ("indexed_short", "kitti-indexed", ["0 " + IDENT12, "1 " + IDENT12[:-2]], 2, r"expected 13 numbers, got 12"),
    ("indexed_dup", "kitti-indexed", ["0 " + IDENT12, "4 " + IDENT12, "4 " + IDENT12], 3,
     r"duplicate frame index: 4 after 4 \(line 2\)"),
    ("indexed_decreasing", "kitti-indexed", ["3 " + IDENT12, "2 " + IDENT12], 2, r"decreasing frame index"),
    ("indexed_fraction", "kitti-indexed", ["0 " + IDENT12, "1.5 " + IDENT12], 2,
     r"frame index must be a non-negative integer, got '1\.5'"),
    ("indexed_negative", "kitti-indexed", ["-1 " + IDENT12], 1, r"non-negative integer, got '-1'"),
    ("tum_short", "tum", ["# header", "1.0 0 0 0 0 0 0 1", "1.1 0 0 0 0 0 1"], 3, r"expected 8 numbers, got 7"),
    ("tum_quat_norm", "tum", ["1.0 0 0 0 0 0 0 1", "", "1.1 0 0 0 0 0 0 0.9"], 3,
     r"quaternion \(qx qy qz qw\) has norm 0\.9, expected 1"),
    ("tum_zero_quat", "tum", ["1.0 0 0 0 0 0 0 0"], 1, r"has norm 0,"),
    ("tum_dup_stamp", "tum", ["1.0 0 0 0 0 0 0 1", "1.5 0 0 0 0 0 0 1", "1.5 0 0 0 0 0 0 1"], 3,
     r"duplicate timestamp: 1\.5 after 1\.5 \(line 2\); timestamps must increase strictly"),
    ("tum_decreasing", "tum", ["2.0 0 0 0 0 0 0 1", "1.0 0 0 0 0 0 0 1"], 2, r"decreasing timestamp"),
    ("tum_nan_stamp", "tum", ["1.0 0 0 0 0 0 0 1", "nan 0 0 0 0 0 0 1"], 2, r"column 1: non-finite"),
    ("euroc_dup", "euroc-ns", ["1403636579763555584,0,0,0,0,0,0,1", "1403636579763555584,0,0,0,0,0,0,1"], 2,
     r"duplicate timestamp"),
    ("euroc_text", "euroc-ns", ["#ts,tx,ty,tz,qx,qy,qz,qw", "1403636579763555584,0,0,x,0,0,0,1"], 2,
     r"column 4: not a number: 'x'"),
    ("kitti_read_as_tum", "tum", [IDENT12], 1, r"expected 8 numbers, got 12"),
]


@pytest.mark.parametrize("name,fmt,lines,line,msg", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_files(tmp_path: Path, name: str, fmt: str, lines: list[str], line: int, msg: str) -> None:
    p = tmp_path / "poses.txt"
    p.write_text("\n".join(lines) + "\n")
    for f in (fmt, "auto") if name != "kitti_read_as_tum" else (fmt,):
        with pytest.raises(FormatError, match=msg) as exc:
            read_trajectory(p, f)
        e = exc.value
        assert e.path == str(p) and e.line == line
        assert str(e).startswith(f"{p}:{line}: ")


def test_message_example(tmp_path: Path) -> None:
    p = tmp_path / "poses.txt"
    p.write_text("\n".join(kitti_lines(16) + [IDENT12[:-2]] + kitti_lines(3)) + "\n")
    with pytest.raises(FormatError) as exc:
        read_trajectory(p)
    assert str(exc.value) == f"{p}:17: expected 12 numbers, got 11"
    assert isinstance(exc.value, MotionHintError)


@pytest.mark.parametrize("content", ["", "\n\n  \n", "# only a comment\n"])
def test_empty_files(tmp_path: Path, content: str) -> None:
    p = tmp_path / "empty.txt"
    p.write_text(content)
    for fmt in ("auto", "kitti", "tum"):
        with pytest.raises(FormatError, match="empty file") as exc:
            read_trajectory(p, fmt)
        assert exc.value.path == str(p)


def test_missing_and_undetectable_files(tmp_path: Path) -> None:
    with pytest.raises(FormatError, match="file not found") as exc:
        read_trajectory(tmp_path / "nope.txt")
    assert exc.value.path == str(tmp_path / "nope.txt")
    with pytest.raises(FormatError, match="file not found"):
        detect_format(tmp_path / "nope.txt")
    with pytest.raises(FormatError, match="folder"):
        read_trajectory(tmp_path)
    p = tmp_path / "seven.txt"
    p.write_text("# c\n1 2 3 4 5 6 7\n")
    with pytest.raises(FormatError, match=r"cannot detect the format: the first data line has 7 numbers") as exc:
        read_trajectory(p)
    assert exc.value.line == 2
    b = tmp_path / "binary.txt"
    b.write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(FormatError, match="UTF-8"):
        read_trajectory(b)
    with pytest.raises(ValueError, match="unknown format"):
        read_trajectory(p, "csv")


# ---- writers ---------------------------------------------------------------------------------------------------

def test_writer_refusals_leave_existing_output(tmp_path: Path) -> None:
    out = tmp_path / "t.txt"
    out.write_text("old\n")
    tr = random_traj(5, stamps=False)
    with pytest.raises(ValueError, match="kitti-indexed"):
        write_trajectory(out, tr, "kitti")               # frames are not 0..N-1
    with pytest.raises(ValueError, match="timestamps"):
        write_trajectory(out, tr, "tum")
    with pytest.raises(ValueError, match="unknown format"):
        write_trajectory(out, tr, "csv")
    assert out.read_text() == "old\n"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["t.txt"]


def test_writer_formats(tmp_path: Path) -> None:
    tr = Trajectory(np.tile(np.eye(4), (2, 1, 1)), frames=np.array([3, 9]), stamps=np.array([0.5, 1.25]))
    for fmt, first in [("kitti-indexed", "3 1.0 0.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 0.0 1.0 0.0"),
                       ("tum", "0.5 0.0 0.0 0.0 0.0 0.0 0.0 1.0"),
                       ("euroc-ns", "500000000 0.0 0.0 0.0 0.0 0.0 0.0 1.0")]:
        write_trajectory(tmp_path / f"{fmt}.txt", tr, fmt)
        text = (tmp_path / f"{fmt}.txt").read_text()
        assert text.splitlines()[0] == first and text.endswith("\n") and len(text.splitlines()) == 2
    write_trajectory(tmp_path / "k.txt", Trajectory(tr.poses), "kitti")
    assert (tmp_path / "k.txt").read_text().splitlines()[1] == "1.0 0.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 0.0 1.0 0.0"


def test_euroc_ns_stamps_closer_than_float64_resolution(tmp_path: Path) -> None:
    """1403636579763555584 and ...585 are the same float64; as integers they are distinct and ordered."""
    p = tmp_path / "ns.txt"
    p.write_text("1403636579763555584 0 0 0 0 0 0 1\n1403636579763555585 0 0 0 0 0 0 1\n")
    tr = read_trajectory(p)
    assert len(tr) == 2
    p.write_text("1403636579763555585 0 0 0 0 0 0 1\n1403636579763555584 0 0 0 0 0 0 1\n")
    with pytest.raises(FormatError, match="decreasing timestamp: 1403636579763555584 after 1403636579763555585") as e:
        read_trajectory(p)
    assert e.value.line == 2
    # ORB-SLAM3 style fixed-point stamps are read too
    p.write_text("1403636579763555584.000000 0 0 0 0 0 0 1\n")
    assert read_trajectory(p).stamps[0] == pytest.approx(1403636579.7635556, abs=1e-6)
