"""Small helpers shared by the experiments' reports: formatting, quantiles, the stage clock."""

from __future__ import annotations

import time

import numpy as np


def fmt(value, spec=".4g") -> str:
    """``value`` formatted with ``spec``, or "-" for a missing figure."""
    return "-" if value is None else format(value, spec)


def quantiles(values: np.ndarray, qs=(0.1, 0.5, 0.9)) -> dict | None:
    """The ``qs`` quantiles of the finite entries of ``values`` (keys ``str(q)``), or None if there are none."""
    finite = values[np.isfinite(values)]
    return {str(q): float(np.quantile(finite, q)) for q in qs} if finite.size else None


class Clock:
    """Seconds per named stage of an experiment (``lap(name)`` ends the stage ``name`` and returns it)."""

    def __init__(self) -> None:
        self.started = self.last = time.perf_counter()
        self.timings: dict[str, float] = {}

    def lap(self, name: str) -> float:
        now = time.perf_counter()
        self.timings[name], self.last = now - self.last, now
        return self.timings[name]
