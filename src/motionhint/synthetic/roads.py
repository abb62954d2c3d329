"""Roads of the procedural world: their cross-section styles and their centrelines.

Everything lives in a *map frame*: X east, Y north, Z up, metres; the ground is the plane ``Z = 0``.
A :class:`RoadStyle` is a road's cross-section and markings (:data:`STYLES`); a :class:`Road` is a polyline of
straight pieces and circular arcs (:func:`trace`) with its arc length and style.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["RoadStyle", "STYLES", "STYLE_INDEX", "Road", "trace"]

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
