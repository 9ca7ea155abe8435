"""Replay: the simulated payload on a real link against the station, and the station playing the ACS.

Three parties, each in its own thread, talking only through the link (UDP or TCP on 127.0.0.1, a pty pair for
serial, python-can's virtual bus for CAN):

- the **station** (``gse.cli.run.run_station`` on the station's end of the link): decodes, runs the reference and the
  monitor, records MCAP — exactly as for a live link;
- the **stimulator** (the station's ACS role, also used for HIL by ``gse live --stimulus``): sends each ACS
  attitude as a time-tagged ``AcsStimulus``, ``lead_s`` of payload time before its tag (at ``--speed max``: the
  whole schedule first);
- the **simulated payload** (``PayloadRunner``): takes gyro samples at the payload rate, applies each stimulus at
  its tag (or at the first tick after a late arrival), and sends its telemetry through the scenario's link
  conditions. ``gse simulate`` (replay/standalone.py) runs it alone on a link, for a station in another process.

Pacing: payload time advances at ``speed`` × real time; ``speed = inf`` (``--speed max``) runs as fast as the
parts allow. Because stimuli are applied at their tags, not at their arrival, a run is deterministic for a seed
at any speed as long as stimuli arrive before their tags.
"""

from __future__ import annotations

import heapq
import math
import os
import select
import threading
import time
import uuid
from dataclasses import dataclass, field

import numpy as np

from decoders.can import CanEncoder
from decoders.can_sources import CanBusSource, open_can_bus
from decoders.mavlink import MavlinkDecoder, MavlinkEncoder
from decoders.bulk_sources import BulkSerialSource, BulkTcpSource, BulkUdpSource
from decoders.links import STATION_COMPONENT, STATION_SYSTEM_ID, encoder_for
from decoders.mavlink_sources import TcpSource, UdpSource
from decoders.samples import AcsStimulus, FilterReset
from decoders.source import Source, SourceError

from .link import LinkConditions
from .payload import AcsSimulator, SimulatedPayload
from .recordings import PAYLOAD_COMPONENT
from .scenario import Scenario
from .scenario_sections import link_settings

LINKS = ("udp", "tcp", "serial", "can")


class Pacer:
    """Maps payload time to wall time at ``speed`` × real time (``inf``: no waiting)."""

    def __init__(self, speed: float) -> None:
        self.speed = speed
        self.start = time.monotonic()

    @property
    def paced(self) -> bool:
        return math.isfinite(self.speed)

    def wait_until(self, t_us: int, stop: threading.Event) -> None:
        if not self.paced:
            return
        target = self.start + t_us * 1e-6 / self.speed
        while not stop.is_set():
            dt = target - time.monotonic()
            if dt <= 0:
                return
            stop.wait(min(dt, 0.05))

    def now_us(self) -> int:
        return int((time.monotonic() - self.start) * self.speed * 1e6) if self.paced else 0


# ---------------------------------------------------------------------------------------------- payload endpoints
class SourceEndpoint:
    """The payload's end of a link that a Source can drive (UDP, TCP, CAN bus): send, and poll the uplink."""

    def __init__(self, source: Source) -> None:
        self.source = source
        self.transport = source.transport

    def send(self, packet) -> None:
        self.source.send(packet)

    def poll(self) -> list:
        out = []
        while True:
            item = self.source.read(timeout=0)
            if item is None:
                return out
            out += item.samples

    def close(self) -> None:
        self.source.close()


class PtyEndpoint:
    """The payload's end of a pty pair (the station opens the other end as a serial port)."""

    transport = "mavlink"

    def __init__(self, master_fd: int, signing_key=None) -> None:
        self.fd = master_fd
        self.decoder = MavlinkDecoder(None, signing_key)

    def send(self, packet: bytes) -> None:
        view = memoryview(packet)
        while view:
            try:
                n = os.write(self.fd, view)
            except BlockingIOError:
                select.select([], [self.fd], [], 0.05)
                continue
            view = view[n:]

    def poll(self) -> list:
        out = []
        while select.select([self.fd], [], [], 0)[0]:
            try:
                data = os.read(self.fd, 65536)
            except OSError:
                break
            if not data:
                break
            out += self.decoder.feed(data, time.time_ns())
        return out

    def close(self) -> None:
        try:
            os.close(self.fd)
        except OSError:
            pass


@dataclass
class LinkPair:
    """Both ends of a replay link: the station's Source and the payload's endpoint."""

    kind: str
    station: Source
    payload: object
    description: str
    _keep: list = field(default_factory=list)  # fds to close at the end

    def close(self) -> None:
        self.payload.close()
        for fd in self._keep:
            try:
                os.close(fd)
            except OSError:
                pass


