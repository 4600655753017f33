"""What the benchmarks share: the best of a few runs (this machine's timing noise is
about 0.1 s, so one run says little)."""

import time


def best_of(fn, repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)
