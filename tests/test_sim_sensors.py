"""Four-gyro sensor model (docs/design.md §5, §6) and the ACS model. Bounds come from the sampling distributions."""

import dataclasses

import numpy as np
import pytest
from scipy import stats

from decoders.samples import GYRO_SATURATED
from gse.estimation import quaternion as quat
from replay.acs import AcsModel
from replay.scenario import AcsConfig, GyroConfig, GyroFault
from replay.sensors import GyroArray

DEG = np.pi / 180
P = 1e-6  # two-sided false-failure probability of each statistical check


def _var_ok(x, var, axis=None):
    """The sample variance of x (mean removed, ddof 1) is consistent with ``var``: two-sided χ²(n−1) bounds at P."""
    x = np.asarray(x)
    n = x.size if axis is None else x.shape[axis]
    s2 = x.var(axis=axis, ddof=1)
    lo = stats.chi2.ppf(P / 2, n - 1) / (n - 1)
    hi = stats.chi2.ppf(1 - P / 2, n - 1) / (n - 1)
    return np.all((s2 / var > lo) & (s2 / var < hi)), s2 / var, (lo, hi)


def _quiet(**kw):
    """A unit with only what the test asks for."""
    base = dict(
        bias_sigma=0.0, bias_rw=0.0, noise=0.0, resolution=0.0, full_scale=100.0, scale_factor_sigma=0.0,
        misalignment_sigma=0.0,
    )
    base.update(kw)
    return GyroConfig(**base)


def _run(cfg, seed, batch, n, omega=np.zeros(3)):
    g = GyroArray(cfg, np.random.default_rng(seed), batch)
    s, st, bias = [], [], []
    for k in range(n):
        bias.append(g.sensor_bias())
        a, b = g.sample(k / cfg.rate_hz, omega)
        s.append(a)
        st.append(b)
    return g, np.array(s), np.array(st), np.array(bias)  # (n, B, 4)


def test_white_noise_std_includes_the_random_walk_term():
    # σ_u²dt/12 comparable to noise² so the term is visible: noise 0.01, σ_u 0.1, dt 0.1 → 1e-4 vs 8.3e-5
    cfg = _quiet(noise=0.01, bias_rw=0.1)
    g, s, _, bias = _run(cfg, 1, 200, 100, omega=np.array([0.1, -0.2, 0.3]))
    resid = s - g.ideal(np.array([0.1, -0.2, 0.3])) - bias
    want = cfg.noise**2 + cfg.bias_rw**2 * cfg.dt / 12
    ok, r, lim = _var_ok(resid.reshape(-1, 4), want, axis=0)
    assert ok, (r, lim)
    # without the term it would be rejected
    assert not _var_ok(resid.reshape(-1, 4), cfg.noise**2, axis=0)[0]


def test_bias_random_walk_increments():
    cfg = _quiet(bias_rw=0.05 * DEG, bias_sigma=0.5 * DEG)
    _, _, _, bias = _run(cfg, 2, 200, 101)
    inc = np.diff(bias, axis=0).reshape(-1, 4)
    ok, r, lim = _var_ok(inc, cfg.bias_rw**2 * cfg.dt, axis=0)
    assert ok, (r, lim)
    assert np.all(np.abs(inc.mean(axis=0)) < 5 * cfg.bias_rw * np.sqrt(cfg.dt / inc.shape[0]))
    # turn-on bias: N(0, bias_sigma²) per sensor
    ok, r, lim = _var_ok(bias[0].reshape(-1), cfg.bias_sigma**2)
    assert ok, (r, lim)


def test_body_rate_noise_is_0866_sigma_and_body_bias_is_w_pinv_bs():
    cfg = _quiet(noise=3.0 * DEG, bias_sigma=0.5 * DEG)
    g, s, _, bias = _run(cfg, 3, 100, 100)
    u = (s - bias) @ g.nominal.pinv.T
    ok, r, lim = _var_ok(u.reshape(-1, 3), (np.sqrt(0.75) * cfg.noise) ** 2, axis=0)
    assert ok, (r, lim)
    assert np.allclose(g.body_bias(), g.sensor_bias() @ g.nominal.pinv.T)
    assert np.allclose(g.nominal.rate_noise_factor(), np.sqrt(0.75))


