"""Distributed Monte Carlo (issue 17): one process against a Dask LocalCluster, the same study, the same seed.

Measured, in this order:

1. ``chunk size``: in-process throughput (run-steps/s) of ``run_chunk`` at several chunk sizes (why
   ``replay.montecarlo.CHUNK_RUNS`` is what it is), ``--size-runs`` runs per size;
2. ``cluster``: start-up of a LocalCluster of ``--workers`` single-threaded processes, the workers warmed up
   (``replay.montecarlo_dask.connect``);
3. ``scheduler overhead`` on that cluster: ``--tasks`` empty tasks submitted at once and gathered (per-task cost at
   the scheduler and workers), the round trip of one tiny task submitted and awaited alone (latency), and tasks
   that return a chunk result's size of floats (the transfer of a result to the client);
4. ``study``: ``--runs`` runs of ``static`` (``--duration`` s) on the cluster (``montecarlo_dask.run_plans``), then
   in this process (``montecarlo.run_plans``, what ``gse montecarlo`` without ``--workers`` runs); the speed-up and
   whether the two summaries and every array are identical;
5. ``combine``: the cost of adding one chunk's statistics into the totals (``StudyTotals.add``).

Times are wall-clock on a machine shared with others (the load average is printed). Usage:
``python bench/montecarlo_dask.py [--runs 100000] [--workers 2] [--chunk 2000] [--duration 100] [--rounds 1]``
(``--sizes`` with no value skips the chunk-size table). The study's rounds report their best wall time; the CPU times
(``time.process_time`` of this process and, through ``client.run``, of every worker) do not depend on how much of the
machine others take, so they give the speed-up each worker would have on its own core.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pickle
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from replay import montecarlo as mc  # noqa: E402
from replay import montecarlo_dask as mcd  # noqa: E402
from replay.scenario import load_scenario  # noqa: E402

ARRAYS = ("t", "acs_mask", "rms_att", "rms_bias", "sigma_att", "sigma_bias", "nees", "nees_att", "kept_att",
          "kept_bias", "kept_dq")


def _load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "?"


def payload(n: int):
    """A task returning ``n`` floats (a chunk result's size)."""
    return np.zeros(n)


def identical(a, b) -> bool:
    return a.summary == b.summary and all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ARRAYS)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--chunk", type=int, default=mc.CHUNK_RUNS)
    ap.add_argument("--duration", type=float, default=100.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--sizes", type=int, nargs="*", default=[250, 500, 1000, 2000, 4000])
    ap.add_argument("--size-runs", type=int, default=8000, help="runs per chunk size in the chunk-size table")
    ap.add_argument("--tasks", type=int, default=1000, help="empty tasks for the scheduler overhead")
    ap.add_argument("--rounds", type=int, default=1, help="rounds of the study, cluster and one process interleaved")
    args = ap.parse_args()

    scn = dataclasses.replace(load_scenario("static"), duration_s=args.duration)
    K = int(round(scn.duration_s * scn.gyro.rate_hz)) + 1
    print(f"static, {args.duration:g} s ({K} gyro steps per run); load average {_load()}")
    mc.warm_up()

    # 1. chunk size
    print("\n## chunk size (in-process run_chunk)")
    print("| chunk [runs] | chunks | wall [s] | CPU [s] | run-steps per CPU s | CPU per chunk [s] |")
    print("|---|---|---|---|---|---|")
    for size in args.sizes:
        plan = mc.plan_study(scn, args.size_runs, args.seed, size)
        c0, t0 = time.process_time(), time.perf_counter()
        for task in plan.tasks:
            mc.run_chunk(scn, task)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        print(f"| {size} | {len(plan.tasks)} | {dt:.2f} | {dc:.2f} | {args.size_runs * K / dc / 1e6:.3f} M | "
              f"{dc / len(plan.tasks):.3f} |", flush=True)

    plan = mc.plan_study(scn, args.runs, args.seed, args.chunk)
    one = mc.run_chunk(scn, plan.tasks[1] if len(plan.tasks) > 1 else plan.tasks[0])
    result_bytes = len(pickle.dumps(one, protocol=5))
    first_bytes = len(pickle.dumps(mc.run_chunk(scn, plan.tasks[0]), protocol=5))

    # 2.-4. the cluster
    t0 = time.perf_counter()
    with mcd.connect(workers=args.workers) as client:
        t_start = time.perf_counter() - t0
        print(f"\n## cluster: {mcd.describe(client)}; start-up with warm-up {t_start:.2f} s; load {_load()}")

        print("\n## scheduler overhead")
        client.gather(client.map(mcd.noop, range(50), pure=False))  # connections up
        t0 = time.perf_counter()
        client.gather(client.map(mcd.noop, range(args.tasks), pure=False))
        per_task = (time.perf_counter() - t0) / args.tasks
        lat = []
        for i in range(50):
            t0 = time.perf_counter()
            client.submit(mcd.noop, i, pure=False).result()
            lat.append(time.perf_counter() - t0)
        n_float = result_bytes // 8
        m = 200
        t0 = time.perf_counter()
        for f in client.map(payload, [n_float] * m, pure=False):
            f.result()
        per_result = (time.perf_counter() - t0) / m
        print(f"- {args.tasks} empty tasks at once: {per_task * 1e3:.2f} ms per task (throughput "
              f"{1 / per_task:.0f} tasks/s)")
        print(f"- one tiny task alone, submit to result: median {np.median(lat) * 1e3:.2f} ms")
        print(f"- a chunk's result: {result_bytes / 1024:.0f} KiB pickled ({first_bytes / 1024:.0f} KiB for the first "
              f"chunk, with the {mc.KEEP_RUNS} kept runs); {m} tasks returning that many floats, fetched one by "
              f"one: {per_result * 1e3:.2f} ms per task")

        print(f"\n## study: {args.runs} runs, chunk {args.chunk} ({len(plan.tasks)} chunks), seed {args.seed}; "
              f"{args.rounds} round(s), cluster and one process interleaved")
        best = {"dist": None, "local": None}
        for r in range(args.rounds):
            cpu0 = client.run(time.process_time)
            c0, t0 = time.process_time(), time.perf_counter()
            dist = mcd.run_plans(client, [plan])[0]
            t_dist, c_client = time.perf_counter() - t0, time.process_time() - c0
            cpu = {w: t - cpu0[w] for w, t in client.run(time.process_time).items()}
            print(f"- round {r + 1}, LocalCluster of {args.workers}: {t_dist:.1f} s wall (load {_load()}); CPU per "
                  f"worker {', '.join(f'{c:.1f}' for c in cpu.values())} s, client and scheduler {c_client:.1f} s",
                  flush=True)
            c0, t0 = time.process_time(), time.perf_counter()
            local = mc.run_plans([plan])[0]
            t_local, c_local = time.perf_counter() - t0, time.process_time() - c0
            print(f"- round {r + 1}, one process: {t_local:.1f} s wall, {c_local:.1f} s CPU (load {_load()})",
                  flush=True)
            if best["dist"] is None or t_dist < best["dist"][0]:
                best["dist"] = (t_dist, max(cpu.values()), sum(cpu.values()), c_client)
            if best["local"] is None or t_local < best["local"][0]:
                best["local"] = (t_local, c_local)
            print(f"  identical summary and arrays: {identical(local, dist)}", flush=True)
    t_dist, c_max, c_sum, c_client = best["dist"]
    t_local, c_local = best["local"]
    print(f"- best: one process {t_local:.1f} s, cluster {t_dist:.1f} s: speed-up {t_local / t_dist:.2f}x wall on "
          f"{args.workers} workers ({t_local / (t_dist + t_start):.2f}x with the cluster's start-up); on CPU time "
          f"(each worker on its own core): {c_local / c_max:.2f}x, the workers' CPU {c_sum / c_local:.3f}x the one "
          f"process's; {args.runs * K / t_local / 1e6:.3f} M run-steps/s in one process, "
          f"{args.runs * K / t_dist / 1e6:.3f} M on the cluster")
    print(f"- NEES {local.summary['nees_mean']:.4f} bounds {[round(x, 4) for x in local.summary['nees_bounds_95']]}, "
          f"attitude RMS {[round(x, 4) for x in local.summary['attitude_rms_deg']]} deg")

    # 5. combine
    chunks = [one] * 200
    acc = mc.plan_study(scn, len(chunks) * one.runs, args.seed, one.runs).totals()
    t0 = time.perf_counter()
    for i, c in enumerate(chunks):
        acc.add(dataclasses.replace(c, index=i))
    per_add = (time.perf_counter() - t0) / len(chunks)
    print(f"\n## combine: {per_add * 1e6:.0f} µs per chunk added (StudyTotals.add, {K} steps)")


if __name__ == "__main__":
    main()
