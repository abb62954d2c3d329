"""KITTI odometry metrics with the semantics of the kitti-odom-eval toolbox (depth metrics: :mod:`.depth`).

Pure numerics: arrays in, numbers out, no I/O (the ``motionhint evaluate`` command and
``stages/evaluate.py`` read and write the files).

Odometry (:func:`evaluate_odometry`), step by step, as the toolbox that the MotionHint and SC-Depth
authors use computes it:

1. Only frames present in both trajectories are evaluated (a prediction may miss frames, e.g. a
   13-number KITTI file with a leading frame index, or a SLAM run that lost track and stopped early).
   ``n_frames`` (evaluated) and ``n_frames_gt`` (the ground truth's) say how much was evaluated, and the
   command and the stage print :meth:`OdometryResult.coverage_note` on stderr when it is not everything.
2. Both trajectories are re-based onto the first evaluated frame ``f0``: ``P <- inv(P_f0) P`` and
   ``G <- inv(G_f0) G``, with a general 4x4 inverse as in the toolbox (KITTI's first ground-truth pose
   is not exactly orthonormal, so a rigid inverse would change the last digits).
3. Alignment of the predicted positions onto the ground truth: ``7dof`` (Umeyama with scale, evo's
   implementation through :func:`motionhint.geometry.umeyama`), ``6dof`` (without scale), ``scale``
   (least-squares scale ``sum(p g) / sum(p p)`` only) or ``none``. The similarity is applied to whole
   poses: translations are scaled, then the rigid part is applied on the left.
4. Segment errors (:func:`segment_errors`): ground-truth path distances are accumulated over all
   ground-truth frames; for every start index ``0, step, 2 step, ...`` and every length ``L`` the end is
   the first index whose distance is ``> dist[start] + L`` (strictly greater); a segment counts when
   its start and end frames are both predicted. ``E = inv(inv(P_s) P_e) (inv(G_s) G_e)``; translation
   error ``|E_t| / L``, rotation error ``arccos(clip((trace(E_R) - 1) / 2, -1, 1)) / L``. Averages over
   all segments of a sequence, in % and deg/100 m, and per length.
5. ATE: RMSE of the position differences after alignment (evo's APE on the translation part).
   RPE: mean over consecutive frame pairs ``(f, f + 1)`` of the norm of the translation and the rotation
   angle (degrees) of ``inv(G_f^-1 G_f+1) (P_f^-1 P_f+1)``.

Where this module differs from the toolbox on purpose:

* No segment at all (a trajectory shorter than every segment length): the toolbox reports 0 %; here
  ``t_err_pct`` and ``r_err_deg_per_100m`` are ``None`` (``null`` in JSON) with ``n_segments = 0``, so that
  a too-short run never looks perfect. Likewise a length without segments has ``null`` averages.
* With missing predicted frames, the toolbox re-bases only the ground-truth poses of predicted frames
  and leaves the others in the original frame, which corrupts its path distances across a gap; here the
  whole ground truth is re-based with one transform (identical results whenever the re-basing is the
  identity or no frame is missing).
* Predicted frames that the ground truth lacks are ignored (the toolbox raises a KeyError).

The segment search is written here rather than taken from evo: evo's RPE picks segment ends by its own
``delta``/``delta_unit`` rules (pairs by index distance or by path length with a different end rule), has
no KITTI start-frame stride or per-length averaging, and loops in Python. :func:`segment_errors` instead
finds all ends at once with ``searchsorted`` on the cumulative distances and evaluates every segment
with batched 4x4 products.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Iterable, Literal, Sequence

import numpy as np

from motionhint.errors import MotionHintError

__all__ = [
    "ALIGN_MODES", "DEFAULT_SEGMENT_LENGTHS", "SegmentErrors", "OdometryResult", "as_pose_array", "common_frames",
    "inv_affine", "rebase", "alignment", "apply_alignment", "trajectory_distances", "segment_errors",
    "summarize_segments", "ate", "rpe", "rotation_error", "translation_error", "evaluate_odometry",
    "evaluate_pooled", "pooled_summary", "mean_of_sequences", "length_key",
]

Align = Literal["none", "scale", "6dof", "7dof"]
ALIGN_MODES: tuple[str, ...] = ("none", "scale", "6dof", "7dof")
DEFAULT_SEGMENT_LENGTHS: tuple[float, ...] = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


# --------------------------------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------------------------------

def as_pose_array(poses: Any, name: str = "poses") -> np.ndarray:
    """``[N, 4, 4]`` or ``[N, 3, 4]`` (or ``[N, 12]`` KITTI rows) -> float64 ``[N, 4, 4]``; finite values only."""
    P = np.asarray(poses, dtype=np.float64)
    if P.ndim == 2 and P.shape[1] == 12:
        P = P.reshape(-1, 3, 4)
    if P.ndim != 3 or P.shape[1:] not in ((4, 4), (3, 4)):
        raise ValueError(f"{name}: expected poses [N, 4, 4], [N, 3, 4] or [N, 12], got {list(P.shape)}")
    if P.shape[1] == 3:
        full = np.zeros((P.shape[0], 4, 4))
        full[:, :3, :] = P
        full[:, 3, 3] = 1.0
        P = full
    if not np.all(np.isfinite(P)):
        bad = int(np.argmax(~np.all(np.isfinite(P), axis=(1, 2))))
        raise MotionHintError(f"{name}: pose {bad} is not finite")
    if not np.all(P[:, 3, :] == (0.0, 0.0, 0.0, 1.0)):
        bad = int(np.argmax(np.any(P[:, 3, :] != (0.0, 0.0, 0.0, 1.0), axis=1)))
        raise MotionHintError(f"{name}: pose {bad} is not affine (its last row is not 0 0 0 1)")
    return P


def _poses_and_frames(traj: Any, name: str) -> tuple[np.ndarray, np.ndarray]:
    """A Trajectory (``.poses``, ``.frames``) or a bare pose array -> (poses [N,4,4], frames [N] int64)."""
    if hasattr(traj, "poses"):
        poses = as_pose_array(traj.poses, name)
        frames = getattr(traj, "frames", None)
    else:
        poses = as_pose_array(traj, name)
        frames = None
    if frames is None:
        frames = np.arange(len(poses), dtype=np.int64)
    else:
        frames = np.asarray(frames)
        if frames.shape != (len(poses),):
            raise ValueError(f"{name}: {len(frames)} frame indices for {len(poses)} poses")
        frames = frames.astype(np.int64)
    if len(np.unique(frames)) != len(frames):
        vals, counts = np.unique(frames, return_counts=True)
        raise MotionHintError(f"{name}: frame {int(vals[counts > 1][0])} appears more than once")
    return poses, frames


def common_frames(gt_frames: np.ndarray, pred_frames: np.ndarray) -> np.ndarray:
    """Sorted frame indices present in both."""
    return np.intersect1d(np.asarray(gt_frames), np.asarray(pred_frames))


def inv_affine(T: np.ndarray) -> np.ndarray:
    """Inverse of affine 4x4 matrices ``[..., 4, 4]`` (last row ``0 0 0 1``): ``[A^-1 | -A^-1 t]``.

    ``A`` is inverted in closed form (adjugate over determinant), so the result equals a general 4x4
    inverse (``np.linalg.inv``) to rounding, without assuming ``A`` is exactly orthonormal (a rigid
    inverse ``R^T`` would not reproduce the toolbox on files printed with 7-9 digits), and it is several
    times faster than LAPACK on stacks of small matrices.
    """
    T = np.asarray(T, dtype=np.float64)
    a, b, c = T[..., 0, 0], T[..., 0, 1], T[..., 0, 2]
    d, e, f = T[..., 1, 0], T[..., 1, 1], T[..., 1, 2]
    g, h, k = T[..., 2, 0], T[..., 2, 1], T[..., 2, 2]
    c00, c01, c02 = e * k - f * h, f * g - d * k, d * h - e * g
    det = a * c00 + b * c01 + c * c02
    if np.any(det == 0):
        raise MotionHintError("a pose has a singular rotation part")
    r = 1.0 / det
    out = np.zeros(T.shape)
    out[..., 0, 0] = c00 * r
    out[..., 0, 1] = (c * h - b * k) * r
    out[..., 0, 2] = (b * f - c * e) * r
    out[..., 1, 0] = c01 * r
    out[..., 1, 1] = (a * k - c * g) * r
    out[..., 1, 2] = (c * d - a * f) * r
    out[..., 2, 0] = c02 * r
    out[..., 2, 1] = (b * g - a * h) * r
    out[..., 2, 2] = (a * e - b * d) * r
    t = T[..., :3, 3]
    Ai = out[..., :3, :3]
    out[..., :3, 3] = -(Ai[..., :, 0] * t[..., None, 0] + Ai[..., :, 1] * t[..., None, 1]
                        + Ai[..., :, 2] * t[..., None, 2])
    out[..., 3, 3] = 1.0
    return out


def rebase(poses: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``inv(reference) @ poses`` with a general inverse (the toolbox's re-basing onto one frame)."""
    return np.linalg.inv(reference) @ poses


