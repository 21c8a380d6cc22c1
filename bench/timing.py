"""Timing helper shared by the benchmarks: the median wall time of repeats after one warm-up call."""

from __future__ import annotations

import time


def median_time(fn, repeats: int) -> float:
    """Median seconds of ``repeats`` calls of ``fn`` after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2]



def _median(ts: list[float]) -> float:
    ts = sorted(ts)
    n = len(ts)
    return ts[n // 2] if n % 2 else 0.5 * (ts[n // 2 - 1] + ts[n // 2])


def interleaved_clocks(fns: dict, repeats: int, warmup: int = 1, sync=None) -> dict:
    """``{name: {"wall": s, "cpu": s}}``: median wall and process-CPU seconds of each ``fns[name]()``, measured
    interleaved, A, B, A, B, ..., after ``warmup`` rounds.

    Interleaving gives every variant the same machine load (other processes come and go on a shared machine).
    CPU time (``time.process_time``: this process's threads, while they run) does not count the time the process
    waits for a core another process holds, so on a loaded machine it is the steadier clock for CPU work;
    ``sync`` (e.g. ``torch.cuda.synchronize``) is called before each clock read so queued GPU work is counted
    (GPU runs: use the wall clock).
    """
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            if sync is not None:
                sync()
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            if sync is not None:
                sync()
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    return {k: {"wall": _median(wall[k]), "cpu": _median(cpu[k])} for k in fns}


def interleaved(fns: dict, repeats: int, warmup: int = 1, sync=None, clock: str = "wall") -> dict:
    """``{name: median seconds}`` of :func:`interleaved_clocks` on one clock (``"wall"`` or ``"cpu"``)."""
    return {k: v[clock] for k, v in interleaved_clocks(fns, repeats, warmup, sync).items()}
