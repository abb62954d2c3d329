"""Shared fixtures.

``shared_data``  the real reference data in ``../shared/data`` (skips, with the reason, where absent).
``tmp_kitti``    a builder of tiny datasets in KITTI odometry layout under ``tmp_path``.

Under pytest-xdist (``make test``: ``-n 2 --dist loadfile --no-loadscope-reorder``) each worker collects the suite
and gets whole files, in collection order; the files that take longest are collected first (``LONG_FILES``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

# The files that take longest, longest first (under -n 2 on the 2-core machine: test_e2e.py's smoke DAG 20+ minutes,
# then 50 to 150 s each, slow tests included, then 10 to 35 s). Under pytest-xdist they go to the workers first, so
# that none of them starts while the other worker has nothing left to do. Only the order of the files changes: a
# file missing here, or a stale ranking, changes no result. test_e2e_repro.py (a second smoke DAG, ~6 min, compared
# with test_e2e.py's run) comes after the others: the other worker reaches it while the first runs test_e2e.py, and
# its comparison waits (a file lock, tests/e2e_project.py) until that file's reference run is done.
LONG_FILES = ("test_e2e.py", "test_tracking.py", "test_trainer.py", "test_ddp_finetune.py", "test_inference.py",
              "test_evaluation.py", "test_finetune.py", "test_finetune_paper.py", "test_seeds.py", "test_dag.py",
              "test_bad_inputs.py", "test_ddp.py", "test_e2e_repro.py")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Every test that asks for ``shared_data`` gets the ``shared_data`` marker; on a pytest-xdist worker, the
    files in ``LONG_FILES`` come first (each file's tests stay together and in their order)."""
    for item in items:
        if "shared_data" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.shared_data)
    if hasattr(config, "workerinput"):
        rank = {name: i for i, name in enumerate(LONG_FILES)}
        items.sort(key=lambda item: rank.get(item.path.name, len(LONG_FILES)))     # stable


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of ``../shared/data`` (real KITTI poses, ORB-SLAM2 output); the test skips where it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real reference data not found at {SHARED_DATA} (a fresh clone has no ../shared; CI has it)")
    return SHARED_DATA


def tiny_calib(height: int, width: int) -> dict[str, np.ndarray]:
    """A KITTI-like calibration for ``height x width`` images (MonoDepth2's normalised K scaled up)."""
    fx, fy, cx, cy = 0.58 * width, 1.92 * height, 0.5 * width, 0.5 * height
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    calib = {}
    for i, baseline in enumerate((0.0, -0.54, 0.06, -0.48)):
        P = np.zeros((3, 4))
        P[:, :3] = K
        P[0, 3] = fx * baseline
        calib[f"P{i}"] = P
    Tr = np.zeros((3, 4))
    Tr[:, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    Tr[:, 3] = [-0.004, -0.076, -0.27]
    calib["Tr"] = Tr
    return calib


def tiny_poses(n: int, seed: int = 0) -> np.ndarray:
    """A smooth forward-driving trajectory (z forward, slow yaw), ``[n, 4, 4]``, first pose identity."""
    from motionhint import geometry

    rng = np.random.default_rng(seed)
    v = np.zeros((max(n - 1, 0), 6))
    v[:, 2] = 1.0 + 0.1 * rng.standard_normal(len(v))
    v[:, 0] = 0.02 * rng.standard_normal(len(v))
    v[:, 4] = 0.01 + 0.005 * rng.standard_normal(len(v))
    return geometry.relative_to_absolute(geometry.vec_to_se3(v))


def tiny_image(frame: int, height: int, width: int, seed: int = 0) -> np.ndarray:
    """A deterministic HxWx3 uint8 RGB image for ``frame``."""
    rng = np.random.default_rng([seed, frame])
    return rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)


def build_kitti(base: Path, sequences: dict[str, int] | None = None, size: tuple[int, int] = (8, 24),
                gt: tuple[str, ...] | None = None, depth: bool = False, ext: str = ".png",
                root: Path | None = None, stereo: bool = False) -> Path:
    """A tiny dataset in KITTI odometry layout under ``base / "kitti"`` (or ``root``); see ``tmp_kitti``.
    ``stereo``: also camera 3 (``image_3``, other images than camera 2's)."""
    from motionhint import kitti
    from motionhint.trajectory import Trajectory, write_trajectory

    sequences = {"00": 5} if sequences is None else sequences
    gt = tuple(s for s in sequences if int(s) <= 10) if gt is None else gt
    root = base / "kitti" if root is None else root
    h, w = size
    for k, (name, n) in enumerate(sorted(sequences.items())):
        seq = root / "sequences" / name
        for i in range(n):
            kitti.write_image(seq / "image_2" / f"{i:06d}{ext}", tiny_image(i, h, w, seed=k))
            if stereo:
                kitti.write_image(seq / "image_3" / f"{i:06d}{ext}", tiny_image(i, h, w, seed=100 + k))
            if depth:
                d = 1.0 + 0.01 * np.arange(h * w, dtype=np.float64).reshape(h, w) + 0.1 * i
                d[0, 0] = 0.0
                kitti.write_depth(seq / "depth_2" / f"{i:06d}.png", d)
        kitti.write_calib(seq / "calib.txt", tiny_calib(h, w))
        kitti.write_times(seq / "times.txt", 0.1 * np.arange(n))
        if name in gt:
            write_trajectory(root / "poses" / f"{name}.txt", Trajectory(tiny_poses(n, seed=k)), "kitti")
    (root / "sequences").mkdir(parents=True, exist_ok=True)
    return root


@pytest.fixture
def tmp_kitti(tmp_path: Path) -> Callable[..., Path]:
    """Builder: ``tmp_kitti(sequences={"00": 5, "11": 3}, size=(8, 24), gt=("00",), depth=False, ext=".png",
    stereo=False)``
    writes a dataset root (images, calib.txt, times.txt, poses/NN.txt for ``gt``) and returns it. A module- or
    session-scoped fixture that only reads its dataset calls ``build_kitti(tmp_path_factory.mktemp(...), ...)``."""

    def build(*args, **kwargs) -> Path:
        return build_kitti(tmp_path, *args, **kwargs)

    return build