# --------------------------------------------------------------------------------------------------------------
# alignment
# --------------------------------------------------------------------------------------------------------------

def alignment(pred_xyz: np.ndarray, gt_xyz: np.ndarray, mode: str) -> tuple[np.ndarray, float]:
    """The alignment of predicted positions ``[N, 3]`` onto ground truth ``[N, 3]``.

    Returns ``(A, s)``: a rigid 4x4 transform ``A`` and a scale ``s``, to be applied by
    :func:`apply_alignment` (``P <- A @ [R_P | s t_P]``). Umeyama comes from evo via
    :func:`motionhint.geometry.umeyama`.
    """
    if mode not in ALIGN_MODES:
        raise ValueError(f"alignment: mode must be one of {', '.join(ALIGN_MODES)}, got {mode!r}")
    pred_xyz = np.asarray(pred_xyz, dtype=np.float64)
    gt_xyz = np.asarray(gt_xyz, dtype=np.float64)
    A = np.eye(4)
    if mode == "none":
        return A, 1.0
    if mode == "scale":
        den = float(np.sum(pred_xyz ** 2))
        if den == 0.0:
            raise MotionHintError("scale alignment: all predicted positions are zero")
        return A, float(np.sum(pred_xyz * gt_xyz)) / den
    from motionhint.geometry import umeyama

    R, t, s = umeyama(pred_xyz, gt_xyz, with_scale=(mode == "7dof"))
    A[:3, :3] = R
    A[:3, 3] = t
    return A, float(s)


