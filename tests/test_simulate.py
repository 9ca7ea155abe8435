"""`gse simulate`: the simulated payload alone on a real link, driving `gse live` (or a ground segment of the
test's own) in another process. Every link is on 127.0.0.1; both sides are real `python -m gse.cli` processes."""

import json
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time

from decoders.mavlink import MavlinkDecoder, MavlinkEncoder
from decoders.samples import (RESET_ALL, AcsAttitude, FilterReset, GyroSample, OnboardEstimate,
                              PayloadStatus)
from gse.cli.commands import main as gse_main
from replay.runner import STATION_COMPONENT, STATION_SYSTEM_ID

SUMMARY = re.compile(r"^gse simulate: (?P<name>\w+) (?P<how>ran to its end|stopped by user after):? "
                     r"(?P<payload_s>\d+\.\d) (?:of \S+ )?s of payload time in \S+ s on (?P<link>\S+); "
                     r"(?P<packets>\d+) packets sent \((?P<hb>\d+) heartbeats?\), (?P<rx>\d+) stimuli received, "
                     r"(?P<late>\d+) late, (?P<resets>\d+) filter resets$")


class Gse:
    """A `python -m gse.cli ...` process; its stderr read line by line on a thread (to wait for a line)."""

    def __init__(self, *args):
        env = {k: v for k, v in os.environ.items() if k != "GSE_SIGNING_KEY"}
        self.p = subprocess.Popen([sys.executable, "-m", "gse.cli", *map(str, args)], stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True, env=env)
        self.err_lines: list[str] = []
        self._q: queue.Queue = queue.Queue()
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        for line in self.p.stderr:
            self.err_lines.append(line)
            self._q.put(line)
        self._q.put(None)

    def wait_line(self, text, timeout):
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self._q.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no {text!r} on stderr within {timeout} s: {self.err_lines}") from None
            if line is None:
                raise AssertionError(f"exited ({self.p.wait()}) before {text!r}: {self.err_lines}")
            if text in line:
                return line

    def finish(self, timeout=60):
        out = self.p.stdout.read() if self.p.wait(timeout=timeout) is not None else ""
        self._t.join(timeout=5)
        return self.p.returncode, out, "".join(self.err_lines)

    def kill(self):
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()


def _free_port(kind=socket.SOCK_DGRAM):
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _summary(out):
    return json.loads((out / "summary.json").read_text())


def _parse(stdout):
    lines = stdout.strip().splitlines()
    assert len(lines) == 1, stdout  # one summary line
    m = SUMMARY.match(lines[0])
    assert m, lines[0]
    return m


def test_a_real_time_payload_drives_gse_live_over_udp(tmp_path):
    """The bench use: the station listens (udpin) and plays the ACS, the payload runs in real time (--speed 1)
    and sends to it (udpout). Every stimulus reaches the payload before its tag; the station decodes every packet
    the payload sent, and the run passes with no flag."""
    port, out = _free_port(), tmp_path / "live"
    live = Gse("live", f"udpin:127.0.0.1:{port}", "--stimulus", "static", "--out", out, "--quiet", "--no-report",
               "--duration", 90)
    sim = None
    try:
        live.wait_line("gse live: receiving on", 120)
        sim = Gse("simulate", "static", "--link", f"udpout:127.0.0.1:{port}", "--duration", 8)
        start = sim.wait_line("sending on", 60)
        assert "payload static (seed 1)" in start and "at 1x real time, 8 s of payload time" in start
        code, stdout, err = sim.finish(60)
        time.sleep(1.0)  # the station reads the last datagrams; then Ctrl-C, a live run's normal end
        live.p.send_signal(signal.SIGINT)
        live_code, _, live_err = live.finish(60)
    finally:
        live.kill()
        if sim is not None:
            sim.kill()
    assert code == 0, err
    m = _parse(stdout)
    assert m["how"] == "ran to its end" and m["payload_s"] == "8.0" and m["link"] == f"udpout:127.0.0.1:{port}"
    # the station's stimulus: tags 1..8 s, each sent 0.5 s ahead, all in time
    assert (int(m["rx"]), int(m["late"]), int(m["resets"])) == (8, 0, 0), stdout
    s = _summary(out)
    assert live_code == 0 and s["verdict"] == "pass" and s["verdict_reasons"] == [], (live_err, s["verdict_reasons"])
    assert s["flags"] == [] and s["stopped_by_user"] is True
    # what the payload sent is what the station decoded: 81 gyro samples (0..8 s at 10 Hz), 8 applied attitudes
    assert s["counts"]["gyro"] == 81 and s["counts"]["acs_attitude"] == 8 and s["counts"]["status"] == 9
    assert s["counts"]["estimate"] > 60
    assert s["link"]["frames_in"] == int(m["packets"]) and s["link"]["lost_packets"] == 0
    assert s["stimulus"]["error"] is None and s["stimulus"]["sent"] >= 8
    assert s["metrics"]["diff_angle_deg"]["max"] < 1e-3  # the float32 filter against the reference


