"""The SLAM engine (motionhint.slam): the DBoW2 vocabulary, and real ORB-SLAM3 on rendered frames.

The ORB-SLAM3 tests run the real system (the ``pyorbslam3`` wheel, installed by ``make setup``); they skip,
saying so, only where the package is absent. Frames come from the project's renderer.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from motionhint.errors import FormatError, MotionHintError
from motionhint.slam import vocabulary as V
from motionhint.slam.params import Orbslam3Params, OrbParams, VocabularyBuildParams

try:
    import pyorbslam3  # noqa: F401
    HAVE_ORBSLAM3 = True
except ImportError:
    HAVE_ORBSLAM3 = False
needs_orbslam3 = pytest.mark.skipif(not HAVE_ORBSLAM3, reason='pyorbslam3 not installed (pip install ".[orbslam3]")')


def random_descriptors(n: int, seed: int, centres: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Clustered random descriptors: centres plus a few flipped bits each; ``image ids`` 0..n/50."""
    rng = np.random.default_rng(seed)
    C = rng.integers(0, 256, size=(centres, 32), dtype=np.uint8)
    D = C[rng.integers(0, centres, size=n)].copy()
    bits = np.unpackbits(D, axis=1)
    flip = rng.random(bits.shape) < 0.05
    D = np.packbits(bits ^ flip, axis=1)
    return D, np.arange(n) // 50


# ----------------------------------------------------------------------------------------------------------
# the vocabulary (pure numerics and the text format)
# ----------------------------------------------------------------------------------------------------------

def test_vocabulary_tree_is_a_k_ary_tree_of_majority_centres_with_idf_words() -> None:
    D, ids = random_descriptors(3000, 0)
    voc = V.build_vocabulary(D, ids, k=5, L=3, seed=1)
    depth = voc.depth()
    assert depth.max() <= 3 and (voc.parent[1:] < np.arange(1, voc.n_nodes)).all()
    order, start = voc.children()
    assert (np.diff(start) <= 5).all()
    # every internal node below the root is the bitwise majority of the training descriptors it holds? The
    # leaf a descriptor descends to is its nearest word among the siblings at every level: check the last one
    leaf = voc.transform(D)
    assert voc.is_leaf[leaf].all()
    P = D.view(np.uint64)
    Dn = voc.descriptor.view(np.uint64)
    for i in range(0, 3000, 97):
        sib = order[start[voc.parent[leaf[i]]]:start[voc.parent[leaf[i]] + 1]]
        d = V.hamming(P[i][None], Dn[sib])
        assert d.min() == V.hamming(P[i], Dn[leaf[i]])
    # idf: log(N / N_i) at the words, 0 at internal nodes
    n_docs = len(np.unique(ids))
    w = voc.weight
    assert (w[~voc.is_leaf] == 0).all()
    word = leaf[0]
    n_i = len(np.unique(ids[leaf == word]))
    assert w[word] == pytest.approx(np.log(n_docs / n_i))


def test_vocabulary_is_deterministic_given_the_seed() -> None:
    D, ids = random_descriptors(2000, 3)
    a = V.build_vocabulary(D, ids, k=4, L=4, seed=7)
    b = V.build_vocabulary(D, ids, k=4, L=4, seed=7)
    c = V.build_vocabulary(D, ids, k=4, L=4, seed=8)
    assert V.to_text(a) == V.to_text(b)
    assert V.to_text(a) != V.to_text(c)


def test_vocabulary_text_round_trip_and_format() -> None:
    D, ids = random_descriptors(1500, 5)
    voc = V.build_vocabulary(D, ids, k=6, L=3, seed=0)
    text = V.to_text(voc)
    assert not text.endswith("\n")                       # ORB-SLAM's loader would read an empty last node
    lines = text.split("\n")
    assert lines[0] == "6 3 0 0" and len(lines) == voc.n_nodes
    fields = lines[1].split()
    assert len(fields) == 35 and fields[0] == "0" and fields[1] in ("0", "1")
    back = V.from_text(text)
    assert np.array_equal(back.parent, voc.parent) and np.array_equal(back.is_leaf, voc.is_leaf)
    assert np.array_equal(back.descriptor, voc.descriptor) and np.array_equal(back.weight, voc.weight)
    assert V.to_text(back) == text


