"""`--junit FILE` and `--ctrf FILE` (gse/reporting/ci_report.py): real runs of `gse replay`, `gse analyze` and `gse live`, their
reports parsed back (xml.etree, independent of the junitparser that writes them) and checked against the run's
summary.json and exit code; the CTRF reports validated against the CTRF JSON schema (tests/ctrf/)."""

from __future__ import annotations

import json
import re
import socket
import xml.etree.ElementTree as ET
from pathlib import Path

import jsonschema
import pytest

from gse.reporting.ci_report import MESSAGE_EVIDENCE_CHARS
from gse.cli.commands import main as gse_main
from gse.reporting.terminal import evidence_text, number
from gse.station.verdict import EXIT_FAIL, EXIT_INCONCLUSIVE, EXIT_PASS, EXIT_USAGE
from replay.scenario import load_scenario

SCHEMA = json.loads((Path(__file__).parent / "ctrf" / "ctrf-schema-0.0.json").read_text())


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def _junit(path: Path) -> tuple[ET.Element, dict[str, dict]]:
    """The one <testsuite> and its cases by name: {status, message, text, type, out}."""
    root = ET.parse(path).getroot()
    assert root.tag == "testsuites"
    suites = root.findall("testsuite")
    assert len(suites) == 1
    suite = suites[0]
    cases = {}
    for tc in suite.findall("testcase"):
        assert tc.get("name") not in cases, f"case {tc.get('name')} twice"
        res = [e for e in tc if e.tag in ("failure", "error", "skipped")]
        assert len(res) <= 1
        r = res[0] if res else None
        out = tc.find("system-out")
        cases[tc.get("name")] = {"status": "passed" if r is None else r.tag, "message": None if r is None else
                                 r.get("message"), "text": None if r is None else r.text, "type": None if r is None
                                 else r.get("type"), "out": None if out is None else out.text,
                                 "classname": tc.get("classname")}
    # the counts in the attributes are the cases'
    n = {k: sum(1 for c in cases.values() if c["status"] == k) for k in ("failure", "error", "skipped")}
    for el in (root, suite):
        assert int(el.get("tests")) == len(cases)
        assert int(el.get("failures")) == n["failure"] and int(el.get("errors")) == n["error"]
        assert int(el.get("skipped")) == n["skipped"] == 0
    return suite, cases


def _ctrf(path: Path) -> tuple[dict, dict[str, dict]]:
    doc = json.loads(path.read_text())
    jsonschema.Draft7Validator(SCHEMA, format_checker=jsonschema.FormatChecker()).validate(doc)
    res = doc["results"]
    assert set(res) >= {"tool", "summary", "tests"} and res["tool"]["name"] == "gse"
    tests = {t["name"]: t for t in res["tests"]}
    assert len(tests) == len(res["tests"])
    s = res["summary"]
    assert s["tests"] == len(tests)
    for k in ("passed", "failed", "skipped", "pending", "other"):
        assert s[k] == sum(1 for t in tests.values() if t["status"] == k), k
    assert s["start"] <= s["stop"] and all(isinstance(t["duration"], int) for t in tests.values())
    return doc, tests


def _agrees(code: int, statuses: list[str], failed: str, inconclusive: str) -> None:
    """The report's outcome is the exit code's: a failed case ⇔ exit 1, else an inconclusive one ⇔ exit 3."""
    if failed in statuses:
        assert code == EXIT_FAIL
    elif inconclusive in statuses:
        assert code == EXIT_INCONCLUSIVE
    else:
        assert code == EXIT_PASS


def _reports(tmp: Path, name: str) -> tuple[Path, Path]:
    return tmp / "reports" / f"{name}.xml", tmp / "reports" / f"{name}.json"


def _run(args: list[str], out: Path, junit: Path, ctrf: Path):
    code = gse_main(args + ["--out", str(out), "--quiet", "--no-report", "--junit", str(junit), "--ctrf", str(ctrf)])
    suite, cases = _junit(junit)
    doc, tests = _ctrf(ctrf)
    assert set(cases) == set(tests)
    for name, c in cases.items():  # the two reports say the same
        want = {"passed": "passed", "failure": "failed", "error": "other"}[c["status"]]
        assert tests[name]["status"] == want, name
        if c["message"] is not None:
            assert tests[name]["message"] == c["message"]
        assert c["classname"] == suite.get("name") == tests[name]["suite"][0]
    _agrees(code, [c["status"] for c in cases.values()], "failure", "error")
    _agrees(code, [t["status"] for t in tests.values()], "failed", "other")
    return code, _summary(out), suite, cases, tests


