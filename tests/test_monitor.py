"""Divergence monitor: metrics, persistence and hysteresis, suspension across input gaps, parity, link, staleness,
verdict and configuration. Real outcomes with fixed seeds; thresholds from χ² theory (docs/design.md §6, §7)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import stats

from decoders.samples import EST_INITIALISED, GyroSample, OnboardEstimate, AcsAttitude
from decoders.stats import LinkStats
from gse.estimation import quaternion as Q
from gse.estimation.geometry import Geometry
from gse.station import rules
from gse.station.monitor import COMPARISON, Event, Monitor
from gse.station.monitor_config import (
    DEFAULT_FAIL_ON,
    FLAG_NAMES,
    MonitorConfig,
    chi2_quantile,
    load_monitor_config,
)

US = 1_000_000
DT_US = 100_000  # 10 Hz estimates and gyro samples
DEG = math.pi / 180.0
SIG_ATT = 1.0 * DEG  # rad, per axis, each filter
SIG_BIAS = 0.05 * DEG  # rad/s, per axis, each filter
P_NOM = np.diag([SIG_ATT**2] * 3 + [SIG_BIAS**2] * 3)
METRIC_KEYS = {"time_us", "system_id", "diff_angle_deg", "att_d2", "bias_diff_dps", "bias_diff_norm_dps", "bias_d2",
               "sigma_ratio", "ref_nis", "parity_dps", "parity_chi2", "suspended", "flags"}


def tri(P) -> tuple[float, ...]:
    return tuple(float(P[i][j]) for i in range(6) for j in range(i, 6))


def estimate(t_us, q, b, P=P_NOM, system_id=1) -> OnboardEstimate:
    return OnboardEstimate(system_id, int(t_us), tuple(float(x) for x in q), tuple(float(x) for x in b), tri(P),
                           0b1111, EST_INITIALISED)


def started(config: MonitorConfig | None = None, t_us: int = 0) -> Monitor:
    """A monitor whose start-up settling is done (``settle_updates`` accepted reference updates)."""
    config = config or MonitorConfig()
    m = Monitor(config)
    events = []
    for k in range(config.settle_updates):
        events += m.on_reference_update(t_us + k, 3.0, True)
    assert [e.kind for e in events] == ["info"] * (config.settle_updates > 0)
    assert not m.suspended
    return m


Q_REF = Q.from_axis_angle(np.array([1.0, 2.0, 3.0]), 0.7)


def q_with_error(d, q_ref=Q_REF):
    """The onboard quaternion whose full-angle error vector against ``q_ref`` is exactly ``d`` (rad)."""
    half = np.asarray(d, dtype=float) / 2.0
    dq = np.concatenate([half, [math.sqrt(1.0 - half @ half)]])
    return Q.multiply(dq, q_ref)


def run_compare(m: Monitor, t0_us, t1_us, q_fn=None, b_fn=None, P_onb=P_NOM, P_ref=P_NOM):
    """Feed on_compare at 10 Hz over [t0, t1); q_fn/b_fn give the onboard error at time t (s). Returns all events and
    the last metrics."""
    events, met = [], None
    for t in range(t0_us, t1_us, DT_US):
        ts = t / US
        d = q_fn(ts) if q_fn else np.zeros(3)
        db = b_fn(ts) if b_fn else np.zeros(3)
        met, ev = m.on_compare(estimate(t, q_with_error(d), db, P_onb), Q_REF, np.zeros(3), P_ref)
        events += ev
    return events, met


def kinds(events, flag=None):
    return [(e.kind, e.flag, e.time_us) for e in events if flag is None or e.flag == flag]


# ------------------------------------------------------------------------------------------------ persistence
def test_persistence_counts_time_of_consecutive_evaluations_and_skips_suspended_ones():
    fl = rules.flag_states([(1.0, 2.0)])
    BAD, GOOD, NONE = rules.BAD, rules.GOOD, rules.NOT_EVALUATED

    def upd(t, bad):
        return rules.persist(fl, 0, t * DT_US, bad, 0.0)

    out = [upd(t, BAD) for t in range(11)]  # bad from 0.0 s to 1.0 s
    assert out == [0] * 10 + [1] and fl[0]["raised"]
    # good for 1.9 s: nothing; a bad evaluation restarts the good run
    assert [upd(t, GOOD) for t in range(11, 31)] == [0] * 20
    assert upd(31, BAD) == 0 and fl[0]["raised"]
    # suspended evaluations count neither way: 1 s good, 5 s suspended, 1 s good → clears at 2 s credited
    assert [upd(t, GOOD) for t in range(32, 43)] == [0] * 11
    assert all(upd(t, NONE) == 0 for t in range(43, 93))
    out = [upd(t, GOOD) for t in range(93, 104)]
    assert out == [0] * 10 + [-1] and not fl[0]["raised"]


# ------------------------------------------------------------------------------------------------ comparison
def test_equal_estimates_raise_nothing_and_metrics_have_the_documented_keys():
    m = started()
    events, met = run_compare(m, 0, 60 * US)
    assert events == []
    assert set(met) == METRIC_KEYS
    assert met["diff_angle_deg"] == pytest.approx(0.0, abs=1e-6)
    assert met["att_d2"] == pytest.approx(0.0, abs=1e-9) and met["bias_d2"] == 0.0
    assert met["sigma_ratio"] == [1.0] * 6 and met["flags"] == [] and met["suspended"] is False
    assert met["ref_nis"] == 3.0 and met["parity_dps"] is None
    json.dumps(met, allow_nan=False)
    assert m.verdict() == "pass" and m.flags == [] and m.raised == set()


def test_metrics_match_the_quaternion_library():
    rng = np.random.default_rng(7)
    m = started()
    for _ in range(50):
        q_ref = Q.random_unit(rng)
        q_onb = Q.multiply(Q.rotation_quaternion(rng.normal(0, 0.3, 3)), q_ref)
        if rng.random() < 0.5:
            q_onb = -q_onb  # same attitude, other sign
        b_ref, b_onb = rng.normal(0, 0.01, 3), rng.normal(0, 0.01, 3)
        A = rng.normal(size=(6, 6))
        P_onb, P_ref = A @ A.T * 1e-4 + np.eye(6) * 1e-6, np.diag(rng.uniform(1e-5, 1e-3, 6))
        met, _ = m.on_compare(estimate(0, q_onb, b_onb, P_onb), q_ref, b_ref, P_ref)
        d = Q.error_angle_vector(q_onb, q_ref)
        S = P_onb + P_ref
        assert met["diff_angle_deg"] == pytest.approx(np.degrees(Q.angle_between(q_onb, q_ref)), rel=1e-9, abs=1e-9)
        assert met["att_d2"] == pytest.approx(d @ np.linalg.solve(S[:3, :3], d), rel=1e-8)
        db = b_onb - b_ref
        assert met["bias_d2"] == pytest.approx(db @ np.linalg.solve(S[3:, 3:], db), rel=1e-8)
        assert met["bias_diff_dps"] == pytest.approx(np.degrees(db).tolist(), rel=1e-12)
        assert met["sigma_ratio"] == pytest.approx(np.sqrt(np.diag(P_onb) / np.diag(P_ref)).tolist(), rel=1e-12)


def test_bias_error_raises_after_persistence_and_clears_after_hysteresis_exactly():
    cfg = MonitorConfig()
    m = started(cfg)
    step = 10.0 * math.sqrt(2.0) * SIG_BIAS  # 10 σ of the difference (two filters of σ each): D² = 100
    b_fn = lambda t: np.array([step, 0.0, 0.0]) if 10.0 <= t < 20.0 else np.zeros(3)
    events, _ = run_compare(m, 0, 40 * US, b_fn=b_fn)
    assert kinds(events) == [("raise", "BIAS_DIVERGENCE", 13 * US), ("clear", "BIAS_DIVERGENCE", 25 * US)]
    raise_ev, clear_ev = events
    assert raise_ev.evidence["bias_d2"] == pytest.approx(100.0)
    assert raise_ev.evidence["threshold"] == 14.16
    assert raise_ev.evidence["held_s"] == pytest.approx(cfg.bias_divergence.persistence_s)
    assert raise_ev.evidence["since_s"] == pytest.approx(10.0)
    assert clear_ev.evidence["held_s"] == pytest.approx(cfg.bias_divergence.clear_s)
    assert clear_ev.evidence["raised_s"] == pytest.approx(13.0)
    (rec,) = m.flags
    assert (rec.name, rec.raised_s, rec.cleared_s) == ("BIAS_DIVERGENCE", 13.0, 25.0)
    assert m.verdict() == "fail"
    json.dumps([e.as_dict() for e in events], allow_nan=False)
    d = raise_ev.as_dict()
    assert d["time_s"] == 13.0 and d["name"] == d["flag"] == "BIAS_DIVERGENCE" and d["level"] == "WARNING"


def test_attitude_error_raises_attitude_divergence():
    m = started()
    err = np.array([0.0, 0.0, 10.0 * math.sqrt(2.0) * SIG_ATT])  # 10σ about z: D² = 100, 14.1°
    events, met = run_compare(m, 0, 20 * US, q_fn=lambda t: err if t >= 5.0 else np.zeros(3))
    assert kinds(events) == [("raise", "ATTITUDE_DIVERGENCE", 8 * US)]
    assert met["att_d2"] == pytest.approx(100.0, rel=1e-9)
    assert met["diff_angle_deg"] == pytest.approx(math.degrees(2.0 * math.asin(np.linalg.norm(err) / 2.0)), rel=1e-9)
    assert met["flags"] == ["ATTITUDE_DIVERGENCE"]
    assert m.finish(20 * US)[0].kind == "info"
    assert m.flags[0].cleared_s is None and m.verdict() == "fail"


def test_d2_is_chi2_3_when_the_difference_is_drawn_from_the_summed_covariance():
    rng = np.random.default_rng(42)
    m = started()
    n = 4000
    A = rng.normal(size=(6, 6))
    P_onb = A @ A.T * 2e-5 + np.eye(6) * 1e-6
    B = rng.normal(size=(6, 6))
    P_ref = B @ B.T * 2e-5 + np.eye(6) * 1e-6
    L = np.linalg.cholesky(P_onb + P_ref)
    att, bias = [], []
    for k in range(n):
        x = L @ rng.standard_normal(6)
        met, _ = m.on_compare(estimate(k * DT_US, q_with_error(x[:3]), x[3:], P_onb), Q_REF, np.zeros(3), P_ref)
        att.append(met["att_d2"])
        bias.append(met["bias_d2"])
    # n·mean is χ²(3n): two-sided 99.9 % bounds
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], 3 * n) / n
    for d2 in (att, bias):
        assert lo < np.mean(d2) < hi
        assert stats.kstest(d2, stats.chi2(3).cdf).pvalue > 1e-3


def test_sigma_ratio_mismatch_raises_covariance_mismatch():
    m = started()
    P_bad = P_NOM.copy()
    P_bad[4, 4] *= 9.0  # bias y: onboard σ 3× the reference's
    events, met = run_compare(m, 0, 10 * US, P_onb=P_bad)
    assert kinds(events) == [("raise", "COVARIANCE_MISMATCH", 5 * US)]
    assert events[0].evidence["axes_outside"] == ["bias_y"]
    assert met["sigma_ratio"][4] == pytest.approx(3.0)
    # within the bounds [0.5, 2]: nothing
    m = started()
    P_ok = P_NOM.copy()
    P_ok[0, 0] *= 1.9**2
    P_ok[5, 5] *= 0.55**2
    assert run_compare(m, 0, 30 * US, P_onb=P_ok)[0] == []


def test_violation_shorter_than_persistence_raises_nothing():
    m = started()
    big = np.array([0.0, 0.0, 20.0 * SIG_BIAS])
    # 2.9 s bad, 1 s good, 2.9 s bad: never 3 s in a row
    bad = lambda t: big if (5.0 <= t < 7.95) or (9.0 <= t < 11.95) else np.zeros(3)
    events, _ = run_compare(m, 0, 20 * US, b_fn=bad)
    assert events == [] and m.verdict() == "pass"


def test_no_raise_during_a_suspension_after_an_input_gap_and_info_events_say_why():
    cfg = MonitorConfig()
    m = started(cfg)
    big_b = lambda t: np.array([1.0 * DEG, 0, 0])  # D² ≈ 23.5 with P_bad
    big_q = lambda t: np.array([0.3, 0, 0])
    P_bad = P_NOM * 16.0  # σ ratio 4
    ev = m.on_input_gap(1 * US, "acs", 2)
    assert kinds(ev) == [("info", COMPARISON, 1 * US)]
    assert "suspended" in ev[0].message and "missed 2 acs" in ev[0].message
    assert ev[0].evidence["suspends"] == ["ATTITUDE_DIVERGENCE", "BIAS_DIVERGENCE", "COVARIANCE_MISMATCH"]
    events, met = run_compare(m, 1 * US, 30 * US, q_fn=big_q, b_fn=big_b, P_onb=P_bad)
    assert events == [] and met["suspended"] is True and met["att_d2"] > 14.16 and met["bias_d2"] > 14.16
    # a second gap while suspended restarts the settle count silently
    assert m.on_input_gap(30 * US, "gyro", 5) == []
    ev = m.on_reference_update(31 * US, 2.0, True) + m.on_reference_update(32 * US, 2.0, False)
    ev += m.on_reference_update(33 * US, 2.0, True)
    assert ev == [] and m.suspended  # the rejected update does not count
    ev = m.on_reference_update(34 * US, 2.0, True)
    assert kinds(ev) == [("info", COMPARISON, 34 * US)]
    assert "resumed after 3 reference updates" in ev[0].message
    assert ev[0].evidence["missing"] == {"gyro": 5, "acs": 2} and ev[0].evidence["gaps"] == 2
    assert ev[0].evidence["suspended_s"] == pytest.approx(33.0)
    # the comparison runs again: the same errors now raise after their persistence, counted from the resumption
    events, _ = run_compare(m, 34 * US, 45 * US, q_fn=big_q, b_fn=big_b, P_onb=P_bad)
    assert kinds(events) == [("raise", "ATTITUDE_DIVERGENCE", 37 * US), ("raise", "BIAS_DIVERGENCE", 37 * US),
                             ("raise", "COVARIANCE_MISMATCH", 39 * US)]
    assert m.summary()["suspensions"] == 1 and m.summary()["suspended_s"] == pytest.approx(33.0)


def test_a_bad_run_keeps_its_credit_across_a_suspension_but_not_the_suspended_time():
    m = started()
    big = lambda t: np.array([1.0 * DEG, 0, 0])
    events, _ = run_compare(m, 0, 2 * US + 1, b_fn=big)  # bad 0.0 … 2.0 s: 2 s held
    assert events == []
    m.on_input_gap(2 * US + 50_000, "gyro", 5)
    assert run_compare(m, 2 * US + DT_US, 10 * US, b_fn=big)[0] == []
    for k in range(3):
        m.on_reference_update(10 * US + k, 3.0, True)
    events, _ = run_compare(m, 10 * US, 12 * US, b_fn=big)  # 1 more second of bad → raise at 11.0 s
    assert kinds(events) == [("raise", "BIAS_DIVERGENCE", 11 * US)]


def test_start_up_settling_and_a_comparison_that_never_starts():
    m = Monitor(MonitorConfig())
    events, met = run_compare(m, 0, 10 * US, b_fn=lambda t: np.array([1.0, 0, 0]))
    assert events == [] and met["suspended"] is True
    (fin,) = m.finish(10 * US)
    assert fin.flag == COMPARISON and "never started" in fin.message
    # settle_at_start = false: compared from the first estimate
    m = Monitor(MonitorConfig(settle_at_start=False))
    assert not m.suspended


# ------------------------------------------------------------------------------------------------ parity
GEOM = Geometry.from_layout("tetra_z")
RES = math.radians(300.0 / 32768.0)  # 16-bit quantisation over ±300 °/s


def gyro_stream(n, seed, fault=None, stuck=None, sigma=3.0 * DEG):
    """Quantised readings of a 40 rpm spin with turn-on sensor biases and per-sample noise σ (rad/s).
    fault = (k0, gyro, size): bias step from sample k0; stuck = (k0, gyro): output frozen from sample k0."""
    rng = np.random.default_rng(seed)
    omega = np.array([0.02, -0.01, 40.0 * 2.0 * math.pi / 60.0])
    b_s = rng.normal(0.0, 0.5 * DEG, 4)
    s = GEOM.W @ omega + b_s + rng.normal(0.0, sigma, (n, 4))
    if fault:
        s[fault[0]:, fault[1]] += fault[2]
    if stuck:
        s[stuck[0]:, stuck[1]] = s[stuck[0], stuck[1]]
    s = np.round(s / RES) * RES
    pred = omega + GEOM.pinv @ b_s  # what an independent reference would predict the body rate (+bias) to be
    return [GyroSample(1, k * DT_US, k, tuple(float(x) for x in row), 0, 20.0) for k, row in enumerate(s)], pred


def test_healthy_parity_over_1e4_samples_raises_nothing_and_is_chi2_1():
    m = started()
    samples, _ = gyro_stream(10_000, seed=3)
    chi2, events = [], []
    for s in samples:
        events += m.on_gyro(s)
        chi2.append(float(m.state[0]["parity_chi2"]))
    assert events == []
    # after the offset has settled, e²/σ² is χ²(1): mean 1 within 4 standard errors (√(2/n))
    tail = np.array(chi2[1000:])
    assert abs(tail.mean() - 1.0) < 4.0 * math.sqrt(2.0 / tail.size)
    assert max(chi2) < 23.93
    met, _ = m.on_compare(estimate(samples[-1].time_us, Q_REF, np.zeros(3)), Q_REF, np.zeros(3), P_NOM)
    assert met["parity_chi2"] == pytest.approx(chi2[-1]) and met["parity_dps"] is not None


def test_20_sigma_bias_step_on_one_gyro_raises_within_half_a_second_and_is_isolated():
    sigma = MonitorConfig().gyro_noise
    k0 = 5000
    m = started()
    samples, _ = gyro_stream(6000, seed=4, fault=(k0, 1, 20.0 * sigma))
    events = [e for s in samples for e in m.on_gyro(s)]
    assert [e.kind for e in events] == ["raise"] and events[0].flag == "GYRO_FAULT"
    t_step = samples[k0].time_us
    # the single-sample test fails at the step (z ≈ 10, z² ≫ 15.14), then the 0.5 s persistence
    assert t_step + 500_000 <= events[0].time_us <= t_step + 500_000 + DT_US
    ev = events[0].evidence
    assert ev["gyro"] == 1 and ev["isolation"].startswith("the only gyro")
    # the change time is the step's sample; the faulty gyro's hypothesis is χ²(3)-small, the others' huge
    assert ev["change_s"] == pytest.approx(t_step * 1e-6) and ev["samples_after"] == 6
    J = ev["isolation_chi2"]
    assert J[1] <= 16.27 and min(J[i] for i in (0, 2, 3)) > 16.27
    assert ev["fault_estimate_dps"][1] == pytest.approx(math.degrees(20.0 * sigma), rel=0.2)
    assert ev["parity_chi2"] > 15.14 and ev["threshold"] == pytest.approx(15.14)
    assert m.verdict() == "fail"


def test_stuck_output_raises_with_the_gyro_index():
    k0 = 3000
    m = started()
    samples, _ = gyro_stream(4000, seed=5, stuck=(k0, 2))
    events = [e for s in samples for e in m.on_gyro(s)]
    assert [(e.kind, e.flag) for e in events] == [("raise", "GYRO_FAULT")]
    t0 = samples[k0].time_us
    # the run reaches 10 identical readings at sample k0 + 9, then the 0.5 s persistence
    assert events[0].time_us == t0 + 9 * DT_US + 500_000
    assert events[0].evidence["gyro"] == 2 and events[0].evidence["stuck_gyros"] == [2]
    assert events[0].evidence["isolation"] == "stuck output"


def test_parity_fault_clears_after_it_is_removed():
    sigma = MonitorConfig().gyro_noise
    m = started()
    samples, _ = gyro_stream(3000, seed=6, fault=(1000, 3, 20.0 * sigma))
    fixed = samples[:2000] + [GyroSample(1, s.time_us, s.counter,
                                         tuple(x - (20.0 * sigma if i == 3 else 0.0) for i, x in enumerate(s.rates)),
                                         0, 20.0) for s in samples[2000:]]
    events = [e for s in fixed for e in m.on_gyro(s)]
    assert [e.kind for e in events] == ["raise", "clear"]
    # the CUSUM, capped at 2h, falls below h about h/k ≈ 9 samples after the fault ends; then 5 s clear time
    late = events[1].time_us - (fixed[2000].time_us + 5 * US)
    assert 0 < late <= 25 * DT_US


# ------------------------------------------------------------------------------------------------ link, reference
def link_run(m, loss, seconds=30, rate=21, crc_every=0):
    """LinkStats totals at 1 Hz for ``rate`` packets a second of which the fraction ``loss`` is lost."""
    st = LinkStats()
    events = []
    sent = 0
    for t in range(1, seconds + 1):
        sent += rate
        lost = int(sent * loss)
        st.lost_packets = lost
        st.frames_in = sent - lost
        st.crc_failures = sent // crc_every if crc_every else 0
        events += m.on_link(t * US, st)
    return events


def test_link_degraded_at_10_percent_loss_not_at_0_1_percent():
    m = started()
    events = link_run(m, 0.10)
    assert [(e.kind, e.flag) for e in events] == [("raise", "LINK_DEGRADED")]
    assert events[0].evidence["loss_fraction"] == pytest.approx(0.10, abs=0.01)
    assert events[0].time_us == 2 * US  # first window with enough packets
    assert m.verdict() == "pass"  # not in fail_on by default
    assert link_run(started(), 0.001) == []
    # bad frames (CRC failures) alone: 1 in 20 = 5 %
    assert [e.flag for e in link_run(started(), 0.0, crc_every=20)] == ["LINK_DEGRADED"]


def test_reference_inconsistent_from_windowed_nis():
    rng = np.random.default_rng(11)
    m = started()
    # consistent: NIS ~ χ²(3) for 600 updates (1 Hz)
    events = [e for k in range(600) for e in m.on_reference_update(k * US, float(rng.chisquare(3)), True)]
    assert events == []
    # ACS noise twice what the filter assumes in σ: NIS ≈ 4·χ²(3) → raises after the 10 s persistence
    events = [e for k in range(600, 660) for e in m.on_reference_update(k * US, 4.0 * float(rng.chisquare(3)), True)]
    assert [(e.kind, e.flag) for e in events][:1] == [("raise", "REFERENCE_INCONSISTENT")]
    assert events[0].evidence["mean_nis"] > MonitorConfig().reference_inconsistent.threshold
    assert MonitorConfig().reference_inconsistent.threshold == pytest.approx(chi2_quantile(0.999, 30) / 10, abs=1e-3)


# ------------------------------------------------------------------------------------------------ staleness
def test_stale_data_when_the_gyro_stream_stops_while_estimates_continue():
    m = started()
    samples, _ = gyro_stream(300, seed=8)
    events = []
    for k in range(300):  # 30 s at 10 Hz
        t = k * DT_US
        if k < 100 or k >= 200:  # gyro stops from 10 s to 20 s
            events += m.on_gyro(samples[k])
        if k % 10 == 0:
            events += m.on_acs(AcsAttitude(1, t, t, tuple(Q_REF), (1e-4, 0, 0, 1e-4, 0, 1e-4), k))
        events += m.on_compare(estimate(t, Q_REF, np.zeros(3)), Q_REF, np.zeros(3), P_NOM)[1]
        events += m.on_time(t)
    stale = [e for e in events if e.flag == "STALE_DATA"]
    assert [e.kind for e in stale] == ["raise", "clear"]
    # last gyro sample at 9.9 s, limit max(3 × 0.1 s, 1 s) = 1 s: stale once the age exceeds 1 s
    assert stale[0].time_us == 11 * US and stale[0].evidence["stale"] == ["gyro"]
    assert stale[0].evidence["limit_s"]["gyro"] == 1.0 and stale[1].time_us == 20 * US
    assert [e for e in events if e.flag != "STALE_DATA"] == []


# ------------------------------------------------------------------------------------------------ verdict
def test_verdict_follows_fail_on():
    def with_link(cfg):
        m = started(cfg)
        link_run(m, 0.10)
        return m

    assert with_link(MonitorConfig()).verdict() == "pass"
    cfg = MonitorConfig.from_dict({"fail_on": ["LINK_DEGRADED"]})
    assert with_link(cfg).verdict() == "fail"
    m = started(MonitorConfig(fail_on=()))
    run_compare(m, 0, 10 * US, b_fn=lambda t: np.array([1.0 * DEG, 0, 0]))
    assert m.raised == {"BIAS_DIVERGENCE"} and m.verdict() == "pass"
    assert MonitorConfig().fail_on == DEFAULT_FAIL_ON == (
        "ATTITUDE_DIVERGENCE", "BIAS_DIVERGENCE", "COVARIANCE_MISMATCH", "GYRO_FAULT")


# ------------------------------------------------------------------------------------------------ config
def test_config_from_dict_is_strict_and_names_the_key_path():
    with pytest.raises(ValueError, match=r"^monitor\.bias_divergence\.treshold: unknown key"):
        MonitorConfig.from_dict({"bias_divergence": {"treshold": 3.0}})
    with pytest.raises(ValueError, match=r"^monitor\.gyro_noise: unknown key"):
        MonitorConfig.from_dict({"gyro_noise": 3.0})  # the unit must be in the name
    with pytest.raises(ValueError, match=r"^scenario\.monitor\.typo: unknown key"):
        MonitorConfig.from_dict({"typo": 1}, where="scenario.monitor")
    with pytest.raises(ValueError, match=r"monitor\.gyro_noise_rad_s: given twice"):
        MonitorConfig.from_dict({"gyro_noise_dps": 3.0, "gyro_noise_rad_s": 0.05})
    with pytest.raises(ValueError, match=r"monitor\.fail_on: unknown flag"):
        MonitorConfig.from_dict({"fail_on": ["BIAS"]})
    with pytest.raises(ValueError, match=r"monitor\.gyro_fault\.stuck_samples: expected an integer"):
        MonitorConfig.from_dict({"gyro_fault": {"stuck_samples": 2.5}})
    with pytest.raises(ValueError, match=r"monitor\.stale_data\.persistence_s: must be >= 0"):
        MonitorConfig.from_dict({"stale_data": {"persistence_s": -1}})
    with pytest.raises(ValueError, match=r"monitor\.link_degraded: expected a table"):
        MonitorConfig.from_dict({"link_degraded": 3})


def test_config_units_defaults_and_round_trip(tmp_path):
    c = MonitorConfig.from_dict({"gyro_noise_dps": 1.5, "attitude_divergence": {"min_diff_deg": 0.1},
                                 "reference_inconsistent": {"window": 20}, "settle_updates": 5})
    assert c.gyro_noise == pytest.approx(math.radians(1.5))
    assert c.attitude_divergence.min_diff == pytest.approx(math.radians(0.1))
    assert c.reference_inconsistent.threshold == pytest.approx(stats.chi2.ppf(0.999, 60) / 20)
    assert c.settle_updates == 5 and c.bias_divergence == MonitorConfig().bias_divergence
    d = c.as_dict()
    json.dumps(d, allow_nan=False)
    assert d["gyro_noise_rad_s"] == pytest.approx(math.radians(1.5))
    assert MonitorConfig.from_dict(d) == c
    assert set(FLAG_NAMES) == {n.upper() for n in d if isinstance(d[n], dict)}
    for name in FLAG_NAMES:
        assert MonitorConfig().flag(name).threshold > 0
    # theory behind the defaults
    assert MonitorConfig().attitude_divergence.threshold == pytest.approx(stats.chi2.ppf(0.9973, 3), abs=0.01)
    assert MonitorConfig().gyro_fault.threshold == pytest.approx(stats.chi2.isf(1e-4, 1), abs=0.01)
    # TOML
    p = tmp_path / "mon.toml"
    p.write_text('[other]\nx = 1\n[monitor]\nfail_on = ["GYRO_FAULT"]\n[monitor.bias_divergence]\npersistence_s = 2\n')
    c = load_monitor_config(p)
    assert c.fail_on == ("GYRO_FAULT",) and c.bias_divergence.persistence_s == 2.0
    p.write_text("[other]\nx = 1\n")
    with pytest.raises(ValueError, match="no \\[monitor\\] table"):
        load_monitor_config(p)
    p.write_text("[monitor]\nbias_divergence = { clear = 3 }\n")
    with pytest.raises(ValueError, match=r"monitor\.bias_divergence\.clear: unknown key"):
        load_monitor_config(p)


def test_configured_persistence_is_used():
    cfg = MonitorConfig.from_dict({"bias_divergence": {"persistence_s": 1.0, "clear_s": 0.5}})
    m = started(cfg)
    events, _ = run_compare(m, 0, 10 * US, b_fn=lambda t: np.array([1.0 * DEG, 0, 0]) if t < 5.0 else np.zeros(3))
    assert kinds(events) == [("raise", "BIAS_DIVERGENCE", 1 * US), ("clear", "BIAS_DIVERGENCE", 5 * US + 500_000)]
    assert isinstance(events[0], Event)


def test_negative_onboard_variance_is_a_covariance_mismatch_and_a_bad_reference_one_is_not_evaluated():
    m = started()
    P_neg = P_NOM.copy()
    P_neg[2, 2] = -1e-6
    events, met = run_compare(m, 0, 6 * US, P_onb=P_neg)
    assert kinds(events) == [("raise", "COVARIANCE_MISMATCH", 5 * US)] and met["sigma_ratio"][2] is None
    json.dumps([e.as_dict() for e in events], allow_nan=False)
    m = started()
    P_ref = P_NOM.copy()
    P_ref[3, 3] = 0.0
    assert run_compare(m, 0, 10 * US, P_onb=P_NOM * 25, P_ref=P_ref)[0] == []


def test_saturated_samples_are_not_parity_tested_and_settle_zero_never_suspends():
    sigma = MonitorConfig().gyro_noise
    m = started()
    samples, _ = gyro_stream(200, seed=9, fault=(50, 0, 30.0 * sigma))
    sat = [GyroSample(1, s.time_us, s.counter, s.rates, 0x01 if k >= 50 else 0, 20.0) for k, s in enumerate(samples)]
    events = [e for s in sat for e in m.on_gyro(s)]  # no GYRO_FAULT: only the saturation is reported, with the gyro
    assert [(e.kind, e.flag, e.time_us) for e in events] == [("raise", "GYRO_SATURATED", samples[50].time_us)]
    assert events[0].evidence["gyro"] == 0 and events[0].evidence["saturated_samples"] == [1, 0, 0, 0]
    assert m.state[0]["saturated"].tolist() == [150, 0, 0, 0]
    m = started(MonitorConfig(settle_updates=0))
    assert m.on_input_gap(0, "gyro", 3) == []
    events, met = run_compare(m, 0, 4 * US, b_fn=lambda t: np.array([1.0 * DEG, 0, 0]))
    assert met["suspended"] is False and kinds(events) == [("raise", "BIAS_DIVERGENCE", 3 * US)]


def test_link_not_evaluated_with_too_few_packets():
    m = started()
    assert link_run(m, 0.5, rate=1) == []  # 10 packets in 10 s < min_packets


def test_gaps_shorter_than_min_gap_do_not_suspend_and_are_counted():
    m = started(MonitorConfig.from_dict({"min_gap_gyro": 3, "min_gap_acs": 1}))
    assert m.on_input_gap(0, "gyro", 2) == [] and not m.suspended
    (ev,) = m.on_input_gap(DT_US, "gyro", 3)
    assert ev.kind == "info" and m.suspended
    assert m.on_input_gap(2 * DT_US, "acs", 1) == []  # already suspended: tallied silently
    s = m.summary()
    assert s["missing_inputs"] == {"acs": 1, "gyro": 5} and s["gaps_not_suspending"] == 1
    json.dumps(s, allow_nan=False)
