"""Wall-clock timing shared by the benchmarks: median and 90th percentile of repeated calls."""

from __future__ import annotations

import time

import numpy as np


def median_ms(fn, repeats: int) -> tuple[float, float]:
    """(median, p90) in ms of ``repeats`` calls of ``fn`` after one untimed call (compile)."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3), float(np.percentile(times, 90) * 1e3)
