"""Dense per-cell outputs -> the project's vectors: 20-point polylines and closed crossing rings with scores.

Input per sample: class probabilities (3, H, W) in [0, 1] (sigmoid of models.dense's seg_logits) and the
direction field (2, H, W) (cos 2t, sin 2t) of the line tangent angle t in pixel coordinates
(models.dense_losses). Output: a list of (cls, (num_points, 2) ego metres, score), best first, as
models.priormaskmap.postprocess gives (ego frame, models.bev.BEVGrid).

Dividers and boundaries, per class:
  1. cells above `line_threshold`; components smaller than `min_line_cells` dropped;
  2. thinned to a one-cell skeleton (skimage.morphology.skeletonize) and read as a pixel graph
     (8-neighbours, less the diagonal steps that two 4-neighbour steps already make, so a staircase
     is a chain and not a row of triangles);
  3. cut into branches between nodes (end points and junctions; touching junction cells are one
     junction); spurs shorter than `spur_cells` that end in the open are dropped, and two junctions
     joined by a branch of at most `bridge_cells` are one (thinning splits a crossing point in two);
  4. at each junction the branches are paired into through-lines: two branches continue each other
     when their outward tangents are within `max_turn_deg` of opposite and agree with the direction
     field there (the field's axis averaged over `field_radius` cells around the junction); best
     pairs first, the others end at the junction;
  5. each chain of paired branches is one line (cell centres in ego metres), kept when at least
     `min_line_length_m` long, given whole and cut into equal pieces of the `line_hypotheses` lengths
     at lower scores (HD maps store lines in pieces), each resampled to num_points by arc length.
Crossings: connected components of cells above `crossing_threshold` of at least `min_crossing_cells`
(a component that fills less than `crossing_fill_min` of its rectangle is several crossings touching:
split by erosion), each as its minimum-area oriented rectangle (grown by one cell: the cells' extent,
not their centres), a closed ring (first == last point) resampled to num_points.
Score of an element: the mean probability of its class over its cells (the skeleton cells of a
line, the component of a crossing), so the chamfer-AP ranks confident elements first.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
from skimage.morphology import skeletonize

from models.bev import DEFAULT_GRID, BEVGrid, resample_polyline

LINE_CLASSES = (0, 2)  # divider, boundary (MapTR order)
CROSSING = 1  # ped_crossing


@dataclass(frozen=True)
class VectorizeConfig:
    line_threshold: float = 0.5  # ours: a line cell is one whose class probability passes this
    crossing_threshold: float = 0.5  # ours: the same for crossing cells
    min_line_cells: int = 6  # ours: smaller line components are noise (6 cells of 0.09 m^2)
    spur_cells: int = 4  # ours: skeleton spurs shorter than this (1.2 m) that end in the open are dropped
    bridge_cells: int = 12  # ours: two junctions joined by a branch this short are one (thinning splits the
    #                         crossing point of two 3-cell-wide lines at 45 degrees into two, 9 cells apart)
    tangent_cells: int = 5  # ours: a branch's outward tangent at a junction spans this many cells (1.5 m)
    max_turn_deg: float = 40.0  # ours: two branches continue each other up to this bend
    field_radius: int = 2  # ours: cells around a junction whose direction field gives its axis
    field_weight: float = 0.5  # ours: weight of the field's agreement beside the branches' collinearity
    min_line_length_m: float = 1.5  # ours: shorter lines are dropped (5 cells)
    # ours: HD maps store lines in pieces that the paint does not show (AV2 dividers: median 10-15 m; training
    # worlds: changedet.synth.segments), and a line as long as the frame matches no piece of it. So each traced
    # line is given as several hypotheses, (piece length m, score factor): 0 = the whole line; a length = the
    # line cut into equal pieces of about that length, each scored the line's score x the factor (ranked below
    # the whole lines, so they add recall where the whole line matched no piece)
    line_hypotheses: tuple[tuple[float, float], ...] = ((0.0, 1.0), (12.0, 0.5), (6.0, 0.25))
    min_crossing_cells: int = 40  # ours: smaller crossing components are dropped (3.6 m^2)
    # ours: a crossing component that fills less of its rectangle than this is several crossings touching (the
    # four of a junction meet at their corners in AV2 maps): it is eroded up to split_erode_cells cells until it
    # falls apart, and its cells go to the nearest part
    crossing_fill_min: float = 0.75
    split_erode_cells: int = 2
    # ours: a component that erosion does not split (the four crossings of a junction share their corner
    # squares: a ring) is read along its skeleton, cut at its corners (OpenCV approxPolyDP with this tolerance,
    # cells), one rectangle per straight side: as wide as the component there, as long as the side plus a
    # half width at each end (each crossing of a junction reaches over the shared corner)
    corner_tolerance_cells: float = 3.0
    num_points: int = 20  # MapTR: 20 points per vector
    max_elements: int = 150  # ours: at most this many elements per frame, best score first (hypotheses included)


DEFAULT_VECTORIZE = VectorizeConfig()
# 4-neighbour steps, then the two diagonal steps (down-right, down-left) with the 4-neighbours that bypass them
ORTHO = ((0, 1), (1, 0))
DIAG = (((1, 1), (0, 1), (1, 0)), ((1, -1), (0, -1), (1, 0)))


def _neighbours(skel: np.ndarray) -> dict[int, list[int]]:
    """(H, W) bool skeleton -> adjacency of its cells (flat indices): 8-neighbours, less the diagonal steps
    that two 4-neighbour steps of the skeleton already join."""
    h, w = skel.shape
    adj: dict[int, list[int]] = {int(i): [] for i in np.flatnonzero(skel)}
    pad = np.pad(skel, 1)

    def shifted(dr: int, dc: int) -> np.ndarray:  # (H, W): the skeleton at (r + dr, c + dc)
        return pad[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]

    pairs = [(skel & shifted(dr, dc), dr, dc) for dr, dc in ORTHO]
    for (dr, dc), (ar, ac), (br, bc) in DIAG:
        pairs.append((skel & shifted(dr, dc) & ~shifted(ar, ac) & ~shifted(br, bc), dr, dc))
    for m, dr, dc in pairs:
        for i in np.flatnonzero(m):
            j = int(i) + dr * w + dc
            adj[int(i)].append(j)
            adj[j].append(int(i))
    return adj


def _branches(adj: dict[int, list[int]]) -> tuple[list[list[int]], dict[int, int]]:
    """Pixel graph -> branches (cell lists from node to node, or closed loops with first == last) and the
    node id of every node cell (touching junction cells share one id; an end point is its own node)."""
    node_cells = [i for i, n in adj.items() if len(n) != 2]
    node_id: dict[int, int] = {}
    nid = -1
    for start in node_cells:  # junction cells that touch are one junction (flood fill over node cells)
        if start in node_id:
            continue
        nid += 1
        stack = [start]
        node_id[start] = nid
        while stack:
            a = stack.pop()
            if len(adj[a]) < 3:
                continue
            for b in adj[a]:
                if b not in node_id and len(adj[b]) >= 3:
                    node_id[b] = nid
                    stack.append(b)
    used: set[tuple[int, int]] = set()
    branches: list[list[int]] = []
    for a in node_cells:
        for b in adj[a]:
            if (a, b) in used or node_id.get(b, -1) == node_id[a]:
                continue
            chain, prev, cur = [a, b], a, b
            used.add((a, b))
            while cur not in node_id:
                nxt = adj[cur][0] if adj[cur][0] != prev else adj[cur][1]
                prev, cur = cur, nxt
                chain.append(cur)
            used.add((chain[-1], chain[-2]))
            branches.append(chain)
    seen = set(node_id) | {c for br in branches for c in br}
    for a in adj:  # closed loops: cells of degree 2 that no branch reached
        if a in seen:
            continue
        chain, prev, cur = [a], None, a
        while True:
            seen.add(cur)
            nxt = [n for n in adj[cur] if n != prev]
            prev, cur = cur, nxt[0]
            chain.append(cur)
            if cur == a or cur in seen and cur != a:
                break
        branches.append(chain)
    return branches, node_id


def _rc(cells: list[int], w: int) -> np.ndarray:
    """flat indices -> (N, 2) float (row, col)."""
    c = np.asarray(cells)
    return np.stack([c // w, c % w], axis=-1).astype(np.float64)


def _tangent(rc: np.ndarray, k: int) -> np.ndarray:
    """(N, 2) (row, col) cells from a junction outward -> unit outward tangent (2,) in (col, row)."""
    d = rc[min(k, len(rc) - 1)] - rc[0]
    v = np.array([d[1], d[0]])
    n = np.hypot(*v)
    return v / n if n > 0 else v


def _field_axis(direction: np.ndarray, weight: np.ndarray, rc: np.ndarray, radius: int) -> np.ndarray | None:
    """direction (2, H, W) (cos 2t, sin 2t), weight (H, W), rc (N, 2) junction cells -> unit axis (2,) in
    (col, row) of the field around them (None where the field is too weak to say)."""
    h, w = weight.shape
    r0, c0 = np.round(rc.mean(axis=0)).astype(int)
    sl = (slice(max(0, r0 - radius), min(h, r0 + radius + 1)), slice(max(0, c0 - radius), min(w, c0 + radius + 1)))
    wt = weight[sl]
    v = np.array([(direction[0][sl] * wt).sum(), (direction[1][sl] * wt).sum()])
    if np.hypot(*v) <= 1e-6:
        return None
    t = 0.5 * np.arctan2(v[1], v[0])
    return np.array([np.cos(t), np.sin(t)])


def _pair_at_junctions(branches: list[list[int]], node_id: dict[int, int], adj: dict[int, list[int]],
                       direction: np.ndarray, prob: np.ndarray, cfg: VectorizeConfig) -> dict[tuple[int, int], tuple[int, int]]:
    """-> pairing of branch ends: (branch, end 0 | 1) -> (branch, end) it continues into at a junction."""
    w = prob.shape[1]
    ends: dict[int, list[tuple[int, int]]] = {}  # junction id -> its (branch, end)
    for b, br in enumerate(branches):
        if br[0] == br[-1] and br[0] not in node_id:
            continue  # a closed loop
        for e, cell in ((0, br[0]), (1, br[-1])):
            if len(adj[cell]) >= 3:
                ends.setdefault(node_id[cell], []).append((b, e))
    cos_max = np.cos(np.deg2rad(cfg.max_turn_deg))
    pairs: dict[tuple[int, int], tuple[int, int]] = {}
    for jid, js in ends.items():
        if len(js) < 2:
            continue
        cells = [c for c, n in node_id.items() if n == jid]
        axis = _field_axis(direction, prob, _rc(cells, w), cfg.field_radius)
        tans = {}
        for b, e in js:
            br = branches[b] if e == 0 else branches[b][::-1]
            tans[(b, e)] = _tangent(_rc(br, w), cfg.tangent_cells)
        cand = []
        for i in range(len(js)):
            for j in range(i + 1, len(js)):
                ti, tj = tans[js[i]], tans[js[j]]
                straight = -float(ti @ tj)  # 1 when the two branches leave in opposite directions
                if straight < cos_max or js[i][0] == js[j][0]:
                    continue
                agree = 0.0 if axis is None else 0.5 * (abs(float(ti @ axis)) + abs(float(tj @ axis)))
                cand.append((straight + cfg.field_weight * agree, js[i], js[j]))
        if len(js) == 2 and js[0][0] != js[1][0]:  # a junction only a dropped spur made: one line goes on
            cand = [(0.0, js[0], js[1])]
        for _, a, b in sorted(cand, key=lambda t: -t[0]):
            if a not in pairs and b not in pairs:
                pairs[a], pairs[b] = b, a
    return pairs


def _merge_bridged_junctions(branches: list[list[int]], node_id: dict[int, int], adj: dict[int, list[int]],
                             bridge_cells: int) -> tuple[list[list[int]], dict[int, int]]:
    """Branches of at most bridge_cells cells between two junctions are dropped and their junctions made one
    -> (the other branches, the new node id of every node cell)."""
    parent = {n: n for n in set(node_id.values())}

    def root(n: int) -> int:
        while parent[n] != n:
            n = parent[n]
        return n

    keep = []
    for br in branches:
        a, b = br[0], br[-1]
        bridge = len(adj[a]) >= 3 and len(adj[b]) >= 3 and len(br) <= bridge_cells
        if bridge and root(node_id[a]) != root(node_id[b]):
            parent[root(node_id[a])] = root(node_id[b])
        else:
            keep.append(br)
    return keep, {c: root(n) for c, n in node_id.items()}


def _chains(branches: list[list[int]], pairs: dict[tuple[int, int], tuple[int, int]]) -> list[list[int]]:
    """Branches joined through their paired ends -> cell chains (one per through-line)."""
    done = [False] * len(branches)
    chains = []
    order = [b for b in range(len(branches)) if (b, 0) not in pairs or (b, 1) not in pairs]
    order += list(range(len(branches)))  # then what is left: rings of paired branches
    for start in order:
        if done[start]:
            continue
        e_in = 0 if (start, 0) not in pairs else 1  # walk away from an unpaired end
        chain: list[int] = []
        b, e = start, e_in
        while not done[b]:
            done[b] = True
            cells = branches[b] if e == 0 else branches[b][::-1]
            chain.extend(cells[1:] if chain and cells[0] == chain[-1] else cells)
            nxt = pairs.get((b, 1 - e))
            if nxt is None:
                break
            b, e = nxt
        chains.append(chain)
    return chains


def trace_lines(prob: np.ndarray, direction: np.ndarray, cfg: VectorizeConfig = DEFAULT_VECTORIZE,
                grid: BEVGrid = DEFAULT_GRID) -> list[tuple[np.ndarray, float]]:
    """prob (H, W) one line class's probabilities, direction (2, H, W) -> list of ((num_points, 2) ego metres,
    score): the class's lines (module docstring, steps 1-5)."""
    mask = prob > cfg.line_threshold
    lab, n = ndimage.label(mask, structure=np.ones((3, 3)))
    if n == 0:
        return []
    sizes = np.bincount(lab.ravel())
    mask = (sizes >= cfg.min_line_cells)[lab] & mask
    w = prob.shape[1]
    out = []
    for chain in skeleton_chains(mask, prob, direction, cfg):
        rc = _rc(chain, w)
        xy = grid.pixel_to_ego(np.stack([rc[:, 1] + 0.5, rc[:, 0] + 0.5], axis=-1))  # (N, 2) cell centres
        if len(xy) < 2 or np.linalg.norm(np.diff(xy, axis=0), axis=1).sum() < cfg.min_line_length_m:
            continue
        score = float(prob.ravel()[np.asarray(chain)].mean())
        for piece_m, factor in cfg.line_hypotheses:
            pieces = cut_pieces(xy, piece_m if piece_m > 0 else None)
            if piece_m > 0 and len(pieces) == 1:
                continue  # the line is no longer than the piece: the whole-line hypothesis has it
            out += [(resample_polyline(p, cfg.num_points), score * factor) for p in pieces]
    return out


