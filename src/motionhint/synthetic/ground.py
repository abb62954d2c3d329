"""The ground field: a raster over the road network the renderer samples to draw the road surface.

:class:`GroundField` holds, for every ground point, the signed lateral offset from the nearest road centreline,
the distance to it, the arc length along it, the distance to the nearest junction and the nearest road's index.
The renderer samples it bilinearly to draw asphalt, markings, curbs, sidewalks and verges analytically.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from motionhint.synthetic.raster import remap_flat
from motionhint.synthetic.roads import Road

__all__ = ["GroundField", "build_ground_field", "FAR", "FIELD_L", "FIELD_D", "FIELD_S", "FIELD_J"]

# ---------------------------------------------------------------------------------------------------------------
# the ground field
# ---------------------------------------------------------------------------------------------------------------

FIELD_L, FIELD_D, FIELD_S, FIELD_J = 0, 1, 2, 3
FAR = 1.0e4


@dataclass
class GroundField:
    """Raster ``[H, W, 4]`` float32 of (signed lateral offset, distance, arc length, junction distance) and
    ``road [H, W]`` float32 (nearest road index), cell ``(i, j)`` centred at ``origin + (j, i) * cell``."""

    origin: np.ndarray
    cell: float
    data: np.ndarray
    road: np.ndarray

    def sample(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bilinear field values ``[K, 4]`` and nearest road index ``[K]`` at points ``xy [K, 2]``."""
        import cv2


        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if len(xy) == 1:
            v, r = self.sample1(float(xy[0, 0]), float(xy[0, 1]))
            return np.array([v]), np.array([r], dtype=np.int64)
        mx = (xy[:, 0] - self.origin[0]) / self.cell
        my = (xy[:, 1] - self.origin[1]) / self.cell
        if len(xy) <= 256:                       # a few points: plain numpy is faster than OpenCV
            H, W = self.road.shape
            inside = (mx >= 0) & (my >= 0) & (mx <= W - 1) & (my <= H - 1)
            x = np.clip(mx, 0, W - 1.000001)
            y = np.clip(my, 0, H - 1.000001)
            i, j = y.astype(np.int64), x.astype(np.int64)
            wy, wx = (y - i)[:, None], (x - j)[:, None]
            d = self.data
            vals = ((d[i, j] * (1 - wx) + d[i, j + 1] * wx) * (1 - wy)
                    + (d[i + 1, j] * (1 - wx) + d[i + 1, j + 1] * wx) * wy).astype(np.float64)
            vals[~inside] = (FAR, FAR, 0.0, FAR)
            rid = self.road[np.rint(y).astype(np.int64), np.rint(x).astype(np.int64)].astype(np.int64)
            rid[~inside] = 0
            return vals, rid
        vals = remap_flat(self.data, mx, my, cv2.INTER_LINEAR, (FAR, FAR, 0.0, FAR))
        rid = remap_flat(self.road, mx, my, cv2.INTER_NEAREST, 0.0)
        return vals.reshape(-1, 4).astype(np.float64), rid.reshape(-1).astype(np.int64)


    def sample1(self, x: float, y: float) -> tuple[tuple[float, float, float, float], int]:
        """:meth:`sample` at one point, in plain Python."""
        H, W = self.road.shape
        fx = (x - self.origin[0]) / self.cell
        fy = (y - self.origin[1]) / self.cell
        if not (0.0 <= fx <= W - 1 and 0.0 <= fy <= H - 1):
            return (FAR, FAR, 0.0, FAR), 0
        j = min(int(fx), W - 2)
        i = min(int(fy), H - 2)
        wx, wy = fx - j, fy - i
        q = self.data[i:i + 2, j:j + 2].tolist()
        vals = tuple((q[0][0][k] * (1 - wx) + q[0][1][k] * wx) * (1 - wy) + (q[1][0][k] * (1 - wx) + q[1][1][k] * wx) * wy
                     for k in range(4))
        return vals, int(self.road[int(round(fy)), int(round(fx))])


def build_ground_field(roads: list[Road], junctions: np.ndarray, cell: float = 1.0,
                       margin: float = 40.0) -> GroundField:
    """Rasterise the network: exact offsets from the nearest centreline segment at every cell centre."""
    from scipy import ndimage

    allp = np.concatenate([r.points for r in roads])
    lo = np.floor((allp.min(axis=0) - margin) / cell) * cell
    hi = np.ceil((allp.max(axis=0) + margin) / cell) * cell
    W = int(round((hi[0] - lo[0]) / cell)) + 1
    H = int(round((hi[1] - lo[1]) / cell)) + 1
    # mark the cells under centreline samples with the sample's (road, index)
    owner = np.full((H, W), -1, dtype=np.int64)
    offsets = np.cumsum([0] + [len(r.points) for r in roads])
    for k, r in enumerate(roads):
        ij = np.round((r.points - lo[None]) / cell).astype(np.int64)
        owner[ij[:, 1], ij[:, 0]] = offsets[k] + np.arange(len(r.points))
    _, (ii, jj) = ndimage.distance_transform_edt(owner < 0, return_indices=True)
    nearest = owner[ii, jj]                                   # global sample index
    road_of = np.searchsorted(offsets, nearest, side="right") - 1
    local = nearest - offsets[road_of]
    # exact projection onto the segment starting at that sample
    pts = np.concatenate([r.points for r in roads])
    nxt = np.concatenate([np.concatenate([r.points[1:], r.points[-1:] + (r.points[-1:] - r.points[-2:-1])])
                          for r in roads])
    s_all = np.concatenate([r.s for r in roads])
    length = np.array([r.length for r in roads])
    gx = lo[0] + np.arange(W) * cell
    gy = lo[1] + np.arange(H) * cell
    px = np.broadcast_to(gx[None, :], (H, W))
    py = np.broadcast_to(gy[:, None], (H, W))
    a = pts[nearest]
    t = nxt[nearest] - a
    t /= np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-9)
    rx, ry = px - a[..., 0], py - a[..., 1]
    along = rx * t[..., 0] + ry * t[..., 1]
    lat = t[..., 0] * ry - t[..., 1] * rx                    # positive: left of the road's direction
    s = s_all[nearest] + along
    # beyond a road's ends the distance is to the end point
    L = length[road_of]
    before = np.maximum(-s, 0.0)
    after = np.maximum(s - L, 0.0)
    dist = np.sqrt(lat * lat + (before + after) ** 2)
    del local
    if len(junctions):
        jmask = np.ones((H, W), dtype=bool)
        ij = np.round((np.asarray(junctions) - lo[None]) / cell).astype(np.int64)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
        jmask[ij[ok, 1], ij[ok, 0]] = False
        jd = ndimage.distance_transform_edt(jmask) * cell if ok.any() else np.full((H, W), FAR)
    else:
        jd = np.full((H, W), FAR)
    data = np.stack([lat, dist, s, jd], axis=-1).astype(np.float32)
    return GroundField(lo.astype(np.float64), float(cell), np.ascontiguousarray(data),
                       road_of.astype(np.float32))
