"""The MCAP recorder: every raw unit, sample, reference estimate, metric and event of a run in one indexed file.

The file is zstd-chunked and indexed, the file mcap's ``Writer`` writes: ``gse.recording.chunk_builder.McapWriter`` writes
it with mcap's public record classes and a compiled chunk packer (``fast=False``: mcap's ``Writer`` itself, message
by message, the oracle the tests compare with). A chunk is closed as soon as the next message's log time is
``chunk_interval_s`` or more past the chunk's first message (and, as mcap's writer does, when a chunk's records
exceed ``chunk_size`` bytes), and the stream is flushed to the OS then, so a crash loses at most about one interval
of data; ``gse.recording.logread`` reads such a cut file up to its last complete chunk.

Times: ``log_time`` of every message is the ground receive time, ns since the Unix epoch (``Received.rx_time_ns``);
``publish_time`` is the payload time ``time_us × 1000`` where the message has one (``acs_time_us`` for a stimulus),
else the log time. All messages are JSON with a JSON Schema (``gse.recording.mcap_schemas``); attitudes are also written as
``foxglove.PoseInFrame`` and monitor events as ``foxglove.Log`` so Foxglove shows them without set-up.

The caller's metadata records (e.g. ``gse.config``, ``gse.versions``) and attachments (the dialect XML, the DBC)
are written at the start of the file, before any chunk, so even a cut log is self-describing. The recorder adds a
``gse.recorder`` metadata record (transport, chunk interval, schema version, start time).

Not thread-safe: call it from the station's one thread.
"""

from __future__ import annotations

import base64
import json
import math
from json.encoder import c_make_encoder, encode_basestring_ascii
import operator
import os
import time
from typing import Any

from mcap.writer import CompressionType, Writer

from decoders.source import CanFrame, Received

from gse.recording import mcap_schemas as MS
from gse.recording.chunk_builder import MESSAGE_HEAD, McapWriter


def _default(o: Any):
    """JSON fallback for numpy scalars/arrays and other sequences (called only for non-JSON types)."""
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    if isinstance(o, (bytes, bytearray)):
        return base64.b64encode(o).decode("ascii")
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def _make_encoder():
    """Compact, NaN-refusing JSON encoder; the C encoder is built once here rather than once per message."""
    if c_make_encoder is not None:
        c = c_make_encoder(None, _default, encode_basestring_ascii, None, ":", ",", False, False, False)
        return lambda obj: "".join(c(obj, 0))
    return json.JSONEncoder(separators=(",", ":"), allow_nan=False, default=_default).encode


_encode_fast = _make_encoder()


def _sanitize(o: Any):
    """Replace NaN and ±inf by None (JSON has no such numbers; Foxglove would reject the message)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _sanitize(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_sanitize(v) for v in o]
    if hasattr(o, "tolist"):
        return _sanitize(o.tolist())
    return o


try:  # orjson formats floats (shortest round-trip form) about 7× faster than the standard library
    import orjson as _orjson

    _ORJSON_OPTS = _orjson.OPT_SERIALIZE_NUMPY

    def _orjson_default(o):
        if isinstance(o, (set, frozenset)):
            return sorted(o)
        if isinstance(o, (bytes, bytearray)):
            return base64.b64encode(o).decode("ascii")
        if hasattr(o, "tolist"):
            return o.tolist()
        raise TypeError(f"not JSON-serialisable: {type(o).__name__}")
except ImportError:  # pragma: no cover - orjson is a declared dependency
    _orjson = None


def event_records(d: dict, log_time_ns: int) -> tuple[tuple[str, bytes, int], tuple[str, bytes, int]]:
    """The two messages of a monitor event ``d`` (``Event.as_dict``) logged at ``log_time_ns``, as (topic, data,
    publish time ns): on ``/monitor/events`` the event, and on ``/monitor/log`` a ``foxglove.Log`` line — ``name`` =
    ``d["name"]`` (the flag), ``level`` = ``d["level"]`` (name or 0..5) or WARNING for a raise and INFO otherwise,
    ``message`` = ``d["message"]`` or "<kind> <evidence>". Both are published at the event's payload time."""
    pub = int(d["time_us"]) * 1000 if "time_us" in d else log_time_ns
    kind = d.get("kind", "")
    message = d.get("message")
    if not message:
        evidence = d.get("evidence")
        message = f"{kind} {encode_json(evidence).decode()}".strip() if evidence else str(kind)
    log = {
        "timestamp": _stamp(log_time_ns),
        "level": _log_level(d.get("level"), kind),
        "message": str(message),
        "name": str(d.get("name", "gse.station.monitor")),
        "file": "",
        "line": 0,
    }
    return ("/monitor/events", encode_json(d), pub), ("/monitor/log", encode_json(log), pub)


