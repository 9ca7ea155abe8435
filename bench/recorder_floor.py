"""What recording alone costs per input message, whatever computes the messages (issue 7's analysis).

Runs the station with its recorder on the 1-hour ``static`` tlog of ``bench/analyze.py`` (made if missing), keeps
every chunk the recorder closes (its uncompressed records) and every message's data, and then times, side by side
in this process, the work no faster station could skip while writing the same MCAP content:

- ``zstd``: compressing the chunks again at the recorder's level (``gse.recording.chunk_builder.ZSTD_LEVEL``) and, as the
  peer, at zstd's default level 3 with a new compressor per chunk (what ``mcap.writer.Writer`` does);
- ``json numbers``: formatting every number of every JSON message in bulk — the messages' numbers parsed out,
  put in one float64 array and written by ``orjson`` in one call, the fastest shortest-round-trip formatter we
  have (~33 ns per number) — a lower bound on any JSON encoder's share;
- ``chunk packing``: ``gse.recording.chunk_builder.pack_messages`` + ``pack_index`` over the same messages.

Prints µs per input message for each, the whole station's µs per input message (from the same run), and the
throughput ceiling the recording floor alone implies. Usage: ``python bench/recorder_floor.py [--data-dir DIR]``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402

_NUMBER = re.compile(rb"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-dir", default=os.path.join(HERE, "results"))
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()

    import orjson
    import zstandard

    from analyze import make_log
    from decoders.mavlink_sources import TlogSource
    from gse.recording import chunk_builder as cb
    from gse.station.config import StationConfig
    from gse.station.pipeline import Station
    from gse.recording.recorder import Recorder
    from gse.estimation import kernel

    os.makedirs(args.data_dir, exist_ok=True)
    path = os.path.join(args.data_dir, "static_1h.tlog")
    if not os.path.exists(path):
        make_log(path, 1.0)

    chunks: list[bytes] = []
    datas: list[bytes] = []
    orig_end = cb.BatchChunkBuilder.end

    def keep_end(self):
        datas.extend(m[4] for m in self.queue)
        data = orig_end(self)
        chunks.append(data)
        return data

    kernel.warm_up()
    cb.BatchChunkBuilder.end = keep_end
    with tempfile.TemporaryDirectory() as tmp:
        src = TlogSource(path)
        rec = Recorder(os.path.join(tmp, "run.mcap"), transport="mavlink")
        st = Station(StationConfig(), recorder=rec, link_stats=src.stats)
        t0 = time.process_time()
        for item in src:
            st.process(item)
        st.finish()
        rec.close()
        station_s = time.process_time() - t0
    cb.BatchChunkBuilder.end = orig_end
    n_in = src.records
    raw = sum(map(len, chunks))
    numbers = []
    for d in datas:
        if d.startswith(b'{"rx_time_ns"'):  # the raw channel: one integer, the rest is base64 text
            numbers.append(float(json.loads(d)["rx_time_ns"]))
            continue
        numbers.extend(float(x) for x in _NUMBER.findall(re.sub(rb'"[^"]*"', b'""', d)))
    nums = np.array(numbers)

    def best(f):
        out = []
        for _ in range(args.rounds):
            t = time.perf_counter()
            f()
            out.append(time.perf_counter() - t)
        return min(out)

    level = cb.ZSTD_LEVEL
    zc = zstandard.ZstdCompressor(level=level)
    t_ours = best(lambda: [zc.compress(c) for c in chunks])
    t_peer = best(lambda: [zstandard.compress(c) for c in chunks])
    ratio_ours = raw / sum(len(zc.compress(c)) for c in chunks)
    ratio_peer = raw / sum(len(zstandard.compress(c)) for c in chunks)
    t_json = best(lambda: orjson.dumps(nums, option=orjson.OPT_SERIALIZE_NUMPY))

    lens = np.fromiter(map(len, datas), dtype=np.int64, count=len(datas))
    blob = np.frombuffer(b"".join(datas), dtype=np.uint8)
    cid = (np.arange(len(datas)) % 13 + 1).astype(np.uint16)
    seq = np.arange(len(datas), dtype=np.uint32)
    tt = np.arange(len(datas), dtype=np.uint64)

    def pack():
        recs, offs = cb.pack_messages(cid, seq, tt, tt, lens, blob, 0)
        cb.pack_index(cid, tt, offs)

    pack()
    t_pack = best(pack)

    us = 1e6 / n_in
    floor = (t_ours + t_json + t_pack) * us
    print(f"1-h static log: {n_in:,} input messages, {len(datas):,} MCAP messages ({len(datas) / n_in:.2f} per input), "
          f"{len(chunks):,} chunks, {raw / n_in:,.0f} bytes of records per input, {len(nums) / n_in:.1f} numbers per input")
    print(f"{'':34s} {'µs per input':>12s}")
    print(f"{'zstd, mcap default (level 3, new)':34s} {t_peer * us:12.2f}   ratio {ratio_peer:.2f}   (peer)")
    print(f"{f'zstd, ours (level {level}, reused)':34s} {t_ours * us:12.2f}   ratio {ratio_ours:.2f}   "
          f"({t_peer / t_ours:.2f}x faster)")
    print(f"{'json numbers (orjson, in bulk)':34s} {t_json * us:12.2f}   ({t_json / len(nums) * 1e9:.0f} ns per number)")
    print(f"{'chunk packing (compiled)':34s} {t_pack * us:12.2f}")
    print(f"{'recording floor (sum)':34s} {floor:12.2f}   → at most {1e6 / floor:,.0f} input msg/s on one core")
    print(f"{'whole station now (CPU)':34s} {station_s * us:12.2f}   → {n_in / station_s:,.0f} msg/s "
          f"(floor is {100 * floor / (station_s * us):.0f} % of it)")


if __name__ == "__main__":
    main()
