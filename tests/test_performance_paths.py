"""Correctness of the fast paths (issue 7): every one agrees with the readable reference it replaces.

No timings here (benchmarks live in bench/ and docs/performance.md).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from gse.estimation import kernel
from gse.estimation import quaternion as quat
from gse.estimation.mekf import Mekf, quadratic_forms

TOL = 1e-12


@pytest.fixture(scope="module", autouse=True)
def _compiled():
    kernel.warm_up()


def _mixed_inputs(rng, n):
    """A long mixed run: 10 Hz gyro with spin changes, gaps (long steps), ACS at ~1 Hz with sign flips, outliers
    (gate rejections) and a non-finite covariance (not attempted)."""
    out = []
    w = np.zeros(3)
    for i in range(n):
        if i % 400 == 0:
            w = rng.standard_normal(3) * 0.5
        dt = 0.1 if i % 131 else rng.uniform(0.3, 2.5)  # gaps: several sub-steps
        out.append(("p", w + rng.standard_normal(3) * 1e-3 + 0.01, dt))
        if i % 10 == 7:
            kind = "ok"
            if i % 170 == 7:
                kind = "outlier"
            if i % 990 == 7:
                kind = "nan"
            out.append(("u", kind, rng.standard_normal(4), rng.uniform(1e-5, 1e-4, 3), rng.integers(2)))
    return out


def _run_pair(a, b, inputs):
    worst = 0.0
    for item in inputs:
        if item[0] == "p":
            _, u, dt = item
            a.propagate(u, dt)
            b.propagate(u, dt)
        else:
            _, kind, noise, rdiag, flip = item
            scale = {"ok": 0.005, "outlier": 0.5, "nan": 0.005}[kind]
            qm = quat.normalize(a.q[0] + noise * scale)
            if flip:
                qm = -qm
            R = np.diag(rdiag)
            if kind == "nan":
                R = R * np.nan
            n1 = a.update(qm, R)
            n2 = b.update(qm, R)
            assert np.isnan(n1[0]) == np.isnan(n2[0])
            if not np.isnan(n1[0]):
                assert abs(n1[0] - n2[0]) <= 1e-9 * max(1.0, abs(n1[0]))
        worst = max(worst, float(np.max(np.abs(a.q - b.q))), float(np.max(np.abs(a.b - b.b))),
                    float(np.max(np.abs(a.P - b.P)) / np.max(np.abs(a.P))))
    return worst


def test_single_run_kernel_matches_numpy_mekf_over_long_mixed_run():
    rng = np.random.default_rng(7)
    q0 = quat.normalize(rng.standard_normal(4))
    P0 = np.diag([1e-3] * 3 + [1e-5] * 3)
    args = (q0, np.zeros(3), P0, np.array([1e-3, 2e-3, 1.5e-3]), np.array([1e-5, 3e-5, 2e-5]))
    a = Mekf(*args, nis_gate=16.27, max_step_s=0.15)
    b = kernel.KernelMekf(*args, nis_gate=16.27, max_step_s=0.15)
    worst = _run_pair(a, b, _mixed_inputs(rng, 4000))
    assert worst <= TOL, worst
    assert a.updates[0] == b.updates[0] and a.rejected[0] == b.rejected[0]
    assert a.rejected[0] > 0 and a.updates[0] > 100  # the run exercised both branches


def test_single_run_kernel_without_gate():
    rng = np.random.default_rng(8)
    q0 = quat.normalize(rng.standard_normal(4))
    P0 = np.diag([1e-3] * 3 + [1e-5] * 3)
    a = Mekf(q0, np.zeros(3), P0, 1e-3, 1e-5, nis_gate=None)
    b = kernel.KernelMekf(q0, np.zeros(3), P0, 1e-3, 1e-5, nis_gate=None)
    assert _run_pair(a, b, _mixed_inputs(rng, 1500)) <= TOL
    assert a.rejected[0] == b.rejected[0] == 0


def test_batch_kernel_matches_numpy_mekf():
    rng = np.random.default_rng(9)
    B = 40
    q0 = quat.normalize(rng.standard_normal((B, 4)))
    P0 = np.diag([1e-3] * 3 + [1e-5] * 3)
    a = Mekf(q0, np.zeros(3), P0, 1e-3, 1e-5, nis_gate=16.27)
    b = kernel.BatchKernelMekf(q0, np.zeros(3), P0, 1e-3, 1e-5, nis_gate=16.27)
    worst = 0.0
    for i in range(600):
        u = rng.standard_normal((B, 3)) * 0.3
        dt = 0.1 if i % 97 else 0.9
        a.propagate(u, dt)
        b.propagate(u, dt)
        if i % 10 == 3:
            qm = quat.normalize(a.q + rng.standard_normal((B, 4)) * rng.choice([0.003, 0.3], size=(B, 1)))
            R = np.broadcast_to(np.eye(3) * 4e-5, (B, 3, 3))
            active = rng.random(B) < 0.8
            n1 = a.update(qm, R, active)
            n2 = b.update(qm, R, active)
            assert np.array_equal(np.isnan(n1), np.isnan(n2))
            m = ~np.isnan(n1)
            assert np.allclose(n1[m], n2[m], rtol=1e-9, atol=0)
        worst = max(worst, np.max(np.abs(a.q - b.q)), np.max(np.abs(a.b - b.b)),
                    np.max(np.abs(a.P - b.P)) / np.max(np.abs(a.P)))
    assert worst <= TOL
    assert np.array_equal(a.updates, b.updates) and np.array_equal(a.rejected, b.rejected)
    assert a.rejected.sum() > 0


def _study_stats_numpy(q_true, q_hat, b_true, b_hat, P, M):
    """The numpy statistics that ``kernel.study_stats`` replaced in ``replay.montecarlo.run_study``."""
    e_att = quat.error_angle_vector(q_true, q_hat)
    e_bias = b_true - b_hat
    pd = np.diagonal(P, axis1=1, axis2=2)
    n6, n3 = quadratic_forms(P, np.concatenate([e_att, e_bias], axis=1))
    return dict(
        ss_att=np.sum(e_att * e_att, axis=0), ss_bias=np.sum(e_bias * e_bias, axis=0),
        ms_patt=np.sum(pd[:, :3], axis=0), ms_pbias=np.sum(pd[:, 3:], axis=0),
        nees=np.mean(n6), nees_att=np.mean(n3), kept_att=e_att[:M], kept_bias=e_bias[:M],
        kept_dq=quat.positive(quat.multiply(q_true[:M], quat.conjugate(q_hat[:M]))),
    )


def test_study_stats_kernel_matches_numpy():
    rng = np.random.default_rng(10)
    B, M = 300, 50
    q_true = quat.normalize(rng.standard_normal((B, 4)))
    q_hat = quat.normalize(q_true + rng.standard_normal((B, 4)) * 0.01)
    q_hat[::3] *= -1.0  # both signs of δq4
    b_true = rng.standard_normal((B, 3)) * 1e-2
    b_hat = b_true + rng.standard_normal((B, 3)) * 1e-3
    L = rng.standard_normal((B, 6, 6)) * 1e-2
    P = L @ np.swapaxes(L, 1, 2) + np.eye(6) * 1e-6
    ref = _study_stats_numpy(q_true, q_hat, b_true, b_hat, P, M)
    got = {k: np.zeros(3) for k in ("ss_att", "ss_bias", "ms_patt", "ms_pbias")}
    got["kept_att"], got["kept_bias"], got["kept_dq"] = np.zeros((M, 3)), np.zeros((M, 3)), np.zeros((M, 4))
    got["nees"], got["nees_att"] = kernel.study_stats(
        q_true, q_hat, b_true, b_hat, P, got["ss_att"], got["ss_bias"], got["ms_patt"], got["ms_pbias"],
        got["kept_att"], got["kept_bias"], got["kept_dq"])
    for k, v in ref.items():
        np.testing.assert_allclose(got[k], v, rtol=1e-10, atol=TOL, err_msg=k)


def test_kernel_rotation_quaternion_series_branch():
    """The small-angle branch (|Δθ| < 1e-6) is taken the same way as gse.estimation.quaternion.rotation_quaternion."""
    for d in ([1e-9, -2e-9, 3e-10], [0.0, 0.0, 0.0], [0.3, -0.1, 0.2]):
        r = np.empty(4)
        kernel._rotq(d[0], d[1], d[2], r)
        np.testing.assert_allclose(r, quat.rotation_quaternion(np.array(d)), rtol=0, atol=1e-16)
    assert math.isfinite(r[3])


def _strip_volatile(d):
    """Summary without wall-clock and path fields."""
    if isinstance(d, dict):
        return {k: _strip_volatile(v) for k, v in d.items()
                if k not in ("outputs", "wall_time_s", "started", "finished", "elapsed_s", "wall_clock", "source",
                             "processing_s", "rate_msgs_s", "block_path", "startup")}
    if isinstance(d, list):
        return [_strip_volatile(v) for v in d]
    return d


def _close(a, b, path=""):
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-9, abs=1e-12), path
    else:
        assert a == b, path


def test_station_summary_same_with_compiled_and_numpy_reference(tmp_path, monkeypatch):
    """`gse analyze` of one log with gaps in both streams: the station on the compiled reference rules (block path)
    gives the summary of the per-item station on the numpy oracle of those rules (tests/reference_oracle.py)."""
    import json

    from gse.cli.commands import main as gse_main
    from gse.station import block_station, pipeline
    from reference_oracle import NumpyReference
    from replay.payload import simulate
    from replay.recordings import write_tlog
    from replay.scenario import load_scenario

    log = tmp_path / "x.tlog"
    samples = list(simulate(dataclasses.replace(load_scenario("static"), duration_s=40.0)))
    write_tlog(log, [x for i, x in enumerate(samples) if i % 37 != 5])  # with gaps in both streams
    outs = []
    for name in ("compiled", "numpy"):
        if name == "numpy":
            monkeypatch.setattr(pipeline, "ReferenceFilter", NumpyReference)
            monkeypatch.setattr(block_station.BlockRunner, "_import", lambda self, blk: None)
        out = tmp_path / name
        gse_main(["analyze", str(log), "--out", str(out), "--quiet", "--no-report"])
        summary = json.loads((out / "summary.json").read_text())
        outs.append(_strip_volatile(summary))
        assert (summary["block_path"]["kernel_items"] > 0) == (name == "compiled")
    assert outs[0]["payloads"]["1"]["reference"]["gaps"]  # the gap rule was exercised
    _close(outs[0], outs[1])


def test_recorder_raw_mavlink_fast_format_equals_json(tmp_path):
    """``Recorder.raw`` formats /raw/mavlink directly; the bytes equal the JSON encoder's for the same message."""
    import base64
    import os

    from mcap.reader import make_reader

    from decoders.source import Received
    from gse.recording.recorder import Recorder, encode_json

    rng = np.random.default_rng(1)
    blobs = [bytes(rng.integers(0, 256, size=n, dtype=np.uint8)) for n in (0, 1, 2, 3, 17, 280)]
    path = tmp_path / "raw.mcap"
    with Recorder(path, transport="mavlink") as rec:
        for i, b in enumerate(blobs):
            rec.raw(Received(1_767_225_600_000_000_000 + i, "mavlink", b, []))
    with open(path, "rb") as f:
        msgs = [m for _, _, m in make_reader(f).iter_messages(topics=["/raw/mavlink"])]
    assert len(msgs) == len(blobs)
    for i, (m, b) in enumerate(zip(msgs, blobs)):
        t = 1_767_225_600_000_000_000 + i
        assert m.data == encode_json({"rx_time_ns": t, "data": base64.b64encode(b).decode("ascii")})
    assert os.path.getsize(path) > 0


