"""Evidence of one traversal (one drive log) in the region's global tile grid.

Two products, both compact enough for a worker to hand to the single writer (DESIGN.md, Prefect):

1. **Cell evidence.** Every observed BEV cell (0.3 m) of every frame is carried through the
   frame's pose to its global 0.5 m cell (`mapstore.tiles`), vectorised over chunks of frames.
   Within a traversal a global cell seen in many frames is ONE observation: its probabilities
   are the mean over every sample that fell into it during the traversal (each frame that saw
   the cell contributes its ~2.8 BEV cells inside it, so this is the mean over those frames
   weighted by their sample counts). Cells no frame observed are absent - unobserved is not
   empty. Per tile the traversal is summarised for decisions (`TileSummary`):
   cells observed, prior-occupied cells, and the reliable / erroneous probability mass over the
   tile's *occupied* cells (prior-occupied, or predicted occupied: mean P(rel) + P(err) >=
   `occupied_min_mass`; and seen in >= `occupied_min_samples` samples), each occupied cell adding
   the mass of one class only (err_mass: sum of mean P(err) over cells where it is at least
   `err_dominance` x mean P(rel); rel_mass: sum of mean P(rel) over the others). Restricting the
   masses to well-seen occupied cells keeps the faint noise of the thousands of empty cells, and
   dominance the faint erroneous noise of reliable cells, out of the erroneous share that
   `changedet.decide` votes on. What is there (`FrameOutputs.class_probs`, when every frame of the
   traversal carries them) is pooled the same way: per global cell the mean P(divider),
   P(ped_crossing), P(boundary) over the same samples (`TraversalEvidence.class_means`), so many weak
   frames add up to one traversal's mean, and the store sums those means over traversals and nights.

2. **Traversal-level local map.** Each key frame's vectors are moved to the region frame and
   merged with the tracks of earlier frames: lines of the same class whose points lie within
   `merge_tol_m` of a track over at least `min_overlap_m` are averaged into it laterally and
   extend it at its ends (a long divider seen in many truncated windows becomes one line);
   crossings of the same class whose boxes overlap (IoU) are averaged after cyclic alignment
   of their outlines. Tracks that broke apart are merged once more at the end, and tracks seen
   in fewer than `min_frames` key frames are dropped. The result is a list of `Observation`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import shapely
import torch
from shapely.geometry import LineString, Polygon

from changedet.frames.outputs import CLASS_PROB_SCALE, EMPTY, ERR, PROB_SUM_TOL, REL, FrameOutputs
from mapstore import tiles
from mapstore.window import ego_to_region
from models.bev import DEFAULT_GRID, NUM_CLASSES, NUM_POINTS, BEVGrid

PED_CROSSING = 1  # mapstore.elements.PED_CROSSING (MapTR order)


@dataclass(frozen=True)
class EvidenceConfig:
    # --- cells ---
    chunk_frames: int = 16  # frames transformed together (16 x 20,000 int64 indices: 2.6 MiB)
    max_dense_cells: int = 1 << 22  # a chunk's bbox accumulator above this is split (4 M cells = 32 MiB)
    occupied_min_mass: float = 0.25  # mean P(rel)+P(err) making a cell "predicted occupied"; a 1-px (0.3 m)
    #                                  line crossing a 0.5 m cell covers ~0.6 of its samples, a corner ~0.25
    prior_min_share: float = 0.25  # share of a cell's samples on the prior raster for "prior-occupied" (same)
    occupied_min_samples: int = 14  # cells seen in fewer BEV samples (~5 frames x 2.8) stay out of the tile
    #                                masses: at the ends of a traversal a cell seen once is pure label noise
    err_dominance: float = 2.0  # an occupied cell is erroneous when mean P(err) >= 2 x mean P(rel): a deleted
    #                             line gives ~5x, noise in an empty cell ~1x
    validate_frames: bool = True  # check shapes / probabilities of every frame (~80 us a frame here)
    # --- local map ---
    keyframe_spacing_m: float = 8.0  # merge vectors of frames >= 8 m apart: consecutive 10 Hz frames are
    #                                  ~97% the same view; 8 m still sees every point of a 60 m window 7 times
    keyframe_yaw_rad: float = 0.2  # ... or turned by >= 11 degrees
    line_spacing_m: float = 1.0  # resampling of tracked lines; lateral accuracy does not depend on it
    merge_tol_m: float = 1.0  # point-to-line distance for "the same element" (half a lane width is 1.7 m)
    min_overlap_m: float = 2.0  # overlap length for a line to join a track (crossing lines overlap < 2 m)
    max_gap_keyframes: int = 5  # a track not seen for this many key frames is closed
    polygon_iou_min: float = 0.3  # bbox IoU for two crossing outlines to be the same crossing
    polygon_complete_share: float = 0.8  # outlines with >= this share of the largest's area are averaged
    min_frames: int = 2  # a track seen in fewer key frames is dropped (spurious single-frame vectors)
    simplify_tol_m: float = 0.02  # drop collinear points of output lines (2 cm, far below map accuracy)
    # --- vector evidence (changedet.evidence.vectors) ---
    vec_spacing_m: float = 0.5  # points along prior and observed lines: one per evidence cell
    vec_match_tol_m: float = 1.0  # a point with a same-class line of the other side this near is matched
    #                               (= merge_tol_m; the evaluator's middle threshold)
    vec_seen_share: float = 0.25  # a cell is "seen well" with >= a quarter of the BEV samples of the traversal's
    #                               typical cell (its 90th percentile: a cell the whole window swept past, on a
    #                               2 x 2-sample footprint; 0.3 m samples fall 1, 2 or 4 to a 0.5 m cell, so a cell
    #                               seen as long gets 1/4 to 1x that); a line at a window's far edge, seen in a few
    #                               frames, is often not detected yet: no evidence. Relative, because the samples
    #                               per cell scale with the frame rate of the log
    vec_seen_quantile: float = 0.9
    own_margin_m: float = 0.75  # a prior element's point this near another prior element is not its own (where a
    #                             crossing meets a divider the cell reads reliable because of the divider; the same
    #                             margin as PatchConfig.exclusive_margin_m)


@dataclass
class Observation:
    """One element of a traversal's local map, in the region frame."""

    cls: int  # 0 divider, 1 ped_crossing (Polygon), 2 boundary (LineString)
    geom: LineString | Polygon
    score: float  # mean detection score of the merged frame vectors
    tile_id: int  # tile of the geometry's representative point
    n_frames: int  # key frames whose vectors were merged into it