def test_vocabulary_reader_names_the_bad_line(tmp_path: Path) -> None:
    from motionhint.slam.vocabulary_io import read_vocabulary

    D, ids = random_descriptors(500, 6)
    text = V.to_text(V.build_vocabulary(D, ids, k=4, L=2, seed=0))
    p = tmp_path / "voc.txt"
    p.write_text(text + "\n")
    with pytest.raises(FormatError, match=r"voc.txt:%d: .*empty line" % (text.count("\n") + 2)):
        read_vocabulary(p)
    lines = text.split("\n")
    lines[3] = "99999 " + lines[3].split(" ", 1)[1]
    p.write_text("\n".join(lines))
    with pytest.raises(FormatError, match=r"voc.txt:4: parent 99999 is not an earlier node"):
        read_vocabulary(p)
    p.write_text("10 6 0\n" + "\n".join(lines[1:]))
    with pytest.raises(FormatError, match=r"voc.txt:1: header"):
        read_vocabulary(p)


def test_vocabulary_build_refuses_test_sequences() -> None:
    from motionhint.config import from_dict
    from motionhint.errors import ParamsError

    with pytest.raises(ParamsError, match=r"build.sequences: must not list test sequences \(09\)"):
        from_dict(VocabularyBuildParams, {"sequences": ["00", "09"]}, "trajectories.orbslam3.build")


def test_extractor_settings_are_kittis_at_kittis_size_and_scaled_below() -> None:
    from motionhint.slam.orbslam3 import extractor_settings

    kitti = extractor_settings(OrbParams(), 376, 1241)
    assert kitti == {"n_features": 2000, "scale_factor": 1.2, "n_levels": 8, "ini_th_fast": 20, "min_th_fast": 7}
    small = extractor_settings(OrbParams(), 192, 640)
    assert small["n_features"] == 2000
    assert small["n_levels"] == 5 and 192 / 1.2 ** 4 >= 80 > 192 / 1.2 ** 5
    fewer = extractor_settings(OrbParams(feature_exponent=0.5), 192, 640)
    assert fewer["n_features"] == round(2000 * np.sqrt(192 * 640 / (1241 * 376))) == 1026


def test_slam_clock_gives_orbslam3s_three_seconds_in_the_frames_asked() -> None:
    from motionhint.slam.orbslam3 import slam_clock

    times = 5.0 + 0.1 * np.arange(50)
    assert np.array_equal(slam_clock(times, None), times)
    fast = slam_clock(times, 10)                    # 10 steps of 0.1 s must take 3 s: a clock 3x as fast
    assert fast[0] == times[0] and np.allclose(np.diff(fast), 0.3)
    assert fast[10] - fast[0] == pytest.approx(3.0)
    slow = slam_clock(times, 60)                    # longer than ORB-SLAM3's own 30 frames
    assert np.allclose(np.diff(slow), 0.05)
    with pytest.raises(MotionHintError, match=r"relocalisation_frames=3: .*\(use >= 4\)"):
        slam_clock(times, 3)                        # a 1 s step: an inertial ORB-SLAM3 would see a gap
    with pytest.raises(MotionHintError, match="do not increase"):
        slam_clock(np.zeros(5), 10)
    with pytest.raises(Exception, match="relocalisation_frames"):
        Orbslam3Params(relocalisation_frames=0).validate("trajectories.orbslam3")
    with pytest.raises(Exception, match="pace"):
        Orbslam3Params(pace=0.0).validate("trajectories.orbslam3")


def test_missing_pyorbslam3_says_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    from motionhint.slam.orbslam3 import require_pyorbslam3

    monkeypatch.setitem(sys.modules, "pyorbslam3", None)      # what `import` sees where it is not installed
    with pytest.raises(MotionHintError, match=r'pip install "\.\[orbslam3\]"'):
        require_pyorbslam3()


# ----------------------------------------------------------------------------------------------------------
# real ORB-SLAM3 on rendered frames
# ----------------------------------------------------------------------------------------------------------

