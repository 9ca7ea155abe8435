"""Crash-safe logs: `gse recover` on truncated and damaged MCAP files, `kill -9` of a running station, and
`gse analyze` on a cut log.

The reference for "what should survive a cut" is computed from the intact file's own index (chunk, metadata and
attachment offsets), independently of the recovery code; the recovered file must read with the mcap package's
indexed reader (``make_reader(...).iter_messages()``, which uses the summary section).
"""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.records import Channel, Message

from gse.cli.commands import main as gse_main
from gse.recording.logread import read_info
from gse.recording.recover import RecoverError, recover

sys.path.insert(0, str(Path(__file__).parent))
from figures import record  # noqa: E402
from reliability_helpers import make_mcap  # noqa: E402


def _key(topic: str, m) -> tuple:
    return (topic, m.log_time, m.publish_time, m.sequence, bytes(m.data))


def indexed_messages(path) -> Counter:
    """Messages read through the summary index (fails if the file has no valid index)."""
    with open(path, "rb") as f:
        r = make_reader(f)
        assert r.get_summary() is not None
        return Counter(_key(ch.topic, m) for _s, ch, m in r.iter_messages())


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    """A 20 s station log (21 chunks) and its layout from its own index."""
    path = make_mcap(tmp_path_factory.mktemp("rec"), 20.0)
    blob = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    chunks = []  # (end offset, Counter of messages)
    channels: dict[int, str] = {c.id: c.topic for c in summary.channels.values()}
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        start, length = ci.chunk_start_offset, ci.chunk_length
        rec = next(iter(StreamReader(io.BytesIO(blob[start:start + length]), skip_magic=True,
                                     emit_chunks=True).records))
        msgs = Counter()
        for r in breakup_chunk(rec, validate_crc=True):
            if isinstance(r, Channel):
                channels[r.id] = r.topic
            elif isinstance(r, Message):
                msgs[_key(channels[r.channel_id], r)] += 1
        chunks.append((start + length, msgs))
    meta = [(m.offset + m.length, m.name) for m in summary.metadata_indexes]
    att = [(a.offset + a.length, a.name) for a in summary.attachment_indexes]
    return {"path": path, "blob": blob, "chunks": chunks, "metadata": meta, "attachments": att}


def expected_at(log, cut: int):
    msgs = Counter()
    for end, m in log["chunks"]:
        if end <= cut:
            msgs += m
    meta = sorted(n for end, n in log["metadata"] if end <= cut)
    att = sorted(n for end, n in log["attachments"] if end <= cut)
    return msgs, meta, att


def cut_points(log, n_spread: int = 100) -> list[int]:
    size = len(log["blob"])
    pts = {int(i * size / n_spread) for i in range(n_spread)}
    for end, _ in log["chunks"]:
        pts |= {end - 1, end, end + 1}
    for end, _ in log["metadata"] + log["attachments"]:
        pts |= {end - 1, end}
    return sorted(p for p in pts if 0 <= p < size)


def test_intact_log_recovers_to_itself(log, tmp_path):
    out = tmp_path / "fixed.mcap"
    res = recover(log["path"], out)
    assert not res.truncated and res.error is None and res.damaged_chunks == 0
    want, meta, att = expected_at(log, len(log["blob"]))
    assert indexed_messages(out) == want == indexed_messages(log["path"])
    assert res.messages == sum(want.values()) and res.chunks == len(log["chunks"])
    with open(out, "rb") as f:
        r = make_reader(f)
        assert sorted(m.name for m in r.iter_metadata()) == sorted(meta + ["gse.recover"])
        assert sorted(a.name for a in r.iter_attachments()) == att
        s = r.get_summary()
    with open(log["path"], "rb") as f:
        s0 = make_reader(f).get_summary()
    assert sorted(c.topic for c in s.channels.values()) == sorted(c.topic for c in s0.channels.values())
    assert {x.name: bytes(x.data) for x in s.schemas.values()} == {x.name: bytes(x.data) for x in s0.schemas.values()}


def test_truncated_at_many_cut_points(log, tmp_path):
    """Cut the log at 100 spread points and ±1 around every chunk, metadata and attachment end."""
    src = tmp_path / "cut.mcap"
    out = tmp_path / "fixed.mcap"
    tried = recovered_exact = 0
    for cut in cut_points(log):
        src.write_bytes(log["blob"][:cut])
        res = recover(src, out, force=True)
        want, meta, att = expected_at(log, cut)
        got = indexed_messages(out)
        assert got == want, f"cut at {cut}: {sum(got.values())} messages recovered, {sum(want.values())} expected"
        assert res.messages == sum(want.values())
        assert res.truncated, cut
        with open(out, "rb") as f:
            r = make_reader(f)
            assert sorted(m.name for m in r.iter_metadata()) == sorted(meta + ["gse.recover"]), cut
            assert sorted(a.name for a in r.iter_attachments()) == att, cut
        tried += 1
        recovered_exact += 1
    record("recovery", "cut_points", {"tried": tried, "recovered_exactly": recovered_exact,
                                      "file_bytes": len(log["blob"]), "chunks": len(log["chunks"])})
    assert tried >= 150


