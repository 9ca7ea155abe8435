"""A replay's estimates against the truth: the onboard and the reference attitude and bias errors (docs/replay.md).

A replay knows what a live run cannot: the true attitude (``replay.truth.Motion`` of the scenario, exact) and the
true gyro bias (the sensors' modelled bias, turn-on plus random walk, recomputed from the run's seed:
``GyroArray.bias_history``). ``truth_errors`` reads a finished run's ``run.mcap`` back (``/payload/estimate``, the
onboard filter's estimates as the station decoded them, and ``/reference/estimate``, the station's reference at
the same times) and compares each estimate with the truth at its payload time, so the station code is not touched:
whatever the station did, the log says it.

- attitude error: the full rotation angle of ``q̂ ⊗ q_true⁻¹`` (deg), exact for any size;
- bias error: ``|b̂ − b_true|`` (deg/s), ``b_true`` the body-frame bias of the gyros the estimate uses: ``W⁺ b_s``
  for all four, ``W₃⁻¹ b_s,3`` for three (the onboard ``gyros_in_use`` mask; the reference's ``excluded_gyro``).
  A gyro fault is not bias: a filter that kept a faulty gyro shows the fault in its bias error;
- the filter's own 1σ: ``√trace P_θθ`` (deg) and ``√trace P_bb`` (deg/s) of its reported covariance, the RMS a
  consistent filter expects of the error angle and of the bias error norm.

Over the estimates with payload time ≥ ``after_s`` (skip convergence), per source: max (with its time and the
filter's σ there), RMS and last of each error, the largest error/σ, and ``overconfident_s``: the longest stretch
of consecutive estimates (first to last) whose attitude error exceeds both ``OVERCONFIDENT_DEG`` and
``OVERCONFIDENT_NSIGMA`` × the filter's own σ (issue 15: "100° off while claiming 1°"). An estimate with a
non-finite value (the decoder passes none; a log written otherwise might) is counted as ``invalid`` and left out.
"""

from __future__ import annotations

import math
import os

import numpy as np

from gse.estimation import quaternion as quat
from gse.recording.logread import read_messages

from .scenario import Scenario
from .sensors import GyroArray
from .truth import Motion

SOURCES = {"onboard": "/payload/estimate", "reference": "/reference/estimate"}
#: an attitude error counts towards ``overconfident_s`` when above both this (deg) ...
OVERCONFIDENT_DEG = 2.0
#: ... and this many times the filter's own σ
OVERCONFIDENT_NSIGMA = 5.0
#: the diagonal of a 6×6 covariance in its 21-number upper triangle (row-major)
_DIAG = np.array([0, 6, 11, 15, 18, 20])


def sensor_bias_history(scn: Scenario, seed: int, samples: int) -> np.ndarray:
    """The true per-sensor bias (samples, 4) rad/s of a replay of ``scn`` with ``seed`` at each gyro sample k
    (payload time k·period), as the simulated payload's gyros (``default_rng([seed, 1])``) had it."""
    g = GyroArray(scn.gyro, np.random.default_rng([seed, 1]), 1)
    return g.bias_history(samples)[:, 0, :]


def body_bias_through(W: np.ndarray, b_s: np.ndarray, used: np.ndarray) -> np.ndarray:
    """Body-frame bias (N, 3) of sensor biases ``b_s`` (N, 4) through the gyros of mask ``used`` (N,) (bit i =
    gyro i): the least-squares solution on those gyros (``W⁺`` for four, ``W₃⁻¹`` for three); with fewer than
    three, all four."""
    out = np.empty((len(b_s), 3))
    for mask in np.unique(used):
        rows = [i for i in range(4) if int(mask) >> i & 1]
        if len(rows) < 3:
            rows = [0, 1, 2, 3]
        sel = used == mask
        out[sel] = b_s[sel][:, rows] @ np.linalg.pinv(W[rows]).T
    return out


def _read(mcap_path, system_id: int) -> dict[str, dict[str, list]]:
    cols = {k: {"t": [], "q": [], "b": [], "diag": [], "used": []} for k in SOURCES}
    by_topic = {v: k for k, v in SOURCES.items()}
    for topic, _log_ns, d in read_messages(mcap_path, topics=set(by_topic)):
        if d.get("system_id", system_id) != system_id:
            continue
        c = cols[by_topic[topic]]
        cov = d.get("cov") or [None] * 21
        c["t"].append(int(d["time_us"]) * 1e-6)
        c["q"].append([math.nan if x is None else x for x in d.get("q") or [None] * 4])
        c["b"].append([math.nan if x is None else x for x in d.get("bias") or [None] * 3])
        c["diag"].append([math.nan if cov[i] is None else cov[i] for i in _DIAG])
        if topic == "/payload/estimate":
            c["used"].append(int(d.get("gyros_in_use", 0b1111)))
        else:
            ex = d.get("excluded_gyro")
            c["used"].append(0b1111 if ex is None else 0b1111 & ~(1 << int(ex)))
    return cols


