"""One region's prior map at one version, shipped to the workers that run a frame source over its logs.

It pickles as its elements and rows (and, by default, the region's `RegionContext` for PGMapNet) and
builds its window index once per process."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from changedet.frames.pg_source import RegionContext
from mapstore.elements import MapElement
from mapstore.window import WindowIndex


class PriorSnapshot:
    """One region's prior map at one version (and its RegionContext); pickles as its elements and rows,
    indexes lazily (once per process)."""

    def __init__(self, region: str, version: int, elements: list[MapElement], context: Any = None):
        self.region = region
        self.version = int(version)
        self.elements = list(elements)
        self.context = context  # changedet.frames.pg_source.RegionContext or None
        self._index: WindowIndex | None = None
        self._lock = threading.Lock()

    @classmethod
    def from_store(cls, store, region: str, version: int | None = None, context: bool = True) -> PriorSnapshot:
        """The region's prior at `version` (default current); `context`: also read its SD roads and
        observations for PGMapNet (rows only; parsed and indexed in the worker that needs them)."""
        v = store.current_version(region) if version is None else int(version)
        return cls(region, v, store.elements(region, v), RegionContext.from_store(store, region) if context else None)

    @property
    def index(self) -> WindowIndex:
        with self._lock:
            if self._index is None:
                self._index = WindowIndex(self.elements)
            return self._index

    def bounds(self, margin: float) -> tuple[float, float, float, float] | None:
        """(xmin, ymin, xmax, ymax) of the prior grown by `margin`; None for an empty prior."""
        if not self.elements:
            return None
        import shapely

        b = shapely.bounds(np.array([e.geom for e in self.elements], dtype=object))  # (N, 4)
        return (float(b[:, 0].min() - margin), float(b[:, 1].min() - margin),
                float(b[:, 2].max() + margin), float(b[:, 3].max() + margin))

    def __getstate__(self) -> dict:
        return {"region": self.region, "version": self.version, "elements": self.elements, "context": self.context}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["region"], state["version"], state["elements"], state.get("context"))


# ---------------------------------------------------------------- the oracle source


__all__ = ["PriorSnapshot"]