@dataclass
class ElementEvidence:
    """Per (tile, prior element) vector evidence of one traversal (`changedet.evidence.vectors`), metres."""

    tile_id: np.ndarray  # (E,) int64
    element_id: np.ndarray  # (E,) object str: the prior element's id
    seen_m: np.ndarray  # (E,) float64 length of the element in cells the traversal saw well
    missing_m: np.ndarray  # (E,) float64 ... of it with no vector of the traversal near
    cls: np.ndarray  # (E,) int64 the element's class
    err_m: np.ndarray  # (E,) float64 PACE erroneous mass on the element's own well-seen length
    rel_m: np.ndarray  # (E,) float64 ... reliable mass (metres x mean probability; module docstring of
    #                    changedet.evidence.vectors)

    @classmethod
    def empty(cls) -> ElementEvidence:
        return cls(np.zeros(0, np.int64), np.zeros(0, dtype=object), np.zeros(0), np.zeros(0),
                   np.zeros(0, np.int64), np.zeros(0), np.zeros(0))


@dataclass
class TraversalEvidence:
    """Compact per-traversal evidence: one row per observed global cell, one per touched tile."""

    frames: int
    # one row per observed global cell, sorted by (tile_id, cell)
    tile_id: np.ndarray  # (N,) int64
    cell: np.ndarray  # (N,) int32 in [0, 10000)
    mean_rel: np.ndarray  # (N,) float32
    mean_err: np.ndarray  # (N,) float32
    mean_empty: np.ndarray  # (N,) float32
    prior_occupied: np.ndarray  # (N,) bool
    samples: np.ndarray  # (N,) int32 BEV samples averaged
    # per-tile summary, sorted by tile id
    tile_ids: np.ndarray  # (T,) int64
    tile_cells_observed: np.ndarray  # (T,) int32
    tile_prior_occupied: np.ndarray  # (T,) int32
    tile_err_mass: np.ndarray  # (T,) float64, over occupied cells
    tile_rel_mass: np.ndarray  # (T,) float64, over occupied cells
    observations: list[Observation] = field(default_factory=list)
    # per-tile vector evidence (changedet.evidence.vectors), metres; None = not computed (counts as 0)
    tile_vec_prior_m: np.ndarray | None = None  # (T,) prior length in well-seen cells
    tile_vec_missing_m: np.ndarray | None = None  # (T,) ... of it with no traversal vector near
    tile_vec_new_m: np.ndarray | None = None  # (T,) traversal vector length with no prior element near
    elements: ElementEvidence | None = None  # per (tile, prior element) seen / missing metres, own PACE masses;
    #                                         None = not computed
    class_means: np.ndarray | None = None  # (3, N) float32 mean P(divider, ped_crossing, boundary) of each cell row
    #                                        over its samples; None when the frames carry no class_probs

    def vec(self, name: str) -> np.ndarray:
        """(T,) float64 vector-evidence column `name` (prior / missing / new), zeros when not computed."""
        a = getattr(self, f"tile_vec_{name}_m")
        return np.zeros(len(self.tile_ids)) if a is None else np.asarray(a, dtype=np.float64)

    @property
    def cells(self) -> int:
        return len(self.tile_id)

    def nbytes(self) -> int:
        arrays = (self.tile_id, self.cell, self.mean_rel, self.mean_err, self.mean_empty, self.prior_occupied,
                  self.samples, self.tile_ids, self.tile_cells_observed, self.tile_prior_occupied,
                  self.tile_err_mass, self.tile_rel_mass)
        extra = 0 if self.class_means is None else self.class_means.nbytes
        return int(sum(a.nbytes for a in arrays)) + extra


