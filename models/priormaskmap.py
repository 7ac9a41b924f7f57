"""PriorMaskMap and its baselines in one network, switched by ModelConfig.variant.

Inputs (dict of tensors, batch B; see docs/model.md):
  sensor (B, C_s, 200, 100); prior_pts (B, N, M, 2) normalised; prior_cls (B, N) long;
  prior_valid (B, N) bool; prior_raster (B, 3, 200, 100); in training also gt_raster (B, 3, 200, 100)
  (PACE mixing, Eq. 3) - "noprior" needs only sensor.
Outputs (dict):
  pred_logits (B, Q, 3); pred_pts (B, Q, P, 2) normalised (in evaluation with more than N valid prior
  instances: more outputs, the extra ones from anchored passes over the later instances, `_later_chunks`); seg_logits (B, 3, 200, 100);
  pace_logits (B, 3, 200, 100) [reliable, erroneous, empty] and beta (B, 1, 200, 100) - None for the
  baselines; prior_raster_used (B, 3, 200, 100) the raster the network saw (mixed in training);
  aux: list of {pred_logits, pred_pts} of the earlier decoder layers; one2many: the same for the
  one-to-many queries in training (None otherwise).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from models.bev import DEFAULT_GRID, BEVGrid
from models.cgpf import CRM, SCP
from models.config import ModelConfig
from models.decoder import MapDecoder
from models.dpqg import DPQG, cmask_cells, sample_cells
from models.encoder import BEVEncoder, conv_gn_relu
from models.pace import OCC_THRESHOLD, PACE, RELIABLE, mix_prior_raster

NO_QUERY_LOGIT = -1e4  # class logit of an output that stands for no instance (a padding prior slot)


class PriorMaskMap(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.embed_dim
        self.encoder = BEVEncoder(cfg)
        n_inst = cfg.num_queries + (cfg.num_queries_one2many if cfg.one_to_many else 0)
        self.inst_queries = nn.Embedding(n_inst, c)
        self.pace = self.dpqg = self.scp = self.crm = self.fuse = self.anchor_proj = None
        self.anchored = cfg.variant == "priormaskmap" and cfg.use_vector_prior and cfg.anchor_queries
        if self.anchored:
            self.anchor_proj = nn.Linear(c, c)  # instance token summary -> query embedding
            # logit bonus for the prior's class: starts so that an anchored query scores anchor_cls_logit
            start = cfg.anchor_cls_logit + math.log((1.0 - cfg.cls_prior_prob) / cfg.cls_prior_prob)
            self.anchor_cls_gain = nn.Parameter(torch.tensor(float(start)))
        if cfg.variant == "priormaskmap":
            self.pace = PACE(cfg)
            self.dpqg = DPQG(cfg, use_vectors=cfg.use_vector_prior)
            self.scp = SCP(cfg) if cfg.use_scp else None
            self.crm = CRM(cfg) if cfg.use_crm else None
        elif cfg.variant == "hrmapnet":
            self.dpqg = DPQG(cfg, use_vectors=False)
            self.fuse = conv_gn_relu(c + cfg.num_classes, c, cfg.norm_groups)
        self.seg_head = nn.Conv2d(c, cfg.num_classes, 1)
        self.decoder = MapDecoder(cfg)

    def _inter_mask(self, n_inst: int, device: torch.device) -> torch.Tensor | None:
        """(Qt, Qt) bool: one-to-one and one-to-many queries do not attend to each other (MapTRv2)."""
        q = self.cfg.num_queries
        if n_inst == q:
            return None
        group = torch.arange(n_inst, device=device) >= q
        return group[:, None] != group[None, :]

    def _small(self, raster: torch.Tensor) -> torch.Tensor:
        s = self.cfg.bev_stride
        return F.max_pool2d(raster, s) if s > 1 else raster

    def _anchors(self, queries: torch.Tensor, tokens: torch.Tensor, pts: torch.Tensor, cls: torch.Tensor,
                 valid: torch.Tensor) -> dict:
        """Prior-anchored queries (config anchor_queries): query i < min(N, Qt) starts at prior instance i.

        queries (B, Qt, C); tokens (B, N*M, C) the C_mask-ed vector tokens (Eq. 7: masked points are zero);
        pts (B, N, M, 2) normalised; cls (B, N) long; valid (B, N) bool
        -> {queries (B, Qt, C), ref_init (B, Qt, P, 2), ref_mask (B, Qt) bool, cls_bias (B, Qt, K)}.
        """
        cfg = self.cfg
        b, n, m, _ = pts.shape
        qt, c = queries.shape[1], queries.shape[2]
        if m != cfg.num_points:
            raise ValueError(f"prior vectors have {m} points, the decoder {cfg.num_points}")
        summary = tokens.reshape(b, n, m, c).mean(dim=2) * valid[..., None].to(tokens.dtype)  # (B, N, C)
        n = min(n, qt)  # a config with fewer queries than prior instances anchors the first ones
        pts, cls, valid, summary = pts[:, :n], cls[:, :n], valid[:, :n], summary[:, :n]
        extra = torch.zeros((b, qt - n, c), dtype=queries.dtype, device=queries.device)
        queries = queries + torch.cat([self.anchor_proj(summary), extra], dim=1)  # (B, Qt, C)
        ref_init = torch.zeros((b, qt, m, 2), dtype=pts.dtype, device=pts.device)
        ref_init[:, :n] = pts
        ref_mask = torch.zeros((b, qt), dtype=torch.bool, device=pts.device)
        ref_mask[:, :n] = valid
        onehot = F.one_hot(cls.clamp(0, cfg.num_classes - 1), cfg.num_classes).to(queries.dtype)  # (B, N, K)
        cls_bias = torch.zeros((b, qt, cfg.num_classes), dtype=queries.dtype, device=queries.device)
        cls_bias[:, :n] = self.anchor_cls_gain * onehot * valid[..., None].to(queries.dtype)
        return {"queries": queries, "ref_init": ref_init, "ref_mask": ref_mask, "cls_bias": cls_bias}

    def _later_chunks(self, batch: dict, keep: torch.Tensor, raster_tokens: tuple, ctx: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """Evaluation with more prior instances than the network's N: every further chunk of N instances
        gets its own anchored decoder pass over the same BEV context, PACE and raster tokens.

        keep (B, H, W) C_mask cells; ctx (B, C, h, w) -> extra logits (B, E, K), points (B, E, P, 2): one
        output per slot of the chunks past the first N that hold an instance in some sample (slots are
        filled nearest first, so the chunks stop at the first empty one); padding slots get NO_QUERY_LOGIT.
        """
        cfg = self.cfg
        n_net, q = cfg.num_prior_instances, cfg.num_queries
        pts_all = batch["prior_pts"].to(ctx.dtype)  # (B, N_in, M, 2)
        cls_all, valid_all = batch["prior_cls"].long(), batch["prior_valid"].bool()
        b = ctx.shape[0]
        logits, points = [], []
        for a in range(n_net, pts_all.shape[1], n_net):
            pts, cls_p, valid_p = pts_all[:, a : a + n_net], cls_all[:, a : a + n_net], valid_all[:, a : a + n_net]
            n_c = pts.shape[1]
            if not valid_p.any():
                break
            vec = self.dpqg.vector_tokens(pts, cls_p, valid_p, sample_cells(keep, pts))
            queries = self.inst_queries.weight[:q][None].expand(b, -1, -1)  # (B, Q, C)
            anchors = self._anchors(queries, vec[0], pts, cls_p, valid_p)
            queries = self.dpqg(anchors.pop("queries"), [raster_tokens, vec])
            lg, p = self.decoder(queries, ctx, None, anchors["ref_init"], anchors["ref_mask"], anchors["cls_bias"])[-1]
            lg = lg[:, :n_c].masked_fill(~valid_p[..., None], NO_QUERY_LOGIT)  # only the anchored queries count
            logits.append(lg)
            points.append(p[:, :n_c])
        return torch.cat(logits, dim=1), torch.cat(points, dim=1)

    def forward(self, batch: dict) -> dict:
        cfg = self.cfg
        sensor = batch["sensor"]
        if sensor.dim() != 4 or sensor.shape[1:] != (cfg.sensor_channels, cfg.bev_rows, cfg.bev_cols):
            raise ValueError(
                f"sensor must be (B, {cfg.sensor_channels}, {cfg.bev_rows}, {cfg.bev_cols}), got {tuple(sensor.shape)}"
            )
        b = sensor.shape[0]
        f_bev, stem = self.encoder(sensor)  # (B, C, h, w), (B, C_stem, H, W)
        use_o2m = cfg.one_to_many and self.training
        n_inst = cfg.num_queries + (cfg.num_queries_one2many if use_o2m else 0)
        queries = self.inst_queries.weight[:n_inst][None].expand(b, -1, -1)  # (B, Qt, C)
        out: dict = {"pace_logits": None, "beta": None, "prior_raster_used": None}
        anchors: dict = {}

        if cfg.variant == "noprior":
            ctx = f_bev
        else:
            raster = batch["prior_raster"].to(sensor.dtype)  # (B, 3, H, W)
            if raster.shape != (b, cfg.num_classes, cfg.bev_rows, cfg.bev_cols):
                raise ValueError(f"prior_raster must be (B, 3, {cfg.bev_rows}, {cfg.bev_cols}), got {tuple(raster.shape)}")
            if cfg.variant == "hrmapnet":
                occupied = (raster > OCC_THRESHOLD).any(dim=1)  # (B, H, W): every prior cell, trusted
                queries = self.dpqg(queries, [self.dpqg.raster_tokens(raster, occupied)])
                ctx = self.fuse(torch.cat([f_bev, self._small(raster)], dim=1))
            else:
                if self.training and cfg.mix_alpha > 0 and batch.get("gt_raster") is not None:
                    raster = mix_prior_raster(raster, batch["gt_raster"].to(raster.dtype), cfg.mix_patch, cfg.mix_alpha)
                out["prior_raster_used"] = raster
                small = self._small(raster)
                pace_logits = self.pace(f_bev, stem, raster, sensor)  # (B, 3, H, W)
                probs = pace_logits.softmax(dim=1)
                keep = cmask_cells(probs.detach(), cfg.tau_occ)  # (B, H, W) Eq. 5-6
                raster_tokens = self.dpqg.raster_tokens(raster, keep)
                tokens = [raster_tokens]
                if cfg.use_vector_prior:
                    n_net = cfg.num_prior_instances
                    pts_all = batch["prior_pts"].to(sensor.dtype)  # (B, N_in, M, 2): N_in may exceed N
                    cls_all, valid_all = batch["prior_cls"].long(), batch["prior_valid"].bool()
                    pts, cls_p, valid_p = pts_all[:, :n_net], cls_all[:, :n_net], valid_all[:, :n_net]
                    point_keep = sample_cells(keep, pts)  # (B, N, M)
                    tokens.append(self.dpqg.vector_tokens(pts, cls_p, valid_p, point_keep))
                    if self.anchored:
                        anchors = self._anchors(queries, tokens[-1][0], pts, cls_p, valid_p)
                        queries = anchors.pop("queries")
                queries = self.dpqg(queries, tokens)
                f_enh = self.scp(f_bev, probs, small) if self.scp is not None else f_bev
                if self.crm is not None:
                    beta, ctx = self.crm(f_enh, probs, raster, small)
                else:
                    beta, ctx = probs[:, RELIABLE : RELIABLE + 1], f_enh
                out["pace_logits"], out["beta"] = pace_logits, beta

        seg = F.interpolate(self.seg_head(ctx), size=(cfg.bev_rows, cfg.bev_cols), mode="bilinear", align_corners=False)
        out["seg_logits"] = seg
        layers = self.decoder(queries, ctx, self._inter_mask(n_inst, sensor.device), anchors.get("ref_init"),
                              anchors.get("ref_mask"), anchors.get("cls_bias"))
        q = cfg.num_queries
        one = [{"pred_logits": lg[:, :q], "pred_pts": p[:, :q]} for lg, p in layers]
        out.update(one[-1])
        if self.anchored and not self.training and batch["prior_valid"][:, cfg.num_prior_instances :].any():
            extra_logits, extra_pts = self._later_chunks(batch, keep, raster_tokens, ctx)
            out["pred_logits"] = torch.cat([out["pred_logits"], extra_logits], dim=1)
            out["pred_pts"] = torch.cat([out["pred_pts"], extra_pts], dim=1)
        out["aux"] = one[:-1]
        out["one2many"] = None
        if use_o2m:
            many = [{"pred_logits": lg[:, q:], "pred_pts": p[:, q:]} for lg, p in layers]
            out["one2many"] = dict(many[-1], aux=many[:-1])
        return out


class PACEStage(nn.Module):
    """The PACE-first training stage (ours): the network's BEV encoder and PACE U-Net only, no decoder.

    A dense per-cell head trains many times faster alone than inside the whole network (no Hungarian
    matching, no decoder), so it can see far more frames at a larger batch; the whole network is then
    fine-tuned from it. It shares the modules of `net` (parameter names "encoder.*", "pace.*" as in the
    network), so training it trains them in place and the network is saved as usual.
    """

    def __init__(self, net: PriorMaskMap) -> None:
        super().__init__()
        if net.cfg.variant != "priormaskmap":
            raise ValueError(f"the PACE stage needs a PriorMaskMap variant with PACE, got {net.cfg.variant!r}")
        self.cfg = net.cfg
        self.encoder = net.encoder
        self.pace = net.pace

    def forward(self, batch: dict) -> dict:
        """batch sensor (B, 3, H, W), prior_raster (B, 3, H, W), gt_raster in training (Eq. 3 mixing)
        -> pace_logits (B, 3, H, W) and prior_raster_used (B, 3, H, W), the raster PACE saw."""
        cfg = self.cfg
        sensor = batch["sensor"]
        f_bev, stem = self.encoder(sensor)  # (B, C, h, w), (B, C_stem, H, W)
        raster = batch["prior_raster"].to(sensor.dtype)  # (B, 3, H, W)
        if self.training and cfg.mix_alpha > 0 and batch.get("gt_raster") is not None:
            raster = mix_prior_raster(raster, batch["gt_raster"].to(raster.dtype), cfg.mix_patch, cfg.mix_alpha)
        return {"pace_logits": self.pace(f_bev, stem, raster, sensor), "prior_raster_used": raster}


def build_model(cfg: ModelConfig) -> PriorMaskMap:
    return PriorMaskMap(cfg)


@torch.no_grad()
def postprocess(
    outputs: dict, score_threshold: float = 0.0, grid: BEVGrid = DEFAULT_GRID
) -> list[list[tuple[int, np.ndarray, float]]]:
    """outputs -> per sample a list of (cls, pts_ego (P, 2) metres, score), best first.

    MapTR's decoding: sigmoid scores of all (query, class) pairs, the top Q of them (so one query may
    appear with two classes); pairs scoring below score_threshold are dropped. Q is per frame: the
    queries plus one output per prior instance past the network's N (`_later_chunks`).
    """
    logits, pts = outputs["pred_logits"], outputs["pred_pts"]  # (B, Q, K), (B, Q, P, 2)
    b, q, k = logits.shape
    scores = logits.sigmoid().reshape(b, q * k)
    top, idx = scores.topk(q, dim=1)  # (B, Q)
    real = (logits > NO_QUERY_LOGIT / 2).reshape(b, q * k)  # (B, Q*K): not a padding instance's output
    n_real = (logits > NO_QUERY_LOGIT / 2).any(dim=2).sum(dim=1).tolist()  # (B,) outputs standing for a query
    result = []
    for i in range(b):
        dets = []
        for s, j in zip(top[i, : n_real[i]].tolist(), idx[i, : n_real[i]].tolist()):
            if s < score_threshold or not real[i, j]:
                continue
            dets.append((j % k, grid.denormalize(pts[i, j // k].double().cpu().numpy()), float(s)))
        result.append(dets)
    return result
