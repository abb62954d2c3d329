"""The fine-tune's 6-vector conventions: the PPnet window, horizontal mirroring, array conversion."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["WINDOW", "CENTRE", "MIRROR", "mirror", "as_numpy"]

WINDOW = 20          # poses PPnet sees
CENTRE = 10          # index of the centred frame in the window
MIRROR = np.array([-1.0, 1.0, 1.0, 1.0, -1.0, -1.0], dtype=np.float32)


def mirror(v: Any) -> Any:
    """The 6-vector of the horizontally mirrored motion, ``[-tx, ty, tz, rx, -ry, -rz]`` (numpy or torch)."""
    if isinstance(v, np.ndarray):
        return v * MIRROR.astype(v.dtype, copy=False)
    import torch

    if isinstance(v, torch.Tensor):
        return v * torch.as_tensor(MIRROR, dtype=v.dtype, device=v.device)
    return np.asarray(v, dtype=np.float64) * MIRROR.astype(np.float64)


def as_numpy(x: Any, dtype: Any = None) -> np.ndarray:
    try:
        import torch

        if isinstance(x, torch.Tensor):
            x = x.detach().cpu().numpy()
    except ImportError:  # pragma: no cover
        pass
    a = np.asarray(x)
    return a.astype(dtype, copy=False) if dtype is not None else a
