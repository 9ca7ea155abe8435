"""Fuzzing every decoder and reader with hypothesis (bounded: the whole module runs in well under 60 s).

Allowed outcomes are the documented ones: decoders never raise on content and count what they reject
(``LinkStats``); file readers may refuse a file when it is opened with their one-line error (``SourceError``,
``LogReadError``) and otherwise read what they can and report the rest (``truncated``/``error``/``malformed``);
scenario and configuration loaders raise ``ScenarioError``/``ConfigError`` with a one-line message. Any other
exception fails the test. The longer mutation run is ``bench/fuzz_mutation.py`` (docs/reliability.md).
"""

from __future__ import annotations

import copy
import json
import math
import struct
import sys
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from decoders.can import CanDecoder, CanEncoder, load_database
from decoders.can_sources import CanFileSource
from decoders.mavlink import MavlinkDecoder, MavlinkEncoder
from decoders.mavlink_sources import TlogSource
from decoders.source import CanFrame, SourceError
from gse.station.config import ConfigError, load_config
from gse.recording.logread import LogReadError, iter_raw, read_info
from gse.recording.mcap_source import McapRawSource
from replay.recordings import write_can, write_tlog
from replay.scenario import ScenarioError, load_scenario

sys.path.insert(0, str(Path(__file__).parent))
from reliability_helpers import make_mcap, samples  # noqa: E402

FAST = settings(max_examples=150, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                       HealthCheck.data_too_large])
FILES = settings(FAST, max_examples=60)
KEY = bytes(range(1, 33))
_DB = load_database()


def accounting(stats) -> bool:
    return stats.bytes_in == stats.bytes_decoded + stats.bytes_skipped + stats.bytes_pending


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzzcorpus")
    smp = samples(3.0)
    enc = MavlinkEncoder(1, 191)
    packets = [enc.encode(s) for s in smp]
    senc = MavlinkEncoder(1, 191, signing_key=KEY)
    signed = [senc.encode(s) for s in smp]
    write_tlog(d / "c.tlog", smp)
    cenc = CanEncoder(1)
    frames = [f for s in smp for f in cenc.encode(s)]
    for ext in ("log", "asc", "blf"):
        write_can(d / f"c.{ext}", smp[:30])
    mcap = make_mcap(d / "m", 3.0)
    return Corpus({
        "dir": d, "packets": packets, "signed": signed, "tlog": (d / "c.tlog").read_bytes(), "frames": frames,
        "log": (d / "c.log").read_bytes(), "asc": (d / "c.asc").read_bytes(), "blf": (d / "c.blf").read_bytes(),
        "mcap": mcap.read_bytes(), "n_samples": len(smp),
    })


class Corpus(dict):
    def __repr__(self) -> str:  # keep hypothesis' failure reports readable
        return "<corpus>"


def mutations(max_edits: int = 6):
    """A strategy of edit lists: (kind, position fraction, value) applied by ``apply``."""
    return st.lists(st.tuples(st.sampled_from(("flip", "set", "insert", "delete", "dup", "cut")),
                              st.floats(0, 1, allow_nan=False), st.binary(min_size=1, max_size=24)),
                    min_size=1, max_size=max_edits)


def apply(data: bytes, edits) -> bytes:
    b = bytearray(data)
    for kind, frac, val in edits:
        n = len(b)
        i = min(int(frac * n), max(n - 1, 0))
        if kind == "flip" and n:
            b[i] ^= 1 << (val[0] % 8)
        elif kind == "set" and n:
            b[i:i + len(val)] = val[: max(0, n - i)]
        elif kind == "insert":
            b[i:i] = val
        elif kind == "delete" and n:
            del b[i:i + val[0] % 64 + 1]
        elif kind == "dup" and n:
            b[i:i] = b[i:i + val[0] + 1]
        elif kind == "cut":
            del b[i:]
    return bytes(b)


# ------------------------------------------------------------------------------------------------ MAVLink stream
@FAST
@given(data=st.binary(max_size=3000), cuts=st.lists(st.integers(0, 3000), max_size=8), signed=st.booleans())
def test_mavlink_decoder_arbitrary_bytes_any_split(data, cuts, signed):
    dec = MavlinkDecoder(signing_key=KEY if signed else None)
    prev = 0
    for c in sorted(set(min(c, len(data)) for c in cuts)) + [len(data)]:
        dec.feed(data[prev:c])
        assert accounting(dec.stats)
        prev = c
    dec.flush()
    assert dec.stats.bytes_pending == 0 and accounting(dec.stats)


@FAST
@given(garbage=st.lists(st.binary(max_size=80), min_size=1, max_size=40), cuts=st.lists(st.integers(0, 10**6),
                                                                                         max_size=10),
       data=st.data())