def _flag_names(s: dict) -> list[str]:
    e = s.get("expectation") or {}
    names = list(s["fail_on"]) + list(e.get("expected_flags", [])) + list(e.get("absent_flags", []))
    return list(dict.fromkeys(names + [f["name"] for f in s["flags"]]))


def _has_evidence(text: str, evidence: dict) -> None:
    """Every item of a flag's evidence is in ``text`` as the terminal prints it (``key=value``, numbers to 6
    significant digits)."""
    assert evidence
    for k, v in evidence.items():
        assert evidence_text({k: v}) in text, (k, v)
    for k, v in evidence.items():
        if isinstance(v, float) and v != round(v, 6):
            assert repr(v) not in text  # rounded, not the float's repr


def _first_raise(s: dict, name: str) -> dict:
    return next(f for f in s["flags"] if f["name"] == name)


@pytest.fixture(scope="module")
def stuck(tmp_path_factory):
    """`gse replay gyro_stuck`: the station catches the fault as the scenario expects (exit 0)."""
    tmp = tmp_path_factory.mktemp("ci")
    junit, ctrf = _reports(tmp, "stuck")
    return tmp, _run(["replay", "gyro_stuck"], tmp / "stuck", junit, ctrf)


def test_matched_fault_scenario_is_all_green_with_the_evidence_of_each_expected_flag(stuck):
    _, (code, s, suite, cases, tests) = stuck
    assert code == EXIT_PASS and s["expectation"]["matched"] and s["verdict"] == "fail"
    assert suite.get("name") == "gse replay gyro_stuck (udp)"
    props = {p.get("name"): p.get("value") for p in suite.iter("property")}
    assert props["verdict"] == "fail" and props["scenario"] == "gyro_stuck" and props["link"] == "udp"
    # one case per flag, the verdict and the expectation
    assert set(cases) == {"verdict", "expectation"} | {f"flag {n}" for n in _flag_names(s)}
    assert all(c["status"] == "passed" for c in cases.values())
    assert "matched" in cases["expectation"]["out"]
    for n in s["expectation"]["expected_flags"]:
        f = _first_raise(s, n)
        out = cases[f"flag {n}"]["out"]
        assert out.startswith("raised as expected")
        assert f"raised at {number(f['raised_s'])} s" in out
        _has_evidence(out, f["evidence"])  # the whole evidence, rounded to 6 digits
        assert tests[f"flag {n}"]["labels"]["raised"] is True
    # a raised flag the scenario neither expects nor excludes passes with a note
    assert "neither expects nor excludes" in cases["flag COVARIANCE_MISMATCH"]["out"]
    assert tests["flag LINK_DEGRADED"]["labels"]["raised"] is False and cases["flag LINK_DEGRADED"]["out"] is None