def test_analyze_mcap_messages_identical_with_fast_and_stock_recorder(tmp_path, monkeypatch):
    """`gse analyze` with the recorder's fast paths (batch chunk packing, its own chunk finaliser) and with mcap's
    stock writer path: every recorded message (topic, times, sequence, bytes), the statistics and the chunking are
    the same."""
    import functools

    from mcap.reader import make_reader

    from gse.cli import run as run_mod
    from gse.cli.commands import main as gse_main
    from gse.recording.recorder import Recorder
    from replay.payload import simulate
    from replay.recordings import write_tlog
    from replay.scenario import load_scenario

    log = tmp_path / "y.tlog"
    write_tlog(log, simulate(dataclasses.replace(load_scenario("static"), duration_s=40.0)))
    contents = []
    for fast in (True, False):
        monkeypatch.setattr(run_mod, "Recorder", functools.partial(Recorder, fast=fast))
        out = tmp_path / f"fast_{fast}"
        gse_main(["analyze", str(log), "--out", str(out), "--quiet", "--no-report", "--chunk-interval", "1"])
        with open(out / "run.mcap", "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            contents.append(([(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                              for _, c, m in reader.iter_messages()],
                             summary.chunk_indexes, summary.statistics))
    assert len(contents[0][0]) > 1000
    assert len(contents[0][1]) > 30  # one-second chunks, their indexes packed as they close on the fast path
    assert contents[0][0] == contents[1][0]  # every message
    assert contents[0][2] == contents[1][2]  # the statistics record
    # the chunks hold the same messages (the zstd level differs: compressed sizes and file offsets do too)
    def chunk_view(indexes):
        return [(ci.message_start_time, ci.message_end_time, ci.uncompressed_size, ci.compression,
                 sorted(ci.message_index_offsets)) for ci in indexes]
    assert chunk_view(contents[0][1]) == chunk_view(contents[1][1])


