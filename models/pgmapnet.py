"""PGMapNet: SD-map prior + global map memory -> unified prior mask -> prior instance embeddings,
decoded by a multi-point state-space (Mamba-2) decoder (PGMapNet section 2), sharing the BEV
encoder, the query/point heads and the matcher pieces with PriorMaskMap.

Inputs (dict of tensors, batch B; same batch dict as PriorMaskMap plus):
  sensor (B, C_s, 200, 100); sd_raster (B, 1, 200, 100) SD road centrelines in the ego frame (use_sd);
  memory_raster (B, 3, 200, 100) earlier predictions, zeros when none (use_global_memory);
  optional prev_bev (B, C, h, w) (the "bev" output of the previous frame) and ego_motion (B, 3) =
  (dx m, dy m, dyaw rad), the current ego pose in the previous ego frame (use_temporal);
  with use_anchors: anchor_pts (B, A, P, 2) normalised, anchor_cls (B, A) long, anchor_valid (B, A) bool,
  anchor_src (B, A) long (optional: ANCHOR_MEMORY or ANCHOR_SD; anchors of an input the network ablates are dropped)
  (changedet.synth.sd_anchors: memory vectors first, then SD candidates); a batch without them, or
  with no valid slot, runs every query free.
Outputs (dict):
  pred_logits (B, Q, 3); pred_pts (B, Q, P, 2) normalised (BEVGrid.normalize of cfg.grid());
  mask_logits (B, Q, h, w) prior instance masks; seg_logits (B, 3, 200, 100) semantic mask from M_U;
  m_sd (B, C, h, w) or None; bev (B, C, h, w) BEV features for the next frame's temporal fusion;
  aux: list of {pred_logits, pred_pts} of the earlier decoder layers; one2many: None.

Anchored queries (ours, use_anchors; PriorMaskMap's `_anchors`): query i < min(A, num_anchors, Q) with a
valid anchor starts at it - its reference points are the anchor's points (MapDecoder ref_init / ref_mask),
a learned projection of an anchor token (the decoder's value map sampled along the anchor's points and
averaged, plus a learned embedding of its class) is added to its instance query, and its class logits get
a learned bonus for the anchor's class (cls_bias, starting so that it scores anchor_cls_logit). The
remaining queries stay free. Untrained, an anchored query's points are its anchor's (the regression heads
start at zero).

Multi-point SSM decoder layer (paper Eq. 1-3), per map point (q, p) with reference r_qp:
  Eq. 1  offsets d_qpk = Linear(x_qp + pos_qp), K per point, in BEV feature cells;
  Eq. 2  s_qp = Linear(concat_k bilinear(F, r_qp + d_qpk)) (grid_sample), x <- LN(x + s);
  Eq. 3  the Q x P point features as sequences in two orders - instance-major (the points of one
         instance in a row, then the next instance) and point-major (point p of every instance in a
         row), each also reversed when ssm_bidirectional (a causal scan alone would leave the first
         point of the first instance blind) - through one Mamba-2 block (shared weights, outputs
         averaged, residual), then two 1D convolutions along each instance's points (residual, LN)
         give the updated queries.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from models.decoder import MapDecoder, normalised_to_grid
from models.encoder import BEVEncoder
from models.map_memory import MapMemoryFusion
from models.pgmapnet_config import PGMapNetConfig
from models.sd_fusion import SDFusion
from models.ssm import Mamba2Block

MASK_POOL_EPS = 1e-6  # masked average pooling denominator floor

ANCHOR_MEMORY, ANCHOR_SD = 0, 1  # anchor_src values: made from the map memory / from the SD roads


class PriorInstanceEmbedding(nn.Module):
    """M_U (B, C, h, w), F_BEV (B, C, h, w) -> mask_logits (B, Q, h, w), embeddings (B, Q, C).

    M_ins = sigmoid(conv(M_U)) weighs F_BEV: one map and one embedding (masked average) per instance
    query, then a linear layer; the result is added to the decoder's instance queries.
    """

    def __init__(self, cfg: PGMapNetConfig) -> None:
        super().__init__()
        self.mask_conv = nn.Conv2d(cfg.embed_dim, cfg.num_queries, 3, padding=1)
        self.proj = nn.Linear(cfg.embed_dim, cfg.embed_dim)

    def forward(self, m_u: torch.Tensor, f_bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self.mask_conv(m_u)  # (B, Q, h, w)
        m_ins = logits.sigmoid()
        pooled = torch.einsum("bqhw,bchw->bqc", m_ins, f_bev) / (m_ins.sum(dim=(2, 3))[..., None] + MASK_POOL_EPS)
        return logits, self.proj(pooled)


class SSMDecoderLayer(nn.Module):
    """Eq. 1-3 (module doc). Same call signature as models.decoder.DecoderLayer."""

    def __init__(self, cfg: PGMapNetConfig) -> None:
        super().__init__()
        c, k = cfg.embed_dim, cfg.sample_points
        self.k = k
        self.offsets = nn.Linear(c, k * 2)  # Eq. 1
        self.value = nn.Conv2d(c, c, 1)
        self.gather = nn.Linear(k * c, c)  # Eq. 2: the K samples of a point -> one feature
        self.n1, self.n2, self.n3 = nn.LayerNorm(c), nn.LayerNorm(c), nn.LayerNorm(c)
        self.ssm = Mamba2Block(
            c, cfg.ssm_d_state, cfg.ssm_expand, cfg.ssm_headdim, cfg.ssm_d_conv, cfg.ssm_chunk,
            cfg.ssm_dt_min, cfg.ssm_dt_max, cfg.ssm_a_min, cfg.ssm_a_max,
        )
        pad = cfg.point_conv_kernel // 2
        self.conv1 = nn.Conv1d(c, c, cfg.point_conv_kernel, padding=pad)  # Eq. 3: two convolutions
        self.conv2 = nn.Conv1d(c, c, cfg.point_conv_kernel, padding=pad)
        self.bidirectional = cfg.ssm_bidirectional
        self.scan = "chunked"  # "naive" runs the same numbers by the sequential loop (tests)
        self._reset()

    def _reset(self) -> None:
        # offsets start on a ring of radius 1 feature cell around the point (Deformable-DETR-like init)
        nn.init.zeros_(self.offsets.weight)
        ang = torch.arange(self.k, dtype=torch.float32) * (2.0 * math.pi / self.k)
        with torch.no_grad():
            self.offsets.bias.copy_(torch.stack([ang.cos(), ang.sin()], -1).flatten())

    def forward(
        self,
        x: torch.Tensor,
        pos: torch.Tensor,
        ref: torch.Tensor,
        value_map: torch.Tensor,
        inter_mask: torch.Tensor | None,
    ) -> torch.Tensor:
        """x, pos (B, Q, P, C); ref (B, Q, P, 2) normalised; value_map (B, C, h, w) -> (B, Q, P, C)."""
        if inter_mask is not None:
            raise ValueError("SSMDecoderLayer: query groups (one-to-many) are not supported")
        b, q, p, c = x.shape
        h, w = value_map.shape[-2:]
        off = self.offsets(x + pos).reshape(b, q * p, self.k, 2)  # Eq. 1, (gx, gy) in cells
        cell = torch.tensor([2.0 / w, 2.0 / h], dtype=x.dtype, device=x.device)
        loc = normalised_to_grid(ref).reshape(b, q * p, 1, 2) + off * cell  # (B, QP, K, 2) Eq. 2 positions
        sampled = F.grid_sample(self.value(value_map), loc, mode="bilinear", padding_mode="zeros", align_corners=False)
        sampled = sampled.permute(0, 2, 3, 1).reshape(b, q, p, self.k * c)  # (B, Q, P, K*C)
        x = self.n1(x + self.gather(sampled))
        seq_inst = x.reshape(b, q * p, c)  # instance-major
        seq_point = x.transpose(1, 2).reshape(b, p * q, c)  # point-major
        seqs = [seq_inst, seq_point]
        if self.bidirectional:
            seqs += [seq_inst.flip(1), seq_point.flip(1)]
        y = self.ssm(self.n2(torch.cat(seqs, dim=0)), self.scan).split(b, dim=0)  # each (B, QP, C)
        y_inst, y_point = y[0], y[1]
        if self.bidirectional:
            y_inst, y_point = y_inst + y[2].flip(1), y_point + y[3].flip(1)
        mix = y_inst.reshape(b, q, p, c) + y_point.reshape(b, p, q, c).transpose(1, 2)
        x = x + mix / len(seqs)  # Eq. 3 sequence mixing
        xc = x.reshape(b * q, p, c).transpose(1, 2)  # (BQ, C, P)
        upd = self.conv2(F.relu(self.conv1(xc))).transpose(1, 2).reshape(b, q, p, c)
        return self.n3(x + upd)


class SSMMapDecoder(MapDecoder):
    """MapDecoder (queries, reference points, per-layer class / point heads) with SSM layers."""

    def __init__(self, cfg: PGMapNetConfig) -> None:
        super().__init__(cfg.base())
        self.layers = nn.ModuleList([SSMDecoderLayer(cfg) for _ in range(cfg.num_decoder_layers)])

    def set_scan(self, scan: str) -> None:
        """'chunked' (default) or 'naive' for every layer's Mamba-2 block."""
        for layer in self.layers:
            layer.scan = scan


