"""The ``trajectories.orbslam3:`` section of params.yaml as strict dataclasses (no third-party imports)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from motionhint.config import require

__all__ = ["OrbParams", "VocabularyBuildParams", "Orbslam3Params", "VOCABULARY_FILE", "VOCABULARY_INFO"]

VOCABULARY_FILE = "ORBvoc.txt"          # the built vocabulary inside vocabulary_dir
VOCABULARY_INFO = "vocabulary.json"     # what the orb_vocabulary stage did (always written)


@dataclasses.dataclass
class OrbParams:
    """ORB extractor settings at KITTI's image size (ORB-SLAM's KITTI00-02.yaml); scaled for smaller images."""

    n_features: int = 2000
    scale_factor: float = 1.2
    n_levels: int = 8
    ini_th_fast: int = 20
    min_th_fast: int = 7
    # pyramid levels whose image is less than this high are left out (ORB-SLAM's extractor needs a border of
    # 19 pixels on every side of every level)
    min_level_pixels: int = 80
    # features at a smaller image: n_features x (pixels / KITTI's pixels) ** feature_exponent, at most n_features
    # (0: KITTI's count at any size; at 192x640, 2000 features tracked 87 % of the frames of 00-08 against 76 % for
    # the 1026 of exponent 0.5, docs/performance.md)
    feature_exponent: float = 0.0

    def validate(self, where: str) -> None:
        require(100 <= self.n_features <= 20000, f"{where}.n_features", "must be in 100..20000")
        require(1.0 < self.scale_factor <= 2.0, f"{where}.scale_factor", "must be in (1, 2]")
        require(1 <= self.n_levels <= 16, f"{where}.n_levels", "must be in 1..16")
        require(1 <= self.min_th_fast <= self.ini_th_fast <= 255, where, "needs 1 <= min_th_fast <= ini_th_fast")
        require(self.min_level_pixels >= 48, f"{where}.min_level_pixels", "must be >= 48")
        require(0.0 <= self.feature_exponent <= 1.0, f"{where}.feature_exponent", "must be in [0, 1]")


@dataclasses.dataclass
class VocabularyBuildParams:
    """What the orb_vocabulary stage builds from: ORB descriptors of every ``frame_step``-th frame of
    ``sequences`` of ``dataset`` (training sequences only: the test sequences are refused)."""

    dataset: str = "data/synthetic"
    sequences: list[str] = dataclasses.field(default_factory=lambda: ["00", "02", "05", "08"])
    frame_step: int = 4
    k: int = 10
    L: int = 6
    seed: int = 0
    max_iterations: int = 10
    # never the test sequences, whatever dataset.test_sequences says
    forbidden: list[str] = dataclasses.field(default_factory=lambda: ["09", "10"])

    def validate(self, where: str) -> None:
        require(self.frame_step >= 1, f"{where}.frame_step", "must be >= 1")
        require(2 <= self.k <= 20, f"{where}.k", "must be in 2..20 (ORB-SLAM's loader)")
        require(1 <= self.L <= 10, f"{where}.L", "must be in 1..10 (ORB-SLAM's loader)")
        require(self.max_iterations >= 1, f"{where}.max_iterations", "must be >= 1")
        bad = sorted(set(self.sequences) & set(self.forbidden))
        require(not bad, f"{where}.sequences", f"must not list test sequences ({', '.join(bad)}): the vocabulary "
                "is built from training frames only")


@dataclasses.dataclass
class Orbslam3Params:
    """``trajectories.orbslam3``: the engine's settings shared by every source with ``run: {engine: orbslam3}``."""

    # the official ORBvoc.txt: the orb_vocabulary stage then builds nothing ("" = the stage's built vocabulary)
    vocabulary: str = ""
    vocabulary_dir: str = "data/orb_vocabulary"
    build: VocabularyBuildParams = dataclasses.field(default_factory=VocabularyBuildParams)
    orb: OrbParams = dataclasses.field(default_factory=OrbParams)
    # frames ORB-SLAM3 tries to relocalise in a map it lost before it starts a new one (null: its own rule, 3 s
    # of image time for a camera without IMU, 30 frames at 10 Hz); the engine runs ORB-SLAM3's clock that many
    # times faster, and writes the frames' own times (times.txt) into every file
    relocalisation_frames: int | None = None
    # feed the frames no faster than this many times the camera's frame rate, as ORB-SLAM's mono_kitti example
    # does (it sleeps to the next frame's time), so that the local-mapping thread keeps up with tracking
    # (null: as fast as tracking runs; the mapping then falls behind and inserts fewer keyframes)
    pace: float | None = None
    progress: bool = True

    def validate(self, where: str) -> None:
        require(bool(self.vocabulary_dir), f"{where}.vocabulary_dir", "must name a folder")
        require(self.relocalisation_frames is None or 1 <= self.relocalisation_frames <= 1000,
                f"{where}.relocalisation_frames", "must be null or in 1..1000")
        require(self.pace is None or 0.0 < self.pace <= 100.0, f"{where}.pace", "must be null or in (0, 100]")

    def vocabulary_file(self) -> Path:
        """The vocabulary the engine loads."""
        return Path(self.vocabulary) if self.vocabulary else Path(self.vocabulary_dir) / VOCABULARY_FILE
