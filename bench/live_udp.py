"""Live links (issues 7 and 14): messages sent vs taken by ``gse live`` on UDP, TCP or a serial pty at increasing rates.

``--link udp`` (the default): ``gse live udpin:…``, one packet per datagram, as below. ``--link tcp``: ``gse live
tcpin:127.0.0.1:PORT``, this process the client, one ``sendall`` per packet (TCP_NODELAY). ``--link serial``: a pty
pair made here (raw mode), ``gse live serial:/dev/pts/N:115200``, the packets written to the master end. A byte
stream has no loss (the kernel holds what the station has not read, and the sender blocks when it is full), so on
every link received is what the station had taken when it was stopped: ``frames_in`` of its summary on TCP and
serial (the raw units there are read chunks), ``/raw/mavlink`` on UDP; with a short ``--drain`` a station that is
behind the rate shows it as loss, and a sender held back below 98 % of the rate (the link's flow control: the
station did not keep up) does not count as kept up. ``--station-root DIR``: run the station from another checkout (the code before
a change), the sender and the peer from this one.

For each rate, a fresh ``gse live udpin:127.0.0.1:PORT --no-report --quiet`` subprocess (the whole station:
decoder, reference, monitor, MCAP) is started; once its socket is bound, this process sends the payload's telemetry
mix (bench/decode_mavlink.py's stream: 10 Hz gyro + 10 Hz estimate + 1 Hz ACS + 1 Hz status, one MAVLink 2 packet
per datagram) paced at the rate for ``--seconds`` seconds (at most ``--max-messages``; the sender sleeps whenever it
is a millisecond ahead, so it sends in bursts of at most a millisecond's packets and takes only the CPU its
``sendto`` calls cost, as a link would, instead of spinning a core), waits ``--drain`` seconds,
then stops the station with SIGINT (a clean finish). Received = the station's ``/raw/mavlink`` count (datagrams it
processed); lost = sent − received (dropped by the kernel when the socket buffer overflowed, or still unread).
Bounded in count and in time. The highest rate without loss is reported, next to the peer: pymavlink's
``parse_buffer`` over the same packets in this process (``bench/decode_mavlink.py``'s loop, CPU time), and the ratio
(the issue's 50,000 msg/s was set on a machine where that loop decodes 160,000: 0.31).

Usage: ``python bench/live_udp.py [--rates 1000 2000 5000 10000 20000 50000] [--seconds 3] [--drain 3]
[--foxglove off|on|client]`` (``--foxglove``: the station streams the run live, docs/foxglove.md; ``client``: with the
test's ``@foxglove/ws-protocol`` client subscribed to every channel, which counts what it got).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import termios
import time
import tty

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)

from decode_mavlink import bench_pymavlink, payload_stream  # noqa: E402
from decoders.mavlink import MavlinkEncoder  # noqa: E402

TARGET = 50_000
#: The issue's target as a ratio: 50,000 msg/s on a machine where pymavlink's parse_buffer decodes 160,000.
TARGET_RATIO = 50_000 / 160_000


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def wait_bound(port: int, proc, timeout: float = 300.0) -> bool:
    """True once someone (the station) has bound ``port``: our own bind then fails."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            return False
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
        finally:
            s.close()
        time.sleep(0.05)
    return False


