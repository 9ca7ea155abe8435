"""Monte Carlo throughput (issues 2 and 7): ``replay.montecarlo.run_study`` of ``static``, 1000 runs × 100 s.

Side by side in one process, interleaved, best of ``--rounds``:

- ``batched (kernel)``: the study as ``gse montecarlo`` runs it — every run in one batch, the filter on the
  compiled kernel (``gse.estimation.kernel.BatchKernelMekf``), statistics fused (``kernel.study_stats``);
- ``batched (numpy Mekf)``: the same study with the filter swapped back to the numpy reference ``gse.estimation.mekf.Mekf``
  (the readable implementation; the statistics stay fused);
- ``one run at a time``: the same study as a Python loop of ``run_study(scn, runs=1, seed=s)`` over a subset of
  ``--loop-runs`` seeds, scaled to the full number of runs (the peer: what a per-run loop costs).

Times are wall-clock (``time.perf_counter``) on a machine shared with others: the best round is reported, and the
ratios come from one process. Peak memory of the batched study is measured in a separate, untimed call with
``tracemalloc`` (Python and numpy allocations). Compile time of the kernel (first import on a machine, then cached)
is reported separately and not included.

Usage: ``python bench/montecarlo.py [--runs 1000] [--duration 100] [--rounds 3] [--loop-runs 20]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
import tracemalloc

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

t_import = time.perf_counter()
from gse.estimation import kernel  # noqa: E402

kernel.warm_up()
t_import = time.perf_counter() - t_import

from gse.estimation.mekf import Mekf  # noqa: E402
from replay import montecarlo  # noqa: E402
from replay.scenario import load_scenario  # noqa: E402

TARGET_ISSUE2_S = 5.0
TARGET_ISSUE7_S = 2.0


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--duration", type=float, default=100.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--loop-runs", type=int, default=20)
    ap.add_argument("--skip-numpy", action="store_true", help="skip the batched numpy-Mekf variant")
    args = ap.parse_args()

    scn = dataclasses.replace(load_scenario("static"), duration_s=args.duration)
    steps = int(round(scn.duration_s * scn.gyro.rate_hz))
    run_steps = args.runs * steps
    montecarlo.run_study(scn, 4)  # warm caches (scipy, kernel dispatch for these shapes)

    kern = montecarlo.BatchKernelMekf

    def batched_kernel():
        montecarlo.BatchKernelMekf = kern
        return montecarlo.run_study(scn, args.runs)

    def batched_numpy():
        montecarlo.BatchKernelMekf = Mekf
        try:
            return montecarlo.run_study(scn, args.runs)
        finally:
            montecarlo.BatchKernelMekf = kern

    def loop():
        for s in range(args.loop_runs):
            montecarlo.run_study(scn, 1, seed=1000 + s)

    best = {"kernel": float("inf"), "numpy": float("inf"), "loop": float("inf")}
    res_k = res_n = None
    for _ in range(args.rounds):
        t, res_k = timed(batched_kernel)
        best["kernel"] = min(best["kernel"], t)
        if not args.skip_numpy:
            t, res_n = timed(batched_numpy)
            best["numpy"] = min(best["numpy"], t)
        t, _ = timed(loop)
        best["loop"] = min(best["loop"], t * args.runs / args.loop_runs)

    tracemalloc.start()
    batched_kernel()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()

    print(f"static, {args.runs} runs × {scn.duration_s:g} s ({steps} gyro steps per run, {run_steps:,} run-steps); "
          f"best of {args.rounds} rounds, wall clock")
    print(f"kernel import + compile/cache load: {t_import:.2f} s (once per process; not included below)")
    rows = [("batched (kernel)", best["kernel"])]
    if not args.skip_numpy:
        rows.append(("batched (numpy Mekf)", best["numpy"]))
    rows.append((f"one run at a time (loop of {args.loop_runs}, scaled)", best["loop"]))
    for name, t in rows:
        print(f"  {name:<44} {t:8.2f} s   {run_steps / t / 1e6:7.3f} M run-steps/s   "
              f"{t / run_steps * 1e6:7.3f} µs/run-step")
    print(f"  peak traced memory of the batched study: {peak / 2**20:.1f} MiB")
    print(f"ratio one-run-at-a-time / batched (kernel): {best['loop'] / best['kernel']:.1f}×")
    if not args.skip_numpy:
        print(f"ratio batched numpy Mekf / batched kernel: {best['numpy'] / best['kernel']:.1f}×")
        d = max(abs(a - b) for a, b in zip(res_k.summary["attitude_rms_deg"], res_n.summary["attitude_rms_deg"]))
        print(f"  (kernel vs numpy: max |Δ attitude_rms_deg| = {d:.1e}, nees_mean {res_k.summary['nees_mean']:.6f} "
              f"vs {res_n.summary['nees_mean']:.6f})")
    print(f"target issue 2: < {TARGET_ISSUE2_S:g} s → {'met' if best['kernel'] < TARGET_ISSUE2_S else 'NOT met'}; "
          f"issue 7: < {TARGET_ISSUE7_S:g} s → {'met' if best['kernel'] < TARGET_ISSUE7_S else 'NOT met'}")


if __name__ == "__main__":
    main()
