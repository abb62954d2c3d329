"""Per-pixel analytic ray casting of the procedural world (vectorised numpy, one CPU thread).

Pixel ``(u, v)`` (integer indices) looks along ``d = R K^-1 [u, v, 1]``: the camera-frame depth of a
hit at ray parameter ``t`` is ``t`` itself. Every solid is a vertical extrusion (an oriented box or a
cylinder between heights ``z0`` and ``z1``), so the renderer works in the camera's *heading frame*
(x' right, y' forward, both horizontal): a ray is ``lambda * (tau, 1)`` horizontally with height
``cz + lambda * g``, where ``tau`` and ``g`` are per-pixel constants and ``lambda`` is the forward
distance. For each block of image columns the few nearest solids whose silhouettes overlap the block
are chosen; every pixel then intersects those candidates exactly (slabs for boxes, a quadratic for
cylinders, an interval test for the heights, which also gives roofs and crown bottoms) and keeps the
nearest hit, or the ground plane, or the sky.

Shading is Lambertian with a fixed sun and ambient term and a light haze, so a surface looks the same
from every frame. Textures are procedural: a tileable multi-scale noise tile with its mip pyramid,
sampled trilinearly at the level that matches each pixel's footprint (no aliasing at a distance), two
octaves at unrelated scales and angles; markings, windows and paving joints are box-filtered analytic
patterns. A 0.5 px Gaussian (the optics) softens the geometric edges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from motionhint.synthetic import world as W
from motionhint.synthetic.world import Scene

F32 = np.float32


@dataclass(frozen=True)
class RenderParams:
    """Renderer settings (``synthesize.render`` in params.yaml)."""

    far: float = 260.0              # solids farther than this are not drawn (the haze hides them)
    haze_distance: float = 220.0    # e-folding distance of the haze, m
    box_layers: int = 6             # candidate boxes per column block
    cylinder_layers: int = 4        # candidate cylinders per column block
    column_block: int = 4           # image columns sharing one candidate list
    min_pixels: float = 0.5         # solids narrower than this on screen are not drawn
    blur_sigma: float = 0.5         # optical blur, px (0: none)
    texture_size: int = 512         # noise tile size (power of two)

    def validate(self, where: str) -> None:
        from motionhint.config import require

        require(self.far > 10, f"{where}.far", f"must be > 10 m, got {self.far}")
        require(self.haze_distance > 0, f"{where}.haze_distance", f"must be > 0, got {self.haze_distance}")
        require(1 <= self.box_layers <= 32, f"{where}.box_layers", f"must be in 1..32, got {self.box_layers}")
        require(0 <= self.cylinder_layers <= 32, f"{where}.cylinder_layers",
                f"must be in 0..32, got {self.cylinder_layers}")
        require(1 <= self.column_block <= 64, f"{where}.column_block", f"must be in 1..64, got {self.column_block}")
        require(self.min_pixels >= 0, f"{where}.min_pixels", f"must be >= 0, got {self.min_pixels}")
        require(0 <= self.blur_sigma <= 3, f"{where}.blur_sigma", f"must be in [0, 3], got {self.blur_sigma}")
        n = self.texture_size
        require(64 <= n <= 4096 and n & (n - 1) == 0, f"{where}.texture_size",
                f"must be a power of two in 64..4096, got {n}")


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


class MipAtlas:
    """A noise tile and its mip pyramid packed side by side (with one texel of wrap-around padding) for
    trilinear sampling through ``cv2.remap``."""

    PAD = 1

    def __init__(self, tile: np.ndarray):
        n = tile.shape[0]
        levels = [tile.astype(np.float64)]
        while levels[-1].shape[0] > 1:
            t = levels[-1]
            levels.append(0.25 * (t[0::2, 0::2] + t[1::2, 0::2] + t[0::2, 1::2] + t[1::2, 1::2]))
        p = self.PAD
        width = sum(lv.shape[0] + 2 * p for lv in levels)
        atlas = np.zeros((n + 2 * p, width), dtype=np.float32)
        offs, sizes = [], []
        x = 0
        for lv in levels:
            s = lv.shape[0]
            padded = np.pad(lv, p, mode="wrap")
            atlas[:s + 2 * p, x:x + s + 2 * p] = padded
            offs.append(x + p)
            sizes.append(s)
            x += s + 2 * p
        self.atlas = atlas
        self.size = n
        self.levels = len(levels)
        self.off = np.array(offs, dtype=F32)
        self.sizes = np.array(sizes, dtype=F32)
        self.inv_scale = np.array([2.0 ** -k for k in range(len(levels))], dtype=F32)

    def _level(self, u: np.ndarray, v: np.ndarray, lev: np.ndarray) -> np.ndarray:
        import cv2

        sc = self.inv_scale[lev]
        size = self.sizes[lev]
        off = self.off[lev]
        x = u * sc
        y = v * sc
        x -= np.floor(x / size) * size
        y -= np.floor(y / size) * size
        x += off - 0.5
        y += self.PAD - 0.5
        return remap_flat(self.atlas, x, y, cv2.INTER_LINEAR, border=cv2.BORDER_REPLICATE)

    def sample(self, u: np.ndarray, v: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Trilinear sample at texel coordinates ``(u, v)`` with a footprint of ``footprint`` texels."""
        lod = np.log2(np.maximum(footprint, F32(1.0)))
        lod = np.minimum(lod, F32(self.levels - 1.001))
        l0 = lod.astype(np.int64)
        w = (lod - l0).astype(F32)
        a = self._level(u, v, l0)
        b = self._level(u, v, l0 + 1)
        return a + (b - a) * w


