"""The scenario sections that configure replay beyond the sensors: ``[onboard]`` (the payload's filter and its
injected faults), ``[link]`` (loss, bursts, delay, corruption), ``[monitor]`` (the station's thresholds) and
``[expect]`` (the verdict and flags the scenario must give, and bounds on the errors against the truth). Strict
like the rest of the scenario: unknown keys are rejected with the key path; key names carry units. Every key is
listed in docs/replay.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from gse.station.keys import unknown_keys
from gse.station.monitor_config import FLAG_NAMES, MonitorConfig

from .onboard import FAULT_KINDS as ONBOARD_FAULT_KINDS
from .onboard import OnboardFault
from .scenario import Scenario, ScenarioError
from .truth_errors import TRUTH_BOUNDS


def _where(scn: Scenario, section: str) -> str:
    return f"{scn.path or scn.name}: [{section}]"


def _check_keys(where: str, d: dict, known: dict) -> None:
    if not isinstance(d, dict):
        raise ScenarioError(f"{where}: expected a table")
    bad = unknown_keys(where, d, known)
    if bad:
        raise ScenarioError(bad)


def _number(where: str, key: str, v, lo: float = 0.0, hi: float = math.inf) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
        raise ScenarioError(f"{where}.{key}: expected a number in [{lo:g}, {hi:g}], got {v!r}")
    return float(v)


@dataclass(frozen=True)
class OnboardSettings:
    steady_gain: bool = False  # constant precomputed gain instead of propagating P
    stuck_after: int = 10  # onboard stuck-gyro detector: identical readings before exclusion
    faults: tuple[OnboardFault, ...] = ()


_ONBOARD = {"steady_gain": bool, "stuck_after": int, "faults": list}
_ONBOARD_FAULT = {"kind": str, "start_s": float, "magnitude": float, "target": str}


def onboard_settings(scn: Scenario) -> OnboardSettings:
    d = scn.sections.get("onboard", {}) or {}
    where = _where(scn, "onboard")
    _check_keys(where, d, _ONBOARD)
    steady = d.get("steady_gain", False)
    if not isinstance(steady, bool):
        raise ScenarioError(f"{where}.steady_gain: expected true or false, got {steady!r}")
    stuck = d.get("stuck_after", 10)
    if isinstance(stuck, bool) or not isinstance(stuck, int) or stuck < 2:
        raise ScenarioError(f"{where}.stuck_after: expected an integer ≥ 2, got {stuck!r}")
    faults = []
    for i, f in enumerate(d.get("faults", [])):
        w = f"{where}.faults[{i}]"
        _check_keys(w, f, _ONBOARD_FAULT)
        kind = f.get("kind")
        if kind not in ONBOARD_FAULT_KINDS:
            raise ScenarioError(f"{w}.kind: expected one of {', '.join(ONBOARD_FAULT_KINDS)}, got {kind!r}")
        if "start_s" not in f:
            raise ScenarioError(f"{w}.start_s: required")
        try:
            faults.append(OnboardFault(kind=kind, start_s=_number(w, "start_s", f["start_s"]),
                                       magnitude=_number(w, "magnitude", f.get("magnitude", 0.0), -math.inf),
                                       target=str(f.get("target", ""))))
        except ValueError as e:
            if isinstance(e, ScenarioError):
                raise
            raise ScenarioError(f"{w}: {e}") from None
    return OnboardSettings(steady_gain=steady, stuck_after=stuck, faults=tuple(faults))


@dataclass(frozen=True)
class LinkSettings:
    """Link conditions applied to the payload's downlink (probabilities per packet; delays in s)."""

    loss: float = 0.0  # mean fraction of packets lost
    burst_length: float = 1.0  # mean length of a loss burst, packets (Gilbert–Elliott); 1 = independent losses
    delay_s: float = 0.0  # fixed one-way latency (downlink and uplink)
    jitter_s: float = 0.0  # uniform extra latency in [0, jitter_s]
    corruption: float = 0.0  # probability that a packet gets one random bit flipped
    garbage: float = 0.0  # probability that random bytes are inserted before a packet (byte links only)


_LINK = {"loss": (0.0, 0.99), "burst_length": (1.0, 1e6), "delay_s": (0.0, 10.0), "jitter_s": (0.0, 10.0),
         "corruption": (0.0, 1.0), "garbage": (0.0, 1.0)}


def link_settings(scn: Scenario) -> LinkSettings:
    d = scn.sections.get("link", {}) or {}
    where = _where(scn, "link")
    _check_keys(where, d, _LINK)
    return LinkSettings(**{k: _number(where, k, v, *_LINK[k]) for k, v in d.items()})


@dataclass(frozen=True)
class Expectation:
    """What a scenario must give: the verdict, flags that must be raised (each within ``latency_s`` of the first
    injected fault, when there is one), and flags that must not be; and bounds on the onboard and the reference
    errors against the truth (``truth_bounds``: (key, limit) pairs of ``replay.truth_errors.TRUTH_BOUNDS``, deg or
    deg/s as the key says), over the estimates from ``after_s`` on."""

    verdict: str = "pass"
    flags: tuple[str, ...] = ()
    absent: tuple[str, ...] | None = None  # None: every fail-on flag not in ``flags``
    latency_s: float | None = None
    truth_bounds: tuple[tuple[str, float], ...] = ()
    after_s: float = 0.0


_EXPECT = {"verdict": str, "flags": list, "absent": list, "latency_s": float, "after_s": float,
           **{k: float for k in TRUTH_BOUNDS}}


def expectation(scn: Scenario) -> Expectation:
    d = scn.sections.get("expect", {}) or {}
    where = _where(scn, "expect")
    _check_keys(where, d, _EXPECT)
    verdict = d.get("verdict", "pass")
    if verdict not in ("pass", "fail"):
        raise ScenarioError(f"{where}.verdict: expected \"pass\" or \"fail\", got {verdict!r}")

    def names(key):
        v = d.get(key)
        if v is None:
            return None
        if not isinstance(v, list) or any(n not in FLAG_NAMES for n in v):
            raise ScenarioError(f"{where}.{key}: expected a list of flag names from {', '.join(FLAG_NAMES)}")
        return tuple(v)

    lat = d.get("latency_s")
    bounds = tuple((k, _number(where, k, d[k])) for k in TRUTH_BOUNDS if k in d)
    return Expectation(verdict=verdict, flags=names("flags") or (), absent=names("absent"),
                       latency_s=None if lat is None else _number(where, "latency_s", lat),
                       truth_bounds=bounds, after_s=_number(where, "after_s", d.get("after_s", 0.0)))


def monitor_config(scn: Scenario) -> MonitorConfig:
    try:
        return MonitorConfig.from_dict(scn.sections.get("monitor", {}) or {}, where=_where(scn, "monitor"))
    except ValueError as e:
        raise ScenarioError(str(e)) from None


def first_fault_s(scn: Scenario) -> float | None:
    """Start of the earliest injected fault (gyro or onboard), s; None for a nominal scenario."""
    starts = [f.start_s for f in scn.gyro.faults] + [f.start_s for f in onboard_settings(scn).faults]
    return min(starts) if starts else None
