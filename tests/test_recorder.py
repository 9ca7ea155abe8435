"""The MCAP recorder and reader on real files: schemas, counts, byte-exact raw round trip, metadata and
attachments, the pose frame convention, chunking per second of log time, truncated files, overwrite refusal."""

from __future__ import annotations

import json
import math
import random

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from decoders.samples import (AcsAttitude, AcsStimulus, FilterReset, GyroSample, OnboardEstimate, PayloadStatus)
from decoders.source import CanFrame, Received
from decoders.stats import LinkStats
from gse.recording import logread
from gse.recording import mcap_schemas as MS
from gse.recording.recorder import Recorder

T0 = 1_765_000_000_000_000_000  # ns, ground clock
DIALECT = b'<?xml version="1.0"?><mavlink><messages/></mavlink>'
DBC = b'VERSION ""\nBO_ 291 GYRO: 8 PAYLOAD\n'


def unit(rng):
    q = rng.standard_normal(4)
    return tuple(float(x) for x in q / np.linalg.norm(q))


def write_run(path, *, seconds=10.0, transport="mavlink", seed=1, chunk_interval_s=1.0, **kw):
    """A synthetic 10 Hz run: raw unit + gyro + onboard estimate + reference + metrics per 0.1 s, ACS and status
    at 1 Hz, one event. Returns (recorder, raws written, messages written as (topic, log_time) list)."""
    rng = np.random.default_rng(seed)
    raws = []
    rec = Recorder(path, transport=transport, chunk_interval_s=chunk_interval_s,
                   metadata={"gse.config": {"scenario": "static", "thresholds": '{"angle_deg": 1.0}'},
                             "gse.versions": {"gse": "0.1.0", "mcap": "1.x"}},
                   attachments=[("gse_payload.xml", "application/xml", DIALECT),
                                ("gse_payload.dbc", "text/plain", DBC)], **kw)
    n = int(round(seconds * 10))
    for i in range(n):
        t = T0 + i * 100_000_000 + int(rng.integers(0, 1000))
        tu = 5_000_000 + i * 100_000
        if transport == "mavlink":
            raw = bytes(rng.integers(0, 256, size=int(rng.integers(1, 300)), dtype=np.uint8))
        else:
            raw = CanFrame(arbitration_id=int(rng.integers(0, 1 << 29)), data=bytes(rng.integers(0, 256, 8,
                           dtype=np.uint8)), is_extended_id=bool(i % 2), is_fd=bool(i % 3 == 0),
                           bitrate_switch=bool(i % 6 == 0))
        r = Received(rx_time_ns=t, transport=transport, raw=raw, samples=[])
        raws.append(r)
        rec.raw(r)
        rec.sample(GyroSample(1, tu, i, tuple(float(x) for x in rng.standard_normal(4) * 0.01), 0, 21.5), t)
        q = unit(rng)
        rec.sample(OnboardEstimate(1, tu, q, (1e-4, -2e-4, 3e-5), tuple(float(x) for x in rng.random(21)), 15, 1), t)
        rec.reference({"time_us": tu, "q": np.array(q), "bias": [1e-4, -2e-4, 3e-5], "cov": [0.0] * 21,
                       "nis": float("nan") if i == 0 else 2.9}, t)
        rec.metrics({"time_us": tu, "system_id": 1, "diff_angle_deg": 0.01 * i, "att_d2": 1.2, "bias_d2": 0.7,
                     "bias_diff_dps": [0.001, 0.0, -0.002], "bias_diff_norm_dps": 0.0022,
                     "sigma_ratio": [1.0, 1.1, None], "ref_nis": None, "parity_dps": 0.01, "parity_chi2": 0.5,
                     "suspended": False, "flags": []}, t)
        if i % 10 == 0:
            rec.sample(AcsAttitude(1, tu, tu - 2000, unit(rng), (1e-4, 0, 0, 1e-4, 0, 1e-4), i // 10), t)
            rec.sample(PayloadStatus(1, tu, 2, i, i // 10, 0, 0, 0.3), t)
            rec.sample(AcsStimulus(1, tu - 2000, unit(rng), (1e-4, 0, 0, 1e-4, 0, 1e-4), i // 10), t)
            rec.link_stats(LinkStats().as_dict(), t)
        if i == n // 2:
            rec.event({"name": "BIAS_DIVERGENCE", "kind": "raise", "time_us": tu, "evidence": {"d2": 25.0}}, t)
            rec.sample(FilterReset(1, 3), t)
    return rec, raws


def summary_of(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        return reader.get_summary(), list(reader.iter_metadata()), list(reader.iter_attachments())


def test_every_topic_has_a_json_schema_and_messages_validate(tmp_path):
    path = tmp_path / "run.mcap"
    rec, _ = write_run(path)
    rec.close()
    summary, _, _ = summary_of(path)
    validators = {}
    for ch in summary.channels.values():
        assert ch.message_encoding == "json"
        schema = summary.schemas[ch.schema_id]
        assert schema.encoding == "jsonschema"
        doc = json.loads(schema.data)
        assert schema.name == doc["title"] == MS.TOPICS[ch.topic]["title"]
        jsonschema.Draft202012Validator.check_schema(doc)
        validators[ch.topic] = jsonschema.Draft202012Validator(doc)
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            d = json.loads(message.data)
            validators[channel.topic].validate(d)
    assert summary.schemas[[c for c in summary.channels.values() if c.topic == "/monitor/log"][0].schema_id].name \
        == "foxglove.Log"


def test_counts_match_summary_and_reader(tmp_path):
    path = tmp_path / "run.mcap"
    rec, raws = write_run(path)
    rec.close()
    summary, _, _ = summary_of(path)
    by_topic = {ch.topic: summary.statistics.channel_message_counts.get(cid, 0)
                for cid, ch in summary.channels.items()}
    assert by_topic == rec.counts
    assert rec.counts["/raw/mavlink"] == len(raws) == 100
    assert rec.counts["/payload/estimate/pose"] == rec.counts["/payload/estimate"] == 100
    assert rec.counts["/payload/acs_attitude/pose"] == rec.counts["/payload/acs_attitude"] == 10
    assert rec.counts["/monitor/log"] == rec.counts["/monitor/events"] == 1
    assert rec.counts["/ground/stimulus"] == 10 and rec.counts["/ground/reset"] == 1
    info = logread.read_info(path)
    assert not info.truncated and info.error is None
    assert info.counts == rec.counts
    assert info.schemas["/reference/estimate/pose"] == "foxglove.PoseInFrame"


@pytest.mark.parametrize("transport", ["mavlink", "can"])
def test_raw_channel_round_trips_exactly(tmp_path, transport):
    path = tmp_path / "run.mcap"
    rec, raws = write_run(path, transport=transport, seed=7)
    rec.close()
    it = logread.iter_raw(path)
    back = list(it)
    assert not it.truncated
    assert [(r.rx_time_ns, r.transport, r.raw) for r in back] == [(r.rx_time_ns, r.transport, r.raw) for r in raws]
    assert all(r.samples == [] for r in back)
    assert all(type(r.raw) is (bytes if transport == "mavlink" else CanFrame) for r in back)


def test_metadata_and_attachments_present(tmp_path):
    path = tmp_path / "run.mcap"
    rec, _ = write_run(path)
    rec.close()
    _, metadata, attachments = summary_of(path)
    md = {m.name: m.metadata for m in metadata}
    assert md["gse.config"]["scenario"] == "static"
    assert md["gse.versions"] == {"gse": "0.1.0", "mcap": "1.x"}
    assert md["gse.recorder"]["transport"] == "mavlink"
    assert {a.name: bytes(a.data) for a in attachments} == {"gse_payload.xml": DIALECT, "gse_payload.dbc": DBC}
    assert logread.read_metadata(path) == md
    assert [(a.name, a.media_type, a.data) for a in logread.read_attachments(path)] == [
        ("gse_payload.xml", "application/xml", DIALECT), ("gse_payload.dbc", "text/plain", DBC)]


def shuster_A(q):
    """Shuster's attitude matrix (docs/design.md §3): maps inertial vectors into the body frame."""
    v, s = np.asarray(q[:3]), q[3]
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return (s * s - v @ v) * np.eye(3) + 2 * np.outer(v, v) - 2 * s * vx


def hamilton_R(x, y, z, w):
    """Rotation matrix of a Hamilton quaternion (Foxglove/ROS): child-frame vectors into the parent frame."""
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def test_pose_orientation_is_body_in_inertial(tmp_path):
    """Foxglove's orientation must rotate body vectors into the inertial frame: R(orientation) = A(q)ᵀ."""
    path = tmp_path / "run.mcap"
    rec, _ = write_run(path, seconds=2.0)
    rec.close()
    est = {t: d for _, t, d in logread.read_messages(path, ["/payload/estimate"])}
    poses = list(logread.read_messages(path, ["/payload/estimate/pose", "/reference/estimate/pose"]))
    assert len(poses) == 40
    for topic, t, d in poses:
        o = d["pose"]["orientation"]
        q = est[t]["q"]
        assert d["frame_id"] == "inertial"
        assert d["timestamp"] == {"sec": t // 10**9, "nsec": t % 10**9}
        np.testing.assert_allclose(hamilton_R(o["x"], o["y"], o["z"], o["w"]), shuster_A(q).T, atol=1e-12)
    # A worked case: body turned +90° about inertial z, so body x points along inertial y.
    s = math.sqrt(0.5)
    o = MS.foxglove_orientation((0.0, 0.0, s, s))
    np.testing.assert_allclose(hamilton_R(o["x"], o["y"], o["z"], o["w"]) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(shuster_A((0.0, 0.0, s, s)) @ [0, 1, 0], [1, 0, 0], atol=1e-12)


def test_chunks_close_per_second_of_log_time(tmp_path):
    """A chunk spans less than the interval of log time; the next opens with the first message at or past it."""
    for interval, name in ((1.0, "run.mcap"), (0.25, "fine.mcap")):
        path = tmp_path / name
        rec, _ = write_run(path, seconds=10.0, chunk_interval_s=interval)
        rec.close()
        summary, _, _ = summary_of(path)
        chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        step = math.ceil(interval / 0.1 - 1e-9) * 0.1  # messages come every 0.1 s (± 1 µs jitter)
        assert len(chunks) >= math.floor(10.0 / step) - 1
        assert all(c.compression == "zstd" for c in chunks)
        ns = int(interval * 1e9)
        for c in chunks:
            assert c.message_end_time - c.message_start_time < ns
        for a, b in zip(chunks, chunks[1:]):
            assert b.message_start_time - a.message_start_time >= ns
            assert b.message_start_time - a.message_start_time < ns + 100_001_000  # no later than one sample on


def test_chunks_also_close_by_size(tmp_path):
    path = tmp_path / "big.mcap"
    rec, _ = write_run(path, seconds=3.0, chunk_size=4096)
    rec.close()
    summary, _, _ = summary_of(path)
    assert len(summary.chunk_indexes) > 3


def test_truncated_file_reads_up_to_last_complete_chunk(tmp_path):
    path = tmp_path / "run.mcap"
    rec, raws = write_run(path, seconds=10.0)
    rec.close()
    data = path.read_bytes()
    full = list(logread.read_messages(path))
    summary, _, _ = summary_of(path)
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    data_end = max(c.chunk_start_offset + c.chunk_length for c in chunks)
    cuts = set(random.Random(3).sample(range(len(data)), 150)) | {0, 3, 8, 9, 20, len(data) - 1}
    for c in chunks:  # just before, at and after each chunk boundary
        end = c.chunk_start_offset + c.chunk_length
        cuts |= {c.chunk_start_offset, c.chunk_start_offset + 1, end - 1, end, end + 1}
    cut_file = tmp_path / "cut.mcap"
    for cut in sorted(cuts):
        cut_file.write_bytes(data[:cut])
        it = logread.read_messages(cut_file)
        got = list(it)
        assert it.truncated, cut
        assert it.error
        complete = [c for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
        # every message of every complete chunk, and nothing else
        expected = sum(1 for _, t, _ in full if complete and t <= complete[-1].message_end_time)
        assert len(got) == expected, (cut, len(got), expected)
        assert got == full[:expected]
        assert it.chunks == len(complete)
        raw_it = logread.iter_raw(cut_file)
        n_raw = len(list(raw_it))
        assert raw_it.truncated and n_raw == sum(1 for r in raws if complete
                                                 and r.rx_time_ns <= complete[-1].message_end_time)
        info = logread.read_info(cut_file)
        assert info.truncated
        if cut >= chunks[0].chunk_start_offset:  # metadata and attachments precede the first chunk
            assert set(info.metadata) == {"gse.recorder", "gse.config", "gse.versions"}
            assert [a.name for a in info.attachments] == ["gse_payload.xml", "gse_payload.dbc"]
            assert logread.read_metadata(cut_file) == info.metadata
        if cut >= data_end:
            assert len(got) == len(full)


def test_not_an_mcap_raises_at_once(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(logread.LogReadError):
        logread.iter_raw(bad)  # before the first next(), so a source can refuse the file when it opens it
    with pytest.raises(logread.LogReadError):
        logread.read_info(bad)
    with pytest.raises(FileNotFoundError):
        logread.read_messages(tmp_path / "missing.mcap")


def test_corrupt_chunk_stops_the_read_cleanly(tmp_path):
    path = tmp_path / "run.mcap"
    rec, _ = write_run(path, seconds=5.0)
    rec.close()
    summary, _, _ = summary_of(path)
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    data = bytearray(path.read_bytes())
    mid = chunks[2].chunk_start_offset + chunks[2].chunk_length // 2
    data[mid] ^= 0xFF
    path.write_bytes(bytes(data))
    it = logread.read_messages(path)
    got = list(it)
    assert it.truncated and it.chunks == 2
    assert len(got) == sum(1 for _, t, _ in got if t <= chunks[1].message_end_time)


def test_refuses_to_overwrite_without_force(tmp_path):
    path = tmp_path / "run.mcap"
    path.write_bytes(b"precious")
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        Recorder(path, transport="mavlink")
    assert path.read_bytes() == b"precious"
    with Recorder(path, transport="mavlink", force=True) as rec:
        rec.raw(Received(T0, "mavlink", b"\xfd\x01", []))
    assert [r.raw for r in logread.iter_raw(path)] == [b"\xfd\x01"]


def test_exception_inside_with_leaves_a_valid_file(tmp_path):
    path = tmp_path / "run.mcap"
    with pytest.raises(RuntimeError):
        with Recorder(path, transport="can") as rec:
            for i in range(25):
                rec.raw(Received(T0 + i * 10**8, "can", CanFrame(0x123, bytes([i])), []))
            raise RuntimeError("station crashed")
    assert rec.closed
    rec.close()  # idempotent
    summary, _, _ = summary_of(path)
    assert summary is not None and summary.statistics.message_count == 25
    it = logread.iter_raw(path)
    assert [r.raw.data for r in it] == [bytes([i]) for i in range(25)]
    assert not it.truncated
    with pytest.raises(ValueError):
        rec.raw(Received(T0, "can", CanFrame(1, b""), []))


def test_events_become_foxglove_logs_and_nan_becomes_null(tmp_path):
    path = tmp_path / "run.mcap"
    with Recorder(path, transport="mavlink") as rec:
        rec.event({"name": "ATTITUDE_DIVERGENCE", "kind": "raise", "time_us": 10, "evidence": {"phi_deg": 3.2}},
                  T0)
        rec.event({"name": "ATTITUDE_DIVERGENCE", "kind": "clear", "time_us": 20, "message": "back in bounds"},
                  T0 + 1)
        rec.event({"name": "GYRO_FAULT", "kind": "raise", "level": "error", "time_us": 30}, T0 + 2)
        rec.metrics({"time_us": 40, "diff_angle_deg": float("inf"), "ratio": np.float32(1.5),
                     "sigma": np.array([1.0, float("nan")])}, T0 + 3)
    logs = [d for _, _, d in logread.read_messages(path, ["/monitor/log"])]
    assert [(d["name"], d["level"]) for d in logs] == [("ATTITUDE_DIVERGENCE", 3), ("ATTITUDE_DIVERGENCE", 2),
                                                       ("GYRO_FAULT", 4)]
    assert "3.2" in logs[0]["message"] and logs[1]["message"] == "back in bounds"
    (_, _, m), = logread.read_messages(path, ["/monitor/metrics"])
    assert m == {"time_us": 40, "diff_angle_deg": None, "ratio": 1.5, "sigma": [1.0, None]}
    with open(path, "rb") as f:
        (_, _, msg), = make_reader(f).iter_messages(topics=["/monitor/metrics"])
    assert msg.publish_time == 40_000 and msg.log_time == T0 + 3


def test_publish_time_is_payload_time(tmp_path):
    path = tmp_path / "run.mcap"
    with Recorder(path, transport="mavlink") as rec:
        rec.sample(GyroSample(1, 123_456, 0, (0.0, 0.0, 0.0, 0.0), 0, 20.0), T0)
        rec.sample(FilterReset(1, 1), T0 + 5)
    with open(path, "rb") as f:
        got = [(c.topic, m.log_time, m.publish_time) for _, c, m in make_reader(f).iter_messages()]
    assert got == [("/payload/gyro", T0, 123_456_000), ("/ground/reset", T0 + 5, T0 + 5)]


def test_schemas_follow_the_dataclasses():
    import dataclasses
    for cls, (topic, schema) in MS.SAMPLE_TOPICS.items():
        assert list(schema["properties"]) == [f.name for f in dataclasses.fields(cls)]
        assert MS.TOPICS[topic] is schema
    est = MS.SAMPLE_TOPICS[OnboardEstimate][1]["properties"]
    assert est["q"]["minItems"] == 4 and est["bias"]["maxItems"] == 3 and est["time_us"]["type"] == "integer"


def test_fast_record_packing_gives_the_same_bytes(tmp_path, monkeypatch):
    """The recorder's batch chunk packing (gse.recording.chunk_builder) equals mcap's own record writers byte for byte, at
    the same zstd level (mcap's default, 3; the recorder's own level only changes the compressed bytes)."""
    from gse.recording import chunk_builder
    monkeypatch.setattr(chunk_builder, "ZSTD_LEVEL", 3)
    files = []
    for fast in (True, False):
        path = tmp_path / f"fast_{fast}.mcap"
        rec, _ = write_run(path, seconds=3.0, fast=fast)
        assert rec.fast_path is fast
        rec.close()
        files.append(path)
    a, b = (p.read_bytes() for p in files)
    # the only difference allowed is the recorder's start_time_ns metadata value (same length) and attachment times
    from mcap.stream_reader import StreamReader
    ra, rb = (list(StreamReader(str(p), emit_chunks=True).records) for p in files)
    assert len(ra) == len(rb)
    for x, y in zip(ra, rb):
        if type(x).__name__ in ("Metadata", "Attachment", "AttachmentIndex", "Footer", "SummaryOffset"):
            continue
        assert x == y, type(x).__name__
    assert len(a) == len(b)


@pytest.mark.parametrize("kw", [{}, {"chunk_size": 3000, "chunk_interval_s": 0.35},
                                {"chunk_size": 2000, "threaded": True}])
def test_recorder_writes_the_file_mcaps_writer_writes(tmp_path, monkeypatch, kw):
    """The recorder's own MCAP writer (gse.recording.chunk_builder.McapWriter: batch chunk packing, chunk indexes spilled to a
    temporary file during the run and copied from it, the summary written group by group, the writer thread) gives
    the file mcap's ``Writer`` gives message by message (``fast=False``), byte for byte at the same zstd level:
    header, metadata, attachments, chunks (closed by log time and by size; channels registered mid-run in
    them), message indexes, summary, summary offsets, footer CRC and all. The file reads back with its indexes."""
    import time as time_mod

    from mcap.reader import make_reader
    from gse.recording import chunk_builder
    monkeypatch.setattr(time_mod, "time_ns", lambda: 1_700_000_000_000_000_000)  # the metadata's start time
    monkeypatch.setattr(chunk_builder, "ZSTD_LEVEL", 3)  # mcap's writer: zstd's default level
    monkeypatch.setattr(chunk_builder.PackedChunkIndexes.__init__, "__defaults__", (512,))  # spill early
    files = []
    for fast in (True, False):
        path = tmp_path / f"fast_{fast}.mcap"
        rec, _ = write_run(path, seconds=30.0, fast=fast, **kw)
        assert rec.fast_path is fast
        if fast:
            indexes = rec._writer.indexes
            assert indexes.spilled  # the chunk indexes really went to the temporary file
        rec.close()
        if fast:
            assert not indexes.spilled  # the recorder's finish removes its temporary file
        files.append(path.read_bytes())
    assert files[0] == files[1]
    with open(tmp_path / "fast_True.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert len(summary.chunk_indexes) >= 25 and summary.statistics.message_count > 2000
        assert sum(1 for _ in reader.iter_messages()) == summary.statistics.message_count


def test_recorder_zstd_level_changes_only_the_compression(tmp_path):
    """At the recorder's own zstd level the chunks hold exactly the records mcap's writer would write (same
    decompressed chunks, same message indexes and counts); only the compressed bytes and what points into the
    file after them differ."""
    from mcap.stream_reader import StreamReader
    import zstandard
    from gse.recording import chunk_builder
    assert chunk_builder.ZSTD_LEVEL != 3
    recs = []
    for fast in (True, False):
        path = tmp_path / f"lvl_{fast}.mcap"
        rec, _ = write_run(path, seconds=3.0, fast=fast)
        rec.close()
        recs.append(list(StreamReader(str(path), emit_chunks=True).records))
    chunks = [[zstandard.ZstdDecompressor().decompress(r.data, max_output_size=r.uncompressed_size)
               for r in rs if type(r).__name__ == "Chunk"] for rs in recs]
    assert len(chunks[0]) >= 3 and chunks[0] == chunks[1]
    for kind in ("MessageIndex", "Schema", "Channel", "Statistics"):
        got = [[r for r in rs if type(r).__name__ == kind] for rs in recs]
        if kind == "MessageIndex":  # offsets are within the chunk: equal
            assert got[0] == got[1] and got[0]
        else:
            assert got[0] == got[1], kind
    sizes = [sum(len(r.data) for r in rs if type(r).__name__ == "Chunk") for rs in recs]
    assert sizes[0] != sizes[1]  # a different level really was used


def test_foxglove_layout_uses_recorded_topics_and_fields():
    import pathlib
    import re
    layout = json.loads((pathlib.Path(__file__).parents[1] / "docs" / "foxglove-layout.json").read_text())

    def panel_ids(node):
        return [node] if isinstance(node, str) else panel_ids(node["first"]) + panel_ids(node["second"])

    assert sorted(panel_ids(layout["layout"])) == sorted(layout["configById"])
    paths = []
    for pid, cfg in layout["configById"].items():
        paths += [p["value"] for p in cfg.get("paths", [])]
        paths += [cfg[k] for k in ("topicPath", "topicToRender") if k in cfg]
        for topic in cfg.get("topics", {}):
            assert topic in MS.TOPICS and MS.TOPICS[topic]["title"] == "foxglove.PoseInFrame"
    assert paths
    for path in paths:
        m = re.fullmatch(r"(/[a-z_/]+?)(?:\.([a-z0-9_]+)(?:\[\d+\])?)?", path)
        assert m, path
        topic, fieldname = m.groups()
        assert topic in MS.TOPICS, path
        if fieldname:
            assert fieldname in MS.TOPICS[topic]["properties"], path
    assert layout["configById"]["RosOut!events"]["topicToRender"] == "/monitor/log"


def test_bad_setup_leaves_no_file(tmp_path):
    path = tmp_path / "run.mcap"
    with pytest.raises(TypeError):
        Recorder(path, transport="mavlink", metadata={"gse.config": {"x": object()}})
    assert not path.exists()
    with pytest.raises(ValueError):
        Recorder(path, transport="serial")
    assert not path.exists()


def test_flush_closes_the_open_chunk(tmp_path):
    path = tmp_path / "live.mcap"
    rec = Recorder(path, transport="mavlink")
    rec.raw(Received(T0, "mavlink", b"\xfd\x09", []))
    rec.flush()  # a live link with sparse data: the message is on disk in a complete chunk now
    it = logread.iter_raw(path)
    assert [r.raw for r in it] == [b"\xfd\x09"] and it.truncated and it.chunks == 1
    rec.raw(Received(T0 + 1, "mavlink", b"\xfd\x0a", []))
    rec.close()
    assert [r.raw for r in logread.iter_raw(path)] == [b"\xfd\x09", b"\xfd\x0a"]


def test_pose_fast_format_equals_json(tmp_path):
    """Poses are put together from a template and the encoder's numbers: the bytes are those of encode_json of
    the whole message (the encoder of every other message), for arrays and tuples, tiny, negative-zero, NaN."""
    from gse.recording.recorder import encode_json
    path = tmp_path / "run.mcap"
    qs = [(0.1, -0.2, 0.3, 0.927), (1e-300, -0.0, 5e-324, 1.0), (float("nan"), 0.0, 0.0, 1.0),
          (3.2e-05, 1e16, -1.5e-7, 0.5)]
    with Recorder(path, transport="mavlink") as rec:
        for i, q in enumerate(qs):
            rec.reference({"time_us": i, "q": np.array(q) if i % 2 else q}, T0 + 1_000_000_007 * i)
    with open(path, "rb") as f:
        got = [m.data for _, c, m in make_reader(f).iter_messages(topics=["/reference/estimate/pose"])]
    for i, (q, data) in enumerate(zip(qs, got)):
        t = T0 + 1_000_000_007 * i
        o = {k: (v if math.isfinite(v) else None) for k, v in zip("xyzw", q)}
        want = {"timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "frame_id": "inertial",
                "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": o}}
        assert json.loads(data) == want
        assert data == encode_json(want)


def test_metadata_added_during_the_run_is_read_back(tmp_path):
    path = tmp_path / "run.mcap"
    with Recorder(path, transport="mavlink") as rec:
        rec.raw(Received(T0, "mavlink", b"\x01", []))
        rec.add_metadata("gse.result", {"verdict": "pass", "flags": 0})
    assert logread.read_metadata(path)["gse.result"] == {"verdict": "pass", "flags": "0"}
    assert logread.read_info(path).metadata["gse.result"]["verdict"] == "pass"
