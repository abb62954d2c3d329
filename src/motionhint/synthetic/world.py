"""The procedural, static world of a synthetic sequence.

Everything lives in a *map frame*: X east, Y north, Z up, metres; the ground is the plane ``Z = 0``.

- :func:`plan_layout` lays out a road network and the vehicle's planned lane path on it. Urban,
  residential and loop sequences use a street grid (the route is a walk over its junctions with turns,
  slow-downs and stops); highway, country and straight sequences use one long road of straight pieces
  and circular arcs (with side roads for country roads). Along every route the speed follows the
  traffic (a smooth random fraction of the road's speed), the lane position wanders a little within the
  lane and multi-lane roads see lane changes.
- :class:`GroundField` is a raster over the network holding, for every ground point, the signed
  lateral offset from the nearest road centreline, the distance to it, the arc length along it, the
  distance to the nearest junction and the nearest road's index. The renderer samples it bilinearly to
  draw asphalt, markings, curbs, sidewalks and verges analytically.
- :func:`build_scene` places the solids along the roads: building blocks and houses (boxes), parked
  cars (boxes), poles and signs, trees (a trunk and a crown, both vertical cylinders), hedges, barriers
  and forest edges. Objects never overlap a road, a sidewalk or each other.

All randomness comes from the ``numpy.random.Generator`` passed in: the same generator state gives
the same world.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from motionhint.synthetic.raster import remap_flat

# ---------------------------------------------------------------------------------------------------------------
# road styles
# ---------------------------------------------------------------------------------------------------------------

VERGE_PAVING, VERGE_GRASS, VERGE_GRAVEL = 0, 1, 2
CENTER_NONE, CENTER_DASHED, CENTER_DOUBLE, CENTER_BARRIER = 0, 1, 2, 3


@dataclass(frozen=True)
class RoadStyle:
    """Cross-section and markings of a road (all widths in metres, per side of the centreline)."""

    name: str
    lanes: int              # lanes per direction
    lane_width: float
    parking: float          # asphalt beyond the edge line (parking strip or shoulder)
    sidewalk: float         # 0: no sidewalk (the verge starts at the asphalt edge)
    verge: int              # VERGE_*
    center: int             # CENTER_*
    speed: float            # cruise speed, m/s
    crossings: bool         # zebra crossings at junctions
    parked_cars: float      # probability that a parking slot holds a car

    @property
    def half_width(self) -> float:
        """Asphalt half width (centreline to curb)."""
        return self.lanes * self.lane_width + self.parking

    @property
    def clearance(self) -> float:
        """Distance from the centreline that objects must keep (asphalt, curb and sidewalk)."""
        return self.half_width + self.sidewalk + 0.3


STYLES: tuple[RoadStyle, ...] = (
    RoadStyle("urban_main", 2, 3.2, 2.2, 3.0, VERGE_PAVING, CENTER_DOUBLE, 13.0, True, 0.75),
    RoadStyle("urban_side", 1, 3.1, 2.1, 2.6, VERGE_PAVING, CENTER_DASHED, 11.5, True, 0.8),
    RoadStyle("residential", 1, 3.0, 2.0, 2.0, VERGE_GRASS, CENTER_NONE, 10.0, False, 0.45),
    RoadStyle("country", 1, 3.4, 0.6, 0.0, VERGE_GRASS, CENTER_DASHED, 13.5, False, 0.0),
    RoadStyle("highway", 2, 3.6, 2.6, 0.0, VERGE_GRASS, CENTER_BARRIER, 27.0, False, 0.0),
    RoadStyle("country_side", 1, 2.8, 0.3, 0.0, VERGE_GRAVEL, CENTER_NONE, 8.0, False, 0.0),
)
STYLE_INDEX = {s.name: i for i, s in enumerate(STYLES)}

CHARACTERS = ("urban", "residential", "loop", "highway", "country", "straight")


# ---------------------------------------------------------------------------------------------------------------
# polylines made of lines and arcs
# ---------------------------------------------------------------------------------------------------------------

@dataclass
class Road:
    """A road centreline, densely sampled (``points [M, 2]``, arc length ``s [M]``), and its style index."""

    points: np.ndarray
    style: int

    def __post_init__(self) -> None:
        p = np.asarray(self.points, dtype=np.float64)
        self.points = p
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self._s_list = None
        self._p_list = None

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def frame1(self, s: float) -> tuple[float, float, float, float]:
        """Position and unit tangent ``(x, y, tx, ty)`` at one arc length (clamped to the road)."""
        if self._s_list is None:
            self._s_list = self.s.tolist()
            self._p_list = self.points.tolist()
        s = min(max(float(s), 0.0), self.length)
        i = min(max(bisect.bisect_right(self._s_list, s) - 1, 0), len(self._s_list) - 2)
        (ax, ay), (bx, by) = self._p_list[i], self._p_list[i + 1]
        seg = max(self._s_list[i + 1] - self._s_list[i], 1e-9)
        w = (s - self._s_list[i]) / seg
        return ax + w * (bx - ax), ay + w * (by - ay), (bx - ax) / seg, (by - ay) / seg

    def frame_at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``[K, 2]`` and unit tangents ``[K, 2]`` at arc lengths ``s``."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        i = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 2)
        a, b = self.points[i], self.points[i + 1]
        seg = np.maximum(self.s[i + 1] - self.s[i], 1e-9)
        w = ((s - self.s[i]) / seg)[:, None]
        t = (b - a) / seg[:, None]
        return a + w * (b - a), t


def trace(start: np.ndarray, heading: float, pieces: list[tuple], step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample a chain of pieces ``("line", length)`` / ``("arc", radius, signed_angle)`` every ``step`` m.

    Returns points ``[M, 2]``, headings ``[M]`` and the index of the piece of each sample ``[M]``.
    A positive arc angle turns left (counter-clockwise).
    """
    pts, hds, idx = [np.asarray(start, dtype=np.float64)[None]], [np.array([heading])], [np.array([0])]
    p = np.asarray(start, dtype=np.float64).copy()
    h = float(heading)
    for k, piece in enumerate(pieces):
        if piece[0] == "line":
            length = float(piece[1])
            n = max(1, int(math.ceil(length / step)))
            t = np.arange(1, n + 1) * (length / n)
            d = np.array([math.cos(h), math.sin(h)])
            q = p[None] + t[:, None] * d[None]
            hh = np.full(n, h)
        else:
            radius, ang = float(piece[1]), float(piece[2])
            length = radius * abs(ang)
            n = max(1, int(math.ceil(length / step)))
            sgn = 1.0 if ang > 0 else -1.0
            centre = p + sgn * radius * np.array([-math.sin(h), math.cos(h)])
            hh = h + np.arange(1, n + 1) * (ang / n)
            q = centre[None] + sgn * radius * np.stack([np.sin(hh), -np.cos(hh)], axis=1)
        pts.append(q)
        hds.append(hh)
        idx.append(np.full(len(q), k))
        p = q[-1].copy()
        h = float(hh[-1])
    return np.concatenate(pts), np.concatenate(hds), np.concatenate(idx)


