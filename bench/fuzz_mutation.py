"""Long mutation fuzzing of every decoder and file reader, seeded with real logs made by the product's writers.

    python3 bench/fuzz_mutation.py --runs 1000000 [--engine atheris|random] [--out bench/fuzz_result.json]

Targets (the first byte of an input picks one, the rest is the input):

0. ``MavlinkDecoder.feed`` of a byte stream split in two at a fuzzed point, then ``flush`` (no key);
1. the same with a signing key (signed corpus);
2. ``TlogSource`` on the bytes as a ``.tlog`` file;
3. ``CanDecoder.feed`` on frames cut from the bytes (id, flags, length, data);
4. / 5. / 6. ``CanFileSource`` on the bytes as a candump ``.log`` / Vector ``.asc`` / ``.blf`` file;
7. ``gse.recording.logread.read_info`` and ``McapRawSource`` (re-decoding the raw channel) on the bytes as an ``.mcap``;
8. ``gse recover`` of the bytes as an ``.mcap`` (the recovered file must then read with mcap's indexed reader).

Allowed outcomes: the documented one-line errors when a file is opened (``SourceError``, ``LogReadError``,
``RecoverError``). Everything else is a crash: it is recorded (type, message, place, the input saved under
``crashes/``) and fuzzing goes on, so the final count is the true count. Byte accounting is checked too
(``bytes_in == bytes_decoded + bytes_skipped + bytes_pending`` after every feed; pending 0 after flush); a
violation counts as a crash. A hang of python-can's BLF reader (a known loop on an object of size 0, see
docs/reliability.md) is detected by a guard on its log warnings, recorded under ``hangs`` and kept apart.

Engines: ``atheris`` (libFuzzer's coverage-guided mutator over instrumented gse code; ``pip install .[fuzz]``) or
``random`` (our own loop: byte flips, random bytes, inserts, deletes, duplications, splices between corpus files,
truncations). The result (inputs, crashes, per-target counts, time) is printed and written as JSON.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import random
import sys
import tempfile
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

KEY = bytes(range(32))
TARGETS = ("mavlink", "mavlink_signed", "tlog", "can_frames", "candump_log", "asc", "blf", "mcap_read",
           "mcap_recover")


def build_corpus(d: Path) -> dict[int, list[bytes]]:
    """Real inputs per target: a short simulated run written by the product's own writers."""
    from decoders.can import CanEncoder
    from decoders.mavlink import MavlinkEncoder
    from gse.recording.recorder import Recorder
    from gse.cli.run import run_station  # noqa: F401 - makes sure the station imports
    from decoders.mavlink_sources import TlogSource
    from replay.recordings import write_can, write_tlog

    from reliability_helpers import samples

    d.mkdir(parents=True, exist_ok=True)
    smp = samples(1.5)
    enc = {}
    stream = b""
    signed = b""
    senc = MavlinkEncoder(1, 191, signing_key=KEY)
    for s in smp:
        e = enc.setdefault(s.system_id, MavlinkEncoder(s.system_id, 191))
        stream += e.encode(s)
        signed += senc.encode(s)
    write_tlog(d / "c.tlog", smp)
    frames = b""
    cenc = CanEncoder(1)
    for s in smp:
        for f in cenc.encode(s):
            frames += f.arbitration_id.to_bytes(4, "little") + bytes([f.is_extended_id | f.is_fd << 1 |
                                                                     f.bitrate_switch << 2, len(f.data)]) + f.data
    small = smp[:40]
    for ext in ("log", "asc", "blf"):
        write_can(d / f"c.{ext}", small)
    mcap = d / "c.mcap"
    if mcap.exists():
        mcap.unlink()
    with Recorder(mcap, transport="mavlink", metadata={"gse.config": {"json": "{}"}},
                  attachments=[("a.txt", "text/plain", b"attachment")], chunk_interval_s=0.3) as rec:
        src = TlogSource(d / "c.tlog")
        for item in src:
            rec.raw(item)
            for s in item.samples:
                rec.sample(s, item.rx_time_ns)
    mb = mcap.read_bytes()
    corpus = {
        0: [stream, stream[:600]],
        1: [signed, signed[:600]],
        2: [(d / "c.tlog").read_bytes()],
        3: [frames, frames[:400]],
        4: [(d / "c.log").read_bytes()],
        5: [(d / "c.asc").read_bytes()],
        6: [(d / "c.blf").read_bytes()],
        7: [mb],
        8: [mb],
    }
    return corpus