# ---------------------------------------------------------------------------------------------------------------
# small vectorised helpers
# ---------------------------------------------------------------------------------------------------------------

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


def _pulse(x, c, w, fp):
    """Box-filtered indicator of ``[c - w, c + w]`` seen through a filter of width ``fp``."""
    h = 0.5 * fp
    return np.clip(np.minimum(x + h, c + w) - np.maximum(x - h, c - w), 0.0, None) / fp


def _periodic(x, period, on, fp):
    """Box-filtered periodic pulse train: ``on`` metres lit at the start of every ``period``."""
    xm = x - np.floor(x / period) * period
    half = 0.5 * on
    cov = _pulse(xm, half, half, fp) + _pulse(xm - period, half, half, fp)
    avg = on / period
    t = np.clip(fp / period - 0.5, 0.0, 1.0)
    return cov + (avg - cov) * t


def _step(x, fp):
    """Box-filtered step: 0 for x << 0, 1 for x >> 0."""
    return np.clip(x / fp + 0.5, 0.0, 1.0)


# ---------------------------------------------------------------------------------------------------------------
# the renderer
# ---------------------------------------------------------------------------------------------------------------

_MAT_TEX = {   # material -> (fine texel m, coarse texel m, fine contrast, coarse contrast)
    W.MAT_FACADE: (0.02, 0.13, 0.16, 0.14),
    W.MAT_HOUSE: (0.02, 0.11, 0.14, 0.12),
    W.MAT_CAR: (0.012, 0.09, 0.05, 0.05),
    W.MAT_CONCRETE: (0.015, 0.12, 0.18, 0.12),
    W.MAT_METAL: (0.01, 0.08, 0.08, 0.08),
    W.MAT_BARK: (0.006, 0.05, 0.35, 0.2),
    W.MAT_FOLIAGE: (0.012, 0.09, 0.45, 0.3),
    W.MAT_SIGN: (0.01, 0.08, 0.04, 0.04),
    W.MAT_HEDGE: (0.014, 0.11, 0.42, 0.3),
    W.MAT_WOOD: (0.01, 0.1, 0.25, 0.15),
}

SKY_ZENITH = np.array([0.33, 0.52, 0.82], dtype=F32)
SKY_HORIZON = np.array([0.74, 0.80, 0.88], dtype=F32)
HAZE = np.array([0.72, 0.77, 0.83], dtype=F32)
PAINT = np.array([0.86, 0.86, 0.82], dtype=F32)
ASPHALT = np.array([0.30, 0.30, 0.31], dtype=F32)
CURB = np.array([0.62, 0.61, 0.58], dtype=F32)
PAVING = np.array([0.60, 0.57, 0.53], dtype=F32)
VERGES = np.array([[0.55, 0.53, 0.50], [0.24, 0.36, 0.13], [0.47, 0.43, 0.37]], dtype=F32)
GLASS = np.array([0.10, 0.12, 0.16], dtype=F32)
AMBIENT, SUN = 0.58, 0.62


