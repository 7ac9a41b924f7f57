"""ModelConfig: every size, threshold and loss weight of PriorMaskMap and its baselines.

One dataclass (nanoGPT's GPTConfig style) with a comment on where each value comes from:
"paper" = PriorMaskMap (arXiv 2025), "MapTR(v2)" = hustvl/MapTR configs, "ours" = our choice
where the paper gives no value (all of those are listed in docs/model.md). `tiny()` trains on a
2-core CPU; `paper()` has the widths of the paper (256 channels, 6 decoder layers).

Variants (the baselines are the same network switched by config):
  "priormaskmap": encoder -> PACE -> DPQG (queries) + CGPF (SCP + CRM) -> decoder
  "noprior":      encoder -> decoder (MapTRv2-style, no prior input at all)
  "hrmapnet":     raster prior concatenated into the BEV features and raster tokens into the
                  queries, trusted fully (no PACE, no gating)
Ablations of the paper's Table 4 (only for "priormaskmap"): use_vector_prior, use_scp, use_crm.
Switch with ``dataclasses.replace(cfg, variant="noprior")``.
"""

from __future__ import annotations

from dataclasses import dataclass

VARIANTS = ("priormaskmap", "noprior", "hrmapnet")
# fields that checkpoints written before the field existed lack: the value that reproduces those networks
LEGACY_FIELD_VALUES = {"anchor_queries": False, "pace_paint_context": False, "pace_kerb_context": False}


