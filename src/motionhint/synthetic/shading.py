"""Shading of the procedural world: Lambertian with a fixed sun and ambient term and a light haze, so a surface
looks the same from every frame; two octaves of the noise texture at unrelated scales and angles; the road's zones,
markings, façade windows and paving joints as box-filtered analytic patterns (:mod:`.textures`)."""

from __future__ import annotations

import math

import numpy as np

from motionhint.synthetic.ground import FAR
from motionhint.synthetic.raster import remap_flat
from motionhint.synthetic.roads import CENTER_DASHED, CENTER_DOUBLE, CENTER_NONE, VERGE_GRASS, VERGE_PAVING
from motionhint.synthetic.scene import (MAT_BARK, MAT_CAR, MAT_CONCRETE, MAT_FACADE, MAT_FOLIAGE, MAT_HEDGE, MAT_HOUSE,
                                        MAT_METAL, MAT_SIGN, MAT_WOOD)
from motionhint.synthetic.textures import F32, box_dashed, box_periodic, box_pulse, box_step

__all__ = ["SurfaceShading", "AMBIENT", "SUN"]

MAT_TEX = {   # material -> (texel size m, unused, contrast of the noise)
    MAT_FACADE: (0.02, 0.0, 0.24),
    MAT_HOUSE: (0.02, 0.0, 0.2),
    MAT_CAR: (0.012, 0.0, 0.07),
    MAT_CONCRETE: (0.015, 0.0, 0.25),
    MAT_METAL: (0.01, 0.0, 0.1),
    MAT_BARK: (0.006, 0.0, 0.45),
    MAT_FOLIAGE: (0.012, 0.0, 0.55),
    MAT_SIGN: (0.01, 0.0, 0.05),
    MAT_HEDGE: (0.014, 0.0, 0.55),
    MAT_WOOD: (0.01, 0.0, 0.32),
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


class SurfaceShading:
    """The colour and depth of what each ray hits: the shading half of :class:`~.render.Renderer` (its state:
    ``p``, ``tex``, ``scene``, ``sun``, the road, box and cylinder tables; set up by ``Renderer.__init__``)."""

    # --- shading of each kind of surface ------------------------------------------------------------------------
    def _hits(self, ii, lam_f, tau_f, g_f, invf_f, frame):
        C, rh, fh, cz, stack = frame
        lam, tu, gg, ivf = np.take(stack, ii, axis=1)
        dx = tu * F32(rh[0])
        dx += F32(fh[0])
        dy = tu * F32(rh[1])
        dy += F32(fh[1])
        X = lam * dx
        X += F32(C[0])
        Y = lam * dy
        Y += F32(C[1])
        Z = lam * gg
        Z += F32(cz)
        t = lam * ivf
        norm = np.sqrt(tu * tu + gg * gg + F32(1.0))
        return lam, gg, X, Y, Z, t, norm, dx, dy

    def _finish(self, col, light, dist):
        """``col * light`` with the haze of ``dist`` metres of air (``col [n, 3]``, ``light``, ``dist`` ``[n]``)."""
        f = np.exp(dist * F32(-1.0 / self.p.haze_distance))
        col *= (light * f)[:, None]
        col += HAZE[None, :] * (F32(1.0) - f)[:, None]
        return col

    def _noise(self, u, v, fp, texel):
        inv = F32(1.0 / texel)
        return self.tex.sample(u * inv, v * inv, fp * inv)

    def _sky(self, tu, gg, fh):
        norm = np.sqrt(tu * tu + F32(1.0) + gg * gg)
        el = np.sqrt(np.clip(gg / norm, 0.0, 1.0))
        # the horizontal direction of each ray in the map frame: a seamless cloud coordinate
        psi = math.atan2(fh[1], fh[0])
        az = F32(psi) - np.arctan(tu)
        n = self.tex_period
        u = az * F32(n * 3 / (2 * math.pi))
        v = el * F32(n * 0.8)
        level = int(np.clip(round(math.log2(max(6.0 * n / (2 * math.pi) / self.f_mean, 1.0))), 0,
                            self.tex.levels - 1))
        cloud = self.tex.sample_level(u, v, level)
        w = el[:, None]
        col = SKY_HORIZON[None, :] + (SKY_ZENITH - SKY_HORIZON)[None, :] * w
        c = (np.clip(cloud * F32(0.5) + F32(0.1), 0.0, 1.0) * (F32(0.25) + F32(0.5) * el))[:, None]
        col += (F32(0.93) - col) * c
        return col

    def _ground(self, ii, lam_f, tau_f, g_f, invf_f, frame):
        import cv2

        lam, gg, X, Y, Z, t, norm, _, _ = self._hits(ii, lam_f, tau_f, g_f, invf_f, frame)
        dist = lam * norm
        fp = np.maximum(t * F32(1.0 / self.f_mean) / np.sqrt(np.maximum(np.abs(gg) / norm, F32(0.02))), F32(1e-3))
        fld = self.scene.field
        mx = (X - F32(fld.origin[0])) * F32(1.0 / fld.cell)
        my = (Y - F32(fld.origin[1])) * F32(1.0 / fld.cell)
        vals = remap_flat(fld.data, mx, my, cv2.INTER_LINEAR, (FAR, FAR, 0.0, FAR))
        rid = remap_flat(fld.road, mx, my, cv2.INTER_NEAREST, 0.0).astype(np.int64)
        fl, fd, fs, fj = vals[:, 0], vals[:, 1], vals[:, 2], vals[:, 3]
        hw, lanes, lw, sw, curb_w, verge, center, cross = np.take(self.road_cols, rid, axis=1)
        # zones across the road: asphalt | curb | sidewalk | verge, box-filtered
        e1 = box_step(hw - fd, fp)
        e2 = box_step(hw + curb_w - fd, fp)
        e3 = box_step(hw + sw - fd, fp)
        n1 = self._noise(X, Y, fp, 0.02)
        tone = F32(1.0) + F32(0.3) * n1
        grass = verge == VERGE_GRASS
        col = self.verge_col[verge.astype(np.int64)] * (tone + grass * (F32(0.25) * n1))[:, None]
        jf = np.ones_like(tone)
        paving = np.flatnonzero((e3 > e1) | (verge == VERGE_PAVING) & (e3 < 1))
        if paving.size:
            j = paving
            in_side = e3[j] > e1[j]
            per = np.where(in_side, F32(0.6), F32(1.2))
            fpj = fp[j]
            a = np.where(in_side, fs[j], X[j])
            b = np.where(in_side, fl[j], Y[j])
            jf[j] = F32(1.0) - F32(0.35) * np.maximum(box_periodic(a, per, F32(0.025), fpj),
                                                      box_periodic(b, per, F32(0.025), fpj))
            col[j] *= np.where(grass[j], F32(1.0), jf[j])[:, None]
        side = np.flatnonzero(e3 > e1)
        if side.size:
            j = side
            tj = tone[j]
            col[j] = (col[j] * (F32(1.0) - e3[j])[:, None] + PAVING[None, :] * (tj * jf[j] * (e3[j] - e2[j]))[:, None]
                      + CURB[None, :] * (tj * (e2[j] - e1[j]))[:, None])
        road = np.flatnonzero(e1 > 0)
        if road.size:
            j = road
            fpj = fp[j]
            al = np.abs(fl[j])
            lw_j, lanes_j, hw_j = lw[j], lanes[j], hw[j]
            fs_j, fj_j, c_j = fs[j], fj[j], center[j]
            edge = lanes_j * lw_j
            m = box_dashed((c_j == CENTER_DASHED) * box_pulse(al, F32(0.0), F32(0.06), fpj), fs_j, 9.0, 3.0, fpj)
            np.maximum(m, (c_j == CENTER_DOUBLE) * box_pulse(al, F32(0.17), F32(0.06), fpj), out=m)
            np.maximum(m, box_dashed((lanes_j > 1) * box_pulse(al, lw_j, F32(0.07), fpj), fs_j, 12.0, 4.0, fpj), out=m)
            np.maximum(m, (c_j != CENTER_NONE) * box_pulse(al, edge + F32(0.12), F32(0.08), fpj), out=m)
            m *= np.clip((fj_j - hw_j - F32(1.0)) * F32(0.5), 0.0, 1.0)
            zebra = box_dashed(cross[j] * box_pulse(fj_j, hw_j + sw[j] + F32(2.2), F32(1.5), fpj) * box_step(edge - al, fpj),
                            fl[j], 1.0, 0.5, fpj)
            m = np.clip(np.maximum(m, zebra), 0.0, 1.0)
            tj = tone[j] * np.where(al > edge + F32(0.2), F32(0.93), F32(1.0))
            asph = ASPHALT[None, :] * tj[:, None]
            asph += (PAINT[None, :] * (F32(0.9) + F32(0.1) * tone[j])[:, None] - asph) * m[:, None]
            e = e1[j][:, None]
            col[j] = col[j] * (F32(1.0) - e) + asph * e
        col = self._finish(col, F32(AMBIENT + SUN * max(self.sun[2], 0.0)), dist)
        return col, t

    def _boxes(self, ii, bid, lam_f, tau_f, g_f, invf_f, frame):
        lam, gg, X, Y, Z, t, norm, dx, dy = self._hits(ii, lam_f, tau_f, g_f, invf_f, frame)
        dist = lam * norm
        bt = np.take(self.box_cols, bid, axis=1)
        bx, by, cb, sb, ha, hb, z0, z1 = bt[:8]
        mat = self.b_mat[bid]
        rx, ry = X - bx, Y - by
        pa = rx * cb + ry * sb
        pb = ry * cb - rx * sb
        ea = ha - np.abs(pa)
        eb = hb - np.abs(pb)
        et = z1 - Z
        eo = Z - z0
        fa = (ea <= eb) & (ea <= et) & (ea <= eo)                 # the face of normal +-a
        fb = ~fa & (eb <= et) & (eb <= eo)                        # the face of normal +-b
        cap = ~(fa | fb)
        ft = cap & (et <= eo)                                     # roof (else bottom)
        sa_ = np.sign(pa) + (pa == 0)
        sb_ = np.sign(pb) + (pb == 0)
        nx = fa * sa_ * cb - fb * sb_ * sb
        ny = fa * sa_ * sb + fb * sb_ * cb
        nz = ft.astype(F32) - (cap & ~ft)
        u = np.where(fa, hb + sa_ * pb, np.where(fb, ha - sb_ * pa, pa))
        v = np.where(cap, pb, Z)
        dn = np.abs(nx * dx + ny * dy + nz * gg) / norm
        fp = np.maximum(t * F32(1.0 / self.f_mean) / np.sqrt(np.maximum(dn, F32(0.03))), F32(1e-3))
        off = bt[15]
        itx = self.mat_itx[mat]
        n1 = self.tex.sample((u + off) * itx, (v + F32(3.0) * off) * itx, fp * itx)
        col = bt[8:11].T * (F32(1.0) + self.mat_con[mat] * n1)[:, None]
        # windows on facades and houses, glass and wheels on cars
        sub = np.flatnonzero(((mat == MAT_FACADE) | (mat == MAT_HOUSE)) & ~cap)
        if sub.size:
            wf = np.where(fa[sub], hb[sub], ha[sub]) * F32(2.0)
            col[sub] = self._windows(col[sub], u[sub], Z[sub], wf, fp[sub], z1[sub], bt[11:15, sub], mat[sub],
                                     n1[sub])
        sub = np.flatnonzero(mat == MAT_CAR)
        if sub.size:
            h = (z1 - z0)[sub]
            Zs, fps = Z[sub], fp[sub]
            band = box_pulse(Zs, z0[sub] + F32(0.78) * h, F32(0.14) * h, fps) * ~cap[sub]
            dark = np.clip(np.maximum(band, box_step(F32(0.3) - Zs, fps)), 0.0, 1.0)
            cs = col[sub]
            col[sub] = cs + (GLASS[None, :] * F32(0.7) - cs) * dark[:, None]
        sub = np.flatnonzero(cap & ((mat == MAT_FACADE) | (mat == MAT_HOUSE)))
        if sub.size:
            col[sub] *= F32(0.55)
        ndl = np.maximum(nx * F32(self.sun[0]) + ny * F32(self.sun[1]) + nz * F32(self.sun[2]), F32(0.0))
        light = (F32(AMBIENT) + F32(SUN) * ndl) * (F32(1.0) - F32(0.25) * np.exp(np.maximum(Z, F32(0.0)) * F32(-2.0)))
        return self._finish(col, light, dist), t

    def _windows(self, col, u, Z, wf, fp, z1, prm, mat, n1):
        period, floor_h, frac, ground_h = prm
        ncol = np.maximum(np.floor(wf / period), F32(1.0))
        pp = wf / ncol
        um = u - np.floor(u / pp) * pp
        wx = box_pulse(um, F32(0.5) * pp, F32(0.5) * frac * pp, fp)
        zz = Z - ground_h
        zm = zz - np.floor(zz / floor_h) * floor_h
        wz = box_pulse(zm, F32(0.55) * floor_h, F32(0.25) * floor_h, fp) * box_step(zz, fp) * box_step(z1 - F32(0.7) - Z, fp)
        facade = mat == MAT_FACADE
        sx = box_pulse(um, F32(0.5) * pp, F32(0.4) * pp, fp)
        sz = box_pulse(Z, F32(0.5) * (ground_h - F32(0.3)) + F32(0.3), F32(0.5) * (ground_h - F32(0.9)), fp)
        door = box_pulse(u, F32(0.5) * wf, F32(0.5), fp) * box_pulse(Z, F32(1.05), F32(1.05), fp)
        extra = np.where(facade, sx * sz, door)
        win = np.clip(np.maximum(wx * wz, extra), 0.0, 1.0)
        glass = GLASS[None, :] * (F32(1.0) + F32(0.25) * n1)[:, None]
        return col + (glass - col) * win[:, None]

    def _cylinders(self, ii, cid, lam_f, tau_f, g_f, invf_f, frame):
        lam, gg, X, Y, Z, t, norm, dx, dy = self._hits(ii, lam_f, tau_f, g_f, invf_f, frame)
        dist = lam * norm
        ct = np.take(self.cyl_cols, cid, axis=1)
        cx, cy, r, z0, z1 = ct[:5]
        mat = self.c_mat[cid]
        rx, ry = (X - cx) / r, (Y - cy) / r
        rad = np.sqrt(rx * rx + ry * ry)
        dtop, dbot = np.abs(Z - z1), np.abs(Z - z0)
        side = np.abs(rad - F32(1.0)) * r < np.minimum(dtop, dbot)
        irad = side / np.maximum(rad, F32(1e-6))
        nx = rx * irad
        ny = ry * irad
        nz = (~side) * np.where(dtop < dbot, F32(1.0), F32(-1.0))
        dn = np.abs(nx * dx + ny * dy + nz * gg) / norm
        fp = np.maximum(t * F32(1.0 / self.f_mean) / np.sqrt(np.maximum(dn, F32(0.05))), F32(1e-3))
        off = ct[8]
        u = X * F32(0.8) + Y * F32(0.6) + off
        v = Z + (Y * F32(0.8) - X * F32(0.6)) * F32(0.5)
        itx = self.mat_itx[mat]
        bark = (mat == MAT_BARK).astype(F32)
        n1 = self.tex.sample(u * (F32(1.0) + F32(2.0) * bark) * itx, v * (F32(1.0) - F32(0.6) * bark) * itx, fp * itx)
        col = ct[5:8].T * (F32(1.0) + self.mat_con[mat] * n1)[:, None]
        ndl = np.maximum(nx * F32(self.sun[0]) + ny * F32(self.sun[1]) + nz * F32(self.sun[2]), F32(0.0))
        light = F32(AMBIENT) + F32(SUN) * ndl
        fol = mat == MAT_FOLIAGE
        light = light * (F32(1.0) - fol * (F32(0.25) - F32(0.25) * np.clip((Z - z0) / (z1 - z0), 0, 1)))
        return self._finish(col, light, dist), t
