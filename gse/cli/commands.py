"""The ``gse`` command line. Exit codes: 0 pass, 1 fail, 2 bad usage or unreadable input (one-line reason),
3 inconclusive (the run did not test the payload: ``gse.station.verdict``)."""

from __future__ import annotations

import argparse
import sys

from gse.reporting.terminal import interactive, print_expectation, print_montecarlo, print_replay_check, print_run

from gse.station.verdict import EXIT_FAIL, EXIT_INCONCLUSIVE, EXIT_PASS, EXIT_USAGE  # noqa: F401


class UsageError(Exception):
    """Bad usage or unreadable input: printed as one line, exit code 2."""


def _check_ci_reports(args) -> None:
    """``--junit`` / ``--ctrf``: refuse an unusable path before the run starts (``ci_report.check_report_paths``)."""
    if getattr(args, "junit", None) or getattr(args, "ctrf", None):
        from gse.reporting.ci_report import ReportPathError, check_report_paths

        try:
            check_report_paths({"junit": args.junit, "ctrf": args.ctrf}, args.out, args.force)
        except ReportPathError as e:
            raise UsageError(str(e)) from None


def _ci_reports(args, res, command: str) -> int:
    """Write ``--junit`` / ``--ctrf`` from the finished run's summary; returns the run's exit code (2 instead of 0
    when a report could not be written)."""
    if getattr(args, "junit", None) or getattr(args, "ctrf", None):
        from gse.reporting.ci_report import write_reports

        try:
            write_reports(res.summary, junit=args.junit, ctrf=args.ctrf, command=command, force=args.force)
        except OSError as e:
            print(f"gse {command}: error: CI report not written: {e}", file=sys.stderr)
            return res.exit_code or EXIT_USAGE
    return res.exit_code


def _cmd_montecarlo(args) -> int:
    from replay import montecarlo as mc
    from replay.montecarlo_plots import write_plots, write_sweep_plot
    from replay.scenario import ScenarioError, load_scenario

    from gse.cli.outputs import OutputExistsError, prepare_out_dir, write_json

    if args.runs < 1:
        raise UsageError("--runs must be at least 1")
    if args.chunk is not None and args.chunk < 1:
        raise UsageError("--chunk must be at least 1")
    if args.workers is not None and args.workers < 1:
        raise UsageError("--workers must be at least 1")
    try:
        scn = load_scenario(args.scenario)
        axes = (mc.parse_sweep(args.sweep) if args.sweep
                else mc.load_sweep_file(args.sweep_file) if args.sweep_file else None)
        points = mc.sweep_points(axes) if axes else [{}]
        scenarios = [mc.scenario_with(scn, p) for p in points]
    except (ScenarioError, OSError) as e:
        raise UsageError(str(e)) from None
    try:
        out = prepare_out_dir(args.out, args.force)
    except OutputExistsError as e:
        raise UsageError(str(e)) from None
    chunk = args.chunk or mc.CHUNK_RUNS
    plans = [mc.plan_study(s, args.runs, args.seed, chunk) for s in scenarios]

    if args.workers or args.scheduler:
        from replay.montecarlo_dask import ClusterError, connect, describe, run_plans

        try:
            with connect(workers=args.workers, scheduler=args.scheduler) as client:
                if not args.quiet:
                    print(f"gse montecarlo: {describe(client)}", file=sys.stderr, flush=True)
                results = run_plans(client, plans, progress_bar=not args.quiet and interactive())
        except ClusterError as e:
            raise UsageError(str(e)) from None
    else:
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        with Progress(TextColumn("[bold]montecarlo[/] " + scn.name), BarColumn(),
                      TextColumn("{task.percentage:>3.0f}%"), TimeRemainingColumn(), transient=True,
                      disable=args.quiet or not interactive()) as bar:
            task = bar.add_task("runs", total=1)
            results = mc.run_plans(plans, lambda k, K: bar.update(task, total=K, completed=k))

    dirs = [out] if axes is None else [out / "points" / str(i) for i in range(len(points))]
    summaries = []
    for values, res, d in zip(points, results, dirs):
        d.mkdir(parents=True, exist_ok=True)
        summary = res.summary
        lo, hi = summary["nees_bounds_95"]
        checks = {
            "nees_in_bounds": lo <= summary["nees_mean"] <= hi,
        }
        summary["checks"] = checks
        summary["verdict"] = "pass" if all(checks.values()) else "fail"
        if axes is not None:
            summary["sweep_point"] = values
        plots = [] if args.no_plots else write_plots(res, d)
        summary["outputs"] = {"summary": str(d / "summary.json"), "plots": [str(p) for p in plots]}
        write_json(d / "summary.json", summary)
        summaries.append(summary)
    if axes is None:
        if not args.quiet:
            print_montecarlo(summaries[0])
        return EXIT_PASS if summaries[0]["verdict"] == "pass" else EXIT_FAIL

    sweep = mc.sweep_summary(axes, points, summaries, [d.relative_to(out).as_posix() for d in dirs])
    plot = None if args.no_plots else write_sweep_plot(sweep, out / "sweep.png")
    sweep["outputs"] = {"sweep": str(out / "sweep.json"), "plot": str(plot) if plot else None}
    write_json(out / "sweep.json", sweep)
    if not args.quiet:
        _print_sweep(sweep)
    return EXIT_PASS if sweep["verdict"] == "pass" else EXIT_FAIL


