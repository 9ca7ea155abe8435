"""Shared fixtures of the reliability tests and benches (not a test module): small real logs made with the
product's own writers, so fuzzing and recovery start from genuine bytes."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from replay.payload import simulate
from replay.recordings import write_can, write_tlog
from replay.scenario import load_scenario


def short_scenario(name: str = "spin_40rpm", duration_s: float = 20.0):
    """A bundled scenario cut to ``duration_s`` seconds (keeps every other setting)."""
    return dataclasses.replace(load_scenario(name), duration_s=duration_s)


def samples(duration_s: float = 20.0, system_id: int = 1, name: str = "spin_40rpm", seed=None) -> list:
    return list(simulate(short_scenario(name, duration_s), seed=seed, system_id=system_id))


def make_tlog(path, duration_s: float = 20.0, **kw) -> int:
    return write_tlog(path, samples(duration_s), **kw)


def make_can(path, duration_s: float = 5.0) -> int:
    return write_can(path, samples(duration_s))


def make_mcap(out_dir, duration_s: float = 20.0, chunk_interval_s: float | None = None) -> Path:
    """``gse analyze`` of a simulated tlog (no report): returns the run.mcap. ``chunk_interval_s``: recorder
    chunk interval (default 1 s, a live run's, for many chunks in a short log; a file's own default is 60 s)."""
    from gse.station.config import StationConfig
    from gse.recording.mcap_source import McapRawSource  # noqa: F401 - import check
    from gse.cli.run import run_station
    from decoders.links import open_source

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tlog = out_dir / "in.tlog"
    make_tlog(tlog, duration_s)
    cfg = StationConfig()
    src = open_source(str(tlog), limits=cfg.limits())
    res = run_station(src, out_dir / "run", cfg, source_desc=str(tlog), write_report=False,
                      chunk_interval_s=1.0 if chunk_interval_s is None else chunk_interval_s)
    return Path(res.paths["mcap"])


def corpus_dir() -> Path:
    """A cache directory for generated corpora (per user, under the temp dir)."""
    d = Path(os.environ.get("GSE_FUZZ_CACHE", "/tmp/gse-fuzz-corpus-%d" % os.getuid()))
    d.mkdir(parents=True, exist_ok=True)
    return d
