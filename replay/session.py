"""One replay run of a scenario: link pair, station, stimulator and simulated payload; then the expectation check.

``replay_scenario`` returns the station's RunResult; its summary gains ``replay`` (link, speed, seed, what the
payload sent and the link conditions did), ``truth`` (the onboard and the reference errors against the true
attitude and bias, read back from the run's MCAP: ``replay.truth_errors``) and ``expectation`` (the scenario's
expected verdict and flags, its bounds on the truth errors, what happened, and whether it matched). The exit code
is 0 when the outcome matched the expectation, 1 when not.
"""

from __future__ import annotations

import dataclasses
import math
import time

from decoders.links import has_peer
from gse.station.config import PayloadModel, StationConfig, StationSettings, load_config
from gse.cli.outputs import prepare_out_dir
from gse.cli.run import RunResult, StopFlag, run_station
from gse.cli.startup import prepare
from gse.station.verdict import EXIT_FAIL, EXIT_INCONCLUSIVE, EXIT_PASS, reason

from .runner import Pacer, PayloadRunner, Stimulator, open_link_pair
from .scenario import Scenario
from .scenario_sections import (Expectation, expectation, first_fault_s, link_settings, monitor_config,
                                onboard_settings)
from .truth_errors import check_truth_bounds, truth_errors


def station_config_for(scn: Scenario) -> StationConfig:
    """The station's configuration for a scenario: the payload model from its [gyro]/[acs]/[filter] sections,
    the monitor from [monitor] (with the gyro noise and rates of the scenario unless [monitor] sets them)."""
    g = scn.gyro
    layout = g.layout if isinstance(g.layout, str) else tuple(tuple(float(x) for x in row) for row in g.layout)
    payload = PayloadModel(gyro_layout=layout, gyro_rate_hz=g.rate_hz, acs_rate_hz=scn.acs.rate_hz,
                           gyro_full_scale=g.full_scale, gyro_noise=g.noise, gyro_bias_rw=g.bias_rw,
                           gyro_bias_sigma=g.bias_sigma)
    mon = monitor_config(scn)
    given = scn.sections.get("monitor", {}) or {}
    overrides = {}
    if not any(k.startswith("gyro_noise") for k in given):
        overrides["gyro_noise"] = g.noise
    if "gyro_rate_hz" not in given:
        overrides["gyro_rate_hz"] = g.rate_hz
    if "acs_rate_hz" not in given:
        overrides["acs_rate_hz"] = scn.acs.rate_hz
    if "estimate_rate_hz" not in given:
        overrides["estimate_rate_hz"] = g.rate_hz
    mon = dataclasses.replace(mon, **overrides)
    return StationConfig(payload=payload, station=StationSettings(nis_gate=scn.filter.nis_gate), monitor=mon)


def check_expectation(summary: dict, exp: Expectation, fail_on, fault_s: float | None) -> dict:
    """Compare a run's verdict and flags with what the scenario declares, and its ``truth`` block (when there is
    one) with the scenario's bounds on the errors against the truth."""
    raised: dict[str, float] = {}
    for f in summary["flags"]:
        raised.setdefault(f["name"], f["raised_s"])
    absent = list(exp.absent) if exp.absent is not None else [n for n in fail_on if n not in exp.flags]
    missing = [n for n in exp.flags if n not in raised]
    unexpected = [n for n in absent if n in raised]
    late = {}
    if exp.latency_s is not None and fault_s is not None:
        for n in exp.flags:
            if n in raised and raised[n] - fault_s > exp.latency_s:
                late[n] = raised[n] - fault_s
    latency = {n: raised[n] - fault_s for n in exp.flags if n in raised and fault_s is not None}
    exceeded = check_truth_bounds(summary.get("truth"), exp.truth_bounds)
    ok = summary["verdict"] == exp.verdict and not missing and not unexpected and not late and not exceeded
    return {
        "expected_verdict": exp.verdict,
        "verdict": summary["verdict"],
        "expected_flags": list(exp.flags),
        "absent_flags": absent,
        "raised_flags": sorted(raised),
        "missing": missing,
        "unexpected": unexpected,
        "fault_start_s": fault_s,
        "latency_s": latency,
        "latency_limit_s": exp.latency_s,
        "too_late": late,
        "truth_bounds": dict(exp.truth_bounds),  # key → limit (deg, deg/s), over the estimates from truth_after_s
        "truth_after_s": exp.after_s,
        "truth_exceeded": exceeded,  # key → value, limit (and at_s for a max)
        "matched": ok,
        "checked": True,  # replay_scenario: False when the run could not be the scenario's (interrupted, ...)
    }