def _smooth_keys(s: np.ndarray, keys: list[tuple[float, float]]) -> np.ndarray:
    """Values at ``s`` from keypoints ``(s_k, v_k)``: constant outside, smoothstep between neighbours."""
    ks = np.array([k[0] for k in keys])
    kv = np.array([k[1] for k in keys])
    order = np.argsort(ks, kind="stable")
    ks, kv = ks[order], kv[order]
    i = np.clip(np.searchsorted(ks, s, side="right") - 1, 0, len(ks) - 1)
    j = np.minimum(i + 1, len(ks) - 1)
    span = np.maximum(ks[j] - ks[i], 1e-9)
    w = np.clip((s - ks[i]) / span, 0.0, 1.0)
    w = w * w * (3.0 - 2.0 * w)
    return np.where(j > i, kv[i] + (kv[j] - kv[i]) * w, kv[i])


# ---------------------------------------------------------------------------------------------------------------
# layouts
# ---------------------------------------------------------------------------------------------------------------

@dataclass
class Layout:
    """A road network and the vehicle's planned route on it."""

    character: str
    roads: list[Road]
    junctions: np.ndarray           # [J, 2] junction centres
    route: np.ndarray               # [M, 2] planned lane path (dense, ~0.25 m spacing)
    route_speed: np.ndarray         # [M] speed limit along the route, m/s
    stops: list[tuple[float, float]] = field(default_factory=list)   # (arc length of the stop, wait s)
    initial_speed: float = 0.0
    slowdowns: list[tuple[float, float]] = field(default_factory=list)   # (arc length, speed m/s) at junctions

    @property
    def route_s(self) -> np.ndarray:
        seg = np.linalg.norm(np.diff(self.route, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(seg)])


