"""The seed paper's Monte Carlo study: N runs of a scenario through the reference MEKF, vectorised over runs.

Every run draws its own sensor biases, noises, ACS noise and initial estimation error; all runs share the
scenario's motion. Time runs on an integer-microsecond grid (the payload's clock convention): the filter
propagates at every gyro sample with the held rate, and an ACS attitude is applied at its own time (propagating
to it first when it falls between gyro samples).

**Chunks.** A study of N runs is split into chunks of a fixed number of runs (``chunk``, default
:data:`CHUNK_RUNS`; the last one takes the rest), chunk i drawing from its own generator seeded with
``numpy.random.SeedSequence(seed).spawn(n_chunks)[i]``. A chunk (:func:`run_chunk`) returns its partial
statistics at every gyro time — sums over its runs of the squared errors, of diag P and of the NEES, the NIS sum
and count, the kept runs — and :class:`StudyTotals` adds them up in chunk order and finishes the summary. The
sums depend only on the seed, the chunk size and the scenario, never on where or in which order the chunks ran,
so a study gives the same summary bit for bit in one process (:func:`run_study`, the chunks one after the other)
and on any number of Dask workers (``replay.montecarlo_dask``). Memory grows with the run length and the chunk
size, not with the number of runs; the first :data:`KEEP_RUNS` runs are kept whole for the plots.

**Sweeps.** :func:`sweep_points` makes the grid of a parameter sweep (dotted keys of the scenario file, e.g.
``gyro.noise_dps``) and :func:`scenario_with` the scenario of one point, parsed and checked as a scenario file is.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
from scipy import stats as sps

from gse.estimation import quaternion as quat
from gse.estimation import kernel
from gse.estimation.kernel import BatchKernelMekf
from gse.estimation.mekf import initial_covariance
from gse.estimation.steady_state import dlqe_steady_state, farrenkopf

from .acs import AcsModel
from .scenario import UNITS, Scenario, ScenarioError, parse_scenario
from .sensors import GyroArray
from .truth import Motion

#: How many runs are kept whole for the faint lines of the plots.
KEEP_RUNS = 50
#: Runs per chunk by default (whatever runs the chunks: the chunk size is part of the study, like the seed). A
#: chunk's cost is a fixed Python part per gyro step (the truth, the gyro model's calls, the kernel calls: about
#: 0.41 ms per step on the test machine) plus about 0.65 µs per run and step, so small chunks spend most of their
#: time in the fixed part (1000 runs: 60 % of the asymptotic throughput, 2000: 76 %, 4000: 86 %); a chunk of 2000
#: is about 2 s of a 100-s scenario, long against the scheduler's ~2 ms per task; its memory (the filter state,
#: about 0.5 KiB per run) and its result (14 floats per gyro step) stay small. docs/performance.md ("Distributed
#: Monte Carlo") has the measured figures, docs/scale.md what they mean on a cluster.
CHUNK_RUNS = 2000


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


def body_noise(scn: Scenario, gyro: GyroArray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame σ_v (rad/√s) and σ_u (rad/s^{3/2}) per axis after W⁺, from the per-sensor values (the nominal
    geometry: ``gyro.nominal``, the scenario's layout)."""
    f = (gyro.nominal if gyro is not None else scn.gyro.geometry).rate_noise_factor()
    return scn.gyro.sigma_v * f, scn.gyro.bias_rw * f


@dataclass(frozen=True)
class ChunkTask:
    """One chunk of a study: ``runs`` runs drawn from ``seed_seq``, of which the first ``keep`` are kept whole."""

    index: int
    runs: int
    keep: int
    seed_seq: np.random.SeedSequence


@dataclass
class ChunkStats:
    """A chunk's partial statistics at every gyro time (sums over its runs), combined by :class:`StudyTotals`."""

    index: int
    runs: int
    t: np.ndarray  # (K,) s
    acs_mask: np.ndarray  # (K,) bool
    ss_att: np.ndarray  # (K, 3) Σ over runs of the squared attitude error, rad²
    ss_bias: np.ndarray  # (K, 3) (rad/s)²
    sp_att: np.ndarray  # (K, 3) Σ over runs of diag P (attitude), rad²
    sp_bias: np.ndarray  # (K, 3)
    nees_sum: np.ndarray  # (K,) Σ over runs of the 6-dof NEES
    nees_att_sum: np.ndarray  # (K,) 3-dof
    kept_att: np.ndarray  # (keep, K, 3)
    kept_bias: np.ndarray  # (keep, K, 3)
    kept_dq: np.ndarray  # (keep, K, 4)
    r_diag_sum: np.ndarray  # (3,) Σ over updates and runs of diag R, rad²
    n_updates: int  # ACS updates per run
    nis_sum: float  # Σ over updates and runs of the NIS (updates the filter applied or gated)
    nis_count: int
    rejected: int  # gated updates, all runs


