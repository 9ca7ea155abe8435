"""The seed paper's Monte Carlo study: N runs of a scenario through the reference MEKF, vectorised over runs.

Every run draws its own sensor biases, noises, ACS noise and initial estimation error; all runs share the
scenario's motion. Time runs on an integer-microsecond grid (the payload's clock convention): the filter
propagates at every gyro sample with the held rate, and an ACS attitude is applied at its own time (propagating
to it first when it falls between gyro samples). Statistics are accumulated over runs at every gyro time, so
memory grows with the run length but not with the number of runs; a few runs are kept whole for the plots.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy import stats as sps

from gse import quaternion as quat
from gse import kernel
from gse.kernel import BatchKernelMekf
from gse.mekf import initial_covariance
from gse.steady_state import dlqe_steady_state, farrenkopf

from .acs import AcsModel
from .scenario import Scenario
from .sensors import GyroArray
from .truth import Motion

#: How many runs are kept whole for the faint lines of the plots.
KEEP_RUNS = 50


def nees_bounds(runs: int, dof: int, level: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds of the NEES averaged over ``runs`` (χ²(dof·runs)/runs) at confidence ``level``."""
    a = (1.0 - level) / 2.0
    return (float(sps.chi2.ppf(a, dof * runs) / runs), float(sps.chi2.ppf(1.0 - a, dof * runs) / runs))


@dataclass
class StudyResult:
    """Time histories (over the gyro time grid ``t``) and the JSON summary of a study."""

    t: np.ndarray  # (K,) s
    acs_mask: np.ndarray  # (K,) bool, an ACS update was applied at t
    rms_att: np.ndarray  # (K, 3) rad, RMS over runs of the full-angle attitude error
    rms_bias: np.ndarray  # (K, 3) rad/s
    sigma_att: np.ndarray  # (K, 3) rad, filter σ (RMS over runs of sqrt(P))
    sigma_bias: np.ndarray  # (K, 3) rad/s
    nees: np.ndarray  # (K,) 6-dof NEES averaged over runs
    nees_att: np.ndarray  # (K,) 3-dof
    kept_att: np.ndarray  # (M, K, 3) rad, attitude error of the first M runs
    kept_bias: np.ndarray  # (M, K, 3) rad/s
    kept_dq: np.ndarray  # (M, K, 4) error quaternion δq = q_true ⊗ q̂⁻¹ (q4 ≥ 0)
    summary: dict = field(default_factory=dict)


