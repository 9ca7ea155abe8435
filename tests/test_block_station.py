"""The block station (``gse.station.block_station``) against the per-item station it compiles.

The reference is ``run_station(..., block=False)``: one ``Station.process`` per ``Received`` item. The block path
must give the same MCAP file byte for byte (wall-clock stamps fixed) and the same summary, whatever the data does:
the fault scenarios raise and clear flags, suspend the comparison, reject values and exclude gyros, a corrupted
file has CRC failures, lost packets and input gaps — each makes the kernel stop and hand over to Python at that
item, and take over again after. Small blocks make many hand-overs in a short log.
"""

from __future__ import annotations

import dataclasses
import json
import random
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from decoders.bulk_sources import BulkTlogSource
from gse.station import block_station as BS
from gse.station.config import StationConfig
from gse.cli.run import run_station
from replay.payload import simulate
from replay.recordings import write_tlog
from replay.scenario import load_scenario

FAULTS = ["gyro_stuck", "gyro_bias_step", "acs_outage", "onboard_state_nan", "onboard_bias_sign",
          "covariance_blowup", "onboard_skip_acs", "onboard_bit_flip", "onboard_wrong_dt"]


def _tlog(path, name, duration_s=None, seed=7):
    scn = load_scenario(name)
    if duration_s is not None:
        scn = dataclasses.replace(scn, duration_s=duration_s)
    write_tlog(path, simulate(scn, seed=seed))
    return path


def _run(path, out, block, block_size, config=None, limits=None, signing_key=None):
    kw = {} if block_size is None else {"block_size": block_size}
    src = BulkTlogSource(path, limits=limits, signing_key=signing_key, **kw)
    res = run_station(src, out, config or StationConfig(), source_desc="test", write_report=False, block=block)
    s = dict(res.summary)
    info = s.pop("block_path", None)
    for k in ("wall_clock", "outputs"):
        s.pop(k)
    return s, (out / "run.mcap").read_bytes(), info


def assert_same(tmp_path, path, block_size, config=None, limits=None, signing_key=None):
    """Both paths on ``path`` (``limits``: the decoder's, as ``gse analyze`` passes the station's; None: a decoder's
    own, no reorder window in its time check; ``signing_key``: the link's)."""
    ref, ref_mcap, none = _run(path, tmp_path / "item", False, block_size, config, limits, signing_key)
    got, got_mcap, info = _run(path, tmp_path / "block", True, block_size, config, limits, signing_key)
    assert none is None
    assert got == ref
    assert got_mcap == ref_mcap, "block path MCAP differs from the per-item one"
    assert info["kernel_items"] + info["python_items"] == ref["raw_units"]
    return ref, info


@pytest.fixture(autouse=True)
def _fixed_clock(monkeypatch):
    """The recorder stamps its start and the attachments with the wall clock: fix it, so two runs compare."""
    monkeypatch.setattr(time, "time_ns", lambda: 1_765_000_000_000_000_000)


@pytest.mark.parametrize("block_size", [None, 6000, 1500])
def test_static_same_bytes_and_kernel_takes_the_steady_state(tmp_path, block_size):
    path = _tlog(tmp_path / "static.tlog", "static", duration_s=300.0)
    ref, info = assert_same(tmp_path, path, block_size)
    assert ref["verdict"] == "pass"
    # after the first block (the start-up: comparison suspended, flags settling) the kernel takes everything
    assert info["kernel_items"] > 0.5 * ref["raw_units"]


def test_spin_same_bytes(tmp_path):
    path = _tlog(tmp_path / "spin.tlog", "spin_40rpm")
    ref, info = assert_same(tmp_path, path, 4000)
    assert info["kernel_items"] > 0


@pytest.mark.parametrize("block_size", [3000, None])
@pytest.mark.parametrize("name", FAULTS)
def test_fault_scenarios_same_bytes(tmp_path, name, block_size):
    """Small blocks: many batches; the default: the whole log in one batch, the kernel starting mid-batch after
    each stretch of ``RETRY`` items through Python."""
    path = _tlog(tmp_path / f"{name}.tlog", name)
    ref, info = assert_same(tmp_path, path, block_size)
    assert info["kernel_items"] > 0 and info["python_items"] > 0
    if {f["name"] for f in ref["flags"]} & {"GYRO_FAULT", "GYRO_SATURATED", "REFERENCE_INCONSISTENT"}:  # the kernel stops at these
        assert info["stops"], info