def skeleton_chains(mask: np.ndarray, prob: np.ndarray, direction: np.ndarray, cfg: VectorizeConfig) -> list[list[int]]:
    """mask (H, W) bool, prob (H, W), direction (2, H, W) -> the through-lines of the mask's skeleton as lists of
    flat cell indices (module docstring, steps 2-4)."""
    skel = skeletonize(mask)
    adj = _neighbours(skel)
    if not adj:
        return []
    branches, node_id = _branches(adj)
    # drop short spurs: a branch from a junction to an end point in the open
    keep = []
    for br in branches:
        ends = (len(adj[br[0]]), len(adj[br[-1]]))
        spur = min(ends) == 1 and max(ends) >= 3
        if not (spur and len(br) < cfg.spur_cells):
            keep.append(br)
    keep, node_id = _merge_bridged_junctions(keep, node_id, adj, cfg.bridge_cells)
    pairs = _pair_at_junctions(keep, node_id, adj, direction, prob, cfg)
    return _chains(keep, pairs)


def cut_pieces(xy: np.ndarray, piece_m: float | None) -> list[np.ndarray]:
    """(N, 2) polyline -> round(length / piece_m) pieces (N_i, 2) of equal arc length (the whole line when that
    is at most 1, or piece_m is None); neighbouring pieces share their cut point."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])  # (N,)
    n = 1 if piece_m is None else max(1, round(float(s[-1]) / piece_m))
    if n == 1:
        return [xy]
    cuts = np.linspace(0.0, s[-1], n + 1)
    pieces = []
    for a, b in itertools.pairwise(cuts):
        inner = (s > a) & (s < b)
        ends = [np.array([np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])]) for t in (a, b)]
        pieces.append(np.vstack([ends[0], xy[inner], ends[1]]))
    return pieces


def crossing_polygons(prob: np.ndarray, cfg: VectorizeConfig = DEFAULT_VECTORIZE, grid: BEVGrid = DEFAULT_GRID
                      ) -> list[tuple[np.ndarray, float]]:
    """prob (H, W) crossing probabilities -> list of ((num_points, 2) closed ring, first == last, ego metres,
    score): one oriented rectangle per connected component."""
    mask = (prob > cfg.crossing_threshold).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    out = []
    for k in range(1, n):
        if stats[k, cv2.CC_STAT_AREA] < cfg.min_crossing_cells:
            continue
        comp = lab == k
        rects = []
        for part in _split_touching(comp, cfg):
            rows, cols = np.nonzero(part)
            if len(rows) < cfg.min_crossing_cells:
                continue
            rect = _cell_rect(rows, cols)
            if len(rows) < cfg.crossing_fill_min * rect[1][0] * rect[1][1]:
                rects += [(r, part) for r in _side_rects(part, prob, cfg)]
            else:
                rects.append((rect, part))
        for rect, part in rects:
            rows, cols = np.nonzero(part)
            corners = cv2.boxPoints(rect).astype(np.float64)  # (4, 2) col, row
            ring = grid.pixel_to_ego(corners + 0.5)  # pixel centre of cell (r, c) is (c + 0.5, r + 0.5)
            ring = np.concatenate([ring, ring[:1]], axis=0)
            out.append((resample_polyline(ring, cfg.num_points), float(prob[rows, cols].mean())))
    return out


def _cell_rect(rows: np.ndarray, cols: np.ndarray) -> tuple:
    """Cells (N,) rows and cols -> OpenCV rotated rect ((col, row) centre, (w, h), angle) of their extent (the
    minimum-area rectangle of the cell centres grown by one cell)."""
    centre, (rw, rh), ang = cv2.minAreaRect(np.stack([cols, rows], axis=-1).astype(np.float32))
    return centre, (rw + 1.0, rh + 1.0), ang


def _side_rects(part: np.ndarray, prob: np.ndarray, cfg: VectorizeConfig) -> list[tuple]:
    """(H, W) bool a ring or band of crossings -> OpenCV rotated rects, one per straight side of its skeleton."""
    w = part.shape[1]
    half = ndimage.distance_transform_edt(part)  # (H, W) cells to the nearest outside cell: about a half width
    rects = []
    for chain in skeleton_chains(part, prob, np.zeros((2,) + part.shape, np.float32), cfg):
        rc = _rc(chain, w)
        closed = chain[0] == chain[-1] and len(chain) > 3
        cr = np.stack([rc[:, 1], rc[:, 0]], axis=-1).astype(np.float32).reshape(-1, 1, 2)
        poly = cv2.approxPolyDP(cr[:-1] if closed else cr, cfg.corner_tolerance_cells, closed).reshape(-1, 2)
        verts = np.vstack([poly, poly[:1]]) if closed else poly
        for p, q in zip(verts[:-1].astype(np.float64), verts[1:].astype(np.float64)):
            length = float(np.hypot(*(q - p)))
            t = np.linspace(0.0, 1.0, max(2, int(length)))[:, None]
            on = np.round(p + t * (q - p)).astype(int)  # (n, 2) col, row cells along the side
            hw = float(np.median(half[on[:, 1], on[:, 0]]))
            if length < 2.0 * hw:  # a cut corner of the ring, shorter than the band is wide: no crossing of its own
                continue
            ang = float(np.degrees(np.arctan2(q[1] - p[1], q[0] - p[0])))
            rects.append((tuple((0.5 * (p + q)).tolist()), (length + 2.0 * hw, 2.0 * hw), ang))
    return rects


def _split_touching(comp: np.ndarray, cfg: VectorizeConfig) -> list[np.ndarray]:
    """(H, W) bool one crossing component -> its parts (H, W) bool: itself when it fills its rectangle, else
    the parts an erosion of up to split_erode_cells cells leaves, each grown back to the cells nearest it."""
    rows, cols = np.nonzero(comp)
    (_, (rw, rh), _) = _cell_rect(rows, cols)
    if len(rows) >= cfg.crossing_fill_min * rw * rh:
        return [comp]
    for k in range(1, cfg.split_erode_cells + 1):
        core = ndimage.binary_erosion(comp, iterations=k)
        lab, n = ndimage.label(core, structure=np.ones((3, 3)))
        if n >= 2:
            _, (ir, ic) = ndimage.distance_transform_edt(lab == 0, return_indices=True)
            nearest = lab[ir, ic]  # (H, W) the part of the nearest core cell
            return [comp & (nearest == j) for j in range(1, n + 1)]
    return [comp]


def vectorize(probs: np.ndarray, direction: np.ndarray, cfg: VectorizeConfig = DEFAULT_VECTORIZE,
              grid: BEVGrid = DEFAULT_GRID) -> list[tuple[int, np.ndarray, float]]:
    """probs (3, H, W) class probabilities, direction (2, H, W) -> [(cls, (num_points, 2) ego metres, score)],
    best first, at most cfg.max_elements."""
    dets = [(CROSSING, p, s) for p, s in crossing_polygons(probs[CROSSING], cfg, grid)]
    for c in LINE_CLASSES:
        dets += [(c, p, s) for p, s in trace_lines(probs[c], direction, cfg, grid)]
    dets.sort(key=lambda d: -d[2])
    return dets[: cfg.max_elements]


__all__ = ["DEFAULT_VECTORIZE", "VectorizeConfig", "crossing_polygons", "trace_lines", "vectorize"]
