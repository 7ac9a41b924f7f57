"""PGMapNetConfig: every size, range, threshold and loss weight of PGMapNet and its ablations.

One dataclass (nanoGPT's GPTConfig style) with a comment on where each value comes from:
"paper" = PGMapNet ("Unified Prior Mask-Guided End-to-End Online Vectorized HD Map Construction"),
"Mamba-2" = the defaults of state-spaces/mamba's Mamba2 layer, "MapTR(v2)" = hustvl/MapTR configs,
"P-MapNet" = jike5/P-MapNet's SD-map cross-attention, "ours" = our choice where the paper gives no
value (listed in docs/pgmapnet.md). `tiny()` trains on a 2-core CPU; `paper()` has paper widths.

Ranges (by config, `range_name`): "60x30" (x in [-30, 30], y in [-15, 15]; chamfer thresholds
0.5 / 1.0 / 1.5 m) and "100x50" (x in [-50, 50], y in [-25, 25]; thresholds 1.0 / 1.5 / 2.0 m). The
raster grid stays 200 x 100 cells (0.3 m or 0.5 m), so the batch tensors keep one shape.

Ablation flags (paper Table 2): use_sd (SD-map fusion), use_global_memory (map memory raster),
use_ssm_decoder (multi-point SSM decoder; off = the MapTRv2-style attention decoder of
models/decoder.py), use_temporal (ConvGRU over the ego-motion-warped previous BEV).

Anchored queries (ours, beyond the paper; docs/pgmapnet.md): with use_anchors, query i < num_anchors
starts at anchor i of the batch (SD roads offset into candidate boundaries / dividers, and the map
memory's vectors; changedet.synth.sd_anchors), as PriorMaskMap's queries start at its prior instances.
The field defaults to False, so a checkpoint written before it (its model_config has no use_anchors)
loads as the paper's free-query network; `tiny()` and `paper()` switch it on for new trainings.

`base()` gives the models.config.ModelConfig that the shared pieces (BEV encoder, attention
decoder, matcher helpers) are built from, so PGMapNet and PriorMaskMap share their code.
"""

from __future__ import annotations

from dataclasses import dataclass

from models.bev import BEVGrid
from models.config import ModelConfig
from models.evaluator import EvalConfig

RANGES = {  # name -> (x_max m, y_max m, cell m, chamfer thresholds m)
    "60x30": (30.0, 15.0, 0.3, (0.5, 1.0, 1.5)),  # paper / MapTR nuScenes protocol
    "100x50": (50.0, 25.0, 0.5, (1.0, 1.5, 2.0)),  # paper: long range, looser thresholds
}


