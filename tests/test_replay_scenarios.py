"""The bundled scenario set (scenarios/*.toml) replayed over real links against the station (issue 5).

Every scenario is run through ``replay.session.replay_scenario``: the simulated payload in its own thread on one
end of a real link (UDP on 127.0.0.1, a pty pair for serial, python-can's virtual bus for CAN), the station on the
other, at ``--speed max`` with fixed seeds. Each (scenario, link, seed) run is done once per pytest run and shared by
the tests below (outcome, latency, determinism, re-analysis of the recorded file), whichever xdist worker needs it
first (tests/shared_runs.py). The outcome tests are split into work units by link and seed (``xdist_group``,
tests/conftest.py), so that the workers share the replays; the tests that compare runs of several units come after.

The 20-seed false-alarm check of the nominal scenarios runs without a link: ``replay.payload.simulate`` encoded as
MAVLink 2 (the wire format, float32 fields included) into a ``.tlog``, analysed as ``gse analyze`` does (the
station's block path). These are the same packets in the same order as a UDP replay at max speed
(``test_inprocess_twin_matches_link_replay`` checks that the summaries are identical), about 0.5 CPU s per 100 s
run (most of it the simulation) instead of about 0.8 for the replay and 2 s of its wall time.
"""

from __future__ import annotations

import json
import math

import pytest

from gse.cli.commands import analyze_file, main as gse_main
from gse.recording.logread import read_messages
from gse.station.monitor_config import DEFAULT_FAIL_ON, FLAG_NAMES
from shared_runs import shared
from replay.payload import simulate
from replay.recordings import write_tlog
from replay.scenario import bundled_scenarios, load_scenario
from replay.scenario_sections import (Expectation, expectation, first_fault_s, link_settings, monitor_config,
                                      onboard_settings)
from replay.session import check_expectation, replay_scenario, station_config_for

LINKS = ("udp", "serial", "can")
SEEDS = (1, 2)
NOMINAL = ("static", "spin_40rpm")
DIVERGENCE = ("ATTITUDE_DIVERGENCE", "BIAS_DIVERGENCE", "COVARIANCE_MISMATCH")
SCENARIOS = (
    "static", "spin_40rpm", "gyro_stuck", "onboard_bias_sign", "link_loss", "acs_outage",
    "onboard_skip_acs", "onboard_wrong_dt", "link_corruption", "gyro_bias_step", "covariance_blowup",
    "onboard_bit_flip", "onboard_state_nan",
    "gyro_step_10sigma", "gyro_step_3sigma", "gyro_ramp", "gyro_saturation_tumble", "gyro_scale_factor",
    "gyro_noise_increase", "gyro_spikes", "gyro_fault_payload_excludes", "gyro_fault_payload_keeps",
)
FAULTS = tuple(n for n in SCENARIOS if first_fault_s(load_scenario(n)) is not None)
#: the gyro-fault scenarios of issue 15 run over UDP only: what they test is the monitor and the reference, which the
#: other scenarios show the link does not change (test_same_seed_same_metrics_on_every_link)
GYRO_FDI = tuple(n for n in SCENARIOS if n.startswith("gyro_") and n not in ("gyro_stuck", "gyro_bias_step"))
#: scenarios without link conditions: the link must make no difference at all
CLEAN_LINK = tuple(n for n in SCENARIOS if n not in GYRO_FDI
                   and link_settings(load_scenario(n)) == link_settings(load_scenario("static")))
#: (scenario, link) pairs replayed for the expectation with seed 1
RUNS = tuple((n, link) for n in SCENARIOS for link in (("udp",) if n in GYRO_FDI else LINKS))


def links_of(name: str, seed: int) -> tuple:
    """The links ``name`` is replayed over with ``seed``: with seed 1 every link of ``RUNS``; with the others UDP,
    and serial and CAN only where the scenario's link conditions make the transport matter (a clean-link run is
    the same on every link: test_same_seed_same_metrics_on_every_link, on seed 1)."""
    links = tuple(link for n, link in RUNS if n == name)
    return links if seed == SEEDS[0] or name not in CLEAN_LINK else ("udp",)
