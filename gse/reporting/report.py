"""The run report: one self-contained HTML page (``DIR/report.html``) with plots, from ``run.mcap`` and the summary.

``write_report(mcap_path, summary, out_html)`` streams the MCAP once (``gse.recording.logread.read_messages``, which
tolerates a truncated file) and keeps, per plotted series, a ``MinMaxDecimator``: at most ``max_points`` buckets,
each remembering the minimum and maximum sample (with their times), so memory does not grow with the length of the
log and a single-sample spike survives decimation. Event tables and flag intervals are capped likewise.

The page holds: a header with what the run answers (a scenario replay's expectation, matched or not and why; a
log replay's reproduction; else the station verdict — pass, fail or inconclusive with its reasons — which also
stands beside the first two), the scenario/source, counts, the flags table (from the summary), the metrics table,
and per payload (``system_id``) its verdict and metrics from ``summary["payloads"]`` and these plots (matplotlib,
Agg backend, PNG as base64 data URIs, no external assets, inline CSS):

1. difference angle [deg] and the covariance-aware attitude distance D² (log y) with its χ²(3) threshold, shaded
   where the comparison was suspended;
2. onboard vs reference bias per axis [deg/s] with ±3σ bands from each covariance, and the bias D²;
3. reference NIS, parity χ² and the onboard/reference σ ratios with their flags' thresholds;
4. the flags timeline (one row per flag, bars from raise to clear, open bars to the end of the data);
5. link statistics (cumulative lost packets, CRC failures, bytes skipped, rejected values vs payload time; a
   counter that stayed 0 is said as "none" instead of an empty panel) and a table of the final counts (shown
   once, the link is shared by all payloads).

All plots share the payload's time span, keep their legends in a fixed column right of the axes (off the data,
the time axes line up across figures) and fixed margins wide enough for every label; log axes span at most
``LOG_DECADES`` decades (``_log_limits``), values below drawn on the bottom edge. Evidence (flags and events
tables) is a key / value / unit table (``evidence_rows``, ``unit_of``).

Everything taken from the log or the summary is escaped with ``html.escape``: a log is untrusted input.
How to read the page: docs/report.md.

Times: payload time ``time_us`` → seconds (float) on the x axis of every plot. Link statistics snapshots carry
the payload time of the sample that triggered them; one without it (or of another payload) is placed at the
plotted payload's last time plus the receive time since (``_Collector._link_time``).
"""

from __future__ import annotations

import base64
import datetime
import html
import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from gse.recording import logread
from gse.reporting.terminal import NO_RECORDED_RESULT, evidence_text, no_recorded_result, number, truth_lines

#: Upper-triangle (row-major) indices of the diagonal of the 6×6 covariance [δθ; Δb]:
#: index(i, i) = 6 i − i (i − 1) / 2 → 0, 6, 11 (attitude), 15, 18, 20 (bias).
ATT_DIAG = (0, 6, 11)
BIAS_DIAG = (15, 18, 20)

RAD2DEG = 180.0 / math.pi
TOPICS = ("/payload/estimate", "/reference/estimate", "/monitor/metrics", "/monitor/events", "/link/stats")
LINK_COUNTERS = ("lost_packets", "crc_failures", "bytes_skipped", "rejected")
MAX_EVENTS_SHOWN = 300  # event rows kept for the events table (the rest are counted)
MAX_INTERVALS = 512  # flag / suspension intervals kept per row; beyond that neighbours are merged
MAX_PAYLOADS = 16  # system ids with their own section; messages of further ids are counted, not plotted
MAX_REJECT_REASONS = 8  # rejected-value reasons plotted separately; more are summed into "other"
MAX_EVIDENCE_ROWS = 40  # key/value rows of one evidence table (the rest are counted)
EVIDENCE_DIGITS = 5  # significant digits of evidence numbers on the page (summary.json keeps them exact)


def upper_index(i: int, j: int, n: int = 6) -> int:
    """Index of element (i, j) of an n×n symmetric matrix stored as its upper triangle, row-major."""
    if i > j:
        i, j = j, i
    return i * n - i * (i - 1) // 2 + (j - i)


# -- decimation -------------------------------------------------------------------------------------------------

# bucket columns
_N, _TF, _TL, _VMIN, _TMIN, _VMAX, _TMAX = range(7)


