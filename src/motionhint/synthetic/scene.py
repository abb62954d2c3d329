"""The solids of a sequence placed along its roads (:func:`build_scene`), and the world's params section.

Building blocks and houses (boxes), parked cars (boxes), poles and signs, trees (a trunk and a crown, both
vertical cylinders), hedges, barriers and forest edges. Objects never overlap a road, a sidewalk or each other.
All randomness comes from the ``numpy.random.Generator`` passed in: the same generator state gives the same scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from motionhint.synthetic.ground import FIELD_D, FIELD_J, GroundField, build_ground_field
from motionhint.synthetic.layout import Layout
from motionhint.synthetic.roads import CENTER_BARRIER, STYLES, Road, RoadStyle

__all__ = ["Scene", "WorldParams", "build_scene", "MATERIAL_NAMES"]

# ---------------------------------------------------------------------------------------------------------------
# the objects
# ---------------------------------------------------------------------------------------------------------------

MAT_FACADE, MAT_HOUSE, MAT_CAR, MAT_CONCRETE, MAT_METAL, MAT_BARK, MAT_FOLIAGE, MAT_SIGN, MAT_HEDGE, MAT_WOOD = \
    range(1, 11)
MATERIAL_NAMES = {MAT_FACADE: "facade", MAT_HOUSE: "house", MAT_CAR: "car", MAT_CONCRETE: "concrete",
                  MAT_METAL: "metal", MAT_BARK: "bark", MAT_FOLIAGE: "foliage", MAT_SIGN: "sign",
                  MAT_HEDGE: "hedge", MAT_WOOD: "wood"}

_FACADE_COLOURS = np.array([[0.78, 0.72, 0.62], [0.70, 0.55, 0.45], [0.62, 0.62, 0.60], [0.80, 0.78, 0.70],
                            [0.55, 0.42, 0.35], [0.72, 0.66, 0.52], [0.66, 0.70, 0.74], [0.84, 0.80, 0.74]])
_CAR_COLOURS = np.array([[0.75, 0.75, 0.78], [0.15, 0.15, 0.17], [0.55, 0.08, 0.07], [0.10, 0.20, 0.45],
                         [0.85, 0.85, 0.82], [0.35, 0.36, 0.38], [0.20, 0.35, 0.20], [0.60, 0.55, 0.40]])


@dataclass
class Scene:
    """The solids of a sequence and its ground field.

    Boxes: centre ``(bx, by)``, unit axis ``(bcos, bsin)`` of half extent ``ha`` (the other axis has
    ``hb``), vertical range ``[z0, z1]``, material, colour ``[Nb, 3]`` and four material parameters
    ``bp [Nb, 4]``. Cylinders: centre, radius, ``[z0, z1]``, material and colour.
    """

    field: GroundField
    road_styles: np.ndarray        # [R] style index of each road
    boxes: dict[str, np.ndarray]
    cylinders: dict[str, np.ndarray]
    sun: np.ndarray                # unit vector towards the sun (map frame)

    @property
    def num_boxes(self) -> int:
        return int(len(self.boxes["x"]))

    @property
    def num_cylinders(self) -> int:
        return int(len(self.cylinders["x"]))


@dataclass(frozen=True)
class WorldParams:
    """Densities and sizes of the procedural world (see ``synthesize.world`` in params.yaml)."""

    field_cell: float = 1.0
    building_gap: float = 0.18      # probability of a gap after a building of a city block
    tree_spacing: float = 14.0      # mean spacing of trees along residential and country roads, m
    pole_spacing: float = 32.0      # mean spacing of street lamps, m
    view_distance: float = 220.0    # objects farther than this from the route are not placed

    def validate(self, where: str) -> None:
        from motionhint.config import require

        require(0.25 <= self.field_cell <= 4.0, f"{where}.field_cell", f"must be in [0.25, 4] m, got {self.field_cell}")
        require(0.0 <= self.building_gap <= 1.0, f"{where}.building_gap",
                f"must be a probability in [0, 1], got {self.building_gap}")
        for name in ("tree_spacing", "pole_spacing"):
            require(getattr(self, name) >= 2.0, f"{where}.{name}", f"must be >= 2 m, got {getattr(self, name)}")
        require(self.view_distance >= 30.0, f"{where}.view_distance", f"must be >= 30 m, got {self.view_distance}")


class _Placer:
    def __init__(self, field: GroundField, styles: np.ndarray, route: np.ndarray, view: float):
        from scipy import ndimage

        self.field = field
        self.clear = np.array([STYLES[s].clearance for s in styles])
        self.half = np.array([STYLES[s].half_width for s in styles])
        H, W = field.road.shape
        self.occ_cell = 0.5
        self.occ = np.zeros((int(H * field.cell / self.occ_cell) + 2, int(W * field.cell / self.occ_cell) + 2),
                            dtype=bool)
        # cells (4 m) within the view distance of the route
        self.near_cell = 4.0
        nh = int(H * field.cell / self.near_cell) + 2
        nw = int(W * field.cell / self.near_cell) + 2
        mask = np.ones((nh, nw), dtype=bool)
        ij = np.floor((route - field.origin[None]) / self.near_cell).astype(np.int64)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < nw) & (ij[:, 1] >= 0) & (ij[:, 1] < nh)
        mask[ij[ok, 1], ij[ok, 0]] = False
        self.near = (ndimage.distance_transform_edt(mask) * self.near_cell) < view
        self.view = view
        self.boxes: list[tuple] = []
        self.cyls: list[tuple] = []

    _grids: dict = {}

    def _footprint(self, cx, cy, c, s, ha, hb, step=0.4):
        na = max(2, int(math.ceil(2 * ha / step)) + 1)
        nb = max(2, int(math.ceil(2 * hb / step)) + 1)
        key = (na, nb)
        g = self._grids.get(key)
        if g is None:
            U, V = np.meshgrid(np.linspace(-1, 1, na), np.linspace(-1, 1, nb), indexing="ij")
            g = self._grids[key] = (U.ravel(), V.ravel())
        U, V = g[0] * ha, g[1] * hb
        return np.stack([cx + U * c - V * s, cy + U * s + V * c], axis=1)

    def _occ_idx(self, pts):
        ij = np.floor((pts - self.field.origin[None]) * (1.0 / self.occ_cell)).astype(np.int64)
        np.clip(ij[:, 0], 0, self.occ.shape[1] - 1, out=ij[:, 0])
        np.clip(ij[:, 1], 0, self.occ.shape[0] - 1, out=ij[:, 1])
        return ij

    def near_route(self, x, y) -> bool:
        i = int((y - self.field.origin[1]) // self.near_cell)
        j = int((x - self.field.origin[0]) // self.near_cell)
        if 0 <= i < self.near.shape[0] and 0 <= j < self.near.shape[1]:
            return bool(self.near[i, j])
        return False

    def free(self, pts, extra: float = 0.0, on_road_ok: bool = False) -> bool:
        ij = self._occ_idx(pts)
        if self.occ[ij[:, 1], ij[:, 0]].any():
            return False
        if on_road_ok:
            return True
        vals, rid = self.field.sample(pts)
        return bool(np.all(vals[:, FIELD_D] >= self.clear[rid] + extra))

    def mark(self, pts):
        ij = self._occ_idx(pts)
        self.occ[ij[:, 1], ij[:, 0]] = True

    def box(self, cx, cy, c, s, ha, hb, z0, z1, mat, colour, params=(0.0, 0.0, 0.0, 0.0), *, check=True,
            on_road_ok=False, extra=0.0, mark=True) -> bool:
        if not self.near_route(cx, cy):
            return False
        pts = self._footprint(cx, cy, c, s, ha, hb)
        if check and not self.free(pts, extra, on_road_ok):
            return False
        if mark:
            self.mark(pts)
        self.boxes.append((cx, cy, c, s, ha, hb, z0, z1, mat, *colour, *params))
        return True

    def cyl(self, cx, cy, r, z0, z1, mat, colour, *, check=True, on_road_ok=False, extra=0.0, mark=True) -> bool:
        if not self.near_route(cx, cy):
            return False
        pts = np.array([[cx, cy]]) + r * _RING
        if check and not self.free(pts, extra, on_road_ok):
            return False
        if mark:
            self.mark(pts)
        self.cyls.append((cx, cy, r, z0, z1, mat, *colour))
        return True


_RING = np.concatenate([[[0.0, 0.0]], np.stack([np.cos(np.arange(8) * math.pi / 4),
                                                 np.sin(np.arange(8) * math.pi / 4)], axis=1)])


def _jitter(rng, colour, amount=0.06):
    return tuple(np.clip(np.asarray(colour) * (1.0 + amount * rng.standard_normal(3)), 0.02, 0.98))


def _side_frames(road: Road, s: np.ndarray, side: float, offset: float):
    """Point ``offset`` metres to the ``side`` (+1 left, -1 right) of the road at arc length ``s[0]``."""
    x, y, tx, ty = road.frame1(float(s[0]))
    nx, ny = -ty * side, tx * side
    return np.array([[x + offset * nx, y + offset * ny]]), np.array([[tx, ty]]), np.array([[nx, ny]])


def _place_buildings(pl: _Placer, rng, road: Road, st: RoadStyle, kind: str, wp: WorldParams):
    for side in (1.0, -1.0):
        s = float(rng.uniform(0.0, 10.0))
        while s < road.length:
            if kind == "urban":
                w = float(rng.uniform(9.0, 28.0))
                depth = float(rng.uniform(9.0, 16.0))
                height = float(rng.uniform(8.0, 24.0))
                setback = float(rng.uniform(0.0, 1.2))
                gap = float(rng.uniform(3.0, 14.0)) if rng.random() < wp.building_gap else float(rng.uniform(0.0, 0.6))
                mat = MAT_FACADE
                colour = _jitter(rng, _FACADE_COLOURS[rng.integers(len(_FACADE_COLOURS))])
                params = (float(rng.uniform(2.2, 3.4)), float(rng.uniform(2.9, 3.4)), float(rng.uniform(0.35, 0.6)),
                          float(rng.uniform(3.2, 4.5)))   # window period, floor height, window fraction, ground floor
            elif kind == "houses":
                w = float(rng.uniform(8.0, 14.0))
                depth = float(rng.uniform(7.0, 11.0))
                height = float(rng.uniform(4.5, 8.0))
                setback = float(rng.uniform(4.0, 10.0))
                gap = float(rng.uniform(4.0, 14.0))
                mat = MAT_HOUSE
                colour = _jitter(rng, _FACADE_COLOURS[rng.integers(len(_FACADE_COLOURS))])
                params = (float(rng.uniform(2.6, 4.0)), float(rng.uniform(2.7, 3.0)), float(rng.uniform(0.3, 0.45)),
                          float(rng.uniform(2.7, 3.0)))
            else:   # sparse farm buildings
                if rng.random() < 0.8:
                    s += float(rng.uniform(40.0, 160.0))
                    continue
                w = float(rng.uniform(10.0, 24.0))
                depth = float(rng.uniform(8.0, 14.0))
                height = float(rng.uniform(4.0, 9.0))
                setback = float(rng.uniform(6.0, 25.0))
                gap = float(rng.uniform(20.0, 80.0))
                mat = MAT_HOUSE if rng.random() < 0.6 else MAT_WOOD
                colour = _jitter(rng, _FACADE_COLOURS[rng.integers(len(_FACADE_COLOURS))])
                params = (float(rng.uniform(3.0, 5.0)), float(rng.uniform(2.8, 3.2)), float(rng.uniform(0.2, 0.35)),
                          float(rng.uniform(2.8, 3.2)))
            sc = s + 0.5 * w
            if sc > road.length:
                break
            off = st.clearance + setback + 0.5 * depth
            p, t, nrm = _side_frames(road, np.array([sc]), side, off)
            ok = pl.box(p[0, 0], p[0, 1], t[0, 0], t[0, 1], 0.5 * w, 0.5 * depth, 0.0, height, mat, colour, params)
            if ok and kind == "houses":
                # a hedge in front of some plots, a tree in the yard
                if rng.random() < 0.5:
                    ph, _, _ = _side_frames(road, np.array([sc]), side, st.clearance + 0.6)
                    pl.box(ph[0, 0], ph[0, 1], t[0, 0], t[0, 1], 0.5 * w + 1.0, 0.35, 0.0,
                           float(rng.uniform(0.9, 1.5)), MAT_HEDGE, _jitter(rng, (0.16, 0.30, 0.12), 0.15))
            s += w + gap


def _place_street_furniture(pl: _Placer, rng, road: Road, st: RoadStyle, kind: str, wp: WorldParams):
    for side in (1.0, -1.0):
        # parked cars in the parking strip
        if st.parked_cars > 0:
            s = float(rng.uniform(0.0, 8.0))
            while s < road.length:
                van = rng.random() < 0.12
                L = float(rng.uniform(5.0, 6.0)) if van else float(rng.uniform(3.9, 4.8))
                if rng.random() < st.parked_cars:
                    sc = s + 0.5 * L
                    p, t, _ = _side_frames(road, np.array([sc]), side, st.lanes * st.lane_width + 0.5 * st.parking + 0.05)
                    vals, rid = pl.field.sample(p)
                    junction_clear = vals[0, FIELD_J] > st.half_width + st.sidewalk + 9.0
                    own = abs(vals[0, FIELD_D] - (st.lanes * st.lane_width + 0.5 * st.parking + 0.05)) < 0.6
                    if junction_clear and own:
                        hgt = float(rng.uniform(2.0, 2.5)) if van else float(rng.uniform(1.35, 1.6))
                        colour = _jitter(rng, _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))], 0.04)
                        pl.box(p[0, 0], p[0, 1], t[0, 0], t[0, 1], 0.5 * L, 0.5 * float(rng.uniform(1.7, 1.9)),
                               0.0, hgt, MAT_CAR, colour, (1.0 if van else 0.0, 0.0, 0.0, 0.0), on_road_ok=True)
                s += L + float(rng.uniform(0.7, 5.0)) + (float(rng.uniform(6.0, 25.0)) if rng.random() < 0.15 else 0.0)
        # lamp posts and signs
        s = float(rng.uniform(0.0, wp.pole_spacing))
        while s < road.length:
            off = st.half_width + (0.45 if st.sidewalk > 0 else 1.2)
            p, t, nrm = _side_frames(road, np.array([s]), side, off)
            vals, rid = pl.field.sample(p)
            if vals[0, FIELD_D] >= pl.half[rid[0]] + 0.3 and vals[0, FIELD_J] > 6.0:
                h = float(rng.uniform(5.5, 8.0))
                if pl.cyl(p[0, 0], p[0, 1], float(rng.uniform(0.08, 0.13)), 0.0, h, MAT_METAL, (0.45, 0.46, 0.48),
                          on_road_ok=True):
                    if rng.random() < 0.3:
                        plate = (0.85, 0.85, 0.85) if rng.random() < 0.4 else ((0.1, 0.25, 0.6) if rng.random() < 0.5
                                                                               else (0.75, 0.1, 0.08))
                        q = p[0] - 0.12 * nrm[0]
                        pl.box(q[0], q[1], t[0, 0], t[0, 1], 0.35, 0.03, 2.1, 2.75, MAT_SIGN, plate, check=False,
                               mark=False)
            s += float(rng.uniform(0.7, 1.3)) * wp.pole_spacing
        # trees
        if kind in ("houses", "sparse", "urban"):
            s = float(rng.uniform(0.0, wp.tree_spacing))
            spacing = wp.tree_spacing * (2.5 if kind == "urban" else 1.0)
            while s < road.length:
                if kind == "urban":
                    off = st.half_width + 0.6 * st.sidewalk
                    ok_road = True
                elif kind == "houses":
                    off = st.half_width + st.sidewalk + float(rng.uniform(1.0, 3.0))
                    ok_road = False
                else:
                    off = st.half_width + float(rng.uniform(2.5, 14.0))
                    ok_road = False
                p, _, _ = _side_frames(road, np.array([s]), side, off)
                vals, rid = pl.field.sample(p)
                if vals[0, FIELD_D] >= pl.half[rid[0]] + 0.5 and vals[0, FIELD_J] > 8.0:
                    _tree(pl, rng, p[0, 0], p[0, 1], small=(kind == "urban"), on_road_ok=ok_road)
                s += float(rng.uniform(0.5, 1.5)) * spacing


def _tree(pl: _Placer, rng, x, y, small=False, on_road_ok=False) -> bool:
    r_t = float(rng.uniform(0.12, 0.22))
    h_t = float(rng.uniform(2.2, 3.2))
    r_c = float(rng.uniform(1.2, 2.0) if small else rng.uniform(1.5, 3.0))
    h_c = h_t + float(rng.uniform(2.5, 5.5))
    if not pl.cyl(x, y, r_t, 0.0, h_t + 0.5, MAT_BARK, _jitter(rng, (0.30, 0.22, 0.15), 0.1),
                  on_road_ok=on_road_ok, mark=False):
        return False
    pl.mark(np.array([[x, y]]) + 0.5 * r_c * _RING)
    pl.cyl(x, y, r_c, h_t, h_c, MAT_FOLIAGE, _jitter(rng, (0.18, 0.34, 0.12), 0.15), check=False, mark=False)
    return True


def _place_roadside(pl: _Placer, rng, road: Road, st: RoadStyle, kind: str, wp: WorldParams):
    """Highways and country roads: barriers, guard rails, forest edges and tree rows."""
    if st.center == CENTER_BARRIER:
        s = 0.0
        while s < road.length:
            L = min(8.0, road.length - s)
            p, t, _ = _side_frames(road, np.array([s + 0.5 * L]), 1.0, 0.0)
            pl.box(p[0, 0], p[0, 1], t[0, 0], t[0, 1], 0.5 * L + 0.02, 0.3, 0.0, 0.85, MAT_CONCRETE,
                   (0.62, 0.62, 0.60), check=False, mark=False)
            s += L
        s = float(rng.uniform(0.0, 40.0))
        while s < road.length:
            p, t, _ = _side_frames(road, np.array([s]), 1.0, 0.0)
            pl.cyl(p[0, 0], p[0, 1], 0.12, 0.85, 9.0, MAT_METAL, (0.5, 0.5, 0.52), check=False, mark=False)
            s += float(rng.uniform(45.0, 60.0))
    for side in (1.0, -1.0):
        if kind == "highway":
            s = 0.0
            while s < road.length:
                L = min(6.0, road.length - s)
                p, t, _ = _side_frames(road, np.array([s + 0.5 * L]), side, st.half_width + 0.6)
                pl.box(p[0, 0], p[0, 1], t[0, 0], t[0, 1], 0.5 * L + 0.02, 0.12, 0.45, 0.8, MAT_METAL,
                       (0.70, 0.71, 0.72), check=False, mark=False)
                s += L
        # forest edges / noise walls: long blocks away from the road
        s = float(rng.uniform(0.0, 60.0))
        while s < road.length:
            L = float(rng.uniform(20.0, 70.0))
            if rng.random() < (0.65 if kind == "highway" else 0.45):
                depth = float(rng.uniform(8.0, 20.0))
                off = st.half_width + float(rng.uniform(8.0, 35.0)) + 0.5 * depth
                p, t, _ = _side_frames(road, np.array([s + 0.5 * L]), side, off)
                pl.box(p[0, 0], p[0, 1], t[0, 0], t[0, 1], 0.5 * L, 0.5 * depth, 0.0, float(rng.uniform(7.0, 16.0)),
                       MAT_HEDGE, _jitter(rng, (0.13, 0.24, 0.10), 0.15), extra=2.0)
            s += L + float(rng.uniform(10.0, 80.0))
        # single trees near the road
        s = float(rng.uniform(0.0, wp.tree_spacing))
        while s < road.length:
            off = st.half_width + float(rng.uniform(3.0, 9.0))
            p, _, _ = _side_frames(road, np.array([s]), side, off)
            _tree(pl, rng, p[0, 0], p[0, 1])
            s += float(rng.uniform(0.6, 2.5)) * wp.tree_spacing


def build_scene(layout: Layout, rng: np.random.Generator, wp: WorldParams = WorldParams()) -> Scene:
    """Ground field and objects for ``layout``."""
    styles = np.array([r.style for r in layout.roads], dtype=np.int64)
    fld = build_ground_field(layout.roads, layout.junctions, cell=wp.field_cell)
    pl = _Placer(fld, styles, layout.route, wp.view_distance)
    kind = {"urban": "urban", "residential": "houses", "loop": "houses", "country": "sparse",
            "straight": "sparse", "highway": "highway"}[layout.character]
    for road in layout.roads:
        st = STYLES[road.style]
        rk = kind
        if st.name == "urban_side" and layout.character in ("residential", "loop"):
            rk = "urban" if rng.random() < 0.5 else "houses"
        if st.name == "country_side":
            rk = "sparse"
        if rk in ("urban", "houses", "sparse"):
            _place_buildings(pl, rng, road, st, rk, wp)
            _place_street_furniture(pl, rng, road, st, rk, wp)
        if rk in ("highway", "sparse") and st.name != "country_side":
            _place_roadside(pl, rng, road, st, rk, wp)
    b = np.array(pl.boxes, dtype=np.float64).reshape(-1, 16)
    c = np.array(pl.cyls, dtype=np.float64).reshape(-1, 9)
    boxes = {"x": b[:, 0], "y": b[:, 1], "cos": b[:, 2], "sin": b[:, 3], "ha": b[:, 4], "hb": b[:, 5],
             "z0": b[:, 6], "z1": b[:, 7], "mat": b[:, 8].astype(np.int64), "colour": b[:, 9:12],
             "params": b[:, 12:16]}
    cylinders = {"x": c[:, 0], "y": c[:, 1], "r": c[:, 2], "z0": c[:, 3], "z1": c[:, 4],
                 "mat": c[:, 5].astype(np.int64), "colour": c[:, 6:9]}
    az = float(rng.uniform(0, 2 * math.pi))
    el = math.radians(float(rng.uniform(30.0, 60.0)))
    sun = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    return Scene(fld, styles, boxes, cylinders, sun)
