"""Gyro fault detection and isolation, measured (issue 15): how often, how fast and how correctly the station
raises GYRO_FAULT (and reports saturation) for faults injected into the simulated payload's gyros, what verdict it
gives, how far both estimates are from the truth meanwhile, and how many flags it raises on nominal runs.

The scenarios are built here, not taken from the bundled set: the ``static.toml`` sensors and filter (noise 3 °/s
per 10 Hz sample, ACS 1 Hz), an empty ``[monitor]`` (the station's defaults), the fault on gyro 1 (index 1,
``h = (0.943, 0, −1/3)``) at 30 s:

=========  =====  ==========================================================================================
case       s      what
=========  =====  ==========================================================================================
step10     70     ``bias_step`` +30 °/s (10σ) at 30 s, static body
step3      70     ``bias_step`` +9 °/s (3σ), static
ramp       150    ``ramp`` 0 → 9 °/s over 90 s from 30 s, then held, static
tumble     70     static, then from 30 s 6 rad/s (343.8 °/s) about an axis 15.65° from gyro 1's, which then
                  reads 331 °/s: it clips at the 300 °/s full scale (the others read −110, −35, −186 °/s).
                  No gyro fault: the "fault" is the saturation. The ``spin`` motion kind holds a constant spin
                  from t = 0, so this is a ``profile`` (0, then the spin), not a new motion kind
scale      70     ``scale_factor`` +0.2 on gyro 1 under a 40 rpm spin about z (gyro 1 reads −80 °/s: a
                  −16 °/s error, 5.3σ; the parity residual moves by half). Nothing shows on a static body
noise      70     ``noise_burst`` × 5 (15 °/s), static
spikes     70     ``spikes`` of +30 °/s (10σ), 1 per s on average (p = 0.1 per sample), static
nominal    600    static and 40 rpm about z, no fault: ``--nominal-seeds`` runs in all, alternately static and
                  spin (30 → 15 + 15 runs, 18,000 s)
sweep      70     ``bias_step`` of k σ, k = 1, 2, 3, 5, 7, 10, 15, 20 (3 and 10 are step3 and step10)
=========  =====  ==========================================================================================

Each case runs for seeds 1..N (``--seeds``, default 40; ``--sweep-seeds`` for the sweep's other sizes, default
20, and its 3σ and 10σ rows are the step3 and step10 runs). A run goes through the station as a recorded file, by default (``--path file``): the simulated
payload's telemetry (``replay.payload.simulate``, the stimuli applied at their tags, as a replay at
``--speed max`` applies them) encoded as MAVLink 2 into a ``.tlog`` (``replay.recordings.write_tlog``, receive
times = payload time), then ``gse.cli.run.run_station`` on it — the ``BulkTlogSource`` and the block station
(``gse.station.block_station.BlockRunner``), the same station code a UDP replay runs, on the same packets (the bundled
scenarios' in-process twin test shows the summaries are identical), into ``run.mcap`` and the summary; then
``replay.truth_errors.truth_errors`` on that ``run.mcap``. ``--path udp`` runs each one as ``gse replay`` does
(``replay.session.replay_scenario`` over UDP at ``--speed max``): the same station, about 2.5× slower here
because the payload and the station share the interpreter. Unless ``--no-udp-check``, seed 1 of every case also
runs over UDP and the two are compared (verdict, every flag and its times, the truth errors): the result's
``meta.udp_check``; they have been identical. Runs go to ``--jobs`` worker processes (default 2).

Per run: GYRO_FAULT raised at or after the fault start, its latency, the gyro its raise evidence names
(``evidence["gyro"]``) against the injected one; saturation reported — any flag whose name (from
``gse.station.monitor_config.FLAG_NAMES`` and the summary's flags) says SATUR, or a GYRO_FAULT whose evidence says it, with
its latency, and any count in the summary under a key that says saturat (outside the configuration) — read
generically so the bench runs on the station before and after the FDI rewrite; flags raised before the fault;
the verdict; the onboard and reference errors against the truth from 20 s on (``replay.truth_errors``), and the
reference's from the first GYRO_FAULT raise on (the rewound 3-gyro reference, when a gyro was named); a gyro
named wrong is counted apart from an unnamed ("ambiguous") one.

Theory beside the sweep (docs/monitor.md): the parity residual ``e = v·s`` with ``|v| = 1`` (tetrahedron) has
``σ_e = σ`` and a step f on one gyro moves it by f/2, so ``z = e/σ`` shifts by μ = k/2 for a kσ step:

- single-sample χ²(1) test at its 1e-4 point (15.14): per-sample probability ``Φ(μ − √T) + Φ(−μ − √T)``,
  within 1 s (11 samples, 30.0 … 31.0 s) and 10 s (101), median latency, no persistence;
- the rule before the FDI rewrite, 6 consecutive samples above 23.93 (0.5 s persistence at 10 Hz): the same
  per-sample probability, a run of 6 (exact, by a small Markov chain);
- a two-sided CUSUM on z with reference value k and threshold h read from
  ``gse.station.monitor_config.GyroFaultConfig`` (``cusum_k``; ``cusum_h``, or ``cusum_threshold(cusum_k, cusum_arl0)``
  of ``gse.station.monitor_config``) when the station has them, else left out: a Monte Carlo of the recursion alone
  (20,000 trials, started from its in-control state after 300 samples without a shift), with Siegmund's
  approximation of the in-control average run length beside it.

Usage::

    python bench/fdi.py [--quick] [--seeds 40] [--nominal-seeds 30] [--sweep-seeds 20] [--jobs 2]
                        [--path file|udp] [--no-udp-check] [--label before] [--commit TEXT] [--cases ramp,step3]
                        [--json bench/fdi_result.json] [--md bench/fdi_result.md] [--keep DIR]

The default is 430 runs (and 7 over UDP), 49,200 s of payload time: about 12 minutes with 2 jobs on the 2-core development machine
(shared). ``--quick``: 10 seeds per case and per sweep size, 4 nominal runs (2,400 s), 12,300 s in all: about
3 minutes — a sanity check.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import math
import multiprocessing
import os
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402
from scipy import stats  # noqa: E402

HERE = Path(__file__).resolve().parent
DEG = math.pi / 180
FAULT_S = 30.0
GYRO = 1  # the faulty gyro (index)
NOISE_DPS = 3.0  # the static.toml gyro noise, 1σ per sample
AFTER_S = 20.0  # truth errors from here on
OFF_DEG = 10.0  # "an estimate off the truth": attitude error above this
SWEEP_SIGMAS = (1, 2, 3, 5, 7, 10, 15, 20)
TUMBLE_RATE = 6.0  # rad/s
TUMBLE_GYRO_DPS = 331.0  # what gyro 1 would read


def _tumble_axis() -> list[float]:
    """Unit axis at arccos(331/343.8) = 15.65° from gyro 1's sense axis h = (2√2/3, 0, −1/3), towards +y."""
    h = np.array([2 * math.sqrt(2) / 3, 0.0, -1 / 3])
    th = math.acos(TUMBLE_GYRO_DPS * DEG / TUMBLE_RATE)
    a = math.cos(th) * h + math.sin(th) * np.array([0.0, 1.0, 0.0])
    return [float(x) for x in a / np.linalg.norm(a)]