def body_noise(scn: Scenario, gyro: GyroArray) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame σ_v (rad/√s) and σ_u (rad/s^{3/2}) per axis after W⁺, from the per-sensor values."""
    f = gyro.nominal.rate_noise_factor()
    return scn.gyro.sigma_v * f, scn.gyro.bias_rw * f


def run_study(
    scn: Scenario,
    runs: int,
    seed: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> StudyResult:
    """Run ``runs`` Monte Carlo runs of ``scn``; ``seed`` defaults to the scenario's. ``progress(k, K)`` is called
    as time advances."""
    seed = scn.seed if seed is None else seed
    rng = np.random.default_rng(seed)
    motion = Motion.from_config(scn.motion)
    gyro = GyroArray(scn.gyro, rng, runs)
    acs = AcsModel(scn.acs, rng, runs)
    W_pinv = gyro.nominal.pinv
    W_pinv_T = np.ascontiguousarray(W_pinv.T)
    sigma_v, sigma_u = body_noise(scn, gyro)

    dt_us = int(round(1e6 / scn.gyro.rate_hz))
    n_steps = int(round(scn.duration_s * 1e6 / dt_us))
    acs_us = [int(round(t * 1e6)) for t in acs.times(scn.duration_s)]

    q0 = np.broadcast_to(quat.normalize(scn.motion.initial_attitude), (runs, 4)).copy()
    P0 = initial_covariance(scn.filter.initial_attitude_sigma, scn.filter.initial_bias_sigma)
    e0 = rng.standard_normal((runs, 3)) * scn.filter.initial_attitude_sigma
    qhat0 = quat.multiply(quat.conjugate(quat.rotation_quaternion(e0)), q0)  # q_true = δq(e0) ⊗ q̂
    filt = BatchKernelMekf(qhat0, np.zeros(3), P0, sigma_v, sigma_u, nis_gate=scn.filter.nis_gate)

    K = n_steps + 1
    M = min(runs, KEEP_RUNS)
    t = np.arange(K) * dt_us * 1e-6
    acs_mask = np.zeros(K, dtype=bool)
    ss_att = np.zeros((K, 3))
    ss_bias = np.zeros((K, 3))
    ms_patt = np.zeros((K, 3))
    ms_pbias = np.zeros((K, 3))
    nees = np.zeros(K)
    nees_att = np.zeros(K)
    kept_att = np.zeros((M, K, 3))
    kept_bias = np.zeros((M, K, 3))
    kept_dq = np.zeros((M, K, 4))
    # time-major buffers for the fused statistics kernel, returned run-major as before
    kept_att_k = np.zeros((K, M, 3))
    kept_bias_k = np.zeros((K, M, 3))
    kept_dq_k = np.zeros((K, M, 4))
    r_diag_sum = np.zeros(3)
    n_updates = 0
    nis_sum = 0.0

    def apply_acs(t_us: int) -> None:
        nonlocal r_diag_sum, n_updates, nis_sum
        q_true = motion.attitude(t_us * 1e-6, q0)
        q_m, R = acs.measure(q_true)
        nis = filt.update(q_m, R)
        r_diag_sum += np.mean(np.diagonal(R, axis1=1, axis2=2), axis=0)
        n_updates += 1
        nis_sum += float(np.nanmean(nis))

    u = np.zeros((runs, 3))
    t_f = 0  # filter time, µs
    j = 0
    for k in range(K):
        t_us = k * dt_us
        while j < len(acs_us) and acs_us[j] < t_us:  # ACS between gyro samples
            filt.propagate(u, (acs_us[j] - t_f) * 1e-6)
            t_f = acs_us[j]
            apply_acs(t_f)
            j += 1
        filt.propagate(u, (t_us - t_f) * 1e-6)
        t_f = t_us
        if j < len(acs_us) and acs_us[j] == t_us:
            apply_acs(t_us)
            acs_mask[k] = True
            j += 1

        q_true = np.ascontiguousarray(motion.attitude(t_us * 1e-6, q0))
        b_true = gyro.sensor_bias() @ W_pinv_T  # = gyro.body_bias(), without recomputing W⁺ each step
        # Σ over runs of the squared errors and of diag(P), the kept runs' errors and the mean NEES, fused
        # (kernel.study_stats; the numpy form it replaces is kept in tests/test_performance_paths.py).
        nees[k], nees_att[k] = kernel.study_stats(q_true, filt.q, b_true, filt.b, filt.P, ss_att[k], ss_bias[k],
                                                  ms_patt[k], ms_pbias[k], kept_att_k[k], kept_bias_k[k],
                                                  kept_dq_k[k])

        if k == K - 1:
            break
        s, _status = gyro.sample(t_us * 1e-6, motion.body_rate(t_us * 1e-6))
        u = s @ W_pinv_T
        if progress is not None and k % 50 == 0:
            progress(k, K)
    if progress is not None:
        progress(K, K)
    kept_att[:] = kept_att_k.transpose(1, 0, 2)
    kept_bias[:] = kept_bias_k.transpose(1, 0, 2)
    kept_dq[:] = kept_dq_k.transpose(1, 0, 2)

    res = StudyResult(
        t=t,
        acs_mask=acs_mask,
        rms_att=np.sqrt(ss_att / runs),
        rms_bias=np.sqrt(ss_bias / runs),
        sigma_att=np.sqrt(ms_patt / runs),
        sigma_bias=np.sqrt(ms_pbias / runs),
        nees=nees,
        nees_att=nees_att,
        kept_att=kept_att,
        kept_bias=kept_bias,
        kept_dq=kept_dq,
    )
    acs_sigma = np.sqrt(r_diag_sum / max(n_updates, 1))
    res.summary = _summarise(scn, runs, seed, res, sigma_v, sigma_u, acs_sigma, filt, n_updates, nis_sum)
    return res


def convergence_time(t: np.ndarray, rms: np.ndarray, steady: float, tol: float = 0.10) -> float:
    """First time after which ``rms`` stays at or below ``(1 + tol) × steady`` (NaN if it never does)."""
    over = np.nonzero(rms > (1.0 + tol) * steady)[0]
    if len(over) == 0:
        return float(t[0])
    if over[-1] == len(t) - 1:
        return float("nan")
    return float(t[over[-1] + 1])


def smoothing_window(samples_per_instant: int, rel_sigma: float = 0.025) -> int:
    """Number of instants to pool so that an RMS over ``samples_per_instant × window`` Gaussian errors has a
    relative sampling σ of at most ``rel_sigma`` (σ of an RMS over n samples ≈ 1/√(2n)); odd, for centring."""
    w = max(1, math.ceil(1.0 / (2.0 * samples_per_instant * rel_sigma**2)))
    return w if w % 2 == 1 else w + 1


def centred_rms(ms: np.ndarray, window: int) -> np.ndarray:
    """Square root of a centred moving mean (``window`` instants, shrinking at the ends) of mean squares ``ms``."""
    if window <= 1:
        return np.sqrt(ms)
    h = window // 2
    c = np.concatenate([[0.0], np.cumsum(ms)])
    i = np.arange(len(ms))
    lo, hi = np.maximum(i - h, 0), np.minimum(i + h + 1, len(ms))
    return np.sqrt((c[hi] - c[lo]) / (hi - lo))


def _summarise(scn, runs, seed, res, sigma_v, sigma_u, acs_sigma, filt, n_updates, nis_sum) -> dict:
    half = res.t >= scn.duration_s / 2.0
    post = half & res.acs_mask
    T = 1.0 / scn.acs.rate_hz
    fk = [farrenkopf(acs_sigma[i], sigma_v[i], sigma_u[i], T) for i in range(3)]
    dq = [dlqe_steady_state(acs_sigma[i], sigma_v[i], sigma_u[i], T) for i in range(3)]
    att_rms = np.sqrt(np.mean(res.rms_att[post] ** 2, axis=0))
    bias_rms = np.sqrt(np.mean(res.rms_bias[post] ** 2, axis=0))
    # Convergence on the post-update RMS attitude error (all axes pooled), against its steady value. The RMS over
    # N runs has a relative sampling σ of 1/√(6N) per instant, so instants are pooled (centred window) until it is
    # at most 2.5 %: a 10 % tolerance is then four sampling σ, and noise alone does not read as non-convergence.
    t_post = res.t[res.acs_mask]
    ms_post = np.mean(res.rms_att[res.acs_mask] ** 2, axis=1)
    window = smoothing_window(3 * runs)
    steady_total = float(np.sqrt(np.mean(att_rms**2)))
    conv = convergence_time(t_post, centred_rms(ms_post, window), steady_total)
    ms_filter = np.mean(res.sigma_att[res.acs_mask] ** 2, axis=1)
    steady_filter = float(np.sqrt(np.mean(ms_filter[t_post >= scn.duration_s / 2.0])))
    conv_filter = convergence_time(t_post, np.sqrt(ms_filter), steady_filter)
    deg = math.degrees
    return {
        "scenario": scn.name,
        "runs": runs,
        "seed": seed,
        "duration_s": scn.duration_s,
        "params": {
            "sigma_v": [float(x) for x in sigma_v],
            "sigma_u": [float(x) for x in sigma_u],
            "gyro_rate_hz": scn.gyro.rate_hz,
            "acs_rate_hz": scn.acs.rate_hz,
            "acs_sigma_rad": [float(x) for x in acs_sigma],
            "gyro_full_scale_rad_s": scn.gyro.full_scale,
            "gyro_noise_rad_s_per_sample": scn.gyro.noise,
            "initial_attitude_sigma_rad": float(np.max(scn.filter.initial_attitude_sigma)),
            "nis_gate": scn.filter.nis_gate,
        },
        "nees_mean": float(np.mean(res.nees[half])),
        "nees_bounds_95": list(nees_bounds(runs, 6)),
        "nees_attitude_mean": float(np.mean(res.nees_att[half])),
        "nees_attitude_bounds_95": list(nees_bounds(runs, 3)),
        "attitude_rms_deg": [deg(x) for x in att_rms],
        "bias_rms_dps": [deg(x) for x in bias_rms],
        "filter_attitude_sigma_deg": [deg(x) for x in np.sqrt(np.mean(res.sigma_att[post] ** 2, axis=0))],
        "filter_bias_sigma_dps": [deg(x) for x in np.sqrt(np.mean(res.sigma_bias[post] ** 2, axis=0))],
        "farrenkopf_attitude_deg": [deg(f.attitude_sigma_post) for f in fk],
        "farrenkopf_bias_dps": [deg(f.bias_sigma_post) for f in fk],
        "farrenkopf_gain": [f.gain for f in fk],
        "dlqe_attitude_deg": [deg(d.attitude_sigma_post) for d in dq],
        "dlqe_bias_dps": [deg(d.bias_sigma_post) for d in dq],
        "convergence_time_s": conv,
        "convergence_window_updates": window,
        "convergence_time_filter_s": conv_filter,
        "nis_mean": nis_sum / max(n_updates, 1),
        "acs_updates_per_run": n_updates,
        "acs_rejected_total": int(np.sum(filt.rejected)),
    }
