"""Reading an MCAP log's raw channel back: mcap's bare reader, the reference ``iter_raw`` and the bulk reader
(``gse.recording.raw_reader``), side by side; then ``McapRawSource`` (raw units re-decoded, with LinkStats) on either.

Makes once, in ``--data-dir``, the MCAP of a long ``static`` run: ``gse analyze`` (``run_station``, report off) of
the ``static_<h>h.tlog`` that bench/analyze.py makes (reused if present, e.g. ``--data-dir /tmp/gsebench``). Every
loop then reads the same file in this process, interleaved, best of ``--rounds`` (process CPU time, GC on; items
not kept):

- ``peer``: ``mcap.reader.make_reader(f).iter_messages(topics=["/raw/mavlink"])`` + ``json.loads`` of each
  message (the bare library, no conversion to ``Received``);
- ``iter_raw``: ``gse.recording.logread.iter_raw`` (``Received`` items: StreamReader, a ``Message`` per record, json.loads);
- ``bulk``: ``gse.recording.raw_reader.iter_raw_bulk`` (the same items, checked equal here before timing);
- ``McapRawSource`` with ``bulk=False`` and ``bulk=True`` (the decoder's samples and statistics included).

Rates are raw units per CPU second. Usage: ``python bench/decode_mcap.py [--data-dir DIR] [--hours 1]
[--rounds 5]``.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import shutil
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)

TOPIC = "/raw/mavlink"


def make_mcap(data_dir: str, hours: float) -> str:
    """``static_<h>h.mcap`` in ``data_dir``: the station's recording of the bench's ``static`` tlog."""
    from analyze import make_log

    from decoders.links import open_source
    from gse.station.config import StationConfig
    from gse.cli.run import run_station

    path = os.path.join(data_dir, f"static_{hours:g}h.mcap")
    if os.path.exists(path):
        return path
    tlog = os.path.join(data_dir, f"static_{hours:g}h.tlog")
    if not os.path.exists(tlog):
        t0 = time.perf_counter()
        n = make_log(tlog, hours)
        print(f"made {tlog}: {n:,} messages, {time.perf_counter() - t0:.0f} s", flush=True)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=data_dir) as d:
        cfg = StationConfig()
        res = run_station(open_source(tlog, limits=cfg.limits()), os.path.join(d, "run"), cfg, source_desc=tlog,
                          write_report=False)
        shutil.move(res.paths["mcap"], path + ".part")
    os.replace(path + ".part", path)
    print(f"made {path}: {os.path.getsize(path) / 2**20:.0f} MiB, {time.perf_counter() - t0:.0f} s", flush=True)
    return path


def peer(path: str) -> int:
    """The bare library: mcap's reader over the raw topic and ``json.loads`` of each message."""
    from mcap.reader import make_reader

    n = 0
    loads = json.loads
    with open(path, "rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=[TOPIC]):
            loads(m.data)
            n += 1
    return n


def reference(path: str) -> int:
    from gse.recording.logread import iter_raw

    n = 0
    for _ in iter_raw(path):
        n += 1
    return n


def bulk(path: str) -> int:
    from gse.recording.raw_reader import iter_raw_bulk

    n = 0
    for _ in iter_raw_bulk(path):
        n += 1
    return n


def source(is_bulk: bool):
    def run(path: str) -> int:
        from gse.recording.mcap_source import McapRawSource

        src = McapRawSource(path, bulk=is_bulk)
        n = 0
        read = src.read
        while read() is not None:
            n += 1
        return n

    return run


def best(loops: dict, path: str, rounds: int) -> dict:
    """Best CPU seconds of each loop over ``rounds`` interleaved rounds, and the items it counted."""
    out = {k: (float("inf"), 0) for k in loops}
    for _ in range(rounds):
        for name, fn in loops.items():
            gc.collect()
            c0 = time.process_time()
            n = fn(path)
            dt = time.process_time() - c0
            if dt < out[name][0]:
                out[name] = (dt, n)
    return out


def check(path: str) -> int:
    """The bulk reader's items and attributes equal the reference's (and the sources' stats); raw units."""
    from gse.recording.logread import iter_raw
    from gse.recording.mcap_source import McapRawSource
    from gse.recording.raw_reader import iter_raw_bulk

    a, b = iter_raw(path), iter_raw_bulk(path)
    n = 0
    for x, y in zip(a, b, strict=True):
        assert x == y
        n += 1
    assert (a.truncated, a.error, a.chunks, a.skipped) == (b.truncated, b.error, b.chunks, b.skipped)
    sa, sb = McapRawSource(path, bulk=False), McapRawSource(path)
    items_a, items_b = list(sa), list(sb)
    assert repr(items_a) == repr(items_b) and sa.stats.as_dict() == sb.stats.as_dict()
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-dir", default=os.path.join(HERE, "results"))
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    os.makedirs(args.data_dir, exist_ok=True)
    path = make_mcap(args.data_dir, args.hours)

    from gse.recording.raw_reader import warm_up

    warm_up()
    n = check(path)
    print(f"{path}: {os.path.getsize(path) / 2**20:.1f} MiB, {n:,} raw units ({TOPIC}); items equal, checked")
    loops = {"peer": peer, "iter_raw": reference, "bulk": bulk,
             "McapRawSource(bulk=False)": source(False), "McapRawSource": source(True)}
    res = best(loops, path, args.rounds)
    for name, (dt, k) in res.items():
        assert k in (n, n + 1), (name, k, n)  # a source may end with one item of flushed samples
    rate = {k: n / dt for k, (dt, _) in res.items()}
    print(f"CPU time, best of {args.rounds} rounds, GC on, items not kept")
    print(f"{'':40s}{'units/s':>12s}{'µs/unit':>10s}")
    labels = {"peer": "peer: mcap iter_messages + json.loads", "iter_raw": "gse.recording.logread.iter_raw (reference)",
              "bulk": "gse.recording.raw_reader.iter_raw_bulk (ours)",
              "McapRawSource(bulk=False)": "McapRawSource, reference reader",
              "McapRawSource": "McapRawSource, bulk reader"}
    for k, label in labels.items():
        print(f"{label:40s}{rate[k]:12,.0f}{1e6 / rate[k]:10.2f}")
    print(f"{'ratio ours / peer':40s}{rate['bulk'] / rate['peer']:12.2f}")
    print(f"{'ratio ours / iter_raw':40s}{rate['bulk'] / rate['iter_raw']:12.2f}")
    src_ratio = rate["McapRawSource"] / rate["McapRawSource(bulk=False)"]
    print(f"{'ratio McapRawSource bulk / reference':40s}{src_ratio:12.2f}")


if __name__ == "__main__":
    main()
