"""The station end to end (issue 4): simulated telemetry written to real files, analysed by `gse analyze`.

Real parts: the simulated payload's samples are encoded by our MAVLink / CAN encoders into .tlog / .blf files,
decoded by the station's sources, run through the reference MEKF and the monitor, and recorded in MCAP, which is
read back with the mcap reader.
"""

import dataclasses
import json
import math
import random

import pytest

from gse.cli.commands import main as gse_main
from gse.station.config import StationConfig
from gse.recording.logread import read_info
from gse.recording.mcap_source import McapRawSource
from decoders.mavlink_sources import TlogSource
from decoders.samples import EST_DIVERGED, OnboardEstimate
from replay.payload import simulate
from replay.recordings import write_can, write_tlog
from replay.scenario import load_scenario

DEG = math.pi / 180


@pytest.fixture(scope="module")
def static_samples():
    return list(simulate(load_scenario("static")))


def _analyze(tmp_path, name, path, *extra):
    out = tmp_path / name
    code = gse_main(["analyze", str(path), "--out", str(out), "--quiet", *extra])
    return code, json.loads((out / "summary.json").read_text()), out


def test_nominal_log_passes_without_flags(tmp_path, static_samples):
    log = tmp_path / "nominal.tlog"
    write_tlog(log, static_samples)
    code, s, out = _analyze(tmp_path, "a", log)
    assert code == 0 and s["verdict"] == "pass"
    assert s["flags"] == []
    assert s["counts"]["gyro"] == 1001 and s["counts"]["acs_attitude"] == 100
    # float32 onboard vs float64 reference: far below any threshold, but not bit-equal
    assert 0 < s["metrics"]["diff_angle_deg"]["max"] < 1e-3
    assert s["link"]["crc_failures"] == 0 and s["link"]["lost_packets"] == 0
    assert (out / "report.html").stat().st_size > 10_000


def test_injected_bias_error_raises_after_persistence_and_clears_after_hysteresis(tmp_path, static_samples):
    cfg = StationConfig().monitor.bias_divergence
    t0, t1 = 40.0, 60.0
    offset = 3.0 * DEG  # ≈ 11 combined σ of the converged bias estimates: D² ≈ 120 ≫ 14.16

    def inject(s):
        if isinstance(s, OnboardEstimate) and t0 <= s.time_us * 1e-6 < t1:
            return dataclasses.replace(s, bias=(s.bias[0] + offset, s.bias[1], s.bias[2]))
        return s

    log = tmp_path / "bias.tlog"
    write_tlog(log, (inject(s) for s in static_samples))
    code, s, _ = _analyze(tmp_path, "b", log)
    assert code == 1 and s["verdict"] == "fail"
    flags = [f for f in s["flags"] if f["name"] == "BIAS_DIVERGENCE"]
    assert len(flags) == 1
    period = 0.1  # estimates at 10 Hz
    assert flags[0]["raised_s"] == pytest.approx(t0 + cfg.persistence_s, abs=period + 1e-9)
    assert flags[0]["cleared_s"] == pytest.approx(t1 + cfg.clear_s, abs=period + 1e-9)
    assert flags[0]["evidence"]
    assert not any(f["name"] == "ATTITUDE_DIVERGENCE" for f in s["flags"])


def test_ten_percent_loss_is_reported_not_a_divergence(tmp_path, static_samples):
    rng = random.Random(5)
    kept, dropped = [], 0
    for smp in static_samples:
        if rng.random() < 0.10:
            dropped += 1
            kept.append(None)
        else:
            kept.append(smp)
    # drop after encoding, so that MAVLink sequence numbers show the gaps
    full = tmp_path / "full.tlog"
    write_tlog(full, static_samples)
    lossy = tmp_path / "lossy.tlog"
    from decoders.mavlink_sources import TlogWriter

    with TlogWriter(lossy) as w:
        for keep, (t_us, packet) in zip(kept, _tlog_records(full)):
            if keep is not None:
                w.write(packet, t_us)
    code, s, _ = _analyze(tmp_path, "c", lossy)
    assert s["link"]["lost_packets"] == dropped
    names = {f["name"] for f in s["flags"]}
    assert not names & {"ATTITUDE_DIVERGENCE", "BIAS_DIVERGENCE", "COVARIANCE_MISMATCH"}
    assert "LINK_DEGRADED" in names
    assert code == 0 and s["verdict"] == "pass"


