"""Connection strings -> sources, in the style of pymavlink's ``mavutil.mavlink_connection``.

See ``describe_links()`` for the forms. Network sources bind/connect to 127.0.0.1 unless the string names
another host.
"""

from __future__ import annotations

import os

from .source import Source, SourceError

_CAN_FILE_SUFFIXES = (".log", ".asc", ".blf")
DEFAULT_BAUD = 115200
#: MAVLink system/component id the station sends its uplink (stimulus, filter reset) from: a ground station.
STATION_SYSTEM_ID = 255
STATION_COMPONENT = 190


def describe_links() -> str:
    """Help text listing every connection-string form ``open_source`` accepts."""
    return """\
MAVLink links and files:
  udpin:HOST:PORT     listen for UDP datagrams (udpin:PORT binds 127.0.0.1; replies go to the last sender)
  udpout:HOST:PORT    send UDP datagrams to HOST:PORT and receive its replies
  tcp:HOST:PORT       TCP client
  tcpin:HOST:PORT     TCP server (one client at a time)
  serial:DEV:BAUD     serial port, e.g. serial:/dev/ttyUSB0:115200 (also DEV,BAUD or just DEV at 115200)
  FILE.tlog           MAVLink telemetry log (MAVProxy/mavlogdump format)
CAN buses and files:
  can:INTERFACE:CHANNEL   python-can bus, e.g. can:virtual:chan0, can:socketcan:can0
  FILE.log|.asc|.blf      candump log, Vector ASC or BLF recording"""


def host_port(rest: str, spec: str) -> tuple[str, int]:
    """``(host, port)`` of the ``HOST:PORT`` (or ``PORT``) part ``rest`` of the link ``spec``; the host defaults to
    127.0.0.1. SourceError (one line, naming ``spec``) for a port that is not a number in 0..65535."""
    host, sep, port = rest.rpartition(":")
    if not sep:
        host, port = "", rest
    try:
        number = int(port)
    except ValueError:
        raise SourceError("bad port in %r (expected HOST:PORT)" % spec) from None
    if not 0 <= number <= 65535:
        raise SourceError("port out of range in %r" % spec)
    return host or "127.0.0.1", number


def _serial(rest: str, spec: str) -> tuple[str, int]:
    for sep in (",", ":"):
        device, found, baud = rest.rpartition(sep)
        if found and baud.isdigit() and device:
            return device, int(baud)
    return rest, DEFAULT_BAUD


def open_source(spec: str, *, limits=None, signing_key=None, **kw) -> Source:
    """Open the link or file ``spec`` names; raises SourceError (one line) when it cannot be opened.

    ``limits`` (decoders.validate.Limits) and, for MAVLink, ``signing_key`` (32 bytes, key file or hex) go to the
    decoder; other keywords go to the source class.
    """
    spec = spec.strip()
    scheme, _, rest = spec.partition(":")
    scheme = scheme.lower()
    if scheme == "can" or spec.lower().endswith(_CAN_FILE_SUFFIXES):
        try:
            from .can_sources import open_can_source
        except ImportError as e:
            raise SourceError("CAN support is not available: %s" % e) from None
        return open_can_source(spec, limits=limits, **kw)
    if scheme in ("udpin", "udp", "udpout"):  # in batches: item for item UdpSource's
        from .bulk_sources import BulkUdpSource

        host, port = host_port(rest, spec)
        return BulkUdpSource(host, port, listen=scheme != "udpout", limits=limits, signing_key=signing_key, **kw)
    if scheme in ("tcp", "tcpin"):  # in batches: TcpSource's stream, an item per frame
        from .bulk_sources import BulkTcpSource

        host, port = host_port(rest, spec)
        return BulkTcpSource(host, port, server=scheme == "tcpin", limits=limits, signing_key=signing_key, **kw)
    if scheme == "serial":
        device, baud = _serial(rest, spec)
        return _serial_source(device, baud, limits, signing_key, kw)
    if spec.lower().endswith(".tlog"):  # in blocks: item for item TlogSource's
        from .bulk_sources import BulkTlogSource

        return BulkTlogSource(spec, limits=limits, signing_key=signing_key, **kw)
    if spec.startswith("/dev/") or spec.upper().startswith("COM"):
        device, baud = _serial(spec, spec)
        return _serial_source(device, baud, limits, signing_key, kw)
    if os.path.exists(spec):
        raise SourceError("unknown file type %r (expected .tlog, .log, .asc or .blf)" % spec)
    raise SourceError("unrecognised link %r; see the list of link forms in --help" % spec)


def _serial_source(device: str, baud: int, limits, signing_key, kw: dict) -> Source:
    """A serial port read in batches: ``mavlink_sources.SerialSource``'s stream, an item per frame it completes."""
    from .bulk_sources import BulkSerialSource

    return BulkSerialSource(device, baud, limits=limits, signing_key=signing_key, **kw)


# ---------------------------------------------------------------------------------------------- the uplink
def encoder_for(transport: str, system_id: int, component: int, signing_key=None):
    """A function sample → list of raw packets (bytes, or CanFrames) for the transport: how the station's uplink
    (``AcsStimulus``, ``FilterReset``) is encoded before ``Source.send`` (``gse live --stimulus``, replay's
    stimulator, ``gse.cli.procedure``). MAVLink from ``system_id``/``component``; CAN frames carry ``system_id`` as
    the target payload."""
    if transport == "can":
        from .can import CanEncoder

        return CanEncoder(system_id).encode
    from .mavlink import MavlinkEncoder

    enc = MavlinkEncoder(system_id, component, signing_key=signing_key)
    return lambda s: [enc.encode(s)]


def has_peer(source: Source):
    """A function saying whether ``source`` has somebody to send to: a listening UDP source once it has heard a
    peer (replies go to the last sender), a TCP source while a client is connected; any other link at once."""
    from .mavlink_sources import TcpSource, UdpSource

    if isinstance(source, UdpSource):
        return lambda: source.peer is not None
    if isinstance(source, TcpSource):
        return lambda: source.conn is not None
    return lambda: True
