"""The renderer's procedural textures: a tileable multi-scale noise tile with its mip pyramid, sampled trilinearly
at the level that matches each pixel's footprint (no aliasing at a distance), and the box-filtered analytic
patterns (markings, windows, paving joints) seen through a filter of a pixel's footprint."""

from __future__ import annotations

import functools

import numpy as np

from motionhint.synthetic.raster import remap_flat

__all__ = ["F32", "noise_tile", "mip_atlas", "MipAtlas", "box_pulse", "box_periodic", "box_dashed", "box_step"]

F32 = np.float32


# ---------------------------------------------------------------------------------------------------------------
# textures
# ---------------------------------------------------------------------------------------------------------------

def noise_tile(n: int, seed: int, beta: float = 1.0) -> np.ndarray:
    """A tileable ``n x n`` noise with a ``1/f^beta`` amplitude spectrum (equal contrast per octave), std 1."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7E47]))
    white = rng.standard_normal((n, n))
    f = np.fft.fftfreq(n) * n
    r = np.sqrt(f[None, :] ** 2 + f[:, None] ** 2)
    amp = np.where(r > 0, np.maximum(r, 1.0) ** (-beta), 0.0)
    tile = np.real(np.fft.ifft2(np.fft.fft2(white) * amp))
    tile -= tile.mean()
    tile /= tile.std()
    return tile


@functools.lru_cache(maxsize=4)
def mip_atlas(size: int, seed: int) -> "MipAtlas":
    """The (cached, read-only) texture atlas of a noise tile."""
    return MipAtlas(noise_tile(size, seed))


class MipAtlas:
    """A noise tile and its mip pyramid packed side by side for trilinear sampling with one ``cv2.remap``.

    Each level ``L`` is stored with a texel of wrap-around padding, in two channels: level ``L`` itself and
    level ``L + 1`` magnified (bilinearly, periodically) to level ``L``'s grid; one bilinear lookup at
    level ``L`` then gives both levels, blended by the fractional level of detail.
    """

    PAD = 1

    def __init__(self, tile: np.ndarray):
        n = tile.shape[0]
        levels = [tile.astype(np.float64)]
        while levels[-1].shape[0] > 1:
            t = levels[-1]
            levels.append(0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2]))
        p = self.PAD
        width = sum(lv.shape[0] + 2 * p for lv in levels)
        atlas = np.zeros((n + 2 * p, width, 2), dtype=F32)
        offs, sizes = [], []
        x = 0
        for k, lv in enumerate(levels):
            s = lv.shape[0]
            nxt = levels[k + 1] if k + 1 < len(levels) else lv
            up = self._magnify(nxt, s)
            atlas[:s + 2 * p, x:x + s + 2 * p, 0] = np.pad(lv, p, mode="wrap")
            atlas[:s + 2 * p, x:x + s + 2 * p, 1] = np.pad(up, p, mode="wrap")
            offs.append(x + p)
            sizes.append(s)
            x += s + 2 * p
        self.atlas = atlas
        self.size = n
        self.levels = len(levels)
        self.off = np.array(offs, dtype=F32)
        self.sizes = np.array(sizes, dtype=F32)
        self.inv_scale = np.array([2.0 ** -k for k in range(len(levels))], dtype=F32)

    @staticmethod
    def _magnify(t: np.ndarray, s: int) -> np.ndarray:
        """Periodic bilinear magnification of the square ``t`` to ``s x s`` (texel centres aligned)."""
        m = t.shape[0]
        if m == s:
            return t.copy()
        pos = (np.arange(s) + 0.5) * (m / s) - 0.5
        i0 = np.floor(pos).astype(np.int64)
        w = pos - i0
        i0 %= m
        i1 = (i0 + 1) % m
        rows = t[i0] * (1 - w)[:, None] + t[i1] * w[:, None]
        return rows[:, i0] * (1 - w)[None, :] + rows[:, i1] * w[None, :]

    def sample(self, u: np.ndarray, v: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Trilinear sample at texel coordinates ``(u, v)`` with a footprint of ``footprint`` texels."""
        import cv2

        lod = np.log2(np.maximum(footprint, F32(1.0)))
        np.minimum(lod, F32(self.levels - 1.001), out=lod)
        l0 = lod.astype(np.int32)
        w = lod - l0
        sc = self.inv_scale[l0]
        size = self.sizes[l0]
        x = u * sc
        y = v * sc
        x -= np.floor(x / size) * size
        y -= np.floor(y / size) * size
        x += self.off[l0] - F32(0.5)
        y += F32(self.PAD - 0.5)
        ab = remap_flat(self.atlas, x, y, cv2.INTER_LINEAR, border=cv2.BORDER_REPLICATE)
        a = ab[:, 0]
        return a + (ab[:, 1] - a) * w

    def sample_level(self, u: np.ndarray, v: np.ndarray, level: int) -> np.ndarray:
        """Bilinear sample of one mip level at level-0 texel coordinates."""
        import cv2

        sc = F32(2.0 ** -level)
        size = F32(self.sizes[level])
        x = u * sc
        y = v * sc
        x -= np.floor(x / size) * size
        y -= np.floor(y / size) * size
        x += self.off[level] - F32(0.5)
        y += F32(self.PAD - 0.5)
        return remap_flat(self.atlas, x, y, cv2.INTER_LINEAR, border=cv2.BORDER_REPLICATE)[:, 0]


# ---------------------------------------------------------------------------------------------------------------
# small vectorised helpers
# ---------------------------------------------------------------------------------------------------------------

def box_pulse(x, c, w, fp):
    """Box-filtered indicator of ``[c - w, c + w]`` seen through a filter of width ``fp``."""
    h = 0.5 * fp
    return np.clip(np.minimum(x + h, c + w) - np.maximum(x - h, c - w), 0.0, None) / fp


def box_periodic(x, period, on, fp):
    """Box-filtered periodic pulse train: ``on`` metres lit at the start of every ``period``."""
    xm = x - np.floor(x / period) * period
    half = 0.5 * on
    cov = box_pulse(xm, half, half, fp) + box_pulse(xm - period, half, half, fp)
    avg = on / period
    t = np.clip(fp / period - 0.5, 0.0, 1.0)
    return cov + (avg - cov) * t


def box_dashed(lateral, s, period, on, fp):
    """``lateral`` times the periodic pulse of ``s``, evaluated only where ``lateral`` is not zero."""
    k = np.flatnonzero(lateral > 0)
    if k.size:
        lateral[k] *= box_periodic(s[k], F32(period), F32(on), fp[k])
    return lateral


def box_step(x, fp):
    """Box-filtered step: 0 for x << 0, 1 for x >> 0."""
    return np.clip(x / fp + 0.5, 0.0, 1.0)
