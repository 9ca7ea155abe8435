"""``gse recover`` shows a progress bar of the input read, on a terminal only: the same command piped, or on a
terminal in CI (``CI`` set), prints only its result lines."""

from __future__ import annotations

import os
import pty
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from gse.recording.recover import recover

sys.path.insert(0, str(Path(__file__).parent))
from reliability_helpers import make_mcap  # noqa: E402

GSE = shutil.which("gse")
BAR = "\x1b[?25l"  # rich hides the cursor while a live progress bar is drawn


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    return make_mcap(tmp_path_factory.mktemp("prog"), 20.0)


def _on_tty(args, env) -> tuple[int, str]:
    """Run ``args`` with stdout and stderr on a pseudo-terminal; (exit code, everything it wrote)."""
    master, slave = pty.openpty()
    p = subprocess.Popen(args, stdout=slave, stderr=slave, stdin=subprocess.DEVNULL, env=env)
    os.close(slave)
    out = b""
    while True:
        try:
            chunk = os.read(master, 65536)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        out += chunk
    os.close(master)
    return p.wait(timeout=120), out.decode("utf-8", "replace")


def _env(**kw) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    env.update(kw)
    return env


def test_progress_callback_counts_the_input_bytes(log, tmp_path):
    calls = []
    res = recover(log, tmp_path / "fixed.mcap", progress=lambda done, total: calls.append((done, total)))
    size = os.path.getsize(log)
    assert res.messages > 0 and res.chunks > 5
    assert len(calls) > res.chunks  # at least once per chunk
    assert all(total == size for _, total in calls)
    done = [d for d, _ in calls]
    assert done == sorted(done) and 0 < done[0] < size and done[-1] == size


@pytest.mark.skipif(GSE is None, reason="the gse script is not installed")
def test_bar_on_a_terminal_only(log, tmp_path):
    rc, out = _on_tty([GSE, "recover", str(log), "--out", str(tmp_path / "a.mcap")], _env())
    assert rc == 0, out
    assert BAR in out and "recover" in out and "100%" in out and ("MB" in out or "kB" in out)
    assert "recovered" in out.split(BAR, 1)[1]  # the result after the bar

    rc, out = _on_tty([GSE, "recover", str(log), "--out", str(tmp_path / "b.mcap")], _env(CI="true"))
    assert rc == 0 and BAR not in out and "%" not in out and "\x1b" not in out, out
    assert out.startswith("recovered ")

    p = subprocess.run([GSE, "recover", str(log), "--out", str(tmp_path / "c.mcap")], capture_output=True,
                       text=True, env=_env(), timeout=120)
    assert p.returncode == 0 and "\x1b" not in p.stdout + p.stderr and "%" not in p.stdout
    lines = p.stdout.splitlines()
    assert len(lines) == 2 and lines[0].startswith("recovered ") and lines[1].startswith("input was complete")

    rc, out = _on_tty([GSE, "recover", str(log), "--out", str(tmp_path / "d.mcap"), "--quiet"], _env())
    assert rc == 0 and out == ""