#: this file's work units (tests/conftest.py): the runs of one link and seed; then the tests comparing them
_FILE = "test_replay_scenarios.py"
CHECKS = pytest.mark.xdist_group(f"{_FILE}::checks")


def unit(link: str, seed: int):
    return pytest.mark.xdist_group(f"{_FILE}::{link}-{seed}")


@pytest.fixture(scope="session")
def replay(tmp_path_factory):
    """``replay(name, link, seed)`` → RunResult, run once per pytest run (the runs are shared by several tests)."""

    def get(name: str, link: str, seed: int):
        return shared(tmp_path_factory, f"replay-{name}-{link}-{seed}",
                      lambda out: replay_scenario(load_scenario(name), out, link=link, seed=seed,
                                                  write_report=False, timeout_s=120.0))

    return get


def _raised(summary) -> dict[str, float]:
    out: dict[str, float] = {}
    for f in summary["flags"]:
        out.setdefault(f["name"], f["raised_s"])
    return out


def _inprocess(name: str, seed: int, out) -> dict:
    """The scenario's telemetry encoded as MAVLink 2 into a ``.tlog`` under ``out``, analysed as ``gse analyze``
    does with the scenario's station configuration (no socket, no payload thread): the station's summary. Without
    the codec the metrics would differ in the last digits (the wire carries float32)."""
    scn = load_scenario(name)
    tlog = out / f"{name}-{seed}.tlog"
    write_tlog(tlog, simulate(scn, seed))
    return analyze_file(str(tlog), out / f"{name}-{seed}", station_config_for(scn), write_report=False).summary


# ---------------------------------------------------------------------------------------------- the set itself
def test_bundled_set_and_expect_sections():
    assert set(SCENARIOS) <= set(bundled_scenarios())
    for name in SCENARIOS:
        scn = load_scenario(name)
        exp = expectation(scn)
        assert scn.sections["expect"], f"{name}: no [expect] section"
        assert exp.absent is not None, f"{name}: [expect] must state the absent flags explicitly"
        assert not set(exp.flags) & set(exp.absent), name
        # a listed flag fails the run when the scenario's own [monitor] fail_on has it (not the default's)
        assert exp.verdict == ("fail" if set(exp.flags) & set(monitor_config(scn).fail_on) else "pass"), name
        if name in FAULTS:
            assert exp.latency_s is not None, f"{name}: a fault scenario states its latency"
        assert 60.0 <= scn.duration_s <= 150.0 or name in NOMINAL, f"{name}: keep it short"
    for name in NOMINAL:
        exp = expectation(load_scenario(name))
        assert exp.verdict == "pass" and exp.flags == () and set(exp.absent) == set(FLAG_NAMES)


def test_bundled_files_state_every_parameter():
    """Like static.toml, every bundled scenario states every sensor, [onboard] and [link] parameter explicitly."""
    import tomllib

    import replay.scenario as sc
    from replay.scenario_sections import _LINK, _ONBOARD

    for name in SCENARIOS:
        data = tomllib.loads(load_scenario(name).path.read_text(encoding="utf-8"))
        for section, fields in sc._SCHEMA.items():
            given = set(data[section])
            for fld, (units, _p, _d) in fields.items():
                if fld in ("segments", "faults"):  # arrays of tables: present only where used
                    continue
                keys = {fld} if units is None else {f"{fld}_{u}" for u in units}
                assert given & keys, f"{name}: {section}.{fld} not stated"
        if name in NOMINAL:
            continue
        assert set(data["onboard"]) >= set(_ONBOARD) - {"faults"}, name
        assert set(data["link"]) == set(_LINK), name
        assert "monitor" in data and "expect" in data, name


def test_bundled_by_name_from_another_directory(tmp_path, monkeypatch):
    """The bundled scenarios are package data of ``replay.scenarios``: found by name from any working directory."""
    monkeypatch.chdir(tmp_path)
    scn = load_scenario("gyro_stuck")
    assert scn.name == "gyro_stuck" and scn.path is not None and scn.path.is_file()
    assert scn.path.parent.resolve() != tmp_path.resolve()
    assert [f.kind for f in scn.gyro.faults] == ["stuck"]
    assert [f.kind for f in onboard_settings(scn).faults] == ["no_exclusion"]
    assert set(SCENARIOS) <= set(bundled_scenarios())


