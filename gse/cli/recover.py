"""``gse recover BROKEN.mcap --out FIXED.mcap``: the command line of ``gse.recording.recover.recover`` (its parser, a progress bar
on a terminal, the result lines and the exit code: 0 written, 2 unusable input or output)."""

from __future__ import annotations

import contextlib
import os
import sys

from gse.recording.logread import LogReadError
from gse.recording.recover import RecoverError, recover


def add_parser(subparsers) -> None:
    """Register ``gse recover`` on the ``gse`` sub-command parser."""
    p = subparsers.add_parser(
        "recover",
        help="rebuild a valid, indexed MCAP from a truncated or damaged one",
        description="Read a gse MCAP log that was cut (kill -9, power loss, full disk) or damaged, and write a "
        "valid, indexed MCAP with every message of every complete chunk, and every schema, channel, metadata "
        "record and attachment that can be read. Damaged chunks are skipped and counted; reading stops at the "
        "first unreadable record. Prints how many messages were kept.",
        epilog="Example: gse recover out/bench/run.mcap --out out/bench/fixed.mcap   (exit 0 written, "
        "2 unreadable input or output exists)",
    )
    p.add_argument("file", help="the truncated or damaged .mcap")
    p.add_argument("--out", required=True, help="the recovered .mcap to write (refused if it exists)")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    p.set_defaults(func=run)


@contextlib.contextmanager
def _progress_bar(args):
    """A ``progress(done, total)`` drawing a rich progress bar of the input bytes read, on a terminal only
    (``gse.reporting.terminal.interactive``: piped, redirected or in CI nothing is drawn, as with ``--quiet`` and
    ``--json``); transient, so the terminal keeps only the result lines. None when no bar is drawn."""
    from gse.reporting.terminal import interactive

    if args.quiet or args.json or not interactive():
        yield None
        return
    from rich.markup import escape
    from rich.progress import BarColumn, DownloadColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(TextColumn("[bold]recover[/] {task.description}"), BarColumn(), DownloadColumn(),
                  TextColumn("{task.percentage:>3.0f}%"), TimeRemainingColumn(), transient=True) as bar:
        try:
            size = os.path.getsize(args.file) or None
        except OSError:
            size = None
        task = bar.add_task(escape(os.path.basename(args.file)), total=size)

        def progress(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total or None)

        yield progress


def run(args) -> int:
    """``gse recover``: 0 when the recovered file is written, 2 when the input or output is unusable."""
    try:
        with _progress_bar(args) as progress:
            res = recover(args.file, args.out, force=args.force, progress=progress)
    except (RecoverError, LogReadError) as e:
        print(f"gse recover: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"gse recover: error: {e.filename or args.file}: {e.strerror or e}", file=sys.stderr)
        return 2
    if args.json:
        import json

        print(json.dumps(res.as_dict(), indent=2, sort_keys=True))
    elif not args.quiet:
        state = "truncated" if res.truncated else "complete"
        print(f"recovered {res.messages} messages from {res.chunks} complete chunks "
              f"({res.damaged_chunks} damaged chunks skipped, {res.orphan_messages} messages without a channel), "
              f"{res.metadata} metadata records, {res.attachments} attachments -> {res.output}")
        print(f"input was {state}" + (f": {res.error}" if res.error else ""))
    return 0