def replay_scenario(
    scn: Scenario,
    out_dir,
    *,
    link: str = "udp",
    speed: float = math.inf,
    seed: int | None = None,
    force: bool = False,
    signing_key=None,
    write_report: bool = True,
    on_item=None,
    on_event=None,
    lead_s: float = 0.5,
    timeout_s: float | None = None,
    config_path=None,
    live=None,
) -> RunResult:
    """Run ``scn`` over a real ``link`` (udp, tcp, serial, can) at ``speed`` × real time (``inf`` = max).
    ``config_path``: a ``--config`` TOML applied over the scenario's station configuration, key by key.
    ``live``: a live Foxglove stream of the run (``gse.cli.run.run_station``'s ``live``).

    Exit code: 0 when the outcome matched the scenario's expectation, 1 when not, 3 when the run could not test
    what the scenario says (interrupted, stimuli that reached the payload after their tags because the station
    fell behind, a payload or stimulator error, or an inconclusive station verdict the scenario does not expect).
    """
    seed = scn.seed if seed is None else seed
    prepare_out_dir(out_dir, force)  # refuse a non-empty directory before anything starts
    config = load_config(config_path, base=station_config_for(scn))
    prepare(quiet=True)  # everything compiled before the link opens and the payload's clock starts
    exp = expectation(scn)
    link_settings(scn)  # validate now: a bad [link] or [onboard] section is a usage error before anything runs
    onboard_settings(scn)
    pair = open_link_pair(link, limits=config.limits(), signing_key=signing_key)
    stop = StopFlag()
    pacer = Pacer(speed)
    stim = Stimulator(scn, pair.station.send, pair.station.transport, seed=seed, pacer=pacer, lead_s=lead_s,
                      signing_key=signing_key, can_send=has_peer(pair.station), stop=stop.event)
    payload = PayloadRunner(scn, pair.payload, seed=seed, pacer=pacer, signing_key=signing_key,
                            expected_stimuli=stim.scheduled, stop=stop.event,
                            received=lambda: pair.station.stats.bytes_in, stimulator_done=stim.done)
    if timeout_s is None:
        timeout_s = 120.0 + (scn.duration_s / speed if math.isfinite(speed) else scn.duration_s)
    deadline = time.monotonic() + timeout_s
    last = [time.monotonic()]

    def watch(station, item):
        # The run ends when the payload has sent its last packet and the station has read every byte it sent, or,
        # when some never arrive (a datagram the host dropped), after 0.5 s without anything new.
        now = time.monotonic()
        if item is not None:
            last[0] = now
        if payload.done.is_set() and (pair.station.stats.bytes_in >= payload.bytes_out or now - last[0] > 0.5):
            stop.set(interrupted=False)
        elif now > deadline:
            stop.set(interrupted=True)
        if on_item is not None:
            on_item(station, item)

    fault_s = first_fault_s(scn)

    def more_reasons(summary) -> list:
        out = []
        if payload.stimuli_late:
            out.append(reason("stimuli_late",
                              f"{payload.stimuli_late} of {stim.scheduled} ACS stimuli reached the payload after "
                              "their tags (the station fell behind): this run is not the scenario's"))
        for who, err in (("simulated payload", payload.error), ("stimulator", stim.error)):
            if err is not None:
                out.append(reason("replay_error", f"the {who} failed: {err!r}"))
        return out

    def post(summary, paths):
        summary["replay"] = {
            "scenario": scn.name,
            "scenario_path": str(scn.path) if scn.path else None,
            "link": link,
            "link_spec": pair.description,
            "speed": "max" if not math.isfinite(speed) else speed,
            "seed": seed,
            "payload_packets_sent": payload.packets_out,
            "payload_bytes_sent": payload.bytes_out,
            "payload_heartbeats_sent": payload.hellos,
            "link_conditions": payload.link.as_dict(),
            "stimuli_scheduled": stim.scheduled,
            "stimuli_sent": stim.sent,
            "stimuli_received": payload.stimuli_received,
            "stimuli_late": payload.stimuli_late,
            "payload_error": repr(payload.error) if payload.error else None,
            "stimulator_error": repr(stim.error) if stim.error else None,
        }
        try:
            summary["truth"] = truth_errors(paths["mcap"], scn, seed, after_s=exp.after_s)
        except Exception as err:  # noqa: BLE001 - a truth bound then has nothing to check: it is not met
            summary["truth"] = {"error": f"{type(err).__name__}: {err}", "after_s": exp.after_s}
        e = summary["expectation"] = check_expectation(summary, exp, config.monitor.fail_on, fault_s)
        untested = {"interrupted", "stimuli_late", "replay_error"}
        if any(r["reason"] in untested for r in summary["verdict_reasons"]):
            e["matched"], e["checked"] = False, False
            summary["exit_code"] = EXIT_INCONCLUSIVE
        elif e["matched"]:
            summary["exit_code"] = EXIT_PASS
        else:
            summary["exit_code"] = EXIT_INCONCLUSIVE if summary["verdict"] == "inconclusive" else EXIT_FAIL

    def start():  # the station is ready: only now the payload's clock and the stimulus start
        pacer.start = time.monotonic()
        stim.start()
        payload.start()

    try:
        res = run_station(pair.station, out_dir, config, force=force, source_desc=f"replay {scn.name} over {link}",
                          stop=stop, on_item=watch, on_event=on_event, write_report=write_report, post=post,
                          extra_metadata={"gse.scenario": {"name": scn.name, "seed": str(seed), "link": link}},
                          on_ready=start, length_s=scn.duration_s, more_reasons=more_reasons, live=live)
    finally:
        stop.set(interrupted=False)
        for thread in (payload, stim):
            if thread.ident is not None:  # started (by on_ready)
                thread.join(timeout=5)
        pair.close()
    return res
