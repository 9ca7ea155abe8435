"""Decode throughput: our MAVLink file path vs pymavlink's own ``parse_buffer`` loop, side by side in one process.

Builds a tlog of ``--messages`` packets (default 1,000,000) in a temporary directory with the payload's mix
(10 Hz gyro, 1 Hz ACS attitude, 10 Hz estimate, 1 Hz status), then times, on the same packets:

- ``pymavlink``: ``MAVLink.parse_buffer`` of the generated dialect over the packet bytes (the tlog's time stamps
  stripped beforehand, untimed), 4 KiB at a time: the bare library loop, no statistics, no sample objects;
- ``ours (tlog)``: ``TlogSource`` over the file: reading, record framing, CRC, samples, validation, LinkStats;
- ``ours (stream)``: ``MavlinkDecoder.feed`` over the same packet bytes as pymavlink, 4 KiB at a time;
- ``bulk (tlog items)``: ``BulkTlogSource`` over the file: the same ``Received`` items and per-item stats as
  ``TlogSource``, decoded a block (256 KiB) at a time by the compiled scanner and per-message-type numpy payload decode;
- ``bulk (tlog samples)``: ``BulkTlogSource.sample_batches``: the same file decoded to samples (validated, stats
  counted), a block at a time, without ``Received`` items;
- ``bulk (stream)``: ``BulkMavlinkDecoder.feed`` over the packet bytes, 4 MiB at a time.

Every path must produce the same number of samples; the bulk tlog paths must end with ``TlogSource``'s stats.

Times are process CPU times (robust on a shared machine); each is run ``--rounds`` times, interleaved, and the
best round is reported.

Usage: ``python bench/decode_mavlink.py [--messages N] [--rounds R]``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from decoders import mavlink_dialect as dialect  # noqa: E402
from decoders.bulk_mavlink import BulkMavlinkDecoder, warm_up  # noqa: E402
from decoders.bulk_sources import BulkTlogSource  # noqa: E402
from decoders.mavlink import MavlinkDecoder, MavlinkEncoder  # noqa: E402
from decoders.mavlink_sources import TlogSource, TlogWriter  # noqa: E402
from decoders.samples import AcsAttitude, GyroSample, OnboardEstimate, PayloadStatus  # noqa: E402

SYS = 1
T0_US = 1_765_000_000_000_000
CHUNK = 4096
BULK_CHUNK = 4 << 20


def payload_stream(n: int):
    """``n`` samples in time order: per 100 ms a gyro sample and an estimate, per second an ACS attitude and a status."""
    k = 0
    tick = 0
    cov3 = (1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-4)
    cov6 = tuple(1e-4 if i in (0, 6, 11, 15, 18, 20) else 1e-8 for i in range(21))
    while True:
        t = 100_000 * tick
        a = 0.01 * tick
        q = (0.0, 0.0, math.sin(a / 2), math.cos(a / 2))
        batch = [GyroSample(SYS, t, tick, (0.1, -0.05, 0.02, 0.03), 0, 25.0),
                 OnboardEstimate(SYS, t + 50, q, (1e-4, -1e-4, 2e-4), cov6, 0x0F, 0x01)]
        if tick % 10 == 0:
            batch += [AcsAttitude(SYS, t + 20, t, q, cov3, tick // 10),
                      PayloadStatus(SYS, t + 30, 2, tick, tick // 10, 0, 0, 0.3)]
        for s in batch:
            yield s
            k += 1
            if k == n:
                return
        tick += 1


def build(path: str, n: int) -> bytes:
    """Write the tlog; returns the packets alone (what pymavlink's bare loop gets)."""
    enc = MavlinkEncoder(SYS, 191)
    packets = []
    with TlogWriter(path) as w:
        for s in payload_stream(n):
            p = enc.encode(s)
            t = T0_US + s.time_us
            w.write(p, t)
            packets.append(p)
    return b"".join(packets)


def bench_pymavlink(data: bytes) -> tuple[float, int]:
    mav = dialect.MAVLink(None)
    n = 0
    t0 = time.process_time()
    for i in range(0, len(data), CHUNK):
        msgs = mav.parse_buffer(data[i:i + CHUNK])
        if msgs:
            n += len(msgs)
    return time.process_time() - t0, n


def bench_tlog(path: str) -> tuple[float, int, object]:
    t0 = time.process_time()
    n = 0
    with TlogSource(path) as src:
        for item in src:
            n += len(item.samples)
    return time.process_time() - t0, n, src.stats


def bench_stream(data: bytes) -> tuple[float, int, object]:
    dec = MavlinkDecoder()
    n = 0
    t0 = time.process_time()
    for i in range(0, len(data), CHUNK):
        n += len(dec.feed(data[i:i + CHUNK], 0))
    n += len(dec.flush())
    return time.process_time() - t0, n, dec.stats


def bench_bulk_items(path: str) -> tuple[float, int, object]:
    t0 = time.process_time()
    n = 0
    with BulkTlogSource(path) as src:
        for item in src:
            n += len(item.samples)
    return time.process_time() - t0, n, src.stats


def bench_bulk_samples(path: str) -> tuple[float, int, object]:
    t0 = time.process_time()
    n = 0
    with BulkTlogSource(path) as src:
        for batch in src.sample_batches():
            n += len(batch)
    return time.process_time() - t0, n, src.stats


def bench_bulk_stream(data: bytes) -> tuple[float, int, object]:
    dec = BulkMavlinkDecoder()
    n = 0
    t0 = time.process_time()
    for i in range(0, len(data), BULK_CHUNK):
        n += len(dec.feed(data[i:i + BULK_CHUNK], 0))
    n += len(dec.flush())
    return time.process_time() - t0, n, dec.stats


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=1_000_000)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "bench.tlog")
        t0 = time.process_time()
        data = build(path, args.messages)
        print("built %s: %d messages, %.1f MB, in %.1f s" % (os.path.basename(path), args.messages,
                                                             os.path.getsize(path) / 1e6, time.process_time() - t0))
        warm_up()  # compile (or load) the bulk kernels before timing
        best = {"p": 0.0, "t": 0.0, "s": 0.0, "bi": 0.0, "bs": 0.0, "bst": 0.0}
        for _ in range(args.rounds):
            tp, np_ = bench_pymavlink(data)
            tt, nt, st_t = bench_tlog(path)
            ts, ns, st_s = bench_stream(data)
            tbi, nbi, st_bi = bench_bulk_items(path)
            tbs, nbs, st_bs = bench_bulk_samples(path)
            tbst, nbst, st_bst = bench_bulk_stream(data)
            assert np_ == nt == ns == nbi == nbs == nbst == args.messages, (np_, nt, ns, nbi, nbs, nbst)
            assert st_t.bytes_skipped == 0 and st_t.lost_packets == 0 and not st_t.rejected
            assert st_bi == st_t and st_bs == st_t and st_bst == st_s, "bulk stats differ from the reference's"
            rates = {"p": np_ / tp, "t": nt / tt, "s": ns / ts, "bi": nbi / tbi, "bs": nbs / tbs, "bst": nbst / tbst}
            for k, rate in rates.items():
                best[k] = max(best[k], rate)
            print("round: pymavlink %(p).0f, tlog %(t).0f, stream %(s).0f, bulk tlog items %(bi).0f, "
                  "bulk tlog samples %(bs).0f, bulk stream %(bst).0f msgs/s" % rates)
    rp = best["p"]
    print("%-48s %12s %8s %8s" % ("decoder (best of %d rounds, CPU time)" % args.rounds, "msgs/s", "ratio",
                                  "vs tlog"))
    for label, k in (("peer: pymavlink parse_buffer (bare loop)", "p"),
                     ("ours: TlogSource file path + stats", "t"),
                     ("ours: MavlinkDecoder.feed + stats", "s"),
                     ("ours: BulkTlogSource items + stats", "bi"),
                     ("ours: BulkTlogSource.sample_batches + stats", "bs"),
                     ("ours: BulkMavlinkDecoder.feed (4 MiB) + stats", "bst")):
        print("%-48s %12.0f %8.2f %8.2f" % (label, best[k], best[k] / rp, best[k] / best["t"]))
    print("stats (tlog): " + ", ".join("%s=%s" % kv for kv in st_t.as_dict().items() if kv[1]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
