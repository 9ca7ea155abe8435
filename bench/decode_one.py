"""Per-call cost of the MAVLink decoders: one datagram (one packet) per ``feed``, the per-item path's unit.

Times ``MavlinkDecoder.feed`` and ``BulkMavlinkDecoder.feed`` (and pymavlink's ``parse_buffer``, the peer) on the
payload mix of ``bench/decode_mavlink.py``, one packet per call, ``--calls`` calls, CPU time, best of ``--rounds``
interleaved rounds; µs per call. A report, not an assertion.

Usage: ``python bench/decode_one.py [--calls 20000] [--rounds 5]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)

from decode_mavlink import payload_stream  # noqa: E402
from decoders import mavlink_dialect as dialect  # noqa: E402
from decoders.bulk_mavlink import BulkMavlinkDecoder, warm_up  # noqa: E402
from decoders.mavlink import MavlinkDecoder, MavlinkEncoder  # noqa: E402


def per_call(make, packets) -> float:
    dec = make()
    feed = dec.feed
    t0 = time.process_time()
    for p in packets:
        feed(p)
    return (time.process_time() - t0) / len(packets) * 1e6


def pymavlink(packets) -> float:
    mav = dialect.MAVLink(None)
    parse = mav.parse_buffer
    t0 = time.process_time()
    for p in packets:
        parse(p)
    return (time.process_time() - t0) / len(packets) * 1e6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=20000)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args(argv)
    enc = MavlinkEncoder(1, 191)
    packets = [enc.encode(s) for s in payload_stream(args.calls)]
    warm_up()
    for p in packets[:50]:
        MavlinkDecoder().feed(p)
    best = {"pymavlink parse_buffer": 1e9, "MavlinkDecoder.feed": 1e9, "BulkMavlinkDecoder.feed": 1e9}
    for _ in range(args.rounds):
        best["pymavlink parse_buffer"] = min(best["pymavlink parse_buffer"], pymavlink(packets))
        best["MavlinkDecoder.feed"] = min(best["MavlinkDecoder.feed"], per_call(MavlinkDecoder, packets))
        best["BulkMavlinkDecoder.feed"] = min(best["BulkMavlinkDecoder.feed"], per_call(BulkMavlinkDecoder, packets))
    peer = best["pymavlink parse_buffer"]
    print("%-28s %10s %8s" % ("one packet per call", "µs/call", "vs peer"))
    for k, v in best.items():
        print("%-28s %10.2f %8.2f" % (k, v, v / peer))
    return 0


if __name__ == "__main__":
    sys.exit(main())
