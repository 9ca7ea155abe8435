"""What a command prints on the terminal at its end: the run, the expectation of a scenario replay, the check of
a log replay, the Monte Carlo study. Each ``print_*`` takes the summary dict (``summary.json``) and tolerates
missing keys (an older summary).

Output goes through one rich ``Console`` (``console()``): on a terminal it wraps at the terminal's width; piped
or redirected (a CI log, ``| grep``) it never wraps, so one record stays one line (rich would wrap at 80 columns).
Numbers that come from evidence are printed with ``number`` (``:.6g``, integral values as integers), so float
noise such as ``1.0999999999999999`` prints ``1.1``; ``evidence_text`` is the same rule for a whole evidence dict
(the report's flags and events tables use it too).
"""

from __future__ import annotations

import math
import os
import sys
from typing import Any

#: Width of a piped (not a terminal) console: wide enough that no record is wrapped.
PIPE_WIDTH = 10_000

#: rich style of each station verdict.
VERDICT_STYLE = {"pass": "bold green", "fail": "bold red", "inconclusive": "bold yellow"}


def console(file=None):
    """The console the ``print_*`` functions write to (``file``: default stdout)."""
    from rich.console import Console

    c = Console(file=file)
    if c.is_terminal:
        return c
    return Console(file=file, width=PIPE_WIDTH, soft_wrap=True)


def interactive(stream=None) -> bool:
    """Whether ``stream`` (default stdout) is a terminal: a progress bar is drawn only there (piped, rich's
    progress adds nothing to read and prints an empty line when it stops). False in CI (the ``CI`` environment
    variable set, as GitHub Actions, GitLab CI and most others do) even when the runner gives a terminal."""
    if os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no"):
        return False
    s = sys.stdout if stream is None else stream
    try:
        return bool(s.isatty())
    except (AttributeError, ValueError):
        return False


def number(x: Any, digits: int = 6) -> str:
    """A number for people: integral values as integers, others to ``digits`` significant digits."""
    if isinstance(x, bool) or x is None:
        return str(x).lower() if isinstance(x, bool) else "none"
    if isinstance(x, int):
        return str(x)
    try:
        f = float(x)
    except (TypeError, ValueError):
        return str(x)
    if not math.isfinite(f):
        return str(f)
    if f == int(f) and abs(f) < 1e15:
        return str(int(f))
    return f"{f:.{digits}g}"


def evidence_text(ev: Any, limit: int | None = None) -> str:
    """Evidence (a dict of numbers, lists, nested dicts) as ``key=value, …`` with ``number`` for every number."""

    def fmt(x: Any, depth: int) -> str:
        if depth > 6:
            return "…"
        if isinstance(x, dict):
            inner = ", ".join(f"{k}={fmt(v, depth + 1)}" for k, v in x.items())
            return inner if depth == 0 else "{" + inner + "}"
        if isinstance(x, (list, tuple)):
            return "[" + ", ".join(fmt(v, depth + 1) for v in x) + "]"
        if isinstance(x, str):
            return x
        return number(x)

    s = fmt(ev, 0)
    return s if limit is None or len(s) <= limit else s[: limit - 1] + "…"


def _esc(x: Any) -> str:
    from rich.markup import escape

    return escape(str(x))


def reasons_text(summary: dict) -> str:
    """``code: message; …`` of ``summary["verdict_reasons"]`` (empty when there are none)."""
    out = []
    for r in summary.get("verdict_reasons") or ():
        if isinstance(r, dict):
            code, msg = r.get("reason"), r.get("message")
            out.append(f"{code}: {msg}" if code and msg else str(msg or code or ""))
        elif r:
            out.append(str(r))
    return "; ".join(x for x in out if x)


def verdict_text(summary: dict) -> str:
    """The station verdict as rich markup, with its reasons when inconclusive and "stopped by user" after Ctrl-C."""
    v = str(summary.get("verdict", "unknown"))
    text = f"[{VERDICT_STYLE.get(v, 'bold')}]{_esc(v)}[/]"
    why = reasons_text(summary)
    if v == "inconclusive" and why:
        text += f" ({_esc(why)})"
    if summary.get("stopped_by_user"):
        text += " — stopped by user"
    return text