def _tlog_records(path):
    data = path.read_bytes()
    i = 0
    while i < len(data):
        t = int.from_bytes(data[i:i + 8], "big")
        n = data[i + 9] + 12 + (13 if data[i + 10] & 1 else 0)
        yield t, data[i + 8:i + 8 + n]
        i += 8 + n


def test_mcap_is_self_describing_and_redecodes(tmp_path, static_samples):
    log = tmp_path / "n.tlog"
    write_tlog(log, static_samples)
    code, s, out = _analyze(tmp_path, "d", log)
    info = read_info(out / "run.mcap")
    assert not info.truncated
    topics = ["/payload/gyro", "/payload/acs_attitude", "/payload/estimate", "/reference/estimate",
              "/monitor/metrics", "/monitor/events", "/link/stats", "/raw/mavlink"]
    for t in topics:
        assert t in info.counts and info.schemas[t], t
    assert info.counts["/payload/gyro"] == s["counts"]["gyro"]
    assert info.counts["/payload/acs_attitude"] == s["counts"]["acs_attitude"]
    assert info.counts["/payload/estimate"] == s["counts"]["estimate"]
    assert info.counts["/payload/status"] == s["counts"]["status"]
    assert info.schemas["/payload/estimate/pose"] == "foxglove.PoseInFrame"
    assert info.schemas["/monitor/log"] == "foxglove.Log"
    names = {a.name for a in info.attachments}
    assert {"gse_payload.xml", "gse_payload.dbc"} <= names
    assert "gse.config" in info.metadata and "gse.versions" in info.metadata
    assert StationConfig.from_json(json.loads(info.metadata["gse.config"]["json"])).as_dict() == s["config"]
    # the raw channel decodes again to exactly the samples of the original file
    direct = [x for r in TlogSource(str(log)) for x in r.samples]
    again = [x for r in McapRawSource(out / "run.mcap") for x in r.samples]
    assert again == direct and len(direct) == sum(s["counts"].values())
    # and `gse analyze` of the MCAP gives the same verdict and metrics
    code2, s2, _ = _analyze(tmp_path, "e", out / "run.mcap")
    assert code2 == code and s2["metrics"] == s["metrics"] and s2["counts"] == s["counts"]


def test_analyze_is_deterministic(tmp_path, static_samples):
    log = tmp_path / "n.tlog"
    write_tlog(log, static_samples[:800])
    _, a, _ = _analyze(tmp_path, "x", log)
    _, b, _ = _analyze(tmp_path, "y", log)
    for s in (a, b):
        s.pop("outputs")
        s.pop("wall_clock")
    assert a == b


def test_can_recording_gives_the_same_result(tmp_path, static_samples):
    mav = tmp_path / "n.tlog"
    write_tlog(mav, static_samples)
    blf = tmp_path / "n.blf"
    write_can(blf, static_samples)
    _, sm, _ = _analyze(tmp_path, "m", mav)
    code, sc, _ = _analyze(tmp_path, "c", blf)
    assert code == 0 and sc["verdict"] == "pass" and sc["flags"] == []
    assert sc["counts"] == sm["counts"]
    assert sc["metrics"]["diff_angle_deg"]["max"] == pytest.approx(sm["metrics"]["diff_angle_deg"]["max"], rel=1e-6)


