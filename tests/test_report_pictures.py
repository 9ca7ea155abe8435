"""The report's pictures and tables read well (issue 16): every plot against payload time over the same span
(the link statistics too), no log axis stretched over tens of decades by a first point near zero, labels and
legends inside the figure and legends off the data, counters that never moved said as "none" instead of an
empty plot, evidence as key / value / unit rows.

The figures are inspected as matplotlib objects: ``gse.reporting.report.png`` is wrapped so that each figure, laid out
and saved by the report, is kept for the test."""

from __future__ import annotations

import json
import math
import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from decoders.samples import OnboardEstimate
from gse.reporting import report as R
from gse.recording.recorder import Recorder
from gse.reporting.terminal import interactive

sys.path.insert(0, str(Path(__file__).parent))
from reliability_helpers import make_mcap  # noqa: E402

T0 = 1_765_000_000_000_000_000  # ns, ground clock
DEG = math.pi / 180.0
THRESHOLDS = {"ATTITUDE_DIVERGENCE": {"threshold": 14.16}, "BIAS_DIVERGENCE": {"threshold": 14.16},
              "GYRO_FAULT": {"threshold": 23.93}, "COVARIANCE_MISMATCH": {"threshold": 2.0},
              "REFERENCE_INCONSISTENT": {"threshold": 5.97}}
EVIDENCE = {"att_d2": 1620.6834127, "diff_angle_deg": 94.069512345, "held_s": 3.0, "payload_fault_bits": [],
            "rates_dps": [6.491093, 0.2471924, -1.0528612], "age_s": {"acs": 1.0999999999999999},
            "isolation": "stuck output"}


def _cov(att: float, bias: float) -> list[float]:
    c = [0.0] * 21
    for k in R.ATT_DIAG:
        c[k] = att ** 2
    for k in R.BIAS_DIAG:
        c[k] = bias ** 2
    return c


def write_lossy_run(path, seconds: float = 60.0, speedup: float = 10.0):
    """A 10 Hz payload received ``speedup`` times faster than its own clock (as a replay at max speed): payload
    time 1 s … 1 + seconds, receive time a tenth of that. The first attitude D² is 1e-37 and it is ~1e-12 for
    the first third (two filters agreeing to float precision), parity χ² is exactly 0 every 50th sample. Link
    snapshots at 1 Hz without a payload time (older logs): lost packets grow, CRC failures, skipped bytes and
    rejected values stay 0. One ATTITUDE_DIVERGENCE raise with ``EVIDENCE``."""
    rng = np.random.default_rng(7)
    rec = Recorder(path, transport="mavlink", chunk_interval_s=1.0)
    n = int(seconds * 10)
    lost = 0
    for i in range(n):
        tu = 1_000_000 + i * 100_000
        t_ns = T0 + int(i * 100_000_000 / speedup)
        ts = tu * 1e-6
        d2 = 1e-37 if i == 0 else (1e-12 * rng.chisquare(3) if ts < 1 + seconds / 3 else float(rng.chisquare(3)))
        rec.sample(OnboardEstimate(1, tu, (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), tuple(_cov(1e-3, 1e-4)), 15, 0),
                   t_ns)
        rec.reference({"system_id": 1, "time_us": tu, "q": [0.0, 0.0, 0.0, 1.0], "bias": [0.0, 0.0, 0.0],
                       "cov": _cov(1e-3, 1e-4), "nis": 3.0}, t_ns)
        rec.metrics({"system_id": 1, "time_us": tu, "diff_angle_deg": 0.01 + abs(rng.normal(0, 0.01)),
                     "att_d2": d2, "bias_d2": float(rng.chisquare(3)), "ref_nis": float(rng.chisquare(2)),
                     "parity_chi2": 0.0 if i % 50 == 0 else float(rng.chisquare(1)),
                     "sigma_ratio": [1.0 + 0.05 * rng.standard_normal() for _ in range(6)],
                     "suspended": i < 20, "flags": []}, t_ns)
        if i == n // 2:
            rec.event({"time_us": tu, "flag": "ATTITUDE_DIVERGENCE", "kind": "raise", "system_id": 1,
                       "message": "ATTITUDE_DIVERGENCE raised", "evidence": EVIDENCE}, t_ns)
        if i % 10 == 5:
            lost += int(rng.integers(0, 4))
            rec.link_stats({"bytes_in": 100 * i, "bytes_skipped": 0, "crc_failures": 0, "lost_packets": lost,
                            "rejected": {}}, t_ns)
    rec.close()
    return path