class Hang(Exception):
    """A reader stuck in a loop (detected by the BLF guard below)."""


class _BlfLoopGuard(logging.Filter):
    """python-can's BLFReader loops for ever on an object of unknown header version and size 0 (it logs
    "Unknown object header version" and sets ``pos = pos + obj_size``). This filter on its logger counts those
    warnings per input and raises ``Hang`` after 10,000, so the fuzzer records the hang and goes on; it also keeps
    python-can's warnings about broken files out of the output."""

    def __init__(self) -> None:
        super().__init__()
        self.count = 0

    def filter(self, record) -> bool:
        self.count += 1
        if self.count > 10_000:
            raise Hang("python-can BLFReader: no progress (%s)" % record.getMessage())
        return False


class Harness:
    """Runs one input on one target; counts outcomes and records crashes."""

    def __init__(self, work: Path, crash_dir: Path, targets: list[int] | None = None) -> None:
        from decoders.can import CanDecoder, load_database

        self.targets = targets or list(range(len(TARGETS)))

        self.work = work
        self.crash_dir = crash_dir
        self.db = load_database()
        self.CanDecoder = CanDecoder
        self.inputs = 0
        self.per_target = [0] * len(TARGETS)
        self.rejected_at_open = [0] * len(TARGETS)
        self.crashes: list[dict] = []
        self.crash_sigs: set = set()
        self.samples_out = 0
        self.bytes_skipped = 0
        self.hangs: list[dict] = []
        self.guard = _BlfLoopGuard()
        for name in ("can", "can.io.blf", "can.io.asc", "can.io.canutils"):
            logging.getLogger(name).addFilter(self.guard)

    # -- targets ----------------------------------------------------------------------------------------------
    def _check(self, st) -> None:
        if st.bytes_in != st.bytes_decoded + st.bytes_skipped + st.bytes_pending:
            raise AssertionError("byte accounting broken: %r" % (st.as_dict(),))

    def t_mavlink(self, data: bytes, key=None) -> None:
        from decoders.mavlink import MavlinkDecoder

        dec = MavlinkDecoder(signing_key=key)
        cut = data[0] % (len(data)) if data else 0
        out = dec.feed(data[:cut])
        self._check(dec.stats)
        out += dec.feed(data[cut:])
        self._check(dec.stats)
        out += dec.flush()
        self._check(dec.stats)
        if dec.stats.bytes_pending:
            raise AssertionError("pending bytes after flush")
        self.samples_out += len(out)
        self.bytes_skipped += dec.stats.bytes_skipped

    def _file(self, data: bytes, ext: str) -> str:
        p = self.work / f"in.{ext}"
        p.write_bytes(data)
        return str(p)

    def t_tlog(self, data: bytes) -> None:
        from decoders.mavlink_sources import TlogSource

        src = TlogSource(self._file(data, "tlog"))
        n = 0
        for item in src:
            n += len(item.samples)
        src.close()
        self._check(src.stats)
        if 8 * src.records + src.stats.bytes_in != len(data):
            raise AssertionError("tlog accounting: 8*%d + %d != %d" % (src.records, src.stats.bytes_in, len(data)))
        self.samples_out += n

    def t_can_frames(self, data: bytes) -> None:
        from decoders.source import CanFrame

        dec = self.CanDecoder(database=self.db)
        i = 0
        while i + 6 <= len(data):
            arb = int.from_bytes(data[i:i + 4], "little")
            flags, n = data[i + 4], data[i + 5] % 65
            ext = bool(flags & 1)
            arb &= 0x1FFFFFFF if ext else 0x7FF
            frame = CanFrame(arb, data[i + 6:i + 6 + n], ext, bool(flags & 2), bool(flags & 4))
            self.samples_out += len(dec.feed(frame))
            i += 6 + n
        dec.flush()
        st = dec.stats
        if st.bytes_in != st.bytes_decoded + st.bytes_skipped:
            raise AssertionError("CAN byte accounting broken")

    def t_canfile(self, data: bytes, ext: str) -> None:
        from decoders.can_sources import CanFileSource
        from decoders.source import SourceError

        try:
            src = CanFileSource(self._file(data, ext))
        except SourceError:
            self.rejected_at_open[TARGETS.index({"log": "candump_log", "asc": "asc", "blf": "blf"}[ext])] += 1
            return
        for item in src:
            self.samples_out += len(item.samples)
        src.close()

    def t_mcap_read(self, data: bytes) -> None:
        from decoders.source import SourceError
        from gse.recording.logread import LogReadError, read_info
        from gse.recording.mcap_source import McapRawSource

        path = self._file(data, "mcap")
        try:
            read_info(path)
        except LogReadError:
            self.rejected_at_open[7] += 1
            return
        try:
            src = McapRawSource(path)
        except SourceError:
            self.rejected_at_open[7] += 1
            return
        for item in src:
            self.samples_out += len(item.samples)
        src.close()

    def t_mcap_recover(self, data: bytes) -> None:
        from mcap.reader import make_reader

        from gse.recording.recover import RecoverError, recover

        path = self._file(data, "mcap")
        out = self.work / "fixed.mcap"
        try:
            res = recover(path, out, force=True)
        except RecoverError:
            self.rejected_at_open[8] += 1
            return
        with open(out, "rb") as f:
            n = sum(1 for _ in make_reader(f).iter_messages())
        if n != res.messages:
            raise AssertionError("recovered file holds %d messages, recover said %d" % (n, res.messages))

    # -- dispatch ---------------------------------------------------------------------------------------------
    def one(self, buf: bytes) -> None:
        if not buf:
            return
        t = self.targets[buf[0] % len(self.targets)]
        data = bytes(buf[1:])
        self.inputs += 1
        self.per_target[t] += 1
        self.guard.count = 0
        try:
            if t == 0:
                self.t_mavlink(data)
            elif t == 1:
                self.t_mavlink(data, KEY)
            elif t == 2:
                self.t_tlog(data)
            elif t == 3:
                self.t_can_frames(data)
            elif t in (4, 5, 6):
                self.t_canfile(data, ("log", "asc", "blf")[t - 4])
            elif t == 7:
                self.t_mcap_read(data)
            else:
                self.t_mcap_recover(data)
        except Hang as e:  # a third-party reader that stopped making progress: recorded apart from crashes
            name = hashlib.sha1(buf).hexdigest()[:16]
            self.crash_dir.mkdir(parents=True, exist_ok=True)
            (self.crash_dir / ("hang-" + name)).write_bytes(buf)
            self.hangs.append({"target": TARGETS[t], "message": str(e)[:200], "input": "hang-" + name})
        except Exception as e:  # noqa: BLE001 - a crash: record it and go on
            tb = traceback.extract_tb(e.__traceback__)[-1]
            sig = (TARGETS[t], type(e).__name__, tb.filename, tb.lineno)
            if sig not in self.crash_sigs:
                self.crash_sigs.add(sig)
                name = hashlib.sha1(buf).hexdigest()[:16]
                self.crash_dir.mkdir(parents=True, exist_ok=True)
                (self.crash_dir / name).write_bytes(buf)
                self.crashes.append({"target": TARGETS[t], "type": type(e).__name__, "message": str(e)[:300],
                                     "where": f"{tb.filename}:{tb.lineno}", "input": name, "count": 0})
            for c in self.crashes:
                if (c["target"], c["type"], c["where"]) == (sig[0], sig[1], f"{sig[2]}:{sig[3]}"):
                    c["count"] += 1


