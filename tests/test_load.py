"""Load: the station on UDP loopback fed by a raw sender of pre-encoded telemetry (a separate process).

- The station's capacity is measured first (packets/s the whole station — decode, record, reference, monitor —
  sustains on this machine, from a .tlog of the same stream).
- Below capacity (0.4 ×) nothing is lost: packets sent == frames decoded == raw units recorded, no sequence gap.
  Default 5 s; with ``GSE_SOAK=1`` the same test runs 60 s (``GSE_SOAK_S`` sets another duration).
- Above capacity (the sender as fast as it can) packets are lost in the kernel's socket buffer; every loss is
  counted: the MAVLink sequence gaps (``lost_packets``, 8-bit, so exact up to 255 in a row) and, exactly, the
  gyro counter gaps of the reference (32-bit).
- Many payloads: three simulated payloads with different system ids (one of them faulty) interleaved on one link,
  each decoded and monitored apart (``payloads`` has one entry per system id with its own verdict).

The figures each test measures are written down for ``bench/reliability_figures.py`` (``tests/figures.py``),
which prints them; docs/reliability.md quotes them.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.serial  # measures the station's capacity: alone on the machine (tests/conftest.py)

from decoders.links import open_source
from decoders.mavlink import MavlinkEncoder
from decoders.samples import AcsAttitude, GyroSample, OnboardEstimate, PayloadStatus
from gse.station.config import StationConfig
from gse.cli.run import StopFlag, run_station
from replay.payload import simulate
from replay.recordings import PAYLOAD_COMPONENT, write_tlog

sys.path.insert(0, str(Path(__file__).parent))
from figures import record  # noqa: E402
from reliability_helpers import short_scenario  # noqa: E402

SENDER = Path(__file__).parent / "load_sender.py"
SOAK_S = float(os.environ.get("GSE_SOAK_S", "60")) if os.environ.get("GSE_SOAK") == "1" else 5.0
#: seconds of sending at 3 × capacity (the socket buffer overflows within milliseconds of the start)
OVERLOAD_S = 1.0
_BLOCK_CACHE: dict = {}


def _block(name: str, duration_s: float, system_id: int, seed: int) -> list:
    key = (name, duration_s, system_id, seed)
    if key not in _BLOCK_CACHE:
        _BLOCK_CACHE[key] = list(simulate(short_scenario(name, duration_s), seed=seed, system_id=system_id))
    return _BLOCK_CACHE[key]


def stream(n_samples: int, system_id: int = 1, name: str = "static", block_s: float = 300.0) -> list:
    """``n_samples`` telemetry samples: a simulated block repeated with time and counters running on."""
    block = _block(name, block_s, system_id, system_id)
    n_gyro = sum(1 for s in block if isinstance(s, GyroSample))
    n_acs = sum(1 for s in block if isinstance(s, AcsAttitude))
    span_us = int(block_s * 1e6) + 100_000
    out = []
    k = 0
    while len(out) < n_samples:
        dt = k * span_us
        for s in block:
            if isinstance(s, GyroSample):
                s = dataclasses.replace(s, time_us=s.time_us + dt, counter=(s.counter + k * n_gyro) & 0xFFFFFFFF)
            elif isinstance(s, AcsAttitude):
                s = dataclasses.replace(s, time_us=s.time_us + dt, acs_time_us=s.acs_time_us + dt,
                                        counter=(s.counter + k * n_acs) & 0xFFFF)
            elif isinstance(s, PayloadStatus):
                s = dataclasses.replace(s, time_us=s.time_us + dt, gyro_count=s.gyro_count + k * n_gyro)
            elif isinstance(s, OnboardEstimate):
                s = dataclasses.replace(s, time_us=s.time_us + dt)
            out.append(s)
            if len(out) == n_samples:
                break
        k += 1
    return out


def encode(samples) -> list[bytes]:
    encs: dict[int, MavlinkEncoder] = {}
    out = []
    for s in samples:
        e = encs.get(s.system_id)
        if e is None:
            e = encs[s.system_id] = MavlinkEncoder(s.system_id, PAYLOAD_COMPONENT)
        out.append(e.encode(s))
    return out


_PACKETS: list[bytes] = []


def packets(n: int) -> list[bytes]:
    """``encode(stream(n))``, built once for the largest ``n`` the tests ask for and shared (the first ``n`` of a
    longer stream are the shorter one: the encoders' sequence numbers run on the same way)."""
    if len(_PACKETS) < n:
        _PACKETS[:] = encode(stream(n))
    return _PACKETS[:n]


def write_packets(path: Path, packets: list[bytes]) -> None:
    path.write_bytes(b"".join(len(p).to_bytes(2, "little") + p for p in packets))


def run_live(tmp_path: Path, packets: list[bytes], rate: float, *, tail: int = 0, head: int = 0, name="run"):
    """The station on udpin:127.0.0.1:<ephemeral>, the sender in a subprocess; returns (summary, sender report)."""
    pk = tmp_path / f"{name}.bin"
    write_packets(pk, packets)
    cfg = StationConfig()
    src = open_source("udpin:127.0.0.1:0", limits=cfg.limits())
    host, port = src.address
    stop = StopFlag()
    state = {"proc": None, "last": time.monotonic()}

    def watch(station, item):
        now = time.monotonic()
        if state["proc"] is None:  # the station is reading: start the sender
            state["proc"] = subprocess.Popen([sys.executable, str(SENDER), str(pk), host, str(port), str(rate),
                                              str(tail), str(head)], stdout=subprocess.PIPE, text=True)
            state["last"] = now
        if item is not None:
            state["last"] = now
        elif state["proc"].poll() is not None and now - state["last"] > 0.3:
            # the sender has exited, so each of its datagrams is queued on the socket or was dropped (loopback
            # delivers at send): nothing more can come once the queue reads empty
            stop.set(interrupted=False)

    res = run_station(src, tmp_path / name, cfg, source_desc="udp load", stop=stop, on_item=watch,
                      duration_s=SOAK_S * 4 + 120, write_report=False)
    out, _ = state["proc"].communicate(timeout=60)
    return res.summary, json.loads(out)


def _capacity(d: Path, block: bool) -> float:
    """Packets/s the whole station sustains here (best of two passes over a 8,000-packet .tlog), as a live link
    runs it (one-second chunks); ``block``: through the block station (as UDP goes), else item by item."""
    smp = stream(8000)
    write_tlog(d / "cap.tlog", smp)
    cfg = StationConfig()
    best = 0.0
    for i in range(2):
        t = time.perf_counter()
        src = open_source(str(d / "cap.tlog"), limits=cfg.limits())
        src.is_file = False  # run as a live link
        r = run_station(src, d / f"o{i}", cfg, write_report=False, chunk_interval_s=1.0, block=block)
        best = max(best, r.summary["raw_units"] / (time.perf_counter() - t))
    return best


@pytest.fixture(scope="module")
def capacity(tmp_path_factory):
    """The station's capacity on a clean stream: the block path, as a UDP link runs it."""
    best = _capacity(tmp_path_factory.mktemp("cap"), True)
    record("load", "capacity_pkt_s", round(best))
    packets(int(3 * best * OVERLOAD_S))  # the longest stream the tests send, built once
    return best


@pytest.fixture(scope="module")
def capacity_per_item(tmp_path_factory):
    """The per-item station's capacity: what a stream the block kernel hands over often (a noisy link) runs at."""
    best = _capacity(tmp_path_factory.mktemp("cap_item"), False)
    record("load", "capacity_per_item_pkt_s", round(best))
    return best


def test_below_capacity_nothing_is_lost(tmp_path, capacity):
    rate = 0.4 * capacity
    n = int(rate * SOAK_S)
    s, snd = run_live(tmp_path, packets(n), rate)
    link = s["link"]
    assert snd["sent"] == n
    assert link["frames_in"] == n and s["raw_units"] == n and s["recorded"]["/raw/mavlink"] == n
    assert link["lost_packets"] == 0 and link["crc_failures"] == 0 and link["bytes_skipped"] == 0
    assert sum(s["counts"].values()) == n and not link["rejected"] and link["dropped"] == 0
    assert s["ordering"] == {"late": 0, "duplicate": 0, "bad_receive_times": 0}
    record("load", "below", {"target_rate": round(rate), "achieved_rate": round(snd["rate"]),
                             "seconds": round(snd["seconds"], 1), "sent": n, "recorded": s["raw_units"],
                             "lost_packets": link["lost_packets"]})


@pytest.mark.parametrize("factor", [3.0, 0.0], ids=["3x_capacity", "sender_max"])
def test_above_capacity_every_drop_is_counted(tmp_path, capacity, factor):
    n = int(3 * capacity * OVERLOAD_S) if factor else 100_000  # sustained overload, or one burst at full speed
    sent = packets(n)
    s, snd = run_live(tmp_path, sent, factor * capacity, tail=40, head=40)  # factor 0: as fast as it goes
    link = s["link"]
    got = link["frames_in"]
    lost_seq = link["lost_packets"]
    assert snd["sent"] == n
    assert got < n and lost_seq > 0, "the station kept up: no overload reached"
    # MAVLink sequence numbers are 8-bit: a run of 256+ losses is counted modulo 256, never more
    assert (n - got - lost_seq) % 256 == 0 and got + lost_seq <= n
    # the gyro counter (32-bit) counts every lost gyro sample exactly
    gyro_sent = sum(1 for p in sent if p[7] | p[8] << 8 | p[9] << 16 == GYRO_ID)
    gaps = s["payloads"]["1"]["reference"]["gaps"].get("gyro", 0)
    assert s["counts"]["gyro"] + gaps == gyro_sent
    assert s["raw_units"] == got == s["recorded"]["/raw/mavlink"]  # what arrived was recorded, all of it
    record("load", "above", {"offered_rate": round(snd["rate"]), "sent": n, "received": got,
                             "lost_by_sequence": lost_seq, "unaccounted_by_sequence": n - got - lost_seq,
                             "gyro_sent": gyro_sent, "gyro_received": s["counts"]["gyro"], "gyro_gaps": gaps,
                             "seconds": round(snd["seconds"], 2)})


def test_garbage_mixed_with_frames_at_rate_every_intact_frame_decoded(tmp_path, capacity_per_item):
    """A noisy link at 0.4 × the per-item capacity: half the frames have 1–40 random bytes before them, and one
    datagram in five is garbage alone. The station keeps running, decodes every intact frame and skips exactly the
    garbage. (A false marker in the garbage can hold the frames behind it until a later datagram completes its
    decision, several in one raw unit: the block kernel hands those units to the per-item station, so this link
    runs partly item by item.)"""
    capacity = capacity_per_item
    import random

    rng = random.Random(5)
    frames = packets(int(0.4 * capacity * 3))
    datagrams, garbage_bytes = [], 0
    for f in frames:
        if rng.random() < 0.2:
            g = bytes(rng.randrange(256) for _ in range(rng.randint(1, 60)))
            datagrams.append(g)
            garbage_bytes += len(g)
        if rng.random() < 0.5:
            g = bytes(rng.randrange(256) for _ in range(rng.randint(1, 40)))
            datagrams.append(g + f)
            garbage_bytes += len(g)
        else:
            datagrams.append(f)
    s, snd = run_live(tmp_path, datagrams, 0.4 * capacity)
    link = s["link"]
    assert snd["sent"] == len(datagrams) == s["raw_units"]
    assert link["frames_in"] == len(frames) and sum(s["counts"].values()) == len(frames)
    assert link["bytes_skipped"] == garbage_bytes and link["lost_packets"] == 0
    assert link["bytes_in"] == garbage_bytes + sum(len(f) for f in frames)
    record("load", "garbage", {"datagrams": len(datagrams), "frames": len(frames), "decoded": link["frames_in"],
                               "garbage_bytes": garbage_bytes, "skipped": link["bytes_skipped"],
                               "crc_failures": link["crc_failures"], "unknown_ids": link["unknown_ids"]})


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SO_RXQ_OVFL is Linux only")
def test_kernel_drop_counter_would_count_every_overflow(tmp_path):
    """Evidence for the fix proposed in docs/reliability.md (open problem 2): with ``SO_RXQ_OVFL`` the kernel
    reports, on each ``recvmsg``, how many datagrams it dropped on the socket — exactly, whatever the run length."""
    import socket
    import struct

    SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
    rx.bind(("127.0.0.1", 0))
    pk = tmp_path / "p.bin"
    write_packets(pk, packets(20_000))
    host, port = rx.getsockname()
    proc = subprocess.Popen([sys.executable, str(SENDER), str(pk), host, str(port), "0", "40"],
                            stdout=subprocess.PIPE, text=True)
    got, dropped = 0, 0
    rx.settimeout(0.3)
    time.sleep(0.3)  # let the burst overflow the socket buffer before reading
    while True:
        try:
            data, anc, _flags, _addr = rx.recvmsg(65536, socket.CMSG_SPACE(4))
        except socket.timeout:
            if proc.poll() is None:
                continue
            break  # the sender has exited and the socket is empty: loopback delivered (or dropped) at send
        got += 1
        for level, kind, value in anc:
            if level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL:
                dropped = struct.unpack("I", value[:4])[0]
    out, _ = proc.communicate(timeout=30)
    rx.close()
    sent = json.loads(out)["sent"]
    assert dropped > 0 and got + dropped == sent
    record("load", "so_rxq_ovfl", {"sent": sent, "received": got, "kernel_dropped": dropped})


GYRO_ID = None


def setup_module(module):
    from decoders import mavlink_dialect as dialect

    module.GYRO_ID = dialect.MAVLINK_MSG_ID_GSE_GYRO_RAW  # the 24-bit id in bytes 7-9 of a MAVLink 2 frame


def test_many_payloads_on_one_link(tmp_path, capacity):
    """Three payloads at once (system ids 1, 2, 3): a healthy static one, a stuck gyro, a healthy spin."""
    a = [s for s in _block("static", 70.0, 1, 1)]
    b = [s for s in _block("gyro_stuck", 70.0, 2, 2)]
    c = [s for s in _block("spin_40rpm", 70.0, 3, 3)]
    merged = sorted(a + b + c, key=lambda s: (s.time_us, s.system_id))
    packets = encode(merged)
    s, snd = run_live(tmp_path, packets, min(0.4 * capacity, 3000))
    assert s["link"]["frames_in"] == len(packets) and s["link"]["lost_packets"] == 0
    p = s["payloads"]
    assert set(p) == {"1", "2", "3"}
    assert p["1"]["verdict"] == "pass" and p["3"]["verdict"] == "pass"
    assert p["2"]["verdict"] == "fail"
    assert {f["name"] for f in p["2"]["flags"]} >= {"GYRO_FAULT"}
    assert not p["1"]["flags"] and not p["3"]["flags"]
    assert all(f["system_id"] == 2 for f in s["flags"])
    assert s["verdict"] == "fail"
    for sid, src in (("1", a), ("2", b), ("3", c)):
        assert p[sid]["reference"]["gyro_used"] == sum(1 for x in src if isinstance(x, GyroSample))
    assert set(s["link"]["lost_by_stream"]) <= {"1/191", "2/191", "3/191"}
    record("load", "many_payloads", {"payloads": 3, "packets": len(packets), "rate": round(snd["rate"]),
                                     "verdicts": {k: v["verdict"] for k, v in p.items()}})