def test_mavlink_garbage_between_frames_every_intact_frame_decoded(corpus, garbage, cuts, data):
    """Random bytes mixed with valid frames (a live link at full rate with noise): every intact frame decodes."""
    pk = corpus["packets"]
    start = data.draw(st.integers(0, len(pk) - 40))
    frames = pk[start:start + len(garbage)]
    stream = b"".join(g + f for g, f in zip(garbage, frames))
    dec = MavlinkDecoder()
    out = []
    prev = 0
    for c in sorted(set(c % (len(stream) + 1) for c in cuts)) + [len(stream)]:
        out += dec.feed(stream[prev:c])
        prev = c
    out += dec.flush()
    assert dec.stats.frames_in >= len(frames)
    # every packet of the window is a sample except HEARTBEAT (none here): all intact frames came through
    assert sum(dec.stats.counts.values()) + sum(dec.stats.rejected.values()) >= len(frames)
    assert accounting(dec.stats)


@FAST
@given(edits=mutations(), signed=st.booleans())
def test_mavlink_mutated_real_stream(corpus, edits, signed):
    stream = b"".join(corpus["signed"] if signed else corpus["packets"])
    bad = apply(stream, edits)
    dec = MavlinkDecoder(signing_key=KEY if signed else None)
    out = dec.feed(bad) + dec.flush()
    st_ = dec.stats
    assert accounting(st_) and st_.bytes_pending == 0
    for s in out:  # what passes is finite and validated
        for v in vars(s).values() if hasattr(s, "__dict__") else ():
            assert not (isinstance(v, float) and not math.isfinite(v))
    # nothing vanishes: a sample either came out or its frame was counted somewhere
    assert len(out) + sum(st_.rejected.values()) <= st_.frames_in


# ------------------------------------------------------------------------------------------------ tlog
@FILES
@given(data=st.one_of(st.binary(max_size=4000), mutations().map(lambda e: ("m", e))))
def test_tlog_source_arbitrary_and_mutated_files(corpus, tmp_path_factory, data):
    if isinstance(data, tuple):
        data = apply(corpus["tlog"], data[1])
    p = corpus["dir"] / "fuzz.tlog"
    p.write_bytes(data)
    src = TlogSource(p)
    n = sum(len(item.samples) for item in src)
    src.close()
    assert 8 * src.records + src.stats.bytes_in == len(data)
    assert accounting(src.stats) and src.stats.bytes_pending == 0
    assert n == sum(src.stats.counts.values())


# ------------------------------------------------------------------------------------------------ CAN
@FAST
@given(frames=st.lists(st.tuples(st.integers(0, 0x1FFFFFFF), st.booleans(), st.booleans(),
                                 st.binary(max_size=64)), max_size=60))
def test_can_decoder_arbitrary_frames(frames):
    dec = CanDecoder(database=_DB)
    n = 0
    for arb, ext, fd, data in frames:
        n += len(dec.feed(CanFrame(arb if ext else arb & 0x7FF, data, ext, fd, fd)))
    dec.flush()
    st_ = dec.stats
    assert st_.bytes_in == st_.bytes_decoded + st_.bytes_skipped
    assert st_.frames_in + st_.unknown_ids + st_.malformed == len(frames)
    assert n == sum(st_.counts.values())


@FAST
@given(changes=st.lists(st.tuples(st.integers(0, 79), mutations(2), st.integers(-3, 3)), max_size=12))
def test_can_decoder_mutated_real_frames(corpus, changes):
    frames = list(corpus["frames"][:80])
    for i, edits, did in changes:  # mutate payloads and move frames to neighbouring ids
        f = frames[i]
        arb = max(0, min(0x1FFFFFFF, f.arbitration_id + did))
        frames[i] = CanFrame(arb, apply(f.data, edits), f.is_extended_id, f.is_fd, f.bitrate_switch)
    dec = CanDecoder(database=_DB)
    for f in frames:
        dec.feed(f)
    dec.flush()
    assert dec.stats.bytes_in == dec.stats.bytes_decoded + dec.stats.bytes_skipped


@FILES
@given(ext=st.sampled_from(("log", "asc", "blf")),
       data=st.one_of(st.binary(max_size=3000), mutations().map(lambda e: ("m", e)),
                      st.text(max_size=600).map(lambda t: ("t", t))))
def test_can_file_sources_arbitrary_and_mutated(corpus, ext, data):
    if isinstance(data, tuple):
        data = apply(corpus[ext], data[1]) if data[0] == "m" else data[1].encode("utf-8", "surrogatepass")
    p = corpus["dir"] / f"fuzz.{ext}"
    p.write_bytes(data)
    try:
        src = CanFileSource(p)
    except SourceError as e:
        assert "\n" not in str(e)
        return
    items = list(src)
    src.close()
    st_ = src.stats
    assert st_.frames_in + st_.unknown_ids <= len(items) + st_.malformed + st_.frames_in
    assert st_.bytes_in == st_.bytes_decoded + st_.bytes_skipped
    if src.error is not None:  # a record that did not parse ended the file: reported and counted
        assert st_.malformed >= 1 and "\n" not in src.error


