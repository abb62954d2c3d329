"""Motion statistics of pose sequences: how a benchmark's trajectories move, frame by frame.

PPnet learns the regularity of vehicle motion, so a benchmark must move like the data the method was made
for. :func:`motion_statistics` summarises a list of pose sequences (camera-to-world 4x4 poses, one per
frame, e.g. KITTI's ground truth at 10 Hz) by a few percentiles that capture the texture of the motion:
how well constant velocity predicts the next pose, how much the step length changes, how long the steps
are and how often the vehicle stands still. Pure computation, no I/O.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

STOPPED_STEP_M = 0.05      # a frame whose step is shorter than this counts as stopped

# the keys of motion_statistics(), in the order of the report table
STAT_KEYS = ("cv_t_p50", "cv_t_p90", "cv_r_p50", "cv_r_p90", "dstep_p50", "dstep_p90",
             "step_p50", "step_p90", "step_p99", "stopped_share")


def _rotation_deg(R: np.ndarray) -> np.ndarray:
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) * 0.5, -1.0, 1.0)
    return np.degrees(np.arccos(c))


def motion_statistics(sequences: Iterable[np.ndarray]) -> dict[str, float]:
    """Pooled motion statistics of pose sequences (each ``[N, 4, 4]`` camera-to-world, N >= 3).

    With ``G_k`` the pose of frame ``k``, ``c_k`` its camera centre and ``M_k = G_{k-1}^-1 G_k`` the
    relative motion from frame k-1 to frame k (in frame k-1's axes):

    - constant-velocity residual (``cv_t_*`` metres, ``cv_r_*`` degrees), one value per frame triple
      ``(k-1, k, k+1)``, k = 1..N-2: predicting pose k+1 by repeating the motion k-1 -> k,
      ``G_{k+1}^pred = G_k M_k``, leaves the error ``E = (G_{k+1}^pred)^-1 G_{k+1} = M_k^-1 M_{k+1}``;
      ``cv_t`` is ``|t(E)|`` and ``cv_r`` the rotation angle of ``R(E)``;
    - step length (``step_*``, metres), one value per frame pair, k = 1..N-1: ``step_k = |c_k - c_{k-1}|``;
    - change of step length (``dstep_*``, metres), one value per frame triple, k = 2..N-1:
      ``|step_k - step_{k-1}|``;
    - ``stopped_share``: the share of frame pairs with ``step_k < 0.05 m``.

    Percentiles (``_p50``, ``_p90``, ``_p99``) are numpy's linear-interpolation percentiles over the values
    of all sequences pooled (every frame pair or triple weighs the same). Also returns ``pairs`` and
    ``triples``, the numbers of values pooled. Raises ValueError for a sequence of the wrong shape or with
    fewer than three poses.
    """
    cv_t, cv_r, steps, dsteps = [], [], [], []
    n_seq = 0
    for i, G in enumerate(sequences):
        G = np.asarray(G, dtype=np.float64)
        if G.ndim != 3 or G.shape[1:] != (4, 4):
            raise ValueError(f"sequence {i}: expected poses of shape [N, 4, 4], got {list(G.shape)}")
        if len(G) < 3:
            raise ValueError(f"sequence {i}: needs at least 3 poses, got {len(G)}")
        n_seq += 1
        R, t = G[:, :3, :3], G[:, :3, 3]
        # relative motions M_k = G_{k-1}^-1 G_k, k = 1..N-1
        Rm = np.einsum("nji,njk->nik", R[:-1], R[1:])
        tm = np.einsum("nji,nj->ni", R[:-1], t[1:] - t[:-1])
        # E = M_k^-1 M_{k+1}: R = Rm_k^T Rm_{k+1}, t = Rm_k^T (tm_{k+1} - tm_k)
        Re = np.einsum("nji,njk->nik", Rm[:-1], Rm[1:])
        te = np.einsum("nji,nj->ni", Rm[:-1], tm[1:] - tm[:-1])
        cv_t.append(np.linalg.norm(te, axis=1))
        cv_r.append(_rotation_deg(Re))
        s = np.linalg.norm(t[1:] - t[:-1], axis=1)
        steps.append(s)
        dsteps.append(np.abs(np.diff(s)))
    if n_seq == 0:
        raise ValueError("no pose sequences given")
    cv_t_a, cv_r_a = np.concatenate(cv_t), np.concatenate(cv_r)
    step_a, dstep_a = np.concatenate(steps), np.concatenate(dsteps)

    def pct(x: np.ndarray, q: float) -> float:
        return float(np.percentile(x, q))

    return {
        "cv_t_p50": pct(cv_t_a, 50), "cv_t_p90": pct(cv_t_a, 90),
        "cv_r_p50": pct(cv_r_a, 50), "cv_r_p90": pct(cv_r_a, 90),
        "dstep_p50": pct(dstep_a, 50), "dstep_p90": pct(dstep_a, 90),
        "step_p50": pct(step_a, 50), "step_p90": pct(step_a, 90), "step_p99": pct(step_a, 99),
        "stopped_share": float(np.mean(step_a < STOPPED_STEP_M)),
        "pairs": int(len(step_a)), "triples": int(len(cv_t_a)),
    }


__all__ = ["motion_statistics", "STAT_KEYS", "STOPPED_STEP_M"]
