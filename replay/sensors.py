"""Four-gyro sensor model (docs/design.md §5, §6), vectorised over a batch of B Monte Carlo runs.

Per run the unit draws, once, in this order: the per-sensor turn-on bias ``b_s ~ N(0, bias_sigma²)`` (4,), the
scale-factor errors ``sf ~ N(0, scale_factor_sigma²)`` (4,) and the misalignment of the TRUE sense axes (a small
rotation vector ``~ N(0, misalignment_sigma² I₃)`` per axis). The filter and the parity test use the nominal
layout (:attr:`GyroArray.nominal`). At every sample, per sensor i (rad/s):

    s_i = (1 + sf_i) h_true,iᵀ ω + b_s,i + sqrt(noise² + bias_rw² dt/12) N(0, 1)
    b_s,i ← b_s,i + bias_rw sqrt(dt) N(0, 1)

then the faults active at t, quantisation to ``resolution`` and saturation (clip) at ``±full_scale``.
Random draws are always made in the same order and shapes whatever the parameters, so a given Generator gives the
same bias, noise and walk whether or not e.g. scale factors are enabled.

Faults (``GyroConfig.faults``, docs/scenarios.md) act on the output of their gyro while
``start_s ≤ t < start_s + duration_s``: ``bias_step`` adds ``magnitude``; ``ramp`` adds
``magnitude · min(1, (t − start_s)/ramp_s)``; ``noise_burst`` multiplies the white noise; ``scale_factor``
multiplies the sensed rate ``(1 + sf_i) h_true,iᵀ ω`` by ``1 + magnitude`` (not the bias or the noise); ``spikes``
adds ``magnitude`` to a sample with probability ``rate_hz · dt``; ``stuck`` freezes the output. The only fault
that draws random numbers, ``spikes``, draws them from a second Generator (the *fault stream*), never from the
unit's own: a scenario without spikes gives the same samples as before the kind existed, and adding spikes to a
scenario changes nothing but the spikes. The fault stream is derived from the unit's Generator's seed
(``fault_stream``), so it is seeded from the scenario seed too; one uniform per spikes fault and run is drawn at
every sample, active or not, so a spike pattern does not depend on the other faults.
"""

from __future__ import annotations

import numpy as np

from decoders.samples import GYRO_SATURATED
from gse.estimation import quaternion as quat
from gse.estimation.geometry import Geometry

from .scenario import GyroConfig


#: the spawn-key word that marks the fault stream among the children of the unit's seed sequence
FAULT_STREAM_KEY = 0x5F17


def fault_stream(rng: np.random.Generator) -> np.random.Generator:
    """The fault stream of a unit drawing from ``rng``: a Generator on the child ``spawn_key + (FAULT_STREAM_KEY,)``
    of ``rng``'s seed sequence (``numpy.random.SeedSequence``), made without drawing from ``rng`` or counting as one
    of its spawned children, so the same seed always gives the same fault stream. For ``default_rng([seed, 1])``
    (the payload's gyros) it is ``default_rng(SeedSequence([seed, 1], spawn_key=(FAULT_STREAM_KEY,)))``."""
    ss = rng.bit_generator.seed_seq
    if not isinstance(ss, np.random.SeedSequence):
        raise ValueError("a spikes fault needs a Generator seeded through a SeedSequence (e.g. default_rng(seed)), "
                         "or pass fault_rng to GyroArray")
    child = np.random.SeedSequence(ss.entropy, spawn_key=tuple(ss.spawn_key) + (FAULT_STREAM_KEY,),
                                   pool_size=ss.pool_size)
    return np.random.default_rng(child)