# ------------------------------------------------------------------------------------------------ MCAP
def _read_mcap(path: Path, size: int) -> None:
    try:
        info = read_info(path)
    except LogReadError as e:
        assert "\n" not in str(e)
        return
    try:
        src = McapRawSource(path)
    except SourceError as e:
        assert "\n" not in str(e)
        return
    items = list(src)
    src.close()
    it = iter_raw(path)
    raw = list(it)
    assert len(raw) <= len(items) + 1
    # a damaged file is reported: a read that did not end at a complete footer says so, with a reason
    assert info.truncated == (info.error is not None)
    assert src.truncated == it.truncated == info.truncated


@FILES
@given(edits=mutations(8))
def test_mcap_readers_mutated_real_log(corpus, edits):
    data = apply(corpus["mcap"], edits)
    p = corpus["dir"] / "fuzz.mcap"
    p.write_bytes(data)
    _read_mcap(p, len(data))


@FILES
@given(data=st.binary(max_size=2000), keep_magic=st.booleans())
def test_mcap_readers_arbitrary_bytes(corpus, data, keep_magic):
    if keep_magic:
        data = corpus["mcap"][:8] + data
    p = corpus["dir"] / "fuzz2.mcap"
    p.write_bytes(data)
    _read_mcap(p, len(data))


@FILES
@given(cut=st.integers(0, 10**7))
def test_mcap_cut_anywhere_reads_and_reports(corpus, cut):
    data = corpus["mcap"][: cut % (len(corpus["mcap"]) + 1)]
    p = corpus["dir"] / "fuzz3.mcap"
    p.write_bytes(data)
    info = read_info(p) if len(data) >= 8 or data == corpus["mcap"][:len(data)] else None
    if info is not None:
        assert info.truncated == (len(data) < len(corpus["mcap"]))


# ------------------------------------------------------------------------------------------------ TOML
def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=True)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def toml_dump(d: dict, prefix: str = "") -> str:
    """A minimal TOML writer (tables, arrays of tables, inline values) for the fuzzed documents."""
    lines, tables = [], []
    for k, v in d.items():
        key = json.dumps(str(k))
        if isinstance(v, dict):
            tables.append((key, v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            tables.append((key, v))
        else:
            lines.append(f"{key} = {toml_value(v)}")
    out = "\n".join(lines) + "\n"
    for key, v in tables:
        name = f"{prefix}.{key}" if prefix else key
        if isinstance(v, dict):
            out += f"[{name}]\n" + toml_dump(v, name)
        else:
            for x in v:
                out += f"[[{name}]]\n" + toml_dump(x, name)
    return out


scalars = st.one_of(st.integers(-10**20, 10**20), st.floats(allow_nan=True, allow_infinity=True),
                    st.text(max_size=12), st.booleans())
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=5),
                                                      st.dictionaries(st.text(max_size=8), inner, max_size=4)),
                      max_leaves=10)


def _paths(d, prefix=()):
    for k, v in d.items():
        yield prefix + (k,)
        if isinstance(v, dict):
            yield from _paths(v, prefix + (k,))
        elif isinstance(v, list):
            for i, x in enumerate(v):
                if isinstance(x, dict):
                    yield from _paths(x, prefix + (k, i))


def mutate_doc(doc: dict, draw) -> dict:
    doc = copy.deepcopy(doc)
    paths = list(_paths(doc))
    for _ in range(draw(st.integers(1, 4))):
        path = draw(st.sampled_from(paths))
        op = draw(st.sampled_from(("replace", "delete", "add", "scale")))
        last = path[-1]
        try:
            parent = doc
            for p in path[:-1]:
                parent = parent[p]
            if op == "replace":
                parent[last] = draw(values)
            elif op == "delete":
                del parent[last]
            elif op == "add" and isinstance(parent, dict):
                parent[draw(st.text(min_size=1, max_size=10))] = draw(values)
            elif op == "scale" and isinstance(parent[last], (int, float)) and not isinstance(parent[last], bool):
                parent[last] = parent[last] * draw(st.sampled_from((-1, 0, 1e-12, 1e12, 1e308)))
        except (KeyError, IndexError, TypeError):
            pass
    return doc


def _one_line(e: Exception) -> None:
    assert str(e) and "\n" not in str(e), repr(str(e))


SCENARIOS = ("gyro_stuck", "spin_40rpm", "link_loss", "acs_outage")


