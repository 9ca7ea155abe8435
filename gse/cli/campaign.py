"""``gse campaign LOGS… --out DIR``: a whole archive of recorded logs, each analysed as ``gse analyze`` analyses it,
one Dask task per log, into a campaign table (Parquet, CSV, JSON) and a trend report (HTML).

- **Logs.** Files named on the command line (any suffix: the analysis decides), globs and directories (recursively:
  ``.tlog``, ``.log``, ``.asc``, ``.blf``, ``.mcap``); nothing under ``DIR`` itself.
- **One code path.** Every task calls ``gse.cli.commands.analyze_file`` with ``gse.cli.commands.analysis_config``'s configuration:
  what ``gse analyze LOG --out D [--config FILE]`` runs, writing the same run.mcap, summary.json and report.html.
- **Keys, incremental.** A log's key is the SHA-256 of its content, the station version (the package version, a
  hash of every station source file and the decoding libraries' versions, :func:`station_version`) and the
  canonical JSON of the configuration it is analysed with (and of the signing key's hash, when one is given). Its
  outputs live in ``DIR/logs/<stem>-<first 16 hex digits of the key>/``; a log whose directory already holds a
  complete analysis is not analysed again (reused), so a re-run costs only new or changed logs, and a new station
  or configuration re-analyses everything. Older key directories are kept (never deleted).
- **Atomic outputs.** A task writes into ``DIR/logs/.tmp-…`` and renames it into place when complete: a task
  that died half-way (its worker killed) leaves no half directory under a key, and its rerun (Dask's, when a worker
  dies) or a twin attempt finds the finished directory and uses it. Leftover temporary directories are removed at
  the start and the end of a campaign.
- **Cluster.** ``distributed.LocalCluster`` of ``--workers`` single-threaded worker processes on 127.0.0.1 (the
  numba cache directory reaches them: ``decoders`` puts ``NUMBA_CACHE_DIR`` into the environment they inherit), or
  the cluster of ``--scheduler ADDRESS``. Each worker process compiles or loads the station's compiled code once,
  at its first task (``gse.cli.startup.prepare``). Tasks are submitted with unique keys, largest log first; a task
  whose worker died is rerun by the scheduler (up to its ``allowed-failures``), a log whose analysis raised is an
  error row with the reason, never the end of the campaign.
- **Outputs.** ``DIR/campaign.parquet``, ``campaign.csv`` (the table: :data:`COLUMNS`, one row per log in
  ground-time order), ``campaign.json`` (the same rows, the totals, the station and cluster), ``campaign.html``
  (the verdict table and trend plots across passes). ``DIR`` must be empty, a campaign's own directory (the
  incremental case: it holds ``.gse-campaign``), or ``--force`` given.
- **Exit code.** 1 if any log failed or errored, else 3 if any was inconclusive, else 0; 2 for bad usage.

docs/user-guide.md, "gse campaign — a whole archive".
"""

from __future__ import annotations

import contextlib
import datetime
import glob
import hashlib
import importlib.metadata as md
import json
import math
import os
import re
import shutil
import sys
import time
import traceback
import uuid
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from gse.station.monitor_config import FLAG_NAMES
from gse.station.verdict import EXIT_FAIL, EXIT_INCONCLUSIVE, EXIT_PASS, EXIT_USAGE

#: File suffixes taken from directories and globs.
SUFFIXES = (".tlog", ".log", ".asc", ".blf", ".mcap")
#: campaign.json's format number.
FORMAT = 1
#: Per-log output directories, under DIR.
LOGS_DIR = "logs"
#: Hex digits of the key in a log's directory name.
SHORT_KEY = 16
#: The marker (and lock) file of a campaign directory.
MARKER = ".gse-campaign"
#: Flags with their own table columns (first raise time, raises); others are in the ``flags`` text only.
TABLE_FLAGS = (*FLAG_NAMES, "LINK_SILENT")
#: Lines of logs that did not pass printed at the end (the rest: the table).
MAX_LINES = 20
#: Retries of a task that raised outside its own error handling (an analysis error is a row, not a raise).
TASK_RETRIES = 2


class CampaignError(Exception):
    """Bad usage: no logs, a bad configuration, an output directory that cannot be used (exit 2, one line)."""


# ---------------------------------------------------------------------------------------------------- the table
#: The campaign table's columns and their pandas dtypes, in order (docs/user-guide.md lists their meaning).
COLUMNS: dict[str, str] = {
    "path": "string", "name": "string", "key": "string", "dir": "string", "reused": "boolean",
    "verdict": "string", "data_verdict": "string", "exit_code": "Int64", "verdict_reasons": "string",
    "error": "string",
    "start_utc": "string", "start_unix_s": "float64", "end_unix_s": "float64",
    "t_first_s": "float64", "t_last_s": "float64", "duration_s": "float64", "payloads": "Int64",
    "flags": "string", "flag_raises": "Int64",
    **{f"{n}_first_s": "float64" for n in TABLE_FLAGS},
    **{f"{n}_raises": "Int64" for n in TABLE_FLAGS},
    "n_gyro": "Int64", "n_acs_attitude": "Int64", "n_estimate": "Int64", "n_status": "Int64", "raw_units": "Int64",
    "lost_packets": "Int64", "crc_failures": "Int64", "bytes_skipped": "Int64", "rejected": "Int64",
    "unknown_ids": "Int64", "malformed": "Int64", "bytes_in": "Int64", "frames_in": "Int64",
    "late": "Int64", "duplicate": "Int64", "bad_receive_times": "Int64", "input_truncated": "boolean",
    "compared": "Int64", "diff_angle_max_deg": "float64", "diff_angle_p95_deg": "float64",
    "bias_diff_max_dps": "float64",
    "bias_system_id": "Int64", "bias_time_s": "float64",
    "onboard_bias_x_dps": "float64", "onboard_bias_y_dps": "float64", "onboard_bias_z_dps": "float64",
    "reference_bias_x_dps": "float64", "reference_bias_y_dps": "float64", "reference_bias_z_dps": "float64",
    "parity_offset_dps": "float64",
    "elapsed_s": "float64",
}

R2D = 180.0 / math.pi
_AXES = ("x", "y", "z")


