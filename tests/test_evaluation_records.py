"""motionhint.evaluation.records (pure) and motionhint.evaluation.files: the evaluate stage's record, CSV text and
depth archives, apart from the stage (its outputs: tests/test_evaluation.py)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from motionhint.errors import FormatError, MotionHintError
from motionhint.evaluation.files import evaluate_depth, load_depth_npz
from motionhint.evaluation.params import DepthParams
from motionhint.evaluation.records import csv_text, depth_summary, segment_errors_csv, sequence_line


def test_csv_text_formats_floats_and_keeps_the_rest():
    assert csv_text([["gt", 3, 1.0, -0.1234567], ["x", True, 2.5e-7, "a"]], ["s", "f", "x", "z"]) == \
        "s,f,x,z\ngt,3,1.000000,-0.123457\nx,True,0.000000,a\n"
    per_seq = {"09": {"per_length": {"100": {"t_err_pct": 1.5, "r_err_deg_per_100m": 0.25, "n_segments": 4},
                                     "200": {"t_err_pct": None, "r_err_deg_per_100m": None, "n_segments": 0}}}}
    assert segment_errors_csv(per_seq) == ("length,t_err_pct,r_err_deg_per_100m,n_segments,sequence\n"
                                           "100,1.500000,0.250000,4,09\n")


def test_depth_summary_skips_frames_without_ground_truth_and_names_a_bad_frame():
    cfg = DepthParams()
    gt = np.full((4, 6), 10.0)
    pred = np.full((2, 3), 5.0, np.float16)
    s = depth_summary([(0, pred, gt), (1, pred, None)], cfg)
    assert s["n_images"] == 1 and s["abs_rel"] == pytest.approx(0.0, abs=1e-6)     # median scaling: exact
    assert depth_summary([(1, pred, None)], cfg) is None
    bad = np.full((2, 3), np.inf, np.float16)
    with pytest.raises(MotionHintError, match=r"^frame 7: depth: the predicted depth is not finite$"):
        depth_summary([(7, bad, gt)], cfg)


def test_depth_archives_are_checked_by_name(tmp_path):
    seq = SimpleNamespace(num_frames=5, load_depth=lambda f: np.full((4, 6), 10.0))
    path = tmp_path / "09.npz"
    np.savez(path, depth=np.full((2, 2, 3), np.inf, np.float16), frames=np.array([0, 3]))
    with pytest.raises(FormatError, match=r"09\.npz: frame 0: depth: the predicted depth is not finite"):
        evaluate_depth(path, seq, DepthParams())
    np.savez(path, depth=np.ones((2, 2, 3), np.float16), frames=np.array([3, 3]))
    with pytest.raises(FormatError, match="lists a frame more than once"):
        load_depth_npz(path)
    np.savez(path, depth=np.ones((2, 3), np.float16), frames=np.array([3]))
    with pytest.raises(FormatError, match=r"'depth' must be \[N, H, W\], got shape \[2, 3\]"):
        load_depth_npz(path)


def test_sequence_line():
    s = {"t_err_pct": 1.0, "r_err_deg_per_100m": None, "ate_m": 2.0, "rpe_m": 0.1, "rpe_deg": 0.2,
         "n_segments": 3, "n_frames": 10, "n_frames_gt": 12, "depth": {"abs_rel": 0.12345}}
    assert sequence_line("row", "09", s) == ("row 09: t_err 1.000 %  r_err n/a deg/100m  ATE 2.000 m  "
                                             "RPE 0.100 m / 0.200 deg  (3 segments, 10 of 12 frames)  "
                                             "depth abs_rel 0.1235")
