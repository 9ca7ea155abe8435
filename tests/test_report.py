"""The HTML run report (gse/reporting/report.py): on a synthetic MCAP written with the real recorder — verdict, flags,
embedded PNGs, min/max decimation keeping spikes with bounded state, escaping of hostile log text, truncated logs,
several payloads."""

from __future__ import annotations

import base64
import math
import re

import numpy as np
import pytest

from decoders.samples import OnboardEstimate
from gse.reporting import report as R
from gse.recording.recorder import Recorder

T0 = 1_765_000_000_000_000_000  # ns, ground clock
DEG = math.pi / 180.0
HOSTILE = "<script>alert('x')</script>&<img src=x onerror=alert(1)>"


def _cov(att_sigma: float, bias_sigma: float) -> tuple[float, ...]:
    """21-number upper triangle of diag(att², att², att², b², b², b²)."""
    c = [0.0] * 21
    for k in R.ATT_DIAG:
        c[k] = att_sigma ** 2
    for k in R.BIAS_DIAG:
        c[k] = bias_sigma ** 2
    return tuple(c)


def write_run(path, *, seconds=180.0, systems=(1,), spike_at=None, hostile=True, chunk_interval_s=1.0):
    """A synthetic 10 Hz run per payload: onboard + reference estimate + metrics; a bias error with
    BIAS_DIVERGENCE raised at 1/3 of the run and cleared at 1/2, a GYRO_FAULT raised at 5/6 and never cleared,
    the comparison suspended over 1/9..5/36 of the run, link stats at 1 Hz with growing counters."""
    rng = np.random.default_rng(3)
    rec = Recorder(path, transport="mavlink", chunk_interval_s=chunk_interval_s)
    n = int(round(seconds * 10))
    q = (0.0, 0.0, 0.0, 1.0)
    lost = crc = skipped = rej = 0
    t1, t2, t3 = 1.0 + round(seconds / 3), 1.0 + round(seconds / 2), 1.0 + round(seconds * 5 / 6)
    s1, s2 = 1.0 + seconds / 9, 1.0 + seconds * 5 / 36
    for i in range(n):
        t_ns = T0 + i * 100_000_000
        tu = 1_000_000 + i * 100_000
        ts = tu * 1e-6
        for sid in systems:
            b_onb = 0.01 * DEG + (0.05 * DEG if t1 <= ts < t2 else 0.0)
            rec.sample(OnboardEstimate(sid, tu, q, (b_onb, -0.02 * DEG, 0.0), _cov(1e-3, 1e-4), 15, 0), t_ns)
            rec.reference({"system_id": sid, "time_us": tu, "q": list(q), "bias": [0.01 * DEG, -0.02 * DEG, 0.0],
                           "cov": list(_cov(1e-3, 2e-4)), "nis": 3.0}, t_ns)
            angle = 0.02 + 0.005 * rng.standard_normal()
            if spike_at is not None and i == spike_at:
                angle = 42.0
            rec.metrics({"system_id": sid, "time_us": tu, "diff_angle_deg": angle,
                         "att_d2": float(rng.chisquare(3)), "bias_diff_dps": [b_onb / DEG - 0.01, 0.0, 0.0],
                         "bias_diff_norm_dps": abs(b_onb / DEG - 0.01),
                         "bias_d2": 40.0 if t1 <= ts < t2 else float(rng.chisquare(3)),
                         "sigma_ratio": [1.0] * 6, "ref_nis": 3.0, "parity_dps": 0.0, "parity_chi2": 1.0,
                         "suspended": s1 <= ts < s2, "flags": []}, t_ns)
            for t_ev, flag, kind in ((t1, "BIAS_DIVERGENCE", "raise"), (t2, "BIAS_DIVERGENCE", "clear"),
                                     (t3, "GYRO_FAULT", "raise")):
                if abs(ts - t_ev) < 1e-9:
                    msg = f"{flag} {kind}" + (f" {HOSTILE}" if hostile else "")
                    rec.event({"time_us": tu, "time_s": ts, "flag": flag, "name": flag, "kind": kind,
                               "message": msg, "evidence": {"bias_d2": 40.0, "note": HOSTILE if hostile else ""},
                               "system_id": sid}, t_ns)
        if i % 10 == 0:
            lost += int(rng.integers(0, 3))
            crc += int(i % 50 == 0)
            skipped += 17 * int(i % 50 == 0)
            rej += int(i % 70 == 0)
            rec.link_stats({"bytes_in": 100 * i, "bytes_skipped": skipped, "crc_failures": crc,
                            "lost_packets": lost, "rejected": {"quaternion_norm": rej, HOSTILE: 1},
                            "counts": {"OnboardEstimate": i}}, t_ns)
    rec.close()
    return path


