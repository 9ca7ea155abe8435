"""Reading the recorder's MCAP logs back: raw units for re-decoding, JSON messages, metadata, attachments.

Every reader streams the file front to back (mcap ``StreamReader``), so it needs neither the summary nor the
footer: a log cut by a crash or a full disk is read up to its last complete record (chunk), and the damaged tail is
reported — ``truncated`` True and ``error`` the reason — instead of raised. Chunk CRCs are checked; a chunk that
fails its CRC ends the read the same way. Memory stays bounded by one chunk.

Only JSON is parsed (``json.loads``) and base64 decoded; nothing from a log is evaluated or unpickled.
A file that is not MCAP at all (wrong magic) raises ``LogReadError`` and a missing one ``OSError``, both when the
iterator is made (not at its first item).
"""

from __future__ import annotations

import base64
import json
import os
from dataclasses import dataclass, field
from typing import Callable, Generic, Iterator, TypeVar

from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, Metadata, Message, Schema
from mcap.stream_reader import MAGIC_SIZE, StreamReader, breakup_chunk

from decoders.source import CanFrame, Received

MCAP_MAGIC = b"\x89MCAP0\r\n"
RAW_TOPICS = {"/raw/mavlink": "mavlink", "/raw/can": "can"}

T = TypeVar("T")


class LogReadError(Exception):
    """The file is not an MCAP log (one-line reason)."""


@dataclass
class LogAttachment:
    """An attachment as stored: ``log_time``/``create_time`` ns since the Unix epoch."""

    name: str
    media_type: str
    data: bytes
    log_time: int
    create_time: int


@dataclass
class LogInfo:
    """What ``read_info`` found in a log (all of it, without decoding messages)."""

    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[LogAttachment] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)  # topic -> messages in complete chunks
    schemas: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    chunks: int = 0  # complete chunks read
    truncated: bool = False
    error: str | None = None


def check_magic(path: str) -> bool:
    """True if the file starts with the MCAP magic, False if it ends inside it; ``LogReadError`` otherwise."""
    with open(path, "rb") as f:
        head = f.read(MAGIC_SIZE)
    if head == MCAP_MAGIC:
        return True
    if len(head) < MAGIC_SIZE and MCAP_MAGIC.startswith(head):
        return False
    raise LogReadError(f"{path}: not an MCAP file (bad magic)")


def _records(path: str | os.PathLike, state) -> Iterator:
    """Every record of the file in order, chunks opened (CRC-checked); stops quietly at a damaged tail.

    ``state`` gets ``truncated``/``error`` set when the end was not a clean footer, and ``chunks`` counted.
    """
    path = os.fspath(path)
    if not check_magic(path):
        state.truncated, state.error = True, "file ends inside the MCAP magic"
        return
    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True)
        it = reader.records
        while True:
            try:
                record = next(it)
                if isinstance(record, Chunk):
                    inner = breakup_chunk(record, validate_crc=True)
                else:
                    inner = None
            except StopIteration:
                return
            except Exception as e:  # a damaged tail: EndOfFile, bad length, CRC, zstd error ...
                state.truncated = True
                state.error = f"{type(e).__name__}: {e}".rstrip(": ") if str(e) else type(e).__name__
                return
            if inner is None:
                yield record  # after a Footer the reader checks the closing magic; a cut there is caught above
            else:
                state.chunks += 1
                yield from inner


class LogIterator(Generic[T]):
    """An iterator over a log that records how it ended.

    After exhaustion: ``truncated`` (the file did not end in a complete footer, or a chunk was damaged),
    ``error`` (the reason, or None), ``chunks`` (complete chunks read), ``skipped`` (messages whose JSON did not
    parse, counted and skipped).
    """

    def __init__(self, path: str | os.PathLike, convert: Callable[[Channel, Message], T | None],
                 topics: set[str] | None) -> None:
        self.path = os.fspath(path)
        check_magic(self.path)  # a missing file or a non-MCAP file fails here, not at the first next()
        self.truncated = False
        self.error: str | None = None
        self.chunks = 0
        self.skipped = 0
        self._convert = convert
        self._topics = topics
        self._gen = self._run()

    def _run(self) -> Iterator[T]:
        channels: dict[int, Channel] = {}
        wanted: dict[int, bool] = {}
        topics = self._topics
        convert = self._convert
        for record in _records(self.path, self):
            if isinstance(record, Message):
                ok = wanted.get(record.channel_id)
                if ok is None:
                    ch = channels.get(record.channel_id)
                    if ch is None:
                        self.skipped += 1  # a message before its channel: not something we write
                        continue
                    ok = wanted[record.channel_id] = topics is None or ch.topic in topics
                if ok:
                    try:
                        out = convert(channels[record.channel_id], record)
                    except (ValueError, KeyError, TypeError, OverflowError):  # e.g. rx_time_ns 1e400
                        self.skipped += 1
                        continue
                    yield out
            elif isinstance(record, Channel):
                channels[record.id] = record
                wanted.pop(record.id, None)

    def __iter__(self) -> "LogIterator[T]":
        return self

    def __next__(self) -> T:
        return next(self._gen)


