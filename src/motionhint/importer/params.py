"""The ``trajectories:`` params section as strict dataclasses (:func:`trajectories_params`): the sources, how each
is run or read, the import settings and the quality gate's thresholds."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

from motionhint.config import from_dict, require
from motionhint.errors import ParamsError
from motionhint.slam.params import Orbslam3Params

__all__ = ["ENGINES", "FORMATS", "ImportParams", "QualityParams", "RunParams", "SourceParams",
           "TrajectoriesParams", "trajectories_params"]

FORMATS = ("auto", "kitti", "kitti-indexed", "tum", "euroc-ns")
Format = Literal["auto", "kitti", "kitti-indexed", "tum", "euroc-ns"]


# ----------------------------------------------------------------------------------------------------------
# params
# ----------------------------------------------------------------------------------------------------------

ENGINES = ("executable", "orbslam3", "simulated")


@dataclass
class RunParams:
    """How a source's trajectories are produced before importing (``engine``).

    ``executable`` (ORB-SLAM2's ``mono_kitti`` contract): the command is ``executable vocabulary settings
    <dataset>/sequences/NN``, run in a fresh temporary folder; it must leave ``output``
    (``KeyFrameTrajectory.txt``) there. ``settings`` is one file, or a mapping ``sequence -> file`` (KITTI
    needs KITTI00-02.yaml, KITTI03.yaml and KITTI04-12.yaml); a ``{seq}`` in a single file name is replaced by
    the sequence name.

    ``orbslam3``: monocular ORB-SLAM3 (the ``pyorbslam3`` package) over ``<dataset>/sequences/NN/image_2``
    (:mod:`motionhint.slam`; vocabulary and extractor settings from ``trajectories.orbslam3``); it writes
    ``KeyFrameTrajectory.txt`` (tum), ``CameraTrajectory.txt`` and ``run.json`` per sequence.

    ``simulated``: nothing runs; the files are ``path``/``pattern`` as the ``synthesize`` stage wrote them
    (the simulated ORB-SLAM2 of :mod:`motionhint.synthetic.orbslam_sim`), as without ``run``.
    """

    engine: str = "executable"
    executable: str = ""
    vocabulary: str = ""
    settings: str | dict[str, str] = ""
    timeout_s: float = 7200.0
    output: str = "KeyFrameTrajectory.txt"

    def validate(self, where: str) -> None:
        require(self.engine in ENGINES, f"{where}.engine", f"must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.engine == "executable":
            require(bool(self.executable), f"{where}.executable", "must name the executable")
            for key in ("vocabulary", "settings"):
                require(bool(getattr(self, key)), where, f"missing required key {key!r} (engine executable)")
        else:
            for key in ("executable", "vocabulary", "settings"):
                require(not getattr(self, key), f"{where}.{key}",
                        f"belongs to engine executable, not {self.engine} (the orbslam3 engine's vocabulary is "
                        "trajectories.orbslam3.vocabulary)")
        require(self.timeout_s > 0, f"{where}.timeout_s", f"must be > 0, got {self.timeout_s}")
        require(bool(self.output) and "/" not in self.output, f"{where}.output",
                f"must be a plain file name, got {self.output!r}")

    def settings_for(self, seq: str, where: str = "run") -> str:
        if isinstance(self.settings, dict):
            if seq not in self.settings:
                raise ParamsError(f"{where}.settings: no settings file for sequence {seq} "
                                  f"(listed: {', '.join(sorted(self.settings))})", "params.yaml")
            return self.settings[seq]
        return self.settings.replace("{seq}", seq)


@dataclass
class SourceParams:
    """One named trajectory source: where its files are, how they are named and read, which dataset."""

    path: str
    pattern: str
    format: Format
    dataset: str
    sequences: list[str]
    run: RunParams | None = None

    def validate(self, where: str) -> None:
        require("{seq}" in self.pattern, f"{where}.pattern", f"must contain {{seq}}, got {self.pattern!r}")
        try:
            self.pattern.format(seq="00")
        except (KeyError, IndexError, ValueError) as e:
            raise ParamsError(f"{where}.pattern: only {{seq}} may be substituted, got {self.pattern!r} ({e})",
                              "params.yaml") from None
        require(len(self.sequences) > 0, f"{where}.sequences", "must list at least one sequence")
        require(len(set(self.sequences)) == len(self.sequences), f"{where}.sequences",
                f"has duplicates: {self.sequences}")
        for s in self.sequences:
            require(bool(s) and "/" not in s, f"{where}.sequences", f"bad sequence name {s!r}")

    def file_for(self, seq: str) -> str:
        return self.pattern.format(seq=seq)


@dataclass
class ImportParams:
    """Association, segmentation and interpolation (shared by every source)."""

    # a timestamp belongs to the nearest frame of times.txt when closer than this (seconds)
    stamp_tolerance_s: float = 0.01
    # split where consecutive poses are more than this many frames apart (tracking lost)
    max_gap_frames: int = 20
    # split where one step differs from the motion on both its sides by more than jump_factor x that motion
    # (the step from one map to the origin of the next; KITTI's real drives reach 2.8 at most)
    jump_factor: float = 4.0
    # split where the step length changes abruptly by more than this factor (a new map with a new scale)
    scale_ratio: float = 4.0
    # split where consecutive poses rotate faster than this (degrees per frame; KITTI's drives reach 4.8)
    max_rotation_deg_per_frame: float = 8.0
    # keyframe steps on each side of a step for its local medians (the steadiness test looks 10x as far)
    window: int = 5
    # a jump is measured against at least this fraction of the longer-view median step (so that the jitter
    # of a vehicle at a stand-still is no jump)
    min_speed_fraction: float = 0.25

    def validate(self, where: str) -> None:
        require(self.stamp_tolerance_s > 0, f"{where}.stamp_tolerance_s", "must be > 0")
        require(self.max_gap_frames >= 1, f"{where}.max_gap_frames", "must be >= 1")
        require(self.jump_factor > 1, f"{where}.jump_factor", "must be > 1")
        require(self.scale_ratio > 1, f"{where}.scale_ratio", "must be > 1")
        require(self.max_rotation_deg_per_frame > 0, f"{where}.max_rotation_deg_per_frame", "must be > 0")
        require(self.window >= 2, f"{where}.window", "must be >= 2")
        require(0 <= self.min_speed_fraction < 1, f"{where}.min_speed_fraction", "must be in [0, 1)")


@dataclass
class QualityParams:
    """The quality gate: which imported sequences are kept."""

    # segments shorter than this (frames) are dropped; 21 = PPnet's window (20 inputs + the target)
    min_segment_frames: int = 21
    # a sequence is kept only if its kept segments cover at least this fraction of its frames
    min_coverage: float = 0.5
    # ... and (where the dataset has poses/NN.txt) its per-segment 7-DoF t_err is at most this (%)
    max_t_err_pct: float | None = None
    # ... and at most this fraction of its timestamps matched no frame
    max_unmatched_fraction: float = 0.05
    # manual exclusions: "NN" (any source) or "<source>/NN"
    exclude: list[str] = field(default_factory=list)
    # a listed sequence without a trajectory file: an error (false) or a reported drop (true)
    allow_missing: bool = False
    # the stage fails when fewer sequences than this survive the gate
    min_kept_sequences: int = 1
    # segment lengths (m of ground-truth path) and start-frame step of the report's t_err / r_err
    metrics_segment_lengths: list[float] = field(
        default_factory=lambda: [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0])
    metrics_step_size: int = 10

    def validate(self, where: str) -> None:
        require(self.min_segment_frames >= 2, f"{where}.min_segment_frames", "must be >= 2")
        require(0 <= self.min_coverage <= 1, f"{where}.min_coverage", "must be in [0, 1]")
        require(self.max_t_err_pct is None or self.max_t_err_pct > 0, f"{where}.max_t_err_pct",
                "must be > 0 (or null: no limit)")
        require(0 <= self.max_unmatched_fraction <= 1, f"{where}.max_unmatched_fraction", "must be in [0, 1]")
        require(self.min_kept_sequences >= 0, f"{where}.min_kept_sequences", "must be >= 0")
        require(len(self.metrics_segment_lengths) > 0 and all(x > 0 for x in self.metrics_segment_lengths),
                f"{where}.metrics_segment_lengths", "must be a non-empty list of positive lengths")
        require(self.metrics_step_size >= 1, f"{where}.metrics_step_size", "must be >= 1")
        for e in self.exclude:
            require(bool(e) and e.count("/") <= 1 and all(e.split("/")), f"{where}.exclude",
                    f"entries are 'NN' or 'source/NN', got {e!r}")


@dataclass
class TrajectoriesParams:
    """The whole ``trajectories:`` section (``import`` is a Python keyword, hence ``import_``)."""

    out: str
    sources: dict[str, SourceParams]
    import_: ImportParams
    quality: QualityParams
    orbslam3: Orbslam3Params = field(default_factory=Orbslam3Params)

    def source(self, name: str) -> SourceParams:
        if name not in self.sources:
            raise ParamsError(f"trajectories.sources: no source named {name!r} "
                              f"(known: {', '.join(sorted(self.sources))})", "params.yaml")
        return self.sources[name]

    def as_dict(self) -> dict[str, Any]:
        from motionhint.config import to_dict

        return {"out": self.out, "sources": to_dict(self.sources), "import": to_dict(self.import_),
                "quality": to_dict(self.quality), "orbslam3": to_dict(self.orbslam3)}


def trajectories_params(section: Any, where: str = "trajectories") -> TrajectoriesParams:
    """Build :class:`TrajectoriesParams` from the params section (strict: unknown keys are errors)."""
    if not isinstance(section, dict):
        raise ParamsError(f"{where}: expected a mapping, got {section!r}", "params.yaml")
    known = {"out", "sources", "import", "quality", "orbslam3"}
    unknown = sorted(set(section) - known)
    if unknown:
        raise ParamsError(f"{where}: unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} "
                          f"(known: {', '.join(sorted(known))})", "params.yaml")
    out = section.get("out")
    if not isinstance(out, str) or not out:
        raise ParamsError(f"{where}.out: expected a folder name, got {out!r}", "params.yaml")
    sources = section.get("sources")
    if not isinstance(sources, dict) or not sources:
        raise ParamsError(f"{where}.sources: expected a non-empty mapping of named sources", "params.yaml")
    built = {}
    for name, value in sources.items():
        if not isinstance(name, str) or not name or "/" in name:
            raise ParamsError(f"{where}.sources: bad source name {name!r}", "params.yaml")
        # ``run`` is built on its own so that its messages name the key at fault (a Union hides them)
        run = value.get("run") if isinstance(value, dict) else None
        rest = {k: v for k, v in value.items() if k != "run"} if isinstance(value, dict) else value
        built[name] = from_dict(SourceParams, rest, f"{where}.sources.{name}")
        if run is not None:
            built[name].run = from_dict(RunParams, run, f"{where}.sources.{name}.run")
    return TrajectoriesParams(
        out=out, sources=built,
        import_=from_dict(ImportParams, section.get("import"), f"{where}.import"),
        quality=from_dict(QualityParams, section.get("quality"), f"{where}.quality"),
        orbslam3=from_dict(Orbslam3Params, section.get("orbslam3"), f"{where}.orbslam3"))