FRAMES = 60


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Sequence 00 (urban) at 192x640, 60 frames, and a vocabulary built from its ORB descriptors."""
    from motionhint.synthetic.benchmark import render_benchmark
    from motionhint.synthetic.params import synthesize_params

    root = tmp_path_factory.mktemp("slam") / "synthetic"
    p = synthesize_params({"out": str(root), "sequences": 1, "height": 192, "width": 640, "frames": FRAMES,
                           "min_length_m": {}, "depth": False})
    render_benchmark(p, seed=0, out=root)
    return root


@pytest.fixture(scope="module")
def vocabulary(rendered: Path) -> Path:
    from motionhint.slam.vocabulary_io import build_from_dataset

    p = Orbslam3Params(vocabulary_dir=str(rendered.parent / "voc"),
                       build=VocabularyBuildParams(dataset=str(rendered), sequences=["00"], frame_step=2))
    info = build_from_dataset(p, log=lambda s: None)
    assert info["built"] and info["descriptors"] > 10000
    return Path(info["vocabulary"])


@pytest.mark.slow
@needs_orbslam3
def test_built_vocabulary_loads_in_orbslam3_which_initialises_and_tracks(rendered: Path, vocabulary: Path,
                                                                          tmp_path: Path) -> None:
    import json

    from motionhint.slam.orbslam3 import run_sequence

    info = run_sequence(rendered / "sequences" / "00", tmp_path / "00", vocabulary, OrbParams(), progress=False,
                        log=lambda s: None)
    assert info["maps"] >= 1 and info["frames_per_state"].get("OK", 0) >= FRAMES // 2, info["frames_per_state"]
    assert info["keyframes"] >= 5
    assert json.loads((tmp_path / "00" / "run.json").read_text())["vocabulary_sha256"] == info["vocabulary_sha256"]
    # the vocabulary ORB-SLAM3 read is the one written: its header as the loader expects
    assert vocabulary.read_text().split("\n", 1)[0] == "10 6 0 0"


def _rss_mb() -> float:
    return int(Path("/proc/self/status").read_text().split("VmRSS:")[1].split()[0]) / 1024


@pytest.mark.slow
@needs_orbslam3
def test_isolated_runs_give_orbslam3s_memory_back_and_raise_the_childs_errors(rendered: Path, vocabulary: Path,
                                                                             tmp_path: Path) -> None:
    """An ORB-SLAM3 instance keeps ~235 MB after shutdown() (measured at 192x640): the pipeline runs each
    sequence in a child process, so the stage's memory does not grow with the number of sequences."""
    from motionhint.slam.orbslam3 import run_sequence_isolated

    lines: list[str] = []
    before = _rss_mb()
    runs = [run_sequence_isolated(rendered / "sequences" / "00", tmp_path / f"run{i}", vocabulary, OrbParams(),
                                  progress=False, label=f"00/{i}", log=lines.append) for i in range(3)]
    assert _rss_mb() - before < 40, _rss_mb() - before     # in one process: ~30 MB a run here
    assert all(r["frames"] == FRAMES and r["maps"] >= 1 for r in runs)
    assert [ln.split(":")[0] for ln in lines] == ["00/0", "00/1", "00/2"] and "frames with a pose" in lines[0]
    with pytest.raises(MotionHintError, match="ORB vocabulary not found") as err:
        run_sequence_isolated(rendered / "sequences" / "00", tmp_path / "x", tmp_path / "none.txt", OrbParams(),
                              progress=False)
    assert "none.txt" in str(err.value)


