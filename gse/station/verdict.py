"""The run's verdict: pass, fail, or inconclusive — a run that did not test the payload never passes.

The monitor judges the payload from its data (``fail`` when a flag in ``fail_on`` was raised, else ``pass``);
:func:`judge` then asks whether the run tested the payload at all. It is **inconclusive** (exit code 3) when:

- ``no_telemetry``: no payload telemetry was decoded (an empty or foreign file, a dead link);
- ``little_telemetry``: far fewer gyro samples than the run's length implies (under half of
  ``length × gyro_rate_hz``; the length is the span of the receive times for a recording, the wall time from the
  first telemetry to the end for a live link, the scenario's duration for a replay);
- ``no_comparison``: the onboard estimate was never compared with the reference (no estimates, or the reference
  never started: no ACS attitudes);
- ``interrupted``: a replay or an analysis was interrupted before the end of its data;
- ``untested_samples``: more than ``MAX_LATE`` of the accepted samples arrived behind what the reorder window had
  already released (*late*: counted, never tested): the payload's clock went back (a reboot starts a new time line,
  which the validator accepts but the window cannot go back to) or the link delivered them later than
  ``reorder_window_s``;
- ``reference_degraded``: the reference filter was itself inconsistent (REFERENCE_INCONSISTENT raised) for more
  than half of the run's payload time, or had no body rate (two or more gyros saturated or excluded: the rate
  held) for more than half of its gyro samples;
- and what the caller adds (replay: ``stimuli_late``, ``replay_error``).

A fail found in the data stays a fail (the payload failed while it was being watched), except when the reference
was degraded: then a divergence may be the reference's, and the run is inconclusive. ``gse live`` ended with
Ctrl-C is not interrupted: that is how a live run ends, and its verdict comes from the data.
"""

from __future__ import annotations

#: Exit codes of every command that runs a station.
EXIT_PASS, EXIT_FAIL, EXIT_USAGE, EXIT_INCONCLUSIVE = 0, 1, 2, 3
EXIT_CODES = {"pass": EXIT_PASS, "fail": EXIT_FAIL, "inconclusive": EXIT_INCONCLUSIVE}

#: Fewer gyro samples than this fraction of what the run's length implies: the run saw too little to judge.
MIN_COVERAGE = 0.5
#: REFERENCE_INCONSISTENT raised for more than this fraction of the payload time: the reference is degraded.
MAX_DEGRADED = 0.5
#: More than this fraction of the accepted samples late (behind the reorder window: never tested): the run did not
#: test what it received.
MAX_LATE = 0.05


def reason(code: str, message: str) -> dict:
    return {"reason": code, "message": message}


def _raised_fraction(flags: list[dict], name: str, sid: str, t0: float, t1: float) -> float:
    span = t1 - t0
    if span <= 0:
        return 0.0
    held = 0.0
    for f in flags:
        if f["name"] == name and str(f.get("system_id")) == sid:
            a = max(t0, f["raised_s"])
            b = min(t1, t1 if f["cleared_s"] is None else f["cleared_s"])
            held += max(0.0, b - a)
    return held / span


def inconclusive_reasons(summary: dict, *, interrupted: bool, length_s: float | None, gyro_rate_hz: float,
                         spans: dict[str, tuple[float, float]]) -> list[dict]:
    """Why a run did not test the payload (empty: it did). ``summary``: the station's summary; ``length_s``: the
    run's length (None: unknown); ``spans``: per payload (system id as text) its first and last payload time (s)."""
    counts = summary.get("counts", {})
    telemetry = sum(counts.get(k, 0) for k in ("gyro", "acs_attitude", "estimate", "status"))
    out = []
    if interrupted:
        out.append(reason("interrupted", "the run was interrupted before the end of its data: what was not seen "
                                         "was not tested"))
    if telemetry == 0:
        link = summary.get("link", {})
        out.append(reason("no_telemetry", f"no payload telemetry was decoded ({link.get('bytes_in', 0)} bytes, "
                                          f"{link.get('frames_in', 0)} frames in)"))
        return out
    gyro = counts.get("gyro", 0)
    if length_s is not None and length_s > 0:
        expected = length_s * gyro_rate_hz
        if gyro < MIN_COVERAGE * expected:
            out.append(reason("little_telemetry",
                              f"{gyro} gyro samples decoded where the run's {length_s:.1f} s imply about "
                              f"{expected:.0f} ({100.0 * gyro / expected:.0f} %)"))
    late = summary.get("ordering", {}).get("late", 0)
    if late > MAX_LATE * telemetry:
        out.append(reason("untested_samples",
                          f"{late} of {telemetry} samples ({100.0 * late / telemetry:.0f} %) arrived behind what the "
                          "reorder window had released and were never tested: the payload's clock went back (a "
                          "reboot?) or the link delivered them later than reorder_window_s"))
    compared = summary.get("metrics", {}).get("diff_angle_deg", {}).get("n", 0)
    if not compared and not any(f["name"] in ("ATTITUDE_DIVERGENCE", "BIAS_DIVERGENCE", "COVARIANCE_MISMATCH")
                                for f in summary.get("flags", [])):
        if counts.get("estimate", 0) == 0:
            why = "the payload sent no onboard estimate"
        elif counts.get("acs_attitude", 0) == 0:
            why = "no ACS attitude arrived, so the reference never started"
        else:
            why = "the reference never settled"
        out.append(reason("no_comparison", f"the onboard estimate was never compared with the reference: {why}"))
    for sid, p in sorted(summary.get("payloads", {}).items()):
        ref = p.get("reference", {})
        used, blind = ref.get("gyro_used", 0), ref.get("rate_unobservable_samples", 0)
        if used and blind > MAX_DEGRADED * used:
            out.append(reason("reference_degraded",
                              f"the reference of payload {sid} had no body rate (two or more gyros unusable: "
                              f"saturated or excluded) for {100.0 * blind / used:.0f} % of its gyro samples: its "
                              "comparison with the onboard estimate is not evidence"))
    for sid, (t0, t1) in sorted(spans.items()):
        frac = _raised_fraction(summary.get("flags", []), "REFERENCE_INCONSISTENT", sid, t0, t1)
        if frac > MAX_DEGRADED:
            out.append(reason("reference_degraded",
                              f"the reference filter of payload {sid} was inconsistent (REFERENCE_INCONSISTENT) for "
                              f"{100.0 * frac:.0f} % of the run: its comparison with the onboard estimate is not "
                              "evidence"))
    return out


def judge(data_verdict: str, reasons: list[dict]) -> str:
    """The run's verdict from the monitor's verdict on the data and the reasons the run did not test it."""
    if not reasons:
        return data_verdict
    if data_verdict == "fail" and not any(r["reason"] == "reference_degraded" for r in reasons):
        return "fail"
    return "inconclusive"
