"""Security: MAVLink 2 signing end to end, key handling, listening addresses, no code from data, output paths.

Real sockets on 127.0.0.1, real files, the real station (``run_station``) and replay (``replay_scenario``).
"""

from __future__ import annotations

import base64
import json
import os
import re
import socket
import sys
import threading
import time
from pathlib import Path

import pytest

from decoders.links import open_source
from decoders.mavlink import MavlinkDecoder, MavlinkEncoder, load_signing_key
from decoders.mavlink_sources import TcpSource, UdpSource
from gse.cli.commands import build_parser, main as gse_main
from gse.station.config import StationConfig
from gse.cli.outputs import inside
from gse.cli.run import StopFlag, run_station
from replay.recordings import PAYLOAD_COMPONENT
from replay.runner import STATION_COMPONENT, STATION_SYSTEM_ID, encoder_for, open_link_pair
from replay.session import replay_scenario

sys.path.insert(0, str(Path(__file__).parent))
from figures import record  # noqa: E402
from reliability_helpers import samples, short_scenario  # noqa: E402

KEY = bytes.fromhex("5b1e3f0a9c8d7e6f5a4b3c2d1e0f112233445566778899aabbccddeeff001122")
WRONG = bytes(32)


def key_forms(key: bytes) -> list[bytes]:
    """Every way the key could leak into a file: raw, hex (both cases), base64."""
    return [key, key.hex().encode(), key.hex().upper().encode(), base64.b64encode(key),
            base64.b64encode(key).rstrip(b"=")]


def assert_no_key(blob: bytes, key: bytes = KEY) -> None:
    for form in key_forms(key):
        assert form not in blob, "signing key material found"


def _signed(stream):
    return stream[2] & 0x01 == 0x01


# ------------------------------------------------------------------------------------------------ signing
def test_forged_unsigned_and_replayed_packets_never_reach_the_filter(tmp_path):
    """A station with a key on UDP: good packets from payload 1, forged ones (wrong key) as payload 66, unsigned
    ones as payload 67, and replays of payload 1's own earlier packets. Only the good ones are decoded."""
    smp = samples(12.0)
    good_enc = MavlinkEncoder(1, PAYLOAD_COMPONENT, signing_key=KEY)
    forged_enc = MavlinkEncoder(66, PAYLOAD_COMPONENT, signing_key=WRONG)
    plain_enc = MavlinkEncoder(67, PAYLOAD_COMPONENT)
    plan = []  # (kind, bytes)
    captured = []
    for i, s in enumerate(smp):
        pkt = good_enc.encode(s)
        plan.append(("good", pkt))
        captured.append(pkt)
        if i % 5 == 0:
            plan.append(("forged", forged_enc.encode(_resys(s, 66))))
        if i % 7 == 0:
            plan.append(("unsigned", plain_enc.encode(_resys(s, 67))))
        if i % 9 == 0 and len(captured) > 3:
            plan.append(("replayed", captured[-3]))  # an earlier good packet, byte for byte
    want = {k: sum(1 for kind, _ in plan if kind == k) for k in ("good", "forged", "unsigned", "replayed")}
    good_by_type = {}
    for s in smp:
        good_by_type[type(s).__name__] = good_by_type.get(type(s).__name__, 0) + 1

    cfg = StationConfig()
    src = UdpSource("127.0.0.1", 0, listen=True, limits=cfg.limits(), signing_key=KEY)
    addr = src.address
    stop = StopFlag()

    running = threading.Event()
    sent_at: list = []

    def send():
        running.wait(30)  # the station reads; a burst before would only fill the socket buffer (~256 datagrams)
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for k, (_kind, pkt) in enumerate(plan):
            while k - src.stats.frames_in > 32:  # stay within the socket buffer: this test is not a load test
                time.sleep(0.001)
            tx.sendto(pkt, addr)
        tx.close()
        sent_at.append(time.monotonic())

    def watch(station, item):
        running.set()
        if src.stats.frames_in >= len(plan) or (sent_at and time.monotonic() - sent_at[0] > 3.0):
            stop.set(interrupted=False)

    th = threading.Thread(target=send)
    th.start()
    res = run_station(src, tmp_path / "out", cfg, source_desc="udpin signed", stop=stop, on_item=watch,
                      duration_s=60, write_report=False)
    th.join()
    s = res.summary
    sig = s["link"]["signing"]
    assert sig.get("accepted") == want["good"]
    assert sig.get("bad_signature") == want["forged"]
    assert sig.get("unsigned") == want["unsigned"]
    assert sig.get("replayed") == want["replayed"]
    # nothing but payload 1 reached a filter; no replayed sample reached the reorder window either
    assert list(s["payloads"]) == ["1"]
    assert s["ordering"] == {"late": 0, "duplicate": 0, "bad_receive_times": 0}
    assert s["payloads"]["1"]["reference"]["gyro_used"] <= good_by_type["GyroSample"]
    assert s["counts"]["gyro"] == good_by_type["GyroSample"]
    assert s["link"]["lost_packets"] == 0
    # the key is neither in the log nor in the summary
    assert_no_key(Path(res.paths["mcap"]).read_bytes())
    assert_no_key(Path(res.paths["summary"]).read_bytes())
    record("security", "signing", {"sent": len(plan), **want, "accepted": sig.get("accepted")})


