"""Replaying a recorded MCAP log in CI: decode its raw packets again, re-run the reference and the monitor with the
configuration recorded in the log, and compare with what the log recorded.

The comparison walks the recorded and the new ``/reference/estimate`` streams side by side (both are in processing
order, so memory stays flat) and reports the largest attitude difference (rad, the angle of ``q_new ⊗ q_old⁻¹``)
and bias difference (rad/s). The run *reproduces* the log when the verdict and the flags are the same and the
largest attitude difference is within ``tolerance_rad`` (default 1e-9 rad).

A log without a recorded result (no ``gse.result`` metadata: written when a run ends, so a log cut by a crash and
rebuilt by ``gse recover`` has lost it) cannot be checked: ``replay_check`` says so (``recorded_result`` false,
``note``) and the exit code is 3, inconclusive (1 if the new run fails anyway).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from decoders.source import SourceError
from gse.estimation import quaternion as quat
from gse.station.config import StationConfig
from gse.recording.logread import read_messages, read_metadata
from gse.recording.mcap_source import open_mcap
from gse.cli.run import RunResult, run_station
from gse.reporting.terminal import NO_RECORDED_RESULT
from gse.station.verdict import EXIT_FAIL, EXIT_INCONCLUSIVE, EXIT_PASS

DEFAULT_TOLERANCE_RAD = 1e-9

#: ``replay_check["note"]`` of a log without a recorded result (NO_RECORDED_RESULT), of one rebuilt by gse recover
RECOVERED_NO_RESULT = ("the log was rebuilt by gse recover and has no recorded result (its gse.result record, "
                       "written when a run ends, was lost in the truncation): nothing to reproduce against")


def replay_exit_code(verdict: str, reproduced: bool, recorded: bool) -> int:
    """0 when the new run passes and reproduces the log; 1 when it fails (whatever the log says) or does not
    reproduce a recorded result; 3 (inconclusive) when the log holds no result to compare with, or the new run is
    inconclusive and reproduces it."""
    if verdict == "fail":
        return EXIT_FAIL
    if not recorded:
        return EXIT_INCONCLUSIVE
    if not reproduced:
        return EXIT_FAIL
    return EXIT_PASS if verdict == "pass" else EXIT_INCONCLUSIVE


def recorded_result(path) -> dict | None:
    """The verdict and flags stored in a log's ``gse.result`` metadata (None for a log without one)."""
    meta = read_metadata(path)
    r = meta.get("gse.result")
    if not r:
        return None
    try:
        flags = json.loads(r.get("flags", "[]"))
        if not isinstance(flags, list) or not all(isinstance(f, dict) and {"name", "system_id", "raised_s"} <= set(f)
                                                  for f in flags):
            raise ValueError("not a list of flags")
    except ValueError:  # a damaged or foreign log: the recorded result cannot be compared with
        raise SourceError(f"{path}: gse.result metadata: flags are not a JSON list of flags") from None
    return {"verdict": r.get("verdict"), "flags": flags, "interrupted": r.get("interrupted") == "true"}


def compare_references(old_path, new_path) -> dict:
    """Largest differences between the ``/reference/estimate`` streams of two logs, matched by (system_id, time)."""
    old = read_messages(old_path, topics=["/reference/estimate"])
    new = read_messages(new_path, topics=["/reference/estimate"])
    n = 0
    unmatched = 0
    max_att = 0.0
    max_bias = 0.0
    worst_t = None
    while True:
        x, y = next(old, None), next(new, None)
        if x is None or y is None:
            unmatched += (x is not None) + (y is not None) + sum(1 for _ in old) + sum(1 for _ in new)
            break
        a, b = x[2], y[2]
        if a["system_id"] != b["system_id"] or a["time_us"] != b["time_us"]:
            unmatched += 1
            continue
        n += 1
        ang = float(quat.angle_between(np.asarray(b["q"]), np.asarray(a["q"])))
        db = float(np.max(np.abs(np.asarray(b["bias"]) - np.asarray(a["bias"]))))
        if ang > max_att:
            max_att, worst_t = ang, a["time_us"]
        max_bias = max(max_bias, db)
    return {"compared": n, "unmatched": unmatched, "max_attitude_diff_rad": max_att,
            "max_bias_diff_rad_s": max_bias, "worst_time_s": None if worst_t is None else worst_t * 1e-6}


def replay_log(path, out_dir, *, force: bool = False, config: StationConfig | None = None,
               tolerance_rad: float = DEFAULT_TOLERANCE_RAD, signing_key=None, write_report: bool = True,
               on_item=None, live=None) -> RunResult:
    """Re-run a gse MCAP log. Exit code (``replay_exit_code``): 0 when the new verdict is pass and the log is
    reproduced, 3 when the log has no recorded result to check against, 1 otherwise."""
    path = Path(path)
    meta = read_metadata(path)
    if config is None:
        js = meta.get("gse.config", {}).get("json")
        try:
            config = StationConfig.from_json(json.loads(js), where=f"{path} metadata") if js else StationConfig()
        except ValueError as e:  # not JSON (json.JSONDecodeError) or not a configuration (ConfigError)
            raise SourceError(f"{path}: gse.config metadata is not a valid configuration: "
                              f"{' '.join(str(e).split())}") from None
    recorded = recorded_result(path)
    source = open_mcap(path, limits=config.limits(), signing_key=signing_key)

    def post(summary, paths):
        cmp = compare_references(path, paths["mcap"])
        same_verdict = recorded is not None and recorded["verdict"] == summary["verdict"]
        rec_flags = sorted((f["name"], f["system_id"], f["raised_s"]) for f in (recorded or {}).get("flags", []))
        new_flags = sorted((f["name"], f["system_id"], f["raised_s"]) for f in summary["flags"])
        reproduced = (same_verdict and rec_flags == new_flags and cmp["unmatched"] == 0
                      and cmp["max_attitude_diff_rad"] <= tolerance_rad and math.isfinite(cmp["max_bias_diff_rad_s"]))
        summary["replay_check"] = {
            "log": str(path),
            "recorded_result": recorded is not None,
            "recorded_verdict": None if recorded is None else recorded["verdict"],
            "verdict": summary["verdict"],
            "same_verdict": same_verdict,
            "same_flags": rec_flags == new_flags,
            "tolerance_rad": tolerance_rad,
            **cmp,
            "reproduced": reproduced,
        }
        if recorded is None:
            summary["replay_check"]["note"] = RECOVERED_NO_RESULT if "gse.recover" in meta else NO_RECORDED_RESULT
        summary["exit_code"] = replay_exit_code(summary["verdict"], reproduced, recorded is not None)

    return run_station(source, out_dir, config, force=force, source_desc=str(path), write_report=write_report,
                       post=post, on_item=on_item, live=live)