@dataclass(frozen=True)
class PGMapNetConfig:
    # --- ablations (paper Table 2) -------------------------------------------------------------
    use_sd: bool = True  # paper: SD-map prior fusion -> M_SD
    use_global_memory: bool = True  # paper: global map memory raster fused into M_U
    use_ssm_decoder: bool = True  # paper: multi-point SSM decoder (off: MapTRv2 attention decoder)
    use_temporal: bool = False  # StreamMapNet/GlobalMapNet base: GRU over warped previous BEV (off in tiny: CPU)
    use_anchors: bool = False  # ours: queries start at SD / memory anchors (False: the paper's free queries,
    #                            and every checkpoint written before this field; tiny() / paper() set True)

    # --- range and grid ---------------------------------------------------------------------
    range_name: str = "60x30"  # one of RANGES
    bev_rows: int = 200  # raster rows along x (models.bev.BEVGrid)
    bev_cols: int = 100  # raster cols along y
    num_classes: int = 3  # divider, ped_crossing, boundary (MapTR order)
    closed_classes: tuple[int, ...] = (1,)  # ped_crossing is a closed polygon (MapTRv2 permutations)
    num_points: int = 20  # MapTR / paper: 20 points per vector
    sensor_channels: int = 3  # lidar-style BEV: intensity, height, density (as PriorMaskMap)
    sd_channels: int = 1  # SD raster: road centrelines, one channel (ours)
    memory_channels: int = 3  # memory raster: earlier predictions per class (divider, crossing, boundary)

    # --- BEV encoder (shared models.encoder.BEVEncoder) ----------------------------------------
    embed_dim: int = 64  # ours for tiny; paper() uses 256 (MapTR _dim_)
    stem_channels: int = 16  # ours (as PriorMaskMap tiny)
    bev_stride: int = 4  # ours: 200x100 -> 50x25 BEV features in tiny; paper() uses 2
    encoder_blocks: int = 2  # ours
    norm_groups: int = 8  # ours: GroupNorm groups (batch-size independent)

    # --- SD-map fusion (P-MapNet SDMapCrossAttn style) ------------------------------------------
    sd_attn_down: int = 1  # ours: stride-2 convs from the BEV feature map to the attention grid (P-MapNet: 2)
    sd_heads: int = 4  # ours for tiny (P-MapNet: 8 heads)
    pe_temperature: float = 10000.0  # DETR sine positional embedding temperature

    # --- global map memory and unified prior mask -------------------------------------------
    memory_fuse_layers: int = 2  # ours: 3x3 conv-GN-ReLU layers fusing [enc(M_SD), enc(memory)] into M_U

    # --- decoder (MapTRv2 hierarchical queries) ------------------------------------------------
    num_queries: int = 50  # MapTR: 50 instance queries (one prior instance map per query)
    num_decoder_layers: int = 2  # ours for tiny; paper()/MapTR: 6
    num_heads: int = 4  # ours for tiny; paper()/MapTR: 8 (attention decoder ablation, SD attention)
    ffn_dim: int = 128  # MapTR: 2 x embed_dim
    deform_points: int = 4  # MapTR deformable attention points (attention decoder ablation)
    sample_points: int = 4  # ours: sampled BEV locations per map point in the SSM decoder (as MapTR's 4)
    point_conv_kernel: int = 3  # ours: kernel of the two 1D convs along an instance's points (Eq. 3)
    dropout: float = 0.0  # ours (MapTR 0.1): no dropout so that tiny overfits cleanly
    cls_prior_prob: float = 0.01  # RetinaNet/MapTR focal classifier bias init

    # --- anchored queries (ours, use_anchors; as PriorMaskMap's anchor_queries) ------------------
    num_anchors: int = 40  # ours: the first 40 of the 50 queries start at anchors (at most num_queries);
    #                        the other 10 stay free for what neither the memory nor the SD map has
    anchor_cls_logit: float = 0.0  # ours (PriorMaskMap's value): initial logit of an anchored query for its
    #                                anchor's class (score 0.5)

    # --- Mamba-2 block (state-space duality) ---------------------------------------------------
    ssm_d_state: int = 64  # paper / Mamba-2 default: state size N = 64
    ssm_expand: int = 2  # paper / Mamba-2 default: d_inner = 2 d_model
    ssm_headdim: int = 32  # ours for tiny (Mamba-2 default 64): 4 heads of 32 at d_model 64
    ssm_d_conv: int = 4  # Mamba-2 default: causal depthwise conv width
    ssm_chunk: int = 64  # ours (Mamba-2 default 256): our sequences are Q x P = 1000 tokens
    ssm_bidirectional: bool = True  # ours: scan both orders forwards and backwards (Vision-Mamba style)
    ssm_dt_min: float = 1e-3  # Mamba-2 default dt init range
    ssm_dt_max: float = 0.1  # Mamba-2 default
    ssm_a_min: float = 1.0  # Mamba-2 default A_init_range = (1, 16)
    ssm_a_max: float = 16.0  # Mamba-2 default

    # --- temporal fusion ----------------------------------------------------------------------
    gru_kernel: int = 3  # ours: ConvGRU kernel (StreamMapNet uses a 3x3 ConvGRU)

    # --- matching costs (paper: alpha1 SmoothL1(points) + alpha2 focal(class)) ----------------
    alpha1: float = 5.0  # ours: MapTR's point-cost weight (paper gives no value)
    alpha2: float = 2.0  # ours: MapTR's class-cost weight
    focal_alpha: float = 0.25  # MapTR FocalLoss alpha
    focal_gamma: float = 2.0  # MapTR FocalLoss gamma
    smooth_l1_beta: float = 0.02  # ours: SmoothL1 knee in normalised units (1.2 m along x, 0.6 m along y)

    # --- losses (paper: beta1 SmoothL1 + beta2 focal + beta3 inst-mask + beta4 sem-mask) -------
    beta1: float = 5.0  # ours: MapTR's point-loss weight (paper gives no value)
    beta2: float = 2.0  # ours: MapTR's class-loss weight
    beta3: float = 2.0  # paper: instance-mask loss weight (CE + Dice)
    beta4: float = 15.0  # paper: semantic-mask loss weight (CE + Dice)
    dice_smooth: float = 1.0  # ours: Dice smoothing term (V-Net style)
    mask_line_px: int = 1  # ours: GT instance masks drawn 1 feature cell wide

    def __post_init__(self) -> None:
        if self.range_name not in RANGES:
            raise ValueError(f"PGMapNetConfig.range_name must be one of {tuple(RANGES)}, got {self.range_name!r}")
        if (self.ssm_expand * self.embed_dim) % self.ssm_headdim:
            raise ValueError("PGMapNetConfig: ssm_expand * embed_dim must be divisible by ssm_headdim")
        if self.embed_dim % self.num_heads or self.embed_dim % self.sd_heads or self.embed_dim % 4:
            raise ValueError("PGMapNetConfig.embed_dim must be divisible by num_heads, sd_heads and 4")
        if self.sd_attn_down < 0 or (self.bev_stride == 1 and self.sd_attn_down == 0):
            raise ValueError("PGMapNetConfig: the SD CNN needs at least one stride-2 conv (bev_stride > 1 or sd_attn_down > 0)")
        if self.num_anchors < 0:
            raise ValueError(f"PGMapNetConfig.num_anchors must be >= 0, got {self.num_anchors}")
        if self.point_conv_kernel % 2 == 0:
            raise ValueError(f"PGMapNetConfig.point_conv_kernel must be odd, got {self.point_conv_kernel}")
        self.base()  # ModelConfig validates the shared sizes (stride, grid divisibility)

    @property
    def feat_shape(self) -> tuple[int, int]:
        """(h, w) of the BEV feature map."""
        return (self.bev_rows // self.bev_stride, self.bev_cols // self.bev_stride)

    def grid(self) -> BEVGrid:
        """The raster grid of this range (200 x 100 cells)."""
        x_max, y_max, res, _ = RANGES[self.range_name]
        grid = BEVGrid(x_max=x_max, y_max=y_max, res=res)
        if grid.shape != (self.bev_rows, self.bev_cols):
            raise ValueError(f"range {self.range_name} gives a {grid.shape} grid, config says {(self.bev_rows, self.bev_cols)}")
        return grid

    def eval_config(self) -> EvalConfig:
        """Chamfer-AP thresholds of this range."""
        return EvalConfig(thresholds=RANGES[self.range_name][3])

    def base(self) -> ModelConfig:
        """The shared ModelConfig (variant "noprior") for the BEV encoder and the attention decoder."""
        x_max, y_max, _, _ = RANGES[self.range_name]
        return ModelConfig(
            variant="noprior",
            bev_rows=self.bev_rows,
            bev_cols=self.bev_cols,
            num_classes=self.num_classes,
            closed_classes=self.closed_classes,
            sensor_channels=self.sensor_channels,
            num_points=self.num_points,
            embed_dim=self.embed_dim,
            stem_channels=self.stem_channels,
            bev_stride=self.bev_stride,
            encoder_blocks=self.encoder_blocks,
            norm_groups=self.norm_groups,
            pe_temperature=self.pe_temperature,
            num_queries=self.num_queries,
            num_decoder_layers=self.num_decoder_layers,
            num_heads=self.num_heads,
            ffn_dim=self.ffn_dim,
            deform_points=self.deform_points,
            dropout=self.dropout,
            cls_prior_prob=self.cls_prior_prob,
            focal_alpha=self.focal_alpha,
            focal_gamma=self.focal_gamma,
            x_range_m=2 * x_max,
            y_range_m=2 * y_max,
        )


def tiny(range_name: str = "60x30") -> PGMapNetConfig:
    """CPU config: 64 channels, 50x25 BEV features, 2 decoder layers, 50 queries x 20 points, anchored."""
    return PGMapNetConfig(range_name=range_name, use_anchors=True)


def paper(range_name: str = "60x30") -> PGMapNetConfig:
    """Paper widths: 256 channels, 8 heads, 6 decoder layers, temporal fusion on."""
    return PGMapNetConfig(
        range_name=range_name,
        use_anchors=True,  # ours (see the module doc)
        use_temporal=True,  # paper builds on StreamMapNet's temporal fusion
        embed_dim=256,  # MapTR _dim_
        stem_channels=32,  # ours
        bev_stride=2,  # ours: 100x50 BEV features (as PriorMaskMap paper())
        encoder_blocks=4,  # ours
        sd_attn_down=2,  # P-MapNet: SD and BEV fused at 1/4 of the BEV resolution
        sd_heads=8,  # P-MapNet
        num_decoder_layers=6,  # MapTR
        num_heads=8,  # MapTR
        ffn_dim=512,  # MapTR
        ssm_headdim=64,  # Mamba-2 default
        ssm_chunk=256,  # Mamba-2 default
        dropout=0.1,  # MapTR
    )


def pgmapnet_config_by_name(name: str, range_name: str = "60x30") -> PGMapNetConfig:
    """'tiny' | 'paper' -> PGMapNetConfig (for the training command)."""
    if name == "tiny":
        return tiny(range_name)
    if name == "paper":
        return paper(range_name)
    raise ValueError(f"unknown PGMapNet config {name!r}; expected 'tiny' or 'paper'")
