"""CAN decode throughput: cantools' bare ``decode_message`` loop against our CanDecoder, side by side.

A recorded-like stream of a payload (10 Hz gyro + 10 Hz two-frame estimate, 1 Hz ACS attitude and status) is
encoded once into in-memory CanFrames (frozen out of the cyclic GC's reach, as a streaming source holds one frame
at a time); both loops decode the same frames in this process, interleaved, best of ``--repeat`` runs.

    python bench/decode_can.py [--frames 1000000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import gc
import math
import time

from decoders.can import NODE_MASK, CanDecoder, CanEncoder, load_database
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


def ours(frames) -> int:
    """Our path: CanDecoder (lookup cache, reassembly, sequence gaps, validation, statistics)."""
    dec = CanDecoder()
    feed = dec.feed
    n = 0
    for f in frames:
        n += len(feed(f, 0))
    dec.flush()
    assert dec.stats.malformed == dec.stats.unknown_ids == dec.stats.lost_packets == 0, dec.stats.as_dict()
    return dec.stats.frames_in


def best_rates(fns, frames, repeat: int) -> list[float]:
    """Frames/s of each function: best of ``repeat`` runs, interleaved so machine load hits both alike."""
    best = [math.inf] * len(fns)
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn(frames)
            best[i] = min(best[i], time.perf_counter() - t0)
    return [len(frames) / b for b in best]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    frames = make_frames(args.frames)
    print(f"encoded {len(frames):,} frames in {time.perf_counter() - t0:.1f} s")
    # The recorded stream is static input: keep the cyclic GC from re-scanning its million frame objects on every
    # collection that the samples we create trigger (a file or bus source holds one frame at a time).
    gc.collect()
    gc.freeze()
    db = load_database()
    loops = [lambda fr: bare_cantools(fr, db), ours]
    bare, mine = best_rates(loops, frames, args.repeat)
    gc.disable()  # as timeit does: the pure decode cost without the cyclic GC (ours allocates more objects)
    bare_nogc, mine_nogc = best_rates(loops, frames, args.repeat)
    gc.enable()
    print(f"{'':30s}{'GC on':>14s}{'GC off':>14s}")
    print(f"{'cantools decode_message loop':30s}{bare:14,.0f}{bare_nogc:14,.0f}  frames/s")
    print(f"{'gse CanDecoder (with stats)':30s}{mine:14,.0f}{mine_nogc:14,.0f}  frames/s")
    print(f"{'ratio ours / bare':30s}{mine / bare:14.2f}{mine_nogc / bare_nogc:14.2f}")

if __name__ == "__main__":
    main()
