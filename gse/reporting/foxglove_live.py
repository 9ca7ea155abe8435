"""The live Foxglove stream of a run (``gse live`` / ``gse replay --foxglove [HOST:]PORT``).

A Foxglove WebSocket server (the ``foxglove-sdk`` package's, ``foxglove.start_server``) that serves the run as it
is recorded: the same topics, the same JSON schemas (schema encoding ``jsonschema``, message encoding ``json``) and
the same messages, byte for byte, at the same log times as ``run.mcap`` — so ``docs/foxglove-layout.json`` shows a
live run exactly as it shows the file.

One implementation: nothing here maps topics to schemas or samples to JSON. The recorder hands this sink each
channel as it registers it in the MCAP (topic, schema name, the schema bytes it writes) and each message after it
has recorded it (``gse.recording.recorder.Recorder.attach_live``); the stream is a second destination of the recorder's
records, not a second writer.

Cost: without ``--foxglove`` nothing of this module runs and the recorder's per-message path is unchanged (the
hook replaces ``Recorder._write`` on the instance only when a stream is attached; the block path checks one
attribute per batch). With it, a message goes to the SDK (``BaseChannel.log``: the SDK drops it at once for a
channel no client subscribes to) and, on the block path, only the messages of channels a client subscribes to are
cut out of the batch; the SDK queues them per client (``message_backlog_size``; a client too slow for the rate
loses the oldest data messages, the recording never does). docs/performance.md has the figures.

Network: binds 127.0.0.1 unless another host is named.
"""

from __future__ import annotations

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
#: Data messages the SDK queues per client before it drops the oldest (its default is 1024: about 0.1 s of a
#: replay at max speed).
BACKLOG = 1 << 16


class LiveStreamError(Exception):
    """The stream's address is unusable (bad form, port taken, host unknown)."""


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` → ``(host, port)``; the host defaults to 127.0.0.1 (loopback). ``[::1]:PORT`` for IPv6."""
    text = text.strip()
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = DEFAULT_HOST, text
    host = host.strip("[]") or DEFAULT_HOST
    try:
        p = int(port)
    except ValueError:
        raise LiveStreamError(f"--foxglove: expected [HOST:]PORT, got {text!r}") from None
    if not 0 <= p <= 65535:
        raise LiveStreamError(f"--foxglove: port {p} is not in 0..65535")
    return host, p


class FoxgloveLive:
    """A running Foxglove WebSocket server fed by a ``Recorder`` (``Recorder.attach_live``). ``port`` 0 picks a
    free port (``self.port`` is the one bound). ``stop()`` (or the context manager) closes it."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, name: str = "gse",
                 backlog: int = BACKLOG) -> None:
        import foxglove

        self._fx = foxglove
        self._ctx = foxglove.Context()  # our own context: nothing logged elsewhere in the process reaches it
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx,
                                                message_backlog_size=backlog)
        except RuntimeError as e:  # FoxgloveError: bind failed, unknown host
            raise LiveStreamError(f"--foxglove {host}:{port}: {e}") from None
        self.host = host
        self.port = self.server.port
        self._channels: dict[str, object] = {}  # topic -> foxglove Channel (kept: closing it unadvertises)
        self._by_topic: dict[str, object] = {}  # topic -> its BaseChannel
        self._by_cid: dict[int, object] = {}  # the recorder's channel id -> BaseChannel
        self.published = 0  # messages handed to the SDK

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    # -- what the recorder calls -------------------------------------------------------------------------------

    def add_channel(self, topic: str, channel_id: int, schema_name: str, schema_data: bytes) -> None:
        """Advertise ``topic`` with the MCAP channel's schema (the same name and bytes) and message encoding."""
        fx = self._fx
        ch = fx.Channel(topic, schema=fx.Schema(name=schema_name, encoding="jsonschema", data=schema_data),
                        message_encoding="json", context=self._ctx)
        self._channels[topic] = ch
        self._by_topic[topic] = ch.base
        self._by_cid[channel_id] = ch.base

    def publish(self, topic: str, log_time_ns: int, data: bytes) -> None:
        """One recorded message (its JSON bytes, its log time)."""
        self._by_topic[topic].log(data, log_time_ns)
        self.published += 1

    def publish_block(self, cids, log_ns, data, lens, parts) -> None:
        """The messages of one ``Recorder.write_block`` / ``write_parts`` call: message j on channel ``cids[j]`` at
        ``log_ns[j]``, its bytes the next ``lens[j]`` of ``data`` — or, for ``write_parts`` (``data`` None), row
        ``parts[3][j]`` of rendered part ``parts[2][j]``. Only channels a client subscribes to are cut out."""
        import numpy as np

        by = self._by_cid
        cids = np.asarray(cids)
        wanted = [c for c in np.unique(cids).tolist() if by[c].has_sinks()]
        if not wanted:
            return
        if data is None:
            from gse.recording.block_record import assemble

            data, lens = assemble(list(zip(parts[0], parts[1])), parts[2], parts[3])
        lens = np.asarray(lens, dtype=np.int64)
        ends = np.cumsum(lens)
        starts = ends - lens
        blob = np.asarray(data, dtype=np.uint8)[:int(ends[-1]) if ends.shape[0] else 0].tobytes()
        pick = np.flatnonzero(np.isin(cids, wanted)) if len(wanted) < len(by) else np.arange(cids.shape[0])
        log_ns = np.asarray(log_ns)
        for c, t, s, e in zip(cids[pick].tolist(), log_ns[pick].tolist(), starts[pick].tolist(),
                              ends[pick].tolist()):
            by[c].log(blob[s:e], t)
        self.published += int(pick.shape[0])

    # -- life ----------------------------------------------------------------------------------------------------

    def stop(self) -> None:
        """Stop the server (clients see the connection close). Idempotent."""
        if self.server is not None:
            for ch in self._channels.values():
                ch.close()
            self.server.stop()
            self.server = None

    def __enter__(self) -> "FoxgloveLive":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def start(spec: str | None) -> FoxgloveLive | None:
    """The stream of a ``--foxglove [HOST:]PORT`` option (None: no option, no stream, nothing imported)."""
    if spec is None:
        return None
    host, port = parse_address(spec)
    return FoxgloveLive(host, port)