def test_parity_residual_of_a_healthy_unit():
    cfg = GyroConfig(resolution=0.0)  # the seed unit: noise 3 °/s, bias 0.5 °/s, walk 0.05 °/s/√s
    omega = np.array([0.0, 0.0, 40 * 2 * np.pi / 60])  # v W ω = 0: the spin does not enter
    g, s, _, bias = _run(cfg, 4, 100, 100, omega)
    e = g.nominal.parity_residual(s) - g.nominal.parity_residual(bias)  # remove the v b_s offset
    sigma2 = cfg.noise**2 + cfg.bias_rw**2 * cfg.dt / 12
    n = e.size
    assert abs(e.mean()) < stats.norm.ppf(1 - P / 2) * np.sqrt(sigma2 / n)
    ok, r, lim = _var_ok(e.reshape(-1), sigma2)
    assert ok, (r, lim)


def test_same_seed_same_output():
    cfg = GyroConfig()
    _, s1, _, _ = _run(cfg, 5, 3, 20, np.array([0.1, 0.2, 0.3]))
    _, s2, _, _ = _run(cfg, 5, 3, 20, np.array([0.1, 0.2, 0.3]))
    assert np.array_equal(s1, s2)


def _faulted(fault, **kw):
    cfg = _quiet(noise=0.01, bias_sigma=0.01, **kw)
    omega = np.array([0.2, -0.1, 0.4])
    g, s0, _, bias = _run(cfg, 6, 4, 40, omega)
    gf, s1, _, _ = _run(dataclasses.replace(cfg, faults=(fault,)), 6, 4, 40, omega)
    t = np.arange(40) / cfg.rate_hz
    return t, s0, s1, s0 - g.ideal(omega) - bias


def test_bias_step_from_start_for_its_duration():
    f = GyroFault("bias_step", gyro=2, start_s=1.0, duration_s=1.5, magnitude=0.3)
    t, s0, s1, _ = _faulted(f)
    on = (t >= 1.0) & (t < 2.5)
    d = s1 - s0
    assert np.allclose(d[on][:, :, 2], 0.3) and np.allclose(d[~on], 0.0)
    assert np.allclose(d[:, :, [0, 1, 3]], 0.0)


def test_noise_burst_multiplies_the_noise():
    f = GyroFault("noise_burst", gyro=1, start_s=2.0, magnitude=5.0)  # to the end
    t, s0, s1, noise0 = _faulted(f)
    on = t >= 2.0
    # same draws: the faulted noise is exactly 5× the nominal (no random-walk term here)
    assert np.allclose((s1 - s0)[on][:, :, 1], 4.0 * noise0[on][:, :, 1])
    assert np.allclose((s1 - s0)[~on], 0.0) and np.allclose((s1 - s0)[:, :, [0, 2, 3]], 0.0)


def test_stuck_freezes_the_output_at_fault_start():
    f = GyroFault("stuck", gyro=3, start_s=1.0, duration_s=2.0)
    t, s0, s1, _ = _faulted(f)
    k0 = int(np.argmax(t >= 1.0))
    on = (t >= 1.0) & (t < 3.0)
    assert np.allclose(s1[on][:, :, 3], s0[k0][:, 3])  # frozen at its value when the fault began
    assert np.allclose(s1[~on], s0[~on]) and np.allclose(s1[:, :, :3], s0[:, :, :3])
    assert np.std(s0[on][:, :, 3], axis=0).min() > 0  # the healthy output would have moved


def test_ramp_grows_linearly_then_holds():
    f = GyroFault("ramp", gyro=1, start_s=1.0, duration_s=2.5, magnitude=0.4, ramp_s=2.0)
    t, s0, s1, _ = _faulted(f)
    d = (s1 - s0)[:, :, 1]
    want = np.where((t >= 1.0) & (t < 3.5), 0.4 * np.clip((t - 1.0) / 2.0, 0.0, 1.0), 0.0)
    assert np.allclose(d, want[:, None])  # 0 at the start, 0.4 from 3 s, held until the end at 3.5 s
    assert np.allclose((s1 - s0)[:, :, [0, 2, 3]], 0.0)


def test_scale_factor_fault_multiplies_the_sensed_rate_only():
    f = GyroFault("scale_factor", gyro=0, start_s=1.5, magnitude=0.25)
    cfg = _quiet(noise=0.01, bias_sigma=0.01)
    omega = np.array([0.2, -0.1, 0.4])
    g, s0, _, _ = _run(cfg, 6, 4, 40, omega)
    t = np.arange(40) / cfg.rate_hz
    _, s1, _, _ = _run(dataclasses.replace(cfg, faults=(f,)), 6, 4, 40, omega)
    on = t >= 1.5
    d = s1 - s0
    assert np.allclose(d[on][:, :, 0], 0.25 * g.ideal(omega)[:, 0])  # bias and noise untouched
    assert np.allclose(d[~on], 0.0) and np.allclose(d[:, :, 1:], 0.0)