_GRID = {   # block spacing range (m), turn probabilities (left, right), stop probability, fillet radius
    "urban": ((40.0, 85.0), (0.36, 0.38), 0.12, 9.0),
    "residential": ((50.0, 105.0), (0.34, 0.38), 0.08, 10.0),
    "loop": ((60.0, 110.0), (0.0, 0.0), 0.08, 10.0),
}
GRID_TRAFFIC = (0.6, 1.05, (20.0, 80.0))   # traffic factor range and key spacing on the street grid, m
SLOWDOWN_P = 0.45            # probability of a slow-down at a junction the route goes straight through
SLOWDOWN_SPEED = (3.0, 7.5)  # m/s, its speed range


def traffic_factor(s: np.ndarray, rng: np.random.Generator, lo: float, hi: float,
                   spacing: tuple[float, float] = (30.0, 120.0)) -> np.ndarray:
    """A smooth random fraction ``[lo, hi]`` of the road's speed along arc lengths ``s``: the traffic."""
    keys = [(0.0, float(rng.uniform(lo, hi)))]
    while keys[-1][0] < float(s[-1]):
        keys.append((keys[-1][0] + float(rng.uniform(*spacing)), float(rng.uniform(lo, hi))))
    return _smooth_keys(s, keys)


def lane_wander(s: np.ndarray, rng: np.random.Generator, sigma: float = 0.18, limit: float = 0.35,
                spacing: tuple[float, float] = (12.0, 45.0)) -> np.ndarray:
    """A smooth random lateral offset (m) within the lane along arc lengths ``s``: the driver's line."""
    keys = [(0.0, 0.0)]
    while keys[-1][0] < float(s[-1]):
        keys.append((keys[-1][0] + float(rng.uniform(*spacing)),
                     float(np.clip(rng.normal(0.0, sigma), -limit, limit))))
    return _smooth_keys(s, keys)


def _grid_styles(character: str, n_lines: int, rng: np.random.Generator) -> list[int]:
    if character == "urban":
        main = rng.integers(0, 3)
        return [STYLE_INDEX["urban_main"] if (i - main) % 3 == 0 else STYLE_INDEX["urban_side"]
                for i in range(n_lines)]
    out = []
    for _ in range(n_lines):
        out.append(STYLE_INDEX["urban_side"] if rng.random() < 0.15 else STYLE_INDEX["residential"])
    return out