def test_a_payload_five_times_faster_than_the_station_gets_its_stimuli_late(tmp_path):
    """`gse live --stimulus` paces the ACS in real time. A payload at --speed 5 reaches each tag five times
    sooner: every stimulus arrives after its tag, is applied at the payload's next tick and counted late, and the
    station sees an attitude about every 5 s of payload time (STALE_DATA on the acs stream, not a fail-on flag).
    The static body makes the late attitudes harmless, so the verdict is pass."""
    port, out = _free_port(), tmp_path / "live"
    live = Gse("live", f"udpin:127.0.0.1:{port}", "--stimulus", "static", "--out", out, "--quiet", "--no-report",
               "--duration", 90)
    sim = None
    try:
        live.wait_line("gse live: receiving on", 120)
        sim = Gse("simulate", "static", "--link", f"udpout:127.0.0.1:{port}", "--speed", 5, "--duration", 20)
        code, stdout, err = sim.finish(60)
        time.sleep(1.0)
        live.p.send_signal(signal.SIGINT)
        live_code, _, live_err = live.finish(60)
    finally:
        live.kill()
        if sim is not None:
            sim.kill()
    assert code == 0, err
    m = _parse(stdout)
    rx, late = int(m["rx"]), int(m["late"])
    assert m["how"] == "ran to its end" and m["payload_s"] == "20.0"
    assert 2 <= rx <= 6 and late == rx, stdout  # about 4 s of wall time: 3-4 stimuli, every one late
    s = _summary(out)
    assert live_code == 0 and s["verdict"] == "pass", (live_err, s["verdict_reasons"])
    assert s["counts"]["gyro"] == 201 and s["counts"]["acs_attitude"] == rx  # each late one still applied
    stale = [f for f in s["flags"] if f["name"] == "STALE_DATA"]
    assert stale and all(f["name"] in ("STALE_DATA", "LINK_SILENT") for f in s["flags"]), s["flags"]


def test_gse_live_over_tcp_and_ctrl_c_ends_the_payload_cleanly(tmp_path):
    """TCP: the station serves (tcpin), the payload connects (tcp). Ctrl-C on the payload ends it cleanly: its
    summary says how far it ran, it exits 0, and the station, its link closed, ends with everything decoded."""
    port, out = _free_port(socket.SOCK_STREAM), tmp_path / "live"
    live = Gse("live", f"tcpin:127.0.0.1:{port}", "--stimulus", "static", "--out", out, "--quiet", "--no-report",
               "--duration", 90)
    sim = None
    try:
        live.wait_line("gse live: receiving on", 120)
        sim = Gse("simulate", "static", "--link", f"tcp:127.0.0.1:{port}")
        sim.wait_line("sending on", 60)
        time.sleep(5.0)
        sim.p.send_signal(signal.SIGINT)
        code, stdout, err = sim.finish(30)
        time.sleep(1.0)  # the station reads the rest, then Ctrl-C (a TCP server waits for the next client)
        live.p.send_signal(signal.SIGINT)
        live_code, _, live_err = live.finish(60)
    finally:
        live.kill()
        if sim is not None:
            sim.kill()
    assert code == 0, err
    m = _parse(stdout)
    assert m["how"] == "stopped by user after" and "of 100 s of payload time" in stdout
    ran_s = float(m["payload_s"])
    assert 3.0 <= ran_s <= 20.0 and int(m["late"]) == 0
    s = _summary(out)
    assert live_code == 0 and s["verdict"] == "pass", (live_err, s["verdict_reasons"])
    assert s["counts"]["gyro"] == round(ran_s * 10) + 1 and s["link"]["frames_in"] == int(m["packets"])
    # a stimulus arrives 0.5 s before its tag: the last one received may not have been applied yet
    assert int(m["rx"]) - 1 <= s["counts"]["acs_attitude"] <= int(m["rx"])