def test_fault_log_fails_each_raised_flag_with_its_evidence(stuck, tmp_path):
    tmp, _ = stuck
    junit, ctrf = _reports(tmp_path, "log")
    code, s, suite, cases, tests = _run(["replay", str(tmp / "stuck" / "run.mcap")], tmp_path / "log", junit, ctrf)
    assert code == EXIT_FAIL and s["verdict"] == "fail" and s["replay_check"]["reproduced"]
    assert suite.get("name") == f"gse replay {tmp / 'stuck' / 'run.mcap'}"
    assert set(cases) == {"verdict", "reproduction"} | {f"flag {n}" for n in _flag_names(s)}
    assert cases["reproduction"]["status"] == "passed" and cases["reproduction"]["out"].startswith("reproduced")
    raised = {f["name"] for f in s["flags"]}
    assert {"GYRO_FAULT", "ATTITUDE_DIVERGENCE"} <= raised
    for n in s["fail_on"]:
        c = cases[f"flag {n}"]
        if n not in raised:
            assert c["status"] == "passed"
            continue
        f = _first_raise(s, n)
        assert c["status"] == "failure" and c["type"] == "flag"
        msg = c["message"]
        assert msg.startswith(f"{n} raised at {number(f['raised_s'])} s (payload {f['system_id']})")
        want = "still raised at the end" if f["cleared_s"] is None else f"cleared at {number(f['cleared_s'])} s"
        assert want in msg
        # the evidence, rounded and readable: every value as the terminal prints it, no float noise; the message
        # holds its first MESSAGE_EVIDENCE_CHARS characters, the failure's text all of it
        ev = msg.split("; evidence: ", 1)[1]
        assert len(ev) <= MESSAGE_EVIDENCE_CHARS and ev.split(", ")[0] in c["text"]
        _has_evidence(c["text"], f["evidence"])
        assert not re.search(r"\d\.\d{7,}", msg + c["text"]), msg
        assert tests[f"flag {n}"]["message"] == msg
        _has_evidence(tests[f"flag {n}"]["trace"], f["evidence"])
    v = cases["verdict"]
    assert v["status"] == "failure" and v["message"].startswith("verdict fail: ")
    assert all(n in v["message"] for n in raised & set(s["fail_on"]))
    # gse analyze of the same log: the same flag cases, its own suite name
    junit2, ctrf2 = _reports(tmp_path, "analyze")
    code2, s2, suite2, cases2, _ = _run(["analyze", str(tmp / "stuck" / "run.mcap")], tmp_path / "an", junit2,
                                        ctrf2)
    assert code2 == EXIT_FAIL and suite2.get("name") == f"gse analyze {tmp / 'stuck' / 'run.mcap'}"
    assert {k: c["status"] for k, c in cases2.items()} == {k: c["status"] for k, c in cases.items()
                                                          if k != "reproduction"}


def test_unmatched_expectation_says_what_was_missing_unexpected_and_too_late(tmp_path):
    text = load_scenario("gyro_stuck").path.read_text()
    head, _, _ = text.partition("[expect]")
    scn = tmp_path / "stuck_strict.toml"
    scn.write_text(head.replace('name = "gyro_stuck"', 'name = "gyro_stuck_strict"') +
                   '[expect]\nverdict = "fail"\nflags = ["GYRO_FAULT", "LINK_DEGRADED"]\n'
                   'absent = ["ATTITUDE_DIVERGENCE"]\nlatency_s = 1.0\n')
    junit, ctrf = _reports(tmp_path, "strict")
    code, s, suite, cases, tests = _run(["replay", str(scn)], tmp_path / "strict", junit, ctrf)
    e = s["expectation"]
    assert code == EXIT_FAIL and not e["matched"]
    assert e["missing"] == ["LINK_DEGRADED"] and e["unexpected"] == ["ATTITUDE_DIVERGENCE"]
    assert set(e["too_late"]) == {"GYRO_FAULT"}
    assert suite.get("name") == "gse replay gyro_stuck_strict (udp)"
    x = cases["expectation"]
    assert x["status"] == "failure" and x["message"].startswith("did NOT match")
    assert "missing: LINK_DEGRADED" in x["message"] and "unexpected: ATTITUDE_DIVERGENCE" in x["message"]
    assert f"GYRO_FAULT {number(e['too_late']['GYRO_FAULT'], 4)} s" in x["message"]
    assert cases["flag LINK_DEGRADED"]["status"] == "failure"
    assert cases["flag LINK_DEGRADED"]["message"] == "LINK_DEGRADED expected, not raised"
    a = cases["flag ATTITUDE_DIVERGENCE"]
    assert a["status"] == "failure" and "expects it absent" in a["message"]
    assert f"raised at {number(_first_raise(s, 'ATTITUDE_DIVERGENCE')['raised_s'])} s" in a["message"]
    g = cases["flag GYRO_FAULT"]
    assert g["status"] == "failure" and g["message"].startswith("GYRO_FAULT raised too late: 1.4 s after")
    assert cases["verdict"]["status"] == "passed"  # fail, as the scenario expects
    failed = {k for k, c in cases.items() if c["status"] == "failure"}
    assert failed == {"expectation", "flag LINK_DEGRADED", "flag ATTITUDE_DIVERGENCE", "flag GYRO_FAULT"}
    assert tests["expectation"]["status"] == "failed" and tests["expectation"]["labels"]["matched"] is False