def _print_sweep(sweep: dict) -> None:
    """One row per sweep point: its values, the steady errors pooled over the axes against Farrenkopf's, the NEES."""
    from rich.markup import escape
    from rich.table import Table

    from gse.reporting.terminal import console

    t = Table(title=escape(f"Monte Carlo sweep: {sweep['scenario']} — {len(sweep['points'])} points × "
                           f"{sweep['runs']} runs (seed {sweep['seed']})"))
    for k in sweep["keys"]:
        t.add_column(escape(k))
    for label in ("attitude RMS [deg]", "Farrenkopf [deg]", "bias RMS [deg/s]", "Farrenkopf [deg/s]", "NEES",
                  "verdict"):
        t.add_column(escape(label), justify="right")
    for r in sweep["points"]:
        t.add_row(*[escape(str(r["values"][k])) for k in sweep["keys"]],
                  f"{r['attitude_rms_pooled_deg']:.3f}", f"{r['farrenkopf_attitude_pooled_deg']:.3f}",
                  f"{r['bias_rms_pooled_dps']:.4f}", f"{r['farrenkopf_bias_pooled_dps']:.4f}",
                  f"{r['nees_mean']:.3f}", escape(str(r["verdict"])))
    c = console()
    c.print(t)
    lo, hi = sweep["points"][0]["nees_bounds_95"]
    c.print(f"NEES (6 dof) 95 % bounds [{lo:.3f}, {hi:.3f}]   sweep verdict {escape(sweep['verdict'])}")
def signing_key(args):
    """The MAVLink signing key from ``--signing-key-file`` or the ``GSE_SIGNING_KEY`` environment variable (hex);
    never from a visible command-line argument, never printed."""
    import os

    from decoders.mavlink import load_signing_key

    src = getattr(args, "signing_key_file", None) or os.environ.get("GSE_SIGNING_KEY")
    if not src:
        return None
    try:
        return load_signing_key(src)
    except (ValueError, OSError) as e:
        msg = str(e)
        raise UsageError(msg if msg.startswith("signing key") else f"signing key: {msg}") from None


def _station_config(args, recorded: dict | None = None):
    from gse.station.config import ConfigError, StationConfig, load_config

    try:
        if args.config:
            return load_config(args.config)
        if recorded is not None:
            return StationConfig.from_json(recorded, where="recorded configuration")
        return load_config(None)
    except ConfigError as e:
        raise UsageError(str(e)) from None


def _live_stream(args):
    """``--foxglove [HOST:]PORT``: the run's live Foxglove WebSocket stream (``gse.reporting.foxglove_live``), started now so
    a client can connect before the data flows; None without the option."""
    if getattr(args, "foxglove", None) is None:
        return None
    from gse.reporting.foxglove_live import LiveStreamError, start

    try:
        live = start(args.foxglove)
    except LiveStreamError as e:
        raise UsageError(str(e)) from None
    print(f"gse {args.command}: Foxglove live stream on {live.url} (open connection > Foxglove WebSocket)",
          file=sys.stderr, flush=True)
    return live


def open_input(path: str, config, signing_key=None):
    """A recorded file as a Source: ``.mcap`` (its raw channel), ``.tlog``, ``.log``/``.asc``/``.blf``."""
    from decoders.links import open_source
    from decoders.source import SourceError

    from gse.recording.mcap_source import open_mcap

    try:
        if path.lower().endswith(".mcap"):
            return open_mcap(path, limits=config.limits(), signing_key=signing_key)
        return open_source(path, limits=config.limits(), signing_key=signing_key)
    except SourceError as e:
        raise UsageError(str(e)) from None


