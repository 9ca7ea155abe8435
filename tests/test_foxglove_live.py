"""The live Foxglove stream (``--foxglove [HOST:]PORT``, ``gse.reporting.foxglove_live``) against the real client library.

A replay runs with ``--foxglove 127.0.0.1:PORT`` (the foxglove-sdk package's WebSocket server) while
``tests/foxglove_client/client.js`` — ``@foxglove/ws-protocol`` from npm, installed with ``npm ci`` from the
committed ``package-lock.json`` into a temporary directory — connects, subscribes to every advertised channel,
decodes every message as JSON and counts them per topic. The test then holds what the client saw against the run's
``run.mcap``: the same channels (topic, message encoding, schema name, schema encoding, schema bytes), the layout's
topics among them, and per topic as many messages as the MCAP has in the span the client received (bounded by the
messages strictly inside it and all of them at its ends), the first one byte for byte. Over UDP the station takes
the block path (``Recorder.write_parts``), over CAN the per-item path (``Recorder._write``). Skipped only when node
or npm is absent.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from gse.reporting.foxglove_live import LiveStreamError, parse_address
from gse.recording.recorder import Recorder

HERE = Path(__file__).resolve().parent
CLIENT_DIR = HERE / "foxglove_client"
LAYOUT = HERE.parent / "docs" / "foxglove-layout.json"
NODE = shutil.which("node")
NPM = shutil.which("npm")


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.fixture(scope="module")
def client_dir(tmp_path_factory) -> Path:
    """The client and its locked dependencies, ``npm ci`` into a temporary directory (not the source tree)."""
    if NODE is None or NPM is None:
        pytest.skip("node and npm are needed for the @foxglove/ws-protocol client (not on PATH)")
    d = tmp_path_factory.mktemp("foxglove_client")
    for name in ("package.json", "package-lock.json", "client.js"):
        shutil.copy(CLIENT_DIR / name, d / name)
    r = subprocess.run([NPM, "ci", "--no-audit", "--no-fund", "--loglevel=error"], cwd=d, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, f"npm ci failed:\n{r.stdout}\n{r.stderr}"
    return d


def mcap_contents(path: Path):
    """(channels: topic -> (encoding, schema name, schema encoding, schema text), messages: topic -> [(log, data)])"""
    channels, messages = {}, {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for ch in summary.channels.values():
            sc = summary.schemas[ch.schema_id]
            channels[ch.topic] = (ch.message_encoding, sc.name, sc.encoding, sc.data.decode())
        f.seek(0)
        for _, ch, m in make_reader(f).iter_messages(log_time_order=False):
            messages.setdefault(ch.topic, []).append((m.log_time, bytes(m.data)))
    return channels, messages


def layout_topics() -> set[str]:
    """Every topic the Foxglove layout refers to (topic keys and message paths such as ``/a/b.q[0]``)."""
    out = set()

    def walk(o):
        if isinstance(o, dict):
            for k, v in o.items():
                walk(k)
                walk(v)
        elif isinstance(o, list):
            for v in o:
                walk(v)
        elif isinstance(o, str) and o.startswith("/") and len(o) > 1:
            out.add(o.split(".")[0].split("{")[0])

    walk(json.loads(LAYOUT.read_text()))
    return out


def run_with_client(client_dir: Path, tmp_path: Path, args: list[str]):
    """Run ``gse replay ARGS --foxglove 127.0.0.1:PORT`` with the node client connected; (client output, run dir,
    gse's stderr, exit code)."""
    port = free_port()
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "gse.cli", "replay", *args, "--foxglove", f"127.0.0.1:{port}", "--out", str(out),
           "--quiet", "--no-report"]
    gse = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    client = subprocess.Popen([NODE, str(client_dir / "client.js"), f"ws://127.0.0.1:{port}", "120", "300"],
                              cwd=client_dir, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        c_out, c_err = client.communicate(timeout=400)
        g_out, g_err = gse.communicate(timeout=200)
    finally:
        for p in (client, gse):
            if p.poll() is None:
                p.kill()
                p.wait()
    assert client.returncode == 0, f"client: {c_out}\n{c_err}\ngse: {gse.returncode} {g_err}"
    return json.loads(c_out), out, g_err, gse.returncode


def check_stream_is_the_mcap(seen: dict, run_dir: Path, raw_topic: str) -> None:
    channels, messages = mcap_contents(run_dir / "run.mcap")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert seen["protocol"] == "foxglove.sdk.v1"
    assert seen["errors"] == {"decode": 0, "schema": 0, "examples": []}
    # the same channels, with the same schemas, byte for byte
    advertised = {c["topic"]: (c["encoding"], c["schemaName"], c["schemaEncoding"], c["schema"])
                  for c in seen["channels"]}
    assert advertised == channels
    assert raw_topic in advertised
    assert layout_topics() - {"/raw/can", "/raw/mavlink"} <= set(advertised)  # the layout works on the stream
    # per topic: what the MCAP recorded in the span the client received
    assert set(seen["topics"]) <= set(messages)
    for topic, recorded in messages.items():
        got = seen["topics"].get(topic)
        assert got is not None, f"{topic}: {len(recorded)} recorded, none received"
        first, last = int(got["first_ns"]), int(got["last_ns"])
        inside = sum(1 for t, _ in recorded if first < t < last)
        span = sum(1 for t, _ in recorded if first <= t <= last)
        assert inside <= got["count"] <= span, (topic, got["count"], inside, span)
        assert got["first"].encode() in {d for t, d in recorded if t == first}, topic
        assert summary["recorded"][topic] == len(recorded)
    # connected from before the data: (nearly) the whole run arrived
    gyro = seen["topics"]["/payload/gyro"]["count"]
    assert gyro >= 0.9 * len(messages["/payload/gyro"]), (gyro, len(messages["/payload/gyro"]))


def test_replay_over_udp_streams_what_run_mcap_records(client_dir, tmp_path):
    """The block path (BulkUdpSource → BlockRunner → Recorder.write_parts)."""
    seen, run_dir, err, code = run_with_client(client_dir, tmp_path, ["static", "--speed", "25"])
    assert code == 0, err
    assert f"Foxglove live stream on {seen['url']}" in err
    check_stream_is_the_mcap(seen, run_dir, "/raw/mavlink")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["block_path"]["kernel_items"] > 0  # the stream really came through write_parts


def test_replay_over_can_streams_what_run_mcap_records(client_dir, tmp_path):
    """The per-item path (Station.process → Recorder._write), CAN transport (/raw/can)."""
    seen, run_dir, err, code = run_with_client(client_dir, tmp_path, ["static", "--link", "can", "--speed", "25"])
    assert code == 0, err
    check_stream_is_the_mcap(seen, run_dir, "/raw/can")
    assert "/raw/mavlink" not in {c["topic"] for c in seen["channels"]}


def test_a_taken_port_is_a_usage_error(tmp_path):
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", 0))
    s.listen()
    port = s.getsockname()[1]
    try:
        r = subprocess.run([sys.executable, "-m", "gse.cli", "replay", "static", "--foxglove", f"127.0.0.1:{port}",
                            "--out", str(tmp_path / "run"), "--quiet"], capture_output=True, text=True, timeout=200)
    finally:
        s.close()
    assert r.returncode == 2
    assert "--foxglove" in r.stderr and "in use" in r.stderr
    assert not (tmp_path / "run" / "run.mcap").exists()


def test_address_forms():
    assert parse_address("8765") == ("127.0.0.1", 8765)  # loopback unless a host is named
    assert parse_address(":9000") == ("127.0.0.1", 9000)
    assert parse_address("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_address("[::1]:9000") == ("::1", 9000)
    for bad in ("x", "127.0.0.1:", "127.0.0.1:70000", "-1"):
        with pytest.raises(LiveStreamError):
            parse_address(bad)


def test_without_a_stream_the_recorder_path_is_untouched(tmp_path):
    """Off costs nothing: the record methods call the class's own ``_write`` (no hook on the instance)."""
    with Recorder(tmp_path / "a.mcap", transport="mavlink") as rec:
        assert "_write" not in vars(rec) and rec._live is None
