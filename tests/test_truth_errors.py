"""A replay's errors against the truth (replay/truth_errors.py, docs/replay.md): the onboard and the reference
attitude and bias errors in summary.json, the filters' own covariance beside them, and [expect] bounds on them.

The nominal bounds come from docs/design.md §5, not from a run: Farrenkopf's steady state for the scenario's
sensors (σ_n = 0.02 rad per axis from TRIAD with orthogonal references and 0.02 rad per vector, σ_v and σ_u the
body-frame densities, 0.866 × the sensor's for the tetrahedron, T = 1 s) gives the per-axis attitude σ after and
before an update and the bias σ. A consistent filter's error angle φ then has E[φ²] between 3σ_post² and 3σ_pre²,
and φ²/σ_pre² is at most χ²(3) distributed, so over the 401 estimates of 40 s the largest φ stays below
√χ²(3)(1 − 1e-6) · σ_pre (P ≈ 4e-4 of a false failure per run). The RMS over 40 s (about 20 error correlation
times per axis, 60 in all) may exceed √3 σ_pre by its sampling spread: 1.5 × is χ²(60)/60 at about 1e-6.
"""

import json
import math
import tomllib

import numpy as np
import pytest
from scipy import stats

from gse.cli.commands import main as gse_main
from gse.estimation.steady_state import farrenkopf
from gse.reporting.terminal import truth_lines
from replay.scenario import ScenarioError, load_scenario, parse_scenario
from replay.scenario_sections import expectation
from replay.session import replay_scenario
from replay.truth_errors import TRUTH_BOUNDS, body_bias_through, check_truth_bounds, sensor_bias_history


DEG = math.pi / 180
P = 1e-6
CHI2_3 = stats.chi2.isf(P, 3)  # 30.66: the 1e-6 point of χ²(3)
SOURCES = ("onboard", "reference")


def _scenario(base: str, **changes):
    """A bundled scenario's TOML with tables' keys replaced (``{"scenario": {"duration_s": 60}}``), parsed."""
    data = tomllib.loads(load_scenario(base).path.read_text(encoding="utf-8"))
    for table, keys in changes.items():
        data.setdefault(table, {}).update(keys)
    return parse_scenario(data, f"{base} (test)")


def _steady(scn):
    """Farrenkopf's per-axis steady state for the scenario's sensors (docs/design.md §5)."""
    g = scn.gyro
    f = g.geometry.rate_noise_factor()[0]
    return farrenkopf(0.02, g.sigma_v * f, g.bias_rw * f, 1.0 / scn.acs.rate_hz)


@pytest.fixture(scope="module")
def nominal(tmp_path_factory):
    root = tmp_path_factory.mktemp("truth")
    runs = {}
    for seed in (1, 2):
        scn = _scenario("static", scenario={"duration_s": 60.0}, expect={"after_s": 20.0})
        runs[seed] = replay_scenario(scn, root / f"static-{seed}", seed=seed, write_report=False)
    return runs


def test_nominal_static_errors_are_within_the_steady_state_covariance(nominal):
    scn = _scenario("static")
    ss = _steady(scn)
    sig_pre, sig_post = math.sqrt(ss.attitude_var_pre) / DEG, ss.attitude_sigma_post / DEG
    bias_sig = ss.bias_sigma_post / DEG
    for seed, res in nominal.items():
        tr = res.summary["truth"]
        assert res.exit_code == 0 and tr["after_s"] == 20.0
        for src in SOURCES:
            b = tr[src]
            assert b["estimates"] == 401 and b["invalid"] == 0  # 20.0 s to 60.0 s, (seed, src)
            a, s = b["attitude_error_deg"], b["attitude_sigma_deg"]
            assert a["max"] <= math.sqrt(CHI2_3) * sig_pre, (seed, src, a)
            assert a["rms"] <= 1.5 * math.sqrt(3) * sig_pre, (seed, src, a)
            assert 20.0 <= a["max_at_s"] <= 60.0 and a["last"] <= a["max"]
            # the filter's own σ is the steady one: between √3 σ_post and √3 σ_pre (10 % for the time-varying P)
            for v in (s["at_max"], s["last"]):
                assert 0.9 * math.sqrt(3) * sig_post <= v <= 1.1 * math.sqrt(3) * sig_pre, (seed, src, s)
            # and the errors are within a few of its own σ: φ²/(trace P/3) is χ²(3)
            assert b["attitude_error_nsigma_max"] <= math.sqrt(CHI2_3 / 3), (seed, src, b)
            assert b["overconfident_s"] == 0.0
            be, bs = b["bias_error_dps"], b["bias_sigma_dps"]
            # the bias has not fully settled by 20 s (initial σ 0.433 °/s per axis): judged against its own σ
            assert be["max"] <= math.sqrt(CHI2_3 / 3) * max(bs["at_max"], math.sqrt(3) * bias_sig), (seed, src, be)
            assert be["last"] <= math.sqrt(CHI2_3 / 3) * bs["last"], (seed, src, be, bs)
            assert 0.9 * math.sqrt(3) * bias_sig <= bs["last"] <= 1.5 * math.sqrt(3) * bias_sig, (seed, src, bs)
        # the two filters run the same model on the same inputs: the same errors to well within their σ
        on, ref = tr["onboard"]["attitude_error_deg"], tr["reference"]["attitude_error_deg"]
        assert abs(on["rms"] - ref["rms"]) < 0.05 * sig_post
        assert res.summary["expectation"]["truth_exceeded"] == {}
        assert len(truth_lines(res.summary)) == 2 and "truth, onboard (from 20 s)" in truth_lines(res.summary)[0]


