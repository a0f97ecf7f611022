"""``sitl bench allan``: overlapping Allan deviation speed and memory, side by side with allantools.

For each size, one channel of white noise plus a random walk at 100 Hz (10^7 samples = 27.8 h) is
analysed at the same log-spaced cluster times (10 per decade) by ``companion.allan.overlapping_adev``
and by ``allantools.oadev(data, rate, data_type="freq", taus=...)``. Printed: wall time of each (best
of ``--repeat`` runs, the machine may be shared), the ratio, the largest relative difference of the
deviations, and the peak extra memory of ours (tracemalloc, which numpy reports to; untimed run).
"""

from __future__ import annotations

import argparse
import math
import time
import tracemalloc
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sizes", default="1e6,1e7", help="comma-separated sample counts (default 1e6,1e7)")
    parser.add_argument("--rate", type=float, default=100.0, help="sample rate in Hz (default 100)")
    parser.add_argument("--no-allantools", action="store_true", help="time ours only")
    parser.add_argument("--repeat", type=int, default=3, help="best of N runs of each (default 3)")
    parser.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from companion.allan import cluster_sizes, fit_noise, overlapping_adev, simulate_white_plus_rrw

    try:
        sizes = [int(float(s)) for s in str(args.sizes).split(",") if s.strip()]
    except ValueError:
        print(f"--sizes {args.sizes!r}: expected numbers such as 1e6,1e7")
        return 2
    allantools: Any = None
    if not args.no_allantools:
        try:
            import allantools as _allantools

            allantools = _allantools
        except ImportError:
            print("allantools is not installed: timing ours only")
    head = f"{'samples':>10} {'taus':>5} {'ours s':>8} {'peak MB':>8} {'allantools s':>13} {'ratio':>7}"
    print(f"{head} {'max rel diff':>13}")
    rng = np.random.default_rng(args.seed)
    for n in sizes:
        y = simulate_white_plus_rrw(n, args.rate, 2e-3, 1e-4, rng)
        m = cluster_sizes(n, 10)
        ours_s = math.inf
        for _ in range(args.repeat):  # best of N: the machine is shared
            t0 = time.perf_counter()
            curve = overlapping_adev(y, args.rate, m)
            ours_s = min(ours_s, time.perf_counter() - t0)
        tracemalloc.start()  # a second, untimed run for the memory (tracing slows Python down)
        overlapping_adev(y, args.rate, m[:3])
        _cur, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        fit_noise(curve)  # the fit is part of the work, but negligible: not timed separately
        ref_s, ratio, diff = float("nan"), float("nan"), float("nan")
        if allantools is not None:
            ref_s = math.inf
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                _taus, adev, _err, _ns = allantools.oadev(y, rate=args.rate, data_type="freq", taus=curve.tau_s)
                ref_s = min(ref_s, time.perf_counter() - t0)
            ratio = ref_s / ours_s
            diff = float(np.max(np.abs(adev / curve.adev - 1.0)))
        print(f"{n:>10} {len(m):>5} {ours_s:8.2f} {peak / 2**20:8.0f} {ref_s:13.2f} {ratio:7.2f} {diff:13.2e}")
        del y
    print(
        f"best of {args.repeat} runs; ratio = allantools time / ours; peak MB = extra memory of ours beyond the input"
    )
    return 0
