"""The fast inference path of PriorMaskMap: ONNX exports of the shipped checkpoint, built at first use and cached.

`InferConfig.backend` picks the network a `ModelFrameSource` runs:

* "torch" - the PyTorch forward (`PriorMaskMap.forward`), the reference;
* "onnx"  - `models.onnx_export`: the network's dense part and its decoder pass exported to ONNX and run by
  ONNX Runtime (the raster tokens and the loop over prior chunks stay in torch).
* "onnx-int8" - the same with the dense part's convolutions statically quantised to int8
  (`models.onnx_export.quantize_dense`), calibrated on training-town frames only
  (`changedet.synth.dataset.build_split("train", ...)`); the decoder graph stays float32.

An export is a build step of the checkpoint, never a second model: it lives under
`changedet.paths.project_data_dir()/onnx/<checkpoint sha256[:16]>-v<EXPORT_VERSION>/`, keyed by the checkpoint
file's sha256 and the export code version, with a manifest that records both and each graph's own sha256.
Before a cached export is used, the manifest must name this checkpoint and version and every file must hash
to its recorded sum and load in ONNX Runtime; anything else (a stale, truncated or edited export) is removed
and rebuilt, with a warning. A fresh export is checked against the torch stages on a probe batch
(`EXPORT_CHECK_ATOL`) before it is kept; a fresh int8 graph against torch's PACE argmax on its calibration
frames (`INT8_CHECK_AGREEMENT`), its calibration recorded in the manifest. Where onnxruntime is not installed,
or the export cannot be built, the torch forward runs and a warning says so once per process.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from changedet.paths import project_data_dir

BACKENDS = ("torch", "onnx", "onnx-int8")
CACHE_SUBDIR = "onnx"  # under project_data_dir()
MANIFEST = "manifest.json"
DENSE_FILE = "dense.onnx"
DENSE_INT8_FILE = "dense_int8.onnx"
INT8_CHECK_AGREEMENT = 0.99  # ours: PACE argmax agreement with torch on the calibration frames for a fresh int8
#                              graph to be kept (the shipped checkpoint: 99.8 % of the cells of 32 validation frames)
EXPORT_CHECK_ATOL = 1e-3  # ours: largest |ONNX - torch| of pace_logits / beta / pred_* on the probe batch for a
#                           fresh export to be kept (float32 graph rewrites give ~3e-5 on the shipped checkpoint)
HASH_CHUNK = 1 << 20  # bytes read at a time when hashing a file

_WARNED: set[str] = set()  # warnings said once per process
_LOCK = threading.Lock()
_BUILD_LOCK = threading.Lock()
_NETWORKS: dict[tuple, Any] = {}  # (checkpoint sha256, backend, threads) -> staged network, one build per process


def warn_once(key: str, message: str) -> None:
    with _LOCK:
        if key in _WARNED:
            return
        _WARNED.add(key)
    warnings.warn(message, RuntimeWarning, stacklevel=3)


def file_sha256(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(HASH_CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def onnxruntime_available() -> bool:
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def cache_root() -> Path:
    return project_data_dir() / CACHE_SUBDIR


def decode_file(n_prior: int) -> str:
    return f"decode_n{n_prior}.onnx"


@dataclass(frozen=True)
class ExportKey:
    """What an export is of: the checkpoint's sha256 and the export code's version."""

    checkpoint_sha256: str
    export_version: int

    @property
    def dirname(self) -> str:
        return f"{self.checkpoint_sha256[:16]}-v{self.export_version}"


def export_key(checkpoint_sha256: str) -> ExportKey:
    """The key of the export of the checkpoint whose file hashes to `checkpoint_sha256`, by this export code."""
    from models.onnx_export import EXPORT_VERSION

    return ExportKey(checkpoint_sha256, EXPORT_VERSION)


class StaleExport(RuntimeError):
    """A cached export that does not match its checkpoint, its code version or its own recorded hashes."""


def read_manifest(folder: Path, key: ExportKey) -> dict:
    """The manifest of a cached export, checked against `key` and against each file's sha256 (StaleExport)."""
    try:
        man = json.loads((folder / MANIFEST).read_text())
    except (OSError, ValueError) as e:
        raise StaleExport(f"{folder}: no readable manifest ({e})") from None
    if man.get("checkpoint_sha256") != key.checkpoint_sha256 or man.get("export_version") != key.export_version:
        raise StaleExport(f"{folder}: export of another checkpoint or export version")
    for name, digest in man.get("files", {}).items():
        p = folder / name
        if not p.is_file() or file_sha256(p) != digest:
            raise StaleExport(f"{folder}: {name} is missing or does not match its recorded sha256")
    if DENSE_FILE not in man.get("files", {}):
        raise StaleExport(f"{folder}: the manifest lists no {DENSE_FILE}")
    return man


