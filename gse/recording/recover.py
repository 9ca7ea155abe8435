"""``gse recover BROKEN.mcap --out FIXED.mcap``: a valid, indexed MCAP from a truncated or damaged one.

A station killed mid-run (``kill -9``, power cut, full disk) leaves an MCAP without its summary and footer, usually
ending inside the chunk that was being written. The recorder closes a chunk every ``chunk_interval_s`` and flushes
it, so every chunk but the open one is complete on disk. ``recover`` streams the file front to back and writes a new
file (zstd-chunked, with chunk, message, metadata and attachment indexes, statistics and footer) holding:

- every message of every complete chunk whose CRC checks (a chunk that fails its CRC or does not decompress is
  skipped and counted; reading continues with the next record, whose position the chunk's length gives);
- every schema and channel found (in chunks or outside them); if the damaged file still has a readable summary
  section, its schemas and channels too, so messages after a damaged first chunk keep their channel;
- every complete metadata record and attachment;
- one extra metadata record ``gse.recover`` (source file, what was kept and skipped, where and why reading
  stopped).

Messages keep their channel topic, log time, publish time, sequence and bytes; channel and schema ids may be
renumbered. Reading stops at the first record that is cut or unreadable (the damaged tail); everything before it
is kept. Nothing in the file is evaluated: records are parsed by the mcap package, message data is copied as
bytes.

The output is written to ``FIXED.mcap.partial`` and renamed when complete; an existing output is refused unless
``--force``, and the output may never be the input.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field

from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from gse.recording.logread import MCAP_MAGIC


class RecoverError(Exception):
    """The input cannot be recovered (not MCAP, missing) or the output cannot be written. One-line message."""


@dataclass
class RecoverResult:
    """What ``recover`` kept and skipped."""

    source: str
    output: str
    messages: int = 0  # messages written
    chunks: int = 0  # complete chunks whose messages were kept
    damaged_chunks: int = 0  # chunks skipped (CRC mismatch, bad compression, bad records inside)
    orphan_messages: int = 0  # messages whose channel was never found (skipped)
    schemas: int = 0
    channels: int = 0
    metadata: int = 0
    attachments: int = 0
    truncated: bool = False  # the file did not end with a complete footer
    error: str | None = None  # why reading stopped early, or None
    bytes_in: int = 0  # size of the input file
    from_summary: bool = False  # schemas/channels were also taken from the input's summary section
    topics: dict = field(default_factory=dict)  # topic -> messages kept

    def as_dict(self) -> dict:
        return asdict(self)


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


class _Copier:
    """Copies records into a Writer, renumbering schema and channel ids."""

    def __init__(self, writer: Writer, res: RecoverResult) -> None:
        self.w = writer
        self.res = res
        self.schemas: dict[int, int] = {}  # old id -> new id
        self.schema_key: dict[tuple, int] = {}  # (name, encoding, data) -> new id
        self.channels: dict[int, int] = {}  # old id -> new id
        self.channel_key: dict[tuple, int] = {}
        self.topic_of: dict[int, str] = {}  # new channel id -> topic
        self.sequence: dict[int, int] = {}
        self.pending_channels: dict[int, Channel] = {}  # channels whose schema has not been seen yet

    def schema(self, s: Schema) -> None:
        if s.id in self.schemas or s.id == 0:
            return
        key = (s.name, s.encoding, bytes(s.data))
        new = self.schema_key.get(key)
        if new is None:
            new = self.w.register_schema(name=s.name, encoding=s.encoding, data=bytes(s.data))
            self.schema_key[key] = new
            self.res.schemas += 1
        self.schemas[s.id] = new
        for cid, ch in list(self.pending_channels.items()):
            if ch.schema_id == s.id:
                del self.pending_channels[cid]
                self.channel(ch)

    def channel(self, c: Channel) -> None:
        if c.id in self.channels:
            return
        if c.schema_id != 0 and c.schema_id not in self.schemas:
            self.pending_channels[c.id] = c  # its schema may still come (it should precede it; be lenient)
            return
        sid = self.schemas.get(c.schema_id, 0)
        key = (c.topic, c.message_encoding, sid, tuple(sorted(dict(c.metadata).items())))
        new = self.channel_key.get(key)
        if new is None:
            new = self.w.register_channel(topic=c.topic, message_encoding=c.message_encoding, schema_id=sid,
                                          metadata=dict(c.metadata))
            self.channel_key[key] = new
            self.topic_of[new] = c.topic
            self.res.channels += 1
        self.channels[c.id] = new

    def message(self, m: Message) -> None:
        cid = self.channels.get(m.channel_id)
        if cid is None:
            pending = self.pending_channels.pop(m.channel_id, None)
            if pending is not None:  # its schema never came: keep the channel without one
                self.channel(Channel(id=pending.id, topic=pending.topic, message_encoding=pending.message_encoding,
                                     schema_id=0, metadata=pending.metadata))
                cid = self.channels.get(m.channel_id)
        if cid is None:
            self.res.orphan_messages += 1
            return
        self.w.add_message(channel_id=cid, log_time=m.log_time, data=bytes(m.data), publish_time=m.publish_time,
                           sequence=m.sequence)
        self.res.messages += 1
        topic = self.topic_of[cid]
        self.res.topics[topic] = self.res.topics.get(topic, 0) + 1

    def record(self, r) -> None:
        if isinstance(r, Message):
            self.message(r)
        elif isinstance(r, Channel):
            self.channel(r)
        elif isinstance(r, Schema):
            self.schema(r)
        elif isinstance(r, Metadata):
            self.w.add_metadata(r.name, dict(r.metadata))
            self.res.metadata += 1
        elif isinstance(r, Attachment):
            self.w.add_attachment(create_time=r.create_time, log_time=r.log_time, name=r.name,
                                  media_type=r.media_type, data=bytes(r.data))
            self.res.attachments += 1
        # MessageIndex, ChunkIndex, Statistics, SummaryOffset ...: rebuilt by the writer


def _summary_records(path: str):
    """Schemas and channels of the input's summary section, if it has a readable one (else nothing)."""
    try:
        with open(path, "rb") as f:
            summary = SeekingReader(f).get_summary()
    except Exception:  # noqa: BLE001 - no footer or a damaged summary: nothing to add
        return [], []
    if summary is None:
        return [], []
    return list(summary.schemas.values()), list(summary.channels.values())


