"""The one pipeline every source goes through: source → decoder → time ordering → reference MEKF → monitor →
recorder.

Live links, recorded files, MCAP logs and the simulated payload all arrive as ``Received`` items (raw unit +
decoded samples) and are handled by ``Station.process``; nothing else feeds the reference or the monitor.

- Every raw unit is recorded first (``/raw/*``), then its samples on their ``/payload/*`` topics, so the log keeps
  what arrived even if the station cannot use it.
- Samples are put in payload-time order per payload in a bounded reorder window (``reorder_window_s`` of payload
  time). A sample older than what was already processed is *late*; a second copy of a sample is a *duplicate*;
  both are counted and not processed (the reference cannot go back in time).
- Each payload (``system_id``) has its own reference filter and monitor.
- Memory is bounded: the reorder window, the metric histograms and the flag list, never the log's length.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from decoders.samples import KIND, AcsAttitude, AcsStimulus, FilterReset, GyroSample, OnboardEstimate, PayloadStatus
from decoders.source import Received
from decoders.stats import LinkStats

from gse.station import rules
from gse.station.config import StationConfig
from gse.station.monitor import Event, FlagRecord, Monitor
from gse.station.reference import ReferenceFilter
from gse.station.reorder import INVALID_REASONS, InvalidEstimate, LinkSnapshot, ReorderBuffer

#: Receive times (ns since the Unix epoch) from 2^63 on cannot be MCAP log times (u64, and int64 in numpy): a raw
#: unit stamped outside [0, 2^63) — a corrupt file time stamp — is counted and recorded at the last good time.
RX_TIME_LIMIT_NS = 1 << 63

# The station's clock rules (gse/station/rules.py); the silence rule in its Python form, cheaper from Python than a
# compiled call (the block kernel calls the compiled one).
_channel_time = rules.channel_time
_silence_over = rules.silence_over.py_func

#: Rejection reasons that say the payload's values are bad (its time stamp is then still trusted).
_VALUE_REASONS = frozenset(INVALID_REASONS)

#: Processing order of samples stamped with the same payload time: their kind code (an invalid estimate's is the
#: estimate's).
_RANK = {**KIND, InvalidEstimate: KIND[OnboardEstimate]}
#: summary.json ``counts`` names per sample type.
COUNT_NAMES = {GyroSample: "gyro", AcsAttitude: "acs_attitude", OnboardEstimate: "estimate",
               PayloadStatus: "status", AcsStimulus: "stimulus", FilterReset: "reset"}


class Histogram:
    """Streaming max / RMS / percentiles of a non-negative quantity, in constant memory.

    Log-spaced bins from ``lo`` to ``hi`` (200 per decade: percentiles to about 1.2 % relative); values below
    ``lo`` fall in the first bin, above ``hi`` in the last. Max, mean square and count are exact.
    """

    def __init__(self, lo: float = 1e-9, hi: float = 1e6, per_decade: int = 200) -> None:
        self.lo = lo
        self.per_decade = per_decade
        self.n_bins = int(math.ceil(math.log10(hi / lo) * per_decade)) + 1
        self.counts = np.zeros(self.n_bins, dtype=np.int64)
        self.totals = np.zeros(1, rules.HISTOGRAM_STATE)  # n, sum_sq, max

    n = property(lambda self: int(self.totals[0]["n"]), doc="values added")
    sum_sq = property(lambda self: float(self.totals[0]["sum_sq"]), doc="their sum of squares")
    max = property(lambda self: float(self.totals[0]["max"]), doc="their largest magnitude")

    def add(self, x: float) -> None:
        """Add ``|x|`` (``rules.histogram_add``; a non-finite value is ignored)."""
        rules.histogram_add(self.counts, self.totals, 0, float(x), self.lo, float(self.per_decade))

    def merge(self, other: "Histogram") -> None:
        """Add another histogram of the same bins."""
        self.counts += other.counts
        t, o = self.totals[0], other.totals[0]
        t["n"] += o["n"]
        t["sum_sq"] += o["sum_sq"]
        t["max"] = max(t["max"], o["max"])

    def percentile(self, p: float) -> float | None:
        """The upper edge of the bin holding the p-th percentile (never above the exact max)."""
        if self.n == 0:
            return None
        k = int(np.searchsorted(np.cumsum(self.counts), math.ceil(p / 100.0 * self.n)))
        edge = self.lo * 10 ** (k / self.per_decade)
        return min(edge, self.max)

    def summary(self) -> dict:
        if self.n == 0:
            return {"max": None, "p95": None, "rms": None, "n": 0}
        return {"max": self.max, "p95": self.percentile(95.0), "rms": math.sqrt(self.sum_sq / self.n), "n": self.n}


@dataclass
class PayloadChannel:
    """Reference filter, monitor and statistics of one payload."""

    system_id: int
    reference: ReferenceFilter
    monitor: Monitor
    reorder: ReorderBuffer
    diff_angle: Histogram = field(default_factory=Histogram)
    bias_diff: Histogram = field(default_factory=Histogram)
    times: np.ndarray = field(default_factory=lambda: np.zeros(1, rules.CHANNEL_STATE))  # rules.channel_time
    last_metrics: dict | None = None
    invalid_estimates: int = 0  # onboard estimates the decoder rejected for their values

    first_time_us = property(lambda self: int(self.times[0]["first_us"]) if self.times[0]["has_times"] else None,
                             doc="the first payload time processed (µs), None before any")
    last_time_us = property(lambda self: int(self.times[0]["last_us"]) if self.times[0]["has_times"] else None,
                            doc="the latest payload time processed (µs), None before any")


class Station:
    """The station's core loop for one run. ``process`` each ``Received``; ``finish`` for the summary.

    ``recorder`` may be None (no MCAP). ``link_stats`` is the source's LinkStats (read at each link check).
    ``on_event`` is called with each monitor event (the live display uses it).
    """

    def __init__(self, config: StationConfig, recorder=None, link_stats: LinkStats | None = None,
                 on_event=None) -> None:
        self.config = config
        self.recorder = recorder
        self.link_stats = link_stats if link_stats is not None else LinkStats()
        self.on_event = on_event
        self.channels: dict[int, PayloadChannel] = {}
        self.counts: Counter = Counter()
        self.raw_units = 0
        self.bad_receive_times = 0  # raw units whose receive time was out of range: the last good one used
        self.events: list[dict] = []  # bounded by the number of flag changes, not by the log length
        self._ref_settings = config.reference_settings()
        self.window_us = int(config.station.reorder_window_s * 1e6)  # the reorder window (payload µs)
        self.link_period_us = int(config.station.link_stats_period_s * 1e6)  # between link checks (payload µs)
        self.last_rx_ns = 0  # the last valid receive time (ns): the ground clock of the run
        self.first_rx_ns = 0  # the first valid receive time (ns): with the last, the run's span on the ground clock
        #: LINK_SILENT (ground clock): ns without a received raw unit that raise it; its raises (with the payload
        #: last heard); whether it is raised
        self.silence_ns = int(config.station.link_silence_s * 1e9)
        self.silences: list[tuple[int, FlagRecord]] = []
        self.silent = False  # LINK_SILENT is raised
        self._last_sid: int | None = None
        #: receive times are a recording's (its gaps are silences) rather than a live link's read times (a gap
        #: there may be the station busy with units that were queued: only ``quiet`` says the link was silent)
        self.recorded = True

    # ------------------------------------------------------------------ the ground clock
    def quiet(self, now_ns: int) -> None:
        """Nothing arrived on a live link up to ``now_ns`` (host clock): raises LINK_SILENT once the silence
        has lasted ``link_silence_s``. A recording's silences are found from its receive times (``process``)."""
        if not self.silent and _silence_over(self.last_rx_ns, now_ns, self.silence_ns):
            self._emit(None, [self.silence_raised(self.last_rx_ns, self._silence_time_us())],
                       self.last_rx_ns + self.silence_ns)

    def _heard(self, rx: int) -> None:
        """A raw unit received at ``rx`` (ns), before ``last_rx_ns`` moves to it: ends a silence, or finds one in
        a recording's receive times."""
        last = self.last_rx_ns
        if not self.silent and self.recorded and _silence_over(last, rx, self.silence_ns):
            self._emit(None, [self.silence_raised(last, self._silence_time_us())], last + self.silence_ns)
        if self.silent:
            self._emit(None, [self.silence_cleared(last, rx, self._silence_time_us())], rx)

    def _silence_time_us(self) -> int:
        """Payload time of the last sample processed of the payload last heard (0 before any)."""
        ch = self.channels.get(self._last_sid)
        return 0 if ch is None or ch.last_time_us is None else ch.last_time_us

    def silence_raised(self, last_ns: int, t_us: int) -> Event:
        """LINK_SILENT raised: nothing received since ``last_ns`` (ground clock, ns) for ``link_silence_s``; ``t_us``
        the payload time of the last sample processed of the payload last heard. The event (emitted at
        ``last_ns + silence_ns``), its flag record kept."""
        thr_s = self.silence_ns * 1e-9
        sid = 0 if self._last_sid is None else self._last_sid
        ev = {"threshold_s": thr_s, "last_rx_unix_s": round(last_ns * 1e-9, 3)}
        self.silent = True
        self.silences.append((sid, FlagRecord("LINK_SILENT", t_us * 1e-6, None, ev)))
        return Event(t_us, "LINK_SILENT", "raise", f"nothing received for {thr_s:g} s (ground clock)", ev, sid)

    def silence_cleared(self, last_ns: int, rx_ns: int, t_us: int) -> Event:
        """LINK_SILENT cleared: a raw unit received at ``rx_ns`` after the silence since ``last_ns`` (ns); ``t_us``
        as for ``silence_raised``. The event (emitted at ``rx_ns``), its flag record closed."""
        self.silent = False
        silent_s = (rx_ns - last_ns) * 1e-9
        sid, f = self.silences[-1]
        f.cleared_s = f.raised_s + silent_s  # payload time does not run while nothing is heard: ground time
        f.clear_evidence = {"silent_s": round(silent_s, 3), "resumed_rx_unix_s": round(rx_ns * 1e-9, 3)}
        return Event(t_us, "LINK_SILENT", "clear", f"link heard again after {silent_s:.1f} s of silence (ground clock)",
                     f.clear_evidence, sid)

    # ------------------------------------------------------------------ input
    def process(self, item: Received) -> None:
        """Record one raw unit and its samples, and run what is ready through reference and monitor."""
        rec = self.recorder
        if not item.flush:  # (a decoder's flush reads no raw unit)
            self.raw_units += 1
        rx = item.rx_time_ns
        log_at = None  # the raw unit's log time if not its own receive time
        if not 0 <= rx < RX_TIME_LIMIT_NS:  # a file's time stamp that is no time (MCAP times are u64 ns)
            self.bad_receive_times += 1
            rx = log_at = self.last_rx_ns
        elif rx:
            if self.silent or (self.recorded and _silence_over(self.last_rx_ns, rx, self.silence_ns)):
                self._heard(rx)
            if not self.first_rx_ns:
                self.first_rx_ns = rx
            self.last_rx_ns = rx
        else:
            rx = self.last_rx_ns
        if rec is not None and item.raw:
            rec.raw(item, log_at)
        st = self.link_stats
        tag = (rx, LinkSnapshot(st.frames_in, st.lost_packets, st.crc_failures, st.malformed))
        samples = item.samples
        log = st.rejected_log
        if len(samples) == 1 and not log:  # the common case: one sample per raw unit, nothing rejected
            s = samples[0]
            cls = type(s)
            self.counts[COUNT_NAMES.get(cls, cls.__name__)] += 1
            if rec is not None:
                rec.sample(s, rx)
            if cls in _RANK:
                self._last_sid = s.system_id
                ch = self.channels.get(s.system_id) or self._channel(s.system_id)
                ch.reorder.add(s, tag)
                for sample, lt in ch.reorder.release():
                    self._handle(ch, sample, lt)
            return
        touched: dict[int, PayloadChannel] = {}  # insertion-ordered: deterministic across payloads
        for s in samples:
            self.counts[COUNT_NAMES.get(type(s), type(s).__name__)] += 1
            if rec is not None:
                rec.sample(s, rx)
            if type(s) in _RANK:
                self._last_sid = s.system_id
                ch = self._channel(s.system_id)
                ch.reorder.add(s, tag)
                touched[s.system_id] = ch
        while log:
            name, sid, t_us, reason = log.popleft()
            if name == "OnboardEstimate" and reason in _VALUE_REASONS and isinstance(t_us, int):
                ch = self._channel(sid)
                ch.reorder.add(InvalidEstimate(sid, t_us, reason), tag)
                touched[sid] = ch
        # Release once per raw unit, so everything one unit carried is ordered together however the link was read.
        for ch in touched.values():
            for sample, lt in ch.reorder.release():
                self._handle(ch, sample, lt)

    def _channel(self, system_id: int) -> PayloadChannel:
        ch = self.channels.get(system_id)
        if ch is None:
            ref = ReferenceFilter(self._ref_settings)
            ch = PayloadChannel(
                system_id=system_id,
                reference=ref,
                monitor=Monitor(self.config.monitor, system_id=system_id, geometry=self._ref_settings.geometry,
                                reference=ref),  # its bias history is isolation evidence (Monitor.isolate_bias)
                reorder=ReorderBuffer(self.window_us, _RANK),
            )
            self.channels[system_id] = ch
        return ch

    # ------------------------------------------------------------------ per sample, in payload-time order
    def _handle(self, ch: PayloadChannel, s, tag) -> None:
        log_time_ns, link = tag
        mon = ch.monitor
        ref = ch.reference
        events: list[Event] = []
        t = s.time_us
        cls = type(s)
        if cls is GyroSample:
            gap = ref.on_gyro(s)
            if gap is not None:
                events += mon.on_input_gap(gap.time_us, gap.what, gap.count)
            events += mon.on_gyro(s)
        elif cls is AcsAttitude:
            nis, accepted, gap = ref.on_acs(s)
            if gap is not None:
                events += mon.on_input_gap(gap.time_us, gap.what, gap.count)
            if nis is not None:
                events += mon.on_reference_update(t, nis, accepted)
            events += mon.on_acs(s)
        elif cls is OnboardEstimate:
            if ref.initialised:
                ref.propagate_to(t)
                q, b, P = ref.q, ref.b, ref.P  # read at once by on_compare, before the filter moves on
                metrics, ev = mon.on_compare(s, q, b, P)
                events += ev
                ch.last_metrics = metrics
                if not metrics.get("suspended"):
                    ch.diff_angle.add(metrics["diff_angle_deg"])
                    ch.bias_diff.add(metrics["bias_diff_norm_dps"])
                if self.recorder is not None:
                    self.recorder.reference(ref.as_dict(ch.system_id), log_time_ns)
                    self.recorder.metrics(metrics, log_time_ns)
        elif cls is InvalidEstimate:
            ch.invalid_estimates += 1
            events += mon.on_invalid_estimates(t, 1, {s.reason: 1})
        # PayloadStatus: counted and recorded only.
        events += mon.on_time(t)
        if _channel_time(ch.times, t, self.link_period_us):
            events += mon.on_link(t, link)
            if self.recorder is not None:
                d = self.link_stats.as_dict()
                d["time_us"] = t
                d["system_id"] = ch.system_id
                self.recorder.link_stats(d, log_time_ns)
        if events:
            self._emit(ch, events, log_time_ns)

    def _emit(self, ch: PayloadChannel, events: list[Event], log_time_ns: int) -> None:
        for e in events:
            if ch is not None and e.flag == "GYRO_FAULT" and e.kind == "clear":
                ch.reference.exclude_gyro(None)  # the fault is gone: all four again
            elif ch is not None and e.flag == "GYRO_FAULT" and e.kind == "raise":
                g = e.evidence.get("gyro") if isinstance(e.evidence, dict) else None
                if isinstance(g, int) and 0 <= g < 4:
                    # from the change time the isolation found, as if it had been excluded then
                    mon = ch.monitor
                    change = e.evidence.get("change_s")
                    done = None if change is None else ch.reference.rewind_without(
                        g, int(round(change * 1e6)), mon.gyro_window, int(mon.state[0]["gyro_n"]))
                    if done is None:
                        ch.reference.exclude_gyro(g)
                    e.evidence["reference_rewind"] = done
            d = e.as_dict()
            self.note_event(d)
            if self.recorder is not None:
                self.recorder.event(d, log_time_ns)

    def note_event(self, d: dict) -> None:
        """An event (``Event.as_dict``) the station emits, in order: kept for the summary and shown live; its
        records are the caller's (``Recorder.event``, or the block station's rendered parts)."""
        self.events.append(d)
        if self.on_event is not None:
            self.on_event(d)

    # ------------------------------------------------------------------ end of run
    def finish(self) -> dict:
        """Flush the reorder windows, close the monitors, and return the summary (without outputs)."""
        for ch in self.channels.values():
            for sample, tag in ch.reorder.flush():
                self._handle(ch, sample, tag)
            if ch.last_time_us is not None:
                events = ch.monitor.on_link(ch.last_time_us, self.link_stats)
                events += ch.monitor.finish(ch.last_time_us)
                if events:
                    self._emit(ch, events, self.last_rx_ns)
        return self.summary()

    def verdict(self) -> str:
        return "fail" if any(ch.monitor.verdict() == "fail" for ch in self.channels.values()) else "pass"

    def summary(self) -> dict:
        st = self.link_stats.as_dict()
        late = sum(ch.reorder.late for ch in self.channels.values())
        dup = sum(ch.reorder.duplicate for ch in self.channels.values())
        da, bd = Histogram(), Histogram()
        payloads = {}
        flags = []
        for sid in sorted(self.channels):
            ch = self.channels[sid]
            da.merge(ch.diff_angle)
            bd.merge(ch.bias_diff)
            ch_flags = [
                {"name": f.name, "raised_s": f.raised_s, "cleared_s": f.cleared_s, "evidence": f.evidence,
                 "system_id": sid}
                for f in ch.monitor.flags
            ]
            flags += ch_flags
            ref = ch.reference
            payloads[str(sid)] = {
                "verdict": ch.monitor.verdict(),
                "flags": ch_flags,
                "metrics": {"diff_angle_deg": ch.diff_angle.summary(), "bias_diff_dps": ch.bias_diff.summary()},
                "reference": {
                    "initialised": ref.initialised,
                    "gyro_used": ref.gyro_used,
                    "acs_used": ref.acs_used,
                    "acs_rejected": ref.rejected,
                    "excluded_gyro": ref.excluded_gyro,
                    "saturated_samples": ref.saturated_samples,
                    "rate_unobservable_samples": ref.unobservable_samples,
                    "gaps": ch.monitor.missing_inputs(),
                },
                "time_s": None if ch.first_time_us is None else [ch.first_time_us * 1e-6, ch.last_time_us * 1e-6],
                "late": ch.reorder.late,
                "duplicate": ch.reorder.duplicate,
                "invalid_estimates": ch.invalid_estimates,
                # the parity residual's tracked offset (v·b of the four sensor biases) at the end: gse campaign's trend
                "parity_offset_dps": ch.monitor.summary()["parity_offset_dps"],
            }
        flags += [{"name": f.name, "raised_s": f.raised_s, "cleared_s": f.cleared_s, "evidence": f.evidence,
                   "system_id": sid} for sid, f in self.silences]
        flags.sort(key=lambda f: (f["raised_s"], f["name"], f["system_id"]))
        counts = dict(sorted(self.counts.items()))
        return {
            "verdict": self.verdict(),
            "counts": counts,
            "raw_units": self.raw_units,
            "ordering": {"late": late, "duplicate": dup, "bad_receive_times": self.bad_receive_times},
            "link": {
                "crc_failures": st["crc_failures"],
                "bytes_skipped": st["bytes_skipped"],
                "lost_packets": st["lost_packets"],
                "rejected": st["rejected"],
                "unknown_ids": st["unknown_ids"],
                "malformed": st["malformed"],
                "signing": st["signing"],
                "bytes_in": st["bytes_in"],
                "frames_in": st["frames_in"],
                "lost_by_stream": st["lost_by_stream"],
                "dropped": st["dropped"],
            },
            "flags": flags,
            "metrics": {"diff_angle_deg": da.summary(), "bias_diff_dps": bd.summary()},
            "payloads": payloads,
            "thresholds": self.config.monitor.as_dict(),
            "fail_on": list(self.config.monitor.fail_on),
            "config": self.config.as_dict(),
        }