def _check_against_torch(net, dense, decode, n_prior: int) -> None:
    """A fresh export against the torch stages on the probe batch (StaleExport when they differ)."""
    import torch

    from models.onnx_export import StagedNetwork, probe_batch, torch_staged

    batch = probe_batch(net, n_prior)
    with torch.inference_mode():
        ref = torch_staged(net)(batch)
        out = StagedNetwork(net, dense, decode)(batch)
    for k in ("pace_logits", "beta", "pred_logits", "pred_pts"):
        err = float((ref[k] - out[k]).abs().max())
        if not err <= EXPORT_CHECK_ATOL:
            raise StaleExport(f"fresh ONNX export differs from torch in {k} by {err:.3g} (> {EXPORT_CHECK_ATOL})")


def _write_manifest(folder: Path, key: ExportKey, checkpoint: Path, int8: dict | None = None) -> None:
    """The manifest of the graphs in `folder`; int8: the calibration record of dense_int8.onnx (None keeps the
    record the manifest has)."""
    import torch

    from models.onnx_export import OPSET

    if int8 is None and (folder / MANIFEST).is_file():
        int8 = json.loads((folder / MANIFEST).read_text()).get("int8")
    files = {p.name: file_sha256(p) for p in sorted(folder.glob("*.onnx"))}
    man = {"checkpoint_sha256": key.checkpoint_sha256, "export_version": key.export_version,
           "checkpoint": str(checkpoint), "opset": OPSET, "torch": torch.__version__, "files": files}
    if int8 is not None and DENSE_INT8_FILE in files:
        man["int8"] = int8
    tmp = folder / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(man, indent=1))
    os.replace(tmp, folder / MANIFEST)


def build_export(net, checkpoint: Path, key: ExportKey, root: Path, threads: int | None) -> Path:
    """Export the dense graph and the decode graph for chunks of N into root/<key.dirname>, check it against
    torch, and move it in place atomically (a folder built beside it, then renamed). Returns the folder."""
    from models.onnx_export import (
        DECODE_INPUTS,
        DENSE_INPUTS,
        ChunkedDecode,
        OrtStage,
        export_decode,
        export_dense,
        ort_session,
    )

    root.mkdir(parents=True, exist_ok=True)
    final = root / key.dirname
    tmp = Path(tempfile.mkdtemp(prefix=key.dirname + ".", dir=root))
    try:
        n = net.cfg.num_prior_instances
        export_dense(net, tmp / DENSE_FILE)
        export_decode(net, tmp / decode_file(n), n)
        dense = OrtStage(ort_session(tmp / DENSE_FILE, threads), DENSE_INPUTS)
        decode = ChunkedDecode({n: OrtStage(ort_session(tmp / decode_file(n), threads), DECODE_INPUTS)}, None)
        _check_against_torch(net, dense, decode, n)
        _write_manifest(tmp, key, checkpoint)
        if final.exists():
            try:  # another process built it meanwhile: keep that one
                read_manifest(final, key)
                shutil.rmtree(tmp, ignore_errors=True)
                return final
            except StaleExport:
                shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def _check_decode(net, decode, n_prior: int) -> None:
    """A fresh decode graph for chunks of n_prior against the torch decode stage (StaleExport when they differ)."""
    import torch

    from models.onnx_export import DecodeStage, DenseStage, probe_batch

    b = probe_batch(net, n_prior)
    with torch.inference_mode():
        _, _, ctx, keep = DenseStage(net).eval()(b["sensor"], b["prior_raster"])
        rt, rp = net.dpqg.raster_tokens(b["prior_raster"], keep)
        args = (ctx, keep, rt, rp, b["prior_pts"], b["prior_cls"], b["prior_valid"])
        ref = DecodeStage(net).eval()(*args)
    for r, o in zip(ref, decode(*args)):
        err = float((r - o).abs().max())
        if not err <= EXPORT_CHECK_ATOL:
            raise StaleExport(f"fresh ONNX decode graph (N={n_prior}) differs from torch by {err:.3g}")