def recover(src: str | os.PathLike, dst: str | os.PathLike, *, force: bool = False,
            progress=None) -> RecoverResult:
    """Write a valid, indexed copy of what can be read from ``src`` to ``dst`` (see the module docstring).

    ``progress(done, total)``, if given, is called with the input bytes read so far and the input size: after
    each top-level record (a chunk, typically) and once at the end with ``done == total``."""
    src, dst = os.fspath(src), os.fspath(dst)
    if not os.path.isfile(src):
        raise RecoverError(f"{src}: no such file")
    if os.path.exists(dst):
        if os.path.samefile(src, dst):
            raise RecoverError(f"{dst} is the input; write the recovered log to another file")
        if not force:
            raise RecoverError(f"{dst} exists; refusing to overwrite it (use --force)")
        if os.path.isdir(dst):
            raise RecoverError(f"{dst} is a directory")
    size = os.path.getsize(src)
    with open(src, "rb") as f:
        head = f.read(len(MCAP_MAGIC))
    if head != MCAP_MAGIC and not (len(head) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(head)):
        raise RecoverError(f"{src}: not an MCAP file (bad magic)")
    res = RecoverResult(source=src, output=dst, bytes_in=size)
    tmp = dst + ".partial"
    try:
        out = open(tmp, "wb")
    except OSError as e:
        raise RecoverError(f"cannot write {tmp}: {e.strerror or e}") from None
    try:
        writer = Writer(out, compression=CompressionType.ZSTD)
        profile, library = "", "gse.recover"
        copier = None
        ended = footer = False
        with open(src, "rb") as f:
            if head != MCAP_MAGIC:
                res.truncated, res.error = True, "file ends inside the MCAP magic"
                reader = None
            else:
                reader = StreamReader(f, emit_chunks=True, record_size_limit=max(size, 1))
            it = reader.records if reader is not None else iter(())
            while True:
                try:
                    record = next(it)
                except StopIteration:
                    break
                except Exception as e:  # noqa: BLE001 - the damaged tail: cut record, bad length, bad opcode ...
                    res.truncated = True
                    res.error = f"unreadable record (file position {f.tell()} of {size}): {_one_line(e)}"
                    break
                if progress is not None:
                    progress(f.tell(), size)
                if isinstance(record, Header):
                    profile = record.profile
                    library = f"gse.recover (from {record.library})" if record.library else "gse.recover"
                    continue
                if copier is None:
                    writer.start(profile=profile, library=library)
                    copier = _Copier(writer, res)
                    schemas, channels = _summary_records(src)
                    res.from_summary = bool(schemas or channels)
                    for s in schemas:
                        copier.schema(s)
                    for c in channels:
                        copier.channel(c)
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except Exception as e:  # noqa: BLE001 - CRC mismatch, bad compression, cut inner record
                        res.damaged_chunks += 1
                        if res.error is None:
                            res.error = f"damaged chunk skipped: {_one_line(e)}"
                        continue
                    res.chunks += 1
                    for r in inner:
                        copier.record(r)
                elif isinstance(record, Footer):
                    footer = True
                    break
                elif isinstance(record, DataEnd) or ended:
                    ended = True  # the rest is the summary section, rebuilt by the writer: only read to its end
                else:
                    copier.record(record)
        if not footer and not res.truncated:
            res.truncated = True
            res.error = res.error or "no footer record"
        if ended and res.truncated and res.error and res.error.startswith("unreadable"):
            res.error = "summary section cut (data section complete): " + res.error
        if copier is None:
            writer.start(profile=profile, library=library)
        writer.add_metadata("gse.recover", {
            "source": os.path.basename(src),
            "messages": str(res.messages),
            "chunks": str(res.chunks),
            "damaged_chunks": str(res.damaged_chunks),
            "orphan_messages": str(res.orphan_messages),
            "truncated": str(res.truncated).lower(),
            "error": res.error or "",
        })
        writer.finish()
        out.close()
        os.replace(tmp, dst)
        if progress is not None:
            progress(size, size)
    except BaseException:
        out.close()
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    return res
