"""The first run is what a user sees: the README's main job on a fresh install with an empty compile cache, and
the README's two install commands in that order (non-editable, then editable) into one virtualenv.

These run real ``pip install`` and ``gse`` subprocesses: the cold run is most of it (its compile), the eight runs of
the warm install go one after the other in one process of the install.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


#: the warm runs of an install, in one process of it: writes a.tlog and a.log (the static scenario, seed 3), then
#: runs each ``gse`` command line of ``sys.argv[1]`` (``{name: argv}``, into ``out/<name>``, without report.html:
#: it is written after the run's compilations are counted, and draws with matplotlib, not numba) through the
#: console script's entry point, keeping its exit code and stderr; prints them with whether prepare() found the
#: cache warm and the compilations since it finished, as JSON on its last line
WARM_RUNS = """
import contextlib, io, json, sys
from gse.cli import main
from gse.cli import startup
from replay.payload import simulate
from replay.recordings import write_can, write_tlog
from replay.scenario import load_scenario

s = list(simulate(load_scenario("static"), seed=3))
write_tlog("a.tlog", s)
write_can("a.log", s)
done, prepared = {}, None
for name, argv in json.loads(sys.argv[1]).items():
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        if prepared is None:
            prepared = {"cold": startup.prepare()["cold"]}  # what the first command's own prepare() would do
        code = main([*argv, "--out", f"out/{name}", "--quiet", "--no-report"])
    done[name] = (code, err.getvalue())
