"""The seed paper's Monte Carlo study (issue 2): consistency and accuracy against theory, with fixed seeds.

Bounds: NEES inside the two-sided 95 % χ² bounds for N = 100 runs (DESIGN §5); steady attitude RMS within 10 % of
Farrenkopf's bound per axis (static) and on the spin axis (spin); convergence within a few seconds; bias variance
lower at rest than under spin on the transverse axes.
"""

import json
import subprocess
import sys

import numpy as np
import pytest

from replay.montecarlo import centred_rms, convergence_time, nees_bounds, run_study, smoothing_window
from replay.scenario import load_scenario


@pytest.fixture(scope="module")
def studies():
    return {name: run_study(load_scenario(name), 100, seed=12345).summary for name in ("static", "spin_40rpm")}


def test_nees_bounds_match_design_table():
    np.testing.assert_allclose(nees_bounds(50, 6), [5.08, 7.00], atol=0.01)
    np.testing.assert_allclose(nees_bounds(50, 3), [2.36, 3.72], atol=0.01)
    np.testing.assert_allclose(nees_bounds(100, 6), [5.34, 6.70], atol=0.01)
    np.testing.assert_allclose(nees_bounds(100, 3), [2.54, 3.50], atol=0.01)


@pytest.mark.parametrize("name", ["static", "spin_40rpm"])
def test_nees_inside_bounds(studies, name):
    s = studies[name]
    lo, hi = s["nees_bounds_95"]
    assert lo <= s["nees_mean"] <= hi
    lo3, hi3 = s["nees_attitude_bounds_95"]
    assert lo3 <= s["nees_attitude_mean"] <= hi3


def test_static_attitude_matches_farrenkopf_per_axis(studies):
    s = studies["static"]
    for rms, bound in zip(s["attitude_rms_deg"], s["farrenkopf_attitude_deg"]):
        assert abs(rms / bound - 1.0) < 0.10
    np.testing.assert_allclose(s["dlqe_attitude_deg"], s["farrenkopf_attitude_deg"], rtol=1e-9)


def test_spin_axis_matches_farrenkopf_and_transverse_is_no_worse(studies):
    s = studies["spin_40rpm"]
    z = 2
    assert abs(s["attitude_rms_deg"][z] / s["farrenkopf_attitude_deg"][z] - 1.0) < 0.10
    for ax in (0, 1):
        assert s["attitude_rms_deg"][ax] <= 1.10 * s["farrenkopf_attitude_deg"][ax]


def test_bias_variance_lower_at_rest_than_under_spin(studies):
    rest, spin = studies["static"]["bias_rms_dps"], studies["spin_40rpm"]["bias_rms_dps"]
    for ax in (0, 1):
        assert rest[ax] < spin[ax]
    # the spin axis keeps the static (Farrenkopf) bias accuracy
    assert abs(spin[2] / studies["spin_40rpm"]["farrenkopf_bias_dps"][2] - 1.0) < 0.15


def test_converges_in_a_few_seconds(studies):
    for s in studies.values():
        assert 0.0 < s["convergence_time_s"] <= 10.0
        assert 0.0 < s["convergence_time_filter_s"] <= 10.0
        # the seed's gain for these settings (DESIGN §5: about 0.55 for σ_n 1.15° and 3 °/s per sample)
        assert all(0.45 < g < 0.60 for g in s["farrenkopf_gain"])


def test_summary_params_are_si_body_equivalents(studies):
    p = studies["static"]["params"]
    # 3 °/s per 10 Hz sample per sensor → σ_v = 3°·√0.1 per √s, × 0.866 after W⁺
    np.testing.assert_allclose(p["sigma_v"], np.radians(3.0) * np.sqrt(0.1) * np.sqrt(0.75), rtol=1e-12)
    np.testing.assert_allclose(p["sigma_u"], np.radians(0.05) * np.sqrt(0.75), rtol=1e-12)
    assert p["gyro_rate_hz"] == 10.0 and p["acs_rate_hz"] == 1.0
    np.testing.assert_allclose(p["acs_sigma_rad"], 0.02, rtol=1e-3)


def test_convergence_helpers():
    t = np.arange(10.0)
    rms = np.array([5, 3, 1.2, 1.05, 1.0, 1.08, 0.95, 1.0, 1.02, 1.0])
    assert convergence_time(t, rms, 1.0) == 3.0
    assert np.isnan(convergence_time(t, np.r_[rms[:-1], 2.0], 1.0))
    assert smoothing_window(300) == 3 and smoothing_window(3000) == 1
    np.testing.assert_allclose(centred_rms(np.array([1.0, 4.0, 1.0]), 3), np.sqrt([2.5, 2.0, 2.5]))


def test_montecarlo_command(tmp_path):
    out = tmp_path / "mc"
    cmd = [sys.executable, "-m", "gse.cli", "montecarlo", "static", "--runs", "20", "--out", str(out), "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode in (0, 1), r.stderr
    s = json.loads((out / "summary.json").read_text())
    for key in ("runs", "duration_s", "params", "nees_mean", "nees_bounds_95", "attitude_rms_deg", "bias_rms_dps",
                "farrenkopf_attitude_deg", "farrenkopf_bias_dps", "dlqe_attitude_deg", "convergence_time_s", "verdict"):
        assert key in s
    assert s["runs"] == 20 and len(s["attitude_rms_deg"]) == 3
    assert r.returncode == (0 if s["verdict"] == "pass" else 1)
    for png in ("bias_error.png", "quaternion_error.png", "attitude_error.png", "nees.png"):
        assert (out / png).stat().st_size > 10_000
    # a non-empty output directory is refused without --force
    r2 = subprocess.run(cmd, capture_output=True, text=True)
    assert r2.returncode == 2 and "--force" in r2.stderr and len(r2.stderr.strip().splitlines()) == 1
    r3 = subprocess.run(cmd + ["--force", "--no-plots"], capture_output=True, text=True)
    assert r3.returncode in (0, 1)
    bad = subprocess.run([sys.executable, "-m", "gse.cli", "montecarlo", str(tmp_path / "nope.toml"), "--out",
                          str(tmp_path / "x")], capture_output=True, text=True)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