def _base() -> dict:
    """static.toml as a TOML dict, with [expect] after_s for the truth and no [expect] otherwise."""
    from replay.scenario import load_scenario

    data = tomllib.loads(load_scenario("static").path.read_text(encoding="utf-8"))
    data["expect"] = {"after_s": AFTER_S}
    data["monitor"] = {}
    return data


def _fault(kind: str, **keys) -> dict:
    return {"kind": kind, "gyro": GYRO, "start_s": FAULT_S, **keys}


def case_scenario(case: str) -> dict:
    """The TOML dict of a case (module docstring). ``sweep<k>``: a kσ step; ``nominal_static``/``nominal_spin``."""
    d = _base()
    d["scenario"].update(name=f"fdi_{case}", duration_s=70.0)
    g = d["gyro"]
    spin40 = {"kind": "spin", "spin_axis": [0.0, 0.0, 1.0], "spin_rate_rpm": 40.0}
    if case.startswith("sweep"):
        g["faults"] = [_fault("bias_step", magnitude_dps=float(case[5:]) * NOISE_DPS)]
    elif case == "step10":
        g["faults"] = [_fault("bias_step", magnitude_dps=30.0)]
    elif case == "step3":
        g["faults"] = [_fault("bias_step", magnitude_dps=9.0)]
    elif case == "ramp":
        d["scenario"]["duration_s"] = 150.0
        g["faults"] = [_fault("ramp", magnitude_dps=9.0, ramp_s=90.0)]
    elif case == "tumble":
        axis = _tumble_axis()
        d["motion"] = {"kind": "profile", "initial_attitude": [0.0, 0.0, 0.0, 1.0],
                       "segments": [{"start_s": 0.0, "rate_rad_s": [0.0, 0.0, 0.0]},
                                    {"start_s": FAULT_S, "rate_rad_s": [TUMBLE_RATE * x for x in axis]}]}
    elif case == "scale":
        d["motion"].update(spin40)
        g["faults"] = [_fault("scale_factor", scale_error=0.2)]
    elif case == "noise":
        g["faults"] = [_fault("noise_burst", multiplier=5.0)]
    elif case == "spikes":
        g["faults"] = [_fault("spikes", magnitude_dps=30.0, rate_hz=1.0)]
    elif case in ("nominal_static", "nominal_spin"):
        d["scenario"]["duration_s"] = 600.0
        if case == "nominal_spin":
            d["motion"].update(spin40)
    else:
        raise ValueError(f"unknown case {case!r}")
    return d


CASES = ("step10", "step3", "ramp", "tumble", "scale", "noise", "spikes")
LABELS = {
    "step10": "+30 °/s step (10σ) on gyro 1 at 30 s",
    "step3": "+9 °/s step (3σ)",
    "ramp": "ramp 0 → 9 °/s over 90 s",
    "tumble": "tumble 6 rad/s, gyro 1 clips (331 → 300 °/s)",
    "scale": "scale factor +20 % on gyro 1, 40 rpm (−16 °/s)",
    "noise": "noise × 5 on gyro 1",
    "spikes": "spikes +30 °/s, 1 per s",
}


