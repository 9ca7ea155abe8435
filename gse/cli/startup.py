"""Everything the station compiles, compiled (or loaded from the cache) before a link opens or a clock runs.

gse's hot paths are numba functions (``cache=True``; the cache lives in the user's cache directory, see
``decoders.compile_cache``). numba compiles a function at its first call, or loads it from the cache: 20–40 s for
all of them on a cold cache on a 2-core machine, about a second warm. Done in the middle of a run, that stalls the
station while a live link keeps sending and a simulated payload keeps its clock, so every command that runs a
station calls :func:`prepare` first, and replay starts the payload only after it.

On a cold cache (the first run after an install or an upgrade) :func:`prepare` says so in one line on stderr,
with the time it took, and compiles in two processes at once, no function in both: the block station's kernel
(the largest) and the estimation functions it calls in a child process that writes them to the cache, the
decoders and the recorder here; then it loads the child's part from the cache and runs short real runs through
every path, which compile what is left. A
stamp file in the cache directory, keyed by the compiled modules' sources and the numba and Python versions,
records that the cache is complete.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import time
from pathlib import Path

from decoders.compile_cache import cache_dir

#: Modules that hold numba functions (their sources key the stamp).
COMPILED_MODULES = ("decoders.validate", "decoders.bulk_mavlink", "decoders.bulk_can", "gse.estimation.kernel", "gse.station.rules",
                    "gse.station.reference", "gse.station.reorder",
                    "gse.recording.chunk_builder", "gse.recording.block_record", "gse.recording.raw_reader", "gse.station.block_station")

_done = False
_compiles = [0]  # machine-code compilations (cache misses) in this process since prepare() finished


def _watch_compiles() -> None:
    """Count every compilation numba does from now on (``numba:compile`` fires on a cache miss only)."""
    from numba.core import event

    class Watch(event.Listener):
        def on_start(self, ev):
            pass

        def on_end(self, ev):
            _compiles[0] += 1

    event.register("numba:compile", Watch())


def compiles_since_prepare() -> int:
    """Compilations since :func:`prepare` finished: 0 unless a run met a type the warm-up did not (a bug that
    stalls the run; summary.json ``startup.compiled_during_run``)."""
    return _compiles[0]


def _stamp() -> Path:
    """The stamp file that says the cache holds every compiled part for these sources and versions."""
    import importlib

    import numba

    h = hashlib.sha256(f"{numba.__version__} {sys.version}".encode())
    for name in COMPILED_MODULES:
        p = Path(importlib.import_module(name).__file__).resolve()
        st = p.stat()
        h.update(f"{p} {st.st_mtime_ns} {st.st_size}\n".encode())
    return cache_dir() / f"gse-ready-{h.hexdigest()[:20]}"


def _kernel_parts() -> None:
    """The block station's kernel (with the reference-filter and comparison functions it calls)."""
    from gse.station.block_station import warm_up_kernel

    warm_up_kernel()


def _estimation_parts() -> None:
    """The reference filter's, the monitor's and the reorder window's compiled functions, on throw-away data (most
    of them the block kernel compiles as its callees: compiled where the kernel is)."""
    from gse.estimation import kernel

    from gse.station import monitor, reference, reorder

    kernel.warm_up()
    reference.warm_up()
    reorder.warm_up()
    monitor.warm_up()


def _io_parts() -> None:
    """The decoders', the recorder's and the MCAP reader's compiled functions, on throw-away data."""
    from decoders.bulk_can import BulkCanDecoder, parse_log_block
    from decoders.can import CanEncoder
    from decoders.samples import GyroSample

    from gse.station import block_station

    from gse.recording import raw_reader

    raw_reader.warm_up()
    block_station.warm_up_parts()
    frames = CanEncoder(1).encode(GyroSample(1, 1000, 0, (0.0, 0.0, 0.0, 0.0), 0, 20.0))
    BulkCanDecoder().feed_many(frames)
    parse_log_block(b"(0.000000) vcan0 123#00\n")


def _other_parts() -> None:
    """Every compiled function but the block kernel, each called once on throw-away data with the types a run
    uses."""
    _estimation_parts()
    _io_parts()