class Figures:
    """The report's figures, each kept when ``png`` saves it (so laid out as on the page)."""

    def __init__(self, monkeypatch):
        self.figs = []
        orig = R.png

        def keep(fig):
            from matplotlib.backends.backend_agg import FigureCanvasAgg

            uri = orig(fig)  # saved and closed as on the page
            FigureCanvasAgg(fig).draw()  # a canvas again (closing dropped it), laid out the same way
            self.figs.append(fig)
            return uri

        monkeypatch.setattr(R, "png", keep)

    def by_label(self, ylabel: str):
        return [f for f in self.figs if any(ylabel in a.get_ylabel() for a in f.axes)]


def _render(monkeypatch, mcap, summary, out):
    figs = Figures(monkeypatch)
    text = R.write_report(mcap, summary, out).read_text(encoding="utf-8")
    assert "plot failed" not in text
    return figs, text


@pytest.fixture(scope="module")
def lossy(tmp_path_factory):
    return write_lossy_run(tmp_path_factory.mktemp("lossy") / "run.mcap")


@pytest.fixture
def lossy_report(lossy, tmp_path, monkeypatch):
    summary = {"verdict": "fail", "thresholds": THRESHOLDS,
               "flags": [{"name": "ATTITUDE_DIVERGENCE", "system_id": 1, "raised_s": 31.0, "cleared_s": None,
                          "evidence": EVIDENCE}]}
    return _render(monkeypatch, lossy, summary, tmp_path / "report.html")


@pytest.fixture(scope="module")
def station_run(tmp_path_factory):
    """A real station run: ``gse analyze`` of a simulated 20 s tlog on a clean link (the link stats snapshots
    carry the payload time, as every run's do)."""
    mcap = make_mcap(tmp_path_factory.mktemp("station"), 20.0)
    return mcap, json.loads((mcap.parent / "summary.json").read_text())


def _payload_axes(fig):
    return [a for a in fig.axes if a.get_visible()]


def test_every_plot_is_over_the_same_payload_time_span(lossy_report):
    figs, _ = lossy_report
    assert len(figs.figs) == 5  # attitude, bias, health, flags, link
    for fig in figs.figs:
        axes = _payload_axes(fig)
        assert "payload time" in axes[-1].get_xlabel()
        for ax in axes:
            assert ax.get_xlim() == pytest.approx((1.0, 60.9)), axes[-1].get_xlabel()


def test_link_counters_are_placed_in_payload_time(lossy_report):
    """The snapshots carry no payload time and arrive 10x faster than the payload clock runs: they are placed at
    the payload time of the payload's last message plus the receive time since, not at receive time (0 … 6 s)."""
    figs, _ = lossy_report
    (fig,) = figs.by_label("lost packets")
    (line,) = [ln for ln in fig.axes[0].get_lines() if ln.get_label() == "lost packets"]
    x = np.asarray(line.get_xdata(), dtype=float)
    assert x.min() == pytest.approx(1.5, abs=1e-6) and x.max() == pytest.approx(60.5, abs=1e-6)
    assert "payload time (system_id 1)" in fig.axes[-1].get_xlabel()