def chunk_sizes(runs: int, chunk: int = CHUNK_RUNS) -> list[int]:
    """Runs per chunk: ``chunk`` each, the last the rest."""
    if runs < 1 or chunk < 1:
        raise ValueError("runs and chunk must be at least 1")
    n, rest = divmod(runs, chunk)
    return [chunk] * n + ([rest] if rest else [])


@dataclass
class StudyPlan:
    """A study (scenario, number of runs, seed, chunk size) as its chunks."""

    scn: Scenario
    runs: int
    seed: int
    chunk: int
    tasks: list[ChunkTask]

    def totals(self) -> "StudyTotals":
        return StudyTotals(self)


def plan_study(scn: Scenario, runs: int, seed: int | None = None, chunk: int = CHUNK_RUNS) -> StudyPlan:
    """The chunks of a study of ``runs`` runs of ``scn`` (``seed`` defaults to the scenario's): fixed-size chunks
    (``chunk``, whatever will run them) with seeds ``SeedSequence(seed).spawn(n_chunks)``; the first
    :data:`KEEP_RUNS` runs are kept for the plots."""
    seed = scn.seed if seed is None else int(seed)
    sizes = chunk_sizes(runs, chunk)
    seqs = np.random.SeedSequence(seed).spawn(len(sizes))
    tasks, first = [], 0
    for i, (n, ss) in enumerate(zip(sizes, seqs)):
        tasks.append(ChunkTask(i, n, max(0, min(n, KEEP_RUNS - first)), ss))
        first += n
    return StudyPlan(scn, runs, seed, chunk, tasks)


def run_chunk(scn: Scenario, task: ChunkTask, progress: Callable[[int, int], None] | None = None) -> ChunkStats:
    """Run one chunk of a study; ``progress(k, K)`` is called as time advances."""
    runs = task.runs
    rng = np.random.default_rng(task.seed_seq)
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
    M = task.keep
    t = np.arange(K) * dt_us * 1e-6
    acs_mask = np.zeros(K, dtype=bool)
    ss_att = np.zeros((K, 3))
    ss_bias = np.zeros((K, 3))
    sp_att = np.zeros((K, 3))
    sp_bias = np.zeros((K, 3))
    nees = np.zeros(K)
    nees_att = np.zeros(K)
    # time-major buffers for the fused statistics kernel, returned run-major
    kept_att_k = np.zeros((K, M, 3))
    kept_bias_k = np.zeros((K, M, 3))
    kept_dq_k = np.zeros((K, M, 4))
    acc = {"r": np.zeros(3), "n": 0, "nis": 0.0, "nis_n": 0}

    def apply_acs(t_us: int) -> None:
        q_true = motion.attitude(t_us * 1e-6, q0)
        q_m, R = acs.measure(q_true)
        nis = filt.update(q_m, R)
        acc["r"] += np.sum(np.diagonal(R, axis1=1, axis2=2), axis=0)
        acc["n"] += 1
        ok = ~np.isnan(nis)
        acc["nis"] += float(np.sum(nis[ok]))
        acc["nis_n"] += int(np.count_nonzero(ok))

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
                                                  sp_att[k], sp_bias[k], kept_att_k[k], kept_bias_k[k],
                                                  kept_dq_k[k])

        if k == K - 1:
            break
        s, _status = gyro.sample(t_us * 1e-6, motion.body_rate(t_us * 1e-6))
        u = s @ W_pinv_T
        if progress is not None and k % 50 == 0:
            progress(k, K)
    if progress is not None:
        progress(K, K)
    # study_stats gives the mean over the chunk's runs; × runs makes it a sum again (within an ulp of the sum it
    # computed, the same for the same chunk on any machine: what the exact combination needs)
    return ChunkStats(
        index=task.index, runs=runs, t=t, acs_mask=acs_mask, ss_att=ss_att, ss_bias=ss_bias, sp_att=sp_att,
        sp_bias=sp_bias, nees_sum=nees * runs, nees_att_sum=nees_att * runs,
        kept_att=np.ascontiguousarray(kept_att_k.transpose(1, 0, 2)),
        kept_bias=np.ascontiguousarray(kept_bias_k.transpose(1, 0, 2)),
        kept_dq=np.ascontiguousarray(kept_dq_k.transpose(1, 0, 2)),
        r_diag_sum=acc["r"], n_updates=acc["n"], nis_sum=acc["nis"], nis_count=acc["nis_n"],
        rejected=int(np.sum(filt.rejected)),
    )