def _exercise(transport: str, block: bool = True) -> None:
    """On a cold cache: short real runs through every path of ``transport`` ("mavlink": a .tlog through the block
    station and its MCAP log; "can": a candump .log and its MCAP log; ``block=False``: through the per-item
    station), so that every type a run meets is compiled into the cache now."""
    import tempfile

    from decoders.can import CanEncoder
    from decoders.can_sources import CanFileWriter
    from decoders.links import open_source
    from decoders.mavlink import MavlinkEncoder
    from decoders.mavlink_sources import TlogWriter

    from gse.station.config import StationConfig
    from gse.recording.mcap_source import open_mcap
    from gse.cli.run import run_station

    cfg = StationConfig()
    epoch_us = 1_800_000_000_000_000
    with tempfile.TemporaryDirectory(prefix="gse-warm-") as d:
        if transport == "can":
            can, path = CanEncoder(1), f"{d}/w.log"
            with CanFileWriter(path) as log:
                for s in _still_payload(20.0):
                    for frame in can.encode(s):
                        log.write(frame, (epoch_us + s.time_us) * 1000)
        else:
            mav, path = MavlinkEncoder(1, 191), f"{d}/w.tlog"
            with TlogWriter(path) as tlog:
                for s in _still_payload(20.0):
                    tlog.write(mav.encode(s), epoch_us + s.time_us)
        run_station(open_source(path, limits=cfg.limits()), f"{d}/file", cfg, write_report=False, block=block)
        run_station(open_mcap(f"{d}/file/run.mcap", limits=cfg.limits()), f"{d}/mcap", cfg, write_report=False,
                    block=block)


def _still_payload(seconds: float):
    """Telemetry of a payload at rest with perfect sensors: 10 Hz gyro and estimate, 1 Hz ACS and status."""
    from decoders.samples import AcsAttitude, GyroSample, OnboardEstimate, PayloadStatus

    q = (0.0, 0.0, 0.0, 1.0)
    cov3 = (1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-4)
    cov6 = tuple(1e-4 if i in (0, 6, 11, 15, 18, 20) else 0.0 for i in range(21))
    for k in range(int(seconds * 10)):
        t = k * 100_000
        yield GyroSample(1, t, k, (1e-4, -1e-4, 2e-4, -2e-4), 0, 20.0)
        if k % 10 == 0:
            yield AcsAttitude(1, t, t, q, cov3, k // 10)
            yield PayloadStatus(1, t, 1, k + 1, k // 10, 0, 0, 0.1)
        yield OnboardEstimate(1, t, q, (0.0, 0.0, 0.0), cov6, 15, 0)


def _child() -> None:
    """The child process's half of a cold start: the block kernel and the estimation parts it calls (the parent
    compiles the decoders and the recorder meanwhile: no function compiled in both)."""
    _kernel_parts()
    _estimation_parts()


def _compile_in_child() -> subprocess.Popen | None:
    """Start a child process that compiles the block kernel into the cache (None if it cannot start). The child
    imports the gse this process runs: from the working directory ``python -c`` would find the source tree of a
    checkout first, whose files (and so cache entries) are not the installed package's."""
    import gse

    top = str(Path(gse.__file__).resolve().parents[1])
    # where the parent's gse is already on the path (an installed package) drop only the working directory, so
    # site-packages never moves ahead of the standard library; else (a checkout on no path) put it first
    code = (f"import sys; t = {top!r}; sys.path[:] = [p for p in sys.path if p != ''] if t in sys.path "
            "else [t] + sys.path; from gse.cli.startup import _child; _child()")
    try:
        return subprocess.Popen([sys.executable, "-c", code],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                env=dict(os.environ))
    except OSError:
        return None


def prepare(*, quiet: bool = False, stream=None) -> dict:
    """Compile or load every compiled part now. Returns ``{"cold": bool, "seconds": float}``; on a cold cache,
    unless ``quiet``, one line on ``stream`` (stderr) says what is happening and then how long it took."""
    global _done
    if _done:
        return {"cold": False, "seconds": 0.0}
    t0 = time.perf_counter()
    stream = sys.stderr if stream is None else stream
    stamp = _stamp()
    cold = not stamp.exists()
    child = None
    if cold:
        if not quiet:
            print("gse: first run of this install: compiling the station's numerical kernels into "
                  f"{cache_dir()} (once, about 30 s)...", end="", file=stream, flush=True)
        child = _compile_in_child()  # the block kernel and the estimation parts ...
    if child is None:
        _other_parts()  # warm: loaded from the cache (cold without a child: compiled here)
    else:
        _io_parts()  # ... while this process compiles the decoders and the recorder
        child.wait()
        _estimation_parts()  # loaded from the cache the child wrote
    _kernel_parts()  # (compiled here if the child could not run)
    if cold:
        _done = True  # the runs call prepare() again
        for transport, block in (("mavlink", True), ("can", True), ("can", False)):
            _exercise(transport, block)  # what is left of the types runs meet (little: mostly loaded)
    seconds = time.perf_counter() - t0
    if cold:
        if not quiet:
            print(f" done in {seconds:.0f} s", file=stream, flush=True)
        try:
            stamp.parent.mkdir(parents=True, exist_ok=True)
            stamp.write_text(f"compiled in {seconds:.1f} s\n")
        except OSError:
            pass
    _done = True
    _watch_compiles()
    return {"cold": cold, "seconds": seconds}