def _grid_layout(rng: np.random.Generator, character: str, length: float) -> Layout:
    (lo, hi), (p_left, p_right), p_stop, radius = _GRID[character]
    mean_block = 0.5 * (lo + hi)
    half = int(np.clip(math.ceil(math.sqrt(length / mean_block)) + 1, 2, 12))
    n = 2 * half + 1
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(lo, hi, n - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(lo, hi, n - 1))])
    xs -= xs[half]
    ys -= ys[half]
    sx = _grid_styles(character, n, rng)      # style of the vertical street x = xs[i]
    sy = _grid_styles(character, n, rng)      # style of the horizontal street y = ys[j]
    dirs = [(1, 0), (0, 1), (-1, 0), (0, -1)]

    def node(i, j):
        return np.array([xs[i], ys[j]])

    # a walk over the grid's junctions
    d = int(rng.integers(0, 4))
    i, j = half, half
    start = 0.5 * (node(i, j) + node(i + dirs[d][0], j + dirs[d][1]))
    i, j = i + dirs[d][0], j + dirs[d][1]
    nodes = [(i, j)]
    moves = [d]
    total = float(np.linalg.norm(node(i, j) - start))
    loop_w, loop_h = int(rng.integers(1, 3)), int(rng.integers(1, 3))
    loop_turn = 1 if rng.random() < 0.5 else -1
    loop_count = 0
    while total < length + 150.0:
        options = []
        for turn, prob in ((0, 1.0 - p_left - p_right), (1, p_left), (-1, p_right)):
            nd = (d + turn) % 4
            ni, nj = i + dirs[nd][0], j + dirs[nd][1]
            if 0 < ni < n - 1 and 0 < nj < n - 1:
                options.append((turn, prob, nd))
        if character == "loop":
            loop_count += 1
            limit = loop_w if d % 2 == moves[0] % 2 else loop_h
            want = loop_turn if loop_count >= limit else 0
            choice = next((o for o in options if o[0] == want), None) or options[0]
            if choice[0] != 0:
                loop_count = 0
        else:
            probs = np.array([max(o[1], 1e-3) for o in options])
            choice = options[int(rng.choice(len(options), p=probs / probs.sum()))]
        d = choice[2]
        i, j = i + dirs[d][0], j + dirs[d][1]
        total += float(np.linalg.norm(node(i, j) - node(*nodes[-1])))
        nodes.append((i, j))
        moves.append(d)

    # pieces of the route centreline: lines between junctions, arcs at turns
    corners = [start] + [node(a, b) for a, b in nodes]
    headings = [math.atan2(dirs[m][1], dirs[m][0]) for m in moves]
    turns = [0] + [(moves[k] - moves[k - 1] + 1) % 4 - 1 for k in range(1, len(moves))]   # +1 left, -1 right
    pieces: list[tuple] = []
    piece_style: list[int] = []
    piece_move: list[int] = []          # the move of a line piece, -1 for arcs
    for k in range(len(moves)):
        seg_len = float(np.linalg.norm(corners[k + 1] - corners[k]))
        e_in = radius if (k > 0 and turns[k] != 0) else 0.0
        e_out = radius if (k + 1 < len(moves) and turns[k + 1] != 0) else 0.0
        style = sx[nodes[k][0]] if moves[k] % 2 == 1 else sy[nodes[k][1]]
        pieces.append(("line", max(seg_len - e_in - e_out, 0.5)))
        piece_style.append(style)
        piece_move.append(k)
        if k + 1 < len(moves) and turns[k + 1] != 0:
            pieces.append(("arc", radius, turns[k + 1] * math.pi / 2))
            piece_style.append(style)
            piece_move.append(-1)
    pts, hds, pidx = trace(start, headings[0], pieces, 0.25)
    s_route = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    # lane offsets (negative: right of the centreline) with lane changes on two-lane streets
    keys: list[tuple[float, float]] = []
    lane = 0
    for q, k in enumerate(piece_move):
        if k < 0:
            continue
        sel = np.flatnonzero(pidx == q)
        a, b = float(s_route[sel[0]]), float(s_route[sel[-1]])
        st = STYLES[piece_style[q]]
        lane = min(lane, st.lanes - 1)
        keys.append((a + 2.0, -(lane + 0.5) * st.lane_width))
        if st.lanes > 1 and b - a > 100.0 and rng.random() < 0.8:
            c = float(rng.uniform(a + 45.0, b - 45.0))
            keys.append((c - 20.0, -(lane + 0.5) * st.lane_width))
            lane = 1 - lane
            keys.append((c + 20.0, -(lane + 0.5) * st.lane_width))
        nxt = turns[k + 1] if k + 1 < len(moves) else 0
        if st.lanes > 1 and nxt != 0:
            lane = 1 if nxt < 0 else 0      # outer lane before a right turn, inner lane before a left turn
            keys.append((max(b - 25.0, a + 3.0), keys[-1][1]))
        keys.append((b - 2.0, -(lane + 0.5) * st.lane_width))
    # the driver's line wanders on the straights and follows the lane through the turns
    on_line = (np.array(piece_move)[pidx] >= 0).astype(np.float64)
    ramp = np.ones(81) / 81.0                     # +-10 m at the route's 0.25 m spacing
    on_line = np.minimum(on_line, np.convolve(on_line, ramp, mode="same"))
    offsets = _smooth_keys(s_route, keys) + lane_wander(s_route, rng) * on_line
    left = np.stack([-np.sin(hds), np.cos(hds)], axis=1)
    route = pts + offsets[:, None] * left
    styles_along = np.array(piece_style)[pidx]
    speed = (np.array([STYLES[s].speed for s in styles_along]) * (0.9 + 0.15 * rng.random())
             * traffic_factor(s_route, rng, *GRID_TRAFFIC))

    # stops before some junctions
    stops: list[tuple[float, float]] = []
    slowdowns: list[tuple[float, float]] = []
    for k in range(len(moves) - 1):
        sj = _s_of_point(route, s_route, corners[k + 1])
        cross = STYLES[sx[nodes[k][0]] if moves[k] % 2 == 0 else sy[nodes[k][1]]]
        if rng.random() < p_stop:
            s_stop = sj - cross.half_width - cross.sidewalk - 3.0
            if s_stop > 20.0:
                stops.append((float(s_stop), float(rng.uniform(0.5, 2.5))))
                continue
        if turns[k + 1] == 0 and rng.random() < SLOWDOWN_P:
            slowdowns.append((float(sj - cross.half_width), float(rng.uniform(*SLOWDOWN_SPEED))))

    # the streets: grid lines over the route's bounding box plus a margin
    margin = 140.0
    bx0, by0 = route.min(axis=0) - margin
    bx1, by1 = route.max(axis=0) + margin
    roads: list[Road] = []
    ylo, yhi = max(by0, ys[0]), min(by1, ys[-1])
    xlo, xhi = max(bx0, xs[0]), min(bx1, xs[-1])
    for a in range(n):
        if bx0 <= xs[a] <= bx1:
            y = np.arange(ylo, yhi + 0.25, 0.5)
            roads.append(Road(np.stack([np.full_like(y, xs[a]), y], axis=1), sx[a]))
    for b in range(n):
        if by0 <= ys[b] <= by1:
            x = np.arange(xlo, xhi + 0.25, 0.5)
            roads.append(Road(np.stack([x, np.full_like(x, ys[b])], axis=1), sy[b]))
    jx, jy = np.meshgrid(xs[(xs >= bx0) & (xs <= bx1)], ys[(ys >= by0) & (ys <= by1)], indexing="ij")
    junctions = np.stack([jx.ravel(), jy.ravel()], axis=1)
    initial = 0.0 if rng.random() < 0.6 else float(speed[0]) * 0.8
    return Layout(character, roads, junctions, route, speed, stops, initial, slowdowns)


