"""CAN log files by suffix: python-can's readers and writers for candump ``.log``, Vector ``.asc`` and ``.blf``
(the BLF reader guarded against a corrupt object), and whether a file ends in the middle of a record.

What the CAN file source (``decoders.bulk_can.BulkCanFileSource``) reads ``.asc`` and ``.blf`` through (a
candump ``.log`` it parses itself: ``bulk_can.parse_log_block``; python-can's ``CanutilsLogReader`` stays here
for the tests, its oracle). The imports go one way: ``can_sources`` and ``can`` → ``bulk_can`` → ``can_files``.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import can
from can.io.blf import BLFParseError

FILE_SUFFIXES = (".log", ".asc", ".blf")


def _undersized_object(data: bytes) -> int | None:
    """Offset of the first BLF object in ``data`` whose size is below its 16-byte base header, else ``None``.

    Walks the object chain as python-can's ``BLFReader._parse_data`` does (next ``LOBJ`` within 8 bytes of padding).
    """
    pos, end = 0, len(data)
    while True:
        i = data.find(b"LOBJ", pos, pos + 8)
        if i < 0 or i + 16 > end:
            return None  # the end of the container (or a parse error python-can reports itself)
        size = struct.unpack_from("<L", data, i + 8)[0]
        if size < 16:
            return i
        pos = i + size
        if pos > end:
            return None  # continues in the next container


class _GuardedBLFReader(can.BLFReader):
    """python-can's BLFReader that stops with BLFParseError at an object smaller than its header.

    python-can 4.x loops for ever on such an object when its header version is unknown (``pos = pos + 0``); a
    corrupt file must end the file, not hang the station.
    """

    def _parse_data(self, data: bytes):
        bad = _undersized_object(data)
        if bad is None:
            yield from super()._parse_data(data)
            return
        yield from super()._parse_data(data[:bad])
        raise BLFParseError(f"BLF object of size < 16 bytes at container offset {bad}")


#: File suffix -> python-can reader class (``.asc`` takes ``relative_timestamp=False`` for wall-clock times).
READERS = {".log": can.CanutilsLogReader, ".asc": can.ASCReader, ".blf": _GuardedBLFReader}
#: File suffix -> python-can writer class.
WRITERS = {".log": can.CanutilsLogWriter, ".asc": can.ASCWriter, ".blf": can.BLFWriter}


def open_reader(path: Path):
    """python-can's reader of the CAN log ``path`` (by its suffix, one of ``READERS``), times as in the file."""
    suffix = path.suffix.lower()
    kw = {"relative_timestamp": False} if suffix == ".asc" else {}
    return READERS[suffix](str(path), **kw)


def ends_cut(path: Path, reader=None) -> bool:
    """True if the CAN log ``path`` ends in the middle of a record, as far as its format (and python-can's reader,
    ``reader``, after reading it) tell: a ``.log`` whose last line has no line end (``\\n`` or ``\\r``); an
    ``.asc`` whose last line is not its closing ``End TriggerBlock``; a ``.blf`` shorter than its header's file
    size, or whose last object python-can's reader was left holding only a part of."""
    suffix = path.suffix.lower()
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            f.seek(max(0, size - 256))
            end = f.read()
    except OSError:
        return False
    if suffix == ".log":
        return bool(end) and not end.endswith((b"\n", b"\r"))
    if suffix == ".asc":
        lines = end.rstrip().splitlines()
        return not lines or lines[-1].strip().lower() != b"end triggerblock"
    if suffix == ".blf" and reader is not None:
        return size < getattr(reader, "file_size", 0) or bool(getattr(reader, "_tail", b""))
    return False