class StudyTotals:
    """The chunks of a study added up in chunk order (:meth:`add`), then the study's result (:meth:`result`).

    Floating-point addition is not associative, so the order is fixed: chunk i must come i-th (a chunk that
    arrives early is an error here; ``replay.montecarlo_dask`` holds such chunks back until their turn)."""

    _SUMS = ("ss_att", "ss_bias", "sp_att", "sp_bias", "nees_sum", "nees_att_sum")

    def __init__(self, plan: StudyPlan):
        self.plan = plan
        self.next = 0
        self.runs = 0
        self.t = None
        self.acs_mask = None
        self.sums: dict[str, np.ndarray] = {}
        self.kept: dict[str, list] = {"kept_att": [], "kept_bias": [], "kept_dq": []}
        self.r_diag_sum = np.zeros(3)
        self.n_updates = None
        self.nis_sum = 0.0
        self.nis_count = 0
        self.rejected = 0

    @property
    def done(self) -> bool:
        return self.next == len(self.plan.tasks)

    def add(self, c: ChunkStats) -> None:
        if c.index != self.next:
            raise ValueError(f"chunk {c.index} added out of order (expected chunk {self.next})")
        if self.t is None:
            self.t, self.acs_mask, self.n_updates = c.t, c.acs_mask, c.n_updates
            self.sums = {k: np.zeros_like(getattr(c, k)) for k in self._SUMS}
        elif len(c.t) != len(self.t) or c.n_updates != self.n_updates:
            raise ValueError(f"chunk {c.index} has another time grid than chunk 0")
        for k in self._SUMS:
            self.sums[k] += getattr(c, k)
        for k, v in self.kept.items():
            if getattr(c, k).shape[0]:
                v.append(getattr(c, k))
        self.r_diag_sum = self.r_diag_sum + c.r_diag_sum
        self.nis_sum += c.nis_sum
        self.nis_count += c.nis_count
        self.rejected += c.rejected
        self.runs += c.runs
        self.next += 1

    def result(self) -> StudyResult:
        if not self.done:
            raise ValueError(f"{self.next} of {len(self.plan.tasks)} chunks added")
        plan, n, s = self.plan, self.runs, self.sums
        K = len(self.t)
        kept = {k: (np.concatenate(v) if v else np.zeros((0, K, 4 if k == "kept_dq" else 3)))
                for k, v in self.kept.items()}
        res = StudyResult(
            t=self.t, acs_mask=self.acs_mask,
            rms_att=np.sqrt(s["ss_att"] / n), rms_bias=np.sqrt(s["ss_bias"] / n),
            sigma_att=np.sqrt(s["sp_att"] / n), sigma_bias=np.sqrt(s["sp_bias"] / n),
            nees=s["nees_sum"] / n, nees_att=s["nees_att_sum"] / n, **kept,
        )
        sigma_v, sigma_u = body_noise(plan.scn)
        acs_sigma = np.sqrt(self.r_diag_sum / max(self.n_updates * n, 1))
        res.summary = _summarise(plan.scn, n, plan.seed, res, sigma_v, sigma_u, acs_sigma, self.n_updates,
                                 self.nis_sum / max(self.nis_count, 1), self.rejected)
        res.summary["chunk_runs"] = plan.chunk
        res.summary["chunks"] = len(plan.tasks)
        return res


def run_study(
    scn: Scenario,
    runs: int,
    seed: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    chunk: int = CHUNK_RUNS,
) -> StudyResult:
    """Run ``runs`` Monte Carlo runs of ``scn`` in this process, chunk after chunk (:func:`plan_study`); ``seed``
    defaults to the scenario's. ``progress(k, K)`` is called as time advances (K: gyro steps of all chunks)."""
    return run_plans([plan_study(scn, runs, seed, chunk)], progress)[0]


