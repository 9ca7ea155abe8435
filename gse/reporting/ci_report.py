"""CI reports of a run: JUnit XML (``--junit FILE``) and CTRF JSON (``--ctrf FILE``, https://ctrf.io), written
from the run's summary (``summary.json``) after the run. What they contain: docs/ci.md "Test reports".

One test case per check the run made:

- ``verdict`` — the run itself (its station verdict; for a scenario replay, against the verdict the scenario
  expects);
- ``flag NAME`` — one per flag in ``fail_on``, and one per other flag that was raised or that the scenario names.
  Outside a scenario replay a ``fail_on`` flag fails when it was raised (the message: when, and its evidence to 6
  significant digits) and passes when not; any other raised flag passes with a note (it does not fail a run). In a
  scenario replay a flag is judged against the scenario's ``[expect]``: an expected flag fails when missing or
  raised too late, a flag declared absent fails when raised, any other passes (with a note when raised). In a run
  that did not test the payload every flag case is inconclusive;
- ``expectation`` — a scenario replay's expectation check (matched, or what was missing, unexpected, too late);
- ``reproduction`` — a log replay's check against what the log recorded.

The cases agree with the exit code: a report with a failed case is a run that exits 1; one with no failed case and
an inconclusive case a run that exits 3 (then the flag cases and every case that would have failed are
inconclusive too, with the reasons: the run did not test the payload); all passed, exit 0. An **inconclusive** case is a JUnit ``<error
type="inconclusive">`` (CI systems show errors as not green, apart from failures; ``<skipped>`` would read as
green) and a CTRF ``other`` test (``rawStatus: "inconclusive"``).
"""

from __future__ import annotations

import io
import json
import math
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

from gse.reporting.terminal import evidence_text, number, reasons_text

PASSED, FAILED, INCONCLUSIVE = "passed", "failed", "inconclusive"
#: CTRF status of each case status
CTRF_STATUS = {PASSED: "passed", FAILED: "failed", INCONCLUSIVE: "other"}
#: CTRF specification version the report follows (the ``ctrf`` reference implementation's CURRENT_SPEC_VERSION)
CTRF_SPEC_VERSION = "0.0.0"
#: Longest evidence text in a one-line message (the whole evidence is in the case's details).
MESSAGE_EVIDENCE_CHARS = 400


@dataclass
class Case:
    """One test case. ``status``: passed, failed or inconclusive; ``message``: one line (why it failed or is
    inconclusive, or a note on a pass); ``details``: the longer text (every raise with its whole evidence)."""

    name: str
    kind: str  # "run", "flag", "expectation", "reproduction"
    status: str
    message: str = ""
    details: str = ""
    duration_s: float = 0.0
    labels: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------- the checks


def suite_name(summary: dict, command: str | None = None) -> str:
    """What ran: ``gse replay gyro_stuck (udp)``, ``gse replay LOG.mcap``, ``gse analyze FILE``, ``gse live LINK``."""
    rp, check = summary.get("replay"), summary.get("replay_check")
    if rp:
        return f"gse replay {rp.get('scenario')} ({rp.get('link')})"
    if check:
        return f"gse replay {check.get('log')}"
    spec = (summary.get("source") or {}).get("spec", "")
    if command is None:
        command = "analyze"
    name = f"gse {command} {spec}".rstrip()
    stim = summary.get("stimulus")
    if stim and stim.get("scenario"):
        name += f" (stimulus {stim['scenario']})"
    return name


def _t(x) -> str:
    return "?" if x is None else f"{number(x)} s"


def _raise_line(f: dict) -> str:
    cleared = "still raised at the end" if f.get("cleared_s") is None else f"cleared at {_t(f['cleared_s'])}"
    sid = f.get("system_id")
    who = "the link" if sid is None else f"payload {sid}"
    return f"raised at {_t(f.get('raised_s'))} ({who}), {cleared}"


