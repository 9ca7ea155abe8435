"""Tetrahedral geometry: both layouts, W⁺, parity, the 3-gyro fallback (docs/design.md §6)."""

import numpy as np
import pytest

from gse.estimation.geometry import LAYOUTS, Geometry, layout_axes, misaligned


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_regular_tetrahedron_properties(layout):
    g = Geometry.from_layout(layout)
    np.testing.assert_allclose(g.W.T @ g.W, 4 / 3 * np.eye(3), atol=1e-14)
    np.testing.assert_allclose(g.pinv, 0.75 * g.W.T, atol=1e-14)
    np.testing.assert_allclose(g.parity, 0.5 * np.ones(4), atol=1e-14)
    np.testing.assert_allclose(g.parity @ g.W, 0.0, atol=1e-14)
    np.testing.assert_allclose(g.rate_noise_factor(), np.sqrt(0.75), atol=1e-14)
    cosines = (g.W @ g.W.T)[np.triu_indices(4, 1)]
    np.testing.assert_allclose(np.degrees(np.arccos(cosines)), 109.4712206, atol=1e-6)


def test_explicit_matrix_and_bad_layouts():
    w = layout_axes(2.0 * LAYOUTS["tetra_cube"])
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), 1.0)
    with pytest.raises(ValueError, match="unknown gyro layout"):
        layout_axes("pyramid")
    with pytest.raises(ValueError, match="4x3"):
        layout_axes(np.eye(3))
    with pytest.raises(ValueError, match="span"):
        layout_axes([[1, 0, 0], [1, 0, 0], [0, 1, 0], [0, 1, 0]])


def test_stuck_gyro_detected_by_parity_and_recovered_by_three_gyros():
    rng = np.random.default_rng(3)
    g = Geometry.from_layout("tetra_z")
    sigma = 0.01
    omega = np.array([0.1, -0.2, 0.7])
    n = 2000
    s = omega @ g.W.T + sigma * rng.standard_normal((n, 4))
    e = g.parity_residual(s)
    # healthy: e ~ N(0, σ²); the χ²(1) 1e-4 threshold 15.14 is crossed about 0.2 times in 2000 samples
    assert np.sum(e**2 / sigma**2 > 15.14) <= 3
    # gyro 2 stuck at 0.5 rad/s: parity moves by (0.5 − h2·ω)/2, far beyond the threshold
    s_bad = s.copy()
    s_bad[:, 2] = 0.5
    e_bad = g.parity_residual(s_bad)
    np.testing.assert_allclose(np.mean(e_bad), 0.5 * (0.5 - g.W[2] @ omega), atol=5 * sigma / np.sqrt(n))
    assert np.all(e_bad**2 / sigma**2 > 15.14)
    # isolation against a reference prediction picks gyro 2; the 3-gyro solution recovers the rate
    res = g.isolate(s_bad, omega)
    assert np.all(np.argmax(np.abs(res), axis=1) == 2)
    rate3 = g.body_rate(s_bad, exclude=2)
    np.testing.assert_allclose(np.mean(rate3, axis=0), omega, atol=5 * sigma * 2 / np.sqrt(n))
    # the 4-gyro solution is biased by the stuck gyro
    assert np.linalg.norm(np.mean(g.body_rate(s_bad), axis=0) - omega) > 0.1


def test_misalignment_rotates_axes_by_the_given_angle():
    g = Geometry.from_layout("tetra_cube")
    ang = np.zeros((4, 3))
    ang[1] = [0.0, 0.0, 0.01]
    w = misaligned(g.W, ang)
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), 1.0)
    np.testing.assert_allclose(w[[0, 2, 3]], g.W[[0, 2, 3]])
    np.testing.assert_allclose(np.arccos(np.clip(w[1] @ g.W[1], -1, 1)),
                               0.01 * np.linalg.norm(np.cross([0, 0, 1], g.W[1])), rtol=1e-4)  # first order in the angle
