"""CAN sources on real python-can parts: the virtual bus (two ends, threads) and .log/.asc/.blf files."""

from __future__ import annotations

import threading
import time
import uuid

import can
import pytest
from can_helpers import ReferenceDecoder, as_wire, downlink, encode_all, one_of_each

from decoders.can import CanEncoder
from decoders.can_sources import CanFileWriter, open_can_source, parse_bus_spec, write_can_file
from decoders.samples import AcsStimulus, FilterReset
from decoders.source import CanFrame, SourceError

T0_NS = 1_765_000_000_000_000_000  # a 2025 wall-clock time, ns


def _chan() -> str:
    return "gse-test-" + uuid.uuid4().hex[:8]


def test_virtual_bus_downlink_and_uplink_between_threads():
    chan = _chan()
    samples = downlink(20, system_id=5)
    frames = encode_all(samples)
    stimulus = [AcsStimulus(5, 1000 + i, (0.0, 0.0, 0.0, 1.0), (1e-5,) * 6, i) for i in range(5)] + [FilterReset(5, 3)]
    with open_can_source(f"can:virtual:{chan}") as station, open_can_source(f"can:virtual:{chan}") as payload:
        got_uplink = []

        def run_payload():
            for f in frames:
                payload.send(f)
            while len(got_uplink) < len(stimulus):
                item = payload.read(timeout=10.0)  # the station decodes first (a cold start loads its compiled code)
                if item is None:
                    break
                got_uplink.extend(item.samples)

        th = threading.Thread(target=run_payload)
        th.start()
        got, raws = [], []
        while len(raws) < len(frames):
            item = station.read(timeout=2.0)
            assert item is not None, "timed out waiting for the payload"
            assert item.transport == "can" and abs(item.rx_time_ns - time.time_ns()) < 10e9
            raws.append(item.raw)
            got.extend(item.samples)
        enc = CanEncoder()
        for s in stimulus:
            for f in enc.encode(s):
                station.send(f)
        th.join(5.0)
    assert raws == frames  # FD flag, extended id and 64-byte data survive the virtual bus
    assert got == [as_wire(s) for s in samples]
    assert got_uplink == [as_wire(s) for s in stimulus]
    assert station.stats.frames_in == len(frames) and station.stats.bad_frames == 0


def test_stop_ends_iteration_of_a_live_bus():
    with open_can_source(f"can:virtual:{_chan()}") as src:
        threading.Timer(0.3, src.stop).start()
        t = time.monotonic()
        assert list(src) == []
        assert time.monotonic() - t < 3.0


def test_error_and_remote_frames_are_counted_not_decoded():
    chan = _chan()
    with open_can_source(f"can:virtual:{chan}") as src, can.Bus(interface="virtual", channel=chan) as raw:
        raw.send(can.Message(is_error_frame=True))
        raw.send(can.Message(arbitration_id=0x123, is_remote_frame=True, is_extended_id=False, dlc=2))
        raw.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\1\2"))
        error = src.read(timeout=2.0)  # an error frame is an item (recorded as received), without samples
        item = src.read(timeout=2.0)
    assert error.raw.is_error_frame and error.samples == []
    assert item.raw == CanFrame(0x123, b"\1\2", False, False, False)
    assert (src.stats.crc_failures, src.stats.malformed, src.stats.unknown_ids) == (1, 1, 1)


def test_frames_queued_on_a_bus_are_decoded_as_one_block_with_the_stats_of_each_item():
    """Everything the bus had queued when ``read`` woke is one block of the decoder; the items come out one per
    read, each with the statistics the per-frame oracle has after that frame (a lost frame and an estimate among
    them, an error frame and a remote frame too)."""
    chan = _chan()
    frames = encode_all(downlink(12, system_id=4))
    del frames[7]  # a lost frame: a gap (and an incomplete estimate if it was a part)
    with open_can_source(f"can:virtual:{chan}") as src, open_can_source(f"can:virtual:{chan}") as payload, \
            can.Bus(interface="virtual", channel=chan) as raw:
        blocks = []
        decode = src.decoder.decode
        src.decoder.decode = lambda block: blocks.append(len(block)) or decode(block)
        for f in frames[:20]:
            payload.send(f)
        raw.send(can.Message(is_error_frame=True))
        raw.send(can.Message(arbitration_id=0x123, is_remote_frame=True, is_extended_id=False, dlc=2))
        for f in frames[20:]:
            payload.send(f)
        time.sleep(0.2)
        ref = ReferenceDecoder()
        want = frames[:20] + [CanFrame(0, b"", True, False, False, True)] + frames[20:]
        for k, f in enumerate(want):
            item = src.read(timeout=2.0)
            assert item is not None and item.raw == f
            if k == 21:  # the remote frame before this one: counted (malformed) by the read that passed it
                ref.stats.malformed += 1
            assert item.samples == ref.feed(f)
            assert src.stats.as_dict() == ref.stats.as_dict()
    assert blocks == [len(want)]
    assert src.stats.lost_packets > 0 and src.stats.crc_failures == 1 and src.stats.malformed == 1