# ---------------------------------------------------------------------------------------------
# cell evidence
#
# Per frame, the 20,000 BEV samples are carried to their global cells and scatter-added (all three
# PACE channels in one `torch.index_add_`) into a float32 accumulator over the chunk's cell box;
# each chunk's sums then go, in float64, into one dense block per touched tile (`_TileBlocks`),
# whose flat index is the in-tile cell, so the traversal's rows come out sorted by
# (tile_id, cell) without a sort. Every frame is handled while its arrays are in cache
# (validation, index, scatter) in small reused buffers (a chunk-wide (16, 200, 100) int64 index
# was 2.6 MB and went through memory). The rows are bit-identical to those of the earlier version
# that merged the chunks' sparse sums with np.unique and a lexsort (checked on the benchmark's
# traversals); tests/test_evidence_fast.py compares them with a per-sample float64 reference.

_F32_EXACT_INT = 1 << 24  # float32 holds every integer below 2**24 exactly: bound on a chunk box's index
_CHANNELS = 5  # per cell of a tile block: sum P(rel), sum P(err), sum P(empty), samples, prior samples
_N, _PRIOR = 3, 4  # channels of the samples and of the samples on the prior raster
_CLS = slice(_CHANNELS, _CHANNELS + NUM_CLASSES)  # with class_probs, 3 more: sum of the uint8 P(class) x 255
#   (integers: exact in float32 up to 2**24 / (255 x ~5 samples per frame) = 13,000 frames a chunk)


def _lattice(pose: np.ndarray, grid: BEVGrid, margin: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, int]:
    """Separable global-cell coordinates of the BEV cell centres of a run of frames.

    pose: (C, 3). The BEV lattice is separable (ex = x_max - (r + 0.5) res, ey = y_max - (c + 0.5)
    res), so the rigid transform of the whole grid is a per-row plus a per-column term. Returns
    row_x, row_y: (C, H) and col_x, col_y: (C, W) float32 in global cells relative to the origin
    cell (x0, y0), which lies `margin` cells below every point: the global cell of BEV cell (r, c)
    of frame k is (trunc(row_x[k, r] + col_x[k, c]) + x0, trunc(row_y[k, r] + col_y[k, c]) + y0)
    with the sums in float32 (truncation is the floor there). The terms are formed in float64
    relative to the origin (values of a few hundred cells) and only then rounded to float32, so
    flooring stays exact to ~1e-5 cells.
    """
    inv = 1.0 / tiles.CELL_SIZE
    ex = grid.x_max - (np.arange(grid.rows) + 0.5) * grid.res  # (H,)
    ey = grid.y_max - (np.arange(grid.cols) + 0.5) * grid.res  # (W,)
    x0 = int(np.floor(pose[:, 0].min() * inv - margin))
    y0 = int(np.floor(pose[:, 1].min() * inv - margin))
    c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]  # (C, 1)
    row_x = ((pose[:, 0:1] + c * ex) * inv - x0).astype(np.float32)  # (C, H)
    row_y = ((pose[:, 1:2] + s * ex) * inv - y0).astype(np.float32)
    col_x, col_y = ((-s * ey) * inv).astype(np.float32), ((c * ey) * inv).astype(np.float32)  # (C, W)
    return row_x, row_y, col_x, col_y, x0, y0


def _box_range(row: np.ndarray, col: np.ndarray) -> tuple[int, int]:
    """Smallest and largest trunc(row[k, r] + col[k, c]) over all samples (row: (C, H), col: (C, W)).

    Rounded float32 addition is monotone in each operand, so the extremes are the sums of the
    extreme terms: exactly the minimum and maximum over all samples, without forming them.
    """
    return int((row.min(axis=1) + col.min(axis=1)).min()), int((row.max(axis=1) + col.max(axis=1)).max())


def _frame_ok(f: FrameOutputs, total: np.ndarray) -> bool:
    """True only when `f.validate()` passes, in fewer Python steps (poses are checked per chunk).

    The same value checks as `FrameOutputs.validate` (written so that NaN fails), the vectors'
    points checked for finiteness in one call; anything unusual (other array types, a pace_probs
    that is not float32) answers False and goes to `f.validate`, which names the problem.
    total: (H, W) float32 scratch for the channel sum.
    """
    p, obs, prior, tol = f.pace_probs, f.observed, f.prior_occupied, PROB_SUM_TOL
    if not (type(p) is np.ndarray and p.dtype == np.float32 and p.shape == (3, *total.shape)
            and type(obs) is np.ndarray and obs.dtype == np.bool_ and obs.shape == total.shape
            and type(prior) is np.ndarray and prior.dtype == np.bool_ and prior.shape == total.shape
            and (f.beta is None or (type(f.beta) is np.ndarray and f.beta.shape == total.shape))
            and (f.class_probs is None or (type(f.class_probs) is np.ndarray and f.class_probs.dtype == np.uint8
                                           and f.class_probs.shape == (NUM_CLASSES, *total.shape)))):
        return False
    if not p.min() >= -tol:
        return False
    np.add(p[0], p[1], out=total)
    total += p[2]  # the same float32 sum, in the same order, as validate's
    if not (total.min() >= 1.0 - tol and total.max() <= 1.0 + tol):
        return False
    pts = []
    for v in f.vectors:
        a = v.pts
        if not (type(a) is np.ndarray and a.ndim == 2 and a.shape[1] == 2 and len(a) >= 2 and a.dtype.kind == "f"
                and type(v.cls) is int and 0 <= v.cls < NUM_CLASSES):
            return False
        pts.append(a)
    return not pts or bool(np.isfinite(np.concatenate(pts)).all())


