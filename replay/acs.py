"""ACS model: Sun and magnetometer body vectors with noise, TRIAD to a quaternion and its covariance.

Per measurement and run, each body vector ``b = A(q_true) r`` is turned by a small random rotation
``δ ~ N(0, σ² I₃)`` (the QUEST measurement model: σ per transverse axis), then
``q_m = triad(b_sun, b_mag, sun_ref, mag_ref)`` (Sun the anchor) and
``R = triad_covariance(b_sun, b_mag, sun_sigma, mag_sigma)`` from the measured vectors (rad², full angle, body frame,
for the error ``error_angle_vector(q_true, q_m)``).
"""

from __future__ import annotations

import numpy as np

from gse.estimation import quaternion as quat
from gse.estimation.triad import triad, triad_covariance

from .scenario import AcsConfig


class AcsModel:
    """The simulated ACS for B runs."""

    def __init__(self, cfg: AcsConfig, rng: np.random.Generator, batch: int):
        self.cfg = cfg
        self.rng = rng
        self.batch = int(batch)

    def times(self, duration_s: float) -> np.ndarray:
        """Measurement times ``k / rate_hz`` (s), k ≥ 1, up to and including ``duration_s``, without those inside an
        outage (``start_s ≤ t < end_s``)."""
        n = int(np.floor(duration_s * self.cfg.rate_hz + 1e-9))
        t = np.arange(1, n + 1) / self.cfg.rate_hz
        keep = np.ones(t.shape, dtype=bool)
        for a, b in self.cfg.outages:
            keep &= ~((t >= a) & (t < b))
        return t[keep]

    def vectors(self, q_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Measured body-frame unit vectors (B, 3) of the Sun and the field for true attitudes ``q_true``."""
        q_true = np.broadcast_to(np.asarray(q_true, dtype=float), (self.batch, 4))
        a = quat.attitude_matrix(q_true)
        z = self.rng.standard_normal((2, self.batch, 3))
        out = []
        for r, sig, zz in ((self.cfg.sun_ref, self.cfg.sun_sigma, z[0]), (self.cfg.mag_ref, self.cfg.mag_sigma, z[1])):
            b = a @ r
            turn = quat.attitude_matrix(quat.rotation_quaternion(sig * zz))
            out.append(np.einsum("bij,bj->bi", turn, b))
        return out[0], out[1]

    def measure(self, q_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(q_m (B, 4) with q4 ≥ 0, R (B, 3, 3) rad²)`` for true attitudes ``q_true`` (B, 4) (or (4,))."""
        b_sun, b_mag = self.vectors(q_true)
        q_m = triad(b_sun, b_mag, self.cfg.sun_ref, self.cfg.mag_ref)
        r = triad_covariance(b_sun, b_mag, self.cfg.sun_sigma, self.cfg.mag_sigma)
        return q_m, r