def test_coalesce_takes_frames_arriving_shortly_after_into_the_same_block():
    from decoders.can_sources import CanBusSource, open_can_bus

    chan = _chan()
    frames = encode_all(downlink(3, system_id=6))
    with CanBusSource(open_can_bus(f"can:virtual:{chan}"), coalesce_s=1.0) as src, \
            open_can_source(f"can:virtual:{chan}") as payload:
        blocks = []
        decode = src.decoder.decode
        src.decoder.decode = lambda block: blocks.append(len(block)) or decode(block)

        def send():
            for f in frames:
                payload.send(f)
                time.sleep(0.02)

        th = threading.Thread(target=send)
        th.start()
        got = [src.read(timeout=5.0) for _ in frames]
        th.join(5.0)
    assert [i.raw for i in got] == frames and blocks == [len(frames)]
    assert src.stats.frames_in == len(frames) and src.stats.bad_frames == 0


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_file_round_trip(tmp_path, suffix):
    samples = one_of_each() + downlink(30, system_id=2)
    frames = encode_all(samples)
    times = [T0_NS + 123_456_000 + i * 2_500_000 for i in range(len(frames))]  # 2.5 ms apart
    path = tmp_path / f"rec{suffix}"
    assert write_can_file(path, zip(frames, times)) == len(frames)
    with open_can_source(str(path)) as src:
        items = list(src)
    assert src.exhausted and src.is_file
    assert [it.raw for it in items] == frames
    assert [s for it in items for s in it.samples] == [as_wire(s) for s in samples]
    rx = [it.rx_time_ns for it in items]
    if suffix == ".asc":  # offsets to the µs, on a header date with ms resolution
        assert abs(rx[0] - times[0]) < 1_000_000
        assert all(abs((r - rx[0]) - (t - times[0])) <= 1_000 for r, t in zip(rx, times))
    else:
        assert all(abs(r - t) <= 1_000 for r, t in zip(rx, times))
    assert src.stats.frames_in == len(frames) and src.stats.bad_frames == 0


def test_can_prefix_and_uppercase_suffix_open_files(tmp_path):
    path = tmp_path / "REC.LOG"
    write_can_file(path, [(f, T0_NS) for f in encode_all(one_of_each())])
    with open_can_source(f"can:{path}") as src:
        assert len([s for it in src for s in it.samples]) == 6


def test_truncated_log_ends_cleanly(tmp_path):
    path = tmp_path / "cut.log"
    frames = encode_all(downlink(10))
    write_can_file(path, [(f, T0_NS + i * 1000) for i, f in enumerate(frames)])
    text = path.read_text()
    path.write_text(text[: len(text) - 40])  # the last line cut in the middle of its data
    with open_can_source(str(path)) as src:
        items = list(src)
    assert len(items) >= len(frames) - 1
    # the cut frame is either unreadable (the file ends there, counted) or too short (malformed)
    assert src.stats.malformed == 1


def test_truncated_blf_ends_cleanly(tmp_path):
    path = tmp_path / "cut.blf"
    write_can_file(path, [(f, T0_NS + i * 1000) for i, f in enumerate(encode_all(downlink(50)))])
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    with open_can_source(str(path)) as src:
        list(src)  # must not raise
    assert src.exhausted


def test_writer_context_and_bad_names(tmp_path):
    with CanFileWriter(tmp_path / "a.blf") as w:
        w.write(encode_all(one_of_each())[0], T0_NS)
    assert (tmp_path / "a.blf").stat().st_size > 0
    with pytest.raises(SourceError):
        CanFileWriter(tmp_path / "a.txt")
    with pytest.raises(SourceError, match="cannot write"):
        CanFileWriter(tmp_path / "no" / "such" / "dir.log")


@pytest.mark.parametrize("spec, match", [
    ("/nonexistent/rec.blf", "no such file"),
    ("can:nosuchinterface:x", "cannot open CAN bus"),
    ("can:socketcan:gse-no-such-if0", "cannot open CAN bus"),
    ("can:virtual", "bad CAN spec"),
    ("rec.txt", "bad CAN spec"),
])
def test_unopenable_is_a_one_line_source_error(spec, match):
    with pytest.raises(SourceError, match=match) as e:
        open_can_source(spec)
    assert "\n" not in str(e.value)


def test_parse_bus_spec():
    assert parse_bus_spec("can:virtual:chan0") == ("virtual", "chan0", None)
    assert parse_bus_spec("can:socketcan:can0:500000") == ("socketcan", "can0", 500000)
    assert parse_bus_spec("can:slcan:/dev/ttyACM0@115200") == ("slcan", "/dev/ttyACM0@115200", None)


def test_blf_object_smaller_than_its_header_ends_the_file(tmp_path):
    """python-can's BLFReader loops for ever on an object of size 0 (unknown header version): ours stops there."""
    import struct

    good = tmp_path / "good.blf"
    frames = encode_all(downlink(5))
    write_can_file(good, [(f, T0_NS + i * 1000) for i, f in enumerate(frames)])
    inner = struct.pack("<4sHHLL", b"LOBJ", 16, 3, 0, 86) + b"\0" * 16
    container = struct.pack("<H6xL4x", 0, len(inner)) + inner
    obj = struct.pack("<4sHHLL", b"LOBJ", 16, 1, 16 + len(container), 10) + container
    bad = tmp_path / "bad.blf"
    bad.write_bytes(good.read_bytes() + obj)
    result = {}

    def run():
        with open_can_source(str(bad)) as src:
            result["items"] = list(src)
            result["src"] = src

    th = threading.Thread(target=run, daemon=True)
    th.start()
    th.join(10.0)
    assert not th.is_alive(), "BLF reader hung"
    assert [it.raw for it in result["items"]] == frames
    assert result["src"].error and "size < 16" in result["src"].error
    assert result["src"].stats.malformed == 1