class _TileBlocks:
    """A traversal's sums: one dense (C, 100, 100) float64 block per touched tile.

    Channels [sum P(rel), sum P(err), sum P(empty), samples, prior samples] (C = 5), with class
    probabilities also [sum q(divider), sum q(ped_crossing), sum q(boundary)] (C = 8; q = P x 255); block rows are the
    in-tile cell rows (along +y), columns the cell columns (along +x), so a block's flat index is
    `cell`. Chunk sums are added in chunk order, so every cell's float64 sum is the same sequence
    of additions as a sparse merge of the chunks (absent chunks add exact zeros).
    """

    def __init__(self, channels: int = _CHANNELS) -> None:
        self.channels = channels
        self.blocks: dict[tuple[int, int], np.ndarray] = {}  # (tx, ty) -> (C, 100, 100)

    def add(self, box: np.ndarray, x0: int, y0: int) -> None:
        """box: (C, sy, sx) chunk sums; box[:, 0, 0] belongs to global cell (x0, y0)."""
        cpt = tiles.CELLS_PER_TILE
        _, sy, sx = box.shape
        for ty in range(y0 // cpt, (y0 + sy - 1) // cpt + 1):
            r0, r1 = max(y0, ty * cpt), min(y0 + sy, (ty + 1) * cpt)
            for tx in range(x0 // cpt, (x0 + sx - 1) // cpt + 1):
                c0, c1 = max(x0, tx * cpt), min(x0 + sx, (tx + 1) * cpt)
                part = box[:, r0 - y0:r1 - y0, c0 - x0:c1 - x0]
                blk = self.blocks.get((tx, ty))
                if blk is None:
                    if not part[_N].any():
                        continue  # a corner of the box no sample reached
                    blk = self.blocks[(tx, ty)] = np.zeros((self.channels, cpt, cpt))
                blk[:, r0 - ty * cpt:r1 - ty * cpt, c0 - tx * cpt:c1 - tx * cpt] += part

    def rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Observed cells sorted by (tile_id, cell): tile_ids (T,), counts (T,), cell (N,) int64, sums (C, N)."""
        keys, counts, cells, sums = [], [], [], []
        for key in sorted(self.blocks):  # tile ids sort by (tx, ty)
            b = self.blocks[key].reshape(self.channels, -1)  # (C, 10000)
            nz = np.flatnonzero(b[_N] > 0)
            if len(nz):
                keys.append(key)
                counts.append(len(nz))
                cells.append(nz)
                sums.append(b[:, nz])
        if not keys:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((self.channels, 0))
        k = np.array(keys, dtype=np.int64)  # (T, 2)
        return (tiles.tile_id(k[:, 0], k[:, 1]), np.array(counts), np.concatenate(cells),
                np.concatenate(sums, axis=1))


def _chunk_poses(frames: Sequence[FrameOutputs], first: int, cfg: EvidenceConfig) -> np.ndarray:
    """(C, 3) float64 poses of a chunk; a bad one raises the frame's own validation error (in frame order)."""
    try:
        pose = np.array([f.pose for f in frames], dtype=np.float64)
        ok = pose.shape == (len(frames), 3) and bool(np.isfinite(pose).all())
    except (TypeError, ValueError):
        ok = False
    if not ok:
        if cfg.validate_frames:
            for k, f in enumerate(frames):
                f.validate(f"frame {first + k}")  # raises at the first bad frame
        raise ValueError(f"frames {first}..{first + len(frames) - 1}: every pose must be three finite numbers")
    return pose


def _chunk_into(frames: Sequence[FrameOutputs], first: int, grid: BEVGrid, cfg: EvidenceConfig,
                out: _TileBlocks) -> None:
    """Add the sums of a run of frames (frame indices first, first + 1, ...) to `out`."""
    pose = _chunk_poses(frames, first, cfg)  # (C, 3)
    reach = np.hypot(grid.x_max, grid.y_max) / tiles.CELL_SIZE + 2  # cells from the pose to a grid corner
    row_x, row_y, col_x, col_y, x0, y0 = _lattice(pose, grid, reach)
    (mx, hx), (my, hy) = _box_range(row_x, col_x), _box_range(row_y, col_y)
    sx, sy = hx - mx + 1, hy - my + 1  # the chunk's box: global cells [x0 + mx, x0 + hx] x [y0 + my, y0 + hy]
    size = sx * sy
    exact = (hy + 1) * sx < _F32_EXACT_INT  # iy * sx + ix is formed in float32 before the offset is removed
    if (size > cfg.max_dense_cells or not exact) and len(frames) > 1:
        half = len(frames) // 2
        _chunk_into(frames[:half], first, grid, cfg, out)
        _chunk_into(frames[half:], first + half, grid, cfg, out)
        return
    if not exact:
        raise ValueError(f"frame {first}: the BEV grid covers more global cells than a float32 index holds "
                         f"exactly ({_F32_EXACT_INT})")
    h, w = grid.rows, grid.cols
    fx = np.empty((h, w), np.float32)  # per-frame buffers, reused: a frame's 20,000 samples stay in cache
    fy = np.empty((h, w), np.float32)
    lin = np.empty(h * w, np.int64)  # int64: torch's fast index_add_ path (int32 takes a ~30x slower one)
    lin2 = lin.reshape(h, w)
    fsx, off = np.float32(sx), np.float32(my * sx + mx)
    # one scatter-add of all three PACE channels per frame; their sum is the sample count (the
    # probabilities sum to 1 within PROB_SUM_TOL), which saves a separate count pass
    acc = torch.zeros((3, size), dtype=torch.float32)  # float32 sums of <= ~1e3 terms: 1e-4 relative, ample
    lin_t = torch.from_numpy(lin)  # shares `lin`
    idx_prior = []
    classes = out.channels > _CHANNELS  # every frame carries class_probs (cell_evidence checked)
    if classes:
        cacc = torch.zeros((NUM_CLASSES, size), dtype=torch.float32)  # integer sums of q = P x 255: exact
        csrc = np.empty((NUM_CLASSES, h * w), np.float32)  # the frame's q, reused (a second index_add_ is
        #                                                      cheaper than one over 6 channels)
    for k, f in enumerate(frames):
        if cfg.validate_frames and not _frame_ok(f, fx):
            f.validate(f"frame {first + k}")  # raises, naming the frame and the problem
        np.add(row_x[k, :, None], col_x[k, None, :], out=fx)  # (H, W) float32 sums of the separable terms
        np.trunc(fx, out=fx)  # ix (>= 0: truncation is the floor)
        np.add(row_y[k, :, None], col_y[k, None, :], out=fy)
        np.trunc(fy, out=fy)  # iy
        fy *= fsx
        fy += fx  # iy * sx + ix: integers below 2**24, exact in float32
        fy -= off
        np.copyto(lin2, fy, casting="unsafe")  # (H*W,) dense index into the chunk's (sy, sx) box
        src = f.pace_probs.reshape(3, -1)  # (3, H*W) view: [reliable, erroneous, empty]
        if src.dtype != np.float32:
            src = src.astype(np.float32)
        prior = f.prior_occupied.ravel()
        obs = f.observed.ravel()
        if classes:
            np.copyto(csrc, f.class_probs.reshape(NUM_CLASSES, -1))  # (3, H*W) uint8 -> float32
        if obs.all():
            acc.index_add_(1, lin_t, torch.from_numpy(src))
            if classes:
                cacc.index_add_(1, lin_t, torch.from_numpy(csrc))
            idx_prior.append(lin.compress(prior))  # a copy: `lin` is overwritten by the next frame
        else:
            li = lin[obs]
            li_t = torch.from_numpy(li)
            acc.index_add_(1, li_t, torch.from_numpy(np.ascontiguousarray(src[:, obs])))
            if classes:
                cacc.index_add_(1, li_t, torch.from_numpy(np.ascontiguousarray(csrc[:, obs])))
            idx_prior.append(li.compress(prior[obs]))
    box = np.empty((out.channels, size))  # (C, size) float64 chunk sums
    np.copyto(box[:3], acc.numpy())  # float32 -> float64
    mass = box[REL] + box[ERR]
    mass += box[EMPTY]  # (size,) = samples, up to rounding (the order of sums.sum(axis=0))
    np.rint(mass, out=box[_N])
    box[_PRIOR] = np.bincount(np.concatenate(idx_prior), minlength=size)
    if classes:
        np.copyto(box[_CLS], cacc.numpy())
    if not cfg.validate_frames:
        # only cells this chunk saw (mass > 0.5) count; validated probabilities give every seen
        # cell a mass >= 1 - PROB_SUM_TOL and leave unseen cells at exact zeros, so this is a no-op then
        box[:, ~(mass > 0.5)] = 0.0
    out.add(box.reshape(out.channels, sy, sx), x0 + mx, y0 + my)


def cell_evidence(frames: Sequence[FrameOutputs], config: EvidenceConfig = EvidenceConfig(),
                  grid: BEVGrid = DEFAULT_GRID) -> TraversalEvidence:
    """Cell evidence and tile summaries of one traversal (no local map; see `traversal_evidence`).

    With `validate_frames`, every frame is checked (`FrameOutputs.validate`) and the first bad one
    raises its ValueError naming "frame i"; nothing is returned then. `class_means` is filled when every
    frame carries class_probs (a source gives them for all its frames or none), else None.
    """
    cfg = config
    classes = len(frames) > 0 and all(f.class_probs is not None for f in frames)
    blocks = _TileBlocks(_CHANNELS + NUM_CLASSES if classes else _CHANNELS)
    for i in range(0, len(frames), cfg.chunk_frames):
        _chunk_into(frames[i:i + cfg.chunk_frames], i, grid, cfg, blocks)
    tile_ids, counts, cell, s = blocks.rows()
    if len(cell) == 0:
        return _empty_evidence(len(frames))
    tid = np.repeat(tile_ids, counts)  # (K,) int64
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])  # (T,) first row of each tile
    rel, err, empty, n = s[REL], s[ERR], s[EMPTY], s[_N]
    mass = rel + err + empty  # = n up to float rounding
    mean_rel = rel / mass
    mean_err = err / mass
    mean_empty = empty / mass
    prior_occ = s[_PRIOR] / n >= cfg.prior_min_share
    occupied = (prior_occ | (mean_rel + mean_err >= cfg.occupied_min_mass)) & (n >= cfg.occupied_min_samples)
    err_dom = mean_err >= cfg.err_dominance * mean_rel  # each occupied cell adds one class's mass (module doc)
    class_means = (s[_CLS] / (CLASS_PROB_SCALE * n)).astype(np.float32) if classes else None  # (3, K)
    return TraversalEvidence(
        frames=len(frames), tile_id=tid, cell=cell.astype(np.int32),
        mean_rel=mean_rel.astype(np.float32), mean_err=mean_err.astype(np.float32),
        mean_empty=mean_empty.astype(np.float32), prior_occupied=prior_occ, samples=n.astype(np.int32),
        tile_ids=tile_ids, tile_cells_observed=counts.astype(np.int32),
        tile_prior_occupied=np.add.reduceat(prior_occ.astype(np.int32), start),
        tile_err_mass=np.add.reduceat(np.where(occupied & err_dom, mean_err, 0.0), start),
        tile_rel_mass=np.add.reduceat(np.where(occupied & ~err_dom, mean_rel, 0.0), start),
        class_means=class_means,
    )