def _as_message(ch: Channel, m: Message) -> tuple[str, int, dict]:
    return ch.topic, m.log_time, json.loads(m.data)


def read_messages(path: str | os.PathLike, topics=None) -> LogIterator[tuple[str, int, dict]]:
    """``(topic, log_time_ns, message dict)`` for every message (of ``topics``, if given), in file order."""
    return LogIterator(path, _as_message, set(topics) if topics is not None else None)


def raw_to_received(topic: str, log_time_ns: int, d: dict) -> Received:
    """One ``/raw/*`` message dict back to a ``Received`` (``samples`` empty): the exact bytes or frame."""
    data = base64.b64decode(d["data"], validate=True)
    t = int(d.get("rx_time_ns", log_time_ns))
    if topic == "/raw/can":
        frame = CanFrame(arbitration_id=int(d["arbitration_id"]), data=data,
                         is_extended_id=bool(d["is_extended_id"]), is_fd=bool(d["is_fd"]),
                         bitrate_switch=bool(d["bitrate_switch"]),
                         is_error_frame=bool(d.get("is_error_frame", False)))
        return Received(rx_time_ns=t, transport="can", raw=frame, samples=[])
    return Received(rx_time_ns=t, transport=RAW_TOPICS[topic], raw=data, samples=[])


def _as_received(ch: Channel, m: Message) -> Received:
    return raw_to_received(ch.topic, m.log_time, json.loads(m.data))


def iter_raw(path: str | os.PathLike) -> LogIterator[Received]:
    """The raw units (``/raw/mavlink`` and ``/raw/can``) as ``Received`` with their receive times, in file order."""
    return LogIterator(path, _as_received, set(RAW_TOPICS))


def read_info(path: str | os.PathLike) -> LogInfo:
    """Metadata, attachments, per-topic message counts and schema names, and whether the file is truncated."""
    info = LogInfo()
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    for record in _records(path, info):
        if isinstance(record, Message):
            ch = channels.get(record.channel_id)
            if ch is not None:
                info.counts[ch.topic] = info.counts.get(ch.topic, 0) + 1
        elif isinstance(record, Channel):
            channels[record.id] = record
            info.counts.setdefault(record.topic, 0)
            sc = schemas.get(record.schema_id)
            info.schemas[record.topic] = sc.name if sc else ""
        elif isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Metadata):
            info.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Attachment):
            info.attachments.append(LogAttachment(record.name, record.media_type, bytes(record.data),
                                                  record.log_time, record.create_time))
    return info


def _from_summary(path: str | os.PathLike, what: str):
    """Metadata or attachments through the summary index (fast on a long, intact log); None if there is none."""
    try:
        with open(path, "rb") as f:
            reader = SeekingReader(f)
            if reader.get_summary() is None:
                return None
            if what == "metadata":
                return {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            return [LogAttachment(a.name, a.media_type, bytes(a.data), a.log_time, a.create_time)
                    for a in reader.iter_attachments()]
    except Exception:  # no footer / damaged summary: fall back to the streaming pass
        return None


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """Metadata records by name (from the summary index when intact, else by streaming; see ``read_info``)."""
    found = _from_summary(path, "metadata")
    return found if found is not None else read_info(path).metadata


def read_attachments(path: str | os.PathLike) -> list[LogAttachment]:
    """Attachments in file order (from the summary index when intact, else by streaming; see ``read_info``)."""
    found = _from_summary(path, "attachments")
    return found if found is not None else read_info(path).attachments