def empty_row(path: str) -> dict:
    """A row with every column, all missing but the path and name."""
    row = {c: None for c in COLUMNS}
    row["path"], row["name"] = path, Path(path).name
    return row


def _int(x) -> int | None:
    return int(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


def _float(x) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


def end_estimates(mcap_path: str | os.PathLike, system_id: int) -> dict[str, dict]:
    """The last ``/payload/estimate`` and ``/reference/estimate`` message of payload ``system_id`` in a station
    run.mcap, read backwards through its index (the last chunks only): ``{topic: message}``."""
    from mcap.reader import make_reader

    want = ("/payload/estimate", "/reference/estimate")
    out: dict[str, dict] = {}
    try:
        with open(mcap_path, "rb") as f:
            for _schema, ch, msg in make_reader(f).iter_messages(topics=list(want), reverse=True):
                if ch.topic not in out:
                    d = json.loads(msg.data)
                    if isinstance(d, dict) and d.get("system_id") == system_id:
                        out[ch.topic] = d
                        if len(out) == len(want):
                            break
    except Exception:  # noqa: BLE001 - no end estimates from an unreadable log; the row says none
        return out
    return out


#: The payload's telemetry topics of a run.mcap.
TELEMETRY_TOPICS = ("/payload/gyro", "/payload/acs_attitude", "/payload/estimate", "/payload/status")


def ground_span(mcap_path: str | os.PathLike, exact: bool = False) -> tuple[float | None, float | None]:
    """Receive time (s since the Unix epoch) of the first and the last raw unit of a station run.mcap: its messages'
    first and last log time (its statistics record). ``exact``: of its first and last telemetry sample instead,
    found through the index (decodes a chunk at each end; for a log with bad receive time stamps, recorded at the
    last good one or, before any, at 0)."""
    from mcap.reader import make_reader

    try:
        with open(mcap_path, "rb") as f:
            r = make_reader(f)
            if not exact:
                st = r.get_summary().statistics
                return (None, None) if not st.message_count else (st.message_start_time * 1e-9,
                                                                  st.message_end_time * 1e-9)
            topics = list(TELEMETRY_TOPICS)
            first = next(r.iter_messages(topics=topics), None)
            last = next(r.iter_messages(topics=topics, reverse=True), None)
    except Exception:  # noqa: BLE001 - a run.mcap that cannot be read back: no ground span
        return None, None
    if first is None or last is None:
        return None, None
    return first[2].log_time * 1e-9, last[2].log_time * 1e-9


def row_of(path: str, key: str, rel_dir: str, summary: dict, mcap_path: str | os.PathLike | None,
           reused: bool) -> dict:
    """The campaign row of one analysed log: from its summary.json, and the end-of-pass estimates and the ground
    time span from its run.mcap."""
    from gse.reporting.terminal import number, reasons_text

    row = empty_row(path)
    row.update(key=key, dir=rel_dir, reused=reused, verdict=summary.get("verdict"),
               data_verdict=summary.get("data_verdict"), verdict_reasons=reasons_text(summary) or None)
    code = {"pass": EXIT_PASS, "fail": EXIT_FAIL, "inconclusive": EXIT_INCONCLUSIVE}.get(summary.get("verdict"))
    row["exit_code"] = code
    payloads = summary.get("payloads") if isinstance(summary.get("payloads"), dict) else {}
    spans = [p["time_s"] for p in payloads.values() if isinstance(p, dict) and p.get("time_s")]
    row["payloads"] = len(payloads)
    if spans:
        row["t_first_s"] = min(s[0] for s in spans)
        row["t_last_s"] = max(s[1] for s in spans)
        row["duration_s"] = row["t_last_s"] - row["t_first_s"]
    flags = [f for f in summary.get("flags") or () if isinstance(f, dict)]
    first: dict[str, float] = {}
    raises: Counter = Counter()
    for f in sorted(flags, key=lambda f: (_float(f.get("raised_s")) or 0.0)):
        name = str(f.get("name"))
        raises[name] += 1
        first.setdefault(name, _float(f.get("raised_s")))
    row["flags"] = "; ".join(f"{n} {number(t, 6)} s" for n, t in first.items()) or None
    row["flag_raises"] = sum(raises.values())
    for n in TABLE_FLAGS:
        row[f"{n}_first_s"] = first.get(n)
        row[f"{n}_raises"] = raises.get(n, 0)
    counts = summary.get("counts") or {}
    for k in ("gyro", "acs_attitude", "estimate", "status"):
        row[f"n_{k}"] = _int(counts.get(k, 0))
    row["raw_units"] = _int(summary.get("raw_units"))
    link = summary.get("link") or {}
    for k in ("lost_packets", "crc_failures", "bytes_skipped", "unknown_ids", "malformed", "bytes_in", "frames_in"):
        row[k] = _int(link.get(k))
    rej = link.get("rejected")
    row["rejected"] = sum(v for v in rej.values() if isinstance(v, int)) if isinstance(rej, dict) else _int(rej)
    ordering = summary.get("ordering") or {}
    for k in ("late", "duplicate", "bad_receive_times"):
        row[k] = _int(ordering.get(k))
    if "input_truncated" in summary:
        row["input_truncated"] = bool(summary["input_truncated"])
    metrics = summary.get("metrics") or {}
    da, bd = metrics.get("diff_angle_deg") or {}, metrics.get("bias_diff_dps") or {}
    row["compared"] = _int(da.get("n"))
    row["diff_angle_max_deg"], row["diff_angle_p95_deg"] = _float(da.get("max")), _float(da.get("p95"))
    row["bias_diff_max_dps"] = _float(bd.get("max"))
    row["elapsed_s"] = _float((summary.get("wall_clock") or {}).get("elapsed_s"))
    sids = sorted(int(s) for s in payloads if str(s).isdigit())
    if sids:
        sid = sids[0]
        row["bias_system_id"] = sid
        row["parity_offset_dps"] = _float(payloads[str(sid)].get("parity_offset_dps"))
        if mcap_path is not None and (counts.get("estimate") or 0) > 0:
            ends = end_estimates(mcap_path, sid)
            onb, ref = ends.get("/payload/estimate"), ends.get("/reference/estimate")
            for who, d in (("onboard", onb), ("reference", ref)):
                b = d.get("bias") if isinstance(d, dict) else None
                if isinstance(b, list) and len(b) == 3:
                    for a, v in zip(_AXES, b):
                        row[f"{who}_bias_{a}_dps"] = _float(v) * R2D if _float(v) is not None else None
            t = (ref or onb or {}).get("time_us")
            row["bias_time_s"] = t * 1e-6 if isinstance(t, int) else None
    telemetry = sum(row[f"n_{k}"] or 0 for k in ("gyro", "acs_attitude", "estimate", "status"))
    if mcap_path is not None and telemetry:
        t0, t1 = ground_span(mcap_path, exact=bool(row["bad_receive_times"]))
        row["start_unix_s"], row["end_unix_s"] = t0, t1
        if t0 is not None:
            row["start_utc"] = datetime.datetime.fromtimestamp(t0, datetime.timezone.utc).isoformat(
                timespec="seconds").replace("+00:00", "Z")
    return row


def error_row(path: str, key: str | None, reason: str, exit_code: int | None) -> dict:
    """The row of a log whose analysis could not run or raised: verdict ``error`` and the reason."""
    row = empty_row(path)
    row.update(key=key, verdict="error", error=reason, exit_code=exit_code, reused=False)
    return row


def frame(rows: list[dict]):
    """The rows as a pandas DataFrame with the table's dtypes (:data:`COLUMNS`)."""
    import pandas as pd

    df = pd.DataFrame([{c: r.get(c) for c in COLUMNS} for r in rows], columns=list(COLUMNS))
    return df.astype(COLUMNS)


def read_csv(path: str | os.PathLike):
    """``campaign.csv`` back as the DataFrame it was written from (the table's dtypes)."""
    import pandas as pd

    return pd.read_csv(path, dtype=COLUMNS)


# ---------------------------------------------------------------------------------------------------- keys
def _source_files() -> list[Path]:
    """The station's source and protocol files: every module of ``gse`` (but this one, which only tabulates) and
    of ``decoders``, and the dialect XML and DBC."""
    import decoders

    import gse

    here = Path(__file__).resolve()
    gse_dir = Path(gse.__file__).resolve().parent
    dec_dir = Path(decoders.__file__).resolve().parent
    files = [p for p in gse_dir.rglob("*.py") if p != here and "__pycache__" not in p.parts]
    files += [p for p in dec_dir.iterdir() if p.suffix in (".py", ".xml", ".dbc")]
    return sorted(files, key=_source_name)


def _source_name(p: Path) -> str:
    """A source file's name in the station version: its path from the package's parent (``gse/station/rules.py``)."""
    import gse

    return p.relative_to(Path(gse.__file__).resolve().parents[1]).as_posix()


_VERSION: dict | None = None


def station_version() -> dict:
    """What decides a log's analysis besides the log and the configuration: the gse package version, the SHA-256
    of the station's source files (``sources``) and the versions of Python and the decoding libraries
    (``gse.versions``); ``hash``: the SHA-256 of all that. Computed once per process."""
    global _VERSION
    if _VERSION is None:
        from gse import versions

        h = hashlib.sha256()
        for p in _source_files():
            h.update(f"{_source_name(p)}\n".encode())
            h.update(hashlib.sha256(p.read_bytes()).digest())
        v = dict(versions())
        try:
            v["gse"] = md.version("gse")
        except md.PackageNotFoundError:
            v["gse"] = "unknown"
        v["sources"] = h.hexdigest()
        v["hash"] = hashlib.sha256(json.dumps(v, sort_keys=True).encode()).hexdigest()
        _VERSION = v
    return _VERSION


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def config_hash(config) -> str:
    """SHA-256 of a station configuration's canonical JSON (``StationConfig.as_dict``, keys sorted)."""
    text = json.dumps(config.as_dict(), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def log_key(content_sha: str, version_hash: str, cfg_hash: str, signing: str = "") -> str:
    return hashlib.sha256(f"gse campaign key 1\n{content_sha}\n{version_hash}\n{cfg_hash}\n{signing}\n".encode()
                          ).hexdigest()


def dir_name(path: str | os.PathLike, key: str) -> str:
    """``<stem>-<short key>``: the stem made safe for a directory name."""
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", Path(path).stem).strip(".") or "log"
    return f"{stem[:80]}-{key[:SHORT_KEY]}"


# ---------------------------------------------------------------------------------------------------- logs
def find_logs(specs: Iterable[str], exclude: Path | None = None) -> list[str]:
    """The logs ``specs`` name: files as given (any suffix), the files with a log suffix (:data:`SUFFIXES`) in
    directories (recursively) and glob matches; each once (by resolved path), in the order named (a directory's
    and a glob's in sorted order); nothing under ``exclude``. ``CampaignError`` for a name that is neither a file,
    a directory nor a glob."""
    ex = exclude.resolve() if exclude is not None else None
    out: list[str] = []
    seen: set[Path] = set()

    def take(p: Path) -> None:
        r = p.resolve()
        if r in seen or (ex is not None and (r == ex or ex in r.parents)):
            return
        seen.add(r)
        out.append(str(p))

    def walk(d: Path) -> None:
        for p in sorted(d.rglob("*")):
            if p.suffix.lower() in SUFFIXES and p.is_file():
                take(p)

    for spec in specs:
        p = Path(spec)
        if p.is_file():
            take(p)
        elif p.is_dir():
            walk(p)
        elif glob.has_magic(spec):
            for m in sorted(glob.glob(spec, recursive=True)):
                q = Path(m)
                if q.is_dir():
                    walk(q)
                elif q.suffix.lower() in SUFFIXES and q.is_file():
                    take(q)
        else:
            raise CampaignError(f"{spec}: no such file or directory")
    return out


# ---------------------------------------------------------------------------------------------------- the task
@dataclass
class Job:
    """One analysis task: what a worker needs (paths absolute; the configuration object itself)."""

    path: str  # the log, absolute
    key: str
    dir_name: str
    logs_dir: str  # DIR/logs, absolute
    config: Any  # gse.station.config.StationConfig
    version_hash: str  # the station version the key was made with
    write_report: bool = True
    signing_key: bytes | None = None
    size: int = 0


def complete(d: Path, write_report: bool = True) -> dict | None:
    """The summary of a finished analysis in ``d`` (summary.json readable, run.mcap there, and report.html when
    reports are written), else None."""
    try:
        if not (d / "run.mcap").is_file() or (write_report and not (d / "report.html").is_file()):
            return None
        s = json.loads((d / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    return s if isinstance(s, dict) and "verdict" in s else None


def _install(tmp: Path, final: Path, write_report: bool) -> None:
    """Move a finished analysis from ``tmp`` to ``final`` in one rename. A finished ``final`` (a twin attempt got
    there first) is kept and ``tmp`` dropped; an unfinished one (an older analysis without its report) is replaced."""
    try:
        os.rename(tmp, final)
        return
    except OSError:
        if complete(final, write_report) is not None:
            shutil.rmtree(tmp, ignore_errors=True)
            return
    old = final.with_name(f".old-{final.name}-{uuid.uuid4().hex[:8]}")
    os.rename(final, old)
    os.rename(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def _relocate(tmp: Path, final: Path, summary: dict) -> dict:
    """The outputs as they will be once ``tmp`` is renamed to ``final``: summary.json's ``outputs`` and the paths
    report.html shows name ``final``."""
    import html

    from gse.cli.outputs import write_json

    old, new = str(tmp), str(final)
    outputs = summary.get("outputs")
    if isinstance(outputs, dict):
        summary = dict(summary, outputs={k: v.replace(old, new, 1) if isinstance(v, str) else v
                                         for k, v in outputs.items()})
        write_json(tmp / "summary.json", summary)
    rep = tmp / "report.html"
    if rep.is_file():
        rep.write_text(rep.read_text(encoding="utf-8").replace(html.escape(old), html.escape(new)), encoding="utf-8")
    return summary


def analyse(job: Job) -> dict:
    """The task, on a worker: the station's compiled code ready (once per process), then ``gse analyze`` of the log
    into a temporary directory renamed into place. Returns ``{"row": …, "timing": …}``; an analysis that raised
    is an error row (never a raise), a finished directory already there (an earlier attempt's) is used as is."""
    from gse.cli.commands import UsageError, analyze_file
    from gse.cli.startup import prepare

    t0 = time.perf_counter()
    prep = prepare(quiet=True)["seconds"]
    t1 = time.perf_counter()
    logs = Path(job.logs_dir)
    final = logs / job.dir_name
    rel = f"{LOGS_DIR}/{job.dir_name}"
    timing = {"prepare_s": prep, "pid": os.getpid()}
    mine = station_version()["hash"]
    if mine != job.version_hash:
        return {"row": error_row(job.path, job.key, "the worker's station version differs from the campaign's "
                                 f"(station hash {mine[:12]} vs {job.version_hash[:12]}): install the same gse on "
                                 "every worker", None), "timing": timing}
    summary = complete(final, job.write_report)
    if summary is None:
        tmp = logs / f".tmp-{job.dir_name}-{uuid.uuid4().hex[:8]}"
        try:
            res = analyze_file(job.path, tmp, job.config, signing_key=job.signing_key,
                               write_report=job.write_report)
            summary = _relocate(tmp, final, res.summary)
            _install(tmp, final, job.write_report)
        except UsageError as e:
            return {"row": error_row(job.path, job.key, str(e), EXIT_USAGE), "timing": timing}
        except Exception as e:  # noqa: BLE001 - a log that crashes the analysis is a row, not the end of the campaign
            row = error_row(job.path, job.key, f"{type(e).__name__}: {e}", None)
            row["traceback"] = traceback.format_exc(limit=20)
            return {"row": row, "timing": timing}
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    t2 = time.perf_counter()
    row = row_of(job.path, job.key, rel, summary, final / "run.mcap", reused=False)
    timing.update(analyse_s=t2 - t1, task_s=time.perf_counter() - t0)
    return {"row": row, "timing": timing}


# ---------------------------------------------------------------------------------------------------- the cluster
def local_cluster(workers: int):
    """A ``LocalCluster`` of ``workers`` single-threaded worker processes on 127.0.0.1 (dashboard on any free port:
    it serves a page only with bokeh installed)."""
    import logging

    from distributed import LocalCluster

    return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                        dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR)


def dashboard(client) -> str | None:
    """The address of the cluster's dashboard when one is running (it needs bokeh; without it the scheduler's
    HTTP server only says so), else None."""
    import urllib.request

    try:
        port = client.scheduler_info(n_workers=0)["services"].get("dashboard")
    except Exception:  # noqa: BLE001 - an older scheduler without that call: no dashboard said
        return None
    if not port:
        return None
    try:
        link = client.dashboard_link
    except Exception:  # noqa: BLE001
        return None
    try:
        with urllib.request.urlopen(link, timeout=2.0) as r:
            page = r.read(4096)
            return link if r.status == 200 and b"needs bokeh" not in page else None
    except Exception:  # noqa: BLE001 - nothing served there
        return None


# ---------------------------------------------------------------------------------------------------- the campaign
@dataclass
class CampaignResult:
    out: Path
    rows: list[dict]
    totals: dict
    exit_code: int
    paths: dict = field(default_factory=dict)
    cluster: dict = field(default_factory=dict)


def _check_out(out: Path, force: bool) -> None:
    from gse.cli.outputs import OutputExistsError, prepare_out_dir

    if (out / MARKER).is_file():
        return  # a campaign's own directory: the incremental case
    try:
        prepare_out_dir(out, force)
    except OutputExistsError as e:
        raise CampaignError(f"{e} (or give the directory of an earlier campaign, whose analyses are reused)") from None


@contextlib.contextmanager
def _locked(out: Path):
    """Hold the campaign directory's marker file locked: one campaign at a time writes a directory."""
    import fcntl

    marker = out / MARKER
    with open(marker, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise CampaignError(f"{out}: another gse campaign is writing this directory") from None
        f.seek(0)
        f.truncate()
        f.write(json.dumps({"gse_campaign": FORMAT}) + "\n")
        f.flush()
        yield


def _clean(logs: Path) -> None:
    for p in list(logs.glob(".tmp-*")) + list(logs.glob(".old-*")):
        shutil.rmtree(p, ignore_errors=True)


def _say(quiet: bool, text: str) -> None:
    if not quiet:
        print(f"gse campaign: {text}", file=sys.stderr, flush=True)


def run_campaign(specs: Iterable[str], out: str | os.PathLike, *, config_path: str | None = None,
                 scheduler: str | None = None, workers: int | None = None, force: bool = False,
                 quiet: bool = False, write_report: bool = True, signing_key: bytes | None = None,
                 client=None, progress: bool | None = None) -> CampaignResult:
    """Analyse every log ``specs`` name into ``out`` (module docstring). ``client``: a ``distributed.Client`` to use
    instead of starting a LocalCluster or joining ``scheduler`` (the tests share one). ``progress``: draw Dask's
    progress bar (default: on a terminal, unless ``quiet``). ``CampaignError`` for bad usage."""
    from gse.cli.commands import UsageError, analysis_config
    from gse.station.config import ConfigError, load_config
    from gse.reporting.terminal import interactive

    started = time.time()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise CampaignError(f"{out} exists and is not a directory")
    if workers is not None and workers < 1:
        raise CampaignError("--workers must be at least 1")
    if workers is not None and scheduler:
        raise CampaignError("--workers is for the local cluster; a --scheduler's cluster has its own workers")
    logs = find_logs(specs, exclude=out)
    if not logs:
        raise CampaignError("no logs found (.tlog, .log, .asc, .blf or .mcap files, directories or globs)")
    try:
        base = load_config(config_path)
    except ConfigError as e:
        raise CampaignError(str(e)) from None
    _check_out(out, force)
    logs_dir = out / LOGS_DIR
    with _locked(out):
        logs_dir.mkdir(exist_ok=True)
        _clean(logs_dir)
        version = station_version()
        signing = hashlib.sha256(b"gse signing key\n" + signing_key).hexdigest() if signing_key else ""
        rows: dict[int, dict] = {}
        jobs: dict[str, Job] = {}  # dir name -> job
        waiting: dict[str, list[int]] = {}  # dir name -> rows it serves
        for i, path in enumerate(logs):
            try:
                config = analysis_config(path, config_path) if path.lower().endswith(".mcap") else base
                sha = file_sha256(path)
                size = os.path.getsize(path)
            except UsageError as e:
                rows[i] = error_row(path, None, str(e), EXIT_USAGE)
                continue
            except OSError as e:
                rows[i] = error_row(path, None, f"cannot read: {e.strerror or e}", EXIT_USAGE)
                continue
            key = log_key(sha, version["hash"], config_hash(config), signing)
            name = dir_name(path, key)
            if name in waiting:  # the same content again: analysed (or reused) once
                waiting[name].append(i)
                continue
            summary = complete(logs_dir / name, write_report)
            if summary is not None:
                rows[i] = row_of(path, key, f"{LOGS_DIR}/{name}", summary, logs_dir / name / "run.mcap", reused=True)
                waiting[name] = [i]
                continue
            waiting[name] = [i]
            jobs[name] = Job(path=os.path.abspath(path), key=key, dir_name=name, logs_dir=str(logs_dir.resolve()),
                             config=config, version_hash=version["hash"], write_report=write_report,
                             signing_key=signing_key, size=size)
        cluster_info: dict = {"tasks": len(jobs)}
        t_cluster = time.time()
        if jobs:
            results = _run_jobs(list(jobs.values()), scheduler=scheduler, workers=workers, quiet=quiet,
                                client=client, progress=(not quiet and interactive()) if progress is None else progress,
                                info=cluster_info)
            for name, res in results.items():
                for i in waiting[name]:
                    r = dict(res["row"])
                    r["path"], r["name"] = logs[i], Path(logs[i]).name
                    rows[i] = r
        cluster_info["wall_s"] = time.time() - t_cluster
        for name, idx in waiting.items():  # a reused directory that also serves later duplicates of its log
            if name not in jobs and len(idx) > 1:
                for i in idx[1:]:
                    r = dict(rows[idx[0]])
                    r["path"], r["name"] = logs[i], Path(logs[i]).name
                    rows[i] = r
        _clean(logs_dir)
        table = sorted((rows[i] for i in range(len(logs))), key=_time_order)
        totals = _totals(table)
        code = EXIT_FAIL if totals["fail"] or totals["error"] else EXIT_INCONCLUSIVE if totals["inconclusive"] \
            else EXIT_PASS
        paths = write_outputs(out, table, totals, code, version=version, config_path=config_path,
                              config_sha=config_hash(base), cluster=cluster_info, started=started)
    return CampaignResult(out=out, rows=table, totals=totals, exit_code=code, paths=paths, cluster=cluster_info)


def _time_order(r: dict):
    t = r.get("start_unix_s")
    return (t is None, t if t is not None else 0.0, str(r.get("path")))


def _totals(rows: list[dict]) -> dict:
    """Logs per verdict (``error``: not analysed, or the analysis raised), and how many rows were reused from an
    earlier campaign's outputs or analysed now."""
    v = Counter(r.get("verdict") for r in rows)
    reused = sum(1 for r in rows if r.get("reused"))
    return {"logs": len(rows), "pass": v["pass"], "fail": v["fail"], "inconclusive": v["inconclusive"],
            "error": v["error"], "reused": reused, "analysed": len(rows) - reused}


def _run_jobs(jobs: list[Job], *, scheduler, workers, quiet, client, progress, info) -> dict[str, dict]:
    """Run the jobs on the cluster; {dir name: task result}. A task that failed for good (its workers kept dying:
    ``KilledWorker``; or it raised) is an error row."""
    from distributed import Client, as_completed

    jobs = sorted(jobs, key=lambda j: -j.size)  # largest first: the long ones do not come last
    with contextlib.ExitStack() as stack:
        if client is None:
            if scheduler:
                try:
                    client = stack.enter_context(Client(scheduler, timeout=30))
                except (OSError, TimeoutError, ValueError) as e:
                    raise CampaignError(f"cannot connect to the scheduler {scheduler}: {e}") from None
                try:
                    client.wait_for_workers(1, timeout=60)
                except TimeoutError:
                    raise CampaignError(f"the scheduler {scheduler} has no workers (waited 60 s)") from None
            else:
                from gse.cli.startup import prepare

                prepare(quiet=quiet)  # a cold cache compiled once here, which the local workers then load
                n = min(workers or len(os.sched_getaffinity(0)), len(jobs))  # no idle worker processes
                cluster = stack.enter_context(local_cluster(n))
                client = stack.enter_context(Client(cluster))
        nworkers = len(client.scheduler_info(n_workers=-1).get("workers", {}))
        info.update(scheduler=client.scheduler.address, workers=nworkers)
        where = f"the cluster at {scheduler}" if scheduler else \
            f"{nworkers} local worker{'s' if nworkers != 1 else ''}"
        _say(quiet, f"analysing {len(jobs)} log{'s' if len(jobs) != 1 else ''} on {where} ({client.scheduler.address})")
        link = dashboard(client)
        if link:
            _say(quiet, f"Dask dashboard: {link}")
        token = uuid.uuid4().hex[:8]
        futures = client.map(analyse, jobs, key=[f"gse-analyse-{j.dir_name}-{token}" for j in jobs], pure=False,
                             retries=TASK_RETRIES)
        by_key = {f.key: j for f, j in zip(futures, jobs)}
        if progress:
            from distributed import progress as dask_progress

            dask_progress(futures)
            print(file=sys.stdout, flush=True)
        results: dict[str, dict] = {}
        timings = []
        for fut in as_completed(futures):
            job = by_key[fut.key]
            try:
                res = fut.result()
            except Exception as e:  # noqa: BLE001 - KilledWorker (its workers died), a task that raised
                from distributed import KilledWorker

                why = ("the worker analysing it died each time it ran (KilledWorker: the scheduler's "
                       "allowed-failures reached)" if isinstance(e, KilledWorker) else f"{type(e).__name__}: {e}")
                res = {"row": error_row(job.path, job.key, why, None), "timing": {}}
            results[job.dir_name] = res
            timings.append(res.get("timing") or {})
            fut.release()
        info["task_s"] = sum(t.get("task_s", 0.0) for t in timings)
        info["prepare_s"] = sum(t.get("prepare_s", 0.0) for t in timings)
        info["worker_processes"] = len({t["pid"] for t in timings if "pid" in t})
    return results


# ---------------------------------------------------------------------------------------------------- outputs
def _json_value(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _replace_write(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    write(tmp)
    os.replace(tmp, path)


def write_outputs(out: Path, rows: list[dict], totals: dict, exit_code: int, *, version: dict,
                  config_path: str | None, config_sha: str, cluster: dict, started: float) -> dict:
    """campaign.parquet, campaign.csv, campaign.json and campaign.html in ``out``; returns their paths."""
    df = frame(rows)
    paths = {"html": str(out / "campaign.html"), "parquet": str(out / "campaign.parquet"),
             "csv": str(out / "campaign.csv"), "json": str(out / "campaign.json"), "logs": str(out / LOGS_DIR)}
    _replace_write(out / "campaign.parquet", lambda p: df.to_parquet(p, index=False))
    _replace_write(out / "campaign.csv", lambda p: df.to_csv(p, index=False))
    doc = {
        "gse_campaign": FORMAT,
        "exit_code": exit_code,
        "totals": totals,
        "station": version,
        "config": {"path": config_path, "sha256": config_sha},
        "cluster": cluster,
        "wall_clock": {"started_unix_s": started, "elapsed_s": time.time() - started,
                       "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started))},
        "columns": COLUMNS,
        "rows": [{k: _json_value(v) for k, v in r.items()} for r in rows],
        "outputs": paths,
    }
    _replace_write(out / "campaign.json",
                   lambda p: p.write_text(json.dumps(doc, indent=1, sort_keys=False, allow_nan=False) + "\n"))
    _replace_write(out / "campaign.html", lambda p: write_report(rows, totals, p, out))
    return paths


# ---------------------------------------------------------------------------------------------------- the report
def _x(rows: list[dict]) -> tuple[list, list[dict], bool]:
    """The trend plots' x values and the rows they are of: each pass's start (UTC, ground receive time) for the rows
    that have one, when any has; else every row at its place in time order."""
    timed = [r for r in rows if isinstance(r.get("start_unix_s"), float)]
    if timed:
        return [datetime.datetime.fromtimestamp(r["start_unix_s"], datetime.timezone.utc) for r in timed], timed, True
    return list(range(1, len(rows) + 1)), rows, False


def _time_axis(ax, dates: bool) -> None:
    if dates:
        import matplotlib.dates as mdates

        loc = mdates.AutoDateLocator()
        ax.xaxis.set_major_locator(loc)
        ax.xaxis.set_major_formatter(mdates.ConciseDateFormatter(loc))
        ax.set_xlabel("pass start (UTC, ground receive time)")
    else:
        ax.set_xlabel("pass, in time order")


def _nan(x):
    return math.nan if x is None else x


def _plot_bias(rows: list[dict]) -> str | None:
    from gse.reporting.report import figure, legend, png

    rows = [r for r in rows if r.get("onboard_bias_x_dps") is not None or r.get("reference_bias_x_dps") is not None]
    if not rows:
        return None
    x, rows, dates = _x(rows)
    fig, axes = figure(4, 8.6)
    for ax, a in zip(axes, _AXES):
        ax.plot(x, [_nan(r.get(f"onboard_bias_{a}_dps")) for r in rows], "o", ms=4, color="C0", label="onboard")
        ax.plot(x, [_nan(r.get(f"reference_bias_{a}_dps")) for r in rows], "x", ms=5, color="C1",
                label="reference")
        ax.set_ylabel(f"bias {a} [°/s]\nend of pass")
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.grid(alpha=0.3)
        legend(ax)
    ax = axes[3]
    ax.plot(x, [_nan(r.get("parity_offset_dps")) for r in rows], "s", ms=4, color="C2", label="parity offset")
    ax.set_ylabel("parity offset\n[°/s]")
    ax.ticklabel_format(axis="y", useOffset=False)
    ax.grid(alpha=0.3)
    legend(ax)
    _time_axis(axes[-1], dates)
    return png(fig)


def _plot_flags(rows: list[dict]) -> str | None:
    from gse.reporting.report import figure, legend, png

    rows = [r for r in rows if r.get("verdict") in ("pass", "fail", "inconclusive")]
    if not rows:
        return None
    x, rows, dates = _x(rows)
    fig, axes = figure(2, 5.2)
    ax = axes[0]
    levels = {"pass": 0, "inconclusive": 1, "fail": 2}
    colours = {"pass": "#2e7d32", "inconclusive": "#b26a00", "fail": "#c62828"}
    for v, lvl in levels.items():
        xs = [xi for xi, r in zip(x, rows) if r["verdict"] == v]
        if xs:
            ax.plot(xs, [lvl] * len(xs), "o", ms=6, color=colours[v], label=f"{v} ({len(xs)})")
    ax.set_yticks(list(levels.values()))
    ax.set_yticklabels(list(levels))
    ax.set_ylim(-0.6, 2.6)
    ax.set_ylabel("verdict")
    ax.grid(alpha=0.3, axis="x")
    legend(ax)
    ax = axes[1]
    raised = [n for n in TABLE_FLAGS if any(r.get(f"{n}_raises") for r in rows)]
    for k, n in enumerate(raised):
        ax.plot(x, [r.get(f"{n}_raises") or 0 for r in rows], marker="o^sv<>Dph"[k % 9], ms=4, lw=0.8,
                color=f"C{k % 10}", label=n)
    top = max([r.get(f"{n}_raises") or 0 for r in rows for n in raised] or [0])
    ax.set_ylim(-0.3, max(1.0, top) * 1.15)
    ax.set_ylabel("flag raises\nper pass")
    if not raised:
        ax.text(0.5, 0.5, "no flag was raised in any pass", transform=ax.transAxes, ha="center", va="center")
    ax.grid(alpha=0.3)
    legend(ax)
    _time_axis(axes[-1], dates)
    return png(fig)


def _plot_link(rows: list[dict]) -> str | None:
    from gse.reporting.report import LINK_COUNTERS, LINK_LABELS, figure, legend, png

    rows = [r for r in rows if r.get("verdict") in ("pass", "fail", "inconclusive")]
    if not rows:
        return None
    x, rows, dates = _x(rows)
    fig, axes = figure(len(LINK_COUNTERS), 1.2 + 1.6 * len(LINK_COUNTERS))
    for ax, name in zip(axes, LINK_COUNTERS):
        v = [r.get(name) or 0 for r in rows]
        ax.plot(x, v, "o-", ms=4, lw=0.8, label=LINK_LABELS[name] + (" (none)" if not any(v) else ""))
        ax.set_ylim(-0.05 * max(1, max(v)), max(1, max(v)) * 1.1)
        ax.set_ylabel(LINK_LABELS[name] + "\nper pass")
        ax.grid(alpha=0.3)
        legend(ax)
    _time_axis(axes[-1], dates)
    return png(fig)


def _h(x) -> str:
    """Text for the page, escaped (a log's name is untrusted input)."""
    import html

    return html.escape("" if x is None else str(x), quote=True)


def _n(x, digits: int = 6) -> str:
    """A number for the page (``gse.reporting.terminal.number``), "—" when missing."""
    from gse.reporting.terminal import number

    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else _h(number(x, digits))


def _verdict_table(rows: list[dict], out: Path) -> str:
    from gse.reporting.report import badge, verdict_class

    head = ("<tr><th>#</th><th>log</th><th>start (UTC)</th><th>duration [s]</th><th>verdict</th><th>exit</th>"
            "<th>flags (first raise, payload time)</th><th>reasons / error</th><th>lost</th><th>CRC</th>"
            "<th>skipped [bytes]</th><th>outputs</th></tr>")
    body = []
    for k, r in enumerate(rows, 1):
        v = str(r.get("verdict"))
        outputs = ""
        if r.get("dir"):
            d = r["dir"]
            has_report = (out / d / "report.html").is_file()
            outputs = (f"<a href='{_h(d)}/report.html'>report</a> · " if has_report else "") + \
                f"<a href='{_h(d)}/summary.json'>summary</a>" + (" (reused)" if r.get("reused") else "")
        why = r.get("error") or r.get("verdict_reasons") or ""
        body.append(
            f"<tr><td class='num'>{k}</td><td title='{_h(r.get('path'))}'>{_h(r.get('name'))}</td>"
            f"<td>{_h(r.get('start_utc') or '—')}</td><td class='num'>{_n(r.get('duration_s'), 5)}</td>"
            f"<td>{badge(v, verdict_class(v), small=True)}</td><td class='num'>{_n(r.get('exit_code'))}</td>"
            f"<td>{_h(r.get('flags') or '')}</td><td>{_h(why)}</td>"
            f"<td class='num'>{_n(r.get('lost_packets'))}</td><td class='num'>{_n(r.get('crc_failures'))}</td>"
            f"<td class='num'>{_n(r.get('bytes_skipped'))}</td><td>{outputs}</td></tr>")
    return "<table>" + head + "".join(body) + "</table>"


def _unplotted(rows: list[dict]) -> str:
    n = sum(1 for r in rows if not isinstance(r.get("start_unix_s"), float))
    if not n or n == len(rows):
        return ""
    return (f"<p class='note'>{n} of {len(rows)} logs have no telemetry time (no telemetry decoded, or not "
            "analysed) and are left out of the trend plots below.</p>")


def write_report(rows: list[dict], totals: dict, out_html: str | os.PathLike, out: Path) -> Path:
    """``campaign.html``: the totals, the verdict table (one row per log, in time order, linked to each log's
    report) and the trend plots across passes (end-of-pass bias per axis onboard vs reference and the parity
    offset; verdicts and flag raises per pass; link counters per pass). Self-contained (PNG data URIs)."""
    from gse.reporting.report import CSS, badge, image, safe_plot

    if totals["fail"] or totals["error"]:
        head, cls = "FAIL", "fail"
    elif totals["inconclusive"]:
        head, cls = "INCONCLUSIVE", "inconclusive"
    else:
        head, cls = "PASS", "pass"
    counts = ", ".join(f"{totals[k]} {k}" for k in ("pass", "fail", "inconclusive", "error"))
    parts = ["<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>",
             "<meta name='viewport' content='width=device-width,initial-scale=1'>",
             f"<title>gse campaign: {_h(head)} ({_h(counts)})</title><style>{CSS}</style></head><body>",
             "<h1>gse campaign report</h1>",
             f"<p>{badge(head, cls)}</p>",
             f"<p>{totals['logs']} logs: {_h(counts)}; {totals['reused']} reused, {totals['analysed']} analysed.</p>",
             "<h2>Verdicts</h2>", _verdict_table(rows, out),
             _unplotted(rows),
             "<h2>Bias at the end of each pass</h2>",
             "<p class='note'>The last onboard estimate of each pass and the reference estimate at the same payload "
             "time (the first payload of a log with several), and the parity residual's tracked offset.</p>",
             image(safe_plot(_plot_bias, rows), "bias per axis, onboard vs reference, per pass",
                  "no pass has an onboard or reference estimate"),
             "<h2>Verdicts and flags per pass</h2>",
             image(safe_plot(_plot_flags, rows), "verdict and flag raises per pass", "no pass was analysed"),
             "<h2>Link quality per pass</h2>",
             image(safe_plot(_plot_link, rows), "link counters per pass", "no pass was analysed"),
             "<p class='note'>The table: campaign.parquet, campaign.csv, campaign.json beside this page; each log's "
             "outputs under logs/. How to read it: docs/user-guide.md, gse campaign.</p></body></html>"]
    p = Path(out_html)
    p.write_text("\n".join(parts), encoding="utf-8")
    return p


# ---------------------------------------------------------------------------------------------------- terminal
def print_campaign(res: CampaignResult, c=None) -> None:
    """The end lines: totals, one line per log that did not pass (at most ``MAX_LINES``), the outputs."""
    from rich.markup import escape

    from gse.reporting.terminal import VERDICT_STYLE, console

    c = c or console()
    t = res.totals
    counts = ", ".join(f"[{VERDICT_STYLE.get(k, 'bold')}]{t[k]} {k}[/]" for k in ("pass", "fail", "inconclusive"))
    counts += f", [{'bold red' if t['error'] else 'bold'}]{t['error']} error[/]"
    ran = ""
    if res.cluster.get("tasks"):
        n = res.cluster.get("workers")
        ran = f" on {n} worker{'s' if n != 1 else ''} in {res.cluster.get('wall_s', 0):.1f} s"
    c.print(f"campaign {t['logs']} logs: {counts}; {t['reused']} reused, {t['analysed']} analysed{ran}")
    bad = [r for r in res.rows if r.get("verdict") != "pass"]
    for r in bad[:MAX_LINES]:
        v = str(r.get("verdict"))
        what = r.get("error") or "; ".join(x for x in (r.get("flags"), r.get("verdict_reasons")) if x) or ""
        c.print(f"  [{VERDICT_STYLE.get(v, 'bold red')}]{escape(v)}[/] {escape(str(r.get('path')))}"
                + (f": {escape(what[:300])}" if what else ""))
    if len(bad) > MAX_LINES:
        c.print(f"  … and {len(bad) - MAX_LINES} more (campaign.csv)")
    p = res.paths
    c.print(f"outputs: {escape(p['html'])}, {escape(p['parquet'])}, {escape(p['csv'])}, {escape(p['json'])}, "
            f"{escape(p['logs'])}/")


# ---------------------------------------------------------------------------------------------------- command line
def add_parser(subparsers) -> None:
    """Register ``gse campaign`` on the ``gse`` sub-command parser."""
    p = subparsers.add_parser(
        "campaign",
        help="analyse a whole archive of logs on a Dask cluster: campaign table and trend report",
        description="Analyse every log (.tlog, candump .log, .asc, .blf, gse .mcap; files, globs, directories "
        "searched recursively) exactly as gse analyze does, one Dask task per log, on a local cluster of worker "
        "processes or the cluster at --scheduler. Each log's outputs go to DIR/logs/<stem>-<key>/ (key: the "
        "log's content, the station version and the configuration), so a re-run into the same DIR analyses only "
        "new or changed logs. Writes the campaign table (DIR/campaign.parquet, .csv, .json: one row per log) and "
        "DIR/campaign.html (verdict table, trends across passes).",
        epilog="Example: gse campaign archive/ --out out/campaign --workers 2   (exit 0 all pass, 1 a log failed or "
        "could not be analysed, 3 none failed but some were inconclusive, 2 bad usage)",
    )
    p.add_argument("logs", nargs="+", metavar="LOG", help="log files, directories (searched recursively) or globs")
    p.add_argument("--out", required=True, help="campaign directory (empty, an earlier campaign's, or --force)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="the Dask scheduler of a running cluster "
                   "(tcp://HOST:PORT); default: a local cluster")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes of the local cluster (default: the cores)")
    p.add_argument("--config", help="station configuration TOML for every log (as gse analyze --config; a gse "
                   ".mcap log is otherwise analysed with its recorded configuration)")
    p.add_argument("--force", action="store_true", help="write into a non-empty directory that is no campaign's")
    p.add_argument("--no-report", action="store_true", help="no report.html per log (campaign.html is written)")
    p.add_argument("--signing-key-file", help="MAVLink 2 signing key file for every log (or GSE_SIGNING_KEY); it "
                   "travels to the workers with each task")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no end lines")
    p.set_defaults(func=run)


def run(args) -> int:
    """``gse campaign``: the campaign's exit code; bad usage raises the command line's UsageError (exit 2)."""
    from gse.cli.commands import UsageError, signing_key

    key = signing_key(args)
    try:
        res = run_campaign(args.logs, args.out, config_path=args.config, scheduler=args.scheduler,
                           workers=args.workers, force=args.force, quiet=args.quiet,
                           write_report=not args.no_report, signing_key=key)
    except CampaignError as e:
        raise UsageError(str(e)) from None
    if not args.quiet:
        print_campaign(res)
    return res.exit_code