def test_kernel_runs_while_a_gyro_is_excluded(tmp_path):
    """A 10σ step on gyro 1 at 30 s: GYRO_FAULT names it and the reference leaves it out for the rest of the run.
    The kernel takes the 3-gyro reference's items too (its records say ``"excluded_gyro": 1``, as the per-item
    station's; same bytes), not only the 30 s before the fault."""
    path = _tlog(tmp_path / "step10.tlog", "gyro_step_10sigma", duration_s=150.0)
    ref, info = assert_same(tmp_path, path, 4000)
    assert ref["payloads"]["1"]["reference"]["excluded_gyro"] == 1
    assert info["kernel_items"] > 0.9 * ref["raw_units"], info
    with open(tmp_path / "block" / "run.mcap", "rb") as f:
        excluded = [json.loads(m.data)["excluded_gyro"] for _, _, m in make_reader(f).iter_messages(
            topics=["/reference/estimate"])]
    assert excluded[0] is None and excluded[-1] == 1


def test_kernel_raises_the_comparison_flags_and_runs_on(tmp_path):
    """ATTITUDE_DIVERGENCE and COVARIANCE_MISMATCH raise (and stay raised) in the kernel: it notes each transition
    and ``Monitor.compare_event`` builds its event as for the per-item station, without a stop; its metrics list
    the raised flags as the per-item station does (same bytes). Python takes only the start-up (before the
    reference's first ACS attitude)."""
    path = _tlog(tmp_path / "bias_sign.tlog", "onboard_bias_sign")
    ref, info = assert_same(tmp_path, path, 3000)
    assert {f["name"] for f in ref["flags"]} >= {"ATTITUDE_DIVERGENCE", "COVARIANCE_MISMATCH"}
    assert all(f["cleared_s"] is None for f in ref["flags"])
    assert not info["stops"], info
    assert info["python_items"] < 0.02 * ref["raw_units"], info


@pytest.mark.parametrize("burst", [1, 6])
def test_lost_packets_kernel_takes_short_gaps_and_suspensions(tmp_path, burst, monkeypatch):
    """A log with packets lost: single losses (burst 1) leave gaps too short to suspend the comparison, which the
    kernel takes without stopping (``rules.input_gap_rule``); bursts of six lose enough gyro samples to suspend it:
    the kernel records the suspension's event and runs on through it (its metrics ``"suspended": true``, no
    histogram), and records the resume's event (``rules.settle_rule``). Same bytes and summary as the per-item
    station either way."""
    monkeypatch.setattr(BS, "RETRY", 2)  # Python takes two items after a stop: the rest is the kernel's
    rng = random.Random(burst)
    samples, drop = [], 0
    for s in simulate(dataclasses.replace(load_scenario("static"), duration_s=400.0), seed=3):
        if drop == 0 and s.time_us > 20_000_000 and rng.random() < 0.01:
            drop = burst
        if drop:
            drop -= 1
            continue
        samples.append(s)
    path = tmp_path / "lossy.tlog"
    write_tlog(path, samples)
    ref, info = assert_same(tmp_path, path, None)
    mon = ref["payloads"]["1"]["reference"]
    assert mon["gaps"].get("gyro", 0) > 10, mon
    stops = info["stops"]
    assert set(stops) <= {"flag transition"}, info  # no gap, suspension or resume stops the kernel
    assert info["kernel_items"] > 0.95 * ref["raw_units"], info
    if burst > 1:  # suspensions and resumes, their events made in the kernel (the per-item station's bytes)
        with open(tmp_path / "block" / "run.mcap", "rb") as f:
            msgs = [(c.topic, json.loads(m.data)) for _, c, m in make_reader(f).iter_messages(
                topics=["/monitor/metrics", "/monitor/events"])]
        suspended = sum(d["suspended"] for t, d in msgs if t == "/monitor/metrics")
        notes = [d["message"].split()[1] for t, d in msgs if t == "/monitor/events" and d["flag"] == "COMPARISON"]
        # (an item through Python writes at most one metrics record: the others are the kernel's; with no stop at a
        # gap or a resume, the suspensions' and resumes' events after the start-up are the kernel's too)
        assert suspended > 2 * info["python_items"], (suspended, info)
        assert notes.count("suspended:") >= 2 and notes.count("resumed") >= 2, (notes, info)