def test_spikes_rate_sign_and_their_own_stream():
    cfg = _quiet(noise=0.01, bias_sigma=0.01, rate_hz=10.0)
    f = GyroFault("spikes", gyro=2, start_s=10.0, duration_s=200.0, magnitude=-0.5, rate_hz=2.0)
    n, batch = 2500, 8
    omega = np.array([0.2, -0.1, 0.4])
    _, s0, _, _ = _run(cfg, 11, batch, n, omega)
    _, s1, _, _ = _run(dataclasses.replace(cfg, faults=(f,)), 11, batch, n, omega)
    t = np.arange(n) / cfg.rate_hz
    on = (t >= 10.0) & (t < 210.0)
    d = s1 - s0
    assert np.allclose(d[:, :, [0, 1, 3]], 0.0) and np.allclose(d[~on], 0.0)  # the other gyros: same draws
    hits = np.isclose(d[on][:, :, 2], -0.5)
    assert np.all(hits | np.isclose(d[on][:, :, 2], 0.0))
    # Binomial(n_on·B, rate·dt = 0.2): the count within its two-sided P bounds
    m, p = hits.size, 2.0 * cfg.dt
    lo, hi = stats.binom.ppf(P / 2, m, p), stats.binom.ppf(1 - P / 2, m, p)
    assert lo <= hits.sum() <= hi, (hits.sum(), lo, hi)
    # seeded: the same pattern again; and it does not depend on a second, unrelated fault
    _, s2, _, _ = _run(dataclasses.replace(cfg, faults=(f,)), 11, batch, n, omega)
    assert np.array_equal(s1, s2)
    step = GyroFault("bias_step", gyro=0, start_s=5.0, magnitude=0.1)
    _, s3, _, _ = _run(dataclasses.replace(cfg, faults=(step, f)), 11, batch, n, omega)
    assert np.array_equal(s3[:, :, 1:], s1[:, :, 1:])


def test_bias_history_is_the_walk_sample_gives():
    """``bias_history(n)`` gives, bit for bit, the bias ``sensor_bias()`` has before each of n samples, and leaves
    the unit where n samples would (what replay.truth_errors recomputes a run's true bias with)."""
    cfg = GyroConfig()
    _, _, _, bias = _run(cfg, 12, 3, 120)
    h = GyroArray(cfg, np.random.default_rng(12), 3)
    got = np.concatenate([h.bias_history(70), h.bias_history(50)])
    assert np.array_equal(got, bias)
    g = GyroArray(cfg, np.random.default_rng(12), 3)
    for k in range(120):
        g.sample(k * cfg.dt, np.zeros(3))
    assert np.array_equal(h.sensor_bias(), g.sensor_bias()) and np.array_equal(h.rng.random(3), g.rng.random(3))


def test_fault_stream_is_seeded_apart_from_the_unit():
    from replay.sensors import FAULT_STREAM_KEY, fault_stream

    rng = np.random.default_rng([4, 1])
    fs = fault_stream(rng)
    assert np.array_equal(rng.standard_normal(3), np.random.default_rng([4, 1]).standard_normal(3))  # not drawn
    want = np.random.default_rng(np.random.SeedSequence([4, 1], spawn_key=(FAULT_STREAM_KEY,))).random(4)
    assert np.array_equal(fs.random(4), want)
    assert np.array_equal(fault_stream(np.random.default_rng([4, 1])).random(4), want)  # the same every time
    assert not np.array_equal(fault_stream(np.random.default_rng([5, 1])).random(4), want)


def test_saturation_clips_and_sets_the_bit():
    cfg = _quiet(full_scale=300 * DEG, noise=0.01)
    omega = np.array([0.0, 0.0, -400 * DEG])  # gyro 0 (h = z) reads −400 °/s; the others +133 °/s
    g = GyroArray(cfg, np.random.default_rng(7), 5)
    s, st = g.sample(0.0, omega)
    assert np.all(s[:, 0] == -cfg.full_scale)
    assert np.all(st == GYRO_SATURATED << 0)
    assert np.all(np.abs(s[:, 1:]) < cfg.full_scale)
    s, st = g.sample(0.1, np.array([500 * DEG, 0.0, 0.0]))  # h2 = (0.943, 0, −1/3): 471 °/s
    assert np.all(st & (GYRO_SATURATED << 1)) and np.all(s[:, 1] == cfg.full_scale)
    assert st.dtype.kind == "i"


