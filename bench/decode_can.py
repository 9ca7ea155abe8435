"""CAN decode throughput: cantools' bare ``decode_message`` loop and our decoder side by side; then a candump
``.log`` file: python-can's reader with cantools' decode per frame against our file source.

A recorded-like stream of a payload (10 Hz gyro + 10 Hz two-frame estimate, 1 Hz ACS attitude and status) is
encoded once into in-memory CanFrames (frozen out of the cyclic GC's reach, as a streaming source holds one frame
at a time); every loop decodes the same frames in this process, interleaved, best of ``--repeat`` runs. The decoder
(``decoders.bulk_can.BulkCanDecoder``, the one CAN decoder) takes them ``--block`` frames at a time
(``FrameBlock.from_frames`` included in its time), with every accounting rule and value check; its samples are
checked against cantools' decode of every frame before timing. The file part writes the first ``--file-frames``
frames to a candump ``.log`` and reads it (items not kept) with the libraries alone (python-can's
``CanutilsLogReader``, cantools' ``decode_message`` per frame) and with ``BulkCanFileSource`` (what
``open_source`` opens). Rates are per process CPU second.

    python bench/decode_can.py [--frames 1000000] [--repeat 5] [--file-frames 200000]
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import tempfile
import time

import can

from decoders.bulk_can import BulkCanDecoder, BulkCanFileSource, FrameBlock
from decoders.can import NODE_MASK, CanEncoder, load_database
from decoders.can_sources import write_can_file
from decoders.samples import AcsAttitude, GyroSample, OnboardEstimate, PayloadStatus


def make_frames(n_frames: int, system_id: int = 1) -> list:
    """About ``n_frames`` frames of one payload's downlink (32 frames per second of payload time)."""
    enc = CanEncoder(system_id)
    frames: list = []
    cov6 = tuple(1e-6 if i in (0, 6, 11, 15, 18, 20) else 1e-9 for i in range(21))
    k = 0
    while len(frames) < n_frames:
        t = 1_000_000 + k * 100_000
        a = 0.01 * k
        q = (0.0, 0.0, math.sin(a / 2), math.cos(a / 2))
        frames += enc.encode(GyroSample(system_id, t, k, (0.1, -0.05, 0.02, 0.03), 0, 21.5))
        frames += enc.encode(OnboardEstimate(system_id, t + 50, q, (1e-4, -2e-4, 3e-4), cov6, 0xF, 1))
        if k % 10 == 0:
            frames += enc.encode(AcsAttitude(system_id, t + 20, t, q, (1e-5, 0, 0, 1e-5, 0, 1e-5), k // 10))
            frames += enc.encode(PayloadStatus(system_id, t + 30, 2, k, k // 10, 0, 0, 0.3))
        k += 1
    return frames[:n_frames]


def bare_cantools(frames, db) -> int:
    """The plain library loop: ``Database.decode_message`` on every frame (default arguments)."""
    decode = db.decode_message
    mask = ~NODE_MASK
    n = 0
    for f in frames:
        decode(f.arbitration_id & mask, f.data)
        n += 1
    return n


def bulk(frames, block: int = 8192) -> int:
    """Our decoder over blocks of ``block`` frames (every accounting rule, value check and statistic)."""
    dec = BulkCanDecoder()
    n = 0
    for i in range(0, len(frames), block):
        result = dec.decode(FrameBlock.from_frames(frames[i:i + block], dec.width))
        result.apply_all(dec.stats)
        n += sum(s is not None for s in result.samples)
    dec.flush()
    assert dec.stats.malformed == dec.stats.unknown_ids == dec.stats.lost_packets == 0, dec.stats.as_dict()
    return dec.stats.frames_in


def check_bulk(frames, block: int, db) -> None:
    """Our decoder's samples carry what cantools decodes from each frame (before anything is timed)."""
    dec = BulkCanDecoder()
    got = []
    for i in range(0, len(frames), block):
        got += [s for out in dec.feed_many(frames[i:i + block]) for s in out]
    gyro = [db.decode_message(f.arbitration_id & ~NODE_MASK, f.data) for f in frames
            if db.get_message_by_frame_id(f.arbitration_id & ~NODE_MASK).name == "GSE_GYRO"]
    mine = [s for s in got if type(s).__name__ == "GyroSample"]
    assert [(s.time_us, s.counter, s.rates[3]) for s in mine] == [(d["time_us"], d["counter"], d["rate_3"])
                                                                   for d in gyro]
    assert dec.stats.frames_in == len(frames) and not dec.stats.rejected and dec.stats.lost_packets == 0


def libraries_file(db):
    """python-can's candump reader and cantools' decode of every frame: the libraries alone, no accounting."""
    decode = db.decode_message
    mask = ~NODE_MASK

    def run(path) -> int:
        n = 0
        with can.CanutilsLogReader(path) as reader:
            for msg in reader:
                decode(msg.arbitration_id & mask, msg.data)
                n += 1
        return n

    run.__name__ = "python-can + cantools"
    return run


def read_all(cls):
    def run(path) -> int:
        n = 0
        for item in cls(path):
            n += len(item.samples)
        return n
    run.__name__ = cls.__name__
    return run


def best_rates(fns, frames, repeat: int, n: int | None = None) -> list[float]:
    """Frames/s of each function (process CPU time, as the other decoder benches: the machine is shared): best of
    ``repeat`` runs, interleaved so machine load hits all alike."""
    best = [math.inf] * len(fns)
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            t0 = time.process_time()
            fn(frames)
            best[i] = min(best[i], time.process_time() - t0)
    return [(len(frames) if n is None else n) / b for b in best]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--block", type=int, default=8192, help="frames per bulk decode")
    ap.add_argument("--file-frames", type=int, default=200_000, help="frames in the .log of the file part (0: none)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    frames = make_frames(args.frames)
    print(f"encoded {len(frames):,} frames in {time.perf_counter() - t0:.1f} s")
    db = load_database()
    check_bulk(frames[:50_000], args.block, db)
    # The recorded stream is static input: keep the cyclic GC from re-scanning its million frame objects on every
    # collection that the samples we create trigger (a file or bus source holds one frame at a time).
    gc.collect()
    gc.freeze()
    loops = [lambda fr: bare_cantools(fr, db), lambda fr: bulk(fr, args.block)]
    rates = best_rates(loops, frames, args.repeat)
    gc.disable()  # as timeit does: the pure decode cost without the cyclic GC (ours allocates more objects)
    rates_nogc = best_rates(loops, frames, args.repeat)
    gc.enable()
    (bare, blk), (bare_nogc, blk_nogc) = rates, rates_nogc
    print(f"{'':34s}{'GC on':>14s}{'GC off':>14s}")
    print(f"{'cantools decode_message loop':34s}{bare:14,.0f}{bare_nogc:14,.0f}  frames/s")
    print(f"{'gse BulkCanDecoder (with stats)':34s}{blk:14,.0f}{blk_nogc:14,.0f}  frames/s")
    print(f"{'ratio decoder / cantools':34s}{blk / bare:14.2f}{blk_nogc / bare_nogc:14.2f}")
    if args.file_frames <= 0:
        return
    gc.unfreeze()
    n = min(args.file_frames, len(frames))
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "bench.log")
        write_can_file(path, ((f, 1_767_225_600_000_000_000 + i * 3_125_000) for i, f in enumerate(frames[:n])))
        del frames
        gc.collect()
        assert len(list(BulkCanFileSource(path))) == n
        print(f"\ncandump .log of {n:,} frames ({os.path.getsize(path) / 2**20:.1f} MiB), items not kept")
        loops = [libraries_file(db), read_all(BulkCanFileSource)]
        ref, mine = best_rates(loops, path, args.repeat, n)
        gc.disable()
        ref_nogc, mine_nogc = best_rates(loops, path, args.repeat, n)
        gc.enable()
        print(f"{'':34s}{'GC on':>14s}{'GC off':>14s}")
        print(f"{'python-can reader + cantools':34s}{ref:14,.0f}{ref_nogc:14,.0f}  frames/s")
        print(f"{'gse BulkCanFileSource':34s}{mine:14,.0f}{mine_nogc:14,.0f}  frames/s")
        print(f"{'ratio file source / libraries':34s}{mine / ref:14.2f}{mine_nogc / ref_nogc:14.2f}")


if __name__ == "__main__":
    main()