def _add_decode(net, folder: Path, key: ExportKey, checkpoint: Path, n_prior: int, threads: int | None):
    """The decode graph for a chunk of n_prior instances, exported into the cached folder on first use."""
    from models.onnx_export import DECODE_INPUTS, OrtStage, export_decode, ort_session

    with _LOCK:
        path = folder / decode_file(n_prior)
        if not path.is_file():
            tmp = folder / f"{decode_file(n_prior)}.{os.getpid()}.tmp"  # one per process (threads hold _LOCK)
            try:
                export_decode(net, tmp, n_prior)
                _check_decode(net, OrtStage(ort_session(tmp, threads), DECODE_INPUTS), n_prior)
                os.replace(tmp, path)
            finally:
                tmp.unlink(missing_ok=True)
            _write_manifest(folder, key, checkpoint)
    return OrtStage(ort_session(path, threads), DECODE_INPUTS)


INT8_CONFIG = None  # a models.onnx_export.Int8Config for backend "onnx-int8"; None: its defaults


def int8_config():
    from models.onnx_export import Int8Config

    return INT8_CONFIG if INT8_CONFIG is not None else Int8Config()


def calibration_batches(cfg):
    """Training-town frames for the int8 calibration (`changedet.synth.dataset.build_split("train", ...)`, the
    towns the network was trained on; never the validation maps): {"sensor", "prior_raster"} float32 batches."""
    from changedet.synth.dataset import build_split

    frames = build_split("train", cfg.calibration_frames, cfg.calibration_seed)
    return [{"sensor": b["sensor"].numpy(), "prior_raster": b["prior_raster"].numpy()}
            for b in frames.batches(cfg.calibration_batch, shuffle=False)]


def _check_int8(net, dense_int8, calibration: list[dict]) -> None:
    """A fresh int8 graph against the torch stages on the calibration frames (StaleExport below INT8_CHECK_AGREEMENT)."""
    import torch

    from models.onnx_export import DenseStage

    stage = DenseStage(net).eval()
    agree = cells = 0
    for b in calibration:
        sensor, raster = torch.from_numpy(b["sensor"]), torch.from_numpy(b["prior_raster"])
        with torch.inference_mode():
            ref = stage(sensor, raster)[0].argmax(1)
        agree += int((dense_int8(sensor, raster)[0].argmax(1) == ref).sum())
        cells += ref.numel()
    if not agree / cells >= INT8_CHECK_AGREEMENT:
        raise StaleExport(f"int8 graph agrees with torch on {agree / cells:.4f} of the PACE cells "
                          f"(< {INT8_CHECK_AGREEMENT})")


def _int8_dense(net, folder: Path, key: ExportKey, checkpoint: Path, threads: int | None, cfg):
    """The int8 dense graph of the cached export in `folder`: used when the manifest vouches for it with this
    calibration (its hash was checked by read_manifest), else quantised, checked and recorded now."""
    from models.onnx_export import DENSE_INPUTS, OrtStage, ort_session, quantize_dense

    man = read_manifest(folder, key)
    path = folder / DENSE_INT8_FILE
    if man.get("int8") == cfg.record() and DENSE_INT8_FILE in man["files"]:
        try:
            return OrtStage(ort_session(path, threads), DENSE_INPUTS)
        except Exception as e:  # noqa: BLE001  a file ONNX Runtime cannot load: quantise again, say so
            warnings.warn(f"cached int8 graph {path} is unusable ({str(e).splitlines()[0]}); rebuilding it",
                          RuntimeWarning, stacklevel=2)
    elif DENSE_INT8_FILE in man["files"]:
        warnings.warn(f"cached int8 graph {path} was calibrated otherwise; rebuilding it", RuntimeWarning, stacklevel=2)
    calibration = calibration_batches(cfg)
    tmp = folder / f"{DENSE_INT8_FILE}.{os.getpid()}.{threading.get_ident()}.tmp"  # one per builder
    try:
        quantize_dense(folder / DENSE_FILE, tmp, calibration, cfg)
        stage = OrtStage(ort_session(tmp, threads), DENSE_INPUTS)
        _check_int8(net, stage, calibration)
        with _LOCK:
            os.replace(tmp, path)
            _write_manifest(folder, key, checkpoint, int8=cfg.record())
    finally:
        tmp.unlink(missing_ok=True)
    return OrtStage(ort_session(path, threads), DENSE_INPUTS)