# ------------------------------------------------------------------------------------------------ one run
_PREPARED = False


def _init_worker() -> None:
    global _PREPARED
    if not _PREPARED:
        from gse.cli.startup import prepare

        prepare(quiet=True)
        _PREPARED = True


def _saturation_counts(x, path="") -> dict[str, float]:
    """Numbers > 0 (or True) in the summary under a key that says saturat, outside the configuration."""
    out = {}
    if isinstance(x, dict):
        for k, v in x.items():
            if k in ("config", "thresholds", "flags", "truth", "replay"):
                continue
            p = f"{path}.{k}" if path else str(k)
            if "saturat" in str(k).lower() and isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0:
                out[p] = v
            elif "saturat" in str(k).lower() and isinstance(v, (list, dict)) and v:
                out[p] = v
            else:
                out.update(_saturation_counts(v, p))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            out.update(_saturation_counts(v, f"{path}[{i}]"))
    return out


def _says_saturation(ev) -> bool:
    if isinstance(ev, dict):
        return any("satur" in str(k).lower() and v not in (None, False, 0, [], {}) for k, v in ev.items()) or any(
            _says_saturation(v) for v in ev.values())
    if isinstance(ev, str):
        return "satur" in ev.lower()
    if isinstance(ev, list):
        return any(_says_saturation(v) for v in ev)
    return False


def measure(summary: dict, truth: dict, fault_s: float | None, gyro: int | None) -> dict:
    """What a run says (module docstring), from its summary and its truth block."""
    from gse.station.monitor_config import FLAG_NAMES

    flags = summary.get("flags") or []
    sat_names = {n for n in FLAG_NAMES if "SATUR" in n} | {f["name"] for f in flags if "SATUR" in f["name"]}
    t0 = -math.inf if fault_s is None else fault_s
    gf = [f for f in flags if f["name"] == "GYRO_FAULT" and f["raised_s"] >= t0 - 1e-9]
    sat = [f for f in flags if f["raised_s"] >= t0 - 1e-9 and (f["name"] in sat_names or (
        f["name"] == "GYRO_FAULT" and _says_saturation(f.get("evidence"))))]
    first = gf[0] if gf else None
    named = first.get("evidence", {}).get("gyro") if first else None
    sat_named = None
    if sat:
        ev = sat[0].get("evidence") or {}
        sat_named = ev.get("gyro", ev.get("gyros"))
    out = {
        "verdict": summary.get("verdict"),
        "data_verdict": summary.get("data_verdict"),
        "reasons": [r.get("reason") for r in summary.get("verdict_reasons") or ()],
        "flags": [{"name": f["name"], "raised_s": f["raised_s"], "cleared_s": f.get("cleared_s")} for f in flags],
        "before_fault": [f["name"] for f in flags if fault_s is not None and f["raised_s"] < fault_s],
        "gyro_fault": first is not None,
        "latency_s": None if first is None or fault_s is None else first["raised_s"] - fault_s,
        "gyro_named": named,
        "isolation": (first.get("evidence") or {}).get("isolation") if first else None,
        "correct_gyro": first is not None and gyro is not None and named == gyro,
        "saturation_flag": sat[0]["name"] if sat else None,
        "saturation_latency_s": None if not sat or fault_s is None else sat[0]["raised_s"] - fault_s,
        "saturation_named": sat_named,
        "saturation_counts": _saturation_counts(summary),
        "truth": {src: {"attitude_max_deg": (truth.get(src) or {}).get("attitude_error_deg", {}).get("max"),
                        "attitude_last_deg": (truth.get(src) or {}).get("attitude_error_deg", {}).get("last"),
                        "sigma_at_max_deg": (truth.get(src) or {}).get("attitude_sigma_deg", {}).get("at_max"),
                        "bias_max_dps": (truth.get(src) or {}).get("bias_error_dps", {}).get("max"),
                        "overconfident_s": (truth.get(src) or {}).get("overconfident_s")}
                  for src in ("onboard", "reference")},
    }
    if truth.get("error"):
        out["truth_error"] = truth["error"]
    return out


def run_one(case: str, seed: int, path: str, keep: str | None) -> dict:
    """One run of ``case`` with ``seed`` through the station (``path``: "file" or "udp"); its measurement."""
    _init_worker()
    from replay.scenario import parse_scenario
    from replay.scenario_sections import first_fault_s

    scn = parse_scenario(case_scenario(case), f"bench fdi {case}")
    fault_s = first_fault_s(scn)
    if case == "tumble":
        fault_s = FAULT_S  # the spin starts: gyro 1 saturates from the first sample of it
    gyro = None if case.startswith("nominal") else GYRO
    t = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix=f"fdi-{case}-{seed}-") as tmp:
        out = Path(keep) / f"{case}-{seed}" if keep else Path(tmp) / "run"
        try:
            summary, truth = _station(scn, seed, out, Path(tmp), path)
            after = _after_raise(summary, scn, seed, out, fault_s)
        except Exception as e:  # noqa: BLE001 - a failed run is reported, not a lost bench
            return {"case": case, "seed": seed, "error": f"{type(e).__name__}: {e}"}
    m = measure(summary, truth, fault_s, gyro)
    m["reference_after_raise_max_deg"] = after
    m.update(case=case, seed=seed, duration_s=scn.duration_s, fault_s=fault_s, wall_s=time.perf_counter() - t)
    return m