def run_plans(plans: list[StudyPlan], progress: Callable[[int, int], None] | None = None) -> list[StudyResult]:
    """Every chunk of ``plans`` in this process, in order; one result per plan."""
    steps = [int(round(p.scn.duration_s * p.scn.gyro.rate_hz)) + 1 for p in plans]
    total = sum(k * len(p.tasks) for k, p in zip(steps, plans))
    done = 0
    out = []
    for p, k_steps in zip(plans, steps):
        acc = p.totals()
        for task in p.tasks:
            cb = None if progress is None else (lambda k, K, d=done: progress(d + k, total))
            acc.add(run_chunk(p.scn, task, cb))
            done += k_steps
        out.append(acc.result())
    return out


_warm = False


def warm_up() -> None:
    """Compile (or load from numba's cache) everything a chunk runs, on a two-run, one-second study."""
    global _warm
    if _warm:
        return
    kernel.warm_up()
    scn = parse_scenario({"scenario": {"duration_s": 1.0}}, "<warm-up>")
    plan = plan_study(scn, 2, 0, chunk=2)
    run_chunk(scn, plan.tasks[0])
    _warm = True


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


def _summarise(scn, runs, seed, res, sigma_v, sigma_u, acs_sigma, n_updates, nis_mean, rejected) -> dict:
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
        "nis_mean": nis_mean,
        "acs_updates_per_run": n_updates,
        "acs_rejected_total": rejected,
    }


# ---------------------------------------------------------------------------------------------------- sweeps
#: The scenario tables a sweep may change: what the study runs ([link], [onboard], [monitor], [expect] are replay's).
SWEEP_SECTIONS = ("scenario", "motion", "gyro", "acs", "filter")


def parse_sweep_value(text: str) -> Any:
    """One value of ``--sweep KEY=V1,V2``: a TOML value (``2``, ``0.5``, ``"tetra_cube"``, ``[1, 0, 0]``,
    ``true``), or the text itself when it is none (a bare word such as ``tetra_cube``)."""
    text = text.strip()
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _split_values(text: str) -> list[str]:
    """``1,2,[1,0,0]`` → ``["1", "2", "[1,0,0]"]``: commas inside brackets or quotes do not split."""
    out, cur, depth, quote = [], "", 0, None
    for ch in text:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        cur += ch
    out.append(cur)
    return out


def parse_sweep(specs: Iterable[str]) -> dict[str, list]:
    """``["gyro.noise_dps=1,2,3"]`` → ``{"gyro.noise_dps": [1, 2, 3]}`` (several specs: several axes)."""
    axes: dict[str, list] = {}
    for spec in specs:
        key, sep, values = spec.partition("=")
        key = key.strip()
        if not sep or not key or not values.strip():
            raise ScenarioError(f"--sweep {spec!r}: expected KEY=V1,V2,... (e.g. gyro.noise_dps=1,2,3)")
        if key in axes:
            raise ScenarioError(f"--sweep {key}: given twice")
        vals = [parse_sweep_value(v) for v in _split_values(values)]
        if any(v == "" for v in vals):
            raise ScenarioError(f"--sweep {spec!r}: an empty value")
        axes[key] = vals
    return axes


def load_sweep_file(path: str | Path) -> dict[str, list]:
    """A sweep file (TOML): dotted keys, or tables, mapping to lists of values, e.g. ``gyro.noise_dps = [1, 2]``
    or ``[gyro]`` ``noise_dps = [1, 2]``; several keys make the grid of every combination (in the file's order)."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise ScenarioError(f"{p}: cannot read sweep file: {e.strerror or e}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ScenarioError(f"{p}: not valid TOML: {e}") from None
    axes: dict[str, list] = {}

    def walk(d: dict, prefix: str) -> None:
        for k, v in d.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict):
                walk(v, key + ".")
            elif isinstance(v, list) and v:
                axes[key] = v
            else:
                raise ScenarioError(f"{p}: {key}: expected a non-empty list of values, got {v!r}")

    walk(data, "")
    if not axes:
        raise ScenarioError(f"{p}: no sweep keys")
    return axes


def sweep_points(axes: dict[str, list]) -> list[dict[str, Any]]:
    """Every combination of the axes' values, the last key varying fastest: ``[{key: value, ...}, ...]``."""
    keys = list(axes)
    return [dict(zip(keys, combo)) for combo in itertools.product(*(axes[k] for k in keys))]


