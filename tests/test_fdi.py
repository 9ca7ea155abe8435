"""Gyro fault detection and isolation (docs/monitor.md, docs/design.md §6a): the CUSUM against its theory and a
numpy oracle, small steps detected and isolated, a fault never learned as parity offset, saturated gyros left out
of the reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from decoders.samples import AcsAttitude, GyroSample
from gse.station import rules
from gse.station.config import StationConfig
from gse.station.monitor import Monitor
from gse.station.monitor_config import (GyroFaultConfig, MonitorConfig, burst_count, burst_rate, cusum_threshold,
                                        exceedance_probability)
from gse.station.reference import ReferenceFilter

from test_monitor import DT_US, US, gyro_stream, started

DEG = math.pi / 180.0


def _siegmund_arl(k: float, h: float) -> float:
    x = 2.0 * k * (h + 1.166)
    return (math.exp(x) - x - 1.0) / (2.0 * k * k)


def test_cusum_threshold_gives_the_in_control_run_length_it_promises():
    """Siegmund's approximation of a one-sided CUSUM's ARL, checked by simulating the recursion with resets: the
    measured two-sided ARL is within 15 % of the target (the approximation is good to a few %; the Monte Carlo
    standard error with ~1,000 alarms is 3 %)."""
    k, arl0 = 0.75, 200.0
    h = cusum_threshold(k, arl0)
    assert _siegmund_arl(k, h) == pytest.approx(2.0 * arl0, rel=1e-6)
    rng = np.random.default_rng(1)
    z = rng.standard_normal(200_000)
    gp = gn = 0.0
    alarms = 0
    for x in z.tolist():
        gp = max(0.0, gp + x - k)
        gn = max(0.0, gn - x - k)
        if gp > h or gn > h:
            alarms += 1
            gp = gn = 0.0
    assert len(z) / alarms == pytest.approx(arl0, rel=0.15)
    # ARL0 1e5 samples (a crossing per 2.8 h of 10 Hz samples): h ≈ 7.05; the default 1e7: h ≈ 10.12
    assert cusum_threshold(0.75, 1e5) == pytest.approx(7.05, abs=0.01)
    assert cusum_threshold(0.75, GyroFaultConfig().cusum_arl0) == pytest.approx(10.12, abs=0.01)


def test_the_flag_raises_falsely_less_often_than_the_cusum_crosses():
    """The real rule on healthy white gyro noise, at a small ARL₀ (300 samples, h = 3.18) so that false raises
    happen: each false raise needs bad evaluations held 0.5 s, which begins with a crossing of h (or rarer
    single-sample runs), so the flag raises at most n/ARL₀ times; it does raise (the CUSUM is live). Measured: 44
    raises where the CUSUM crosses about 1,000 times (the persistence absorbs most crossings; bench/gyro_false_alarm.py
    measures the default)."""
    cfg = MonitorConfig.from_dict({"gyro_fault": {"cusum_arl0": 300.0}})
    m = Monitor(cfg)
    rng = np.random.default_rng(5)
    n = 300_000
    raises = 0
    for i, (a, b, c, d) in enumerate((rng.standard_normal((n, 4)) * cfg.gyro_noise).tolist()):
        g, _ = rules.gyro_rule(m.state, m.flag_state, m.constants, m.gyro_window, i * DT_US, a, b, c, d, 0)
        raises += g == 1
    assert 0 < raises <= n / 300.0


def test_the_rule_runs_the_documented_cusum_on_the_normalised_parity():
    """The monitor's CUSUM state after every sample equals a numpy recursion of ``g± = min(2h, max(0, g± ± z − k))``
    on ``z = (v·s − offset)/σ`` (the oracle), from the offset's 100th sample on, including through a 3σ step."""
    m = started()
    samples, _ = gyro_stream(1500, seed=11, fault=(1000, 2, 3.0 * 3.0 * DEG))
    c = m.constants[0]
    k, h, sig = float(c["cusum_k"]), float(c["cusum_h"]), 1.0 / math.sqrt(float(c["parity_inv_var"]))
    v = c["parity_vector"]
    gp = gn = 0.0
    for s in samples:
        off = float(m.state[0]["offset"])  # the offset the rule subtracts is the one before the sample
        settled = int(m.state[0]["offset_n"]) >= rules.CUSUM_START_SAMPLES  # the CUSUM runs once it has settled
        m.on_gyro(s)
        z = (float(np.dot(v, s.rates)) - off) / sig
        if settled:
            gp = min(2 * h, max(0.0, gp + z - k))
            gn = min(2 * h, max(0.0, gn - z - k))
        assert (m.state[0]["cusum_pos"], m.state[0]["cusum_neg"]) == pytest.approx((gp, gn), abs=1e-9)