def load_export(net, checkpoint: Path, checkpoint_sha256: str, threads: int | None, root: Path | None = None,
                int8=None):
    """A `models.onnx_export.StagedNetwork` over the cached ONNX export of `net`, the network loaded from
    `checkpoint` whose bytes hash to `checkpoint_sha256` (built, or rebuilt with a warning when the cached one
    is stale or does not load); int8: a `models.onnx_export.Int8Config` to run the int8 dense graph (the decoder
    stays float). Raises on a failed build (the caller falls back)."""
    from models.onnx_export import (
        DECODE_INPUTS,
        DENSE_INPUTS,
        ChunkedDecode,
        OrtStage,
        StagedNetwork,
        ort_session,
    )

    root = cache_root() if root is None else Path(root)
    key = export_key(checkpoint_sha256)
    folder = root / key.dirname
    n = net.cfg.num_prior_instances
    sessions = None
    if folder.exists():
        try:
            man = read_manifest(folder, key)
            dense = OrtStage(ort_session(folder / DENSE_FILE, threads), DENSE_INPUTS)
            sessions = {int(f.removeprefix("decode_n").removesuffix(".onnx")):
                        OrtStage(ort_session(folder / f, threads), DECODE_INPUTS)
                        for f in man["files"] if f.startswith("decode_n")}
        except Exception as e:  # noqa: BLE001  a stale hash, a file ONNX Runtime cannot load: rebuild, say so
            warnings.warn(f"cached ONNX export {folder} is unusable ({str(e).splitlines()[0]}); rebuilding it",
                          RuntimeWarning, stacklevel=2)
            shutil.rmtree(folder, ignore_errors=True)  # never used again, whoever reads the cache next
            sessions = None
    if sessions is None or n not in sessions:
        folder = build_export(net, checkpoint, key, root, threads)
        dense = OrtStage(ort_session(folder / DENSE_FILE, threads), DENSE_INPUTS)
        sessions = {n: OrtStage(ort_session(folder / decode_file(n), threads), DECODE_INPUTS)}
    if int8 is not None:
        dense = _int8_dense(net, folder, key, checkpoint, threads, int8)
    return StagedNetwork(net, dense, ChunkedDecode(
        sessions, lambda k: _add_decode(net, folder, key, checkpoint, k, threads)))


def network_for(backend: str, net, checkpoint: Path, checkpoint_sha256: str, threads: int | None):
    """The callable a ModelFrameSource runs: batch dict -> outputs dict (pace_logits, beta, pred_logits,
    pred_pts). "torch" is `net` itself; "onnx" the cached export of it (keyed by `checkpoint_sha256`, the hash
    of the bytes `net` was loaded from); "onnx-int8" the same with the int8 dense graph. Torch, with a warning
    once, where onnxruntime is missing or the export cannot be built."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown inference backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    if backend == "torch":
        return net
    if not onnxruntime_available():
        warn_once("no-ort", "onnxruntime is not installed: PriorMaskMap runs on the torch reference path "
                             "(pip install onnxruntime for InferConfig.backend='onnx')")
        return net
    checkpoint = Path(checkpoint)
    try:
        key = (checkpoint_sha256, backend, threads)
        with _BUILD_LOCK:  # one build per process, whichever worker thread asks first
            cached = _NETWORKS.get(key)
            if cached is None:
                int8 = int8_config() if backend == "onnx-int8" else None
                cached = _NETWORKS[key] = load_export(net, checkpoint, checkpoint_sha256, threads, int8=int8)
        return cached
    except Exception as e:  # noqa: BLE001  never a silent wrong export: say it, run the reference
        warn_once(f"export-failed:{checkpoint}", f"ONNX export of {checkpoint} failed "
                                                  f"({str(e).splitlines()[0] if str(e) else type(e).__name__}): "
                                                  f"PriorMaskMap runs on the torch reference path")
        return net


__all__ = [
    "BACKENDS",
    "EXPORT_CHECK_ATOL",
    "INT8_CHECK_AGREEMENT",
    "ExportKey",
    "StaleExport",
    "build_export",
    "cache_root",
    "calibration_batches",
    "export_key",
    "file_sha256",
    "load_export",
    "network_for",
    "onnxruntime_available",
    "read_manifest",
    "warn_once",
]