def recorded_config(path: str) -> dict | None:
    """The station configuration stored in a gse MCAP log's metadata, if any."""
    import json

    from gse.recording.logread import read_metadata

    try:
        meta = read_metadata(path)
    except Exception:  # noqa: BLE001 - a damaged log has no usable metadata; decoding still proceeds
        return None
    js = meta.get("gse.config", {}).get("json")
    if not js:
        return None
    try:
        return json.loads(js)
    except ValueError:
        raise UsageError(f"{path}: the recorded station configuration (gse.station.config) is not valid JSON; "
                         "give --config to analyse it with an explicit configuration") from None


def analysis_config(path: str, config_path: str | None):
    """The station configuration ``gse analyze`` runs ``path`` with: ``--config``'s file, else a gse ``.mcap`` log's
    recorded configuration, else the defaults. ``UsageError`` for a bad file or recorded configuration."""
    from types import SimpleNamespace

    recorded = recorded_config(path) if path.lower().endswith(".mcap") and not config_path else None
    return _station_config(SimpleNamespace(config=config_path), recorded)


def analyze_file(path: str, out, config, *, signing_key=None, force: bool = False, on_item=None,
                 write_report: bool = True, block: bool = True, chunk_interval_s: float | None = None):
    """One recorded log through the station into ``out`` (run.mcap, summary.json, report.html): what ``gse analyze``
    does, and each task of ``gse campaign``. ``config``: ``analysis_config``'s. Returns the ``RunResult``;
    ``UsageError`` for an unreadable input or an existing output without ``force``."""
    from gse.cli.outputs import OutputExistsError
    from gse.cli.run import run_station

    source = open_input(path, config, signing_key)
    try:
        return run_station(source, out, config, force=force, source_desc=path, on_item=on_item,
                           write_report=write_report, block=block, chunk_interval_s=chunk_interval_s)
    except OutputExistsError as e:
        source.close()
        raise UsageError(str(e)) from None


def _cmd_analyze(args) -> int:
    import os

    from decoders.bulk_sources import SampleBlock
    from rich.progress import BarColumn, Progress, TextColumn

    path = args.file
    _check_ci_reports(args)
    config = analysis_config(path, args.config)
    key = signing_key(args)
    size = os.path.getsize(path) if os.path.isfile(path) else 0
    with Progress(TextColumn("[bold]analyze[/] {task.description}"), BarColumn(),
                  TextColumn("{task.fields[n]} raw units"), transient=True,
                  disable=args.quiet or not interactive()) as bar:
        task = bar.add_task(os.path.basename(path), total=None, n=0)
        tick = [0]

        def on_item(station, item):
            tick[0] += 1
            if item is None or isinstance(item, SampleBlock) or tick[0] % 2000 == 0:
                done = station.link_stats.bytes_in
                bar.update(task, n=station.raw_units, total=size or None, completed=min(done, size))

        res = analyze_file(path, args.out, config, signing_key=key, force=args.force, on_item=on_item,
                           write_report=not args.no_report, block=not args.per_item,
                           chunk_interval_s=args.chunk_interval)
    if not args.quiet:
        print_run(res.summary)
    return _ci_reports(args, res, "analyze")


def _cmd_live(args) -> int:
    from decoders.links import open_source
    from decoders.source import SourceError

    from gse.reporting.live_display import LiveDisplay
    from gse.cli.outputs import OutputExistsError, prepare_out_dir
    from gse.cli.run import run_station

    config = _station_config(args)
    _check_ci_reports(args)
    try:
        prepare_out_dir(args.out, args.force)
    except OutputExistsError as e:
        raise UsageError(str(e)) from None
    try:
        source = open_source(args.link, limits=config.limits(), signing_key=signing_key(args))
    except SourceError as e:
        raise UsageError(str(e)) from None
    try:
        live = _live_stream(args)
    except UsageError:
        source.close()
        raise
    display = LiveDisplay(f"gse live {args.link}", enabled=not args.quiet)
    on_item = display.update
    stim = None
    if args.stimulus:
        stim, on_item = _hil_stimulus(args, source, display.update)
    def stop_stimulus():
        if stim is not None:  # before the link closes: a stimulus sent on a closed link would be an error
            stim.stop_event.set()
            stim.join(timeout=2)

    def post(summary, paths):
        if stim is not None:
            summary["stimulus"] = {"scenario": args.stimulus, "sent": stim.sent, "scheduled": stim.scheduled,
                                   "error": repr(stim.error) if stim.error else None}

    try:
        with display:
            ready = lambda: print(f"gse live: receiving on {args.link}; Ctrl-C ends the run", file=sys.stderr,  # noqa: E731
                                  flush=True)
            res = run_station(source, args.out, config, force=True, source_desc=args.link, stop_is_end=True,
                              on_ready=ready,
                              duration_s=args.duration, on_item=on_item, on_event=display.event,
                              write_report=not args.no_report, post=post, live=live, on_stop=stop_stimulus)
    finally:
        stop_stimulus()  # (run_station did, unless it failed before it ran)
        if live is not None:
            live.stop()
    if not args.quiet:
        print_run(res.summary)
    return _ci_reports(args, res, "live")