def test_log_axes_are_not_stretched_by_near_zero_values(lossy_report):
    figs, _ = lossy_report
    logs = [a for f in figs.figs for a in f.axes if a.get_yscale() == "log"]
    assert len(logs) >= 5  # attitude D², bias D², NIS, parity, sigma ratio
    for ax in logs:
        lo, hi = ax.get_ylim()
        assert 0 < lo < hi
        assert math.log10(hi / lo) <= R.LOG_DECADES + 2 * math.log10(1.6) + 1e-9, ax.get_ylabel()
        for ln in ax.get_lines():  # every threshold line inside the axis
            y = np.asarray(ln.get_ydata(), dtype=float)
            if ln.get_linestyle() == "--":
                assert lo < y[0] < hi
    (att,) = [a for a in logs if a.get_ylabel() == "attitude D²"]
    lo, hi = att.get_ylim()
    assert lo > 1e-6  # not 1e-37 (the first point) nor 1e-12 (the first third)
    labels = att.get_legend_handles_labels()[1]
    assert any("drawn at the bottom" in s for s in labels)
    (d2,) = [ln for ln in att.get_lines() if ln.get_label().startswith("attitude D²")]
    y = np.asarray(d2.get_ydata(), dtype=float)
    y = y[np.isfinite(y)]
    assert y.min() >= lo and y.min() == pytest.approx(lo * R.CLIP_ABOVE)  # near-zero values on the bottom edge
    (par,) = [a for a in logs if "parity" in a.get_ylabel()]
    (pl,) = [ln for ln in par.get_lines() if ln.get_label().startswith("parity")]
    py = np.asarray(pl.get_ydata(), dtype=float)
    assert np.all(py[np.isfinite(py)] > 0)  # exact zeros drawn (at the bottom), not dropped off a log axis


def test_sigma_ratio_axis_reads_plain_numbers(lossy_report):
    figs, _ = lossy_report
    (ax,) = [a for f in figs.figs for a in f.axes if "σ ratio" in a.get_ylabel()]
    texts = [t.get_text() for t in ax.get_yticklabels() if ax.get_ylim()[0] <= t.get_position()[1]
             <= ax.get_ylim()[1]]
    assert {"0.5", "1", "2"} <= set(texts), texts


def test_labels_and_legends_inside_the_figure_and_off_the_axes(lossy_report):
    figs, _ = lossy_report
    for fig in figs.figs:
        r = fig.canvas.get_renderer()
        W, H = fig.bbox.width, fig.bbox.height
        for ax in fig.axes:
            lo, hi = sorted(ax.get_ylim())
            ticks = [t for t in ax.get_yticklabels() if lo <= t.get_position()[1] <= hi]  # the ones drawn
            for text in [ax.yaxis.label, ax.xaxis.label, *ticks]:
                if not text.get_text() or not text.get_visible():
                    continue
                bb = text.get_window_extent(r)
                assert bb.x0 >= -0.5 and bb.y0 >= -0.5 and bb.x1 <= W + 0.5 and bb.y1 <= H + 0.5, text.get_text()
            leg = ax.get_legend()
            if leg is None:
                continue
            lb, ab = leg.get_window_extent(r), ax.get_window_extent(r)
            assert lb.x0 >= ab.x1, f"legend over the axes of {ax.get_ylabel()!r}"
            assert lb.x1 <= W + 0.5, f"legend of {ax.get_ylabel()!r} cut at the right edge"
    # the axes of all plots end at the same x on the page (legend column of fixed width)
    rights = {round(ax.get_position().x1, 3) for fig in figs.figs for ax in fig.axes}
    assert len(rights) == 1, rights


def test_counters_that_never_moved_say_none(lossy_report):
    figs, text = lossy_report
    (fig,) = figs.by_label("lost packets")
    assert [a.get_ylabel() for a in fig.axes] == ["lost packets"]  # no empty CRC / skipped / rejected panels
    link = text[text.index("<h2>Link statistics</h2>"):text.index("<h2>Monitor events</h2>")]
    for name in ("CRC failures", "bytes skipped", "rejected values"):
        assert f"{name}: <b>none</b>" in link
    assert "lost packets: <b>none</b>" not in link