def print_run(summary: dict, c=None) -> None:
    c = c or console()
    counts = summary.get("counts", {})
    c.print(f"verdict {verdict_text(summary)}   counts {_esc(counts)}")
    m = (summary.get("metrics") or {}).get("diff_angle_deg") or {}
    if m.get("n"):
        c.print(f"difference angle: max {m['max']:.4g}°, p95 {m['p95']:.4g}°, RMS {m['rms']:.4g}°")
    link = summary.get("link")
    if isinstance(link, dict):
        rejected = link.get("rejected") or 0
        c.print(f"link: CRC failures {link.get('crc_failures', 0)}, bytes skipped {link.get('bytes_skipped', 0)}, "
                f"lost packets {link.get('lost_packets', 0)}, rejected {_esc(rejected)}")
    for f in summary.get("flags") or ():
        cleared = "open" if f.get("cleared_s") is None else f"{f['cleared_s']:.2f} s"
        line = (f"  flag {_esc(f.get('name'))} (payload {_esc(f.get('system_id', ''))}) raised "
                f"{f.get('raised_s', math.nan):.2f} s, cleared {cleared}")
        if f.get("evidence"):
            line += f"; evidence {_esc(evidence_text(f['evidence'], 400))}"
        c.print(line)
    if summary.get("input_truncated"):
        c.print("[yellow]input log was truncated: analysed what was there[/]")
    outputs = summary.get("outputs")
    if isinstance(outputs, dict):
        c.print(f"outputs: {_esc(', '.join(str(v) for v in outputs.values()))}")


def _flags(x) -> str:
    return ", ".join(str(n) for n in x) if x else "no flags"


def truth_lines(summary: dict) -> list[str]:
    """A replay's errors against the truth (``summary["truth"]``), one plain line per estimate source: the
    attitude error (max, the filter's own 1σ there, RMS, last) and the bias error; empty without a truth block."""
    tr = summary.get("truth")
    if not isinstance(tr, dict):
        return []
    if tr.get("error"):
        return [f"truth: not computed ({tr['error']})"]
    out = []
    for src in ("onboard", "reference"):
        b = tr.get(src)
        if not isinstance(b, dict):
            continue
        a, sa = b.get("attitude_error_deg") or {}, b.get("attitude_sigma_deg") or {}
        be = b.get("bias_error_dps") or {}
        if a.get("max") is None:
            out.append(f"truth, {src}: no estimate from {number(tr.get('after_s', 0), 4)} s")
            continue
        out.append(f"truth, {src} (from {number(tr.get('after_s', 0), 4)} s): attitude error max "
                   f"{number(a['max'], 4)}° at {number(a.get('max_at_s'), 4)} s (its 1σ {number(sa.get('at_max'), 4)}°), "
                   f"RMS {number(a.get('rms'), 4)}°, last {number(a.get('last'), 4)}°; bias error max "
                   f"{number(be.get('max'), 4)} °/s, RMS {number(be.get('rms'), 4)}, last {number(be.get('last'), 4)}")
    return out


def print_expectation(summary: dict, c=None) -> None:
    """The scenario replay's expectation, then its errors against the truth. An inconclusive run is not said to
    match or not: it could not be checked (exit 3)."""
    e = summary.get("expectation")
    if not e:
        return
    c = c or console()
    _print_expectation(summary, e, c)
    for line in truth_lines(summary):
        c.print(_esc(line))


