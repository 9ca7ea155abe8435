"""Writing simulated telemetry to the recorded-file formats the station reads (``.tlog``, candump ``.log``,
``.asc``, ``.blf``): the offline twin of a replay run, for demos, tests and CI fixtures.

Ground receive times are the payload time plus ``epoch_us`` (a fixed, arbitrary epoch, so files are identical
from run to run).
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

from decoders.can import CanEncoder
from decoders.can_sources import CanFileWriter
from decoders.mavlink import MavlinkEncoder
from decoders.mavlink_sources import TlogWriter

#: 2026-01-01T00:00:00Z in µs since the Unix epoch.
EPOCH_US = 1_767_225_600_000_000

#: MAVLink component id the simulated payload sends from (MAV_COMP_ID_ONBOARD_COMPUTER).
PAYLOAD_COMPONENT = 191


def write_tlog(path: str | Path, samples: Iterable, *, system_id: int | None = None, signing_key=None,
               epoch_us: int = EPOCH_US) -> int:
    """Encode ``samples`` as MAVLink 2 packets (one encoder per system id) into a ``.tlog``; returns packets."""
    encoders: dict[int, MavlinkEncoder] = {}
    n = 0
    with TlogWriter(path) as w:
        for s in samples:
            sid = system_id if system_id is not None else s.system_id
            enc = encoders.get(sid)
            if enc is None:
                enc = encoders[sid] = MavlinkEncoder(sid, PAYLOAD_COMPONENT, signing_key=signing_key)
            w.write(enc.encode(s), epoch_us + s.time_us)
            n += 1
    return n


def write_can(path: str | Path, samples: Iterable, *, epoch_us: int = EPOCH_US) -> int:
    """Encode ``samples`` as CAN FD frames into a ``.log``, ``.asc`` or ``.blf`` file; returns frames."""
    encoders: dict[int, CanEncoder] = {}
    n = 0
    with CanFileWriter(path) as w:
        for s in samples:
            enc = encoders.get(s.system_id)
            if enc is None:
                enc = encoders[s.system_id] = CanEncoder(s.system_id)
            for frame in enc.encode(s):
                w.write(frame, (epoch_us + s.time_us) * 1000)
                n += 1
    return n