@pytest.mark.slow
@needs_orbslam3
def test_isolated_run_reports_a_killed_child_and_stops_its_child_when_the_caller_stops(
        rendered: Path, vocabulary: Path, tmp_path: Path) -> None:
    """A child that dies (a crash in ORB-SLAM3's C++, the OOM killer: here SIGKILL) is an error naming the
    sequence; an exception in the caller (a stage's SIGTERM, Ctrl-C) terminates the child at once."""
    import multiprocessing
    import os
    import signal
    import threading
    import time

    from motionhint.slam.orbslam3 import run_sequence_isolated

    seq = rendered / "sequences" / "00"

    def kill_child_soon() -> None:
        for _ in range(200):
            time.sleep(0.05)
            kids = multiprocessing.active_children()
            if kids:
                time.sleep(1.0)
                os.kill(kids[0].pid, signal.SIGKILL)
                return

    killer = threading.Thread(target=kill_child_soon)
    killer.start()
    with pytest.raises(MotionHintError, match=r"ended without a result \(killed by signal 9") as err:
        run_sequence_isolated(seq, tmp_path / "killed", vocabulary, OrbParams(), progress=False, pace=1.0)
    killer.join()
    assert str(seq) in str(err.value)

    class Stop(Exception):
        pass

    def stop(signum: int, frame: object) -> None:
        raise Stop()

    previous = signal.signal(signal.SIGUSR1, stop)
    timer = threading.Timer(2.0, os.kill, (os.getpid(), signal.SIGUSR1))
    t0 = time.perf_counter()
    try:
        timer.start()
        with pytest.raises(Stop):          # at half the camera's rate, the 60 frames would take 12 s
            run_sequence_isolated(seq, tmp_path / "stopped", vocabulary, OrbParams(), progress=False, pace=0.5)
    finally:
        timer.cancel()
        signal.signal(signal.SIGUSR1, previous)
    assert multiprocessing.active_children() == []
    assert time.perf_counter() - t0 < 7.0
    assert not (tmp_path / "stopped" / "run.json").exists()


@pytest.mark.slow
@needs_orbslam3
def test_engine_files_import_through_the_importer_as_a_users(rendered: Path, vocabulary: Path,
                                                              tmp_path: Path) -> None:
    from motionhint.importer.files import import_file, import_source, sequence_times
    from motionhint.importer.params import trajectories_params
    from motionhint.importer.params import ImportParams

    section = {"out": str(tmp_path / "traj"),
               "sources": {"real": {"path": str(vocabulary.parent), "pattern": "{seq}/KeyFrameTrajectory.txt",
                                    "format": "tum",
                                    "dataset": str(rendered), "sequences": ["00"], "run": {"engine": "orbslam3"}}},
               "quality": {"min_coverage": 0.3, "max_t_err_pct": None, "metrics_segment_lengths": [2, 5, 10],
                           "metrics_step_size": 2},
               # ORB-SLAM3 on a faster clock, fed at 5x the camera's rate
               "orbslam3": {"progress": False, "relocalisation_frames": 10, "pace": 5.0}}
    tp = trajectories_params(section)
    report = import_source(tp, "real", log=lambda s: None)
    raw = tmp_path / "traj" / "real" / "raw" / "00"
    for name in ("KeyFrameTrajectory.txt", "CameraTrajectory.txt", "run.json", "settings.yaml"):
        assert (raw / name).is_file(), name
    e = report["sequences"]["00"]
    assert e["produced_by"]["engine"] == "orbslam3" and e["produced_by"]["maps"] >= 1
    import json

    run = json.loads((raw / "run.json").read_text())
    step = float(np.median(np.diff(np.loadtxt(rendered / "sequences" / "00" / "times.txt"))))
    assert run["relocalisation_frames"] == 10 and run["slam_clock_scale"] == pytest.approx(3.0 / (10 * step))
    assert run["pace"] == 5.0 and run["seconds"] >= (FRAMES - 1) * step / 5.0
    assert report["totals"]["frames"] == FRAMES and report["totals"]["frames_tracked"] >= FRAMES // 2
    # the kept file is exactly what importing the engine's KeyFrameTrajectory.txt as a user's file gives
    times, tpath = sequence_times(rendered, "00")
    copy = tmp_path / "user" / "KeyFrameTrajectory.txt"
    copy.parent.mkdir()
    shutil.copyfile(raw / "KeyFrameTrajectory.txt", copy)
    fi = import_file(copy, "tum", times, ImportParams(**section.get("import", {})),
                     tp.quality.min_segment_frames, tpath)
    assert fi.report["segments"] == e["segments"] and fi.report["keyframes"] == e["keyframes"]
    if e["kept"]:
        from motionhint.trajectory import read_trajectory

        kept = read_trajectory(tmp_path / "traj" / "real" / "00.txt", "kitti-indexed")
        assert np.array_equal(kept.frames, fi.result.frames) and np.allclose(kept.poses, fi.result.poses)


