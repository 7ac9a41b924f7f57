"""DenseConfig: every size, label width and loss weight of the dense perception network (models.dense).

One dataclass (nanoGPT's GPTConfig style) with a comment on where each value comes from:
"HDMapNet" = Li et al., "HDMapNet: An Online HD Map Construction and Evaluation Framework" (ICRA 2022),
"RetinaNet" / "V-Net" = the focal and dice losses' papers, "ours" = our choice (docs/model.md,
"The dense path"). `tiny()` trains on a 2-core CPU; `paper()` has wider features. The decoding
thresholds live apart, in models.vectorize.VectorizeConfig (a decoding choice, not part of the weights).

`base()` gives the models.config.ModelConfig that the BEV encoder is built from, so the dense network
reads the sensor through the same encoder as PriorMaskMap (without any prior input).
"""

from __future__ import annotations

from dataclasses import dataclass

from models.config import ModelConfig


@dataclass(frozen=True)
class DenseConfig:
    # --- input geometry (DESIGN.md conventions, models.bev.BEVGrid) -------------------------
    bev_rows: int = 200  # BEVGrid rows (x, 0.3 m)
    bev_cols: int = 100  # BEVGrid cols (y, 0.3 m)
    num_classes: int = 3  # divider, ped_crossing, boundary (MapTR order); background = no class above threshold
    crossing_class: int = 1  # ped_crossing: labelled and decoded as a filled area, not a line
    sensor_channels: int = 3  # lidar-style BEV: intensity, height above ground, point density (as PriorMaskMap)
    num_points: int = 20  # MapTR: 20 points per output vector

    # --- BEV encoder (models.encoder.BEVEncoder; the values of models.config.tiny()) ---------
    embed_dim: int = 64  # ours (ModelConfig tiny)
    stem_channels: int = 16  # ours: full-resolution stem width, the head's finest skip
    bev_stride: int = 4  # ours: 200x100 -> 50x25 BEV features
    encoder_blocks: int = 2  # ours: residual blocks after the downsampling
    norm_groups: int = 8  # ours: GroupNorm groups (batch-size independent, B = 1 at inference)

    # --- full-resolution head (ours: PACE's head pattern, models.pace) ----------------------
    head_channels: int = 32  # ours: width of the full-resolution convolutions (up-sampled F_BEV + stem)
    head_layers: int = 2  # ours: 3x3 conv-GN-ReLU layers at 200 x 100 before the 1x1 output heads

    # --- labels (models.dense.dense_labels) ------------------------------------------------
    line_label_cells: int = 3  # ours: divider / boundary labels 3 cells (0.9 m) wide around the 1-cell GT line
    #                            (HDMapNet: 5 px at 0.15 m = 0.75 m); the skeleton recovers the centre
    dir_label_cells: int = 3  # ours: the direction label's width around each GT line (cells)

    # --- losses (models.dense.dense_losses) -------------------------------------------------
    focal_alpha: float = 0.5  # ours: no class re-weighting in the focal term (the dice term balances the classes)
    focal_gamma: float = 2.0  # RetinaNet gamma
    w_focal: float = 1.0  # ours: per-class sigmoid focal loss, summed over cells / number of positive cells
    w_dice: float = 1.0  # ours: 1 - soft dice per class (V-Net), mean over classes present in the batch or predicted
    w_dir: float = 1.0  # ours: masked L1 of the doubled-angle direction (cos 2t, sin 2t), mean over labelled cells
    dice_eps: float = 1.0  # ours: dice smoothing (cells), keeps an empty class's term finite
    cls_prior_prob: float = 0.01  # RetinaNet bias init of the per-class logits

    def __post_init__(self) -> None:
        if self.bev_stride not in (1, 2, 4, 8):
            raise ValueError(f"DenseConfig.bev_stride must be 1, 2, 4 or 8, got {self.bev_stride}")
        if self.bev_rows % self.bev_stride or self.bev_cols % self.bev_stride:
            raise ValueError("DenseConfig: the BEV grid must be divisible by bev_stride")
        if self.line_label_cells < 1 or self.line_label_cells % 2 == 0:
            raise ValueError(f"DenseConfig.line_label_cells must be odd and >= 1, got {self.line_label_cells}")
        if self.dir_label_cells < 1:
            raise ValueError(f"DenseConfig.dir_label_cells must be >= 1, got {self.dir_label_cells}")
        if not 0 <= self.crossing_class < self.num_classes:
            raise ValueError(f"DenseConfig.crossing_class must be a class id, got {self.crossing_class}")

    def base(self) -> ModelConfig:
        """The ModelConfig (variant "noprior") the shared BEV encoder is built from."""
        return ModelConfig(
            variant="noprior",
            bev_rows=self.bev_rows,
            bev_cols=self.bev_cols,
            num_classes=self.num_classes,
            sensor_channels=self.sensor_channels,
            num_points=self.num_points,
            embed_dim=self.embed_dim,
            stem_channels=self.stem_channels,
            bev_stride=self.bev_stride,
            encoder_blocks=self.encoder_blocks,
            norm_groups=self.norm_groups,
        )


def tiny() -> DenseConfig:
    """CPU config: the tiny BEV encoder (64 channels at 50 x 25) and a 32-channel full-resolution head."""
    return DenseConfig()


def paper() -> DenseConfig:
    """Wider: 128 channels at 100 x 50 (ours; still runnable on a CPU)."""
    return DenseConfig(embed_dim=128, stem_channels=32, bev_stride=2, encoder_blocks=4, head_channels=48)


def dense_config_by_name(name: str) -> DenseConfig:
    """'tiny' | 'paper' -> DenseConfig (for the CLI)."""
    if name == "tiny":
        return tiny()
    if name == "paper":
        return paper()
    raise ValueError(f"unknown model config {name!r}; expected 'tiny' or 'paper'")
