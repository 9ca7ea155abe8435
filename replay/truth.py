"""Truth motion: the true attitude and body rate of the simulated spacecraft.

The true attitude is ``q_true(t) = R(t) ⊗ q0`` (scalar-last, docs/design.md §3), with ``R(0) = identity`` and ``q0`` the
initial attitude (inertial → body). The body rate ω(t) (rad/s, body frame) is piecewise constant, so ``R(t)`` is
exact: over a segment of constant ω starting at ``t_k``, ``R(t) = rotation_quaternion(ω (t − t_k)) ⊗ R(t_k)``
(the solution of ``q̇ = ½ Ξ(q) ω``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gse.estimation import quaternion as quat

from .scenario import MotionConfig


@dataclass(frozen=True, eq=False)
class Motion:
    """Piecewise-constant body rate: ``starts`` (K,) segment start times (s, first 0, increasing), ``rates`` (K, 3)
    body rates (rad/s), ``rot_starts`` (K, 4) the rotation ``R`` at each segment start."""

    starts: np.ndarray
    rates: np.ndarray
    rot_starts: np.ndarray

    @classmethod
    def piecewise(cls, starts, rates) -> "Motion":
        """From segment start times (s; the first must be 0) and body rates (rad/s, (K, 3))."""
        starts = np.asarray(starts, dtype=float).reshape(-1)
        rates = np.asarray(rates, dtype=float).reshape(-1, 3)
        if len(starts) == 0 or len(starts) != len(rates):
            raise ValueError("need one body rate per segment start and at least one segment")
        if starts[0] != 0.0 or np.any(np.diff(starts) <= 0):
            raise ValueError("segment starts must begin at 0 s and increase strictly")
        rot = [quat.IDENTITY.copy()]
        for k in range(1, len(starts)):
            rot.append(quat.multiply(quat.rotation_quaternion(rates[k - 1] * (starts[k] - starts[k - 1])), rot[-1]))
        return cls(starts, rates, np.array(rot))

    @classmethod
    def static(cls) -> "Motion":
        return cls.piecewise([0.0], [[0.0, 0.0, 0.0]])

    @classmethod
    def spin(cls, axis, rate_rad_s: float) -> "Motion":
        axis = np.asarray(axis, dtype=float)
        return cls.piecewise([0.0], [axis / np.linalg.norm(axis) * rate_rad_s])

    @classmethod
    def from_config(cls, cfg: MotionConfig) -> "Motion":
        if cfg.kind == "static":
            return cls.static()
        if cfg.kind == "spin":
            return cls.spin(cfg.spin_axis, cfg.spin_rate)
        if cfg.kind == "profile":
            return cls.piecewise([s[0] for s in cfg.segments], [s[1] for s in cfg.segments])
        raise ValueError(f"unknown motion kind {cfg.kind!r}")

    def _segment(self, t):
        t = np.asarray(t, dtype=float)
        if np.any(t < 0):
            raise ValueError(f"time must be ≥ 0 s, got {t}")
        return np.searchsorted(self.starts, t, side="right") - 1

    def body_rate(self, t: float) -> np.ndarray:
        """True body rate (3,) (rad/s, body frame) at time ``t`` (s); at a segment boundary the new segment's.
        An array of times (N,) gives (N, 3)."""
        return self.rates[self._segment(t)].copy()

    def rotation(self, t: float) -> np.ndarray:
        """Quaternion ``R(t)`` (4,) with ``q_true(t) = R(t) ⊗ q0``; exact for the piecewise-constant rate.
        An array of times (N,) gives (N, 4)."""
        k = self._segment(t)
        dt = (np.asarray(t, dtype=float) - self.starts[k])[..., None]
        return quat.multiply(quat.rotation_quaternion(self.rates[k] * dt), self.rot_starts[k])

    def attitude(self, t: float, q0: np.ndarray) -> np.ndarray:
        """True attitude ``R(t) ⊗ q0``: ``q0`` (4,) or (B, 4) → same shape (for an array of times (N,) and q0 (4,):
        (N, 4))."""
        return quat.multiply(self.rotation(t), q0)