def _s_of_point(route: np.ndarray, s_route: np.ndarray, p: np.ndarray) -> float:
    return float(s_route[int(np.argmin(np.sum((route - p[None]) ** 2, axis=1)))])


_CURVY = {   # arc radius range, straight length range, arc angle range (deg), max |heading deviation| (deg), style
    "highway": ((300.0, 900.0), (60.0, 300.0), (10.0, 35.0), 70.0, "highway"),
    "country": ((40.0, 220.0), (20.0, 140.0), (20.0, 90.0), 100.0, "country"),
    "straight": ((1500.0, 4000.0), (300.0, 900.0), (1.0, 6.0), 10.0, "country"),
}


def _curvy_layout(rng: np.random.Generator, character: str, length: float) -> Layout:
    (r_lo, r_hi), (l_lo, l_hi), (a_lo, a_hi), max_dev, style_name = _CURVY[character]
    style = STYLE_INDEX[style_name]
    st = STYLES[style]
    h0 = float(rng.uniform(-math.pi, math.pi))
    pieces: list[tuple] = [("line", 60.0)]
    total, dev = 60.0, 0.0
    need = length + 400.0
    first = True
    while total < need:
        if rng.random() < (0.35 if first else 0.5):
            L = float(rng.uniform(l_lo, l_hi))
            pieces.append(("line", L))
            total += L
        else:
            R = float(rng.uniform(r_lo, r_hi))
            ang = math.radians(float(rng.uniform(a_lo, a_hi)))
            sgn = 1.0 if rng.random() < 0.5 else -1.0
            if abs(math.degrees(dev + sgn * ang)) > max_dev:
                sgn = -1.0 if dev > 0 else 1.0
            dev += sgn * ang
            pieces.append(("arc", R, sgn * ang))
            total += R * ang
        first = False
    # the road starts 60 m behind the start of the route, so that the first frames see road behind it
    back = np.array([math.cos(h0), math.sin(h0)])
    start = -60.0 * back
    centre, hds, _ = trace(start, h0, pieces, 0.25)
    s_c = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centre, axis=0), axis=1))])
    keys = [(0.0, -0.5 * st.lane_width)]
    lane = 0
    if st.lanes > 1:
        s = float(rng.uniform(80.0, 250.0))
        while s < s_c[-1]:
            keys.append((s, -(lane + 0.5) * st.lane_width))
            lane = 1 - lane
            dur = float(rng.uniform(50.0, 100.0))
            keys.append((s + dur, -(lane + 0.5) * st.lane_width))
            s += dur + float(rng.uniform(100.0, 400.0))
    offsets = _smooth_keys(s_c, keys) + lane_wander(s_c, rng)
    left = np.stack([-np.sin(hds), np.cos(hds)], axis=1)
    path = centre + offsets[:, None] * left
    keep = s_c >= 60.0
    route = path[keep]
    s_r = s_c[keep] - 60.0
    traffic = {"highway": (0.55, 1.1), "country": (0.55, 1.0), "straight": (0.65, 1.0)}[character]
    speed = st.speed * (0.85 + 0.15 * rng.random()) * traffic_factor(s_r, rng, *traffic, spacing=(60.0, 250.0))
    roads = [Road(centre[::2].copy(), style)]
    junctions = []
    slowdowns: list[tuple[float, float]] = []
    if character == "country":
        s = float(rng.uniform(120.0, 300.0))
        while s < s_c[-1] - 100.0:
            i = int(np.searchsorted(s_c, s))
            p, h = centre[i], hds[i]
            nrm = np.array([-math.sin(h), math.cos(h)])
            sides = [1.0, -1.0] if rng.random() < 0.35 else [1.0 if rng.random() < 0.5 else -1.0]
            for sg in sides:
                L = float(rng.uniform(60.0, 160.0))
                t = np.arange(0.0, L + 0.25, 0.5)
                roads.append(Road(p[None] + sg * t[:, None] * nrm[None], STYLE_INDEX["country_side"]))
            junctions.append(p)
            if s > 80.0 and rng.random() < SLOWDOWN_P:
                slowdowns.append((s - 60.0, float(rng.uniform(4.0, 9.0))))
            s += float(rng.uniform(180.0, 450.0))
    jn = np.array(junctions, dtype=np.float64).reshape(-1, 2)
    initial = float(speed[0]) * float(rng.uniform(0.7, 1.0))
    return Layout(character, roads, jn, route, speed, [], initial, slowdowns)


def top_speed(character: str) -> float:
    """An upper bound of the route speed (m/s) of a sequence of ``character``: the fastest road style it
    uses times the largest per-sequence and traffic factors."""
    names = {"urban": ("urban_main", "urban_side"), "residential": ("urban_side", "residential"),
             "loop": ("urban_side", "residential"), "highway": ("highway",), "country": ("country",),
             "straight": ("country",)}[character]
    return max(STYLES[STYLE_INDEX[n]].speed for n in names) * 1.1 * 1.05


def plan_layout(character: str, length: float, rng: np.random.Generator) -> Layout:
    """A road network and a planned route of at least ``length`` metres for a sequence of ``character``."""
    if character not in CHARACTERS:
        raise ValueError(f"unknown sequence character {character!r} (known: {', '.join(CHARACTERS)})")
    if character in _GRID:
        return _grid_layout(rng, character, length)
    return _curvy_layout(rng, character, length)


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


__all__ = ["RoadStyle", "STYLES", "CHARACTERS", "Road", "Layout", "GroundField", "Scene", "WorldParams",
           "plan_layout", "build_ground_field", "build_scene", "trace", "top_speed", "traffic_factor", "lane_wander"]