def encode_json(obj: Any) -> bytes:
    """Compact JSON bytes; non-finite floats become ``null``; numpy values become plain numbers/lists. The same
    values whichever encoder writes them (orjson, or the standard library's C encoder as a fallback)."""
    if _orjson is not None:
        try:
            return _orjson.dumps(obj, default=_orjson_default, option=_ORJSON_OPTS)  # NaN/inf → null
        except TypeError:  # e.g. an integer beyond 64 bits: the standard library takes it
            pass
    try:
        return _encode_fast(obj).encode()
    except ValueError:  # NaN / inf somewhere: take the slow path only then
        return _encode_fast(_sanitize(obj)).encode()


_POSE = (b'{"timestamp":{"sec":%d,"nsec":%d},"frame_id":"inertial",'
         b'"pose":{"position":{"x":0.0,"y":0.0,"z":0.0},"orientation":{"x":%s,"y":%s,"z":%s,"w":%s}}}')


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _log_level(level: Any, kind: Any) -> int:
    if isinstance(level, int) and 0 <= level <= 5:
        return level
    if isinstance(level, str) and level.upper() in MS.LOG_LEVELS:
        return MS.LOG_LEVELS[level.upper()]
    if level is not None and str(level).upper() == "WARN":
        return 3
    return MS.LOG_LEVELS["WARNING" if kind == "raise" else "INFO"]



def can_raw_message(frame: CanFrame, rx_time_ns: int) -> bytes:
    """The ``/raw/can`` message of one frame (JSON): receive time, id, flags, data as base64; ``is_error_frame``
    only on error frames."""
    msg = {"rx_time_ns": rx_time_ns, "arbitration_id": frame.arbitration_id, "is_extended_id": frame.is_extended_id,
           "is_fd": frame.is_fd, "bitrate_switch": frame.bitrate_switch}
    if frame.is_error_frame:  # the key only on error frames: every other frame's record stays as it was
        msg["is_error_frame"] = True
    msg["data"] = base64.b64encode(frame.data).decode("ascii")
    return _encode_fast(msg).encode()