def mutate(rng: random.Random, data: bytes, corpus: list[bytes]) -> bytes:
    """One random mutation pass (1–8 edits) of ``data``."""
    b = bytearray(data)
    for _ in range(rng.randint(1, 8)):
        op = rng.randrange(8)
        n = len(b)
        if op == 0 and n:  # flip bits
            i = rng.randrange(n)
            b[i] ^= 1 << rng.randrange(8)
        elif op == 1 and n:  # random byte
            b[rng.randrange(n)] = rng.randrange(256)
        elif op == 2:  # insert random bytes
            i = rng.randrange(n + 1)
            b[i:i] = os.urandom(rng.randint(1, 16))
        elif op == 3 and n:  # delete a run
            i = rng.randrange(n)
            del b[i:i + rng.randint(1, 32)]
        elif op == 4 and n:  # duplicate a run
            i = rng.randrange(n)
            b[i:i] = b[i:i + rng.randint(1, 64)]
        elif op == 5 and corpus:  # splice another corpus file
            o = rng.choice(corpus)
            if o:
                i, j = rng.randrange(n + 1), rng.randrange(len(o))
                b[i:] = o[j:j + rng.randint(1, 512)] + b[i:]
        elif op == 6 and n:  # truncate
            del b[rng.randrange(n):]
        elif op == 7 and n:  # interesting values
            i = rng.randrange(n)
            b[i] = rng.choice((0x00, 0xFF, 0xFD, 0xFE, 0x7F, 0x80, 0x01))
    return bytes(b)


