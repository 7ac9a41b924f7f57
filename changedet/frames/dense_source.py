"""The dense network as the vector source of frame inference: decisions from PriorMaskMap, the road from the sensor.

`DenseFrameSource` is a `changedet.frames.network.ModelFrameSource` (the shipped PriorMaskMap, whose PACE
probabilities and refined mask beta drive the evidence and the tile decisions, as for PGMapNet's source)
whose per-frame vectors and per-cell class probabilities come from a dense checkpoint (models/dense.py,
model name "dense") that reads the sensor frame alone: no prior, no SD map, no memory. So the vectors and the
"what is there" layer (`FrameOutputs.class_probs`) say what the sensor saw, in a region with a prior and in one
without (the bootstrap of a region with no HD map, changedet.patches.bootstrap).

Per batch (sensor (B, 3, 200, 100)): seg_logits (B, 3, H, W) -> sigmoid -> class_probs (uint8,
`changedet.frames.outputs.quantize_class_probs`) and, with the direction field dir (B, 2, H, W), the vectors
(`models.vectorize.vectorize` with `DenseSourceConfig.vectorize`, ego metres) scoring at least
`InferConfig.score_threshold`. Its description (inputs, outputs, decoding, floors) is
`changedet.frames.descriptions.DENSE`; `--model dense[:PATH]` / `--vectors dense[:PATH]` select it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from changedet.frames.descriptions import DENSE
from changedet.frames.logs import DriveLog, LogError
from changedet.frames.network import InferConfig, ModelFrameSource, load_vector_network
from changedet.frames.outputs import quantize_class_probs
from models.vectorize import VectorizeConfig, vectorize

DEFAULT_DENSE_CHECKPOINT = DENSE.default_checkpoint
# each traced line once, whole: the piece hypotheses of models.vectorize (a line also cut into ~12 m and ~6 m
# pieces at lower scores) rank recall into the per-frame chamfer AP; in a traversal the local map joins the
# frames' lines (changedet.evidence.traversal.local_map) and the patch builder cuts them where the prior does
WHOLE_LINES: tuple[tuple[float, float], ...] = ((0.0, 1.0),)


@dataclass(frozen=True)
class DenseSourceConfig:
    """How the dense network's per-cell outputs become frame vectors (thresholds: models.vectorize's)."""

    vectorize: VectorizeConfig = field(default_factory=lambda: VectorizeConfig(line_hypotheses=WHOLE_LINES))


def load_dense_checkpoint(path: str | Path):
    """(DenseNet in eval mode with its own decoding off, canonical model name) from a checkpoint
    (models.train.save_weights through changedet.training / the model zoo).

    FrameSourceError when the file is missing or unusable, or holds another network."""
    from changedet.frames.model_zoo import DENSE_BASE

    model, spec = load_vector_network(path, DENSE, DENSE_BASE, "the dense one")
    model.vectorize_cfg = None  # the source decodes the per-cell outputs itself (DenseSourceConfig)
    return model, spec.name


class DenseFrameSource(ModelFrameSource):
    """PriorMaskMap for PACE and beta (decisions), the dense network for vectors and class_probs; both load on
    first use."""

    name = DENSE.name
    vectors = DENSE.vectors
    needs_context = DENSE.needs_context

    def __init__(self, dense_checkpoint: str | Path | None = None, checkpoint: str | Path | None = None,
                 config: InferConfig = InferConfig(), device: str = "cpu",
                 dense_config: DenseSourceConfig = DenseSourceConfig()):
        super().__init__(checkpoint, config, device)  # PriorMaskMap (default: the shipped checkpoint)
        self.dense_checkpoint = Path(dense_checkpoint) if dense_checkpoint is not None else DEFAULT_DENSE_CHECKPOINT
        self.dense_config = dense_config

    def check(self) -> None:
        """Load both checkpoints now (FrameSourceError when unusable): fail before any log is touched."""
        self._dense()
        super().check()

    def _dense(self):
        return load_dense_checkpoint(self.dense_checkpoint)[0].to(self.device)

    def __getstate__(self) -> dict:  # paths only: a worker loads the networks from the files
        return {**super().__getstate__(), "dense_checkpoint": str(self.dense_checkpoint),
                "dense_config": self.dense_config}

    def __setstate__(self, s: dict) -> None:
        self.__init__(s["dense_checkpoint"], s["checkpoint"], s["config"], s["device"], s["dense_config"])

    def log_state(self, log: DriveLog, context: Any) -> None:
        """Checks of one log against the dense network (its sensor frames' shape); no per-log state."""
        cfg = self._dense().cfg
        want = (cfg.sensor_channels, cfg.bev_rows, cfg.bev_cols)
        if tuple(log.sensor.shape[1:]) != want:
            raise LogError(f"log {log.log_id}: sensor frames {tuple(log.sensor.shape[1:])}, the dense network "
                           f"takes {want}")

    def batch_perception(self, poses: list, sensor, outputs: dict, context: Any, state: Any
                         ) -> tuple[list[list[tuple[int, np.ndarray, float]]], np.ndarray]:
        """The dense network on sensor (B, 3, H, W) (a tensor on the source's device): per frame its
        (cls, pts (20, 2) ego metres, score) scoring >= score_threshold, best first, and the class
        probabilities (B, 3, H, W) uint8. `outputs` (PriorMaskMap's) are not read."""
        import torch

        model, thr = self._dense(), self.config.score_threshold
        with torch.inference_mode():
            res = model({"sensor": sensor})
        probs = res["seg_logits"].float().sigmoid().cpu().numpy()  # (B, 3, H, W)
        direction = res["dir"].float().cpu().numpy()  # (B, 2, H, W)
        dets = [[d for d in vectorize(p, r, self.dense_config.vectorize) if d[2] >= thr]
                for p, r in zip(probs, direction)]
        return dets, quantize_class_probs(probs)

    def batch_vectors(self, poses: list, sensor, outputs: dict, context: Any, state: Any
                      ) -> list[list[tuple[int, np.ndarray, float]]]:
        """The dense network's vectors of one batch (`batch_perception` without the class probabilities)."""
        return self.batch_perception(poses, sensor, outputs, context, state)[0]


__all__ = ["DEFAULT_DENSE_CHECKPOINT", "WHOLE_LINES", "DenseFrameSource", "DenseSourceConfig", "load_dense_checkpoint"]