def _flag_texts(name: str, raises: list[dict]) -> tuple[str, str]:
    """The one-line message (the first raise with its evidence, and how many more) and the details (every raise
    with its whole evidence)."""
    first = raises[0]
    msg = f"{name} {_raise_line(first)}"
    if first.get("evidence"):
        msg += f"; evidence: {evidence_text(first['evidence'], MESSAGE_EVIDENCE_CHARS)}"
    if len(raises) > 1:
        msg += f" (and {len(raises) - 1} more raise{'s' if len(raises) > 2 else ''})"
    lines = []
    for f in raises:
        lines.append(f"{name} {_raise_line(f)}")
        if f.get("evidence"):
            lines.append(f"  evidence: {evidence_text(f['evidence'])}")
    return msg, "\n".join(lines)


def _names(x) -> str:
    return ", ".join(str(n) for n in x) if x else "no flags"


def _untested(summary: dict) -> bool:
    """Whether the run did not test the payload: its exit code is 3 (inconclusive) unless a check of its own
    fails (a log replay that does not reproduce its log exits 1). Its flags are then judged neither way."""
    e = summary.get("expectation")
    if e is not None:  # scenario replay: replay.session's exit code
        return not e.get("checked", True) or (summary.get("verdict") == "inconclusive" and not e.get("matched"))
    return summary.get("verdict") == "inconclusive"


def _inconclusive(case: Case, summary: dict) -> Case:
    """A case of a run that did not test the payload: inconclusive, with the reasons."""
    why = reasons_text(summary) or "the run was inconclusive"
    case.status = INCONCLUSIVE
    case.message = f"not judged, the run did not test the payload ({why}): {case.message}"
    return case


def _flag_cases(summary: dict) -> list[Case]:
    fail_on = list(summary.get("fail_on") or [])
    raised: dict[str, list[dict]] = {}
    for f in summary.get("flags") or ():
        raised.setdefault(f["name"], []).append(f)
    e = summary.get("expectation")
    expected = list(e.get("expected_flags") or []) if e else []
    absent = list(e.get("absent_flags") or []) if e else []
    too_late = (e.get("too_late") or {}) if e else {}
    names = list(dict.fromkeys(fail_on + expected + absent + list(raised)))
    untested = _untested(summary)
    cases = []
    for n in names:
        rs = raised.get(n, [])
        labels = {"flag": n, "fail_on": n in fail_on, "raised": bool(rs), "raises": len(rs)}
        msg, details = _flag_texts(n, rs) if rs else ("", "")
        c = Case(f"flag {n}", "flag", PASSED, details=details, labels=labels)
        if e is not None:  # scenario replay: against the expectation
            if n in expected:
                labels["expected"] = "raised"
                if not rs:
                    c.status, c.message = FAILED, f"{n} expected, not raised"
                elif n in too_late:
                    c.status = FAILED
                    c.message = (f"{n} raised too late: {number(too_late[n], 4)} s after the fault start at "
                                 f"{_t(e.get('fault_start_s'))} (limit {number(e.get('latency_limit_s'), 4)} s); "
                                 f"{msg}")
                else:
                    lat = (e.get("latency_s") or {}).get(n)
                    c.message = "raised as expected" + (f", {number(lat, 4)} s after the fault start" if lat is not
                                                        None else "") + f": {msg}"
            elif n in absent:
                labels["expected"] = "absent"
                if rs:
                    c.status, c.message = FAILED, f"{n} raised, the scenario expects it absent: {msg}"
            elif rs:
                c.message = f"raised (the scenario neither expects nor excludes it): {msg}"
        elif n in fail_on:
            if rs:
                c.status, c.message = FAILED, msg
        else:
            c.message = f"raised, not a fail_on flag (it does not fail the run): {msg}"
        if untested:  # a run that did not test the payload judges none of its flags, raised or not
            if not c.message:
                c.message = f"{n} not raised"
            _inconclusive(c, summary)
        cases.append(c)
    return cases