def _after_raise(summary: dict, scn, seed: int, out: Path, fault_s: float | None) -> float | None:
    """The reference's largest attitude error against the truth (deg) from the first GYRO_FAULT raise at or after
    the fault on (what the rewound reference gives), or None without such a raise."""
    from replay.truth_errors import truth_errors

    gf = [f for f in summary.get("flags") or () if f["name"] == "GYRO_FAULT" and fault_s is not None
          and f["raised_s"] >= fault_s - 1e-9]
    if not gf or not (out / "run.mcap").exists():
        return None
    t = truth_errors(out / "run.mcap", scn, seed, after_s=gf[0]["raised_s"])
    return ((t.get("reference") or {}).get("attitude_error_deg") or {}).get("max")


def _station(scn, seed: int, out: Path, tmp: Path, path: str) -> tuple[dict, dict]:
    from replay.truth_errors import truth_errors

    if path == "udp":
        from replay.session import replay_scenario

        res = replay_scenario(scn, out, link="udp", seed=seed, force=True, write_report=False)
        return res.summary, res.summary.get("truth") or {}
    from decoders.links import open_source
    from gse.cli.run import run_station
    from replay.payload import simulate
    from replay.recordings import write_tlog
    from replay.session import station_config_for

    tlog = tmp / "payload.tlog"
    write_tlog(tlog, simulate(scn, seed))
    cfg = station_config_for(scn)
    res = run_station(open_source(str(tlog), limits=cfg.limits()), out, cfg, force=True, write_report=False,
                      source_desc=f"bench fdi {scn.name} seed {seed}", length_s=scn.duration_s)
    return res.summary, truth_errors(out / "run.mcap", scn, seed, after_s=AFTER_S)


# ------------------------------------------------------------------------------------------------ theory
def per_sample_p(mu: float, thr: float) -> float:
    """P(|z| > √thr) for z ~ N(μ, 1)."""
    r = math.sqrt(thr)
    return float(stats.norm.sf(r - mu) + stats.norm.cdf(-r - mu))


def p_within(p: float, n: int) -> float:
    return 1.0 - (1.0 - p) ** n


def median_samples(p: float) -> float | None:
    """Median number of samples to the first success (geometric), minus one: in sample periods."""
    if p <= 0:
        return None
    if p >= 1:
        return 0.0
    return float(math.ceil(math.log(0.5) / math.log1p(-p)) - 1)


def p_run_within(p: float, run: int, n: int) -> float:
    """P(a run of ``run`` consecutive successes within ``n`` Bernoulli(p) trials): a Markov chain on the length of
    the current run."""
    state = np.zeros(run + 1)
    state[0] = 1.0
    for _ in range(n):
        nxt = np.zeros(run + 1)
        nxt[run] = state[run]
        nxt[0] += state[:run].sum() * (1 - p)
        nxt[1:run + 1] += state[:run] * p
        state = nxt
    return float(state[run])


def cusum_params() -> tuple[float, float, str] | None:
    """(k, h, where from) of the station's CUSUM on z, or None when it has none (module docstring)."""
    from gse.station import monitor_config as mc

    cfg = mc.GyroFaultConfig()
    k = next((getattr(cfg, a) for a in ("cusum_k", "cusum_reference") if hasattr(cfg, a)), None)
    if k is None:
        return None
    for a in ("cusum_h", "cusum_threshold"):
        v = getattr(cfg, a, None)
        if v is not None and not callable(v):
            return float(k), float(v), f"GyroFaultConfig.cusum_k, .{a}"
    fn = getattr(mc, "cusum_threshold", None)
    arl0 = getattr(cfg, "cusum_arl0", None)
    if callable(fn) and arl0 is not None:
        return float(k), float(fn(k, arl0)), f"GyroFaultConfig.cusum_k, cusum_threshold(cusum_k, cusum_arl0={arl0:g})"
    return None


def siegmund_arl(delta: float, h: float) -> float:
    """Siegmund's approximation of a one-sided CUSUM's average run length for drift ``delta`` = μ − k (unit
    variance) and threshold ``h``: ``(exp(−2Δb) + 2Δb − 1)/(2Δ²)``, ``b = h + 1.166`` (``b²`` at Δ = 0)."""
    b = h + 1.166
    if abs(delta) < 1e-9:
        return b * b
    return (math.exp(-2 * delta * b) + 2 * delta * b - 1) / (2 * delta * delta)


