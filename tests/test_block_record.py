"""The block path of the recorder on real files: message templates rendered in bulk (gse.recording.block_record) give the
bytes ``Recorder.sample/reference/metrics/raw`` write, and ``Recorder.write_block`` gives the file the per-message
``_write`` loop gives, byte for byte (chunk closes by log time and by size, sequence numbers, statistics, indexes).
"""

from __future__ import annotations

import base64
import time

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader

from decoders.samples import AcsAttitude, GyroSample, OnboardEstimate, PayloadStatus
from gse.recording import block_record as B
from gse.recording.block_record import assemble, literal_part
from gse.recording.recorder import Recorder

T0 = 1_765_000_000_000_000_000  # ns
I64_MIN, I64_MAX = -(1 << 63), (1 << 63) - 1
EDGE_FLOATS = [0.0, -0.0, 1.0, -1.0, 0.1, 0.3, 1e-5, 1e-4, 1e-6, 1e-7, 3.2e-05, -1.5e-7, 1e15, 1e16, 1e17, 1e21,
               1e22, 1e23, 2.5e20, 5e-324, -5e-324, 2.2250738585072014e-308, 2.225073858507201e-308,
               1.7976931348623157e308, -1.7976931348623157e308, 9007199254740993.0, float(2 ** 53), float(2 ** 63),
               float(-2 ** 63), float(2 ** 64), 123456789012345678.0, 12345.678, 1e300, 1e-300,
               float("nan"), float("inf"), float("-inf"), 21.5, 0.30000001192092896]


def topic_messages(path, topic):
    with open(path, "rb") as f:
        return [m.data for _, _, m in make_reader(f).iter_messages(topics=[topic], log_time_order=False)]