def summary(verdict="fail"):
    return {
        "verdict": verdict,
        "scenario": "bias_step <b>static</b>",
        "counts": {"OnboardEstimate": 1800, "GyroSample": 18000},
        "link": {"crc_failures": 4, "bytes_skipped": 68, "lost_packets": 170, "rejected": {"quaternion_norm": 3}},
        "flags": [{"name": "BIAS_DIVERGENCE", "raised_s": 60.0, "cleared_s": 90.0, "evidence": {"bias_d2": 40.0}},
                  {"name": "GYRO_FAULT", "raised_s": 150.0, "cleared_s": None, "evidence": {"x": HOSTILE}}],
        "metrics": {"diff_angle_deg": {"max": 0.05, "p95": 0.03, "rms": 0.02},
                    "bias_diff_dps": {"max": 0.05, "p95": 0.05, "rms": 0.02}},
        "thresholds": {"ATTITUDE_DIVERGENCE": {"threshold": 14.16, "persistence_s": 3.0},
                       "bias_divergence": {"threshold": 14.16, "min_diff_rad": 0.0}},
        "outputs": {"mcap": "run.mcap", "summary": "summary.json"},
        "source": {"spec": "bias.tlog", "transport": "mavlink"},
        "fail_on": ["ATTITUDE_DIVERGENCE", "BIAS_DIVERGENCE", "COVARIANCE_MISMATCH", "GYRO_FAULT"],
        "payloads": {"1": {"verdict": verdict, "metrics": {"diff_angle_deg": {"max": 0.05, "p95": 0.03, "rms": 0.02}},
                           "reference": {"initialised": True, "acs_used": 180, "gaps": {}}}},
    }


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    return write_run(d / "run.mcap", spike_at=777)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """20 s, two payloads (system ids 1 and 7)."""
    return write_run(tmp_path_factory.mktemp("small") / "two.mcap", seconds=20.0, systems=(1, 7), hostile=False)