def test_static_replay_its_log_replay_and_a_log_replay_that_does_not_reproduce(tmp_path):
    junit, ctrf = _reports(tmp_path, "static")
    code, s, suite, cases, tests = _run(["replay", "static"], tmp_path / "static", junit, ctrf)
    assert code == EXIT_PASS and suite.get("name") == "gse replay static (udp)"
    assert all(c["status"] == "passed" for c in cases.values()) and len(cases) == 2 + len(_flag_names(s))
    doc, _ = _ctrf(ctrf)
    assert doc["results"]["summary"]["passed"] == len(cases)
    assert doc["results"]["summary"]["start"] == int(s["wall_clock"]["started_unix_s"] * 1000)
    assert tests["verdict"]["duration"] == round(s["wall_clock"]["elapsed_s"] * 1000)
    log = tmp_path / "static" / "run.mcap"
    j2, c2 = _reports(tmp_path, "static-log")
    code, _, _, cases, _ = _run(["replay", str(log)], tmp_path / "again", j2, c2)
    assert code == EXIT_PASS and cases["reproduction"]["status"] == "passed"
    # other thresholds: the log is no longer reproduced (its covariance band trips on float32 vs float64)
    cfg = tmp_path / "strict.toml"
    cfg.write_text("[monitor.covariance_mismatch]\nthreshold = 1.0000001\npersistence_s = 0.0\n")
    j3, c3 = _reports(tmp_path, "static-strict")
    code, s3, _, cases, tests = _run(["replay", str(log), "--config", str(cfg)], tmp_path / "strict", j3, c3)
    r = cases["reproduction"]
    assert code == EXIT_FAIL and not s3["replay_check"]["reproduced"]
    assert r["status"] == "failure" and r["message"].startswith("NOT reproduced: ")
    assert f"verdict {s3['verdict']} where the log recorded pass" in r["message"]


def test_empty_tlog_is_inconclusive_neither_passed_nor_failed(tmp_path):
    src = tmp_path / "empty.tlog"
    src.write_bytes(b"")
    junit, ctrf = _reports(tmp_path, "empty")
    code, s, suite, cases, tests = _run(["analyze", str(src)], tmp_path / "out", junit, ctrf)
    assert code == EXIT_INCONCLUSIVE and s["verdict"] == "inconclusive"
    assert suite.get("name") == f"gse analyze {src}"
    assert set(cases) == {"verdict"} | {f"flag {n}" for n in s["fail_on"]}
    assert all(c["status"] == "error" and c["type"] == "inconclusive" for c in cases.values())
    reasons = s["verdict_reasons"]
    assert [r["reason"] for r in reasons] == ["no_telemetry"]
    for c in cases.values():
        assert all(f"{r['reason']}: {r['message']}" in c["message"] for r in reasons)
    assert all(t["status"] == "other" and t["rawStatus"] == "inconclusive" for t in tests.values())
    doc, _ = _ctrf(ctrf)
    assert doc["results"]["summary"]["other"] == len(cases) and doc["results"]["summary"]["passed"] == 0


def test_live_dead_link_reports_inconclusive(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    link = f"udpin:127.0.0.1:{port}"
    junit, ctrf = _reports(tmp_path, "live")
    code, s, suite, cases, _ = _run(["live", link, "--duration", "1.0"], tmp_path / "live", junit, ctrf)
    assert code == EXIT_INCONCLUSIVE and suite.get("name") == f"gse live {link}"
    assert cases["verdict"]["status"] == "error" and "no_telemetry" in cases["verdict"]["message"]


def test_an_existing_report_is_refused_before_the_run_and_replaced_with_force(tmp_path):
    src = tmp_path / "empty.tlog"
    src.write_bytes(b"")
    junit = tmp_path / "junit.xml"
    junit.write_text("keep")
    out = tmp_path / "out"
    assert gse_main(["analyze", str(src), "--out", str(out), "--quiet", "--junit", str(junit)]) == EXIT_USAGE
    assert junit.read_text() == "keep" and not out.exists()  # refused before anything ran
    both = tmp_path / "both"
    assert gse_main(["analyze", str(src), "--out", str(out), "--quiet", "--junit", str(both), "--ctrf",
                     str(both)]) == EXIT_USAGE
    assert gse_main(["analyze", str(src), "--out", str(out), "--quiet", "--ctrf",
                     str(out / "summary.json")]) == EXIT_USAGE
    assert not out.exists()
    code = gse_main(["analyze", str(src), "--out", str(out), "--quiet", "--no-report", "--junit", str(junit),
                     "--force"])
    assert code == EXIT_INCONCLUSIVE
    _, cases = _junit(junit)
    assert cases["verdict"]["status"] == "error"
