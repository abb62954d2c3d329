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

Shading (:mod:`.shading`) is Lambertian with a fixed sun and ambient term and a light haze, so a surface looks the same
from every frame. Textures (:mod:`.textures`) are procedural: a tileable multi-scale noise tile with its mip pyramid,
sampled trilinearly at the level that matches each pixel's footprint (no aliasing at a distance), two
octaves at unrelated scales and angles; markings, windows and paving joints are box-filtered analytic
patterns. A 0.5 px Gaussian (the optics) softens the geometric edges.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from motionhint.synthetic.roads import STYLES
from motionhint.synthetic.scene import Scene
from motionhint.synthetic.shading import MAT_TEX, VERGES, SurfaceShading
from motionhint.synthetic.textures import F32, mip_atlas

__all__ = ["RenderParams", "Renderer"]


@dataclass(frozen=True)
class RenderParams:
    """Renderer settings (``synthesize.render`` in params.yaml)."""

    far: float = 350.0              # solids farther than this are not drawn (the haze hides them)
    haze_distance: float = 180.0    # e-folding distance of the haze, m
    box_layers: int = 6             # candidate boxes per column block
    cylinder_layers: int = 4        # candidate cylinders per column block
    column_block: int = 4           # image columns sharing one candidate list
    column_chunks: int = 6          # the image width is cast in this many chunks (each with its own row range)
    min_pixels: float = 0.5         # solids narrower than this on screen are not drawn
    blur_sigma: float = 0.5         # optical blur, px (0: none)
    texture_size: int = 1024        # noise tile size (power of two)

    def validate(self, where: str) -> None:
        from motionhint.config import require

        require(self.far > 10, f"{where}.far", f"must be > 10 m, got {self.far}")
        require(self.haze_distance > 0, f"{where}.haze_distance", f"must be > 0, got {self.haze_distance}")
        require(1 <= self.box_layers <= 32, f"{where}.box_layers", f"must be in 1..32, got {self.box_layers}")
        require(0 <= self.cylinder_layers <= 32, f"{where}.cylinder_layers",
                f"must be in 0..32, got {self.cylinder_layers}")
        require(1 <= self.column_block <= 64, f"{where}.column_block", f"must be in 1..64, got {self.column_block}")
        require(1 <= self.column_chunks <= 64, f"{where}.column_chunks",
                f"must be in 1..64, got {self.column_chunks}")
        require(self.min_pixels >= 0, f"{where}.min_pixels", f"must be >= 0, got {self.min_pixels}")
        require(0 <= self.blur_sigma <= 3, f"{where}.blur_sigma", f"must be in [0, 3], got {self.blur_sigma}")
        n = self.texture_size
        require(64 <= n <= 4096 and n & (n - 1) == 0, f"{where}.texture_size",
                f"must be a power of two in 64..4096, got {n}")


# ---------------------------------------------------------------------------------------------------------------
# the renderer: set-up, candidate selection, ray casting (shading: motionhint.synthetic.shading)
# ---------------------------------------------------------------------------------------------------------------

