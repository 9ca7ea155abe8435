"""The ``gse`` command line. Exit codes: 0 pass, 1 fail, 2 bad usage or unreadable input (one-line reason)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

EXIT_PASS, EXIT_FAIL, EXIT_USAGE = 0, 1, 2


class UsageError(Exception):
    """Bad usage or unreadable input: printed as one line, exit code 2."""


def _cmd_montecarlo(args) -> int:
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from replay.montecarlo import run_study
    from replay.montecarlo_plots import write_plots
    from replay.scenario import ScenarioError, load_scenario

    from .outputs import OutputExistsError, prepare_out_dir, write_json

    if args.runs < 1:
        raise UsageError("--runs must be at least 1")
    try:
        scn = load_scenario(args.scenario)
    except (ScenarioError, OSError) as e:
        raise UsageError(str(e)) from None
    try:
        out = prepare_out_dir(args.out, args.force)
    except OutputExistsError as e:
        raise UsageError(str(e)) from None

    with Progress(TextColumn("[bold]montecarlo[/] " + scn.name), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
                  TimeRemainingColumn(), transient=True, disable=args.quiet) as bar:
        task = bar.add_task("runs", total=1)

        def progress(k, K):
            bar.update(task, total=K, completed=k)

        res = run_study(scn, args.runs, seed=args.seed, progress=progress)
    summary = res.summary
    lo, hi = summary["nees_bounds_95"]
    checks = {
        "nees_in_bounds": lo <= summary["nees_mean"] <= hi,
    }
    summary["checks"] = checks
    summary["verdict"] = "pass" if all(checks.values()) else "fail"
    plots = [] if args.no_plots else write_plots(res, out)
    summary["outputs"] = {"summary": str(out / "summary.json"), "plots": [str(p) for p in plots]}
    write_json(out / "summary.json", summary)
    if not args.quiet:
        _print_montecarlo(summary)
    return EXIT_PASS if summary["verdict"] == "pass" else EXIT_FAIL


def _print_montecarlo(s: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    c = Console()
    t = Table(title=f"Monte Carlo: {s['scenario']} — {s['runs']} runs × {s['duration_s']:g} s (seed {s['seed']})")
    t.add_column("quantity")
    for ax in "xyz":
        t.add_column(ax, justify="right")
    f = lambda v, n=3: [f"{x:.{n}f}" for x in v]  # noqa: E731
    t.add_row("attitude RMS after update [deg]", *f(s["attitude_rms_deg"]))
    t.add_row("Farrenkopf σ after update [deg]", *f(s["farrenkopf_attitude_deg"]))
    t.add_row("dlqe σ after update [deg]", *f(s["dlqe_attitude_deg"]))
    t.add_row("bias RMS [deg/s]", *f(s["bias_rms_dps"], 4))
    t.add_row("Farrenkopf bias σ [deg/s]", *f(s["farrenkopf_bias_dps"], 4))
    c.print(t)
    lo, hi = s["nees_bounds_95"]
    c.print(f"NEES (6 dof, second half) {s['nees_mean']:.3f}  95 % bounds [{lo:.3f}, {hi:.3f}]   "
            f"convergence {s['convergence_time_s']:.1f} s   verdict [bold]{s['verdict']}[/]")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="gse",
        description="Ground test station for the tetrahedral MEMS-gyro attitude payload: decode telemetry, run the "
        "reference MEKF, flag divergence, record MCAP, replay.",
        epilog="Exit codes: 0 pass, 1 fail, 2 bad usage or unreadable input.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    mc = sub.add_parser(
        "montecarlo",
        help="reproduce the seed paper's Monte Carlo study on a scenario",
        description="Run N Monte Carlo runs of a scenario through the reference MEKF (vectorised over runs) and "
        "write summary.json and plots (bias error, quaternion error, attitude error, NEES). Exit 0 when the "
        "filter is consistent (NEES inside its 95 % bounds), 1 otherwise.",
        epilog="Example: gse montecarlo static --runs 100 --out out/static",
    )
    mc.add_argument("scenario", nargs="?", default="static",
                    help="scenario file or bundled name (default: static)")
    mc.add_argument("--runs", type=int, default=100, help="number of runs (default 100)")
    mc.add_argument("--seed", type=int, default=None, help="random seed (default: the scenario's)")
    mc.add_argument("--out", required=True, help="output directory (must be empty unless --force)")
    mc.add_argument("--force", action="store_true", help="write into a non-empty output directory")
    mc.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    mc.add_argument("--quiet", action="store_true", help="no progress bar or table")
    mc.set_defaults(func=_cmd_montecarlo)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UsageError as e:
        print(f"gse {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"gse {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