def open_link_pair(kind: str, *, limits=None, signing_key=None) -> LinkPair:
    """Open a real link of ``kind`` (udp, tcp, serial, can) on this machine, both ends."""
    if kind == "udp":
        st = BulkUdpSource("127.0.0.1", 0, listen=True, limits=limits, signing_key=signing_key)
        host, port = st.address
        pl = UdpSource(host, port, listen=False, signing_key=signing_key)
        return LinkPair(kind, st, SourceEndpoint(pl), f"udpin:{host}:{port}")
    if kind == "tcp":
        st = BulkTcpSource("127.0.0.1", 0, server=True, limits=limits, signing_key=signing_key)
        host, port = st.address
        pl = TcpSource(host, port, server=False, signing_key=signing_key)
        return LinkPair(kind, st, SourceEndpoint(pl), f"tcpin:{host}:{port}")
    if kind == "serial":
        master, slave = os.openpty()
        os.set_blocking(master, False)
        name = os.ttyname(slave)
        st = BulkSerialSource(name, 115200, limits=limits, signing_key=signing_key)
        return LinkPair(kind, st, PtyEndpoint(master, signing_key), f"serial:{name}:115200", [slave])
    if kind == "can":
        channel = f"gse-replay-{uuid.uuid4().hex[:8]}"
        spec = f"can:virtual:{channel}"
        st = CanBusSource(open_can_bus(spec), limits, name=spec)
        pl = CanBusSource(open_can_bus(spec), None, name=spec)
        return LinkPair(kind, st, SourceEndpoint(pl), spec)
    raise SourceError(f"unknown replay link {kind!r}; choose one of {', '.join(LINKS)}")


# ---------------------------------------------------------------------------------------------- the two actors
class PayloadRunner(threading.Thread):
    """The simulated payload speaking a link. ``done`` is set when it has sent its last packet."""

    def __init__(self, scn: Scenario, endpoint, *, seed: int, pacer: Pacer, system_id: int = 1,
                 signing_key=None, expected_stimuli: int = 0, stop: threading.Event | None = None,
                 received=None, window: int = 16384, stimulator_done: threading.Event | None = None,
                 can_send=None, on_start=None) -> None:
        super().__init__(name="gse-simulated-payload", daemon=True)
        # A payload alone on a link it listens on (``gse simulate`` on udpin:/tcpin:) has nobody to send to until
        # a ground station is heard: ``can_send()`` says when it has one; ``on_start()`` is called once, when it
        # starts sending (its clock starts there).
        self.can_send = can_send
        self.on_start = on_start
        self.stimulator_done = stimulator_done  # set when the stimulator has sent its whole schedule
        self.received = received  # callable: bytes the station has read (for --speed max)
        self.window = window
        self.bytes_out = 0  # every byte put on the link: telemetry (after the link conditions) and HEARTBEATs
        self.scn = scn
        self.endpoint = endpoint
        self.pacer = pacer
        self.payload = SimulatedPayload(scn, seed, system_id)
        if endpoint.transport == "can":
            self.encode = CanEncoder(system_id).encode
            self._hello = None
        else:
            mav = MavlinkEncoder(system_id, PAYLOAD_COMPONENT, signing_key=signing_key)
            self.encode = lambda s: [mav.encode(s)]
            self._hello = mav.heartbeat  # same encoder: one sequence-number stream
        self.link = LinkConditions(link_settings(scn), np.random.default_rng([seed, 3]),
                                   byte_link=endpoint.transport != "can")
        self.expected_stimuli = expected_stimuli
        self.stop_event = stop or threading.Event()
        self.done = threading.Event()
        self.error: BaseException | None = None
        self.stimuli_received = 0
        self.stimuli_late = 0
        self.resets_received = 0
        self.started = False  # it has started sending
        self.packets_out = 0
        self.hellos = 0  # HEARTBEATs sent so a listening station learns the payload's address
        self._queue: list = []  # (tag_us, seq, stimulus)
        self._seq = 0

    def _take_uplink(self) -> None:
        for cmd in self.endpoint.poll():
            if isinstance(cmd, AcsStimulus):
                heapq.heappush(self._queue, (cmd.acs_time_us, self._seq, cmd))
                self._seq += 1
                self.stimuli_received += 1
            elif isinstance(cmd, FilterReset):
                self.resets_received += 1
                self.payload.receive(cmd, self.payload.next_time_us)

    def _send(self, samples, t_us: int) -> None:
        for s in samples:
            for pkt in self.encode(s):
                self.link.push(pkt, t_us)
        for pkt in self.link.due(t_us):
            self._put(pkt)

    def _put(self, pkt) -> None:
        self._throttle()
        self.endpoint.send(pkt)
        self.packets_out += 1
        self.bytes_out += len(pkt.data) if hasattr(pkt, "data") else len(pkt)

    def _say_hello(self) -> None:
        pkt = self._hello()
        self.endpoint.send(pkt)
        self.hellos += 1
        self.bytes_out += len(pkt)

    def _throttle(self) -> None:
        """At --speed max, stay at most ``window`` bytes ahead of what the station has read, so that a link without
        back-pressure (UDP) is not overrun by the replay itself."""
        if self.received is None or self.pacer.paced:
            return
        while self.bytes_out - self.received() >= self.window and not self.stop_event.is_set():
            time.sleep(0.0002)

    def run(self) -> None:
        try:
            self._run()
        except BaseException as e:  # noqa: BLE001 - reported to the orchestrator, never lost
            self.error = e
        finally:
            self.done.set()

    def _run(self) -> None:
        p = self.payload
        if self.can_send is not None:
            # Nobody to send to yet: read the link (that is what accepts a TCP client or hears a UDP peer); an
            # uplink command that comes with it is kept, as at any other time.
            while not self.can_send() and not self.stop_event.is_set():
                self._take_uplink()
                self.stop_event.wait(0.01)
            if self.stop_event.is_set():
                return
        if self.on_start is not None:
            self.on_start()
        self.started = True
        # Say hello so that a listening station learns where to send the stimulus (MAVLink HEARTBEAT).
        if self._hello is not None:
            self._say_hello()
        if not self.pacer.paced and self.expected_stimuli:
            # --speed max: the whole stimulus schedule is sent first; wait for all of it, however long the station
            # takes under load, so the run is the same at any speed. Only once the stimulator has sent everything
            # (``stimulator_done``) and nothing more arrives for 2 s does the payload go on (a lost stimulus).
            quiet_until = None
            while self.stimuli_received < self.expected_stimuli and not self.stop_event.is_set():
                before = self.stimuli_received
                self._take_uplink()
                if self._hello is not None and self.stimuli_received == 0:
                    self._say_hello()
                if self.stimuli_received != before:
                    quiet_until = None
                elif self.stimulator_done is None or self.stimulator_done.is_set():
                    now = time.monotonic()
                    quiet_until = quiet_until or now + 2.0
                    if now > quiet_until:
                        break
                    time.sleep(0.01)
                else:
                    time.sleep(0.01)
        last_tick = None
        while not p.done and not self.stop_event.is_set():
            t = p.next_time_us
            self.pacer.wait_until(t, self.stop_event)
            self._take_uplink()
            out = []
            while self._queue and self._queue[0][0] <= t:
                tag, _, stim = heapq.heappop(self._queue)
                rx = tag
                if last_tick is not None and tag < last_tick:
                    rx = last_tick  # arrived after its tag: applied at the first tick after arrival
                    self.stimuli_late += 1
                out += p.receive(stim, rx)
            out += p.step()
            last_tick = t
            self._send(out, t)
        for pkt in self.link.drain():
            self._put(pkt)