# ---------------------------------------------------------------------------------------------- outcome per link
@pytest.mark.parametrize("name,link,seed", [pytest.param(n, link, seed, marks=unit(link, seed), id=f"{n}-{link}-{seed}")
                                             for seed in SEEDS for n in SCENARIOS for link in links_of(n, seed)])
def test_expected_verdict_and_flags(replay, name, link, seed):
    res = replay(name, link, seed)
    s = res.summary
    e = s["expectation"]
    r = s["replay"]
    assert r["payload_error"] is None and r["stimulator_error"] is None
    assert r["stimuli_received"] == r["stimuli_scheduled"] == r["stimuli_sent"]
    assert r["stimuli_late"] == 0
    assert not s["interrupted"]
    # the run ended when every byte the payload sent was read (over UDP the host may drop a datagram at max speed)
    if link == "udp":
        assert s["link"]["bytes_in"] <= r["payload_bytes_sent"]
    else:
        assert s["link"]["bytes_in"] == r["payload_bytes_sent"]
    assert e["matched"], json.dumps(e, indent=1)
    assert res.exit_code == 0
    assert s["verdict"] == expectation(load_scenario(name)).verdict


@pytest.mark.parametrize("name,seed", [pytest.param(n, seed, marks=unit("udp", seed), id=f"{n}-{seed}")
                                       for seed in SEEDS for n in SCENARIOS])
def test_far_off_and_overconfident_never_passes_on_the_tested_seeds(replay, name, seed):
    """Issue 15's property (tests/test_truth_property.py) on this file's own UDP runs of seeds 1 and 2."""
    from test_truth_property import assert_never_passes_far_off, onboard_truth

    s, onb = onboard_truth(replay(name, "udp", seed), load_scenario(name), seed)
    assert_never_passes_far_off(name, seed, s, onb)


@CHECKS
def test_link_conditions_are_seen_by_the_station(replay):
    """The link scenarios really degrade the link the station reads, and the station counts it."""
    for link in LINKS:
        s = replay("link_loss", link, 1).summary
        cond = s["replay"]["link_conditions"]
        assert 0.05 < cond["lost"] / cond["sent"] < 0.15
        assert s["link"]["lost_packets"] > 0
        s = replay("link_corruption", link, 1).summary
        cond = s["replay"]["link_conditions"]
        if link == "can":  # a corrupted CAN frame is dropped by the controller's CRC: a loss
            assert cond["corrupted"] == 0 and cond["lost"] > 0 and s["link"]["lost_packets"] > 0
        else:
            assert cond["corrupted"] > 0 and cond["garbage_bytes"] > 0
            assert s["link"]["crc_failures"] > 0 and s["link"]["bytes_skipped"] > 0
    for name in CLEAN_LINK:
        s = replay(name, "udp", 1).summary
        assert s["link"]["lost_packets"] == 0 and s["link"]["crc_failures"] == 0


# ---------------------------------------------------------------------------------------------- latency
@CHECKS
@pytest.mark.parametrize("name", FAULTS)
def test_fault_flags_raise_within_stated_latency(replay, name):
    scn = load_scenario(name)
    exp = expectation(scn)
    t0 = first_fault_s(scn)
    for seed in SEEDS:
        for link in links_of(name, seed):
            s = replay(name, link, seed).summary
            raised = _raised(s)
            for flag in exp.flags:
                assert flag in raised, (link, seed, flag)
                lat = raised[flag] - t0
                assert 0.0 <= lat <= exp.latency_s, (link, seed, flag, lat)
                assert s["expectation"]["latency_s"][flag] == pytest.approx(lat)
            # no failing flag before the fault: that would be a false alarm, not a detection
            early = [f["name"] for f in s["flags"] if f["name"] in DEFAULT_FAIL_ON and f["raised_s"] < t0]
            assert not early, (link, seed, early)