@pytest.mark.parametrize("seed", range(10))
def test_a_3_sigma_step_is_detected_within_10_s_and_the_gyro_named(seed):
    """A 3σ (9 °/s) step moves the parity by 1.5σ: the CUSUM's drift is 0.75 per sample, so it crosses h ≈ 7 in
    about (h + 1.166)/0.75 ≈ 11 samples; the flag raises 0.5 s later. At the raise the faulty gyro's hypothesis is
    χ²(3) and the others' are far above the 99.9 % point."""
    sigma = MonitorConfig().gyro_noise
    k0, gyro = 3000, seed % 4
    m = started()
    samples, _ = gyro_stream(3000 + 100, seed=100 + seed, fault=(k0, gyro, 3.0 * sigma))
    events = [e for s in samples for e in m.on_gyro(s)]
    raises = [e for e in events if e.kind == "raise" and e.flag == "GYRO_FAULT"]
    assert len(raises) == 1
    latency = raises[0].time_us - samples[k0].time_us
    assert 0 < latency <= 10_000_000
    assert raises[0].evidence["gyro"] == gyro


def test_a_fault_is_never_learned_as_parity_offset():
    """The offset tracker learns only while both CUSUMs are below h/2: across a 2σ step on one gyro (a 1σ parity
    shift, above k) held for 60 s, the offset moves by less than a tenth of the shift."""
    sigma = MonitorConfig().gyro_noise
    m = started()
    samples, _ = gyro_stream(3000 + 600, seed=21, fault=(3000, 1, 2.0 * sigma))
    for s in samples[:3000]:
        m.on_gyro(s)
    before = float(m.state[0]["offset"])
    for s in samples[3000:]:
        m.on_gyro(s)
    shift = 0.5 * 2.0 * sigma  # v₁ f = f/2
    assert abs(float(m.state[0]["offset"]) - before) < 0.1 * shift
    assert m.is_raised("GYRO_FAULT")


def test_no_false_flag_over_20000_healthy_samples_and_the_tests_fire_at_their_rates():
    """2,000 s of a healthy 40 rpm spin: no GYRO_FAULT; the single-sample test fires at about its 1e-4 point
    (at most 10 exceedances where 2 are expected: Poisson P(≥ 10 | 2) < 5e-5)."""
    m = started()
    samples, _ = gyro_stream(20_000, seed=31)
    events, over = [], 0
    for s in samples:
        events += m.on_gyro(s)
        over += float(m.state[0]["parity_chi2"]) > 15.14
    assert events == [] and over <= 10


def _reference():
    ref = ReferenceFilter(StationConfig().reference_settings())
    ref.on_acs(AcsAttitude(1, 0, 0, (0.0, 0.0, 0.0, 1.0), (1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-4), 0))
    return ref


def test_the_reference_leaves_a_saturated_gyro_out_and_holds_the_rate_when_two_are():
    ref = _reference()
    geo = ref.geometry
    omega = np.array([0.1, -0.2, 0.3])
    s = geo.W @ omega
    clipped = s.copy()
    clipped[2] = 0.5 * s[2]  # a clipped reading
    ref.on_gyro(GyroSample(1, 100_000, 1, tuple(clipped.tolist()), 0x04, 20.0))
    assert ref.held_rate == pytest.approx(omega, abs=1e-12)  # from gyros 0, 1, 3
    assert ref.saturated_samples == 1 and ref.unobservable_samples == 0
    ref.on_gyro(GyroSample(1, 200_000, 2, tuple((3 * s).tolist()), 0x05, 20.0))
    assert ref.held_rate == pytest.approx(omega, abs=1e-12)  # two unusable: the previous rate held
    assert ref.unobservable_samples == 1
    assert rules.SATURATED == 0x0F


