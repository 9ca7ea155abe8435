"""Regenerate ``decoders/mavlink_dialect.py`` from ``decoders/gse_payload.xml`` with pymavlink's mavgen.

Run ``python -m decoders.generate`` after editing the XML; ``tests/test_mavlink_codec.py`` fails while the
committed module and the XML disagree, so the two cannot drift.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
XML = HERE / "gse_payload.xml"
MODULE = HERE / "mavlink_dialect.py"


def generate_text() -> str:
    """The Python 3 MAVLink 2 module mavgen makes from the dialect XML, as text."""
    from pymavlink.generator import mavgen

    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, MODULE.name)
        opts = mavgen.Opts(out, wire_protocol="2.0", language="Python3", validate=True)
        cwd = os.getcwd()
        log = io.StringIO()
        try:
            os.chdir(HERE)  # relative file names keep the generated header free of local paths
            with contextlib.redirect_stdout(log):
                ok = mavgen.mavgen(opts, [XML.name])
        finally:
            os.chdir(cwd)
        if not ok:
            raise RuntimeError("mavgen failed on %s:\n%s" % (XML.name, log.getvalue()))
        return Path(out).read_text(encoding="utf-8")


def main() -> int:
    MODULE.write_text(generate_text(), encoding="utf-8")
    print("wrote %s" % MODULE.relative_to(HERE.parent))
    return 0


if __name__ == "__main__":
    sys.exit(main())
