"""A raw UDP sender of pre-encoded packets for the load tests (a separate process, so that it does not share the
station's interpreter lock). Not a test module.

    python3 load_sender.py PACKETS HOST PORT RATE [TAIL [HEAD]]

PACKETS: a file of ``[u16 little-endian length][packet]`` records. RATE: packets per second (0 = as fast as the
socket takes them). The last TAIL packets (default 0) are sent after a 2 s pause at 100 packets/s, so that a
station that fell behind has drained its socket buffer and the end of the stream arrives (losses then show up
as sequence gaps, never as a silent tail); likewise the first HEAD packets go at 100 packets/s before the rest. Prints ``{"sent": N, "seconds": T, "rate": N/T}`` (main part).
"""

from __future__ import annotations

import json
import socket
import sys
import time


def read_packets(path: str) -> list[bytes]:
    data = open(path, "rb").read()
    out, i = [], 0
    while i + 2 <= len(data):
        n = int.from_bytes(data[i:i + 2], "little")
        out.append(data[i + 2:i + 2 + n])
        i += 2 + n
    return out


def main() -> int:
    path, host, port, rate = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
    tail = int(sys.argv[5]) if len(sys.argv) > 5 else 0
    head = int(sys.argv[6]) if len(sys.argv) > 6 else 0
    packets = read_packets(path)
    head_part, packets = packets[:head], packets[head:]
    main_part, tail_part = (packets[:-tail], packets[-tail:]) if tail else (packets, [])
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    addr = (host, port)
    for p in head_part:
        tx.sendto(p, addr)
        time.sleep(0.01)
    sent = 0
    t0 = time.perf_counter()
    if rate <= 0:
        for p in main_part:
            tx.sendto(p, addr)
            sent += 1
    else:
        period = 1.0 / rate
        n = len(main_part)
        while sent < n:
            due = int((time.perf_counter() - t0) / period) + 1
            while sent < min(due, n):
                tx.sendto(main_part[sent], addr)
                sent += 1
            if sent < n:
                time.sleep(max(0.0, min(0.001, t0 + sent * period - time.perf_counter())))
    t_main = time.perf_counter() - t0
    if tail_part:
        time.sleep(2.0)
        for p in tail_part:
            tx.sendto(p, addr)
            sent += 1
            time.sleep(0.01)
    tx.close()
    sent += len(head_part)
    print(json.dumps({"sent": sent, "main": len(main_part), "seconds": t_main, "rate": len(main_part) / t_main}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