def test_compiled_comparison_equals_its_python_code_bit_for_bit():
    """The monitor's compiled comparison (gse.station.rules.comparison_numbers) gives exactly the numbers of the same code
    run by Python, on random states and on the edge cases: negative, zero and NaN variances, a covariance that is
    not positive definite, a quaternion with a negative scalar part."""
    from gse.station.rules import comparison_numbers as _compare_numbers

    rng = np.random.default_rng(7)
    cases = []
    for k in range(300):
        oq = rng.normal(size=4)
        oq /= np.linalg.norm(oq)
        rq = oq + rng.normal(scale=10.0 ** rng.uniform(-8, 0), size=4)
        rq /= np.linalg.norm(rq)
        L = rng.normal(size=(6, 6)) * 10.0 ** rng.uniform(-5, -2)
        P = L @ L.T
        C = rng.normal(size=(6, 6)) * 10.0 ** rng.uniform(-5, -2)
        oc = list((C @ C.T)[np.triu_indices(6)])
        if k % 7 == 0:
            oc[0] = -abs(oc[0])  # negative variance
        if k % 11 == 0:
            oc[18] = float("nan")
        if k % 13 == 0:
            P[3, 3] = 0.0  # zero reference variance
        if k % 5 == 0:
            oq = -oq  # same rotation, other sign: the error vector must not flip
        cases.append((tuple(oq.tolist()), tuple(rng.normal(scale=1e-3, size=3).tolist()), tuple(oc), rq,
                      rng.normal(scale=1e-3, size=3), np.ascontiguousarray(P)))
    for oq, ob, oc, rq, rb, P in cases:
        a, b = np.zeros(25), np.zeros(25)
        _compare_numbers(oq, ob, oc, rq, rb, P, a)
        _compare_numbers.py_func(oq, ob, oc, rq, rb, P, b)
        assert a.tobytes() == b.tobytes()  # bit for bit, NaNs included
    flags = np.array([[_compare_numbers(*c, np.zeros(25))[i] for i in (5, 11, 18, 21, 24)] for c in cases])
    assert flags.min() == 0.0 and flags.max() == 1.0  # the edge cases were really exercised


