"""Every ``sh`` block of docs/user-guide.md runs as written and exits with the code the guide says.

The rule (stated in the guide, section "``gse example`` — data to try"):

- the blocks are run in the guide's order, one command per line, each through the shell, in one temporary
  directory, after ``gse example --out examples`` (the guide's own first runnable command, run once);
- a command exits 0 unless its comment says ``# exit N``;
- a block preceded by ``<!-- not run: WHY -->`` is not run (WHY is required), and neither is a command that needs a
  live link or a second terminal: ``gse live``, ``gse simulate``.

Only ``gse`` commands are run (the test refuses anything else in a runnable block). Each command gets a time-out,
so a command that waits for a link fails instead of hanging the suite.
"""

from __future__ import annotations

import os
import re
import resource
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
GUIDE = ROOT / "docs" / "user-guide.md"
FIRST = "gse example --out examples"
#: commands that need a live link or a second terminal: never run
NEEDS_A_LINK = ("gse live", "gse simulate")
#: seconds a single command may take
TIMEOUT_S = 180

_FENCE = re.compile(r"^```(\S*)\s*$")
_NOT_RUN = re.compile(r"^<!--\s*not run\b:?\s*(.*?)\s*-->\s*$")
_EXIT = re.compile(r"#\s*exit\s+(\d+)\b")


@dataclass
class Command:
    line: int  # line number in the guide
    text: str  # the command as written (its comment included)
    exit_code: int  # what the guide says it exits with


@dataclass
class Block:
    line: int
    lang: str
    commands: list
    not_run: str | None  # the marker's reason, None when the block runs


def guide_blocks(text: str) -> list[Block]:
    """The fenced blocks of ``text`` with their commands (one per non-empty line that is not a comment)."""
    blocks = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        start, lang = i, m.group(1)
        k = i - 1
        while k >= 0 and not lines[k].strip():
            k -= 1
        mark = _NOT_RUN.match(lines[k].strip()) if k >= 0 else None
        i += 1
        cmds = []
        while i < len(lines) and not _FENCE.match(lines[i]):
            t = lines[i].strip()
            if t and not t.startswith("#"):
                e = _EXIT.search(t)
                cmds.append(Command(i + 1, t, int(e.group(1)) if e else 0))
            i += 1
        blocks.append(Block(start + 1, lang, cmds, mark.group(1) if mark else None))
        i += 1
    return blocks


def runnable(blocks: list[Block]) -> list[Command]:
    """The commands the rule runs, in order; ``gse example --out examples`` first."""
    out = []
    for b in blocks:
        if b.lang != "sh" or b.not_run is not None:
            continue
        out += [c for c in b.commands if not c.text.startswith(NEEDS_A_LINK)]
    if not out or out[0].text.split("#")[0].strip() != FIRST:
        out.insert(0, Command(0, FIRST, 0))
    return out


def _env() -> dict:
    env = dict(os.environ)
    # the `gse` the guide names: the console script of this interpreter's install (a venv's bin directory)
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    env.pop("GSE_SIGNING_KEY", None)
    env["COLUMNS"] = "200"
    return env


def _children_cpu_s() -> float:
    """CPU seconds (user + system) of the ended child processes so far, theirs included."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def test_every_sh_block_of_the_user_guide_runs_as_written(tmp_path):
    blocks = guide_blocks(GUIDE.read_text(encoding="utf-8"))
    skipped = [b for b in blocks if b.lang == "sh" and b.not_run is not None]
    for b in skipped:
        assert b.not_run, f"docs/user-guide.md:{b.line}: a <!-- not run --> marker must say why"
    cmds = runnable(blocks)
    assert len(cmds) >= 10, f"only {len(cmds)} runnable commands found: is the guide's format still understood?"
    assert len(skipped) <= 6, f"{len(skipped)} blocks not run: keep that list short"
    for c in cmds:
        assert shlex.split(c.text, comments=True)[0] == "gse", f"docs/user-guide.md:{c.line}: not a gse command"
    env = _env()
    failures, times = [], []
    for c in cmds:
        t0, cpu0 = time.monotonic(), _children_cpu_s()
        try:
            p = subprocess.run(c.text, shell=True, cwd=tmp_path, env=env, capture_output=True, text=True,
                               timeout=TIMEOUT_S, stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired:
            failures.append(f"docs/user-guide.md:{c.line}: {c.text}\n  did not end within {TIMEOUT_S} s")
            continue
        times.append((time.monotonic() - t0, _children_cpu_s() - cpu0, c.text.split("#")[0].strip()))
        if p.returncode != c.exit_code:
            failures.append(f"docs/user-guide.md:{c.line}: {c.text}\n  exit {p.returncode}, the guide says "
                            f"{c.exit_code}\n  stdout: {p.stdout[-1500:]}\n  stderr: {p.stderr[-1500:]}")
    print("\n".join(f"{t:6.1f} s {cpu:6.1f} CPU s  {text}" for t, cpu, text in times))
    assert not failures, "\n".join(failures)


# ---------------------------------------------------------------------------------------------- the rule itself
SAMPLE = """text
```sh
gse a --out x          # a comment
gse b --out y          # exit 1: because
# a comment line
```
<!-- not run: a reason -->
```sh
gse c
```
```sh
gse live udpin:127.0.0.1:1 --out z
gse example --out examples
```
```toml
a = 1
```
"""


def test_the_rule_reads_exit_codes_markers_and_links():
    blocks = guide_blocks(SAMPLE)
    assert [(b.lang, b.not_run) for b in blocks] == [("sh", None), ("sh", "a reason"), ("sh", None), ("toml", None)]
    assert [(c.text.split()[1], c.exit_code) for c in blocks[0].commands] == [("a", 0), ("b", 1)]
    cmds = runnable(blocks)
    assert [c.text.split("#")[0].split()[1] for c in cmds] == ["example", "a", "b", "example"]


def test_the_guide_starts_with_the_example_data():
    cmds = runnable(guide_blocks(GUIDE.read_text(encoding="utf-8")))
    assert cmds[0].line > 0, "the guide's first runnable command should be `gse example --out examples`"
    assert sum(c.text.split("#")[0].strip() == FIRST for c in cmds) == 1
