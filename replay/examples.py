"""``gse example --out DIR [--force] [--seed S]``: a small set of realistic recordings to try the station on.

Everything is simulated by the replay package's own parts (the scenario files written alongside, the simulated
payload of ``replay/payload.py``, the link conditions of ``replay/link.py``, the MAVLink and CAN encoders) and is
deterministic for a seed. What ``write_examples`` writes (docs/user-guide.md, "``gse example`` — data to try"):

- ``pass.toml``, ``bench.toml`` — the two scenarios the recordings were simulated from (``gse replay FILE`` runs
  them again over a real link);
- ``pass.tlog`` — a 3-minute MAVLink 2 pass of a payload spinning at 40 rpm whose gyro 2 takes a +60 °/s bias step
  at 120 s, over a noisy byte link (about 0.2 % of the packets with a flipped bit, 1 % with random bytes in front,
  as replay/link.py does on a byte link), a HEARTBEAT every second: ``gse analyze`` fails it (GYRO_FAULT, exit 1);
- ``bench.log``, ``bench.asc``, ``bench.blf`` — one minute of a healthy payload on the bench (static), as CAN FD
  frames in the three CAN file formats (the same frames and times in each, two bus error frames among them):
  ``gse analyze`` passes each (exit 0);
- ``bench.mcap`` — what ``gse analyze bench.log`` records (the station's run.mcap, 10 s chunks): open it in
  Foxglove, analyse it again, or replay it (``gse replay bench.mcap``: reproduced, exit 0);
- ``broken.mcap`` — ``bench.mcap`` cut short at two thirds of its bytes, as a station killed mid-run leaves it
  (no index, no footer, no recorded result): ``gse recover`` rebuilds it;
- ``station.toml`` — a station configuration (``--config``) for the bench: the payload as ``bench.toml`` has it,
  LINK_DEGRADED in ``fail_on``;
- ``README.txt`` — what each file is and the command to analyse it.

Ground receive times are the payload time plus a fixed epoch per recording (the pass on 2026-12-01, the bench on
2026-11-20), so every file's bytes depend on the seed only, with two exceptions: ``bench.asc``'s header dates
are local time (as the ASC format has them), and the two MCAPs' ``gse.recorder`` metadata holds the wall clock of
the station run that wrote them (``start_time_ns``); their messages depend on the seed only.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from decoders.can import CanEncoder
from decoders.can_sources import write_can_file
from decoders.mavlink import MavlinkEncoder
from decoders.mavlink_sources import TlogWriter
from decoders.source import CanFrame

from .link import LinkConditions
from .payload import simulate
from .recordings import PAYLOAD_COMPONENT
from .scenario import load_scenario
from .scenario_sections import link_settings

#: Ground receive time of payload time 0 (µs since the Unix epoch): 2026-12-01T10:42:00Z for the pass,
#: 2026-11-20T14:00:00Z for the bench.
PASS_EPOCH_US = 1_796_121_720_000_000
BENCH_EPOCH_US = 1_795_183_200_000_000
#: ``broken.mcap`` keeps this fraction of ``bench.mcap``'s bytes.
BROKEN_FRACTION = 2 / 3
#: Payload times (s) of the bench's bus error frames.
BENCH_ERROR_FRAMES_S = (17.35, 41.05)
#: MCAP chunk span of bench.mcap (s of log time): several chunks, so the cut log keeps most of them.
BENCH_CHUNK_INTERVAL_S = 10.0

_SENSORS = """
[gyro]
layout = "tetra_z"                        # h1 = z, h2..h4 at −1/3 elevation, 120° apart
rate_hz = 10.0
full_scale_dps = 300.0                    # ±300 °/s
noise_dps = 3.0                           # 1 % of full scale, 1σ per sample per sensor
bias_sigma_dps = 0.5                      # turn-on bias 1σ per sensor
bias_rw_dps_rts = 0.05                    # rate random walk σ_u per sensor (°/s/√s)
scale_factor_sigma_ppm = 0.0
misalignment_sigma_deg = 0.0
resolution_dps = 0.0091552734375          # 300/32768 °/s per LSB (16-bit signed over ±300 °/s)
{faults}
[acs]
rate_hz = 1.0
sun_ref = [1.0, 0.0, 0.0]                 # inertial, unit
mag_ref = [0.0, 1.0, 0.0]                 # inertial, unit; orthogonal to sun_ref, so R = σ² I
sun_sigma_deg = 1.1459155902616465        # 0.02 rad per transverse axis
mag_sigma_deg = 1.1459155902616465        # 0.02 rad per transverse axis
outages_s = []                            # no ACS outages