def _verdict_case(summary: dict) -> Case:
    v = summary.get("verdict", "unknown")
    elapsed = (summary.get("wall_clock") or {}).get("elapsed_s") or 0.0
    c = Case("verdict", "run", PASSED, duration_s=elapsed,
             labels={"verdict": v, "data_verdict": summary.get("data_verdict", v)})
    why = reasons_text(summary)
    e = summary.get("expectation")
    failed_on = [f["name"] for f in summary.get("flags") or () if f["name"] in (summary.get("fail_on") or ())]
    failed_on = list(dict.fromkeys(failed_on))
    if e is not None:
        want = e.get("expected_verdict")
        c.labels["expected_verdict"] = want
        c.message = f"verdict {v}, expected {want}" + (f" ({why})" if why else "")
        if v != want:
            c.status = INCONCLUSIVE if _untested(summary) else FAILED
        elif _untested(summary):
            c.status = INCONCLUSIVE
    elif v == "pass":
        c.message = "verdict pass"
    elif v == "fail":
        c.status = FAILED
        c.message = f"verdict fail: {_names(failed_on)} raised" + (f"; also: {why}" if why else "")
    else:
        c.status = INCONCLUSIVE
        c.message = f"verdict {v}: {why or 'no reason recorded'}"
    if summary.get("stopped_by_user"):
        c.message += " (stopped by user)"
    return c


def _expectation_case(summary: dict) -> Case | None:
    e = summary.get("expectation")
    if e is None:
        return None
    expected = f"expected {e.get('expected_verdict')} with {_names(e.get('expected_flags'))}"
    got = f"got {e.get('verdict')} with {_names(e.get('raised_flags'))}"
    c = Case("expectation", "expectation", PASSED, labels={"matched": bool(e.get("matched")),
                                                           "checked": bool(e.get("checked", True))})
    if e.get("matched"):
        c.message = f"matched: {expected}; {got}"
        return c
    parts = [f"did NOT match: {expected}; {got}"]
    if e.get("expected_verdict") != e.get("verdict"):
        parts.append(f"verdict {e.get('verdict')} instead of {e.get('expected_verdict')}")
    for k in ("missing", "unexpected"):
        if e.get(k):
            parts.append(f"{k}: {_names(e[k])}")
    if e.get("too_late"):
        items = ", ".join(f"{n} {number(t, 4)} s" for n, t in e["too_late"].items())
        parts.append(f"too late (after the fault start at {_t(e.get('fault_start_s'))}; limit "
                     f"{number(e.get('latency_limit_s'), 4)} s): {items}")
    c.status, c.message = FAILED, "; ".join(parts)
    if _untested(summary):
        c.status = INCONCLUSIVE
        c.message = (f"not checked: the run was inconclusive ({reasons_text(summary) or 'no reason recorded'}); "
                     f"{expected}; {got}")
    return c


def _reproduction_case(summary: dict) -> Case | None:
    from gse.reporting.terminal import NO_RECORDED_RESULT, no_recorded_result

    r = summary.get("replay_check")
    if r is None:
        return None
    att, tol = r.get("max_attitude_diff_rad", math.nan), r.get("tolerance_rad", math.nan)
    compared = (f"{r.get('compared', 0)} reference estimates compared, largest attitude difference {att:.3e} rad "
                f"(tolerance {tol:.0e}), bias {r.get('max_bias_diff_rad_s', math.nan):.3e} rad/s, unmatched "
                f"{r.get('unmatched', 0)}")
    c = Case("reproduction", "reproduction", PASSED,
             labels={"reproduced": bool(r.get("reproduced")), "recorded_verdict": str(r.get("recorded_verdict")),
                     "max_attitude_diff_rad": att})
    if no_recorded_result(r):
        c.status = INCONCLUSIVE
        c.message = f"not checked: {r.get('note') or NO_RECORDED_RESULT}; now {r.get('verdict')}; {compared}"
    elif r.get("reproduced"):
        c.message = f"reproduced: recorded verdict {r.get('recorded_verdict')}, now {r.get('verdict')}; {compared}"
    else:
        why = []
        if not r.get("same_verdict"):
            why.append(f"verdict {r.get('verdict')} where the log recorded {r.get('recorded_verdict')}")
        if not r.get("same_flags"):
            why.append("the flags differ from the recorded ones")
        if r.get("unmatched"):
            why.append(f"{r['unmatched']} reference estimates unmatched")
        if not att <= tol:
            why.append(f"attitude difference {att:.3e} rad beyond the tolerance {tol:.0e}")
        c.status = FAILED
        c.message = f"NOT reproduced: {'; '.join(why) or 'see replay_check'}; {compared}"
    return c


