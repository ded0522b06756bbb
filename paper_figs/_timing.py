"""Wall-clock timing shared by the experiments that report speed and by `benchmarks/`."""

from __future__ import annotations

import statistics
import time


def wall_times(fn, repeats: int, *, warmup: bool = True) -> list[float]:
    """Wall times in seconds of `repeats` calls of `fn()`, after one untimed call if `warmup`
    (it compiles); `fn` must block until its result is ready."""
    if warmup:
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


def median_seconds(fn, repeats: int, *, warmup: bool = True) -> float:
    """Median of `wall_times`."""
    return statistics.median(wall_times(fn, repeats, warmup=warmup))