[filter]
initial_attitude_sigma_deg = 5.0
initial_bias_sigma_dps = "auto"           # sqrt(diag((WᵀW)⁻¹)) × bias_sigma = 0.866 × 0.5 = 0.433 °/s per body axis
nis_gate = 16.27                          # χ²(3), 99.9 %

[onboard]
steady_gain = false                       # propagated-P filter
stuck_after = 10                          # the payload's own stuck-gyro detector: identical readings before exclusion
# no onboard faults
"""

PASS_TOML = """# gse example: the scenario pass.tlog was simulated from (gse example --seed {seed}). Sensors as in the seed paper
# (scenarios/static.toml): noises at 1 % of full scale, gyros 10 Hz, TRIAD ACS 1 Hz.
# A 3-minute pass of a payload spinning at 40 rpm; at 120 s gyro 2 takes a +60 °/s bias step (20σ of its noise).
# The downlink is a noisy byte link: 0.2 % of the packets get one bit flipped (the MAVLink CRC rejects them), 1 %
# get 1–32 random bytes in front (the decoder resynchronises and counts them).
#
# Expected: GYRO_FAULT 0.5 s after the step (the parity residual moves by 30 °/s = 10σ); verdict fail. The line
# noise stays mostly under LINK_DEGRADED's 2 % of bad frames per 10 s (informational; a burst of flips may raise
# it, so it is not declared absent). REFERENCE_INCONSISTENT is likely after the step (informational: the reference
# integrates the faulty gyro too).
[scenario]
name = "example_pass"
description = "gse example: 3-minute pass, 40 rpm spin, gyro 2 bias step of +60 deg/s at 120 s, noisy byte link"
duration_s = 180.0
seed = {seed}

[motion]
kind = "spin"
initial_attitude = [0.0, 0.0, 0.0, 1.0]   # scalar-last, inertial → body
spin_axis = [0.0, 0.0, 1.0]               # body z
spin_rate_rpm = 40.0                      # 240 °/s, within the ±300 °/s full scale
""" + _SENSORS.format(faults="""
[[gyro.faults]]
kind = "bias_step"
gyro = 2
start_s = 120.0
duration_s = inf                          # to the end
magnitude_dps = 60.0                      # 20σ of the 3 °/s per-sample noise; parity moves by 30 °/s = 10σ
""") + """
[link]
loss = 0.0                                # mean fraction of downlink packets lost
burst_length = 1.0                        # mean loss-burst length, packets (Gilbert–Elliott); 1 = independent
delay_s = 0.0
jitter_s = 0.0
corruption = 0.002                        # probability of one flipped bit per packet (lost on CAN)
garbage = 0.01                            # probability of 1–32 random bytes before a packet (byte links)

[monitor]                                 # the monitor defaults (docs/monitor.md)

[expect]
verdict = "fail"
flags = ["GYRO_FAULT"]
absent = ["STALE_DATA"]
latency_s = 2.0
"""

BENCH_TOML = """# gse example: the scenario bench.log, bench.asc and bench.blf were simulated from (gse example --seed {seed}).
# Sensors as in the seed paper (scenarios/static.toml): noises at 1 % of full scale, gyros 10 Hz, TRIAD ACS 1 Hz.
# One minute of a healthy payload on the bench (static body) on a CAN FD bus.
#
# Expected: pass with no flag.
[scenario]
name = "example_bench"
description = "gse example: one minute of a healthy payload on the bench (static body), CAN FD"
duration_s = 60.0
seed = {seed}