def wait_listening(port: int, proc, timeout: float = 300.0) -> socket.socket | None:
    """A TCP connection to the station once it listens on ``port`` (None if it died or timed out)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            return None
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=1.0)
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            s.settimeout(None)
            return s
        except OSError:
            time.sleep(0.05)
    return None


def wait_opened(path: str, proc, timeout: float = 300.0) -> bool:
    """True once the station process has ``path`` (the pty's slave) open."""
    end = time.monotonic() + timeout
    real = os.path.realpath(path)
    while time.monotonic() < end:
        if proc.poll() is not None:
            return False
        try:
            for fd in os.listdir(f"/proc/{proc.pid}/fd"):
                try:
                    if os.readlink(f"/proc/{proc.pid}/fd/{fd}") == real:
                        return True
                except OSError:
                    pass
        except OSError:
            pass
        time.sleep(0.05)
    return False


class _Pty:
    """A pty pair in raw mode: the station opens the slave by name, the bench writes to the master."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave, termios.TCSANOW)
        self.name = os.ttyname(self.slave)

    def sendall(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[os.write(self.master, view):]

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


def one_rate(rate: float, packets: list[bytes], seconds: float, drain: float, foxglove: str = "off",
             client_dir: str | None = None, link: str = "udp", station_root: str | None = None) -> dict:
    port = free_port()
    n = min(len(packets), int(rate * seconds))
    client = None
    pty = _Pty() if link == "serial" else None
    spec = {"udp": f"udpin:127.0.0.1:{port}", "tcp": f"tcpin:127.0.0.1:{port}",
            "serial": f"serial:{pty.name}:115200" if pty else ""}[link]
    env = dict(os.environ)
    if station_root:
        env["PYTHONPATH"] = os.path.abspath(station_root) + os.pathsep + env.get("PYTHONPATH", "")
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "run")
        extra = []
        if foxglove != "off":  # the live Foxglove stream; "client": with a @foxglove/ws-protocol client subscribed
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            ws_port = s.getsockname()[1]
            s.close()
            extra = ["--foxglove", f"127.0.0.1:{ws_port}"]
        proc = subprocess.Popen([sys.executable, "-m", "gse.cli", "live", spec, "--out", out,
                                 "--no-report", "--quiet", *extra], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                env=env, cwd=station_root or None)
        tx = None
        try:
            if link == "udp":
                ready = wait_bound(port, proc)
            elif link == "tcp":
                tx = wait_listening(port, proc)
                ready = tx is not None
            else:
                ready = wait_opened(pty.name, proc)
                tx = pty
            if not ready:
                raise RuntimeError("station did not start: " + (proc.stderr.read().decode() if proc.poll() else ""))
            if foxglove == "client":
                client = subprocess.Popen(["node", os.path.join(client_dir, "client.js"), f"ws://127.0.0.1:{ws_port}",
                                           "30", "600"], cwd=client_dir, stdout=subprocess.PIPE, text=True)
            time.sleep(0.3 if client is None else 1.0)  # past the bind: the receive loop (and the client) running
            if link == "udp":
                tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                dest = ("127.0.0.1", port)
                send = lambda p: tx.sendto(p, dest)  # noqa: E731
            else:
                send = tx.sendall
            t0 = time.perf_counter()
            period = 1.0 / rate
            for i in range(n):  # paced without spinning: bursts of at most a millisecond's packets
                ahead = t0 + i * period - time.perf_counter()
                if ahead > 0.001:
                    time.sleep(ahead)
                send(packets[i])
            send_s = time.perf_counter() - t0
            time.sleep(drain)
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            if tx is not None:
                tx.close()
        with open(os.path.join(out, "summary.json")) as f:
            summary = json.load(f)
    streamed = None
    if client is not None:
        seen = json.loads(client.communicate(timeout=120)[0])
        streamed = seen["topics"].get("/raw/mavlink", {}).get("count", 0)
    if link == "udp":
        received = int(summary.get("recorded", {}).get("/raw/mavlink", 0))
    else:
        received = int(summary.get("link", {}).get("frames_in", 0))
    return {"rate": rate, "sent": n, "send_s": send_s, "received": received, "lost": n - received,
            "lost_packets_seen": summary.get("link", {}).get("lost_packets"), "client_raw": streamed,
            "block_path": summary.get("block_path")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", type=float, nargs="+", default=[1000, 2000, 5000, 10000, 20000, 50000])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--drain", type=float, default=3.0)
    ap.add_argument("--max-messages", type=int, default=150_000)
    ap.add_argument("--foxglove", choices=("off", "on", "client"), default="off",
                    help="run the station with --foxglove (on), and with tests/foxglove_client/client.js subscribed to "
                         "every channel (client; its dependencies npm ci'd into a temporary directory)")
    ap.add_argument("--link", choices=("udp", "tcp", "serial"), default="udp")
    ap.add_argument("--station-root", default=None, help="run the station from this checkout (e.g. a git worktree of "
                                                         "the commit before a change)")
    ap.add_argument("--pymavlink-rounds", type=int, default=2)
    args = ap.parse_args()
    client_dir = None
    if args.foxglove == "client":
        import shutil

        client_dir = tempfile.mkdtemp(prefix="gse_fx_client_")
        for name in ("package.json", "package-lock.json", "client.js"):
            shutil.copy(os.path.join(HERE, "..", "tests", "foxglove_client", name), client_dir)
        subprocess.run(["npm", "ci", "--no-audit", "--no-fund", "--loglevel=error"], cwd=client_dir, check=True)
    n = min(args.max_messages, int(max(args.rates) * args.seconds))
    enc = MavlinkEncoder(1, 191)
    packets = [enc.encode(s) for s in payload_stream(n)]
    where = {"udp": "UDP loopback", "tcp": "TCP loopback", "serial": "a serial pty pair"}[args.link]
    print(f"gse live on {where}{' (station from ' + args.station_root + ')' if args.station_root else ''}; "
          f"{args.seconds:g} s of sending per rate (≤ {args.max_messages:,} messages), {args.drain:g} s drain")
    print(f"{'rate msg/s':>11} {'sent':>8} {'achieved':>9} {'received':>9} {'lost':>7} {'seq gaps':>9}")
    best = 0.0
    for rate in args.rates:
        r = one_rate(rate, packets, args.seconds, args.drain, args.foxglove, client_dir, args.link, args.station_root)
        print(f"{rate:>11,.0f} {r['sent']:>8,} {r['sent'] / r['send_s']:>9,.0f} {r['received']:>9,} {r['lost']:>7,} "
              f"{r['lost_packets_seen']!s:>9}" + ("" if r["client_raw"] is None else
                                                 f"  client got {r['client_raw']:,} /raw/mavlink")
              + (f"  block_path {r['block_path']}" if r.get("block_path") else ""), flush=True)
        # a byte stream never loses: a station behind the rate blocks the sender, so it must also have sent at the rate
        if r["lost"] == 0 and (args.link == "udp" or r["sent"] / r["send_s"] >= 0.98 * rate):
            best = max(best, rate)
    data = b"".join(packets)
    peer = max(n / max(dt, 1e-9) for dt, n in (bench_pymavlink(data) for _ in range(args.pymavlink_rounds)))  # CPU
    ratio = best / peer
    print(f"peer: pymavlink parse_buffer of the same packets {peer:,.0f} msg/s (CPU, best of "
          f"{args.pymavlink_rounds})")
    print(f"ours: highest rate without loss {best:,.0f} msg/s; ratio {ratio:.2f} "
          f"(target ≥ {TARGET:,} msg/s → {'met' if best >= TARGET else 'NOT met'}; as a ratio ≥ {TARGET_RATIO:.2f} "
          f"→ {'met' if ratio >= TARGET_RATIO else 'NOT met'})")


if __name__ == "__main__":
    main()