# ------------------------------------------------------------------------------------------------ three gyros
def test_three_gyro_noise_is_the_sherman_morrison_inverse():
    """Without gyro i the rate noise is σ²(W₋ᵢᵀW₋ᵢ)⁻¹ = σ²(¾I + (9/4) hᵢhᵢᵀ): √3σ along hᵢ, 0.866σ across; the
    reference's Q is that (rate and bias walk), recovered from its 4-gyro body values."""
    from gse.station.reference import three_gyro_noise

    st = StationConfig().reference_settings()
    W = st.geometry.W
    ss = float(st.sigma_v[0]) ** 2 / 0.75  # per-sensor density from the 4-gyro body value σ²·¾
    sw = float(st.sigma_u[0]) ** 2 / 0.75
    for i, g in enumerate(three_gyro_noise(st)):
        m = 0.75 * np.eye(3) + 2.25 * np.outer(W[i], W[i])
        assert g[:3, :3] / ss == pytest.approx(m, abs=1e-12)
        assert g[3:, 3:] / sw == pytest.approx(m, abs=1e-12)
        assert float(W[i] @ m @ W[i]) == pytest.approx(3.0)
        assert not g[:3, 3:].any()


def test_kernel_and_numpy_mekf_agree_with_a_full_process_noise():
    """KernelMekf (step_full: the diagonal step on P + ½h·Q_off) and Mekf (the full trapezoid) with the 3-gyro Q,
    switched on and off mid-run, stay within 1e-12 (as tests/test_performance_paths.py for the diagonal Q)."""
    from gse.estimation import kernel
    from gse.estimation import quaternion as quat
    from gse.estimation.mekf import Mekf
    from gse.station.reference import three_gyro_noise

    rng = np.random.default_rng(5)
    st = StationConfig().reference_settings()
    gq = three_gyro_noise(st)
    q0 = quat.normalize(rng.standard_normal(4))
    P0 = np.diag([1e-3] * 3 + [1e-5] * 3)
    a = Mekf(q0, np.zeros(3), P0, st.sigma_v, st.sigma_u, nis_gate=16.27, max_step_s=0.15)
    b = kernel.KernelMekf(q0, np.zeros(3), P0, st.sigma_v, st.sigma_u, nis_gate=16.27, max_step_s=0.15)
    worst = 0.0
    for k in range(1500):
        if k % 300 == 0:
            g = None if (k // 300) % 2 == 0 else gq[(k // 600) % 4]
            a.set_process_noise(g)
            b.set_process_noise(g)
        u = rng.normal(0.0, 0.3, 3)
        dt = 0.1 if k % 97 else 0.55  # now and then a gap: sub-steps
        a.propagate(u, dt)
        b.propagate(u, dt)
        if k % 10 == 0:
            qm = quat.normalize(a.q[0] + rng.normal(0.0, 0.01, 4))
            R = np.eye(3) * 4e-4
            assert a.update(qm, R)[0] == pytest.approx(b.update(qm, R)[0], rel=1e-9)
        worst = max(worst, float(np.max(np.abs(a.q - b.q))), float(np.max(np.abs(a.b - b.b))),
                    float(np.max(np.abs(a.P - b.P)) / np.max(np.abs(a.P))))
    assert worst <= 1e-12, worst


def _static_run(ref, n, seed, b_s, fault=None, sigma=3.0 * DEG, monitor=None, walk=0.0):
    """Feed ``ref`` (and ``monitor``) ``n`` 10 Hz samples of a static body at the identity attitude with sensor
    biases ``b_s`` (4,; a random walk of ``walk`` rad/s/√s each) and noise σ, ``fault(t_s)`` (4,) added, ACS at
    1 Hz with R = (0.02 rad)² I. Returns the monitor's events."""
    rng = np.random.default_rng(seed)
    b_s = np.array(b_s, dtype=float)
    W = ref.geometry.W
    events = []
    R = (0.02 ** 2,)
    cov = (R[0], 0.0, 0.0, R[0], 0.0, R[0])
    t0 = 0 if ref.time_us is None else ref.time_us + DT_US
    k0 = 0 if ref.last_gyro_counter is None else ref.last_gyro_counter + 1
    a0 = 0 if ref.last_acs_counter is None else ref.last_acs_counter + 1
    for k in range(n):
        t = t0 + k * DT_US
        if k % 10 == 0:
            d = rng.normal(0.0, 0.02, 3)
            q = np.append(0.5 * d, 1.0)
            q /= np.linalg.norm(q)
            a = AcsAttitude(1, t, (a0 + k // 10) & 0xFFFF, tuple(q.tolist()), cov, 0)
            nis, acc, _ = ref.on_acs(a)
            if monitor is not None and nis is not None:
                events += monitor.on_reference_update(t, nis, acc)
        if walk:
            b_s += walk * math.sqrt(DT_US * 1e-6) * rng.standard_normal(4)
        s = b_s + sigma * rng.standard_normal(4)
        if fault is not None:
            s = s + fault(t * 1e-6)
        g = GyroSample(1, t, k0 + k, tuple(float(x) for x in s), 0, 20.0)
        ref.on_gyro(g)
        if monitor is not None:
            events += monitor.on_gyro(g)
    return events


def test_rewind_carries_the_bias_estimate_to_the_three_gyro_one():
    """Sensor biases with a large parity (v·b_s = 3 °/s): after 120 s on four gyros b̂ ≈ W⁺b_s; rewound without
    gyro 1 (3 s back), b̂ must be the 3-gyro body bias W₋₁⁻¹b_s,₋₁ = W⁺b_s − 1.5 (v·b_s) h₁ within 4σ of its P_bb
    along h₁, not 1.5 × 3 °/s off (over 8σ) as before the correction; taken back 30 s later, W⁺b_s again."""
    ref = _reference()
    m = Monitor(MonitorConfig(), reference=ref)
    W, v = ref.geometry.W, ref.geometry.parity
    b_s = np.array([1.5, 2.0, 1.0, 1.5]) * DEG  # v·b_s = 3 °/s
    _static_run(ref, 1200, 41, b_s, monitor=m)
    t = ref.time_us
    done = ref.rewind_without(1, t - 3_000_000, m.gyro_window, int(m.state[0]["gyro_n"]))
    assert done is not None and done["parity_fit_samples"] == 200
    assert done["parity_at_start_dps"] == pytest.approx(float(v @ b_s) / DEG, abs=4 * done["parity_sigma_dps"])
    b3 = np.linalg.solve(W[[0, 2, 3]], b_s[[0, 2, 3]])
    h = W[1]
    _, b, P = ref.estimate()
    sig = math.sqrt(float(h @ P[3:, 3:] @ h))
    assert abs(float(h @ (b - b3))) < 4 * sig
    assert abs(1.5 * float(v @ b_s)) > 8 * sig  # without the correction it would be far outside
    # taken back (the flag cleared): the bias carried back to the 4-gyro one W⁺b_s from the last 20 s of readings
    _static_run(ref, 300, 42, b_s, monitor=m)
    ref.exclude_gyro(None)
    assert ref.rejoins and ref.rejoins[-1]["parity_fit_samples"] == 200
    _, b, P = ref.estimate()
    assert abs(float(h @ (b - ref.geometry.pinv @ b_s))) < 4 * math.sqrt(float(h @ P[3:, 3:] @ h))


@pytest.mark.parametrize("gyro", range(4))
def test_a_ramp_is_isolated_from_the_reference_bias_estimate(gyro):
    """A 0.1 °/s/s ramp on one gyro from 40 s: at 95 s the readings' window cannot name it (the ramp is slow)
    but the reference's bias estimate has moved along column ``gyro`` of W⁺ by several σ of its no-fault
    covariance: the bias test names it, and the combination does."""
    ref = _reference()
    m = Monitor(MonitorConfig(), reference=ref)
    rng = np.random.default_rng(50 + gyro)
    b_s = rng.normal(0.0, 0.5 * DEG, 4)
    e = np.eye(4)[gyro]
    _static_run(ref, 950, 60 + gyro, b_s, fault=lambda t: e * max(0.0, t - 40.0) * 0.1 * DEG, monitor=m)
    bias = m.isolate_bias()
    assert bias["gyro"] == gyro, bias
    J = bias["isolation_bias_chi2"]
    assert J[gyro] <= 13.82 < min(J[j] for j in range(4) if j != gyro)
    out = m.isolate()
    assert out["gyro"] == gyro and "bias" in out["isolation_from"]


def test_with_no_fault_the_bias_change_is_chi2_and_names_nothing():
    """No fault, the sensor biases walking at the modelled 0.05 °/s/√s, 10 seeds of 300 s: ``db ᵀC⁻¹db`` is
    χ²(3) when C is the martingale increment's covariance (mean 3; the MEKF's is a little below it, C slightly
    conservative: 2.5 on the bench's nominal runs), never above its 1e-3 point here, and the bias test never names
    a gyro."""
    j0 = []
    for seed in range(10):
        ref = _reference()
        m = Monitor(MonitorConfig(), reference=ref)
        b_s = np.random.default_rng(seed).normal(0.0, 0.5 * DEG, 4)
        _static_run(ref, 3000, 70 + seed, b_s, monitor=m, walk=0.05 * DEG)
        out = m.isolate_bias()
        assert "gyro" not in out
        j0.append(out["bias_change_chi2"])
    assert 1.5 < float(np.mean(j0)) < 3.0 + 3 * math.sqrt(6.0 / 10)  # mean of 10 χ²(3): sd √(6/10)
    assert max(j0) < 16.27


def test_two_isolations_that_disagree_are_ambiguous(monkeypatch):
    """The combination names a gyro only when no test names another: readings gyro 1 and bias gyro 2 give
    "ambiguous"; one named and the other ambiguous gives that one, with ``isolation_from`` saying which."""
    m = Monitor(MonitorConfig(), reference=object())
    monkeypatch.setattr(m, "isolate_raw", lambda: {"gyro": 1, "isolation": "raw names 1"})
    monkeypatch.setattr(m, "isolate_bias", lambda: {"gyro": 2, "isolation": "bias names 2"})
    out = m.isolate()
    assert "gyro" not in out and out["isolation"].startswith("ambiguous")
    monkeypatch.setattr(m, "isolate_bias", lambda: {"isolation": "ambiguous: bias"})
    out = m.isolate()
    assert out["gyro"] == 1 and out["isolation_from"] == ["readings"]
    monkeypatch.setattr(m, "isolate_raw", lambda: {"isolation": "ambiguous: raw"})
    monkeypatch.setattr(m, "isolate_bias", lambda: {"gyro": 3, "isolation": "bias names 3"})
    out = m.isolate()
    assert out["gyro"] == 3 and out["isolation_from"] == ["bias"] and out["false_isolation_rate"] == 2e-3


def test_the_three_gyro_reference_is_consistent_along_the_left_out_axis():
    """Gyro 1 excluded on a static body, 8 seeds of 200 s: the attitude error along h₁ before each ACS update,
    squared over the reference's own variance there, averages 1 (χ²(1)) — with the 4-gyro Q it was about 3.4
    (σ 1.8× optimistic). Bounds: 800 correlated samples; [0.7, 1.4]."""
    W = StationConfig().reference_settings().geometry.W
    h = W[1]
    r = []
    for seed in range(8):
        ref = _reference()
        ref.exclude_gyro(1)
        rng = np.random.default_rng(seed)
        b_s = rng.normal(0.0, 0.5 * DEG, 4)
        orig = ref.on_acs

        def on_acs(a, ref=ref, orig=orig):
            if ref.time_us is not None and a.time_us > 60_000_000:
                ref.propagate_to(a.time_us)
                q, _, P = ref.estimate()
                e = 2.0 * q[:3] * (1.0 if q[3] >= 0 else -1.0)
                r.append(float(e @ h) ** 2 / float(h @ P[:3, :3] @ h))
            return orig(a)

        ref.on_acs = on_acs
        _static_run(ref, 2000, 80 + seed, b_s)
    assert 0.7 < float(np.mean(r)) < 1.4, np.mean(r)


# ---------------------------------------------------------------------------------------------------- k of n, clear
def _white(n, seed, sigma=3.0 * DEG, spikes=None, ramp=None):
    """Readings of a static body: turn-on biases, white noise σ per sample. ``spikes = (k0, gyro, size, p)``: from
    sample k0 each sample of that gyro gets ``size`` with probability p; ``ramp = (k0, gyro, rate per sample)``."""
    rng = np.random.default_rng(seed)
    b_s = rng.normal(0.0, 0.5 * DEG, 4)
    s = b_s + rng.normal(0.0, sigma, (n, 4))
    if spikes:
        k0, g, size, p = spikes
        s[k0:, g] += size * (rng.random(n - k0) < p)
    if ramp:
        k0, g, rate = ramp
        s[k0:, g] += rate * np.arange(n - k0)
    return [GyroSample(1, k * DT_US, k, tuple(float(x) for x in row), 0, 20.0) for k, row in enumerate(s)]


def test_k_of_n_is_the_smallest_count_within_the_flags_false_alarm_budget():
    """The defaults: a 3 s window (30 samples at 10 Hz), the single-sample test's p₀ = P(χ²(1) > 15.14) = 1e-4 and
    a budget of 1e-8 per sample for the flag: 2 of 30 would alarm at p₀·P(Bin(29, p₀) ≥ 1) = 2.9e-7 per sample,
    3 of 30 at 4.0e-10 (one per 80 years at 10 Hz): k = 3, and the monitor's constants say so."""
    p0 = exceedance_probability(15.14)
    assert p0 == pytest.approx(1e-4, rel=0.01)
    assert burst_rate(2, 30, p0) == pytest.approx(29 * p0 * p0, rel=0.01) and burst_rate(2, 30, p0) > 1e-8
    assert burst_rate(3, 30, p0) == pytest.approx(p0 * math.comb(29, 2) * p0 * p0, rel=0.01)
    assert burst_rate(3, 30, p0) < 1e-8
    assert burst_count(30, p0, 1e-8) == 3
    assert burst_count(10, p0, 1e-8) == 3 and burst_count(142, p0, 1e-8) == 3  # the same k for 1 s … 14 s
    c = Monitor(MonitorConfig()).constants[0]
    assert (int(c["burst_k"]), int(c["burst_n"]), int(c["clear_window"])) == (3, 30, 50)
    assert float(c["clear_mean_chi2"]) == pytest.approx(6.635, abs=1e-3)  # χ²(1) at 99 %


def test_k_of_n_false_alarm_rate_on_white_parity_noise_is_within_the_binomial_bound():
    """White parity noise with the single-sample test loosened to p₀ = 0.01 (threshold 6.635) so that the k-of-n
    rate can be measured: a budget of 1e-3 gives k = 3 of 30 (2 of 30: 2.5e-3; 3 of 30: p₀·P(Bin(29, p₀) ≥ 2) =
    3.5e-4 per sample). The CUSUM is set out of reach (ARL₀ 1e12) and six exceedances in a row (0.5 s
    persistence) have p₀⁶ = 1e-12: every raise is the k-of-n's. Over 200,000 samples (fixed seed) the raises lie
    within the binomial bound (a Poisson 3σ above it) and not far below it (the time spent raised, about 8 s a
    raise, is not at risk)."""
    cfg = MonitorConfig.from_dict({"gyro_fault": {"threshold": 6.635, "burst_false_alarm": 1e-3,
                                                  "cusum_arl0": 1e12, "stuck_samples": 0}})
    m = started(cfg)
    c = m.constants[0]
    p0 = exceedance_probability(6.635)
    assert int(c["burst_k"]) == 3 and int(c["burst_n"]) == 30
    n = 200_000
    samples = _white(n, seed=21)
    events = [e for s in samples for e in m.on_gyro(s)]
    raises = [e for e in events if e.kind == "raise"]
    assert all(e.flag == "GYRO_FAULT" for e in events)
    exceed = int(m.state[0]["exceed_n"])
    assert exceed == pytest.approx(p0 * n, rel=0.05)  # the test's own rate: 2,000 ± 45
    bound = burst_rate(3, 30, p0) * n  # 70
    assert 0.6 * bound < len(raises) <= bound + 3.0 * math.sqrt(bound), (len(raises), bound)
    for e in raises:  # each raise shows its k of n
        assert e.evidence["exceedances_in_window"] >= 3 and e.evidence["held_s"] >= 0.5 - 1e-9


def _kofn_latency(q, k=3, n=30, persist=5, runs=4000, length=600, seed=0):
    """The documented k-of-n alone on Bernoulli(q) exceedances: the first sample j with at least k exceedances
    among the last n whose earliest is ≥ ``persist`` samples old (in samples; None if none within ``length``)."""
    rng = np.random.default_rng(seed)
    out = []
    for x in rng.random((runs, length)) < q:
        idx = np.flatnonzero(x)
        lat = None
        for j in range(length):
            w = idx[(idx <= j) & (idx > j - n)]
            if len(w) >= k and j - w[0] >= persist:
                lat = j
                break
        out.append(lat)
    return out


def test_spikes_raise_within_the_k_of_n_latency():
    """+30 °/s (10σ) spikes on gyro 1: each moves z by 5σ and fails the single-sample test with P_d =
    Φ(5 − 3.891) = 0.866. At 3 per second (p = 0.3 a sample, gyro_spikes.toml) the exceedances come at q = 0.26 a
    sample: 3 within the 30-sample window by 3 s with probability 1 − P(Bin(30, q) ≤ 2) = 0.992; at 1 per
    second (bench/fdi.py, q = 0.087) the k-of-n alone (a Monte Carlo of the rule, 4,000 runs: median 3.0 s,
    90 % 7.9 s, 99.9 % 25.5 s) gives the latency distribution the monitor must meet (its CUSUM runs too; 40
    seeds of this stream measured: median 3.25 s, worst 12.3 s). 20 seeds each."""
    pd = stats.norm.cdf(5.0 - math.sqrt(15.14)) + stats.norm.cdf(-5.0 - math.sqrt(15.14))
    assert pd == pytest.approx(0.866, abs=1e-3)
    k0 = 1000
    for p, within_s, share in ((0.3, 3.0, 18), (0.1, None, None)):
        q = p * pd
        lat = []
        for seed in range(20):
            m = started()
            samples = _white(k0 + 300, seed=100 + seed, spikes=(k0, 1, 30.0 * DEG, p))
            ev = [e for s in samples for e in m.on_gyro(s)]
            r = [e for e in ev if e.kind == "raise"]
            assert r and r[0].flag == "GYRO_FAULT" and r[0].time_us >= samples[k0].time_us
            lat.append((r[0].time_us - samples[k0].time_us) / US)
        if within_s is not None:
            p3 = 1.0 - stats.binom.cdf(2, 30, q)
            assert p3 > 0.99
            assert sum(x <= within_s for x in lat) >= share, lat  # P(≤ 17 of 20 | 0.992) < 1e-3
        else:
            theory = [x for x in _kofn_latency(q) if x is not None]  # median 3.0 s, 99.9 % 25.5 s
            med, p999 = float(np.median(theory)) / 10.0, float(np.quantile(theory, 0.999)) / 10.0
            # at least half of the runs by the rule's median, up to the binomial spread of 20 (P(≤ 5) = 2 %)
            assert sum(x <= med for x in lat) >= 6, (lat, med)
            assert max(lat) <= p999, (lat, p999)


def test_the_flag_does_not_clear_while_a_slow_ramp_is_still_there():
    """A ramp of 0.1 °/s per s on gyro 1 (bench/fdi.py's ramp): raised by the CUSUM once the parity's shift nears
    k = 0.75σ, GYRO_FAULT must stay raised. Without the clear's mean test (its confidence set to 1 − 1e-12: the
    clear needs only the CUSUMs below h/2 for 5 s) some seeds clear while the shift is still about k (the CUSUM's
    drift μ − k ≤ 0 lets it fall); with it (99 %) the mean z of the 50 samples of the good run, √50·μ ≈ 5 for
    μ ≈ 0.7, fails n·mean² ≤ 6.63 with probability ≥ 0.99 at each try, and no seed clears. A fault that ends
    still clears within clear_s of the CUSUMs' return (tests/test_monitor.py). At the CUSUM's ARL₀ of 1e5 samples
    (h = 7.05, a user's choice for a faster CUSUM): at the default 1e7 (h = 10.12) the raise comes later in the
    ramp, its shift already past k, and the CUSUMs alone hold the flag on these seeds (the mean test is then the
    second guard)."""
    k0, n = 600, 600 + 1500
    arl0 = {"cusum_arl0": 1e5}
    tight = MonitorConfig.from_dict({"gyro_fault": arl0})
    loose = MonitorConfig.from_dict({"gyro_fault": {**arl0, "clear_confidence": 1.0 - 1e-12}})
    cleared_loose = 0
    for seed in range(12):
        samples = _white(n, seed=300 + seed, ramp=(k0, 1, 0.01 * DEG))
        m = started(tight)
        ev = [e for s in samples for e in m.on_gyro(s)]
        assert [e.kind for e in ev] == ["raise"], (seed, [(e.kind, e.time_us / US) for e in ev])
        m2 = started(loose)
        ev2 = [e for s in samples for e in m2.on_gyro(s)]
        cleared_loose += any(e.kind == "clear" for e in ev2)
    assert cleared_loose >= 1
