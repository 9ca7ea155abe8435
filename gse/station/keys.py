"""Strict configuration tables: one message for an unknown key, shared by the station's ``--config`` and the
scenario sections that replay reads."""

from __future__ import annotations

import difflib
from typing import Iterable


def unknown_keys(where: str, table, known: Iterable[str]) -> str | None:
    """The error message for the first key of ``table`` not in ``known`` (with a "did you mean" hint, since a
    wrong unit suffix is the usual cause), or None when every key is known. ``where`` is the table's path."""
    known = list(known)
    for k in table:
        if k not in known:
            near = difflib.get_close_matches(k, known, n=1)
            hint = f"; did you mean {near[0]!r}? (units are part of the key name)" if near else \
                f"; known keys: {', '.join(known)}"
            return f"{where}.{k}: unknown key{hint}"
    return None