[motion]
kind = "static"
initial_attitude = [0.0, 0.0, 0.0, 1.0]   # scalar-last, inertial → body
spin_axis = [0.0, 0.0, 1.0]               # unused for a static body
spin_rate_rpm = 0.0                       # unused for a static body
""" + _SENSORS.format(faults="# no gyro faults\n") + """
[link]                                    # a clean bus (the recording adds two bus error frames)

[monitor]                                 # the monitor defaults (docs/monitor.md)

[expect]
verdict = "pass"
flags = []
absent = ["ATTITUDE_DIVERGENCE", "BIAS_DIVERGENCE", "COVARIANCE_MISMATCH", "GYRO_FAULT", "LINK_DEGRADED", "STALE_DATA"]
"""

STATION_TOML = """# gse example: a station configuration (gse analyze/live/replay --config FILE) for the bench files. Every key
# is optional (docs/user-guide.md, "Configuration"); unknown keys are refused. Here: the payload as bench.toml
# describes it (the defaults), and on the bench a degraded link fails the run too.
[payload]
gyro_layout = "tetra_z"
gyro_rate_hz = 10.0
acs_rate_hz = 1.0
gyro_full_scale_dps = 300.0
gyro_noise_dps = 3.0
gyro_bias_rw_dps_rts = 0.05
gyro_bias_sigma_dps = 0.5

[station]
link_silence_s = 3.0

[monitor]
fail_on = ["ATTITUDE_DIVERGENCE", "BIAS_DIVERGENCE", "COVARIANCE_MISMATCH", "GYRO_FAULT", "LINK_DEGRADED"]
"""

README = """gse example: data to try (written by `gse example --out {out} --seed {seed}`; deterministic for a seed)

Analyse any recording with `gse analyze FILE --out DIR` (run.mcap, summary.json and report.html in DIR; exit 0
pass, 1 fail, 2 bad usage, 3 inconclusive). From the directory `gse example` was run in:

  pass.tlog     MAVLink 2 .tlog of a 3-minute pass ({pass_records} records, {pass_kib} KiB): payload spinning at 40 rpm,
                gyro 2 takes a +60 deg/s bias step at 120 s; noisy byte link ({corrupted} packets with a flipped bit,
                {garbage_runs} runs of random bytes, {garbage_bytes} bytes in all), a HEARTBEAT every second.
                  gse analyze {out}/pass.tlog --out out/pass          # exit 1: GYRO_FAULT
  bench.log     one minute of a healthy payload on the bench (static), CAN FD frames, candump -L format
  bench.asc     the same frames, Vector ASC
  bench.blf     the same frames, Vector BLF ({bench_frames} frames each, two of them bus error frames)
                  gse analyze {out}/bench.blf --out out/bench         # exit 0: pass
  station.toml  a station configuration for the bench (--config): LINK_DEGRADED fails the run too
                  gse analyze {out}/bench.asc --out out/bench_asc --config {out}/station.toml   # exit 0
  bench.mcap    the station's run.mcap of `gse analyze bench.log` (10 s chunks; open it in Foxglove)
                  gse analyze {out}/bench.mcap --out out/again        # exit 0: the raw frames decoded again
                  gse replay {out}/bench.mcap --out out/check         # exit 0: the log is reproduced
  broken.mcap   bench.mcap cut at two thirds of its bytes, as a station killed mid-run leaves it
                  gse recover {out}/broken.mcap --out fixed.mcap      # exit 0: the complete chunks kept
                  gse replay fixed.mcap --out out/fixed               # exit 3: no recorded result to check against
  pass.toml     the scenario pass.tlog was simulated from
  bench.toml    the scenario the bench files were simulated from
                  gse replay {out}/bench.toml --link can --out out/bench_replay   # exit 0: expectation matched