def _stats(t: np.ndarray, err: np.ndarray, sig: np.ndarray) -> dict:
    if not len(err):
        return {"max": None, "max_at_s": None, "rms": None, "last": None}, {"at_max": None, "last": None}
    i = int(np.argmax(err))
    e = {"max": float(err[i]), "max_at_s": float(t[i]), "rms": float(np.sqrt(np.mean(err**2))),
         "last": float(err[-1])}
    s = {"at_max": float(sig[i]), "last": float(sig[-1])}
    return e, s


def _longest(t: np.ndarray, bad: np.ndarray) -> float:
    """The longest run of consecutive True in ``bad``, from its first to its last time (s)."""
    best, start = 0.0, None
    for k in range(len(bad)):
        if bad[k]:
            start = t[k] if start is None else start
            best = max(best, float(t[k] - start))
        else:
            start = None
    return best


def truth_errors(mcap_path: str | os.PathLike, scn: Scenario, seed: int, *, system_id: int = 1,
                 after_s: float = 0.0) -> dict:
    """The onboard and the reference errors against the truth of a replay's ``run.mcap`` (module docstring): the
    ``summary.json`` ``truth`` block."""
    cols = _read(mcap_path, system_id)
    period_us = int(round(1e6 / scn.gyro.rate_hz))
    n_samples = int(round(scn.duration_s * 1e6)) // period_us + 1
    times = [t for c in cols.values() for t in c["t"]]
    if times:
        n_samples = max(n_samples, int(round(max(times) * 1e6)) // period_us + 1)
    b_s = sensor_bias_history(scn, seed, n_samples)
    W = scn.gyro.geometry.W
    motion = Motion.from_config(scn.motion)
    q0 = np.asarray(scn.motion.initial_attitude, dtype=float)
    out: dict = {"after_s": float(after_s), "system_id": system_id,
                 "overconfident_rule": {"deg": OVERCONFIDENT_DEG, "nsigma": OVERCONFIDENT_NSIGMA}}
    for name, c in cols.items():
        t = np.asarray(c["t"], dtype=float)
        keep = t >= after_s
        t = t[keep]
        q = np.asarray(c["q"], dtype=float).reshape(-1, 4)[keep]
        b = np.asarray(c["b"], dtype=float).reshape(-1, 3)[keep]
        diag = np.asarray(c["diag"], dtype=float).reshape(-1, 6)[keep]
        used = np.asarray(c["used"], dtype=np.int64)[keep]
        ok = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(b), axis=1) & np.all(np.isfinite(diag), axis=1)
        ok &= np.linalg.norm(q, axis=1) > 0.5
        t, q, b, diag, used = t[ok], q[ok], b[ok], diag[ok], used[ok]
        k = np.clip(np.rint(t * 1e6 / period_us).astype(np.int64), 0, n_samples - 1)
        if len(t):
            att = np.degrees(quat.angle_between(quat.normalize(q), motion.attitude(t, q0)))
            bias_err = np.degrees(np.linalg.norm(b - body_bias_through(W, b_s[k], used), axis=1))
        else:
            att = bias_err = np.empty(0)
        att_sig = np.degrees(np.sqrt(np.maximum(diag[:, :3].sum(axis=1), 0.0)))
        bias_sig = np.degrees(np.sqrt(np.maximum(diag[:, 3:].sum(axis=1), 0.0)))
        ae, asg = _stats(t, att, att_sig)
        be, bsg = _stats(t, bias_err, bias_sig)
        with np.errstate(divide="ignore", invalid="ignore"):
            nsig = np.where(att_sig > 0, att / att_sig, np.inf)
        bad = (att > OVERCONFIDENT_DEG) & (att > OVERCONFIDENT_NSIGMA * att_sig)
        out[name] = {
            "estimates": int(len(t)),
            "invalid": int((~ok).sum()),
            "attitude_error_deg": ae,
            "attitude_sigma_deg": asg,
            "attitude_error_nsigma_max": float(np.max(nsig)) if len(t) and np.isfinite(np.max(nsig)) else None,
            "overconfident_s": _longest(t, bad),
            "bias_error_dps": be,
            "bias_sigma_dps": bsg,
        }
    return out


#: ``[expect]`` truth bounds: key → (source, quantity, statistic); e.g. ``reference_attitude_error_max_deg``
TRUTH_BOUNDS = {
    f"{src}_{what}_error_{stat}_{unit}": (src, f"{what}_error_{unit}", stat)
    for src in SOURCES for what, unit in (("attitude", "deg"), ("bias", "dps")) for stat in ("max", "rms", "last")
}


def check_truth_bounds(truth: dict | None, bounds) -> dict[str, dict]:
    """The bounds of ``bounds`` ((key, limit) pairs of ``TRUTH_BOUNDS`` keys) that ``truth`` (``truth_errors``)
    exceeds: key → {value, limit, at_s (the max's time, for a max)}; a bound with nothing to check (no estimate
    after ``after_s``, or no truth at all) is exceeded with value None."""
    out = {}
    for key, limit in bounds:
        src, q, stat = TRUTH_BOUNDS[key]
        block = ((truth or {}).get(src) or {}).get(q) or {}
        v = block.get(stat)
        if v is None or not v <= limit:
            e = {"value": v, "limit": limit}
            if stat == "max":
                e["at_s"] = block.get("max_at_s")
            out[key] = e
    return out