class Stimulator(threading.Thread):
    """The station's ACS role: sends the scenario's ACS attitudes as time-tagged stimuli over the station's link.

    ``offset_us()`` gives the payload-clock time of scenario time 0 (0 for the simulated payload; learned from
    the payload's first telemetry in HIL), or None while unknown. ``can_send()`` says whether the link has a peer.
    """

    def __init__(self, scn: Scenario, send, transport: str, *, seed: int, pacer: Pacer, lead_s: float = 0.5,
                 system_id: int = 1, signing_key=None, offset_us=lambda: 0, can_send=lambda: True,
                 stop: threading.Event | None = None) -> None:
        super().__init__(name="gse-stimulator", daemon=True)
        self.acs = AcsSimulator(scn, seed, system_id)
        self.send = send
        self.encode = encoder_for(transport, STATION_SYSTEM_ID if transport != "can" else system_id,
                                  STATION_COMPONENT, signing_key)
        self.pacer = pacer
        self.lead_us = int(lead_s * 1e6)
        self.offset_us = offset_us
        self.can_send = can_send
        self.stop_event = stop or threading.Event()
        self.sent = 0
        self.error: BaseException | None = None
        self.done = threading.Event()

    @property
    def scheduled(self) -> int:
        return len(self.acs.times_us)

    def run(self) -> None:
        try:
            while not self.stop_event.is_set() and (not self.can_send() or self.offset_us() is None):
                self.stop_event.wait(0.01)
            offset = self.offset_us() or 0
            while not self.stop_event.is_set():
                t = self.acs.next_time_us
                if t is None:
                    break
                self.pacer.wait_until(max(0, t - self.lead_us), self.stop_event)
                stim = self.acs.next()
                if offset:
                    stim = AcsStimulus(stim.system_id, stim.acs_time_us + offset, stim.q, stim.cov, stim.counter)
                for pkt in self.encode(stim):
                    self.send(pkt)
                self.sent += 1
        except BaseException as e:  # noqa: BLE001
            self.error = e
        finally:
            self.done.set()

