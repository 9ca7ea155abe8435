"""What the commands print (gse/reporting/terminal.py, gse/reporting/live_display.py): ``gse analyze`` and ``gse montecarlo`` with stdout
piped as in CI (no leading empty line, no record wrapped at 80 columns, units in the tables, evidence numbers
without float noise), the third verdict and its reasons, "stopped by user", an inconclusive replay's expectation
line, a log replay with nothing to reproduce against, and the live display's units."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import pytest
from rich.console import Console

from decoders.links import open_source
from gse.reporting import terminal
from gse.station.config import StationConfig
from gse.reporting.live_display import LiveDisplay
from gse.station.pipeline import Station
from replay.recordings import write_tlog

sys.path.insert(0, str(Path(__file__).parent))
from reliability_helpers import samples  # noqa: E402


def _gse(*args, cwd=None) -> subprocess.CompletedProcess:
    """``gse`` as a user runs it in a pipeline: a subprocess, stdout piped (not a terminal)."""
    return subprocess.run([sys.executable, "-m", "gse.cli", *args], capture_output=True, text=True, timeout=600,
                          cwd=cwd)


@pytest.fixture(scope="module")
def stuck_tlog(tmp_path_factory):
    """45 s of the gyro_stuck scenario (gyro 0 frozen from 30 s): GYRO_FAULT raises, with float evidence."""
    path = tmp_path_factory.mktemp("stuck") / "stuck.tlog"
    write_tlog(path, samples(45.0, name="gyro_stuck"))
    return path


@pytest.fixture(scope="module")
def analyzed(stuck_tlog, tmp_path_factory):
    """``gse analyze`` of it, piped, into an output directory whose path is longer than 80 columns."""
    out = tmp_path_factory.mktemp("a" * 40) / ("output_directory_with_a_long_name_" * 2)
    r = _gse("analyze", str(stuck_tlog), "--out", str(out), "--no-report")
    assert r.returncode in (0, 1), r.stderr
    return r, json.loads((out / "summary.json").read_text())


def test_piped_analyze_output_starts_with_the_verdict(analyzed):
    r, _ = analyzed
    assert r.stdout.splitlines()[0].startswith("verdict "), repr(r.stdout[:200])


def test_piped_output_does_not_wrap(analyzed):
    r, s = analyzed
    lines = r.stdout.splitlines()
    # every line is one record: it starts with one of the record heads, none is a continuation
    heads = ("verdict ", "difference angle: ", "link: ", "  flag ", "outputs: ", "input log was truncated")
    assert all(line.startswith(heads) for line in lines), lines
    (outputs,) = [line for line in lines if line.startswith("outputs: ")]
    assert len(outputs) > 80 and outputs == "outputs: " + ", ".join(s["outputs"].values())


def test_evidence_prints_without_float_noise(analyzed):
    r, s = analyzed
    flags = [line for line in r.stdout.splitlines() if line.startswith("  flag ")]
    assert flags and len(flags) == len(s["flags"])
    assert any("GYRO_FAULT" in line for line in flags)
    for line, f in zip(flags, s["flags"]):
        assert "evidence " in line
        numbers = [(k, v) for k, v in f["evidence"].items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
        shown = [(k, v) for k, v in numbers if f" {k}=" in line]
        # a long evidence is cut at the end of the line ("…"): a number left out means a cut line
        assert (shown == numbers or line.endswith("…")) and (shown or not numbers), (line, numbers)
        for k, v in shown:
            assert f"{k}={terminal.number(v)}" in line
    # the raw floats of the summary are not what is printed
    raw = [repr(v) for f in s["flags"] for v in f["evidence"].values() if isinstance(v, float)]
    assert any(len(x) > 10 for x in raw), raw  # the run has long float text to shorten (else the test proves nothing)
    assert not any(x in r.stdout for x in raw if len(x) > 10)


def test_number_and_evidence_text():
    assert terminal.number(1.0999999999999999) == "1.1"
    assert terminal.number(3.0) == "3" and terminal.number(7) == "7" and terminal.number(True) == "true"
    assert terminal.number(3600.125) == "3600.12" and terminal.number(1.23456789e-7) == "1.23457e-07"
    assert terminal.number(None) == "none" and terminal.number(float("nan")) == "nan"
    assert terminal.evidence_text({"a": {"b": 0.30000000000000004, "c": None}, "l": [1.0, "x"]}) == \
        "a={b=0.3, c=none}, l=[1, x]"
    assert terminal.evidence_text({"k": "v" * 100}, limit=20).endswith("…")


def _printed(fn, summary) -> str:
    c = Console(width=terminal.PIPE_WIDTH, soft_wrap=True, record=True, file=open("/dev/null", "w"))
    fn(summary, c)
    return c.export_text()


def test_inconclusive_run_line_gives_its_reasons_and_stopped_by_user(analyzed):
    _, s = analyzed
    s = copy.deepcopy(s)
    s["verdict"] = "inconclusive"
    s["verdict_reasons"] = [{"reason": "little_telemetry", "message": "only 12 s of telemetry"},
                            {"reason": "interrupted", "message": "the run was stopped before its end"}]
    s["stopped_by_user"] = True
    first = _printed(terminal.print_run, s).splitlines()[0]
    assert first.startswith("verdict inconclusive (little_telemetry: only 12 s of telemetry; interrupted: the run "
                            "was stopped before its end)")
    assert "stopped by user" in first
    s["verdict"], s["stopped_by_user"] = "pass", False
    first = _printed(terminal.print_run, s).splitlines()[0]
    assert "little_telemetry" not in first and "stopped by user" not in first  # reasons only when inconclusive


def test_old_summary_without_the_new_keys_prints(analyzed):
    _, s = analyzed
    s = {k: v for k, v in s.items() if k not in ("verdict_reasons", "stopped_by_user")}
    assert _printed(terminal.print_run, s).startswith("verdict ")
    assert _printed(terminal.print_run, {}).startswith("verdict unknown")


EXPECTATION = {"expected_verdict": "pass", "verdict": "pass", "expected_flags": [], "absent_flags": ["GYRO_FAULT"],
               "raised_flags": [], "missing": [], "unexpected": [], "fault_start_s": None, "latency_s": {},
               "latency_limit_s": None, "too_late": {}, "matched": True}


def test_expectation_lines():
    s = {"verdict": "pass", "expectation": dict(EXPECTATION)}
    assert _printed(terminal.print_expectation, s).startswith("expectation matched: expected pass with no flags")
    e = dict(EXPECTATION, expected_verdict="fail", expected_flags=["GYRO_FAULT"], missing=["GYRO_FAULT"],
             matched=False, too_late={"BIAS_DIVERGENCE": 12.300000000000001}, latency_limit_s=5.0)
    text = _printed(terminal.print_expectation, {"verdict": "pass", "expectation": e})
    assert text.startswith("expectation did NOT match") and "missing: GYRO_FAULT" in text
    assert "BIAS_DIVERGENCE 12.3 s" in text and "limit 5 s" in text


def test_inconclusive_replay_never_says_matched():
    for matched in (True, False):
        s = {"verdict": "inconclusive", "verdict_reasons": [{"reason": "no_telemetry", "message": "nothing heard"}],
             "expectation": dict(EXPECTATION, verdict="inconclusive", matched=matched)}
        text = _printed(terminal.print_expectation, s)
        assert "matched" not in text.lower() and "match" not in text.lower()
        assert text.startswith("expectation not checked: the run was inconclusive (no_telemetry: nothing heard)")


def test_replay_check_without_a_recorded_result():
    r = {"log": "x.mcap", "recorded_verdict": None, "verdict": "pass", "same_verdict": False, "same_flags": True,
         "tolerance_rad": 1e-9, "compared": 0, "unmatched": 40, "max_attitude_diff_rad": 0.0,
         "max_bias_diff_rad_s": 0.0, "worst_time_s": None, "reproduced": False}
    old = _printed(terminal.print_replay_check, {"replay_check": r})  # a summary from before recorded_result
    new = _printed(terminal.print_replay_check, {"replay_check": dict(r, recorded_result=False, note="lost it")})
    assert old.startswith("log replay not checked: the log has no recorded result (its gse.result record")
    assert new.startswith("log replay not checked: lost it; now pass")
    done = _printed(terminal.print_replay_check, {"replay_check": dict(r, recorded_result=True, reproduced=True,
                                                                       recorded_verdict="pass")})
    assert done.startswith("log replay reproduced: recorded verdict pass, now pass")


def test_piped_montecarlo_has_units_and_no_leading_empty_line(tmp_path):
    r = _gse("montecarlo", "static", "--runs", "2", "--no-plots", "--out", str(tmp_path / "mc"))
    assert r.returncode in (0, 1), r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("Monte Carlo: static"), lines[:2]
    for label in ("attitude RMS after update [deg]", "Farrenkopf σ after update [deg]", "dlqe σ after update [deg]",
                  "bias RMS [deg/s]", "Farrenkopf bias σ [deg/s]"):
        assert any(label in line for line in lines), (label, lines)
    assert lines[-1].startswith("NEES (6 dof, second half)") and "convergence" in lines[-1] and " s " in lines[-1]


def test_live_display_columns_have_units(stuck_tlog):
    cfg = StationConfig()
    src = open_source(str(stuck_tlog), limits=cfg.limits())
    st = Station(cfg, link_stats=src.stats)
    while (item := src.read()) is not None:
        st.process(item)
    src.close()
    display = LiveDisplay("gse live test", enabled=False)
    display.event({"time_s": 31.0, "flag": "GYRO_FAULT", "kind": "raise", "message": "parity [deg/s] [bold]x"})
    c = Console(width=200, record=True, file=open("/dev/null", "w"))
    c.print(display.render(st))
    text = c.export_text()
    for header in ("rate [Hz]", "diff angle [deg]", "bias diff [deg/s]"):
        assert header in text, text
    assert "parity [deg/s] [bold]x" in text  # event text is shown as it is, not as markup
