"""The live terminal display of ``gse live``: per-stream rates, latest difference angle, flag states, link errors.

Refreshed a few times a second with rich; reads the Station's counters, never blocks the receive loop.
"""

from __future__ import annotations

import time
from collections import deque

from rich.console import Group
from rich.live import Live
from rich.markup import escape
from rich.panel import Panel
from rich.table import Table

from gse.station.monitor_config import FLAG_NAMES


class LiveDisplay:
    """``update(station, item)`` after every item; ``event(d)`` for each monitor event; use as a context manager."""

    def __init__(self, title: str, refresh_hz: float = 4.0, enabled: bool = True) -> None:
        self.title = title
        self.enabled = enabled
        self._live = Live(refresh_per_second=refresh_hz, transient=False) if enabled else None
        self._period = 1.0 / refresh_hz
        self._next = 0.0
        self._history: deque = deque(maxlen=64)  # (wall time, counts snapshot) for rates
        self._events: deque = deque(maxlen=6)

    def __enter__(self):
        if self._live is not None:
            self._live.__enter__()
        return self

    def __exit__(self, *exc):
        if self._live is not None:
            self._live.__exit__(*exc)

    def event(self, d: dict) -> None:
        self._events.append(d)

    def update(self, station, item) -> None:
        now = time.monotonic()
        if self._live is None or now < self._next:
            return
        self._next = now + self._period
        self._history.append((now, dict(station.counts)))
        self._live.update(self.render(station))

    def _rates(self) -> dict[str, float]:
        if len(self._history) < 2:
            return {}
        t1, c1 = self._history[-1]
        for t0, c0 in self._history:
            if t1 - t0 <= 2.0:
                break
        dt = max(t1 - t0, 1e-6)
        return {k: (v - c0.get(k, 0)) / dt for k, v in c1.items()}

    def render(self, station):
        rates = self._rates()
        streams = Table(title="streams", expand=False)
        streams.add_column("type")
        streams.add_column("count", justify="right")
        # headers with a unit are escaped: rich would take "[Hz]" for a markup tag and print nothing of it
        streams.add_column(escape("rate [Hz]"), justify="right")
        for k in sorted(station.counts):
            streams.add_row(k, str(station.counts[k]), f"{rates.get(k, 0.0):.1f}")
        mon = Table(title="monitor")
        mon.add_column("payload")
        mon.add_column(escape("diff angle [deg]"), justify="right")
        mon.add_column(escape("bias diff [deg/s]"), justify="right")
        mon.add_column("raised flags")
        for sid, ch in sorted(station.channels.items()):
            m = ch.last_metrics or {}
            da = m.get("diff_angle_deg")
            bd = m.get("bias_diff_norm_dps")
            raised = sorted(ch.monitor.raised)
            mon.add_row(str(sid), "—" if da is None else f"{da:.4f}", "—" if bd is None else f"{bd:.5f}",
                        escape(", ".join(raised)) if raised else "[green]none[/]")
        st = station.link_stats
        link = Table(title="link")
        for col in ("bytes in", "CRC fail", "skipped B", "lost", "unknown", "rejected"):
            link.add_column(col, justify="right")
        link.add_row(str(st.bytes_in), str(st.crc_failures), str(st.bytes_skipped), str(st.lost_packets),
                     str(st.unknown_ids), str(sum(st.rejected.values())))
        flags = Table(title="flags", show_header=False)
        for name in FLAG_NAMES:
            on = any(name in ch.monitor.raised for ch in station.channels.values())
            flags.add_row(name, "[bold red]RAISED[/]" if on else "[green]ok[/]")
        quiet_s = (time.time_ns() - station.last_rx_ns) * 1e-9 if station.last_rx_ns else None
        flags.add_row("LINK_SILENT", f"[bold red]RAISED[/] (nothing for {quiet_s:.0f} s)" if station.silent
                      else "[green]ok[/]")
        ev = "\n".join(escape(f"{e.get('time_s', 0):9.2f} s  {e.get('flag', '')} {e.get('kind', '')}: "
                              f"{e.get('message', '')}") for e in self._events) or "no events"
        return Panel(Group(streams, mon, link, flags, Panel(ev, title="latest events")), title=self.title)