def parse_speed(text: str) -> float:
    """``--speed``'s argument type: a factor > 0 of real time, or ``max`` (infinity)."""
    import math

    if text.lower() == "max":
        return math.inf
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0 or 'max', got {text!r}") from None
    if not v > 0 or v != v:
        raise argparse.ArgumentTypeError(f"expected a number > 0 or 'max', got {text!r}")
    return v


def _cmd_replay(args) -> int:
    from decoders.source import SourceError
    from replay.scenario import ScenarioError, load_scenario

    from gse.station.config import ConfigError
    from gse.cli.outputs import OutputExistsError

    target = args.target
    _check_ci_reports(args)
    key = signing_key(args)
    if target.lower().endswith(".mcap"):
        from replay.logreplay import replay_log

        config = _station_config(args) if args.config else None
        live = _live_stream(args)
        try:
            res = replay_log(target, args.out, force=args.force, config=config, signing_key=key,
                             write_report=not args.no_report, live=live)
        except (OutputExistsError, SourceError) as e:
            raise UsageError(str(e)) from None
        finally:
            if live is not None:
                live.stop()
        if not args.quiet:
            print_run(res.summary)
            print_replay_check(res.summary)
        return _ci_reports(args, res, "replay")
    from replay.session import replay_scenario

    live = _live_stream(args)
    try:
        scn = load_scenario(target)
        res = replay_scenario(scn, args.out, link=args.link, speed=args.speed, seed=args.seed, force=args.force,
                              config_path=args.config,
                              signing_key=key, write_report=not args.no_report, live=live)
    except (ScenarioError, ConfigError, OutputExistsError, SourceError, OSError) as e:
        raise UsageError(str(e)) from None
    finally:
        if live is not None:
            live.stop()
    if not args.quiet:
        print_run(res.summary)
        print_expectation(res.summary)
    return _ci_reports(args, res, "replay")


DEFAULT_SCENARIO = "spin_40rpm"
FOXGLOVE_HELP = ("serve the run live over the Foxglove WebSocket protocol on ws://HOST:PORT (HOST default "
                 "127.0.0.1; PORT 0: any free port): the topics, schemas and messages of run.mcap (docs/foxglove.md)")


def _hil_stimulus(args, source, on_item):
    """HIL: a Stimulator sending the scenario's ACS attitudes in real time, time-tagged in the payload's clock
    (the offset is learned from the payload's first telemetry)."""
    import time

    from decoders.links import has_peer
    from replay.runner import Pacer, Stimulator
    from replay.scenario import ScenarioError, load_scenario

    try:
        scn = load_scenario(args.stimulus)
    except (ScenarioError, OSError) as e:
        raise UsageError(str(e)) from None
    pacer = Pacer(1.0)
    offset = [None]

    def learn(station, item):
        # scenario time 0 is the payload time of the first telemetry heard; it then runs in real time
        if offset[0] is None and hasattr(item, "first_sample"):  # a batch of the block path
            first = item.first_sample()
            if first is not None:
                rx_ns, t = first
                pacer.start = time.monotonic() - max(0.0, (time.time_ns() - rx_ns) * 1e-9)
                offset[0] = t
        elif offset[0] is None and item is not None:
            for s in item.samples:
                t = getattr(s, "time_us", None)
                if t is not None:
                    # anchor at the time the unit was received, not after the station has processed it
                    waited = max(0.0, (time.time_ns() - item.rx_time_ns) * 1e-9) if item.rx_time_ns else 0.0
                    pacer.start = time.monotonic() - waited
                    offset[0] = t
                    break
        on_item(station, item)

    stim = Stimulator(scn, source.send, source.transport, seed=args.seed if args.seed is not None else scn.seed,
                      pacer=pacer, signing_key=signing_key(args), offset_us=lambda: offset[0],
                      can_send=has_peer(source))
    stim.start()
    return stim, learn