def apply_alignment(poses: np.ndarray, A: np.ndarray, scale: float) -> np.ndarray:
    """Scale the translations of ``poses [N, 4, 4]``, then left-multiply by ``A`` (a copy is returned)."""
    out = np.array(poses, dtype=np.float64, copy=True)
    out[:, :3, 3] *= scale
    if not np.array_equal(A, np.eye(4)):
        out = A @ out
    return out


# --------------------------------------------------------------------------------------------------------------
# errors of single relative poses (toolbox formulas)
# --------------------------------------------------------------------------------------------------------------

def rotation_error(E: np.ndarray) -> np.ndarray:
    """``arccos(clip(0.5 (E00 + E11 + E22 - 1), -1, 1))`` of pose errors ``[..., 4, 4]`` (radians)."""
    d = 0.5 * (E[..., 0, 0] + E[..., 1, 1] + E[..., 2, 2] - 1.0)
    return np.arccos(np.clip(d, -1.0, 1.0))


def translation_error(E: np.ndarray) -> np.ndarray:
    """``|E_t|`` of pose errors ``[..., 4, 4]``."""
    return np.sqrt(E[..., 0, 3] ** 2 + E[..., 1, 3] ** 2 + E[..., 2, 3] ** 2)


# --------------------------------------------------------------------------------------------------------------
# segment errors
# --------------------------------------------------------------------------------------------------------------

def trajectory_distances(poses: np.ndarray) -> np.ndarray:
    """Cumulative path length ``[N]`` along the positions of ``poses [N, 4, 4]`` (``dist[0] = 0``)."""
    t = np.asarray(poses, dtype=np.float64)[:, :3, 3]
    d = t[:-1] - t[1:]
    steps = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2 + d[:, 2] ** 2)
    return np.concatenate([[0.0], np.cumsum(steps)])


@dataclass(frozen=True)
class SegmentErrors:
    """All evaluated segments of one sequence, ordered by start index, then by length.

    ``first`` and ``last`` index the ground-truth trajectory (frame order); ``t_err`` is the translation
    error per metre (a fraction), ``r_err`` the rotation error in radians per metre.
    """

    first: np.ndarray
    last: np.ndarray
    length: np.ndarray
    t_err: np.ndarray
    r_err: np.ndarray

    def __len__(self) -> int:
        return int(len(self.first))

    @staticmethod
    def empty() -> "SegmentErrors":
        z = np.zeros(0)
        zi = np.zeros(0, dtype=np.int64)
        return SegmentErrors(zi, zi, z, z, z)

    @staticmethod
    def concatenate(parts: Sequence["SegmentErrors"]) -> "SegmentErrors":
        if not parts:
            return SegmentErrors.empty()
        return SegmentErrors(*(np.concatenate([getattr(p, f.name) for p in parts])
                               for f in dataclasses.fields(SegmentErrors)))