def test_summary_json_holds_the_truth(nominal):
    res = nominal[1]
    on_disk = json.loads((res.out_dir / "summary.json").read_text())
    assert on_disk["truth"] == res.summary["truth"]
    assert set(on_disk["truth"]) >= {"after_s", "system_id", "onboard", "reference"}


def test_an_exceeded_bound_fails_the_expectation_with_its_reason(tmp_path, capsys):
    text = load_scenario("static").path.read_text(encoding="utf-8").replace("duration_s = 100.0", "duration_s = 40.0")
    text += "after_s = 10.0\nreference_attitude_error_max_deg = 0.01\nonboard_bias_error_rms_dps = 10.0\n"
    path = tmp_path / "tight.toml"
    path.write_text(text, encoding="utf-8")
    out = tmp_path / "run"
    code = gse_main(["replay", str(path), "--out", str(out), "--no-report"])
    printed = capsys.readouterr().out
    s = json.loads((out / "summary.json").read_text())
    e = s["expectation"]
    assert code == 1 and s["verdict"] == "pass" and e["matched"] is False and e["checked"] is True
    assert e["truth_bounds"] == {"reference_attitude_error_max_deg": 0.01, "onboard_bias_error_rms_dps": 10.0}
    x = e["truth_exceeded"]
    assert list(x) == ["reference_attitude_error_max_deg"]  # the loose bias bound holds
    assert x["reference_attitude_error_max_deg"]["value"] == s["truth"]["reference"]["attitude_error_deg"]["max"]
    assert x["reference_attitude_error_max_deg"]["at_s"] >= 10.0
    assert "expectation did NOT match" in printed and "truth bound exceeded: reference_attitude_error_max_deg" in printed
    assert "truth, reference (from 10 s): attitude error max" in printed


def test_an_onboard_filter_far_off_while_claiming_to_be_right(tmp_path):
    """The bit flip turns q̂ by 180° and the payload's covariance stays small: "100° off while claiming 1°"."""
    scn = _scenario("onboard_bit_flip", scenario={"duration_s": 45.0}, expect={"after_s": 20.0})
    res = replay_scenario(scn, tmp_path / "flip", seed=1, write_report=False)
    on, ref = res.summary["truth"]["onboard"], res.summary["truth"]["reference"]
    assert on["attitude_error_deg"]["max"] > 100.0 and on["attitude_sigma_deg"]["at_max"] < 5.0
    assert on["overconfident_s"] >= 10.0 and on["attitude_error_nsigma_max"] > 20.0
    assert ref["attitude_error_deg"]["max"] < math.sqrt(CHI2_3) * math.sqrt(_steady(scn).attitude_var_pre) / DEG
    assert ref["overconfident_s"] == 0.0


def test_expect_keys_are_parsed_strictly(tmp_path):
    exp = expectation(_scenario("static", expect={"after_s": 5.0, "onboard_attitude_error_max_deg": 3.0,
                                                  "reference_bias_error_last_dps": 0.5}))
    assert exp.after_s == 5.0
    assert dict(exp.truth_bounds) == {"onboard_attitude_error_max_deg": 3.0, "reference_bias_error_last_dps": 0.5}
    assert len(TRUTH_BOUNDS) == 12 and expectation(load_scenario("static")).truth_bounds == ()
    for bad in ({"onboard_attitude_error_max_dps": 1.0}, {"reference_attitude_error_max_deg": -1.0},
                {"after_s": "soon"}):
        with pytest.raises(ScenarioError) as err:
            expectation(_scenario("static", expect=bad))
        assert "[expect]" in str(err.value) and next(iter(bad)) in str(err.value)


def test_check_truth_bounds_without_anything_to_check():
    bounds = (("onboard_attitude_error_max_deg", 1.0),)
    assert check_truth_bounds(None, bounds) == {"onboard_attitude_error_max_deg": {"value": None, "limit": 1.0,
                                                                                   "at_s": None}}
    truth = {"onboard": {"attitude_error_deg": {"max": 0.5, "max_at_s": 3.0}}}
    assert check_truth_bounds(truth, bounds) == {}
    assert check_truth_bounds(truth, (("onboard_attitude_error_max_deg", 0.4),))[
        "onboard_attitude_error_max_deg"] == {"value": 0.5, "limit": 0.4, "at_s": 3.0}


def test_true_bias_through_the_gyros_in_use():
    scn = load_scenario("static")
    W = scn.gyro.geometry.W
    b_s = sensor_bias_history(scn, 3, 50)
    assert b_s.shape == (50, 4) and np.all(np.abs(np.diff(b_s, axis=0)) < 6 * scn.gyro.bias_rw * 0.32)
    all4 = body_bias_through(W, b_s, np.full(50, 0b1111))
    assert np.allclose(all4, b_s @ np.linalg.pinv(W).T)
    no2 = body_bias_through(W, b_s, np.full(50, 0b1011))  # gyro 2 excluded: the three others solve exactly
    assert np.allclose(no2 @ W[[0, 1, 3]].T, b_s[:, [0, 1, 3]])
    assert not np.allclose(no2, all4)