@dataclass(frozen=True)
class ModelConfig:
    # --- which network --------------------------------------------------------------------
    variant: str = "priormaskmap"  # one of VARIANTS
    use_vector_prior: bool = True  # paper Table 4: DPQG vector branch on/off
    use_scp: bool = True  # paper Table 4: spatial confidence propagation on/off
    use_crm: bool = True  # paper Table 4: confidence refinement module on/off

    # --- input geometry (DESIGN.md conventions, models.bev.BEVGrid) -------------------------
    bev_rows: int = 200  # BEVGrid rows (x, 0.3 m)
    bev_cols: int = 100  # BEVGrid cols (y, 0.3 m)
    num_classes: int = 3  # divider, ped_crossing, boundary (MapTR order)
    closed_classes: tuple[int, ...] = (1,)  # ped_crossing is a closed polygon (MapTRv2 permutations)
    sensor_channels: int = 3  # lidar-style BEV: intensity, height above ground, point density (ours)
    num_prior_instances: int = 35  # paper: N = 35 prior instances
    num_points: int = 20  # paper / MapTR: 20 points per vector

    # --- BEV encoder (ours: a small CNN standing in for the camera-to-BEV encoder) ---------
    embed_dim: int = 64  # ours for tiny; paper() uses 256 (MapTR _dim_)
    stem_channels: int = 16  # ours: full-resolution stem width (also the PACE full-res skip)
    bev_stride: int = 4  # ours: 200x100 -> 50x25 BEV features for tiny; paper() uses 2
    encoder_blocks: int = 2  # ours: residual blocks after the downsampling
    norm_groups: int = 8  # ours: GroupNorm groups (batch-size independent, B = 1 at inference)

    # --- PACE (paper Sec. 3, Eq. 2-3) -------------------------------------------------------
    pace_levels: int = 2  # ours: U-Net depth (down-samplings) at the BEV feature resolution
    pace_head_channels: int = 16  # ours: width of the full-resolution output head
    # ours (issue 28): PACE also reads whether the frame shows paint at all (models.pace.paint_context)
    pace_paint_context: bool = True
    # ours (issue 28): ... and whether its ground marks the road boundaries at all (models.pace.kerb_context)
    pace_kerb_context: bool = True
    mix_alpha: float = 0.5  # paper Eq. 3: patch ~ Bernoulli(0.5) takes the GT raster
    mix_patch: int = 20  # ours: Eq. 3 patch size in cells (6 m x 6 m)
    pace_focal_gamma: float = 2.0  # ours: focal loss gamma (RetinaNet value), paper names focal loss
    # ours: training labels with a tolerance (models.pace.tolerant_pace_labels); 0 and 0 = the paper's Eq. 2
    pace_tolerance_cells: int = 0  # a prior cell this close (0.3 m cells) to a true line is reliable
    pace_ignore_cells: int = 0  # then this many cells of ignore band before a cell counts as erroneous
    # ours: weight of erroneous cells in the PACE loss. 1 = the paper's; a prior mix that is mostly right
    # (the nightly recipe) makes erroneous cells rare, and PACE then learns never to call a cell erroneous
    pace_err_weight: float = 1.0

    # --- DPQG (paper Eq. 4-9) ---------------------------------------------------------------
    tau_occ: float = 0.5  # ours: Eq. 6 occupancy threshold tau in C_mask = [(1 - m_empty) > tau, m_rel > m_err]
    dpqg_layers: int = 1  # ours: prior encoder layers (intra- then inter-instance attention each)
    max_raster_tokens: int = 256  # ours: cap on Eq. 8 raster tokens per sample (CPU budget)
    pe_temperature: float = 10000.0  # DETR sine positional embedding temperature
    # ours: prior-anchored queries (DPQG as query *generation*): query i < N starts at prior instance i -
    # its reference points are the prior's points, its embedding gets that instance's encoded (C_mask-ed)
    # tokens, and its class logit a learned bonus for the prior's class. Off with use_vector_prior=False.
    anchor_queries: bool = True
    anchor_cls_logit: float = 0.0  # ours: initial logit of an anchored query for its prior class (score 0.5)

    # --- CGPF: SCP (Eq. 10-12) and CRM (Eq. 13-14) ------------------------------------------
    tau_empty: float = 0.5  # ours: Eq. 10 cells with m_empty >= tau_empty get r = 0
    scp_eps: float = 1e-6  # Eq. 10 epsilon
    scp_kernels: tuple[int, ...] = (3, 7, 11)  # ours: T = 3 bands, most reliable first -> tightest kernel (cells)
    scp_weights: tuple[float, ...] = (1.0, 0.6, 0.3)  # ours: larger weight for more reliable bands

    # --- decoder (MapTRv2) ------------------------------------------------------------------
    num_queries: int = 50  # MapTR: 50 one-to-one instance queries
    num_decoder_layers: int = 2  # ours for tiny; paper()/MapTR: 6
    num_heads: int = 4  # ours for tiny; paper()/MapTR: 8
    ffn_dim: int = 128  # MapTR: 2 x embed_dim
    deform_points: int = 4  # MapTR decoder deformable attention: 4 sampling points, 1 level
    dropout: float = 0.0  # ours (MapTR 0.1): no dropout so that tiny overfits cleanly

    # --- one-to-many auxiliary queries (MapTRv2) --------------------------------------------
    one_to_many: bool = False  # MapTRv2 uses it; off in tiny (CPU)
    num_queries_one2many: int = 300  # MapTRv2 num_vec_one2many
    k_one2many: int = 6  # MapTRv2: GT repeated 6 times
    lambda_one2many: float = 1.0  # MapTRv2 lambda_one2many

    # --- matching costs (MapTRv2 MapTRAssigner) ---------------------------------------------
    cost_cls: float = 2.0  # FocalLossCost weight
    cost_pts: float = 5.0  # OrderedPtsL1Cost weight (L1 summed over the 20 x 2 normalised coords)

    # --- losses (MapTRv2 config; PACE weight ours) ------------------------------------------
    focal_alpha: float = 0.25  # MapTR loss_cls FocalLoss alpha
    focal_gamma: float = 2.0  # MapTR loss_cls FocalLoss gamma
    w_cls: float = 2.0  # MapTR loss_cls weight
    w_pts: float = 5.0  # MapTR PtsL1Loss weight (sum over points and coords / number of GT)
    w_dir: float = 0.005  # MapTR PtsDirCosLoss weight (sum over edges / number of GT)
    w_seg: float = 1.0  # MapTRv2 aux BEV segmentation SimpleLoss weight
    seg_pos_weight: float = 4.0  # MapTRv2 SimpleLoss pos_weight
    w_pace: float = 1.0  # ours: PACE focal loss weight
    cls_prior_prob: float = 0.01  # RetinaNet/MapTR bias init of the focal classifier

    # x/y extent of the normalised square, metres (for the direction loss and postprocess)
    x_range_m: float = 60.0  # DESIGN.md: x in [-30, 30]
    y_range_m: float = 30.0  # DESIGN.md: y in [-15, 15]

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"ModelConfig.variant must be one of {VARIANTS}, got {self.variant!r}")
        if len(self.scp_kernels) != len(self.scp_weights):
            raise ValueError("ModelConfig: scp_kernels and scp_weights must have the same length (T bands)")
        if any(k % 2 == 0 for k in self.scp_kernels):
            raise ValueError(f"ModelConfig.scp_kernels must be odd, got {self.scp_kernels}")
        if self.bev_stride not in (1, 2, 4, 8):
            raise ValueError(f"ModelConfig.bev_stride must be 1, 2, 4 or 8, got {self.bev_stride}")
        if self.embed_dim % self.num_heads or self.embed_dim % 4:
            raise ValueError("ModelConfig.embed_dim must be divisible by num_heads and by 4")
        if self.bev_rows % self.bev_stride or self.bev_cols % self.bev_stride:
            raise ValueError("ModelConfig: the BEV grid must be divisible by bev_stride")

    @property
    def feat_shape(self) -> tuple[int, int]:
        """(h, w) of the BEV feature map."""
        return (self.bev_rows // self.bev_stride, self.bev_cols // self.bev_stride)


def tiny(variant: str = "priormaskmap") -> ModelConfig:
    """CPU config: 64 channels, 50x25 BEV features, 2 decoder layers, 50 queries x 20 points."""
    return ModelConfig(variant=variant)


def paper(variant: str = "priormaskmap") -> ModelConfig:
    """Paper widths: 256 channels, 8 heads, 6 decoder layers, one-to-many queries (MapTRv2)."""
    return ModelConfig(
        variant=variant,
        embed_dim=256,  # MapTR _dim_
        stem_channels=32,  # ours
        bev_stride=2,  # ours: 100x50 (MapTR's BEV is 200x100; halved to stay runnable on CPU)
        encoder_blocks=4,  # ours
        pace_levels=3,  # ours
        pace_head_channels=32,  # ours
        dpqg_layers=2,  # ours
        max_raster_tokens=1024,  # ours
        num_decoder_layers=6,  # MapTR
        num_heads=8,  # MapTR
        ffn_dim=512,  # MapTR
        dropout=0.1,  # MapTR
        one_to_many=True,  # MapTRv2
    )


def config_by_name(name: str, variant: str = "priormaskmap") -> ModelConfig:
    """'tiny' | 'paper' -> ModelConfig (for the CLI and the training issue)."""
    if name == "tiny":
        return tiny(variant)
    if name == "paper":
        return paper(variant)
    raise ValueError(f"unknown model config {name!r}; expected 'tiny' or 'paper'")
