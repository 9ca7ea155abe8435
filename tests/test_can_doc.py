"""docs/protocol-can.md is generated from the DBC and must match it."""

from __future__ import annotations

from decoders import can_doc
from decoders.can import load_database


def test_protocol_can_md_matches_the_dbc():
    text = can_doc.DOC_PATH.read_text(encoding="utf-8")
    assert text == can_doc.render(), "docs/protocol-can.md is stale: run python -m decoders.can_doc"


def test_every_frame_and_signal_is_documented():
    text = can_doc.render()
    for m in load_database().messages:
        assert f"### {m.name} — `0x{m.frame_id:08X}`, {m.length} bytes" in text
        for s in m.signals:
            assert f"| `{s.name}` |" in text
    assert "CAN FD, not classic CAN" in text


def test_check_mode(tmp_path):
    path = tmp_path / "p.md"
    assert can_doc.main([str(path), "--check"]) == 1
    assert can_doc.main([str(path)]) == 0
    assert can_doc.main([str(path), "--check"]) == 0
