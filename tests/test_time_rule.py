"""The validator's time line, one rule (``decoders.validate.time_step``) with three callers: ``Validator.check`` (per
sample, the MAVLink path), the CAN decoder's compiled pass (``bulk_can._time_pass``, blocks of frames) and the
block station's kernel (``gse.station.block_station.run_kernel``, which takes a sample only when it becomes the newest of
its stream and hands every other one to ``Station.process``).

Each caller is checked against an oracle written here from the documented rule (``decoders.validate``'s
docstring, docs/architecture.md "Ordering, gaps and stated rules"), on an adversarial time sequence: repeats of the
newest time, times behind it at and just beyond the reorder window, steps ahead at and just beyond the jump limit,
far jumps both ways, and new time lines (a reboot) that hold for ``clock_reset_after`` samples, are broken by a
sample on the old line, or repeat a time (equal times do not agree as a new line).
"""

from __future__ import annotations

import dataclasses
import random
import time

import pytest

from decoders.bulk_can import BulkCanDecoder, FrameBlock
from decoders.bulk_sources import BulkTlogSource
from decoders.can import CanEncoder
from decoders.mavlink import MavlinkEncoder
from decoders.mavlink_sources import TlogWriter
from decoders.samples import GyroSample, PayloadStatus
from decoders.validate import Limits, Validator
from gse.station.config import StationConfig, StationSettings
from gse.cli.run import run_station
from replay.payload import simulate
from replay.recordings import EPOCH_US, PAYLOAD_COMPONENT
from replay.scenario import load_scenario


def oracle(times, jump_us, window_us, reset_after):
    """The documented rule, per stream: a time more than the window behind the newest accepted one is refused
    ``time_backwards``, one more than the jump limit ahead ``time_jump``; a time at or up to the window behind the
    newest passes without moving it; after ``reset_after`` consecutive refused samples each a step ahead (within
    the jump limit) of the one before, the last of them becomes the newest (a clock reset; it is still refused).
    Returns the verdicts (None: accepted), the clock resets, and the newest time after each sample."""
    newest = None
    line: list[int] = []  # the consecutive refused samples that agree with each other
    verdicts, newest_after, resets = [], [], 0
    for t in times:
        if newest is None or newest < t <= newest + jump_us:
            newest, line = t, []
            verdicts.append(None)
        elif newest - window_us <= t <= newest:
            line = []
            verdicts.append(None)
        else:
            verdicts.append("time_backwards" if t < newest else "time_jump")
            line = line + [t] if line and line[-1] < t <= line[-1] + jump_us else [t]
            if len(line) >= reset_after:
                newest, line = t, []
                resets += 1
        newest_after.append(newest)
    return verdicts, resets, newest_after


