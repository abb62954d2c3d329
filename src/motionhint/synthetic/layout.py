"""The road network of a sequence and the vehicle's planned route on it (:func:`plan_layout`).

Urban, residential and loop sequences use a street grid (the route is a walk over its junctions with turns,
slow-downs and stops); highway, country and straight sequences use one long road of straight pieces and circular
arcs (with side roads for country roads). Along every route the speed follows the traffic (a smooth random
fraction of the road's speed), the lane position wanders a little within the lane and multi-lane roads see lane
changes.

All randomness comes from the ``numpy.random.Generator`` passed in: the same generator state gives the same
layout.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from motionhint.synthetic.roads import STYLE_INDEX, STYLES, Road, trace

__all__ = ["CHARACTERS", "Layout", "plan_layout", "top_speed", "traffic_factor", "lane_wander"]

CHARACTERS = ("urban", "residential", "loop", "highway", "country", "straight")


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
