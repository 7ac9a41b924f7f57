"""MapTRv2-style map decoder: hierarchical queries, decoupled self-attention, deformable
cross-attention on the BEV context (grid_sample, runs on CPU) and iterative point refinement.

Queries are instance embeddings (given, e.g. conditioned on the prior by DPQG) broadcast-added
to shared point embeddings: x[b, q, p] = inst[b, q] + pt[p]. Initial reference points are
sigmoid(Linear(x)). Each layer: inter-instance self-attention (across the instances at one point
index), intra-instance self-attention (across the points of one instance), multi-point deformable
cross-attention at each point's reference, FFN. After each layer a regression MLP gives deltas in
inverse-sigmoid space (ref <- sigmoid(logit(ref) + delta), detached before the next layer) and
the classifier reads the mean point feature of each instance.
Normalised coordinates u = (x, y) in [0, 1]; on the BEV map, row = (1 - u_x) * H, col = (1 - u_y) * W.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from models.config import ModelConfig
from models.dpqg import FFN
from models.posenc import SinePE2D

INV_SIGMOID_EPS = 1e-5  # clamp for logit(ref)


def inverse_sigmoid(x: torch.Tensor, eps: float = INV_SIGMOID_EPS) -> torch.Tensor:
    x = x.clamp(0.0, 1.0)
    return torch.log(x.clamp(min=eps) / (1.0 - x).clamp(min=eps))


def normalised_to_grid(u: torch.Tensor) -> torch.Tensor:
    """(..., 2) normalised (x, y) -> (..., 2) grid_sample coordinates (gx along cols, gy along rows) in [-1, 1]."""
    return torch.stack([1.0 - 2.0 * u[..., 1], 1.0 - 2.0 * u[..., 0]], dim=-1)


class DeformableCrossAttention(nn.Module):
    """Single-level multi-point deformable attention (Deformable DETR), sampled with grid_sample."""

    def __init__(self, dim: int, heads: int, points: int, dropout: float) -> None:
        super().__init__()
        self.heads, self.points = heads, points
        self.offsets = nn.Linear(dim, heads * points * 2)
        self.weights = nn.Linear(dim, heads * points)
        self.value = nn.Conv2d(dim, dim, 1)
        self.out = nn.Linear(dim, dim)
        self.drop = nn.Dropout(dropout)
        self._reset()

    def _reset(self) -> None:
        # Deformable DETR init: offsets start on a small ring around the reference, growing per point
        nn.init.zeros_(self.offsets.weight)
        ang = torch.arange(self.heads, dtype=torch.float32) * (2.0 * math.pi / self.heads)
        ring = torch.stack([ang.cos(), ang.sin()], -1)  # (heads, 2)
        ring = ring / ring.abs().max(-1, keepdim=True)[0]
        bias = ring[:, None, :] * torch.arange(1, self.points + 1, dtype=torch.float32)[None, :, None]
        with torch.no_grad():
            self.offsets.bias.copy_(bias.flatten())
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)

    def forward(self, query: torch.Tensor, ref: torch.Tensor, value_map: torch.Tensor) -> torch.Tensor:
        """query (B, L, C), ref (B, L, 2) normalised, value_map (B, C, h, w) -> (B, L, C).

        Offsets are in feature-map cells around the reference point.
        """
        b, n, c = query.shape
        nh, k = self.heads, self.points
        h, w = value_map.shape[-2:]
        v = self.value(value_map).reshape(b * nh, c // nh, h, w)  # (B*nh, C/nh, h, w)
        off = self.offsets(query).reshape(b, n, nh, k, 2)  # (gx, gy) in cells
        cell = torch.tensor([2.0 / w, 2.0 / h], dtype=query.dtype, device=query.device)
        loc = normalised_to_grid(ref)[:, :, None, None, :] + off * cell  # (B, L, nh, K, 2)
        attn = self.weights(query).reshape(b, n, nh, k).softmax(-1)  # (B, L, nh, K)
        loc = loc.permute(0, 2, 1, 3, 4).reshape(b * nh, n, k, 2)
        sampled = F.grid_sample(v, loc, mode="bilinear", padding_mode="zeros", align_corners=False)  # (B*nh, C/nh, L, K)
        attn = attn.permute(0, 2, 1, 3).reshape(b * nh, 1, n, k)
        out = (sampled * attn).sum(-1)  # (B*nh, C/nh, L)
        out = out.reshape(b, c, n).transpose(1, 2)  # (B, L, C)
        return self.drop(self.out(out))


class DecoderLayer(nn.Module):
    """Inter-instance SA, intra-instance SA, deformable cross-attention, FFN (post-norm)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c = cfg.embed_dim
        self.inter = nn.MultiheadAttention(c, cfg.num_heads, dropout=cfg.dropout, batch_first=True)
        self.intra = nn.MultiheadAttention(c, cfg.num_heads, dropout=cfg.dropout, batch_first=True)
        self.cross = DeformableCrossAttention(c, cfg.num_heads, cfg.deform_points, cfg.dropout)
        self.n1, self.n2, self.n3 = nn.LayerNorm(c), nn.LayerNorm(c), nn.LayerNorm(c)
        self.ffn = FFN(c, cfg.ffn_dim, cfg.dropout)

    def forward(
        self,
        x: torch.Tensor,
        pos: torch.Tensor,
        ref: torch.Tensor,
        value_map: torch.Tensor,
        inter_mask: torch.Tensor | None,
    ) -> torch.Tensor:
        """x, pos (B, Q, P, C); ref (B, Q, P, 2); value_map (B, C, h, w); inter_mask (Q, Q) bool or None."""
        b, q, p, c = x.shape
        xt = x.permute(0, 2, 1, 3).reshape(b * p, q, c)
        qk = xt + pos.permute(0, 2, 1, 3).reshape(b * p, q, c)
        xt = self.n1(xt + self.inter(qk, qk, xt, attn_mask=inter_mask, need_weights=False)[0])
        x = xt.reshape(b, p, q, c).permute(0, 2, 1, 3)
        xi = x.reshape(b * q, p, c)
        qk = xi + pos.reshape(b * q, p, c)
        x = self.n2(xi + self.intra(qk, qk, xi, need_weights=False)[0]).reshape(b, q, p, c)
        ca = self.cross((x + pos).reshape(b, q * p, c), ref.reshape(b, q * p, 2), value_map)
        x = self.n3(x + ca.reshape(b, q, p, c))
        return self.ffn(x)