def test_reference_rules_follow_the_documented_feeding_on_the_numpy_mekf():
    """``ReferenceFilter``'s compiled rules (``reference.on_gyro`` / ``on_acs``) against an oracle written from the
    module's documented rules on the readable numpy ``Mekf``: start at the first ACS attitude with
    ``P = diag(R, σ_b0²)``; each gyro sample propagates with the rate held so far, then holds ``W⁺s`` (``W₋ᵢ⁻¹s₋ᵢ`` and
    the 3-gyro noise for a saturated gyro i, the previous rate for two); a counter gap of m widens the attitude
    covariance by ``σ_v²Δt(m+1)m``; ACS updates at their times through the NIS gate. A long run with turning rates,
    gaps, saturated samples and a rejected ACS attitude."""
    import math

    from decoders.samples import AcsAttitude, GyroSample
    from gse.estimation.mekf import Mekf
    from gse.station.config import StationConfig
    from gse.station.reference import ReferenceFilter, three_gyro_noise

    st = StationConfig().reference_settings()
    geo = st.geometry
    cov = (1e-6, 0.0, 0.0, 1e-6, 0.0, 1e-6)
    R = np.eye(3) * 1e-6
    ref = ReferenceFilter(st)
    rng = np.random.default_rng(3)
    q0 = (0.0, 0.0, 0.0, 1.0)
    assert ref.on_acs(AcsAttitude(1, 0, 0, q0, cov, 0)) == (None, True, None)
    P0 = np.zeros((6, 6))
    P0[:3, :3] = R
    P0[3:, 3:] = np.eye(3) * np.asarray(st.initial_bias_sigma) ** 2
    m = Mekf(np.array(q0), np.zeros(3), P0, st.sigma_v, st.sigma_u, nis_gate=st.nis_gate,
             max_step_s=1.5 / st.gyro_rate_hz)
    gq3 = three_gyro_noise(st)
    u, t, counter, acs_counter, gaps, sat_seen, unobs = np.zeros(3), 0, 0, 0, 0, 0, 0
    dt = 1.0 / st.gyro_rate_hz
    for k in range(1, 2001):
        step = 4 if k % 397 == 0 else 1  # now and then 3 samples lost
        counter += step
        t_new = t + step * 100_000
        m.propagate(u, (t_new - t) * 1e-6)
        t = t_new
        if step > 1:
            miss = step - 1
            m.P[0, [0, 1, 2], [0, 1, 2]] += np.asarray(st.sigma_v) ** 2 * dt * (miss + 1) * miss
            gaps += 1
        rates = 0.1 * math.sin(k / 50.0) + rng.normal(scale=1e-3, size=4)
        status = 0x04 if k % 211 == 0 else 0x03 if k % 503 == 0 else 0
        gap = ref.on_gyro(GyroSample(1, t, counter, tuple(rates.tolist()), status, 20.0))
        assert (gap is not None) == (step > 1) and (gap is None or gap.count == step - 1)
        if status == 0:
            u = geo.pinv @ rates
            m.set_process_noise(None)
        elif status == 0x04:
            u = geo.body_rate(rates, exclude=2)
            m.set_process_noise(gq3[2])
            sat_seen += 1
        else:
            unobs += 1  # two gyros at full scale: the previous rate (and noise) held
        if k % 10 == 5:  # the ACS at 1 Hz, mid-way between gyro samples; one far off (rejected by the gate)
            acs_counter += 1
            qm = m.q[0].copy() if k != 1005 else np.array([0.0, 0.6, 0.0, 0.8])
            t_a = t + 50_000
            m.propagate(u, 0.05)
            t = t_a
            nis, acc, g = ref.on_acs(AcsAttitude(1, t_a, acs_counter, tuple(qm.tolist()), cov, 0))
            nis_o = float(m.update(qm, R)[0])
            assert g is None and nis == pytest.approx(nis_o, rel=1e-9, abs=1e-12) and acc == (nis_o <= st.nis_gate)
    assert ref.gyro_used == 2000 and ref.time_us == t and ref.saturated_samples == sat_seen + unobs
    assert ref.unobservable_samples == unobs and ref.rejected == int(m.rejected[0]) == 1
    assert ref.updates == int(m.updates[0]) and gaps == 5
    q, b, P = ref.estimate()
    assert np.abs(q - m.q[0]).max() <= 1e-12 and np.abs(b - m.b[0]).max() <= 1e-12
    assert np.abs(P - m.P[0]).max() <= 1e-9 * np.abs(m.P[0]).max()
    assert not np.allclose(q, q0)  # it really turned
