"""``gse simulate``: the simulated payload alone on a real link — the payload's end, for a station elsewhere.

The payload is replay's own (``replay.runner.PayloadRunner``): it takes gyro samples at the payload rate, runs its
float32 filter with the scenario's injected faults, sends its telemetry through the scenario's link conditions,
and answers the uplink it receives — each ``AcsStimulus`` applied at its tag (counted late, and applied at the
first tick after it arrived, when it comes after its tag), each ``FilterReset`` executed. No station and no
stimulator run in this process: the stimuli come from the other end of the link (``gse live --stimulus``, another
ground segment, MAVProxy), and with none at all the payload propagates on its gyros alone, as the hardware would.

Payload time advances at ``speed`` × real time (default 1: a bench stand-in for the hardware); at ``--speed max``
the payload does not wait for anybody (the station in ``gse replay`` sends the whole schedule first; a station
elsewhere does not, so at max its real-time stimuli arrive late and are counted so).

Links (the payload's end; ``decoders.links`` forms): ``udpout:HOST:PORT`` (send to a station listening with
``udpin:``), ``udpin:HOST:PORT`` (listen; sends once a ground station has sent something, to the last sender),
``tcp:HOST:PORT`` (client of a ``tcpin:`` station), ``tcpin:HOST:PORT`` (server; sends once a client connects),
``serial:DEVICE[:BAUD]``, ``can:INTERFACE:CHANNEL[:BITRATE]``.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import threading
import time
from dataclasses import dataclass

from decoders.links import has_peer
from decoders.mavlink_sources import UdpSource
from decoders.source import SourceError
from gse.station.verdict import EXIT_FAIL, EXIT_PASS, EXIT_USAGE

from .runner import Pacer, PayloadRunner, SourceEndpoint
from .scenario import Scenario
from .scenario_sections import link_settings, onboard_settings

#: The link forms a payload can speak (files are for the station's side).
PAYLOAD_LINKS = ("udpout", "udpin", "tcp", "tcpin", "serial", "can")
LINK_HELP = ("udpout:HOST:PORT | udpin:HOST:PORT | tcp:HOST:PORT | tcpin:HOST:PORT | serial:DEVICE[:BAUD] | "
             "can:INTERFACE:CHANNEL[:BITRATE]")


def open_payload_end(spec: str):
    """The payload's end of the link ``spec`` names: (endpoint for PayloadRunner, the Source under it, listening).
    Raises SourceError (one line) for a form a payload cannot speak or a link that cannot be opened."""
    from decoders.links import host_port, open_source

    scheme, sep, rest = spec.strip().partition(":")
    scheme = scheme.lower()
    if not sep or scheme not in PAYLOAD_LINKS:
        raise SourceError(f"unknown payload link {spec!r}; expected {LINK_HELP}")
    if scheme in ("udpout", "udpin"):
        # Item by item (replay's payload end): the station's batch source would compile its kernels here.
        host, port = host_port(rest, spec)
        source = UdpSource(host, port, listen=scheme == "udpin")
        return SourceEndpoint(source), source, scheme == "udpin"
    source = open_source(spec)  # tcp, tcpin, serial, can: the station's own classes, which can also send
    return SourceEndpoint(source), source, scheme == "tcpin"


@dataclass
class SimulateResult:
    """What ``simulate_standalone`` did; ``line()`` is the summary printed at the end."""

    scenario: str
    link: str
    exit_code: int
    started: bool
    ended: str  # "end" (the scenario's, or --duration's), "stopped_by_user" (or ``stop``), "link_failed",
    # "payload_failed" (a bug: the exception's repr in ``error``)
    payload_s: float  # payload time of the last gyro sample sent
    planned_s: float
    wall_s: float
    packets_sent: int
    heartbeats: int
    stimuli_received: int
    stimuli_late: int
    stimuli_applied: int
    resets_received: int
    link_conditions: dict
    error: str | None = None

    def line(self) -> str:
        if self.ended == "end":
            head = f"{self.scenario} ran to its end: {self.payload_s:.1f} s of payload time"
        elif self.ended == "stopped_by_user":
            head = f"{self.scenario} stopped by user after {self.payload_s:.1f} of {self.planned_s:g} s of payload time"
        else:
            head = f"{self.scenario} stopped after {self.payload_s:.1f} of {self.planned_s:g} s of payload time"
        hb = "heartbeat" if self.heartbeats == 1 else "heartbeats"
        text = (f"gse simulate: {head} in {self.wall_s:.1f} s on {self.link}; {self.packets_sent} packets sent "
                f"({self.heartbeats} {hb}), {self.stimuli_received} stimuli received, {self.stimuli_late} late, "
                f"{self.resets_received} filter resets")
        lc = self.link_conditions
        if lc.get("lost") or lc.get("corrupted") or lc.get("garbage_bytes"):
            text += (f"; link conditions: {lc['lost']} lost, {lc['corrupted']} corrupted, "
                     f"{lc['garbage_bytes']} garbage bytes")
        if self.error:
            text += f"; the {'link' if self.ended == 'link_failed' else 'payload'} failed: {self.error}"
        return text


def simulate_standalone(scn: Scenario, link: str, *, speed: float = 1.0, seed: int | None = None,
                        duration_s: float | None = None, signing_key=None, system_id: int = 1,
                        on_waiting=None, on_start=None, stop: threading.Event | None = None) -> SimulateResult:
    """Run the simulated payload of ``scn`` alone on ``link`` (a ``PAYLOAD_LINKS`` connection string) at ``speed``
    × real time (``inf``: as fast as it goes), for the scenario's duration or the first ``duration_s`` s of it.

    ``on_waiting()``: called when a listening payload (udpin:, tcpin:) waits for a ground station; ``on_start()``:
    when it starts sending (its clock starts there). Ctrl-C (KeyboardInterrupt) or ``stop`` ends the run cleanly,
    the link closed; a Ctrl-C before it started sending is raised again. Raises SourceError when the link cannot
    be opened, ScenarioError for a bad [link] or [onboard] section.
    """
    seed = scn.seed if seed is None else seed
    if duration_s is not None:
        if not duration_s > 0:
            raise ValueError(f"--duration must be a number of seconds > 0, got {duration_s!r}")
        scn = dataclasses.replace(scn, duration_s=min(scn.duration_s, duration_s))
    link_settings(scn)  # a bad [link] or [onboard] section is a usage error before the link opens
    onboard_settings(scn)
    endpoint, source, listening = open_payload_end(link)
    pacer = Pacer(speed)
    stop = stop or threading.Event()
    t0 = [time.monotonic()]

    def started():
        pacer.start = t0[0] = time.monotonic()  # the payload's clock starts with its first packet
        if on_start is not None:
            on_start()

    runner = PayloadRunner(scn, endpoint, seed=seed, pacer=pacer, system_id=system_id, signing_key=signing_key,
                           stop=stop, can_send=has_peer(source), on_start=started)
    stopped_by_user = False
    try:
        if listening and on_waiting is not None:
            on_waiting()
        runner.start()
        try:
            while not runner.done.wait(0.1):
                pass
        except KeyboardInterrupt:
            stop.set()
            runner.join(timeout=5)
            if not runner.started:
                raise
            stopped_by_user = True
    finally:
        stop.set()
        if runner.ident is not None:
            runner.join(timeout=5)
        endpoint.close()
    wall = time.monotonic() - t0[0] if runner.started else 0.0
    p = runner.payload
    error = None
    if runner.error is not None:
        e = runner.error
        error = str(e) if isinstance(e, SourceError) else f"{type(e).__name__}: {e}"
        ended = "link_failed" if isinstance(e, SourceError) else "payload_failed"
    elif stopped_by_user or not p.done:
        ended = "stopped_by_user"
    else:
        ended = "end"
    return SimulateResult(
        scenario=scn.name, link=link, exit_code=EXIT_FAIL if error else EXIT_PASS, started=runner.started,
        ended=ended, payload_s=max(0, p.clock.k - 1) * p.clock.period_us * 1e-6, planned_s=scn.duration_s,
        wall_s=wall, packets_sent=runner.packets_out + runner.hellos, heartbeats=runner.hellos,
        stimuli_received=runner.stimuli_received, stimuli_late=runner.stimuli_late, stimuli_applied=p.acs_rx,
        resets_received=runner.resets_received,
        link_conditions=runner.link.as_dict(), error=error)


# ---------------------------------------------------------------------------------------------- the command line
def _cmd_simulate(args) -> int:
    # Usage errors are printed here (one line, exit 2), not raised to gse.cli.commands.main: run as ``python -m gse.cli``
    # that module is __main__, whose UsageError is another class than gse.cli's.
    from gse.cli.commands import UsageError, signing_key

    from .scenario import ScenarioError, load_scenario

    def usage(message: str) -> int:
        print(f"gse simulate: error: {message}", file=sys.stderr)
        return EXIT_USAGE

    try:
        scn = load_scenario(args.scenario)
        key = signing_key(args)
    except (ScenarioError, OSError, UsageError) as e:
        return usage(str(e))
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        return usage(f"--duration must be a number of seconds > 0, got {args.duration:g}")
    speed = "as fast as it goes" if not math.isfinite(args.speed) else f"at {args.speed:g}x real time"
    length = min(scn.duration_s, args.duration) if args.duration is not None else scn.duration_s
    seed = scn.seed if args.seed is None else args.seed

    def waiting():
        print(f"gse simulate: waiting for a ground station on {args.link}; Ctrl-C ends it", file=sys.stderr,
              flush=True)

    def start():
        print(f"gse simulate: payload {scn.name} (seed {seed}) sending on {args.link} {speed}, {length:g} s of "
              "payload time; Ctrl-C ends it", file=sys.stderr, flush=True)

    try:
        res = simulate_standalone(scn, args.link, speed=args.speed, seed=seed, duration_s=args.duration,
                                  signing_key=key, on_waiting=waiting, on_start=start)
    except (SourceError, ScenarioError) as e:
        return usage(str(e))
    print(res.line(), flush=True)
    return res.exit_code


def add_parser(sub) -> None:
    """``gse simulate`` on the command line's subparsers (gse/cli/commands.py)."""
    import argparse

    from gse.cli.commands import bundled_names, parse_speed

    sp = sub.add_parser(
        "simulate",
        help="run the simulated payload alone on a real link (a stand-in for the hardware)",
        description="Run a scenario's simulated payload alone on a real link, as the payload's end: it sends its "
        "telemetry (through the scenario's link conditions) and answers the uplink it receives — each ACS "
        "stimulus applied at its tag (counted late when it comes after it), each filter reset executed — to "
        "drive gse live in another terminal, another ground segment or MAVProxy. Without stimuli it propagates "
        "on its gyros alone. One line on stderr when it starts sending, one summary line at the end; exit 0 when "
        "it ran to the end of the scenario (or --duration) or was stopped by Ctrl-C, 1 when the link failed, 2 "
        "on bad usage.",
        epilog=f"Links: {LINK_HELP}\n  udpin:/tcpin: listen and send once a ground station has been heard or has "
        "connected;\n  listening sockets bind 127.0.0.1 unless you name another address.\n"
        f"Bundled scenarios: {', '.join(bundled_names())}.\n"
        "Example (two terminals):  gse live udpin:127.0.0.1:14550 --stimulus static --out out/bench\n"
        "                          gse simulate static --link udpout:127.0.0.1:14550",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sp.add_argument("scenario", help="scenario file or bundled name")
    sp.add_argument("--link", required=True, metavar="LINK", help="the payload's end of the link (below)")
    sp.add_argument("--speed", type=parse_speed, default=1.0,
                    help="payload time per wall time: a number (default 1 = real time, as the hardware) or 'max'")
    sp.add_argument("--seed", type=int, default=None, help="seed of the payload's sensor noise (default: the "
                    "scenario's)")
    sp.add_argument("--duration", type=float, default=None, metavar="S",
                    help="run only the first S seconds of the scenario (payload time; default: all of it)")
    sp.add_argument("--signing-key-file", help="sign the telemetry with this MAVLink 2 key (32 bytes or 64 hex "
                    "digits; or set GSE_SIGNING_KEY to the hex key)")
    sp.set_defaults(func=_cmd_simulate)