@CHECKS
def test_expectation_check_catches_wrong_outcomes(replay):
    s = replay("gyro_stuck", "udp", 1).summary
    fault = first_fault_s(load_scenario("gyro_stuck"))
    ok = check_expectation(s, Expectation("fail", ("GYRO_FAULT",), ("LINK_DEGRADED",), 5.0), DEFAULT_FAIL_ON, fault)
    assert ok["matched"]
    bad = check_expectation(s, Expectation("pass"), DEFAULT_FAIL_ON, fault)
    assert not bad["matched"] and "GYRO_FAULT" in bad["unexpected"]
    late = check_expectation(s, Expectation("fail", ("GYRO_FAULT",), (), 0.5), DEFAULT_FAIL_ON, fault)
    assert not late["matched"] and "GYRO_FAULT" in late["too_late"]
    missing = check_expectation(s, Expectation("fail", ("LINK_DEGRADED",), ()), DEFAULT_FAIL_ON, fault)
    assert not missing["matched"] and missing["missing"] == ["LINK_DEGRADED"]


# ---------------------------------------------------------------------------------------------- nominal, 20 seeds
@pytest.mark.parametrize("name,seed", [pytest.param(n, seed, marks=pytest.mark.xdist_group(f"{_FILE}::nominal-{n}"),
                                                    id=f"{n}-{seed}") for n in NOMINAL for seed in range(1, 21)])
def test_nominal_no_divergence_for_20_seeds(name, seed, tmp_path):
    """No divergence (or any failing) flag on the seed's two nominal cases for seeds 1..20 (the twin without a
    link): one test per case and seed."""
    s = _inprocess(name, seed, tmp_path)
    names = {f["name"] for f in s["flags"]}
    assert s["verdict"] == "pass" and not names & (set(DIVERGENCE) | set(DEFAULT_FAIL_ON)), (name, seed, sorted(names))


@CHECKS
def test_inprocess_twin_matches_link_replay(replay, tmp_path):
    """The twin without a link used for the 20 seeds gives exactly what the UDP replay gives."""
    for name in ("static", "onboard_wrong_dt"):
        link = replay(name, "udp", 1).summary
        twin = _inprocess(name, 1, tmp_path)
        assert twin["verdict"] == link["verdict"]
        assert twin["flags"] == link["flags"]
        assert twin["metrics"] == link["metrics"]


# ---------------------------------------------------------------------------------------------- determinism
@CHECKS
@pytest.mark.parametrize("name", CLEAN_LINK)
def test_same_seed_same_metrics_on_every_link(replay, name):
    """Without link conditions the link changes nothing: same verdict, flags and metrics on UDP, serial and CAN
    (seed 1: the other seeds of a clean-link scenario are replayed over UDP only, ``links_of``)."""
    for seed in SEEDS[:1]:
        ref = replay(name, "udp", seed).summary
        for link in ("serial", "can"):
            s = replay(name, link, seed).summary
            assert s["verdict"] == ref["verdict"], (link, seed)
            assert s["flags"] == ref["flags"], (link, seed)
            assert s["metrics"] == ref["metrics"], (link, seed)
            assert s["counts"] == ref["counts"], (link, seed)


@CHECKS
def test_same_seed_same_run_twice(replay, tmp_path):
    """A replay is deterministic for its seed: a second run of a lossy scenario gives identical samples, metrics and
    loss totals. Over serial (a pty has back-pressure): over UDP at --speed max the kernel occasionally drops a few
    extra datagrams (see docs/replay.md, known issues). LINK_DEGRADED's raise time is not compared: the station
    samples the source's link counters when it decodes, so it depends on how the reads were chunked (known issues)."""
    first = replay("link_loss", "serial", 1).summary
    again = replay_scenario(load_scenario("link_loss"), tmp_path / "again", link="serial", seed=1,
                            write_report=False).summary
    assert again["replay"]["link_conditions"] == first["replay"]["link_conditions"]
    assert again["link"]["lost_packets"] == first["link"]["lost_packets"]
    assert again["metrics"] == first["metrics"] and again["counts"] == first["counts"]
    others = [[f for f in x["flags"] if f["name"] != "LINK_DEGRADED"] for x in (first, again)]
    assert others[0] == others[1]
    for x in (first, again):
        assert [f["raised_s"] < 10.0 for f in x["flags"] if f["name"] == "LINK_DEGRADED"] == [True]


# ---------------------------------------------------------------------------------------------- vs the recorded file
def _flag_times(summary) -> list:
    return [(f["name"], f["raised_s"], f["cleared_s"]) for f in summary["flags"]]