def _kitti_calib_lines(K: np.ndarray) -> str:
    out = []
    for i, tx in enumerate((0.0, -386.1448, 0.0, 0.0)):
        P = np.hstack([K, np.array([[tx], [0.0], [0.0]])])
        out.append(f"P{i}: " + " ".join(f"{v:.12e}" for v in P.ravel()))
    out.append("Tr: " + " ".join(f"{v:.12e}" for v in np.hstack([np.eye(3), np.zeros((3, 1))]).ravel()))
    return "\n".join(out) + "\n"


@pytest.mark.slow
@needs_orbslam3
def test_engine_runs_on_a_kitti_layout_sequence_at_1241x376(rendered: Path, vocabulary: Path,
                                                             tmp_path: Path) -> None:
    """KITTI's layout and size: image_2/NNNNNN.png at 1241x376, calib.txt (P0..P3, Tr), times.txt."""
    import cv2

    from motionhint.kitti import KittiSequence
    from motionhint.slam.orbslam3 import run_sequence

    from motionhint.synthetic.benchmark import render_benchmark
    from motionhint.synthetic.params import synthesize_params

    # rendered at 384x1248 and shrunk to KITTI's 376x1241 (an enlarged smaller frame is too blurred for FAST)
    big = tmp_path / "big"
    render_benchmark(synthesize_params({"out": str(big), "sequences": 1, "height": 384, "width": 1248,
                                        "frames": 40, "min_length_m": {}, "depth": False}), seed=0, out=big)
    src = KittiSequence(big / "sequences" / "00")
    seq = tmp_path / "sequences" / "00"
    (seq / "image_2").mkdir(parents=True)
    for i in range(40):
        img = cv2.imread(str(src.image_path(i)), cv2.IMREAD_COLOR)
        cv2.imwrite(str(seq / "image_2" / f"{i:06d}.png"), cv2.resize(img, (1241, 376), interpolation=cv2.INTER_AREA))
    K = src.intrinsics(376, 1241)
    (seq / "calib.txt").write_text(_kitti_calib_lines(K))
    (seq / "times.txt").write_text("".join(f"{t:.6e}\n" for t in src.times[:40]))
    info = run_sequence(seq, tmp_path / "out", vocabulary, OrbParams(), progress=False, log=lambda s: None)
    assert info["image_size"] == [376, 1241]
    assert info["extractor"]["n_features"] == 2000 and info["extractor"]["n_levels"] == 8
    assert info["camera"]["fx"] == pytest.approx(K[0, 0]) and info["camera"]["cx"] == pytest.approx(K[0, 2])
    # ORB-SLAM3 initialised on KITTI's frame size and camera and kept a map. How long it then tracks varies from
    # run to run (its mapping threads: of these 40 frames one run lost track after 5, the others tracked 20 or
    # more), so the tracked share is measured in docs/performance.md, not asserted here
    assert info["frames_per_state"].get("OK", 0) >= 2 and info["maps"] >= 1, info["frames_per_state"]
    assert info["keyframes"] >= 2, info


def test_orb_vocabulary_stage_builds_nothing_where_no_sequence_is_listed(tmp_path: Path) -> None:
    import json

    from motionhint.slam.vocabulary_io import build_from_dataset

    p = Orbslam3Params(vocabulary_dir=str(tmp_path / "voc"), build=VocabularyBuildParams(sequences=[]))
    info = build_from_dataset(p, log=lambda s: None)
    assert not info["built"] and "nothing to build" in info["reason"]
    assert json.loads((tmp_path / "voc" / "vocabulary.json").read_text())["built"] is False
    assert not (tmp_path / "voc" / "ORBvoc.txt").exists()


def _tiny_sequence(seq: Path) -> Path:
    """A KITTI-layout sequence of two black 64x64 frames."""
    import cv2

    from motionhint.kitti import write_calib, write_times

    (seq / "image_2").mkdir(parents=True)
    for i in range(2):
        cv2.imwrite(str(seq / "image_2" / f"{i:06d}.png"), np.zeros((64, 64, 3), dtype=np.uint8))
    write_times(seq / "times.txt", [0.0, 0.1])
    write_calib(seq / "calib.txt", {k: np.hstack([np.eye(3), np.zeros((3, 1))]) for k in ("P0", "P1", "P2", "P3", "Tr")})
    return seq


