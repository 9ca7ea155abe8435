"""Steady-state accuracy of the attitude/bias filter: Farrenkopf's closed form and a discrete Riccati check.

Single-axis static model between attitude updates every ``T`` seconds: ``θ̇ = −Δb − n_v``, ``ḃ = n_u``, measured
``θ + n`` with ``n ~ N(0, σ_n²)``. σ_v (rad/√s), σ_u (rad/s^{3/2}), σ_n (rad), T (s). For a static body the
3-axis filter decouples into three such axes; under a spin it still holds for the spin axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SteadyState:
    """Per-axis steady-state variances (rad², rad²/s²) and gain."""

    attitude_var_post: float  # after an update
    attitude_var_pre: float  # just before an update
    bias_var_post: float  # after an update
    gain: float  # steady attitude gain K_θ
    xi: float | None = None  # Farrenkopf's ξ

    @property
    def attitude_sigma_post(self) -> float:
        return math.sqrt(self.attitude_var_post)

    @property
    def bias_sigma_post(self) -> float:
        return math.sqrt(self.bias_var_post)


def farrenkopf(sigma_n: float, sigma_v: float, sigma_u: float, T: float) -> SteadyState:
    """Farrenkopf's steady state (docs/design.md §5).

    ``S_v = σ_v √T / σ_n``, ``S_u = σ_u T^{3/2} / σ_n``; ``ξ > 1`` solves ``ξ + 1/ξ = S_u/2 + √(4 + S_v² + S_u²/12)``.
    Attitude variance after an update ``σ_n² (1 − ξ⁻²)``, before it ``σ_n² (ξ² − 1)``; bias variance after an update
    ``(σ_n²/T²) S_u (ξ − 1/ξ − S_u/2)``; gain ``1 − ξ⁻²``.
    """
    sv = sigma_v * math.sqrt(T) / sigma_n
    su = sigma_u * T**1.5 / sigma_n
    c = su / 2.0 + math.sqrt(4.0 + sv * sv + su * su / 12.0)
    xi = (c + math.sqrt(c * c - 4.0)) / 2.0
    return SteadyState(
        attitude_var_post=sigma_n**2 * (1.0 - xi**-2),
        attitude_var_pre=sigma_n**2 * (xi**2 - 1.0),
        bias_var_post=(sigma_n**2 / T**2) * su * (xi - 1.0 / xi - su / 2.0),
        gain=1.0 - xi**-2,
        xi=xi,
    )


def discrete_model(sigma_v: float, sigma_u: float, T: float) -> tuple[np.ndarray, np.ndarray]:
    """Transition Φ and exact discrete process noise Q over T of the single-axis error model (state [θ, b])."""
    phi = np.array([[1.0, -T], [0.0, 1.0]])
    q = np.array(
        [
            [sigma_v**2 * T + sigma_u**2 * T**3 / 3.0, -(sigma_u**2) * T**2 / 2.0],
            [-(sigma_u**2) * T**2 / 2.0, sigma_u**2 * T],
        ]
    )
    return phi, q


def dlqe_steady_state(sigma_n: float, sigma_v: float, sigma_u: float, T: float) -> SteadyState:
    """The same steady state from the discrete Riccati equation, solved by python-control's ``dlqe``.

    ``dlqe`` returns the predictor gain ``L = Φ K`` and the covariance ``P⁻`` before the update; the covariance after
    the update is ``P⁺ = P⁻ − P⁻Hᵀ(HP⁻Hᵀ + σ_n²)⁻¹HP⁻`` and the filter gain ``K = P⁻Hᵀ(HP⁻Hᵀ + σ_n²)⁻¹``.
    """
    import control

    phi, q = discrete_model(sigma_v, sigma_u, T)
    H = np.array([[1.0, 0.0]])
    _L, p_pre, _E = control.dlqe(phi, np.eye(2), H, q, np.array([[sigma_n**2]]))
    p_pre = np.asarray(p_pre)
    s = (H @ p_pre @ H.T).item() + sigma_n**2
    k = (p_pre @ H.T) / s
    p_post = p_pre - k @ H @ p_pre
    return SteadyState(
        attitude_var_post=float(p_post[0, 0]),
        attitude_var_pre=float(p_pre[0, 0]),
        bias_var_post=float(p_post[1, 1]),
        gain=float(k[0, 0]),
    )


def steady_gain_matrix(sigma_n: float, sigma_v: float, sigma_u: float, T: float) -> np.ndarray:
    """Constant 6×3 gain ``K = [K_θ I; K_b I]`` of the static-body steady state (per axis, from ``dlqe``), the
    precomputed gain an embedded filter may use instead of propagating P (rad/rad for attitude, 1/s for bias)."""
    import control

    phi, q = discrete_model(sigma_v, sigma_u, T)
    H = np.array([[1.0, 0.0]])
    _L, p_pre, _E = control.dlqe(phi, np.eye(2), H, q, np.array([[sigma_n**2]]))
    p_pre = np.asarray(p_pre)
    k = (p_pre @ H.T) / ((H @ p_pre @ H.T).item() + sigma_n**2)
    return np.vstack([k[0, 0] * np.eye(3), k[1, 0] * np.eye(3)])