def test_usage_errors_exit_2_with_one_line(tmp_path, capsys, static_samples):
    assert gse_main(["analyze", str(tmp_path / "missing.tlog"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.tlog" in err[0]
    log = tmp_path / "n.tlog"
    write_tlog(log, static_samples[:400])  # ~18 s: enough for the comparison to run (a shorter log is inconclusive)
    out = tmp_path / "o2"
    assert gse_main(["analyze", str(log), "--out", str(out), "--quiet"]) == 0
    before = (out / "summary.json").read_text()
    assert gse_main(["analyze", str(log), "--out", str(out), "--quiet"]) == 2  # never overwritten silently
    assert (out / "summary.json").read_text() == before
    assert gse_main(["analyze", str(log), "--out", str(out), "--quiet", "--force"]) == 0
    bad = tmp_path / "bad.toml"
    bad.write_text("[monitor]\nbias_divergense = {}\n")
    assert gse_main(["analyze", str(log), "--out", str(tmp_path / "o3"), "--config", str(bad)]) == 2


def test_invalid_onboard_estimates_fail_instead_of_going_stale(tmp_path, static_samples):
    """A payload whose filter state turned to NaN sends estimates the decoder must reject; the station must not
    read that as a merely stale stream and pass."""
    t0 = 40.0

    def corrupt(s):
        if isinstance(s, OnboardEstimate) and s.time_us * 1e-6 >= t0:
            return dataclasses.replace(s, q=(float("nan"),) * 4, status=s.status | EST_DIVERGED)
        return s

    log = tmp_path / "nan.tlog"
    write_tlog(log, (corrupt(s) for s in static_samples))
    code, s, _ = _analyze(tmp_path, "nan", log)
    assert s["link"]["rejected"].get("non_finite", 0) >= 590 and s["payloads"]["1"]["invalid_estimates"] >= 590
    att = [f for f in s["flags"] if f["name"] == "ATTITUDE_DIVERGENCE"]
    assert code == 1 and att and att[0]["raised_s"] == pytest.approx(t0 + 3.0, abs=0.1 + 1e-9)  # after its persistence


def test_payload_reporting_diverged_fails(tmp_path, static_samples):
    def flag(s):
        if isinstance(s, OnboardEstimate) and s.time_us * 1e-6 >= 50.0:
            return dataclasses.replace(s, status=s.status | EST_DIVERGED)
        return s

    log = tmp_path / "div.tlog"
    write_tlog(log, (flag(s) for s in static_samples))
    code, s, _ = _analyze(tmp_path, "div", log)
    att = [f for f in s["flags"] if f["name"] == "ATTITUDE_DIVERGENCE"]
    assert code == 1 and att[0]["raised_s"] == pytest.approx(53.0, abs=0.1 + 1e-9)
    assert att[0]["evidence"]["payload_reports_diverged"] is True


def test_receive_times_beyond_mcap_range_are_counted_not_fatal(tmp_path, static_samples):
    """A tlog whose time stamps were corrupted to values no MCAP log time can hold (≥ 2^63 ns): the run completes,
    every sample is decoded and recorded at the last good receive time, the bad stamps are counted."""
    from mcap.reader import make_reader
    log = tmp_path / "nominal.tlog"
    write_tlog(log, static_samples[:200])
    records = list(_tlog_records(log))
    bad = {3, 4, 50}  # the first good stamp is record 0; 3 in a row, and one alone
    with open(tmp_path / "bad.tlog", "wb") as f:
        for i, (t, pkt) in enumerate(records):
            f.write(((1 << 64) - 1 - i if i in bad else t).to_bytes(8, "big") + pkt)
    code, s, out = _analyze(tmp_path, "bad", tmp_path / "bad.tlog", "--no-report")
    _, ref, _ = _analyze(tmp_path, "good", log, "--no-report")
    assert code == 0 and s["ordering"]["bad_receive_times"] == len(bad)
    assert ref["ordering"]["bad_receive_times"] == 0
    assert s["counts"] == ref["counts"] and s["link"]["frames_in"] == len(records)
    with open(out / "run.mcap", "rb") as f:
        raws = [(m.log_time, json.loads(m.data)["rx_time_ns"]) for _, _, m in
                make_reader(f).iter_messages(topics=["/raw/mavlink"])]
    assert len(raws) == len(records)
    stamps = {rx for _, rx in raws if rx >= (1 << 63)}
    assert len(stamps) == len(bad)  # the raw channel keeps the file's own stamps (nothing lost for re-decoding)
    assert max(t for t, _ in raws) < (1 << 63)  # but every log time is a time
