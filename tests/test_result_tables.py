"""benchmarks.common.write_table: a rerun rewrites the generated table and keeps the hand notes."""

from __future__ import annotations

import pytest

from benchmarks.common import hand_notes, write_table

NOTES = "## Notes (added by hand 2026-12-18)\n\n- the first run's seed 21 failed for every method\n"


def test_a_rewrite_replaces_the_table_and_keeps_the_hand_notes(tmp_path):
    _, md = write_table("t", ["method", "SR"], [["a", 0.5]], "# T\n\n- run 1", tmp_path,
                        sections=["\n## Failed trials\n\n| a | 21 |"])
    md.write_text(md.read_text() + "\n" + NOTES)
    assert hand_notes(md) == NOTES

    csv_path, md = write_table("t", ["method", "SR"], [["a", 0.75]], "# T\n\n- run 2", tmp_path,
                               sections=["\n## Failed trials\n\n(none)"])
    text = md.read_text()
    assert "run 2" in text and "0.75" in text
    assert "run 1" not in text and "| a | 0.5 |" not in text and "| a | 21 |" not in text
    assert text.endswith(NOTES)  # kept, after the new generated sections
    assert text.index("## Failed trials") < text.index("## Notes")
    assert csv_path.read_text().splitlines() == ["method,SR", "a,0.75"]


def test_a_generated_section_may_not_look_like_the_notes(tmp_path):
    with pytest.raises(ValueError, match="hand-written notes"):
        write_table("t", ["m"], [["a"]], "# T", tmp_path, sections=["## Notes on the method"])


def test_a_file_without_notes_has_none(tmp_path):
    _, md = write_table("t", ["m"], [["a"]], "# T", tmp_path)
    assert hand_notes(md) == "" and hand_notes(tmp_path / "missing.md") == ""