def _resys(s, sid):
    import dataclasses

    return dataclasses.replace(s, system_id=sid)


def test_replay_with_key_signs_both_directions(tmp_path):
    """`replay_scenario` with a key: the simulated payload's telemetry is signed and accepted, and the station's
    stimulus is signed (the payload's decoder holds the key, so only signed stimuli are applied)."""
    scn = short_scenario("spin_40rpm", 15.0)
    res = replay_scenario(scn, tmp_path / "run", link="udp", signing_key=KEY, write_report=False)
    s = res.summary
    r = s["replay"]
    assert r["stimuli_scheduled"] > 0 and r["stimuli_received"] == r["stimuli_scheduled"]
    sig = s["link"]["signing"]
    assert sig.get("accepted", 0) == s["raw_units"] > 0 and set(sig) == {"accepted"}
    assert res.exit_code == 0
    assert_no_key(Path(res.paths["mcap"]).read_bytes())
    assert_no_key(Path(res.paths["summary"]).read_bytes())
    # the stimulus encoder the station uses signs every packet; a payload without the key refuses them
    enc = encoder_for("mavlink", STATION_SYSTEM_ID, STATION_COMPONENT, KEY)
    from replay.payload import AcsSimulator

    stim = AcsSimulator(scn, 1).next()
    pkts = enc(stim)
    assert all(_signed(p) for p in pkts)
    ok, wrong, none = MavlinkDecoder(signing_key=KEY), MavlinkDecoder(signing_key=WRONG), MavlinkDecoder()
    assert len(ok.feed(pkts[0])) == 1
    assert wrong.feed(pkts[0]) == [] and wrong.stats.signing["bad_signature"] == 1
    assert len(none.feed(pkts[0])) == 1  # without a key signed frames still decode (documented)


def test_replay_without_key_at_the_payload_rejects_unsigned_stimulus(tmp_path):
    """The payload end with a key refuses the unsigned stimulus of a station without one."""
    pair = open_link_pair("udp", signing_key=None)
    try:
        payload_dec = MavlinkDecoder(signing_key=KEY)
        enc = encoder_for("mavlink", STATION_SYSTEM_ID, STATION_COMPONENT, None)
        from replay.payload import AcsSimulator

        stim = AcsSimulator(short_scenario("spin_40rpm", 5.0), 1).next()
        assert payload_dec.feed(enc(stim)[0]) == []
        assert payload_dec.stats.signing["unsigned"] == 1
    finally:
        pair.station.close()
        pair.close()