def _scenario_data(scn: Scenario) -> dict:
    if scn.path is None:
        raise ScenarioError(f"{scn.name}: a sweep needs the scenario's file")
    try:
        return tomllib.loads(Path(scn.path).read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ScenarioError(f"{scn.path}: cannot read the scenario again: {e}") from None


def _unit_variants(key: str) -> list[str]:
    """``noise_dps`` → ``["noise_hz", "noise_rad_s", …]``: the key with each other unit suffix of
    ``replay.scenario.UNITS`` (none for a key without one)."""
    for unit in sorted(UNITS, key=len, reverse=True):
        if key.endswith("_" + unit):
            base = key[: -len(unit) - 1]
            return [f"{base}_{u}" for u in UNITS if u != unit]
    return []


def scenario_with(scn: Scenario, overrides: dict[str, Any]) -> Scenario:
    """``scn`` with keys of its file replaced, ``{"gyro.noise_dps": 2.0}`` (a dotted path into its TOML tables,
    the key with its unit suffix), then parsed and checked as the file is (``replay.scenario.parse_scenario``):
    an unknown section or key, a wrong unit suffix or a bad value is a :class:`ScenarioError` naming the key. The
    same quantity given in the file with another unit (``noise_rad_s``) is replaced, not given twice."""
    if not overrides:
        return scn
    data = _scenario_data(scn)
    for key, value in overrides.items():
        parts = key.split(".")
        if len(parts) < 2 or not all(parts):
            raise ScenarioError(f"sweep key {key!r}: expected TABLE.KEY, e.g. gyro.noise_dps")
        if parts[0] not in SWEEP_SECTIONS:
            raise ScenarioError(f"sweep key {key!r}: [{parts[0]}] is not a table the study uses; sweep a key of "
                                f"{', '.join(f'[{s}]' for s in SWEEP_SECTIONS)}")
        table = data
        for i, part in enumerate(parts[:-1]):
            table = table.setdefault(part, {})
            if not isinstance(table, dict):
                raise ScenarioError(f"sweep key {key!r}: {'.'.join(parts[:i + 1])} is not a table")
        name = parts[-1]
        for other in _unit_variants(name):  # the same quantity under another unit suffix
            table.pop(other, None)
        table[name] = value
    label = ", ".join(f"{k}={v}" for k, v in overrides.items())
    return parse_scenario(data, f"{scn.path} with {label}", scn.path)


def _pooled(v) -> float:
    """RMS over the three axes of per-axis RMS values."""
    return float(np.sqrt(np.mean(np.square(v))))


def sweep_summary(axes: dict[str, list], points: list[dict], summaries: list[dict], dirs: list[str]) -> dict:
    """``sweep.json``: the axes and, per point, its values, where its summary is and the main metrics (steady
    attitude and bias error per axis and pooled over the axes with Farrenkopf's values, NEES with its bounds, the
    verdict); the sweep's verdict is ``pass`` when every point passes."""
    rows = []
    for i, (values, s, d) in enumerate(zip(points, summaries, dirs)):
        rows.append({
            "index": i,
            "values": values,
            "summary": f"{d}/summary.json",
            "verdict": s.get("verdict"),
            "nees_mean": s["nees_mean"],
            "nees_bounds_95": s["nees_bounds_95"],
            "nees_attitude_mean": s["nees_attitude_mean"],
            "attitude_rms_deg": s["attitude_rms_deg"],
            "farrenkopf_attitude_deg": s["farrenkopf_attitude_deg"],
            "bias_rms_dps": s["bias_rms_dps"],
            "farrenkopf_bias_dps": s["farrenkopf_bias_dps"],
            "attitude_rms_pooled_deg": _pooled(s["attitude_rms_deg"]),
            "farrenkopf_attitude_pooled_deg": _pooled(s["farrenkopf_attitude_deg"]),
            "bias_rms_pooled_dps": _pooled(s["bias_rms_dps"]),
            "farrenkopf_bias_pooled_dps": _pooled(s["farrenkopf_bias_dps"]),
            "convergence_time_s": s["convergence_time_s"],
        })
    first = summaries[0]
    return {
        "scenario": first["scenario"],
        "runs": first["runs"],
        "seed": first["seed"],
        "chunk_runs": first["chunk_runs"],
        "keys": list(axes),
        "axes": axes,
        "points": rows,
        "verdict": "pass" if all(r["verdict"] == "pass" for r in rows) else "fail",
    }
