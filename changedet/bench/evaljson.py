"""Read and check the JSON files of `changedet eval`: predicted and ground-truth map vectors per sample.

Format (DESIGN.md, "Command line"; frames in the ego frame, metres):
  {"samples": [{"token": "...", "vectors": [{"cls": 0, "pts": [[x, y], ...], "score": 0.9}]}]}
``cls`` is a class id or name (``models.evaluator.EvalConfig.class_names``); ``score`` is required in
predictions and ignored in ground truth, as are other keys. Samples are matched by token: every
prediction token must be in the ground truth; a ground-truth sample without predictions has no
detections. Any problem raises EvalJSONError naming the file, the sample and the vector.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.evaluator import DEFAULT_CONFIG, EvalConfig


class EvalJSONError(ValueError):
    """An eval JSON file that cannot be read or does not follow the format."""


@dataclass
class EvalSamples:
    """One file's samples, in file order: tokens (S,) and per sample a list of vectors.

    Prediction vectors are (cls, pts (P, 2), score); ground-truth vectors are (cls, pts (P, 2)).
    """

    path: str
    tokens: list[str]
    vectors: list[list[tuple]]


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _class_id(value, class_names: tuple[str, ...], where: str) -> int:
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < len(class_names):
        return value
    if isinstance(value, str) and value in class_names:
        return class_names.index(value)
    raise EvalJSONError(f"{where}: 'cls' must be one of 0..{len(class_names) - 1} or "
                        f"{', '.join(class_names)}; got {value!r}")


def _points(value, where: str, min_points: int) -> np.ndarray:
    if not isinstance(value, list):
        raise EvalJSONError(f"{where}: 'pts' must be a list of [x, y] pairs")
    for i, p in enumerate(value):
        if not (isinstance(p, list) and len(p) == 2 and _is_number(p[0]) and _is_number(p[1])):
            raise EvalJSONError(f"{where}: point {i} must be [x, y] with finite numbers; got {p!r}")
    if len(value) < min_points:
        raise EvalJSONError(f"{where}: a ground-truth vector needs at least {min_points} points, got {len(value)}")
    return np.array(value, dtype=np.float64).reshape(-1, 2)  # (P, 2)


def parse_samples(doc, path: str, with_scores: bool, cfg: EvalConfig = DEFAULT_CONFIG) -> EvalSamples:
    """Check a decoded JSON document and convert it; with_scores: a predictions file."""
    if not isinstance(doc, dict) or not isinstance(doc.get("samples"), list):
        raise EvalJSONError(f"{path}: expected an object with a 'samples' list")
    tokens: list[str] = []
    vectors: list[list[tuple]] = []
    seen: set[str] = set()
    for s, sample in enumerate(doc["samples"]):
        if not isinstance(sample, dict):
            raise EvalJSONError(f"{path}: sample {s} must be an object")
        token = sample.get("token")
        if not isinstance(token, str) or not token:
            raise EvalJSONError(f"{path}: sample {s} needs a non-empty string 'token'")
        name = f"{path}: sample {s} (token {token!r})"
        if token in seen:
            raise EvalJSONError(f"{name}: duplicate token")
        seen.add(token)
        items = sample.get("vectors")
        if not isinstance(items, list):
            raise EvalJSONError(f"{name}: 'vectors' must be a list")
        rows = []
        for v, item in enumerate(items):
            where = f"{name} vector {v}"
            if not isinstance(item, dict) or "cls" not in item or "pts" not in item:
                raise EvalJSONError(f"{where}: must be an object with 'cls' and 'pts'")
            cls = _class_id(item["cls"], cfg.class_names, where)
            pts = _points(item["pts"], where, 0 if with_scores else 2)
            if with_scores:
                if not _is_number(item.get("score")):
                    raise EvalJSONError(f"{where}: a prediction needs a finite number 'score'; got "
                                        f"{item.get('score')!r}")
                rows.append((cls, pts, float(item["score"])))
            else:
                rows.append((cls, pts))
        tokens.append(token)
        vectors.append(rows)
    return EvalSamples(path, tokens, vectors)


def read_samples(path: str | Path, with_scores: bool, cfg: EvalConfig = DEFAULT_CONFIG) -> EvalSamples:
    """Read and check one eval JSON file (predictions when with_scores, else ground truth)."""
    p = str(path)
    try:
        with open(p, encoding="utf-8") as f:
            doc = json.load(f)
    except OSError as e:
        raise EvalJSONError(f"{p}: cannot read ({e.strerror or e})") from e
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise EvalJSONError(f"{p}: not valid JSON ({e})") from e
    return parse_samples(doc, p, with_scores, cfg)


def align(preds: EvalSamples, gts: EvalSamples) -> tuple[list[list[tuple]], list[list[tuple]], list[str]]:
    """Pair predictions with ground truth by token, in ground-truth order.

    Returns (pred vectors per sample, gt vectors per sample, tokens); a ground-truth sample with no
    prediction gets an empty list; a prediction token absent from the ground truth is an error.
    """
    index = {t: i for i, t in enumerate(gts.tokens)}
    by_token: dict[str, list[tuple]] = {}
    for s, (token, rows) in enumerate(zip(preds.tokens, preds.vectors)):
        if token not in index:
            raise EvalJSONError(f"{preds.path}: sample {s} (token {token!r}) is not in the ground truth {gts.path}")
        by_token[token] = rows
    pred_rows = [by_token.get(t, []) for t in gts.tokens]
    return pred_rows, gts.vectors, list(gts.tokens)
