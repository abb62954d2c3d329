"""The ``synthesize:`` section of params.yaml as a strict dataclass."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from motionhint.config import from_dict, require
from motionhint.synthetic.motion import VehicleParams
from motionhint.synthetic.orbslam_sim import OrbSlamParams
from motionhint.synthetic.render import RenderParams
from motionhint.synthetic.scene import WorldParams

MAX_SEQUENCES = 22


@dataclass(frozen=True)
class SynthesizeParams:
    """What to render. Frame counts follow KITTI's per-sequence counts times ``frame_scale``, clipped to
    ``[min_frames, max_frames]``; ``frames > 0`` gives every sequence exactly that many frames. A sequence
    listed in ``min_length_m`` is driven on (up to ``extend_factor`` times its frame count) until its path is
    that long."""

    out: str = "data/synthetic"
    preview: str = "reports/figures/synthetic_preview.png"
    sequences: int = MAX_SEQUENCES
    height: int = 96
    width: int = 320
    size_multiple: int = 32
    frame_scale: float = 0.1
    min_frames: int = 150
    max_frames: int = 420
    frames: int = 0
    min_length_m: dict[str, float] = field(default_factory=lambda: {"09": 850.0, "10": 850.0})
    extend_factor: float = 8.0      # a sequence of min_length_m gets at most this many times its frame count
    stereo: bool = False
    depth: bool = True
    # the sequences whose depth maps are written (empty: all): the pipeline reads depth of the test sequences
    # only, and every depth file is one more that DVC hashes for each stage that depends on the dataset
    depth_sequences: list[str] = field(default_factory=list)
    png_compression: int = 1
    workers: int = 1                # processes rendering and encoding frames (1: this one; 0: one per core)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    world: WorldParams = field(default_factory=WorldParams)
    render: RenderParams = field(default_factory=RenderParams)
    orbslam2: OrbSlamParams = field(default_factory=OrbSlamParams)

    def validate(self, where: str) -> None:
        require(bool(self.out), f"{where}.out", "must be a folder path")
        require(1 <= self.sequences <= MAX_SEQUENCES, f"{where}.sequences",
                f"must be in 1..{MAX_SEQUENCES} (sequences 00..21), got {self.sequences}")
        require(self.size_multiple in (2, 4, 8, 16, 32, 64), f"{where}.size_multiple",
                f"must be one of 2, 4, 8, 16, 32, 64, got {self.size_multiple}")
        for name in ("height", "width"):
            v = getattr(self, name)
            require(v >= 32, f"{where}.{name}", f"must be >= 32 pixels, got {v}")
            require(v % 2 == 0, f"{where}.{name}", f"must be even, got {v}")
            require(v % self.size_multiple == 0, f"{where}.{name}",
                    f"must be a multiple of {self.size_multiple} (synthesize.size_multiple), got {v}")
        require(self.height <= 2048 and self.width <= 4096, where, f"image size {self.height}x{self.width} is too big")
        require(self.frame_scale > 0, f"{where}.frame_scale", f"must be > 0, got {self.frame_scale}")
        require(self.min_frames >= 20, f"{where}.min_frames", f"must be >= 20, got {self.min_frames}")
        require(self.max_frames >= self.min_frames, f"{where}.max_frames",
                f"must be >= min_frames ({self.min_frames}), got {self.max_frames}")
        require(self.frames == 0 or self.frames >= 20, f"{where}.frames",
                f"must be 0 (use frame_scale) or >= 20, got {self.frames}")
        require(self.frames <= 20000 and self.max_frames <= 20000, where, "more than 20000 frames per sequence")
        for k, v in self.min_length_m.items():
            require(len(k) == 2 and k.isdigit() and int(k) < MAX_SEQUENCES, f"{where}.min_length_m",
                    f"keys must be sequence names 00..21, got {k!r}")
            require(v >= 0, f"{where}.min_length_m.{k}", f"must be >= 0 metres, got {v}")
        for k in self.depth_sequences:
            require(isinstance(k, str) and len(k) == 2 and k.isdigit() and int(k) < MAX_SEQUENCES,
                    f"{where}.depth_sequences", f"must list sequence names 00..21, got {k!r}")
        require(1.0 <= self.extend_factor <= 20.0, f"{where}.extend_factor",
                f"must be in [1, 20], got {self.extend_factor}")
        require(0 <= self.workers <= 64, f"{where}.workers",
                f"must be in 0..64 (0: one per CPU core), got {self.workers}")
        require(0 <= self.png_compression <= 9, f"{where}.png_compression",
                f"must be in 0..9, got {self.png_compression}")


def writes_depth(p: SynthesizeParams, name: str) -> bool:
    """Whether sequence ``name`` gets depth maps (``depth``, and listed in ``depth_sequences`` unless empty)."""
    return p.depth and (not p.depth_sequences or name in p.depth_sequences)


def synthesize_params(section: dict[str, Any] | None, where: str = "synthesize") -> SynthesizeParams:
    """Build (and validate) :class:`SynthesizeParams` from the params.yaml section."""
    return from_dict(SynthesizeParams, section or {}, where)


__all__ = ["SynthesizeParams", "synthesize_params", "writes_depth", "MAX_SEQUENCES"]
