"""What the live Foxglove stream (``--foxglove``, ``gse.reporting.foxglove_live``) costs a run, and the SDK's MCAP writer
against ours.

1. **Runs.** Each case is the ``gse`` command line in a subprocess, timed by its ``summary.json``
   (``wall_clock.elapsed_s``: from the station's start to its end, startup excluded) and by the gse process's CPU
   time (user + system, all its threads, startup included), in three modes, interleaved
   over ``--rounds`` rounds: ``off`` (no option), ``on`` (``--foxglove 127.0.0.1:PORT``, nobody connected) and
   ``client`` (the same with ``tests/foxglove_client/client.js`` — ``@foxglove/ws-protocol`` — subscribed to every
   channel, decoding every message). Cases: ``gse replay spin_40rpm --speed max`` (the simulated payload over UDP,
   about 8,500 messages in 2 s) and ``gse replay LOG.mcap`` of an ``--hours`` log (a file run through the block
   path as fast as it goes: the heaviest load a stream can see). Prints the median per mode and the client's
   message count against the recorded one.
2. **MCAP writers** (``--writers``), side by side in this process: the same messages (the run.mcap of the log,
   its topics, schemas, log times and JSON bytes) written by ``gse.recording.recorder.Recorder`` (per message, ``_write``:
   the per-item path; and per batch of 4,096, ``write_block``: the block path's entry) and by the SDK's
   ``foxglove.open_mcap`` + ``Channel.log`` (zstd, 1 MiB chunks, its defaults), each to a fresh file, best of
   ``--rounds``, after a warm-up on the first 20,000 (the compiled parts loaded).

Usage: ``python bench/foxglove_live.py [--hours 0.5] [--rounds 3]`` (needs node and npm for the client mode; the
client's dependencies are installed with ``npm ci`` into a temporary directory).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.join(HERE, "..")
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)


def free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def install_client(tmp: str) -> str | None:
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        return None
    d = os.path.join(tmp, "client")
    os.makedirs(d)
    for name in ("package.json", "package-lock.json", "client.js"):
        shutil.copy(os.path.join(ROOT, "tests", "foxglove_client", name), d)
    subprocess.run([npm, "ci", "--no-audit", "--no-fund", "--loglevel=error"], cwd=d, check=True)
    return d


def run_case(args: list[str], out: str, mode: str, client_dir: str | None) -> dict:
    cmd = [sys.executable, "-m", "gse.cli", *args, "--out", out, "--quiet", "--no-report"]
    port = free_port()
    if mode != "off":
        cmd += ["--foxglove", f"127.0.0.1:{port}"]
    gse = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    seen = None
    if mode == "client":
        c = subprocess.run(["node", os.path.join(client_dir, "client.js"), f"ws://127.0.0.1:{port}", "120", "600"],
                           capture_output=True, text=True, cwd=client_dir)
        seen = json.loads(c.stdout)
    err = gse.stderr.read()
    _, status, ru = os.wait4(gse.pid, 0)  # the station process's own CPU time (all its threads: the SDK's too)
    gse.returncode = os.waitstatus_to_exitcode(status)
    gse.stderr.close()
    if gse.returncode not in (0, 1):
        raise SystemExit(f"{' '.join(cmd)}: exit {gse.returncode}\n{err}")
    s = json.load(open(os.path.join(out, "summary.json")))
    rec = sum(s["recorded"].values())
    got = None if seen is None else sum(t["count"] for t in seen["topics"].values())
    return {"elapsed_s": s["wall_clock"]["elapsed_s"], "cpu_s": ru.ru_utime + ru.ru_stime, "recorded": rec,
            "client_received": got}


def bench_runs(cases: dict, rounds: int, tmp: str, client_dir: str | None) -> dict:
    modes = ["off", "on"] + (["client"] if client_dir else [])
    res = {name: {m: [] for m in modes} for name in cases}
    k = 0
    for r in range(rounds):
        for name, args in cases.items():
            for m in modes:
                k += 1
                res[name][m].append(run_case(args, os.path.join(tmp, f"run{k}"), m, client_dir))
    out = {}
    for name, by in res.items():
        off = statistics.median(x["elapsed_s"] for x in by["off"])
        out[name] = {}
        for m, xs in by.items():
            med = statistics.median(x["elapsed_s"] for x in xs)
            cpu = statistics.median(x["cpu_s"] for x in xs)
            rec = xs[0]["recorded"]
            out[name][m] = {"elapsed_s": round(med, 3), "vs_off": round(med / off - 1.0, 3), "cpu_s": round(cpu, 3),
                            "messages": rec, "msg_per_s": round(rec / med),
                            "client_received": [x["client_received"] for x in xs] if m == "client" else None,
                            "runs_s": [round(x["elapsed_s"], 3) for x in xs]}
            print(f"{name:>10} {m:>6}: {med:7.3f} s ({out[name][m]['vs_off']:+.1%}), gse CPU {cpu:.2f} s, {rec} messages, "
                  f"{rec / med:,.0f} msg/s" + (f", client received {out[name][m]['client_received']}"
                                               if m == "client" else ""), flush=True)
    return out


def bench_writers(mcap_path: str, rounds: int, tmp: str) -> dict:
    import numpy as np
    from mcap.reader import make_reader

    import foxglove
    from foxglove.mcap import MCAPWriteOptions
    from gse.recording.recorder import Recorder

    with open(mcap_path, "rb") as f:
        msgs = [(c.topic, m.log_time, m.publish_time, bytes(m.data)) for _, c, m in make_reader(f).iter_messages()]
    with open(mcap_path, "rb") as f:
        summ = make_reader(f).get_summary()
    topic_schema = {c.topic: summ.schemas[c.schema_id] for c in summ.channels.values()}
    n = len(msgs)

    def ours_per_message(path, msgs):
        with Recorder(path, transport="mavlink", chunk_interval_s=60.0, threaded=True) as rec:
            w = rec._write
            for t, lg, pub, d in msgs:
                w(t, lg, d, pub)

    def ours_blocks(path, msgs):
        n = len(msgs)
        with Recorder(path, transport="mavlink", chunk_interval_s=60.0, threaded=True) as rec:
            cids = np.array([rec.channel_id(t) for t, _, _, _ in msgs], np.uint16)
            log = np.array([m[1] for m in msgs], np.int64)
            pub = np.array([m[2] for m in msgs], np.int64)
            lens = np.array([len(m[3]) for m in msgs], np.int64)
            blob = np.frombuffer(b"".join(m[3] for m in msgs), np.uint8)
            off = np.concatenate([[0], np.cumsum(lens)])
            for a in range(0, n, 4096):
                b = min(n, a + 4096)
                rec.write_block(cids[a:b], log[a:b], pub[a:b], blob[off[a]:off[b]], lens[a:b])

    def sdk(path, msgs):
        ctx = foxglove.Context()
        with foxglove.open_mcap(path, context=ctx, writer_options=MCAPWriteOptions()):
            chans = {}
            for t, sc in topic_schema.items():
                chans[t] = foxglove.Channel(t, schema=foxglove.Schema(name=sc.name, encoding=sc.encoding,
                                                                      data=sc.data),
                                            message_encoding="json", context=ctx).base
            for t, lg, pub, d in msgs:
                chans[t].log(d, lg)

    out = {}
    for name, fn in (("gse Recorder._write (per message)", ours_per_message),
                     ("gse Recorder.write_block (4096/batch)", ours_blocks),
                     ("foxglove-sdk open_mcap + Channel.log", sdk)):
        fn(os.path.join(tmp, "warm.mcap"), msgs[:20000])  # compiled parts loaded, caches warm
        os.unlink(os.path.join(tmp, "warm.mcap"))
        best = None
        for r in range(rounds):
            path = os.path.join(tmp, f"w{abs(hash(name))}_{r}.mcap")
            t0 = time.perf_counter()
            fn(path, msgs)
            dt = time.perf_counter() - t0
            best = dt if best is None else min(best, dt)
            size = os.path.getsize(path)
            os.unlink(path)
        out[name] = {"s": round(best, 4), "msg_per_s": round(n / best), "us_per_msg": round(best / n * 1e6, 3),
                     "bytes": size}
        print(f"{name:>40}: {best:.3f} s, {n / best:,.0f} msg/s, {best / n * 1e6:.2f} us/msg, {size:,} bytes",
              flush=True)
    out["messages"] = n
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=0.5, help="length of the static log replayed (default 0.5 h)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--no-runs", action="store_true", help="only the writers' side by side")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()
    from analyze import make_log

    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        tlog = os.path.join(tmp, "static.tlog")
        make_log(tlog, args.hours)
        base = os.path.join(tmp, "base")
        subprocess.run([sys.executable, "-m", "gse.cli", "analyze", tlog, "--out", base, "--quiet", "--no-report"],
                       check=True)
        log = os.path.join(base, "run.mcap")
        if not args.no_runs:
            client_dir = install_client(tmp)
            if client_dir is None:
                print("node/npm not found: no client mode", flush=True)
            results["runs"] = bench_runs({"replay": ["replay", "spin_40rpm", "--speed", "max"],
                                          "log replay": ["replay", log]}, args.rounds, tmp, client_dir)
        results["writers"] = bench_writers(log, args.rounds, tmp)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
