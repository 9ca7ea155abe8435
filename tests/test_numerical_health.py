"""Numerical health: the reference MEKF's state stays finite, normalised, symmetric and positive definite under
faults and gaps (a short version of bench/numerical_health.py), and a NaN or infinity in a sample is rejected
before the filter — by the MAVLink and CAN decoders, and through the whole station."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from decoders.can import CanDecoder, CanEncoder
from decoders.mavlink import MavlinkDecoder, MavlinkEncoder
from decoders.samples import AcsAttitude, GyroSample, OnboardEstimate, PayloadStatus
from gse.station.config import StationConfig
from gse.recording.logread import read_messages
from gse.estimation.mekf import Mekf, initial_covariance
from gse.cli.run import run_station
from decoders.links import open_source
from replay.recordings import write_tlog

ROOT = Path(__file__).parents[1]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(Path(__file__).parent))
import numerical_health  # noqa: E402
from reliability_helpers import samples  # noqa: E402

NAN, INF = math.nan, math.inf


def test_short_soak_of_the_batched_filter_keeps_a_healthy_state():
    """20 runs × 5,000 steps (100,000 filter steps) with faults, gaps, outliers and extreme R, every step checked."""
    res = numerical_health.run(runs=20, steps=5000, seed=3)
    assert res["violations"] == []
    assert res["filter_steps"] == 100_000
    assert res["max_quaternion_norm_error"] <= 1e-12
    assert res["max_covariance_asymmetry"] == 0.0
    assert res["min_covariance_eigenvalue"] > 0.0
    assert res["updates_rejected_by_gate"] > 0  # the outliers were gated, not swallowed


def test_long_gap_and_extreme_covariances():
    """A one-hour gap in one propagate call (24,000 sub-steps), then updates with R from 1e-14 to 1e6 rad²."""
    f = Mekf(np.array([0.0, 0.0, 0.0, 1.0]), np.zeros(3), initial_covariance(0.1, 0.01),
             sigma_v=1e-3, sigma_u=1e-5, nis_gate=16.27)
    f.propagate(np.array([0.5, -0.3, 4.0]), 3600.0)  # an hour without gyro data
    chk = numerical_health.Checker(1)
    chk(f, 1, "gap")
    for r in (1e-14, 1e-8, 1.0, 1e6):
        f.update(f.q.copy(), np.eye(3) * r)
        chk(f, 2, f"update R={r:g}")
        f.propagate(np.array([0.0, 0.0, 4.0]), 0.1)
        chk(f, 3, "propagate")
    assert chk.violations == []


# ------------------------------------------------------------------------------------------------ NaN / inf
def _poisoned(t0: int = 5_000_000, sid: int = 1):
    q = (0.0, 0.0, 0.0, 1.0)
    cov3 = (1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-4)
    cov6 = tuple(1e-4 if i in (0, 6, 11, 15, 18, 20) else 0.0 for i in range(21))
    return [
        GyroSample(sid, t0, 1, (NAN, 0.0, 0.0, 0.0), 0, 20.0),
        GyroSample(sid, t0 + 1, 2, (0.0, INF, 0.0, 0.0), 0, 20.0),
        GyroSample(sid, t0 + 2, 3, (0.0, 0.0, 0.0, -INF), 0, 20.0),
        GyroSample(sid, t0 + 3, 4, (0.0, 0.0, 0.0, 0.0), 0, NAN),
        AcsAttitude(sid, t0 + 4, t0, (NAN, 0.0, 0.0, 1.0), cov3, 1),
        AcsAttitude(sid, t0 + 5, t0, q, (INF,) + cov3[1:], 2),
        OnboardEstimate(sid, t0 + 6, q, (0.0, NAN, 0.0), cov6, 15, 1),
        OnboardEstimate(sid, t0 + 7, (0.0, 0.0, INF, 1.0), (0.0, 0.0, 0.0), cov6, 15, 1),
        OnboardEstimate(sid, t0 + 8, q, (0.0, 0.0, 0.0), (NAN,) + cov6[1:], 15, 1),
        PayloadStatus(sid, t0 + 9, 2, 1, 0, 0, 0, NAN),
    ]


def test_mavlink_decoder_rejects_non_finite_values():
    enc = MavlinkEncoder(1, 191)
    dec = MavlinkDecoder()
    bad = _poisoned()
    out = []
    for s in bad:
        out += dec.feed(enc.encode(s))
    assert out == []
    assert dec.stats.rejected == {"non_finite": len(bad)}
    assert dec.stats.frames_in == len(bad) and dec.stats.crc_failures == 0


def test_can_decoder_rejects_non_finite_values():
    enc = CanEncoder(1)
    dec = CanDecoder()
    bad = _poisoned()
    out = []
    for s in bad:
        for fr in enc.encode(s):
            out += dec.feed(fr)
    assert out == []
    assert dec.stats.rejected == {"non_finite": len(bad)}


def test_station_never_feeds_a_nan_to_the_filter(tmp_path):
    """A 30 s telemetry stream with 10 poisoned samples every 5 s (NaN/inf in every float field kind), through a
    .tlog and the whole station: every poisoned sample is counted ``non_finite``, none is processed, and every
    reference estimate recorded is finite."""
    good = samples(30.0)
    stream = []
    poisoned = 0
    for s in good:
        stream.append(s)
        if s.__class__ is GyroSample and s.counter % 50 == 25:
            for p in _poisoned(t0=s.time_us + 10):
                stream.append(p)
                poisoned += 1
    # keep payload-time order (the validator rejects time going backwards first otherwise)
    stream.sort(key=lambda s: s.time_us)
    tlog = tmp_path / "poisoned.tlog"
    write_tlog(tlog, stream)
    cfg = StationConfig()
    res = run_station(open_source(str(tlog), limits=cfg.limits()), tmp_path / "out", cfg, write_report=False)
    s = res.summary
    assert s["link"]["rejected"].get("non_finite") == poisoned > 0
    assert s["counts"]["gyro"] == sum(1 for x in good if isinstance(x, GyroSample))
    ref = s["payloads"]["1"]["reference"]
    assert ref["initialised"] and ref["gyro_used"] <= s["counts"]["gyro"]
    n = 0
    for topic, _t, d in read_messages(res.paths["mcap"], topics=["/reference/estimate"]):
        vals = list(d["q"]) + list(d["bias"]) + [x for x in np.ravel(d.get("cov", d.get("P", [])))]
        assert all(v is not None and math.isfinite(v) for v in vals)
        n += 1
    assert n > 100
    (tmp_path / "nan_figures.json").write_text(json.dumps({"poisoned": poisoned, "reference_estimates": n}))
