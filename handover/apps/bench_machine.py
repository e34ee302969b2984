"""Benchmark: how fast this machine runs the closed loop's kinds of work, alone
and beside a second busy process.

    handover bench machine [--seconds 1.0]

The other benchmarks' figures depend on the machine. This one measures the
machine, so that two machines' (or two days') figures can be compared:

- Python: a fixed pure-Python workload (the interpreter's speed, what the
  Diagram's systems and Drake's callbacks into them cost), in millions of
  loop iterations per CPU-second of its thread;
- numpy on small arrays: one 3 x 3 product and norm, µs of CPU each (the
  per-call overhead the compiled kernels avoid);
- BLAS: one 80 x 80 product (the RTI's condensed Hessian's size), µs of CPU;
- the same Python workload while a second process spins on another core:
  the ratio of CPU time per unit of work, beside it over alone. 1.0 means
  the two cores are independent; more means they share a physical core
  (SMT siblings) or the host's time: then every core-second that two
  processes spend at once (the perception worker beside the main process)
  does less work, and `cpu_s_per_sim_s` grows with it.

Ends with one line of JSON. Figures, not a test: CPU time of the measuring
thread, medians of five repeats.
"""

import argparse
import json
import statistics
import subprocess
import sys
import time

from handover import cli

REPEATS = 5


def _python_work(iterations: int) -> float:
    x = 0.0
    for i in range(iterations):
        x += (i & 7) * 0.5
    return x


def _python_rate(seconds: float) -> float:
    """Millions of `_python_work` iterations per CPU-second, median of
    `REPEATS` runs of about `seconds` / `REPEATS` each."""
    chunk = 200_000
    rates = []
    for _ in range(REPEATS):
        done, t0 = 0, time.thread_time()
        while time.thread_time() - t0 < seconds / REPEATS:
            _python_work(chunk)
            done += chunk
        rates.append(done / (time.thread_time() - t0) / 1e6)
    return statistics.median(rates)


def _per_call_us(function, calls: int) -> float:
    times = []
    for _ in range(REPEATS):
        t0 = time.thread_time()
        for _ in range(calls):
            function()
        times.append((time.thread_time() - t0) / calls * 1e6)
    return statistics.median(times)


def contention_factor(seconds: float) -> tuple[float, float]:
    """(rate alone, rate beside a spinning process), both as `_python_rate`."""
    alone = _python_rate(seconds)
    sibling = subprocess.Popen([sys.executable, "-c", "while True: pass"],
                               stdin=subprocess.DEVNULL)
    try:
        time.sleep(0.3)  # the sibling's interpreter up and spinning
        beside = _python_rate(seconds)
    finally:
        sibling.kill()
        sibling.wait()
    return alone, beside


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=cli.positive_seconds, default=1.0,
                        help="CPU time of each Python measurement (default: %(default)s)")


def main(args) -> int:
    import numpy as np

    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((3, 3)), rng.standard_normal(3)
    M = rng.standard_normal((80, 80))
    small_us = _per_call_us(lambda: np.linalg.norm(a @ b), 20_000)
    blas_us = _per_call_us(lambda: M @ M, 2_000)
    alone, beside = contention_factor(args.seconds)
    factor = alone / beside
    print(f"Python: {alone:.2f} M iterations per CPU-second alone, {beside:.2f} beside a "
          f"busy process: {factor:.2f}x the CPU time per unit of work "
          f"({'independent cores' if factor < 1.15 else 'a busy second process slows the first'})")
    print(f"numpy, 3 x 3 product and norm: {small_us:.2f} us of CPU")
    print(f"BLAS, 80 x 80 product: {blas_us:.1f} us of CPU")
    print(json.dumps({"python_mit_per_cpu_s": round(alone, 3),
                      "python_mit_per_cpu_s_beside_busy": round(beside, 3),
                      "cpu_time_factor_beside_busy": round(factor, 3),
                      "numpy_small_us": round(small_us, 3), "blas_80_us": round(blas_us, 2)}))
    return 0


if __name__ == "__main__":
    cli.limit_blas_threads()
    parser = argparse.ArgumentParser(prog="python -m handover.apps.bench_machine",
                                     description=__doc__.splitlines()[0])
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
