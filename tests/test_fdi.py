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