def segment_errors(gt_poses: np.ndarray, pred_poses: np.ndarray, valid: np.ndarray | None = None,
                   lengths: Iterable[float] = DEFAULT_SEGMENT_LENGTHS, step_size: int = 10) -> SegmentErrors:
    """Errors of every KITTI segment (vectorised).

    ``gt_poses [N, 4, 4]`` is the whole ground truth in frame order; ``pred_poses [N, 4, 4]`` holds the
    aligned prediction at the same indices, ``valid [N]`` (default: all) marks the indices that are
    predicted (other rows of ``pred_poses`` are never read). See the module docstring for the semantics.
    """
    G = np.asarray(gt_poses, dtype=np.float64)
    P = np.asarray(pred_poses, dtype=np.float64)
    n = len(G)
    if P.shape != G.shape:
        raise ValueError(f"segment_errors: pred {list(P.shape)} and gt {list(G.shape)} differ in shape")
    valid = np.ones(n, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    lengths = np.asarray(list(lengths), dtype=np.float64)
    if step_size < 1:
        raise ValueError("segment_errors: step_size must be >= 1")
    if n == 0 or len(lengths) == 0:
        return SegmentErrors.empty()
    dist = trajectory_distances(G)
    starts = np.arange(0, n, step_size)
    # ends[i, j]: first index whose distance exceeds dist[start_i] + length_j (n if none)
    ends = np.searchsorted(dist, dist[starts][:, None] + lengths[None, :], side="right")
    first = np.broadcast_to(starts[:, None], ends.shape)
    length = np.broadcast_to(lengths[None, :], ends.shape)
    keep = ends < n
    keep[keep] &= valid[first[keep]] & valid[ends[keep]]
    first, last, length = first[keep], ends[keep], length[keep]
    if len(first) == 0:
        return SegmentErrors.empty()
    # batched inverses of the start frames, then one product chain per segment
    starts_used, which = np.unique(first, return_inverse=True)
    inv_g = inv_affine(G[starts_used])[which]
    inv_p = inv_affine(P[starts_used])[which]
    delta_gt = inv_g @ G[last]
    delta_pred = inv_p @ P[last]
    E = inv_affine(delta_pred) @ delta_gt
    return SegmentErrors(first.astype(np.int64), last.astype(np.int64), length.copy(),
                         translation_error(E) / length, rotation_error(E) / length)


def length_key(length: float) -> str:
    """JSON key of a segment length: ``100.0 -> "100"``, ``12.5 -> "12.5"``."""
    return str(int(length)) if float(length).is_integer() else repr(float(length))


def _pct(t_err_mean: float) -> float:
    return float(t_err_mean * 100)


def _deg_per_100m(r_err_mean: float) -> float:
    return float(r_err_mean / np.pi * 180 * 100)


def summarize_segments(seg: SegmentErrors, lengths: Iterable[float]) -> dict[str, Any]:
    """Averages over all segments and per length, in % and deg/100 m (``None`` where there is none)."""
    lengths = list(lengths)
    out: dict[str, Any] = {"n_segments": len(seg)}
    if len(seg):
        out["t_err_pct"] = _pct(np.mean(seg.t_err))
        out["r_err_deg_per_100m"] = _deg_per_100m(np.mean(seg.r_err))
    else:
        out["t_err_pct"] = None
        out["r_err_deg_per_100m"] = None
    per = {}
    for L in lengths:
        m = seg.length == float(L)
        k = int(np.count_nonzero(m))
        per[length_key(L)] = {
            "t_err_pct": _pct(np.mean(seg.t_err[m])) if k else None,
            "r_err_deg_per_100m": _deg_per_100m(np.mean(seg.r_err[m])) if k else None,
            "n_segments": k,
        }
    out["per_length"] = per
    return out


# --------------------------------------------------------------------------------------------------------------
# ATE and RPE
# --------------------------------------------------------------------------------------------------------------

def ate(gt_poses: np.ndarray, pred_poses: np.ndarray) -> float:
    """RMSE of the position errors (evo's APE, translation part) of two aligned ``[N, 4, 4]`` arrays."""
    from evo.core import metrics
    from evo.core.trajectory import PosePath3D

    G = np.asarray(gt_poses, dtype=np.float64)
    P = np.asarray(pred_poses, dtype=np.float64)
    if G.shape != P.shape or len(G) == 0:
        raise ValueError(f"ate: expected two equal non-empty pose arrays, got {list(G.shape)}, {list(P.shape)}")
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((PosePath3D(poses_se3=list(G)), PosePath3D(poses_se3=list(P))))
    return float(ape.get_statistic(metrics.StatisticsType.rmse))


def rpe(gt_poses: np.ndarray, pred_poses: np.ndarray, frames: np.ndarray | None = None) -> tuple[float, float, int]:
    """Mean relative translation (m) and rotation (deg) errors over consecutive frames, and the pair count.

    A pair is two entries whose ``frames`` differ by exactly one (default: all neighbours). The error of
    a pair is ``inv(inv(G_f) G_f+1) (inv(P_f) P_f+1)``. Not evo's RPE: evo pairs neighbours by array index
    (across gaps) and measures angles differently; the toolbox pairs frame numbers, as here. Returns
    ``(nan, nan, 0)`` when there is no pair.
    """
    G = np.asarray(gt_poses, dtype=np.float64)
    P = np.asarray(pred_poses, dtype=np.float64)
    frames = np.arange(len(G)) if frames is None else np.asarray(frames)
    i = np.nonzero(np.diff(frames) == 1)[0]
    if len(i) == 0:
        return float("nan"), float("nan"), 0
    gt_rel = inv_affine(G[i]) @ G[i + 1]
    pred_rel = inv_affine(P[i]) @ P[i + 1]
    E = inv_affine(gt_rel) @ pred_rel
    return float(np.mean(translation_error(E))), float(np.mean(rotation_error(E)) * 180 / np.pi), int(len(i))


# --------------------------------------------------------------------------------------------------------------
# one sequence
# --------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class OdometryResult:
    """Metrics of one sequence, and the aligned poses they were computed from."""

    align: str
    scale: float                    # alignment scale (1 for none / 6dof)
    lengths: tuple[float, ...]
    frames: np.ndarray              # [M] evaluated frames (present in both)
    gt: np.ndarray                  # [M, 4, 4] re-based ground truth at those frames
    pred: np.ndarray                # [M, 4, 4] re-based, aligned prediction at those frames
    segments: SegmentErrors
    ate_m: float
    rpe_m: float | None
    rpe_deg: float | None
    n_rpe_pairs: int
    n_frames_gt: int = 0            # frames of the ground truth (the evaluated ones are ``frames``)

    @property
    def partial(self) -> bool:
        """True when the prediction covers fewer frames than the ground truth."""
        return len(self.frames) < self.n_frames_gt

    def coverage_note(self) -> str:
        """``evaluated M of N ground-truth frames (...)``: said wherever a partial prediction is evaluated."""
        m, n = int(len(self.frames)), self.n_frames_gt
        text = f"evaluated {m} of {n} ground-truth frames"
        if m < n:
            first, last = int(self.frames[0]), int(self.frames[-1])
            gaps = " with gaps" if m < last - first + 1 else ""
            text += (f" ({100.0 * m / n:.1f} %: the prediction covers frames {first}-{last}{gaps}; "
                     "the metrics describe those frames only)")
        return text

    def summary(self) -> dict[str, Any]:
        """The JSON record (valid JSON: no NaN; ``None`` where a metric has no data)."""
        seg = summarize_segments(self.segments, self.lengths)
        return {
            "t_err_pct": seg["t_err_pct"],
            "r_err_deg_per_100m": seg["r_err_deg_per_100m"],
            "ate_m": self.ate_m,
            "rpe_m": self.rpe_m,
            "rpe_deg": self.rpe_deg,
            "per_length": seg["per_length"],
            "n_segments": seg["n_segments"],
            "n_frames": int(len(self.frames)),
            "n_frames_gt": int(self.n_frames_gt),
            "align": self.align,
            "scale": self.scale,
        }


def evaluate_odometry(gt: Any, pred: Any, align: str = "7dof",
                      segment_lengths: Iterable[float] = DEFAULT_SEGMENT_LENGTHS,
                      step_size: int = 10) -> OdometryResult:
    """KITTI odometry metrics of one sequence.

    ``gt`` and ``pred`` are trajectories (objects with ``poses [N, 4, 4]`` camera-to-world and
    ``frames [N]`` or ``None`` for ``0..N-1``) or bare pose arrays. See the module docstring.
    """
    if align not in ALIGN_MODES:
        raise ValueError(f"evaluate_odometry: align must be one of {', '.join(ALIGN_MODES)}, got {align!r}")
    lengths = tuple(float(L) for L in segment_lengths)
    if not lengths or any(not (L > 0 and math.isfinite(L)) for L in lengths):
        raise ValueError(f"evaluate_odometry: segment lengths must be finite and > 0, got {lengths}")
    G, gt_frames = _poses_and_frames(gt, "ground truth")
    P, pred_frames = _poses_and_frames(pred, "prediction")

    order = np.argsort(gt_frames, kind="stable")
    G, gt_frames = G[order], gt_frames[order]
    order = np.argsort(pred_frames, kind="stable")
    P, pred_frames = P[order], pred_frames[order]

    frames = common_frames(gt_frames, pred_frames)
    if len(frames) == 0:
        raise MotionHintError("the prediction and the ground truth have no frame in common")
    gi = np.searchsorted(gt_frames, frames)          # indices into the (sorted) ground truth
    pi = np.searchsorted(pred_frames, frames)
    G = rebase(G, G[gi[0]])
    P = rebase(P[pi], P[pi[0]])
    A, s = alignment(P[:, :3, 3], G[gi, :3, 3], align)
    P = apply_alignment(P, A, s)

    full_pred = np.empty_like(G)
    full_pred[gi] = P
    valid = np.zeros(len(G), dtype=bool)
    valid[gi] = True
    seg = segment_errors(G, full_pred, valid, lengths, step_size)

    gt_eval = G[gi]
    ate_m = ate(gt_eval, P)
    rpe_m, rpe_deg, n_pairs = rpe(gt_eval, P, frames)
    return OdometryResult(
        align=align, scale=float(s), lengths=lengths, frames=frames, gt=gt_eval, pred=P, segments=seg,
        ate_m=ate_m, rpe_m=None if n_pairs == 0 else rpe_m, rpe_deg=None if n_pairs == 0 else rpe_deg,
        n_rpe_pairs=n_pairs, n_frames_gt=int(len(G)),
    )


# --------------------------------------------------------------------------------------------------------------
# several sequences
# --------------------------------------------------------------------------------------------------------------

def evaluate_pooled(pairs: Iterable[tuple[Any, Any]], align: str = "7dof",
                    segment_lengths: Iterable[float] = DEFAULT_SEGMENT_LENGTHS,
                    step_size: int = 10) -> dict[str, Any]:
    """The official KITTI devkit's average: segments of all sequences pooled, then averaged.

    ``pairs`` are ``(gt, pred)`` trajectories; each sequence is aligned on its own. Returns ``t_err_pct``,
    ``r_err_deg_per_100m`` (``None`` without segments), ``per_length``, ``n_segments``, ``n_sequences``,
    ``align``.
    """
    lengths = tuple(float(L) for L in segment_lengths)
    results = [evaluate_odometry(g, p, align, lengths, step_size) for g, p in pairs]
    return pooled_summary(results)


def pooled_summary(results: Sequence[OdometryResult]) -> dict[str, Any]:
    """The devkit's pooled average of already evaluated sequences (see :func:`evaluate_pooled`)."""
    if not results:
        raise ValueError("pooled_summary: no sequences")
    lengths = results[0].lengths
    if any(r.lengths != lengths or r.align != results[0].align for r in results):
        raise ValueError("pooled_summary: the sequences were evaluated with different lengths or alignments")
    out = summarize_segments(SegmentErrors.concatenate([r.segments for r in results]), lengths)
    out["n_sequences"] = len(results)
    out["align"] = results[0].align
    return out


_MEAN_KEYS = ("t_err_pct", "r_err_deg_per_100m", "ate_m", "rpe_m", "rpe_deg")


def mean_of_sequences(summaries: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Plain mean over sequences of each headline metric (``None`` if any sequence lacks it).

    The paper's tables list sequences side by side; this single number per run is a convenience, next
    to the devkit's pooled average of :func:`evaluate_pooled`.
    """
    out: dict[str, Any] = {}
    for k in _MEAN_KEYS:
        vals = [s.get(k) for s in summaries]
        out[k] = None if not vals or any(v is None for v in vals) else float(np.mean(vals))
    out["n_sequences"] = len(summaries)
    return out