def test_gyro_saturation_in_the_kernel(tmp_path):
    """A tumble past the gyros' full scale (``gyro_saturation_tumble``): GYRO_SATURATED raises in the kernel
    (``Monitor.saturated_event`` from its numbers), the reference leaves the saturated gyros out sample by sample,
    and the divergence flags that follow raise and clear there too: no stop, same bytes and summary."""
    path = _tlog(tmp_path / "tumble.tlog", "gyro_saturation_tumble")
    ref, info = assert_same(tmp_path, path, None)
    names = [f["name"] for f in ref["flags"]]
    assert "GYRO_SATURATED" in names and "ATTITUDE_DIVERGENCE" in names, names
    assert not info["stops"], info


def test_reference_inconsistent_raises_and_clears_in_the_kernel(tmp_path):
    """An ACS that reports a hundredth of its attitude variance for 40 s: the reference's NIS is far above χ²(3)'s,
    REFERENCE_INCONSISTENT raises, and clears once the ACS is honest again. The kernel notes both transitions
    (``Monitor.reference_event`` builds them from its numbers, the NIS window's values included): no stop, same
    bytes and summary as the per-item station."""
    samples = []
    for s in simulate(dataclasses.replace(load_scenario("static"), duration_s=200.0), seed=2):
        if type(s).__name__ == "AcsAttitude" and 60e6 <= s.time_us < 100e6:
            s = dataclasses.replace(s, cov=tuple(c / 100.0 for c in s.cov))
        samples.append(s)
    path = tmp_path / "overconfident_acs.tlog"
    write_tlog(path, samples)
    ref, info = assert_same(tmp_path, path, None)
    inc = [f for f in ref["flags"] if f["name"] == "REFERENCE_INCONSISTENT"]
    assert inc and 60.0 < inc[0]["raised_s"] < 100.0 and inc[0]["cleared_s"] is not None, ref["flags"]
    assert len(inc[0]["evidence"]["nis"]) == inc[0]["evidence"]["window"]
    assert not info["stops"], info


def test_rejected_values_are_taken_by_the_kernel(tmp_path):
    """Samples the value checks reject — NaN and non-unit onboard estimates (each an InvalidEstimate in the window: a
    bad ATTITUDE_DIVERGENCE evaluation, which raises and clears the flag), some sent twice; gyro rates beyond full
    scale, NaN ACS attitudes and status — are the kernel's: their raw units recorded, the rejections counted by
    reason and source as the per-item station counts them (the link records of the same kernel run included), no
    stop for them. Same bytes and summary both ways."""
    rng = random.Random(11)
    nan = float("nan")
    samples = []
    for s in simulate(dataclasses.replace(load_scenario("static"), duration_s=200.0), seed=5):
        t = s.time_us * 1e-6
        name = type(s).__name__
        if name == "OnboardEstimate" and 40.0 <= t < 55.0:  # a stretch of unusable output: the flag raises, clears
            s = dataclasses.replace(s, q=(nan, 0.0, 0.0, 1.0) if rng.random() < 0.5 else (0.5, 0.5, 0.5, 0.9))
            if rng.random() < 0.2:
                samples.append(s)  # received twice: the second copy is a duplicate
        elif name == "GyroSample" and rng.random() < 0.01:
            s = dataclasses.replace(s, rates=(50.0, 0.0, 0.0, 0.0))  # rad/s, beyond the full scale
        elif name == "AcsAttitude" and rng.random() < 0.03:
            s = dataclasses.replace(s, q=(nan, 0.0, 0.0, 1.0))
        elif name == "PayloadStatus" and rng.random() < 0.05:
            s = dataclasses.replace(s, cpu_load=nan)
        samples.append(s)
    path = tmp_path / "rejected.tlog"
    write_tlog(path, samples)
    ref, info = assert_same(tmp_path, path, None)
    rej = ref["link"]["rejected"]
    assert rej.get("non_finite", 0) > 20 and rej.get("quaternion_norm", 0) > 20, rej
    assert rej.get("rate_beyond_full_scale", 0) > 5, rej
    assert ref["payloads"]["1"]["invalid_estimates"] > 100
    att = [f for f in ref["flags"] if f["name"] == "ATTITUDE_DIVERGENCE"]
    assert att and att[0]["evidence"].get("invalid_estimate") and att[0]["cleared_s"] is not None, att
    assert not info["stops"], info
    assert ref["ordering"]["duplicate"] > 5  # the second copies of the invalid estimates
    assert info["python_items"] < 0.1 * ref["raw_units"], info


