"""The repository stands alone: it cites no file outside itself, and the docs' links lead somewhere."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TEXT = (".py", ".md", ".toml", ".txt", ".json", ".c", ".xml", ".dbc")


def _tracked() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
        return [ROOT / p for p in out.split()]
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: every text file of the tree
        return [p for p in ROOT.rglob("*") if p.is_file() and ".git" not in p.parts]


def test_no_file_is_cited_from_outside_the_repository():
    outside = re.compile(r"DESIGN\.md|STYLE\.md|\.\./shared|/work/shared")
    hits = []
    for p in _tracked():
        if p.suffix in TEXT and p.is_file() and p.name != "test_repository.py":
            for n, line in enumerate(p.read_text(errors="replace").splitlines(), 1):
                if outside.search(line):
                    hits.append(f"{p.relative_to(ROOT)}:{n}: {line.strip()[:80]}")
    assert not hits, "\n".join(hits)


def test_relative_links_in_the_docs_resolve():
    link = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
    broken = []
    for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in link.findall(p.read_text()):
            if "://" in target or target.startswith("mailto:"):
                continue
            if not (p.parent / target).exists():
                broken.append(f"{p.relative_to(ROOT)} -> {target}")
    assert not broken, broken


def _imports(path: Path) -> set[str]:
    """Top-level package names a module imports, at module level or inside functions (relative imports are its
    own package)."""
    import ast

    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


def test_one_import_direction():
    """decoders imports nothing of ours; gse imports decoders, never replay (but its command line, which ties the
    packages together); replay may import both (docs/architecture.md)."""
    bad = []
    for pkg, forbidden in (("decoders", {"gse", "replay"}), ("gse", {"replay"})):
        for p in sorted((ROOT / pkg).rglob("*.py")):
            if p.relative_to(ROOT).parts[:2] == ("gse", "cli"):
                continue
            hit = _imports(p) & forbidden
            if hit:
                bad.append(f"{p.relative_to(ROOT)} imports {sorted(hit)}")
    assert not bad, bad


#: gse's sub-packages, lowest first: each imports only those before it (docs/architecture.md "Layers").
GSE_LAYERS = ("estimation", "recording", "station", "reporting", "cli")


def _gse_imports(path: Path, text: str | None = None) -> set[str]:
    """The gse sub-packages the module at ``path`` (its source ``text``, read when None) imports: absolute or
    relative, at module level or inside functions."""
    import ast

    out = set()
    for node in ast.walk(ast.parse(path.read_text() if text is None else text, str(path))):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            src = _source_of(path, node)
            names = [src] + [f"{src}.{a.name}" for a in node.names]
        for n in names:
            parts = n.split(".")
            if len(parts) > 1 and parts[0] == "gse" and parts[1] in GSE_LAYERS:
                out.add(parts[1])
    return out


def test_gse_layers_import_downwards():
    """estimation → recording → station → reporting → cli: a module imports its own sub-package and those below
    it, never one above; gse's top-level package holds no module but its ``__init__``."""
    assert sorted(p.name for p in (ROOT / "gse").glob("*.py")) == ["__init__.py"]
    assert sorted(d.name for d in (ROOT / "gse").iterdir() if (d / "__init__.py").is_file()) == sorted(GSE_LAYERS)
    bad = []
    for layer in GSE_LAYERS:
        allowed = set(GSE_LAYERS[:GSE_LAYERS.index(layer) + 1])
        for p in sorted((ROOT / "gse" / layer).rglob("*.py")):
            above = _gse_imports(p) - allowed
            if above:
                bad.append(f"{p.relative_to(ROOT)} ({layer}) imports gse.{', gse.'.join(sorted(above))}")
    assert not bad, bad


def test_the_layer_check_sees_an_upward_import():
    """The check above finds an upward import written either way (absolute, relative) and inside a function."""
    kernel = ROOT / "gse" / "estimation" / "kernel.py"
    for text, above in (("from gse.cli.run import run_station\n", {"cli"}),
                        ("from ..reporting import report\n", {"reporting"}),
                        ("def f():\n    import gse.station.monitor\n", {"station"}),
                        ("from . import quaternion\nfrom gse.estimation.mekf import Mekf\n", set())):
        assert _gse_imports(kernel, text) - {"estimation"} == above, text


