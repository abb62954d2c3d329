"""MotionHint: self-supervised monocular visual odometry with motion constraints.

The library behind the reproducibility pipeline. Numerics live in pure modules
(``geometry``, ``evaluation``, ``ppnet``, ``ssmvo.losses``...), file formats and
plots at the edges (``trajectory``, ``kitti``, ``plots``, ``tracking``).
"""

# OpenMP's wait policy is left to the environment: its default (spin briefly, then sleep) is the fastest on an
# otherwise idle machine (2 cores, default profile: 6.4 samples/s, against 4.96 with OMP_WAIT_POLICY=PASSIVE);
# on a CPU shared with other heavy jobs, OMP_WAIT_POLICY=PASSIVE avoids spinning threads starving each other
# (a training step was ~7x slower there). See README, "Speed".

__version__ = "0.1.0"