def ego_motion_theta(ego_motion: torch.Tensor, x_max: float, y_max: float) -> torch.Tensor:
    """ego_motion (B, 3) (dx, dy, dyaw): current ego pose in the previous ego frame -> (B, 2, 3) affine_grid theta
    mapping current-frame grid coordinates (gx = -y / y_max, gy = -x / x_max) to previous-frame ones."""
    if ego_motion.dim() != 2 or ego_motion.shape[1] != 3:
        raise ValueError(f"ego_motion must be (B, 3) = (dx, dy, dyaw), got {tuple(ego_motion.shape)}")
    dx, dy, yaw = ego_motion.unbind(-1)
    cos, sin = yaw.cos(), yaw.sin()
    # p_prev = R p_cur + t with p = M g, M = [[0, -x_max], [-y_max, 0]]  ->  g_prev = M^-1 R M g + M^-1 t
    r00, r01 = cos, (x_max / y_max) * sin  # M^-1 R M
    r10, r11 = -(y_max / x_max) * sin, cos
    t0, t1 = -dy / y_max, -dx / x_max  # M^-1 t
    return torch.stack([torch.stack([r00, r01, t0], -1), torch.stack([r10, r11, t1], -1)], dim=1)


def warp_bev(prev_bev: torch.Tensor, ego_motion: torch.Tensor, x_max: float, y_max: float) -> torch.Tensor:
    """prev_bev (B, C, h, w) in the previous ego frame -> (B, C, h, w) in the current one (zeros outside)."""
    theta = ego_motion_theta(ego_motion.to(prev_bev.dtype), x_max, y_max)
    grid = F.affine_grid(theta, list(prev_bev.shape), align_corners=False)
    return F.grid_sample(prev_bev, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


class ConvGRU(nn.Module):
    """h' = (1 - z) h + z n with convolutional gates: x (B, C, h, w) input, h (B, C, h, w) state."""

    def __init__(self, c: int, kernel: int) -> None:
        super().__init__()
        self.gates = nn.Conv2d(2 * c, 2 * c, kernel, padding=kernel // 2)
        self.cand = nn.Conv2d(2 * c, c, kernel, padding=kernel // 2)

    def forward(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        z, r = torch.sigmoid(self.gates(torch.cat([x, h], 1))).chunk(2, dim=1)
        n = torch.tanh(self.cand(torch.cat([x, r * h], 1)))
        return (1 - z) * h + z * n


class PGMapNet(nn.Module):
    def __init__(self, cfg: PGMapNetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        base = cfg.base()
        c = cfg.embed_dim
        self.grid = cfg.grid()
        self.encoder = BEVEncoder(base)
        self.temporal = ConvGRU(c, cfg.gru_kernel) if cfg.use_temporal else None
        self.sd_fusion = SDFusion(cfg) if cfg.use_sd else None
        self.memory = MapMemoryFusion(cfg, use_memory=cfg.use_global_memory)
        self.prior_inst = PriorInstanceEmbedding(cfg)
        self.seg_head = nn.Conv2d(c, cfg.num_classes, 1)
        self.inst_queries = nn.Embedding(cfg.num_queries, c)
        self.decoder = SSMMapDecoder(cfg) if cfg.use_ssm_decoder else MapDecoder(base)
        self.anchor_proj = self.anchor_cls_emb = self.anchor_cls_gain = None
        if cfg.use_anchors:
            self.anchor_cls_emb = nn.Embedding(cfg.num_classes, c)  # the anchor's class, part of its token
            self.anchor_proj = nn.Linear(c, c)  # anchor token -> query embedding
            # logit bonus for the anchor's class: starts so that an anchored query scores anchor_cls_logit
            start = cfg.anchor_cls_logit + math.log((1.0 - cfg.cls_prior_prob) / cfg.cls_prior_prob)
            self.anchor_cls_gain = nn.Parameter(torch.tensor(float(start)))

    def _anchors(self, queries: torch.Tensor, value: torch.Tensor, batch: dict) -> dict:
        """Anchored queries (module doc): queries (B, Q, C), value (B, C, h, w) the decoder's value map
        -> {queries (B, Q, C), ref_init (B, Q, P, 2), ref_mask (B, Q) bool, cls_bias (B, Q, K)};
        {queries} alone when the batch has no anchors."""
        cfg = self.cfg
        if batch.get("anchor_pts") is None:
            return {"queries": queries}
        pts = batch["anchor_pts"].to(queries.dtype)  # (B, A, P, 2)
        if pts.dim() != 4 or pts.shape[0] != queries.shape[0] or pts.shape[2:] != (cfg.num_points, 2):
            raise ValueError(f"anchor_pts must be (B, A, {cfg.num_points}, 2), got {tuple(pts.shape)}")
        b, a = pts.shape[:2]
        cls, valid = batch["anchor_cls"].long(), batch["anchor_valid"].bool()  # (B, A), (B, A)
        if cls.shape != (b, a) or valid.shape != (b, a):
            raise ValueError(f"anchor_cls and anchor_valid must be {(b, a)}, got {tuple(cls.shape)}, {tuple(valid.shape)}")
        src = batch.get("anchor_src")  # (B, A) long: ANCHOR_MEMORY / ANCHOR_SD; a network without that input
        if src is not None:  # (-nomem, -nosd) does not read the anchors made from it either
            src = src.long()
            valid = valid & (((src == ANCHOR_MEMORY) & cfg.use_global_memory) | ((src == ANCHOR_SD) & cfg.use_sd))
        q, c = queries.shape[1:]
        n = min(a, cfg.num_anchors, q)
        pts, cls, valid = pts[:, :n], cls[:, :n].clamp(0, cfg.num_classes - 1), valid[:, :n]
        vmask = valid[..., None].to(queries.dtype)  # (B, n, 1)
        sampled = F.grid_sample(value, normalised_to_grid(pts), mode="bilinear", padding_mode="zeros",
                                align_corners=False)  # (B, C, n, P)
        token = sampled.mean(dim=3).transpose(1, 2) + self.anchor_cls_emb(cls)  # (B, n, C)
        extra = queries.new_zeros((b, q - n, c))
        queries = queries + torch.cat([self.anchor_proj(token) * vmask, extra], dim=1)  # (B, Q, C)
        ref_init = pts.new_zeros((b, q, cfg.num_points, 2))
        ref_init[:, :n] = pts
        ref_mask = torch.zeros((b, q), dtype=torch.bool, device=pts.device)
        ref_mask[:, :n] = valid
        cls_bias = queries.new_zeros((b, q, cfg.num_classes))
        cls_bias[:, :n] = self.anchor_cls_gain * F.one_hot(cls, cfg.num_classes).to(queries.dtype) * vmask
        return {"queries": queries, "ref_init": ref_init, "ref_mask": ref_mask, "cls_bias": cls_bias}

    def _raster(self, batch: dict, key: str, channels: int, ref: torch.Tensor) -> torch.Tensor:
        if batch.get(key) is None:
            raise ValueError(f"PGMapNet: the batch has no {key!r} (needed by this config)")
        r = batch[key].to(ref.dtype)
        want = (ref.shape[0], channels, self.cfg.bev_rows, self.cfg.bev_cols)
        if tuple(r.shape) != want:
            raise ValueError(f"{key} must be {want}, got {tuple(r.shape)}")
        return r

    def forward(self, batch: dict) -> dict:
        cfg = self.cfg
        sensor = batch["sensor"]
        if sensor.dim() != 4 or sensor.shape[1:] != (cfg.sensor_channels, cfg.bev_rows, cfg.bev_cols):
            raise ValueError(
                f"sensor must be (B, {cfg.sensor_channels}, {cfg.bev_rows}, {cfg.bev_cols}), got {tuple(sensor.shape)}"
            )
        b = sensor.shape[0]
        f_bev, _ = self.encoder(sensor)  # (B, C, h, w)
        if self.temporal is not None and batch.get("prev_bev") is not None:
            if batch.get("ego_motion") is None:
                raise ValueError("PGMapNet: prev_bev given without ego_motion (B, 3)")
            prev = warp_bev(batch["prev_bev"].to(f_bev.dtype), batch["ego_motion"], self.grid.x_max, self.grid.y_max)
            if prev.shape != f_bev.shape:
                raise ValueError(f"prev_bev must be {tuple(f_bev.shape)}, got {tuple(batch['prev_bev'].shape)}")
            f_bev = self.temporal(f_bev, prev)
        out: dict = {"bev": f_bev, "m_sd": None, "one2many": None}
        prior = f_bev
        if self.sd_fusion is not None:
            prior = self.sd_fusion(f_bev, self._raster(batch, "sd_raster", cfg.sd_channels, sensor))  # M_SD
            out["m_sd"] = prior
        memory = self._raster(batch, "memory_raster", cfg.memory_channels, sensor) if cfg.use_global_memory else None
        m_u = self.memory(prior, memory)  # (B, C, h, w) unified prior mask features
        mask_logits, inst_emb = self.prior_inst(m_u, f_bev)  # (B, Q, h, w), (B, Q, C)
        out["mask_logits"] = mask_logits
        out["seg_logits"] = F.interpolate(
            self.seg_head(m_u), size=(cfg.bev_rows, cfg.bev_cols), mode="bilinear", align_corners=False
        )  # (B, 3, H, W)
        queries = self.inst_queries.weight[None].expand(b, -1, -1) + inst_emb  # (B, Q, C)
        value = f_bev + m_u  # (B, C, h, w) the decoder's value map
        anchors = self._anchors(queries, value, batch) if cfg.use_anchors else {"queries": queries}
        layers = self.decoder(anchors["queries"], value, None, anchors.get("ref_init"), anchors.get("ref_mask"),
                              anchors.get("cls_bias"))
        one = [{"pred_logits": lg, "pred_pts": p} for lg, p in layers]
        out.update(one[-1])
        out["aux"] = one[:-1]
        return out


def build_pgmapnet(cfg: PGMapNetConfig) -> PGMapNet:
    return PGMapNet(cfg)