# -- what a module may use of another ----------------------------------------------------------------------------
OURS = ("gse", "decoders", "replay")


def _our_modules() -> list[Path]:
    return [p for pkg in OURS for p in sorted((ROOT / pkg).rglob("*.py"))]


def _module_name(path: Path) -> str:
    """``gse/recording/recorder.py`` -> ``gse.recording.recorder``; a package's ``__init__.py`` -> the package."""
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_module(name: str) -> bool:
    q = ROOT.joinpath(*name.split("."))
    return q.with_suffix(".py").is_file() or (q / "__init__.py").is_file()


def _source_of(path: Path, node) -> str:
    """The absolute module name an ``ImportFrom`` node imports from."""
    if node.level == 0:
        return node.module or ""
    package = _module_name(path).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    package = package[:len(package) - (node.level - 1)]
    return ".".join(package + ([node.module] if node.module else []))


def _dotted(node) -> str | None:
    import ast

    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        head = _dotted(node.value)
        return None if head is None else f"{head}.{node.attr}"
    return None


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _cross_module_private_uses(path: Path) -> list[str]:
    """Where the module at ``path`` uses a private name (one leading underscore) of another module of ours:
    ``from <module> import _name``, and ``<module>._name`` on a module it imported (``import gse.estimation.kernel``,
    ``from gse import monitor as M``)."""
    import ast

    me = _module_name(path)
    tree = ast.parse(path.read_text(), str(path))
    bound: dict[str, str] = {}  # local name -> the module of ours it names
    hits = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            src = _source_of(path, node)
            if src.split(".")[0] not in OURS:
                continue
            for a in node.names:
                if _is_module(f"{src}.{a.name}"):  # ``from gse import monitor``: a module, not a name in one
                    bound[a.asname or a.name] = f"{src}.{a.name}"
                    if _private(a.name):
                        hits.append(f"{node.lineno}: from {src} import {a.name}")
                elif src != me and _private(a.name):
                    hits.append(f"{node.lineno}: from {src} import {a.name}")
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] in OURS:
                    if a.asname:
                        bound[a.asname] = a.name
                    else:
                        bound[a.name.split(".")[0]] = a.name.split(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _private(node.attr):
            target = _dotted(node.value)
            if target is None:
                continue
            head, _, rest = target.partition(".")
            if head not in bound:
                continue
            module = bound[head] if not rest else f"{bound[head]}.{rest}"
            if module != me and _is_module(module):
                hits.append(f"{node.lineno}: {target}.{node.attr}")
    return [f"{path.relative_to(ROOT)}:{h}" for h in hits]


def test_no_private_names_used_across_modules():
    """A module of gse/, decoders/ or replay/ uses only the public names of another: a name with one leading
    underscore is its module's own business (docs/architecture.md). Shared helpers get a public name where they
    belong."""
    hits = [h for p in _our_modules() for h in _cross_module_private_uses(p)]
    assert not hits, "\n".join(hits)


def test_the_private_name_check_sees_each_spelling(tmp_path, monkeypatch):
    """The check above finds a private name taken by ``from``, by a relative import and through a module alias,
    and lets a module's own names and public names pass."""
    pkg = tmp_path / "gse"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("_x = 1\ny = 2\n")
    (pkg / "b.py").write_text("from gse.a import _x, y\nfrom .a import _x as z\nfrom . import a as A\n"
                              "import gse.a\nA._x\ngse.a._x\nA.y\n")
    (pkg / "c.py").write_text("from .c import _own\n_own = 1\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    got = [h.split(":", 1)[1] for h in _cross_module_private_uses(pkg / "b.py")]
    assert got == ["1: from gse.a import _x", "2: from gse.a import _x", "5: A._x", "6: gse.a._x"]
    assert _cross_module_private_uses(pkg / "c.py") == []


MANGLED = re.compile(r"_[A-Za-z][A-Za-z0-9]*__[A-Za-z0-9_]*")  # ``_Writer__chunk_builder``, ``"_Writer__"``


def _library_internals(path: Path) -> list[str]:
    """Where the module at ``path`` relies on another class's or library's private internals: a name-mangled
    attribute (``w._Writer__stream``, ``getattr(w, "_Writer__" + name)``: a string that is such a name or prefix)
    or an import of a library's private module (``from mcap._chunk_builder import ...``)."""
    import ast

    hits = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        name = None
        if isinstance(node, ast.Attribute):
            name = node.attr
        elif isinstance(node, ast.Name):
            name = node.id
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            name = node.value
        if name is not None and MANGLED.fullmatch(name):
            hits.append(f"{node.lineno}: {name}")
        if isinstance(node, ast.Import):
            hits += [f"{node.lineno}: import of {a.name}" for a in node.names
                     if a.name.split(".")[0] not in OURS and any(map(_private, a.name.split(".")[1:]))]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module.split(".")[0] not in OURS:
            if any(map(_private, node.module.split(".")[1:])):
                hits.append(f"{node.lineno}: import of {node.module}")
            hits += [f"{node.lineno}: import of {node.module}.{a.name}" for a in node.names if _private(a.name)]
    hits.sort(key=lambda h: int(h.split(":")[0]))
    return [f"{path.relative_to(ROOT)}:{h}" for h in hits]


def test_no_reliance_on_a_library_s_private_internals():
    """No module of ours reaches into a third-party class through its name-mangled attributes (the recorder once
    swapped mcap ``Writer``'s ``__chunk_builder``) or imports a library's private module (``mcap._chunk_builder``):
    the recorder writes the MCAP layout itself with mcap's public record classes (gse/recording/chunk_builder.py)."""
    hits = [h for p in _our_modules() for h in _library_internals(p)]
    assert not hits, "\n".join(hits)


def test_the_internals_check_sees_each_spelling(tmp_path, monkeypatch):
    mod = tmp_path / "gse"
    mod.mkdir()
    (mod / "m.py").write_text(
        '"""A docstring may name _Writer__stream in prose."""\n'
        "from mcap._chunk_builder import ChunkBuilder\nimport mcap._message_queue\nfrom mcap.writer import Writer\n"
        "w._Writer__stream\ngetattr(w, '_Writer__' + 'flush')\nsetattr(w, f'_Writer__{n}', 1)\nw.__dict__\n"
        "from mcap.stream_reader import MAGIC_SIZE, _private\nfrom __future__ import annotations\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    got = [h.split(":", 1)[1] for h in _library_internals(mod / "m.py")]
    assert got == ["2: import of mcap._chunk_builder", "3: import of mcap._message_queue", "5: _Writer__stream",
                   "6: _Writer__", "7: _Writer__", "9: import of mcap.stream_reader._private"], got


def test_decoders_import_each_other_one_way():
    """No import cycle among the decoders' modules, imports inside functions included (bulk_can and can_sources
    once imported each other: now can_sources → bulk_can → can_files)."""
    import ast

    graph = {}
    for p in sorted((ROOT / "decoders").glob("*.py")):
        me = _module_name(p)
        deps = set()
        for node in ast.walk(ast.parse(p.read_text(), str(p))):
            if isinstance(node, ast.ImportFrom):
                src = _source_of(p, node)
                deps.update(f"{src}.{a.name}" if _is_module(f"{src}.{a.name}") else src for a in node.names)
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
        graph[me] = {d for d in deps if d.startswith("decoders.") and d != me}
    cycles = []

    def visit(m, path):
        for d in sorted(graph.get(m, ())):
            if d in path:
                cycles.append(" → ".join(path[path.index(d):] + [d]))
            elif d not in done:
                visit(d, path + [d])
        done.add(m)

    done: set = set()
    for m in sorted(graph):
        if m not in done:
            visit(m, [m])
    assert not cycles, cycles