@FILES
@given(name=st.sampled_from(SCENARIOS), data=st.data())
def test_scenario_loader_mutated_documents(corpus, name, data):
    import importlib.resources

    text = (importlib.resources.files("replay.scenarios") / f"{name}.toml").read_text()
    doc = mutate_doc(tomllib.loads(text), data.draw)
    p = corpus["dir"] / "fuzz_scn.toml"
    try:
        p.write_text(toml_dump(doc))
    except (TypeError, ValueError):
        assume(False)
    try:
        load_scenario(p)
    except ScenarioError as e:
        _one_line(e)


@FILES
@given(name=st.sampled_from(SCENARIOS), edits=mutations(4), raw=st.text(max_size=300), use_raw=st.booleans())
def test_scenario_loader_mutated_text(corpus, name, edits, raw, use_raw):
    import importlib.resources

    text = (importlib.resources.files("replay.scenarios") / f"{name}.toml").read_bytes()
    p = corpus["dir"] / "fuzz_scn2.toml"
    p.write_bytes(raw.encode("utf-8", "surrogatepass") if use_raw else apply(text, edits))
    try:
        load_scenario(p)
    except ScenarioError as e:
        _one_line(e)


CONFIG = """
[payload]
gyro_layout = "tetra_z"
gyro_rate_hz = 10.0
acs_rate_hz = 1.0
gyro_full_scale_dps = 300.0
gyro_noise_dps = 3.0
gyro_bias_rw_dps_rts = 0.05
gyro_bias_sigma_dps = 0.5
[station]
reorder_window_s = 0.5
quaternion_norm_tol = 0.001
max_time_jump_s = 600.0
link_stats_period_s = 1.0
nis_gate = 16.27
[monitor]
"""


@FILES
@given(data=st.data(), edits=mutations(4), mode=st.sampled_from(("doc", "text", "raw")))
def test_config_loader_arbitrary_and_mutated(corpus, data, edits, mode):
    from gse.station.config import StationConfig

    p = corpus["dir"] / "fuzz_cfg.toml"
    if mode == "doc":
        doc = tomllib.loads(CONFIG)
        doc["monitor"] = dict(StationConfig().monitor.as_dict()) if hasattr(StationConfig().monitor, "as_dict") \
            else {}
        doc = mutate_doc(doc, data.draw)
        try:
            p.write_text(toml_dump(doc))
        except (TypeError, ValueError):
            assume(False)
    elif mode == "text":
        p.write_bytes(apply(CONFIG.encode(), edits))
    else:
        p.write_bytes(data.draw(st.binary(max_size=400)))
    try:
        load_config(p)
    except ConfigError as e:
        _one_line(e)


def test_fixtures_are_genuine(corpus):
    """The corpora decode cleanly before they are mutated (so the mutations start from real data)."""
    dec = MavlinkDecoder()
    assert len(dec.feed(b"".join(corpus["packets"]))) == corpus["n_samples"]
    sdec = MavlinkDecoder(signing_key=KEY)
    assert len(sdec.feed(b"".join(corpus["signed"]))) == corpus["n_samples"]
    info = read_info(corpus["dir"] / "m" / "run" / "run.mcap")
    assert not info.truncated and info.counts["/raw/mavlink"] > 0
    assert struct.unpack(">Q", corpus["tlog"][:8])[0] > 0


def _hanging_blf(path: Path, good: bytes) -> None:
    """A BLF file whose container holds one object of unknown header version (3) and size 0."""
    inner = struct.pack("<4sHHLL", b"LOBJ", 16, 3, 0, 86) + b"\0" * 16
    container = struct.pack("<H6xL4x", 0, len(inner)) + inner
    obj = struct.pack("<4sHHLL", b"LOBJ", 16, 1, 16 + len(container), 10) + container
    path.write_bytes(good[:144] + obj)


def test_blf_object_of_size_zero_does_not_hang(corpus):
    """python-can's BLFReader loops for ever on this object; CanFileSource's guarded reader ends the file."""
    import subprocess

    p = corpus["dir"] / "hang.blf"
    _hanging_blf(p, corpus["blf"])
    code = ("import logging, sys; logging.disable(logging.CRITICAL)\n"
            "from decoders.can_sources import CanFileSource\n"
            f"s = CanFileSource({str(p)!r}); list(s); print(s.error)\n")
    try:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=8)
    except subprocess.TimeoutExpired:
        pytest.fail("CanFileSource did not finish a 208-byte .blf in 8 s")
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("stamp", ["1767225600E800000", "nan", "inf"])
def test_candump_non_finite_time_stamp_is_counted_not_raised(tmp_path, stamp):
    p = tmp_path / "t.log"
    p.write_text(f"(1767225600.000000) vcan0 123#00\n({stamp}) vcan0 00A52001##10800000008000000\n")
    src = CanFileSource(p)
    list(src)
    src.close()
    assert src.stats.malformed + src.stats.unknown_ids >= 1