def run_random(h: Harness, corpus: dict[int, list[bytes]], runs: int, seed: int, report) -> None:
    rng = random.Random(seed)
    flat = [x for v in corpus.values() for x in v]
    for k in range(runs):
        t = rng.choice(h.targets)
        src = rng.choice(corpus[t])
        r = rng.random()
        if r < 0.02:
            data = os.urandom(rng.randint(0, 2048))  # pure garbage
        elif r < 0.05:
            data = src  # the genuine input
        else:
            data = mutate(rng, src, flat)
        h.one(bytes([h.targets.index(t)]) + data)
        if (k + 1) % 20000 == 0:
            report(False)


def run_atheris(h: Harness, corpus: dict[int, list[bytes]], runs: int, seed: int, report, seed_dir: Path) -> None:
    import atheris

    seed_dir.mkdir(parents=True, exist_ok=True)
    rng = random.Random(seed)
    flat = [x for v in corpus.values() for x in v]
    for sel, t in enumerate(h.targets):  # seeds: the real inputs and a few mutations of each
        for i, data in enumerate(corpus[t]):
            (seed_dir / f"{t}-{i}").write_bytes(bytes([sel]) + data)
            for j in range(4):
                (seed_dir / f"{t}-{i}-m{j}").write_bytes(bytes([sel]) + mutate(rng, data, flat))

    def test_one(buf: bytes) -> None:
        h.one(buf)
        if h.inputs % 20000 == 0:
            report(False)
        if h.inputs >= runs:
            report(True)
            os._exit(0)

    argv = [sys.argv[0], f"-seed={seed}", "-max_len=70000", "-rss_limit_mb=4096", "-timeout=30",
            "-print_final_stats=1", str(seed_dir)]
    atheris.Setup(argv, test_one)
    atheris.Fuzz()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=1_000_000)
    ap.add_argument("--engine", choices=("atheris", "random"), default=None,
                    help="default: atheris if installed, else random")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--targets", default=",".join(TARGETS),
                    help="comma-separated subset of: " + ", ".join(TARGETS) + " (default: all)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "fuzz_result.json"))
    ap.add_argument("--work", default=None, help="scratch directory (default: a temp dir, in /dev/shm if there)")
    args = ap.parse_args()
    engine = args.engine
    if engine is None:
        try:
            import atheris  # noqa: F401

            engine = "atheris"
        except ImportError:
            engine = "random"
    base = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="gse-fuzz-",
                                                                  dir="/dev/shm" if os.path.isdir("/dev/shm") else None))
    corpus = build_corpus(base / "corpus")
    if engine == "atheris":
        import atheris

        with atheris.instrument_imports(include=["decoders", "gse", "mcap"]):
            import decoders.mavlink, decoders.mavlink_sources, decoders.can, decoders.can_sources  # noqa: E401,F401
            import gse.recording.logread, gse.recording.mcap_source, gse.recording.recover  # noqa: E401,F401
    try:
        targets = [TARGETS.index(t.strip()) for t in args.targets.split(",") if t.strip()]
    except ValueError:
        ap.error("unknown target in --targets; choose from " + ", ".join(TARGETS))
    h = Harness(base / "work", base / "crashes", targets)
    (base / "work").mkdir(parents=True, exist_ok=True)
    t0 = time.time()

    def report(final: bool) -> None:
        res = {
            "engine": engine,
            "targets": [TARGETS[t] for t in h.targets],
            "inputs": h.inputs,
            "crashes": sum(c["count"] for c in h.crashes),
            "distinct_crashes": h.crashes,
            "hangs": len(h.hangs),
            "hang_inputs": h.hangs[:20],
            "per_target": dict(zip(TARGETS, h.per_target)),
            "rejected_at_open": dict(zip(TARGETS, h.rejected_at_open)),
            "samples_decoded": h.samples_out,
            "seconds": round(time.time() - t0, 1),
            "inputs_per_s": round(h.inputs / max(time.time() - t0, 1e-9)),
            "final": final,
            "seed": args.seed,
            "work_dir": str(base),
        }
        Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
        if final:
            print(json.dumps(res, indent=2))
        else:
            print(f"{h.inputs} inputs, {res['crashes']} crashes, {res['seconds']} s", file=sys.stderr, flush=True)

    if engine == "atheris":
        run_atheris(h, corpus, args.runs, args.seed, report, base / "seeds")
    else:
        run_random(h, corpus, args.runs, args.seed, report)
        report(True)
    return 1 if h.crashes else 0


if __name__ == "__main__":
    sys.exit(main())