def random_floats(rng, n):
    """A mix of the values the station sees (float32 widened to double, normal doubles), every exponent range
    (random bit patterns, subnormals included) and the edge values."""
    k = n // 4
    a = [rng.standard_normal(k).astype(np.float32).astype(np.float64),
         rng.standard_normal(k) * 10.0 ** rng.integers(-12, 12, k),
         rng.integers(-(1 << 62), 1 << 62, k, dtype=np.int64).view(np.float64),  # any exponent, NaNs too
         rng.integers(-(1 << 60), 1 << 60, n - 3 * k).astype(np.float64)]
    x = np.concatenate(a)
    m = max(n // 8, 1)  # an eighth of the values: edge values
    x[rng.integers(0, n, m)] = np.array(EDGE_FLOATS)[rng.integers(0, len(EDGE_FLOATS), m)]
    return x


def random_ints(rng, n, lo=I64_MIN, hi=I64_MAX):
    x = rng.integers(lo, hi, n, dtype=np.int64, endpoint=True)
    x //= 10 ** rng.integers(0, 19, n)  # every number of digits
    edges = np.clip(np.array([0, -1, 1, 9, 10, -10, 99, 100, lo, hi, lo + 1, hi - 1], dtype=np.int64), lo, hi)
    m = max(n // 8, 1)
    x[rng.integers(0, n, m)] = edges[rng.integers(0, len(edges), m)]
    return x


def py(x):
    """A float the way the samples hold it (a Python float); NaN stays NaN."""
    return float(x)


# -- the float format ---------------------------------------------------------------------------------------------

def test_orjson_formats_numpy_float64_elements_as_python_floats():
    """The premise of Template.render: orjson's text of a float64 array is, number by number, orjson's text of each
    element as a Python float (and of np.float64 scalars in dicts); NaN and ±inf are null."""
    rng = np.random.default_rng(11)
    x = np.concatenate([random_floats(rng, 200_000), np.array(EDGE_FLOATS),
                        rng.integers(1, 1 << 52, 20_000, dtype=np.int64).view(np.float64)])  # subnormals
    parts = orjson.dumps(x, option=orjson.OPT_SERIALIZE_NUMPY)[1:-1].split(b",")
    assert len(parts) == len(x)
    assert parts == [orjson.dumps(v) for v in x.tolist()]
    assert [orjson.dumps(np.float64(v), option=orjson.OPT_SERIALIZE_NUMPY) for v in EDGE_FLOATS] == \
        [orjson.dumps(v) for v in EDGE_FLOATS]
    assert orjson.dumps([float("nan"), float("inf"), float("-inf")]) == b"[null,null,null]"


def test_template_formats_ints_and_floats_like_the_encoder():
    rng = np.random.default_rng(3)
    n = 20_000
    ints = random_ints(rng, 7 * n).reshape(n, 7)
    floats = random_floats(rng, n).reshape(n, 1)
    data, off = B.STATUS.render(ints, floats)
    assert off.shape == (n + 1,) and off[0] == 0 and off[-1] == len(data)
    for i in range(0, n, 7):
        want = orjson.dumps(dict(zip(("system_id", "time_us", "mode", "gyro_count", "acs_accepted", "acs_rejected",
                                      "resets"), ints[i].tolist())) | {"cpu_load": floats[i, 0].item()})
        assert bytes(data[off[i]:off[i + 1]]) == want == B.STATUS.format(ints[i], floats[i])
    # a hand-made template: empty pieces, adjacent slots, only one kind, no messages
    t = B.Template([b"", b"", b"|", b""], "ifi")
    d, o = t.render(np.array([[-5, 7], [I64_MIN, I64_MAX]]), np.array([[0.5], [np.nan]]))
    assert bytes(d) == b"-50.5|7" + b"-9223372036854775808null|9223372036854775807" and o.tolist() == [0, 7, 51]
    d, o = B.Template([b"[", b"]"], "f").render(None, np.array([[1e-7], [-0.0]]))
    assert bytes(d) == b"[1e-7][-0.0]"
    d, o = B.GYRO.render(np.zeros((0, 4), dtype=np.int64), np.zeros((0, 5)))
    assert len(d) == 0 and o.tolist() == [0]
    with pytest.raises(ValueError):
        B.GYRO.render(np.zeros((2, 3), dtype=np.int64), np.zeros((2, 5)))
    with pytest.raises(ValueError):
        B.Template([b"a"], "i")
    # float32 input is widened first: the text of the double, as the recorder writes a widened Python float
    f32 = rng.standard_normal((50, 5)).astype(np.float32)
    i4 = random_ints(rng, 200).reshape(50, 4)
    assert np.array_equal(B.GYRO.render(i4, f32)[0], B.GYRO.render(i4, f32.astype(np.float64))[0])


# -- every template against the real recorder ---------------------------------------------------------------------

def record_and_render(tmp_path, n=400, seed=5):
    """Record n random samples of each kind (plus reference and metrics dicts) with a real Recorder; returns the
    path and, per topic, the (ints, floats) rows given to the templates for the same messages."""
    rng = np.random.default_rng(seed)
    path = tmp_path / "per_message.mcap"
    rows = {t: ([], []) for t in ("/payload/gyro", "/payload/acs_attitude", "/payload/estimate", "/payload/status",
                                  "/reference/estimate", "/monitor/metrics", "pose")}

    def put(topic, ints, floats):
        rows[topic][0].append([int(v) for v in ints])
        rows[topic][1].append([float(v) for v in floats])

    tu_lim = 9_000_000_000_000_000  # time_us × 1000 must fit an MCAP u64 publish time
    with Recorder(path, transport="mavlink") as rec:
        for i in range(n):
            log = T0 + i * 7_000_011 + int(rng.integers(0, 1000))
            ids = random_ints(rng, 6)
            tus = random_ints(rng, 2, -tu_lim, tu_lim)
            f = random_floats(rng, 64)
            if i % 3 == 0:  # the float32 values the payload really sends, widened
                with np.errstate(over="ignore", invalid="ignore"):
                    f = f.astype(np.float32).astype(np.float64)
            g = GyroSample(int(ids[0]), int(tus[0]), int(ids[1]), tuple(py(v) for v in f[:4]), int(ids[2]), py(f[4]))
            rec.sample(g, log)
            put("/payload/gyro", (g.system_id, g.time_us, g.counter, g.status), (*g.rates, g.temperature_c))
            a = AcsAttitude(int(ids[3]), int(tus[0]), int(tus[1]), tuple(py(v) for v in f[5:9]),
                            tuple(py(v) for v in f[9:15]), int(ids[4]))
            rec.sample(a, log)
            put("/payload/acs_attitude", (a.system_id, a.time_us, a.acs_time_us, a.counter), (*a.q, *a.cov))
            put("pose", (log // 10 ** 9, log % 10 ** 9), a.q)
            e = OnboardEstimate(int(ids[5]), int(tus[1]), tuple(py(v) for v in f[15:19]),
                                tuple(py(v) for v in f[19:22]), tuple(py(v) for v in f[22:43]), int(ids[0]),
                                int(ids[1]))
            rec.sample(e, log)
            put("/payload/estimate", (e.system_id, e.time_us, e.gyros_in_use, e.status), (*e.q, *e.bias, *e.cov))
            put("pose", (log // 10 ** 9, log % 10 ** 9), e.q)
            s = PayloadStatus(int(ids[0]), int(tus[0]), int(ids[1]), int(ids[2]), int(ids[3]), int(ids[4]),
                              int(ids[5]), py(f[43]))
            rec.sample(s, log)
            put("/payload/status", (s.system_id, s.time_us, s.mode, s.gyro_count, s.acs_accepted, s.acs_rejected,
                                    s.resets), (s.cpu_load,))
            # ReferenceFilter.as_dict: numpy arrays for q, bias, cov; nis a float or None
            nis = None if i % 4 == 1 else py(f[44])
            d = {"system_id": int(ids[1]), "time_us": int(tus[1]), "q": f[45:49].copy(), "bias": f[49:52].copy(),
                 "cov": np.concatenate([f[52:64], f[:9]]), "nis": nis, "updates": int(ids[2]),
                 "rejected": int(ids[3]), "excluded_gyro": None}
            rec.reference(d, log)
            put("/reference/estimate", (d["system_id"], d["time_us"], d["updates"], d["rejected"]),
                (*d["q"], *d["bias"], *d["cov"], np.nan if nis is None else nis))
            put("pose", (log // 10 ** 9, log % 10 ** 9), d["q"])
            # Monitor.on_compare's dict: floats (some np.float64, as numpy arithmetic gives them) or None
            m = [None if (i + k) % 5 == 0 else (np.float64(v) if k % 2 else py(v)) for k, v in enumerate(f[20:36])]
            md = {"time_us": int(tus[0]), "system_id": int(ids[4]), "diff_angle_deg": m[0], "att_d2": m[1],
                  "bias_diff_dps": m[2:5], "bias_diff_norm_dps": m[5], "bias_d2": m[6], "sigma_ratio": m[7:13],
                  "ref_nis": m[13], "parity_dps": m[14], "parity_chi2": m[15], "suspended": False, "flags": []}
            rec.metrics(md, log)
            put("/monitor/metrics", (md["time_us"], md["system_id"]), [np.nan if v is None else v for v in m])
    return path, rows


TEMPLATES = {"/payload/gyro": "GYRO", "/payload/acs_attitude": "ACS", "/payload/estimate": "ESTIMATE",
             "/payload/status": "STATUS", "/reference/estimate": "REFERENCE", "/monitor/metrics": "METRICS"}


def test_every_template_gives_the_recorders_bytes(tmp_path):
    path, rows = record_and_render(tmp_path)
    for topic, name in TEMPLATES.items():
        t = getattr(B, name)
        ints, floats = (np.array(x) for x in rows[topic])
        data, off = t.render(ints, floats)
        got = [bytes(data[off[i]:off[i + 1]]) for i in range(len(off) - 1)]
        assert got == topic_messages(path, topic), name
    # the three pose topics in recording order: acs, estimate, reference per step
    want = []
    for a, e, r in zip(*(topic_messages(path, f"{p}/pose") for p in
                         ("/payload/acs_attitude", "/payload/estimate", "/reference/estimate"))):
        want += [a, e, r]
    data, off = B.POSE.render(*(np.array(x) for x in rows["pose"]))
    assert [bytes(data[off[i]:off[i + 1]]) for i in range(len(off) - 1)] == want


def test_reference_and_metrics_templates_follow_their_producers(tmp_path):
    """The dicts the real ReferenceFilter.as_dict and Monitor.on_compare return (key order, literals) record to
    the template's bytes."""
    from gse.station.config import StationConfig
    from gse.station.monitor import Monitor
    from gse.station.monitor_config import MonitorConfig
    from gse.station.reference import ReferenceFilter

    rf = ReferenceFilter(StationConfig().reference_settings())
    cov = (1e-6, 0.0, 0.0, 1e-6, 0.0, 1e-6)
    rf.on_acs(AcsAttitude(1, 1000, 1000, (0.0, 0.0, 0.0, 1.0), cov, 0))
    dicts = [rf.as_dict(3)]  # nis None
    for k in range(10):
        rf.on_gyro(GyroSample(1, 1000 + k * 10_000, k, (0.001, 0.002, -0.001, 0.0005), 0, 20.0))
    rf.on_acs(AcsAttitude(1, 101_000, 101_000, (0.0, 0.0, 0.001, 1.0), cov, 1))
    dicts.append(rf.as_dict(3))
    assert dicts[0]["nis"] is None and isinstance(dicts[1]["nis"], float)
    mon = Monitor(MonitorConfig(settle_at_start=False))
    q, b, P = rf.estimate()
    metrics = []
    for k in range(3):
        est = OnboardEstimate(1, 101_000 + k, (0.0, 0.001, 0.001, 1.0), (1e-5, 0.0, -2e-5),
                              tuple(float(v) for v in np.diag([1e-6] * 3 + [1e-10] * 3)[np.triu_indices(6)]), 15, 1)
        metrics.append(mon.on_compare(est, q, b, P)[0])
    assert not metrics[-1]["suspended"] and metrics[-1]["flags"] == []
    path = tmp_path / "producers.mcap"
    with Recorder(path, transport="mavlink") as rec:
        for d in dicts:
            rec.reference(d, T0)
        for d in metrics:
            rec.metrics(d, T0)
    nan = lambda v: np.nan if v is None else v  # noqa: E731
    ints = [[d["system_id"], d["time_us"], d["updates"], d["rejected"]] for d in dicts]
    floats = [[*d["q"], *d["bias"], *d["cov"], nan(d["nis"])] for d in dicts]
    data, off = B.REFERENCE.render(np.array(ints), np.array(floats))
    assert [bytes(data[off[i]:off[i + 1]]) for i in range(2)] == topic_messages(path, "/reference/estimate")
    ints = [[d["time_us"], d["system_id"]] for d in metrics]
    floats = [[nan(v) for v in (d["diff_angle_deg"], d["att_d2"], *d["bias_diff_dps"], d["bias_diff_norm_dps"],
                                d["bias_d2"], *d["sigma_ratio"], d["ref_nis"], d["parity_dps"], d["parity_chi2"])]
              for d in metrics]
    data, off = B.METRICS.render(np.array(ints), np.array(floats))
    assert [bytes(data[off[i]:off[i + 1]]) for i in range(3)] == topic_messages(path, "/monitor/metrics")


# -- raw units and assembly ---------------------------------------------------------------------------------------

def test_render_raw_is_base64_of_each_span():
    rng = np.random.default_rng(8)
    n = 3000
    buf = rng.integers(0, 256, 200_000, dtype=np.uint8)
    lens = rng.integers(0, 301, n)
    lens[:6] = [0, 1, 2, 3, 4, 5]
    starts = rng.integers(0, len(buf) - 300, n)
    ends = starts + lens
    rx = random_ints(rng, n)
    data, off = B.render_raw(rx, buf, starts, ends)
    for i in range(n):
        want = b'{"rx_time_ns":%d,"data":"%s"}' % (rx[i], base64.b64encode(bytes(buf[starts[i]:ends[i]])))
        assert bytes(data[off[i]:off[i + 1]]) == want
    with pytest.raises(ValueError):
        B.render_raw(rx[:1], buf, np.array([5]), np.array([4]))


def test_render_raw_gives_the_recorders_raw_messages(tmp_path):
    from decoders.source import Received
    rng = np.random.default_rng(9)
    raws = [bytes(rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8)) for _ in range(200)]
    path = tmp_path / "raw.mcap"
    with Recorder(path, transport="mavlink") as rec:
        for i, r in enumerate(raws):
            rec.raw(Received(T0 + i * 1000, "mavlink", r, []))
    ends = np.cumsum([len(r) for r in raws])
    buf = np.frombuffer(b"".join(raws), dtype=np.uint8)
    data, off = B.render_raw(T0 + np.arange(200) * 1000, buf, ends - [len(r) for r in raws], ends)
    assert [bytes(data[off[i]:off[i + 1]]) for i in range(200)] == topic_messages(path, "/raw/mavlink")


def test_assemble_picks_rows_of_parts_in_output_order():
    rng = np.random.default_rng(2)
    g = B.GYRO.render(random_ints(rng, 40).reshape(10, 4), random_floats(rng, 50).reshape(10, 5))
    buf = rng.integers(0, 256, 1000, dtype=np.uint8)
    r = B.render_raw(np.arange(5), buf, np.arange(5) * 10, np.arange(5) * 10 + np.arange(5))
    lit = B.literal_part([b'{"a":1}', b"", b'{"event":"x"}'])
    empty = B.literal_part([])
    parts = [g, r, lit, empty]
    rows = [[bytes(d[o[i]:o[i + 1]]) for i in range(len(o) - 1)] for d, o in parts]
    which = rng.integers(0, 3, 500)
    row = np.array([rng.integers(0, len(rows[w])) for w in which])
    data, lens = B.assemble(parts, which, row)
    assert lens.dtype == np.int64 and lens.sum() == len(data)
    assert bytes(data) == b"".join(rows[w][k] for w, k in zip(which, row))
    assert np.array_equal(lens, [len(rows[w][k]) for w, k in zip(which, row)])
    for bad_which, bad_row in ((3, 0), (0, 10), (4, 0), (-1, 0)):
        with pytest.raises(IndexError):
            B.assemble(parts, np.array([bad_which]), np.array([bad_row]))
    d, lens = B.assemble(parts, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
    assert len(d) == 0 and len(lens) == 0


# -- write_block against the per-message loop ---------------------------------------------------------------------

TOPICS = ["/raw/mavlink", "/payload/gyro", "/payload/estimate", "/payload/estimate/pose", "/monitor/metrics"]


def message_sequence(rng, n, big=0):
    """(topic index, log ns, publish ns, data) rows: log times spanning many chunk intervals with repeats, steps
    back and jumps; negative publish times; sizes 0..400 and a few of ``big`` bytes."""
    step = rng.choice([0, 0, 1000, 3_000_000, 40_000_000, -2_000_000, 2_500_000_000], n,
                      p=[0.2, 0.1, 0.3, 0.25, 0.1, 0.04, 0.01])
    logs = T0 + np.maximum(np.cumsum(step), 0)
    pubs = logs - T0 - rng.integers(0, 10 ** 9, n) * (rng.random(n) < 0.1) * 10 ** 3  # some < 0
    lens = rng.integers(0, 400, n)
    if big:
        lens[rng.integers(0, n, max(n // 300, 1))] = big
    data = [bytes(rng.integers(32, 127, int(k), dtype=np.uint8)) for k in lens]
    return rng.integers(0, len(TOPICS), n), logs, pubs, data


def write_both(tmp_path, monkeypatch, rows, *, seed, tag, **kw):
    """The same messages through two recorders: per-message ``_write``, and ``write_block`` in blocks of varying
    sizes interleaved with per-message runs and an empty block. Returns both files' bytes and both recorders."""
    import time as time_mod
    monkeypatch.setattr(time_mod, "time_ns", lambda: 1_700_000_000_000_000_000)  # the metadata's start time
    tix, logs, pubs, data = rows
    n = len(tix)
    recs = [Recorder(tmp_path / f"{tag}_{k}.mcap", transport="mavlink", **kw) for k in ("loop", "block")]
    for rec in recs:
        rec._counts["/monitor/metrics"] = (1 << 32) - 5  # sequence numbers wrap in the run
    loop, blk = recs
    rng = np.random.default_rng(seed)
    flush_at = sorted(set(rng.integers(1, n, 5).tolist()))  # Recorder.flush() before these messages
    for j in range(n):
        if j in flush_at:
            loop.flush()
        loop._write(TOPICS[tix[j]], int(logs[j]), data[j], int(pubs[j]))
    cids = np.array([blk.channel_id(t) for t in TOPICS], dtype=np.uint16)[tix]
    j = 0
    while j < n:
        if j in flush_at:
            blk.flush()
        k = min(n, j + int(rng.choice([1, 2, 7, 50, 300, 1000, 4000])), *(f for f in flush_at if f > j))
        blk.write_block(cids[j:k], logs[j:k], pubs[j:k], np.frombuffer(b"".join(data[j:k]), dtype=np.uint8),
                        np.array([len(d) for d in data[j:k]], dtype=np.int64))
        j = k
        for _ in range(int(rng.integers(0, 4)) if j < n else 0):  # a few messages the per-message way
            if j in flush_at:
                blk.flush()
            blk._write(TOPICS[tix[j]], int(logs[j]), data[j], int(pubs[j]))
            j += 1
            if j == n:
                break
        blk.write_block(cids[:0], logs[:0], pubs[:0], np.zeros(0, dtype=np.uint8), np.zeros(0, dtype=np.int64))
    assert loop.counts == blk.counts
    assert (loop._chunk_t0, loop._queued) == (blk._chunk_t0, blk._queued)
    for rec in recs:
        rec.close()
    return [(tmp_path / f"{tag}_{k}.mcap").read_bytes() for k in ("loop", "block")], recs


@pytest.mark.parametrize("kw, big", [
    ({}, 0),  # 1 s chunks, 1 MiB
    ({"chunk_interval_s": 0.05, "chunk_size": 3000}, 5000),  # both rules, messages bigger than a chunk
    ({"chunk_interval_s": 1e6, "chunk_size": 20_000}, 30_000),  # the size rule only
])
def test_write_block_gives_the_per_message_file(tmp_path, monkeypatch, kw, big):
    rows = message_sequence(np.random.default_rng(len(kw) + big), 12_000, big)
    (a, b), (loop, _) = write_both(tmp_path, monkeypatch, rows, seed=4, tag="w", **kw)
    assert loop.fast_path
    assert a == b
    with open(tmp_path / "w_block.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = list(reader.iter_messages(log_time_order=False))
    assert summary.statistics.message_count == len(msgs) == 12_000
    if kw:
        assert len(summary.chunk_indexes) > 100
    seqs = [m.sequence for _, c, m in msgs if c.topic == "/monitor/metrics"]
    assert seqs[:6] == [(1 << 32) - 5 + k for k in range(5)] + [0]  # n & 0xFFFFFFFF
    assert min(m.publish_time for _, _, m in msgs) == 0  # the negative ones


def test_write_block_without_the_fast_path_is_the_per_message_loop(tmp_path, monkeypatch):
    rows = message_sequence(np.random.default_rng(1), 2000, 5000)
    (a, b), (loop, _) = write_both(tmp_path, monkeypatch, rows, seed=2, tag="slow", fast=False,
                                   chunk_interval_s=0.05, chunk_size=4000)
    assert not loop.fast_path
    assert a == b


def test_write_block_refuses_bad_input_before_writing(tmp_path):
    rec = Recorder(tmp_path / "bad.mcap", transport="mavlink")
    c = rec.channel_id("/payload/gyro")
    assert c == rec._channels["/payload/gyro"] and rec.channel_id("/raw/can") == rec._channels["/raw/can"]
    one = (np.array([c], dtype=np.uint16), np.array([T0]), np.array([T0]))
    with pytest.raises(ValueError, match="exactly"):
        rec.write_block(*one, np.zeros(3, dtype=np.uint8), np.array([2]))
    with pytest.raises(ValueError, match="registered"):
        rec.write_block(np.array([999]), *one[1:], np.zeros(2, dtype=np.uint8), np.array([2]))
    with pytest.raises(ValueError, match="log times"):
        rec.write_block(one[0], np.array([-1]), one[2], np.zeros(2, dtype=np.uint8), np.array([2]))
    with pytest.raises(ValueError, match="same length"):
        rec.write_block(one[0], np.array([T0, T0]), one[2], np.zeros(2, dtype=np.uint8), np.array([2]))
    assert rec.counts["/payload/gyro"] == 0
    rec.write_block(*one, np.frombuffer(b"{}", dtype=np.uint8), np.array([2]))
    assert rec.counts["/payload/gyro"] == 1
    rec.close()
    with pytest.raises(ValueError, match="closed"):
        rec.write_block(*one, np.frombuffer(b"{}", dtype=np.uint8), np.array([2]))
    with pytest.raises(ValueError, match="closed"):
        rec.channel_id("/payload/gyro")


# -- speed note ---------------------------------------------------------------------------------------------------

def test_speed_note(capsys, tmp_path):
    """Not a timed assertion: prints ns per number / per message of ``Template.render`` on 100k messages (in
    blocks of 5000, the station's use, and in one call) against ``orjson.dumps`` per sample (the per-message
    path's encoder call), of ``render_raw``, and end to end ``Recorder.sample`` against render + assemble +
    write_block (whose files' messages must agree). Figures measured here: gse/recording/block_record.py's docstring."""
    rng = np.random.default_rng(0)
    n, block = 100_000, 5000
    lines = []
    for name, t in (("ESTIMATE", B.ESTIMATE), ("GYRO", B.GYRO), ("METRICS", B.METRICS)):
        ints = rng.integers(0, 10 ** 12, (n, t.n_ints))
        floats = rng.standard_normal((n, t.n_floats)).astype(np.float32).astype(np.float64)
        t.render(ints[:10], floats[:10])
        t0 = time.perf_counter()
        for k in range(0, n, block):
            t.render(ints[k:k + block], floats[k:k + block])
        dt = time.perf_counter() - t0
        t0 = time.perf_counter()
        for k in range(0, n, block):
            orjson.dumps(floats[k:k + block].ravel(), option=orjson.OPT_SERIALIZE_NUMPY)
        dj = time.perf_counter() - t0
        t0 = time.perf_counter()
        t.render(ints, floats)
        d1 = time.perf_counter() - t0
        nums = n * (t.n_floats + t.n_ints)
        lines.append(f"{name}: blocks of {block}: {dt / n * 1e9:.0f} ns/message, {dt / nums * 1e9:.1f} ns/number "
                     f"(orjson array dump alone {dj / (n * t.n_floats) * 1e9:.1f} ns/float); "
                     f"one call: {d1 / n * 1e9:.0f} ns/message")
    f = rng.standard_normal((20_000, 28)).astype(np.float32).astype(np.float64).tolist()
    samples = [OnboardEstimate(1, 5_000_000 + 10_000 * i, tuple(r[:4]), tuple(r[4:7]), tuple(r[7:]), 15, 1)
               for i, r in enumerate(f)]
    t0 = time.perf_counter()
    for s in samples:
        orjson.dumps(s, option=orjson.OPT_SERIALIZE_NUMPY)
    dt = time.perf_counter() - t0
    lines.append(f"orjson.dumps per OnboardEstimate: {dt / len(samples) * 1e9:.0f} ns/message")
    buf = rng.integers(0, 256, block * 150, dtype=np.uint8)
    starts = np.arange(block) * 150
    B.render_raw(starts[:2], buf, starts[:2], starts[:2] + 150)
    t0 = time.perf_counter()
    for _ in range(n // block):
        B.render_raw(starts + T0, buf, starts, starts + 150)
    dt = time.perf_counter() - t0
    lines.append(f"render_raw, 150-byte packets: {dt / n * 1e9:.0f} ns/message")
    # end to end, 20k onboard estimates (each also a pose): Recorder.sample against render + assemble + write_block
    m = len(samples)
    est_i = np.array([[s.system_id, s.time_us, s.gyros_in_use, s.status] for s in samples])
    est_f = np.array([[*s.q, *s.bias, *s.cov] for s in samples])
    logs = T0 + np.arange(m) * 10_000_000
    for way in ("warm-up", "sample", "block"):  # warm-up: the compiled functions loaded (or compiled) first
        with Recorder(tmp_path / f"speed_{way}.mcap", transport="mavlink") as rec:
            t0 = time.perf_counter()
            if way == "warm-up":
                rec.sample(samples[0], T0)
                rec.write_block(*(np.array([x]) for x in (rec.channel_id("/payload/gyro"), T0, T0)),
                                np.frombuffer(b"{}", dtype=np.uint8), np.array([2]))
                B.assemble([B.literal_part([b"{}"])], np.array([0]), np.array([0]))
                continue
            if way == "sample":
                for s, lg in zip(samples, logs.tolist()):
                    rec.sample(s, lg)
            else:
                parts = [B.ESTIMATE.render(est_i, est_f),
                         B.POSE.render(np.stack([logs // 10 ** 9, logs % 10 ** 9], axis=1), est_f[:, :4])]
                which = np.tile([0, 1], m)
                row = np.repeat(np.arange(m), 2)
                data, lens = B.assemble(parts, which, row)
                cids = np.array([rec.channel_id("/payload/estimate"), rec.channel_id("/payload/estimate/pose")],
                                dtype=np.uint16)[which]
                rec.write_block(cids, np.repeat(logs, 2), np.repeat(est_i[:, 1] * 1000, 2), data, lens)
            dt = time.perf_counter() - t0  # (before close: the last chunk and the summary are the same work)
        lines.append(f"{m} OnboardEstimate + pose at 100 Hz (200 chunks), {way}: {dt / m * 1e9:.0f} ns/sample")
    a, b = ((tmp_path / f"speed_{w}.mcap") for w in ("sample", "block"))
    assert topic_messages(a, "/payload/estimate") == topic_messages(b, "/payload/estimate")
    assert topic_messages(a, "/payload/estimate/pose") == topic_messages(b, "/payload/estimate/pose")
    with capsys.disabled():
        print("\n" + "\n".join(lines))


@pytest.mark.parametrize("kw", [{}, {"chunk_interval_s": 0.05, "chunk_size": 3000}])
def test_threaded_chunk_writer_gives_the_same_file(tmp_path, monkeypatch, kw):
    """Chunks compressed and written on the writer thread (``threaded=True``, what a file run uses): the same file
    byte for byte, per-message and block writes alike, flushes and size closes included."""
    rows = message_sequence(np.random.default_rng(9), 8000, 5000)
    (a, b), _ = write_both(tmp_path, monkeypatch, rows, seed=4, tag="s", **kw)
    (c, d), recs = write_both(tmp_path, monkeypatch, rows, seed=4, tag="t", threaded=True, **kw)
    assert not recs[0]._writer.thread_running  # the writer thread ended at close
    assert a == b == c == d


def test_threaded_metadata_mid_run_waits_for_the_chunks(tmp_path, monkeypatch):
    """A metadata record added mid-run lands after every chunk closed before it, as without the thread."""
    import time as time_mod
    monkeypatch.setattr(time_mod, "time_ns", lambda: 1_700_000_000_000_000_000)
    tix, logs, pubs, data = message_sequence(np.random.default_rng(2), 3000)
    out = []
    for threaded in (False, True):
        path = tmp_path / f"m{threaded}.mcap"
        with Recorder(path, transport="mavlink", chunk_interval_s=0.01, threaded=threaded) as rec:
            for j in range(len(tix)):
                rec._write(TOPICS[tix[j]], int(logs[j]), data[j], int(pubs[j]))
                if j in (100, 2000):
                    rec.add_metadata(f"note{j}", {"j": str(j)})
        out.append(path.read_bytes())
    assert out[0] == out[1]


@pytest.mark.parametrize("kw", [{}, {"chunk_interval_s": 0.05, "chunk_size": 3000}, {"fast": False}])
def test_write_parts_is_write_block_of_the_assembled_messages(tmp_path, monkeypatch, kw):
    """``Recorder.write_parts`` packs records straight from rendered parts: the file of ``write_block`` of the
    assembled messages, size and time closes included (and the per-message loop without the fast path)."""
    import time as time_mod
    monkeypatch.setattr(time_mod, "time_ns", lambda: 1_700_000_000_000_000_000)
    rng = np.random.default_rng(11)
    tix, logs, pubs, data = message_sequence(rng, 6000, 4000)
    parts, which, row = [], np.zeros(len(tix), np.int64), np.zeros(len(tix), np.int64)
    for w in range(4):  # each message a row of one of four parts (a literal part, rows in any order)
        sel = np.flatnonzero(tix % 4 == w)
        order = rng.permutation(len(sel))
        msgs = [b""] * len(sel)
        for r, j in zip(order.tolist(), sel.tolist()):
            msgs[r] = data[j]
        parts.append(literal_part(msgs))
        which[sel], row[sel] = w, order
    cids_of = None
    out = []
    for how in ("block", "parts"):
        path = tmp_path / f"{how}.mcap"
        with Recorder(path, transport="mavlink", **kw) as rec:
            cids = np.array([rec.channel_id(t) for t in TOPICS], dtype=np.uint16)[tix]
            for a in range(0, len(tix), 1700):
                b = a + 1700
                if how == "block":
                    d, ln = assemble(parts, which[a:b], row[a:b])
                    rec.write_block(cids[a:b], logs[a:b], pubs[a:b], d, ln)
                else:
                    rec.write_parts(cids[a:b], logs[a:b], pubs[a:b], parts, which[a:b], row[a:b])
        out.append(path.read_bytes())
    assert out[0] == out[1]
    with pytest.raises(IndexError):
        Recorder(tmp_path / "x.mcap", transport="mavlink").write_parts(cids[:1], logs[:1], pubs[:1], parts,
                                                                      np.array([9]), np.array([0]))


def test_raw_can_rendering_is_the_recorders_can_message():
    """``render_raw``'s CAN form writes ``recorder.can_raw_message`` of every frame: standard and extended ids,
    FD and bit-rate switch, error frames, empty and 64-byte data, receive times of every width."""
    import random

    from decoders.source import CanFrame
    from gse.recording import block_record as BR
    from gse.recording.recorder import can_raw_message

    rng = random.Random(11)
    frames, rx = [], []
    for i in range(400):
        ext = rng.random() < 0.5
        n = rng.choice([0, 1, 2, 3, 5, 8, 12, 64])
        frames.append(CanFrame(rng.randrange(1 << (29 if ext else 11)), bytes(rng.randrange(256) for _ in range(n)),
                               ext, rng.random() < 0.3, rng.random() < 0.3, rng.random() < 0.1))
        rx.append(rng.choice([1, 10 ** rng.randrange(19), rng.randrange(1 << 63)]))
    data = [f.data for f in frames]
    ends = np.cumsum([len(d) for d in data])
    starts = ends - np.array([len(d) for d in data])
    flags = np.array([f.is_extended_id * BR.CAN_EXTENDED | f.is_fd * BR.CAN_FD | f.bitrate_switch * BR.CAN_BRS
                      | f.is_error_frame * BR.CAN_ERROR for f in frames])
    out, off = BR.render_raw(np.array(rx), np.frombuffer(b"".join(data), np.uint8), starts, ends,
                             np.array([f.arbitration_id for f in frames]), flags)
    got = [bytes(out[off[i]:off[i + 1]]) for i in range(len(frames))]
    assert got == [can_raw_message(f, t) for f, t in zip(frames, rx)]
    assert any(f.is_error_frame for f in frames) and any(f.is_fd for f in frames)
