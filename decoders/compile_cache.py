"""Where the compiled (numba) parts of gse keep their machine code: the user's cache directory.

numba's default (``cache=True``) writes its cache files into a ``__pycache__`` beside each source file: inside the
installed package. Those files outlive ``pip uninstall`` (pip removes only what it installed), and the package
directories they keep alive shadow a later editable install (``decoders`` then imports as an empty namespace
package). So every compiled part of gse caches under the user's cache directory instead:
``platformdirs.user_cache_dir("gse")/numba`` (``~/.cache/gse/numba`` on Linux), or ``NUMBA_CACHE_DIR`` when it is
set. numba names each cache entry after the full path of its source file, so an editable checkout and an installed
copy never share entries.

numba checks an entry against its own source file only (time stamp and size), but a compiled function carries the
machine code of the compiled functions it calls from other files (the block kernel in ``gse`` calls the monitor's
rules and ``decoders.validate``'s value and time rules). So the cache lives one level further down, in a directory
named after the sources of every compiled module of ours (``src-`` and a hash of their paths, time stamps and sizes,
with numba's and Python's versions): change any of them and everything is compiled afresh, never an old copy of a
rule inlined into a new caller. The three newest such directories are kept.

``configure()`` runs when ``decoders`` (which every part of gse imports first) is imported, before any ``@njit``
function is defined.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

#: The environment variable numba reads (and the user may set to choose the directory).
ENV = "NUMBA_CACHE_DIR"


#: Packages of ours beside ``decoders`` whose compiled functions share the cache.
PACKAGES = ("decoders", "gse", "replay")
#: Directories kept in the base directory (the newest by modification time).
KEEP = 3

_key: str | None = None


def base_dir() -> Path:
    """The directory the user chose (``NUMBA_CACHE_DIR``) or the user's cache directory, holding one ``src-*``
    directory per state of the sources."""
    given = os.environ.get(ENV)
    if given:
        path = Path(given)
        return path.parent if path.name.startswith("src-") else path  # inherited from a parent gse process
    import platformdirs

    return Path(platformdirs.user_cache_dir("gse", appauthor=False)) / "numba"


def source_key(root: Path | None = None) -> str:
    """``src-`` and 16 hex digits of a hash of every compiled module of ours under ``root`` (the directory holding
    the packages; default: where ``decoders`` is): the path, time stamp and size of each ``.py`` file that uses
    numba, and numba's and Python's versions. Computed once per process for the default root."""
    global _key
    if root is None and _key is not None:
        return _key
    import hashlib
    from importlib.metadata import version

    numba_version = version("numba")  # not ``numba.__version__``: importing numba takes a third of a second
    top = Path(__file__).resolve().parents[1] if root is None else Path(root)
    h = hashlib.sha256(f"{numba_version} {sys.version}\n".encode())
    for pkg in PACKAGES:
        for p in sorted((top / pkg).rglob("*.py")):
            try:
                if b"numba" not in p.read_bytes():
                    continue
                st = p.stat()
            except OSError:
                continue
            h.update(f"{p.relative_to(top).as_posix()} {st.st_mtime_ns} {st.st_size}\n".encode())
    key = "src-" + h.hexdigest()[:16]
    if root is None:
        _key = key
    return key


def cache_dir() -> Path:
    """The directory numba caches gse's machine code in: ``base_dir() / source_key()``."""
    return base_dir() / source_key()


def _prune(base: Path, keep: Path) -> None:
    """Remove all but the ``KEEP`` newest ``src-*`` directories of ``base`` (never ``keep``); errors ignored (another
    process may be pruning or using one)."""
    import shutil

    try:
        dirs = sorted((d for d in base.iterdir() if d.name.startswith("src-") and d.is_dir() and d != keep),
                      key=lambda d: d.stat().st_mtime, reverse=True)
    except OSError:
        return
    for d in dirs[KEEP - 1:]:
        shutil.rmtree(d, ignore_errors=True)


def configure() -> Path:
    """Point numba's cache at :func:`cache_dir` (also when numba was imported before us), and put it into the
    environment so processes started from this one use it too. Returns the directory."""
    path = cache_dir()
    if not path.is_dir():
        try:
            path.mkdir(parents=True, exist_ok=True)
            _prune(path.parent, path)
        except OSError:
            pass  # numba reports an unusable cache directory itself
    os.environ[ENV] = str(path)
    config = sys.modules.get("numba.core.config")
    if config is not None:
        config.CACHE_DIR = str(path)
    return path