def cusum_mc(mu: float, k: float, h: float, n: int, trials: int = 20000, burn: int = 300, seed: int = 0):
    """Two-sided CUSUM S⁺ = max(0, S⁺ + z − k), S⁻ = max(0, S⁻ − z − k), alarm at S > h, on z ~ N(0, 1) for
    ``burn`` samples (restarted from 0 after an alarm), then N(μ, 1) for ``n``: the alarm sample index after the
    shift (0-based) per trial, or −1 (none within n)."""
    rng = np.random.default_rng(seed)
    sp = np.zeros(trials)
    sm = np.zeros(trials)
    for _ in range(burn):
        z = rng.standard_normal(trials)
        sp = np.maximum(0.0, sp + z - k)
        sm = np.maximum(0.0, sm - z - k)
        alarm = (sp > h) | (sm > h)
        sp[alarm] = 0.0
        sm[alarm] = 0.0
    first = np.full(trials, -1)
    for i in range(n):
        z = mu + rng.standard_normal(trials)
        sp = np.maximum(0.0, sp + z - k)
        sm = np.maximum(0.0, sm - z - k)
        new = ((sp > h) | (sm > h)) & (first < 0)
        first[new] = i
    return first


def theory(sigmas, rate_hz: float = 10.0) -> dict:
    n1, n10 = int(round(1 * rate_hz)) + 1, int(round(10 * rate_hz)) + 1
    thr = float(stats.chi2.isf(1e-4, 1))
    cus = cusum_params()
    out = {"single_sample": {"threshold": thr, "p_fa": 1e-4, "samples_1s": n1, "samples_10s": n10},
           "old_rule": {"threshold": 23.93, "consecutive": 6},
           "cusum": None, "sizes": {}}
    if cus:
        k, h, src = cus
        arl0_one = siegmund_arl(-k, h)
        out["cusum"] = {"k": k, "h": h, "from": src, "arl0_siegmund_two_sided": arl0_one / 2}
    for s in sigmas:
        mu = s / 2.0
        p1 = per_sample_p(mu, thr)
        po = per_sample_p(mu, 23.93)
        row = {"mu": mu,
               "single_1s": p_within(p1, n1), "single_10s": p_within(p1, n10),
               "single_median_s": None if median_samples(p1) is None else median_samples(p1) / rate_hz,
               "old_1s": p_run_within(po, 6, n1), "old_10s": p_run_within(po, 6, n10)}
        if cus:
            first = cusum_mc(mu, k, h, n10)
            hit = first[first >= 0]
            row.update(cusum_1s=float(np.mean((first >= 0) & (first < n1))), cusum_10s=float(np.mean(first >= 0)),
                       cusum_median_s=float(np.median(hit)) / rate_hz if len(hit) > len(first) / 2 else None,
                       cusum_arl_siegmund_s=siegmund_arl(mu - k, h) / rate_hz)
        out["sizes"][str(s)] = row
    return out


# ------------------------------------------------------------------------------------------------ summaries
def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.0f} %"


def _num(x, fmt=".1f") -> str:
    return "–" if x is None else format(x, fmt)


def _deg(x) -> str:
    return "–" if x is None else f"{x:.1f}°"


def _sec(x) -> str:
    return "–" if x is None else f"{x:.1f} s"