@needs_orbslam3
def test_engine_without_a_vocabulary_stops_naming_the_file(tmp_path: Path) -> None:
    from motionhint.slam.orbslam3 import resolve_vocabulary, run_sequence

    with pytest.raises(MotionHintError, match=r"ORB vocabulary not found.*orb_vocabulary"):
        run_sequence(_tiny_sequence(tmp_path / "00"), tmp_path / "o", tmp_path / "none.txt", OrbParams(),
                     progress=False)
    with pytest.raises(MotionHintError, match=r"vocabulary.json: no vocabulary.json: the source's path must be"):
        resolve_vocabulary(tmp_path, Orbslam3Params())


def test_smoke_frames_give_a_tiny_vocabulary(tmp_path: Path) -> None:
    """The smoke profile's orb_vocabulary: 32x96 frames (enlarged for ORB's patches), k=4, L=2."""
    from motionhint.slam.orbslam3 import resolve_vocabulary
    from motionhint.slam.vocabulary_io import build_from_dataset, read_vocabulary
    from motionhint.synthetic.benchmark import render_benchmark
    from motionhint.synthetic.params import synthesize_params

    root = tmp_path / "synthetic"
    render_benchmark(synthesize_params({"out": str(root), "sequences": 1, "height": 32, "width": 96, "frames": 30,
                                        "min_length_m": {}, "depth": False}), seed=0, out=root)
    p = Orbslam3Params(vocabulary_dir=str(tmp_path / "voc"),
                       build=VocabularyBuildParams(dataset=str(root), sequences=["00"], frame_step=10, k=4, L=2))
    info = build_from_dataset(p, log=lambda s: None)
    assert info["built"] and info["images"] == 3
    voc = read_vocabulary(tmp_path / "voc" / "ORBvoc.txt")
    assert (voc.k, voc.L) == (4, 2) and voc.n_words == info["words"] > 4
    assert resolve_vocabulary(tmp_path / "voc", p) == tmp_path / "voc" / "ORBvoc.txt"


def test_keyframes_of_every_saved_map_in_frame_order_the_latest_save_winning() -> None:
    from motionhint.slam.orbslam3 import assemble_keyframes

    times = np.arange(10) * 0.1
    pose = lambda x: np.diag([1.0, 1.0, 1.0, 1.0]) + np.pad(np.array([[0, 0, 0, x]]), ((0, 3), (0, 0)))  # noqa: E731
    first = [(0.2, pose(1)), (0.3, pose(2))]                     # map 0, saved when tracking was lost
    again = [(0.3, pose(5)), (0.4, pose(6))]                     # map 0 after a relocalisation
    second = [(0.7, pose(0)), (0.9, pose(3))]                    # map 1
    out = assemble_keyframes([first, again, second], times)
    assert [(f, s) for f, s, _ in out] == [(2, 0), (3, 1), (4, 1), (7, 2), (9, 2)]
    assert out[1][2][0, 3] == 5
    with pytest.raises(MotionHintError, match=r"0.250000 s, which is no frame time"):
        assemble_keyframes([[(0.25, pose(1))]], times)


def test_a_source_with_the_engine_stops_without_pyorbslam3_and_writes_nothing(tmp_path: Path,
                                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    from motionhint.importer.files import import_source
    from motionhint.importer.params import trajectories_params
    from motionhint.kitti import write_calib, write_times

    _tiny_sequence(tmp_path / "ds" / "sequences" / "00")
    section = {"out": str(tmp_path / "traj"),
               "sources": {"real": {"path": str(tmp_path / "voc"), "pattern": "{seq}/KeyFrameTrajectory.txt",
                                    "format": "tum", "dataset": str(tmp_path / "ds"), "sequences": ["00"],
                                    "run": {"engine": "orbslam3"}}}}
    monkeypatch.setitem(sys.modules, "pyorbslam3", None)      # what `import` sees where it is not installed
    with pytest.raises(MotionHintError, match=r'orbslam3 engine needs the pyorbslam3 package.*pip install "\.\[orbslam3\]"'):
        import_source(trajectories_params(section), "real", log=lambda s: None)
    assert not (tmp_path / "traj").exists() or not any((tmp_path / "traj").iterdir())