def _print_expectation(summary: dict, e: dict, c) -> None:
    got = e.get("verdict", summary.get("verdict"))
    expected = f"expected {_esc(e.get('expected_verdict'))} with {_esc(_flags(e.get('expected_flags')))}"
    if got == "inconclusive" or summary.get("verdict") == "inconclusive":
        why = reasons_text(summary)
        c.print(f"expectation [bold yellow]not checked[/]: the run was inconclusive"
                f"{' (' + _esc(why) + ')' if why else ''}; {expected}; raised {_esc(_flags(e.get('raised_flags')))}")
        return
    ok = "[bold green]matched[/]" if e.get("matched") else "[bold red]did NOT match[/]"
    c.print(f"expectation {ok}: {expected}; got {_esc(got)} with {_esc(_flags(e.get('raised_flags')))}")
    for k in ("missing", "unexpected"):
        if e.get(k):
            c.print(f"  {k}: {_esc(_flags(e[k]))}")
    late = e.get("too_late")
    if late:
        limit = e.get("latency_limit_s")
        items = ", ".join(f"{n} {number(t, 4)} s" for n, t in late.items())
        c.print(f"  too late (after the fault start; limit {number(limit, 4)} s): {_esc(items)}")
    for key, x in (e.get("truth_exceeded") or {}).items():
        at = f" at {number(x['at_s'], 4)} s" if x.get("at_s") is not None else ""
        got = "nothing to check" if x.get("value") is None else number(x["value"], 4)
        c.print(f"  truth bound exceeded: {_esc(key)} {_esc(got)} > {number(x.get('limit'), 4)}{at}")


#: What the log replay says when the log holds no recorded result.
NO_RECORDED_RESULT = ("the log has no recorded result (its gse.result record, written when a run ends, was lost, "
                      "e.g. truncated and recovered): nothing to reproduce against")


def no_recorded_result(r: dict) -> bool:
    """Whether a ``replay_check`` is of a log without a recorded result (an older summary: no ``recorded_result``
    key, the recorded verdict None)."""
    if "recorded_result" in r:
        return r["recorded_result"] is False
    return r.get("recorded_verdict") is None and not r.get("reproduced")


def print_replay_check(summary: dict, c=None) -> None:
    r = summary.get("replay_check")
    if not r:
        return
    c = c or console()
    att, tol, bias = (r.get(k, math.nan) for k in ("max_attitude_diff_rad", "tolerance_rad", "max_bias_diff_rad_s"))
    compared = (f"{r.get('compared', 0)} reference estimates compared, largest attitude difference {att:.3e} rad "
                f"(tolerance {tol:.0e}), bias {bias:.3e} rad/s, unmatched {r.get('unmatched', 0)}")
    if no_recorded_result(r):
        c.print(f"log replay [bold yellow]not checked[/]: {_esc(r.get('note') or NO_RECORDED_RESULT)}; "
                f"now {_esc(r.get('verdict'))}; {compared}")
        return
    ok = "[bold green]reproduced[/]" if r.get("reproduced") else "[bold red]NOT reproduced[/]"
    c.print(f"log replay {ok}: recorded verdict {_esc(r.get('recorded_verdict'))}, now {_esc(r.get('verdict'))}; "
            f"{compared}")


def print_montecarlo(s: dict, c=None) -> None:
    from rich.table import Table

    c = c or console()
    t = Table(title=f"Monte Carlo: {_esc(s['scenario'])} — {s['runs']} runs × {s['duration_s']:g} s "
                    f"(seed {s['seed']})")
    t.add_column("quantity")
    for ax in "xyz":
        t.add_column(ax, justify="right")
    f = lambda v, n=3: [f"{x:.{n}f}" for x in v]  # noqa: E731
    # the labels are escaped: rich would take "[deg]" for a markup tag and print nothing of it
    t.add_row(_esc("attitude RMS after update [deg]"), *f(s["attitude_rms_deg"]))
    t.add_row(_esc("Farrenkopf σ after update [deg]"), *f(s["farrenkopf_attitude_deg"]))
    t.add_row(_esc("dlqe σ after update [deg]"), *f(s["dlqe_attitude_deg"]))
    t.add_row(_esc("bias RMS [deg/s]"), *f(s["bias_rms_dps"], 4))
    t.add_row(_esc("Farrenkopf bias σ [deg/s]"), *f(s["farrenkopf_bias_dps"], 4))
    c.print(t)
    lo, hi = s["nees_bounds_95"]
    c.print(f"NEES (6 dof, second half) {s['nees_mean']:.3f}  95 % bounds [{lo:.3f}, {hi:.3f}]   "
            f"convergence {s['convergence_time_s']:.1f} s   verdict {verdict_text(s)}")