@pytest.fixture(scope="module")
def analysed(replay, tmp_path_factory):
    """``analysed(name, link)`` → (exit code, summary) of ``gse analyze`` on the seed-1 replay's run.mcap, run once
    per module (two tests read the one of link_corruption over UDP)."""
    done = {}

    def get(name: str, link: str):
        if (name, link) not in done:
            out = tmp_path_factory.mktemp(f"analyze-{name}-{link}") / "analyze"
            code = gse_main(["analyze", str(replay(name, link, 1).paths["mcap"]), "--out", str(out), "--no-report",
                             "--quiet"])
            done[name, link] = code, json.loads((out / "summary.json").read_text())
        return done[name, link]

    return get


@CHECKS
@pytest.mark.parametrize("name,link", [("gyro_stuck", "serial"), ("link_corruption", "udp"), ("link_loss", "serial"),
                                       ("onboard_bias_sign", "can"), ("acs_outage", "udp")])
def test_link_replay_equals_analysis_of_its_recording(replay, analysed, name, link):
    """``gse analyze`` on the replay's run.mcap gives the verdict, flags (name, raise and clear times), metrics and
    sample counts the live replay gave."""
    live = replay(name, link, 1).summary
    code, again = analysed(name, link)
    assert code == (0 if live["verdict"] == "pass" else 1)
    assert again["verdict"] == live["verdict"]
    assert _flag_times(again) == _flag_times(live)
    assert again["metrics"] == live["metrics"]
    assert again["counts"] == live["counts"]
    for k in ("lost_packets", "bytes_in", "frames_in", "bytes_skipped"):
        assert again["link"][k] == live["link"][k], k
    if name in CLEAN_LINK:  # the whole flag records, evidence included, and every link counter
        assert again["flags"] == live["flags"]
        assert again["link"] == live["link"]


@CHECKS
def test_reanalysis_counts_the_same_link_errors(replay, analysed):
    res = replay("link_corruption", "udp", 1)
    _code, again = analysed("link_corruption", "udp")
    assert again["link"] == res.summary["link"]
    assert again["flags"] == res.summary["flags"]


# ---------------------------------------------------------------------------------------------- ACS outage
def _sigma_att_deg(cov) -> float:
    """Largest attitude σ (deg) from a 21-number upper triangle (row-major 6×6): diagonal at 0, 6, 11."""
    return math.degrees(math.sqrt(max(cov[0], cov[6], cov[11])))


@CHECKS
def test_acs_outage_covariance_grows_without_false_alarm(replay):
    scn = load_scenario("acs_outage")
    (a, b), = scn.acs.outages
    res = replay("acs_outage", "udp", 1)
    s = res.summary
    assert s["verdict"] == "pass"
    assert not {f["name"] for f in s["flags"]} & set(DEFAULT_FAIL_ON)
    stale = [f for f in s["flags"] if f["name"] == "STALE_DATA"]
    assert stale and all(f["evidence"]["stale"] == ["acs"] for f in stale)
    assert a < stale[0]["raised_s"] <= a + 4.0 and stale[0]["cleared_s"] == pytest.approx(b)
    ref, onb = {}, {}
    for topic, _t, d in read_messages(res.paths["mcap"], topics=["/reference/estimate", "/payload/estimate"]):
        (ref if topic == "/reference/estimate" else onb)[d["time_us"]] = _sigma_att_deg(d["cov"])
    before = ref[int((a - 0.1) * 1e6)]  # the last estimate before the first missing ACS attitude at a
    end = ref[int((b - 0.1) * 1e6)]  # just before the first ACS attitude after the outage
    after = ref[int((b + 5.0) * 1e6)]
    assert before < 2.0
    assert end > 5.0 * before  # 60 s of coasting on the gyros: σ grows several-fold
    assert after < 2.0  # and comes down again with the ACS back
    sigmas = [ref[t] for t in sorted(ref) if a * 1e6 <= t < b * 1e6]
    assert all(y >= x * 0.999 for x, y in zip(sigmas, sigmas[1:]))  # monotone while coasting
    for t in (int((a + 30.0) * 1e6), int((b - 0.1) * 1e6)):  # the payload's own P grows the same way
        assert 0.9 < onb[t] / ref[t] < 1.1