print(json.dumps({"runs": done, "prepared": prepared, "compiled": startup.compiles_since_prepare()}))
"""


def _run(cmd, env, cwd, timeout=900):
    return subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def install_venv(tmp_path_factory):
    """A virtualenv that sees this interpreter's packages (the declared dependencies, already installed) but not
    gse: ``pip install .`` then installs gse itself, as the README's first command does. Its ``python -m pip`` is
    this interpreter's pip, seen through the system site-packages and run by the venv's python, so it installs
    into the venv (a pip of its own, from ensurepip, only where this interpreter has none)."""
    d = tmp_path_factory.mktemp("venv")
    venv.EnvBuilder(system_site_packages=True, with_pip=importlib.util.find_spec("pip") is None).create(d / "v")
    return d / "v"


def _site_packages(v: Path) -> Path:
    py = v / "bin" / "python"
    out = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                         capture_output=True, text=True, check=True)
    return Path(out.stdout.strip())


def test_readme_main_job_on_a_fresh_install_then_editable(install_venv, tmp_path):
    v = install_venv
    env = {k: val for k, val in os.environ.items() if not k.startswith("PYTHON")}
    env["PATH"] = f"{v / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "empty-cache")  # nothing compiled yet: the first run of an install
    work = tmp_path / "work"
    work.mkdir()
    pip = [str(v / "bin" / "python"), "-m", "pip", "install", "-q", "--no-deps"]

    # README command 1: python3 -m pip install . && gse replay --out out/demo --force (from a copy of the source
    # tree: setuptools builds in the project's build/ directory, which must neither pollute nor leak into the test)
    clone = tmp_path / "clone"
    shutil.copytree(ROOT, clone, ignore=shutil.ignore_patterns(".git", "build", "*.egg-info", "__pycache__", "out",
                                                               ".pytest_cache", ".hypothesis"))
    r = _run(pip + [str(clone)], env, work)
    assert r.returncode == 0, r.stderr[-3000:]
    site = _site_packages(v)
    assert (site / "gse" / "__init__.py").is_file()  # installed, not the source tree
    # from the source tree's root, as the README runs it: every process of the cold start (prepare() compiles in
    # a child too) must use the installed package, not the source tree a ``python -c`` finds in its directory
    r = _run([str(v / "bin" / "gse"), "replay", "--out", str(work / "out/demo"), "--force"], env, clone)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    cache = next((tmp_path / "empty-cache").glob("src-*"))
    assert not list(cache.glob("src-*")), "a process of the cold start computed another source key"
    tree_dirs = {f"{d.name}_{hashlib.sha1(str(d).encode()).hexdigest()}" for d in clone.rglob("*")
                 if d.is_dir() and d.name != "__pycache__"}  # numba's name for a source directory's entries
    assert not tree_dirs & {d.name for d in cache.iterdir()}, "cache entries compiled from the source tree"
    site_dirs = {f"{d.name}_{hashlib.sha1(str(d).encode()).hexdigest()}" for pkg in ("gse", "decoders")
                 for d in [site / pkg, *(site / pkg).rglob("*")] if d.is_dir() and d.name != "__pycache__"}
    assert site_dirs & {d.name for d in cache.iterdir()}, "the naming above no longer finds the installed entries"
    assert "expectation matched" in r.stdout
    summary = json.loads((work / "out/demo/summary.json").read_text())
    assert summary["verdict"] == "pass" and summary["verdict_reasons"] == []
    assert summary["replay"]["stimuli_late"] == 0
    assert not summary["link"]["rejected"], summary["link"]["rejected"]
    assert not summary["flags"]
    assert summary["startup"]["compiled_during_run"] == 0  # everything was compiled before the link opened
    # one line says what the cold start does and how long it took
    notes = [ln for ln in r.stderr.splitlines() if "compiling" in ln]
    assert len(notes) == 1 and " done in " in notes[0], r.stderr
    # the compile cache went where it was told, never into the installed package
    assert any((tmp_path / "empty-cache").rglob("*.nbi"))
    for pkg in ("gse", "decoders", "replay"):
        assert not list((site / pkg).rglob("*.nbi")) and not list((site / pkg).rglob("*.nbc")), pkg

    # later runs of the same install: nothing is said about compiling, and no path compiles anything while it
    # reads (a type the warm-up missed would be compiled now: the first replay's run compiled only what it met).
    # The eight runs go through gse's own entry point (the console script's ``gse.cli:main``) one after the other
    # in one process of the install (WARM_RUNS): each process would load the same cache entries after the same
    # stamp check, and a type the warm-up missed is compiled by whichever run meets it first, which its
    # ``compiled_during_run`` counts; the process's count since prepare() is every run's together.
    runs = {"again": ["replay", "static"], "tcp": ["replay", "gyro_stuck", "--link", "tcp"],
            "can": ["replay", "gyro_stuck", "--link", "can"], "serial": ["replay", "static", "--link", "serial"],
            "an_tlog": ["analyze", "a.tlog"], "an_log": ["analyze", "a.log"],
            "an_mcap": ["analyze", "out/demo/run.mcap"], "an_can_mcap": ["analyze", "out/can/run.mcap"]}
    r = _run([str(v / "bin" / "python"), "-c", WARM_RUNS, json.dumps(runs)], env, work)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    done = json.loads(r.stdout.strip().splitlines()[-1])
    assert list(done["runs"]) == list(runs)
    for name, (code, err) in done["runs"].items():
        want = 1 if name == "an_can_mcap" else 0  # the gyro_stuck run fails, as its scenario expects
        assert code == want, (name, code, err[-2000:])
        assert "compiling" not in err, name
        assert json.loads((work / f"out/{name}/summary.json").read_text())["startup"]["compiled_during_run"] == 0, \
            name
    assert done["prepared"] == {"cold": False} and done["compiled"] == 0, done

    # README command 2 over command 1: pip install -e . into the same venv; gse must still work (the package
    # directories left behind by the first install must not shadow the editable one)
    r = _run(pip + ["-e", str(ROOT)], env, work)
    assert r.returncode == 0, r.stderr[-3000:]
    where = _run([str(v / "bin" / "python"), "-c", "import gse, decoders; print(gse.__file__); "
                  "print(decoders.__file__)"], env, work)
    assert where.returncode == 0, where.stderr
    assert [Path(p).resolve() for p in where.stdout.split()] == [ROOT / "gse" / "__init__.py",
                                                                  ROOT / "decoders" / "__init__.py"]
    env_user_cache = dict(env)
    env_user_cache.pop("NUMBA_CACHE_DIR")  # the user's cache directory (warm for the source tree: the tests ran)
    r = _run([str(v / "bin" / "gse"), "replay", "static", "--out", "out/editable", "--quiet"], env_user_cache,
             work)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])


def test_cache_directory_is_the_users(tmp_path):
    """Without NUMBA_CACHE_DIR the cache is under the user's cache directory (XDG_CACHE_HOME on Linux)."""
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    r = _run([sys.executable, "-c", "import gse, numba.core.config as c, os; print(c.CACHE_DIR); "
              "print(os.environ['NUMBA_CACHE_DIR'])"], env, ROOT)
    assert r.returncode == 0, r.stderr
    from decoders.compile_cache import source_key

    assert r.stdout.split() == [str(tmp_path / "xdg" / "gse" / "numba" / source_key())] * 2
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "mine")
    r = _run([sys.executable, "-c", "import numba, gse, numba.core.config as c; print(c.CACHE_DIR)"], env, ROOT)
    assert r.stdout.split() == [str(tmp_path / "mine" / source_key())]
    assert sysconfig.get_paths()["purelib"] not in r.stdout
