"""Scenario loader: bundled files, units, and clear rejection of bad input."""

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from replay import scenario as sc
from replay.scenario import ScenarioError, bundled_scenarios, load_scenario

DEG = math.pi / 180
STATIC = Path(__file__).resolve().parents[1] / "scenarios" / "static.toml"


def _write(tmp_path, text, name="case.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def _variant(tmp_path, old, new):
    text = STATIC.read_text()
    assert old in text, old
    return _write(tmp_path, text.replace(old, new, 1))


def _error(path):
    with pytest.raises(ScenarioError) as e:
        load_scenario(path)
    return str(e.value)


def test_bundled_scenarios_load_with_the_seed_settings():
    assert {"static", "spin_40rpm"} <= set(bundled_scenarios())
    for name in ("static", "spin_40rpm"):
        s = load_scenario(name)
        assert s.name == name and s.path is not None and s.duration_s == 100.0
        g = s.gyro
        assert g.rate_hz == 10 and g.layout == "tetra_z"
        assert math.isclose(g.full_scale, 300 * DEG) and math.isclose(g.noise, 0.01 * g.full_scale)
        assert math.isclose(g.bias_sigma, 0.5 * DEG) and math.isclose(g.bias_rw, 0.05 * DEG)
        assert math.isclose(g.resolution, 300 / 32768 * DEG) and g.scale_factor_sigma == 0 and g.misalignment_sigma == 0
        assert math.isclose(g.dt, 0.1) and math.isclose(g.sigma_v, g.noise * math.sqrt(0.1))
        assert s.acs.rate_hz == 1 and math.isclose(s.acs.sun_sigma, 0.02) and math.isclose(s.acs.mag_sigma, 0.02)
        assert np.array_equal(s.acs.sun_ref, [1, 0, 0]) and np.array_equal(s.acs.mag_ref, [0, 1, 0])
        assert math.isclose(s.filter.initial_attitude_sigma, 5 * DEG) and s.filter.nis_gate == 16.27
        assert np.allclose(s.filter.initial_bias_sigma, np.sqrt(0.75) * g.bias_sigma)
        assert set(s.sections) == {"link", "onboard", "monitor", "expect"}
    assert load_scenario("static").motion.kind == "static" and load_scenario("static").seed == 1
    spin = load_scenario("spin_40rpm").motion
    assert spin.kind == "spin" and math.isclose(spin.spin_rate, 40 * 2 * math.pi / 60)
    assert np.array_equal(spin.spin_axis, [0, 0, 1])


def test_bundled_files_state_every_parameter():
    for name in ("static", "spin_40rpm"):
        data = tomllib.loads((STATIC.parent / f"{name}.toml").read_text())
        for section, fields in sc._SCHEMA.items():
            given = {k for k in data[section]}
            for field, (units, _p, _d) in fields.items():
                if field in ("segments", "faults"):  # empty lists of tables; none in the nominal scenarios
                    continue
                keys = {field} if units is None else {f"{field}_{u}" for u in units}
                assert given & keys, f"{name}: {section}.{field} not stated"


def test_load_by_path_str_and_path(tmp_path):
    p = _write(tmp_path, STATIC.read_text())
    assert load_scenario(p).name == "static"
    assert load_scenario(str(p)).path == p
    assert load_scenario("static.toml").name == "static"  # no such file here: the bundled one


def test_minimal_file_uses_defaults(tmp_path):
    s = load_scenario(_write(tmp_path, "[scenario]\nduration_s = 5\n", "mini.toml"))
    assert s.name == "mini" and s.duration_s == 5.0 and s.seed == 0 and s.motion.kind == "static"
    assert s.gyro.noise == sc.GyroConfig().noise


def test_unknown_key_with_wrong_unit_suffix(tmp_path):
    msg = _error(_variant(tmp_path, "duration_s = 100.0", "duration_ms = 100000"))
    assert "case.toml" in msg and "scenario.duration_ms" in msg and "duration_s" in msg
    assert "units are part of the key name" in msg
    msg = _error(_variant(tmp_path, "noise_dps = 3.0", "noise_degps = 3.0"))
    assert "gyro.noise_degps" in msg and "noise_dps" in msg
    msg = _error(_variant(tmp_path, "rate_hz = 10.0", "rate_dps = 10.0"))
    assert "gyro.rate_dps" in msg and "rate_hz" in msg
    msg = _error(_variant(tmp_path, "noise_dps = 3.0", "noise = 3.0"))
    assert "gyro.noise" in msg and "noise_dps" in msg


def test_unknown_key_and_section(tmp_path):
    msg = _error(_variant(tmp_path, "nis_gate = 16.27", "nis_gat = 16.27"))
    assert "filter.nis_gat" in msg and "did you mean 'nis_gate'" in msg
    msg = _error(_variant(tmp_path, "[gyro]", "[gyros]"))
    assert "[gyros]" in msg and "did you mean [gyro]" in msg


def _without_reserved(text):
    """The file's text with the reserved sections (added by later issues) removed."""
    out, skip = [], False
    for line in text.splitlines():
        if line.startswith("["):
            skip = line.strip("[] ").split(".")[0] in sc.RESERVED_SECTIONS
        if not skip:
            out.append(line)
    return "\n".join(out) + "\n"


def test_reserved_sections_are_kept_raw(tmp_path):
    base = _without_reserved(STATIC.read_text())
    assert load_scenario(_write(tmp_path, base)).sections == {k: {} for k in sc.RESERVED_SECTIONS}
    p = _write(tmp_path, base + '\n[monitor]\nanything = 3\n[expect]\nverdict = "pass"\n')
    s = load_scenario(p)
    assert s.sections["monitor"] == {"anything": 3} and s.sections["expect"] == {"verdict": "pass"}
    assert s.sections["link"] == {}


@pytest.mark.parametrize(
    "old,new,key,what",
    [
        ("rate_hz = 10.0", 'rate_hz = "ten"', "gyro.rate_hz", "expected a number"),
        ("rate_hz = 10.0", "rate_hz = true", "gyro.rate_hz", "expected a number"),
        ("seed = 1", "seed = 1.5", "scenario.seed", "expected an integer"),
        ("noise_dps = 3.0", "noise_dps = -3.0", "gyro.noise_dps", "≥ 0"),
        ("sun_sigma_deg = 1.1459155902616465", "sun_sigma_deg = -1", "acs.sun_sigma_deg", "≥ 0"),
        ("rate_hz = 1.0", "rate_hz = 0", "acs.rate_hz", "> 0"),
        ("duration_s = 100.0", "duration_s = -1", "scenario.duration_s", "> 0"),
        ("initial_attitude = [0.0, 0.0, 0.0, 1.0]", "initial_attitude = [0.0, 0.0, 0.5, 1.0]",
         "motion.initial_attitude", "unit quaternion"),
        ("sun_ref = [1.0, 0.0, 0.0]", "sun_ref = [1.0, 0.0]", "acs.sun_ref", "list of 3"),
        ("mag_ref = [0.0, 1.0, 0.0]", "mag_ref = [1.0, 0.0, 0.0]", "acs.mag_ref", "parallel"),
        ('kind = "static"', 'kind = "spinning"', "motion.kind", "did you mean 'spin'"),
        ('layout = "tetra_z"', 'layout = "cube"', "gyro.layout", "tetra_z"),
        ("outages_s = []", "outages_s = [[10, 5]]", "acs.outages_s[0]", "start < end"),
        ('initial_bias_sigma_dps = "auto"', 'initial_bias_sigma_dps = "big"', "filter.initial_bias_sigma_dps", "auto"),
    ],
)
def test_bad_values(tmp_path, old, new, key, what):
    msg = _error(_variant(tmp_path, old, new))
    assert key in msg and what in msg, msg


FAULT = '\n[[gyro.faults]]\nkind = "{kind}"\ngyro = {gyro}\nstart_s = 50.0\n{extra}\n'


def _fault_file(tmp_path, kind="bias_step", gyro=1, extra="magnitude_dps = 2.0"):
    text = STATIC.read_text().replace("[acs]", FAULT.format(kind=kind, gyro=gyro, extra=extra) + "\n[acs]")
    return _write(tmp_path, text)


def test_faults(tmp_path):
    f = load_scenario(_fault_file(tmp_path)).gyro.faults
    assert len(f) == 1 and f[0].kind == "bias_step" and f[0].gyro == 1 and f[0].start_s == 50.0
    assert math.isinf(f[0].duration_s) and math.isclose(f[0].magnitude, 2 * DEG)
    f = load_scenario(_fault_file(tmp_path, "noise_burst", 3, "multiplier = 4\nduration_s = 5")).gyro.faults[0]
    assert f.magnitude == 4.0 and f.duration_s == 5.0
    assert load_scenario(_fault_file(tmp_path, "stuck", 0, "")).gyro.faults[0].kind == "stuck"
    msg = _error(_fault_file(tmp_path, gyro=4))
    assert "gyro.faults[0].gyro" in msg and "0..3" in msg
    msg = _error(_fault_file(tmp_path, kind="stuk", extra=""))
    assert "gyro.faults[0].kind" in msg and "stuck" in msg
    msg = _error(_fault_file(tmp_path, "stuck", 0, "magnitude_dps = 1"))
    assert "gyro.faults[0]" in msg
    msg = _error(_fault_file(tmp_path, extra="magnitude_ms = 1"))
    assert "gyro.faults[0].magnitude_ms" in msg and "magnitude_dps" in msg


def test_new_fault_kinds(tmp_path):
    f = load_scenario(_fault_file(tmp_path, "ramp", 1, "magnitude_dps = 9.0\nramp_s = 90.0")).gyro.faults[0]
    assert f.kind == "ramp" and math.isclose(f.magnitude, 9 * DEG) and f.ramp_s == 90.0
    f = load_scenario(_fault_file(tmp_path, "scale_factor", 2, "scale_error = 0.2\nduration_s = 5")).gyro.faults[0]
    assert f.kind == "scale_factor" and f.magnitude == 0.2 and f.duration_s == 5.0
    f = load_scenario(_fault_file(tmp_path, "spikes", 3, "magnitude_dps = -30.0\nrate_hz = 1.0")).gyro.faults[0]
    assert f.kind == "spikes" and math.isclose(f.magnitude, -30 * DEG) and f.rate_hz == 1.0
    for kind, extra, words in (
        ("ramp", "magnitude_dps = 9.0", "ramp_s"),  # no ramp time
        ("ramp", "ramp_s = 10.0", "magnitude_dps"),
        ("ramp", "magnitude_dps = 9.0\nramp_s = 0.0", "ramp_s"),
        ("bias_step", "magnitude_dps = 1.0\nramp_s = 3.0", "no multiplier, ramp_s"),
        ("scale_factor", "magnitude_dps = 1.0", "scale_error"),
        ("spikes", "magnitude_dps = 1.0", "rate_hz"),
        ("spikes", "magnitude_dps = 1.0\nrate_hz = 20.0", "gyro rate"),  # more than one per sample
        ("stuck", "scale_error = 0.1", "none of"),
    ):
        msg = _error(_fault_file(tmp_path, kind, 0, extra))
        assert "gyro.faults[0]" in msg and words in msg, (kind, extra, msg)


def test_profile_motion(tmp_path):
    seg = '\n[[motion.segments]]\nstart_s = {t}\nrate_dps = [0.0, 0.0, {r}]\n'
    text = STATIC.read_text().replace('kind = "static"', 'kind = "profile"')
    ok = text.replace("[gyro]", seg.format(t=0, r=10) + seg.format(t=20, r=-5) + "\n[gyro]")
    m = load_scenario(_write(tmp_path, ok)).motion
    assert [s[0] for s in m.segments] == [0.0, 20.0] and math.isclose(m.segments[1][1][2], -5 * DEG)
    bad = text.replace("[gyro]", seg.format(t=5, r=10) + "\n[gyro]")
    assert "motion.segments" in _error(_write(tmp_path, bad))
    assert "motion.segments" in _error(_write(tmp_path, text))  # profile without segments


def test_unknown_name_syntax_error_and_missing_file(tmp_path):
    msg = _error("no_such_scenario")
    assert "no_such_scenario" in msg and "static" in msg
    msg = _error(_write(tmp_path, "[scenario\nx = 1"))
    assert "case.toml" in msg and "TOML" in msg
    assert "cannot read" in _error(tmp_path / "missing.toml")


def test_layouts_alternative_units_and_duplicates(tmp_path):
    s = load_scenario(_variant(tmp_path, 'layout = "tetra_z"', 'layout = "tetra_cube"'))
    assert s.gyro.geometry.W.shape == (4, 3) and np.allclose(s.filter.initial_bias_sigma, np.sqrt(0.75) * s.gyro.bias_sigma)
    rows = "[[0, 0, 2], [1, 0, 0], [0, 1, 0], [1, 1, 1]]"
    s = load_scenario(_variant(tmp_path, 'layout = "tetra_z"', f"layout = {rows}"))
    w = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0], [1, 1, 1] / np.sqrt(3)])
    assert np.allclose(s.gyro.layout, w)
    # a non-regular layout: the auto initial bias σ follows sqrt(diag((WᵀW)⁻¹))
    assert np.allclose(s.filter.initial_bias_sigma, np.sqrt(np.diag(np.linalg.inv(w.T @ w))) * s.gyro.bias_sigma)
    assert "gyro.layout" in _error(_variant(tmp_path, 'layout = "tetra_z"', "layout = [[0, 0, 1], [0, 0, 1], [0, 0, 1], [1, 0, 0]]"))
    s = load_scenario(_variant(tmp_path, "noise_dps = 3.0", "noise_rad_s = 0.05"))
    assert s.gyro.noise == 0.05
    s = load_scenario(_variant(tmp_path, "spin_rate_rpm = 0.0", "spin_rate_dps = 240.0"))
    assert math.isclose(s.motion.spin_rate, 240 * DEG)
    msg = _error(_variant(tmp_path, "noise_dps = 3.0", "noise_dps = 3.0\nnoise_rad_s = 0.05"))
    assert "gyro.noise_rad_s" in msg and "twice" in msg
    s = load_scenario(_variant(tmp_path, 'initial_bias_sigma_dps = "auto"', "initial_bias_sigma_dps = [0.1, 0.2, 0.3]"))
    assert np.allclose(s.filter.initial_bias_sigma, np.array([0.1, 0.2, 0.3]) * DEG)
    s = load_scenario(_variant(tmp_path, "outages_s = []", "outages_s = [[10, 20], [30.5, 31]]"))
    assert s.acs.outages == ((10.0, 20.0), (30.5, 31.0))


def test_fault_duration_inf_and_configs_are_read_only(tmp_path):
    f = load_scenario(_fault_file(tmp_path, extra="magnitude_dps = 1\nduration_s = inf")).gyro.faults[0]
    assert math.isinf(f.duration_s)
    s = load_scenario("static")
    with pytest.raises(ValueError):
        s.acs.sun_ref[0] = 2.0
    with pytest.raises(Exception):
        s.gyro.noise = 1.0  # frozen