def test_damaged_chunk_is_skipped_and_counted(log, tmp_path):
    """A flipped byte inside a middle chunk: that chunk is skipped (CRC), every other chunk is kept."""
    blob = bytearray(log["blob"])
    k = len(log["chunks"]) // 2
    end, _lost = log["chunks"][k]
    blob[end - 40] ^= 0xFF  # inside the chunk's compressed records (the chunk record ends at ``end``)
    src = tmp_path / "damaged.mcap"
    src.write_bytes(bytes(blob))
    res = recover(src, tmp_path / "fixed.mcap")
    assert res.damaged_chunks == 1 and res.chunks == len(log["chunks"]) - 1
    want = Counter()
    for i, (_e, m) in enumerate(log["chunks"]):
        if i != k:
            want += m
    assert indexed_messages(tmp_path / "fixed.mcap") == want
    assert not res.truncated  # the rest of the file, summary and footer included, was still read


def test_recover_refuses_overwrite_and_bad_input(log, tmp_path, capsys):
    out = tmp_path / "fixed.mcap"
    out.write_bytes(b"keep me")
    assert gse_main(["recover", str(log["path"]), "--out", str(out)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert out.read_bytes() == b"keep me"
    assert gse_main(["recover", str(log["path"]), "--out", str(out), "--force"]) == 0
    assert "recovered" in capsys.readouterr().out and sum(indexed_messages(out).values()) > 0
    with pytest.raises(RecoverError):
        recover(log["path"], log["path"], force=True)  # never the input itself
    notmcap = tmp_path / "x.mcap"
    notmcap.write_bytes(b"hello world, not an mcap file")
    assert gse_main(["recover", str(notmcap), "--out", str(tmp_path / "y.mcap")]) == 2
    err = capsys.readouterr().err
    assert "not an MCAP file" in err and len(err.strip().splitlines()) == 1
    assert gse_main(["recover", str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "z.mcap")]) == 2


def test_analyze_works_on_a_truncated_log_and_says_so(log, tmp_path, capsys):
    cut = (log["chunks"][10][0] + log["chunks"][11][0]) // 2
    src = tmp_path / "cut.mcap"
    src.write_bytes(log["blob"][:cut])
    code = gse_main(["analyze", str(src), "--out", str(tmp_path / "a"), "--no-report", "--quiet"])
    assert code in (0, 1)
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert s["input_truncated"] is True
    want, _, _ = expected_at(log, cut)
    assert s["raw_units"] == sum(n for k, n in want.items() if k[0] == "/raw/mavlink")
    assert s["counts"]["gyro"] > 0
    gse_main(["analyze", str(src), "--out", str(tmp_path / "b"), "--no-report"])
    assert "truncated" in capsys.readouterr().out


def test_kill_9_mid_run_loses_only_the_open_chunk(tmp_path):
    """`gse replay --speed 5` killed with SIGKILL in the middle of its run: recovery keeps every complete chunk,
    which reaches to within about one chunk interval (1 s) of the kill."""
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "gse.cli", "replay", "spin_40rpm", "--speed", "5", "--out",
                             str(out), "--quiet", "--no-report"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    mcap = out / "run.mcap"
    try:
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end and not mcap.exists():
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.1)
        time.sleep(6.5)  # some 30 s of payload time at speed 5: several closed chunks and an open one
        assert proc.poll() is None, "the run ended before it could be killed"
        kill_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "summary.json").exists()
    with open(mcap, "rb") as f:  # really cut: mcap's own indexed reader finds no summary (or fails on the tail)
        try:
            summary = make_reader(f).get_summary()
        except Exception:  # noqa: BLE001 - mcap raises on the cut tail
            summary = None
        assert summary is None
    fixed = tmp_path / "fixed.mcap"
    r = subprocess.run([sys.executable, "-m", "gse.cli", "recover", str(mcap), "--out", str(fixed), "--json"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    got = indexed_messages(fixed)
    assert res["messages"] == sum(got.values()) > 1000 and res["truncated"] and res["chunks"] >= 4
    # what recovery kept is exactly what a streaming read of the cut file finds in its complete chunks
    info = read_info(mcap)
    assert info.truncated
    assert {t: n for t, n in info.counts.items() if n} == res["topics"]
    last = max(k[1] for k in got)  # log time = ground receive time (wall clock)
    lag_s = (kill_ns - last) / 1e9
    assert -0.1 < lag_s < 2.5, lag_s
    record("recovery", "kill9", {"messages_recovered": res["messages"], "chunks": res["chunks"],
                                 "seconds_lost_before_kill": round(lag_s, 2), "file_bytes": mcap.stat().st_size})