def _empty_evidence(frames: int) -> TraversalEvidence:
    i64, i32, f32 = np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros(0, np.float32)
    return TraversalEvidence(frames=frames, tile_id=i64, cell=i32, mean_rel=f32, mean_err=f32, mean_empty=f32,
                             prior_occupied=np.zeros(0, bool), samples=i32, tile_ids=i64,
                             tile_cells_observed=i32, tile_prior_occupied=i32,
                             tile_err_mass=np.zeros(0), tile_rel_mass=np.zeros(0))


# ---------------------------------------------------------------------------------------------
# traversal-level local map


@dataclass
class _Track:
    cls: int
    pts: np.ndarray  # (N, 2) region metres: dense line, or (NUM_POINTS, 2) latest outline of a crossing
    w: np.ndarray  # (N,) observations averaged into each point (lines)
    score_sum: float
    n: int  # key frames merged
    last: int  # index of the last key frame that updated it
    members: list[np.ndarray] = field(default_factory=list)  # crossing outlines (NUM_POINTS, 2)
    box: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # bbox of pts, kept up to date

    def set_pts(self, pts: np.ndarray, w: np.ndarray) -> None:
        self.pts, self.w = pts, w
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        self.box = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))

    def bbox(self) -> np.ndarray:
        return np.array(self.box)