def test_a_listening_payload_waits_for_its_ground_station_and_executes_a_filter_reset():
    """udpin: the payload waits until a ground station is heard; here the test itself is that ground segment. It
    sends a FILTER_RESET first; the payload then sends to it (at --speed max), executes the reset (its status
    counts it) and, with nobody playing the ACS, sends gyro samples and status but no estimate: its filter is
    initialised by the first ACS attitude, which never comes."""
    port = _free_port()
    sim = Gse("simulate", "static", "--link", f"udpin:127.0.0.1:{port}", "--speed", "max", "--duration", 6)
    samples = []
    try:
        sim.wait_line("waiting for a ground station on", 60)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gs:
            gs.bind(("127.0.0.1", 0))
            gs.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            gs.sendto(MavlinkEncoder(STATION_SYSTEM_ID, STATION_COMPONENT).encode(FilterReset(1, RESET_ALL)),
                      ("127.0.0.1", port))
            code, stdout, err = sim.finish(60)
            gs.setblocking(False)
            dec = MavlinkDecoder()
            while True:
                try:
                    data, addr = gs.recvfrom(65536)
                except BlockingIOError:
                    break
                assert addr == ("127.0.0.1", port)
                samples += dec.feed(data)
    finally:
        sim.kill()
    assert code == 0, err
    assert "sending on" in err and "as fast as it goes, 6 s of payload time" in err
    m = _parse(stdout)
    assert m["how"] == "ran to its end" and m["payload_s"] == "6.0"
    assert (int(m["rx"]), int(m["late"]), int(m["resets"]), int(m["hb"])) == (0, 0, 1, 1)
    gyro = [s for s in samples if isinstance(s, GyroSample)]
    status = [s for s in samples if isinstance(s, PayloadStatus)]
    assert [g.time_us for g in gyro] == [k * 100_000 for k in range(61)]
    assert status and all(st.resets == 1 for st in status)
    assert not [s for s in samples if isinstance(s, (OnboardEstimate, AcsAttitude))]
    assert len(samples) + int(m["hb"]) == int(m["packets"])  # every packet a sample, but the heartbeat


def test_a_station_that_closes_the_link_ends_the_payload_with_exit_1():
    """TCP: a ground segment (the test's own server) takes a second of telemetry and closes the connection; the
    payload's next sends fail, and it stops with the reason on its summary line and exit 1."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        srv.settimeout(60)
        sim = Gse("simulate", "static", "--link", f"tcp:127.0.0.1:{srv.getsockname()[1]}", "--speed", 5)
        try:
            conn, _ = srv.accept()
            time.sleep(1.0)
            got = conn.recv(1 << 20)
            conn.close()
            code, stdout, err = sim.finish(30)
        finally:
            sim.kill()
    assert got and code == 1, (code, stdout, err)
    line = stdout.strip()
    assert line.startswith("gse simulate: static stopped after ") and "of 100 s of payload time" in line
    assert "; the link failed: tcp: " in line


def test_simulate_usage_errors(capsys):
    for argv in (["simulate", "static", "--link", "bogus:1"],
                 ["simulate", "static", "--link", "pass.tlog"],
                 ["simulate", "no_such_scenario", "--link", "udpout:127.0.0.1:9"],
                 ["simulate", "static", "--link", "udpout:127.0.0.1:99999"],
                 ["simulate", "static", "--link", "udpout:127.0.0.1:9", "--duration", "0"]):
        assert gse_main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("gse simulate: error: "), (argv, err)
    # a link that cannot be opened is a usage error too (nobody serves this TCP port)
    assert gse_main(["simulate", "static", "--link", f"tcp:127.0.0.1:{_free_port(socket.SOCK_STREAM)}"]) == 2
    assert "cannot open tcp:" in capsys.readouterr().err