def _median(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def aggregate(runs: list[dict]) -> dict:
    ok = [r for r in runs if "error" not in r]
    n = len(ok)
    lat = [r["latency_s"] for r in ok if r["gyro_fault"]]
    raised = [r for r in ok if r["gyro_fault"]]
    sat = [r for r in ok if r["saturation_flag"]]
    verdicts: dict[str, int] = {}
    for r in ok:
        verdicts[r["verdict"]] = verdicts.get(r["verdict"], 0) + 1

    def off(r, src):
        v = r["truth"][src]["attitude_max_deg"]
        return v is not None and v > OFF_DEG

    return {
        "runs": n,
        "errors": len(runs) - n,
        "pd_1s": sum(1 for x in lat if x <= 1.0) / n if n else None,
        "pd_10s": sum(1 for x in lat if x <= 10.0) / n if n else None,
        "pd_ever": len(lat) / n if n else None,
        "median_latency_s": _median(lat),
        "correct_gyro": (sum(1 for r in raised if r["correct_gyro"]) / len(raised)) if raised else None,
        "named_none": sum(1 for r in raised if r["gyro_named"] is None),
        "named_wrong": sum(1 for r in raised if r["gyro_named"] is not None and not r["correct_gyro"]),
        "reference_after_raise_deg_median": _median([r.get("reference_after_raise_max_deg") for r in raised]),
        "reference_after_raise_deg_max": max((r.get("reference_after_raise_max_deg") or 0 for r in raised),
                                             default=None),
        "saturation_1s": sum(1 for r in sat if r["saturation_latency_s"] <= 1.0) / n if n else None,
        "saturation_counted": sum(1 for r in ok if r["saturation_counts"]) / n if n else None,
        "raised_before_fault": sum(1 for r in ok if r["before_fault"]),
        "verdicts": verdicts,
        "pass_off_truth": sum(1 for r in ok if r["verdict"] == "pass" and (off(r, "onboard") or off(r, "reference"))),
        "pass_overconfident": sum(1 for r in ok if r["verdict"] == "pass"
                                  and (r["truth"]["onboard"]["overconfident_s"] or 0) > 5.0),
        "onboard_max_deg_median": _median([r["truth"]["onboard"]["attitude_max_deg"] for r in ok]),
        "onboard_max_deg_max": max((r["truth"]["onboard"]["attitude_max_deg"] or 0 for r in ok), default=None),
        "reference_max_deg_median": _median([r["truth"]["reference"]["attitude_max_deg"] for r in ok]),
        "reference_max_deg_max": max((r["truth"]["reference"]["attitude_max_deg"] or 0 for r in ok), default=None),
    }


def nominal_aggregate(runs: list[dict]) -> dict:
    ok = [r for r in runs if "error" not in r]
    seconds = sum(r["duration_s"] for r in ok)
    names: dict[str, int] = {}
    for r in ok:
        for f in r["flags"]:
            names[f["name"]] = names.get(f["name"], 0) + 1
    total = sum(names.values())
    verdicts: dict[str, int] = {}
    for r in ok:
        verdicts[r["verdict"]] = verdicts.get(r["verdict"], 0) + 1
    return {"runs": len(ok), "errors": len(runs) - len(ok), "seconds": seconds, "flags": total, "by_flag": names,
            "runs_with_a_flag": sum(1 for r in ok if r["flags"]),
            "per_1000_s": 1000.0 * total / seconds if seconds else None, "verdicts": verdicts,
            "onboard_max_deg_max": max((r["truth"]["onboard"]["attitude_max_deg"] or 0 for r in ok), default=None),
            "reference_max_deg_max": max((r["truth"]["reference"]["attitude_max_deg"] or 0 for r in ok),
                                         default=None)}


def _verdicts(v: dict) -> str:
    return ", ".join(f"{k} {v[k]}" for k in ("pass", "fail", "inconclusive") if k in v) or "–"


def markdown(res: dict) -> str:
    m = res["meta"]
    lines = [f"### bench/fdi.py{(' — ' + m['label']) if m.get('label') else ''}", "",
             f"{m['date']}, commit {m['commit']}{' (station files modified)' if m.get('station_dirty') else ''}; "
             f"path `{m['path']}`; {m['seeds']} seeds per case, sweep {m['sweep_seeds']}, nominal "
             f"{m['nominal_runs']} runs; {m['jobs']} jobs, {m['wall_s'] / 60:.1f} min wall clock."
             + ("" if not m.get("udp_check") else f" Seed 1 of each case over UDP too: "
                f"{m['udp_check']['identical']} of {m['udp_check']['runs']} identical."), "",
             "| case | runs | GYRO_FAULT ≤ 1 s | ≤ 10 s | ever | median latency | gyro named right | saturation "
             "flag ≤ 1 s | verdicts | pass with an estimate > 10° off | pass, onboard overconfident > 5 s | "
             "onboard / reference max error (median; worst) | reference max error from the raise (median; worst) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for case in CASES:
        a = res["cases"][case]["aggregate"]
        right = "–" if a["correct_gyro"] is None else (f"{_pct(a['correct_gyro'])} ({a['named_none']} unnamed, "
                                                        f"{a.get('named_wrong', 0)} wrong)")
        lines.append(
            f"| {LABELS[case]} | {a['runs']} | {_pct(a['pd_1s'])} | {_pct(a['pd_10s'])} | {_pct(a['pd_ever'])} | "
            f"{_sec(a['median_latency_s'])} | {right} | {_pct(a['saturation_1s'])} | {_verdicts(a['verdicts'])} | "
            f"{a['pass_off_truth']} | {a['pass_overconfident']} | {_num(a['onboard_max_deg_median'], '.0f')}° / "
            f"{_num(a['reference_max_deg_median'], '.0f')}° ; {_num(a['onboard_max_deg_max'], '.0f')}° / "
            f"{_num(a['reference_max_deg_max'], '.0f')}° | {_num(a.get('reference_after_raise_deg_median'), '.1f')}° ; "
            f"{_num(a.get('reference_after_raise_deg_max'), '.1f')}° |")
    counted = [c for c in CASES if res["cases"][c]["aggregate"]["saturation_counted"]]
    lines += ["", "Saturation counted in the summary (any count under a key that says saturat): "
              + (", ".join(f"{c} {_pct(res['cases'][c]['aggregate']['saturation_counted'])}" for c in counted)
                 if counted else "in no run") + "."]
    before = {c: res["cases"][c]["aggregate"]["raised_before_fault"] for c in CASES}
    lines += ["Overconfident: the onboard attitude error above both 2° and 5 × the payload's own σ for more than "
              "5 s (replay.truth_errors' overconfident_s; the issue's property test), while the verdict is pass."]
    lines += [f"Runs with a flag raised before the fault start: {sum(before.values())} "
              f"({', '.join(f'{c} {n}' for c, n in before.items() if n) or 'none'})."]
    lines += ["", "| nominal | runs | seconds | flags raised | false flags per 1000 s | runs with a flag | verdicts "
              "| worst onboard / reference error |", "|---|---|---|---|---|---|---|---|"]
    for key in ("static", "spin", "all"):
        a = res["nominal"][key]
        by = ", ".join(f"{k} {v}" for k, v in a["by_flag"].items())
        lines.append(f"| {key} | {a['runs']} | {a['seconds']:,.0f} | {a['flags']}{' (' + by + ')' if by else ''} | "
                     f"{_num(a['per_1000_s'], '.3f')} | {a['runs_with_a_flag']} | {_verdicts(a['verdicts'])} | "
                     f"{_deg(a['onboard_max_deg_max'])} / {_deg(a['reference_max_deg_max'])} |")
    th = res["theory"]
    cus = th.get("cusum")
    head = ("| step | f | runs | P_D ≤ 1 s | ≤ 10 s | median latency | theory χ²(1) > 15.14: ≤ 1 s | ≤ 10 s | "
            "median | old rule (6 × > 23.93): ≤ 1 s | ≤ 10 s |")
    sep = "|---|---|---|---|---|---|---|---|---|---|---|"
    if cus:
        head += " CUSUM: ≤ 1 s | ≤ 10 s | median |"
        sep += "---|---|---|"
    lines += ["", head, sep]
    for s in SWEEP_SIGMAS:
        a = res["sweep"][str(s)]["aggregate"]
        t = th["sizes"][str(s)]
        row = (f"| {s}σ | {s * NOISE_DPS:g} °/s | {a['runs']} | {_pct(a['pd_1s'])} | {_pct(a['pd_10s'])} | "
               f"{_sec(a['median_latency_s'])} | {_pct(t['single_1s'])} | {_pct(t['single_10s'])} | "
               f"{_sec(t['single_median_s'])} | {_pct(t['old_1s'])} | {_pct(t['old_10s'])} |")
        if cus:
            row += f" {_pct(t['cusum_1s'])} | {_pct(t['cusum_10s'])} | {_sec(t['cusum_median_s'])} |"
        lines.append(row)
    lines += ["", "Theory: the parity residual shifts by f/2 = μσ (μ = k/2 for a kσ step); the raw test alone, no "
              "flag persistence; within 1 s = 11 samples (30.0 … 31.0 s), 10 s = 101."]
    if cus:
        lines.append(f"CUSUM: k = {cus['k']:g}, h = {cus['h']:.3f} ({cus['from']}); in-control ARL (Siegmund, "
                     f"two-sided) {cus['arl0_siegmund_two_sided']:.3g} samples; Monte Carlo of the recursion, "
                     "20,000 trials from its in-control state.")
    else:
        lines.append("CUSUM: the station's GyroFaultConfig has no cusum_k: no CUSUM column.")
    return "\n".join(lines) + "\n"


def rounded(x, digits: int = 5):
    """``x`` (a JSON-ready structure) with every float to ``digits`` significant digits: the result file stays
    small and readable (the measurements are not that precise)."""
    if isinstance(x, float):
        return float(f"{x:.{digits}g}") if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: rounded(v, digits) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [rounded(v, digits) for v in x]
    return x


def dump_json(x, ind: int = 0) -> str:
    """JSON with the tables indented and each run (a dict in a list of dicts) on one compact line."""
    pad = " " * ind
    if isinstance(x, dict) and x:
        items = [f"{pad} {json.dumps(k)}: {dump_json(v, ind + 1)}" for k, v in x.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(x, list) and x and all(isinstance(v, dict) for v in x):
        rows = [pad + " " + json.dumps(v, separators=(",", ":"), ensure_ascii=False) for v in x]
        return "[\n" + ",\n".join(rows) + "\n" + pad + "]"
    return json.dumps(x, separators=(",", ":"), ensure_ascii=False)


def _git(*args) -> str | None:
    try:
        return subprocess.run(["git", *args], cwd=HERE, capture_output=True, text=True, timeout=10,
                              check=True).stdout.strip()
    except Exception:  # noqa: BLE001
        return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=40, help="seeds per case (default 40)")
    ap.add_argument("--nominal-seeds", type=int, default=30,
                    help="600-s nominal runs in all, alternately static and 40 rpm (default 30: 18,000 s)")
    ap.add_argument("--sweep-seeds", type=int, default=20, help="seeds per sweep size (default 20)")
    ap.add_argument("--no-udp-check", action="store_true", help="skip the UDP replay of seed 1 of every case")
    ap.add_argument("--commit", default=None, help="what to record as the station's commit (default: git's HEAD)")
    ap.add_argument("--quick", action="store_true", help="10 seeds, 10 per sweep size, 4 nominal runs")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--path", choices=("file", "udp"), default="file")
    ap.add_argument("--label", default="", help="a label for the result (e.g. before, after)")
    ap.add_argument("--json", default=str(HERE / "fdi_result.json"))
    ap.add_argument("--md", default=str(HERE / "fdi_result.md"))
    ap.add_argument("--keep", default=None, help="keep every run's outputs under DIR")
    ap.add_argument("--cases", default=",".join(CASES),
                    help="comma-separated fault cases to run (default all; the others' rows stay empty)")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.nominal_seeds, args.sweep_seeds = 10, 4, 10
    run_cases = [c for c in args.cases.split(",") if c]
    if set(run_cases) - set(CASES):
        ap.error(f"--cases: unknown {sorted(set(run_cases) - set(CASES))}; known {', '.join(CASES)}")
    sweep_seeds = args.sweep_seeds
    seeds = range(1, args.seeds + 1)
    jobs: list[tuple[str, int, str]] = []
    for i in range(args.nominal_seeds):  # the long ones first
        jobs.append(("nominal_static" if i % 2 == 0 else "nominal_spin", 1 + i // 2, args.path))
    jobs += [("ramp", s, args.path) for s in seeds if "ramp" in run_cases]
    jobs += [(c, s, args.path) for c in CASES if c != "ramp" and c in run_cases for s in seeds]
    jobs += [(f"sweep{k}", s, args.path) for k in SWEEP_SIGMAS if k not in (3, 10) for s in range(1, sweep_seeds + 1)]
    check = args.path == "file" and not args.no_udp_check
    if check:
        jobs += [(c, 1, "udp") for c in CASES if c in run_cases]
    started = time.time()
    t0 = time.perf_counter()
    results: list[dict] = []
    checks: list[dict] = []
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=args.jobs, mp_context=ctx, initializer=_init_worker) as pool:
        futs = {pool.submit(run_one, c, s, p, args.keep if p == args.path else None): (c, s, p) for c, s, p in jobs}
        for i, fut in enumerate(cf.as_completed(futs), 1):
            r = fut.result()
            via = futs[fut][2]
            (results if via == args.path else checks).append(r)
            tag = r.get("error") or (f"{r['verdict']}, GYRO_FAULT {_num(r['latency_s'], '.2f')} s"
                                     if r["gyro_fault"] else f"{r['verdict']}, no GYRO_FAULT")
            print(f"[{i}/{len(jobs)} {time.perf_counter() - t0:6.0f} s] {r['case']} seed {r['seed']} ({via}): {tag}",
                  file=sys.stderr, flush=True)
    wall = time.perf_counter() - t0
    udp_check = None
    if check:
        differ = []
        for u in checks:
            f = next((r for r in results if r["case"] == u["case"] and r["seed"] == u["seed"]), None)
            keys = ("error", "verdict", "flags", "gyro_named", "saturation_flag", "saturation_counts", "truth")
            if f is None or any(f.get(k) != u.get(k) for k in keys):
                differ.append({"case": u["case"], "seed": u["seed"],
                               "keys": [k for k in keys if f is None or f.get(k) != u.get(k)]})
        udp_check = {"runs": len(checks), "identical": len(checks) - len(differ), "differences": differ}
        print(f"UDP check: {udp_check['identical']} of {len(checks)} runs identical over UDP and as a file",
              file=sys.stderr)
    by_case: dict[str, list] = {}
    for r in sorted(results, key=lambda r: (r["case"], r["seed"])):
        by_case.setdefault(r["case"], []).append(r)
    cases = {c: {"aggregate": aggregate(by_case.get(c, [])), "runs": by_case.get(c, [])} for c in CASES}
    sweep = {}
    for k in SWEEP_SIGMAS:
        runs = by_case.get({3: "step3", 10: "step10"}.get(k, f"sweep{k}"), [])
        if k in (3, 10):
            runs = [r for r in runs if r["seed"] <= sweep_seeds]
        sweep[str(k)] = {"aggregate": aggregate(runs),
                         "runs": [] if k in (3, 10) else runs}  # 3σ and 10σ: the runs are the cases'
    ns, nsp = by_case.get("nominal_static", []), by_case.get("nominal_spin", [])
    nominal = {"static": nominal_aggregate(ns), "spin": nominal_aggregate(nsp), "all": nominal_aggregate(ns + nsp),
               "runs": ns + nsp}
    station_files = ["gse/station/rules.py", "gse/station/monitor.py", "gse/station/monitor_config.py", "gse/station/reference.py",
                     "gse/station/pipeline.py", "gse/station/block_station.py"]
    import gse

    dirty = _git("status", "--porcelain", "--", *station_files)
    res = {"meta": {"label": args.label, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(started)),
                    "commit": args.commit or _git("rev-parse", "--short", "HEAD") or "unknown",
                    "station_dirty": bool(dirty) if dirty is not None else None,
                    "gse_package": os.path.dirname(os.path.realpath(gse.__file__)), "path": args.path, "jobs": args.jobs,
                    "seeds": args.seeds, "sweep_seeds": sweep_seeds, "nominal_runs": args.nominal_seeds,
                    "fault_s": FAULT_S, "gyro": GYRO, "truth_after_s": AFTER_S, "wall_s": wall,
                    "runs": len(results), "payload_s": sum(r.get("duration_s", 0) for r in results),
                    "errors": [r for r in results if "error" in r], "udp_check": udp_check},
           "cases": cases, "sweep": sweep, "nominal": nominal, "theory": theory(SWEEP_SIGMAS)}
    md = markdown(res)
    print(md)
    Path(args.md).write_text(md, encoding="utf-8")
    Path(args.json).write_text(dump_json(rounded(res)) + "\n", encoding="utf-8")
    print(f"wrote {args.md} and {args.json} ({len(results)} runs, {res['meta']['payload_s']:,.0f} s of payload "
          f"time, {wall / 60:.1f} min)", file=sys.stderr)


if __name__ == "__main__":
    main()