def test_evidence_is_a_table_of_rounded_values_with_units(lossy_report):
    _, text = lossy_report
    flags = text[text.index("<h2>Flags</h2>"):text.index("<h2>Metrics</h2>")]
    events = text[text.index("<h2>Monitor events</h2>"):]
    for part in (flags, events):
        assert "<table class='evidence'>" in part
        assert "<tr><th>att_d2</th><td class='num'>1620.7</td><td class='unit'>χ²</td></tr>" in part
        assert "<tr><th>diff_angle_deg</th><td class='num'>94.07</td><td class='unit'>deg</td></tr>" in part
        assert "<tr><th>held_s</th><td class='num'>3</td><td class='unit'>s</td></tr>" in part
        assert "<tr><th>rates_dps</th><td class='num'>[6.4911, 0.24719, -1.0529]</td>" in part
        assert "<tr><th>age_s.acs</th><td class='num'>1.1</td><td class='unit'>s</td></tr>" in part
        assert "<tr><th>payload_fault_bits</th><td>none</td>" in part
        assert "<tr><th>isolation</th><td>stuck output</td>" in part
        assert "1.0999999999999999" not in part and "94.069512345" not in part
        assert "att_d2=" not in part  # no key=value blob


def test_units_from_key_names():
    assert [R.unit_of(k) for k in ("held_s", "rates_dps", "diff_angle_deg", "max_bias_diff_rad_s", "time_us",
                                   "att_d2", "peak_parity_chi2", "threshold", "stuck_gyros", "axes")] == [
        "s", "deg/s", "deg", "rad/s", "µs", "χ²", "χ²", "", "", ""]


def test_real_station_run_clean_link(station_run, tmp_path, monkeypatch):
    """A real run on a clean link: no link plot at all, the counters said as none; the plots that are drawn are
    over its payload time with their legends outside the axes."""
    mcap, summary = station_run
    figs, text = _render(monkeypatch, mcap, summary, tmp_path / "report.html")
    link = text[text.index("<h2>Link statistics</h2>"):text.index("<h2>Monitor events</h2>")]
    assert "alt='link statistics'" not in link
    assert re.search(r"lost packets: <b>none</b>; CRC failures: <b>none</b>; bytes skipped: <b>none</b>", link)
    assert not figs.by_label("lost packets") and figs.by_label("attitude D²")
    spans = {tuple(np.round(ax.get_xlim(), 6)) for f in figs.figs for ax in f.axes}
    assert len(spans) == 1
    for f in figs.figs:
        r = f.canvas.get_renderer()
        for ax in f.axes:
            if ax.get_legend() is not None:
                assert ax.get_legend().get_window_extent(r).x0 >= ax.get_window_extent(r).x1


def test_empty_run_says_none(tmp_path, monkeypatch):
    """An inconclusive run with nothing decoded: metrics "none", no plots, no empty figures."""
    rec = Recorder(tmp_path / "run.mcap", transport="mavlink")
    rec.close()
    summary = {"verdict": "inconclusive", "verdict_reasons": [{"reason": "no_telemetry", "message": "nothing"}],
               "metrics": {"diff_angle_deg": {"max": None, "p95": None, "rms": None, "n": 0},
                           "bias_diff_dps": {"max": None, "p95": None, "rms": None, "n": 0}},
               "link": {"lost_packets": 0, "rejected": {}}}
    figs, text = _render(monkeypatch, tmp_path / "run.mcap", summary, tmp_path / "report.html")
    assert figs.figs == [] and "<img" not in text
    metrics = text[text.index("<h2>Metrics</h2>"):]
    assert "none: diff_angle_deg, bias_diff_dps have no samples" in metrics
    assert "<tr><th>rejected</th><td>none</td></tr>" in text


def test_interactive_is_false_in_ci(monkeypatch):
    master, slave = os.openpty()
    try:
        with os.fdopen(slave, "w", closefd=False) as tty:
            monkeypatch.delenv("CI", raising=False)
            assert interactive(tty)
            for v in ("true", "1", "yes"):
                monkeypatch.setenv("CI", v)
                assert not interactive(tty)
            monkeypatch.setenv("CI", "false")
            assert interactive(tty)
    finally:
        os.close(master)
        os.close(slave)