def cases(summary: dict) -> list[Case]:
    """The run's test cases: the verdict, each flag, a scenario replay's expectation, a log replay's reproduction."""
    out = [_verdict_case(summary)]
    for extra in (_expectation_case(summary), _reproduction_case(summary)):
        if extra is not None:
            out.append(extra)
    return out + _flag_cases(summary)


def outcome(case_list: list[Case]) -> str:
    """passed (all passed), failed (one failed), or inconclusive (none failed, one inconclusive)."""
    statuses = {c.status for c in case_list}
    return FAILED if FAILED in statuses else INCONCLUSIVE if INCONCLUSIVE in statuses else PASSED


# --------------------------------------------------------------------------------------------------- the files


def _times(summary: dict) -> tuple[float, float]:
    wc = summary.get("wall_clock") or {}
    start = wc.get("started_unix_s")
    start = time.time() if start is None else float(start)
    return start, start + float(wc.get("elapsed_s") or 0.0)


def _properties(summary: dict) -> dict[str, str]:
    from gse import versions

    props = {"verdict": summary.get("verdict"), "data_verdict": summary.get("data_verdict"),
             "verdict_reasons": reasons_text(summary) or None,
             "source": (summary.get("source") or {}).get("spec"),
             "transport": (summary.get("source") or {}).get("transport"),
             "gse_version": versions().get("gse")}
    rp = summary.get("replay")
    if rp:
        props.update(scenario=rp.get("scenario"), link=rp.get("link"), seed=rp.get("seed"), speed=rp.get("speed"))
    for k, v in (summary.get("outputs") or {}).items():
        props[f"output.{k}"] = v
    return {k: str(v) for k, v in props.items() if v is not None}


def junit_xml(summary: dict, command: str | None = None) -> bytes:
    """The JUnit XML report of a run (one ``<testsuite>`` named by ``suite_name``)."""
    from junitparser import Error, Failure, JUnitXml, TestCase, TestSuite

    name = suite_name(summary, command)
    start, _ = _times(summary)
    suite = TestSuite(name)
    suite.timestamp = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(start))
    suite.hostname = platform.node() or "localhost"
    for k, v in _properties(summary).items():
        suite.add_property(k, v)
    case_list = cases(summary)
    for c in case_list:
        tc = TestCase(c.name, classname=name, time=round(c.duration_s, 3))
        if c.status == FAILED:
            r = Failure(c.message, type_=c.kind)
        elif c.status == INCONCLUSIVE:
            r = Error(c.message, type_="inconclusive")
        else:
            r = None
        if r is not None:
            r.text = c.details or c.message
            tc.result = [r]
        out = [c.message] if c.status == PASSED and c.message else []
        if c.details and c.status == PASSED:
            out.append(c.details)
        if out:
            tc.system_out = "\n".join(out)
        suite.add_testcase(tc)
    suite.time = round(sum(c.duration_s for c in case_list), 3)
    suite.update_statistics()
    xml = JUnitXml("gse")
    xml.add_testsuite(suite)
    xml.update_statistics()
    buf = io.BytesIO()
    xml.write(buf, pretty=True)
    return buf.getvalue()


