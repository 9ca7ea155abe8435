"""Onboard filter emulation (replay/onboard.py): float32 tracks the float64 reference, dtypes stay float32, every
injected fault changes the behaviour as specified from its start and not before, gyro exclusion, gating, resets,
and the constant steady-state (dlqe) gain mode. Fixed seeds, synthetic truth → gyro → ACS streams."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from decoders.samples import (
    EST_ACS_REJECTED,
    EST_DIVERGED,
    EST_GYRO_EXCLUDED,
    EST_INITIALISED,
    GYRO_FAULT,
    RESET_ATTITUDE,
    RESET_BIAS,
)
from gse.estimation import quaternion as Q
from gse.estimation.geometry import TETRA_Z
from gse.estimation.mekf import Mekf
from gse.estimation.steady_state import dlqe_steady_state, steady_gain_matrix
from replay import onboard as ob
from replay.onboard import FAULT_KINDS, OnboardFault, OnboardFilter

GYRO_HZ = 10.0
ACS_HZ = 1.0
ACS_OFFSET_US = 530_000  # ACS samples fall between gyro samples
ARW = 1e-4  # rad/√s per sensor
SIGMA_U = 1e-6  # rad/s^{3/2}
ACS_SIGMA = 0.02  # rad per axis
SPIN = 40 * 2 * math.pi / 60  # rad/s
BIAS_TRUE = np.array([1.0e-3, -2.0e-3, 0.5e-3])  # rad/s, body
W = TETRA_Z
PINV = np.linalg.solve(W.T @ W, W.T)
SIGMA_V = ARW * np.sqrt(np.diag(np.linalg.inv(W.T @ W)))  # body, rad/√s
BIAS0_SIGMA = 0.5 * math.pi / 180 * math.sqrt(0.75)  # rad/s


@dataclass
class Stream:
    """Time-ordered events ``(kind, time_us, payload)`` and the truth at every event time."""

    events: list
    q_true: dict  # time_us → truth quaternion


def make_stream(rate: float, duration_s: float = 100.0, seed: int = 1, stuck: tuple[int, int] | None = None,
                fault_bit: tuple[int, int] | None = None, bias: np.ndarray = BIAS_TRUE) -> Stream:
    """Constant body rate ``rate`` (rad/s) about a tilted axis, biased noisy 4-gyro samples at 10 Hz, noisy ACS
    quaternions (R = σ²I) at 1 Hz offset by 0.53 s. ``stuck = (gyro, from_sample)`` freezes one gyro;
    ``fault_bit = (gyro, from_sample)`` sets its GYRO_FAULT status bit."""
    rng = np.random.default_rng(seed)
    axis = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    omega = rate * axis
    q0 = Q.random_unit(rng)
    period_us = int(round(1e6 / GYRO_HZ))
    n_gyro = int(duration_s * GYRO_HZ) + 1
    events, qt = [], {}
    sigma_sample = ARW * math.sqrt(GYRO_HZ)
    frozen = None
    R6 = tuple((np.eye(3) * ACS_SIGMA**2)[np.triu_indices(3)])
    for k in range(n_gyro):
        t_us = k * period_us
        qt[t_us] = Q.normalize(Q.multiply(Q.rotation_quaternion(omega * t_us * 1e-6), q0))
        s = W @ (omega + bias) + rng.standard_normal(4) * sigma_sample
        status = 0
        if stuck is not None and k >= stuck[1]:
            frozen = s[stuck[0]] if frozen is None else frozen
            s[stuck[0]] = frozen
        if fault_bit is not None and k >= fault_bit[1]:
            status |= GYRO_FAULT << fault_bit[0]
        events.append(("gyro", t_us, (tuple(s), status)))
        ta = t_us + ACS_OFFSET_US
        if ta % 1_000_000 == ACS_OFFSET_US and ta <= duration_s * 1e6:
            qa = Q.normalize(Q.multiply(Q.rotation_quaternion(omega * ta * 1e-6), q0))
            qt[ta] = qa
            qm = Q.normalize(Q.multiply(Q.rotation_quaternion(rng.standard_normal(3) * ACS_SIGMA), qa))
            events.append(("acs", ta, (tuple(qm), R6)))
    events.sort(key=lambda e: (e[1], e[0] != "gyro"))
    return Stream(events, qt)


def make_filter(**kw) -> OnboardFilter:
    args = dict(W=W, gyro_rate_hz=GYRO_HZ, sigma_v=SIGMA_V, sigma_u=SIGMA_U, initial_bias_sigma=BIAS0_SIGMA)
    args.update(kw)
    return OnboardFilter(**args)


def run(f: OnboardFilter, stream: Stream, probe=None):
    """Feed the stream; ``probe(f, kind, time_us)`` after every event. Returns the list of probe results."""
    out = []
    for kind, t_us, data in stream.events:
        if kind == "gyro":
            f.on_gyro(t_us, *data)
        else:
            f.on_acs(t_us, *data)
        if probe is not None:
            out.append(probe(f, kind, t_us))
    return out


class RefDriver:
    """The ground rule with the float64 reference (gse.estimation.mekf.Mekf, batch 1): propagate to each input time with the
    held rate, hold u = W⁺ s, initialise at the first ACS attitude."""

    def __init__(self):
        self.m = None
        self.t = None
        self.u = np.zeros(3)

    def feed(self, kind, t_us, data):
        if kind == "gyro":
            if self.m is not None and t_us > self.t:
                self.m.propagate(self.u, (t_us - self.t) * 1e-6)
                self.t = t_us
            elif self.m is None:
                self.t = t_us
            self.u = PINV @ np.asarray(data[0])
            return
        qm, R6 = data
        R = np.eye(3) * ACS_SIGMA**2
        if self.m is None:
            P0 = np.zeros((6, 6))
            P0[:3, :3] = R
            P0[3:, 3:] = np.eye(3) * BIAS0_SIGMA**2
            self.m = Mekf(np.asarray(qm), np.zeros(3), P0, SIGMA_V, SIGMA_U, nis_gate=16.27,
                          max_step_s=1.5 / GYRO_HZ)
            self.t = t_us
            return
        if t_us > self.t:
            self.m.propagate(self.u, (t_us - self.t) * 1e-6)
            self.t = t_us
        self.m.update(np.asarray(qm), R)


def _att_err(q_a, q_b) -> float:
    return float(np.max(np.abs(Q.error_angle_vector(np.asarray(q_a, float), np.asarray(q_b, float)))))


# ---------------------------------------------------------------------- nominal: float32 vs float64 reference
@pytest.mark.parametrize("rate", [0.0, SPIN], ids=["static", "spin40rpm"])
def test_float32_tracks_float64_reference(rate):
    stream = make_stream(rate, 100.0, seed=3)
    f = make_filter()
    ref = RefDriver()
    att, bias, cov = [], [], []
    for kind, t_us, data in stream.events:
        ref.feed(kind, t_us, data)
        (f.on_gyro if kind == "gyro" else f.on_acs)(t_us, *data)
        if ref.m is None:
            continue
        assert f.q.dtype == f.b.dtype == f.P.dtype == np.float32
        att.append(_att_err(ref.m.q[0], f.q))
        bias.append(np.abs(ref.m.b[0] - f.b.astype(float)))
        cov.append(np.max(np.abs(ref.m.P[0] - f.P) / np.sqrt(np.outer(np.diag(ref.m.P[0]), np.diag(ref.m.P[0])))))
    sig = np.sqrt(np.diag(ref.m.P[0]))  # final (smallest) σ of the reference
    att_ratio = max(att) / sig[:3].min()
    bias_ratio = np.max(np.max(bias, axis=0) / sig[3:])
    print(f"rate={rate:.3f}: max |δθ| {max(att):.3g} rad = {att_ratio:.2g} σ, max |Δb|/σ_b {bias_ratio:.2g}, "
          f"max correlation-normalised ΔP {max(cov):.2g}")
    assert att_ratio < 0.05
    assert bias_ratio < 0.05
    assert max(cov) < 1e-3
    assert f.accepted == ref.m.updates[0] + 1 and f.rejected == ref.m.rejected[0] == 0
    # and it is a good filter against the truth
    t_end = stream.events[-1][1]
    assert _att_err(stream.q_true[t_end], f.q) < 4 * sig[:3].max()


def test_everything_stays_float32():
    stream = make_stream(SPIN, 5.0, seed=4)
    f = make_filter(faults=(OnboardFault("wrong_dt", 2.0, 1.5), OnboardFault("covariance_blowup", 3.0, 10.0)))
    run(f, stream)
    for name in ("q", "b", "P", "_u", "_pinv", "_qdiag", "W"):
        assert getattr(f, name).dtype == np.float32, name
    assert all(m.dtype == np.float32 for m in f._w3inv)
    assert isinstance(f.nis_gate, np.float32) and isinstance(f.initial_bias_sigma, np.float32)
    # the kernels themselves keep float32 (no silent promotion through a float64 constant)
    v = np.array([0.01, -0.02, 0.03], dtype=np.float32)
    q = ob._rotq(v)
    for out in (q, ob._rotq(v * np.float32(1e-6)), ob._qmul(q, q), ob._normalise(q), ob._attitude(q), ob._xi(q),
                ob._cross(v), ob._inv3(np.eye(3, dtype=np.float32) * np.float32(2.0)), ob._sym3(range(6))):
        assert out.dtype == np.float32
    g = make_filter(steady_gain=True)
    assert g.K_ss.dtype == g.P_ss.dtype == np.float32
    e = f.estimate(7, stream.events[-1][1])
    assert all(type(x) is float for x in e.q + e.bias + e.cov) and len(e.cov) == 21


def test_not_initialised_before_first_acs_and_estimate_fields():
    stream = make_stream(0.0, 3.0, seed=5)
    f = make_filter()
    first_acs = next(e[1] for e in stream.events if e[0] == "acs")
    ests = run(f, stream, lambda f, k, t: f.estimate(1, t))
    times = [e[1] for e in stream.events]
    assert all(e is None for e, t in zip(ests, times) if t < first_acs)
    e = ests[-1]
    assert e.status & EST_INITIALISED and e.gyros_in_use == 0xF and not e.status & EST_GYRO_EXCLUDED
    P = f.P.astype(float)
    iu = np.triu_indices(6)
    np.testing.assert_array_equal(np.array(e.cov), P[iu])
    assert e.system_id == 1 and e.time_us == times[-1]


def test_gap_is_bridged_in_sub_steps_like_the_reference():
    # a 1.05 s gap in the gyro stream under spin: both filters split it into sub-steps of ≤ 1.5 periods
    stream = make_stream(SPIN, 20.0, seed=6)
    drop = {t for k, t, _ in stream.events if k == "gyro" and 10_100_000 <= t <= 11_000_000}
    stream.events = [e for e in stream.events if not (e[0] == "gyro" and e[1] in drop)]
    f, ref = make_filter(), RefDriver()
    worst = 0.0
    for kind, t_us, data in stream.events:
        ref.feed(kind, t_us, data)
        (f.on_gyro if kind == "gyro" else f.on_acs)(t_us, *data)
        if ref.m is not None:
            worst = max(worst, _att_err(ref.m.q[0], f.q))
    assert worst < 1e-4
    assert f.rejected == 0


# ---------------------------------------------------------------------- gating and commands
def test_outlier_is_rejected_and_flagged():
    stream = make_stream(0.0, 30.0, seed=7)
    i = next(j for j, e in enumerate(stream.events) if e[0] == "acs" and e[1] > 20_000_000)
    kind, t, (qm, R6) = stream.events[i]
    stream.events[i] = (kind, t, (tuple(Q.multiply(Q.rotation_quaternion([0.3, 0, 0]), qm)), R6))
    f = make_filter()
    st = run(f, stream, lambda f, k, t: (k, t, f.estimate(1, t).status if f.q is not None else 0, f.rejected))
    after = [s for s in st if s[1] >= t]
    assert after[0][2] & EST_ACS_REJECTED and after[0][3] == 1
    assert f.rejected == 1 and f.nis is not None
    nxt = next(s for s in after[1:] if s[0] == "acs")
    assert not nxt[2] & EST_ACS_REJECTED  # cleared by the next accepted update


def test_reset_bias_and_attitude():
    stream = make_stream(0.0, 40.0, seed=8)
    f = make_filter()
    half = [e for e in stream.events if e[1] < 20_000_000]
    rest = [e for e in stream.events if e[1] >= 20_000_000]
    run(f, Stream(half, {}))
    assert np.all(np.abs(f.b - BIAS_TRUE) < 4 * np.sqrt(np.diag(f.P)[3:]))
    sig_before = np.sqrt(np.diag(f.P)[3:])
    f.reset(RESET_BIAS)
    assert np.all(f.b == 0) and np.allclose(np.diag(f.P)[3:], BIAS0_SIGMA**2) and np.all(f.P[:3, 3:] == 0)
    f.reset(RESET_ATTITUDE)
    assert f.resets == 2
    first_acs = next(e for e in rest if e[0] == "acs")
    run(f, Stream(rest[: rest.index(first_acs) + 1], {}))
    np.testing.assert_allclose(f.q, first_acs[2][0], atol=1e-6)  # re-initialised at the ACS attitude
    np.testing.assert_allclose(f.P[:3, :3], np.eye(3) * ACS_SIGMA**2, rtol=1e-6)
    run(f, Stream(rest[rest.index(first_acs) + 1:], {}))
    sig = np.sqrt(np.diag(f.P)[3:])
    assert np.all(np.abs(f.b - BIAS_TRUE) < 4 * sig) and np.all(sig < 1.2 * sig_before)  # re-converged


# ---------------------------------------------------------------------- faults
START_US = 30_000_000


def _twin(stream, faults, probe, **kw):
    """Run a nominal and a faulted filter side by side; returns the probe results [(time_us, nominal, faulted)]."""
    a, b = make_filter(**kw), make_filter(faults=faults, **kw)
    out = []
    for kind, t_us, data in stream.events:
        for f in (a, b):
            (f.on_gyro if kind == "gyro" else f.on_acs)(t_us, *data)
        out.append((t_us, probe(a), probe(b)))
    return out, a, b


def _state(f):
    return None if f.q is None else (f.q.copy(), f.b.copy(), f.P.copy())


def _identical_before_start(res):
    for t, x, y in res:
        if t >= START_US:
            break
        if x is None:
            assert y is None
            continue
        for u, v in zip(x, y):
            np.testing.assert_array_equal(u, v)


def test_fault_catalogue_and_validation():
    assert set(FAULT_KINDS) == {"bias_sign", "no_exclusion", "wrong_dt", "skip_acs", "covariance_blowup",
                                "bit_flip"}
    with pytest.raises(ValueError):
        OnboardFault("nope", 1.0)
    with pytest.raises(ValueError):
        OnboardFault("bit_flip", 1.0, 3, "x9")
    with pytest.raises(ValueError):
        OnboardFault("bit_flip", 1.0, 32, "q0")
    with pytest.raises(ValueError):
        OnboardFault("wrong_dt", 1.0, 0.0)


def test_bias_sign_diverges_from_reference():
    stream = make_stream(0.0, 90.0, seed=9)
    res, a, b = _twin(stream, (OnboardFault("bias_sign", START_US * 1e-6),), _state)
    _identical_before_start(res)
    sig_b = np.sqrt(np.diag(a.P)[3:])
    err_nom = np.abs(a.b - BIAS_TRUE) / sig_b
    err_fault = np.abs(b.b - BIAS_TRUE) / sig_b
    print("bias error / σ_b nominal", err_nom, "fault", err_fault)
    assert err_nom.max() < 4
    assert err_fault.max() > 20


def test_wrong_dt_attitude_error_grows_under_spin():
    stream = make_stream(SPIN, 60.0, seed=10)
    res, a, b = _twin(stream, (OnboardFault("wrong_dt", START_US * 1e-6, 1.5),), _state)
    _identical_before_start(res)
    err = [(t, _att_err(stream.q_true[t], y[0])) for t, x, y in res if y is not None]
    before = max(e for t, e in err if t < START_US and t > 10_000_000)
    after = [e for t, e in err if t >= START_US]
    print(f"wrong_dt: max error before {before:.3g} rad, after {max(after):.3g} rad")
    assert before < 0.02
    assert after[1] > 0.1  # a 1.5× step at 4.19 rad/s is 0.21 rad wrong per sample
    assert b.rejected > 10 and a.rejected == 0  # the gate then refuses the ACS corrections


def test_skip_acs_covariance_grows_while_accepted_counts_rise():
    stream = make_stream(0.0, 60.0, seed=11)
    res, a, b = _twin(stream, (OnboardFault("skip_acs", START_US * 1e-6),),
                      lambda f: None if f.q is None else (f.P.copy(), f.accepted, f.rejected))
    _identical_before_start([(t, x and (x[0],), y and (y[0],)) for t, x, y in res])
    acs_after = sum(1 for k, t, _ in stream.events if k == "acs" and t >= START_US)
    p_start = next(y[0] for t, x, y in res if t >= START_US)
    assert b.accepted == a.accepted and b.rejected == a.rejected == 0
    assert acs_after >= 29
    att_var = [y[0][0, 0] for t, x, y in res if t >= START_US]
    assert all(v2 >= v1 for v1, v2 in zip(att_var, att_var[1:]))  # never reduced by an update
    assert b.P[0, 0] > 5 * p_start[0, 0] and b.P[0, 0] > 10 * a.P[0, 0]


def test_covariance_blowup_jumps_by_the_factor_once():
    stream = make_stream(0.0, 40.0, seed=12)
    res, a, b = _twin(stream, (OnboardFault("covariance_blowup", START_US * 1e-6, 1e4),), lambda f: _state(f))
    _identical_before_start(res)
    t0, x0, y0 = next(r for r in res if r[0] >= START_US)
    np.testing.assert_allclose(y0[2], x0[2] * np.float32(1e4), rtol=1e-6)
    t1, x1, y1 = res[res.index((t0, x0, y0)) + 1]
    assert y1[2][0, 0] < 1.2e4 * x1[2][0, 0]  # applied once, not again at the next sample
    assert b.rejected == 0  # a large P only widens the gate


@pytest.mark.parametrize("target,bit", [("q0", 20), ("q3", 30), ("b1", 12), ("b2", 31)])
def test_bit_flip_changes_exactly_that_bit(target, bit):
    stream = make_stream(0.0, 35.0, seed=13)
    res, a, b = _twin(stream, (OnboardFault("bit_flip", START_US * 1e-6, bit, target),), _state)
    _identical_before_start(res)
    t0, x0, y0 = next(r for r in res if r[0] >= START_US)
    k = int(target[1])
    vec_n, vec_f = (x0[0], y0[0]) if target[0] == "q" else (x0[1], y0[1])
    diff = vec_n.view(np.uint32) ^ vec_f.view(np.uint32)
    expect = np.zeros_like(diff)
    expect[k] = np.uint32(1 << bit)
    np.testing.assert_array_equal(diff, expect)
    other_n, other_f = (x0[1], y0[1]) if target[0] == "q" else (x0[0], y0[0])
    np.testing.assert_array_equal(other_n, other_f)
    assert b._fired == {0}  # once only
    if (target, bit) == ("q3", 30):  # exponent bit: |q| overflows, NaN state, the payload's health check trips
        assert b.estimate(1, b.time_us).status & EST_DIVERGED
    else:
        assert not b.estimate(1, b.time_us).status & EST_DIVERGED


def test_stuck_gyro_is_excluded_after_stuck_after_samples():
    k0 = 150  # first frozen sample (t = 15 s)
    stream = make_stream(0.0, 40.0, seed=14, stuck=(2, k0))
    f = make_filter(stuck_after=10)
    masks = run(f, stream, lambda f, k, t: (k, t, f.gyros_in_use(t), f.estimate(1, t)))
    gyro = [(t, m, e) for k, t, m, e in masks if k == "gyro"]
    t_excl = next(t for t, m, e in gyro if m != 0xF)
    assert t_excl == (k0 + 10 - 1) * 100_000  # the 10th identical reading
    assert all(m == 0b1011 for t, m, e in gyro if t >= t_excl)
    assert all(e.status & EST_GYRO_EXCLUDED and e.gyros_in_use == 0b1011 for t, m, e in gyro if t >= t_excl)
    assert np.all(np.abs(f.b - BIAS_TRUE) < 4 * np.sqrt(np.diag(f.P)[3:]))  # still a good filter on three gyros


def test_stuck_check_can_be_disabled_for_noise_free_streams():
    f = make_filter(stuck_after=0)
    for k in range(50):
        f.on_gyro(k * 100_000, (0.1, 0.2, 0.3, 0.4), 0)
    assert f.gyros_in_use() == 0xF and f.excluded_gyro is None
    g = make_filter()
    for k in range(50):
        g.on_gyro(k * 100_000, (0.1, 0.2, 0.3, 0.4), 0)
    assert g.excluded_gyro == 0 and g._status & EST_DIVERGED  # all four "stuck": no 3-gyro solution left


def test_no_exclusion_keeps_the_stuck_gyro():
    k0 = 150
    stream = make_stream(0.0, 60.0, seed=14, stuck=(2, k0))
    res, a, b = _twin(stream, (OnboardFault("no_exclusion", 0.0),),
                      lambda f: (f.gyros_in_use(), None if f.q is None else f.estimate(1, f.time_us).status))
    assert a.gyros_in_use() == 0b1011
    assert all(y[0] == 0xF and (y[1] is None or not y[1] & EST_GYRO_EXCLUDED) for t, x, y in res)
    # a gyro frozen while the bias moves its reading: the unexcluded filter is biased on that sense axis
    h = W[2]
    stuck_err = abs(h @ (b.b - BIAS_TRUE))
    nominal_err = abs(h @ (a.b - BIAS_TRUE))
    print("no_exclusion: bias error along the stuck axis", stuck_err, "nominal", nominal_err)
    assert stuck_err > 3 * nominal_err  # the frozen reading's noise sample is now a permanent rate error


def test_gyro_fault_status_bit_excludes_and_no_exclusion_overrides():
    stream = make_stream(SPIN, 20.0, seed=15, fault_bit=(0, 50))
    f = make_filter()
    run(f, stream)
    assert f.gyros_in_use() == 0b1110 and f.estimate(1, f.time_us).status & EST_GYRO_EXCLUDED
    g = make_filter(faults=(OnboardFault("no_exclusion", 0.0),))
    run(g, stream)
    assert g.gyros_in_use() == 0xF
    # three-gyro solution under spin is as good as four-gyro (noise-limited)
    t_end = stream.events[-1][1]
    assert _att_err(stream.q_true[t_end], f.q) < 0.01


# ---------------------------------------------------------------------- steady-state gain
def test_steady_gain_is_the_dlqe_gain_and_steady_covariance():
    f = make_filter(steady_gain=True, acs_sigma=ACS_SIGMA)
    for i in range(3):
        Ki = steady_gain_matrix(ACS_SIGMA, SIGMA_V[i], SIGMA_U, 1.0 / ACS_HZ)
        assert f.K_ss[i, i] == np.float32(Ki[0, 0]) and f.K_ss[3 + i, i] == np.float32(Ki[3, 0])
        ss = dlqe_steady_state(ACS_SIGMA, SIGMA_V[i], SIGMA_U, 1.0 / ACS_HZ)
        np.testing.assert_allclose(f.P_ss[i, i], ss.attitude_var_post, rtol=1e-6)
        np.testing.assert_allclose(f.P_ss[3 + i, 3 + i], ss.bias_var_post, rtol=1e-6)
        np.testing.assert_allclose(f._Ppre_ss[i, i], ss.attitude_var_pre, rtol=1e-6)
    assert np.count_nonzero(f.K_ss) == 6 and f.P_ss[0, 3] < 0  # attitude/bias cross term kept
    assert f.K_ss[3, 0] < 0  # θ̇ = −Δb: an attitude innovation lowers the bias estimate


def _final_errors(f, stream, bias):
    sig = np.sqrt(np.diag(f.covariance))
    t_end = stream.events[-1][1]
    att = np.abs(Q.error_angle_vector(stream.q_true[t_end], f.q.astype(float))) / sig[:3]
    return att, np.abs(f.b - bias) / sig[3:]


def test_constant_gain_from_the_first_update_keeps_constant_covariance_and_converges():
    # steady_acquisition_s=0: K_ss from the first update. It starts ~10 σ_ss off (one ACS attitude of σ 0.02 rad)
    # and converges with the slow static-design loop (time constant ~3 min), rejecting a few early updates.
    bias = np.array([2e-4, -1e-4, 1.5e-4])  # rad/s: a calibrated unit, residual bias only
    stream = make_stream(0.0, 500.0, seed=19, bias=bias)
    f = make_filter(steady_gain=True, steady_acquisition_s=0.0)
    st = run(f, stream, lambda f, k, t: None if f.q is None else (
        t, f.estimate(1, t).cov, np.abs(Q.error_angle_vector(stream.q_true[t], f.q.astype(float))).max()))
    st = [x for x in st if x is not None]
    assert f.gain_constant and all(c == st[0][1] for t, c, e in st)
    np.testing.assert_array_equal(np.array(st[0][1]), f.P_ss[np.triu_indices(6)])
    first = max(e for t, c, e in st if t < 100e6)
    last = max(e for t, c, e in st if t > 400e6)
    att, b = _final_errors(f, stream, bias)
    print(f"constant gain from start: max error first 100 s {first:.3g} rad, last 100 s {last:.3g} rad; final "
          f"attitude err/σ {att}, bias err/σ {b}, rejected {f.rejected}/{f.accepted + f.rejected}")
    assert last < 0.5 * first
    assert np.all(att < 4) and np.all(b < 4)
    assert f.rejected < 0.05 * (f.accepted + f.rejected)


def test_steady_gain_acquires_then_switches_to_the_constant_gain():
    stream = make_stream(0.0, 400.0, seed=17)
    f = make_filter(steady_gain=True)
    st = run(f, stream, lambda f, k, t: (t, f.gain_constant, f.estimate(1, t)))
    t_switch = next(t for t, c, e in st if c)
    print(f"steady gain: switched to the constant gain at {t_switch * 1e-6:.1f} s")
    assert 150e6 < t_switch < 350e6
    covs = [e.cov for t, c, e in st if c]
    assert all(c == covs[0] for c in covs)
    att, b = _final_errors(f, stream, BIAS_TRUE)
    print("steady gain after acquisition: attitude err/σ", att, "bias err/σ", b)
    assert np.all(att < 4) and np.all(b < 4) and f.rejected == 0
    # a bias reset returns to acquisition with the initial bias σ
    f.reset(RESET_BIAS)
    assert not f.gain_constant and np.allclose(np.diag(f.covariance)[3:], BIAS0_SIGMA**2)
