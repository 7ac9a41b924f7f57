"""PriorMaskMap's inference forward as two fixed-shape ONNX graphs, and an ONNX Runtime runner for them.

The evaluation forward of `models.priormaskmap.PriorMaskMap` has two data-dependent parts that a traced
graph cannot hold: the raster tokens (Eq. 8: one token per occupied C_mask cell, a per-sample `nonzero`,
subsampled when there are more than `max_raster_tokens`) and the number of anchored decoder passes
(`_later_chunks`: one more pass per N prior instances, stopping at the first empty chunk). So the network
is cut in three:

  dense  (ONNX)  sensor (B, C_s, H, W), prior_raster (B, 3, H, W)
                 -> pace_logits (B, 3, H, W), beta (B, 1, H, W), ctx (B, C, h, w), keep (B, H, W) bool
                 [encoder, PACE, C_mask (Eq. 5-6), SCP, CRM]
  tokens (torch) `DPQG.raster_tokens(prior_raster, keep)` -> raster_tokens (B, T, C), raster_pad (B, T)
  decode (ONNX)  ctx, keep, raster_tokens, raster_pad, prior_pts (B, N, M, 2), prior_cls (B, N) int64,
                 prior_valid (B, N) bool -> pred_logits (B, Q, K), pred_pts (B, Q, P, 2)
                 [vector tokens (Eq. 4-7), anchors, DPQG cross-attention (Eq. 9), decoder (grid_sample)]

`decode` runs once for the first N prior instances and once per later chunk of N, exactly as the torch
forward does (the chunk loop stays in Python). The batch axis is dynamic; N is the network's
`num_prior_instances` (a shorter last chunk gets a graph of its own, exported on demand). The seg head
(training only) is not exported. `quantize_dense` writes a static int8 version of the dense graph (its
convolutions; calibration batches come from the caller). Tensors in, tensors out: models/ imports no part of changedet (the cache
of exports lives in `changedet.frames.fast_infer`).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from models.dpqg import cmask_cells, sample_cells
from models.pace import RELIABLE
from models.priormaskmap import NO_QUERY_LOGIT, PriorMaskMap

EXPORT_VERSION = 2  # bump when the graphs below change: cached exports of an older version are rebuilt
OPSET = 17  # GridSample since opset 16 (the decoder's deformable attention); LayerNormalization since 17
DENSE_INPUTS = ("sensor", "prior_raster")
DENSE_OUTPUTS = ("pace_logits", "beta", "ctx", "keep")
DECODE_INPUTS = ("ctx", "keep", "raster_tokens", "raster_pad", "prior_pts", "prior_cls", "prior_valid")
DECODE_OUTPUTS = ("pred_logits", "pred_pts")
PROBE_BATCH = 2  # frames of the example batch the export is traced with (the batch axis is dynamic)


def _check_exportable(model: PriorMaskMap) -> None:
    if model.cfg.variant != "priormaskmap" or model.pace is None:
        raise ValueError(f"ONNX export covers the PriorMaskMap variant, got {model.cfg.variant!r}")


class DenseStage(nn.Module):
    """The fixed-shape dense part of the evaluation forward (encoder, PACE, C_mask, SCP, CRM)."""

    def __init__(self, net: PriorMaskMap) -> None:
        super().__init__()
        _check_exportable(net)
        self.net = net

    def forward(self, sensor: torch.Tensor, raster: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """sensor (B, C_s, H, W), raster (B, 3, H, W) -> pace_logits (B, 3, H, W), beta (B, 1, H, W),
        ctx (B, C, h, w), keep (B, H, W) bool; the same steps as PriorMaskMap.forward in evaluation."""
        net, cfg = self.net, self.net.cfg
        raster = raster.to(sensor.dtype)
        f_bev, stem = net.encoder(sensor)  # (B, C, h, w), (B, C_stem, H, W)
        small = net._small(raster)  # (B, 3, h, w)
        pace_logits = net.pace(f_bev, stem, raster, sensor)  # (B, 3, H, W)
        probs = pace_logits.softmax(dim=1)
        keep = cmask_cells(probs, cfg.tau_occ)  # (B, H, W)
        f_enh = net.scp(f_bev, probs, small) if net.scp is not None else f_bev
        if net.crm is not None:
            beta, ctx = net.crm(f_enh, probs, raster, small)
        else:
            beta, ctx = probs[:, RELIABLE : RELIABLE + 1], f_enh
        return pace_logits, beta, ctx, keep


class DecodeStage(nn.Module):
    """One anchored decoder pass over one chunk of prior instances (the first N, or a later chunk)."""

    def __init__(self, net: PriorMaskMap) -> None:
        super().__init__()
        _check_exportable(net)
        self.net = net

    def forward(self, ctx: torch.Tensor, keep: torch.Tensor, raster_tokens: torch.Tensor, raster_pad: torch.Tensor,
                pts: torch.Tensor, cls: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """ctx (B, C, h, w), keep (B, H, W) bool, raster_tokens (B, T, C), raster_pad (B, T) bool, pts (B, N, M, 2),
        cls (B, N) int64, valid (B, N) bool -> pred_logits (B, Q, K), pred_pts (B, Q, P, 2) of the one-to-one queries."""
        net, cfg = self.net, self.net.cfg
        b, q = ctx.shape[0], cfg.num_queries
        pts = pts.to(ctx.dtype)
        queries = net.inst_queries.weight[:q][None].expand(b, -1, -1)  # (B, Q, C)
        tokens = [(raster_tokens, raster_pad)]
        anchors: dict = {}
        if cfg.use_vector_prior:
            tokens.append(net.dpqg.vector_tokens(pts, cls, valid, sample_cells(keep, pts)))
            if net.anchored:
                anchors = net._anchors(queries, tokens[-1][0], pts, cls, valid)
                queries = anchors.pop("queries")
        queries = net.dpqg(queries, tokens)
        logits, points = net.decoder(queries, ctx, None, anchors.get("ref_init"), anchors.get("ref_mask"),
                                     anchors.get("cls_bias"))[-1]
        return logits[:, :q], points[:, :q]


class StagedNetwork:
    """The evaluation forward of PriorMaskMap composed from its stages: `dense` and `decode` are callables
    (the torch stages above, or ONNX Runtime sessions), the raster tokens and the chunk loop stay in torch.

    Called with the frame source's batch (sensor (B, C_s, H, W), prior_pts (B, N_in, M, 2), prior_cls (B, N_in),
    prior_valid (B, N_in), prior_raster (B, 3, H, W)) it returns pace_logits, beta, pred_logits (B, Q', K) and
    pred_pts (B, Q', P, 2) as the torch forward does (Q' = Q plus one output per later prior slot in use)."""

    def __init__(self, net: PriorMaskMap, dense, decode) -> None:
        self.net, self.dense, self.decode = net, dense, decode

    def __call__(self, batch: dict) -> dict:
        net, cfg = self.net, self.net.cfg
        sensor = batch["sensor"]
        raster = batch["prior_raster"].to(sensor.dtype)  # (B, 3, H, W)
        pace_logits, beta, ctx, keep = self.dense(sensor, raster)
        raster_tokens, raster_pad = net.dpqg.raster_tokens(raster, keep)  # (B, T, C), (B, T)
        n_net, q = cfg.num_prior_instances, cfg.num_queries
        pts_all = batch["prior_pts"].to(sensor.dtype)  # (B, N_in, M, 2)
        cls_all, valid_all = batch["prior_cls"].long(), batch["prior_valid"].bool()
        logits, points = self.decode(ctx, keep, raster_tokens, raster_pad, pts_all[:, :n_net], cls_all[:, :n_net],
                                     valid_all[:, :n_net])
        logits, points = [logits[:, :q]], [points[:, :q]]
        if net.anchored:
            for a in range(n_net, pts_all.shape[1], n_net):  # PriorMaskMap._later_chunks
                valid_p = valid_all[:, a : a + n_net]
                if not valid_p.any():
                    break
                n_c = valid_p.shape[1]
                lg, p = self.decode(ctx, keep, raster_tokens, raster_pad, pts_all[:, a : a + n_net],
                                    cls_all[:, a : a + n_net], valid_p)
                logits.append(lg[:, :n_c].masked_fill(~valid_p[..., None], NO_QUERY_LOGIT))
                points.append(p[:, :n_c])
        return {"pace_logits": pace_logits, "beta": beta, "pred_logits": torch.cat(logits, dim=1),
                "pred_pts": torch.cat(points, dim=1)}


def torch_staged(net: PriorMaskMap) -> StagedNetwork:
    """The staged forward run by torch itself: the reference the exported graphs are traced from."""
    dense, decode = DenseStage(net).eval(), DecodeStage(net).eval()
    return StagedNetwork(net, dense, decode)


def probe_batch(net: PriorMaskMap, n_prior: int | None = None, frames: int = PROBE_BATCH, seed: int = 0) -> dict:
    """A deterministic example batch for tracing and the post-export check: random sensor (B, C_s, H, W),
    a raster with a few prior lines (B, 3, H, W) and n_prior (default N) prior vectors, the first half valid."""
    cfg = net.cfg
    n = cfg.num_prior_instances if n_prior is None else n_prior
    g = torch.Generator().manual_seed(seed)
    sensor = torch.rand((frames, cfg.sensor_channels, cfg.bev_rows, cfg.bev_cols), generator=g)
    raster = torch.zeros((frames, cfg.num_classes, cfg.bev_rows, cfg.bev_cols))
    for k in range(cfg.num_classes):  # one straight line per class, a column apart
        raster[:, k, :, (k + 1) * cfg.bev_cols // (cfg.num_classes + 1)] = 1.0
    pts = torch.rand((frames, n, cfg.num_points, 2), generator=g)
    cls = torch.randint(0, cfg.num_classes, (frames, n), generator=g)
    valid = torch.zeros((frames, n), dtype=torch.bool)
    valid[:, : max(1, n // 2)] = True
    return {"sensor": sensor, "prior_raster": raster, "prior_pts": pts, "prior_cls": cls, "prior_valid": valid}


def _export(module: nn.Module, args: tuple, path: Path, inputs: tuple, outputs: tuple, opset: int) -> None:
    axes = {name: {0: "batch"} for name in inputs + outputs}
    with warnings.catch_warnings():  # the TorchScript exporter's deprecation and tracer notes
        warnings.simplefilter("ignore")
        fastpath = torch.backends.mha.get_fastpath_enabled()
        torch.backends.mha.set_fastpath_enabled(False)  # trace the plain attention ops, not the fused kernel
        try:
            torch.onnx.export(module, args, str(path), input_names=list(inputs), output_names=list(outputs),
                              dynamic_axes=axes, opset_version=opset, dynamo=False, do_constant_folding=True)
        finally:
            torch.backends.mha.set_fastpath_enabled(fastpath)


@torch.no_grad()
def export_dense(net: PriorMaskMap, path: Path, opset: int = OPSET) -> None:
    """Write the dense stage as an ONNX file at `path` (batch axis dynamic)."""
    b = probe_batch(net)
    _export(DenseStage(net).eval(), (b["sensor"], b["prior_raster"]), path, DENSE_INPUTS, DENSE_OUTPUTS, opset)


@torch.no_grad()
def export_decode(net: PriorMaskMap, path: Path, n_prior: int | None = None, opset: int = OPSET) -> None:
    """Write the decode stage for chunks of n_prior instances (default N) as an ONNX file at `path`."""
    b = probe_batch(net, n_prior)
    dense = DenseStage(net).eval()
    _, _, ctx, keep = dense(b["sensor"], b["prior_raster"])
    rt, rp = net.dpqg.raster_tokens(b["prior_raster"], keep)
    args = (ctx, keep, rt, rp, b["prior_pts"], b["prior_cls"], b["prior_valid"])
    _export(DecodeStage(net).eval(), args, path, DECODE_INPUTS, DECODE_OUTPUTS, opset)


@dataclass(frozen=True)
class Int8Config:
    """Static int8 quantisation of the dense graph's convolutions (onnxruntime.quantization.quantize_static)."""

    calibration_frames: int = 64  # ours: training-town frames the activation ranges are read from
    calibration_batch: int = 4  # frames per calibration forward pass
    calibration_seed: int = 0
    method: str = "percentile"  # ours: "percentile" (99.999 %) or "minmax"; percentile agreed better on val frames
    # ours: the full-resolution convolutions (the stem, PACE's head, the gate's 1x1) stay float: they are a
    # small share of the MACs and most of the int8 error in the 0.3 m logits
    float_nodes: tuple[str, ...] = ("/encoder/stem/stem.0/Conv", "/pace/head_in/Conv", "/pace/head/head.0/Conv",
                                    "/pace/head/head.3/Conv", "/crm/phi/phi.1/Conv")

    def record(self) -> dict:
        """What the quantised graph depends on, for the export's manifest."""
        return {"frames": self.calibration_frames, "batch": self.calibration_batch, "seed": self.calibration_seed,
                "method": self.method, "float_nodes": list(self.float_nodes), "split": "train"}


def quantize_dense(src: Path, dst: Path, calibration, cfg: Int8Config = Int8Config()) -> None:
    """Write the int8 (QDQ, per-channel int8 weights, uint8 activations) version of the dense graph at `src`
    to `dst`. calibration: an iterable of {"sensor": (B, C_s, H, W), "prior_raster": (B, 3, H, W)} float32
    numpy batches (the caller draws them from the training towns only)."""
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    methods = {"percentile": CalibrationMethod.Percentile, "minmax": CalibrationMethod.MinMax}
    if cfg.method not in methods:
        raise ValueError(f"Int8Config.method must be one of {', '.join(methods)}, got {cfg.method!r}")

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.it = iter(calibration)

        def get_next(self):
            return next(self.it, None)

    pre = dst.with_suffix(".pre.onnx")
    try:
        quant_pre_process(str(src), str(pre))  # shape inference and graph clean-up, as quantize_static asks
        quantize_static(str(pre), str(dst), Reader(), quant_format=QuantFormat.QDQ, op_types_to_quantize=["Conv"],
                        per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=methods[cfg.method], nodes_to_exclude=list(cfg.float_nodes))
    finally:
        pre.unlink(missing_ok=True)


class OrtStage:
    """An ONNX Runtime session called like a torch stage: torch tensors in (CPU), torch tensors out."""

    def __init__(self, session, inputs: tuple[str, ...]) -> None:
        self.session = session
        self.inputs = inputs
        self.used = {i.name for i in session.get_inputs()}  # the exporter drops inputs a graph never reads

    def __call__(self, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
        feed = {name: t.detach().cpu().contiguous().numpy() for name, t in zip(self.inputs, tensors)
                if name in self.used}
        return tuple(torch.from_numpy(np.asarray(o)) for o in self.session.run(None, feed))


def ort_session(path: Path, threads: int | None, optimization: str = "all"):
    """An ONNX Runtime CPU session of the file at `path`; threads = intra-op threads (None: the runtime's
    default, one per physical core). RuntimeError (onnxruntime's own) when the file does not load."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads is not None:
        opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1  # the graphs are one chain: parallelism is inside the ops
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = {"all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
                                     "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC}[optimization]
    opts.log_severity_level = 3  # errors only
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


class ChunkedDecode:
    """The decode stage as ONNX sessions, one per chunk size: sessions maps n_prior -> OrtStage;
    `make(n_prior)` builds a missing one (a last chunk shorter than N)."""

    def __init__(self, sessions: dict[int, OrtStage], make) -> None:
        self.sessions, self.make = sessions, make

    def __call__(self, ctx, keep, raster_tokens, raster_pad, pts, cls, valid):
        n = pts.shape[1]
        if n not in self.sessions:
            self.sessions[n] = self.make(n)
        return self.sessions[n](ctx, keep, raster_tokens, raster_pad, pts, cls, valid)


__all__ = ["DECODE_INPUTS", "DECODE_OUTPUTS", "DENSE_INPUTS", "DENSE_OUTPUTS", "EXPORT_VERSION", "OPSET",
           "ChunkedDecode", "DecodeStage", "DenseStage", "Int8Config", "OrtStage", "StagedNetwork", "export_decode",
           "export_dense", "ort_session", "probe_batch", "quantize_dense", "torch_staged"]