def ctrf_report(summary: dict, command: str | None = None) -> dict:
    """The CTRF report of a run (``{"reportFormat": "CTRF", "specVersion", "results": {tool, summary, tests,
    environment}}``), valid against the CTRF JSON schema."""
    from gse import versions

    name = suite_name(summary, command)
    start, stop = _times(summary)
    start_ms, stop_ms = int(start * 1000), int(stop * 1000)
    tests = []
    for c in cases(summary):
        t = {"name": c.name, "status": CTRF_STATUS[c.status], "duration": int(round(c.duration_s * 1000)),
             "suite": [name], "type": c.kind, "rawStatus": c.status, "tags": [c.kind]}
        if c.kind == "run":
            t["start"], t["stop"] = start_ms, stop_ms
        if c.message:
            t["message"] = c.message
        if c.details:
            t["trace"] = c.details
        labels = {k: v for k, v in c.labels.items() if isinstance(v, (str, bool, int, float)) and
                  not (isinstance(v, float) and not math.isfinite(v))}
        if labels:
            t["labels"] = labels
        tests.append(t)
    counts = {s: sum(1 for t in tests if t["status"] == s) for s in ("passed", "failed", "skipped", "pending",
                                                                      "other")}
    env = {"reportName": name, "appName": "gse", "appVersion": versions().get("gse", "unknown"),
           "osPlatform": platform.system().lower(), "osRelease": platform.release(),
           "extra": {**_properties(summary), "verdict_reasons": summary.get("verdict_reasons") or []}}
    return {
        "reportFormat": "CTRF",
        "specVersion": CTRF_SPEC_VERSION,
        "timestamp": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),  # when the report was written
        "generatedBy": "gse",
        "results": {
            "tool": {"name": "gse", "version": versions().get("gse", "unknown")},
            "summary": {"tests": len(tests), **counts, "suites": 1, "start": start_ms, "stop": stop_ms,
                        "duration": max(0, stop_ms - start_ms)},
            "tests": tests,
            "environment": env,
        },
    }


# --------------------------------------------------------------------------------------------------- writing


class ReportPathError(Exception):
    """A report path that cannot be used: it exists (without ``force``), is a directory, names the same file as
    the other report, or one of the run's own outputs."""


#: The run's own files in ``--out``: a report never takes their place.
RUN_OUTPUTS = ("run.mcap", "summary.json", "report.html")


def check_report_paths(reports: dict[str, str | None], out_dir, force: bool = False) -> dict[str, Path]:
    """Check the report paths before a run (``reports``: ``{"junit": path or None, "ctrf": ...}``) and create
    their directories; returns the given ones as Paths. An existing file is refused unless ``force``."""
    given = {k: Path(v) for k, v in reports.items() if v}
    seen: dict[Path, str] = {}
    own = {(Path(out_dir) / n).resolve(): n for n in RUN_OUTPUTS}
    for kind, p in given.items():
        r = p.resolve()
        if r in seen:
            raise ReportPathError(f"--{kind} {p}: the same file as --{seen[r]}")
        seen[r] = kind
        if r in own:
            raise ReportPathError(f"--{kind} {p}: that is the run's own {own[r]}")
        if p.is_dir():
            raise ReportPathError(f"--{kind} {p} is a directory")
        if p.exists() and not force:
            raise ReportPathError(f"--{kind} {p} exists; use --force to replace it")
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ReportPathError(f"--{kind} {p}: cannot create its directory: {e}") from None
    return given


def _write(path: Path, data: bytes, force: bool) -> None:
    # "x": a file that appeared during the run is not overwritten either
    with open(path, "wb" if force else "xb") as f:
        f.write(data)


def write_reports(summary: dict, *, junit=None, ctrf=None, command: str | None = None,
                  force: bool = False) -> dict[str, str]:
    """Write the requested reports of a finished run; returns ``{"junit": path, "ctrf": path}`` of those written."""
    written = {}
    if junit:
        _write(Path(junit), junit_xml(summary, command), force)
        written["junit"] = str(junit)
    if ctrf:
        text = json.dumps(ctrf_report(summary, command), indent=2, allow_nan=False) + "\n"
        _write(Path(ctrf), text.encode("utf-8"), force)
        written["ctrf"] = str(ctrf)
    return written


__all__ = ["Case", "cases", "outcome", "suite_name", "junit_xml", "ctrf_report", "check_report_paths",
           "write_reports", "ReportPathError", "PASSED", "FAILED", "INCONCLUSIVE"]