More: docs/user-guide.md, section "gse example - data to try".
"""


@dataclass
class ExampleSet:
    """What ``write_examples`` wrote: ``files`` (name → path, in the order written) and what the recordings hold."""

    out_dir: Path
    seed: int
    files: dict = field(default_factory=dict)
    pass_records: int = 0  # .tlog records
    link: dict = field(default_factory=dict)  # the pass's link conditions: sent, lost, corrupted, garbage_bytes
    garbage_runs: int = 0  # packets with random bytes in front
    bench_frames: int = 0  # frames in each CAN file (error frames included)
    bench_error_frames: int = 0

    @property
    def total_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.files.values())


def _write_pass(path: Path, scn, seed: int) -> tuple[int, dict, int]:
    """``pass.tlog``: the scenario's telemetry and a 1 Hz HEARTBEAT, each packet through the scenario's link
    conditions (a byte link, seeded as a replay seeds them: ``[seed, 3]``), written at its delivery time."""
    enc = MavlinkEncoder(1, PAYLOAD_COMPONENT)
    link = LinkConditions(link_settings(scn), np.random.default_rng([seed, 3]), byte_link=True)
    next_hb_us = 0
    garbage_runs = [0]
    with TlogWriter(path) as w:
        def deliver(t_us: int, packets) -> None:
            for pkt in packets:
                w.write(pkt, PASS_EPOCH_US + t_us)

        for s in simulate(scn, seed):
            t = s.time_us
            while next_hb_us <= t:
                link.push(enc.heartbeat(), next_hb_us)
                next_hb_us += 1_000_000
            before = link.garbage_bytes
            link.push(enc.encode(s), t)
            garbage_runs[0] += link.garbage_bytes != before
            deliver(t, link.due(t))
        deliver(int(round(scn.duration_s * 1e6)), link.drain())
        records = w.records
    return records, link.as_dict(), garbage_runs[0]


def _bench_frames(scn, seed: int) -> list[tuple[CanFrame, int]]:
    """The bench's CAN FD frames with their receive times (ns), and a bus error frame at each of
    ``BENCH_ERROR_FRAMES_S`` (after the frames of that instant)."""
    enc = CanEncoder(1)
    errors = [int(round(t * 1e6)) for t in BENCH_ERROR_FRAMES_S]
    out = []
    for s in simulate(scn, seed):
        while errors and errors[0] <= s.time_us:
            out.append((CanFrame(0, b"", is_error_frame=True), (BENCH_EPOCH_US + errors.pop(0)) * 1000))
        for frame in enc.encode(s):
            out.append((frame, (BENCH_EPOCH_US + s.time_us) * 1000))
    return out


def _fix_asc_date(path: Path) -> None:
    """python-can's ASC writer puts the wall clock of the writing into the header's ``date`` line; make it the date
    of the first frame, which the ``Begin Triggerblock`` line already holds, so the file depends on the seed only."""
    lines = path.read_text(encoding="ascii").splitlines(keepends=True)
    trigger = next((ln for ln in lines if ln.lower().startswith("begin triggerblock ")), None)
    if lines and lines[0].startswith("date ") and trigger is not None:
        lines[0] = "date " + trigger.split(" ", 2)[2]
        path.write_text("".join(lines), encoding="ascii")


def _analyse_to_mcap(log: Path, dest: Path) -> None:
    """``dest``: the run.mcap of analysing ``log`` with the default station configuration."""
    from decoders.links import open_source
    from gse.station.config import load_config
    from gse.cli.run import run_station

    config = load_config(None)
    with tempfile.TemporaryDirectory(prefix="gse-example-") as tmp:
        source = open_source(str(log), limits=config.limits())
        run_station(source, Path(tmp) / "run", config, source_desc=log.name, write_report=False,
                    chunk_interval_s=BENCH_CHUNK_INTERVAL_S)
        shutil.move(str(Path(tmp) / "run" / "run.mcap"), str(dest))


def write_examples(out_dir: str | os.PathLike, seed: int = 1, *, force: bool = False) -> ExampleSet:
    """Write the example recordings into ``out_dir`` (refused when it holds files, unless ``force``: then the
    example files are replaced, nothing else is touched). Raises ``gse.cli.outputs.OutputExistsError``."""
    from gse.cli.outputs import prepare_out_dir

    out = prepare_out_dir(out_dir, force)
    res = ExampleSet(out_dir=out, seed=seed)

    for name, text in (("pass.toml", PASS_TOML), ("bench.toml", BENCH_TOML), ("station.toml", STATION_TOML)):
        (out / name).write_text(text.format(seed=seed), encoding="utf-8")
        res.files[name] = out / name

    res.files["pass.tlog"] = out / "pass.tlog"
    res.pass_records, res.link, res.garbage_runs = _write_pass(out / "pass.tlog", load_scenario(out / "pass.toml"),
                                                               seed)

    frames = _bench_frames(load_scenario(out / "bench.toml"), seed)
    res.bench_frames = len(frames)
    res.bench_error_frames = sum(f.is_error_frame for f, _ in frames)
    for suffix in (".log", ".asc", ".blf"):
        p = out / f"bench{suffix}"
        write_can_file(p, frames)
        if suffix == ".asc":
            _fix_asc_date(p)
        res.files[p.name] = p

    _analyse_to_mcap(out / "bench.log", out / "bench.mcap")
    res.files["bench.mcap"] = out / "bench.mcap"
    data = (out / "bench.mcap").read_bytes()
    (out / "broken.mcap").write_bytes(data[: int(len(data) * BROKEN_FRACTION)])
    res.files["broken.mcap"] = out / "broken.mcap"

    shown = os.fspath(out_dir)
    (out / "README.txt").write_text(README.format(
        out=shown, seed=seed, pass_records=res.pass_records, pass_kib=(out / "pass.tlog").stat().st_size // 1024,
        corrupted=res.link["corrupted"], garbage_runs=res.garbage_runs, garbage_bytes=res.link["garbage_bytes"],
        bench_frames=res.bench_frames), encoding="utf-8")
    res.files["README.txt"] = out / "README.txt"
    return res


# ---------------------------------------------------------------------------------------------- command line
def add_parser(subparsers) -> None:
    """Register ``gse example`` on the ``gse`` sub-command parser."""
    p = subparsers.add_parser(
        "example",
        help="write a small set of example recordings to try the station on",
        description="Write simulated recordings into --out: a MAVLink .tlog pass with a gyro fault and line noise, "
        "the same healthy bench minute as candump .log, .asc and .blf, the station's run.mcap of the bench, that "
        "log cut short as a crash leaves it, the two scenarios they were simulated from, a station configuration, "
        "and a README.txt with "
        "the command for each. Deterministic for a seed; a few MB at most.",
        epilog="Example: gse example --out examples && gse analyze examples/pass.tlog --out out/pass   (exit 0 "
        "written, 2 bad usage or the output directory is not empty)",
    )
    p.add_argument("--out", required=True, help="output directory (must be empty unless --force)")
    p.add_argument("--force", action="store_true", help="write into a non-empty output directory (the example "
                   "files are replaced, nothing else is touched)")
    p.add_argument("--seed", type=int, default=1, help="random seed of the simulation and the line noise "
                   "(default 1)")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=run)


def run(args) -> int:
    """``gse example``: 0 when the files are written; bad usage (a non-empty --out) raises the command line's
    UsageError (exit 2)."""
    from gse.cli.commands import UsageError
    from gse.cli.outputs import OutputExistsError
    from gse.cli.startup import prepare

    if args.seed < 0:
        raise UsageError("--seed must be ≥ 0")
    prepare(quiet=args.quiet)  # bench.mcap is a station run: compiled first, the first run of an install says so
    try:
        res = write_examples(args.out, args.seed, force=args.force)
    except OutputExistsError as e:
        raise UsageError(str(e)) from None
    if not args.quiet:
        width = max(map(len, res.files))
        for name, path in res.files.items():
            print(f"{name:<{width}}  {path.stat().st_size:>9,} bytes  {path}")
        print(f"{len(res.files)} files, {res.total_bytes / 1e6:.2f} MB; what each is and how to analyse it: "
              f"{res.files['README.txt']}")
    return 0