# ------------------------------------------------------------------------------------------------ key handling
def test_key_only_from_file_or_environment(tmp_path, monkeypatch, capsys):
    p = build_parser()
    opts = [a for sp in p._subparsers._group_actions[0].choices.values() for a in sp._actions]
    keyish = {o for a in opts for o in a.option_strings if "key" in o}
    assert keyish == {"--signing-key-file"}  # never the key itself on the command line
    scn_text = (Path(__file__).parents[1] / "scenarios" / "spin_40rpm.toml").read_text()
    scn_text = re.sub(r"(?m)^duration_s = .*$", "duration_s = 12.0", scn_text, count=1)
    scn = tmp_path / "short.toml"
    scn.write_text(scn_text)
    keyfile = tmp_path / "key.hex"
    keyfile.write_text(KEY.hex() + "\n")
    code = gse_main(["replay", str(scn), "--out", str(tmp_path / "a"), "--signing-key-file", str(keyfile),
                     "--no-report", "--quiet"])
    out = capsys.readouterr()
    assert code == 0, out.err
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert set(s["link"]["signing"]) == {"accepted"}
    monkeypatch.setenv("GSE_SIGNING_KEY", KEY.hex())
    code = gse_main(["replay", str(scn), "--out", str(tmp_path / "b"), "--no-report"])
    out = capsys.readouterr()
    assert code == 0
    s = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert set(s["link"]["signing"]) == {"accepted"}
    for d in ("a", "b"):
        for f in (tmp_path / d).iterdir():
            assert_no_key(f.read_bytes())
    assert_no_key((out.out + out.err).encode())
    # a bad key is reported without its material
    monkeypatch.setenv("GSE_SIGNING_KEY", "ab" * 31 + "zz")
    code = gse_main(["replay", str(scn), "--out", str(tmp_path / "c"), "--no-report", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "ab" * 31 not in err and len(err.strip().splitlines()) == 1
    assert "ab" * 8 not in repr(MavlinkDecoder(signing_key=KEY)) and KEY.hex() not in repr(MavlinkEncoder(1, 1, KEY))
    with pytest.raises(ValueError) as e:
        load_signing_key("cd" * 31 + "xy")
    assert "cd" * 4 not in str(e.value)


# ------------------------------------------------------------------------------------------------ addresses
def test_listening_sockets_bind_loopback_by_default():
    for spec in ("udpin:0", "udpin::0", "tcpin:0"):
        src = open_source(spec)
        try:
            assert src.address[0] == "127.0.0.1", spec
        finally:
            src.close()
    out = open_source("udpout:127.0.0.1:9")  # replies come back to a loopback ephemeral port
    try:
        assert out.address[0] == "127.0.0.1"
    finally:
        out.close()
    for kind in ("udp", "tcp"):
        pair = open_link_pair(kind)
        try:
            assert pair.station.address[0] == "127.0.0.1"
            assert "127.0.0.1" in pair.description
        finally:
            pair.station.close()
            pair.close()
    named = open_source("udpin:0.0.0.0:0")  # the user named another address: honoured
    try:
        assert named.address[0] == "0.0.0.0"
    finally:
        named.close()


# ------------------------------------------------------------------------------------------------ no code from data
FORBIDDEN = [
    (r"\bimport\s+pickle\b|\bfrom\s+pickle\b|\bpickle\.loads?\(", "pickle"),
    (r"\bcPickle\b|\bdill\b|\bshelve\.|\bmarshal\.loads?\(", "pickle-like"),
    (r"(?<![\w.])eval\s*\(", "eval"),
    (r"(?<![\w.])exec\s*\(", "exec"),
    (r"\byaml\.load\s*\(|\byaml\.unsafe_load\b|\bLoader\s*=\s*yaml\.(?:Full)?Loader\b", "yaml.load"),
    (r"shell\s*=\s*True", "shell=True"),
    (r"\bos\.system\s*\(|\bos\.popen\s*\(", "os.system"),
    (r"allow_pickle\s*=\s*True", "allow_pickle"),
    (r"(?<![\w.])__import__\s*\(|\bimportlib\.import_module\s*\(", "dynamic import"),
    (r"(?<![\w.])compile\s*\([^)]*['\"]exec['\"]", "compile"),
]


#: Reviewed exceptions: (file, what, a string the line must contain, why it is safe). Anything else fails.
ALLOWED = [
    ("decoders/samples.py", "exec", 'exec ( f"def make(',
     "builds a constructor from the package's own sample dataclass field names at import time; no input data "
     "reaches it"),
]


def _code_lines(path: Path):
    """Source lines without comments and docstrings (so documentation may name what it does not do)."""
    import io
    import tokenize

    text = path.read_text(encoding="utf-8")
    keep = []
    prev = None
    for tok in tokenize.generate_tokens(io.StringIO(text).readline):
        if tok.type == tokenize.COMMENT:
            continue
        if tok.type == tokenize.STRING and prev in (None, tokenize.INDENT, tokenize.NEWLINE, tokenize.DEDENT):
            prev = tok.type
            continue  # a docstring / bare string statement
        keep.append((tok.start[0], tok.string))
        if tok.type not in (tokenize.NL, tokenize.COMMENT):
            prev = tok.type
    lines: dict[int, list[str]] = {}
    for ln, s in keep:
        lines.setdefault(ln, []).append(s)
    return {ln: " ".join(v) for ln, v in lines.items()}


def test_nothing_loads_pickles_or_evaluates_code():
    root = Path(__file__).parents[1]
    files = [p for pkg in ("gse", "decoders", "replay", "scenarios") for p in (root / pkg).rglob("*.py")]
    assert len(files) > 30
    hits = []
    for p in files:
        for ln, line in _code_lines(p).items():
            for pat, what in FORBIDDEN:
                rel = str(p.relative_to(root))
                if re.search(pat, line) and not any(rel == f and what == w and needle in line
                                                    for f, w, needle, _why in ALLOWED):
                    hits.append(f"{rel}:{ln}: {what}: {line.strip()[:100]}")
    assert hits == []
    # and the readers parse only JSON / TOML: a log whose metadata holds Python is data, never code
    record("security", "source_files_scanned", len(files))


def test_code_in_a_log_or_scenario_is_only_data(tmp_path):
    from gse.recording.logread import read_metadata
    from gse.recording.recorder import Recorder

    marker = tmp_path / "pwned"
    payload = f"__import__('pathlib').Path({str(marker)!r}).write_text('x')"
    log = tmp_path / "evil.mcap"
    config = json.dumps({"payload": {"gyro_layout": payload}})  # JSON, but code in a string
    with Recorder(log, transport="mavlink", metadata={"gse.config": {"json": config},
                                                      "gse.source": {"source": payload}}) as rec:
        rec.add_metadata("gse.result", {"verdict": payload, "flags": payload})
    code = gse_main(["analyze", str(log), "--out", str(tmp_path / "a"), "--no-report", "--quiet"])
    assert code == 2  # a configuration that does not validate: one-line usage error
    code = gse_main(["replay", str(log), "--out", str(tmp_path / "b"), "--no-report", "--quiet"])
    assert code == 2
    log2 = tmp_path / "evil2.mcap"
    with Recorder(log2, transport="mavlink", metadata={"gse.source": {"source": payload}}) as rec:
        rec.add_metadata("gse.result", {"verdict": payload, "flags": payload})
    code = gse_main(["replay", str(log2), "--out", str(tmp_path / "b2"), "--no-report", "--quiet"])
    assert code == 2  # gse.result flags not JSON: refused with one line, not evaluated
    assert read_metadata(log)["gse.source"]["source"] == payload
    scn = tmp_path / "evil.toml"
    scn.write_text(f'[scenario]\nname = "{payload}"\n')
    code = gse_main(["replay", str(scn), "--out", str(tmp_path / "c"), "--no-report", "--quiet"])
    assert code in (0, 1, 2)  # the name is only a name (the rest of the scenario takes its defaults)
    assert not marker.exists()


def test_analyze_log_with_non_json_config_is_a_usage_error(tmp_path, capsys):
    from gse.recording.recorder import Recorder

    log = tmp_path / "bad.mcap"
    with Recorder(log, transport="mavlink", metadata={"gse.config": {"json": "{not json"}}):
        pass
    code = gse_main(["analyze", str(log), "--out", str(tmp_path / "a"), "--no-report", "--quiet"])
    assert code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1


# ------------------------------------------------------------------------------------------------ output paths
def test_output_names_cannot_escape(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    assert inside(out, "run.mcap") == (out / "run.mcap").resolve()
    assert inside(out, "sub/plot.png") == (out / "sub" / "plot.png").resolve()
    for bad in ("../x", "../../etc/passwd", "/etc/passwd", "sub/../../x", "..", "a/./../../b"):
        with pytest.raises(ValueError):
            inside(out, bad)
    (out / "link").symlink_to(tmp_path)  # a symlink inside that points outside
    with pytest.raises(ValueError):
        inside(out, "link/x")


def test_a_scenario_or_log_named_like_a_path_writes_only_into_out(tmp_path):
    scn_text = (Path(__file__).parents[1] / "scenarios" / "spin_40rpm.toml").read_text()
    scn_text = re.sub(r"(?m)^duration_s = .*$", "duration_s = 6.0", scn_text, count=1)
    scn_text = re.sub(r'(?m)^name = .*$', 'name = "../../escaped"', scn_text, count=1)
    work = tmp_path / "w"
    work.mkdir()
    scn = work / "s.toml"
    scn.write_text(scn_text)
    before = set(tmp_path.rglob("*"))
    out = work / "deep" / "out"
    code = gse_main(["replay", str(scn), "--out", str(out), "--quiet"])
    assert code in (0, 1, 2)
    if code != 2:
        made = set(tmp_path.rglob("*")) - before
        assert made and all(p == out or out in p.parents or p == out.parent for p in made), made
        log = out / "run.mcap"
        code = gse_main(["replay", str(log), "--out", str(work / "deep" / "again"), "--no-report", "--quiet"])
        made = set(tmp_path.rglob("*")) - before
        assert all(out in p.parents or p in (out, out.parent) or (work / "deep" / "again") in p.parents
                   or p == work / "deep" / "again" for p in made), made