def _add_common(p, config=True):
    p.add_argument("--out", required=True, help="output directory (must be empty unless --force)")
    p.add_argument("--force", action="store_true", help="write into a non-empty output directory")
    if config:
        p.add_argument("--config", help="station configuration TOML ([payload], [station], [monitor])")
    p.add_argument("--signing-key-file", help="MAVLink 2 signing key file (32 bytes, or 64 hex digits); or set "
                   "GSE_SIGNING_KEY to the hex key")
    p.add_argument("--no-report", action="store_true", help="skip report.html")
    p.add_argument("--quiet", action="store_true", help="no progress or display")
    p.add_argument("--junit", metavar="FILE", help="also write a JUnit XML report of the run (verdict, each flag, "
                   "expectation or log check: docs/ci.md); an existing FILE is refused unless --force")
    p.add_argument("--ctrf", metavar="FILE", help="also write a CTRF JSON report (https://ctrf.io) of the same "
                   "cases; an existing FILE is refused unless --force")



def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="gse",
        description="Ground test station for the tetrahedral MEMS-gyro attitude payload: decode telemetry, run the "
        "reference MEKF, flag divergence, record MCAP, replay.",
        epilog="Exit codes: 0 pass, 1 fail, 2 bad usage or unreadable input, 3 inconclusive (the run did not test "
        "the payload: no telemetry, interrupted, reference degraded; the reasons are printed and in summary.json).",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    mc = sub.add_parser(
        "montecarlo",
        help="reproduce the seed paper's Monte Carlo study on a scenario",
        description="Run N Monte Carlo runs of a scenario through the reference MEKF (vectorised over runs) and "
        "write summary.json and plots (bias error, quaternion error, attitude error, NEES). The runs go in "
        "fixed-size chunks with their own seeds (numpy SeedSequence(seed).spawn), in this process or as Dask tasks "
        "(--workers, --scheduler): the summary is the same bit for bit wherever the chunks run. A sweep runs the "
        "study at every point of a parameter grid: one summary per point, sweep.json and sweep.png. Exit 0 when "
        "the filter is consistent (NEES inside its 95 %% bounds; for a sweep at every point), 1 otherwise.",
        epilog="Examples: gse montecarlo static --runs 100 --out out/static   |   gse montecarlo static --runs 100000 "
        "--workers 2 --out out/big   |   gse montecarlo static --sweep gyro.noise_dps=1,2,3,5 --out out/sweep",
    )
    mc.add_argument("scenario", nargs="?", default="static",
                    help="scenario file or bundled name (default: static)")
    mc.add_argument("--runs", type=int, default=100, help="number of runs (default 100; per point of a sweep)")
    mc.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    mc.add_argument("--chunk", type=int, default=None, metavar="RUNS",
                    help="runs per chunk (default 2000); part of the study, like the seed: the same seed and chunk "
                    "size give the same summary on any number of workers")
    where = mc.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, default=None, metavar="N",
                       help="run the chunks on a Dask LocalCluster of N single-threaded worker processes")
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="run the chunks on the running Dask cluster at ADDRESS (tcp://HOST:PORT)")
    sweep = mc.add_mutually_exclusive_group()
    sweep.add_argument("--sweep", action="append", metavar="KEY=V1,V2,...",
                       help="sweep a scenario key (a dotted path into its TOML tables, with its unit suffix: "
                       "gyro.noise_dps=1,2,3,5); repeated: the grid of every combination")
    sweep.add_argument("--sweep-file", metavar="FILE",
                       help="a TOML file of keys and lists of values (gyro.noise_dps = [1, 2, 3]); several keys: "
                       "the grid of every combination")
    mc.add_argument("--out", required=True, help="output directory (must be empty unless --force)")
    mc.add_argument("--force", action="store_true", help="write into a non-empty output directory")
    mc.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    mc.add_argument("--quiet", action="store_true", help="no progress bar or table")
    mc.set_defaults(func=_cmd_montecarlo)

    an = sub.add_parser(
        "analyze",
        help="analyse a recorded log (.tlog, .log/.asc/.blf, .mcap)",
        description="Decode a recorded log, re-run the reference MEKF on the payload's own inputs, compare with the "
        "onboard estimate, and write run.mcap, summary.json and report.html. For a gse .mcap log the raw packets "
        "are decoded again and the recorded station configuration is used unless --config is given.",
        epilog="Example: gse analyze pass.tlog --out out/pass   (exit 0 pass, 1 fail, 2 bad usage/input)",
    )
    an.add_argument("file", help="recorded log: .tlog, candump .log, .asc, .blf, or a gse .mcap")
    an.add_argument("--chunk-interval", type=float, default=None, metavar="S",
                    help="log time an MCAP chunk of run.mcap may span (default 60 s for a file; chunks also close "
                         "at 1 MiB)")
    an.add_argument("--per-item", action="store_true",
                    help="run every raw unit through the per-item station (the reference the compiled block path "
                         "is checked against; the same results, slower)")
    _add_common(an)
    an.set_defaults(func=_cmd_analyze)

    from decoders.links import describe_links

    lv = sub.add_parser(
        "live",
        help="monitor a live MAVLink or CAN link",
        description="Receive payload telemetry on a live link, monitor it with a live terminal display, and record "
        "run.mcap, summary.json and report.html. Ctrl-C finishes the MCAP and the summary cleanly.",
        epilog="Links:\n" + describe_links() + "\n\nExample: gse live udpin:127.0.0.1:14550 --out out/bench "
        "--duration 600",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    lv.add_argument("link", help="connection string (see below)")
    lv.add_argument("--duration", type=float, default=None, help="stop after this many seconds (wall clock)")
    lv.add_argument("--stimulus", metavar="SCENARIO",
                    help="HIL: play the ACS and send this scenario's attitude stimulus to the payload over the link")
    lv.add_argument("--seed", type=int, default=None, help="seed of the stimulus' ACS noise (default: scenario's)")
    lv.add_argument("--foxglove", metavar="[HOST:]PORT", help=FOXGLOVE_HELP)
    _add_common(lv)
    lv.set_defaults(func=_cmd_live)

    rp = sub.add_parser(
        "replay",
        help="run a scenario against a simulated payload over a real link, or re-run a recorded MCAP log",
        description="SCENARIO (a path or a bundled name): a simulated payload speaks the chosen real link (UDP or "
        "TCP on 127.0.0.1, a pty serial pair, python-can's virtual CAN bus) while the station plays the ACS, "
        "decodes, monitors and records; exit 0 when the verdict and flags match the scenario's [expect], 1 when "
        "not. LOG.mcap: decode the log's raw packets again, re-run reference and monitor with the recorded "
        "configuration, and compare with the recorded verdict and reference estimates; exit 0 when it passes and "
        "reproduces the log, 1 otherwise.",
        epilog=f"Bundled scenarios: {', '.join(bundled_names())}.\nExamples: gse replay --out out/demo   |   "
        "gse replay gyro_stuck --link can --out out/stuck   |   gse replay out/demo/run.mcap --out out/check",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    rp.add_argument("target", nargs="?", default=DEFAULT_SCENARIO,
                    help=f"scenario (path or bundled name) or a .mcap log (default: {DEFAULT_SCENARIO})")
    rp.add_argument("--link", choices=("udp", "tcp", "serial", "can"), default="udp", help="link (default udp)")
    rp.add_argument("--speed", type=parse_speed, default=parse_speed("max"),
                    help="payload time per wall time: a number (1 = real time) or 'max' (default)")
    rp.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    rp.add_argument("--foxglove", metavar="[HOST:]PORT", help=FOXGLOVE_HELP)
    _add_common(rp)
    rp.set_defaults(func=_cmd_replay)
    from gse.cli.recover import add_parser as _add_recover; _add_recover(sub)
    from gse.cli.campaign import add_parser as _add_campaign; _add_campaign(sub)
    from replay.standalone import add_parser as _add_simulate; _add_simulate(sub)
    from replay.examples import add_parser as _add_example; _add_example(sub)
    return p


def bundled_names() -> list[str]:
    """The bundled scenarios' names for help texts ([] if they cannot be listed)."""
    try:
        from replay.scenario import bundled_scenarios

        return bundled_scenarios()
    except Exception:  # noqa: BLE001 - help text only
        return []


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command in ("analyze", "live", "replay"):
            from gse.cli.startup import prepare

            # everything compiled (or loaded from the cache) before any link opens or a stimulus clock starts
            prepare(quiet=args.quiet)
        return args.func(args)
    except UsageError as e:
        print(f"gse {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"gse {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