class MinMaxDecimator:
    """Streaming min/max decimation of one (t, v) series into at most ``max_points`` buckets.

    Samples arrive in any number (the length need not be known): they are buffered in blocks of ``block``
    samples and folded into buckets of ``width`` consecutive samples. When all ``max_points`` buckets are full,
    neighbouring buckets are merged pairwise and ``width`` doubles. Each bucket keeps its sample count, first and
    last time, and its minimum and maximum value with their times, so an extreme (a one-sample spike) is never
    averaged away. Non-finite values (None, NaN, ±inf) are skipped and counted in ``skipped``.

    The state is bounded: ``max_points`` buckets of 7 floats plus one block of at most ``block`` pending samples,
    whatever the length of the input (``state_size()``).
    """

    def __init__(self, max_points: int = 4000, block: int = 1024) -> None:
        if max_points < 2:
            raise ValueError("max_points must be >= 2")
        self.max_points = max_points - (max_points % 2)  # pairwise merging wants an even count
        self.block = max(1, int(block))
        self._b = np.empty((min(self.max_points, 64), 7))  # grown on demand up to max_points rows
        self._nb = 0  # complete buckets
        self.width = 1  # samples per complete bucket
        self._cur: list[float] | None = None  # the open bucket (same columns), None when empty
        self._pt: list[float] = []
        self._pv: list[float] = []
        self.count = 0  # finite samples taken
        self.skipped = 0

    def add(self, t: float, v: Any) -> None:
        """One sample; ``v`` None or non-finite is skipped."""
        if v is None:
            self.skipped += 1
            return
        try:
            fv = float(v)
        except (TypeError, ValueError):
            self.skipped += 1
            return
        if not math.isfinite(fv):
            self.skipped += 1
            return
        self._pt.append(float(t))
        self._pv.append(fv)
        self.count += 1
        if len(self._pv) >= self.block:
            self._flush()

    def extend(self, ts: Iterable[float], vs: Iterable[Any]) -> None:
        for t, v in zip(ts, vs):
            self.add(t, v)

    def state_size(self) -> int:
        """Numbers held now: bucket storage + open bucket + pending block. At most 7·max_points + 7 + 2·block."""
        return self._b.size + (7 if self._cur is not None else 0) + len(self._pt) + len(self._pv)

    def _flush(self) -> None:
        if not self._pv:
            return
        t = np.asarray(self._pt, dtype=float)
        v = np.asarray(self._pv, dtype=float)
        self._pt = []
        self._pv = []
        i, n = 0, len(v)
        while i < n:
            w = self.width
            if self._cur is None and n - i >= w:
                # whole buckets at once: reshape into rows of ``w`` samples
                if self._nb == self.max_points:
                    self._merge()
                    continue
                k = min((n - i) // w, self.max_points - self._nb)
                self._reserve(self._nb + k)
                ts = t[i:i + k * w].reshape(k, w)
                vs = v[i:i + k * w].reshape(k, w)
                a, b = np.argmin(vs, axis=1), np.argmax(vs, axis=1)
                r = np.arange(k)
                rows = self._b[self._nb:self._nb + k]
                rows[:, _N] = w
                rows[:, _TF] = ts[:, 0]
                rows[:, _TL] = ts[:, -1]
                rows[:, _VMIN] = vs[r, a]
                rows[:, _TMIN] = ts[r, a]
                rows[:, _VMAX] = vs[r, b]
                rows[:, _TMAX] = ts[r, b]
                self._nb += k
                i += k * w
                continue
            cur = self._cur
            have = 0 if cur is None else int(cur[_N])
            take = min(w - have, n - i)
            ts, vs = t[i:i + take], v[i:i + take]
            a, b = int(np.argmin(vs)), int(np.argmax(vs))
            if cur is None:
                cur = [take, ts[0], ts[-1], vs[a], ts[a], vs[b], ts[b]]
            else:
                cur[_N] += take
                cur[_TL] = ts[-1]
                if vs[a] < cur[_VMIN]:
                    cur[_VMIN], cur[_TMIN] = vs[a], ts[a]
                if vs[b] > cur[_VMAX]:
                    cur[_VMAX], cur[_TMAX] = vs[b], ts[b]
            i += take
            if int(cur[_N]) >= w:
                self._push(cur)
                cur = None
            self._cur = cur

    def _reserve(self, rows: int) -> None:
        if rows > len(self._b):
            grown = np.empty((min(self.max_points, max(rows, 2 * len(self._b))), 7))
            grown[: self._nb] = self._b[: self._nb]
            self._b = grown

    def _push(self, bucket) -> None:
        if self._nb == self.max_points:
            self._merge()
        self._reserve(self._nb + 1)
        self._b[self._nb] = bucket
        self._nb += 1

    def _merge(self) -> None:
        b = self._b[: self._nb]
        x, y = b[0::2], b[1::2]
        m = np.empty_like(x)
        m[:, _N] = x[:, _N] + y[:, _N]
        m[:, _TF] = x[:, _TF]
        m[:, _TL] = y[:, _TL]
        lo = y[:, _VMIN] < x[:, _VMIN]
        m[:, _VMIN] = np.where(lo, y[:, _VMIN], x[:, _VMIN])
        m[:, _TMIN] = np.where(lo, y[:, _TMIN], x[:, _TMIN])
        hi = y[:, _VMAX] > x[:, _VMAX]
        m[:, _VMAX] = np.where(hi, y[:, _VMAX], x[:, _VMAX])
        m[:, _TMAX] = np.where(hi, y[:, _TMAX], x[:, _TMAX])
        k = len(m)
        self._b[:k] = m
        self._nb = k
        self.width *= 2

    def buckets(self) -> np.ndarray:
        """All buckets so far (complete ones and the open one), rows ``[n, t_first, t_last, vmin, t_vmin, vmax,
        t_vmax]``, in time order. Flushes the pending block first."""
        self._flush()
        rows = self._b[: self._nb]
        if self._cur is not None:
            rows = np.vstack([rows, np.asarray(self._cur, dtype=float)[None, :]])
        return rows.copy()

    def series(self) -> tuple[np.ndarray, np.ndarray]:
        """The decimated series: per bucket its minimum and maximum sample in time order (one point when they
        are the same sample), so at most 2·max_points + 2 points."""
        b = self.buckets()
        if len(b) == 0:
            return np.empty(0), np.empty(0)
        first_min = b[:, _TMIN] <= b[:, _TMAX]
        t1 = np.where(first_min, b[:, _TMIN], b[:, _TMAX])
        v1 = np.where(first_min, b[:, _VMIN], b[:, _VMAX])
        t2 = np.where(first_min, b[:, _TMAX], b[:, _TMIN])
        v2 = np.where(first_min, b[:, _VMAX], b[:, _VMIN])
        t = np.column_stack([t1, t2]).ravel()
        v = np.column_stack([v1, v2]).ravel()
        same = np.column_stack([np.zeros(len(b), bool), (b[:, _TMIN] == b[:, _TMAX]) & (b[:, _VMIN] == b[:, _VMAX])])
        keep = ~same.ravel()
        return t[keep], v[keep]

    def envelope(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per bucket: (mid time, minimum, maximum), for bands."""
        b = self.buckets()
        if len(b) == 0:
            return np.empty(0), np.empty(0), np.empty(0)
        return 0.5 * (b[:, _TF] + b[:, _TL]), b[:, _VMIN], b[:, _VMAX]

    def max(self) -> float | None:
        b = self.buckets()
        return float(b[:, _VMAX].max()) if len(b) else None


def decimate(ts: Iterable[float], vs: Iterable[Any], max_points: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """Min/max-decimate a whole series at once (see ``MinMaxDecimator``); returns (t, v) arrays."""
    d = MinMaxDecimator(max_points)
    d.extend(ts, vs)
    return d.series()


class Intervals:
    """On/off intervals of one row (a flag, the suspension), bounded: beyond ``cap`` closed intervals the two
    closest neighbours are merged into one span (``merged`` counts it), so memory stays bounded."""

    def __init__(self, cap: int | None = None) -> None:
        self.cap = MAX_INTERVALS if cap is None else cap
        self.closed: list[list[float]] = []
        self.open_at: float | None = None
        self.raises = 0
        self.clears = 0
        self.merged = 0

    def on(self, t: float) -> None:
        self.raises += 1
        if self.open_at is None:
            self.open_at = t

    def off(self, t: float) -> None:
        self.clears += 1
        if self.open_at is None:
            return  # a clear without a raise (e.g. the raise was in a lost chunk): counted, nothing drawn
        self.closed.append([self.open_at, max(t, self.open_at)])
        self.open_at = None
        if len(self.closed) > self.cap:
            gaps = [self.closed[k + 1][0] - self.closed[k][1] for k in range(len(self.closed) - 1)]
            k = int(np.argmin(gaps))
            self.closed[k][1] = self.closed[k + 1][1]
            del self.closed[k + 1]
            self.merged += 1

    def spans(self, t_end: float | None) -> list[tuple[float, float, bool]]:
        """(start, end, still_open) per interval; an open one runs to ``t_end``."""
        out = [(a, b, False) for a, b in self.closed]
        if self.open_at is not None:
            end = self.open_at if t_end is None else max(t_end, self.open_at)
            out.append((self.open_at, end, True))
        return out


# -- accumulation ---------------------------------------------------------------------------------------------------


def _num(x: Any) -> float | None:
    if x is None or isinstance(x, bool):
        return None
    try:
        f = float(x)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _vec(x: Any, n: int) -> list | None:
    if isinstance(x, (list, tuple)) and len(x) >= n:
        return list(x[:n])
    return None


def _time_s(d: dict) -> float | None:
    t = _num(d.get("time_us"))
    if t is not None:
        return t * 1e-6
    return _num(d.get("time_s"))


def _sid(d: dict) -> Any:
    s = d.get("system_id")
    if isinstance(s, (int, str)) and not isinstance(s, bool):
        return s
    return None


@dataclass
class PayloadData:
    """Decimated series of one payload (system_id)."""

    mp: int
    series: dict[str, MinMaxDecimator] = field(default_factory=dict)
    flags: dict[str, Intervals] = field(default_factory=dict)
    suspended: Intervals = field(default_factory=Intervals)
    t_first: float | None = None
    t_last: float | None = None
    n_estimates: int = 0
    n_reference: int = 0
    n_metrics: int = 0

    def s(self, name: str) -> MinMaxDecimator:
        d = self.series.get(name)
        if d is None:
            d = self.series[name] = MinMaxDecimator(self.mp)
        return d

    def time(self, t: float) -> None:
        if self.t_first is None or t < self.t_first:
            self.t_first = t
        if self.t_last is None or t > self.t_last:
            self.t_last = t


_UNSET = object()


class _Collector:
    """Everything the report needs from one pass over the log, bounded in memory."""

    def __init__(self, max_points: int) -> None:
        self.mp = max_points
        self.payloads: dict[Any, PayloadData] = {}
        self.link: dict[str, MinMaxDecimator] = {}  # link counters over payload time (of ``link_sid``)
        self.link_rx: dict[str, MinMaxDecimator] = {}  # snapshots with no payload time: over receive time
        self.link_sid: Any = _UNSET  # the payload whose clock the link plot uses (first in /link/stats)
        self.link_untimed = 0  # snapshots that could not be placed in payload time
        self.clock: dict[Any, tuple[int, float]] = {}  # system id -> (log time ns, payload time s) last seen
        self.link_last: dict | None = None
        self.link_n = 0
        self.reasons: list[str] = []
        self.t0_ns: int | None = None
        self.events: list[dict] = []
        self.events_total = 0
        self.events_by_kind: dict[str, int] = {}
        self.topic_counts: dict[str, int] = {t: 0 for t in TOPICS}
        self.ignored = 0  # messages of system ids past MAX_PAYLOADS
        self._log_ns = 0

    def payload(self, sid: Any) -> PayloadData | None:
        """The payload's accumulator; None (message counted in ``ignored``) past ``MAX_PAYLOADS`` system ids."""
        p = self.payloads.get(sid)
        if p is None:
            if len(self.payloads) >= MAX_PAYLOADS:
                self.ignored += 1
                return None
            p = self.payloads[sid] = PayloadData(self.mp)
        return p

    def take(self, topic: str, log_ns: int, d: Any) -> None:
        if not isinstance(d, dict):
            return
        if self.t0_ns is None:
            self.t0_ns = log_ns
        self._log_ns = log_ns
        self.topic_counts[topic] = self.topic_counts.get(topic, 0) + 1
        if topic == "/payload/estimate":
            self._estimate(d, "onb")
        elif topic == "/reference/estimate":
            self._estimate(d, "ref")
        elif topic == "/monitor/metrics":
            self._metrics(d)
        elif topic == "/monitor/events":
            self._event(d)
        elif topic == "/link/stats":
            self._link(log_ns, d)

    def _estimate(self, d: dict, who: str) -> None:
        t = _time_s(d)
        if t is None:
            return
        p = self.payload(_sid(d))
        if p is None:
            return
        p.time(t)
        self.clock[_sid(d)] = (self._log_ns, t)
        if who == "onb":
            p.n_estimates += 1
        else:
            p.n_reference += 1
        bias = _vec(d.get("bias"), 3)
        cov = _vec(d.get("cov"), 21)
        if bias is None:
            return
        for k in range(3):
            b = _num(bias[k])
            if b is None:
                continue
            b *= RAD2DEG
            p.s(f"{who}_b{k}").add(t, b)
            var = _num(cov[BIAS_DIAG[k]]) if cov is not None else None
            if var is not None and var >= 0.0:
                s3 = 3.0 * math.sqrt(var) * RAD2DEG
                p.s(f"{who}_b{k}_lo").add(t, b - s3)
                p.s(f"{who}_b{k}_hi").add(t, b + s3)

    def _metrics(self, d: dict) -> None:
        t = _time_s(d)
        if t is None:
            return
        p = self.payload(_sid(d))
        if p is None:
            return
        p.time(t)
        self.clock[_sid(d)] = (self._log_ns, t)
        p.n_metrics += 1
        p.s("diff_angle_deg").add(t, _num(d.get("diff_angle_deg")))
        p.s("att_d2").add(t, _num(d.get("att_d2", d.get("d2_attitude"))))
        p.s("bias_d2").add(t, _num(d.get("bias_d2", d.get("d2_bias"))))
        norm = d.get("bias_diff_norm_dps")
        if norm is None and not isinstance(d.get("bias_diff_dps"), (list, tuple)):
            norm = d.get("bias_diff_dps")
        p.s("bias_diff_norm_dps").add(t, _num(norm))
        p.s("ref_nis").add(t, _num(d.get("ref_nis", d.get("nis"))))
        p.s("parity_chi2").add(t, _num(d.get("parity_chi2")))
        sr = d.get("sigma_ratio")
        if isinstance(sr, (list, tuple)):
            vals = [v for v in (_num(x) for x in sr) if v is not None and v > 0]
            if vals:
                p.s("sigma_ratio_max").add(t, max(vals))
                p.s("sigma_ratio_min").add(t, min(vals))
        if d.get("suspended") is True:
            if p.suspended.open_at is None:
                p.suspended.on(t)
        elif d.get("suspended") is False and p.suspended.open_at is not None:
            p.suspended.off(t)

    def _event(self, d: dict) -> None:
        self.events_total += 1
        kind = str(d.get("kind", ""))[:40]
        key = kind if kind in self.events_by_kind or len(self.events_by_kind) < 16 else "(other)"
        self.events_by_kind[key] = self.events_by_kind.get(key, 0) + 1
        if len(self.events) < MAX_EVENTS_SHOWN:
            ev = d.get("evidence")
            self.events.append({
                "time_s": _time_s(d), "flag": str(d.get("flag", d.get("name", "")))[:100], "kind": kind,
                "message": str(d.get("message", ""))[:500], "system_id": _sid(d),
                "evidence": evidence_rows(ev, MAX_EVIDENCE_ROWS) if ev is not None else [],
            })
        flag = d.get("flag", d.get("name"))
        t = _time_s(d)
        if not flag or t is None or kind not in ("raise", "clear"):
            return
        p = self.payload(_sid(d))
        if p is None:
            return
        p.time(t)
        flag = str(flag)[:100]
        iv = p.flags.get(flag)
        if iv is None:
            if len(p.flags) >= 64:  # a hostile log inventing flag names: bounded
                return
            iv = p.flags[flag] = Intervals()
        (iv.on if kind == "raise" else iv.off)(t)

    def _link_time(self, log_ns: int, d: dict) -> float | None:
        """Payload time of a /link/stats snapshot on the clock of ``link_sid``: its own ``time_us`` when it is of
        that payload (the station stamps each snapshot with the payload time of the sample that triggered it),
        else the last time seen of that payload plus the receive time since (another payload's snapshot, or one
        without a time)."""
        sid, t = _sid(d), _time_s(d)
        if self.link_sid is _UNSET:
            if t is not None:
                self.link_sid = sid
            elif self.clock:
                self.link_sid = next(iter(self.clock))
            else:
                return None
        if t is not None and sid == self.link_sid:
            self.clock[sid] = (log_ns, t)
            return t
        last = self.clock.get(self.link_sid)
        return None if last is None else last[1] + (log_ns - last[0]) * 1e-9

    def _link(self, log_ns: int, d: dict) -> None:
        self.link_n += 1
        self.link_last = d
        t = self._link_time(log_ns, d)
        if t is None:
            self.link_untimed += 1
            t, series = (log_ns - (self.t0_ns or log_ns)) * 1e-9, self.link_rx
        else:
            series = self.link
        for name in ("lost_packets", "crc_failures", "bytes_skipped", "malformed", "unknown_ids", "dropped"):
            if name in d:
                self._ls(series, name).add(t, _num(d.get(name)))
        rej = d.get("rejected")
        if isinstance(rej, dict):
            total = 0.0
            other = 0.0
            for reason, n in rej.items():
                v = _num(n)
                if v is None:
                    continue
                total += v
                reason = str(reason)
                if reason in self.reasons or len(self.reasons) < MAX_REJECT_REASONS:
                    if reason not in self.reasons:
                        self.reasons.append(reason)
                    self._ls(series, "rejected:" + reason).add(t, v)
                else:
                    other += v
            self._ls(series, "rejected").add(t, total)
            if other:
                self._ls(series, "rejected:(other)").add(t, other)

    def _ls(self, series: dict, name: str) -> MinMaxDecimator:
        d = series.get(name)
        if d is None:
            d = series[name] = MinMaxDecimator(self.mp)
        return d


# -- plots ----------------------------------------------------------------------------------------------------------


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _t(x: Any, limit: int = 40) -> str:
    """Log text made inert for matplotlib: no mathtext (``$``), no legend-hiding leading underscore."""
    s = str(x)[:limit].replace("$", r"\$")
    return " " + s if s.startswith("_") else s


#: Decades a log y axis spans at most below its top (the larger of the data and the thresholds drawn): a χ² of
#: 1e-12 (two filters agreeing to float precision) or a first point at 1e-37 says no more than one at 1e-5, and
#: would squeeze the part that matters (around the threshold) into a sliver.
LOG_DECADES = 6

#: Width reserved right of every axes for its legend (inches), the same in every figure, so that the payload-time
#: axes of all plots are equally wide and line up one under the other on the page.
LEGEND_W = 2.3
NO_POSITIVE = (0.1, 10.0)  # log-axis limits when nothing is above zero (all drawn at the bottom)
CLIP_ABOVE = 1.25  # clipped values of a log axis are drawn this factor above its bottom
FIG_W = 10.0


#: Fixed margins (inches) around the axes: room for two-line y labels and log tick labels on the left (and the
#: flags timeline's names, in 8 pt: up to 22 characters), the x label below, a title above. Fixed margins cost nothing per figure; matplotlib's constrained layout measured every
#: label's extent on each draw and took half of the report's time.
MARGIN_L, MARGIN_B, MARGIN_T, GAP_H = 1.5, 0.55, 0.35, 0.42


def figure(rows: int, height: float, **kw):
    """A figure of ``rows`` panels sharing the payload-time x axis, with fixed margins wide enough for the labels
    (``MARGIN_*``) and a fixed column right of the axes for legends (``legend``)."""
    plt = _plt()
    fig, axes = plt.subplots(rows, 1, figsize=(FIG_W, height), sharex=True, squeeze=False, **kw)
    panel = (height - MARGIN_B - MARGIN_T - GAP_H * (rows - 1)) / rows
    fig.subplots_adjust(left=MARGIN_L / FIG_W, right=1.0 - LEGEND_W / FIG_W, bottom=MARGIN_B / height,
                        top=1.0 - MARGIN_T / height, hspace=GAP_H / max(panel, 0.1))
    return fig, axes[:, 0]


def legend(ax, **kw) -> None:
    """The legend outside the axes, right of them (never over the curves); only when something is labelled."""
    if ax.get_legend_handles_labels()[0]:
        kw.setdefault("fontsize", 8)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, frameon=False, **kw)


def _xlim(ax, t_first: float | None, t_last: float | None) -> None:
    """The payload-time span of the payload: the same on every plot of its section and on the link plot."""
    if t_first is not None and t_last is not None and t_last > t_first:
        ax.set_xlim(t_first, t_last)


def _log_limits(values: Iterable[np.ndarray], refs: Iterable[float | None] = (),
                decades: int = LOG_DECADES) -> tuple[float, float] | None:
    """y limits of a log axis: from the data's 0.5th percentile (a few points near zero, such as a first D² of
    1e-37, do not set the axis) or the lowest reference line, whichever is lower, to the top of both; never more
    than ``decades`` decades below the top. None when there is nothing positive."""
    pos = [v[np.isfinite(v) & (v > 0)] for v in (np.asarray(x, dtype=float) for x in values)]
    data = np.concatenate(pos) if pos else np.empty(0)
    refs = [r for r in refs if r is not None and r > 0 and math.isfinite(r)]
    if not len(data) and not refs:
        return None
    top = max(([float(data.max())] if len(data) else []) + refs)
    low = min(([float(np.percentile(data, 0.5))] if len(data) else []) + refs)
    low = max(low, top * 10.0 ** -decades)
    if low >= top:
        low = top / 10.0
    return low / 1.6, top * 1.6


def _on_log(ax, t: np.ndarray, v: np.ndarray, lim: tuple[float, float], **kw) -> int:
    """Plot ``v`` on ``ax`` (log y, limits ``lim``) with values at or below the bottom (zeros too) drawn along
    the bottom edge (just above it, so the line is not hidden by the frame) instead of leaving the axis; returns
    how many were moved there."""
    v = np.asarray(v, dtype=float)
    low = lim[0] * CLIP_ABOVE
    under = np.isfinite(v) & (v <= low)
    ax.plot(*_gapped(t, np.where(under, low, v)), **kw)
    n = int(under.sum())
    return -n if n and n == int(np.isfinite(v).sum()) else n  # negative: all of them


def _log_axis(ax, lim: tuple[float, float] | None, clipped: int) -> None:
    ax.set_yscale("log")
    if lim is not None:
        ax.set_ylim(*lim)
        if clipped:
            what = "all values" if clipped < 0 else "values"
            ax.plot([], [], ls="none", label=f"{what} below {lim[0] * CLIP_ABOVE:.2g}\ndrawn at the bottom")


def png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    _plt().close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _gapped(t: np.ndarray, *vs: np.ndarray, factor: float = 10.0) -> tuple[np.ndarray, ...]:
    """``(t, *vs)`` with a NaN inserted wherever consecutive times are more than ``factor`` × the median spacing
    apart, so a data gap (a stopped stream, a lost stretch of log) shows as a break, not as a straight line."""
    if len(t) < 3:
        return (t, *vs)
    dt = np.diff(t)
    pos = dt[dt > 0]
    if not len(pos):
        return (t, *vs)
    gaps = np.nonzero(dt > factor * float(np.median(pos)))[0] + 1
    if not len(gaps):
        return (t, *vs)
    return tuple(np.insert(np.asarray(a, dtype=float), gaps, np.nan) for a in (t, *vs))


def _flag_cfg(thresholds: Any, name: str) -> dict:
    if not isinstance(thresholds, dict):
        return {}
    for key in (name, name.lower()):
        v = thresholds.get(key)
        if isinstance(v, dict):
            return v
    return {}


def _threshold(thresholds: Any, name: str) -> float | None:
    return _num(_flag_cfg(thresholds, name).get("threshold"))


def _shade(ax, spans, label: str) -> None:
    first = True
    for a, b, _ in spans:
        ax.axvspan(a, b if b > a else a + 1e-3, color="0.6", alpha=0.3, lw=0, label=label if first else None)
        first = False


def _d2_panel(ax, d2, what: str, thr, spans) -> None:
    """A covariance-aware distance (χ², 3 dof) over payload time on a log axis, with its flag's threshold and the
    spans where the comparison was suspended."""
    clipped, lim = 0, None
    if d2 is not None and d2.count:
        t, v = d2.series()
        lim = _log_limits([v], [thr]) or NO_POSITIVE
        clipped = _on_log(ax, t, v, lim, lw=0.8, color="C1", label=f"{what} D²\n(χ², 3 dof)")
    if thr and thr > 0:
        ax.axhline(thr, color="C3", ls="--", lw=1, label=f"threshold {thr:.4g}")
        lim = lim or _log_limits([], [thr])
    _shade(ax, spans, "comparison\nsuspended")
    _log_axis(ax, lim, clipped)
    ax.set_ylabel(f"{what} D²")
    ax.set_xlabel("payload time [s]")
    ax.grid(alpha=0.3, which="both")
    legend(ax)


def _plot_attitude(p: PayloadData, thresholds: Any) -> str | None:
    da, d2 = p.series.get("diff_angle_deg"), p.series.get("att_d2")
    if (da is None or da.count == 0) and (d2 is None or d2.count == 0):
        return None
    fig, (a1, a2) = figure(2, 5.6)
    susp = p.suspended.spans(p.t_last)
    if da is not None and da.count:
        t, v = da.series()
        a1.plot(*_gapped(t, v), lw=0.8, color="C0", label="difference angle")
    cfg = _flag_cfg(thresholds, "ATTITUDE_DIVERGENCE")
    floor = _num(cfg.get("min_diff_deg"))
    if floor is None and _num(cfg.get("min_diff_rad")) is not None:
        floor = _num(cfg.get("min_diff_rad")) * RAD2DEG
    if floor:
        a1.axhline(floor, color="C3", ls="--", lw=1, label=f"min difference {floor:.3g}°")
    _shade(a1, susp, "comparison\nsuspended")
    a1.set_ylabel("difference angle [deg]")
    a1.grid(alpha=0.3)
    legend(a1)
    _d2_panel(a2, d2, "attitude", _threshold(thresholds, "ATTITUDE_DIVERGENCE"), susp)
    _xlim(a2, p.t_first, p.t_last)
    return png(fig)


def _plot_bias(p: PayloadData, thresholds: Any) -> str | None:
    if not any(p.series.get(f"{w}_b0") is not None for w in ("onb", "ref")) and "bias_d2" not in p.series:
        return None
    fig, axes = figure(4, 9.0)
    styles = {"onb": ("C0", "onboard"), "ref": ("C2", "reference")}
    for k, ax in enumerate(axes[:3]):
        for who, (color, label) in styles.items():
            lo, hi = p.series.get(f"{who}_b{k}_lo"), p.series.get(f"{who}_b{k}_hi")
            if lo is not None and hi is not None and lo.count and hi.count:
                tl, vlo, _ = lo.envelope()
                th, _, vhi = hi.envelope()
                n = min(len(tl), len(th))
                ax.fill_between(*_gapped(tl[:n], vlo[:n], vhi[:n]), color=color, alpha=0.18, lw=0,
                                label=f"{label} ±3σ")
            s = p.series.get(f"{who}_b{k}")
            if s is not None and s.count:
                t, v = s.series()
                ax.plot(*_gapped(t, v), lw=0.8, color=color, label=label)
        ax.set_ylabel(f"bias {'xyz'[k]} [deg/s]")
        ax.grid(alpha=0.3)
        legend(ax)
    _d2_panel(axes[3], p.series.get("bias_d2"), "bias", _threshold(thresholds, "BIAS_DIVERGENCE"),
              p.suspended.spans(p.t_last))
    _xlim(axes[3], p.t_first, p.t_last)
    return png(fig)


def _plot_health(p: PayloadData, thresholds: Any) -> str | None:
    """Reference NIS, parity χ² and the onboard/reference σ ratios, each with its flag's threshold (log y)."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    rows = []
    if _has(p, "ref_nis"):
        rows.append(("ref_nis", "reference NIS", "REFERENCE_INCONSISTENT", "window-mean\nthreshold"))
    if _has(p, "parity_chi2"):
        rows.append(("parity_chi2", "parity χ² (1 dof)", "GYRO_FAULT", "threshold"))
    if _has(p, "sigma_ratio_max") or _has(p, "sigma_ratio_min"):
        rows.append(("sigma_ratio", "σ ratio\nonboard / reference", "COVARIANCE_MISMATCH", "limits"))
    if not rows:
        return None
    fig, axes = figure(len(rows), 1.0 + 1.9 * len(rows))
    for ax, (key, label, flag, thr_label) in zip(axes, rows):
        names = ("sigma_ratio_max", "sigma_ratio_min") if key == "sigma_ratio" else (key,)
        thr = _threshold(thresholds, flag)
        thr = thr if thr and thr > 0 else None
        refs = [thr, 1.0 / thr] if (thr and key == "sigma_ratio") else [thr]
        data = [p.series[n].series() for n in names if _has(p, n)]
        lim = _log_limits([v for _, v in data], refs) or NO_POSITIVE
        clipped = []
        for k, name in enumerate(n for n in names if _has(p, n)):
            t, v = data[k]
            clipped.append(_on_log(ax, t, v, lim, lw=0.8, color=f"C{k}", label={
                "sigma_ratio_max": "largest of 6", "sigma_ratio_min": "smallest of 6"}.get(name, label)))
        clipped = -1 if clipped and all(c < 0 for c in clipped) else sum(abs(c) for c in clipped)
        if thr:
            ax.axhline(thr, color="C3", ls="--", lw=1, label=f"{flag}\n{thr_label} {thr:.4g}"
                       + (f" and 1/{thr:.4g}" if key == "sigma_ratio" else ""))
            if key == "sigma_ratio":
                ax.axhline(1.0 / thr, color="C3", ls="--", lw=1)
        _log_axis(ax, lim, clipped)
        if key == "sigma_ratio" and lim is not None and lim[1] / lim[0] < 1e3:
            # a ratio near 1: plain numbers (0.5, 1, 2) rather than 2×10⁰
            ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
            ax.yaxis.set_major_formatter(FuncFormatter(lambda y, _: f"{y:g}"))
            ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_ylabel(label, fontsize=9)
        ax.grid(alpha=0.3, which="both")
    for ax in axes:
        _shade(ax, p.suspended.spans(p.t_last), "comparison\nsuspended")
        legend(ax)
    axes[-1].set_xlabel("payload time [s]")
    _xlim(axes[-1], p.t_first, p.t_last)
    return png(fig)


def _has(p: PayloadData, name: str) -> bool:
    d = p.series.get(name)
    return d is not None and d.count > 0


def _plot_flags(p: PayloadData, fail_on: set[str]) -> str | None:
    from matplotlib.patches import Patch

    t_end = p.t_last
    rows = [(_t(name), p.flags[name].spans(t_end), "C3" if name in fail_on else "C1", True)
            for name in sorted(p.flags)]
    susp = p.suspended.spans(t_end)
    if susp:
        rows.insert(0, ("(comparison suspended)", susp, "0.55", False))
    if not rows:
        return None
    fig, (ax,) = figure(1, 1.3 + 0.45 * len(rows))
    any_open = False
    for row, (_, spans, color, mark_open) in enumerate(rows):
        for a, b, still_open in spans:
            w = b - a
            hatch = mark_open and still_open
            any_open |= hatch
            ax.barh(row, w if w > 0 else 1e-3, left=a, height=0.6, color=color, alpha=0.85,
                    hatch="//" if hatch else None, edgecolor="k" if hatch else color)
            if w <= 0:
                ax.plot([a], [row], marker="|", color=color, ms=12)
    key = []
    colors = {r[2] for r in rows}
    if "C3" in colors:
        key.append(Patch(color="C3", alpha=0.85, label="fails the verdict"))
    if "C1" in colors:
        key.append(Patch(color="C1", alpha=0.85, label="other flag"))
    if any_open:
        key.append(Patch(facecolor="w", edgecolor="k", hatch="//", label="still raised at the end"))
    if susp:
        key.append(Patch(color="0.55", alpha=0.85, label="comparison suspended"))
    ax.legend(handles=key, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, frameon=False,
              fontsize=8)
    _xlim(ax, p.t_first, p.t_last)
    ax.set_yticks(range(len(rows)))
    ax.set_yticklabels([r[0] for r in rows], fontsize=8)
    ax.set_ylim(-0.6, len(rows) - 0.4)
    ax.set_xlabel("payload time [s]")
    ax.grid(alpha=0.3, axis="x")
    return png(fig)


LINK_LABELS = {"lost_packets": "lost packets", "crc_failures": "CRC failures", "bytes_skipped": "bytes skipped",
               "rejected": "rejected values"}


def _link_counters(c: _Collector) -> tuple[dict, list[str], list[str], str]:
    """(series, counters that moved, counters that stayed 0, time base: "payload" or "receive")."""
    series, base = (c.link, "payload") if any(d.count for d in c.link.values()) else (c.link_rx, "receive")
    present = [n for n in LINK_COUNTERS if n in series and series[n].count]
    moved = [n for n in present if (series[n].max() or 0.0) != 0.0 or float(series[n].buckets()[:, _VMIN].min())]
    return series, moved, [n for n in present if n not in moved], base


def _plot_link(c: _Collector, span: tuple[float | None, float | None] = (None, None)) -> str | None:
    series, moved, _, base = _link_counters(c)
    if not moved:
        return None
    fig, axes = figure(len(moved), 1.2 + 1.9 * len(moved))
    for ax, name in zip(axes, moved):
        t, v = series[name].series()
        ax.step(t, v, where="post", lw=1, label=LINK_LABELS[name] + (" (total)" if name == "rejected" else ""))
        if name == "rejected":
            for key in sorted(k for k in series if k.startswith("rejected:")):
                tt, vv = series[key].series()
                if len(vv) and vv.max() > 0:
                    ax.step(tt, vv, where="post", lw=0.8, ls="--", label=_t(key.split(":", 1)[1]))
        top = float(v.max()) if len(v) else 0.0
        ax.set_ylim(0.0, max(1.0, top * 1.08))
        ax.set_ylabel(LINK_LABELS[name])
        ax.grid(alpha=0.3)
        legend(ax)
    if base == "payload":
        who = "" if c.link_sid is None else f" (system_id {c.link_sid})"
        axes[-1].set_xlabel(f"payload time{who} [s] (cumulative counters)")
        _xlim(axes[-1], *span)
    else:
        axes[-1].set_xlabel("receive time since the start of the log [s] (cumulative counters; the snapshots "
                            "carry no payload time)")
    return png(fig)


# -- HTML ----------------------------------------------------------------------------------------------------------

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:1.5em auto;max-width:1100px;
color:#222;padding:0 1em}
h1{margin-bottom:.2em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
.verdict{display:inline-block;font-size:2.2em;font-weight:700;padding:.15em .7em;border-radius:.3em;color:#fff}
.verdict.small{font-size:1em;padding:.05em .5em}
.pass{background:#2e7d32}.fail{background:#c62828}.unknown{background:#757575}
.inconclusive{background:#b26a00}
.headline{display:flex;flex-wrap:wrap;align-items:center;gap:.6em 1.2em;margin:.4em 0}
.station{font-size:1.1em}.detail{margin:.3em 0 .8em}.detail li{margin:.15em 0}
table{border-collapse:collapse;margin:.6em 0;font-size:.9em}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:left;vertical-align:top}
th{background:#f3f3f3}td.num{text-align:right;font-variant-numeric:tabular-nums}
td.ev{max-width:40em}
table.evidence{margin:0;font-size:.85em}table.evidence th,table.evidence td{padding:.05em .4em;border-color:#e2e2e2}
table.evidence th{background:#fafafa;font-weight:500;font-family:ui-monospace,Menlo,Consolas,monospace}
table.evidence td.num{max-width:28em;word-break:break-word}td.unit{color:#555}
img{max-width:100%;height:auto;display:block;margin:.5em 0}
.note{color:#666;font-size:.9em}.warn{color:#b26a00;font-weight:600}
"""


def _e(x: Any) -> str:
    return html.escape("" if x is None else str(x), quote=True)


def _fmt(x: Any, nd: int = 4) -> str:
    f = _num(x)
    if f is None:
        return _e(x) if x is not None else "—"
    if f == int(f) and abs(f) < 1e15:
        return str(int(f))
    return f"{f:.{nd}g}"


#: Units read from the end of an evidence or counter key (the monitor's naming: ``diff_angle_deg``,
#: ``bias_diff_dps``, ``held_s`` ...), longest suffix first.
_UNIT_SUFFIXES = (("_rad_s", "rad/s"), ("_dps", "deg/s"), ("_deg", "deg"), ("_rad", "rad"), ("_us", "µs"),
                  ("_ms", "ms"), ("_ns", "ns"), ("_hz", "Hz"), ("_s", "s"), ("_bytes", "bytes"), ("_pct", "%"))


def unit_of(key: Any) -> str:
    """The unit a key's name gives (``held_s`` → s, ``rates_dps`` → deg/s, ``att_d2`` → χ²), or ""."""
    k = str(key).lower()
    for suffix, unit in _UNIT_SUFFIXES:
        if k.endswith(suffix):
            return unit
    if k.endswith("d2") or "chi2" in k:
        return "χ²"
    return ""


def _value_text(x: Any, depth: int = 0) -> str:
    if isinstance(x, (list, tuple)):
        if not x:
            return "none"
        if depth > 3:
            return "…"
        items = [_value_text(v, depth + 1) for v in x[:24]]
        return "[" + ", ".join(items) + (", …" if len(x) > 24 else "") + "]"
    if isinstance(x, dict):
        return evidence_text(x, 200) if x else "none"
    if isinstance(x, str):
        return x[:200]
    return number(x, EVIDENCE_DIGITS)


def evidence_rows(ev: Any, limit: int = MAX_EVIDENCE_ROWS) -> list[tuple[str, str, str]]:
    """Evidence (the dict a monitor event carries) as ``(key, value, unit)`` rows for a table: numbers to
    ``EVIDENCE_DIGITS`` significant digits (integral ones as integers), lists on one row, a nested dict as
    ``outer.inner`` rows (its unit from the outer key unless the inner one names one), an empty list or dict
    as "none". At most ``limit`` rows; one more says how many were left out. Not a dict: one row ``("", value)``."""
    if not isinstance(ev, dict):
        return [("", _value_text(ev), "")]
    rows: list[tuple[str, str, str]] = []
    total = 0

    def walk(d: dict, prefix: str, unit: str, depth: int) -> None:
        nonlocal total
        for k, v in d.items():
            key = f"{prefix}{k}"[:100]
            u = unit_of(k) or unit
            if isinstance(v, dict) and v and depth < 3:
                walk(v, key + ".", u, depth + 1)
                continue
            total += 1
            if len(rows) < limit:
                rows.append((key, _value_text(v), u))

    walk(ev, "", "", 0)
    if total > len(rows):
        rows.append(("…", f"{total - len(rows)} more", ""))
    return rows


_NUM = " class='num'"


def _evidence_table(rows: list[tuple[str, str, str]]) -> str:
    """Evidence rows (``evidence_rows``) as a small key | value | unit table."""
    if not rows:
        return ""
    body = "".join(f"<tr><th>{_e(k)}</th><td{_NUM if _num(v) is not None or v.startswith('[') else ''}>"
                   f"{_e(v)}</td><td class='unit'>{_e(u)}</td></tr>" for k, v, u in rows)
    return f"<table class='evidence'>{body}</table>"


def _kv_table(d: dict, title: str | None = None) -> str:
    rows = []
    for k, v in d.items():
        if isinstance(v, dict):
            v = ", ".join(f"{_e(kk)}: {_fmt(vv)}" for kk, vv in v.items()) or "none"
            rows.append(f"<tr><th>{_e(k)}</th><td>{v}</td></tr>")
        elif isinstance(v, (list, tuple)):
            rows.append(f"<tr><th>{_e(k)}</th><td>{_e(_value_text(v))}</td></tr>")
        else:
            cls = " class='num'" if _num(v) is not None else ""
            rows.append(f"<tr><th>{_e(k)}</th><td{cls}>{_fmt(v)}</td></tr>")
    head = f"<h3>{_e(title)}</h3>" if title else ""
    return head + "<table>" + "".join(rows) + "</table>" if rows else head + "<p class='note'>none</p>"


def _flags_table(flags: Any) -> str:
    if not isinstance(flags, list) or not flags:
        return "<p>No flag was raised.</p>"
    with_sid = any(isinstance(f, dict) and "system_id" in f for f in flags)
    rows = ["<tr><th>flag</th>" + ("<th>system</th>" if with_sid else "")
            + "<th>raised [s]</th><th>cleared [s]</th><th>evidence</th></tr>"]
    for f in flags:
        if not isinstance(f, dict):
            continue
        cleared = f.get("cleared_s")
        sid = f"<td>{_e(f.get('system_id'))}</td>" if with_sid else ""
        rows.append(
            f"<tr><td>{_e(f.get('name'))}</td>{sid}<td class='num'>{_fmt(f.get('raised_s'), 6)}</td>"
            f"<td class='num'>{_fmt(cleared, 6) if cleared is not None else 'still raised'}</td>"
            f"<td>{_evidence_table(evidence_rows(f.get('evidence'))) if f.get('evidence') else ''}</td></tr>")
    return "<table>" + "".join(rows) + "</table>"


def _metrics_table(metrics: Any) -> str:
    if not isinstance(metrics, dict) or not metrics:
        return "<p class='note'>no metrics in the summary</p>"
    if all(isinstance(m, dict) and m.get("n") == 0 for m in metrics.values()):
        return ("<p class='note'>none: " + _e(", ".join(str(k) for k in metrics))
                + " have no samples (no onboard estimate was compared with the reference)</p>")
    stats: list[str] = []
    for m in metrics.values():
        if isinstance(m, dict):
            for k in m:
                if k not in stats:
                    stats.append(str(k))
    rows = ["<tr><th>metric</th>" + "".join(f"<th>{_e(s)}</th>" for s in stats) + "</tr>"]
    for name, m in metrics.items():
        if isinstance(m, dict):
            rows.append(f"<tr><td>{_e(name)}</td>" + "".join(f"<td class='num'>{_fmt(m.get(s))}</td>"
                                                            for s in stats) + "</tr>")
        else:
            rows.append(f"<tr><td>{_e(name)}</td><td class='num' colspan='{max(1, len(stats))}'>{_fmt(m)}</td></tr>")
    return "<table>" + "".join(rows) + "</table>"


def _events_table(c: _Collector) -> str:
    if not c.events_total:
        return "<p class='note'>no monitor events in the log</p>"
    rows = ["<tr><th>time [s]</th><th>system</th><th>flag</th><th>kind</th><th>message</th><th>evidence</th></tr>"]
    for ev in c.events:
        rows.append(f"<tr><td class='num'>{_fmt(ev['time_s'], 7)}</td><td>{_e(ev['system_id'])}</td>"
                    f"<td>{_e(ev['flag'])}</td><td>{_e(ev['kind'])}</td><td class='ev'>{_e(ev['message'])}</td>"
                    f"<td>{_evidence_table(ev['evidence'])}</td></tr>")
    more = c.events_total - len(c.events)
    tail = f"<p class='note'>{more} further events not listed (see /monitor/events in the MCAP).</p>" if more else ""
    return "<table>" + "".join(rows) + "</table>" + tail


def safe_plot(fn, *args) -> str | None | Exception:
    """A plot's data URI, None when there is nothing to plot, or the exception: one bad plot must not cost the
    whole report."""
    try:
        return fn(*args)
    except Exception as e:  # noqa: BLE001 - reported on the page
        _plt().close("all")
        return e


def image(uri: str | None | Exception, alt: str, missing: str) -> str:
    if isinstance(uri, Exception):
        return f"<p class='warn'>The {_e(alt)} plot failed: {_e(type(uri).__name__)}: {_e(uri)}</p>"
    if uri is None:
        return f"<p class='note'>{_e(missing)}</p>"
    return f"<img alt='{_e(alt)}' src='{uri}'>"


def _payload_section(sid: Any, p: PayloadData, thresholds: Any, fail_on: set[str], multi: bool,
                     psum: Any = None) -> str:
    title = "Payload" if sid is None else f"Payload system_id {sid}"
    if sid is None and multi:
        title = "Station / link (no system_id)"
    parts = [f"<h2>{_e(title)}</h2>"]
    if isinstance(psum, dict):  # summary.json -> payloads[str(system_id)]
        v = str(psum.get("verdict", "")).lower()
        if v:
            cls = verdict_class(v)
            parts.append(f"<p>Verdict for this payload: <span class='verdict small {cls}'>{_e(v.upper())}</span></p>")
        if isinstance(psum.get("metrics"), dict):
            parts.append(_metrics_table(psum["metrics"]))
        ref = psum.get("reference")
        if isinstance(ref, dict):
            parts.append(_kv_table(ref, "Reference filter"))
    span = (f"payload time {p.t_first:.3f} s … {p.t_last:.3f} s"
            if p.t_first is not None and p.t_last is not None else "no timed data")
    parts.append(f"<p class='note'>{_e(span)}; onboard estimates {p.n_estimates}, reference estimates "
                 f"{p.n_reference}, metric sets {p.n_metrics}.</p>")
    da = p.series.get("diff_angle_deg")
    if da is not None and da.count:
        parts.append(f"<p>Largest difference angle in the log: <b>{_fmt(da.max())}°</b>.</p>")
    parts.append("<h3>Difference angle and attitude D²</h3>")
    parts.append(image(safe_plot(_plot_attitude, p, thresholds), "difference angle and attitude D2",
                      "no monitor metrics for this payload"))
    parts.append("<h3>Gyro bias: onboard vs reference, ±3σ</h3>")
    parts.append(image(safe_plot(_plot_bias, p, thresholds), "onboard and reference bias",
                      "no estimates for this payload"))
    parts.append("<h3>Reference NIS, gyro parity, covariance ratio</h3>")
    parts.append(image(safe_plot(_plot_health, p, thresholds), "monitor health",
                      "no NIS, parity or sigma-ratio metrics for this payload"))
    parts.append("<h3>Flags timeline</h3>")
    parts.append(image(safe_plot(_plot_flags, p, fail_on), "flags timeline", "no flag was raised or cleared"))
    merged = sum(iv.merged for iv in p.flags.values())
    if merged:
        parts.append(f"<p class='note'>{merged} flag intervals were merged with a neighbour to bound memory.</p>")
    return "\n".join(parts)


def _link_section(c: _Collector, summary_link: Any) -> str:
    parts = ["<h2>Link statistics</h2>"]
    _, moved, flat, base = _link_counters(c)
    p = c.payloads.get(c.link_sid) if c.link_sid is not _UNSET else None
    span = (p.t_first, p.t_last) if p is not None else (None, None)
    if moved:
        parts.append(image(safe_plot(_plot_link, c, span), "link statistics", ""))
    if flat:
        parts.append("<p>" + "; ".join(f"{_e(LINK_LABELS[n])}: <b>none</b>" for n in flat)
                     + f" <span class='note'>(0 in all {c.link_n} snapshots, not plotted)</span></p>")
    if not c.link_n:
        parts.append("<p class='note'>no /link/stats messages in the log</p>")
    elif base == "payload" and c.link_untimed:
        parts.append(f"<p class='note'>{c.link_untimed} snapshots came before any payload time and are not "
                     "plotted.</p>")
    last = c.link_last
    if isinstance(last, dict):
        scalars = {k: v for k, v in last.items() if not isinstance(v, (dict, list))}
        nested = {k: v for k, v in last.items() if isinstance(v, dict)}
        parts.append(_kv_table({**scalars, **nested}, f"Final counters (last of {c.link_n} /link/stats snapshots)"))
    if isinstance(summary_link, dict) and summary_link:
        parts.append(_kv_table(summary_link, "Link (summary.json)"))
    return "\n".join(parts)


_VERDICTS = ("pass", "fail", "inconclusive")


def verdict_class(v: Any) -> str:
    v = str(v).lower()
    return v if v in _VERDICTS else "unknown"


def badge(text: str, cls: str, small: bool = False) -> str:
    return f"<span class='verdict{' small' if small else ''} {cls}'>{_e(text)}</span>"


def _names(x: Any) -> str:
    if isinstance(x, dict):
        x = list(x)
    if isinstance(x, (list, tuple)) and x:
        return ", ".join(str(n) for n in x)
    return "none"


def _reason_items(summary: dict) -> list[str]:
    """``summary["verdict_reasons"]`` ({"reason": code, "message": sentence} each) as list items."""
    items = []
    rs = summary.get("verdict_reasons")
    for r in rs if isinstance(rs, list) else ():
        if isinstance(r, dict):
            code, msg = r.get("reason"), r.get("message")
            items.append(f"<li><code>{_e(code)}</code>: {_e(msg)}</li>" if code is not None
                         else f"<li>{_e(msg)}</li>")
        elif r:
            items.append(f"<li>{_e(r)}</li>")
    return items


def _expectation_detail(e: dict) -> tuple[str, str, list[str]]:
    """(headline, class, detail items) of a scenario replay's ``summary["expectation"]``."""
    absent = f"; must stay clear: {_e(_names(e.get('absent_flags')))}" if e.get("absent_flags") else ""
    items = [f"<li>expected: verdict <b>{_e(e.get('expected_verdict'))}</b>, flags "
             f"{_e(_names(e.get('expected_flags')))}{absent}</li>",
             f"<li>got: verdict <b>{_e(e.get('verdict'))}</b>, flags raised {_e(_names(e.get('raised_flags')))}</li>"]
    if e.get("missing"):
        items.append(f"<li class='warn'>missing (expected, never raised): {_e(_names(e['missing']))}</li>")
    if e.get("unexpected"):
        items.append(f"<li class='warn'>unexpected (raised, must stay clear): {_e(_names(e['unexpected']))}</li>")
    late = e.get("too_late")
    if isinstance(late, dict) and late:
        limit = e.get("latency_limit_s")
        items.append("<li class='warn'>too late: " + ", ".join(
            f"{_e(n)} raised {_e(number(t, 4))} s after the fault start" for n, t in late.items())
            + f" (limit {_e(number(limit, 4))} s)</li>")
    exceeded = e.get("truth_exceeded")
    if isinstance(exceeded, dict):
        for key, x in exceeded.items():
            got = "nothing to check" if x.get("value") is None else number(x["value"], 4)
            at = f" at {number(x['at_s'], 4)} s" if x.get("at_s") is not None else ""
            items.append(f"<li class='warn'>truth bound exceeded: {_e(key)} {_e(got)} &gt; "
                         f"{_e(number(x.get('limit'), 4))}{_e(at)}</li>")
    lat = e.get("latency_s")
    if isinstance(lat, dict) and lat and not late:
        items.append("<li>latency from the fault start: " + ", ".join(
            f"{_e(n)} {_e(number(t, 4))} s" for n, t in lat.items()) + "</li>")
    if str(e.get("verdict", "")).lower() == "inconclusive":
        return "EXPECTATION NOT CHECKED", "inconclusive", items
    if e.get("matched") is True:
        return "EXPECTATION MATCHED", "pass", items
    if e.get("matched") is False:
        return "EXPECTATION NOT MATCHED", "fail", items
    return "EXPECTATION UNKNOWN", "unknown", items


def _replay_check_detail(r: dict) -> tuple[str, str, list[str]]:
    """(headline, class, detail items) of a log replay's ``summary["replay_check"]``."""
    items = [f"<li>log: {_e(r.get('log'))}</li>"]
    no_result = no_recorded_result(r)
    if no_result:
        items.append(f"<li class='warn'>{_e(r.get('note') or NO_RECORDED_RESULT)}</li>")
    else:
        items.append(f"<li>recorded verdict <b>{_e(r.get('recorded_verdict'))}</b>, now <b>{_e(r.get('verdict'))}</b>"
                     f" (same verdict: {_e(r.get('same_verdict'))}, same flags: {_e(r.get('same_flags'))})</li>")
    items.append(f"<li>{_e(r.get('compared'))} reference estimates compared, {_e(r.get('unmatched'))} unmatched; "
                 f"largest attitude difference {_e(number(r.get('max_attitude_diff_rad'), 4))} rad (tolerance "
                 f"{_e(number(r.get('tolerance_rad'), 4))} rad), bias {_e(number(r.get('max_bias_diff_rad_s'), 4))} "
                 "rad/s</li>")
    if no_result:
        return "LOG REPLAY NOT CHECKED", "inconclusive", items
    if r.get("reproduced") is True:
        return "REPRODUCED", "pass", items
    return "NOT REPRODUCED", "fail", items


def _headline(summary: dict) -> tuple[str, str]:
    """(title, HTML) of the page's head. A scenario replay leads with its expectation (matched or not, and why), a
    log replay with whether it reproduced the log, anything else with the station verdict; the station verdict
    (pass, fail, inconclusive) stands beside it, an inconclusive one with its reasons under it."""
    verdict = str(summary.get("verdict", "unknown")).lower()
    vcls = verdict_class(verdict)
    exp, chk = summary.get("expectation"), summary.get("replay_check")
    parts = []
    if isinstance(exp, dict) or isinstance(chk, dict):
        head, cls, items = _expectation_detail(exp) if isinstance(exp, dict) else _replay_check_detail(chk)
        items += [f"<li>{_e(line)}</li>" for line in truth_lines(summary)]  # a replay's errors against the truth
        if isinstance(exp, dict) and vcls == "inconclusive":
            head, cls = "EXPECTATION NOT CHECKED", "inconclusive"
        rp = summary.get("replay")
        errors = [f"{k.replace('_', ' ')}: {rp[k]}" for k in ("payload_error", "stimulator_error")
                  if isinstance(rp, dict) and rp.get(k)]
        if errors:
            head, cls = "REPLAY ERROR", "fail"
            items += [f"<li class='warn'>{_e(x)}</li>" for x in errors]
        title = f"{head} (station {verdict.upper()})"
        parts.append(f"<div class='headline'>{badge(head, cls)}<span class='station'>station verdict "
                     f"{badge(verdict.upper(), vcls, small=True)}</span></div>")
        parts.append("<ul class='detail'>" + "".join(items) + "</ul>")
    else:
        title = verdict.upper()
        parts.append(f"<p>{badge(verdict.upper(), vcls)}</p>")
    if vcls == "inconclusive":
        reasons = _reason_items(summary) or ["<li>no reason given in the summary</li>"]
        parts.append("<p>The station could not decide pass or fail:</p><ul class='detail'>" + "".join(reasons)
                     + "</ul>")
    if summary.get("stopped_by_user"):
        parts.append("<p class='warn'>Stopped by user (Ctrl-C).</p>")
    return title, "\n".join(parts)


def write_report(mcap_path: str | os.PathLike, summary: dict, out_html: str | os.PathLike,
                 max_points: int = 4000) -> Path:
    """Write the run report to ``out_html`` and return its path.

    ``mcap_path``: the run's MCAP (read once, streaming; a truncated file is read up to its last complete chunk
    and the page says so). ``summary``: the summary.json dict (verdict, counts, link, flags, metrics, thresholds,
    outputs; any key may be missing). ``max_points``: buckets per plotted series (each keeps its min and max).
    """
    summary = summary if isinstance(summary, dict) else {}
    c = _Collector(max_points)
    it = logread.read_messages(mcap_path, topics=TOPICS)
    for topic, log_ns, d in it:
        c.take(topic, log_ns, d)
    thresholds = summary.get("thresholds") or {}
    fail_on_raw = summary.get("fail_on") or (thresholds.get("fail_on") if isinstance(thresholds, dict) else None)
    fail_on = {str(x) for x in fail_on_raw} if isinstance(fail_on_raw, (list, tuple)) else {
        "ATTITUDE_DIVERGENCE", "BIAS_DIVERGENCE", "COVARIANCE_MISMATCH", "GYRO_FAULT"}

    title, headline = _headline(summary)
    head = ["<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
            "<meta name='viewport' content='width=device-width,initial-scale=1'>",
            f"<title>gse report: {_e(title)}</title><style>{CSS}</style></head><body>",
            "<h1>gse run report</h1>", headline]
    info = {}
    for key in ("scenario", "replay", "source", "input", "mode", "transport", "started", "finished",
                "expected_verdict", "interrupted", "stopped_by_user", "input_truncated", "wall_clock"):
        v = summary.get(key)
        if isinstance(v, dict):
            for k2, v2 in list(v.items())[:8]:
                if isinstance(v2, (dict, list)):
                    continue
                if str(k2).endswith("_unix_s") and _num(v2) is not None:
                    # seconds since the epoch, as recorded; the date beside it when the summary has none
                    info[f"{key}.{k2}"] = f"{_num(v2):.3f}"
                    iso = f"{key}.{str(k2)[:-len('_unix_s')]}_utc"
                    if iso[len(key) + 1:] not in v:
                        info[iso] = datetime.datetime.fromtimestamp(_num(v2), datetime.timezone.utc).isoformat(
                            timespec="seconds")
                    continue
                info[f"{key}.{k2}"] = _fmt(v2, 8) if _num(v2) is not None else v2
        elif v is not None and not isinstance(v, list):
            info[key] = v
    info["log"] = os.fspath(mcap_path)
    rows = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in info.items())
    head.append(f"<table>{rows}</table>")
    if it.truncated:
        head.append(f"<p class='warn'>The MCAP log is truncated ({_e(it.error)}); the plots show it up to its "
                    f"last complete chunk ({it.chunks} chunks read).</p>")
    if it.skipped:
        head.append(f"<p class='warn'>{it.skipped} messages could not be parsed and were skipped.</p>")

    body = ["<h2>Flags</h2>", _flags_table(summary.get("flags")),
            "<h2>Metrics</h2>", _metrics_table(summary.get("metrics"))]
    counts = summary.get("counts")
    if isinstance(counts, dict):
        body.append(_kv_table(counts, "Counts (summary.json)"))
    body.append(_kv_table(c.topic_counts, "Messages read from the log, by topic"))

    payload_summaries = summary.get("payloads")
    sids = list(c.payloads)
    multi = len([s for s in sids if s is not None]) > 1
    if not multi and None in c.payloads and len(sids) == 2:
        # one payload plus station-level events (no system_id): fold them into that payload's section
        other = next(s for s in sids if s is not None)
        none, tgt = c.payloads[None], c.payloads[other]
        for name, iv in none.flags.items():
            tgt.flags[name if name not in tgt.flags else f"{name} (no system_id)"] = iv
        none.flags = {}
        if not (none.n_estimates or none.n_reference or none.n_metrics):
            del c.payloads[None]
            sids = [other]
    if not sids:
        body.append("<p class='warn'>The log holds no estimates, metrics or events.</p>")
    if c.ignored:
        body.append(f"<p class='warn'>More than {MAX_PAYLOADS} system ids in the log: {c.ignored} messages of "
                    f"further ids are not plotted.</p>")
    for sid in sorted(sids, key=lambda s: (s is None, str(s))):
        psum = payload_summaries.get(str(sid)) if isinstance(payload_summaries, dict) and sid is not None else None
        body.append(_payload_section(sid, c.payloads[sid], thresholds, fail_on, multi, psum))
    body.append(_link_section(c, summary.get("link")))
    body.append("<h2>Monitor events</h2>")
    kinds = ", ".join(f"{_e(k)}: {n}" for k, n in sorted(c.events_by_kind.items()))
    body.append(f"<p class='note'>{c.events_total} events ({kinds}).</p>" if c.events_total else "")
    body.append(_events_table(c))
    outputs = summary.get("outputs")
    if isinstance(outputs, dict) and outputs:
        body.append(_kv_table(outputs, "Outputs"))
    body.append("<p class='note'>How to read this page: docs/report.md in the gse repository.</p></body></html>")

    out = Path(out_html)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text("\n".join(head + body), encoding="utf-8")
    os.replace(tmp, out)
    return out
