"""The compile cache is keyed by the state of every compiled source of ours (decoders/compile_cache.py): numba checks
a cached function against its own file only, yet carries the code of the functions it calls from other files."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from decoders import compile_cache as cc

ROOT = Path(__file__).resolve().parents[1]


def _tree(root: Path) -> None:
    (root / "decoders").mkdir(parents=True)
    (root / "gse" / "station").mkdir(parents=True)
    (root / "replay").mkdir()
    (root / "decoders" / "validate.py").write_text("from numba import njit\n")
    (root / "gse" / "station" / "rules.py").write_text("import numba\n")
    (root / "gse" / "station" / "verdict.py").write_text("x = 1\n")


def test_the_key_follows_the_compiled_sources_only(tmp_path):
    _tree(tmp_path)
    k0 = cc.source_key(tmp_path)
    assert k0.startswith("src-") and len(k0) == 20 and cc.source_key(tmp_path) == k0
    (tmp_path / "gse" / "station" / "verdict.py").write_text("x = 2  # not compiled\n")
    assert cc.source_key(tmp_path) == k0
    rules = tmp_path / "gse" / "station" / "rules.py"
    rules.write_text("import numba  # a rule changed\n")
    k1 = cc.source_key(tmp_path)
    assert k1 != k0
    st = rules.stat()
    os.utime(rules, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))  # same size, touched
    assert cc.source_key(tmp_path) not in (k0, k1)


def test_a_child_process_uses_the_same_directory_and_a_new_base_gets_its_own(tmp_path):
    code = "import decoders, os; print(os.environ['NUMBA_CACHE_DIR'])"
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "base"))
    first = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    keyed = Path(first.stdout.strip())
    assert keyed.parent == tmp_path / "base" and keyed.name == cc.source_key() and keyed.is_dir()
    again = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, NUMBA_CACHE_DIR=str(keyed)), cwd=ROOT,
                           capture_output=True, text=True)
    assert Path(again.stdout.strip()) == keyed  # inherited: not nested a second time


def test_only_the_newest_source_states_are_kept(tmp_path):
    for i in range(6):
        d = tmp_path / f"src-{i:016x}"
        d.mkdir()
        os.utime(d, (1000 + i, 1000 + i))
    (tmp_path / "other").mkdir()
    keep = tmp_path / "src-current"
    keep.mkdir()
    cc._prune(tmp_path, keep)
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == ["other", f"src-{4:016x}", f"src-{5:016x}", "src-current"]  # KEEP = 3 with the current one
