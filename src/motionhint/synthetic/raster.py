"""Raster sampling shared by the world's ground field and the renderer (no other dependency of either)."""

from __future__ import annotations

import numpy as np

F32 = np.float32

__all__ = ["remap_flat"]


def remap_flat(src: np.ndarray, mx: np.ndarray, my: np.ndarray, interpolation: int, border_value=0.0,
               border: int | None = None) -> np.ndarray:
    """``cv2.remap`` at flat coordinate arrays of any length (OpenCV maps must be < 32767 wide)."""
    import cv2

    n = mx.size
    cols = 4096
    rows = max(1, -(-n // cols))
    padn = rows * cols - n
    x = np.ascontiguousarray(mx.reshape(-1), dtype=F32)
    y = np.ascontiguousarray(my.reshape(-1), dtype=F32)
    if padn:
        x = np.concatenate([x, np.zeros(padn, F32)])
        y = np.concatenate([y, np.zeros(padn, F32)])
    if border is None:
        border = cv2.BORDER_CONSTANT
    out = cv2.remap(src, x.reshape(rows, cols), y.reshape(rows, cols), interpolation, borderMode=border,
                    borderValue=border_value)
    ch = src.shape[2] if src.ndim == 3 else 1
    return out.reshape(rows * cols, ch)[:n] if ch > 1 else out.reshape(-1)[:n]
