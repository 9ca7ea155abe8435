"""Gyro fault detection and isolation (docs/monitor.md, docs/design.md §6a): the CUSUM against its theory and a
numpy oracle, small steps detected and isolated, a fault never learned as parity offset, saturated gyros left out
of the reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from decoders.samples import AcsAttitude, GyroSample
from gse import rules
from gse.config import StationConfig
from gse.monitor import Monitor
from gse.monitor_config import MonitorConfig, cusum_threshold
from gse.reference import ReferenceFilter

from test_monitor import DT_US, gyro_stream, started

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
    # the default: ARL0 1e5 samples (a false alarm per 2.8 h of 10 Hz samples), h ≈ 7.05
    assert cusum_threshold(0.75, 1e5) == pytest.approx(7.05, abs=0.01)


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
    from gse.reference import three_gyro_noise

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
    from gse import kernel, quaternion as quat
    from gse.mekf import Mekf
    from gse.reference import three_gyro_noise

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
    k0 = 0 if ref._last_gyro_counter is None else ref._last_gyro_counter + 1
    a0 = 0 if ref._last_acs_counter is None else ref._last_acs_counter + 1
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
    _, b, P = ref.state()
    sig = math.sqrt(float(h @ P[3:, 3:] @ h))
    assert abs(float(h @ (b - b3))) < 4 * sig
    assert abs(1.5 * float(v @ b_s)) > 8 * sig  # without the correction it would be far outside
    # taken back (the flag cleared): the bias carried back to the 4-gyro one W⁺b_s from the last 20 s of readings
    _static_run(ref, 300, 42, b_s, monitor=m)
    ref.exclude_gyro(None)
    assert ref.rejoins and ref.rejoins[-1]["parity_fit_samples"] == 200
    _, b, P = ref.state()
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
                q, _, P = ref.state()
                e = 2.0 * q[:3] * (1.0 if q[3] >= 0 else -1.0)
                r.append(float(e @ h) ** 2 / float(h @ P[:3, :3] @ h))
            return orig(a)

        ref.on_acs = on_acs
        _static_run(ref, 2000, 80 + seed, b_s)
    assert 0.7 < float(np.mean(r)) < 1.4, np.mean(r)
