"""The verdict is a promise: a run that did not test the payload never passes, options are applied or refused,
a dead link raises a flag, and the station compiles nothing while a link is open (issue: trustworthy runs)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from decoders.mavlink import MavlinkEncoder
from decoders.mavlink_sources import TlogWriter
from gse.cli.commands import main
from gse.recording.logread import read_metadata
from gse.station.verdict import EXIT_INCONCLUSIVE, EXIT_PASS, EXIT_USAGE
from replay.payload import simulate
from replay.recordings import EPOCH_US, PAYLOAD_COMPONENT, write_can, write_tlog
from replay.scenario import load_scenario
from replay.session import replay_scenario

ROOT = Path(__file__).resolve().parents[1]


def _summary(d) -> dict:
    return json.loads((Path(d) / "summary.json").read_text())


def _static_samples(seconds: float):
    scn = load_scenario("static")
    return [s for s in simulate(scn, seed=1) if s.time_us <= seconds * 1e6]


# ------------------------------------------------------------------------------------------ runs that test nothing
def _write_input(kind: str, path: Path) -> None:
    if kind.startswith("empty"):
        path.write_bytes(b"")
    elif kind == "valid_empty_mcap":
        from mcap.writer import Writer

        with path.open("wb") as f:
            w = Writer(f)
            w.start()
            w.finish()
    else:
        path.write_bytes(np.random.default_rng(7).integers(0, 256, 50_000, dtype=np.uint8).tobytes())


@pytest.mark.parametrize("kind,name", [("empty", "a.tlog"), ("empty", "a.log"), ("empty", "a.mcap"),
                                       ("valid_empty_mcap", "b.mcap"), ("random", "r.tlog"), ("random", "r.log")])
def test_empty_and_garbage_input_is_inconclusive(tmp_path, kind, name, capsys):
    src = tmp_path / name
    _write_input(kind, src)
    code = main(["analyze", str(src), "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    s = _summary(tmp_path / "out")
    assert code == EXIT_INCONCLUSIVE
    assert s["verdict"] == "inconclusive" and s["verdict_reasons"][0]["reason"] == "no_telemetry"
    assert "inconclusive" in out and "pass" not in out.split("counts")[0]
    html = (tmp_path / "out" / "report.html").read_text()
    assert "INCONCLUSIVE" in html and "no payload telemetry" in html
    assert read_metadata(tmp_path / "out" / "run.mcap")["gse.result"]["verdict"] == "inconclusive"


def test_little_telemetry_is_inconclusive(tmp_path):
    """A recording whose receive times span 100 s but which holds only 10 s of gyro samples."""
    samples = _static_samples(100.0)
    keep = [s for s in samples if s.time_us <= 10e6 or type(s).__name__ == "PayloadStatus"]
    write_tlog(tmp_path / "thin.tlog", keep)
    code = main(["analyze", str(tmp_path / "thin.tlog"), "--out", str(tmp_path / "out"), "--quiet"])
    s = _summary(tmp_path / "out")
    assert code == EXIT_INCONCLUSIVE
    assert [r["reason"] for r in s["verdict_reasons"]] == ["little_telemetry"]
    # the whole recording is judged pass
    write_tlog(tmp_path / "whole.tlog", samples)
    assert main(["analyze", str(tmp_path / "whole.tlog"), "--out", str(tmp_path / "o2"), "--quiet"]) == EXIT_PASS
    assert _summary(tmp_path / "o2")["verdict_reasons"] == []


def test_a_payload_reboot_that_leaves_samples_untested_is_inconclusive(tmp_path):
    """The payload reboots 100 s into a 160-s pass: its clock starts again from 0. The validator accepts the new time
    line after ``clock_reset_after`` samples, but the reorder window has released up to 100 s and counts the 60 s
    after the reboot as late: received, recorded, never tested. That was a pass (exit 0) with 37 % of the data
    untested; it is inconclusive. A few late samples (a link's odd delay) are not."""
    before, after = _static_samples(100.0), _static_samples(60.0)
    write_tlog(tmp_path / "pass.tlog", before)
    write_tlog(tmp_path / "after.tlog", after, epoch_us=EPOCH_US + 100_500_000)
    reboot = tmp_path / "reboot.tlog"
    reboot.write_bytes((tmp_path / "pass.tlog").read_bytes() + (tmp_path / "after.tlog").read_bytes())
    code = main(["analyze", str(reboot), "--out", str(tmp_path / "out"), "--quiet", "--no-report"])
    s = _summary(tmp_path / "out")
    assert code == EXIT_INCONCLUSIVE and s["data_verdict"] == "pass"
    assert [r["reason"] for r in s["verdict_reasons"]] == ["untested_samples"]
    assert s["ordering"]["late"] > 0.3 * sum(s["counts"].values())
    # one sample in a hundred held back past the window: late, counted, still a pass
    samples = _static_samples(100.0)
    for i in range(300, len(samples) - 40, 100):
        samples.insert(i + 30, samples.pop(i))
    write_tlog(tmp_path / "late.tlog", samples)
    assert main(["analyze", str(tmp_path / "late.tlog"), "--out", str(tmp_path / "o2"), "--quiet", "--no-report"]) \
        == EXIT_PASS
    s = _summary(tmp_path / "o2")
    assert 0 < s["ordering"]["late"] + s["link"]["rejected"].get("time_backwards", 0) and s["verdict_reasons"] == []


def test_no_acs_means_no_comparison(tmp_path):
    samples = [s for s in _static_samples(30.0) if type(s).__name__ != "AcsAttitude"]
    write_tlog(tmp_path / "noacs.tlog", samples)
    code = main(["analyze", str(tmp_path / "noacs.tlog"), "--out", str(tmp_path / "out"), "--quiet"])
    s = _summary(tmp_path / "out")
    assert code == EXIT_INCONCLUSIVE
    assert [r["reason"] for r in s["verdict_reasons"]] == ["no_comparison"]
    assert "ACS" in s["verdict_reasons"][0]["message"]


def test_a_reference_without_body_rate_is_degraded_never_a_pass(tmp_path):
    """Two gyros flagged saturated from 5 s on: the reference cannot form a body rate (it holds the last one) for
    most of the run, so its comparison is no evidence whatever the onboard estimate did: inconclusive."""
    import dataclasses

    samples = [dataclasses.replace(s, status=s.status | 0x03)
               if type(s).__name__ == "GyroSample" and s.time_us > 5e6 else s for s in _static_samples(30.0)]
    write_tlog(tmp_path / "blind.tlog", samples)
    code = main(["analyze", str(tmp_path / "blind.tlog"), "--out", str(tmp_path / "out"), "--quiet"])
    s = _summary(tmp_path / "out")
    assert code == EXIT_INCONCLUSIVE and s["verdict"] == "inconclusive"
    assert "reference_degraded" in [r["reason"] for r in s["verdict_reasons"]]
    assert s["payloads"]["1"]["reference"]["rate_unobservable_samples"] > 0.5 * s["payloads"]["1"]["reference"][
        "gyro_used"]


def _gse(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "gse.cli", *args], cwd=kw.pop("cwd", ROOT),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def test_interrupted_replay_is_inconclusive_never_matched(tmp_path):
    p = _gse("replay", "static", "--speed", "1", "--out", str(tmp_path / "out"))
    time.sleep(8.0)  # start-up (cached kernels) and a few seconds of the 100-s scenario
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    s = _summary(tmp_path / "out")
    assert p.returncode == EXIT_INCONCLUSIVE, (out, err)
    assert s["interrupted"] is True and s["verdict"] == "inconclusive"
    assert "interrupted" in [r["reason"] for r in s["verdict_reasons"]]
    assert s["expectation"]["matched"] is False
    assert "expectation matched" not in out and "inconclusive" in out
    assert s["counts"]["gyro"] < 900  # it really was cut short


# ------------------------------------------------------------------------------------------ late stimuli
def test_late_stimuli_are_reported_not_a_different_outcome(tmp_path):
    """Stimuli sent after their tags (as when the station falls behind): the run says so and is inconclusive."""
    scn = load_scenario("static")
    res = replay_scenario(scn, tmp_path / "out", speed=20.0, lead_s=-0.3, write_report=False)
    s = res.summary
    assert s["replay"]["stimuli_late"] > 0
    assert res.exit_code == EXIT_INCONCLUSIVE
    assert "stimuli_late" in [r["reason"] for r in s["verdict_reasons"]]
    assert s["verdict"] == "inconclusive" and s["expectation"]["matched"] is False


def test_replay_at_max_speed_waits_for_the_whole_stimulus_schedule(tmp_path):
    """A station that stalls for 6 s after its first batch (the payload, paced by what the station has read, waits
    for it) still gives the scenario's run: every stimulus reaches the payload before its tag, nothing is rejected.
    (The stall of a cold compile before the first read is gone by construction: ``prepare`` and ``on_ready``;
    tests/test_first_run.py runs that case.)"""
    scn = load_scenario("static")
    slow = {"first": True}

    def on_item(station, item):
        if slow["first"]:
            slow["first"] = False
            time.sleep(6.0)

    res = replay_scenario(scn, tmp_path / "out", on_item=on_item, write_report=False)
    s = res.summary
    assert s["replay"]["stimuli_late"] == 0 and s["replay"]["stimuli_received"] == s["replay"]["stimuli_scheduled"]
    assert res.exit_code == EXIT_PASS and s["verdict"] == "pass"
    assert not s["link"]["rejected"]


# ------------------------------------------------------------------------------------------ --config
def test_replay_applies_config_and_refuses_a_typo(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[monitor.attitude_divergence]\ntreshold = 20.0\n")
    assert main(["replay", "static", "--config", str(bad), "--out", str(tmp_path / "b")]) == EXIT_USAGE
    assert "treshold" in capsys.readouterr().err
    good = tmp_path / "good.toml"
    good.write_text("[station]\nlink_silence_s = 7.5\n[monitor]\nsettle_updates = 5\n"
                    "[monitor.attitude_divergence]\npersistence_s = 4.0\n")
    assert main(["replay", "static", "--config", str(good), "--out", str(tmp_path / "g"), "--quiet"]) == EXIT_PASS
    s = _summary(tmp_path / "g")
    assert s["config"]["station"]["link_silence_s"] == 7.5
    assert s["thresholds"]["settle_updates"] == 5
    assert s["thresholds"]["attitude_divergence"]["persistence_s"] == 4.0
    # keys the file does not give keep the scenario's values (static: 3 °/s gyro noise, the scenario's rate)
    default = _summary_of_plain_replay(tmp_path)
    for k in ("gyro_noise_rad_s", "gyro_rate_hz"):
        assert s["thresholds"][k] == default["thresholds"][k]
    assert s["thresholds"]["attitude_divergence"]["threshold"] == default["thresholds"]["attitude_divergence"][
        "threshold"]


def _summary_of_plain_replay(tmp_path) -> dict:
    assert main(["replay", "static", "--out", str(tmp_path / "plain"), "--quiet"]) == EXIT_PASS
    return _summary(tmp_path / "plain")


# ------------------------------------------------------------------------------------------ silence on the ground clock
def _tlog_with_receive_gap(path: Path, gap_s: float) -> None:
    """A static recording whose receive time stamps stop for ``gap_s`` after 20 s (payload time runs on)."""
    enc = MavlinkEncoder(1, PAYLOAD_COMPONENT)
    with TlogWriter(path) as w:
        for s in _static_samples(40.0):
            rx = EPOCH_US + s.time_us + (int(gap_s * 1e6) if s.time_us > 20e6 else 0)
            w.write(enc.encode(s), rx)


@pytest.mark.parametrize("per_item", [False, True])
def test_recording_with_a_receive_gap_raises_link_silent(tmp_path, per_item):
    _tlog_with_receive_gap(tmp_path / "gap.tlog", 10.0)
    args = ["analyze", str(tmp_path / "gap.tlog"), "--out", str(tmp_path / "out"), "--quiet"]
    main(args + (["--per-item"] if per_item else []))
    s = _summary(tmp_path / "out")
    silent = [f for f in s["flags"] if f["name"] == "LINK_SILENT"]
    assert len(silent) == 1
    f = silent[0]
    assert 19.4 <= f["raised_s"] <= 20.01  # the last sample processed (the reorder window holds 0.5 s)
    assert f["cleared_s"] == pytest.approx(f["raised_s"] + 10.1, abs=0.11)
    # the same flag on both paths: compare with the other path's run
    other = tmp_path / "other"
    main(args[:3] + [str(other), "--quiet"] + ([] if per_item else ["--per-item"]))
    assert _summary(other)["flags"] == s["flags"]


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_live_dead_link_raises_link_silent_and_ctrl_c_is_the_normal_end(tmp_path):
    port = _free_udp_port()
    p = _gse("live", f"udpin:127.0.0.1:{port}", "--out", str(tmp_path / "out"), "--quiet")
    ready = p.stderr.readline()  # the station says when it receives
    assert "receiving on" in ready, ready
    enc = MavlinkEncoder(1, PAYLOAD_COMPONENT)
    packets = [enc.encode(s) for s in _static_samples(30.0)]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for i, pkt in enumerate(packets):  # 30 s of payload time at about 10x real time
            tx.sendto(pkt, ("127.0.0.1", port))
            if i % 20 == 19:
                time.sleep(20 / 220)
    t_stop = time.time()
    time.sleep(5.0)  # the sender is gone
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    s = _summary(tmp_path / "out")
    assert p.returncode == EXIT_PASS, (out, err)  # Ctrl-C ends a live run; the verdict comes from the data
    assert s["stopped_by_user"] is True and s["interrupted"] is False and s["verdict"] == "pass"
    silent = [f for f in s["flags"] if f["name"] == "LINK_SILENT"]
    assert len(silent) == 1 and silent[0]["cleared_s"] is None  # still silent at the end
    last_rx = silent[0]["evidence"]["last_rx_unix_s"]
    assert abs(last_rx - t_stop) < 1.0
    # the flag was raised while the link was dead, within a few seconds of the silence (its log time)
    from mcap.reader import make_reader

    with open(tmp_path / "out" / "run.mcap", "rb") as f:
        ev = [(m.log_time, json.loads(m.data)) for _, _, m in make_reader(f).iter_messages(topics=["/monitor/events"])]
    raise_ns = [t for t, e in ev if e["flag"] == "LINK_SILENT" and e["kind"] == "raise"]
    assert len(raise_ns) == 1 and 2.9 <= raise_ns[0] * 1e-9 - last_rx <= 3.5