class GyroArray:
    """B simulated tetrahedral gyro units with true (possibly misaligned) axes and their own errors.

    ``fault_rng``: the Generator of the random faults (spikes); default ``fault_stream(rng)``, made only when the
    configuration has such a fault."""

    def __init__(self, cfg: GyroConfig, rng: np.random.Generator, batch: int,
                 fault_rng: np.random.Generator | None = None):
        self.cfg = cfg
        self.rng = rng
        self.batch = int(batch)
        self.nominal: Geometry = Geometry.from_layout(cfg.layout)
        self.dt = 1.0 / cfg.rate_hz
        b = self.batch
        self._bias = cfg.bias_sigma * rng.standard_normal((b, 4))
        #: per-sensor scale-factor error (B, 4), fraction
        self.scale_factor = cfg.scale_factor_sigma * rng.standard_normal((b, 4))
        mis = cfg.misalignment_sigma * rng.standard_normal((b, 4, 3))
        rot = quat.attitude_matrix(quat.rotation_quaternion(mis))  # (B,4,3,3)
        # As gse.estimation.geometry.misaligned, per run: the axis rotates by Aᵀ.
        #: true sense axes (B, 4, 3), body frame
        self.true_axes = np.einsum("bkji,kj->bki", rot, self.nominal.W)
        self._use_true_axes = cfg.misalignment_sigma > 0.0
        self._use_sf = cfg.scale_factor_sigma > 0.0
        self._white = float(np.sqrt(cfg.noise**2 + cfg.bias_rw**2 * self.dt / 12.0))
        self._rw_step = cfg.bias_rw * np.sqrt(self.dt)
        self._stuck = {}  # fault index -> (B,4) frozen readings
        self._spikes = [i for i, f in enumerate(cfg.faults) if f.kind == "spikes"]
        self.fault_rng = None
        if self._spikes:
            self.fault_rng = fault_rng if fault_rng is not None else fault_stream(rng)

    def sensor_bias(self) -> np.ndarray:
        """Current true per-sensor bias ``b_s`` (B, 4), rad/s (turn-on bias + random walk; faults not included)."""
        return self._bias.copy()

    def bias_history(self, n: int) -> np.ndarray:
        """The true per-sensor bias ``b_s`` (n, B, 4) at each of the next ``n`` samples, as ``sensor_bias()`` would
        give it before each ``sample`` call, without sampling: the unit's Generator advances exactly as by ``n``
        samples (the same draws in the same order, one block), so a fresh unit with the run's seed recomputes the
        bias a run had (replay.truth_errors). Faults are not bias and are not included."""
        n = int(n)
        z = self.rng.standard_normal((n, 2, self.batch, 4))  # = n draws of (2, B, 4), in order
        # b_{k+1} = b_k + σ_u √dt z: accumulated in the same order as sample() adds, so bit for bit the same
        walk = np.add.accumulate(np.concatenate([self._bias[None], self._rw_step * z[:, 1]]), axis=0)
        self._bias = walk[-1]
        return walk[:-1]

    def body_bias(self) -> np.ndarray:
        """Body-frame bias the filter estimates: nominal ``W⁺ b_s`` (B, 3), rad/s."""
        return self._bias @ self.nominal.pinv.T

    def ideal(self, omega: np.ndarray) -> np.ndarray:
        """Noise-free, bias-free readings (B, 4) (rad/s) for body rate ``omega`` (3,) or (B, 3), with the true axes
        and scale factors."""
        omega = np.broadcast_to(np.asarray(omega, dtype=float), (self.batch, 3))
        if self._use_true_axes:
            h = np.einsum("bkj,bj->bk", self.true_axes, omega)
        else:
            h = omega @ self.nominal.W.T
        return (1.0 + self.scale_factor) * h if self._use_sf else h

    def sample(self, t: float, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Readings at time ``t`` (s) for the true body rate ``omega`` (3,) or (B, 3) (rad/s, body frame).

        Returns ``(s, status)``: ``s`` (B, 4) rad/s on the four sense axes, ``status`` (B,) int with bit i
        (``GYRO_SATURATED << i``) set when gyro i is saturated (|reading| ≥ full_scale before the clip). Then
        advances the bias random walk by dt. Call with increasing ``t`` (a stuck fault freezes the reading of the
        first sample at or after its start).
        """
        cfg = self.cfg
        z = self.rng.standard_normal((2, self.batch, 4))
        # the fault stream: one uniform per spikes fault and run at every sample, active or not
        u = self.fault_rng.random((len(self._spikes), self.batch)) if self._spikes else None
        sigma = np.full(4, self._white)
        extra = np.zeros(4)
        gain = None  # (4,) factor on the sensed rate (scale_factor)
        spikes = None  # (B, 4) spike values
        active_stuck = []
        for i, f in enumerate(cfg.faults):
            on = f.start_s <= t < f.start_s + f.duration_s
            if not on:
                continue
            if f.kind == "bias_step":
                extra[f.gyro] += f.magnitude
            elif f.kind == "ramp":
                extra[f.gyro] += f.magnitude * min(1.0, (t - f.start_s) / f.ramp_s)
            elif f.kind == "noise_burst":
                sigma[f.gyro] = np.sqrt((cfg.noise * f.magnitude) ** 2 + cfg.bias_rw**2 * self.dt / 12.0)
            elif f.kind == "scale_factor":
                gain = np.ones(4) if gain is None else gain
                gain[f.gyro] *= 1.0 + f.magnitude
            elif f.kind == "spikes":
                hit = u[self._spikes.index(i)] < f.rate_hz * self.dt
                spikes = np.zeros((self.batch, 4)) if spikes is None else spikes
                spikes[:, f.gyro] += np.where(hit, f.magnitude, 0.0)
            elif f.kind == "stuck":
                active_stuck.append((i, f.gyro))
        rate = self.ideal(omega) if gain is None else self.ideal(omega) * gain
        s = rate + self._bias + sigma * z[0] + extra
        if spikes is not None:
            s = s + spikes
        for i, g in active_stuck:
            if i not in self._stuck:
                self._stuck[i] = s[:, g].copy()
            s[:, g] = self._stuck[i]
        if cfg.resolution > 0.0:
            s = np.round(s / cfg.resolution) * cfg.resolution
        sat = np.abs(s) >= cfg.full_scale
        s = np.clip(s, -cfg.full_scale, cfg.full_scale)
        status = (sat.astype(np.int64) * (GYRO_SATURATED << np.arange(4))).sum(axis=-1)
        self._bias = self._bias + self._rw_step * z[1]
        return s, status