def test_reordered_repeated_and_late_samples_are_taken_by_the_kernel(tmp_path):
    """A link that reorders packets within the reorder window, delivers some twice and a few far too late: the
    kernel orders the reordered ones in the window, counts the repeats as duplicates and the late ones as late
    (``reorder.seen``, the one duplicate rule, on the same arrays as ``ReorderBuffer``), and rejects as
    ``time_backwards`` a sample behind its stream's newest by more than the window (``validate.time_step``, the one
    time rule), without a stop. Same bytes and summary as the per-item station."""
    rng = random.Random(4)
    samples = list(simulate(dataclasses.replace(load_scenario("static"), duration_s=200.0), seed=6))
    for i in range(len(samples) - 8):
        if samples[i].time_us > 20_000_000 and rng.random() < 0.05:  # a swap with a neighbour up to 5 packets on
            j = i + rng.randint(1, 5)
            samples[i], samples[j] = samples[j], samples[i]
    out = []
    for s in samples:
        out.append(s)
        if s.time_us > 20_000_000 and rng.random() < 0.02:
            out.append(s)  # delivered twice
    for i in rng.sample(range(len(out) // 3, len(out) - 40), 4):  # a packet held back past the window
        out.insert(i + 30, out.pop(i))
    path = tmp_path / "reordered.tlog"
    write_tlog(path, out)
    ref, info = assert_same(tmp_path, path, None, limits=StationConfig().limits())  # as gse analyze reads it
    assert ref["ordering"]["duplicate"] > 20 and ref["ordering"]["late"] + ref["link"]["rejected"].get(
        "time_backwards", 0) > 0, (ref["ordering"], ref["link"]["rejected"])
    assert not info["stops"], info
    assert info["python_items"] < 0.02 * ref["raw_units"], info


def test_signed_link_is_the_kernels(tmp_path):
    """A signed link (MAVLink 2 signing, the station holding the key) with a few packets signed with a wrong key and
    a few unsigned: the kernel takes it (the signing outcomes counted per frame as the items are committed, and in
    the link records), the refused frames' units recorded as raw bytes only. Same bytes and summary."""
    from decoders.mavlink import MavlinkEncoder
    from decoders.mavlink_sources import TlogWriter
    from replay.recordings import EPOCH_US, PAYLOAD_COMPONENT

    key, wrong = bytes(range(32)), bytes(32)
    good, forged, plain = (MavlinkEncoder(1, PAYLOAD_COMPONENT, signing_key=k) for k in (key, wrong, None))
    rng = random.Random(8)
    path = tmp_path / "signed.tlog"
    with TlogWriter(path) as w:
        for s in simulate(dataclasses.replace(load_scenario("static"), duration_s=120.0), seed=4):
            r = rng.random()
            w.write((forged if r < 0.01 else plain if r < 0.02 else good).encode(s), EPOCH_US + s.time_us)
    ref, info = assert_same(tmp_path, path, None, signing_key=key)
    sig = ref["link"]["signing"]
    assert sig.get("accepted", 0) > 2000 and sig.get("bad_signature") and sig.get("unsigned"), sig
    assert not info["stops"] and info["python_items"] < 0.02 * ref["raw_units"], info


def test_payload_clock_reset_in_the_kernel(tmp_path):
    """The payload reboots at 100 s: its clock starts again from 0. The first samples of the new time line are
    refused as ``time_backwards`` until ``clock_reset_after`` of them agree, then the validator takes the new time
    line (a clock reset). The kernel runs ``time_step`` on the streams' whole time lines (the reset candidates
    included): every refusal counted, the reset completed, as in the per-item station (same bytes and summary).
    (The reorder window then counts the new time line's samples as late: the station's rule today.)"""
    before = list(simulate(dataclasses.replace(load_scenario("static"), duration_s=100.0), seed=8))
    after = list(simulate(dataclasses.replace(load_scenario("static"), duration_s=60.0), seed=9))
    path = tmp_path / "reboot.tlog"
    from replay.recordings import EPOCH_US

    write_tlog(path, before)
    with open(path, "ab") as f:  # the reboot's samples, received after the first 100 s (the .tlog time stamps)
        tmp = tmp_path / "after.tlog"
        write_tlog(tmp, after, epoch_us=EPOCH_US + 100_500_000)
        f.write(tmp.read_bytes())
    limits = StationConfig().limits()
    ref, info = assert_same(tmp_path, path, None, limits=limits)
    # each of the four streams: clock_reset_after refused, the last of them completing the reset ...
    assert ref["link"]["rejected"] == {"time_backwards": 4 * limits.clock_reset_after}, ref["link"]["rejected"]
    assert ref["counts"]["gyro"] > 1500  # ... and the new time line's samples accepted after it
    assert not info["stops"], info


def test_corrupted_file_same_bytes(tmp_path):
    """Flipped bytes (CRC failures, garbage runs) and cut-out stretches (lost packets, gyro and ACS gaps)."""
    path = _tlog(tmp_path / "static.tlog", "static", duration_s=200.0)
    data = bytearray(path.read_bytes())
    rng = random.Random(3)
    for _ in range(40):
        data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    for _ in range(6):
        a = rng.randrange(len(data) - 3000)
        del data[a:a + rng.randrange(100, 3000)]
    bad = tmp_path / "bad.tlog"
    bad.write_bytes(bytes(data))
    ref, info = assert_same(tmp_path, bad, 5000)
    assert ref["link"]["crc_failures"] > 0 and ref["link"]["lost_packets"] > 0
    # the cut-out stretches are silences of the receive times too: LINK_SILENT raised and cleared in the kernel
    assert "LINK_SILENT" in {f["name"] for f in ref["flags"]}
    assert info["kernel_items"] > 0.9 * ref["raw_units"] and not info["stops"], info


def test_two_payloads_stay_item_by_item(tmp_path):
    """Two system ids in one file: the kernel models one payload, so every item goes through Python."""
    from replay.recordings import write_tlog as wt

    scn = dataclasses.replace(load_scenario("static"), duration_s=60.0)
    merged = sorted(list(simulate(scn, seed=1, system_id=1)) + list(simulate(scn, seed=2, system_id=2)),
                    key=lambda s: getattr(s, "time_us", getattr(s, "acs_time_us", 0)))
    path = tmp_path / "two.tlog"
    wt(path, merged)
    ref, info = assert_same(tmp_path, path, 3000)
    assert set(ref["payloads"]) == {"1", "2"}
    assert info["kernel_items"] == 0


def test_config_variants_same_bytes(tmp_path):
    """Thresholds and switches reach the kernel: tight limits that raise flags, tests switched off."""
    path = _tlog(tmp_path / "static.tlog", "static", duration_s=150.0)
    d = StationConfig().as_dict()
    d["monitor"]["attitude_divergence"]["threshold"] = 3.0
    d["monitor"]["covariance_mismatch"]["enabled"] = False
    d["monitor"]["stale_data"]["enabled"] = False
    d["monitor"]["gyro_fault"]["stuck_samples"] = 0
    cfg = StationConfig.from_json(d)
    assert_same(tmp_path, path, 2500, cfg)


@pytest.mark.parametrize("name", ["static", "onboard_bias_sign"])
def test_mcap_replay_same_bytes(tmp_path, name):
    """``gse analyze`` of a station's own MCAP log: its raw channel in batches through the kernel
    (``McapStreamSource``) or one unit at a time (``McapRawSource``, the reference) writes the same file."""
    from gse.recording.mcap_source import McapStreamSource

    path = _tlog(tmp_path / "a.tlog", name, duration_s=200.0)
    run_station(BulkTlogSource(path), tmp_path / "first", StationConfig(), write_report=False)
    log = tmp_path / "first" / "run.mcap"
    ref, info = _mcap_both_ways(tmp_path, log, McapStreamSource(log, max_units=900))
    assert info["kernel_items"] > 0.3 * ref["raw_units"], info


def _mcap_both_ways(tmp_path, log, block_source):
    """A station MCAP log analysed by the per-item station (``McapRawSource``, the reference) and by the block
    station on ``block_source``: the same summary and MCAP bytes. Returns (summary, block_path)."""
    from gse.recording.mcap_source import McapRawSource

    out = {}
    for kind, src, block in (("item", McapRawSource(log), False), ("block", block_source, True)):
        res = run_station(src, tmp_path / kind, StationConfig(), source_desc="test", write_report=False,
                          block=block)
        s = dict(res.summary)
        for k in ("wall_clock", "outputs"):
            s.pop(k)
        out[kind] = (s, s.pop("block_path", None), (tmp_path / kind / "run.mcap").read_bytes())
    (ref, _, ref_mcap), (got, info, got_mcap) = out["item"], out["block"]
    assert got == ref
    assert got_mcap == ref_mcap, "block path MCAP differs from the per-item one"
    return ref, info


# ------------------------------------------------------------------------------------------------ CAN files
def _can_run(path, out, block, block_frames):
    from decoders.bulk_can import BulkCanFileSource

    src = BulkCanFileSource(path, block_frames=block_frames)
    res = run_station(src, out, StationConfig(), source_desc="test", write_report=False, block=block)
    s = dict(res.summary)
    info = s.pop("block_path", None)
    for k in ("wall_clock", "outputs"):
        s.pop(k)
    return s, (out / "run.mcap").read_bytes(), info


@pytest.mark.parametrize("name,block_frames,corrupt", [("static", 2000, False), ("gyro_bias_step", 700, False),
                                                       ("static", 1500, True), ("onboard_state_nan", 2000, False)])
def test_can_file_same_bytes(tmp_path, name, block_frames, corrupt):
    """A candump .log through the block station: the kernel takes the CAN block's samples (decoded and validated
    by the CAN decoder, a block at a time) and the per-item station the rest; same MCAP bytes and summary as one
    ``Station.process`` per frame. Corrupted: dropped and garbled lines (malformed lines, lost frames, gaps)."""
    from replay.recordings import write_can

    scn = dataclasses.replace(load_scenario(name), duration_s=120.0)
    path = tmp_path / "x.log"
    write_can(path, simulate(scn, seed=5))
    if corrupt:
        rng = random.Random(4)
        lines = path.read_bytes().splitlines(keepends=True)
        for i in sorted(rng.sample(range(len(lines)), 60), reverse=True):
            if rng.random() < 0.5:
                del lines[i]
            else:
                lines[i] = b"garbage " + lines[i][::-1]
        path.write_bytes(b"".join(lines))
    ref, ref_mcap, none = _can_run(path, tmp_path / "item", False, block_frames)
    got, got_mcap, info = _can_run(path, tmp_path / "block", True, block_frames)
    assert none is None and got == ref
    assert got_mcap == ref_mcap, "block path MCAP differs from the per-item one"
    assert info["kernel_items"] + info["python_items"] == ref["raw_units"]
    # (with a gyro excluded after GYRO_FAULT the kernel stands aside: its reference record has no excluded gyro)
    assert info["kernel_items"] > (0.5 if name == "static" else 0.1) * ref["raw_units"]
    if corrupt:  # the damage reached the station (its gaps and link flags the kernel takes: same bytes above)
        assert ref["link"]["malformed"] > 0 and ref["link"]["lost_packets"] > 0
    if name == "onboard_state_nan":  # the decoder's rejections (NaN estimates: InvalidEstimates) are the kernel's
        assert ref["link"]["rejected"]["non_finite"] > 100 and ref["payloads"]["1"]["invalid_estimates"] > 100
        assert info["python_items"] < 0.05 * ref["raw_units"] and "not one sample" not in info["stops"], info


def test_can_mcap_replay_same_bytes(tmp_path):
    """A CAN run's own MCAP log analysed again: its raw CAN channel in blocks through the kernel
    (``McapCanSource``) or one unit at a time (``McapRawSource``, the reference) writes the same file."""
    from decoders.bulk_can import BulkCanFileSource
    from gse.recording.mcap_source import McapCanSource, open_mcap
    from replay.recordings import write_can

    path = tmp_path / "x.log"
    write_can(path, simulate(dataclasses.replace(load_scenario("static"), duration_s=120.0), seed=6))
    run_station(BulkCanFileSource(path), tmp_path / "first", StationConfig(), write_report=False)
    log = tmp_path / "first" / "run.mcap"
    assert isinstance(open_mcap(log), McapCanSource)
    ref, info = _mcap_both_ways(tmp_path, log, McapCanSource(log))
    assert info["kernel_items"] > 0.5 * ref["raw_units"], info
