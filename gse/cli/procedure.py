"""The test-procedure API: integration tests against a live payload or a simulated one (docs/testing.md).

``TestStation(link, out_dir)`` is ``gse live LINK --out OUT_DIR`` driven from a test: ``gse.cli.run.run_station`` on
the link's own ``Source`` (``decoders.links.open_source``), on the station's own thread, reading the link as
``gse live`` does (the same decoder, block path, reference, monitor, recorder and verdict), while the test

- sends the uplink over the same link, encoded as ``gse live --stimulus`` encodes it: ``send_stimulus`` (a
  time-tagged ``AcsStimulus``), ``send_reset`` (a ``FilterReset``);
- waits for telemetry with a time-out: ``await_samples`` (the samples the station accepted, in arrival order;
  ``summary.json`` ``counts`` counts the same samples), ``await_flag`` (a monitor flag raised);
- asserts: ``assert_no_flag``, and on what it waited for; ``latest``, ``latest_estimate``, ``latest_metrics`` (the
  station's last comparison of the onboard estimate with its reference), ``payload_time_us``;
- stops the run: ``stop()`` returns the ``RunResult`` (``summary``, ``exit_code``), after which ``summary()``,
  ``mcap_path`` (the run's ``run.mcap``), ``summary.json`` and ``report.html`` are there.

A wait that times out raises ``AssertionError`` saying what it waited for and what the station saw (counts, the
last sample of the kind, flags raised, the link's counters), so a failed test reads like a failed ``assert``.

The pytest fixtures built on it are ``gse.cli.pytest_plugin``'s (registered for any project that installs gse).
This module imports nothing of ``replay``: the simulated payload is another process (``gse simulate``).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Callable

from decoders.links import STATION_COMPONENT, STATION_SYSTEM_ID, encoder_for, has_peer, open_source
from decoders.samples import RESET_ALL, AcsAttitude, AcsStimulus, FilterReset, GyroSample, OnboardEstimate, \
    PayloadStatus

from gse.station.config import StationConfig, load_config
from gse.station.monitor_config import FLAG_NAMES
from gse.station.pipeline import COUNT_NAMES
from gse.cli.run import RunResult, StopFlag, run_station

#: Sample kinds as ``summary.json`` ``counts`` names them.
KINDS = {COUNT_NAMES[c]: c for c in (GyroSample, AcsAttitude, OnboardEstimate, PayloadStatus)}
#: Flags a run can raise: the monitor's and the station's LINK_SILENT.
FLAGS = tuple(FLAG_NAMES) + ("LINK_SILENT",)


def _kind(kind: str) -> str:
    if kind not in KINDS:
        raise ValueError(f"unknown sample kind {kind!r}; expected one of {', '.join(KINDS)}")
    return kind


def _flag(name: str) -> str:
    if name not in FLAGS:
        raise ValueError(f"unknown flag {name!r}; expected one of {', '.join(FLAGS)}")
    return name


def payload_end(link: str, address: tuple[str, int] | None) -> str | None:
    """The link string the payload's end uses to reach a station listening on ``link`` (bound to ``address``):
    ``udpin:`` → ``udpout:HOST:PORT``, ``tcpin:`` → ``tcp:HOST:PORT``, ``can:`` the same bus; None for a link the
    payload cannot be pointed at (the station's ``udpout:``/``tcp:``, serial: the payload is elsewhere)."""
    scheme = link.strip().partition(":")[0].lower()
    if scheme in ("udpin", "udp") and address is not None:
        return "udpout:%s:%d" % address[:2]
    if scheme == "tcpin" and address is not None:
        return "tcp:%s:%d" % address[:2]
    if scheme == "can":
        return link.strip()
    return None


class TestStation:
    """``gse live`` on ``link`` into ``out_dir`` (run.mcap, summary.json, report.html), run from a test.

    ``config``: a ``StationConfig``, a ``--config`` TOML path, or None (the defaults, as ``gse live`` without
    ``--config``). ``signing_key``: MAVLink 2 signing (32 bytes, a key file or hex), for the decoder and the
    uplink. ``force``: replace an existing non-empty ``out_dir``. A context manager: ``with TestStation(...) as
    st`` starts it (``start``) and stops it at the end (``stop``) if the test has not; ``start`` returns once the
    station is reading the link.
    """

    __test__ = False  # a class named Test* that pytest must not collect

    def __init__(self, link: str, out_dir: str | Path, config: StationConfig | str | Path | None = None, *,
                 signing_key=None, force: bool = False, write_report: bool = True, system_id: int = 1) -> None:
        self.link = link
        self.out_dir = Path(out_dir)
        if config is None or isinstance(config, (str, Path)):
            config = load_config(config)
        self.config = config
        if signing_key is not None:
            from decoders.mavlink import load_signing_key

            signing_key = load_signing_key(signing_key)
        self.signing_key = signing_key
        self.force = force
        self.write_report = write_report
        self.system_id = system_id  # the payload the uplink is for
        self.source = None
        self.address: tuple[str, int] | None = None  # where a listening link is bound (port 0: the one it got)
        self.result: RunResult | None = None
        self._stop = StopFlag()
        self._cond = threading.Condition()
        self._samples: dict[str, list] = {k: [] for k in KINDS}
        self._events: list[dict] = []
        self._metrics: dict | None = None
        self._payload_time_us: int | None = None
        self._raw_units = 0
        self._link: dict = {}
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._send_lock = threading.Lock()
        self._encode = None
        self._counter = 0

    # ------------------------------------------------------------------ running
    def start(self, timeout_s: float = 120.0) -> "TestStation":
        """Open the link and start the station's thread; returns once it reads the link (the first run of an
        install compiles the station's kernels first: up to a minute, hence the long default time-out)."""
        if self._thread is not None:
            raise RuntimeError("this TestStation has already been started")
        from gse.cli.outputs import prepare_out_dir

        prepare_out_dir(self.out_dir, self.force)  # refuse a non-empty out_dir before the link opens
        self.source = source = open_source(self.link, limits=self.config.limits(), signing_key=self.signing_key)
        addr = getattr(type(source), "address", None)
        self.address = tuple(source.address) if addr is not None else None
        sid = STATION_SYSTEM_ID if source.transport != "can" else self.system_id
        self._encode = encoder_for(source.transport, sid, STATION_COMPONENT, self.signing_key)
        self._has_peer = has_peer(source)
        self._thread = threading.Thread(target=self._run, name="gse-test-station", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self._ready.wait(0.05):
            if not self._thread.is_alive():
                break
            if time.monotonic() > deadline:
                self._stop.set(interrupted=False)
                raise AssertionError(f"the station on {self.link} was not ready within {timeout_s:g} s")
        self._raise_error()
        return self

    def _run(self) -> None:
        try:
            self.result = run_station(
                self.source, self.out_dir, self.config, force=True, source_desc=self.link, stop=self._stop,
                stop_is_end=True, on_item=self._on_item, on_event=self._on_event, on_ready=self._ready.set,
                write_report=self.write_report)
        except BaseException as e:  # noqa: BLE001 - re-raised in the test's thread
            self._error = e
            try:
                self.source.close()
            except Exception:  # noqa: BLE001
                pass
        finally:
            self._ready.set()
            with self._cond:
                self._cond.notify_all()

    def _raise_error(self) -> None:
        if self._error is not None:
            raise RuntimeError(f"the station on {self.link} failed: {self._error!r}") from self._error

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stop(self, timeout_s: float = 60.0) -> RunResult:
        """End the run as Ctrl-C ends ``gse live`` (its normal end): what has arrived is processed, the MCAP closed
        with its index, summary.json and report.html written. Returns the ``RunResult``; again: the same one."""
        if self._thread is None:
            raise RuntimeError("this TestStation was never started")
        self._stop.set(interrupted=False)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            raise AssertionError(f"the station on {self.link} did not stop within {timeout_s:g} s")
        self._raise_error()
        return self.result

    def __enter__(self) -> "TestStation":
        return self.start()

    def __exit__(self, *exc) -> None:
        if self._thread is not None and self._thread.is_alive():
            self._stop.set(interrupted=False)
            self._thread.join(60.0)

    # ------------------------------------------------------------------ the station's thread
    def _on_item(self, station, item) -> None:
        if item is None:
            return
        from decoders.bulk_sources import SampleBlock

        if isinstance(item, SampleBlock):
            from gse.station.block_station import block_samples

            samples = block_samples(item)
        else:
            samples = item.samples
        metrics = None
        ch = station.channels.get(self.system_id)
        if ch is not None and ch.last_metrics is not None:
            metrics = dict(ch.last_metrics)
        st = station.link_stats
        link = {"bytes_in": st.bytes_in, "frames_in": st.frames_in, "crc_failures": st.crc_failures,
                "lost_packets": st.lost_packets, "rejected": sum(st.rejected.values())}
        with self._cond:
            for s in samples:
                name = COUNT_NAMES.get(type(s))
                if name in self._samples:
                    self._samples[name].append(s)
                    t = s.time_us
                    if self._payload_time_us is None or t > self._payload_time_us:
                        self._payload_time_us = t
            self._metrics = metrics
            self._raw_units = station.raw_units
            self._link = link
            self._cond.notify_all()

    def _on_event(self, event: dict) -> None:
        with self._cond:
            self._events.append(event)
            self._cond.notify_all()

    # ------------------------------------------------------------------ the uplink
    def _send(self, sample, timeout_s: float) -> None:
        if not self.running:
            self._raise_error()
            raise RuntimeError(f"the station on {self.link} is not running")
        deadline = time.monotonic() + timeout_s
        while not self._has_peer():
            if time.monotonic() > deadline:
                raise AssertionError(f"cannot send {type(sample).__name__} on {self.link}: no payload heard within "
                                     f"{timeout_s:g} s (a listening link sends to the last sender); {self._seen()}")
            time.sleep(0.01)
        with self._send_lock:
            for pkt in self._encode(sample):
                self.source.send(pkt)

    def send_stimulus(self, q, cov, acs_time_us: int, *, counter: int | None = None,
                      peer_timeout_s: float = 10.0) -> AcsStimulus:
        """Send an ACS attitude to the payload as ``gse live --stimulus`` does: an ``AcsStimulus`` tagged
        ``acs_time_us`` (payload clock, µs; the payload applies it when its clock reaches the tag — send it ahead,
        e.g. ``payload_time_us() + 500_000``). ``q``: inertial → body, scalar last; ``cov``: the 3×3 attitude-error
        covariance (rad²) as its upper triangle ``(xx, xy, xz, yy, yz, zz)``. ``counter``: the uint16 sequence
        (default: 1, 2, … per station). On a listening link it waits up to ``peer_timeout_s`` for the payload to
        be heard. Returns the stimulus sent."""
        if counter is None:
            self._counter = (self._counter + 1) & 0xFFFF
            counter = self._counter
        q, cov = tuple(float(x) for x in q), tuple(float(x) for x in cov)
        if len(q) != 4 or len(cov) != 6:
            raise ValueError("q needs 4 numbers (scalar last), cov 6 (the upper triangle of the 3x3)")
        stim = AcsStimulus(self.system_id, int(acs_time_us), q, cov, int(counter))
        self._send(stim, peer_timeout_s)
        return stim

    def send_reset(self, what: int = RESET_ALL, *, peer_timeout_s: float = 10.0) -> FilterReset:
        """Send a ``FilterReset`` (``decoders.samples.RESET_ATTITUDE | RESET_BIAS``, default both) to the
        payload. Returns the command sent."""
        cmd = FilterReset(self.system_id, int(what))
        self._send(cmd, peer_timeout_s)
        return cmd

    # ------------------------------------------------------------------ waiting and asserting
    def _seen(self, kind: str | None = None) -> str:
        """What the station has seen so far, for an assertion's message (call with the condition held or not)."""
        counts = {k: len(v) for k, v in self._samples.items()}
        raised = [f"{e['flag']} at {e['time_s']:.3f} s ({e['message']})" for e in self._events if e["kind"] == "raise"]
        text = f"seen: {counts} in {self._raw_units} raw units; link {self._link or 'nothing received'}"
        if kind is not None and self._samples[kind]:
            text += f"; last {kind}: {self._samples[kind][-1]}"
        text += f"; flags raised: {', '.join(raised) if raised else 'none'}"
        if self._error is not None:
            text += f"; the station failed: {self._error!r}"
        elif self._thread is not None and not self._thread.is_alive():
            text += "; the station has stopped"
        return text

    def _wait(self, done: Callable[[], object], timeout_s: float):
        """Wait until ``done()`` (called with the condition held) returns something true, or the time-out; the
        result or None."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                got = done()
                if got or self._thread is None or not self._thread.is_alive():
                    return got
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(min(left, 0.1))

    def sample_count(self, kind: str) -> int:
        """Samples of ``kind`` accepted so far (``gyro``, ``acs_attitude``, ``estimate``, ``status``): pass it as
        ``start`` to wait for new ones."""
        with self._cond:
            return len(self._samples[_kind(kind)])

    def samples(self, kind: str) -> list:
        """Every sample of ``kind`` the station accepted so far, in arrival order."""
        with self._cond:
            return list(self._samples[_kind(kind)])

    def await_samples(self, kind: str, count: int = 1, timeout_s: float = 10.0, *, start: int = 0,
                      where: Callable | None = None) -> list:
        """Wait until ``count`` samples of ``kind`` (``where(sample)`` true, if given) have been accepted from the
        ``start``-th of that kind on (0: since the run began; ``sample_count(kind)``: new ones only); returns those
        ``count`` samples. AssertionError after ``timeout_s`` s of wall time, with what the station saw."""
        _kind(kind)

        def done():
            got = self._samples[kind][start:]
            if where is not None:
                got = [s for s in got if where(s)]
            return got[:count] if len(got) >= count else None

        got = self._wait(done, timeout_s)
        if got is None:
            with self._cond:
                have = self._samples[kind][start:]
                match = len(have) if where is None else sum(1 for s in have if where(s))
                cond = "" if where is None else " matching the condition"
                raise AssertionError(f"waited {timeout_s:g} s for {count} {kind} samples{cond} (from #{start}), got "
                                     f"{match}; {self._seen(kind)}")
        self._raise_error()
        return got

    def events(self, flag: str | None = None, kind: str | None = None) -> list[dict]:
        """The monitor's events so far (``gse.station.monitor.Event.as_dict``: ``flag``, ``kind`` raise/clear/…,
        ``time_s``, ``message``, ``evidence``, ``system_id``), of one flag and one kind if given."""
        if flag is not None:
            _flag(flag)
        with self._cond:
            return [e for e in self._events
                    if (flag is None or e["flag"] == flag) and (kind is None or e["kind"] == kind)]

    def await_flag(self, name: str, timeout_s: float = 10.0) -> dict:
        """Wait until flag ``name`` is raised (since the run began); returns its raise event. AssertionError after
        ``timeout_s`` s, with what the station saw."""
        _flag(name)

        def done():
            return next((e for e in self._events if e["flag"] == name and e["kind"] == "raise"), None)

        got = self._wait(done, timeout_s)
        if got is None:
            with self._cond:
                raise AssertionError(f"waited {timeout_s:g} s for {name} to be raised; it was not; {self._seen()}")
        return got

    def assert_no_flag(self, name: str) -> None:
        """AssertionError if flag ``name`` has been raised in this run (so far, or in the whole run once stopped:
        the summary's flags, the monitor's last evaluations at the end included)."""
        _flag(name)
        with self._cond:
            raised = [e for e in self._events if e["flag"] == name and e["kind"] == "raise"]
            if self.result is not None:
                flags = [f for f in self.result.summary["flags"] if f["name"] == name]
                if flags and not raised:
                    raised = [{"time_s": f["raised_s"], "message": "in the summary", "evidence": f["evidence"]}
                              for f in flags]
            if raised:
                e = raised[0]
                raise AssertionError(f"{name} was raised {len(raised)} time(s), first at {e['time_s']:.3f} s of "
                                     f"payload time: {e['message']}; evidence {e['evidence']}")

    def latest(self, kind: str):
        """The last sample of ``kind`` accepted, or None."""
        with self._cond:
            got = self._samples[_kind(kind)]
            return got[-1] if got else None

    def latest_estimate(self) -> OnboardEstimate | None:
        """The payload's last onboard estimate the station accepted (``decoders.samples.OnboardEstimate``), or
        None."""
        return self.latest("estimate")

    def latest_metrics(self) -> dict | None:
        """The station's last comparison of the onboard estimate with its reference (``/monitor/metrics``:
        ``diff_angle_deg``, ``bias_diff_norm_dps``, ``att_d2``, …), or None before the first."""
        with self._cond:
            return None if self._metrics is None else dict(self._metrics)

    def payload_time_us(self) -> int | None:
        """The newest payload time (µs) of any sample accepted: the payload's clock, for a stimulus' tag."""
        with self._cond:
            return self._payload_time_us

    # ------------------------------------------------------------------ after the run
    def summary(self) -> dict:
        """The run's summary (summary.json), once ``stop`` has returned."""
        if self.result is None:
            raise RuntimeError("the run's summary exists once stop() has returned")
        return self.result.summary

    @property
    def mcap_path(self) -> Path:
        """The run's MCAP log (complete, indexed, once ``stop`` has returned)."""
        return self.out_dir / "run.mcap"