def _resample(pts: np.ndarray, seg: np.ndarray, n: int) -> np.ndarray:
    """(P, 2) polyline with segment lengths seg (P - 1,) -> (n >= 2, 2) points equally spaced by arc length.

    The arithmetic of `models.bev.resample_polyline` (and of `np.linspace` inside it), in fewer
    numpy calls: the result is identical, bit for bit.
    """
    s = np.empty(len(pts))  # (P,) arc length at each point
    s[0] = 0.0
    np.cumsum(seg, out=s[1:])
    if s[-1] <= 0:
        return np.repeat(pts[:1], n, axis=0)
    step = s[-1] / (n - 1)
    if step == 0:  # a denormal length: np.linspace's own special case
        t = np.linspace(0.0, s[-1], n)
    else:
        t = np.arange(n, dtype=np.float64) * step
        t[-1] = s[-1]
    out = np.empty((n, 2))
    out[:, 0] = np.interp(t, s, pts[:, 0])
    out[:, 1] = np.interp(t, s, pts[:, 1])
    return out


def _seg_lengths(pts: np.ndarray) -> np.ndarray:
    """(P, 2) -> (P - 1,) segment lengths (as np.linalg.norm of np.diff computes them)."""
    d = pts[1:] - pts[:-1]
    return np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])


def _densify(pts: np.ndarray, spacing: float) -> np.ndarray:
    """(P, 2) polyline -> (M, 2) equally spaced points about `spacing` apart (ends kept)."""
    pts = np.asarray(pts, dtype=np.float64)
    seg = _seg_lengths(pts)
    return _resample(pts, seg, max(2, int(np.ceil(float(seg.sum()) / spacing)) + 1))


def _closed_ring(pts: np.ndarray, n: int = NUM_POINTS) -> np.ndarray:
    """(P, 2) outline (closed or not) -> (n, 2) distinct points equally spaced along the closed ring, CCW."""
    pts = np.asarray(pts, dtype=np.float64)
    a, b = pts[0], pts[-1]
    closed = bool(np.all(np.abs(a - b) <= 1e-8 + 1e-5 * np.abs(b)))  # np.allclose(a, b) for finite points
    ring = pts if closed else np.vstack([pts, pts[:1]])
    r = _resample(ring, _seg_lengths(ring), n + 1)[:-1]
    area2 = np.sum(r[:, 0] * np.roll(r[:, 1], -1) - np.roll(r[:, 0], -1) * r[:, 1])
    return r if area2 >= 0 else r[::-1].copy()


