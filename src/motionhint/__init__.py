"""MotionHint: self-supervised monocular visual odometry with motion constraints.

The library behind the reproducibility pipeline. Numerics live in pure modules
(``geometry``, ``evaluation``, ``ppnet``, ``ssmvo.losses``...), file formats and
plots at the edges (``trajectory``, ``kitti``, ``plots``, ``tracking``).
"""

__version__ = "0.1.0"