def test_quantisation():
    res = 300 / 32768 * DEG
    cfg = _quiet(noise=0.01, bias_sigma=0.01)
    omega = np.array([0.3, 0.1, -0.2])
    _, s0, _, _ = _run(cfg, 8, 10, 20, omega)
    _, s1, _, _ = _run(dataclasses.replace(cfg, resolution=res), 8, 10, 20, omega)
    lsb = s1 / res
    assert np.allclose(lsb, np.round(lsb), atol=1e-9)
    assert np.max(np.abs(s1 - s0)) <= res / 2 + 1e-15


def test_scale_factor_and_misalignment():
    cfg = _quiet(scale_factor_sigma=1000e-6, misalignment_sigma=0.5 * DEG)
    g = GyroArray(cfg, np.random.default_rng(9), 4000)
    assert np.allclose(np.linalg.norm(g.true_axes, axis=-1), 1.0)
    ang = np.arccos(np.clip(np.einsum("bki,ki->bk", g.true_axes, g.nominal.W), -1, 1))
    # the angle of a 3-D rotation vector's transverse part: Rayleigh with σ → E[ang²] = 2σ²
    assert abs(np.mean(ang**2) / (2 * cfg.misalignment_sigma**2) - 1) < 5 * np.sqrt(1 / ang.size)
    omega = np.array([0.1, 0.2, 0.3])
    want = (1 + g.scale_factor) * np.einsum("bkj,j->bk", g.true_axes, omega)
    s, _ = g.sample(0.0, omega)
    assert np.allclose(s, want)
    assert _var_ok(g.scale_factor.reshape(-1), cfg.scale_factor_sigma**2)[0]


def test_acs_times_and_outages():
    acs = AcsModel(AcsConfig(rate_hz=2.0, outages=((3.0, 5.0), (9.5, 20.0))), np.random.default_rng(0), 1)
    t = acs.times(10.0)
    assert t[0] == 0.5 and t[-1] == 9.0
    assert not np.any((t >= 3.0) & (t < 5.0)) and 5.0 in t and 2.5 in t
    assert len(AcsModel(AcsConfig(rate_hz=1.0), np.random.default_rng(0), 1).times(100.0)) == 100


def test_acs_measurement_statistics():
    cfg = AcsConfig()
    acs = AcsModel(cfg, np.random.default_rng(1), 5000)
    q = quat.random_unit(np.random.default_rng(2), (5000,))
    qm, r = acs.measure(q)
    assert qm.shape == (5000, 4) and r.shape == (5000, 3, 3) and np.all(qm[:, 3] >= 0)
    assert np.allclose(r, cfg.sun_sigma**2 * np.eye(3), rtol=0, atol=0.15 * cfg.sun_sigma**2)  # orthogonal refs: ≈ σ² I
    # (measured vectors are ~σ off orthogonal, so the cross terms are O(σ) relative)
    err = quat.error_angle_vector(q, qm)
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(r), err)
    assert abs(nees.mean() - 3) < 4.5 * np.sqrt(6 / nees.size)


def test_noise_free_chain_reproduces_the_truth():
    """Truth → gyros → W⁺ → propagation gives back the true attitude, and a noise-free ACS returns q_true: the frames
    and sign conventions of truth, sensors and ACS agree."""
    from replay.truth import Motion

    rng = np.random.default_rng(20)
    m = Motion.piecewise([0.0, 3.0], [[0.2, -0.4, 4.18], [1.0, 0.5, -0.3]])
    cfg = _quiet()
    g = GyroArray(cfg, rng, 3)
    acs = AcsModel(AcsConfig(sun_sigma=0.0, mag_sigma=0.0), rng, 3)
    q0 = quat.random_unit(rng, (3,))
    q = q0.copy()
    for k in range(60):
        t = k * cfg.dt
        s, st = g.sample(t, m.body_rate(t))
        assert np.all(st == 0)
        q = quat.multiply(quat.rotation_quaternion(g.nominal.body_rate(s) * cfg.dt), q)
    assert np.max(quat.angle_between(q, m.attitude(60 * cfg.dt, q0))) < 1e-10
    qm, _ = acs.measure(m.attitude(4.2, q0))
    assert np.max(quat.angle_between(qm, m.attitude(4.2, q0))) < 1e-10
