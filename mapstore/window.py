"""Window queries: the prior map around a pose, in the ego frame, in MapTR ground-truth form.

Given a pose (x, y, yaw) in the region frame (yaw in radians, counter-clockwise from the region
+x axis), an element's point p becomes ``ego = R(-yaw) @ (p - t)``: x forward, y left. The result
is clipped to the perception rectangle |x_ego| <= x_max, |y_ego| <= y_max (DESIGN.md: 60 m x 30 m):
dividers and boundaries as polylines (a line leaving and re-entering the window gives several
vectors with the same element id), pedestrian crossings as the closed outline of the clipped
polygon (first point == last point). `query` keeps full resolution (for evaluation);
`query_resampled` resamples each vector to n points evenly spaced along its length (for the network).

Everything after the STRtree lookup is vectorised over the candidate elements with shapely 2
(one transform, one clip, one coordinate dump), so a window costs well under a millisecond.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from mapstore.elements import MapElement

X_MAX = 30.0  # metres ahead/behind: the perception range x in [-30, 30] (DESIGN.md, "Ego frame")
Y_MAX = 15.0  # metres left/right: y in [-15, 15] (DESIGN.md, "Ego frame")
N_POINTS = 20  # points per vector for the network (DESIGN.md, "Classes": a vector is 20 points)
_SEP = 1.0  # fake arc length between consecutive vectors in the batched resampler (any positive value)


@dataclass
class EgoVector:
    """One map vector in the ego frame."""

    cls: int  # 0 divider, 1 ped_crossing, 2 boundary
    pts: np.ndarray  # (P, 2) ego metres; ped_crossing closed (first == last)
    element_id: str


def _rot(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])  # (2, 2) R(yaw)


def region_to_ego(pts: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """(P, 2) region-frame points -> (P, 2) ego-frame points: R(-yaw) @ (p - t)."""
    pts = np.asarray(pts, dtype=np.float64)[:, :2]
    return (pts - np.array([x, y])) @ _rot(yaw)  # row form of R(yaw)^T (p - t)


def ego_to_region(pts: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """(P, 2) ego-frame points -> (P, 2) region-frame points: R(yaw) @ p + t."""
    pts = np.asarray(pts, dtype=np.float64)[:, :2]
    return pts @ _rot(yaw).T + np.array([x, y])


def resample_polyline(pts: np.ndarray, n: int = N_POINTS) -> np.ndarray:
    """(P, 2) polyline -> (n, 2) points evenly spaced along its length, both ends kept."""
    return resample_many([np.asarray(pts, dtype=np.float64)], n)[0]


def resample_many(vectors: list[np.ndarray], n: int = N_POINTS) -> list[np.ndarray]:
    """Resample each (P_i, 2) polyline to (n, 2) evenly by arc length, all in one batch of numpy calls."""
    if not vectors:
        return []
    lens = np.array([len(v) for v in vectors])
    if np.any(lens < 1):
        raise ValueError("cannot resample an empty polyline")
    pts = np.concatenate([np.asarray(v, dtype=np.float64)[:, :2] for v in vectors])  # (sum P, 2)
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]])
    return list(resample_flat(pts, starts, lens, n))


def resample_flat(pts: np.ndarray, starts: np.ndarray, lens: np.ndarray, n: int = N_POINTS) -> np.ndarray:
    """Batched arc-length resampling of V polylines stored end to end.

    pts: (sum P, 2) all points; starts, lens: (V,) first index and point count of each polyline
    -> (V, n, 2), both ends of each polyline kept."""
    if n < 2:
        raise ValueError(f"resampling needs n >= 2 points, got {n}")
    if len(starts) == 0:
        return np.zeros((0, n, 2))
    seg = np.sqrt(np.sum(np.diff(pts, axis=0) ** 2, axis=1))  # (sum P - 1,)
    seg[starts[1:] - 1] = _SEP  # the jump from one polyline to the next belongs to neither
    s = np.empty(len(pts))  # (sum P,) arc position, polylines separated by gaps
    s[0] = 0.0
    np.cumsum(seg, out=s[1:])
    s0 = s[starts]  # (V,)
    length = s[starts + lens - 1] - s0  # (V,)
    t = (s0[:, None] + length[:, None] * np.linspace(0.0, 1.0, n)[None, :]).ravel()  # (V * n,)
    out = np.empty((len(t), 2))
    out[:, 0] = np.interp(t, s, pts[:, 0])
    out[:, 1] = np.interp(t, s, pts[:, 1])
    return out.reshape(len(starts), n, 2)


class WindowIndex:
    """An STRtree over one map version's elements, answering window queries around poses."""

    def __init__(self, elements: list[MapElement], x_max: float = X_MAX, y_max: float = Y_MAX):
        if x_max <= 0 or y_max <= 0:
            raise ValueError(f"window half-sizes must be positive, got x_max={x_max}, y_max={y_max}")
        self.elements = list(elements)
        self.x_max = float(x_max)
        self.y_max = float(y_max)
        self._geoms = np.array([el.geom for el in self.elements], dtype=object)  # (N,) region frame
        self._cls = np.array([el.cls for el in self.elements], dtype=np.int64)  # (N,)
        self._ids = np.array([str(el.id) for el in self.elements], dtype=object)  # (N,)
        self._tree = shapely.STRtree(self._geoms)

    def __len__(self) -> int:
        return len(self.elements)

    def elements_in_box(self, xmin: float, ymin: float, xmax: float, ymax: float) -> list[MapElement]:
        """The elements whose bbox meets the axis-aligned box (region frame), in index order."""
        idx = np.sort(self._tree.query(shapely.box(xmin, ymin, xmax, ymax)))
        return [self.elements[i] for i in idx]

    def _candidates(self, x: float, y: float, yaw: float) -> np.ndarray:
        """Indices of elements whose bbox meets the axis-aligned envelope of the rotated window."""
        c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
        hx = c * self.x_max + s * self.y_max
        hy = s * self.x_max + c * self.y_max
        return self._tree.query(shapely.box(x - hx, y - hy, x + hx, y + hy))

    def _query_flat(self, x: float, y: float, yaw: float):
        """Clipped ego-frame vectors end to end: coords (sum P, 2), starts (V,), lens (V,), element index (V,)."""
        none = (np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64))
        idx = np.sort(self._candidates(float(x), float(y), float(yaw)))
        if idx.size == 0:
            return none
        rot = _rot(float(yaw))
        t = np.array([float(x), float(y)])
        ego = shapely.transform(self._geoms[idx], lambda p: (p - t) @ rot)  # 2D, ego frame
        clipped = shapely.clip_by_rect(ego, -self.x_max, -self.y_max, self.x_max, self.y_max)
        parts, owner = shapely.get_parts(clipped, return_index=True)
        if parts.size == 0:
            return none
        types = shapely.get_type_id(parts)  # 1 LineString, 3 Polygon (others: points, dropped)
        is_poly = types == 3
        keep = ((types == 1) & (shapely.length(parts) > 0)) | (is_poly & (shapely.area(parts) > 0))
        parts, owner, is_poly = parts[keep], owner[keep], is_poly[keep]
        if parts.size == 0:
            return none
        lines = np.where(is_poly, shapely.get_exterior_ring(parts), parts)  # closed outline for crossings
        coords = shapely.get_coordinates(lines)  # (sum P, 2)
        lens = shapely.get_num_coordinates(lines).astype(np.int64)  # (V,)
        starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
        return coords, starts, lens, idx[owner]

    def query(self, x: float, y: float, yaw: float) -> list[EgoVector]:
        """Prior vectors around the pose, in the ego frame, clipped to the window, full resolution."""
        coords, starts, lens, src = self._query_flat(x, y, yaw)
        cls, ids = self._cls[src].tolist(), self._ids[src].tolist()
        return [
            EgoVector(cls=c, pts=coords[a : a + m], element_id=i)
            for c, a, m, i in zip(cls, starts.tolist(), lens.tolist(), ids)
        ]

    def query_resampled(self, x: float, y: float, yaw: float, n: int = N_POINTS) -> list[EgoVector]:
        """As `query`, each vector resampled to (n, 2) points (crossings stay closed: first == last)."""
        coords, starts, lens, src = self._query_flat(x, y, yaw)
        res = resample_flat(coords, starts, lens, n)  # (V, n, 2)
        cls, ids = self._cls[src].tolist(), self._ids[src].tolist()
        return [EgoVector(cls=c, pts=res[k], element_id=i) for k, (c, i) in enumerate(zip(cls, ids))]


__all__ = [
    "EgoVector",
    "WindowIndex",
    "ego_to_region",
    "region_to_ego",
    "resample_flat",
    "resample_many",
    "resample_polyline",
]