def _ring_area(r: np.ndarray) -> float:
    return 0.5 * abs(float(np.sum(r[:, 0] * np.roll(r[:, 1], -1) - np.roll(r[:, 0], -1) * r[:, 1])))


def _bbox_iou(a: np.ndarray, b: np.ndarray) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


@dataclass
class _Overlap:
    """Nearest-point relations between a line v (M, 2) and the window t[lo:hi] of a track."""

    lo: int
    hi: int
    dv: np.ndarray  # (M,) distance of each v point to its nearest track point
    near_t: np.ndarray  # (M,) index (into the whole track) of that nearest point
    dt: np.ndarray  # (hi - lo,) distance of each window point to its nearest v point
    near_v: np.ndarray  # (hi - lo,) index of that nearest v point


def _line_overlap(v: np.ndarray, t: np.ndarray, vbox: tuple, tol: float) -> _Overlap | None:
    """Overlap of v with the track points inside v's box grown by tol (None when there are none)."""
    inside = np.flatnonzero((t[:, 0] >= vbox[0] - tol) & (t[:, 0] <= vbox[2] + tol)
                            & (t[:, 1] >= vbox[1] - tol) & (t[:, 1] <= vbox[3] + tol))
    if len(inside) == 0:
        return None
    lo, hi = int(inside[0]), int(inside[-1]) + 1
    c = v[0]  # centre the coordinates: |a|^2 + |b|^2 - 2 a.b stays exact to ~1e-10 m^2
    a, b = v - c, t[lo:hi] - c
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)  # (M, hi - lo)
    near_t = d2.argmin(axis=1)
    near_v = d2.argmin(axis=0)
    dv = np.sqrt(np.maximum(d2[np.arange(len(v)), near_t], 0.0))
    dt = np.sqrt(np.maximum(d2[near_v, np.arange(hi - lo)], 0.0))
    return _Overlap(lo, hi, dv, near_t + lo, dt, near_v)


def _merge_line(track: _Track, v: np.ndarray, ov: _Overlap, cfg: EvidenceConfig) -> None:
    """Average v (M, 2) into the track laterally and extend the track at its ends with v's overhang."""
    tol = cfg.merge_tol_m
    idx = np.flatnonzero(ov.dv <= tol)
    near_t, near_v = ov.near_t, ov.near_v
    if near_t[idx[-1]] < near_t[idx[0]]:  # v runs against the track: flip it
        m = len(v)
        v, near_t, near_v = v[::-1], near_t[::-1], m - 1 - near_v
        idx = m - 1 - idx[::-1]
    t, w = track.pts.copy(), track.w.copy()
    # lateral averaging of the window's overlapped points towards v (running mean over key frames)
    win = t[ov.lo:ov.hi]  # (K, 2) view
    hit = ov.dt <= tol
    if hit.any():
        n = len(t)
        nxt, prv = np.minimum(np.arange(ov.lo, ov.hi) + 1, n - 1), np.maximum(np.arange(ov.lo, ov.hi) - 1, 0)
        tang = t[nxt] - t[prv]  # (K, 2) central differences
        tang /= np.maximum(np.sqrt((tang * tang).sum(1, keepdims=True)), 1e-9)
        normal = np.stack([-tang[:, 1], tang[:, 0]], axis=-1)
        lat = ((v[near_v] - win) * normal).sum(1, keepdims=True)  # (K, 1) signed lateral offsets
        win += np.where(hit[:, None], lat * normal / (w[ov.lo:ov.hi, None] + 1.0), 0.0)
        w[ov.lo:ov.hi] += hit
    # extension at the ends (only where v's overlap reaches the track's end, so forks do not graft)
    slack = int(np.ceil(tol / cfg.line_spacing_m)) + 1
    first, last = idx[0], idx[-1]
    head, tail = v[:first], v[last + 1:]
    n = len(t)
    if len(head) and near_t[first] <= slack:
        t, w = np.vstack([head, t]), np.concatenate([np.ones(len(head)), w])
    if len(tail) and near_t[last] >= n - 1 - slack:
        t, w = np.vstack([t, tail]), np.concatenate([w, np.ones(len(tail))])
    track.set_pts(t, w)


def _match_line(tracks: list[_Track], v: np.ndarray, cfg: EvidenceConfig) -> tuple[_Track | None, _Overlap | None]:
    """Best track for line v by overlap length, with the overlap; (None, None) when none."""
    best, best_ov, best_o = None, 0.0, None
    tol = cfg.merge_tol_m
    vlo, vhi = v.min(axis=0), v.max(axis=0)
    vbox = (float(vlo[0]), float(vlo[1]), float(vhi[0]), float(vhi[1]))
    for tr in tracks:
        tb = tr.box
        if tb[0] > vbox[2] + tol or tb[2] < vbox[0] - tol or tb[1] > vbox[3] + tol or tb[3] < vbox[1] - tol:
            continue
        o = _line_overlap(v, tr.pts, vbox, tol)
        if o is None:
            continue
        n_ov = int((o.dv <= tol).sum())
        ov_m = n_ov * cfg.line_spacing_m
        if (ov_m >= cfg.min_overlap_m or n_ov >= 0.5 * len(v)) and ov_m > best_ov:
            best, best_ov, best_o = tr, ov_m, o
    return best, best_o