def _pngs(text: str) -> list[bytes]:
    return [base64.b64decode(m) for m in re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", text)]


# -- the report ---------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rendered(run, tmp_path_factory):
    """The report of the synthetic run, written once for the tests that only read it."""
    s = summary("fail")
    s["scenario"] = HOSTILE
    out = R.write_report(run, s, tmp_path_factory.mktemp("out") / "report.html")
    return out, out.read_text(encoding="utf-8")


def test_report_has_verdict_flags_and_pngs(rendered):
    out, text = rendered
    assert out.name == "report.html" and out.exists()
    assert not (out.parent / "report.html.tmp").exists()
    assert "class='verdict fail'" in text and ">FAIL<" in text
    for flag in ("BIAS_DIVERGENCE", "GYRO_FAULT"):
        assert flag in text
    assert "still raised" in text  # GYRO_FAULT never cleared
    pngs = _pngs(text)
    assert len(pngs) >= 4  # attitude, bias, flags, link
    for png in pngs:
        assert png.startswith(b"\x89PNG\r\n\x1a\n")
    # self-contained: no external references, no scripts
    assert not re.search(r"(src|href)=['\"](?!data:)", text)
    assert "<link" not in text and "<script" not in text
    # the largest difference angle (the one-sample spike) is reported; metrics and counts tables present
    assert "42°" in text
    assert "p95" in text and "GyroSample" in text and "quaternion_norm" in text
    assert "bias.tlog" in text and "Verdict for this payload" in text and "acs_used" in text
    assert "plot failed" not in text
    assert out.stat().st_size < 3_000_000


def test_hostile_strings_are_escaped(rendered):
    _, text = rendered
    assert "<script" not in text and "<img src=x" not in text
    assert "&lt;script&gt;alert(&#x27;x&#x27;)&lt;/script&gt;" in text  # event message / scenario, escaped
    assert "onerror" in text  # present, but only as inert escaped text
    for m in re.finditer(r"onerror", text):
        assert "&lt;img src=x " in text[max(0, m.start() - 20):m.start()]


def test_pass_verdict_and_mathtext_safe_labels(tmp_path):
    """A short run; a rejected-value reason with matplotlib mathtext ($...$) must not break the plot."""
    p = tmp_path / "short.mcap"
    with Recorder(p, transport="mavlink") as rec:
        for i in range(50):
            tu = i * 100_000
            rec.sample(OnboardEstimate(1, tu, (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), _cov(1e-3, 1e-4), 15, 0),
                       T0 + tu * 1000)
            rec.link_stats({"lost_packets": i, "crc_failures": 0, "bytes_skipped": 0,
                            "rejected": {"$\\frac{bad$": i, "_under": 1}}, T0 + tu * 1000)
        rec.event({"time_us": 1000, "flag": "$x^$", "kind": "raise", "message": "m"}, T0)
    text = R.write_report(p, summary("pass"), tmp_path / "r.html", max_points=100).read_text()
    assert "class='verdict pass'" in text and ">PASS<" in text
    assert "plot failed" not in text
    assert len(_pngs(text)) >= 3  # bias, flags, link


def test_truncated_mcap_still_reports(tmp_path):
    full = write_run(tmp_path / "full.mcap", seconds=20.0, hostile=False)
    cut = tmp_path / "cut.mcap"
    data = full.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    text = R.write_report(cut, summary(), tmp_path / "r.html").read_text()
    assert "truncated" in text
    assert len(_pngs(text)) >= 3
    assert "BIAS_DIVERGENCE" in text


def test_empty_summary_and_cut_to_header(run, tmp_path):
    cut = tmp_path / "head.mcap"
    cut.write_bytes(run.read_bytes()[:200])
    text = R.write_report(cut, {}, tmp_path / "r.html").read_text()
    assert "UNKNOWN" in text and "no estimates" in text.lower()


def test_several_payloads_get_sections(small_run, tmp_path):
    text = R.write_report(small_run, summary(), tmp_path / "r.html", max_points=200).read_text()
    assert "Payload system_id 1" in text and "Payload system_id 7" in text
    assert "plot failed" not in text
    assert len(_pngs(text)) == 2 * 4 + 1  # per payload: attitude, bias, health, flags; the link once


# -- covariance layout --------------------------------------------------------------------------------------------


def test_upper_triangle_diagonal_indices():
    m = np.arange(36).reshape(6, 6)
    m = m + m.T
    packed = m[np.triu_indices(6)]  # row-major upper triangle
    for i in range(6):
        assert packed[R.upper_index(i, i)] == m[i, i]
    assert tuple(R.upper_index(i, i) for i in range(3)) == R.ATT_DIAG
    assert tuple(R.upper_index(i, i) for i in range(3, 6)) == R.BIAS_DIAG == (15, 18, 20)


# -- decimation ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n,where", [(100_000, 54_321), (100_000, 0), (100_000, 99_999), (5, 2)])
def test_decimation_keeps_single_sample_spike(n, where):
    rng = np.random.default_rng(0)
    v = rng.standard_normal(n) * 0.01
    v[where] = 1000.0
    t = np.arange(n) * 0.1
    td, vd = R.decimate(t, v, max_points=100)
    assert len(vd) <= 2 * 100 + 2
    assert vd.max() == 1000.0
    assert td[np.argmax(vd)] == pytest.approx(t[where])
    # a negative spike survives too, and the overall minimum is exact
    v[where] = -1000.0
    td, vd = R.decimate(t, v, max_points=100)
    assert vd.min() == -1000.0 and vd.max() == pytest.approx(v.max())
    assert np.all(np.diff(td) >= 0)  # time order kept


def test_decimation_small_series_is_exact():
    t = np.arange(10.0)
    v = np.sin(t)
    td, vd = R.decimate(t, v, max_points=100)
    np.testing.assert_array_equal(td, t)
    np.testing.assert_array_equal(vd, v)


def test_decimator_skips_non_finite():
    d = R.MinMaxDecimator(10)
    for i, x in enumerate([1.0, None, float("nan"), float("inf"), "x", 2.0]):
        d.add(i, x)
    t, v = d.series()
    assert list(v) == [1.0, 2.0] and d.skipped == 4


def test_decimator_state_is_bounded():
    d = R.MinMaxDecimator(max_points=64, block=256)
    sizes = []
    for k in range(400_000):
        d.add(k * 0.1, math.sin(k))
        if k in (10_000, 399_999):
            sizes.append(d.state_size())
    bound = 7 * 64 + 7 + 2 * 256
    assert max(sizes) <= bound
    assert len(d.buckets()) <= 64 + 1
    assert d.count == 400_000
    b = d.buckets()
    assert b[:, 0].sum() == 400_000  # every sample accounted for in exactly one bucket


def test_intervals_bounded():
    iv = R.Intervals(cap=8)
    for k in range(100):
        iv.on(2.0 * k)
        iv.off(2.0 * k + 1.0)
    iv.on(500.0)
    spans = iv.spans(600.0)
    assert len(spans) == 9 and spans[-1] == (500.0, 600.0, True)
    assert spans[0][0] == 0.0 and spans[-2][1] == 199.0


@pytest.mark.parametrize("n,mp,block", [(1, 4, 3), (7, 4, 3), (1000, 10, 7), (12_345, 64, 1024), (3000, 5, 1)])
def test_decimator_buckets_match_brute_force(n, mp, block):
    rng = np.random.default_rng(n)
    t = np.cumsum(rng.random(n)) + 1.0
    v = rng.standard_normal(n)
    d = R.MinMaxDecimator(mp, block=block)
    d.extend(t, v)
    b = d.buckets()
    assert len(b) <= (mp - mp % 2) + 1 and b[:, 0].sum() == n
    for n_b, tf, tl, vmin, tmin, vmax, tmax in b:
        sel = (t >= tf) & (t <= tl)
        assert sel.sum() == n_b
        assert vmin == v[sel].min() and vmax == v[sel].max()
        assert t[sel][np.argmin(v[sel])] == tmin and t[sel][np.argmax(v[sel])] == tmax
    assert np.all(b[1:, 1] > b[:-1, 2])  # buckets are disjoint and in time order


def test_malformed_fields_do_not_break_the_report(tmp_path):
    """A log is untrusted: wrong types and missing fields are skipped, never raised."""
    p = tmp_path / "junk.mcap"
    with Recorder(p, transport="mavlink") as rec:
        for i in range(30):
            tu = i * 100_000
            t = T0 + tu * 1000
            rec.reference({"time_us": tu, "system_id": [1], "q": [0, 0, 0, 1], "bias": "x", "cov": None}, t)
            rec.reference({"time_us": tu, "system_id": 2, "q": [0, 0, 0, 1], "bias": [1e-3, None, "y"],
                           "cov": [None] * 21, "nis": "n"}, t)
            rec.metrics({"time_us": tu, "system_id": 2, "diff_angle_deg": "big", "att_d2": -1.0,
                         "bias_diff_dps": {"a": 1}, "sigma_ratio": "bad", "suspended": "yes", "flags": 5}, t)
            rec.link_stats({"lost_packets": "many", "rejected": ["not", "a", "dict"], "crc_failures": None}, t)
        rec.event({"time_us": 5, "flag": 123, "kind": None, "message": None, "evidence": [1, {"x": None}]}, T0)
        rec.event({"time_s": "later", "flag": "STALE_DATA", "kind": "clear"}, T0)
    text = R.write_report(p, {"verdict": ["fail"], "flags": "none", "metrics": [1], "counts": {"x": None},
                              "thresholds": {"ATTITUDE_DIVERGENCE": 3}, "payloads": {"2": "?"}},
                          tmp_path / "r.html").read_text()
    assert "plot failed" not in text
    assert "Payload system_id 2" in text


def test_collector_memory_does_not_grow_with_log_length(monkeypatch):
    """The whole accumulator (every series, flags, events, link), not just one decimator. The caps on kept events
    and intervals are lowered so that both runs are past them."""
    import tracemalloc

    monkeypatch.setattr(R, "MAX_EVENTS_SHOWN", 10)
    monkeypatch.setattr(R, "MAX_INTERVALS", 8)

    def held(n):
        tracemalloc.start()
        c = R._Collector(max_points=100)
        cov = list(_cov(1e-3, 1e-4))
        for i in range(n):
            tu = i * 100_000
            c.take("/payload/estimate", T0 + tu, {"system_id": 1, "time_us": tu, "q": [0, 0, 0, 1],
                                                  "bias": [1e-4, 0.0, -1e-4], "cov": cov})
            c.take("/monitor/metrics", T0 + tu, {"system_id": 1, "time_us": tu, "diff_angle_deg": 0.01 * (i % 7),
                                                 "att_d2": 1.0 + i % 5, "suspended": i % 20 < 5,
                                                 "sigma_ratio": [1.0] * 6})
            if i % 10 == 0:
                c.take("/monitor/events", T0 + tu, {"time_us": tu, "flag": "LINK_DEGRADED", "system_id": 1,
                                                    "kind": "raise" if i % 20 == 0 else "clear", "message": "m"})
            if i % 5 == 0:
                c.take("/link/stats", T0 + tu, {"lost_packets": i, "crc_failures": 0, "rejected": {"r": i}})
        for d in [*c.payloads[1].series.values(), *c.link.values()]:
            d.buckets()  # flush the pending blocks (bounded by ``block`` anyway)
        size, _ = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return size

    small, big = held(800), held(8_000)
    assert big < 1.1 * small + 20_000, (small, big)


def test_gaps_break_the_line():
    t = np.array([0.0, 0.1, 0.2, 0.3, 10.0, 10.1, 10.2])
    v = np.arange(7.0)
    tg, vg = R._gapped(t, v)
    assert len(tg) == 8 and np.isnan(tg[4]) and np.isnan(vg[4])
    np.testing.assert_array_equal(tg[~np.isnan(tg)], t)
    t2, v2 = R._gapped(t[:4], v[:4])
    assert len(t2) == 4


# -- the head: expectation, log replay check, third verdict (issue 13) ------------------------------------------


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """20 s, one payload: enough for a page, quick to render."""
    return write_run(tmp_path_factory.mktemp("short") / "run.mcap", seconds=20.0, hostile=False)


@pytest.fixture(scope="module")
def head_log(tmp_path_factory):
    """A complete log without a message (the recorder opened and closed): the page's head is the summary's and
    the log's path, whatever the log holds (write_report puts nothing read from it there but a truncation or
    parse warning, which neither log has), and a log with nothing to plot renders without drawing a figure. The
    tests of the head's texts use it; what depends on the plotted data uses ``short_run``."""
    p = tmp_path_factory.mktemp("head") / "run.mcap"
    Recorder(p, transport="mavlink").close()
    return p


def _head(text: str) -> str:
    """The page from its title to the flags table: the head the tests read."""
    return text[: text.index("<h2>Flags</h2>")]


EXPECT_FAILED = {"expected_verdict": "pass", "verdict": "pass", "expected_flags": ["GYRO_FAULT"],
                 "absent_flags": ["ATTITUDE_DIVERGENCE", "STALE_DATA"], "raised_flags": ["BIAS_DIVERGENCE", "STALE_DATA"],
                 "missing": ["GYRO_FAULT"], "unexpected": ["STALE_DATA"], "fault_start_s": 30.0,
                 "latency_s": {"BIAS_DIVERGENCE": 12.300000000000001}, "latency_limit_s": 5.0,
                 "too_late": {"BIAS_DIVERGENCE": 12.300000000000001}, "matched": False}


def test_failed_expectation_is_the_headline_not_a_green_pass(head_log, tmp_path):
    s = summary("pass")
    s["expectation"] = EXPECT_FAILED
    s["replay"] = {"scenario": "gyro_stuck", "link": "udp", "payload_error": None, "stimulator_error": None}
    text = R.write_report(head_log, s, tmp_path / "r.html").read_text()
    head = _head(text)
    assert "class='verdict pass'" not in head  # no big green PASS
    assert "<span class='verdict fail'>EXPECTATION NOT MATCHED</span>" in head
    assert "<title>gse report: EXPECTATION NOT MATCHED (station PASS)</title>" in head
    assert "station verdict <span class='verdict small pass'>PASS</span>" in head
    assert "missing (expected, never raised): GYRO_FAULT" in head
    assert "unexpected (raised, must stay clear): STALE_DATA" in head
    assert "BIAS_DIVERGENCE raised 12.3 s after the fault start (limit 5 s)" in head
    assert "replay.scenario" in head and "gyro_stuck" in head


def test_matched_expectation_of_a_failing_scenario(head_log, tmp_path):
    s = summary("fail")
    s["expectation"] = dict(EXPECT_FAILED, expected_verdict="fail", verdict="fail", missing=[], unexpected=[],
                            too_late={}, matched=True)
    head = _head(R.write_report(head_log, s, tmp_path / "r.html").read_text())
    assert "<span class='verdict pass'>EXPECTATION MATCHED</span>" in head
    assert "station verdict <span class='verdict small fail'>FAIL</span>" in head
    assert "latency from the fault start: BIAS_DIVERGENCE 12.3 s" in head
    s["replay"] = {"payload_error": "RuntimeError('payload thread died')", "stimulator_error": None}
    head = _head(R.write_report(head_log, s, tmp_path / "r2.html").read_text())
    assert "<span class='verdict fail'>REPLAY ERROR</span>" in head and "payload thread died" in head


REASONS = [{"reason": "little_telemetry", "message": "only 12 s of telemetry <b>heard</b>"},
           {"reason": "interrupted", "message": "the run was stopped before its end"}]


def test_inconclusive_verdict_has_its_own_colour_and_its_reasons(short_run, tmp_path):
    s = summary("inconclusive")
    s["verdict_reasons"] = REASONS
    s["stopped_by_user"] = True
    text = R.write_report(short_run, s, tmp_path / "r.html").read_text()
    head = _head(text)
    assert "<span class='verdict inconclusive'>INCONCLUSIVE</span>" in head
    css = re.search(r"\.inconclusive\{background:(#[0-9a-f]{6})\}", text).group(1)
    for other in ("pass", "fail", "unknown"):
        assert css != re.search(rf"\.{other}\{{background:(#[0-9a-f]{{6}})\}}", text).group(1)
    assert "<code>little_telemetry</code>: only 12 s of telemetry &lt;b&gt;heard&lt;/b&gt;" in head
    assert "<code>interrupted</code>: the run was stopped before its end" in head
    assert "Stopped by user" in head
    assert "Verdict for this payload: <span class='verdict small inconclusive'>" in text


def test_inconclusive_replay_is_not_said_to_match(head_log, tmp_path):
    s = summary("inconclusive")
    s["verdict_reasons"] = [{"reason": "no_telemetry", "message": "nothing was heard"}]
    for matched in (True, False):
        s["expectation"] = dict(EXPECT_FAILED, verdict="inconclusive", matched=matched)
        head = _head(R.write_report(head_log, s, tmp_path / "r.html").read_text())
        assert "<span class='verdict inconclusive'>EXPECTATION NOT CHECKED</span>" in head
        assert "MATCHED" not in head
        assert "<code>no_telemetry</code>: nothing was heard" in head


CHECK = {"log": "in/run.mcap", "recorded_result": True, "recorded_verdict": "pass", "verdict": "pass",
         "same_verdict": True, "same_flags": True, "tolerance_rad": 1e-9, "compared": 991, "unmatched": 0,
         "max_attitude_diff_rad": 0.0, "max_bias_diff_rad_s": 0.0, "worst_time_s": None, "reproduced": True}


def test_log_replay_shows_reproduced_or_not(head_log, tmp_path):
    s = summary("pass")
    s["replay_check"] = CHECK
    head = _head(R.write_report(head_log, s, tmp_path / "r.html").read_text())
    assert "<span class='verdict pass'>REPRODUCED</span>" in head and "991 reference estimates compared" in head
    s["replay_check"] = dict(CHECK, reproduced=False, same_flags=False, max_attitude_diff_rad=2.5e-6)
    head = _head(R.write_report(head_log, s, tmp_path / "r.html").read_text())
    assert "<span class='verdict fail'>NOT REPRODUCED</span>" in head
    assert "largest attitude difference 2.5e-06 rad (tolerance 1e-09 rad)" in head and "same flags: False" in head
    for check in (dict(CHECK, recorded_result=False, recorded_verdict=None, reproduced=False, note="lost in a cut"),
                  {k: v for k, v in CHECK.items() if k != "recorded_result"} | {"recorded_verdict": None,
                                                                                "reproduced": False}):
        s["replay_check"] = check
        head = _head(R.write_report(head_log, s, tmp_path / "r.html").read_text())
        assert "<span class='verdict inconclusive'>LOG REPLAY NOT CHECKED</span>" in head
        assert ("lost in a cut" if "note" in check else "its gse.result record") in head
        assert "REPRODUCED" not in head


def test_old_and_partial_summaries_render(short_run, tmp_path):
    texts = []
    for s in ({"verdict": "pass", "expectation": {"matched": False}}, {"verdict": "fail", "replay_check": {}},
              {"expectation": {}, "verdict_reasons": "x"}, {"verdict": "inconclusive", "verdict_reasons": [None, 3]}):
        texts.append(R.write_report(short_run, s, tmp_path / f"r{len(texts)}.html").read_text())
        assert "plot failed" not in texts[-1] and "</html>" in texts[-1]
    assert "EXPECTATION NOT MATCHED" in _head(texts[0])  # the first summary's page


def test_flag_evidence_numbers_are_rounded(head_log, tmp_path):
    s = summary("pass")
    s["flags"] = [{"name": "STALE_DATA", "raised_s": 1.0999999999999999, "cleared_s": 34.1, "system_id": 1,
                   "evidence": {"age_s": {"acs": 1.0999999999999999, "gyro": 0.0}, "since_s": 1.0999999999999999,
                                "stale": ["estimate"], "last_seen_s": {"acs": None}, "threshold": 3.0}}]
    text = R.write_report(head_log, s, tmp_path / "r.html").read_text()
    flags = text[text.index("<h2>Flags</h2>"):text.index("<h2>Metrics</h2>")]
    assert "1.0999999999999999" not in flags
    for row in ("<th>age_s.acs</th><td class='num'>1.1</td><td class='unit'>s</td>",
                "<th>age_s.gyro</th><td class='num'>0</td><td class='unit'>s</td>",
                "<th>since_s</th><td class='num'>1.1</td><td class='unit'>s</td>",
                "<th>stale</th><td class='num'>[estimate]</td>", "<th>last_seen_s.acs</th><td>none</td>",
                "<th>threshold</th><td class='num'>3</td>"):
        assert row in flags


def test_wall_clock_start_is_seconds_and_its_date_beside(head_log, tmp_path):
    s = summary("pass")
    s["wall_clock"] = {"started_unix_s": 1797520550.8916736, "elapsed_s": 35.77}
    head = _head(R.write_report(head_log, s, tmp_path / "r.html").read_text())
    assert "<tr><th>wall_clock.started_unix_s</th><td>1797520550.892</td></tr>" in head
    assert "<tr><th>wall_clock.started_utc</th><td>2026-12-17T15:15:50+00:00</td></tr>" in head
    s["wall_clock"]["started_utc"] = "2026-12-17T15:15:50Z"  # a summary that has it: shown as written, once
    head = _head(R.write_report(head_log, s, tmp_path / "r.html").read_text())
    assert head.count("wall_clock.started_utc") == 1 and "2026-12-17T15:15:50Z" in head