def adversarial(rng, n, jump_us, window_us, reset_after, start, now=None):
    """``n`` payload times (>= 0) for one stream. ``now(i)``: where the stream's clock would be at sample ``i`` (the
    normal step); by default a small step ahead of the newest."""
    times: list[int] = []
    newest = None
    run: list[int] = []  # a new time line being built: its next times
    for i in range(n):
        if run:
            t = run.pop(0)
        else:
            normal = now(i) if now is not None else None
            if newest is None:
                t = start if normal is None else normal
            else:
                if normal is None or normal <= newest:
                    normal = newest + rng.randint(1, max(1, jump_us // 4))
                k = rng.random()
                far_back = max(0, newest - rng.choice((50 * jump_us, 3 * jump_us, window_us + 1 + jump_us)))
                if k < 0.35:
                    t = normal
                elif k < 0.42:
                    t = newest  # a repeat of the newest time
                elif k < 0.47:
                    t = newest - window_us  # at the window's edge
                elif k < 0.52:
                    t = newest - window_us - 1  # just beyond it
                elif k < 0.57:
                    t = newest - rng.randint(0, window_us)
                elif k < 0.62:
                    t = newest + jump_us  # at the jump limit
                elif k < 0.67:
                    t = newest + jump_us + 1  # just beyond it
                elif k < 0.72:
                    t = newest + rng.choice((3, 50)) * jump_us  # far ahead
                elif k < 0.77:
                    t = far_back
                else:  # a new time line: a reboot (far back) or a jump ahead, then steps that agree
                    t = far_back if rng.random() < 0.6 else newest + rng.choice((2, 40)) * jump_us
                    length = rng.choice((reset_after - 1, reset_after, reset_after, reset_after + 2))
                    cur = t
                    for _ in range(length - 1):
                        r = rng.random()
                        if r < 0.1:
                            nxt = cur  # an equal time: no step, the line starts again
                        elif r < 0.15:
                            nxt = cur + jump_us + 1  # too far ahead for the line
                        elif r < 0.2:
                            nxt = newest + 1  # back on the old line
                        else:
                            nxt = cur + rng.randint(1, jump_us)
                        run.append(max(0, nxt))
                        cur = nxt
        t = max(0, t)
        times.append(t)
        newest = oracle(times, jump_us, window_us, reset_after)[2][-1]  # the rule's newest, for the next step
    return times


JUMP_US, WINDOW_US, RESET_AFTER = 10_000, 2_000, 3
LIMITS = Limits(max_time_jump_s=JUMP_US / 1e6, reorder_window_s=WINDOW_US / 1e6, clock_reset_after=RESET_AFTER)


def _streams(seed, n=700):
    rng = random.Random(seed)
    return {sid: adversarial(rng, n, JUMP_US, WINDOW_US, RESET_AFTER, start=10**12 + 7 * sid) for sid in (3, 9)}


def _interleaved(rng, streams):
    """(system id, time) in an interleaving of the streams that keeps each stream's order."""
    left = {sid: list(ts) for sid, ts in streams.items()}
    out = []
    while any(left.values()):
        sid = rng.choice([s for s, ts in left.items() if ts])
        out.append((sid, left[sid].pop(0)))
    return out


def _gyro(sid, t, counter):
    return GyroSample(sid, t, counter, (0.01, -0.02, 0.003, 0.0), 0, 21.5)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_sequence_is_adversarial(seed):
    """Every branch of the rule is taken (so the comparisons below can fail)."""
    for times in _streams(seed).values():
        verdicts, resets, newest = oracle(times, JUMP_US, WINDOW_US, RESET_AFTER)
        assert {"time_backwards", "time_jump", None} <= set(verdicts)
        assert resets >= 3
        behind = [i for i in range(1, len(times)) if verdicts[i] is None and times[i] <= newest[i - 1]]
        assert any(times[i] == newest[i - 1] for i in behind)  # a repeat of the newest passes
        assert any(times[i] == newest[i - 1] - WINDOW_US for i in behind)  # the window's edge passes
        assert any(v == "time_backwards" and times[i] == newest[i - 1] - WINDOW_US - 1
                   for i, v in enumerate(verdicts) if i)
        assert any(v is None and times[i] == newest[i - 1] + JUMP_US for i, v in enumerate(verdicts) if i)
        assert any(v == "time_jump" and times[i] == newest[i - 1] + JUMP_US + 1 for i, v in enumerate(verdicts) if i)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_validator_check_follows_the_rule(seed):
    streams = _streams(seed)
    v = Validator(LIMITS)
    got = {sid: [] for sid in streams}
    for k, (sid, t) in enumerate(_interleaved(random.Random(seed), streams)):
        got[sid].append(v.check(_gyro(sid, t, k)))
    resets = 0
    for sid, times in streams.items():
        want, r, _ = oracle(times, JUMP_US, WINDOW_US, RESET_AFTER)
        assert got[sid] == want
        resets += r
    assert v.clock_resets == resets


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_can_decoder_follows_the_rule(seed):
    """The compiled pass, in blocks of 1 to 60 frames (the time line carried from block to block)."""
    rng = random.Random(seed)
    streams = _streams(seed)
    items = _interleaved(rng, streams)
    enc = {sid: CanEncoder(sid) for sid in streams}
    frames = [f for k, (sid, t) in enumerate(items) for f in enc[sid].encode(_gyro(sid, t, k % 256))]
    assert len(frames) == len(items)
    dec = BulkCanDecoder(LIMITS)
    verdicts = []
    i = 0
    while i < len(frames):
        chunk = frames[i:i + rng.choice((1, 1, 2, 7, 60))]
        res = dec.decode(FrameBlock.from_frames(chunk))
        res.apply_all(dec.stats)
        for s, rej in zip(res.samples, res.rej):
            verdicts.append(None if s is not None else rej[3])
        i += len(chunk)
    got = {sid: [] for sid in streams}
    for (sid, _), v in zip(items, verdicts):
        got[sid].append(v)
    resets = 0
    for sid, times in streams.items():
        want, r, _ = oracle(times, JUMP_US, WINDOW_US, RESET_AFTER)
        assert got[sid] == want
        resets += r
    assert dec.validator.clock_resets == resets


def test_block_station_kernel_follows_the_rule(tmp_path, monkeypatch):
    """A recorded pass whose status stream has the adversarial times (the rest the simulated payload's): the block
    station (kernel where it can, ``Station.process`` where the kernel hands over) gives the same summary and MCAP
    bytes as the per-item station, its rejections are the oracle's, and the kernel took every item, the refused
    times and the clock resets included (it runs ``time_step`` on the streams' whole time lines)."""
    monkeypatch.setattr(time, "time_ns", lambda: 1_765_000_000_000_000_000)
    jump_us, window_us = 2_000_000, 500_000
    cfg = StationConfig(station=StationSettings(max_time_jump_s=jump_us / 1e6, reorder_window_s=window_us / 1e6))
    reset_after = cfg.limits().clock_reset_after
    scn = dataclasses.replace(load_scenario("static"), duration_s=40.0)
    sim = [s for s in simulate(scn, seed=3) if not isinstance(s, PayloadStatus)]
    every = 20
    clock = [s.time_us for s in sim[::every]]
    times = adversarial(random.Random(5), len(clock), jump_us, window_us, reset_after, start=clock[0],
                        now=lambda i: clock[i])
    want, resets, _ = oracle(times, jump_us, window_us, reset_after)
    assert {"time_backwards", "time_jump", None} <= set(want) and resets >= 2
    path = tmp_path / "adversarial.tlog"
    enc = MavlinkEncoder(1, PAYLOAD_COMPONENT)
    with TlogWriter(path) as w:
        for k, s in enumerate(sim):
            w.write(enc.encode(s), EPOCH_US + s.time_us)
            if k % every == 0:
                st = PayloadStatus(1, times[k // every], 2, k, 0, 0, 0, 0.25)
                w.write(enc.encode(st), EPOCH_US + s.time_us)

    def run(block):
        res = run_station(BulkTlogSource(path, limits=cfg.limits()), tmp_path / str(block), cfg, source_desc="test",
                          write_report=False, block=block)
        s = dict(res.summary)
        info = s.pop("block_path", None)
        for k in ("wall_clock", "outputs"):
            s.pop(k)
        return s, (tmp_path / str(block) / "run.mcap").read_bytes(), info

    ref, ref_mcap, _ = run(False)
    got, got_mcap, info = run(True)
    assert got == ref
    assert got_mcap == ref_mcap
    rejected = ref["link"]["rejected"]
    assert rejected.get("time_backwards", 0) == want.count("time_backwards")
    assert rejected.get("time_jump", 0) == want.count("time_jump")
    assert info["kernel_items"] > 0.9 * ref["raw_units"] and not info["stops"], info
