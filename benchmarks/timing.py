"""Timing shared by the benchmark scripts."""

import time

import numpy as np


def median_seconds(fn, repeats: int, *, warm_up: bool = True) -> float:
    """Median wall time of `repeats` calls of `fn()`, s; one untimed call first when `warm_up`."""
    if warm_up:
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))
