"""Running a SLAM system over a dataset's frames (ORB-SLAM3 through the ``pyorbslam3`` bindings).

* :mod:`motionhint.slam.vocabulary`: DBoW2 vocabularies of ORB descriptors (pure numerics and the text format);
* :mod:`motionhint.slam.orbslam3`: the engine (settings from the dataset's calibration, one run per sequence,
  the files ORB-SLAM users know).

Running a SLAM is not importing one: :mod:`motionhint.importer.files` reads what the engine wrote exactly as it
reads a user's files.
"""

from __future__ import annotations



from pathlib import Path
from typing import Any, Callable

__all__ = ["run_engine", "ENGINE_OUTPUT"]

ENGINE_OUTPUT = "KeyFrameTrajectory.txt"      # what the importer reads from an engine's folder (tum)


def run_engine(engine: str, orbslam3: Any, dataset: str | Path, seq: str, out_dir: str | Path,
               vocabulary_dir: str | Path, label: str = "", log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run ``engine`` over ``<dataset>/sequences/<seq>`` into ``out_dir``; return its run.json figures.

    ``vocabulary_dir``: the orb_vocabulary stage's folder (the source's ``path``), whose ``vocabulary.json``
    names the vocabulary to load (the one it built, or ``trajectories.orbslam3.vocabulary``)."""
    from motionhint.errors import DatasetError, MotionHintError

    seq_dir = Path(dataset) / "sequences" / seq
    if not seq_dir.is_dir():
        raise DatasetError(f"sequence {seq} not found", seq_dir)
    if engine == "orbslam3":
        from motionhint.slam.orbslam3 import require_pyorbslam3, resolve_vocabulary, run_sequence_isolated

        require_pyorbslam3()                       # first: what to install, before anything else is looked at
        vocabulary = resolve_vocabulary(vocabulary_dir, orbslam3)
        return run_sequence_isolated(seq_dir, out_dir, vocabulary, orbslam3.orb, progress=orbslam3.progress,
                                     label=label, log=log, relocalisation_frames=orbslam3.relocalisation_frames,
                                     pace=orbslam3.pace)
    raise MotionHintError(f"unknown SLAM engine {engine!r}", "params.yaml")
