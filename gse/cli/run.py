"""Running the station on a source and writing a run's outputs: ``run.mcap``, ``summary.json``, ``report.html``.

Used by ``gse analyze`` (files and MCAP logs), ``gse live`` (links) and replay (the simulated payload): one code
path. Ctrl-C (KeyboardInterrupt) or ``stop()`` ends the loop cleanly: the reorder windows are flushed, the MCAP is
finished with its index, and the summary says ``interrupted``.
"""

from __future__ import annotations

import json
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from decoders.source import Source

from gse import versions
from gse.station.config import StationConfig
from gse.cli.outputs import prepare_out_dir, write_json
from gse.station.pipeline import Station
from gse.recording.recorder import Recorder
from gse.station.verdict import EXIT_CODES, inconclusive_reasons, judge



def protocol_attachments() -> list[tuple[str, str, bytes]]:
    """The dialect XML and DBC, stored in every log so it is self-describing."""
    import decoders

    base = Path(decoders.__file__).resolve().parent
    out = []
    for name, media in (("gse_payload.xml", "application/xml"), ("minimal.xml", "application/xml"),
                        ("gse_payload.dbc", "text/plain")):
        p = base / name
        if p.is_file():
            out.append((name, media, p.read_bytes()))
    return out


@dataclass
class RunResult:
    summary: dict
    exit_code: int
    out_dir: Path
    paths: dict = field(default_factory=dict)