class Recorder:
    """Writes one run to an MCAP file. Use as a context manager or call ``close()``.

    ``transport``: ``"mavlink"`` or ``"can"`` (which raw channel is set up front; the other is added if it appears).
    ``metadata``: name -> {key: value} records (non-string values are stored as JSON text).
    ``attachments``: ``(name, media_type, data)``, e.g. ``("dialect.xml", "application/xml", xml_bytes)``.
    ``chunk_interval_s``: log time a chunk may span before it is closed (s). ``chunk_size``: bytes, likewise.
    ``force``: overwrite an existing file; otherwise ``FileExistsError``.
    ``threaded``: compress and write each closed chunk on a writer thread (zstd releases the GIL), in order — the
    same file byte for byte; for runs whose chunks are large (a recorded file's), where the hand-over is rare.
    ``fast``: write the file with ``gse.recording.chunk_builder.McapWriter`` (messages queued as tuples, a chunk's records
    packed in one pass when it closes, zstd at ``chunk_builder.ZSTD_LEVEL``); False: with mcap's ``Writer``, message
    by message (the same records; zstd at mcap's level, 3; no writer thread).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        transport: str,
        metadata: dict[str, dict[str, str]] | None = None,
        attachments: list[tuple[str, str, bytes]] | None = None,
        chunk_interval_s: float = 1.0,
        chunk_size: int = 1024 * 1024,
        force: bool = False,
        fast: bool = True,
        threaded: bool = False,
    ) -> None:
        if transport not in ("mavlink", "can"):
            raise ValueError(f"transport must be 'mavlink' or 'can', not {transport!r}")
        if chunk_interval_s <= 0:
            raise ValueError("chunk_interval_s must be > 0")
        self.path = os.fspath(path)
        self.transport = transport
        try:
            self._stream = open(self.path, "wb" if force else "xb")
        except FileExistsError:
            raise FileExistsError(f"{self.path} exists; refusing to overwrite it (use --force)") from None
        try:
            self._setup(metadata, attachments, chunk_size, chunk_interval_s, fast, threaded)
        except BaseException:  # e.g. a metadata value that is not JSON-able: leave no half-written file
            if isinstance(getattr(self, "_writer", None), McapWriter):
                self._writer.stop()
            self._stream.close()
            os.unlink(self.path)
            raise

    def _setup(self, metadata, attachments, chunk_size: int, chunk_interval_s: float, fast: bool,
               threaded: bool) -> None:
        transport = self.transport
        self.fast_path = bool(fast)
        if fast:
            self._writer = McapWriter(self._stream, chunk_size=chunk_size, threaded=threaded)
            self._queue = self._writer.queue  # (channel id, sequence, log time, publish time, data) of the open chunk
            self._finalize = self._writer.close_chunk  # the size rule's close, as Writer.add_message's
        else:
            self._writer = Writer(self._stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            self._queue = None
            self._finalize = None
        self._chunk_size = chunk_size
        # closes the open chunk and flushes the stream to the OS (mcap >= 1.6; threaded, the writer thread flushes)
        self._close_chunk = self._writer.flush
        self._writer.start(profile="", library="gse.recorder")
        self._interval_ns = int(chunk_interval_s * 1e9)
        self._queued = 0  # bytes of the open chunk's records, as mcap's writer counts them (fast path)
        self._chunk_t0: int | None = None  # log time of the first message of the open chunk
        self._closed = False
        self._live = None  # a live stream (attach_live), else None
        self._schema_ids: dict[str, int] = {}
        self._schemas: dict[str, tuple[str, bytes]] = {}  # topic -> (schema name, schema bytes) as registered
        self._channels: dict[str, int] = {}  # topic -> channel id
        self._counts: dict[str, int] = {}
        self._getters = {}  # sample type -> (topic, field names, attrgetter)
        now = time.time_ns()
        info = {
            "transport": transport,
            "chunk_interval_s": repr(chunk_interval_s),
            "schema_version": MS.SCHEMA_VERSION,
            "start_time_ns": str(now),
        }
        self._writer.add_metadata("gse.recorder", info)
        for name, rec in (metadata or {}).items():
            self._writer.add_metadata(name, {str(k): v if isinstance(v, str) else encode_json(v).decode()
                                             for k, v in rec.items()})
        for name, media_type, data in attachments or ():
            self._writer.add_attachment(create_time=now, log_time=now, name=name, media_type=media_type,
                                        data=bytes(data))
        for topic in (f"/raw/{transport}", "/payload/gyro", "/payload/acs_attitude", "/payload/estimate",
                      "/payload/estimate/pose", "/payload/acs_attitude/pose", "/payload/status",
                      "/reference/estimate", "/reference/estimate/pose", "/monitor/metrics", "/monitor/events",
                      "/monitor/log", "/link/stats"):
            self._channel(topic)

    # -- plumbing -------------------------------------------------------------------------------------------------

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            schema = MS.TOPICS[topic]
            name = schema["title"]
            sid = self._schema_ids.get(name)
            data = json.dumps(schema, ensure_ascii=False).encode()
            if sid is None:
                sid = self._writer.register_schema(name=name, encoding="jsonschema", data=data)
                self._schema_ids[name] = sid
            cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            if self._queue is not None:  # the records are in the open chunk (which they may have closed)
                self._queued = self._writer.chunk_bytes
            self._channels[topic] = cid
            self._counts[topic] = 0
            self._schemas[topic] = (name, data)
            if self._live is not None:
                self._live.add_channel(topic, cid, name, data)
        return cid

    def attach_live(self, sink) -> None:
        """Hand every channel and message this recorder writes to ``sink`` as well (``gse.reporting.foxglove_live``: the live
        Foxglove stream), so the stream carries the MCAP's topics, schemas and message bytes and no second mapping
        exists: ``sink.add_channel(topic, channel_id, schema_name, schema_bytes)`` for each channel registered so far
        and each one registered later, ``sink.publish(topic, log_time_ns, data)`` after each message ``_write``
        records, ``sink.publish_block(cids, log_ns, data, lens, parts)`` after each block ``write_block`` /
        ``write_parts`` records. Without a sink the per-message path is the class's own ``_write``, untouched."""
        if self._live is not None:
            raise ValueError("a live stream is attached already")
        self._live = sink
        for topic, cid in self._channels.items():
            sink.add_channel(topic, cid, *self._schemas[topic])
        write = Recorder._write

        def write_live(topic: str, log_time_ns: int, data: bytes, publish_time_ns: int) -> None:
            write(self, topic, log_time_ns, data, publish_time_ns)
            sink.publish(topic, log_time_ns, data)

        self._write = write_live  # the instance's: every record method calls self._write

    def _write(self, topic: str, log_time_ns: int, data: bytes, publish_time_ns: int) -> None:
        if self._closed:
            raise ValueError(f"recorder for {self.path} is closed")
        cid = self._channels.get(topic) or self._channel(topic)
        t0 = self._chunk_t0
        if t0 is None:
            self._chunk_t0 = log_time_ns
        elif log_time_ns - t0 >= self._interval_ns:
            self._close_chunk()
            self._queued = self._open_bytes()
            self._chunk_t0 = log_time_ns
        if publish_time_ns < 0:  # a payload clock before its epoch: MCAP times are unsigned
            publish_time_ns = 0
        n = self._counts[topic]
        self._counts[topic] = n + 1
        q = self._queue
        if q is None:
            self._add_message(cid, log_time_ns, data, publish_time_ns, n & 0xFFFFFFFF)
            return
        q.append((cid, n & 0xFFFFFFFF, log_time_ns, publish_time_ns, data))
        self._queued += MESSAGE_HEAD + len(data)
        if self._queued > self._chunk_size:  # as Writer.add_message: close a chunk once it is over chunk_size
            self._finalize()
            self._queued = 0

    def _open_bytes(self) -> int:
        """Bytes of the open chunk's records right after a close: 0, or (a chunk without a message is not closed)
        the Schema and Channel records it holds."""
        return self._writer.chunk_bytes if self._queue is not None else 0

    def _add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        self._writer.add_message(channel_id=channel_id, log_time=log_time, data=data, publish_time=publish_time,
                                 sequence=sequence)

    def _pose(self, topic: str, q, log_time_ns: int, publish_time_ns: int) -> None:
        """A ``foxglove.PoseInFrame`` of the body in ``inertial`` (orientation: ``mcap_schemas.foxglove_orientation``,
        whose x, y, z, w are q1..q4 as they are). The four numbers are formatted by the JSON encoder in one call and
        put in the template: the same bytes as ``encode_json`` of the whole message (tests/test_recorder.py)."""
        if _orjson is not None:
            try:
                x, y, z, w = _orjson.dumps(q, option=_ORJSON_OPTS)[1:-1].split(b",")
            except (TypeError, ValueError):
                pass
            else:
                self._write(topic, log_time_ns, _POSE % (log_time_ns // 1_000_000_000, log_time_ns % 1_000_000_000,
                                                         x, y, z, w), publish_time_ns)
                return
        o = MS.foxglove_orientation([float(v) for v in q])
        data = encode_json({"timestamp": _stamp(log_time_ns), "frame_id": "inertial",
                            "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": o}})
        self._write(topic, log_time_ns, data, publish_time_ns)

    # -- public API -----------------------------------------------------------------------------------------------

    def raw(self, received: Received, log_time_ns: int | None = None) -> None:
        """Record one raw unit on ``/raw/mavlink`` or ``/raw/can`` at its receive time (byte-exact, base64), or at
        ``log_time_ns`` when given (the station's, for a receive time out of MCAP's range; the message keeps the
        unit's own ``rx_time_ns``)."""
        raw = received.raw
        t = received.rx_time_ns
        at = t if log_time_ns is None else log_time_ns
        if isinstance(raw, CanFrame):
            self._write("/raw/can", at, can_raw_message(raw, t), at)
            return
        if type(t) is int:  # the common case, formatted directly (same bytes as the JSON encoder: base64
            # text needs no escaping, an int prints as %d)
            self._write("/raw/mavlink", at, b'{"rx_time_ns":%d,"data":"%s"}' % (t, base64.b64encode(raw)), at)
            return
        msg = {"rx_time_ns": t, "data": base64.b64encode(raw).decode("ascii")}
        self._write("/raw/mavlink", at, _encode_fast(msg).encode(), at)

    def sample(self, sample, log_time_ns: int) -> None:
        """Record a typed sample on its topic (``mcap_schemas.SAMPLE_TOPICS``); attitudes also as PoseInFrame.

        ``OnboardEstimate`` → ``/payload/estimate`` + ``/payload/estimate/pose``; ``AcsAttitude`` →
        ``/payload/acs_attitude`` + ``/payload/acs_attitude/pose``. ``TypeError`` for anything else.
        """
        cls = type(sample)
        g = self._getters.get(cls)
        if g is None:
            if cls not in MS.SAMPLE_TOPICS:
                raise TypeError(f"not a sample type: {cls.__name__}")
            names = tuple(cls.__dataclass_fields__)
            getter = operator.attrgetter(*names)
            pose = {"OnboardEstimate": "/payload/estimate/pose", "AcsAttitude": "/payload/acs_attitude/pose"}
            tfield = "time_us" if "time_us" in names else "acs_time_us" if "acs_time_us" in names else None
            g = (MS.SAMPLE_TOPICS[cls][0], names, getter, pose.get(cls.__name__), tfield)
            self._getters[cls] = g
        topic, names, getter, pose_topic, tfield = g
        pub = getattr(sample, tfield) * 1000 if tfield else log_time_ns
        if _orjson is not None:  # orjson writes a dataclass as the object of its fields, in field order
            try:
                data = _orjson.dumps(sample, option=_ORJSON_OPTS)
            except TypeError:
                data = encode_json(dict(zip(names, getter(sample))))
        else:
            data = encode_json(dict(zip(names, getter(sample))))
        self._write(topic, log_time_ns, data, pub)
        if pose_topic:
            self._pose(pose_topic, sample.q, log_time_ns, pub)

    def reference(self, d: dict, log_time_ns: int) -> None:
        """Record a reference-MEKF estimate (``time_us``, ``q``, ``bias``, ``cov``, ``nis``, ...) and its pose."""
        pub = int(d["time_us"]) * 1000 if "time_us" in d else log_time_ns
        self._write("/reference/estimate", log_time_ns, encode_json(d), pub)
        q = d.get("q")
        if q is not None:
            self._pose("/reference/estimate/pose", q, log_time_ns, pub)

    def metrics(self, d: dict, log_time_ns: int) -> None:
        """Record one set of monitor metrics on ``/monitor/metrics``."""
        pub = int(d["time_us"]) * 1000 if "time_us" in d else log_time_ns
        self._write("/monitor/metrics", log_time_ns, encode_json(d), pub)

    def event(self, d: dict, log_time_ns: int) -> None:
        """Record a monitor event on ``/monitor/events`` and as a ``foxglove.Log`` line on ``/monitor/log``
        (``event_records``)."""
        for topic, data, pub in event_records(d, log_time_ns):
            self._write(topic, log_time_ns, data, pub)

    def link_stats(self, d: dict, log_time_ns: int) -> None:
        """Record a ``LinkStats.as_dict()`` snapshot on ``/link/stats``."""
        self._write("/link/stats", log_time_ns, encode_json(d), log_time_ns)

    def channel_id(self, topic: str) -> int:
        """The channel id of ``topic`` for ``write_block``, registered now if it is not yet, as ``_write`` does
        at a topic's first message. Registering writes the Channel record into the open chunk at that point, so a
        file equals the per-message one only if a topic not registered at start-up (``/raw/can`` on a MAVLink
        recorder) gets its id where its first message would have come."""
        if self._closed:
            raise ValueError(f"recorder for {self.path} is closed")
        return self._channel(topic)

    def write_block(self, cids, log_ns, pub_ns, data, lens, _parts=None) -> None:
        """Record a block of ready messages: message j (channel ``cids[j]``, from ``channel_id``; log and publish
        times ``log_ns[j]``, ``pub_ns[j]`` (ns); the next ``lens[j]`` bytes of ``data``, u8) has exactly the effect
        of ``_write(topic_j, log_ns[j], data_j, pub_ns[j])`` one by one: the same per-topic counts and sequence
        numbers, chunk closes by log time and by size at the same messages, publish times below 0 written as 0 —
        the same file, byte for byte. The sequence numbers and the closes are worked out in one compiled pass
        (``block_record.block_plan``); the messages between two closes go to the chunk builder as arrays
        (``McapWriter.add_packed``). Without the fast path, the per-message loop.

        Checked before anything is written (ValueError): a closed recorder, arrays of one length, ``data`` of
        ``lens.sum()`` bytes, known channel ids, log times in 0..2**63-1. If the file write fails part way (an
        OS error in a chunk close) the counts already include the whole block."""
        import numpy as np

        from gse.recording.block_record import block_plan

        if self._closed:
            raise ValueError(f"recorder for {self.path} is closed")
        cid, log, pub, ln = (np.asarray(a) for a in (cids, log_ns, pub_ns, lens))
        parts = _parts  # (datas, offs, which, row) from write_parts: the records come from the parts
        buf = np.asarray(data) if parts is None else None
        if not (cid.ndim == log.ndim == pub.ndim == ln.ndim == 1
                and cid.shape[0] == log.shape[0] == pub.shape[0] == ln.shape[0]):
            raise ValueError("write_block: cids, log_ns, pub_ns and lens must be 1-D of the same length")
        n = cid.shape[0]
        if n == 0:
            return
        if any(a.dtype.kind not in "iu" for a in (cid, log, pub, ln)) or (
                buf is not None and (buf.dtype != np.uint8 or buf.ndim != 1)):
            raise ValueError("write_block: integer cids, log_ns, pub_ns, lens and uint8 data")
        if ln.min() < 0 or (buf is not None and int(ln.sum()) != buf.shape[0]):
            raise ValueError("write_block: data must be exactly the messages' bytes (len(data) == lens.sum())")
        if log.min() < 0 or int(log.max()) >= 1 << 63:
            raise ValueError("write_block: log times must be in 0..2**63-1 ns")
        topics = {c: t for t, c in self._channels.items()}
        known = np.zeros(max(topics) + 1, dtype=bool)
        known[list(topics)] = True
        if cid.min() < 0 or int(cid.max()) >= known.shape[0] or not known[cid].all():
            raise ValueError("write_block: a channel id the recorder has not registered (use channel_id)")
        t0 = self._chunk_t0
        writer = self._writer
        if self._queue is None or (t0 is not None and not 0 <= t0 < 1 << 63):
            if buf is None:  # the per-message loop needs the messages themselves
                from gse.recording.block_record import assemble

                buf, _ = assemble(list(zip(parts[0], parts[1])), parts[2], parts[3])
            ends = np.cumsum(ln).tolist()
            starts = [0] + ends[:-1]
            for c, lg, p, s, e in zip(cid.tolist(), log.tolist(), pub.tolist(), starts, ends):
                self._write(topics[c], lg, bytes(buf[s:e]), p)
            return
        cid = cid.astype(np.uint16)
        log = log.astype(np.int64)
        ln = ln.astype(np.int64)
        counts = np.zeros(known.shape[0], dtype=np.int64)
        for c, t in topics.items():
            counts[c] = self._counts[t]
        seqs, at, kind, has_t0, t1, queued = block_plan(
            cid, log, ln, counts, t0 is not None, 0 if t0 is None else t0, self._queued, writer.chunk_messages == 0,
            min(self._interval_ns, (1 << 63) - 1), min(self._chunk_size, (1 << 63) - 1), MESSAGE_HEAD)
        for c, t in topics.items():
            self._counts[t] = int(counts[c])
        log = log.astype(np.uint64)
        pub = np.maximum(pub, 0).astype(np.uint64)  # a payload clock before its epoch: MCAP times are unsigned
        if parts is None:
            off = np.zeros(n + 1, dtype=np.int64)
            np.cumsum(ln, out=off[1:])
        a = 0
        for k, what in zip(at.tolist() + [n], kind.tolist() + [-1]):
            if k > a:
                if parts is None:
                    writer.add_packed(cid[a:k], seqs[a:k], log[a:k], pub[a:k], buf[off[a]:off[k]], ln[a:k])
                else:
                    writer.add_parts(cid[a:k], seqs[a:k], log[a:k], pub[a:k], ln[a:k], parts[0], parts[1],
                                     parts[2][a:k], parts[3][a:k])
                a = k
            if what == 0:
                self._close_chunk()
            elif what == 1:
                self._finalize()
        self._chunk_t0 = int(t1) if has_t0 else None
        self._queued = int(queued)
        if self._live is not None:  # the per-message loop above published through _write already
            self._live.publish_block(cid, log, buf, ln, parts)

    def write_parts(self, cids, log_ns, pub_ns, parts, which, row) -> None:
        """``write_block`` of messages that are rows of rendered parts (``gse.recording.block_record``: a list of
        ``(data u8, offsets int64)``): message j is row ``row[j]`` of part ``which[j]``. The records are packed
        straight from the parts (``McapWriter.add_parts``) — no assembled copy of the messages; the same
        file as ``write_block(cids, log_ns, pub_ns, *block_record.assemble(parts, which, row))``."""
        import numpy as np

        from gse.recording.block_record import part_lengths

        def arr(a, dtype):  # one array type for every part (a read-only one would be a second type)
            a = np.ascontiguousarray(a, dtype=dtype)
            return a if a.flags.writeable else a.copy()

        datas = tuple(arr(d, np.uint8) for d, _ in parts)
        offs = tuple(arr(o, np.int64) for _, o in parts)
        which = np.ascontiguousarray(which, dtype=np.int64)
        row = np.ascontiguousarray(row, dtype=np.int64)
        lens = part_lengths(offs, which, row)  # checks every (which, row)
        self.write_block(cids, log_ns, pub_ns, None, lens, _parts=(datas, offs, which, row))

    def add_metadata(self, name: str, record: dict) -> None:
        """Add a metadata record during the run (e.g. the run's result at its end); values as in ``metadata``."""
        if not self._closed:  # after the chunks closed so far (McapWriter waits for its writer thread)
            self._writer.add_metadata(name, {str(k): v if isinstance(v, str) else encode_json(v).decode()
                                             for k, v in record.items()})

    def flush(self) -> None:
        """Close the open chunk now and flush to the OS (e.g. from a live display timer when data is sparse)."""
        if not self._closed:
            self._close_chunk()
            self._queued = self._open_bytes()
            self._chunk_t0 = None

    @property
    def counts(self) -> dict[str, int]:
        """Messages written so far, per topic (every registered topic, zeros included)."""
        return dict(self._counts)

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Finish the file (last chunk, indexes, summary, footer) and close it. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            if self._queue is not None:
                self._writer.stop()  # the writer thread, the chunk indexes' temporary file
            self._stream.close()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