# ---------------------------------------------------------------------------------------------- gse simulate
class PayloadProcess:
    """``gse simulate SCENARIO --link LINK`` as a child process: the simulated payload alone on a real link
    (replay/standalone.py), the stand-in for the hardware in front of a ``TestStation``. ``start`` returns once it
    sends (its first line on stderr) and raises AssertionError with its output if it exits first; ``stop`` ends it
    as Ctrl-C does and returns its exit code (0: ran to its end or was stopped); ``line``: its summary line."""

    def __init__(self, scenario: str, link: str, *, speed: float = 1.0, seed: int | None = None,
                 duration_s: float | None = None, signing_key_file: str | Path | None = None) -> None:
        import sys

        self.scenario = scenario
        self.link = link
        self.args = [sys.executable, "-m", "gse.cli", "simulate", str(scenario), "--link", link,
                     "--speed", "max" if speed == float("inf") else repr(float(speed))]
        if seed is not None:
            self.args += ["--seed", str(int(seed))]
        if duration_s is not None:
            self.args += ["--duration", repr(float(duration_s))]
        if signing_key_file is not None:
            self.args += ["--signing-key-file", str(signing_key_file)]
        self.proc = None
        self.stderr: list[str] = []
        self.stdout = ""
        self.returncode: int | None = None
        self._started = threading.Event()
        self._reader: threading.Thread | None = None

    def start(self, timeout_s: float = 60.0) -> "PayloadProcess":
        import subprocess

        self.proc = subprocess.Popen(self.args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
        self._reader = threading.Thread(target=self._read_stderr, name="gse-simulate-stderr", daemon=True)
        self._reader.start()
        deadline = time.monotonic() + timeout_s
        while not self._started.wait(0.05):
            if self.proc.poll() is not None:
                self._reader.join(2.0)
                self.stdout = self.proc.stdout.read()
                self.returncode = self.proc.returncode
                raise AssertionError(f"gse simulate {self.scenario} on {self.link} exited {self.returncode} before "
                                     f"it sent anything: {''.join(self.stderr).strip() or self.stdout.strip()}")
            if time.monotonic() > deadline:
                self.stop()
                raise AssertionError(f"gse simulate {self.scenario} on {self.link} did not start sending within "
                                     f"{timeout_s:g} s: {''.join(self.stderr).strip()}")
        return self

    def _read_stderr(self) -> None:
        for line in self.proc.stderr:
            self.stderr.append(line)
            if " sending on " in line:
                self._started.set()

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int:
        """End the payload as Ctrl-C does (SIGINT; killed if it does not end within ``timeout_s``); its exit code.
        Again: the same code."""
        import signal
        import subprocess

        if self.proc is None:
            raise RuntimeError("this payload was never started")
        if self.returncode is not None:
            return self.returncode
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            out, _ = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        if self._reader is not None:
            self._reader.join(2.0)
        self.stdout = out or ""
        self.returncode = self.proc.returncode
        return self.returncode

    @property
    def line(self) -> str:
        """Its summary line (``gse simulate: static stopped by user after …``), once stopped."""
        return self.stdout.strip()


def simulate_for(station: TestStation, scenario: str = "static", **kw) -> PayloadProcess:
    """Start ``gse simulate SCENARIO`` pointed at ``station`` (a started TestStation listening on ``udpin:`` or
    ``tcpin:``, or on a CAN interface both processes can reach); keywords go to ``PayloadProcess``."""
    link = payload_end(station.link, station.address)
    if link is None:
        raise ValueError(f"a simulated payload cannot be pointed at a station on {station.link!r}: give the station "
                         "a listening link (udpin:HOST:PORT, tcpin:HOST:PORT)")
    return PayloadProcess(scenario, link, **kw).start()