class StopFlag:
    """Thread-safe stop request shared by a run loop and whoever wants it to end. ``set(interrupted=False)`` is a
    normal end (e.g. replay: the simulated payload has finished); ``set()`` an interruption."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.interrupted = True

    def set(self, interrupted: bool = True) -> None:
        if not self.event.is_set():
            self.interrupted = interrupted
        self.event.set()

    def is_set(self) -> bool:
        return self.event.is_set()


def _defer_sigint():
    """While a run records, Ctrl-C (SIGINT) sets a flag the loop checks between items instead of raising
    ``KeyboardInterrupt`` wherever the interpreter happens to be (in the middle of a sample's bookkeeping, or of the
    MCAP writer closing a chunk, which could leave a count without its message or a chunk without its index). A
    second Ctrl-C raises as usual. Only in the main thread (elsewhere signals cannot be handled); returns the flag
    and the previous handler."""
    flag = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        return flag, None

    def on_sigint(signum, frame):
        if flag.is_set():
            raise KeyboardInterrupt
        flag.set()

    try:
        return flag, signal.signal(signal.SIGINT, on_sigint)
    except (ValueError, OSError):
        return flag, None


def _restore_sigint(old_handler) -> None:
    if old_handler is not None:
        try:
            signal.signal(signal.SIGINT, old_handler)
        except (ValueError, OSError):
            pass


#: MCAP chunk interval (s of log time) of a live run: a crash loses about this much.
LIVE_CHUNK_INTERVAL_S = 1.0
#: ... of a recorded file's run (chunks close at 1 MiB before that at the station's usual rates).
FILE_CHUNK_INTERVAL_S = 60.0


def run_station(
    source: Source,
    out_dir: str | Path,
    config: StationConfig,
    *,
    force: bool = False,
    source_desc: str = "",
    duration_s: float | None = None,
    stop: StopFlag | None = None,
    on_item: Callable | None = None,
    on_event: Callable | None = None,
    write_report: bool = True,
    extra_metadata: dict[str, dict[str, str]] | None = None,
    transport: str | None = None,
    post=None,
    block: bool = True,
    chunk_interval_s: float | None = None,
    on_ready: Callable[[], None] | None = None,
    stop_is_end: bool = False,
    length_s: float | None = None,
    more_reasons: Callable[[dict], list] | None = None,
    live=None,
    on_stop: Callable[[], None] | None = None,
) -> RunResult:
    """Run ``source`` through a Station into ``out_dir``. ``duration_s`` (wall clock) bounds a live run.

    ``on_item(station, item)`` is called after each item (progress, live display; ``item`` None: nothing arrived
    on a live link within 0.1 s); ``on_event(event_dict)`` with
    each monitor event. ``post(summary, paths)`` may add to the summary once the MCAP is closed (replay uses it to
    compare). The verdict and flags are also stored in the MCAP (metadata ``gse.result``). Returns the summary and
    the exit code (0 pass, 1 fail; ``post`` may set ``summary["exit_code"]``).

    ``block``: a source that hands out whole decoded batches (``next_block``: the bulk ``.tlog`` and UDP sources)
    goes through ``gse.station.block_station.BlockRunner`` — the same results, the steady stretches compiled; ``on_item``
    is then called once per batch with the ``SampleBlock``. False: one ``Station.process`` per item (the
    reference).

    ``chunk_interval_s``: log time an MCAP chunk may span. None: ``LIVE_CHUNK_INTERVAL_S`` (1 s) for a live
    link, so a crash loses about a second; ``FILE_CHUNK_INTERVAL_S`` (60 s, chunks then close at the recorder's
    1 MiB first) for a recorded file, whose hour of log time takes a fraction of a second to analyse — a crash
    loses nothing a re-run does not restore, and 60× fewer chunks cost less and compress better.

    The verdict (``gse.station.verdict``): the monitor's on the data, made ``inconclusive`` (exit 3) when the run did not
    test the payload. ``on_ready()`` is called once everything is compiled and the station is about to read
    (replay starts its payload then). ``stop_is_end``: Ctrl-C or ``stop`` is this run's normal end (``gse live``:
    the summary says ``stopped_by_user``), not an interruption. ``length_s``: the run's length for the telemetry
    check (replay: the scenario's duration; None: the receive times' span, or on a live link the wall time from
    the first telemetry to the end). ``more_reasons(summary)``: further reasons the run is inconclusive (replay:
    late stimuli), taken before the verdict is stored in the MCAP. ``live``: a live stream the recorder feeds
    with every channel and message it records (``gse.reporting.foxglove_live.FoxgloveLive``, ``--foxglove``); the caller
    starts and stops it. ``on_stop()`` is called once the run ends, before the source is closed (``gse live
    --stimulus`` ends its stimulator there, so that nothing is sent on a closed link).
    """
    out = prepare_out_dir(out_dir, force)
    mcap_path = out / "run.mcap"
    if mcap_path.exists() and force:
        mcap_path.unlink()
    transport = transport or source.transport or "mavlink"
    metadata = {
        "gse.config": {"json": json.dumps(config.as_dict(), sort_keys=True)},
        "gse.versions": versions(),
        "gse.source": {"source": source_desc, "transport": transport},
    }
    if extra_metadata:
        metadata.update(extra_metadata)
    if chunk_interval_s is None:
        chunk_interval_s = FILE_CHUNK_INTERVAL_S if source.is_file else LIVE_CHUNK_INTERVAL_S
    rec = Recorder(mcap_path, transport=transport, metadata=metadata, attachments=protocol_attachments(),
                   force=force, chunk_interval_s=chunk_interval_s, threaded=True)
    if live is not None:
        rec.attach_live(live)
    station = Station(config, recorder=rec, link_stats=source.stats, on_event=on_event)
    station.recorded = source.is_file
    from gse.cli.startup import compiles_since_prepare, prepare

    prepare(quiet=True)  # everything compiled or loaded before reading (the command line did it already)
    compiles_at_start = compiles_since_prepare()
    interrupted = False
    started = time.time()
    deadline = None if duration_s is None else time.monotonic() + duration_s
    last_flush = time.monotonic()
    stopped_by_user = [False]
    sigint, old_handler = _defer_sigint()
    def halted():
        """Why the run stops now, taken between two items (or batches) so nothing is left half-recorded: True
        (interrupted: Ctrl-C, or a stop flag on a live run), False (a stop flag on a file, the duration), None."""
        if sigint.is_set():
            stopped_by_user[0] = True
            return not stop_is_end
        if stop is not None and stop.is_set():
            return stop.interrupted and not source.is_file and not stop_is_end
        if deadline is not None and time.monotonic() >= deadline:
            return False
        return None

    runner = None
    if block and callable(getattr(source, "next_block", None)):
        from gse.station.block_station import BlockRunner

        runner = BlockRunner(station, source)
    try:
        try:
            # one loop for both paths: a whole batch to the block runner, or one item to the station
            if runner is not None:
                fetch, take = source.next_block, runner.process
            else:
                fetch, take = source.read, station.process
            if on_ready is not None:
                on_ready()
            while True:
                halt = halted()
                if halt is not None:
                    interrupted = halt
                    break
                got = fetch(timeout=0.1)
                if got is None:  # the end of a file, or nothing arrived on a live link
                    if source.exhausted:
                        break
                    station.quiet(time.time_ns())  # a live link: silence on the ground clock (LINK_SILENT)
                    if time.monotonic() - last_flush > 1.0:  # a quiet live link: close the open chunk anyway
                        rec.flush()
                        last_flush = time.monotonic()
                    if on_item is not None:
                        on_item(station, None)
                    continue
                take(got)
                # a source may replace its stats object when it learns its transport (MCAP input)
                station.link_stats = source.stats
                if on_item is not None:
                    on_item(station, got)
        except KeyboardInterrupt:
            stopped_by_user[0] = True
            interrupted = not stop_is_end
        if not source.is_file:  # what a live source has received is processed, not dropped at the stop
            while getattr(source, "unread", 0):
                station.process(source.read())
        tail = source.drain()
        if tail is not None:
            station.process(tail)
        summary = station.finish()
        if length_s is None and station.first_rx_ns:
            end_ns = station.last_rx_ns if source.is_file else time.time_ns()
            length_s = max(0.0, (end_ns - station.first_rx_ns) * 1e-9)
        spans = {sid: tuple(p["time_s"]) for sid, p in summary["payloads"].items() if p.get("time_s")}
        reasons = inconclusive_reasons(summary, interrupted=interrupted, length_s=length_s,
                                       gyro_rate_hz=config.payload.gyro_rate_hz, spans=spans)
        if more_reasons is not None:
            reasons += more_reasons(summary)
        summary["data_verdict"] = summary["verdict"]
        summary["verdict"] = judge(summary["verdict"], reasons)
        summary["verdict_reasons"] = reasons
        rec.add_metadata("gse.result", {"verdict": summary["verdict"], "interrupted": str(interrupted).lower(),
                                        "flags": json.dumps(summary["flags"], sort_keys=True),
                                        "reasons": json.dumps(reasons, sort_keys=True)})
    finally:
        try:
            try:
                if on_stop is not None:
                    on_stop()
            finally:
                source.close()
                rec.close()
        finally:
            _restore_sigint(old_handler)
    summary["interrupted"] = interrupted
    summary["stopped_by_user"] = stopped_by_user[0]
    # machine code compiled while the run was reading: 0 (gse.cli.startup compiles everything first)
    summary["startup"] = {"compiled_during_run": compiles_since_prepare() - compiles_at_start}
    summary["source"] = {"spec": source_desc, "transport": transport}
    if runner is not None:
        summary["block_path"] = runner.summary()
    summary["recorded"] = rec.counts
    truncated = getattr(source, "truncated", None)
    if truncated is not None:
        summary["input_truncated"] = bool(truncated)
    summary["wall_clock"] = {"started_unix_s": started, "elapsed_s": time.time() - started,
                             "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started))}
    paths = {"mcap": str(mcap_path), "summary": str(out / "summary.json")}
    if write_report:
        paths["report"] = str(out / "report.html")
    summary["outputs"] = paths
    if post is not None:
        post(summary, paths)
    code = summary.pop("exit_code", None)
    write_json(out / "summary.json", summary)
    if write_report:
        from gse.reporting.report import write_report as _write_report

        _write_report(mcap_path, summary, out / "report.html")
    if code is None:
        code = EXIT_CODES[summary["verdict"]]
    return RunResult(summary=summary, exit_code=code, out_dir=out, paths=paths)