class MapDecoder(nn.Module):
    """Stack of DecoderLayers with per-layer class / point heads (deep supervision)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c = cfg.embed_dim
        self.cfg = cfg
        self.point_emb = nn.Embedding(cfg.num_points, c)
        self.ref_head = nn.Linear(c, 2)
        self.pos_pe = SinePE2D(c, cfg.pe_temperature)
        self.layers = nn.ModuleList([DecoderLayer(cfg) for _ in range(cfg.num_decoder_layers)])
        bias = -math.log((1.0 - cfg.cls_prior_prob) / cfg.cls_prior_prob)
        self.cls_heads = nn.ModuleList()
        self.reg_heads = nn.ModuleList()
        for _ in range(cfg.num_decoder_layers):
            cls = nn.Sequential(nn.Linear(c, c), nn.LayerNorm(c), nn.ReLU(inplace=True), nn.Linear(c, cfg.num_classes))
            nn.init.constant_(cls[-1].bias, bias)
            reg = nn.Sequential(nn.Linear(c, c), nn.ReLU(inplace=True), nn.Linear(c, 2))
            nn.init.zeros_(reg[-1].weight)
            nn.init.zeros_(reg[-1].bias)
            self.cls_heads.append(cls)
            self.reg_heads.append(reg)

    def forward(
        self,
        inst: torch.Tensor,
        value_map: torch.Tensor,
        inter_mask: torch.Tensor | None,
        ref_init: torch.Tensor | None = None,
        ref_mask: torch.Tensor | None = None,
        cls_bias: torch.Tensor | None = None,
    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """inst (B, Q, C) instance queries, value_map (B, C, h, w), inter_mask (Q, Q) bool (True = blocked)
        -> per layer (logits (B, Q, K), points (B, Q, P, 2) normalised).

        Optional anchors: ref_init (B, Q, P, 2) normalised starting points used where ref_mask (B, Q) is
        True (instead of the learned sigmoid(Linear(x))); cls_bias (B, Q, K) added to every layer's logits."""
        x = inst[:, :, None, :] + self.point_emb.weight[None, None]  # (B, Q, P, C)
        ref = torch.sigmoid(self.ref_head(x))  # (B, Q, P, 2)
        if ref_init is not None and ref_mask is not None:
            anchored = ref_init.clamp(INV_SIGMOID_EPS, 1.0 - INV_SIGMOID_EPS)
            ref = torch.where(ref_mask[:, :, None, None], anchored, ref)
        outs = []
        for layer, cls, reg in zip(self.layers, self.cls_heads, self.reg_heads):
            x = layer(x, self.pos_pe(ref.detach()), ref.detach(), value_map, inter_mask)
            new_ref = torch.sigmoid(inverse_sigmoid(ref) + reg(x))  # (B, Q, P, 2)
            logits = cls(x.mean(dim=2))  # (B, Q, K)
            outs.append((logits + cls_bias if cls_bias is not None else logits, new_ref))
            ref = new_ref.detach()
        return outs
