"""End-to-end ``gse analyze`` throughput and peak memory (issues 4 and 7), against pymavlink's bare decode loop.

Makes (once, kept in ``--data-dir``) a 1-hour and a 24-hour ``.tlog`` of the ``static`` scenario with the
simulated payload (``replay.payload.simulate`` with the duration replaced; ~1.9 M messages per day: 10 Hz gyro,
10 Hz estimate, 1 Hz ACS attitude, 1 Hz status), then, for each log, each in a fresh subprocess (clean peak RSS):

- ``pymavlink``: ``MAVLink.parse_buffer`` of the generated dialect over the log's packet bytes (the tlog time
  stamps stripped beforehand, untimed), 4 KiB at a time — decoding only, no statistics, no station;
- ``gse analyze``: ``gse.cli.run.run_station`` on the source ``gse analyze`` opens (``decoders.links.open_source``:
  the bulk tlog source) — the full pipeline (decoder with link statistics,
  reorder window, reference MEKF, monitor, zstd-chunked MCAP recorder), report off: the block station
  (``gse.station.block_station``) with the chunk writer thread, as ``gse analyze`` runs;
- ``per-item``: the same with ``block=False`` and no writer thread — one ``Station.process`` per raw unit, the
  reference the block path is checked against (``--per-item``), on one core.

Input messages/s over wall clock, and the peak RSS of each subprocess (``ru_maxrss``, which includes the
interpreter and the imported libraries). The machine is shared: ``--rounds`` rounds, best reported.

Usage: ``python bench/analyze.py [--hours 1 24] [--data-dir DIR] [--rounds 1]``; one measurement:
``python bench/analyze.py --child {pymavlink,station} FILE``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))

CHUNK = 4096
TARGET_ISSUE4 = 20_000
TARGET_ISSUE7 = 200_000


def make_log(path: str, hours: float) -> int:
    from replay.payload import simulate
    from replay.recordings import write_tlog
    from replay.scenario import load_scenario

    scn = dataclasses.replace(load_scenario("static"), duration_s=hours * 3600.0)
    tmp = path + ".part"
    n = write_tlog(tmp, simulate(scn))
    os.replace(tmp, path)
    return n


def strip_tlog(data: bytes) -> bytes:
    """The MAVLink packets of a tlog without its 8-byte time stamps (our logs: MAVLink 2, maybe signed)."""
    out = []
    p, n = 0, len(data)
    while p + 10 <= n:
        ln = data[p + 9] + 12 + (13 if data[p + 10] & 1 else 0)
        out.append(data[p + 8:p + 8 + ln])
        p += 8 + ln
    return b"".join(out)


def child_pymavlink(path: str) -> dict:
    from decoders import mavlink_dialect as dialect

    with open(path, "rb") as f:
        data = strip_tlog(f.read())
    mav = dialect.MAVLink(None)
    n = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(0, len(data), CHUNK):
        msgs = mav.parse_buffer(data[i:i + CHUNK])
        if msgs:
            n += len(msgs)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"messages": n, "seconds": dt, "cpu_seconds": cpu}


def child_station(path: str, per_item: bool = False) -> dict:
    from decoders.links import open_source
    from gse.station.config import StationConfig
    from gse.cli.run import run_station

    if per_item:  # the reference path on one thread: no writer thread either
        import gse.recording.recorder as R

        init = R.Recorder.__init__
        R.Recorder.__init__ = lambda self, *a, **k: init(self, *a, **dict(k, threaded=False))
    with tempfile.TemporaryDirectory() as out:
        src = open_source(path)  # what `gse analyze` opens: the bulk tlog source
        t0, c0 = time.perf_counter(), time.process_time()
        res = run_station(src, os.path.join(out, "run"), StationConfig(), source_desc=path, write_report=False,
                          block=not per_item)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        n = src.records
        mcap = os.path.getsize(os.path.join(out, "run", "run.mcap"))
    return {"messages": n, "seconds": dt, "cpu_seconds": cpu, "verdict": res.summary["verdict"], "mcap_bytes": mcap,
            "counts": res.summary.get("counts"), "block_path": res.summary.get("block_path")}


def run_child(kind: str, path: str) -> dict:
    r = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", kind, path],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{kind} on {path} failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, nargs="+", default=[1.0, 24.0])
    ap.add_argument("--data-dir", default=os.path.join(HERE, "results"))
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--child", nargs=2, metavar=("KIND", "FILE"))
    ap.add_argument("--make-only", action="store_true")
    args = ap.parse_args()

    if args.child:
        kind, path = args.child
        out = child_pymavlink(path) if kind == "pymavlink" else child_station(path, per_item=kind == "per-item")
        out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        print(json.dumps(out))
        return

    os.makedirs(args.data_dir, exist_ok=True)
    logs = []
    for h in args.hours:
        path = os.path.join(args.data_dir, f"static_{h:g}h.tlog")
        if not os.path.exists(path):
            t0 = time.perf_counter()
            n = make_log(path, h)
            print(f"made {path}: {n:,} messages, {os.path.getsize(path) / 1e6:.0f} MB, "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
        logs.append((h, path))
    if args.make_only:
        return

    results = {}
    for h, path in logs:
        best = {}
        for _ in range(args.rounds):
            for kind in ("pymavlink", "per-item", "station"):
                r = run_child(kind, path)
                r["rate"] = r["messages"] / r["seconds"]
                r["cpu_rate"] = r["messages"] / r["cpu_seconds"]
                if kind not in best or r["rate"] > best[kind]["rate"]:
                    best[kind] = r
        results[h] = best

    print(f"gse analyze end to end vs pymavlink parse_buffer, static scenario; each in a fresh subprocess, "
          f"best of {args.rounds}")
    print("msg/s over wall clock, and (in brackets) over the process's CPU time")
    print(f"{'log':>6} {'messages':>10} {'pymavlink msg/s':>22} {'per-item msg/s':>22} {'gse analyze msg/s':>22} "
          f"{'RSS MiB':>8} {'vs pymavlink':>12} {'vs per-item':>11}")
    for h, best in results.items():
        p, q, s = best["pymavlink"], best["per-item"], best["station"]
        print(f"{h:>5g}h {s['messages']:>10,} {p['rate']:>11,.0f} ({p['cpu_rate']:>8,.0f}) "
              f"{q['rate']:>11,.0f} ({q['cpu_rate']:>8,.0f}) {s['rate']:>11,.0f} ({s['cpu_rate']:>8,.0f}) "
              f"{s['peak_rss_mib']:>8.0f} {s['rate'] / p['rate']:>12.3f} {s['rate'] / q['rate']:>11.2f}   "
              f"verdict {s['verdict']}, MCAP {s['mcap_bytes'] / 1e6:.0f} MB, block path {s['block_path']}")
    hs = sorted(results)
    if len(hs) >= 2:
        m0, m1 = results[hs[0]]["station"]["peak_rss_mib"], results[hs[-1]]["station"]["peak_rss_mib"]
        grow = m1 / m0 - 1.0
        print(f"peak memory {hs[-1]:g} h vs {hs[0]:g} h: {100 * grow:+.1f} % (target within 20 % → "
              f"{'met' if abs(grow) <= 0.2 else 'NOT met'})")
    worst = min(r["station"]["rate"] for r in results.values())
    print(f"throughput target issue 4: ≥ {TARGET_ISSUE4:,} msg/s → {'met' if worst >= TARGET_ISSUE4 else 'NOT met'}; "
          f"issue 7: ≥ {TARGET_ISSUE7:,} msg/s → {'met' if worst >= TARGET_ISSUE7 else 'NOT met'}")


if __name__ == "__main__":
    main()
