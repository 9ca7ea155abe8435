"""`gse replay` (scenario and MCAP log), `gse live` on a real UDP link with Ctrl-C, and HIL `--stimulus`."""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from decoders.mavlink_sources import UdpSource
from gse.cli.commands import main as gse_main
from gse.recording.logread import read_info
from replay.runner import Pacer, PayloadRunner, SourceEndpoint
from replay.scenario import load_scenario


def _summary(out):
    return json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    out = tmp_path_factory.mktemp("rp") / "run"
    code = gse_main(["replay", "--out", str(out), "--quiet", "--no-report"])
    return code, out


def test_default_replay_matches_its_expectation(replayed):
    code, out = replayed
    s = _summary(out)
    assert code == 0
    assert s["expectation"]["matched"] and s["verdict"] == "pass"
    assert s["replay"]["stimuli_received"] == s["replay"]["stimuli_scheduled"] == s["counts"]["acs_attitude"]
    # nothing lost: every packet the payload sent was recorded (UDP: one datagram, one raw unit, one sample)
    r = s["replay"]
    assert r["payload_packets_sent"] + r["payload_heartbeats_sent"] == s["raw_units"]
    assert r["payload_packets_sent"] == sum(s["counts"].values())


def test_log_replay_reproduces_the_log(replayed, tmp_path):
    _, out = replayed
    again = tmp_path / "again"
    assert gse_main(["replay", str(out / "run.mcap"), "--out", str(again), "--quiet", "--no-report"]) == 0
    r = _summary(again)["replay_check"]
    assert r["reproduced"] and r["same_verdict"] and r["unmatched"] == 0
    assert r["compared"] == _summary(out)["recorded"]["/reference/estimate"]
    assert r["max_attitude_diff_rad"] <= 1e-9


def test_log_replay_with_another_configuration_is_not_reproduced(replayed, tmp_path):
    _, out = replayed
    cfg = tmp_path / "strict.toml"
    # a covariance-mismatch band so tight that float32 vs float64 differences trip it
    cfg.write_text("[monitor.covariance_mismatch]\nthreshold = 1.0000001\npersistence_s = 0.0\n")
    code = gse_main(["replay", str(out / "run.mcap"), "--out", str(tmp_path / "x"), "--config", str(cfg),
                     "--quiet", "--no-report"])
    s = _summary(tmp_path / "x")
    assert code == 1 and not s["replay_check"]["reproduced"]


def test_log_replay_of_a_recovered_log_says_its_result_was_lost(replayed, tmp_path, capsys):
    """A log cut by a crash and rebuilt by gse recover has lost its gse.result record (written when a run ends):
    the replay says there is nothing to reproduce against and exits 3 (inconclusive), not 1 with "NOT
    reproduced: recorded verdict None"."""
    from gse.recording.recover import recover
    from replay.logreplay import recorded_result

    _, out = replayed
    blob = (out / "run.mcap").read_bytes()
    cut, fixed = tmp_path / "cut.mcap", tmp_path / "fixed.mcap"
    cut.write_bytes(blob[: int(len(blob) * 0.7)])
    assert recover(cut, fixed).truncated
    assert recorded_result(fixed) is None  # what the truncation took
    capsys.readouterr()
    code = gse_main(["replay", str(fixed), "--out", str(tmp_path / "again"), "--no-report"])
    printed = capsys.readouterr().out
    s = _summary(tmp_path / "again")
    r = s["replay_check"]
    assert r["recorded_result"] is False and r["recorded_verdict"] is None and not r["reproduced"]
    assert "gse recover" in r["note"] and "gse.result" in r["note"] and "nothing to reproduce against" in r["note"]
    assert code == (1 if s["verdict"] == "fail" else 3)
    (line,) = [x for x in printed.splitlines() if x.startswith("log replay ")]
    assert line.startswith(f"log replay not checked: {r['note']}; now {s['verdict']}; ")
    assert "NOT reproduced" not in printed and "recorded verdict None" not in printed


def test_replay_summary_wall_clock_start_is_seconds_with_its_utc_date(replayed):
    import datetime

    w = _summary(replayed[1])["wall_clock"]
    assert isinstance(w["started_unix_s"], float) and w["elapsed_s"] > 0
    utc = datetime.datetime.strptime(w["started_utc"], "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=datetime.timezone.utc)
    assert utc.timestamp() == int(w["started_unix_s"])


def test_replay_usage_errors(tmp_path, capsys):
    assert gse_main(["replay", "no_such_scenario", "--out", str(tmp_path / "o")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    with pytest.raises(SystemExit) as e:
        gse_main(["replay", "--speed", "fast", "--out", str(tmp_path / "o")])
    assert e.value.code == 2


def _free_udp_port():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _wait_bound(port, proc, timeout=60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return  # taken: the station is listening
        finally:
            probe.close()
        time.sleep(0.05)
    raise AssertionError("the station did not bind its port")


def _start_payload(scn_name, port, speed, stop):
    scn = load_scenario(scn_name)
    ep = SourceEndpoint(UdpSource("127.0.0.1", port, listen=False))
    runner = PayloadRunner(scn, ep, seed=scn.seed, pacer=Pacer(speed), stop=stop)
    return runner, ep


def test_live_udp_ctrl_c_closes_the_mcap_cleanly(tmp_path):
    port = _free_udp_port()
    out = tmp_path / "live"
    proc = subprocess.Popen([sys.executable, "-m", "gse.cli", "live", f"udpin:127.0.0.1:{port}", "--out", str(out),
                             "--quiet", "--no-report", "--stimulus", "static"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stop = threading.Event()
    try:
        _wait_bound(port, proc)  # the station has bound its port (however slowly it started)
        runner, ep = _start_payload("static", port, 1.0, stop)  # hardware runs in real time
        runner.start()
        time.sleep(7.0)  # long enough for the reference to settle (3 ACS updates) and the comparison to run
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
    s = _summary(out)
    # Ctrl-C is how a live run ends: not an interruption; the verdict comes from the data
    assert proc.returncode == 0 and s["verdict"] == "pass", (err, s["verdict_reasons"])
    assert s["stopped_by_user"] is True and s["interrupted"] is False
    info = read_info(out / "run.mcap")
    assert not info.truncated
    assert info.counts["/payload/gyro"] == s["counts"]["gyro"] > 20
    # HIL: the station played the ACS; the payload used its stimulus
    assert s["counts"].get("acs_attitude", 0) >= 2 and s["counts"].get("estimate", 0) > 0
    assert runner.stimuli_received >= s["counts"]["acs_attitude"] and runner.stimuli_late == 0
    assert s["stimulus"]["error"] is None


def test_live_duration_ends_the_run(tmp_path):
    port = _free_udp_port()
    out = tmp_path / "live2"
    stop = threading.Event()
    result = {}

    def station():
        result["code"] = gse_main(["live", f"udpin:127.0.0.1:{port}", "--out", str(out), "--quiet", "--no-report",
                                   "--duration", "7", "--stimulus", "static"])

    t = threading.Thread(target=station)
    t.start()
    time.sleep(0.5)
    runner, ep = _start_payload("static", port, 1.0, stop)
    runner.start()
    t.join(timeout=60)
    stop.set()
    s = _summary(out)
    assert result["code"] == 0 and s["verdict"] == "pass" and s["interrupted"] is False, s["verdict_reasons"]
    assert s["stopped_by_user"] is False
    assert s["counts"]["gyro"] > 20 and s["stimulus"]["error"] is None and s["stimulus"]["sent"] >= 2
