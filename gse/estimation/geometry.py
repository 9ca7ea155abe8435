"""Tetrahedral gyro geometry: sense axes, body-rate solution, parity, and the 3-gyro fallback.

``W`` is the 4×3 matrix whose rows are the unit sense axes (body frame); the four readings are ``s = W ω`` (+
noise, bias). Body rate ``u = W⁺ s`` with ``W⁺ = (WᵀW)⁻¹Wᵀ``; for a regular tetrahedron ``WᵀW = (4/3) I`` and
``W⁺ = ¾ Wᵀ``. The parity vector ``v`` (1×4, unit norm) spans the left null space of W (``v W = 0``); the residual
``e = v s`` is N(0, σ²) for healthy gyros of noise σ and moves by ±f/2 when one gyro is off by f.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gse.estimation import quaternion as quat

_C = 2.0 * np.sqrt(2.0) / 3.0

#: ``h1 = [0, 0, 1]``, ``h2..h4 = [(2√2/3) cos α, (2√2/3) sin α, −1/3]``, α = 0°, 120°, 240°.
TETRA_Z = np.array(
    [[0.0, 0.0, 1.0]]
    + [[_C * np.cos(a), _C * np.sin(a), -1.0 / 3.0] for a in np.radians([0.0, 120.0, 240.0])]
)
#: The four ``(±1, ±1, ±1)/√3`` with an even number of minus signs.
TETRA_CUBE = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float) / np.sqrt(3.0)

LAYOUTS = {"tetra_z": TETRA_Z, "tetra_cube": TETRA_CUBE}

#: χ²(1) thresholds for the normalised parity residual e²/σ² at false-alarm probabilities 1e-3, 1e-4, 1e-6.
PARITY_CHI2_1 = {1e-3: 10.83, 1e-4: 15.14, 1e-6: 23.93}


def layout_axes(layout: str | np.ndarray) -> np.ndarray:
    """The 4×3 sense-axis matrix of a named layout (``tetra_z``, ``tetra_cube``) or an explicit matrix (rows
    normalised)."""
    if isinstance(layout, str):
        try:
            w = LAYOUTS[layout]
        except KeyError:
            raise ValueError(f"unknown gyro layout {layout!r}; known: {', '.join(LAYOUTS)} or an explicit 4x3 matrix")
    else:
        w = np.asarray(layout, dtype=float)
    if w.shape != (4, 3):
        raise ValueError(f"gyro axes must be a 4x3 matrix, got shape {w.shape}")
    n = np.linalg.norm(w, axis=1, keepdims=True)
    if np.any(n < 1e-9):
        raise ValueError("gyro axes must be non-zero vectors")
    w = w / n
    if np.linalg.matrix_rank(w, tol=1e-6) < 3:
        raise ValueError("gyro axes do not span 3-D space")
    return w.copy()


def misaligned(axes: np.ndarray, angles_rad: np.ndarray) -> np.ndarray:
    """Rotate each sense axis by a small rotation vector (4×3 array, rad, body frame): the true axes of a
    misaligned unit."""
    angles_rad = np.asarray(angles_rad, dtype=float)
    rot = quat.attitude_matrix(quat.rotation_quaternion(angles_rad))  # (4,3,3) frame rotations
    # A(q) maps by the inverse rotation; the axis itself rotates by Aᵀ.
    return np.einsum("kji,kj->ki", rot, axes)


@dataclass(frozen=True)
class Geometry:
    """A 4-gyro unit: sense axes ``W`` (4×3, body frame), its pseudo-inverse and parity vector."""

    W: np.ndarray

    @classmethod
    def from_layout(cls, layout: str | np.ndarray = "tetra_z") -> "Geometry":
        return cls(layout_axes(layout))

    @property
    def pinv(self) -> np.ndarray:
        """``W⁺ = (WᵀW)⁻¹Wᵀ`` (3×4)."""
        return np.linalg.solve(self.W.T @ self.W, self.W.T)

    @property
    def parity(self) -> np.ndarray:
        """Unit parity vector ``v`` (4,) with ``v W = 0``, sign chosen so that its largest entry is positive
        (``½[1, 1, 1, 1]`` for a regular tetrahedron)."""
        u, _, _ = np.linalg.svd(self.W)
        v = u[:, 3]
        return v if v[np.argmax(np.abs(v))] > 0 else -v

    def body_rate(self, s: np.ndarray, exclude: int | None = None) -> np.ndarray:
        """Body rate (rad/s) from readings ``s`` (..., 4). With ``exclude = i`` the rate comes from the other three
        gyros only (``W₃⁻¹``), the fallback after gyro i is isolated as faulty."""
        s = np.asarray(s, dtype=float)
        if exclude is None:
            return s @ self.pinv.T
        keep = [k for k in range(4) if k != exclude]
        return s[..., keep] @ np.linalg.inv(self.W[keep]).T

    def parity_residual(self, s: np.ndarray) -> np.ndarray:
        """``e = v s`` (rad/s) for readings (..., 4)."""
        return np.asarray(s, dtype=float) @ self.parity

    def rate_noise_factor(self, exclude: int | None = None) -> np.ndarray:
        """Per-axis body-rate noise σ for unit per-gyro noise: ``sqrt(diag((WᵀW)⁻¹))`` (0.866 for a regular
        tetrahedron with four gyros)."""
        w = self.W if exclude is None else self.W[[k for k in range(4) if k != exclude]]
        return np.sqrt(np.diag(np.linalg.inv(w.T @ w)))

    def isolate(self, s: np.ndarray, predicted_rate: np.ndarray) -> np.ndarray:
        """Per-gyro residuals ``s_i − h_iᵀ(ω̂ + b̂)`` (..., 4): with ``predicted_rate = ω̂ + b̂`` from the reference
        filter, the faulty gyro is the one with the largest |residual| (parity alone detects, cannot isolate)."""
        return np.asarray(s, dtype=float) - np.asarray(predicted_rate, dtype=float) @ self.W.T