class Renderer(SurfaceShading):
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
        self.tex = mip_atlas(params.texture_size, texture_seed)
        self.tex_period = float(params.texture_size)
        b, c = scene.boxes, scene.cylinders
        self.b = {k: np.asarray(v) for k, v in b.items()}
        self.c = {k: np.asarray(v) for k, v in c.items()}
        st = [STYLES[s] for s in scene.road_styles] or [STYLES[0]]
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
        self.nb = (self.W + params.column_block - 1) // params.column_block
        self.col_of = np.tile(np.arange(self.W), self.H)
        nbx = len(self.b["x"])
        self.box_rows = np.zeros((nbx, 16), dtype=F32)
        if nbx:
            self.box_rows[:, :8] = np.stack([self.b[k] for k in ("x", "y", "cos", "sin", "ha", "hb", "z0", "z1")], 1)
            self.box_rows[:, 8:11] = self.b["colour"]
            self.box_rows[:, 11:15] = self.b["params"]
            self.box_rows[:, 15] = (np.arange(nbx) * 7.31) % 97.0
        self.b_mat = self.b["mat"].astype(np.int64)
        ncy = len(self.c["x"])
        self.cyl_rows = np.zeros((ncy, 9), dtype=F32)
        if ncy:
            self.cyl_rows[:, :5] = np.stack([self.c[k] for k in ("x", "y", "r", "z0", "z1")], 1)
            self.cyl_rows[:, 5:8] = self.c["colour"]
            self.cyl_rows[:, 8] = (np.arange(ncy) * 5.17) % 89.0
        self.c_mat = self.c["mat"].astype(np.int64)
        self.box_cols = np.ascontiguousarray(self.box_rows.T)
        self.cyl_cols = np.ascontiguousarray(self.cyl_rows.T)
        self.road_rows = np.stack([self.road_tab["hw"], self.road_tab["lanes"], self.road_tab["lw"], self.road_tab["sw"],
                                   np.where(self.road_tab["sw"] > 0, 0.18, 0.0), self.road_tab["verge"],
                                   self.road_tab["center"], self.road_tab["cross"]], 1).astype(F32)
        self.road_cols = np.ascontiguousarray(self.road_rows.T)
        self.verge_col = VERGES
        cw = max(64, -(-self.W // params.column_chunks))
        self.chunks = [(c, min(c + cw, self.W)) for c in range(0, self.W, cw)]
        self.mat_tex = np.array([MAT_TEX.get(m, (0.02, 0.0, 0.2)) for m in range(12)], dtype=F32)
        self.mat_itx = (1.0 / self.mat_tex[:, 0]).astype(F32)
        self.mat_con = np.ascontiguousarray(self.mat_tex[:, 2])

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
        ymin = np.maximum(cy.min(axis=1), 0.0)
        return idx, lo, hi, dist, ymin, (xc, yc, ca, sa, ha, hb)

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
        ymin = np.maximum(yc - r, 0.0)
        return idx, lo, hi, dist, ymin, (xc, yc, r)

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

    # --- ray casting against the candidates ----------------------------------------------------------------
    def _rows(self, gmin, gmax, ymin, z0min, z1max, cz):
        """Rows (top to bottom: decreasing slope g) whose rays can reach a candidate set, as [r0, r1)."""
        ok = ~((gmin >= 0) & (cz + ymin * gmin > z1max))          # rays passing above everything
        if ymin > 1e-6:
            ok &= gmax >= -cz / ymin                               # rays reaching the ground before the nearest point
        if z0min > cz:
            ok &= gmax > 0                                         # floating solids above the camera need rising rays
        nz = np.flatnonzero(ok)
        if nz.size == 0:
            return 0, 0
        return int(nz[0]), int(nz[-1]) + 1

    def _cast_slots(self, sel, prm, shared, slot_base, fn):
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            self._cast_slots_(sel, prm, shared, slot_base, fn)

    def _cast_slots_(self, sel, prm, shared, slot_base, fn):
        tau, inv_g, best, slot, g_rows, cz = shared
        for k in range(sel.shape[0]):
            vk = sel[k] >= 0
            if not vk.any():
                continue
            for (a, b), (gmin, gmax) in zip(self.chunks, g_rows):
                vv = vk[a:b]
                if not vv.any():
                    continue
                cols = np.flatnonzero(vv)
                c0, c1 = a + int(cols[0]), a + int(cols[-1]) + 1
                sk = sel[k, c0:c1]
                good = sk >= 0
                si = np.maximum(sk, 0)
                sg = si[good]
                r0, r1 = self._rows(gmin, gmax, float(prm["ymin"][sg].min()), float(prm["z0"][sg].min()) + cz,
                                    float(prm["z1"][sg].max()) + cz, cz)
                if r1 <= r0:
                    continue
                fn(prm, si, ~good, tau[r0:r1, c0:c1], inv_g[r0:r1, c0:c1], best[r0:r1, c0:c1],
                   slot[r0:r1, c0:c1], np.int16(slot_base + k))

    @staticmethod
    def _box_slot(prm, si, bad, tk, igk, bk, sl, code):
        cak = np.where(bad, 0.0, prm["ca"][si]).astype(F32)
        sak = np.where(bad, 1.0, prm["sa"][si]).astype(F32)
        a1 = np.where(bad, -2.0, prm["a1"][si]).astype(F32)
        a2 = np.where(bad, -1.0, prm["a2"][si]).astype(F32)
        b1 = prm["b1"][si].astype(F32)
        b2 = prm["b2"][si].astype(F32)
        zk0 = prm["z0"][si].astype(F32)
        zk1 = prm["z1"][si].astype(F32)
        inv = F32(1.0) / (tk * cak + sak)
        l1 = a1 * inv
        l2 = a2 * inv
        lin = np.minimum(l1, l2)
        lout = np.maximum(l1, l2)
        inv = F32(1.0) / (cak - tk * sak)
        np.multiply(b1, inv, out=l1)
        np.multiply(b2, inv, out=l2)
        np.maximum(lin, np.minimum(l1, l2), out=lin)
        np.minimum(lout, np.maximum(l1, l2), out=lout)
        np.multiply(zk0, igk, out=l1)
        np.multiply(zk1, igk, out=l2)
        np.maximum(lin, np.minimum(l1, l2), out=lin)
        np.minimum(lout, np.maximum(l1, l2), out=lout)
        hit = lin < lout
        hit &= lin > 0
        hit &= lin < bk
        np.copyto(bk, lin, where=hit)
        np.copyto(sl, code, where=hit)

    @staticmethod
    def _cyl_slot(prm, si, bad, tk, igk, bk, sl, code):
        qx = np.where(bad, 0.0, prm["qx"][si]).astype(F32)
        qy = np.where(bad, 0.0, prm["qy"][si]).astype(F32)
        ck = np.where(bad, 1.0, prm["c"][si]).astype(F32)
        zk0 = prm["z0"][si].astype(F32)
        zk1 = prm["z1"][si].astype(F32)
        A = tk * tk
        A += F32(1.0)
        Bq = tk * qx
        Bq += qy
        disc = Bq * Bq
        disc -= A * ck
        hit = disc > 0
        np.maximum(disc, F32(0.0), out=disc)
        sq = np.sqrt(disc)
        iA = F32(1.0) / A
        lin = (Bq - sq) * iA
        lout = (Bq + sq) * iA
        q1 = zk0 * igk
        q2 = zk1 * igk
        np.maximum(lin, np.minimum(q1, q2), out=lin)
        np.minimum(lout, np.maximum(q1, q2), out=lout)
        hit &= lin < lout
        hit &= lin > 0
        hit &= lin < bk
        np.copyto(bk, lin, where=hit)
        np.copyto(sl, code, where=hit)

    # --- one frame --------------------------------------------------------------------------------------------
    def render(self, cam_to_map: np.ndarray, return_kind: bool = False):
        """RGB ``[H, W, 3]`` uint8 and depth ``[H, W]`` float32 metres (0 where the ray hits the sky).

        With ``return_kind`` also the surface hit by every pixel ``[H, W]`` int8: -1 sky, 0 ground,
        1 box, 2 cylinder, and the index of the solid (``[H, W]`` int64, -1 for sky and ground).
        """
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
        Df = (a[0] * U).astype(F32)[None, :] + (a[1] * V + a[2]).astype(F32)[:, None]
        inv_f = F32(1.0) / Df
        tau = (bb[0] * U).astype(F32)[None, :] + (bb[1] * V + bb[2]).astype(F32)[:, None]
        tau *= inv_f
        g = (cc[0] * U).astype(F32)[None, :] + (cc[1] * V + cc[2]).astype(F32)[:, None]
        g *= inv_f
        with np.errstate(divide="ignore"):
            inv_g = F32(1.0) / g
        cz = float(C[2])
        H, Wd = self.H, self.W
        ground = g < F32(-1e-7)
        best = inv_g * F32(-cz)
        best[~ground] = F32(np.inf)
        slot = ground.astype(np.int16) - np.int16(1)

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

        # per chunk of columns, the extreme ray slopes of every row (g is monotonic along rows and columns)
        chunks = self.chunks
        g_rows = [(np.minimum(g[:, a], g[:, b - 1]), np.maximum(g[:, a], g[:, b - 1])) for a, b in chunks]
        shared = (tau, inv_g, best, slot, g_rows, cz)

        Kb = p.box_layers
        box_cand = np.full((Kb, Wd), -1, dtype=np.int64)
        cb = self._cull_boxes(C, rh, fh)
        if cb is not None:
            idx, lo, hi, dist, ymin, (xc, yc, ca, sa, ha, hb) = cb
            sel = self._select(lo, hi, dist, blk_lo, blk_hi, Kb, p.min_pixels)
            sel = np.repeat(sel, B, axis=1)[:, :Wd]
            box_cand[:sel.shape[0]] = np.where(sel >= 0, idx[np.maximum(sel, 0)], -1)
            prm = {"ca": ca, "sa": sa, "a1": xc * ca + yc * sa - ha, "a2": xc * ca + yc * sa + ha,
                   "b1": -xc * sa + yc * ca - hb, "b2": -xc * sa + yc * ca + hb,
                   "z0": self.b["z0"][idx] - cz, "z1": self.b["z1"][idx] - cz, "ymin": ymin}
            self._cast_slots(sel, prm, shared, 1, self._box_slot)

        Kc = p.cylinder_layers
        cyl_cand = np.full((max(Kc, 1), Wd), -1, dtype=np.int64)
        cc_ = self._cull_cylinders(C, rh, fh)
        if cc_ is not None and Kc > 0:
            idx, lo, hi, dist, ymin, (xc, yc, r) = cc_
            sel = self._select(lo, hi, dist, blk_lo, blk_hi, Kc, p.min_pixels)
            sel = np.repeat(sel, B, axis=1)[:, :Wd]
            cyl_cand[:sel.shape[0]] = np.where(sel >= 0, idx[np.maximum(sel, 0)], -1)
            prm = {"qx": xc, "qy": yc, "c": xc * xc + yc * yc - r * r,
                   "z0": self.c["z0"][idx] - cz, "z1": self.c["z1"][idx] - cz, "ymin": ymin}
            self._cast_slots(sel, prm, shared, Kb + 1, self._cyl_slot)

        # --- shading ------------------------------------------------------------------------------------------
        img = np.empty((H * Wd, 3), dtype=F32)
        depth = np.zeros(H * Wd, dtype=F32)
        slot_f = slot.reshape(-1)
        lam_f = best.reshape(-1)
        tau_f = tau.reshape(-1)
        g_f = g.reshape(-1)
        invf_f = inv_f.reshape(-1)
        col_of = self.col_of
        frame = (C, rh, fh, cz, np.stack([lam_f, tau_f, g_f, invf_f]))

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

        import cv2

        rgb = cv2.convertScaleAbs(img.reshape(H, Wd, 3), alpha=255.0)
        if p.blur_sigma > 0:
            rgb = cv2.GaussianBlur(rgb, (0, 0), p.blur_sigma, borderType=cv2.BORDER_REFLECT)
        if not return_kind:
            return rgb, depth.reshape(H, Wd)
        kind = np.where(slot_f < 0, -1, np.where(slot_f == 0, 0, np.where(slot_f <= Kb, 1, 2))).astype(np.int8)
        solid = np.full(H * Wd, -1, dtype=np.int64)
        if bi.size:
            solid[bi] = bid
        if ci.size:
            solid[ci] = cid
        return rgb, depth.reshape(H, Wd), kind.reshape(H, Wd), solid.reshape(H, Wd)
