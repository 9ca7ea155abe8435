"""Shared pieces of the CAN tests: one sample of every type, float32 rounding, a realistic downlink stream."""

from __future__ import annotations

import dataclasses
import io
import math
import struct
from pathlib import Path

from decoders.can import CanEncoder
from decoders.samples import AcsAttitude, AcsStimulus, FilterReset, GyroSample, OnboardEstimate, PayloadStatus
from decoders.source import CanFrame, Received, Source

COV6 = tuple(1e-6 if i in (0, 6, 11, 15, 18, 20) else 1.234e-9 * (i + 1) for i in range(21))


def f32(x: float) -> float:
    """``x`` as the wire's float32 gives it back."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def as_wire(sample):
    """``sample`` with every float field rounded to float32 (what any link carrying float32 returns)."""
    changes = {}
    for f in dataclasses.fields(sample):
        v = getattr(sample, f.name)
        if isinstance(v, float):
            changes[f.name] = f32(v)
        elif isinstance(v, tuple):
            changes[f.name] = tuple(f32(x) for x in v)
    return dataclasses.replace(sample, **changes)


def quat(angle: float) -> tuple:
    return (0.6 * math.sin(angle / 2), 0.0, 0.8 * math.sin(angle / 2), math.cos(angle / 2))


def one_of_each(system_id: int = 7, t: int = 1_000_000) -> list:
    """One sample of every type (downlink then uplink), with values that use the full width of the fields."""
    return [
        GyroSample(system_id, t, 4_000_000_123, (0.1234567, -1.5, 3.0e-7, 5.2), 0x31, 21.37),
        AcsAttitude(system_id, t + 10, t - 90_000, quat(0.3), (2.5e-5, 1e-8, -2e-8, 2.6e-5, 3e-9, 3.1e-5), 65535),
        OnboardEstimate(system_id, t + 20, quat(0.31), (1.1e-4, -2.2e-4, 3.3e-4), COV6, 0b1011, 0x05),
        PayloadStatus(system_id, t + 30, 2, 123_456, 1_000, 17, 2, 0.4375),
        AcsStimulus(system_id, t - 80_000, quat(-1.2), (1e-5, 0.0, 0.0, 1e-5, 0.0, 1e-5), 40_000),
        FilterReset(system_id, 3),
    ]


def downlink(n_steps: int, system_id: int = 1, t0: int = 1_000_000) -> list:
    """Samples of ``n_steps`` 10 Hz steps: gyro + estimate each step, ACS attitude and status every 10th."""
    out = []
    for k in range(n_steps):
        t = t0 + k * 100_000
        q = quat(0.01 * k)
        out.append(GyroSample(system_id, t, k, (0.1, -0.05, 0.02, 0.03 + 1e-3 * k), 0, 21.5))
        out.append(OnboardEstimate(system_id, t + 50, q, (1e-4, -2e-4, 3e-4), COV6, 0xF, 1))
        if k % 10 == 0:
            out.append(AcsAttitude(system_id, t + 20, t, q, (1e-5, 0, 0, 1e-5, 0, 1e-5), k // 10))
            out.append(PayloadStatus(system_id, t + 30, 2, k, k // 10, 0, 0, 0.3))
    return out


def encode_all(samples, system_id=None) -> list:
    enc = CanEncoder(system_id)
    return [f for s in samples for f in enc.encode(s)]


# --- the oracles: cantools per frame, python-can's readers ---------------------------------------------------------
#
# The package has one CAN decoder (decoders.bulk_can.BulkCanDecoder, a block at a time) and one file source
# (BulkCanFileSource). The tests compare them with these: every frame decoded by cantools' ``Message.decode`` on
# its own, the accounting rules of docs/protocol-can.md written out frame by frame, the Validator's checks; files
# read by python-can's readers message by message (a candump .log line by line: python_can_lines).

def _cov(d, n):
    return tuple(d[f"cov_{i}"] for i in range(n))


def _quat(d):
    return (d["q1"], d["q2"], d["q3"], d["q4"])


_FROM_SIGNALS = {
    "GSE_GYRO": lambda n, d: GyroSample(n, d["time_us"], d["counter"], tuple(d[f"rate_{i}"] for i in range(4)),
                                        d["status"], d["temperature_c"]),
    "GSE_ACS_ATTITUDE": lambda n, d: AcsAttitude(n, d["time_us"], d["acs_time_us"], _quat(d), _cov(d, 6),
                                                 d["counter"]),
    "GSE_ESTIMATE": lambda n, d: OnboardEstimate(n, d["time_us"], _quat(d), (d["bias_x"], d["bias_y"], d["bias_z"]),
                                                 _cov(d, 21), d["gyros_in_use"], d["status"]),
    "GSE_STATUS": lambda n, d: PayloadStatus(n, d["time_us"], d["mode"], d["gyro_count"], d["acs_accepted"],
                                             d["acs_rejected"], d["resets"], d["cpu_load"]),
    "GSE_ACS_STIMULUS": lambda n, d: AcsStimulus(n, d["acs_time_us"], _quat(d), _cov(d, 6), d["counter"]),
    "GSE_FILTER_RESET": lambda n, d: FilterReset(n, d["what"]),
}


class ReferenceDecoder:
    """The oracle decoder: cantools decodes each frame; docs/protocol-can.md's accounting rules frame by frame
    (seq gaps per arbitration id, the estimate's part 0 / part 1 pairing); ``decoders.validate.Validator`` judges
    each sample. ``feed(frame) -> [samples]``, ``flush()``, ``stats``, ``validator``."""

    def __init__(self, limits=None, *, database=None) -> None:
        from decoders.can import load_database
        from decoders.stats import LinkStats
        from decoders.validate import Limits, Validator

        self.db = database or load_database()
        self.stats = LinkStats()
        self.validator = Validator(limits or Limits())
        self._msgs = {m.frame_id: m for m in self.db.messages if m.name in _FROM_SIGNALS}
        self._last_seq: dict = {}
        self._pending: dict = {}  # arbitration id -> (seq, part-0 signals)

    def feed(self, frame, rx_time_ns: int = 0) -> list:
        from decoders.can import NODE_MASK, SAMPLE_NAME

        st = self.stats
        n = len(frame.data)
        st.bytes_in += n
        if frame.is_error_frame:
            st.crc_failures += 1
            st.bytes_skipped += n
            return []
        arb = frame.arbitration_id
        msg = self._msgs.get(arb & ~NODE_MASK) if frame.is_extended_id and arb >= 0 else None
        if msg is None:
            st.unknown_ids += 1
            st.bytes_skipped += n
            return []
        try:
            if n != msg.length:
                raise ValueError("length")
            d = msg.decode(frame.data, decode_choices=False)
        except Exception:  # noqa: BLE001 - a length or multiplexer value the DBC does not define
            st.malformed += 1
            st.bytes_skipped += n
            return []
        st.frames_in += 1
        st.bytes_decoded += n
        seq = d["seq"]
        last = self._last_seq.get(arb)
        self._last_seq[arb] = seq
        if last is not None:
            gap = (seq - last - 1) & 0xFF
            if 0 < gap < 127:
                st.lost_packets += gap
                st.lost_by_stream[f"can:0x{arb:08X}"] += gap
        if msg.name == "GSE_ESTIMATE":
            pending = self._pending.pop(arb, None)
            if d["part"] == 0:
                if pending is not None:
                    st.rejected["incomplete"] += 1
                self._pending[arb] = (seq, d)
                return []
            if pending is None or (pending[0] + 1) & 0xFF != seq:
                st.rejected["incomplete"] += 1 if pending is None else 2
                return []
            d.update(pending[1])
        sample = _FROM_SIGNALS[msg.name](arb & NODE_MASK, d)
        type_name = SAMPLE_NAME[msg.name]
        reason = self.validator.check(sample)
        if reason is not None:
            st.rejected[reason] += 1
            st.rejected_by_source[f"{type_name}/{sample.system_id}"] += 1
            st.rejected_log.append((type_name, sample.system_id, getattr(sample, "time_us", None), reason))
            return []
        st.counts[type_name] += 1
        return [sample]

    def flush(self) -> list:
        if self._pending:
            self.stats.rejected["incomplete"] += len(self._pending)
            self._pending.clear()
        return []


def python_can_line(raw: bytes):
    """python-can's ``CanutilsLogReader`` on the one candump line ``raw`` (no line end), decoded as UTF-8: the
    Message it gives, None (a blank line, skipped), or the exception it raised (``UnicodeDecodeError``: the line
    is not UTF-8)."""
    import can

    try:
        msgs = list(can.CanutilsLogReader(io.StringIO(raw.decode("utf-8"))))
    except Exception as e:  # noqa: BLE001 - every way python-can rejects a line
        return e
    assert len(msgs) <= 1
    return msgs[0] if msgs else None


def python_can_lines(path):
    """``python_can_line`` of every line of the candump file ``path``, the lines split as python-can's text
    reader splits them (universal newlines: ``bytes.splitlines`` ends a line at ``\\n``, ``\\r\\n`` and ``\\r``)."""
    for raw in Path(path).read_bytes().splitlines():
        yield python_can_line(raw)


def snapshot(stats) -> tuple:
    """Every counter, the rejection log, and the key order of each Counter (insertion order, as feed adds keys)."""
    order = [list(c) for c in (stats.lost_by_stream, stats.counts, stats.rejected, stats.rejected_by_source)]
    return stats.as_dict(), list(stats.rejected_log), order


def assert_same_as_can_file_source(path, **kw) -> tuple[int, object]:
    """Read ``path`` with ``ReferenceFileSource`` and ``BulkCanFileSource(path, **kw)`` in lock step: the same
    items and the same stats after every read, the same ``error`` and ``truncated`` at the end. Returns the
    number of items and the reference."""
    from decoders.bulk_can import BulkCanFileSource

    ref = ReferenceFileSource(path)
    bulk = BulkCanFileSource(path, **kw)
    n = 0
    while True:
        a, b = ref.read(), bulk.read()
        assert a == b, n
        if a is not None:
            assert a.raw.data == b.raw.data and type(a.raw) is type(b.raw)
        assert snapshot(bulk.stats) == snapshot(ref.stats), n
        assert ref.exhausted == bulk.exhausted
        if a is None:
            break
        n += 1
    assert bulk.read() is None and bulk.exhausted
    assert bulk.error == ref.error and bulk.truncated == ref.truncated
    return n, ref


class ReferenceFileSource(Source):
    """The oracle file source: python-can's reader of the file (``decoders.can_files.open_reader``), a message at
    a time, each frame fed to a ``ReferenceDecoder``; the rules of docs/protocol-can.md (a time stamp that is not
    a time and a remote frame count as malformed; a reader error ends the file, counted once). A candump ``.log``
    is read a line at a time (``python_can_lines``): a line python-can rejects counts once as malformed and the
    next line is read."""

    transport = "can"
    is_file = True

    def __init__(self, path, limits=None) -> None:
        from decoders.can_files import open_reader

        super().__init__()
        self.path = Path(path)
        self.decoder = ReferenceDecoder(limits)
        self.stats = self.decoder.stats
        if self.path.suffix.lower() == ".log":
            self._reader = None
            self._it = python_can_lines(self.path)
        else:
            self._reader = open_reader(self.path)
            self._it = iter(self._reader)
        self.error = None
        self.truncated = False

    def read(self, timeout=None):
        from decoders.can_files import ends_cut

        while not self._stopped:
            try:
                msg = next(self._it)
            except StopIteration:
                break
            except Exception as e:  # noqa: BLE001 - a corrupt or truncated record ends the file
                self.error = f"{self.path}: {type(e).__name__}: {e}"
                self.stats.malformed += 1
                break
            if msg is None:  # a blank line
                continue
            if isinstance(msg, Exception):  # a line python-can rejects
                self.stats.malformed += 1
                continue
            ts = msg.timestamp
            if not (isinstance(ts, (int, float)) and math.isfinite(ts) and abs(ts) < 1e11):
                self.stats.malformed += 1
                continue
            if msg.is_remote_frame and not msg.is_error_frame:
                self.stats.malformed += 1
                continue
            frame = CanFrame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.is_fd,
                             msg.bitrate_switch, msg.is_error_frame)
            return Received(int(round(ts * 1e9)), "can", frame, self.decoder.feed(frame))
        if not self._stopped:
            self.truncated = self.error is not None or ends_cut(self.path, self._reader)
            self.decoder.flush()
            self.close()
        return None

    def close(self) -> None:
        if not getattr(self, "_closed", False):
            self._closed = True
            if self._reader is not None:
                self._reader.stop()
        super().close()
