"""MotionHint: self-supervised monocular visual odometry with motion constraints.

The library behind the reproducibility pipeline. Numerics live in pure modules
(``geometry``, ``evaluation``, ``ppnet``, ``ssmvo.losses``...), file formats and
plots at the edges (``trajectory``, ``kitti``, ``plots``, ``tracking``).
"""

import os as _os

# OpenMP threads that sleep instead of spinning while they wait: on a small shared CPU, spinning threads of one
# process starve the others (a training step measured ~7x slower under contention). Must precede importing torch.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