class Renderer:
    """Renders one camera of a :class:`Scene` at ``height x width`` with intrinsics ``K``."""

    def __init__(self, scene: Scene, K: np.ndarray, height: int, width: int,
                 params: RenderParams = RenderParams(), texture_seed: int = 0):
        self.scene = scene
        self.p = params
        self.H, self.W = int(height), int(width)
        K = np.asarray(K, dtype=np.float64)
        self.fx, self.fy, self.cx, self.cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        self.U = ((np.arange(self.W) - self.cx) / self.fx).astype(np.float64)
        self.V = ((np.arange(self.H) - self.cy) / self.fy).astype(np.float64)
        self.f_mean = 0.5 * (self.fx + self.fy)
        self.tex = MipAtlas(noise_tile(params.texture_size, texture_seed))
        self.tex_period = float(params.texture_size)
        b, c = scene.boxes, scene.cylinders
        self.b = {k: np.asarray(v) for k, v in b.items()}
        self.c = {k: np.asarray(v) for k, v in c.items()}
        st = [W.STYLES[s] for s in scene.road_styles] or [W.STYLES[0]]
        self.road_tab = {
            "hw": np.array([s.half_width for s in st], dtype=F32),
            "lanes": np.array([s.lanes for s in st], dtype=F32),
            "lw": np.array([s.lane_width for s in st], dtype=F32),
            "sw": np.array([s.sidewalk for s in st], dtype=F32),
            "verge": np.array([s.verge for s in st], dtype=np.int64),
            "center": np.array([s.center for s in st], dtype=np.int64),
            "cross": np.array([1.0 if s.crossings else 0.0 for s in st], dtype=F32),
        }
        sun = np.asarray(scene.sun, dtype=np.float64)
        self.sun = sun / np.linalg.norm(sun)
        # per-object texture offsets (decorrelate neighbouring objects)
        self.b_off = (np.arange(len(self.b["x"])) * 7.31 % 97.0).astype(F32)
        self.c_off = (np.arange(len(self.c["x"])) * 5.17 % 89.0).astype(F32)
        self.nb = (self.W + params.column_block - 1) // params.column_block
        self.mat_tex = np.array([_MAT_TEX.get(m, (0.02, 0.1, 0.2, 0.1)) for m in range(12)], dtype=F32)

    # --- candidate selection ----------------------------------------------------------------------------------
    def _cull_boxes(self, C, rh, fh):
        b = self.b
        if len(b["x"]) == 0:
            return None
        dx, dy = b["x"] - C[0], b["y"] - C[1]
        xc = dx * rh[0] + dy * rh[1]
        yc = dx * fh[0] + dy * fh[1]
        ca = b["cos"] * rh[0] + b["sin"] * rh[1]
        sa = b["cos"] * fh[0] + b["sin"] * fh[1]
        ha, hb = b["ha"], b["hb"]
        oa = -(xc * ca + yc * sa)
        ob = -(-xc * sa + yc * ca)
        dist = np.hypot(np.maximum(np.abs(oa) - ha, 0.0), np.maximum(np.abs(ob) - hb, 0.0))
        near = dist < self.p.far
        if not near.any():
            return None
        idx = np.flatnonzero(near)
        xc, yc, ca, sa, ha, hb, dist = xc[idx], yc[idx], ca[idx], sa[idx], ha[idx], hb[idx], dist[idx]
        sg = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)
        cx = xc[:, None] + sg[None, :, 0] * ha[:, None] * ca[:, None] - sg[None, :, 1] * hb[:, None] * sa[:, None]
        cy = yc[:, None] + sg[None, :, 0] * ha[:, None] * sa[:, None] + sg[None, :, 1] * hb[:, None] * ca[:, None]
        lo, hi = self._tau_interval(cx, cy)
        return idx, lo, hi, dist, (xc, yc, ca, sa, ha, hb)

    def _tau_interval(self, px, py, eps: float = 0.05):
        """Angular interval (in tau) of convex polygons ``[N, k]`` clipped to ``y' > eps``."""
        valid = py > eps
        t = np.where(valid, px / np.where(valid, py, 1.0), np.nan)
        qx, qy = np.roll(px, -1, axis=1), np.roll(py, -1, axis=1)
        cross = (py - eps) * (qy - eps) < 0
        xcr = px + (eps - py) * (qx - px) / np.where(cross, qy - py, 1.0)
        tc = np.where(cross, xcr / eps, np.nan)
        allt = np.concatenate([t, tc], axis=1)
        with np.errstate(all="ignore"):
            lo = np.nanmin(np.where(np.isnan(allt), np.inf, allt), axis=1)
            hi = np.nanmax(np.where(np.isnan(allt), -np.inf, allt), axis=1)
        return lo, hi

    def _cull_cylinders(self, C, rh, fh):
        c = self.c
        if len(c["x"]) == 0 or self.p.cylinder_layers == 0:
            return None
        dx, dy = c["x"] - C[0], c["y"] - C[1]
        xc = dx * rh[0] + dy * rh[1]
        yc = dx * fh[0] + dy * fh[1]
        r = c["r"]
        rho = np.hypot(xc, yc)
        dist = np.maximum(rho - r, 0.0)
        ok = (dist < self.p.far) & (yc > -r) & (rho > r * 1.0001)
        if not ok.any():
            return None
        idx = np.flatnonzero(ok)
        xc, yc, r, rho, dist = xc[idx], yc[idx], r[idx], rho[idx], dist[idx]
        ang = np.arctan2(xc, yc)
        half = np.arcsin(np.clip(r / rho, 0.0, 1.0))
        a0 = np.clip(ang - half, -1.5, 1.5)
        a1 = np.clip(ang + half, -1.5, 1.5)
        lo, hi = np.tan(a0), np.tan(a1)
        return idx, lo, hi, dist, (xc, yc, r)

    def _select(self, lo, hi, dist, blk_lo, blk_hi, k_layers, min_width):
        """``[K, nb]`` candidate indices into the culled arrays (-1: none), nearest first."""
        width_ok = (hi - lo) * self.fx >= min_width
        key = np.where((lo[None, :] <= blk_hi[:, None]) & (hi[None, :] >= blk_lo[:, None]) & width_ok[None, :],
                       dist[None, :], np.inf)
        n = key.shape[1]
        k = min(k_layers, n)
        if n > k:
            part = np.argpartition(key, k - 1, axis=1)[:, :k]
        else:
            part = np.broadcast_to(np.arange(n)[None, :], key.shape).copy()
        kv = np.take_along_axis(key, part, axis=1)
        order = np.argsort(kv, axis=1, kind="stable")
        part = np.take_along_axis(part, order, axis=1)
        kv = np.take_along_axis(kv, order, axis=1)
        part = np.where(np.isfinite(kv), part, -1)
        return part.T          # [K, nb]

    # --- one frame --------------------------------------------------------------------------------------------
    def render(self, cam_to_map: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """RGB ``[H, W, 3]`` uint8 and depth ``[H, W]`` float32 metres (0 where the ray hits the sky)."""
        p = self.p
        T = np.asarray(cam_to_map, dtype=np.float64)
        R, C = T[:3, :3], T[:3, 3]
        fwd = R[:, 2]
        fh = np.array([fwd[0], fwd[1]])
        fh /= np.linalg.norm(fh)
        rh = np.array([fh[1], -fh[0]])
        a = R.T @ np.array([fh[0], fh[1], 0.0])
        bb = R.T @ np.array([rh[0], rh[1], 0.0])
        cc = R[2, :]
        U, V = self.U, self.V
        Df = (a[0] * U[None, :] + (a[1] * V + a[2])[:, None]).astype(F32)
        inv_f = F32(1.0) / Df
        tau = (bb[0] * U[None, :] + (bb[1] * V + bb[2])[:, None]).astype(F32) * inv_f
        g = (cc[0] * U[None, :] + (cc[1] * V + cc[2])[:, None]).astype(F32) * inv_f
        g = np.where(g == 0, F32(1e-12), g)
        inv_g = F32(1.0) / g
        cz = float(C[2])
        H, Wd = self.H, self.W
        ground = g < F32(-1e-7)
        best = np.where(ground, F32(-cz) * inv_g, F32(np.inf)).astype(F32)
        slot = np.where(ground, np.int16(0), np.int16(-1)).astype(np.int16)

        # column blocks and their tau ranges
        B = p.column_block
        nb = self.nb
        col_lo = np.minimum(tau[0], tau[-1]).astype(np.float64)
        col_hi = np.maximum(tau[0], tau[-1]).astype(np.float64)
        padn = nb * B - Wd
        if padn:
            col_lo = np.concatenate([col_lo, np.full(padn, col_lo[-1])])
            col_hi = np.concatenate([col_hi, np.full(padn, col_hi[-1])])
        margin = 0.75 / self.fx
        blk_lo = col_lo.reshape(nb, B).min(axis=1) - margin
        blk_hi = col_hi.reshape(nb, B).max(axis=1) + margin

        Kb = p.box_layers
        box_cand = np.full((Kb, Wd), -1, dtype=np.int64)
        cb = self._cull_boxes(C, rh, fh)
        if cb is not None:
            idx, lo, hi, dist, (xc, yc, ca, sa, ha, hb) = cb
            sel = self._select(lo, hi, dist, blk_lo, blk_hi, Kb, p.min_pixels)
            sel = np.repeat(sel, B, axis=1)[:, :Wd]
            valid = sel >= 0
            s_ = np.where(valid, sel, 0)
            box_cand[:sel.shape[0]] = np.where(valid, idx[s_], -1)
            pa = xc * ca + yc * sa            # centre along axis a
            pb = -xc * sa + yc * ca           # centre along axis b
            z0 = self.b["z0"][idx] - cz
            z1 = self.b["z1"][idx] - cz
            for k in range(sel.shape[0]):
                vk = valid[k]
                if not vk.any():
                    continue
                cols = np.flatnonzero(vk)
                c0, c1 = int(cols[0]), int(cols[-1]) + 1
                sk = s_[k, c0:c1]
                bad = ~vk[c0:c1]
                cak = np.where(bad, 0.0, ca[sk]).astype(F32)
                sak = np.where(bad, 1.0, sa[sk]).astype(F32)
                a1 = np.where(bad, -2.0, pa[sk] - ha[sk]).astype(F32)
                a2 = np.where(bad, -1.0, pa[sk] + ha[sk]).astype(F32)
                b1 = np.where(bad, -2.0, pb[sk] - hb[sk]).astype(F32)
                b2 = np.where(bad, -1.0, pb[sk] + hb[sk]).astype(F32)
                zk0 = z0[sk].astype(F32)
                zk1 = z1[sk].astype(F32)
                tk = tau[:, c0:c1]
                igk = inv_g[:, c0:c1]
                inv = F32(1.0) / (tk * cak + sak)
                l1 = a1 * inv
                l2 = a2 * inv
                lin = np.minimum(l1, l2)
                lout = np.maximum(l1, l2)
                inv = F32(1.0) / (cak - tk * sak)
                m1 = b1 * inv
                m2 = b2 * inv
                np.maximum(lin, np.minimum(m1, m2), out=lin)
                np.minimum(lout, np.maximum(m1, m2), out=lout)
                q1 = zk0 * igk
                q2 = zk1 * igk
                np.maximum(lin, np.minimum(q1, q2), out=lin)
                np.minimum(lout, np.maximum(q1, q2), out=lout)
                bk = best[:, c0:c1]
                hit = (lin < lout) & (lin > 0) & (lin < bk)
                np.copyto(bk, lin, where=hit)
                np.copyto(slot[:, c0:c1], np.int16(k + 1), where=hit)

        Kc = p.cylinder_layers
        cyl_cand = np.full((max(Kc, 1), Wd), -1, dtype=np.int64)
        cc_ = self._cull_cylinders(C, rh, fh)
        if cc_ is not None and Kc > 0:
            idx, lo, hi, dist, (xc, yc, r) = cc_
            sel = self._select(lo, hi, dist, blk_lo, blk_hi, Kc, p.min_pixels)
            sel = np.repeat(sel, B, axis=1)[:, :Wd]
            valid = sel >= 0
            s_ = np.where(valid, sel, 0)
            cyl_cand[:sel.shape[0]] = np.where(valid, idx[s_], -1)
            z0 = self.c["z0"][idx] - cz
            z1 = self.c["z1"][idx] - cz
            for k in range(sel.shape[0]):
                vk = valid[k]
                if not vk.any():
                    continue
                cols = np.flatnonzero(vk)
                c0, c1 = int(cols[0]), int(cols[-1]) + 1
                sk = s_[k, c0:c1]
                bad = ~vk[c0:c1]
                qx = xc[sk].astype(F32)
                qy = yc[sk].astype(F32)
                ck = np.where(bad, 1.0, xc[sk] ** 2 + yc[sk] ** 2 - r[sk] ** 2).astype(F32)
                qx = np.where(bad, F32(0.0), qx)
                qy = np.where(bad, F32(0.0), qy)
                zk0 = z0[sk].astype(F32)
                zk1 = z1[sk].astype(F32)
                tk = tau[:, c0:c1]
                igk = inv_g[:, c0:c1]
                A = tk * tk + F32(1.0)
                Bq = tk * qx + qy
                disc = Bq * Bq - A * ck
                ok = disc > 0
                sq = np.sqrt(np.maximum(disc, F32(0.0)))
                iA = F32(1.0) / A
                lin = (Bq - sq) * iA
                lout = (Bq + sq) * iA
                q1 = zk0 * igk
                q2 = zk1 * igk
                np.maximum(lin, np.minimum(q1, q2), out=lin)
                np.minimum(lout, np.maximum(q1, q2), out=lout)
                bk = best[:, c0:c1]
                hit = ok & (lin < lout) & (lin > 0) & (lin < bk)
                np.copyto(bk, lin, where=hit)
                np.copyto(slot[:, c0:c1], np.int16(Kb + 1 + k), where=hit)

        # --- shading ------------------------------------------------------------------------------------------
        img = np.empty((H * Wd, 3), dtype=F32)
        depth = np.zeros(H * Wd, dtype=F32)
        slot_f = slot.reshape(-1)
        lam_f = best.reshape(-1)
        tau_f = tau.reshape(-1)
        g_f = g.reshape(-1)
        invf_f = inv_f.reshape(-1)
        col_of = np.tile(np.arange(Wd), H)
        frame = (C, rh, fh, cz)

        sky = np.flatnonzero(slot_f < 0)
        if sky.size:
            img[sky] = self._sky(tau_f[sky], g_f[sky], fh)
        gi = np.flatnonzero(slot_f == 0)
        if gi.size:
            img[gi], depth[gi] = self._ground(gi, lam_f, tau_f, g_f, invf_f, frame)
        bi = np.flatnonzero((slot_f >= 1) & (slot_f <= Kb))
        if bi.size:
            bid = box_cand[slot_f[bi] - 1, col_of[bi]]
            img[bi], depth[bi] = self._boxes(bi, bid, lam_f, tau_f, g_f, invf_f, frame)
        ci = np.flatnonzero(slot_f > Kb)
        if ci.size:
            cid = cyl_cand[slot_f[ci] - Kb - 1, col_of[ci]]
            img[ci], depth[ci] = self._cylinders(ci, cid, lam_f, tau_f, g_f, invf_f, frame)

        img = img.reshape(H, Wd, 3)
        if p.blur_sigma > 0:
            import cv2

            img = cv2.GaussianBlur(img, (0, 0), p.blur_sigma, borderType=cv2.BORDER_REFLECT)
        rgb = np.clip(img * F32(255.0) + F32(0.5), 0, 255).astype(np.uint8)
        return rgb, depth.reshape(H, Wd)

    # --- shading of each kind of surface ------------------------------------------------------------------------
    def _hits(self, ii, lam_f, tau_f, g_f, invf_f, frame):
        C, rh, fh, cz = frame
        lam = lam_f[ii]
        tu = tau_f[ii]
        gg = g_f[ii]
        dx = tu * F32(rh[0]) + F32(fh[0])
        dy = tu * F32(rh[1]) + F32(fh[1])
        X = F32(C[0]) + lam * dx
        Y = F32(C[1]) + lam * dy
        Z = F32(cz) + lam * gg
        t = lam * invf_f[ii]
        norm = np.sqrt(tu * tu + F32(1.0) + gg * gg)
        dist = lam * norm
        return lam, tu, gg, X, Y, Z, t, norm, dist

    def _haze(self, col, dist):
        f = np.exp(-dist / F32(self.p.haze_distance))[:, None]
        return col * f + HAZE[None, :] * (F32(1.0) - f)

    def _noise(self, u, v, fp, texel, angle_deg=0.0):
        if angle_deg:
            a = math.radians(angle_deg)
            ca, sa = F32(math.cos(a)), F32(math.sin(a))
            u, v = u * ca - v * sa, u * sa + v * ca
        inv = F32(1.0 / texel)
        return self.tex.sample(u * inv, v * inv, fp * inv)

    def _sky(self, tu, gg, fh):
        norm = np.sqrt(tu * tu + F32(1.0) + gg * gg)
        el = np.clip(gg / norm, 0.0, 1.0)
        # the horizontal direction of each ray in the map frame: a seamless cloud coordinate
        psi = math.atan2(fh[1], fh[0])
        az = F32(psi) - np.arctan(tu)
        n = self.tex_period
        u = az * F32(n * 3 / (2 * math.pi))
        v = np.sqrt(el) * F32(n * 0.8)
        fp = F32(3.0 * n / (2 * math.pi) / self.f_mean * 2.0) * np.ones_like(u)
        cloud = self.tex.sample(u, v, fp)
        w = np.sqrt(el)[:, None]
        col = SKY_HORIZON[None, :] * (F32(1.0) - w) + SKY_ZENITH[None, :] * w
        c = np.clip(cloud * F32(0.5) + F32(0.1), 0.0, 1.0)[:, None] * (F32(0.25) + F32(0.5) * w)
        return col * (F32(1.0) - c) + F32(0.93) * c

    def _ground(self, ii, lam_f, tau_f, g_f, invf_f, frame):
        import cv2

        lam, tu, gg, X, Y, Z, t, norm, dist = self._hits(ii, lam_f, tau_f, g_f, invf_f, frame)
        cosi = np.abs(gg) / norm
        fp = t / F32(self.f_mean) / np.sqrt(np.maximum(cosi, F32(0.02)))
        fld = self.scene.field
        mx = (X - F32(fld.origin[0])) / F32(fld.cell)
        my = (Y - F32(fld.origin[1])) / F32(fld.cell)
        vals = remap_flat(fld.data, mx, my, cv2.INTER_LINEAR, (W.FAR, W.FAR, 0.0, W.FAR))
        rid = remap_flat(fld.road, mx, my, cv2.INTER_NEAREST, 0.0).astype(np.int64)
        fl, fd, fs, fj = vals[:, 0], vals[:, 1], vals[:, 2], vals[:, 3]
        rt = self.road_tab
        hw, lanes, lw, sw = rt["hw"][rid], rt["lanes"][rid], rt["lw"][rid], rt["sw"][rid]
        center, verge, cross = rt["center"][rid], rt["verge"][rid], rt["cross"][rid]
        fpc = np.maximum(fp, F32(1e-3))
        # zones across the road
        curb_w = np.where(sw > 0, F32(0.18), F32(0.0))
        e1 = _step(hw - fd, fpc)
        e2 = _step(hw + curb_w - fd, fpc)
        e3 = _step(hw + sw - fd, fpc)
        n1 = self._noise(X, Y, fpc, 0.02)
        n2 = self._noise(X, Y, fpc, 0.17, 37.0)
        tone = (F32(1.0) + F32(0.22) * n1) * (F32(1.0) + F32(0.18) * n2)
        al = np.abs(fl)
        # markings
        jf = np.clip((fj - hw - F32(1.0)) * F32(0.5), 0.0, 1.0)
        dash9 = _periodic(fs, 9.0, 3.0, fpc)
        m = np.where(center == W.CENTER_DASHED, _pulse(al, F32(0.0), F32(0.06), fpc) * dash9, F32(0.0))
        m = np.maximum(m, np.where(center == W.CENTER_DOUBLE, _pulse(al, F32(0.17), F32(0.06), fpc), F32(0.0)))
        m = np.maximum(m, np.where(lanes > 1, _pulse(al, lw, F32(0.07), fpc) * _periodic(fs, 12.0, 4.0, fpc),
                                   F32(0.0)))
        m = np.maximum(m, np.where(center != W.CENTER_NONE, _pulse(al, lanes * lw + F32(0.12), F32(0.08), fpc),
                                   F32(0.0)))
        m *= jf
        zebra = cross * _pulse(fj, hw + sw + F32(2.2), F32(1.5), fpc) * _periodic(fl, 1.0, 0.5, fpc) * \
            _step(lanes * lw - al, fpc)
        m = np.clip(np.maximum(m, zebra), 0.0, 1.0) * (F32(0.85) + F32(0.15) * n2)
        asph = ASPHALT[None, :] * (tone * np.where(al > lanes * lw + F32(0.2), F32(0.93), F32(1.0)))[:, None]
        asph = asph + (PAINT[None, :] - asph) * m[:, None]
        curb = CURB[None, :] * (F32(1.0) + F32(0.1) * n1)[:, None]
        joints = np.maximum(_periodic(fs, 0.6, 0.025, fpc), _periodic(fl, 0.6, 0.025, fpc))
        pav = PAVING[None, :] * ((F32(1.0) + F32(0.15) * n1) * (F32(1.0) - F32(0.35) * joints)
                                 * (F32(1.0) + F32(0.12) * n2))[:, None]
        vcol = VERGES[verge]
        g1 = self._noise(Y, X, fpc, 0.025, 11.0)
        vtone = np.where(verge == W.VERGE_GRASS, (F32(1.0) + F32(0.38) * g1) * (F32(1.0) + F32(0.3) * n2),
                         (F32(1.0) + F32(0.25) * g1) * (F32(1.0) + F32(0.15) * n2))
        vjoint = np.where(verge == W.VERGE_PAVING,
                          F32(1.0) - F32(0.3) * np.maximum(_periodic(X, 1.2, 0.03, fpc), _periodic(Y, 1.2, 0.03, fpc)),
                          F32(1.0))
        vcol = vcol * (vtone * vjoint)[:, None]
        col = (asph * e1[:, None] + curb * (e2 - e1)[:, None] + pav * (e3 - e2)[:, None]
               + vcol * (F32(1.0) - e3)[:, None])
        shade = F32(AMBIENT + SUN * max(self.sun[2], 0.0))
        col = self._haze(col * shade, dist)
        return col, t

    def _boxes(self, ii, bid, lam_f, tau_f, g_f, invf_f, frame):
        lam, tu, gg, X, Y, Z, t, norm, dist = self._hits(ii, lam_f, tau_f, g_f, invf_f, frame)
        b = self.b
        bx, by = b["x"][bid].astype(F32), b["y"][bid].astype(F32)
        cb, sb = b["cos"][bid].astype(F32), b["sin"][bid].astype(F32)
        ha, hb = b["ha"][bid].astype(F32), b["hb"][bid].astype(F32)
        z0, z1 = b["z0"][bid].astype(F32), b["z1"][bid].astype(F32)
        mat = b["mat"][bid]
        colour = b["colour"][bid].astype(F32)
        prm = b["params"][bid].astype(F32)
        rx, ry = X - bx, Y - by
        pa = rx * cb + ry * sb
        pb = -rx * sb + ry * cb
        ea = ha - np.abs(pa)
        eb = hb - np.abs(pb)
        et = z1 - Z
        eo = Z - z0
        face = np.argmin(np.stack([ea, eb, et, eo]), axis=0)      # 0: a-face, 1: b-face, 2: top, 3: bottom
        sa_ = np.where(pa >= 0, F32(1.0), F32(-1.0))
        sb_ = np.where(pb >= 0, F32(1.0), F32(-1.0))
        nx = np.where(face == 0, sa_ * cb, np.where(face == 1, -sb_ * sb, F32(0.0)))
        ny = np.where(face == 0, sa_ * sb, np.where(face == 1, sb_ * cb, F32(0.0)))
        nz = np.where(face == 2, F32(1.0), np.where(face == 3, F32(-1.0), F32(0.0)))
        # texture coordinates: along the face from its left corner, and height
        u = np.where(face == 0, hb + sa_ * pb, np.where(face == 1, ha - sb_ * pa, pa))
        v = np.where(face >= 2, pb, Z)
        wf = np.where(face == 0, F32(2.0) * hb, F32(2.0) * ha)
        dn = np.abs(nx * (tu * F32(frame[1][0]) + F32(frame[2][0])) + ny * (tu * F32(frame[1][1]) + F32(frame[2][1]))
                    + nz * gg) / norm
        fp = np.maximum(t / F32(self.f_mean) / np.sqrt(np.maximum(dn, F32(0.03))), F32(1e-3))
        off = self.b_off[bid]
        mt = self.mat_tex
        tex_fine, tex_coarse = mt[mat, 0], mt[mat, 1]
        n1 = self.tex.sample((u + off) / tex_fine, (v + F32(3.0) * off) / tex_fine, fp / tex_fine)
        n2 = self.tex.sample((v - off) / tex_coarse, (u + off) / tex_coarse, fp / tex_coarse)
        tone = (F32(1.0) + mt[mat, 2] * n1) * (F32(1.0) + mt[mat, 3] * n2)
        col = colour * tone[:, None]
        # windows on facades and houses
        sub = np.flatnonzero(((mat == W.MAT_FACADE) | (mat == W.MAT_HOUSE)) & (face < 2))
        if sub.size:
            col[sub] = self._windows(col[sub], u[sub], Z[sub], wf[sub], fp[sub], z1[sub], prm[sub], mat[sub], n2[sub])
        sub = np.flatnonzero(mat == W.MAT_CAR)
        if sub.size:
            h = (z1 - z0)[sub]
            Zs, fps = Z[sub], fp[sub]
            band = _pulse(Zs, z0[sub] + F32(0.78) * h, F32(0.14) * h, fps) * (face[sub] < 2)
            low = _step(F32(0.3) - Zs, fps)
            dark = np.clip(np.maximum(band, low), 0.0, 1.0)
            cs = col[sub]
            col[sub] = cs + (GLASS[None, :] * F32(0.7) - cs) * dark[:, None]
        top_bld = ((mat == W.MAT_FACADE) | (mat == W.MAT_HOUSE)) & (face >= 2)
        col = np.where(top_bld[:, None], col * F32(0.55), col)
        ndl = np.maximum(nx * F32(self.sun[0]) + ny * F32(self.sun[1]) + nz * F32(self.sun[2]), F32(0.0))
        ao = F32(1.0) - F32(0.25) * np.exp(-np.maximum(Z, F32(0.0)) * F32(2.0))
        shade = (F32(AMBIENT) + F32(SUN) * ndl) * ao
        col = self._haze(col * shade[:, None], dist)
        return col, t

    def _windows(self, col, u, Z, wf, fp, z1, prm, mat, n2):
        period, floor_h, frac, ground_h = prm[:, 0], prm[:, 1], prm[:, 2], prm[:, 3]
        ncol = np.maximum(np.floor(wf / period), F32(1.0))
        pp = wf / ncol
        um = u - np.floor(u / pp) * pp
        wx = _pulse(um, F32(0.5) * pp, F32(0.5) * frac * pp, fp)
        zz = Z - ground_h
        zm = zz - np.floor(zz / floor_h) * floor_h
        wz = _pulse(zm, F32(0.55) * floor_h, F32(0.25) * floor_h, fp) * _step(zz, fp) * _step(z1 - F32(0.7) - Z, fp)
        facade = mat == W.MAT_FACADE
        sx = _pulse(um, F32(0.5) * pp, F32(0.4) * pp, fp)
        sz = _pulse(Z, F32(0.5) * (ground_h - F32(0.3)) + F32(0.3), F32(0.5) * (ground_h - F32(0.9)), fp)
        door = _pulse(u, F32(0.5) * wf, F32(0.5), fp) * _pulse(Z, F32(1.05), F32(1.05), fp)
        extra = np.where(facade, sx * sz, door)
        win = np.clip(np.maximum(wx * wz, extra), 0.0, 1.0)
        glass = GLASS[None, :] * (F32(1.0) + F32(0.25) * n2)[:, None]
        return col + (glass - col) * win[:, None]

    def _cylinders(self, ii, cid, lam_f, tau_f, g_f, invf_f, frame):
        lam, tu, gg, X, Y, Z, t, norm, dist = self._hits(ii, lam_f, tau_f, g_f, invf_f, frame)
        c = self.c
        cx, cy, r = c["x"][cid].astype(F32), c["y"][cid].astype(F32), c["r"][cid].astype(F32)
        z0, z1 = c["z0"][cid].astype(F32), c["z1"][cid].astype(F32)
        mat = c["mat"][cid]
        colour = c["colour"][cid].astype(F32)
        rx, ry = (X - cx) / r, (Y - cy) / r
        rad = np.sqrt(rx * rx + ry * ry)
        side = np.abs(rad - F32(1.0)) * r < np.minimum(np.abs(Z - z1), np.abs(Z - z0))
        nx = np.where(side, rx / np.maximum(rad, F32(1e-6)), F32(0.0))
        ny = np.where(side, ry / np.maximum(rad, F32(1e-6)), F32(0.0))
        nz = np.where(side, F32(0.0), np.where(np.abs(Z - z1) < np.abs(Z - z0), F32(1.0), F32(-1.0)))
        dn = np.abs(nx * (tu * F32(frame[1][0]) + F32(frame[2][0])) + ny * (tu * F32(frame[1][1]) + F32(frame[2][1]))
                    + nz * gg) / norm
        fp = np.maximum(t / F32(self.f_mean) / np.sqrt(np.maximum(dn, F32(0.05))), F32(1e-3))
        off = self.c_off[cid]
        u = X * F32(0.8) + Y * F32(0.6) + off
        v = Z + (Y * F32(0.8) - X * F32(0.6)) * F32(0.5)
        mt = self.mat_tex
        tf, tc = mt[mat, 0], mt[mat, 1]
        bark = mat == W.MAT_BARK
        n1 = self.tex.sample(np.where(bark, u * F32(3.0), u) / tf, np.where(bark, v * F32(0.4), v) / tf, fp / tf)
        n2 = self.tex.sample(v / tc, u / tc, fp / tc)
        tone = (F32(1.0) + mt[mat, 2] * n1) * (F32(1.0) + mt[mat, 3] * n2)
        col = colour * tone[:, None]
        ndl = np.maximum(nx * F32(self.sun[0]) + ny * F32(self.sun[1]) + nz * F32(self.sun[2]), F32(0.0))
        shade = F32(AMBIENT) + F32(SUN) * ndl
        shade = np.where(mat == W.MAT_FOLIAGE, shade * (F32(0.75) + F32(0.25) * np.clip((Z - z0) / (z1 - z0), 0, 1)),
                         shade)
        col = self._haze(col * shade[:, None], dist)
        return col, t


__all__ = ["RenderParams", "Renderer", "MipAtlas", "noise_tile"]
