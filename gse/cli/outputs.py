"""Output directories and files: never overwrite silently, never escape the output directory."""

from __future__ import annotations

import json
from pathlib import Path


class OutputExistsError(Exception):
    """The output directory holds files and ``--force`` was not given."""


def prepare_out_dir(path: str | Path, force: bool = False) -> Path:
    """Create ``path`` if needed; refuse a non-empty directory unless ``force`` (then files are replaced one by
    one as they are written, nothing else is deleted)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputExistsError(f"{p} exists and is not a directory")
    if p.is_dir() and any(p.iterdir()) and not force:
        raise OutputExistsError(f"{p} is not empty; use --force to write into it")
    p.mkdir(parents=True, exist_ok=True)
    return p


def inside(out_dir: Path, name: str) -> Path:
    """``out_dir / name``, refusing names (e.g. taken from a log or scenario) that would escape ``out_dir``."""
    base = Path(out_dir).resolve()
    target = (base / name).resolve()
    if base != target and base not in target.parents:
        raise ValueError(f"output name {name!r} escapes the output directory")
    return target


def write_json(path: Path, obj) -> None:
    """Write ``obj`` as indented, key-sorted JSON (stable across runs) followed by a newline."""
    Path(path).write_text(json.dumps(obj, indent=2, sort_keys=True, allow_nan=True) + "\n")