def _add_vector(active: list[_Track], cls: int, pts: np.ndarray, score: float, k: int,
                cfg: EvidenceConfig) -> None:
    same = [t for t in active if t.cls == cls]
    if cls == PED_CROSSING:
        ring = _closed_ring(pts)
        rb = np.concatenate([ring.min(axis=0), ring.max(axis=0)])
        best = max(same, key=lambda t: _bbox_iou(t.bbox(), rb), default=None)
        if best is not None and _bbox_iou(best.bbox(), rb) >= cfg.polygon_iou_min:
            best.members.append(ring)
            best.set_pts(ring, np.ones(len(ring)))
            best.score_sum, best.n, best.last = best.score_sum + score, best.n + 1, k
        else:
            tr = _Track(cls, ring, np.ones(len(ring)), score, 1, k, [ring])
            tr.set_pts(ring, tr.w)
            active.append(tr)
        return
    v = _densify(pts, cfg.line_spacing_m)
    best, o = _match_line(same, v, cfg)
    if best is None:
        tr = _Track(cls, v, np.ones(len(v)), score, 1, k)
        tr.set_pts(v, tr.w)
        active.append(tr)
        return
    _merge_line(best, v, o, cfg)
    best.score_sum, best.n, best.last = best.score_sum + score, best.n + 1, k


def _final_merge(tracks: list[_Track], cfg: EvidenceConfig) -> list[_Track]:
    """Merge line tracks that still overlap (a track that broke at a gap); crossings pass through."""
    out: list[_Track] = []
    for tr in sorted(tracks, key=lambda t: -len(t.pts)):
        if tr.cls == PED_CROSSING:
            out.append(tr)
            continue
        best, o = _match_line([t for t in out if t.cls == tr.cls], tr.pts, cfg)
        if best is None:
            out.append(tr)
        else:
            _merge_line(best, tr.pts, o, cfg)
            best.score_sum, best.n = best.score_sum + tr.score_sum, best.n + tr.n
    return out


def _crossing_outline(members: list[np.ndarray], cfg: EvidenceConfig) -> np.ndarray:
    """Average the complete outlines of a crossing track after cyclic alignment -> (NUM_POINTS, 2)."""
    areas = np.array([_ring_area(m) for m in members])
    ref = members[int(areas.argmax())]
    keep = [m for m, a in zip(members, areas) if a >= cfg.polygon_complete_share * areas.max()]
    aligned = []
    for m in keep:
        n = len(m)
        shifts = m[(np.arange(n)[:, None] + np.arange(n)[None, :]) % n]  # (n, n, 2): shifts[s] = np.roll(m, -s, 0)
        cost = ((shifts - ref[None]) ** 2).sum(axis=(1, 2))
        aligned.append(shifts[int(cost.argmin())])
    return np.mean(aligned, axis=0)


def local_map(frames: Sequence[FrameOutputs], config: EvidenceConfig = EvidenceConfig()) -> list[Observation]:
    """Merge the frames' vectors into one traversal-level local map in the region frame."""
    cfg = config
    active: list[_Track] = []
    done: list[_Track] = []
    last_pose = None
    k = -1
    for f in frames:
        x, y, yaw = f.pose
        if last_pose is not None:
            moved = np.hypot(x - last_pose[0], y - last_pose[1])
            turned = abs((yaw - last_pose[2] + np.pi) % (2 * np.pi) - np.pi)
            if moved < cfg.keyframe_spacing_m and turned < cfg.keyframe_yaw_rad:
                continue
        last_pose = (x, y, yaw)
        k += 1
        still = []
        for t in active:
            (still if k - t.last <= cfg.max_gap_keyframes else done).append(t)
        active = still
        for vec in f.vectors:
            _add_vector(active, int(vec.cls), ego_to_region(vec.pts, x, y, yaw), float(vec.score), k, cfg)
    tracks = _final_merge(done + active, cfg)
    out: list[Observation] = []
    for t in tracks:
        if t.n < cfg.min_frames:
            continue
        if t.cls == PED_CROSSING:
            geom = Polygon(_crossing_outline(t.members, cfg))
            if not geom.is_valid:
                geom = Polygon(t.members[int(np.argmax([_ring_area(m) for m in t.members]))])
            rep = geom.centroid
        else:
            geom = shapely.simplify(LineString(t.pts), cfg.simplify_tol_m)
            rep = geom.interpolate(0.5, normalized=True)
        if geom.is_empty or (isinstance(geom, LineString) and geom.length <= 0):
            continue
        tid, _ = tiles.cell_of(np.array([rep.x]), np.array([rep.y]))
        out.append(Observation(cls=t.cls, geom=geom, score=t.score_sum / t.n, tile_id=int(tid[0]), n_frames=t.n))
    return out


def traversal_evidence(frames: Sequence[FrameOutputs], config: EvidenceConfig = EvidenceConfig(),
                       grid: BEVGrid = DEFAULT_GRID) -> TraversalEvidence:
    """Cell evidence, tile summaries and the local map of one traversal (one drive log)."""
    ev = cell_evidence(frames, config, grid)
    ev.observations = local_map(frames, config)
    return ev
